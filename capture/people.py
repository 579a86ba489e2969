"""Virtual people who come back: a small cast of parametric humans whose bodies,
clothes and hair change from one visit to the next, so that daily (or monthly)
captures of the same person give a timeline with real differences.

A :class:`VirtualPerson` is a base :class:`capture.subjects.HumanShape` plus what
changes per visit:

- ``growth``: metres of height gained per visit (a child; 0 for adults),
- ``girth_change``: relative change per visit of the soft-tissue girths (chest, waist,
  hips, thighs, upper arms) - weight gained (> 0) or lost (< 0),
- ``shirts``, ``trousers``, ``hair``: colours worn / dyed, taken in turn per visit.

``person.shape(visit)`` is the exact body of that visit (the ground truth a test
compares a reconstruction with); ``person.subject(visit)`` is the posable
:class:`~capture.subjects.Subject`. On the command line a person is named ``NAME`` (visit
0) or ``NAME@VISIT`` (``avatar capture --simulate ada@2``).
"""
from __future__ import annotations

import re
from dataclasses import dataclass, replace

from .subjects import HumanShape, MeshingSettings, Subject, SubjectError, parametric_human

#: The girths that follow body weight (bone-dominated ones - neck, wrist, calf, forearm -
#: change much less and are left as they are).
SOFT_GIRTHS = ("chest_girth", "waist_girth", "hip_girth", "thigh_girth", "upper_arm_girth")

_RGB = tuple[int, int, int]


@dataclass(frozen=True)
class VirtualPerson:
    """A parametric human who changes between visits (see the module doc).

    name: a subject id (``[a-z0-9][a-z0-9_-]*``). base: the body at visit 0.
    growth: metres of height per visit. girth_change: relative change of
    :data:`SOFT_GIRTHS` per visit (0.02 = 2 % more each visit, compounded).
    shirts, trousers, hair: sRGB colours, visit ``k`` wears entry ``k % len``.
    """

    name: str
    base: HumanShape
    growth: float = 0.0
    girth_change: float = 0.0
    shirts: tuple[_RGB, ...] = ()
    trousers: tuple[_RGB, ...] = ()
    hair: tuple[_RGB, ...] = ()
    description: str = ""

    def shape(self, visit: int = 0) -> HumanShape:
        """The body and clothes of visit ``visit`` (0, 1, 2, ...)."""
        if not isinstance(visit, int) or isinstance(visit, bool) or visit < 0:
            raise SubjectError(f"person {self.name!r}: visit must be an integer >= 0, got {visit!r}")
        resolved = self.base.resolved()
        height = self.base.height + self.growth * visit
        scale = height / self.base.height
        factor = (1.0 + self.girth_change) ** visit
        changes: dict = {"height": height}
        # Lengths and girths given explicitly in the base grow with the height; defaults
        # (None) already follow the height.
        for key in ("shoulder_width", "arm_length", "leg_length", "hip_width", "neck_girth",
                    "calf_girth", "forearm_girth", "wrist_girth"):
            if getattr(self.base, key) is not None:
                changes[key] = getattr(self.base, key) * scale
        for key in SOFT_GIRTHS:
            changes[key] = resolved[key] * scale * factor
        for key, options in (("shirt", self.shirts), ("trousers", self.trousers), ("hair", self.hair)):
            if options:
                changes[key] = tuple(int(c) for c in options[visit % len(options)])
        shape = replace(self.base, **changes)
        shape.resolved()  # plausibility checks with the visit's numbers
        return shape

    def subject(self, visit: int = 0, meshing: MeshingSettings | None = None) -> Subject:
        """The posable subject of visit ``visit``, named ``NAME@VISIT``."""
        return parametric_human(self.shape(visit), meshing or MeshingSettings(), name=f"{self.name}@{visit}")

    def to_json(self) -> dict:
        return {"name": self.name, "description": self.description, "growth_m_per_visit": self.growth,
                "girth_change_per_visit": self.girth_change, "base": self.base.to_json()}


#: The built-in cast (``avatar capture --simulate ada@1``): different builds, skin, colours
#: and changes, so a crowd and the timelines of the demo tell them apart.
CAST: dict[str, VirtualPerson] = {p.name: p for p in (
    VirtualPerson(
        "ada", HumanShape(height=1.64, shoulder_width=0.33, hip_girth=1.00, chest_girth=0.92,
                          waist_girth=0.74, skin=(232, 190, 160), stripes=0.0),
        girth_change=0.015, shirts=((196, 48, 52), (36, 150, 150), (222, 186, 52)),
        trousers=((40, 44, 80),), hair=((96, 58, 30), (150, 64, 34)),
        description="adult woman, gaining a little weight; changes shirt, dyes her hair on visit 1"),
    VirtualPerson(
        "ben", HumanShape(height=1.86, chest_girth=1.10, waist_girth=1.02, hip_girth=1.06,
                          thigh_girth=0.62, upper_arm_girth=0.34, skin=(150, 104, 76),
                          short_sleeves=False, stripes=0.08),
        girth_change=-0.03, shirts=((60, 120, 70), (90, 90, 96), (30, 50, 110)),
        trousers=((70, 60, 50), (40, 40, 44)), hair=((24, 20, 18),),
        description="tall heavy-set man on a diet: girths 3 % smaller each visit"),
    VirtualPerson(
        "cleo", HumanShape(height=1.30, skin=(204, 150, 110), stripes=0.05),
        growth=0.006, shirts=((240, 140, 40), (150, 70, 170), (70, 170, 220)),
        trousers=((60, 90, 150),), hair=((40, 28, 20),),
        description="child growing 6 mm per (monthly) visit"),
    VirtualPerson(
        "dev", HumanShape(height=1.75, skin=(180, 128, 92), stripes=0.0),
        girth_change=0.01, shirts=((230, 230, 225), (200, 60, 120)),
        trousers=((30, 30, 34), (110, 90, 60)), hair=((30, 24, 20), (120, 116, 110)),
        description="average man; his hair turns grey on visit 1"),
)}

_SPEC = re.compile(r"^(?P<name>[a-z0-9][a-z0-9_-]*)(@(?P<visit>\d+))?$")


def parse_person(spec: str) -> tuple[VirtualPerson, int] | None:
    """``"ada"`` -> (ada, 0), ``"ada@2"`` -> (ada, 2); None when ``spec`` names no
    person of :data:`CAST` (a SubjectError when the name matches but the visit is bad)."""
    m = _SPEC.match(spec)
    if m is None or m["name"] not in CAST:
        return None
    return CAST[m["name"]], int(m["visit"] or 0)


def person_subject(spec: str, meshing: MeshingSettings | None = None) -> Subject:
    """The subject named ``NAME`` or ``NAME@VISIT`` (see :data:`CAST`)."""
    found = parse_person(spec)
    if found is None:
        raise SubjectError(f"person {spec!r}: expected NAME or NAME@VISIT with NAME one of "
                           f"{', '.join(CAST)}")
    person, visit = found
    return person.subject(visit, meshing)
