"""Image helpers and settings shared by the render tests (the fixtures themselves are
in ``conftest_gl.py``: a test module loads them with ``pytest_plugins = ["conftest_gl"]``)."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from runtime import Camera, RenderSettings

SIZE = (320, 240)
#: Flat background, no ground or shadows: silhouettes are "depth < 1".
PLAIN = RenderSettings(ground=False, shadows=False, anisotropy=16.0)


# -- helpers ---------------------------------------------------------------------------


def front_camera(center=(0.0, 0.9, 0.0), distance=3.0, size=SIZE, height=None, side=False) -> Camera:
    """A camera looking at ``center`` horizontally from +Z (or +X with ``side``)."""
    c = np.asarray(center, np.float64)
    offset = np.array([distance, 0.0, 0.0]) if side else np.array([0.0, 0.0, distance])
    eye = c + offset
    if height is not None:
        eye[1] = height
    return Camera(eye=tuple(eye), target=tuple(c), size=size, near=0.05, far=200.0)


def silhouette(depth_window: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels where something was drawn (window depth < 1)."""
    return depth_window < 1.0


def iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


def boundary_band(mask: np.ndarray, px: int = 1) -> np.ndarray:
    """Pixels within ``px`` of the mask's boundary (inside or outside)."""
    st = ndimage.generate_binary_structure(2, 2)
    return ndimage.binary_dilation(mask, st, px) & ~ndimage.binary_erosion(mask, st, px)


def render_frame(renderer, camera, draws) -> tuple[np.ndarray, np.ndarray]:
    """Render one frame (``draws``: list of kwargs for Renderer.draw, each with a
    ``mesh`` and ``model``); returns colour (H, W, 3) and window depth (H, W)."""
    renderer.begin_frame(camera)
    for d in draws:
        d = dict(d)
        renderer.draw(d.pop("mesh"), d.pop("model"), **d)
    renderer.end_frame()
    return renderer.gl.read_color(), renderer.gl.read_depth()
