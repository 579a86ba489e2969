"""Crowd animation: the clips of one skeleton prepared for a crowd, and their sampling.

:class:`LocomotionClips` turns a clip set (``idle``, ``walk``, ``run``, optional
``jump``; :func:`motions.defaults.default_clips` retargeted onto an avatar) into what
the per-frame path needs, once per skeleton:

- **In-place cycles.** Walk and run lose their travel over the ground (the root's x, z
  and the clip's mean heading; the pelvis keeps its swing) and are stacked with idle and
  jump in one :class:`motions.ops.ClipBank` (the numba sampler/blender), whose loop
  convention (the last frame stands for the first) matches the default cycles: their
  planted feet repeat exactly one stride apart from the last frame to the first. The
  default cycles are closed at build time (:func:`motions.ops.make_loop`, contact-aware:
  the seam residual goes where the affected feet are not planted), so the loop seam is
  within the clip's own per-frame change; the DeepMimic data's jump at its half cycle
  (up to 28 degrees at an upper arm) is still there.
- **Phase.** One gait phase in [0, 1) drives walk and run together (phase matching):
  phase 0 is the left foot's touch-down in both, so blending them never crosses legs.
- **Root-motion tables.** The ground displacement of each cycle as a function of phase
  (heading frame: x left, z forward), so a character moves over the ground exactly as
  far as its blended animation carries it: the feet do not skate by construction, at
  any speed (the playback rate follows the speed, the displacement follows the
  playback). Jump has the same table over its own time.
- **Contacts.** Per-phase foot-contact tables (ankle low and slow,
  :func:`motions.contacts.detect_contacts`) for the foot-plant controller.
- **Baked bands.** For far characters (no CPU work per frame), blends along the speed
  axis are pre-sampled as one-second cycles for :func:`runtime.baked.bake_clips`;
  a far character plays the band nearest its blend weights with time = phase.

Speed -> weights (:func:`locomotion_weights`): below the walk clip's own speed the walk
fades in as sqrt(v / v_walk) against idle (stride and cadence both shrink, as people's
do), between walk and run speeds the two blend linearly, above the run speed the run
plays faster. Everything per frame is vectorised over characters; the only loops are
over clip layers and joints.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from motions import Clip, detect_contacts, humanoid_map, quat
from motions.ops import ClipBank, yaw_quaternion
from motions.ops import heading as global_heading

#: Layer order in the ClipBank and in weight arrays.
LAYERS = ("idle", "walk", "run", "jump")
IDLE, WALK, RUN, JUMP = range(4)
FEET = ("leftFoot", "rightFoot")
LEGS = (("leftUpperLeg", "leftLowerLeg", "leftFoot"), ("rightUpperLeg", "rightLowerLeg", "rightFoot"))


class AnimationError(ValueError):
    """A clip set cannot drive crowd locomotion (missing clips, no foot contacts...)."""


@dataclass(frozen=True)
class AnimationSettings:
    """How clips are prepared.

    table_samples: phase samples per cycle of the root-motion and contact tables.
    bake_frames: frames per baked one-second locomotion cycle (far characters).
    bake_bands: (walk weight, run weight) of each baked locomotion band; idle gets the
        rest. The defaults cover slow walk .. run.
    contact_speed: m/s, a foot (ankle) slower than this and low is in contact.
    contact_height: metres above its floor level.
    """

    table_samples: int = 96
    bake_frames: int = 48
    bake_bands: tuple = ((0.45, 0.0), (0.75, 0.0), (1.0, 0.0), (0.67, 0.33), (0.33, 0.67), (0.0, 1.0))
    contact_speed: float = 0.35
    contact_height: float = 0.05

    def __post_init__(self):
        if self.table_samples < 8 or self.bake_frames < 4:
            raise AnimationError(f"table_samples {self.table_samples} and bake_frames {self.bake_frames}: "
                                 f"need at least 8 and 4")
        for b in self.bake_bands:
            if len(b) != 2 or min(b) < 0 or sum(b) > 1 + 1e-9 or sum(b) <= 0:
                raise AnimationError(f"bake_bands: each band is (walk, run) weights >= 0 summing to "
                                     f"(0, 1], got {b}")


def _in_place(clip: Clip):
    """(in-place rotations (T, J, 4), root (T, 3) with x = z = 0, ground displacement
    (T, 3) in the clip's mean heading frame from frame 0)."""
    sk = clip.skeleton
    h = np.unwrap(global_heading(clip.rotations[:, 0], sk.rest_rotation[0]))
    mean = float(np.arctan2(np.sin(h).mean(), np.cos(h).mean()))
    back = yaw_quaternion(np.full(clip.frame_count, -mean))
    rot = quat.multiply(back, clip.rotations[:, 0])
    rotations = np.array(clip.rotations)
    rotations[:, 0] = rot
    ground = clip.root_translation * [1.0, 0.0, 1.0]
    disp = quat.rotate(back, ground - ground[0])
    root = np.array(clip.root_translation)
    root[:, [0, 2]] = 0.0
    return rotations, root, disp


def _onset(contact: np.ndarray) -> int:
    """First frame where a cyclic contact column turns on (0 if always or never on)."""
    prev = np.roll(contact, 1)
    on = np.flatnonzero(contact & ~prev)
    return int(on[0]) if len(on) else 0


class LocomotionClips:
    """The clips of one skeleton, prepared for crowd locomotion (see the module doc).

    clips: a mapping with ``idle``, ``walk``, ``run`` and optionally ``jump`` (and
        ``turn``, whose mean yaw rate becomes :attr:`turn_rate`) on one skeleton with a
        humanoid mapping (:func:`motions.humanoid_map`).

    Attributes used per frame: ``bank`` (ClipBank of the in-place idle, walk, run, jump),
    ``cycle`` (2,) seconds of walk and run, ``offset`` (2,) seconds of phase 0 in them,
    ``stride`` (2, 3) metres per cycle, ``speeds`` (2,) m/s (forward), ``disp`` (2, M+1, 3)
    displacement over phase, ``contact`` (2, M+1, 2), ``jump_duration``,
    ``jump_disp`` (Tj, 3), ``jump_contact`` (Tj, 2), ``jump_fps``.
    """

    def __init__(self, clips, settings: AnimationSettings = AnimationSettings(), name: str = ""):
        missing = [k for k in ("idle", "walk", "run") if k not in clips]
        if missing:
            raise AnimationError(f"locomotion clips: missing {missing} (have {sorted(clips)})")
        self.settings = settings
        self.name = name
        walk = clips["walk"]
        sk = walk.skeleton
        for k, c in clips.items():
            if c.skeleton is not sk and c.skeleton.topology_difference(sk) is not None:
                raise AnimationError(f"clip {k!r} animates another skeleton: "
                                     f"{c.skeleton.topology_difference(sk)}")
        self.skeleton = sk
        self.bones = humanoid_map(sk)
        idx = sk.index
        try:
            self.feet = np.array([idx[self.bones[f]] for f in FEET])
            self.legs = np.array([[idx[self.bones[b]] for b in leg] for leg in LEGS])
        except KeyError as exc:
            raise AnimationError(f"skeleton has no humanoid bone {exc} for foot plants") from None
        m = settings.table_samples
        grid = np.linspace(0.0, 1.0, m + 1)
        self.grid = grid
        layers, cycle, offset, stride, disp, contact = [], [], [], [], [], []
        idle = clips["idle"]
        ir, iroot, _ = _in_place(idle)
        iroot = np.array(idle.root_translation)     # idle sways in place: keep its x, z
        layers.append(Clip(sk, idle.fps, ir, iroot, name="idle"))
        for name in ("walk", "run"):
            c = clips[name]
            if c.frame_count < 4:
                raise AnimationError(f"clip {name!r} has {c.frame_count} frames; a cycle needs >= 4")
            rot, root, d = _in_place(c)
            ct = self._contacts(c)
            f0 = _onset(ct[:, 0])
            period = c.duration
            off = f0 / c.fps
            # displacement and contacts at each phase sample
            t = np.mod(off + grid * period, period)
            f = t * c.fps
            i0 = np.minimum(np.floor(f).astype(np.int64), c.frame_count - 2)
            a = (f - i0)[:, None]
            d_t = d[i0] * (1 - a) + d[i0 + 1] * a
            d_t = d_t - d_t[0]
            total = d[-1] - d[0]
            d_t[t < off - 1e-12] += total                 # wrapped past the cycle's end
            d_t[-1] = total
            cycle.append(period)
            offset.append(off)
            stride.append(total)
            disp.append(d_t)
            near = np.clip(np.rint(t * c.fps).astype(np.int64), 0, c.frame_count - 1)
            contact.append(ct[near].astype(np.float64))
            layers.append(Clip(sk, c.fps, rot, root, name=name))
        self.cycle = np.array(cycle)
        self.offset = np.array(offset)
        self.stride = np.array(stride)
        self.speeds = self.stride[:, 2] / self.cycle
        if not (0 < self.speeds[0] < self.speeds[1]):
            raise AnimationError(f"walk ({self.speeds[0]:.2f} m/s) must be slower than run "
                                 f"({self.speeds[1]:.2f} m/s) and both move forward (+Z)")
        self.disp = np.array(disp)
        self.contact = np.array(contact)
        jump = clips.get("jump")
        if jump is not None:
            rot, root, d = _in_place(jump)
            self.jump_disp = d - d[0]
            self.jump_contact = self._contacts(jump).astype(np.float64)
            self.jump_fps = jump.fps
            self.jump_duration = jump.duration
            layers.append(Clip(sk, jump.fps, rot, root, name="jump"))
        else:        # a one-frame idle pose: jumps are then never triggered
            self.jump_disp = np.zeros((1, 3))
            self.jump_contact = np.ones((1, 2))
            self.jump_fps = 30.0
            self.jump_duration = 0.0
            layers.append(Clip(sk, 30.0, ir[:1], iroot[:1], name="jump"))
        self.has_jump = jump is not None
        turn = clips.get("turn")
        self.turn_rate = np.radians(70.0)
        if turn is not None and turn.duration > 0:
            h = np.unwrap(global_heading(turn.rotations[:, 0], sk.rest_rotation[0]))
            self.turn_rate = float(abs(h[-1] - h[0]) / turn.duration) or self.turn_rate
        self.in_place = tuple(layers)
        self.bank = ClipBank(layers)
        self.idle_duration = layers[0].duration

    def _contacts(self, clip: Clip) -> np.ndarray:
        s = self.settings
        feet = [self.skeleton.names[j] for j in self.feet]
        return detect_contacts(clip, feet[0], feet[1], speed_threshold=s.contact_speed,
                               height_threshold=s.contact_height)

    def __repr__(self) -> str:
        return (f"LocomotionClips({self.name or 'clips'}: walk {self.speeds[0]:.2f} m/s, run "
                f"{self.speeds[1]:.2f} m/s, {self.skeleton.joint_count} joints)")

    # -- per frame ------------------------------------------------------------------------

    def layer_times(self, phase, idle_time, jump_time) -> np.ndarray:
        """(n, 4) clip times of the idle, walk, run and jump layers."""
        phase = np.asarray(phase, np.float64)
        out = np.empty((len(phase), 4))
        out[:, IDLE] = np.mod(idle_time, max(self.idle_duration, 1e-9))
        out[:, WALK:RUN + 1] = np.mod(self.offset + phase[:, None] * self.cycle, self.cycle)
        out[:, JUMP] = np.clip(jump_time, 0.0, max(self.jump_duration - 1e-6, 0.0))
        return out

    def sample(self, phase, idle_time, jump_time, weights, out=None):
        """Blended in-place poses: rotations (n, J, 4) and root translations (n, 3)
        float32 for n characters (weights (n, 4) over :data:`LAYERS`)."""
        n = len(phase)
        times = self.layer_times(phase, idle_time, jump_time)
        clip = np.broadcast_to(np.arange(4), (n, 4))
        return self.bank.sample(clip, times, weights, loop=True, out=out)

    def contacts(self, phase, jump_time, weights) -> np.ndarray:
        """(n, 2) blended foot-contact values in [0, 1] (left, right)."""
        phase = np.asarray(phase, np.float64)
        m = self.settings.table_samples
        f = np.mod(phase, 1.0) * m
        i = np.minimum(f.astype(np.int64), m - 1)
        near = np.where(f - i > 0.5, i + 1, i)
        c = weights[:, IDLE, None] * 1.0
        c = c + weights[:, WALK, None] * self.contact[0, near] + weights[:, RUN, None] * self.contact[1, near]
        jf = np.clip(np.rint(np.asarray(jump_time) * self.jump_fps).astype(np.int64), 0,
                     len(self.jump_contact) - 1)
        return c + weights[:, JUMP, None] * self.jump_contact[jf]

    # -- baked bands for far characters -------------------------------------------------

    @property
    def band_weights(self) -> np.ndarray:
        """(B, 4) layer weights of the baked locomotion bands."""
        b = np.asarray(self.settings.bake_bands, np.float64)
        w = np.zeros((len(b), 4))
        w[:, WALK], w[:, RUN] = b[:, 0], b[:, 1]
        w[:, IDLE] = 1.0 - b.sum(axis=1)
        return w

    def baked_clips(self) -> list[Clip]:
        """Clips for :func:`runtime.baked.bake_clips` (in place, loop): ``idle``, one
        one-second cycle per band (``band0``...; time = phase) and ``jump``. Use
        :func:`far_clip` for the clip index of each far character."""
        sk = self.skeleton
        f = self.settings.bake_frames
        phase = np.arange(f + 1) / f
        out = [self.in_place[IDLE]]
        for k, w in enumerate(self.band_weights):
            rot, root = self.sample(phase, np.zeros(f + 1), np.zeros(f + 1), np.tile(w, (f + 1, 1)))
            rot = np.array(rot, np.float64)
            rot[-1] = rot[0]
            out.append(Clip(sk, float(f), quat.normalize(rot), np.array(root, np.float64), name=f"band{k}"))
        out.append(self.in_place[JUMP])
        return out


def locomotion_weights(speed, walk_speed, run_speed) -> np.ndarray:
    """(N, 3) idle, walk and run weights for ground speeds (N,) m/s (per-character clip
    speeds broadcast): walk = sqrt(v / v_walk) against idle below the walk speed, linear
    walk -> run between the two speeds, run above."""
    v = np.maximum(np.asarray(speed, np.float64), 0.0)
    vw = np.asarray(walk_speed, np.float64)
    vr = np.asarray(run_speed, np.float64)
    low = v < vw
    walk_low = np.sqrt(np.clip(v / vw, 0.0, 1.0))
    a = np.clip((v - vw) / (vr - vw), 0.0, 1.0)
    out = np.empty(v.shape + (3,))
    out[..., 0] = np.where(low, 1.0 - walk_low, 0.0)
    out[..., 1] = np.where(low, walk_low, 1.0 - a)
    out[..., 2] = np.where(low, 0.0, a)
    return out


def far_clip(weights: np.ndarray, band_weights: np.ndarray, jumping: np.ndarray | None = None,
             idle_below: float = 0.2) -> np.ndarray:
    """(N,) baked clip index of :meth:`LocomotionClips.baked_clips` for far characters:
    0 idle (walk weight under ``idle_below``), 1 + the nearest band, or the last (jump)."""
    w = np.asarray(weights, np.float64)[:, :3]
    bw = np.asarray(band_weights, np.float64)[:, :3]
    # |w - b|^2 = |w|^2 - 2 w.b + |b|^2: the nearest band by one small matrix product
    # (a sum over a length-3 axis of an (N, B, 3) array costs ten times as much in numpy)
    d = (bw * bw).sum(axis=1) - 2.0 * (w @ bw.T)
    idx = 1 + np.argmin(d, axis=1)
    idx = np.where(w[:, 1] + w[:, 2] < idle_below, 0, idx)
    if jumping is not None:
        idx = np.where(jumping, len(bw) + 1, idx)
    return idx
