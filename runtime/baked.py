"""Baked animation: clip frames pre-sampled into skinning matrices for the GPU.

A :class:`BakedAnimation` holds, for one skeleton + inverse bind and a set of clips,
the bone transforms ``FK(frame) @ inverse_bind`` of every frame of every clip, laid
out as consecutive frames of J bones. The renderer uploads it once into one RGBA32F
texture; far characters then only need a per-instance (clip, time), and the vertex
shader interpolates between the two neighbouring frames.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from motions import Clip, Skeleton, quat

from .skinning import pose_bones


class BakeError(ValueError):
    """Clips or instance arrays do not fit the baked animation."""


@dataclass(frozen=True, eq=False)
class BakedAnimation:
    """Pre-sampled bone transforms of a clip set.

    Each bone matrix ``B = G @ inverse_bind`` is stored as a rigid motion about the
    joint: ``B p = s R(q) (p - c) + t``, with ``q`` a unit quaternion (F, J, 4),
    ``t`` the posed joint position (F, J, 3) (``B c``), ``s`` the bone's uniform scale
    (F, J) and ``c`` the joint's bind position (J, 3). Interpolating q (nlerp) and t
    (lerp) between frames keeps limbs rigid, where interpolating matrices would shrink
    them, and costs the shader 5 texel fetches per influence instead of 8.

    names: clip names, in order. first_frame, frame_count: (C,) int. fps: (C,) float.
    loop: (C,) bool (a looping clip's last frame is taken to equal its first, like
    :meth:`motions.Clip.sample`). key: digest of the contents.
    """

    names: tuple
    rotations: np.ndarray
    positions: np.ndarray
    scales: np.ndarray
    centers: np.ndarray
    first_frame: np.ndarray
    frame_count: np.ndarray
    fps: np.ndarray
    loop: np.ndarray
    key: str

    @property
    def joint_count(self) -> int:
        return int(self.rotations.shape[1])

    @property
    def clip_count(self) -> int:
        return len(self.names)

    @property
    def total_frames(self) -> int:
        return int(self.rotations.shape[0])

    @property
    def matrices(self) -> np.ndarray:
        """(F, J, 4, 4) float32 bone matrices of every baked frame."""
        return _compose(self.rotations, self.positions, self.scales, self.centers)

    def texels(self) -> np.ndarray:
        """(2 F J + J, 4) float32 texture contents: per frame and joint the quaternion
        and (t, s); then the joint centres (c, 1)."""
        f, j = self.total_frames, self.joint_count
        pairs = np.empty((f, j, 2, 4), np.float32)
        pairs[:, :, 0] = self.rotations
        pairs[:, :, 1, :3] = self.positions
        pairs[:, :, 1, 3] = self.scales
        centers = np.c_[self.centers, np.ones(j)].astype(np.float32)
        return np.concatenate([pairs.reshape(-1, 4), centers])

    def clip_index(self, clip) -> np.ndarray:
        """(N,) int64 clip indices from indices or names."""
        c = np.asarray(clip)
        if c.dtype.kind in "US":
            lookup = {n: i for i, n in enumerate(self.names)}
            try:
                c = np.array([lookup[str(x)] for x in c.ravel()], np.int64)
            except KeyError as exc:
                raise BakeError(f"clip {exc} is not baked (have {list(self.names)})") from None
        c = np.atleast_1d(c).astype(np.int64)
        if len(c) and (c.min() < 0 or c.max() >= self.clip_count):
            raise BakeError(f"clip index {int(c.min() if c.min() < 0 else c.max())} outside "
                            f"0..{self.clip_count - 1}")
        return c

    def instance_anim(self, clip, time) -> np.ndarray:
        """(N, 4) float32 per-instance attributes the baked shader reads:
        (first frame, frame count (negative: no loop), fps, time)."""
        c = self.clip_index(clip)
        t = np.broadcast_to(np.asarray(time, np.float64), c.shape)
        out = np.empty((len(c), 4), np.float32)
        out[:, 0] = self.first_frame[c]
        out[:, 1] = np.where(self.loop[c], self.frame_count[c], -self.frame_count[c])
        out[:, 2] = self.fps[c]
        out[:, 3] = t
        return out

    def sample(self, clip, time) -> np.ndarray:
        """(N, J, 4, 4) float32 bone matrices as the baked shader computes them (the
        CPU mirror, for tests and for characters switching between the two paths)."""
        a = self.instance_anim(clip, time).astype(np.float64)
        frames = np.abs(a[:, 1])
        last = np.maximum(frames - 1, 0)
        f = a[:, 3] * a[:, 2]
        loop = (a[:, 1] > 0) & (last > 0)
        f = np.where(loop, np.mod(f, np.maximum(last, 1)), np.clip(f, 0, last))
        f0 = np.minimum(np.floor(f), np.maximum(last - 1, 0))
        w = np.clip(f - f0, 0, 1)[:, None, None]
        i0 = (a[:, 0] + f0).astype(np.int64)
        i1 = (a[:, 0] + np.minimum(f0 + 1, last)).astype(np.int64)
        q0, q1 = self.rotations[i0].astype(np.float64), self.rotations[i1].astype(np.float64)
        q1 = np.where(np.sum(q0 * q1, axis=-1, keepdims=True) < 0, -q1, q1)
        q = q0 * (1 - w) + q1 * w
        q /= np.linalg.norm(q, axis=-1, keepdims=True)
        t = self.positions[i0] * (1 - w) + self.positions[i1] * w
        s = self.scales[i0] * (1 - w[..., 0]) + self.scales[i1] * w[..., 0]
        return _compose(q, t, s, self.centers)


def _compose(q, t, s, c) -> np.ndarray:
    """Bone matrices ``s R(q) (p - c) + t`` as (..., J, 4, 4) float32."""
    r = quat.to_matrix(q) * np.asarray(s, np.float64)[..., None, None]
    m = np.zeros(r.shape[:-2] + (4, 4))
    m[..., :3, :3] = r
    m[..., :3, 3] = t - np.einsum("...ij,...j->...i", r, np.broadcast_to(c, t.shape))
    m[..., 3, 3] = 1.0
    return m.astype(np.float32)


def _rigid_parts(bones: np.ndarray, centers: np.ndarray, what: str):
    """Quaternions, joint positions and uniform scales of rigid(ly scaled) bone matrices."""
    lin = bones[..., :3, :3].astype(np.float64)
    s = np.cbrt(np.linalg.det(lin))
    if np.any(s <= 1e-12):
        raise BakeError(f"{what}: a bone matrix is mirrored or singular; cannot bake it as a rotation")
    r = lin / s[..., None, None]
    off = np.abs(np.swapaxes(r, -1, -2) @ r - np.eye(3)).max()
    if off > 1e-3:
        raise BakeError(f"{what}: bone matrices have shear or non-uniform scale (|R^T R - I| = "
                        f"{off:.2g}); bake needs rotations with a uniform scale")
    t = np.einsum("...ij,...j->...i", bones[..., :3, :3].astype(np.float64), centers) + bones[..., :3, 3]
    return quat.from_matrix(r), t, s


def bake_clips(skeleton: Skeleton, inverse_bind, clips, *, fps: float | None = None, loop=True,
               in_place: bool = False) -> BakedAnimation:
    """Bake ``clips`` (motions.Clip of ``skeleton``) for the GPU.

    fps: resample every clip at this rate (None keeps each clip's own frames; the
        shader interpolates between baked frames, so bake sparse clips at >= 30 fps).
    loop: bool or one bool per clip. in_place: hold the root's horizontal (x, z)
        translation at its first-frame value, for characters whose motion over the
        ground comes from their model matrix.
    """
    clips = list(clips)
    if not clips:
        raise BakeError("bake_clips: no clips given")
    ib = np.asarray(inverse_bind, np.float64)
    if ib.shape != (skeleton.joint_count, 4, 4):
        raise BakeError(f"inverse_bind {ib.shape} does not match the skeleton's "
                        f"{skeleton.joint_count} joints")
    centers = np.linalg.inv(ib)[:, :3, 3]
    loops = np.broadcast_to(np.asarray(loop, bool), (len(clips),)).copy()
    parts, first, count, rates = [], [], [], []
    total = 0
    h = hashlib.sha256(ib.tobytes())
    h.update(repr((skeleton.names, skeleton.parents.tolist(), skeleton.rest_translation.tolist(),
                   fps, in_place, loops.tolist())).encode())
    for c in clips:
        if not isinstance(c, Clip):
            raise BakeError(f"bake_clips: expected motions.Clip objects, got {type(c).__name__}")
        if c.skeleton.topology_difference(skeleton) is not None:
            raise BakeError(f"clip {c.name!r} animates another skeleton: "
                            f"{c.skeleton.topology_difference(skeleton)}")
        if fps is None or c.frame_count == 1:
            rot, root, rate = c.rotations, c.root_translation, c.fps
        else:
            n = max(2, int(round(c.duration * fps)) + 1)
            rate = (n - 1) / c.duration
            rot, root = c.sample(np.arange(n) / rate)
        root = np.array(root, np.float64)
        if in_place:
            root[:, [0, 2]] = root[0, [0, 2]]
        m = pose_bones(skeleton, ib, rot, root)
        h.update(m.tobytes())
        parts.append(_rigid_parts(m, centers, f"clip {c.name!r}"))
        first.append(total)
        count.append(len(m))
        rates.append(rate)
        total += len(m)
    q, t, s = (np.concatenate([p[k] for p in parts]) for k in range(3))
    return BakedAnimation(tuple(c.name for c in clips), q.astype(np.float32), t.astype(np.float32),
                          s.astype(np.float32), centers.astype(np.float32), np.array(first, np.int64),
                          np.array(count, np.int64), np.array(rates, np.float64), loops, h.hexdigest())
