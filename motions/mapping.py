"""Map any humanoid skeleton's joints onto the VRM 1.0 humanoid bone names.

:func:`humanoid_map` returns ``{vrm_bone: joint_name}`` for the bones it can identify
(see :data:`motions.humanoid.VRM_BONES`), and raises :class:`MappingError` listing the
VRM required bones it could not find. It works in three layers:

1. **Names.** Each joint name is split into a side and a body part, after dropping a
   namespace (``mixamorig:``, ``Armature|``) or, when that is needed to recognise it,
   a leading token (``mixamorig_``, ``Bip01 ``, ``Character1_``). Sides:
   ``Left``/``Right`` before or after (``LeftArm``, ``HandLeft``, ``right_hip``),
   ``.L``/``_r``/`` L`` suffixes and prefixes (MakeHuman ``thigh.L``), a capital ``L``/``R``
   before a capitalised part (CMU ``LHipJoint``), a lower-case ``l``/``r`` glued to a
   known part (CMU ASF ``lfemur``, but not ``lowerback``). Parts come from the
   vocabularies of CMU (MotionBuilder, 3ds Max and ASF names), Mixamo, MakeHuman,
   DeepMimic, Kinect, 3ds Max Biped, Unreal and VRM itself; trailing digits are
   dropped (``upperarm01`` and ``upperarm02`` are both upper arm: the one nearer the
   root wins, the other is a twist bone and stays unmapped).
2. **Structure.** The hips are the named hips (``Hips``, ``hip``, ``pelvis``,
   ``root``) with at least three limbs, else the joint nearest the root with three
   limbs. Of the limbs below the hips, the one holding the head (by name, else the
   one reaching highest) is the spine; the others are legs (by name, else the two
   reaching lowest). Arms are the two side branches off the spine chain (by name,
   else the two reaching farthest to either side); the joint they hang from ends the
   spine chain, which maps by position along it: one joint is ``spine``; two are
   ``spine``, ``chest``; three or more are ``spine``, ``chest`` (the one nearest 47 %
   of the way up, as in the canonical skeleton), ``upperChest`` (the last). What
   continues above is ``neck`` (the first joint) and ``head``.
   Ambiguous names resolve by structure: a ``Shoulder`` is the clavicle when an upper
   arm (``Arm``, ``UpperArm``, ``humerus``) lies below it (Mixamo, CMU MotionBuilder),
   and the upper arm when it has a ``Collar``/``clavicle`` above it or no upper arm below
   it (CMU 3ds Max, DeepMimic); a side ``Hip`` is the upper leg unless a thigh
   (``UpLeg``, ``thigh``, ``femur``) lies below it; ``HipJoint`` and a side ``pelvis``
   are the short hip-helper bones and stay unmapped; of ``wrist`` and ``hand`` the one
   nearer the root is the hand. Fingers, twist and roll bones are not mapped; toes are
   mapped only when one toe joint (not five) hangs from the foot.
3. **Geometry** when names say nothing (glTF files with ``node11``): within a limb's
   chain, upper/lower/end are the three joints whose two segments are the straightest
   pair with the expected length ratio (upper arm : forearm 1.2, thigh : shin 1.0),
   the hand not past the first joint where fingers branch. Left and right come from
   the rest pose: forward is the direction the toes point from the feet (the project's
   +Z when there are no toes), the character's left is ``up x forward`` (+X for a
   character facing +Z). Rest positions are taken +Y up.

A user override (a dict or a JSON file ``{vrm_bone: joint_name or null}``) is applied
last and takes precedence; unknown bone or joint names raise :class:`MappingError`.
Every mapping is checked: required bones present, no joint used twice, each mapped
bone a descendant of the joint of its nearest mapped VRM parent.
"""

from __future__ import annotations

import difflib
import json
import os
import re
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from .humanoid import CANONICAL_BONES, REQUIRED_BONES, VRM_BONES
from .skeleton import Skeleton

__all__ = ["MappingError", "VRM_PARENT", "humanoid_map", "mapping_report", "read_override",
           "validate_map"]


class MappingError(ValueError):
    """A skeleton cannot be mapped onto the VRM humanoid, or a given mapping is invalid."""


def _vrm_parents() -> dict[str, str | None]:
    parent: dict[str, str | None] = {b: p for b, p in CANONICAL_BONES}
    parent.update({"jaw": "head", "leftEye": "head", "rightEye": "head"})
    for b in VRM_BONES:
        if b in parent:
            continue
        side = "left" if b.startswith("left") else "right"
        for finger, segs in (("Thumb", ("Metacarpal", "Proximal", "Distal")),
                             ("Index", ("Proximal", "Intermediate", "Distal")),
                             ("Middle", ("Proximal", "Intermediate", "Distal")),
                             ("Ring", ("Proximal", "Intermediate", "Distal")),
                             ("Little", ("Proximal", "Intermediate", "Distal"))):
            for k, seg in enumerate(segs):
                if b == f"{side}{finger}{seg}":
                    parent[b] = f"{side}Hand" if k == 0 else f"{side}{finger}{segs[k - 1]}"
    return parent


#: Each VRM bone's parent bone in the VRM humanoid (None for hips).
VRM_PARENT: dict[str, str | None] = _vrm_parents()

# --------------------------------------------------------------------------- names

#: Normalised part word (lower case, letters and digits, trailing digits dropped) -> part.
_PART_WORDS: dict[str, str] = {}
for _part, _words in {
    "hips": ("hips", "hip", "pelvis", "root", "spinebase", "hipcenter"),
    "spine": ("spine", "lowerback", "upperback", "back", "chest", "upperchest", "thorax", "torso",
              "abdomen", "waist", "spinemid", "spineshoulder"),
    "neck": ("neck", "lowerneck", "upperneck"),
    "head": ("head",),
    "clavicle": ("clavicle", "collar", "collarbone"),
    "shoulder": ("shoulder",),
    "upperarm": ("upperarm", "arm", "humerus", "uparm"),
    "lowerarm": ("forearm", "lowerarm", "elbow", "radius", "ulna", "lowarm"),
    "hand": ("hand", "wrist"),
    "hiphelper": ("hipjoint",),
    "upperleg": ("upleg", "upperleg", "thigh", "femur"),
    "lowerleg": ("leg", "lowerleg", "knee", "shin", "calf", "tibia", "lowleg"),
    "foot": ("foot", "ankle"),
    "toes": ("toe", "toes", "toebase", "ball"),
    "eye": ("eye",),
    "jaw": ("jaw",),
    "finger": ("thumb", "index", "middle", "ring", "pinky", "little", "finger", "fingers",
               "fingerbase", "handthumb", "handindex", "handmiddle", "handring", "handpinky",
               "metacarpal", "handtip", "handend"),
}.items():
    for _w in _words:
        _PART_WORDS[_w] = _part

_SEP = r"[\s_.\-]"
_SIDE_RULES: tuple[tuple[re.Pattern, int, int, bool], ...] = (
    # (pattern, side group, rest group, rest must be a known part)
    (re.compile(rf"^(left|right){_SEP}*(.+)$", re.IGNORECASE), 1, 2, False),
    (re.compile(rf"^(.+?){_SEP}*(left|right)$", re.IGNORECASE), 2, 1, False),
    (re.compile(rf"^(.+?){_SEP}+([lr])$", re.IGNORECASE), 2, 1, False),
    (re.compile(rf"^([lr]){_SEP}+(.+)$", re.IGNORECASE), 1, 2, False),
    (re.compile(r"^([LR])([A-Z].*)$"), 1, 2, True),
    (re.compile(r"^(.*[a-z0-9])([LR])$"), 2, 1, True),
    (re.compile(r"^([lr])([a-z].*)$"), 1, 2, True),
)
_END_WORDS = ("end", "top", "nub", "tip", "site")


def _norm(s: str) -> str:
    return re.sub(r"\d+$", "", re.sub(r"[^a-z0-9]", "", s.lower()))


def _split_side(s: str) -> tuple[str | None, str]:
    for pattern, gs, gr, need_known in _SIDE_RULES:
        m = pattern.match(s)
        if not m:
            continue
        rest = m.group(gr)
        if need_known and _norm(rest) not in _PART_WORDS:
            continue
        side = "left" if m.group(gs)[0].lower() == "l" else "right"
        return side, rest
    return None, s


def parse_name(name: str) -> tuple[str | None, str, str | None]:
    """(side, normalised base word, part or None) of a joint name."""
    s = re.split(r"[:|]", name)[-1].strip()
    tries = [s]
    m = re.match(r"^[^\s_]+[\s_]+(.+)$", s)
    if m:
        tries.append(m.group(1))
    first = None
    for t in tries:
        side, rest = _split_side(t)
        base = _norm(rest)
        part = _PART_WORDS.get(base)
        if first is None:
            first = (side, base, part)
        if part is not None:
            return side, base, part
    return first


# --------------------------------------------------------------------------- structure


class _Rig:
    """Derived structure of one skeleton, for the mapping rules."""

    def __init__(self, skeleton: Skeleton):
        self.s = skeleton
        self.names = skeleton.names
        self.parents = skeleton.parents
        self.children = skeleton.children
        self.pos = np.asarray(skeleton.rest_positions)
        j = len(self.names)
        self.depth = np.zeros(j, dtype=int)
        for i in range(j):
            if self.parents[i] >= 0:
                self.depth[i] = self.depth[self.parents[i]] + 1
        self.sub: list[list[int]] = [[i] for i in range(j)]
        for i in range(j - 1, -1, -1):
            p = self.parents[i]
            if p >= 0:
                self.sub[p].extend(self.sub[i])
        self.labels = [parse_name(n) for n in self.names]
        scale = float(np.ptp(self.pos, axis=0).max()) if j > 1 else 1.0
        self.scale = scale if scale > 0 else 1.0
        # reach: longest path length (sum of bone lengths) from each joint to a leaf
        self.reach = np.zeros(j)
        for i in range(j - 1, -1, -1):
            p = self.parents[i]
            if p >= 0:
                d = self.reach[i] + float(np.linalg.norm(self.pos[i] - self.pos[p]))
                self.reach[p] = max(self.reach[p], d)

    def part(self, i: int) -> str | None:
        return self.labels[i][2]

    def side(self, i: int) -> str | None:
        return self.labels[i][0]

    def is_ancestor(self, a: int, b: int) -> bool:
        """a is b or above it."""
        while b >= 0:
            if b == a:
                return True
            b = int(self.parents[b])
        return False

    def branches(self, j: int) -> list[int]:
        """Children of j that start a limb (two joints or more)."""
        return [c for c in self.children[j] if len(self.sub[c]) >= 2]

    def topmost(self, joints, part: str, below: int | None = None, side: str | None = None) -> list[int]:
        """Joints labelled ``part`` in ``joints`` (below ``below``, of ``side`` or unsided)
        that have no other such joint above them."""
        hits = [i for i in joints if self.part(i) == part
                and (below is None or (i != below and self.is_ancestor(below, i)))
                and (side is None or self.side(i) in (side, None))]
        return [i for i in hits if not any(h != i and self.is_ancestor(h, i) for h in hits)]

    def main_chain(self, start: int, toward=None, upward: bool = False) -> list[int]:
        """From ``start`` down the child with the longest reach (``upward``: whose subtree
        reaches highest; or the one holding ``toward``) to a leaf."""
        chain = [start]
        j = start
        while self.children[j]:
            kids = self.children[j]
            nxt = None
            if toward is not None:
                nxt = next((c for c in kids if self.is_ancestor(c, toward)), None)
            if nxt is None and upward:
                nxt = max(kids, key=lambda c: (float(self.pos[self.sub[c], 1].max()), -c))
            if nxt is None:
                nxt = max(kids, key=lambda c: (self.reach[c] + np.linalg.norm(self.pos[c] - self.pos[j]),
                                                -c))
            chain.append(nxt)
            j = nxt
        return chain

    def fail(self, what: str) -> MappingError:
        root = self.names[0]
        return MappingError(f"skeleton with {len(self.names)} joints (root {root!r}): {what}")


def _first(xs):
    return xs[0] if xs else None


def _find_hips(r: _Rig) -> int:
    named = []
    for i in range(len(r.names)):
        side, base, part = r.labels[i]
        if part == "hips" and side is None and len(r.branches(i)) >= 3:
            rank = 1 if base == "root" else 0
            named.append((rank, int(r.depth[i]), i))
    if named:
        return min(named)[2]
    for i in range(len(r.names)):
        if len(r.branches(i)) >= 3:
            return i
    raise r.fail("no joint has three limbs (two legs and a spine) branching from it, so the hips "
                 "cannot be found")


_LEG_PARTS = {"upperleg", "lowerleg", "foot", "toes", "hiphelper"}
_UPPER_PARTS = {"head", "neck", "clavicle", "shoulder", "upperarm", "lowerarm", "hand", "finger", "eye",
                "jaw"}


def _limb_triple(r: _Rig, chain: list[int], ratio: float) -> tuple[int, int, int] | None:
    """Indices into ``chain`` of the upper, middle and end joint of a limb."""
    n = len(chain)
    limit = n
    for k, j in enumerate(chain):
        if len(r.branches(j)) >= 2 or len(r.children[j]) >= 3:
            limit = k + 1  # the hand or foot is at most the first branching joint
            break
    p = r.pos[chain]
    total = max(float(np.linalg.norm(p[-1] - p[0])), 1e-9)
    best, best_score = None, np.inf
    for i in range(limit):
        for j in range(i + 1, limit):
            a_vec = p[j] - p[i]
            a = float(np.linalg.norm(a_vec))
            if a < 1e-6 * r.scale:
                continue
            for k in range(j + 1, limit):
                b_vec = p[k] - p[j]
                b = float(np.linalg.norm(b_vec))
                if b < 1e-6 * r.scale:
                    continue
                bend = float(np.arccos(np.clip(a_vec @ b_vec / (a * b), -1.0, 1.0)))
                score = abs(np.log(a / b / ratio)) + 0.5 * bend - 0.5 * (a + b) / total
                if score < best_score:
                    best, best_score = (i, j, k), score
    return best


def _side_of(r: _Rig, joints, hips: int, left_axis: np.ndarray) -> tuple[str | None, str | None]:
    """(side by names, side by geometry) of a limb."""
    votes = [r.side(i) for i in joints if r.part(i) not in (None, "finger") and r.side(i)]
    by_name = None
    if votes:
        nl, nr = votes.count("left"), votes.count("right")
        by_name = "left" if nl > nr else "right" if nr > nl else None
    x = float((r.pos[joints].mean(axis=0) - r.pos[hips]) @ left_axis)
    by_geo = "left" if x > 0 else "right" if x < 0 else None
    return by_name, by_geo


def _assign_sides(r: _Rig, limbs: list[list[int]], roots: list[int], hips: int,
                  left_axis: np.ndarray, what: str) -> dict[str, int]:
    """{'left': limb root, 'right': limb root} for two limbs."""
    if len(roots) != 2:
        raise r.fail(f"expected two {what}s below the hips, found {len(roots)}")
    sides = [_side_of(r, limb, hips, left_axis) for limb in limbs]
    named = [s[0] for s in sides]
    if named[0] and named[1] and named[0] != named[1]:
        return {named[0]: roots[0], named[1]: roots[1]}
    if named[0] and not named[1]:
        return {named[0]: roots[0], ("right" if named[0] == "left" else "left"): roots[1]}
    if named[1] and not named[0]:
        return {named[1]: roots[1], ("right" if named[1] == "left" else "left"): roots[0]}
    x = [float((r.pos[limb].mean(axis=0) - r.pos[hips]) @ left_axis) for limb in limbs]
    if x[0] == x[1]:
        raise r.fail(f"cannot tell the left {what} from the right one: both lie at the same side "
                     f"distance in the rest pose")
    return {"left": roots[0], "right": roots[1]} if x[0] > x[1] else {"left": roots[1], "right": roots[0]}


def _leg_bones(r: _Rig, start: int, side: str | None):
    """(upper, lower, foot, toes) joints of the leg branch at ``start`` (None where
    not found): by names of ``side`` (or unsided), else by the limb's geometry."""
    sub = r.sub[start]
    upper = _first(r.topmost(sub, "upperleg", side=side))
    if upper is None:
        upper = _first([i for i in r.topmost(sub, "hips", side=side)
                        if r.side(i) is not None and r.labels[i][1] == "hip"])
    lower = _first(r.topmost(sub, "lowerleg", below=upper, side=side)) if upper is not None else None
    foot = _first(r.topmost(sub, "foot", below=lower, side=side)) if lower is not None else None
    toes = None
    if foot is not None:
        t = r.topmost(sub, "toes", below=foot, side=side)
        if not t:  # Kinect: Ankle -> Foot, the second "foot" is the toes
            t = [c for c in r.children[foot] if r.part(c) == "foot"]
        toes = t[0] if len(t) == 1 else None
        return upper, lower, foot, toes
    chain = r.main_chain(start)
    tri = _limb_triple(r, chain, 1.0)
    if tri is None:
        return None, None, None, None
    upper, lower, foot = (chain[k] for k in tri)
    nxt = tri[2] + 1
    toes = chain[nxt] if nxt < len(chain) and not _is_end(r, chain[nxt]) else None
    return upper, lower, foot, toes


def _map_leg(r: _Rig, start: int, side: str, out: dict[str, int]) -> None:
    upper, lower, foot, toes = _leg_bones(r, start, side)
    if foot is None:
        raise r.fail(f"cannot find the {side} leg's hip, knee and ankle below {r.names[start]!r}")
    out[f"{side}UpperLeg"] = upper
    out[f"{side}LowerLeg"] = lower
    out[f"{side}Foot"] = foot
    if toes is not None:
        out[f"{side}Toes"] = toes


def _is_end(r: _Rig, j: int) -> bool:
    base = r.labels[j][1]
    return not r.children[j] and any(w in base for w in _END_WORDS) and r.part(j) is None


def _map_arm(r: _Rig, start: int, side: str, out: dict[str, int]) -> None:
    sub = r.sub[start]
    cap = side
    clav = _first(r.topmost(sub, "clavicle", side=side))
    upper = _first(r.topmost(sub, "upperarm", side=side, below=clav))
    shoulder = _first(r.topmost(sub, "shoulder", side=side))
    if clav is None and shoulder is not None and upper is not None and r.is_ancestor(shoulder, upper) \
            and shoulder != upper:
        clav = shoulder
    if upper is None and shoulder is not None and shoulder != clav:
        upper = shoulder
    lower = _first(r.topmost(sub, "lowerarm", below=upper, side=side)) if upper is not None else None
    hand = _first(r.topmost(sub, "hand", below=lower, side=side)) if lower is not None else None
    if hand is None:  # names do not say: the limb's geometry does
        chain = r.main_chain(start)
        if clav is not None and clav in chain:
            chain = chain[chain.index(clav) + 1:]
        tri = _limb_triple(r, chain, 1.2)
        if tri is None:
            raise r.fail(f"cannot find the {side} arm's shoulder, elbow and wrist below {r.names[start]!r}")
        upper, lower, hand = (chain[k] for k in tri)
        if clav is None and tri[0] > 0:
            clav = chain[tri[0] - 1]
    if clav is not None:
        out[f"{cap}Shoulder"] = clav
    out[f"{cap}UpperArm"] = upper
    out[f"{cap}LowerArm"] = lower
    out[f"{cap}Hand"] = hand


def _automatic(skeleton: Skeleton, notes: list[str]) -> dict[str, int]:
    """The automatic mapping (VRM bone -> joint index); what could not be found is
    left out and explained in ``notes``."""
    names = skeleton.names
    if REQUIRED_BONES <= set(names):  # already canonical (our own auto-rigger's output)
        return {b: skeleton.index[b] for b in VRM_BONES if b in skeleton.index}
    r = _Rig(skeleton)
    out: dict[str, int] = {}
    try:
        hips = _find_hips(r)
    except MappingError as exc:
        notes.append(str(exc))
        return out
    out["hips"] = hips
    up = np.array([0.0, 1.0, 0.0])
    limbs = r.branches(hips)
    ext_up = [float(r.pos[r.sub[c], 1].max() - r.pos[hips, 1]) for c in limbs]
    ext_down = [float(r.pos[hips, 1] - r.pos[r.sub[c], 1].min()) for c in limbs]
    has_head = [any(r.part(i) == "head" for i in r.sub[c]) for c in limbs]
    has_upper = [sum(r.part(i) in _UPPER_PARTS for i in r.sub[c]) for c in limbs]
    has_leg = [sum(r.part(i) in _LEG_PARTS or (r.labels[i][1] == "hip" and r.side(i) is not None)
                   for i in r.sub[c]) for c in limbs]
    if any(has_head):
        spine_root = limbs[has_head.index(True)]
    elif max(has_upper) > 0:
        spine_root = limbs[int(np.argmax(has_upper))]
    else:
        spine_root = limbs[int(np.argmax(ext_up))]
    rest = [c for c in limbs if c != spine_root]
    named_legs = [c for c in rest if has_leg[limbs.index(c)] > 0]
    if len(named_legs) >= 2:
        legs = sorted(named_legs, key=lambda c: -has_leg[limbs.index(c)])[:2]
    else:
        legs = sorted(rest, key=lambda c: -ext_down[limbs.index(c)])[:2]
    legs = sorted(legs)

    # Forward: where the toes point from the feet; the character's left is up x forward.
    fwd = np.zeros(3)
    for c in legs:
        _, _, foot, toes = _leg_bones(r, c, _side_of(r, r.sub[c], hips, np.array([1.0, 0, 0]))[0])
        if foot is not None:
            tip = toes if toes is not None else _first(list(r.children[foot]))
            if tip is not None:
                v = r.pos[tip] - r.pos[foot]
                fwd += v - (v @ up) * up
    n = float(np.linalg.norm(fwd))
    forward = fwd / n if n > 1e-6 * r.scale else np.array([0.0, 0.0, 1.0])
    left_axis = np.cross(up, forward)
    left_axis /= np.linalg.norm(left_axis)

    try:
        for side, c in _assign_sides(r, [r.sub[c] for c in legs], legs, hips, left_axis, "leg").items():
            _map_leg(r, c, side, out)
    except MappingError as exc:
        notes.append(str(exc))
    try:
        _map_upper_body(r, hips, spine_root, left_axis, out)
    except MappingError as exc:
        notes.append(str(exc))
    return out


def _map_upper_body(r: _Rig, hips: int, spine_root: int, left_axis: np.ndarray, out: dict[str, int]) -> None:
    """Spine chain, neck, head, eyes, jaw and both arms."""
    head_named = r.topmost(r.sub[spine_root], "head")
    chain = r.main_chain(spine_root, toward=_first(head_named), upward=True)
    if head_named and head_named[0] in chain:
        chain = chain[:chain.index(head_named[0]) + 1]
    on_chain = set(chain)
    cands = [c for j in chain[:-1] for c in r.children[j] if c not in on_chain and len(r.sub[c]) >= 2]
    arm_votes = {s: [sum(1 for i in r.sub[c] if r.side(i) == s and r.part(i) in
                         ("clavicle", "shoulder", "upperarm", "lowerarm", "hand")) for c in cands]
                 for s in ("left", "right")}
    arms: dict[str, int] = {}
    for s in ("left", "right"):
        if cands and max(arm_votes[s]) > 0:
            arms[s] = cands[int(np.argmax(arm_votes[s]))]
    if len(arms) < 2 or arms.get("left") == arms.get("right"):
        geo = [c for c in cands if len(r.sub[c]) >= 3]
        if len(geo) < 2:
            raise r.fail(f"found {len(geo)} arm-like side branches off the spine chain "
                         f"{[r.names[j] for j in chain]}, expected two")
        lat = [float(np.max((r.pos[r.sub[c]] - r.pos[hips]) @ left_axis)) for c in geo]
        lat_r = [float(np.max(-(r.pos[r.sub[c]] - r.pos[hips]) @ left_axis)) for c in geo]
        arms.setdefault("left", geo[int(np.argmax(lat))])
        if "right" not in arms:
            order = np.argsort(lat_r)[::-1]
            arms["right"] = next(geo[k] for k in order if geo[k] != arms["left"])
    attach = max(chain.index(int(r.parents[arms[s]])) for s in ("left", "right"))
    spine = chain[:attach + 1]
    neck_chain = chain[attach + 1:]
    if not spine:
        raise r.fail("the arms hang from the hips: no spine joint between them")
    out["spine"] = spine[0]
    if len(spine) == 2:
        out["chest"] = spine[1]
    elif len(spine) >= 3:
        out["upperChest"] = spine[-1]
        along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(r.pos[spine], axis=0), axis=1))])
        frac = along / along[-1] if along[-1] > 0 else np.linspace(0, 1, len(spine))
        mid = 1 + int(np.argmin(np.abs(frac[1:-1] - 0.47)))
        out["chest"] = spine[mid]
    for s, c in arms.items():
        _map_arm(r, c, s, out)
    head = _first([j for j in neck_chain if r.part(j) == "head"])
    if head is None:
        nc = [j for j in neck_chain if not _is_end(r, j)]
        head = nc[-1] if nc else None
    if head is None:
        raise r.fail(f"nothing above the shoulders (joint {r.names[chain[attach]]!r}) to be the head")
    out["head"] = head
    before = neck_chain[:neck_chain.index(head)]
    neck = _first([j for j in before if r.part(j) == "neck"])
    if neck is None:
        neck = _first(before)
    if neck is not None:
        out["neck"] = neck
    for s in ("left", "right"):
        eye = _first(r.topmost([i for i in r.sub[head] if r.side(i) == s], "eye"))
        if eye is not None:
            out[f"{s}Eye"] = eye
    jaw = _first(r.topmost([i for i in r.sub[head] if r.side(i) is None], "jaw"))
    if jaw is not None:
        out["jaw"] = jaw


# --------------------------------------------------------------------------- public


def read_override(override, skeleton: Skeleton | None = None) -> dict[str, str | None]:
    """A user's mapping ``{vrm_bone: joint_name or None}`` from a dict or a JSON file;
    checks the bone names (and, given ``skeleton``, the joint names)."""
    src = "override"
    if isinstance(override, (str, os.PathLike)):
        path = Path(os.fspath(override))
        src = str(path)
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise MappingError(f"{src}: not JSON: {exc.msg} at line {exc.lineno} column {exc.colno}") \
                from None
    else:
        data = override
    if not isinstance(data, Mapping):
        raise MappingError(f"{src}: expected an object {{vrm_bone: joint_name}}, got {type(data).__name__}")
    out: dict[str, str | None] = {}
    unknown_bones = [b for b in data if b not in VRM_PARENT]
    if unknown_bones:
        hints = [f"{b!r} (did you mean {difflib.get_close_matches(b, VRM_BONES, 1)[0]!r}?)"
                 if difflib.get_close_matches(b, VRM_BONES, 1) else repr(b) for b in unknown_bones]
        raise MappingError(f"{src}: {len(unknown_bones)} unknown VRM bone names: {', '.join(hints)}")
    for b, j in data.items():
        if j is not None and not isinstance(j, str):
            raise MappingError(f"{src}: bone {b!r} maps to {j!r}; expected a joint name or null")
        out[b] = j or None
    if skeleton is not None:
        missing = [j for j in out.values() if j is not None and j not in skeleton.index]
        if missing:
            hints = []
            for j in missing:
                close = difflib.get_close_matches(j, skeleton.names, 1)
                hints.append(f"{j!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
            raise MappingError(f"{src}: {len(missing)} joint names are not in the skeleton "
                               f"(root {skeleton.names[0]!r}, {len(skeleton)} joints): {', '.join(hints)}")
    return out


def validate_map(skeleton: Skeleton, mapping: Mapping[str, str], source: str = "mapping") -> None:
    """Raise :class:`MappingError` unless ``mapping`` covers the required bones, uses
    each joint once, and follows the skeleton's hierarchy."""
    unknown = [b for b in mapping if b not in VRM_PARENT]
    if unknown:
        raise MappingError(f"{source}: unknown VRM bones {unknown}")
    bad = [j for j in mapping.values() if j not in skeleton.index]
    if bad:
        raise MappingError(f"{source}: joints not in the skeleton: {bad}")
    missing = sorted(REQUIRED_BONES - set(mapping), key=VRM_BONES.index)
    if missing:
        raise MappingError(f"{source}: {len(missing)} required VRM bones are not mapped: "
                           f"{', '.join(missing)} (map them with an override {{vrm_bone: joint}})")
    used: dict[str, str] = {}
    for b, j in mapping.items():
        if j in used:
            raise MappingError(f"{source}: joint {j!r} is mapped to both {used[j]!r} and {b!r}")
        used[j] = b
    parents = skeleton.parents

    def above(a: int, b: int) -> bool:
        while b >= 0:
            if a == b:
                return True
            b = int(parents[b])
        return False

    for b, j in mapping.items():
        p = VRM_PARENT[b]
        while p is not None and p not in mapping:
            p = VRM_PARENT[p]
        if p is None:
            continue
        if not above(skeleton.index[mapping[p]], skeleton.index[j]) or mapping[p] == j:
            raise MappingError(f"{source}: {b!r} -> {j!r} is not below {p!r} -> {mapping[p]!r} in the "
                               f"skeleton; the mapping does not follow the hierarchy")


def humanoid_map(skeleton: Skeleton, override=None) -> dict[str, str]:
    """``{vrm_bone: joint_name}`` for ``skeleton`` (see the module docstring).

    override: a dict or a JSON file path ``{vrm_bone: joint_name or null}`` applied
    after the automatic mapping (null unmaps a bone). Raises :class:`MappingError`
    listing the required VRM bones that are missing, or naming what is inconsistent.
    """
    if not isinstance(skeleton, Skeleton):
        raise TypeError(f"humanoid_map: expected a motions.Skeleton, got {type(skeleton).__name__}")
    user = read_override(override, skeleton) if override is not None else {}
    notes: list[str] = []
    auto = {b: skeleton.names[j] for b, j in _automatic(skeleton, notes).items()}
    for b, j in user.items():
        if j is None:
            auto.pop(b, None)
            continue
        for other in [o for o, oj in auto.items() if oj == j and o != b]:
            del auto[other]
        auto[b] = j
    ordered = {b: auto[b] for b in VRM_BONES if b in auto}
    what = f"skeleton with {len(skeleton)} joints (root {skeleton.names[0]!r})"
    try:
        validate_map(skeleton, ordered, what + (" with the override" if user else ""))
    except MappingError as exc:
        if notes:
            raise MappingError(f"{exc}; the automatic mapping found: {'; '.join(notes)}") from None
        raise
    return ordered


def mapping_report(skeleton: Skeleton, mapping: Mapping[str, str]) -> str:
    """A human-readable table of a mapping and of the joints it leaves unmapped."""
    lines = [f"{'VRM bone':<24} joint"]
    for b in VRM_BONES:
        if b in mapping:
            lines.append(f"{b:<24} {mapping[b]}")
    missing = [b for b in VRM_BONES if b not in mapping]
    used = set(mapping.values())
    unmapped = [n for n in skeleton.names if n not in used]
    lines.append(f"unmapped VRM bones ({len(missing)}): {', '.join(missing) or '-'}")
    lines.append(f"unmapped joints ({len(unmapped)}): {', '.join(unmapped) or '-'}")
    return "\n".join(lines)
