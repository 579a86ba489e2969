"""Arm space: keep a character's arms out of its own torso when it plays a clip.

A clip made on one body and retargeted onto another swings the arms as close to the
sides as the first body allowed. On a broader or heavier body (a scan of a heavy-set
person, a muscular one) the upper arms then sink into the chest's sides and the hands
brush through the hips. Mixamo answers this with a "character arm-space" slider, one
constant abduction for the whole clip, which a person sets by eye. :func:`arm_space`
measures instead, frame by frame, how deep each arm goes into the torso, and raises
that upper arm sideways (about the chest's forward axis, at the shoulder) just enough
to clear it by ``margin``, smoothed over time so that the arm eases out before the
contact and back after it; frames where the arm is clear keep the clip's own swing.

How deep: the torso's signed distance is sampled once on a grid in the bind pose
(:func:`avatars.compare.signed_distance`: Open3D's closest points on the mesh, the sign
from the closest triangle's side,
``cell`` metres apart, with whether that closest triangle is the torso's); each arm
vertex, skinned into the pose, is carried back into the bind pose by the inverse
transform of the torso joint nearest it (hips, spine, chest, upper chest), and the
grid is read there (trilinear, all frames at once: scipy's ``map_coordinates``). Only
vertices the arm joints own (weight 0.95 and more) farther than ``shoulder_zone`` from
the shoulder joint count: the armpit's own skin, shared with the chest, is meant to
fold.

Written here: no library does arm clearance. The grid query, the smoothing and the
rotations are scipy's and numpy's; the distances Open3D's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from motions import Clip, quat
from motions.kinematics import forward_kinematics

from .avatar import Avatar

SIDES = ("left", "right")
_TORSO = ("hips", "spine", "chest", "upperChest")


class ArmSpaceError(ValueError):
    """The character has no arms or torso to keep apart."""


@dataclass(frozen=True)
class ArmSpaceReport:
    """Per arm (left, right), millimetres and degrees: the deepest an arm went into the
    torso before and after, and the largest abduction added."""

    before_mm: tuple[float, float]
    after_mm: tuple[float, float]
    added_deg: tuple[float, float]

    def to_json(self) -> dict:
        return {"before_mm": [round(x, 2) for x in self.before_mm],
                "after_mm": [round(x, 2) for x in self.after_mm],
                "added_deg": [round(x, 2) for x in self.added_deg]}


class _Torso:
    """The torso's signed distance on a grid in the bind pose, and the arm vertices to
    test (see the module doc)."""

    def __init__(self, avatar: Avatar, cell: float, shoulder_zone: float, samples: int | None):
        from .compare import signed_distance, vertex_regions
        from .measurements import vrm_joints

        bones = vrm_joints(avatar)
        need = {f"{s}{b}" for s in SIDES for b in ("UpperArm", "LowerArm")} | {"chest"}
        if bones is None or not need <= set(bones):
            raise ArmSpaceError("arm space needs a humanoid skeleton with a chest, upper and lower arms")
        mesh = avatar.mesh
        v = mesh.vertices.astype(np.float64)
        f = mesh.faces.astype(np.int64)
        region = vertex_regions(avatar)
        torso_face = (region == "torso")[f].all(axis=1)
        if not torso_face.any():
            raise ArmSpaceError("the mesh has no torso surface (no triangle the torso's joints own)")
        self.torso_joints = np.array([bones[b] for b in _TORSO if b in bones])
        self.upper = np.array([bones[f"{s}UpperArm"] for s in SIDES])
        self.chest = bones["chest"]
        skel = avatar.skeleton
        # each side's arm joints: the upper arm and everything below it
        below = [np.zeros(skel.joint_count, bool) for _ in SIDES]
        for k, j in enumerate(self.upper):
            below[k][j] = True
            for i in range(j + 1, skel.joint_count):
                if below[k][skel.parents[i]]:
                    below[k][i] = True
        w = mesh.weights.astype(np.float64)
        shoulders = skel.rest_positions[self.upper]
        far = np.linalg.norm(v[:, None] - shoulders[None], axis=2).min(axis=1) > shoulder_zone
        self.verts = []
        for k in range(2):
            own = np.flatnonzero(((w * below[k][mesh.joints]).sum(axis=1) >= 0.95) & far)
            step = 1 if samples is None else max(1, len(own) // samples)
            self.verts.append(own[::step])
        # Skinning each side's vertices, all frames at once: each joint's weighted share of
        # the vertices it moves; and the torso joint nearest each vertex in the bind pose,
        # whose inverse carries it back there (an arm keeps its height along the torso).
        rest = skel.rest_positions[self.torso_joints]
        self._skin, self._back = [], []
        for idx in self.verts:
            vh = np.concatenate([v[idx], np.ones((len(idx), 1))], 1)
            jt, wt = mesh.joints[idx].astype(np.intp), w[idx]
            shares = []
            for joint in np.unique(jt[wt > 0]):
                share = (wt * (jt == joint)).sum(axis=1)
                on = np.flatnonzero(share > 0)
                shares.append((int(joint), on, share[on, None] * vh[on]))
            self._skin.append(shares)
            nearest = np.argmin(((v[idx][:, None] - rest[None]) ** 2).sum(-1), axis=1)
            self._back.append([(i, np.flatnonzero(nearest == i)) for i in range(len(rest))])
        # the grid over the torso (and a margin an arm may reach into)
        tv = v[np.unique(f[torso_face])]
        lo, hi = tv.min(0) - 0.05, tv.max(0) + 0.05
        shape = np.ceil((hi - lo) / cell).astype(int) + 1
        axes = [lo[i] + cell * np.arange(shape[i]) for i in range(3)]
        pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        sd, prim = signed_distance(pts, v, f, return_faces=True)
        # Inside but nearest an arm's (or a leg's) own surface: not the torso's inside.
        sd = np.where((sd < 0) & ~torso_face[prim], cell, sd)
        self.sd = sd.reshape(tuple(shape))
        self.lo, self.cell = lo, cell
        self.mesh = mesh

    def depths(self, clip: Clip) -> tuple[np.ndarray, list]:
        """(T, 2) metres: each arm's deepest point inside the torso per frame (0 where
        clear), and per side (T,) arrays: that point's distance (m) from the abduction
        axis through the shoulder (its lever)."""
        from scipy.ndimage import map_coordinates

        g = forward_kinematics(clip.skeleton, clip.rotations, clip.root_translation)        # (T, J, 4, 4)
        bones = g @ self.mesh.inverse_bind.astype(np.float64)
        inv_torso = np.linalg.inv(bones[:, self.torso_joints])                                # (T, K, 4, 4)
        t_count = clip.frame_count
        depth = np.zeros((t_count, 2))
        lever = np.zeros((t_count, 2))
        forward = g[:, self.chest, :3, :3] @ np.array([0.0, 0.0, 1.0])                      # (T, 3)
        for k in range(2):
            idx = self.verts[k]
            if not len(idx):
                continue
            p = np.zeros((t_count, len(idx), 3))
            for joint, on, share in self._skin[k]:        # linear blend skinning
                p[:, on] += share @ bones[:, joint, :3, :].transpose(0, 2, 1)
            q = np.empty_like(p)
            for i, sel in self._back[k]:                  # into the bind pose by the torso joint
                if len(sel):
                    inv = inv_torso[:, i, :3, :]                                             # (T, 3, 4)
                    q[:, sel] = p[:, sel] @ inv[..., :3].transpose(0, 2, 1) + inv[:, None, :, 3]
            grid = ((q - self.lo) / self.cell).reshape(-1, 3).T
            sd = map_coordinates(self.sd, grid, order=1, mode="constant", cval=1.0).reshape(q.shape[:2])
            deep = np.argmin(sd, axis=1)
            d = -sd[np.arange(t_count), deep]
            depth[:, k] = np.maximum(d, 0.0)
            shoulder = g[:, self.upper[k], :3, 3]
            r = p[np.arange(t_count), deep] - shoulder
            along = np.einsum("ti,ti->t", r, forward)
            lever[:, k] = np.linalg.norm(r - along[:, None] * forward, axis=1)
        return depth, lever


def _looped(clip: Clip) -> bool:
    """Whether the clip's last frame returns to its first (a cycle: smooth round)."""
    a, b = clip.rotations[0], clip.rotations[-1]
    dot = np.abs(np.sum(a * b, axis=-1))
    return bool(np.degrees(2 * np.arccos(np.clip(dot, -1.0, 1.0))).max() < 2.0)


def _ease(angle: np.ndarray, fps: float, seconds: float, wrap: bool) -> np.ndarray:
    """(T,) the smallest curve at or above ``angle`` that eases in and out over about
    ``seconds``: a running maximum over the window, then a Gaussian of half of it."""
    from scipy.ndimage import gaussian_filter1d, maximum_filter1d

    size = max(1, int(round(seconds * fps)))
    mode = "wrap" if wrap else "nearest"
    held = maximum_filter1d(angle, size=2 * size + 1, mode=mode)
    return np.maximum(gaussian_filter1d(held, sigma=0.5 * size, mode=mode), angle)


def arm_space(avatar: Avatar, clips, margin: float = 0.005, cell: float = 0.015,
              shoulder_zone: float = 0.08, ease: float = 0.15, max_angle: float = 25.0,
              samples: int = 2000, rounds: int = 3) -> tuple[list[Clip], list[ArmSpaceReport]]:
    """``clips`` (on ``avatar``'s skeleton) with each upper arm raised sideways, frame by
    frame, just enough that the arm stays ``margin`` metres out of the torso (see the
    module doc), eased over ``ease`` seconds either side, never more than ``max_angle``
    degrees. ``rounds`` of measuring and raising (a raised arm's deepest point moves);
    ``cell``: the distance grid's spacing, ``samples``: about how many vertices of each
    arm are tested (spread over it; None: every one). Returns the new clips and an
    :class:`ArmSpaceReport` for each."""
    clips = list(clips)
    for clip in clips:
        if clip.skeleton.names != avatar.skeleton.names:
            raise ArmSpaceError(f"clip {clip.name!r} is not on this avatar's skeleton")
    torso = _Torso(avatar, cell, shoulder_zone, samples)
    out, reports = [], []
    for clip in clips:
        new, report = _clear(torso, clip, margin, ease, max_angle, rounds)
        out.append(new)
        reports.append(report)
    return out, reports


def _clear(torso: _Torso, clip: Clip, margin: float, ease: float, max_angle: float,
           rounds: int) -> tuple[Clip, ArmSpaceReport]:
    depth, lever = torso.depths(clip)
    depth0 = depth
    wrap = _looped(clip)
    rot = np.array(clip.rotations)
    added = np.zeros((clip.frame_count, 2))
    parents = clip.skeleton.parents
    for _ in range(rounds):
        step = np.where(depth > 0, (depth + margin) / np.maximum(lever, 0.05), 0.0)
        if not (step > 1e-5).any():
            break
        g = forward_kinematics(clip.skeleton, rot, clip.root_translation)
        forward = g[:, torso.chest, :3, :3] @ np.array([0.0, 0.0, 1.0])
        for k, sign in ((0, 1.0), (1, -1.0)):              # the left arm out to +x, the right to -x
            total = np.minimum(_ease(added[:, k] + step[:, k], clip.fps, ease, wrap), math.radians(max_angle))
            delta = total - added[:, k]
            if not (np.abs(delta) > 1e-6).any():
                continue
            added[:, k] = total
            j = torso.upper[k]
            parent_rot = quat.from_matrix(g[:, parents[j], :3, :3])                        # (T, 4)
            half = 0.5 * sign * delta
            turn = np.concatenate([forward * np.sin(half)[:, None], np.cos(half)[:, None]], axis=1)
            local = quat.multiply(quat.conjugate(parent_rot), quat.multiply(turn, parent_rot))
            rot[:, j] = quat.normalize(quat.multiply(local, rot[:, j]))
        depth, lever = torso.depths(replace(clip, rotations=rot))
    report = ArmSpaceReport(tuple(float(x) * 1000 for x in depth0.max(0)),
                            tuple(float(x) * 1000 for x in depth.max(0)),
                            tuple(float(x) for x in np.degrees(added.max(0))))
    return replace(clip, rotations=rot), report
