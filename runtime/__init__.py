"""The real-time runtime: instanced GPU skinning (glfw window or headless EGL), levels
of detail, baked animation. Depends on ``avatars`` and ``motions`` only (DESIGN.md).

Rendering entry points: :class:`GLContext` (context + offscreen frame),
:class:`Renderer` (meshes, baked clips, instanced draws), :class:`Camera`.
"""

from .baked import BakedAnimation, BakeError, bake_clips
from .camera import Camera, CameraError, FlyControls, OrbitControls
from .gl import GLContext, GLError, InputState, NoDisplayError, RenderError, check_error
from .lod import LodError, Lods, LodSettings, build_lods
from .renderer import FrameStats, FrameTimer, GpuBake, GpuMesh, Renderer, RenderSettings
from .skinning import cpu_skin, instance_matrices, pose_bones, skinning_matrices

__all__ = [
    "BakeError", "BakedAnimation", "Camera", "CameraError", "FlyControls", "FrameStats", "FrameTimer",
    "GLContext", "GLError", "GpuBake", "GpuMesh", "InputState", "LodError", "LodSettings", "Lods",
    "NoDisplayError", "OrbitControls", "RenderError", "RenderSettings", "Renderer", "bake_clips",
    "build_lods", "check_error", "cpu_skin", "instance_matrices", "pose_bones", "skinning_matrices",
]
