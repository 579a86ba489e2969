"""VRM export: an avatar as a ``.vrm`` file for VRM applications (VRM 1.0, or 0.x
for the applications that read only that).

A VRM 1.0 file is a GLB with the ``VRMC_vrm`` extension: model information and usage
licence (``meta``) and which node is which humanoid bone (``humanoid``). Its rest pose
must be the *VRM T-pose* (the specification's tpose.md): standing straight facing +Z,
symmetric about X = 0, the soles on Y = 0, the feet parallel to Z with the toes to +Z,
the arms and hands stretched along +-X parallel to the ground, the shoulders relaxed.
A scanned or rigged avatar stands in its own pose (arms hanging in an A-pose, feet
turned out a little), so :func:`vrm_tpose` re-poses it first:

- each upper arm, then forearm, then hand is turned (shortest arc, about its joint)
  until it points along +X (left) or -X (right): the hand's direction is from the
  wrist to the centre of the vertices the hand bone mostly moves;
- each foot is turned about the vertical through the ankle until its toes point +Z;
- the legs, torso, shoulders and head keep their pose;
- the mesh follows by its own skinning weights (linear blend), and is bound again in
  the new pose (identity rest rotations, ``inverse_bind = inv(rest_global)``), then
  moved so that the lowest vertex is on Y = 0 and the hips are over X = Z = 0.

Linear blending is what DCC tools' "apply pose as rest pose" does, and it shows where
arms hung close to the body: raised from 50 degrees below horizontal (MakeHuman's
A-pose) the mesh's volume grows 0.5 %; from the 62-65 degrees of the project's
scanned and parametric people, 5.8-6.7 %: the armpit's skin is shared by arm and
torso in the rig's weights and stretches with the arm. (Bone heat by the distance to
the bones' axes gave 1.3 % and 6.9-8.5 %, the chest's sides following the arm; see
``capture.rigging.weights.WeightSettings.radius_share``.) A re-posing that keeps
surfaces rigid (as-rigid-as-possible) would do better still. The re-posing report
gives the figure for every file.

Vertex colours (a capture's) are baked into a base-colour texture
(:mod:`avatars.texture`): the MToon and Standard shaders of Unity-based VRM
applications do not read vertex colours, and UniVRM drops them.

VRM 0.x (``version="0.0"``): the ``VRM`` extension (meta with 0.x's fewer licence
fields, humanoid bones as an array, the first-person bone, no blend shapes or spring
bones, the glTF material kept), and the T-posed model turned to face -Z, as 0.x
stores it; VRM 1.0 turned models round to face +Z.

Animations are left out (VRM keeps motion in a separate format, VRMC_vrm_animation);
the avatar's provenance stays in the file's extras as in any of our GLBs. The usage
licence defaults to the VRM Public License's most restrictive settings (only the
author may use it as an avatar, personal non-profit use, no redistribution, no
modification): a scan of a real person should be shared only when they agree.

Written here because no maintained Python library writes VRM (UniVRM is C#/Unity,
three-vrm JavaScript); the document is built with pygltflib like every other GLB.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from motions import Skeleton, humanoid_map
from motions.atomic import write_bytes
from motions.ik import rotation_between
from motions.quat import multiply, rotate, to_matrix

from .avatar import Avatar
from .measurements import area_and_volume
from .simplify import SimplifyReport
from .skinning import blend_transforms
from .texture import BakeReport, BakeSettings

#: The bake :func:`to_vrm_bytes` does by default.
DEFAULT_BAKE = BakeSettings()

#: The licence document VRM 1.0 requires in ``meta.licenseUrl``.
LICENSE_URL = "https://vrm.dev/licenses/1.0/"
SPEC_VERSION = "1.0"
EXTENSION = "VRMC_vrm"

#: Humanoid bones VRM 1.0 requires.
REQUIRED_BONES = ("hips", "spine", "head", "leftUpperLeg", "leftLowerLeg", "leftFoot", "rightUpperLeg",
                  "rightLowerLeg", "rightFoot", "leftUpperArm", "leftLowerArm", "leftHand",
                  "rightUpperArm", "rightLowerArm", "rightHand")
#: Humanoid bones VRM 0.x requires (its neck and chest too).
VRM0_REQUIRED_BONES = REQUIRED_BONES + ("neck", "chest")
#: The VRM humanoid bones our canonical skeleton can have (VRM names, VRM's order).
HUMANOID_BONES = ("hips", "spine", "chest", "upperChest", "neck", "head", "leftUpperLeg",
                  "leftLowerLeg", "leftFoot", "leftToes", "rightUpperLeg", "rightLowerLeg", "rightFoot",
                  "rightToes", "leftShoulder", "leftUpperArm", "leftLowerArm", "leftHand",
                  "rightShoulder", "rightUpperArm", "rightLowerArm", "rightHand")

_ENUMS = {
    "avatar_permission": ("onlyAuthor", "onlySeparatelyLicensedPerson", "everyone"),
    "commercial_usage": ("personalNonProfit", "personalProfit", "corporation"),
    "credit_notation": ("required", "unnecessary"),
    "modification": ("prohibited", "allowModification", "allowModificationRedistribution"),
}


class VrmError(ValueError):
    """The avatar cannot be written as VRM (missing humanoid bones, bad meta)."""


@dataclass(frozen=True)
class VrmMeta:
    """``VRMC_vrm.meta``: the model's name, authors and usage licence (VRM Public
    License 1.0 settings; the defaults are its most restrictive)."""

    name: str
    authors: tuple[str, ...] = ("rapid-avatar",)
    version: str | None = None
    copyright_information: str | None = None
    contact_information: str | None = None
    avatar_permission: str = "onlyAuthor"
    commercial_usage: str = "personalNonProfit"
    credit_notation: str = "required"
    modification: str = "prohibited"
    allow_redistribution: bool = False
    allow_excessively_violent_usage: bool = False
    allow_excessively_sexual_usage: bool = False
    allow_political_or_religious_usage: bool = False
    allow_antisocial_or_hate_usage: bool = False
    other_license_url: str | None = None

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name.strip():
            raise VrmError("meta.name: the model needs a name")
        authors = (self.authors,) if isinstance(self.authors, str) else tuple(self.authors)
        if not authors or not all(isinstance(a, str) and a.strip() for a in authors):
            raise VrmError("meta.authors: at least one non-empty author name")
        object.__setattr__(self, "authors", authors)
        for key, allowed in _ENUMS.items():
            if getattr(self, key) not in allowed:
                raise VrmError(f"meta.{key}: {getattr(self, key)!r} is not one of {', '.join(allowed)}")

    def to_json(self) -> dict:
        """The ``meta`` object, VRM's camelCase keys, unset optional fields left out."""
        out = {"name": self.name, "authors": list(self.authors), "licenseUrl": LICENSE_URL}
        for key, value in self.__dict__.items():
            if key in ("name", "authors") or value is None:
                continue
            parts = key.split("_")
            out[parts[0] + "".join(p.capitalize() for p in parts[1:])] = value
        return out


@dataclass(frozen=True)
class TPoseReport:
    """What :func:`vrm_tpose` did: the turn of each re-posed bone (degrees), the shift
    that grounded and centred the model (metres), the mesh's volume change (fraction),
    and ``rotations``: (J, 4) each joint's world rotation from the old rest pose to the
    T-pose (x, y, z, w), so that global rotations ``conjugate(rotations)`` on the new
    skeleton give the old pose back."""

    turns_deg: dict = field(default_factory=dict)
    shift_m: tuple = (0.0, 0.0, 0.0)
    volume_change: float = 0.0
    rotations: tuple = ()


def _bones(skeleton: Skeleton) -> dict[str, int]:
    """{VRM bone: joint index} of the humanoid bones ``skeleton`` has."""
    from motions.mapping import MappingError

    try:
        mapping = humanoid_map(skeleton)
    except MappingError as exc:
        raise VrmError(f"not a humanoid VRM can describe: {exc}") from None
    joints = {b: skeleton.index[mapping[b]] for b in HUMANOID_BONES if b in mapping}
    missing = [b for b in REQUIRED_BONES if b not in joints]
    if missing:
        raise VrmError(f"the skeleton has no {', '.join(missing)}: VRM needs every one of "
                       f"{', '.join(REQUIRED_BONES)}")
    return joints


def _hand_tip(avatar: Avatar, hand: int, wrist: np.ndarray) -> np.ndarray | None:
    """The centre of the vertices the hand bone mostly moves, or None."""
    m = avatar.mesh
    share = np.where(m.joints == hand, m.weights, 0.0).sum(axis=1)
    mostly = share > 0.5
    if mostly.sum() < 3:
        return None
    tip = m.vertices[mostly].astype(np.float64).mean(axis=0)
    return tip if np.linalg.norm(tip - wrist) > 1e-4 else None


def vrm_tpose(avatar: Avatar) -> tuple[Avatar, TPoseReport]:
    """``avatar`` re-posed into the VRM T-pose and bound in it (see the module doc).
    Bones that are not VRM humanoid bones (fingers, twist bones of an imported rig)
    keep their pose relative to their parents. The mesh is re-posed by linear blending,
    as VRM viewers will skin it (dual quaternions grew the T-pose's volume more: +0.47
    against +0.25 % on MakeHuman, +2.9 against +2.2 % on the parametric human)."""
    skel = avatar.skeleton
    bones = _bones(skel)
    rest = skel.rest_positions.astype(np.float64)
    parents = skel.parents
    j_count = skel.joint_count
    # Per re-posed joint: the direction of its part now and the direction it must take.
    targets: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for side, sign in (("left", 1.0), ("right", -1.0)):
        along = np.array([sign, 0.0, 0.0])
        ua, la, hand = (bones[f"{side}{b}"] for b in ("UpperArm", "LowerArm", "Hand"))
        targets[ua] = (rest[la] - rest[ua], along)
        targets[la] = (rest[hand] - rest[la], along)
        tip = _hand_tip(avatar, hand, rest[hand])
        if tip is not None:
            targets[hand] = (tip - rest[hand], along)
        foot = bones[f"{side}Foot"]
        toes = bones.get(f"{side}Toes")
        if toes is not None:
            d = rest[toes] - rest[foot]
            targets[foot] = (d * [1.0, 0.0, 1.0], np.array([0.0, 0.0, 1.0]))
    delta = np.tile([0.0, 0.0, 0.0, 1.0], (j_count, 1))   # world rotation of each joint's part
    posed = rest.copy()
    turns = {}
    for j in range(j_count):
        p = parents[j]
        if p >= 0:
            delta[j] = delta[p]
            posed[j] = posed[p] + rotate(delta[p], rest[j] - rest[p])
        if j in targets:
            d, t = targets[j]
            now = rotate(delta[j], d)
            if np.linalg.norm(now) > 1e-9:
                extra = rotation_between(now, t)
                half = np.arccos(np.clip(abs(extra[3]), 0.0, 1.0))
                turns[skel.names[j]] = round(float(np.degrees(2 * half)), 3)
                delta[j] = multiply(extra, delta[j])
    # Skinning matrices: about each joint's rest position, by its rotation, to its posed one.
    m = np.tile(np.eye(4), (j_count, 1, 1))
    r = to_matrix(delta)
    m[:, :3, :3] = r
    m[:, :3, 3] = posed - np.einsum("jab,jb->ja", r, rest)
    mesh = avatar.mesh
    blend = blend_transforms(mesh.joints, mesh.weights, m)
    v = np.einsum("vij,vj->vi", blend[:, :3, :3], mesh.vertices.astype(np.float64)) + blend[:, :3, 3]
    n = np.einsum("vij,vj->vi", blend[:, :3, :3], mesh.vertex_normals.astype(np.float64))
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    hips = posed[bones["hips"]]
    shift = np.array([-hips[0], -v[:, 1].min(), -hips[2]])
    v += shift
    posed += shift
    new_skel = Skeleton.from_positions(skel.names, skel.parents, posed)
    new_mesh = replace(mesh, vertices=v.astype(np.float32), inverse_bind=np.linalg.inv(new_skel.rest_global),
                       normals=n.astype(np.float32))
    vol0 = area_and_volume(mesh.vertices, mesh.faces)[1]
    vol1 = area_and_volume(new_mesh.vertices, new_mesh.faces)[1]
    report = TPoseReport(turns, tuple(float(x) for x in shift), float(vol1 / vol0 - 1.0) if vol0 else 0.0,
                         tuple(tuple(float(x) for x in q) for q in delta))
    return Avatar(new_mesh, new_skel, dict(avatar.meta)), report


def tpose_deviations(avatar: Avatar) -> dict[str, float]:
    """How far ``avatar``'s rest pose is from the VRM T-pose: per arm segment and foot
    the angle (degrees) from its axis; the lowest vertex's height and the hips' offset
    from X = Z = 0 (metres)."""
    bones = _bones(avatar.skeleton)
    pos = avatar.skeleton.rest_positions.astype(np.float64)

    def angle(d, t):
        d = np.asarray(d, np.float64)
        return float(np.degrees(np.arccos(np.clip(d @ t / max(np.linalg.norm(d), 1e-12), -1, 1))))

    out = {}
    for side, sign in (("left", 1.0), ("right", -1.0)):
        along = np.array([sign, 0.0, 0.0])
        ua, la, hand = (bones[f"{side}{b}"] for b in ("UpperArm", "LowerArm", "Hand"))
        out[f"{side}UpperArm"] = angle(pos[la] - pos[ua], along)
        out[f"{side}LowerArm"] = angle(pos[hand] - pos[la], along)
        tip = _hand_tip(avatar, hand, pos[hand])
        if tip is not None:
            out[f"{side}Hand"] = angle(tip - pos[hand], along)
        toes = bones.get(f"{side}Toes")
        if toes is not None:
            toe_line = (pos[toes] - pos[bones[f"{side}Foot"]]) * [1.0, 0.0, 1.0]
            out[f"{side}Foot"] = angle(toe_line, np.array([0.0, 0.0, 1.0]))
    out["ground_m"] = float(avatar.mesh.vertices[:, 1].min())
    hips = pos[bones["hips"]]
    out["hips_offset_m"] = float(np.hypot(hips[0], hips[2]))
    return out


#: VRM 0.x names of the licence settings (its meta has fewer of them than VRM 1.0's).
_VRM0_USER = {"onlyAuthor": "OnlyAuthor", "onlySeparatelyLicensedPerson": "ExplicitlyLicensedPerson",
              "everyone": "Everyone"}
VRM0_EXTENSION = "VRM"


def _vrm0_meta(meta: VrmMeta) -> dict:
    """``VRM.meta`` (VRM 0.x) of ``meta``: the same permissions where 0.x has them;
    redistribution prohibited unless allowed, the VRM Public License as the licence."""
    def allow(flag: bool) -> str:
        return "Allow" if flag else "Disallow"

    out = {"title": meta.name, "author": ", ".join(meta.authors),
           "allowedUserName": _VRM0_USER[meta.avatar_permission],
           "violentUssageName": allow(meta.allow_excessively_violent_usage),
           "sexualUssageName": allow(meta.allow_excessively_sexual_usage),
           "commercialUssageName": allow(meta.commercial_usage != "personalNonProfit"),
           "licenseName": "Other" if meta.allow_redistribution else "Redistribution_Prohibited",
           "otherLicenseUrl": meta.other_license_url or LICENSE_URL}
    if meta.version is not None:
        out["version"] = meta.version
    if meta.contact_information is not None:
        out["contactInformation"] = meta.contact_information
    return out


def vrm0_extension(avatar: Avatar, meta: VrmMeta) -> dict:
    """The ``VRM`` object (VRM 0.x) for ``avatar`` facing -Z (:func:`facing_minus_z`) as
    :mod:`avatars.gltf` writes it: meta, humanoid bones (an array, with Unity's default
    muscle settings), the first-person bone (the head, eyes 6 cm above its joint), no
    blend shapes or spring bones, and the glTF material kept (``VRM_USE_GLTFSHADER``)."""
    bones = _bones(avatar.skeleton)
    missing = [b for b in VRM0_REQUIRED_BONES if b not in bones]
    if missing:
        raise VrmError(f"VRM 0.x needs the humanoid bones {', '.join(missing)}")
    return {
        "exporterVersion": "rapid-avatar", "specVersion": "0.0", "meta": _vrm0_meta(meta),
        "humanoid": {
            "humanBones": [{"bone": b, "node": int(j), "useDefaultValues": True} for b, j in bones.items()],
            "armStretch": 0.05, "legStretch": 0.05, "upperArmTwist": 0.5, "lowerArmTwist": 0.5,
            "upperLegTwist": 0.5, "lowerLegTwist": 0.5, "feetSpacing": 0.0, "hasTranslationDoF": False},
        "firstPerson": {
            "firstPersonBone": int(bones["head"]), "firstPersonBoneOffset": {"x": 0.0, "y": 0.06, "z": 0.0},
            "meshAnnotations": [{"mesh": 0, "firstPersonFlag": "Auto"}]},
        "blendShapeMaster": {"blendShapeGroups": []},
        "secondaryAnimation": {"boneGroups": [], "colliderGroups": []},
        "materialProperties": [{"name": "skin", "shader": "VRM_USE_GLTFSHADER",
                                # Unity's queues: geometry 2000, alpha-tested 2450.
                                "renderQueue": 2000 if avatar.mesh.alpha_cutoff is None else 2450,
                                "floatProperties": {}, "vectorProperties": {}, "textureProperties": {},
                                "keywordMap": {}, "tagMap": {}}],
    }


def facing_minus_z(avatar: Avatar) -> Avatar:
    """A T-posed avatar (identity rest rotations) turned 180 degrees about +Y: VRM 0.x
    models face -Z (VRM 1.0 turned them round). The character's left arm then lies along
    -X; bones keep their names."""
    if not np.allclose(avatar.skeleton.rest_rotation, [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise VrmError("facing -Z: the avatar must be bound in the T-pose with identity rest rotations "
                       "(vrm_tpose)")
    flip = np.array([-1.0, 1.0, -1.0])
    skel = avatar.skeleton
    new_skel = Skeleton.from_positions(skel.names, skel.parents, skel.rest_positions * flip)
    m = avatar.mesh
    mesh = replace(m, vertices=(m.vertices * flip).astype(np.float32),
                   inverse_bind=np.linalg.inv(new_skel.rest_global),
                   normals=(m.vertex_normals * flip).astype(np.float32))
    return Avatar(mesh, new_skel, dict(avatar.meta))


def vrm_extension(avatar: Avatar, meta: VrmMeta) -> dict:
    """The ``VRMC_vrm`` object for ``avatar`` as :mod:`avatars.gltf` writes it (node i
    is joint i)."""
    bones = _bones(avatar.skeleton)
    return {"specVersion": SPEC_VERSION, "meta": meta.to_json(),
            "humanoid": {"humanBones": {b: {"node": int(j)} for b, j in bones.items()}}}


@dataclass(frozen=True)
class VrmReport:
    """What writing a VRM did: ``tpose`` the re-posing (:class:`TPoseReport`, None when
    the avatar was already in the T-pose) and ``texture`` the bake of the vertex
    colours (:class:`avatars.texture.BakeReport`, None when there was nothing to bake
    or baking was turned off) and ``simplify`` the decimation
    (:class:`avatars.simplify.SimplifyReport`, None when not asked for)."""

    tpose: TPoseReport | None = None
    texture: BakeReport | None = None
    simplify: SimplifyReport | None = None


VERSIONS = ("1.0", "0.0")


def to_vrm_bytes(avatar: Avatar, meta: VrmMeta | None = None, *, tpose: bool = True, texture=DEFAULT_BAKE,
                 faces: int | None = None, version: str = "1.0", thumbnail=None) -> tuple[bytes, VrmReport]:
    """The ``.vrm`` file of ``avatar`` and what was done to write it.

    tpose: re-pose into the VRM T-pose first (:func:`vrm_tpose`); with False the avatar
        must already stand in it.
    texture: how to bake vertex colours into a base-colour texture
        (:class:`avatars.texture.BakeSettings`), or None to keep them as vertex colours.
        VRM applications built on Unity ignore vertex colours (their MToon and Standard
        shaders do not read them, UniVRM drops them), so a capture would show white
        there; a mesh that already has a texture (or other maps on its texture
        coordinates), or no colours, is written as it is.
    faces: simplify the mesh to about this many triangles first
        (:func:`avatars.simplify.simplify_avatar`, after the re-posing); the texture then
        shows the colours of the full mesh, not those the simplified one keeps. VRM
        applications favour light avatars (tens of thousands of triangles); a capture
        has hundreds of thousands.
    version: "1.0" (``VRMC_vrm``, facing +Z) or "0.0" (the ``VRM`` extension of VRM 0.x,
        facing -Z, :func:`vrm0_extension`) for applications that read only the older
        version.
    thumbnail: (H, W, 3 or 4) uint8 sRGB image VRM applications show in their model
        lists (``meta.thumbnailImage``; 0.x ``meta.texture``), e.g. a portrait
        (:func:`runtime.preview.render_portrait`); square, 1024 recommended.
    ``meta`` defaults to the avatar's display name or subject."""
    from . import gltf
    from .simplify import simplify_avatar
    from .texture import bake_avatar

    if not isinstance(avatar, Avatar):
        raise TypeError(f"avatar: expected an avatars.Avatar, got {type(avatar).__name__}")
    if version not in VERSIONS:
        raise VrmError(f"version: expected one of {', '.join(VERSIONS)}, got {version!r}")
    if meta is None:
        meta = VrmMeta(name=str(avatar.meta.get("display_name") or avatar.meta.get("subject") or "avatar"))
    posed = baked = simplified = None
    if tpose:
        avatar, posed = vrm_tpose(avatar)
    full = avatar
    if faces is not None:
        avatar, simplified = simplify_avatar(avatar, faces)
    if texture is not None and full.mesh.colors is not None and avatar.mesh.texture is None \
            and not avatar.mesh.maps.images:
        avatar, baked = bake_avatar(avatar, texture, source=None if avatar is full else full)
    if version == "0.0":
        avatar = facing_minus_z(avatar)
        extension = {VRM0_EXTENSION: vrm0_extension(avatar, meta)}
    else:
        extension = {EXTENSION: vrm_extension(avatar, meta)}
    images = ()
    if thumbnail is not None:
        # The thumbnail's image and texture follow the material's (avatars.gltf).
        index = gltf.material_image_count(avatar.mesh)
        images = (thumbnail,)
        if version == "0.0":
            extension[VRM0_EXTENSION]["meta"]["texture"] = index
        else:
            extension[EXTENSION]["meta"]["thumbnailImage"] = index
    data = gltf.to_glb_bytes(avatar, (), extensions=extension, images=images)
    return data, VrmReport(posed, baked, simplified)


def write_vrm(path, avatar: Avatar, meta: VrmMeta | None = None, *, tpose: bool = True, texture=DEFAULT_BAKE,
              faces: int | None = None, version: str = "1.0", thumbnail=None) -> tuple[Path, VrmReport]:
    """Write ``avatar`` as a VRM 1.0 file (in one rename: never half-written); returns
    the path and the :class:`VrmReport` (:func:`to_vrm_bytes`)."""
    path = Path(path)
    data, report = to_vrm_bytes(avatar, meta, tpose=tpose, texture=texture, faces=faces, version=version,
                                thumbnail=thumbnail)
    write_bytes(path, data)
    return path, report


__all__ = ["DEFAULT_BAKE", "EXTENSION", "HUMANOID_BONES", "LICENSE_URL", "REQUIRED_BONES", "TPoseReport",
           "VERSIONS", "VRM0_EXTENSION", "VRM0_REQUIRED_BONES", "VrmError", "VrmMeta", "VrmReport",
           "facing_minus_z", "tpose_deviations", "to_vrm_bytes", "vrm0_extension", "vrm_extension",
           "vrm_tpose", "write_vrm"]
