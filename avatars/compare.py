"""Where a body changed between two captures: the signed distance of one capture's
surface from the other's, per vertex and per body region, in millimetres.

Two captures of a person never stand alike: the arms hang a little differently, the
person stands a step further left. :func:`compare_shapes` therefore

1. puts both in the same pose, the VRM T-pose, each by its own rig
   (:func:`avatars.vrm.vrm_tpose`: arms out, feet flat, hips over the origin, lowest
   point on the floor), the second first turned about the vertical so that its hips'
   left-right axis (between the upper legs' joints) lies along the first's;
2. aligns the second onto the first by a rigid point-to-plane ICP over the parts a
   change in weight barely moves (head and neck, forearms and hands, shins and feet),
   so that a waist that grew is measured as grown rather than averaged away by the fit
   (the worst tenth of the pairs is left out of each step: a hand or a foot set
   differently);
3. measures, for each vertex of the second, its signed distance from the first's
   surface: to the closest point on its triangles (Open3D's ``RaycastingScene``),
   positive where the second lies outside the first (it grew there), negative where it
   lies inside (by the closest triangle's normal).

A child grows: between two visits the bones are longer, and a plain comparison shows
that as misfit along the limbs. With ``proportions=True`` the first capture is first
given the second's bone lengths (and bone directions): each bone's segment of its
T-posed surface is stretched along the bone to the second's length and set on the
second's joints, blended by its own skinning weights, so that what is left to measure
is girth. Either way :attr:`ShapeComparison.bones` lists each bone's length in both
captures and the height of each (T-pose, floor to crown).

Per region (head, torso, upper arms, forearms and hands, thighs, lower legs and feet;
each vertex by the joint that weighs most on it) the report gives the area-weighted
mean and the 5th and 95th percentiles. :func:`heat_colors` turns the distances into
vertex colours (blue: less, white: the same, red: more), which
``runtime.preview.render_comparison`` draws.

Written here rather than taken from a library: the T-pose, the region split and the
choice of fitting regions are this project's; the fit's nearest-neighbour queries are
scipy's :class:`~scipy.spatial.cKDTree`, the closest points Open3D's.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree

from .avatar import Avatar
from .measurements import humanoid_joints, vrm_joints

#: Body regions by the VRM bones whose joints weigh most on a vertex.
REGIONS: dict[str, tuple[str, ...]] = {
    "head": ("head", "neck", "jaw", "leftEye", "rightEye"),
    "torso": ("hips", "spine", "chest", "upperChest", "leftShoulder", "rightShoulder"),
    "upper arms": ("leftUpperArm", "rightUpperArm"),
    "forearms and hands": ("leftLowerArm", "rightLowerArm", "leftHand", "rightHand"),
    "thighs": ("leftUpperLeg", "rightUpperLeg"),
    "lower legs and feet": ("leftLowerLeg", "rightLowerLeg", "leftFoot", "rightFoot", "leftToes",
                            "rightToes"),
}
#: The regions the rigid fit uses: those a change of weight barely moves.
FIT_REGIONS = ("head", "forearms and hands", "lower legs and feet")
#: Each bone's next joint along its chain: the bone's length is the distance between them.
BONE_CHILD: dict[str, tuple[str, ...]] = {
    "hips": ("spine",), "spine": ("chest",), "chest": ("upperChest", "neck"), "upperChest": ("neck",),
    "neck": ("head",),
    **{f"{side}{a}": (f"{side}{b}",) for side in ("left", "right") for a, b in (
        ("Shoulder", "UpperArm"), ("UpperArm", "LowerArm"), ("LowerArm", "Hand"),
        ("UpperLeg", "LowerLeg"), ("LowerLeg", "Foot"), ("Foot", "Toes"))},
}


class CompareError(ValueError):
    """Two avatars cannot be compared (not humanoid, no surface)."""


@dataclass(frozen=True, eq=False)
class ShapeComparison:
    """The result of :func:`compare_shapes`.

    distance: (V,) metres, signed, of each vertex of ``after`` from ``before``'s surface.
    region: (V,) region name of each vertex of ``after``.
    regions: {region: {"area_share", "mean_mm", "p05_mm", "p95_mm"}}, area-weighted.
    mean_mm: the area-weighted mean distance over the whole surface.
    fit_rms_mm: the rigid fit's residual (root mean square over the fitting regions).
    before, after: both avatars in the T-pose, ``after`` aligned onto ``before``
        (``before`` with ``after``'s bone lengths when ``proportions``).
    bones: {VRM bone: {"before_mm", "after_mm", "change_mm", "change_pct"}}: each bone's
        length (to the next joint of its chain, :data:`BONE_CHILD`) in both captures.
    height_mm: (before, after) floor to crown in the T-pose.
    proportions: whether ``before`` was given ``after``'s bone lengths first.
    """

    distance: np.ndarray
    region: np.ndarray
    regions: dict
    mean_mm: float
    fit_rms_mm: float
    before: Avatar
    after: Avatar
    bones: dict
    height_mm: tuple
    proportions: bool = False

    def to_json(self) -> dict:
        return {"regions": self.regions, "fit_rms_mm": self.fit_rms_mm, "mean_mm": self.mean_mm,
                "bones": self.bones, "height_mm": list(self.height_mm), "proportions": self.proportions}


def _vertex_areas(avatar: Avatar) -> np.ndarray:
    v = avatar.mesh.vertices.astype(np.float64)
    f = avatar.mesh.faces.astype(np.int64)
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    out = np.zeros(len(v))
    np.add.at(out, f.ravel(), np.repeat(area / 3.0, 3))
    return out


def vertex_regions(avatar: Avatar) -> np.ndarray:
    """(V,) region name (:data:`REGIONS`) of each vertex, by its heaviest joint; joints
    that are no VRM bone (fingers, twist bones) count for their nearest mapped ancestor."""
    bones = humanoid_joints(avatar)
    if bones is None:
        raise CompareError("the avatar's skeleton is not humanoid: its regions are unknown")
    skel = avatar.skeleton
    region_of_joint = np.full(skel.joint_count, "", dtype=object)
    for region, names in REGIONS.items():
        for name in names:
            if name in bones:
                region_of_joint[bones[name]] = region
    for j in range(skel.joint_count):                  # parents come first
        if not region_of_joint[j] and skel.parents[j] >= 0:
            region_of_joint[j] = region_of_joint[skel.parents[j]]
    region_of_joint[region_of_joint == ""] = "torso"
    mesh = avatar.mesh
    heaviest = mesh.joints[np.arange(mesh.vertex_count), np.argmax(mesh.weights, axis=1)].astype(np.int64)
    return region_of_joint[heaviest]


def signed_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                    return_faces: bool = False):
    """Signed distance (N,) metres of points from a triangle mesh: to the closest point
    on it, negative on the inner side of the closest triangle (Open3D's closest points);
    with ``return_faces`` also (N,) the index of that triangle."""
    try:
        import open3d as o3d
    except ImportError:                                 # pragma: no cover - a dependency
        raise CompareError("comparing shapes needs open3d (pip install open3d-cpu)") from None
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)),
                        o3d.core.Tensor(faces.astype(np.uint32)))
    ans = scene.compute_closest_points(o3d.core.Tensor(points.astype(np.float32)))
    closest = ans["points"].numpy().astype(np.float64)
    prim = ans["primitive_ids"].numpy().astype(np.int64)
    tri = vertices[faces[prim]]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    off = points - closest
    d = np.linalg.norm(off, axis=1) * np.where(np.einsum("ij,ij->i", off, normal) < 0, -1.0, 1.0)
    return (d, prim) if return_faces else d


def _fit(moving: np.ndarray, target_tree: cKDTree, target_v: np.ndarray, target_n: np.ndarray,
         iterations: int, trim: float) -> tuple[np.ndarray, float]:
    """Rigid 4x4 transform taking ``moving`` (N, 3) onto the target surface (point-to-plane
    ICP, linearised rotation, the worst ``trim`` of the pairs left out of each step) and
    the final RMS residual, metres."""
    m = np.eye(4)
    p = moving.copy()
    rms = np.inf
    for _ in range(iterations):
        _, j = target_tree.query(p, workers=-1)
        q, n = target_v[j], target_n[j]
        r = np.einsum("ij,ij->i", p - q, n)
        keep = np.abs(r) <= np.quantile(np.abs(r), 1.0 - trim)
        a = np.concatenate([np.cross(p[keep], n[keep]), n[keep]], axis=1)      # (K, 6)
        x, *_ = np.linalg.lstsq(a, -r[keep], rcond=None)
        w, t = x[:3], x[3:]
        angle = float(np.linalg.norm(w))
        k = w / angle if angle > 1e-12 else np.zeros(3)
        rot = _rodrigues(k, np.sin(angle), np.cos(angle))
        step = np.eye(4)
        step[:3, :3], step[:3, 3] = rot, t
        m = step @ m
        p = p @ rot.T + t
        rms = float(np.sqrt(np.mean(r[keep] ** 2)))
        if angle < 1e-7 and np.linalg.norm(t) < 1e-7:
            break
    return m, rms


def _heading(avatar: Avatar) -> float:
    """Radians about +Y of the hips' left-right axis (from the right upper leg's joint to
    the left's) from +X."""
    bones = humanoid_joints(avatar)
    if bones is None or "leftUpperLeg" not in bones or "rightUpperLeg" not in bones:
        raise CompareError("the avatar's skeleton is not humanoid (no upper legs): cannot compare")
    p = avatar.skeleton.rest_positions
    d = p[bones["leftUpperLeg"]] - p[bones["rightUpperLeg"]]
    return float(np.arctan2(-d[2], d[0]))


def _turned(avatar: Avatar, angle: float) -> Avatar:
    """``avatar`` turned ``angle`` radians about the vertical through its hips' joint
    (mesh, skeleton and bind together)."""
    if abs(angle) < 1e-9:
        return avatar
    from motions import Skeleton

    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    pivot = avatar.skeleton.rest_positions[0].astype(np.float64) * [1.0, 0.0, 1.0]
    skel = avatar.skeleton
    positions = (skel.rest_positions - pivot) @ rot.T + pivot
    new_skel = Skeleton.from_positions(skel.names, skel.parents, positions)
    v = (avatar.mesh.vertices.astype(np.float64) - pivot) @ rot.T + pivot
    mesh = replace(avatar.mesh, vertices=v.astype(np.float32), normals=None,
                   inverse_bind=np.linalg.inv(new_skel.rest_global).astype(np.float32))
    return Avatar(mesh, new_skel, dict(avatar.meta))


def _chains(a: Avatar, b: Avatar) -> tuple[dict, dict, dict]:
    """The VRM bones of both ({name: joint}) and {bone: its chain's next bone} for the
    bones both have with their next joint."""
    ja, jb = vrm_joints(a), vrm_joints(b)
    if ja is None or jb is None:
        raise CompareError("the avatar's skeleton is not humanoid: its bones are unknown")
    child = {}
    for bone, nexts in BONE_CHILD.items():
        if bone in ja and bone in jb:
            nxt = next((c for c in nexts if c in ja and c in jb), None)
            if nxt is not None:
                child[bone] = nxt
    return ja, jb, child


def _bone_lengths(a: Avatar, b: Avatar) -> dict:
    ja, jb, child = _chains(a, b)
    pa, pb = a.skeleton.rest_positions, b.skeleton.rest_positions
    out = {}
    for bone, nxt in child.items():
        la = float(np.linalg.norm(pa[ja[nxt]] - pa[ja[bone]])) * 1000
        lb = float(np.linalg.norm(pb[jb[nxt]] - pb[jb[bone]])) * 1000
        out[bone] = {"before_mm": la, "after_mm": lb, "change_mm": lb - la,
                     "change_pct": 100.0 * (lb / la - 1.0) if la > 1e-6 else 0.0}
    return out


def _rotation_between(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The smallest rotation (3, 3) taking unit vector ``u`` to unit vector ``v``."""
    axis = np.cross(u, v)
    s, c = float(np.linalg.norm(axis)), float(np.dot(u, v))
    if s < 1e-12:
        return np.eye(3)                               # parallel (bones never flip between captures)
    return _rodrigues(axis / s, s, c)


def _rodrigues(k: np.ndarray, sin: float, cos: float) -> np.ndarray:
    """(3, 3) rotation about the unit axis ``k`` by the angle of ``sin`` and ``cos``."""
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + sin * kx + (1 - cos) * kx @ kx


def with_proportions(a: Avatar, b: Avatar) -> Avatar:
    """``a`` (T-posed) given ``b``'s (T-posed) bone lengths and directions: each joint's
    affine map stretches its bone's segment along the bone to ``b``'s length, turns it
    onto ``b``'s bone and sets it on ``b``'s joint (a bone with no next joint, such as
    the head or a hand, is only moved and turned with its parent's turn; a joint that
    is no VRM bone moves with its nearest mapped ancestor); vertices blend their joints'
    maps by their weights (linear blend skinning). Girths are left as they were."""
    from motions import Skeleton

    ja, jb, child = _chains(a, b)
    skel = a.skeleton
    pa, pb = skel.rest_positions.astype(np.float64), b.skeleton.rest_positions.astype(np.float64)
    name_of = {j: n for n, j in ja.items()}
    maps = np.zeros((skel.joint_count, 3, 4))
    turn = np.broadcast_to(np.eye(3), (skel.joint_count, 3, 3)).copy()
    for j in range(skel.joint_count):                  # parents first
        parent = int(skel.parents[j])
        name = name_of.get(j)
        if name is not None and name in jb:
            if name in child:
                da = pa[ja[child[name]]] - pa[j]
                db = pb[jb[child[name]]] - pb[jb[name]]
                la, lb = np.linalg.norm(da), np.linalg.norm(db)
                u = da / max(la, 1e-12)
                rot = _rotation_between(u, db / max(lb, 1e-12))
                stretch = np.eye(3) + (lb / max(la, 1e-12) - 1.0) * np.outer(u, u)
                turn[j] = rot
            else:
                rot = turn[parent] if parent >= 0 else np.eye(3)
                stretch = np.eye(3)
                turn[j] = rot
            lin = rot @ stretch
            maps[j, :, :3] = lin
            maps[j, :, 3] = pb[jb[name]] - lin @ pa[j]
        elif parent >= 0:
            maps[j] = maps[parent]
            turn[j] = turn[parent]
        else:
            maps[j, :, :3] = np.eye(3)
    mesh = a.mesh
    v = mesh.vertices.astype(np.float64)
    blend = np.einsum("vk,vkij->vij", mesh.weights.astype(np.float64), maps[mesh.joints.astype(np.int64)])
    moved = np.einsum("vij,vj->vi", blend[:, :, :3], v) + blend[:, :, 3]
    joints = np.einsum("jik,jk->ji", maps[:, :, :3], pa) + maps[:, :, 3]
    new_skel = Skeleton.from_positions(skel.names, skel.parents, joints)
    new_mesh = replace(mesh, vertices=moved.astype(np.float32), normals=None,
                       inverse_bind=np.linalg.inv(new_skel.rest_global).astype(np.float32))
    return Avatar(new_mesh, new_skel, dict(a.meta))


def _height(avatar: Avatar) -> float:
    y = avatar.mesh.vertices[:, 1].astype(np.float64)
    return float(y.max() - y.min()) * 1000


def compare_shapes(before: Avatar, after: Avatar, iterations: int = 30, trim: float = 0.1,
                   proportions: bool = False) -> ShapeComparison:
    """Where ``after``'s surface lies relative to ``before``'s (see the module doc);
    ``proportions``: give ``before`` ``after``'s bone lengths first (:func:`with_proportions`),
    so that a child's growth reads as bone lengths and the map as girth."""
    from .vrm import VrmError, vrm_tpose

    # Turn the second to the first's heading first: the T-pose lays arms along X and
    # feet along Z, so a turned body would be re-posed differently.
    b0 = _turned(after, _heading(before) - _heading(after))
    try:
        a = vrm_tpose(before)[0]
        b = vrm_tpose(b0)[0]
    except (VrmError, ValueError) as exc:
        raise CompareError(f"cannot put both captures in the T-pose: {exc}") from None
    bones = _bone_lengths(a, b)
    height = (_height(a), _height(b))
    if proportions:
        a = with_proportions(a, b)
    va, vb = a.mesh.vertices.astype(np.float64), b.mesh.vertices.astype(np.float64)
    na = a.mesh.vertex_normals.astype(np.float64)
    tree = cKDTree(va)
    region = vertex_regions(b)
    fit = np.isin(region, FIT_REGIONS)
    if fit.sum() < 100:
        raise CompareError(f"only {int(fit.sum())} vertices in the fitting regions "
                           f"({', '.join(FIT_REGIONS)})")
    m, rms = _fit(vb[fit], tree, va, na, iterations, trim)
    vb = vb @ m[:3, :3].T + m[:3, 3]
    normals = b.mesh.vertex_normals.astype(np.float64) @ m[:3, :3].T
    b = replace(b, mesh=replace(b.mesh, vertices=vb.astype(np.float32), normals=normals.astype(np.float32)))
    d = signed_distance(vb, va, a.mesh.faces.astype(np.int64))
    area = _vertex_areas(b)
    regions = {}
    for name in REGIONS:
        k = region == name
        if not k.any() or area[k].sum() <= 0:
            continue
        order = np.argsort(d[k])
        cum = np.cumsum(area[k][order]) / area[k].sum()
        p05, p95 = (float(d[k][order][min(np.searchsorted(cum, q), k.sum() - 1)]) for q in (0.05, 0.95))
        regions[name] = {"area_share": float(area[k].sum() / area.sum()),
                         "mean_mm": float(np.average(d[k], weights=area[k]) * 1000),
                         "p05_mm": p05 * 1000, "p95_mm": p95 * 1000}
    mean_mm = float(np.average(d, weights=area) * 1000)
    return ShapeComparison(d, region, regions, mean_mm, rms * 1000, a, b, bones, height, bool(proportions))


def heat_colors(distance, limit: float = 0.02) -> np.ndarray:
    """(V, 4) uint8 sRGBA vertex colours of signed distances (metres): white at 0, red
    towards +``limit`` (and beyond), blue towards -``limit``."""
    t = np.clip(np.asarray(distance, np.float64) / limit, -1.0, 1.0)
    white = np.array([245.0, 245.0, 245.0])
    red, blue = np.array([200.0, 30.0, 30.0]), np.array([30.0, 70.0, 200.0])
    c = np.where(t[:, None] >= 0, white + t[:, None] * (red - white), white - t[:, None] * (blue - white))
    return np.concatenate([np.rint(c), np.full((len(t), 1), 255.0)], 1).astype(np.uint8)
