"""``SkinnedMesh``: triangles, skinning influences and appearance, immutable."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from motions._validate import as_array, frozen

#: Weights of a vertex must sum to 1 within this (DESIGN.md, "Skinning").
WEIGHT_SUM_TOLERANCE = 1e-6
INFLUENCES = 4


class MeshError(ValueError):
    """A skinned mesh's arrays are inconsistent (shape, index range, weights, NaN)."""


def vertex_normals(vertices, faces) -> np.ndarray:
    """(V, 3) float64 area-weighted unit vertex normals (+Y for vertices in no face)."""
    v = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    tri = v[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    acc = np.zeros_like(v)
    for k in range(3):
        for c in range(3):
            acc[:, c] += np.bincount(faces[:, k], weights=fn[:, c], minlength=len(v))
    n = np.linalg.norm(acc, axis=1)
    acc[n < 1e-20] = (0.0, 1.0, 0.0)
    n[n < 1e-20] = 1.0
    return acc / n[:, None]


def vertex_tangents(vertices, normals, uv, faces) -> np.ndarray:
    """(V, 4) float32 glTF tangents for a normal map: xyz the unit direction of
    increasing u, orthogonal to the normal, w the handedness (+1 or -1) that makes
    ``cross(normal, xyz) * w`` the bitangent, the direction of increasing v measured
    upwards (glTF's v runs down; normal maps are baked with v up, as MikkTSpace has it).

    As MikkTSpace builds them: each triangle's tangent and bitangent from its texture
    gradients, normalised, summed at its corners weighted by the corner's angle, then
    made orthogonal to the vertex normal. MikkTSpace also splits vertices whose
    triangles disagree in handedness (mirrored charts); here a vertex takes the
    majority's, and vertices are already split at UV seams. Triangles without a UV
    area add nothing; a vertex with no tangent gets one orthogonal to its normal.
    Written here: no maintained Python package wraps MikkTSpace."""
    v = np.asarray(vertices, np.float64)
    n = np.asarray(normals, np.float64)
    t = np.asarray(uv, np.float64).copy()
    t[:, 1] = 1.0 - t[:, 1]
    faces = np.asarray(faces, np.int64)
    p, q = v[faces], t[faces]
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    d1, d2 = q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]
    r = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    ok = np.abs(r) > 1e-20
    r = np.where(ok, r, 1.0)
    tan = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) / r[:, None]
    bit = (e2 * d1[:, 0:1] - e1 * d2[:, 0:1]) / r[:, None]
    for a in (tan, bit):
        length = np.linalg.norm(a, axis=1, keepdims=True)
        a /= np.where(length > 1e-20, length, 1.0)
        a[~ok] = 0.0
    acc_t, acc_b = np.zeros_like(v), np.zeros_like(v)
    for k in range(3):
        u1, u2 = p[:, (k + 1) % 3] - p[:, k], p[:, (k + 2) % 3] - p[:, k]
        lengths = np.linalg.norm(u1, axis=1) * np.linalg.norm(u2, axis=1)
        cos = np.einsum("ij,ij->i", u1, u2) / np.maximum(lengths, 1e-30)
        angle = np.arccos(np.clip(cos, -1.0, 1.0))
        for c in range(3):
            acc_t[:, c] += np.bincount(faces[:, k], weights=tan[:, c] * angle, minlength=len(v))
            acc_b[:, c] += np.bincount(faces[:, k], weights=bit[:, c] * angle, minlength=len(v))
    acc_t -= n * np.einsum("ij,ij->i", acc_t, n)[:, None]
    length = np.linalg.norm(acc_t, axis=1)
    lost = length < 1e-12
    if lost.any():                         # any direction orthogonal to the normal
        axis = np.where(np.abs(n[lost, 0:1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        acc_t[lost] = axis - n[lost] * np.einsum("ij,ij->i", axis, n[lost])[:, None]
        length[lost] = np.linalg.norm(acc_t[lost], axis=1)
    out = np.empty((len(v), 4), np.float64)
    out[:, :3] = acc_t / length[:, None]
    out[:, 3] = np.where(np.einsum("ij,ij->i", np.cross(n, out[:, :3]), acc_b) < 0.0, -1.0, 1.0)
    return out.astype(np.float32)


def normalize_weights(joints, weights) -> tuple[np.ndarray, np.ndarray]:
    """Influences ready for :class:`SkinnedMesh` and glTF: weights ``(V, 4)`` rescaled to
    sum to exactly 1 in float32, sorted largest first, unused slots pointing at joint 0
    with weight 0. Negative weights are clipped to 0 first.

    Raises MeshError when a vertex has no positive weight at all (it would be left
    unskinned: name the vertices rather than guess a joint for them).
    """
    joints = np.asarray(joints)
    w = np.clip(np.asarray(weights, dtype=np.float64), 0.0, None)
    if joints.shape != w.shape or w.ndim != 2 or w.shape[1] != INFLUENCES:
        raise MeshError(f"joints {joints.shape} and weights {w.shape}: expected two (V, 4) arrays")
    total = w.sum(axis=1)
    empty = np.flatnonzero(total <= 0)
    if len(empty):
        raise MeshError(f"weights: {len(empty)} vertices have no positive weight "
                        f"(first: vertex {int(empty[0])}); every vertex needs an influence")
    w = w / total[:, None]
    order = np.argsort(-w, axis=1, kind="stable")
    w = np.take_along_axis(w, order, axis=1)
    j = np.take_along_axis(joints.astype(np.int64), order, axis=1)
    w32 = w.astype(np.float32)
    # Put the float32 rounding residue on the largest weight so sums are 1 to ~1 ulp.
    w32[:, 0] = (1.0 - w32[:, 1:].astype(np.float64).sum(axis=1)).astype(np.float32)
    j[w32 == 0] = 0
    return j.astype(np.uint16), w32


def _image(E, field: str, image, channels=(3,)) -> np.ndarray | None:
    if image is None:
        return None
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] not in channels \
            or image.shape[0] == 0 or image.shape[1] == 0:
        want = " or ".join(str(c) for c in channels)
        raise E(f"{field}: expected a (H, W, {want}) uint8 image, got {image.dtype} {image.shape}")
    return frozen(image)


def _unit(E, field: str, value, high: float = 1.0) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not 0.0 <= float(value) <= high:
        raise E(f"{field}: expected a number in [0, {high:g}], got {value!r}")
    return float(value)


@dataclass(frozen=True, eq=False)
class MaterialMaps:
    """The rest of a glTF metallic-roughness material, beyond the base colour: images
    read through the mesh's ``uv``, as its texture is, and the factors they multiply.

    normal: (H, W, 3) uint8 tangent-space normal map as glTF stores it (red +X along
        the texture's u, green +Y toward decreasing v, blue +Z out of the surface;
        viewers derive the tangents with MikkTSpace), or None.
    normal_scale: how far the map tilts the normal (glTF ``normalTexture.scale``).
    metallic_roughness: (H, W, 3) uint8, linear: green roughness, blue metalness
        (glTF ``metallicRoughnessTexture``), or None.
    metallic, roughness: factors in [0, 1], multiplying the map where there is one.
        A mesh made here (a capture) is a dielectric: metallic 0, roughness 1.
    occlusion: (H, W, 3) uint8, red: ambient occlusion, 1 unoccluded, or None;
        occlusion_strength in [0, 1].
    emissive: (H, W, 3) uint8 sRGB light the surface gives off, or None;
        emissive_factor (3,) linear RGB in [0, 1] multiplying it (the colour itself
        where there is no map).
    """

    normal: np.ndarray | None = None
    normal_scale: float = 1.0
    metallic_roughness: np.ndarray | None = None
    metallic: float = 0.0
    roughness: float = 1.0
    occlusion: np.ndarray | None = None
    occlusion_strength: float = 1.0
    emissive: np.ndarray | None = None
    emissive_factor: tuple[float, float, float] = (0.0, 0.0, 0.0)

    #: The image fields, in the order glTF files here store them.
    IMAGES = ("normal", "metallic_roughness", "occlusion", "emissive")

    def __post_init__(self):
        E = MeshError
        set_ = object.__setattr__
        seen = {}                  # one image in two roles (packed occlusion) stays one array
        for name in self.IMAGES:
            given = getattr(self, name)
            if id(given) not in seen:
                seen[id(given)] = _image(E, f"maps.{name}", given)
            set_(self, name, seen[id(given)])
        if isinstance(self.normal_scale, bool) or not isinstance(self.normal_scale, (int, float, np.number)) \
                or not np.isfinite(self.normal_scale):
            raise E(f"maps.normal_scale: expected a finite number, got {self.normal_scale!r}")
        set_(self, "normal_scale", float(self.normal_scale))
        for name in ("metallic", "roughness", "occlusion_strength"):
            set_(self, name, _unit(E, f"maps.{name}", getattr(self, name)))
        ef = as_array(E, "maps.emissive_factor", self.emissive_factor, np.float64, (3,))
        if ef.min() < 0 or ef.max() > 1:
            raise E(f"maps.emissive_factor: components must lie in [0, 1], got {ef.tolist()}")
        set_(self, "emissive_factor", tuple(float(c) for c in ef))

    def __repr__(self) -> str:
        images = [f"{name} {getattr(self, name).shape[1]}x{getattr(self, name).shape[0]}"
                  for name in self.IMAGES if getattr(self, name) is not None]
        return (f"MaterialMaps({', '.join(images) or 'no images'}; metallic {self.metallic:g}, "
                f"roughness {self.roughness:g})")

    @property
    def images(self) -> dict[str, np.ndarray]:
        """The maps there are, by field name."""
        return {name: getattr(self, name) for name in self.IMAGES if getattr(self, name) is not None}

    def without_images(self) -> MaterialMaps:
        """The factors alone (what stays true when the texture coordinates change)."""
        glow = self.emissive_factor if self.emissive is None else (0.0, 0.0, 0.0)
        return MaterialMaps(metallic=self.metallic, roughness=self.roughness, emissive_factor=glow)


@dataclass(frozen=True, eq=False)
class SkinnedMesh:
    """A triangle mesh bound to a skeleton by linear-blend skinning.

    vertices: (V, 3) float32 metres, in the bind pose.
    faces: (F, 3) uint32 vertex indices, counter-clockwise seen from outside.
    joints: (V, 4) uint16 joint indices into the skeleton.
    weights: (V, 4) float32, non-negative, each row summing to 1 within 1e-6.
    inverse_bind: (J, 4, 4) float32 inverse bind matrices, column-vector convention.
    normals: (V, 3) float32 unit normals; None computes area-weighted vertex normals.
    colors: (V, 4) uint8 RGBA vertex colours (sRGB), or None.
    uv: (V, 2) float32 texture coordinates (glTF convention: origin top-left), or None.
    texture: (H, W, 3 or 4) uint8 base-colour image (sRGB), or None; needs ``uv``.
    base_color: (4,) float RGBA factor in [0, 1] multiplied into the colour.
    alpha_cutoff: None for an opaque surface (glTF ``OPAQUE``: alpha ignored), or the
        alpha in [0, 1] below which the surface is not drawn (glTF ``MASK``: hair cards,
        eyelashes, lace); alpha is texture x base colour x vertex colour.
    double_sided: draw the back of each triangle too (glTF ``doubleSided``: hair cards,
        a skirt's single layer); False lets renderers cull back faces.
    maps: the material's normal, metallic-roughness, occlusion and emissive maps and
        factors (:class:`MaterialMaps`); its images need ``uv``.
    """

    vertices: np.ndarray
    faces: np.ndarray
    joints: np.ndarray
    weights: np.ndarray
    inverse_bind: np.ndarray
    normals: np.ndarray | None = None
    colors: np.ndarray | None = None
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    base_color: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    alpha_cutoff: float | None = None
    double_sided: bool = False
    maps: MaterialMaps = MaterialMaps()

    def __post_init__(self):
        E = MeshError
        v = as_array(E, "vertices", self.vertices, np.float32, (None, 3))
        n_v = len(v)
        if n_v == 0:
            raise E("vertices: a mesh needs at least one vertex, got 0")
        f = as_array(E, "faces", self.faces, np.int64, (None, 3))
        if len(f) == 0:
            raise E("faces: a mesh needs at least one triangle, got 0")
        if f.min() < 0 or f.max() >= n_v:
            bad = np.argwhere((f < 0) | (f >= n_v))[0]
            raise E(f"faces[{bad[0]}] refers to vertex {int(f[tuple(bad)])}, "
                    f"outside 0..{n_v - 1}")
        ib = as_array(E, "inverse_bind", self.inverse_bind, np.float64, (None, 4, 4))
        n_j = len(ib)
        if n_j == 0 or n_j > 65535:
            raise E(f"inverse_bind: expected 1..65535 joints, got {n_j}")
        bottom = np.abs(ib[:, 3, :] - [0, 0, 0, 1]).max(axis=1)
        if np.any(bottom > 1e-5):
            k = int(np.argmax(bottom))
            raise E(f"inverse_bind[{k}]: last row is {ib[k, 3].tolist()}, expected [0, 0, 0, 1]")
        jt = as_array(E, "joints", self.joints, np.int64, (n_v, 4))
        if jt.min() < 0 or jt.max() >= n_j:
            bad = np.argwhere((jt < 0) | (jt >= n_j))[0]
            raise E(f"joints: vertex {bad[0]} uses joint {int(jt[tuple(bad)])}, outside "
                    f"0..{n_j - 1} (the skin has {n_j} joints)")
        w = as_array(E, "weights", self.weights, np.float32, (n_v, 4))
        if w.min() < 0:
            bad = np.argwhere(w < 0)[0]
            raise E(f"weights: vertex {bad[0]} has negative weight {float(w[tuple(bad)]):.6g}")
        sums = w.astype(np.float64).sum(axis=1)
        off = np.abs(sums - 1.0) > WEIGHT_SUM_TOLERANCE
        if np.any(off):
            k = int(np.flatnonzero(off)[0])
            raise E(f"weights: vertex {k} sums to {sums[k]:.9g}, expected 1 within "
                    f"{WEIGHT_SUM_TOLERANCE:g} ({int(off.sum())} vertices in all); "
                    f"avatars.mesh.normalize_weights renormalises")
        normals = self.normals
        if normals is not None:
            normals = as_array(E, "normals", normals, np.float64, (n_v, 3))
            length = np.linalg.norm(normals, axis=1)
            if np.any(length < 1e-8):
                k = int(np.argmax(length < 1e-8))
                raise E(f"normals: vertex {k} has a zero normal")
            # Rescale only what is off unit length, so float32 normals read back unchanged.
            off = np.abs(length - 1.0) > 1e-6
            normals[off] /= length[off, None]
            normals = frozen(normals.astype(np.float32))
        colors = self.colors
        if colors is not None:
            colors = np.asarray(colors)
            if colors.ndim == 2 and colors.shape[1] == 3:
                colors = np.concatenate([colors, np.full((len(colors), 1), 255, colors.dtype)], 1)
            if np.issubdtype(colors.dtype, np.floating):
                raise E("colors: expected uint8 RGBA (0..255), got floats")
            colors = as_array(E, "colors", colors, np.int64, (n_v, 4))
            if colors.min() < 0 or colors.max() > 255:
                raise E(f"colors: values must lie in 0..255, got {colors.min()}..{colors.max()}")
            colors = frozen(colors.astype(np.uint8))
        uv = self.uv
        if uv is not None:
            uv = frozen(as_array(E, "uv", uv, np.float32, (n_v, 2)))
        tex = self.texture
        if tex is not None:
            tex = np.asarray(tex)
            if tex.dtype != np.uint8 or tex.ndim != 3 or tex.shape[2] not in (3, 4) \
                    or tex.shape[0] == 0 or tex.shape[1] == 0:
                raise E(f"texture: expected a (H, W, 3 or 4) uint8 image, got {tex.dtype} {tex.shape}")
            if uv is None:
                raise E("texture: a texture needs texture coordinates (uv)")
            tex = frozen(tex)
        bc = as_array(E, "base_color", self.base_color, np.float64, (4,))
        if bc.min() < 0 or bc.max() > 1:
            raise E(f"base_color: components must lie in [0, 1], got {bc.tolist()}")
        cutoff = self.alpha_cutoff
        if cutoff is not None:
            if isinstance(cutoff, bool) or not isinstance(cutoff, (int, float, np.floating)) \
                    or not 0.0 <= float(cutoff) <= 1.0:
                raise E(f"alpha_cutoff: expected None (opaque) or a number in [0, 1], got {cutoff!r}")
            cutoff = float(cutoff)
        if not isinstance(self.double_sided, (bool, np.bool_)):
            raise E(f"double_sided: expected True or False, got {self.double_sided!r}")
        if not isinstance(self.maps, MaterialMaps):
            raise E(f"maps: expected an avatars.mesh.MaterialMaps, got {type(self.maps).__name__}")
        if self.maps.images and uv is None:
            raise E(f"maps: the {', '.join(self.maps.images)} map needs texture coordinates (uv)")
        set_ = object.__setattr__
        set_(self, "alpha_cutoff", cutoff)
        set_(self, "double_sided", bool(self.double_sided))
        set_(self, "vertices", frozen(v))
        set_(self, "faces", frozen(f.astype(np.uint32)))
        set_(self, "joints", frozen(jt.astype(np.uint16)))
        set_(self, "weights", frozen(w))
        set_(self, "inverse_bind", frozen(ib.astype(np.float32)))
        set_(self, "normals", normals)
        set_(self, "colors", colors)
        set_(self, "uv", uv)
        set_(self, "texture", tex)
        set_(self, "base_color", tuple(float(c) for c in bc))

    def __repr__(self) -> str:
        return (f"SkinnedMesh({self.vertex_count} vertices, {self.face_count} faces, "
                f"{self.joint_count} joints)")

    @property
    def vertex_count(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def face_count(self) -> int:
        return int(self.faces.shape[0])

    @property
    def joint_count(self) -> int:
        return int(self.inverse_bind.shape[0])

    @cached_property
    def vertex_normals(self) -> np.ndarray:
        """(V, 3) float32 unit normals: the stored ones, or area-weighted face normals
        summed per vertex (vertices in no face get +Y)."""
        if self.normals is not None:
            return self.normals
        return frozen(vertex_normals(self.vertices, self.faces).astype(np.float32))

    @cached_property
    def bounds(self) -> np.ndarray:
        """(2, 3) float64: min and max corner in metres."""
        return frozen(np.stack([self.vertices.min(0), self.vertices.max(0)]).astype(np.float64))

    @cached_property
    def max_influences(self) -> int:
        """The largest number of non-zero weights on any vertex (0..4)."""
        return int((self.weights > 0).sum(axis=1).max())

    def to_trimesh(self):
        """The triangles as a ``trimesh.Trimesh`` (no processing, no merging)."""
        import trimesh

        return trimesh.Trimesh(self.vertices.astype(np.float64), self.faces, process=False,
                               validate=False)
