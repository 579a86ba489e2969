"""Automatic rigging of humanoid meshes: depth-carved voxels, an anatomically guided
fit of the canonical humanoid skeleton, and skinning weights (bone heat or geodesic
voxel binding) on the original mesh. Entry point: :func:`rig_mesh`."""

from .rig import RigReport, RigSettings, frame_rotation, load_mesh, rig_mesh
from .skeleton_fit import FitSettings, RigError, SkeletonFit, fit_skeleton
from .voxels import VoxelError, VoxelGrid, VoxelSettings, voxelize
from .weights import WeightError, WeightSettings, compute_weights

__all__ = ["FitSettings", "RigError", "RigReport", "RigSettings", "SkeletonFit", "VoxelError",
           "VoxelGrid", "VoxelSettings", "WeightError", "WeightSettings", "compute_weights",
           "fit_skeleton", "frame_rotation", "load_mesh", "rig_mesh", "voxelize"]
