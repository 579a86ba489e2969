"""Levels of detail: decimated skinned meshes (cached on disk), bounding spheres,
frustum culling and per-instance level selection by projected screen size.

Decimation welds the mesh by position (UV seams split vertices, which would open
cracks), runs quadric decimation (``fast_simplification``), then transfers skinning
joints/weights, colours and UVs from the nearest original vertex (scipy cKDTree),
choosing for each output corner a vertex of the same UV chart as its triangle so that
seams stay seams; weights are renormalised, and levels seen small keep only 2 or 1
influences. Levels are cached as ``.npz`` under a ``lod/`` folder, keyed by a hash of
the mesh and the settings.

Switching is by screen-space error: each level's geometric error (99th percentile of
the two-sided vertex-to-surface distance, metres) fixes the projected size of the
mesh's bounding sphere below which that error covers at most ``pixel_error`` (0.5)
pixels; instances pick their level from their own projected size each frame.
"""

from __future__ import annotations

import hashlib
import time
import warnings
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from avatars import SkinnedMesh, simplify
from avatars.simplify import geometric_error, limit_influences
from motions.atomic import atomic_file

from .cache import cache_folder as _cache_folder

#: Bump when the decimation or the file layout changes (invalidates caches).
LOD_FORMAT = 4


class LodError(ValueError):
    """Level-of-detail settings or inputs are unusable."""


class LodCacheWarning(UserWarning):
    """The LOD cache could not be written (the levels are still returned)."""


@dataclass(frozen=True)
class LodSettings:
    """How to build and switch levels.

    ratios: fraction of the triangles each level keeps, level 0 first (1.0 = the mesh
        itself), strictly decreasing; None: a geometric series, each level keeping
        ``step`` of the previous one's triangles, down to about ``min_triangles``
        (CesiumMan's 4,672 triangles give 1, 1/4, 1/16, 1/64).
    pixel_error: the screen-space error (pixels) a level may show: an instance uses
        level k once level k's geometric error (:func:`geometric_error`, metres)
        projects to at most this many pixels.
    switch_pixels: explicit thresholds instead: the projected bounding-sphere diameter
        (pixels) below which an instance drops from level k to k + 1; one per
        transition, strictly decreasing. None derives them from ``pixel_error``.
    influences: skinning influences kept per vertex at each level (4, 2 or 1; level 0
        keeps the mesh's own). None chooses by the size a level is first shown at:
        2 at or below ``influence_pixels[0]``, 1 at or below ``influence_pixels[1]``.
        A level with fewer influences has a cheaper vertex shader (on llvmpipe 1-2
        influences cost about two thirds of 4).
    aggressiveness: fast_simplification's ``agg`` (0 careful .. 10 fast).
    """

    ratios: tuple | None = None
    step: float = 0.25
    min_triangles: int = 60
    pixel_error: float = 0.5
    switch_pixels: tuple | None = None
    influences: tuple | None = None
    influence_pixels: tuple = (100.0, 40.0)
    aggressiveness: float = 7.0

    def __post_init__(self):
        if self.ratios is not None:
            r = np.asarray(self.ratios, np.float64)
            if r.ndim != 1 or len(r) < 1 or r[0] != 1.0 or np.any(np.diff(r) >= 0) or r[-1] <= 0:
                raise LodError(f"ratios {self.ratios}: must start at 1.0 and strictly decrease above 0")
            if self.switch_pixels is not None:
                check_switch_pixels(self.switch_pixels, len(r))
            if self.influences is not None and len(self.influences) != len(r):
                raise LodError(f"influences {self.influences}: need one per level ({len(r)} levels)")
        if not 0.0 < self.step < 1.0:
            raise LodError(f"step {self.step!r}: must lie in (0, 1)")
        if not self.pixel_error > 0:
            raise LodError(f"pixel_error {self.pixel_error!r}: must be positive")
        if self.influences is not None and any(k not in (1, 2, 4) for k in self.influences):
            raise LodError(f"influences {self.influences}: each must be 1, 2 or 4")

    def ratios_for(self, face_count: int) -> tuple:
        """The level ratios for a mesh of ``face_count`` triangles."""
        if self.ratios is not None:
            return tuple(float(r) for r in self.ratios)
        out = [1.0]
        while face_count * out[-1] * self.step >= self.min_triangles and len(out) < 12:
            out.append(out[-1] * self.step)
        return tuple(out)

    def influences_for(self, switch_pixels) -> tuple:
        """Influences per level for the given switch sizes (level 0 first)."""
        if self.influences is not None:
            return tuple(int(k) for k in self.influences)
        two, one = self.influence_pixels
        return (4,) + tuple(1 if px <= one else 2 if px <= two else 4 for px in switch_pixels)


def check_switch_pixels(switch_pixels, levels: int) -> tuple:
    s = np.asarray(switch_pixels, np.float64)
    if s.shape != (levels - 1,) or np.any(np.diff(s) >= 0) or np.any(s <= 0):
        raise LodError(f"switch_pixels {tuple(switch_pixels)}: need {levels - 1} positive, strictly "
                       f"decreasing thresholds for {levels} levels")
    return tuple(float(x) for x in s)


@dataclass(frozen=True, eq=False)
class Lods:
    """Levels of detail of one mesh (a sequence of SkinnedMesh, level 0 first).

    errors: (L,) metres, each level's geometric error against level 0 (0 for level 0).
    switch_pixels: (L - 1,) projected bounding-sphere diameters where level k hands
        over to k + 1 (what :class:`runtime.Renderer` switches by).
    """

    meshes: tuple
    errors: tuple
    switch_pixels: tuple
    seconds: float = 0.0          # wall time of build_lods (cache reads included)

    def __len__(self) -> int:
        return len(self.meshes)

    def __getitem__(self, k):
        return self.meshes[k]

    def __iter__(self):
        return iter(self.meshes)


def switch_pixels_for(errors, radius: float, pixel_error: float) -> tuple:
    """Thresholds (pixels of bounding-sphere diameter) at which each level's error
    ``errors[k]`` (metres) projects to ``pixel_error`` pixels.

    A sphere of radius R that spans D pixels is at distance d = 2 R f / D (f the focal
    length in pixels); an error e there spans e f / d = e D / (2 R) pixels, so level k
    is allowed below D = 2 R pixel_error / e_k."""
    e = np.maximum.accumulate(np.maximum(np.asarray(errors[1:], np.float64), 1e-9))
    s = 2.0 * radius * pixel_error / e
    # keep them strictly decreasing even when two levels have the same error
    for k in range(1, len(s)):
        s[k] = min(s[k], s[k - 1] * 0.999)
    return tuple(float(x) for x in s)


class _Counter:
    """Counts decimations actually computed (tests check the cache is reused)."""

    decimations = 0


STATS = _Counter()


# -- hashing and caching ------------------------------------------------------------


def mesh_hash(mesh: SkinnedMesh) -> str:
    """A hex digest of the geometry and skinning of ``mesh``."""
    h = hashlib.sha256()
    for a in (mesh.vertices, mesh.faces, mesh.joints, mesh.weights, mesh.colors, mesh.uv):
        if a is None:
            h.update(b"-")
        else:
            a = np.ascontiguousarray(a)
            h.update(f"{a.dtype}{a.shape}".encode())
            h.update(a.tobytes())
    return h.hexdigest()


def cache_folder(near) -> Path:
    """The ``lod/`` cache folder for a file or a folder (:func:`runtime.cache.cache_folder`:
    inside a library capture next to its avatar.glb, otherwise the user's cache)."""
    return _cache_folder(near, "lod")


def _level_path(folder: Path, digest: str, ratio: float, agg: float) -> Path:
    return folder / f"{digest[:24]}-r{ratio:.6f}-a{agg:g}-v{LOD_FORMAT}.npz"


def _save(path: Path, mesh: SkinnedMesh, error: float) -> None:
    arrays = {k: getattr(mesh, k) for k in ("vertices", "faces", "normals", "joints", "weights")}
    arrays["error"] = np.float64(error)
    if mesh.colors is not None:
        arrays["colors"] = mesh.colors
    if mesh.uv is not None:
        arrays["uv"] = mesh.uv
    with atomic_file(path, fsync=False) as fh:          # a cache: cheap to redo
        np.savez(fh, **arrays)


def _load(path: Path, like: SkinnedMesh) -> tuple[SkinnedMesh, float]:
    try:
        with np.load(path) as z:
            mesh = replace(like, vertices=z["vertices"], faces=z["faces"], joints=z["joints"],
                           weights=z["weights"], normals=z["normals"],
                           colors=z["colors"] if "colors" in z else None, uv=z["uv"] if "uv" in z else None,
                           texture=like.texture if "uv" in z else None,
                           maps=like.maps if "uv" in z else like.maps.without_images())
            return mesh, float(z["error"])
    except (OSError, KeyError, ValueError) as exc:
        raise LodError(f"LOD cache file {path} is unreadable or corrupt ({exc}); delete it") from None


def build_lods(mesh: SkinnedMesh, settings: LodSettings = LodSettings(), cache=None) -> Lods:
    """Level 0 (``mesh`` itself) and its decimated levels, with their errors.

    Each level is decimated from the smallest earlier level with at least 8 times its
    triangles (fast on big scans); skinning and appearance always come from ``mesh``.
    cache: None (compute every time), or a path: the avatar file the mesh came from
    (a capture's ``avatar.glb``, any GLB) or a folder; levels are read from / written
    to :func:`cache_folder` of it. Shows progress for big meshes.
    """
    from tqdm import tqdm

    start = time.perf_counter()
    ratios = settings.ratios_for(mesh.face_count)
    levels, errors = [mesh], [0.0]
    folder = cache_folder(cache) if cache is not None else None
    digest = mesh_hash(mesh) if folder is not None else ""
    bar = tqdm(total=len(ratios) - 1, desc=f"levels of detail ({mesh.vertex_count:,} vertices)",
               unit="level", leave=False, disable=mesh.vertex_count < 50_000 or len(ratios) < 2)
    with bar:
        for ratio in ratios[1:]:
            path = _level_path(folder, digest, ratio, settings.aggressiveness) if folder else None
            if path is not None and path.is_file():
                level, err = _load(path, mesh)
            else:
                # decimate the smallest level that still has 8x the target's triangles:
                # as good as starting from level 0, much faster on big scans
                target = ratio * mesh.face_count
                base = [m for m in levels if m.face_count >= 8 * target][-1:] or [mesh]
                level = decimate(base[0], target / base[0].face_count, settings.aggressiveness, source=mesh)
                err = geometric_error(mesh, level)
                if path is not None:
                    try:
                        _save(path, level, err)
                    except OSError as exc:
                        warnings.warn(f"could not write the LOD cache {path}: {exc}", LodCacheWarning,
                                      stacklevel=2)
            levels.append(level)
            errors.append(err)
            bar.update()
    if settings.switch_pixels is not None:
        switch = check_switch_pixels(settings.switch_pixels, len(levels))
    else:
        switch = switch_pixels_for(errors, bounding_sphere(mesh)[1], settings.pixel_error)
    influences = settings.influences_for(switch)
    if len(influences) != len(levels):
        raise LodError(f"influences {influences}: need one per level ({len(levels)} levels)")
    levels = [levels[0]] + [m if m.max_influences <= k else _with_influences(m, k)
                            for m, k in zip(levels[1:], influences[1:])]
    return Lods(tuple(levels), tuple(errors), switch, time.perf_counter() - start)


def _with_influences(m: SkinnedMesh, k: int) -> SkinnedMesh:
    joints, weights = limit_influences(m.joints, m.weights, k)
    return replace(m, joints=joints, weights=weights)


# -- decimation -----------------------------------------------------------------------


def decimate(mesh: SkinnedMesh, ratio: float, aggressiveness: float = 7.0,
             influences: int = 4, source: SkinnedMesh | None = None) -> SkinnedMesh:
    """:func:`avatars.simplify.decimate`, counted in :data:`STATS`."""
    STATS.decimations += 1
    try:
        return simplify.decimate(mesh, ratio, aggressiveness, influences, source)
    except simplify.SimplifyError as exc:
        raise LodError(str(exc)) from None


# -- bounding spheres, culling, selection ------------------------------------------------


def bounding_sphere(mesh: SkinnedMesh, margin: float = 1.2) -> tuple[np.ndarray, float]:
    """Centre (3,) and radius of a sphere holding the bind-pose mesh, the radius
    enlarged by ``margin`` so that animated poses stay inside."""
    lo, hi = mesh.bounds
    c = 0.5 * (lo + hi)
    r = float(np.linalg.norm(mesh.vertices - c, axis=1).max())
    return c, r * margin


def frustum_planes(view_proj) -> np.ndarray:
    """(6, 4) unit planes (a, b, c, d), inside where ``a x + b y + c z + d >= 0``."""
    m = np.asarray(view_proj, np.float64)
    planes = np.stack([m[3] + m[0], m[3] - m[0], m[3] + m[1], m[3] - m[1], m[3] + m[2], m[3] - m[2]])
    return planes / np.linalg.norm(planes[:, :3], axis=1, keepdims=True)


def frustum_cull(view_proj, centers, radii) -> np.ndarray:
    """(N,) bool: True where the sphere (centre (N, 3), radius (N,) or scalar) touches
    the view frustum."""
    c = np.asarray(centers, np.float64).reshape(-1, 3)
    planes = frustum_planes(view_proj)
    # einsum, not a (N, 3) @ (3, 6) product: that one goes to multithreaded BLAS, which
    # stalls for tens of ms when other processes hold the cores
    d = np.einsum("ni,pi->np", c, planes[:, :3]) + planes[:, 3]
    return np.all(d >= -np.asarray(radii, np.float64).reshape(-1, 1), axis=1)


def projected_diameter(camera, centers, radii) -> np.ndarray:
    """(N,) pixels: the projected diameter of bounding spheres seen by ``camera``."""
    c = np.asarray(centers, np.float64).reshape(-1, 3)
    d = np.linalg.norm(c - np.asarray(camera.eye), axis=1)
    return 2.0 * np.asarray(radii, np.float64) * camera.focal_px / np.maximum(d, 1e-6)


def select_levels(camera, centers, radii, switch_pixels, cull: bool = True) -> np.ndarray:
    """(N,) int64 level of each instance: 0 when its projected diameter is at least
    ``switch_pixels[0]``, 1 below that and at least ``switch_pixels[1]``, ...; -1 for
    instances outside the view frustum (when ``cull``)."""
    px = projected_diameter(camera, centers, radii)
    thr = np.asarray(switch_pixels, np.float64)
    levels = (px[:, None] < thr[None, :]).sum(axis=1).astype(np.int64)
    if cull:
        levels[~frustum_cull(camera.view_proj, centers, radii)] = -1
    return levels
