"""Ground removal for one range scan of a person standing in the capture area.

Steps (issue 5 item 6; the seed method's section 3.1):

1. back-project the scan's valid pixels to world points (its pose: camera-to-world);
2. find the floor: RANSAC planes (Open3D ``segment_plane``) on a subsample, largest
   first, up to ``max_planes`` of them (stopping at the first qualifying plane with
   hardly any points below it); the floor is the lowest plane whose normal is within
   ``max_tilt`` of the up direction (world +y from the pose, or an accelerometer
   reading given in the camera frame) and that has enough inliers; it is then refined
   by least squares on its inliers among all points;
3. remove the floor and everything below it: every point at most ``margin`` above the
   plane goes (the shoes lose at most ``margin`` of their height);
4. crop to the capture cylinder: ``radius`` around the turning axis (a vertical line
   through ``axis`` = (x, z) in the world, perpendicular to the fitted floor) and up to
   ``height`` above the floor;
5. keep the largest connected component: pixels are linked to their 8-neighbours when
   the two points are less than ``link_distance`` apart in 3D (scipy.sparse.csgraph), so
   an arm in front of the torso stays with the body (through the shoulder) while
   anything standing apart does not.

The result is the same scan with depth zeroed (and masked) outside the subject, the
fitted plane, counts of what each step removed, and the camera pose corrected so the
fitted floor is exactly y = 0 with normal +y (:attr:`GroundResult.levelled_pose`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .scan import RangeScan, backproject


class GroundError(ValueError):
    """Ground removal cannot run on its input or finds no floor / no subject."""


@dataclass(frozen=True)
class GroundSettings:
    """Settings of :func:`remove_ground` (metres, radians).

    distance_threshold: RANSAC inlier distance to the plane (1 cm).
    ransac_n, iterations: points per RANSAC hypothesis and hypotheses per plane.
    max_points: RANSAC runs on an even subsample of at most this many points.
    max_planes: planes tried, largest first, while looking for the floor.
    max_tilt: the floor's normal lies within this of the up direction (15 degrees; the
        Kinect's accelerometer is good to about 1-3 degrees).
    min_floor_fraction: the floor needs at least this fraction of the valid pixels.
    margin: everything at most this far above the floor is removed (8 mm: at least 5
        sigma of a fused scan's ~1.5 mm noise, and under the 1 cm of shoe we may lose).
    radius, height: the capture cylinder around the turning axis, from the floor up.
    axis: (x, z) world position of the (vertical) turning axis.
    link_distance: 3D distance under which neighbouring pixels belong to one component
        (10 cm: at 3 m a pixel covers 5 mm, and on a surface seen at 85 degrees, such as
        the inner side of a shoe, neighbouring pixels lie 5-6 cm apart).
    seed: RANSAC seed (Open3D's global generator), for reproducible results.
    """

    distance_threshold: float = 0.01
    ransac_n: int = 3
    iterations: int = 1000
    max_points: int = 20000
    max_planes: int = 4
    max_tilt: float = float(np.radians(15.0))
    min_floor_fraction: float = 0.02
    margin: float = 0.008
    radius: float = 0.6
    height: float = 2.3
    axis: tuple[float, float] = (0.0, 0.0)
    link_distance: float = 0.1
    seed: int = 0

    def __post_init__(self):
        for name in ("distance_threshold", "radius", "height", "link_distance"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise GroundError(f"ground settings: {name} must be > 0, got {v}")
        if not (0 <= self.margin < self.height):
            raise GroundError(f"ground settings: margin must be in [0, height), got {self.margin}")
        if not (0 < self.max_tilt < np.pi / 2):
            raise GroundError(f"ground settings: max_tilt must be in (0, pi/2), got {self.max_tilt}")
        if self.max_planes < 1 or self.iterations < 1 or self.ransac_n < 3:
            raise GroundError(f"ground settings: max_planes {self.max_planes}, iterations {self.iterations} "
                              f"and ransac_n {self.ransac_n} must be >= 1, >= 1 and >= 3")


@dataclass(frozen=True, eq=False)
class GroundResult:
    """What :func:`remove_ground` found and kept.

    scan: the input scan with depth zeroed and masked outside the subject.
    plane: (4,) world plane ``(a, b, c, d)``, unit normal pointing up: the height of a
        point p above the floor is ``a x + b y + c z + d``.
    floor_inliers: floor points found (within ``distance_threshold``); floor_rms: their
        RMS distance to the refined plane (metres); tilt: the angle between the floor's
        normal and the up direction used (radians).
    removed_floor / removed_outside / removed_components: valid pixels removed at or below
        ``margin``, outside the capture cylinder, and in smaller components.
    levelled_pose: the scan's pose corrected (smallest rotation about the floor point
        below the camera, then a vertical shift) so the fitted floor is y = 0, normal +y.
    wall_s: seconds.
    """

    scan: RangeScan
    plane: np.ndarray
    floor_inliers: int
    floor_rms: float
    tilt: float
    removed_floor: int
    removed_outside: int
    removed_components: int
    levelled_pose: np.ndarray
    wall_s: float

    @property
    def kept(self) -> int:
        return self.scan.valid_count


def _fit_plane(p: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plane (unit normal, offset) through points ``(N, 3)``."""
    c = p.mean(axis=0)
    _, _, vt = np.linalg.svd(p - c, full_matrices=False)
    n = vt[2]
    return n, -float(n @ c)


def find_floor(points: np.ndarray, up: np.ndarray, settings: GroundSettings | None = None,
               what: str = "scan") -> tuple[np.ndarray, np.ndarray]:
    """The floor plane ``(4,)`` (normal toward ``up``) among world ``points`` (N, 3) and the
    boolean inlier mask (N,). Raises GroundError when no plane qualifies."""
    import open3d as o3d

    s = settings or GroundSettings()
    p = np.asarray(points, np.float64)
    up = np.asarray(up, np.float64)
    up = up / np.linalg.norm(up)
    n_all = len(p)
    if n_all < max(s.ransac_n, 10):
        raise GroundError(f"{what}: {n_all} valid points, too few to find a floor")
    step = max(1, int(np.ceil(n_all / s.max_points)))
    sub = p[::step]
    o3d.utility.random.seed(s.seed)
    remaining = np.arange(len(sub))
    candidates = []
    tried = []
    for _ in range(s.max_planes):
        if len(remaining) < max(s.ransac_n, 10):
            break
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(sub[remaining]))
        abcd, inl = pc.segment_plane(s.distance_threshold, s.ransac_n, s.iterations)
        inl = np.asarray(inl, np.int64)
        n = np.asarray(abcd[:3], np.float64)
        norm = np.linalg.norm(n)
        n, d = n / norm, float(abcd[3]) / norm
        if n @ up < 0:
            n, d = -n, -d
        tilt = float(np.arccos(np.clip(n @ up, -1, 1)))
        frac = len(inl) * step / n_all
        tried.append((np.degrees(tilt), frac))
        if tilt <= s.max_tilt and frac >= s.min_floor_fraction:
            candidates.append((n, d, sub[remaining[inl]]))
            # Nothing much below it: it is the lowest horizontal plane, stop looking.
            if np.count_nonzero(sub @ n + d < -3 * s.distance_threshold) < s.min_floor_fraction * len(sub):
                break
        remaining = np.delete(remaining, inl)
    if not candidates:
        desc = ", ".join(f"{t:.1f} deg / {100 * f:.1f} %" for t, f in tried)
        raise GroundError(f"{what}: no floor: none of the {len(tried)} largest planes (tilt from up / share "
                          f"of points: {desc}) is within {np.degrees(s.max_tilt):.1f} deg of up with at "
                          f"least {100 * s.min_floor_fraction:.1f} % of the points")
    # The floor is the lowest qualifying plane (a table top or a step is above it).
    heights = [float(np.median(c[2] @ up)) for c in candidates]
    n, d, _ = candidates[int(np.argmin(heights))]
    # Refine on all points: least squares on the inliers, twice (the second with the
    # refined plane's inliers).
    for _ in range(2):
        inl = np.abs(p @ n + d) <= s.distance_threshold
        n2, d2 = _fit_plane(p[inl])
        if n2 @ up < 0:
            n2, d2 = -n2, -d2
        n, d = n2, d2
    inl = np.abs(p @ n + d) <= s.distance_threshold
    return np.r_[n, d], inl


def level_pose(pose: np.ndarray, plane: np.ndarray) -> np.ndarray:
    """The camera pose corrected so that ``plane`` (world, unit normal up) becomes y = 0
    with normal +y: the smallest rotation taking the normal to +y, about the plane's
    point below the camera, then a vertical shift."""
    n, d = np.asarray(plane[:3], np.float64), float(plane[3])
    y = np.array([0.0, 1.0, 0.0])
    c = np.asarray(pose, np.float64)[:3, 3]
    foot = c - (n @ c + d) * n        # the plane's point below the camera
    v = np.cross(n, y)
    s, cth = np.linalg.norm(v), float(n @ y)
    if s < 1e-12:
        r = np.eye(3)
    else:
        k = v / s
        kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        r = np.eye(3) + s * kx + (1 - cth) * (kx @ kx)
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = foot - r @ foot
    m[1, 3] -= foot[1]                # the rotated floor point goes to y = 0
    return m @ pose


def remove_ground(scan: RangeScan, settings: GroundSettings | None = None,
                  up_camera=None) -> GroundResult:
    """Remove the floor, crop to the capture cylinder and keep the subject (module doc).

    up_camera: the up direction in the camera frame, e.g. from the sensor's accelerometer
    (at rest it reads the reaction to gravity, which points up); None uses world +y
    through the scan's pose.
    """
    t0 = time.perf_counter()
    s = settings or GroundSettings()
    if not isinstance(scan, RangeScan):
        raise GroundError(f"remove_ground: expected a RangeScan, got {type(scan).__name__}")
    what = f"scan {scan.name!r}"
    if scan.valid_count == 0:
        raise GroundError(f"{what}: 0 valid depth pixels")
    pose = scan.pose
    if up_camera is None:
        up = np.array([0.0, 1.0, 0.0])
    else:
        u = np.asarray(up_camera, np.float64)
        if u.shape != (3,) or not np.all(np.isfinite(u)) or np.linalg.norm(u) < 1e-9:
            raise GroundError(f"{what}: up_camera must be a finite non-zero 3-vector, got {u.tolist()}")
        up = pose[:3, :3] @ (u / np.linalg.norm(u))
    h, w = scan.shape
    valid = scan.valid
    pix = scan.pixel_index
    pts = scan.points("world")
    plane, inliers = find_floor(pts, up, s, what)
    n, d = plane[:3], plane[3]
    floor_rms = float(np.sqrt(np.mean((pts[inliers] @ n + d) ** 2)))
    tilt = float(np.arccos(np.clip(n @ up, -1, 1)))

    height = pts @ n + d
    above = height > s.margin
    a = np.array([s.axis[0], 0.0, s.axis[1]])
    q = pts - a
    q_h = q - np.outer(q @ n, n)
    inside = (np.linalg.norm(q_h, axis=1) <= s.radius) & (height <= s.height)
    keep = above & inside
    removed_floor = int(np.count_nonzero(~above))
    removed_outside = int(np.count_nonzero(above & ~inside))
    if not np.any(keep):
        raise GroundError(f"{what}: nothing left above the floor inside the capture cylinder "
                          f"(radius {s.radius} m, height {s.height} m around x = {s.axis[0]}, "
                          f"z = {s.axis[1]}): "
                          f"{removed_floor} floor/below pixels, {removed_outside} outside")

    # Largest connected component over 8-neighbour links shorter than link_distance.
    kept_img = np.zeros(h * w, bool)
    kept_img[pix[keep]] = True
    kept_img = kept_img.reshape(h, w)
    p_cam = backproject(np.where(kept_img, scan.depth, 0), scan.intrinsics)
    ids = -np.ones((h, w), np.int64)
    ids[kept_img] = np.arange(int(kept_img.sum()))
    rows, cols = [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        r0, r1 = max(0, -dr), h - max(0, dr)
        c0, c1 = max(0, -dc), w - max(0, dc)
        a_ids = ids[r0:r1, c0:c1]
        b_ids = ids[r0 + dr:r1 + dr, c0 + dc:c1 + dc]
        dist = np.linalg.norm(p_cam[r0:r1, c0:c1] - p_cam[r0 + dr:r1 + dr, c0 + dc:c1 + dc], axis=-1)
        link = (a_ids >= 0) & (b_ids >= 0) & (dist < s.link_distance)
        rows.append(a_ids[link])
        cols.append(b_ids[link])
    m = int(kept_img.sum())
    graph = coo_matrix((np.ones(sum(len(r) for r in rows)), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(m, m))
    _, comp = connected_components(graph, directed=False)
    sizes = np.bincount(comp)
    main = comp == int(np.argmax(sizes))
    final = np.zeros(h * w, bool)
    final[np.flatnonzero(kept_img.ravel())[main]] = True
    final = final.reshape(h, w) & valid
    removed_components = int(m - main.sum())
    return GroundResult(scan=scan.with_mask(final), plane=plane, floor_inliers=int(inliers.sum()),
                        floor_rms=floor_rms, tilt=tilt, removed_floor=removed_floor,
                        removed_outside=removed_outside, removed_components=removed_components,
                        levelled_pose=level_pose(pose, plane), wall_s=time.perf_counter() - t0)


def floor_height(points_world: np.ndarray, plane: np.ndarray) -> np.ndarray:
    """Heights ``(N,)`` of world points above a plane ``(a, b, c, d)`` (unit normal)."""
    p = np.asarray(points_world, np.float64)
    return p @ np.asarray(plane[:3], np.float64) + float(plane[3])


__all__ = ["GroundError", "GroundResult", "GroundSettings", "find_floor", "floor_height", "level_pose",
           "remove_ground"]
