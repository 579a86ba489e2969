"""Pixel checks shared by the application tests: what the empty scene looks like from a
camera, and how many characters change the pixels where they stand."""

from __future__ import annotations

import numpy as np
from PIL import Image

from runtime import GLContext, Renderer


def empty_frame(camera):
    with GLContext(*camera.size) as gl, Renderer(gl) as r:
        r.begin_frame(camera)
        r.end_frame()
        return gl.read_color()


def characters_seen(frame, empty, camera, positions, height=1.6, box=4):
    """How many characters change the pixels around their projected middle."""
    mid = np.asarray(positions, np.float64) + [0.0, 0.5 * height, 0.0]
    px, depth = camera.project(mid)
    diff = np.abs(frame.astype(int) - empty.astype(int)).max(axis=2) > 24
    h, w = diff.shape
    seen = 0
    for (x, y), d in zip(px, depth):
        if d <= 0 or not (box <= x < w - box and box + 20 <= y < h - box):
            continue
        xi, yi = int(x), int(y)
        if diff[yi - box:yi + box + 1, xi - box:xi + box + 1].any():
            seen += 1
    return seen


def frames_of(folder):
    return [np.asarray(Image.open(p).convert("RGB")) for p in sorted(folder.glob("*.png"))]
