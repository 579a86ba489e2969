"""A still front view of one avatar in its rest pose (the library's ``preview.png``,
``avatar rig --preview``), rendered headless with the same renderer as the crowd."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from avatars import Avatar

from .camera import Camera
from .gl import GLContext
from .lod import LodSettings, build_lods
from .renderer import Renderer
from .skinning import instance_matrices, pose_bones


def render_preview(avatar: Avatar, size=(384, 512), yaw: float = 0.35) -> np.ndarray:
    """(H, W, 3) uint8: the avatar in its rest pose seen from the front (+Z side),
    turned ``yaw`` radians for depth cues, framed to its bounding box."""
    w, h = int(size[0]), int(size[1])
    lo, hi = avatar.mesh.bounds
    centre = (lo + hi) / 2.0
    extent = float(max(hi[1] - lo[1], (hi[0] - lo[0]) * h / w, 1e-3))
    fov = math.radians(30.0)
    distance = 0.62 * extent / math.tan(fov / 2.0) + float(hi[2] - lo[2])
    eye = centre + distance * np.array([math.sin(yaw), 0.12, math.cos(yaw)])
    camera = Camera(eye=tuple(eye), target=tuple(centre), fov_y=fov, near=0.05,
                    far=10.0 * distance, size=(w, h))
    bones = pose_bones(avatar.skeleton, avatar.mesh.inverse_bind, avatar.skeleton.rest_rotation[None])
    with GLContext(w, h) as gl, Renderer(gl) as r:
        mesh = r.add_mesh(build_lods(avatar.mesh, LodSettings(ratios=(1.0,))))
        r.begin_frame(camera)
        r.draw(mesh, instance_matrices(np.zeros((1, 3))), bones=bones, levels=np.zeros(1, int))
        r.end_frame()
        return gl.read_color()


def write_preview(avatar: Avatar, path, size=(384, 512)) -> Path:
    """Render :func:`render_preview` to a PNG at ``path``."""
    from PIL import Image

    path = Path(path)
    Image.fromarray(render_preview(avatar, size)).save(path)
    return path
