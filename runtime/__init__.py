"""The real-time runtime: instanced GPU skinning (glfw window or headless EGL), levels
of detail, baked animation. Depends on ``avatars`` and ``motions`` only (DESIGN.md).

Rendering entry points: :class:`GLContext` (context + offscreen frame),
:class:`Renderer` (meshes, baked clips, instanced draws), :class:`Camera`.
Crowds: :class:`Population` (avatars from the library or glTF, clips retargeted once),
:class:`CrowdScene` (steering, locomotion, foot-plant IK, gaze, draws). Applications
the command line calls: :func:`play`, :func:`crowd`, :func:`bench_runtime`.
"""

from avatars.skinning import SKINNING_METHODS, dual_quaternions

from .animation import AnimationError, AnimationSettings, LocomotionClips  # noqa: I001 (after rendering)
from .app import AppError, Recorder, bench_runtime, crowd, play
from .baked import BakedAnimation, BakeError, bake_clips
from .camera import Camera, CameraError, FlyControls, OrbitControls
from .crowd import Crowd, CrowdError, SteeringSettings
from .footplant import FootPlanter, FootPlantError, FootPlantSettings
from .gaze import GazeController, GazeError, GazeRig, GazeSettings
from .gl import GLContext, GLError, InputState, NoDisplayError, RenderError, check_error
from .locomotion import Locomotion, LocomotionError, LocomotionSettings
from .lod import LodError, Lods, LodSettings, build_lods
from .population import Kind, Population, PopulationError, RetargetCache, load_gltf_kind, mannequin_avatar
from .renderer import FrameStats, FrameTimer, GpuBake, GpuMesh, Renderer, RenderSettings
from .scene import CrowdScene, HeightField, MovingTarget, SceneError, SceneSettings
from .skinning import cpu_skin, instance_matrices, pose_bones, skinning_matrices

__all__ = [
    "BakeError", "BakedAnimation", "Camera", "CameraError", "FlyControls", "FrameStats", "FrameTimer",
    "GLContext", "GLError", "GpuBake", "GpuMesh", "InputState", "LodError", "LodSettings", "Lods",
    "NoDisplayError", "OrbitControls", "RenderError", "RenderSettings", "Renderer", "bake_clips",
    "SKINNING_METHODS", "build_lods", "check_error", "cpu_skin", "dual_quaternions", "instance_matrices",
    "pose_bones", "skinning_matrices",
    # crowds and applications
    "AnimationError", "AnimationSettings", "AppError", "Crowd", "CrowdError", "CrowdScene", "FootPlantError",
    "FootPlantSettings", "FootPlanter", "GazeController", "GazeError", "GazeRig", "GazeSettings",
    "HeightField",
    "Kind", "Locomotion", "LocomotionClips", "LocomotionError", "LocomotionSettings", "MovingTarget",
    "Population", "PopulationError", "Recorder", "RetargetCache", "SceneError", "SceneSettings",
    "SteeringSettings", "bench_runtime", "crowd", "load_gltf_kind", "mannequin_avatar", "play",
]
