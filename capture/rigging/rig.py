"""One-click rigging: a humanoid mesh in, a rigged :class:`avatars.Avatar` out.

``rig_mesh(mesh)`` runs the three stages (voxelisation by depth carving, anatomically
guided skeleton fit, skinning weights) and returns the avatar with a
:class:`RigReport` (joint positions, per-stage wall times, peak memory, the fit's
confidence). The avatar is in the project's frame (+Y up, facing +Z, its left on
+X) and in metres: a mesh with another up or front axis is rotated into it
(``RigSettings.up`` / ``front``, given or read from its feet) and a mesh in other
units scaled (``RigSettings.units``); the rotation and scale are in the report,
nothing is translated. Its skeleton has
the canonical humanoid topology (``motions.humanoid.CANONICAL_BONES``: the same
names and parents for every capture of every subject) with identity rest rotations
and joint offsets from the fitted positions, so the rest pose is the mesh's own pose
and ``inverse_bind = inv(rest_global)``.
"""

from __future__ import annotations

import resource
import time
import tracemalloc
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from avatars import Avatar, MaterialMaps, SkinnedMesh
from motions.humanoid import CANONICAL_BONES

from .orientation import UNIT_NAMES, Orientation, axis_vector, floor_faces, resolve_orientation, resolve_units
from .skeleton_fit import NAMES, PARENTS, FitSettings, RigError, SkeletonFit, fit_skeleton
from .voxels import VoxelGrid, VoxelSettings, voxelize
from .weights import WeightSettings, compute_weights, skeleton_bones

#: The joints whose weights ``WeightSettings.arm_envelope`` bounds.
ARMS = tuple(NAMES.index(n) for n in ("leftUpperArm", "leftLowerArm", "rightUpperArm", "rightLowerArm"))

def frame_rotation(up: str = "y", front: str = "z") -> np.ndarray:
    """The rotation (3, 3) taking the mesh's frame (``up`` axis, facing ``front``) to
    the avatar frame (+Y up, facing +Z, left = up x front on +X)."""
    u, f = axis_vector(up), axis_vector(front)
    if abs(u @ f) > 1e-9:
        raise RigError(f"up {up!r} and front {front!r} must be different axes")
    left = np.cross(u, f)
    return np.stack([left, u, f])


@dataclass(frozen=True)
class RigSettings:
    """Settings of :func:`rig_mesh`; every stage's own settings are nested.

    up, front: the mesh's up axis and the direction the character faces
        (x, -x, y, -y, z, -z, or "auto": read from the feet); default +y up, facing
        +z. A given axis the feet clearly contradict is refused with the axis to give
        (:mod:`capture.rigging.orientation`).
    units: the mesh's length unit (m, dm, cm, mm, in), or "auto" (default): metres if
        the body is 0.25-3 m tall, else the one unit that gives a person's height.
        The avatar is always in metres.
    trace_memory: measure each stage's peak Python/numpy allocation with tracemalloc
        (slower; the process peak RSS is reported in any case).
    """

    up: str = "y"
    front: str = "z"
    units: str = "auto"
    voxels: VoxelSettings = field(default_factory=VoxelSettings)
    fit: FitSettings = field(default_factory=FitSettings)
    weights: WeightSettings = field(default_factory=WeightSettings)
    trace_memory: bool = False

    def to_json(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class RigReport:
    """What :func:`rig_mesh` found and what it cost.

    joints: {joint: [x, y, z]} in the avatar frame (metres).
    confidence: the skeleton fit's confidence in [0, 1]; checks: its per-check scores.
    timings: {stage: seconds} for load, orient, voxelize, skeleton, weights, assemble,
        total.
    rotation, scale: the avatar's vertices are ``scale * (R @ input)`` (R (3, 3));
        units: the input's unit name; up, front: the input's axes (as resolved);
        orientation: the evidence (:class:`~capture.rigging.orientation.Orientation`).
    floor_faces_removed: triangles of a floor patch or base under the feet left out
        (with the vertices only they used).
    peak_rss_mb: the process's peak resident memory so far (MiB).
    stage_peak_mb: {stage: MiB} peak traced allocation per stage (trace_memory only).
    """

    joints: dict
    confidence: float
    checks: dict
    timings: dict
    peak_rss_mb: float
    stage_peak_mb: dict
    vertex_count: int
    face_count: int
    voxel_size: float
    voxel_count: int
    weights_method: str
    rotation: list
    landmarks: dict
    settings: dict
    scale: float = 1.0
    units: str = "m"
    up: str = "y"
    front: str = "z"
    orientation: dict = field(default_factory=dict)
    floor_faces_removed: int = 0

    def to_json(self) -> dict:
        return asdict(self)


@dataclass
class _Input:
    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None = None
    colors: np.ndarray | None = None
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    base_color: tuple = (1.0, 1.0, 1.0, 1.0)
    source: str = "arrays"
    alpha_cutoff: float | None = None
    double_sided: bool = False
    maps: MaterialMaps = MaterialMaps()


def load_mesh(path) -> _Input:
    """Read a triangle mesh (.obj, .ply, .stl, .off; .glb/.gltf rigged or not). A rigged
    glTF is read with :func:`avatars.gltf.read` and only its rest-pose mesh is kept; an
    unrigged one with :func:`avatars.gltf.read_static` (every mesh node, placed)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such mesh file")
    suffix = path.suffix.lower()
    if suffix in (".glb", ".gltf"):
        import warnings

        from avatars import gltf

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", gltf.GltfWarning)
            try:
                avatar, _ = gltf.read(path)
            except gltf.GltfError as exc:
                if "no skinned mesh" not in str(exc):
                    raise
                return _from_parts(gltf.read_static(path), path.name)   # a mesh without a rig
        return _from_skinned(avatar.mesh, path.name)
    import trimesh

    try:
        scene = trimesh.load(path, force="scene", process=False)
        geoms = [g for g in scene.dump(concatenate=False) if isinstance(g, trimesh.Trimesh) and len(g.faces)]
    except Exception as exc:  # trimesh raises many types for bad files
        raise RigError(f"{path}: cannot read a triangle mesh ({exc})") from None
    if not geoms:
        raise RigError(f"{path}: the file holds no triangles")
    return _from_parts([_part(g) for g in geoms], path.name)


def _trimesh_maps(material) -> MaterialMaps:
    """The normal, metallic-roughness, occlusion and emissive maps and factors of a
    trimesh material (glTF's PBR ones; an OBJ material has none of them: a dielectric)."""
    if type(material).__name__ != "PBRMaterial":
        return MaterialMaps()

    def image(name):
        im = getattr(material, name, None)
        return None if im is None else np.asarray(im.convert("RGB"), np.uint8)

    def number(name, default):
        value = getattr(material, name, None)
        return default if value is None else float(np.clip(value, 0.0, 1.0))

    emissive = getattr(material, "emissiveFactor", None)
    emissive = (0.0, 0.0, 0.0) if emissive is None else tuple(float(np.clip(c, 0.0, 1.0)) for c in emissive)
    return MaterialMaps(normal=image("normalTexture"), metallic_roughness=image("metallicRoughnessTexture"),
                        metallic=number("metallicFactor", 1.0), roughness=number("roughnessFactor", 1.0),
                        occlusion=image("occlusionTexture"), emissive=image("emissiveTexture"),
                        emissive_factor=emissive)


def _part(mesh) -> dict:
    """One trimesh geometry's arrays and material (as :class:`avatars.materials.Look`)."""
    from avatars.materials import Look

    out = {"vertices": np.asarray(mesh.vertices, np.float64), "faces": np.asarray(mesh.faces, np.int64),
           "colors": None, "uv": None, "look": Look(None), "key": None}
    visual = getattr(mesh, "visual", None)
    if visual is not None and getattr(visual, "kind", None) == "vertex":
        out["colors"] = np.asarray(visual.vertex_colors, np.uint8)
    elif visual is not None and getattr(visual, "kind", None) == "texture" and visual.uv is not None:
        uv = np.asarray(visual.uv, np.float64).copy()
        uv[:, 1] = 1.0 - uv[:, 1]                  # OBJ/PLY/trimesh origin bottom-left -> glTF top-left
        out["uv"] = uv
        material = getattr(visual, "material", None)
        # glTF materials (PBR): base-colour texture and factor; OBJ's: the diffuse map.
        image = getattr(material, "baseColorTexture", None) or getattr(material, "image", None)
        factor = getattr(material, "baseColorFactor", None)
        factor = (1.0, 1.0, 1.0, 1.0) if factor is None else tuple(float(x) / 255.0 for x in factor)
        texture = None
        if image is not None:
            texture = np.asarray(image.convert("RGBA" if "A" in image.getbands() else "RGB"), np.uint8)
        mode = getattr(material, "alphaMode", None) or "OPAQUE"
        cutoff = getattr(material, "alphaCutoff", None)
        out["look"] = Look(texture, factor, mode, 0.5 if cutoff is None else float(cutoff),
                           bool(getattr(material, "doubleSided", False)), _trimesh_maps(material))
        out["key"] = id(material)
    return out


def _from_parts(parts: list[dict], source: str) -> _Input:
    """One input mesh from a file's geometries, their materials made one
    (:func:`avatars.materials.combine_looks`)."""
    from avatars.materials import combine_looks

    sizes = [len(p["vertices"]) for p in parts]
    offsets = np.cumsum([0] + sizes)[:-1]
    v = np.concatenate([p["vertices"] for p in parts])
    f = np.concatenate([p["faces"] + o for p, o in zip(parts, offsets)])
    pick = (lambda key, fill: None if all(p[key] is None for p in parts)   # noqa: E731
            else np.concatenate([fill(n) if p[key] is None else p[key] for p, n in zip(parts, sizes)]))
    colors = pick("colors", lambda n: np.full((n, 4), 255, np.uint8))
    uv = pick("uv", lambda n: np.zeros((n, 2)))
    normals = None                        # the file's own, where every part has them
    if all(p.get("normals") is not None for p in parts):
        normals = np.concatenate([p["normals"] for p in parts])
    looks, index = [], {}
    for p in parts:
        if p["key"] not in index:
            index[p["key"]] = len(looks)
            looks.append(p["look"])
    vertex_look = np.repeat([index[p["key"]] for p in parts], sizes)
    c = combine_looks(looks, vertex_look, uv, colors)
    if c.wrapped:
        import warnings

        warnings.warn(f"{source}: {c.wrapped} texture coordinates outside [0, 1] (a tiling "
                      f"texture) were wrapped into one atlas tile", UserWarning, stacklevel=3)
    new_uv = None if c.uv is None else np.asarray(c.uv, np.float64)
    return _Input(v, f, normals, colors=c.colors, uv=new_uv, texture=c.texture, base_color=c.base_color,
                  source=source, alpha_cutoff=c.alpha_cutoff, double_sided=c.double_sided, maps=c.maps)


def _without_floor(src: _Input, up: str, top: float) -> tuple[_Input, int]:
    """``src`` without the floor or base under the feet (:func:`floor_faces`) and the
    vertices only it used; and how many triangles went."""
    drop = floor_faces(src.vertices, src.faces, up, top)
    if not drop.any():
        return src, 0
    if drop.all():
        raise RigError("the whole mesh lies in what looks like a floor under the feet")
    faces = src.faces[~drop]
    used = np.unique(faces)
    remap = np.full(len(src.vertices), -1, np.int64)
    remap[used] = np.arange(len(used))
    pick = (lambda a: None if a is None else np.asarray(a)[used])   # noqa: E731
    return (replace(src, vertices=src.vertices[used], faces=remap[faces], normals=pick(src.normals),
                    colors=pick(src.colors), uv=pick(src.uv)), int(drop.sum()))


def _from_skinned(mesh: SkinnedMesh, source: str) -> _Input:
    return _Input(mesh.vertices.astype(np.float64), mesh.faces.astype(np.int64), mesh.normals,
                  colors=mesh.colors, uv=mesh.uv, texture=mesh.texture, base_color=mesh.base_color,
                  source=source, alpha_cutoff=mesh.alpha_cutoff, double_sided=mesh.double_sided,
                  maps=mesh.maps)


def _as_input(mesh, faces) -> _Input:
    if isinstance(mesh, (str, Path)):
        return load_mesh(mesh)
    if isinstance(mesh, Avatar):
        return _from_skinned(mesh.mesh, "avatar")
    if isinstance(mesh, SkinnedMesh):
        return _from_skinned(mesh, "skinned mesh")
    if hasattr(mesh, "vertices") and hasattr(mesh, "faces") and faces is None:
        return _Input(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64),
                      source=type(mesh).__name__)
    if faces is None:
        raise RigError("rig_mesh: give a mesh file, an Avatar/SkinnedMesh/Trimesh, or vertices and faces")
    return _Input(np.asarray(mesh, np.float64), np.asarray(faces, np.int64))


class _Stages:
    """Wall time and (optionally) traced peak memory per stage."""

    def __init__(self, trace: bool, progress=None):
        self.trace = trace
        self.progress = progress
        self.timings: dict[str, float] = {}
        self.peaks: dict[str, float] = {}
        self._started = not tracemalloc.is_tracing() if trace else False
        if self._started:
            tracemalloc.start()

    def run(self, name, fn, *args, **kw):
        if self.trace:
            tracemalloc.reset_peak()
        t = time.perf_counter()
        out = fn(*args, **kw)
        self.timings[name] = time.perf_counter() - t
        if self.trace:
            self.peaks[name] = tracemalloc.get_traced_memory()[1] / 2 ** 20
        if self.progress is not None:
            self.progress(name, self.timings[name])
        return out

    def close(self):
        if self._started:
            tracemalloc.stop()


def rig_mesh(mesh, faces=None, *, settings: RigSettings = RigSettings(), meta: dict | None = None,
             progress=None) -> tuple[Avatar, RigReport]:
    """Rig a humanoid mesh.

    mesh: a path (.obj, .ply, .glb, ...), an ``avatars.Avatar`` or ``SkinnedMesh``
        (re-rigged from its mesh alone), a trimesh-like object, or (V, 3) vertices
        with ``faces`` (F, 3).
    meta: extra ``avatar.meta`` entries (subject id, ...); the rig's own summary goes
        under ``meta["rig"]``.
    progress: optional ``callback(stage, seconds)`` called as each stage (load,
        orient, voxelize, skeleton, weights, assemble) finishes, for a command line to show.
    Returns ``(avatar, report)``. Raises :class:`RigError` (a ValueError) when the mesh
    does not look like a standing humanoid (the message gives the confidence and the
    failing checks), ``VoxelError``/``WeightError`` for unusable meshes.
    """
    t_total = time.perf_counter()
    st = _Stages(settings.trace_memory, progress)
    try:
        src = st.run("load", _as_input, mesh, faces)
        f = src.faces
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise RigError(f"faces: expected (F, 3) triangles, got shape {f.shape}")
        if f.min() < 0 or f.max() >= len(src.vertices):
            raise RigError(f"faces refer to vertices outside 0..{len(src.vertices) - 1}")
        if not np.isfinite(src.vertices[np.unique(f)]).all():
            raise RigError("vertices: some vertices of the triangles are not finite (NaN or inf)")
        orient: Orientation = st.run("orient", resolve_orientation, src.vertices, f,
                                     settings.up, settings.front)
        floor_count = 0
        if orient.floor is not None:
            src, floor_count = _without_floor(src, orient.up, orient.floor)
            f = src.faces
        R = frame_rotation(orient.up, orient.front)
        v = src.vertices @ R.T
        units, scale = resolve_units(float(np.ptp(v[np.unique(f), 1])), settings.units)
        if scale != 1.0:
            v = v * scale
        grid: VoxelGrid = st.run("voxelize", voxelize, v, f, settings.voxels)
        fit: SkeletonFit = st.run("skeleton", fit_skeleton, grid, settings.fit)
        bones = skeleton_bones(fit.positions, PARENTS, fit.end_points())
        jt, wt, _ = st.run("weights", compute_weights, v, f, grid, bones, settings.weights, None, ARMS)
        avatar = st.run("assemble", _assemble, src, v, f, R, fit, jt, wt, settings, meta)
    finally:
        st.close()
    st.timings["total"] = time.perf_counter() - t_total
    report = RigReport(
        joints=fit.as_dict(), confidence=fit.confidence, checks=dict(fit.checks),
        timings=dict(st.timings), peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        stage_peak_mb=dict(st.peaks), vertex_count=int(len(v)), face_count=int(len(f)),
        voxel_size=float(grid.size), voxel_count=grid.count, weights_method=settings.weights.method,
        rotation=R.tolist(), landmarks=dict(fit.landmarks), settings=settings.to_json(),
        scale=scale, units=units, up=orient.up, front=orient.front, orientation=orient.to_json(),
        floor_faces_removed=floor_count)
    rig_meta = {"method": "depth-carved voxels, anatomical skeleton fit, "
                          f"{settings.weights.method} weights",
                "confidence": report.confidence, "timings_s": report.timings,
                "voxel_size_m": report.voxel_size, "source": src.source,
                "input_rotation": report.rotation, "input_scale": scale,
                "input_units": UNIT_NAMES[units]}
    avatar = avatar.with_meta(rig=rig_meta)
    return avatar, report


def _assemble(src: _Input, v, f, R, fit: SkeletonFit, jt, wt, settings, meta) -> Avatar:
    skeleton = fit.skeleton()
    if skeleton.names != tuple(b for b, _ in CANONICAL_BONES) or list(skeleton.parents) != list(PARENTS):
        raise AssertionError("the fitted skeleton lost the canonical topology")
    inverse_bind = np.linalg.inv(skeleton.rest_global)
    normals = None if src.normals is None else np.asarray(src.normals, np.float64) @ R.T
    mesh = SkinnedMesh(v.astype(np.float32), f, jt, wt, inverse_bind, normals=normals,
                       colors=src.colors, uv=src.uv, texture=src.texture, base_color=src.base_color,
                       alpha_cutoff=src.alpha_cutoff, double_sided=src.double_sided, maps=src.maps)
    return Avatar(mesh, skeleton, dict(meta or {}))


__all__ = ["NAMES", "RigReport", "RigSettings", "axis_vector", "frame_rotation", "load_mesh",
           "rig_mesh"]
