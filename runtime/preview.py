"""A still front view of one avatar in its rest pose (the library's ``preview.png``,
``avatar rig --preview``), rendered headless with the same renderer as the crowd, and
the picture of a shape comparison (``avatar library compare --png``)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from avatars import Avatar

from .camera import Camera
from .gl import GLContext
from .lod import LodSettings, build_lods
from .renderer import Renderer, RenderSettings
from .skinning import instance_matrices, pose_bones


def render_preview(avatar: Avatar, size=(384, 512), yaw: float = 0.35) -> np.ndarray:
    """(H, W, 3) uint8: the avatar in its rest pose seen from the front (+Z side),
    turned ``yaw`` radians for depth cues, framed to its bounding box."""
    w, h = int(size[0]), int(size[1])
    lo, hi = avatar.mesh.bounds
    centre = (lo + hi) / 2.0
    extent = float(max(hi[1] - lo[1], (hi[0] - lo[0]) * h / w, 1e-3))
    return _still(avatar, centre, extent, float(hi[2] - lo[2]), (w, h), yaw, 0.12)


def render_portrait(avatar: Avatar, size: int = 512, yaw: float = 0.25) -> np.ndarray:
    """(size, size, 3) uint8: head and shoulders of the avatar in its rest pose from the
    front (+Z side), turned ``yaw`` radians: the thumbnail VRM applications list models
    by. Framed from the top of the head down to the shoulders (from the ``head`` joint;
    the top quarter of the body when there is none)."""
    v = avatar.mesh.vertices
    lo, hi = avatar.mesh.bounds
    top = float(hi[1])
    index = avatar.skeleton.index.get("head")
    if index is not None:
        head = avatar.skeleton.rest_positions[index].astype(np.float64)
        bottom = float(head[1]) - 1.1 * (top - float(head[1]))
    else:
        bottom = top - 0.25 * float(hi[1] - lo[1])
        head = np.array([(lo[0] + hi[0]) / 2.0, bottom, (lo[2] + hi[2]) / 2.0])
    near = v[:, 1] > bottom
    depth = float(np.ptp(v[near, 2])) if near.any() else float(hi[2] - lo[2])
    centre = np.array([head[0], (top + bottom) / 2.0, head[2]])
    return _still(avatar, centre, 1.1 * (top - bottom), depth, (size, size), yaw, 0.05)


def _still(avatar: Avatar, centre, extent: float, depth: float, size, yaw: float, rise: float) -> np.ndarray:
    """The avatar in its rest pose, looking at ``centre`` from the front with ``extent``
    metres of it filling the image's height (30 degree field of view)."""
    w, h = size
    fov = math.radians(30.0)
    distance = 0.62 * extent / math.tan(fov / 2.0) + depth
    eye = centre + distance * np.array([math.sin(yaw), rise, math.cos(yaw)])
    camera = Camera(eye=tuple(eye), target=tuple(centre), fov_y=fov, near=0.05,
                    far=10.0 * distance, size=(w, h))
    bones = pose_bones(avatar.skeleton, avatar.mesh.inverse_bind, avatar.skeleton.rest_rotation[None])
    with GLContext(w, h) as gl, Renderer(gl, RenderSettings(anisotropy=16.0)) as r:   # a still: the detail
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


def render_comparison(comparison, size=(480, 480), limit: float = 0.02) -> np.ndarray:
    """(H, 2 W + legend, 3) uint8: the later capture of an
    :class:`avatars.compare.ShapeComparison` from the front and from the back, coloured
    by its signed distance from the earlier one (:func:`avatars.compare.heat_colors`:
    red where it grew, blue where it shrank, saturated at ``limit`` metres), and a
    labelled colour bar from -limit to +limit."""
    from dataclasses import replace

    from avatars.compare import heat_colors
    from avatars.mesh import MaterialMaps

    after = comparison.after
    untextured = replace(after.mesh, colors=heat_colors(comparison.distance, limit), uv=None, texture=None,
                         base_color=(1.0, 1.0, 1.0, 1.0), maps=MaterialMaps(), alpha_cutoff=None)
    heat = replace(after, mesh=untextured)
    front = render_preview(heat, size, yaw=0.0)
    back = render_preview(heat, size, yaw=math.pi)
    from PIL import Image, ImageDraw

    h = front.shape[0]
    bar = np.zeros((h, 76, 3), np.uint8) + 255
    ramp = np.linspace(limit, -limit, h - 40)
    bar[20:h - 20, 8:24] = heat_colors(ramp, limit)[:, None, :3]
    img = Image.fromarray(bar)
    draw = ImageDraw.Draw(img)
    mm = limit * 1000
    for label, y in ((f"+{mm:g} mm", 20), ("0", h // 2), (f"-{mm:g} mm", h - 20)):
        draw.text((28, y - 6), label, fill=(40, 40, 40))
    return np.concatenate([front, back, np.asarray(img)], axis=1)
