"""Retargeting: a clip recorded on one skeleton, played on another.

Two stages (DESIGN.md; REFERENCES.md "Canonical humanoid", "IK and foot plants"):

**Stage 1, joint angles.** Both skeletons are mapped onto VRM humanoid bone names.
For each bone mapped on both, with world rest rotations ``Rs`` (source) and ``Rt``
(target), the source's *normalised* rotation ``D(t) = Gs(t) Rs^-1`` (its world
rotation away from its rest pose) is applied to the target bone after an alignment
``A`` that turns the target bone's rest direction (towards its mapped child) onto the
source bone's rest direction::

    Gt(t) = D(t) A Rt,   Lt(t) = Gt_parent(t)^-1 Gt(t)

so a T-pose source and an A-pose target agree on what "no rotation" means, and local
frames may differ arbitrarily. The hips get no alignment (``A = I``): they carry the whole
body's frame, and both rest poses face +Z with +Y up (VRM, DESIGN.md), whereas what
joint follows the hips differs between rigs (MakeHuman's ``root -> spine05`` points
forward; CMU's ``Hips -> LowerBack`` has no length). Where source and target bones have direct parents this
is the pre/post-rotation form ``Lt = pre Ls post`` with ``pre = Rt_p^-1 A_p^-1 Rs_p`` and
``post = Rs^-1 A Rt``; computing it through world rotations also handles joints between
mapped bones (CMU's ``LHipJoint``, twist bones) on either side. ``D`` is corrected by the
smallest swing that makes the source bone's actual direction exact where unmapped source
joints in between move. Unmapped target joints keep their rest rotation. The hips'
translation is scaled by the ratio of leg lengths (hip to knee to ankle), so the stride
matches the new body: horizontally from the source's starting point, vertically over
the ground (``ground`` + the target's ankle height, where the source's planted ankles
stand).

**Stage 2, foot plants (Kovar, Schreiner and Gleicher 2002).** Plants are detected on
the source (:mod:`motions.contacts`), each plant gets one position on the target
(where stage 1 puts the foot, averaged over the plant, at the ground's ankle height),
and in every planted frame two-bone IK with a knee pole puts the ankle there while the
foot keeps its world orientation. The correction is blended in and out over a few
frames by slerping the legs' local rotations (no pop); where a plant is beyond the leg's
reach the hips are lowered just enough, smoothly.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from . import quat
from .clip import Clip
from .contacts import ContactSettings, contact_runs, detect_contacts
from .humanoid import VRM_BONES
from .ik import rotation_between, two_bone_ik
from .kinematics import _closure as kinematics_closure
from .kinematics import global_pose
from .skeleton import Skeleton


class RetargetError(ValueError):
    """The clip cannot be retargeted as asked (mapping, missing bones, settings)."""


LEGS = (("leftUpperLeg", "leftLowerLeg", "leftFoot"), ("rightUpperLeg", "rightLowerLeg", "rightFoot"))
TOES = ("leftToes", "rightToes")

#: Ankle height over hip height of a standing adult (Winter's segment table: 0.039 / 0.53).
ANKLE_OVER_HIP_HEIGHT = 0.039 / 0.53


@dataclass(frozen=True)
class RetargetSettings:
    """Settings of :func:`retarget` (metres, seconds).

    ik: run stage 2 (foot plants) after stage 1.
    ground: the target's floor height y.
    scale: root-translation scale; None = target / source leg length.
    ankle_height: the target's ankle height above the floor when planted; None = its
        rest pose's, when the rest pose stands on y = 0 (the convention of avatars and
        VRM), else the anthropometric ratio 0.039/0.53 of its leg length.
    blend_time: seconds over which plant corrections blend in before and out after a
        plant (smoothstep), at least.
    max_correction_speed: m/s; a larger correction blends over a longer window, so that
        it never moves the foot faster than this (no pop).
    contacts: thresholds of plant detection on the source (ankle height and speed).
    min_knee_angle, max_knee_angle: knee interior angle limits of the leg IK (degrees).
    adjust_hips: lower the hips where a plant is out of the leg's reach.
    """

    ik: bool = True
    ground: float = 0.0
    scale: float | None = None
    ankle_height: float | None = None
    blend_time: float = 0.1
    max_correction_speed: float = 0.3
    contacts: ContactSettings = field(default_factory=lambda: ContactSettings(
        height_threshold=0.04, speed_threshold=0.3, hysteresis=0.5, min_duration=0.05))
    min_knee_angle: float = 10.0
    max_knee_angle: float = 175.0
    adjust_hips: bool = True

    def __post_init__(self):
        if not np.isfinite(self.ground):
            raise RetargetError(f"ground: must be a finite height in metres, got {self.ground!r}")
        if self.scale is not None and not (np.isfinite(self.scale) and self.scale > 0):
            raise RetargetError(f"scale: must be a positive number, got {self.scale!r}")
        if self.ankle_height is not None and not (np.isfinite(self.ankle_height) and self.ankle_height >= 0):
            raise RetargetError(f"ankle_height: must be >= 0 metres, got {self.ankle_height!r}")
        if not (np.isfinite(self.max_correction_speed) and self.max_correction_speed > 0):
            raise RetargetError(f"max_correction_speed: must be > 0 m/s, got {self.max_correction_speed!r}")
        if not (np.isfinite(self.blend_time) and self.blend_time >= 0):
            raise RetargetError(f"blend_time: must be >= 0 seconds, got {self.blend_time!r}")
        if not 0 <= self.min_knee_angle < self.max_knee_angle <= 180:
            raise RetargetError(f"knee angle limits: need 0 <= min < max <= 180 degrees, got "
                                f"{self.min_knee_angle!r}, {self.max_knee_angle!r}")


@dataclass(frozen=True)
class RetargetReport:
    """What :func:`retarget` measured on its result.

    sliding_before_mm, sliding_after_mm: per foot (left, right), mean ankle travel in
        mm per frame over consecutive planted frames, after stage 1 and after stage 2.
    sliding_max_before_mm, sliding_max_after_mm: the largest such step per foot.
    plants: number of plants detected per foot; planted_frames: frames in plants.
    direction_error_mean_deg, direction_error_max_deg: angle between source and target
        world bone directions (bone -> mapped child), over all frames and the mapped
        bones outside the IK chains (``bones_compared``).
    scale: root-translation scale used; ankle_height: target planted ankle height.
    mapped: VRM bones mapped on both skeletons; unmapped_target: target joints that
        keep their rest rotation.
    reach_shortfall_mm: largest distance by which a plant stayed out of reach after
        the hips adjustment (0 when all were reached).
    timings: seconds per stage.
    """

    frames: int
    scale: float
    ankle_height: float
    sliding_before_mm: tuple[float, float]
    sliding_after_mm: tuple[float, float]
    sliding_max_before_mm: tuple[float, float]
    sliding_max_after_mm: tuple[float, float]
    plants: tuple[int, int]
    planted_frames: tuple[int, int]
    direction_error_mean_deg: float
    direction_error_max_deg: float
    bones_compared: tuple[str, ...]
    mapped: tuple[str, ...]
    unmapped_target: tuple[str, ...]
    reach_shortfall_mm: float
    ik: bool
    timings: dict[str, float]

    def to_json(self) -> dict:
        d = asdict(self)
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        return d


# -- mapping ------------------------------------------------------------------------------------


def default_map(skeleton: Skeleton) -> dict[str, str]:
    """VRM bone -> joint name for a skeleton: :func:`motions.mapping.humanoid_map` when
    that module is present, else the joints whose names already are VRM names."""
    try:
        from .mapping import humanoid_map
    except ModuleNotFoundError as exc:  # the mapping module is optional here
        if exc.name not in ("motions.mapping", __package__ + ".mapping"):
            raise
        vrm = set(VRM_BONES)
        return {n: n for n in skeleton.names if n in vrm}
    return dict(humanoid_map(skeleton))


def _check_map(mapping: dict[str, str], skeleton: Skeleton, what: str) -> dict[str, int]:
    out = {}
    seen: dict[str, str] = {}
    for bone, joint in mapping.items():
        if joint not in skeleton.index:
            raise RetargetError(f"{what}: bone {bone!r} maps to {joint!r}, which is not a joint of the "
                                f"skeleton ({skeleton.joint_count} joints)")
        if joint in seen:
            raise RetargetError(f"{what}: joint {joint!r} is mapped twice ({seen[joint]!r} and {bone!r})")
        seen[joint] = bone
        out[bone] = skeleton.index[joint]
    return out


def _common_parent(skeleton: Skeleton, joint: int, mapped: set[int]) -> int:
    p = int(skeleton.parents[joint])
    while p >= 0 and p not in mapped:
        p = int(skeleton.parents[p])
    return p


def _direction_children(bones, src_idx, tgt_idx, s_sk, t_sk) -> dict[str, str]:
    """For each common bone its mapped child defining its direction (the same child on
    both skeletons): the only child, else the centre-line one (spine, neck), else the
    middle finger, else the first."""
    s_set = {src_idx[b] for b in bones}
    t_set = {tgt_idx[b] for b in bones}
    s_rev = {src_idx[b]: b for b in bones}
    t_rev = {tgt_idx[b]: b for b in bones}
    kids: dict[str, list[str]] = {b: [] for b in bones}
    for b in bones:
        tp = _common_parent(t_sk, tgt_idx[b], t_set)
        sp = _common_parent(s_sk, src_idx[b], s_set)
        if tp >= 0 and sp >= 0 and t_rev[tp] == s_rev[sp]:
            kids[t_rev[tp]].append(b)
    out = {}
    for b, ks in kids.items():
        if not ks:
            continue
        centre = [k for k in ks if not (k.startswith("left") or k.startswith("right"))]
        middle = [k for k in ks if "Middle" in k]
        out[b] = (centre or middle or ks)[0]
    return out


# -- the two stages -------------------------------------------------------------------------------


def _leg_length(sk: Skeleton, idx: dict[str, int]) -> float | None:
    p = sk.rest_positions
    lengths = []
    for hip, knee, ankle in LEGS:
        if hip in idx and knee in idx and ankle in idx:
            lengths.append(np.linalg.norm(p[idx[knee]] - p[idx[hip]])
                           + np.linalg.norm(p[idx[ankle]] - p[idx[knee]]))
    return float(np.mean(lengths)) if lengths else None


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _sliding(pos: np.ndarray, planted: np.ndarray) -> tuple[float, float]:
    """Mean and max ankle step (mm/frame) over consecutive planted frames."""
    both = planted[1:] & planted[:-1]
    if not np.any(both):
        return 0.0, 0.0
    steps = np.linalg.norm(np.diff(pos, axis=0), axis=-1)[both] * 1000.0
    return float(np.mean(steps)), float(np.max(steps))


def _bone_directions(pos: np.ndarray, pairs: list[tuple[int, int]]) -> np.ndarray:
    a = np.array([p for p, _ in pairs], dtype=np.int64)
    b = np.array([c for _, c in pairs], dtype=np.int64)
    d = pos[..., b, :] - pos[..., a, :]
    return d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-12)


def retarget(clip: Clip, target: Skeleton, source_map: dict[str, str] | None = None,
             target_map: dict[str, str] | None = None, *, ik: bool | None = None,
             ground: float | None = None, settings: RetargetSettings | None = None,
             name: str | None = None) -> tuple[Clip, RetargetReport]:
    """Retarget ``clip`` onto the ``target`` skeleton.

    source_map, target_map: VRM bone name -> joint name for the clip's skeleton and the
        target; None uses :func:`default_map`. Bones mapped on only one side, and target
        joints mapped on neither, keep their rest rotation. ``hips`` must be mapped on
        both; the legs (upper leg, lower leg, foot) on both for stage 2.
    ik, ground: shortcuts overriding ``settings.ik`` and ``settings.ground``.
    Returns the new clip (on ``target``, same frame rate, contacts = the source's
    plants) and a :class:`RetargetReport`.
    """
    s = settings or RetargetSettings()
    if ik is not None:
        s = replace(s, ik=bool(ik))
    if ground is not None:
        s = replace(s, ground=float(ground))
    if not isinstance(clip, Clip):
        raise RetargetError(f"clip: expected a motions.Clip, got {type(clip).__name__}")
    if not isinstance(target, Skeleton):
        raise RetargetError(f"target: expected a motions.Skeleton, got {type(target).__name__}")
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    src = clip.skeleton
    src_idx = _check_map(default_map(src) if source_map is None else source_map, src, "source_map")
    tgt_idx = _check_map(default_map(target) if target_map is None else target_map, target, "target_map")
    bones = sorted((b for b in src_idx if b in tgt_idx), key=lambda b: tgt_idx[b])
    if "hips" not in bones:
        raise RetargetError(f"'hips' must be mapped on both skeletons (source maps {len(src_idx)} bones, "
                            f"target {len(tgt_idx)}, {len(bones)} in common)")
    children = _direction_children(bones, src_idx, tgt_idx, src, target)

    # ---- stage 1: joint angles -------------------------------------------------------------
    n_frames = clip.frame_count
    src_used = sorted(src_idx[b] for b in bones)
    g_src, p_src = global_pose(src, clip.rotations, clip.root_translation, joints=src_used)
    rs, _ = global_pose(src, src.rest_rotation, src.rest_translation[0])
    rt, _ = global_pose(target, target.rest_rotation, target.rest_translation[0])
    ps_rest, pt_rest = src.rest_positions, target.rest_positions
    s_height = max(float(np.ptp(ps_rest[:, 1])), 1e-6)
    t_height = max(float(np.ptp(pt_rest[:, 1])), 1e-6)
    align: dict[str, np.ndarray] = {}
    has_dir: dict[str, bool] = {}
    for b in bones:  # in target order: parents before children
        c = children.get(b)
        ds = dt = None
        if c is not None:
            ds = ps_rest[src_idx[c]] - ps_rest[src_idx[b]]
            dt = pt_rest[tgt_idx[c]] - pt_rest[tgt_idx[b]]
        if b == "hips":
            # the hips carry the whole body's frame: their rest rotation is folded in (both
            # rest poses face +Z with +Y up), never re-aimed along a "bone" (MakeHuman's
            # root -> spine05 points forward, CMU's Hips -> LowerBack has no length)
            align[b] = quat.IDENTITY.copy()
            has_dir[b] = False
        elif ds is not None and np.linalg.norm(ds) > 1e-4 * s_height and np.linalg.norm(dt) > 1e-4 * t_height:
            align[b] = rotation_between(dt, ds)
            has_dir[b] = True
        else:
            tp = _common_parent(target, tgt_idx[b], {tgt_idx[x] for x in bones})
            parent_bone = next((x for x in bones if tgt_idx[x] == tp), None)
            align[b] = align[parent_bone] if parent_bone is not None else quat.IDENTITY.copy()
            has_dir[b] = False
    mapped_t = {tgt_idx[b]: b for b in bones}
    # world rotations are needed only down to the last mapped joint of each branch;
    # below that (fingers, toes, face) joints simply keep their rest rotation
    needed = np.zeros(target.joint_count, dtype=bool)
    needed[kinematics_closure(target.parents, list(mapped_t))] = True
    rot = np.empty((n_frames, target.joint_count, 4))
    rot[:] = target.rest_rotation
    g_tgt = np.full((n_frames, target.joint_count, 4), np.nan)
    for j in np.flatnonzero(needed):
        b = mapped_t.get(int(j))
        p = int(target.parents[j])
        if b is None:
            g_tgt[:, j] = (target.rest_rotation[j] if p < 0
                           else quat.multiply(g_tgt[:, p], target.rest_rotation[j]))
            continue
        sj = src_idx[b]
        d = quat.multiply(g_src[:, sj], quat.conjugate(rs[sj]))
        if has_dir[b]:
            cj = src_idx[children[b]]
            rest_dir = ps_rest[cj] - ps_rest[sj]
            predicted = quat.rotate(d, rest_dir)
            actual = p_src[:, cj] - p_src[:, sj]
            d = quat.multiply(rotation_between(predicted, actual), d)
        g_tgt[:, j] = quat.multiply(d, quat.multiply(align[b], rt[j]))
        local = g_tgt[:, j] if p < 0 else quat.multiply(quat.conjugate(g_tgt[:, p]), g_tgt[:, j])
        rot[:, j] = local / np.linalg.norm(local, axis=-1, keepdims=True)

    # root: scaled by the leg-length ratio, relative to the feet's planted height
    s_leg, t_leg = _leg_length(src, src_idx), _leg_length(target, tgt_idx)
    if s.scale is not None:
        scale = float(s.scale)
    elif s_leg and t_leg:
        scale = t_leg / s_leg
    else:
        scale = t_height / s_height
    legs_ok = all(all(x in src_idx and x in tgt_idx for x in leg) for leg in LEGS)
    hips_t = tgt_idx["hips"]
    if s.ankle_height is not None:
        ankle_h = float(s.ankle_height)
    elif legs_ok:
        # a rest pose standing on y = 0 (DESIGN.md, VRM) gives the ankle height directly
        hip_h = pt_rest[hips_t, 1]
        rest_ankle = np.mean([pt_rest[tgt_idx[leg[2]], 1] for leg in LEGS])
        if 0 < rest_ankle < 0.25 * hip_h:
            ankle_h = float(rest_ankle)
        else:
            ankle_h = float(ANKLE_OVER_HIP_HEIGHT * (t_leg or t_height * 0.5))
    else:
        ankle_h = 0.0
    if legs_ok:
        feet_src = [src_idx[leg[2]] for leg in LEGS]
        src_floor = float(np.percentile(p_src[:, feet_src, 1], s.contacts.floor_percentile))
    else:
        src_floor = float(np.nanmin(p_src[:, :, 1]))
    # horizontally the hips travel ``scale`` times as far, from where the source starts;
    # vertically they stand ``scale`` times as high over the planted ankles
    hips_src = p_src[:, src_idx["hips"]]
    start = hips_src[0] * [1.0, 0.0, 1.0]
    want_hips = start + (hips_src - start) * scale
    want_hips[:, 1] = s.ground + ankle_h + (hips_src[:, 1] - src_floor) * scale
    root0 = np.tile(target.rest_translation[0], (n_frames, 1))
    _, p0 = global_pose(target, rot, root0, joints=[hips_t])
    root = root0 + (want_hips - p0[:, hips_t])
    timings["stage1_joint_angles"] = time.perf_counter() - t0

    # ---- stage 2: plants ----------------------------------------------------------------
    t1 = time.perf_counter()
    planted = np.zeros((n_frames, 2), dtype=bool)
    shortfall = 0.0
    if legs_ok:
        planted = detect_contacts(clip, src_idx[LEGS[0][2]], src_idx[LEGS[1][2]], settings=s.contacts)
    timings["contacts"] = time.perf_counter() - t1
    chains = [tuple(tgt_idx[x] for x in leg) for leg in LEGS] if legs_ok else []
    leg_joints = [j for ch in chains for j in ch]
    _, p_stage1 = global_pose(target, rot, root, joints=leg_joints + [hips_t])
    before = [_sliding(p_stage1[:, chains[f][2]], planted[:, f]) for f in range(len(chains))]
    t2 = time.perf_counter()
    if s.ik and legs_ok and planted.any():
        rot, root, shortfall = _plant_feet(target, rot, root, p_stage1, chains, planted, ankle_h, s, clip.fps)
    timings["stage2_ik"] = time.perf_counter() - t2

    # ---- report ---------------------------------------------------------------------------
    t3 = time.perf_counter()
    in_chain = {leg[0] for leg in LEGS} | {leg[1] for leg in LEGS}
    compared = [b for b in bones if has_dir[b] and b not in in_chain]
    report_joints = leg_joints + [tgt_idx[b] for b in compared] + [tgt_idx[children[b]] for b in compared]
    _, p_final = global_pose(target, rot, root, joints=report_joints + [hips_t])
    after = [_sliding(p_final[:, chains[f][2]], planted[:, f]) for f in range(len(chains))]
    if compared:
        ds = _bone_directions(p_src, [(src_idx[b], src_idx[children[b]]) for b in compared])
        dt = _bone_directions(p_final, [(tgt_idx[b], tgt_idx[children[b]]) for b in compared])
        ang = np.degrees(np.arccos(np.clip(np.sum(ds * dt, axis=-1), -1.0, 1.0)))
        err_mean, err_max = float(ang.mean()), float(ang.max())
    else:
        err_mean = err_max = 0.0
    runs = contact_runs(planted)
    timings["report"] = time.perf_counter() - t3
    timings["total"] = time.perf_counter() - t0
    pad = [(0.0, 0.0)] * (2 - len(before))
    before, after = before + pad, after + pad
    report = RetargetReport(
        frames=n_frames, scale=scale, ankle_height=ankle_h,
        sliding_before_mm=(before[0][0], before[1][0]), sliding_after_mm=(after[0][0], after[1][0]),
        sliding_max_before_mm=(before[0][1], before[1][1]), sliding_max_after_mm=(after[0][1], after[1][1]),
        plants=(len(runs[0]), len(runs[1])),
        planted_frames=(int(planted[:, 0].sum()), int(planted[:, 1].sum())),
        direction_error_mean_deg=err_mean, direction_error_max_deg=err_max,
        bones_compared=tuple(compared), mapped=tuple(bones),
        unmapped_target=tuple(n for j, n in enumerate(target.names) if j not in mapped_t),
        reach_shortfall_mm=shortfall * 1000.0, ik=s.ik, timings=timings)
    out = Clip(target, clip.fps, rot, root, name=name or clip.name, contacts=planted)
    return out, report


def _plant_feet(target: Skeleton, rot, root, p_stage1, chains, planted, ankle_h, s: RetargetSettings, fps):
    """Stage 2: targets and blend weights per foot, hips lowered where needed, leg IK.

    Inside a plant the ankle's target is the plant's spot. Outside, the correction
    that the plant needed at its first (last) frame decays to nothing by smoothstep
    over a window before (after) it, Kovar-style: the window lasts ``blend_time`` or,
    for a large correction, long enough that the correction moves no faster than
    ``max_correction_speed``. The legs' IK solution is slerped in by the window's
    weight, so the pose leaves stage 1 and returns to it continuously."""
    n_frames = rot.shape[0]
    blend_frames = max(int(round(s.blend_time * fps)), 0)
    weights = np.zeros((n_frames, 2))
    targets = np.zeros((n_frames, 2, 3))
    for f, (_, _, ankle) in enumerate(chains):
        p1 = p_stage1[:, ankle]
        inside = np.zeros(n_frames, dtype=bool)
        spots = np.zeros((n_frames, 3))
        offset = np.zeros((n_frames, 3))
        wsum = np.zeros(n_frames)
        for a, b in contact_runs(planted[:, [f]])[0]:
            spot = p1[a:b].mean(axis=0)
            spot[1] = s.ground + ankle_h
            inside[a:b] = True
            spots[a:b] = spot
            for edge, step in ((a, -1), (b - 1, 1)):
                delta = spot - p1[edge]
                need = int(np.ceil(1.5 * np.linalg.norm(delta) * fps / s.max_correction_speed))
                n = max(blend_frames, need)
                k = np.arange(1, n + 1)
                idx = edge + step * k
                ok = (idx >= 0) & (idx < n_frames)
                w = _smoothstep(1.0 - k[ok] / (n + 1))
                offset[idx[ok]] += w[:, None] * delta
                wsum[idx[ok]] += w
        targets[:, f] = np.where(inside[:, None], spots, p1 + offset)
        weights[:, f] = np.where(inside, 1.0, np.clip(wsum, 0.0, 1.0))
    shortfall = 0.0
    max_knee = np.radians(s.max_knee_angle)
    if s.adjust_hips:
        # lower the hips just enough that every weighted plant is within reach
        drop = np.zeros(n_frames)
        _, p = global_pose(target, rot, root, joints=[ch[0] for ch in chains])
        for f, (hip, knee, ankle) in enumerate(chains):
            l1 = np.linalg.norm(target.rest_positions[knee] - target.rest_positions[hip])
            l2 = np.linalg.norm(target.rest_positions[ankle] - target.rest_positions[knee])
            reach = 0.999 * np.sqrt(l1 ** 2 + l2 ** 2 - 2 * l1 * l2 * np.cos(max_knee))
            d = targets[:, f] - p[:, hip]
            horiz2 = d[:, 0] ** 2 + d[:, 2] ** 2
            dist = np.sqrt(horiz2 + d[:, 1] ** 2)
            need = (weights[:, f] > 0) & (dist > reach)
            # hip y - drop must satisfy horiz2 + (target_y - hip_y + drop)^2 = reach^2
            vert = np.sqrt(np.maximum(reach ** 2 - horiz2, 0.0))
            dy = -d[:, 1]  # hip above target: positive
            want = np.where(need, np.maximum(dy - vert, 0.0) * weights[:, f], 0.0)
            drop = np.maximum(drop, want)
        if np.any(drop > 0):
            # spread each drop over the blend window so the hips move smoothly
            width = max(blend_frames, 1)
            kernel = _smoothstep(1.0 - np.abs(np.arange(-width, width + 1)) / (width + 1))
            padded = np.pad(drop, width)
            windows = np.lib.stride_tricks.sliding_window_view(padded, 2 * width + 1)
            drop = np.max(windows * kernel, axis=1)
            root = root.copy()
            root[:, 1] -= drop
    rot = rot.copy()
    for f, chain in enumerate(chains):
        sel = weights[:, f] > 0
        if not np.any(sel):
            continue
        rot[sel] = two_bone_ik(target, rot[sel], root[sel], chain, targets[sel, f], weight=weights[sel, f],
                               min_knee_angle=np.radians(s.min_knee_angle), max_knee_angle=max_knee)
        _, p = global_pose(target, rot[sel], root[sel], joints=[chain[2]])
        miss = np.linalg.norm(p[:, chain[2]] - targets[sel, f], axis=-1)[weights[sel, f] >= 1.0]
        if miss.size:
            shortfall = max(shortfall, float(miss.max()))
    return rot, root, shortfall
