"""Dragonfly core: key-frame skeletal animation in numpy, importable with no Blender.

Conventions: column vectors (``p' = M @ p``, ``M[..., :3, 3]`` is translation), quaternions ``(x, y, z, w)``,
seconds. Every job accepts leading batch axes, so one call animates a crowd.
"""

from .animation import CHANNELS, Channel, Interpolation, LoopMode, Take, Track
from .blending import AdditiveLayer, BoneOverride, blend, make_additive
from .bounds import animated_bounding_sphere, bone_spheres, bounding_sphere
from .compression import CompressionReport, compress, encoding
from .dfly import load, save
from .errors import DragonflyEditError, DragonflyError, DragonflyFormatError, DragonflyValidationError
from .model import AnimatedModel, Geometry, Material
from .pose import bind_pose, final_poses, local_matrices, pose_palette, rest_to_root, sample_palette, to_root
from .reduction import ReductionReport, reduce
from .sampling import LocalPose, compile_take, sample
from .skeleton import Skeleton, reorder_parent_first
from .skinning import skin

__all__ = [
    "CHANNELS",
    "AdditiveLayer",
    "AnimatedModel",
    "BoneOverride",
    "Channel",
    "CompressionReport",
    "DragonflyEditError",
    "DragonflyError",
    "DragonflyFormatError",
    "DragonflyValidationError",
    "Geometry",
    "Interpolation",
    "LocalPose",
    "LoopMode",
    "Material",
    "ReductionReport",
    "Skeleton",
    "Take",
    "Track",
    "animated_bounding_sphere",
    "bind_pose",
    "blend",
    "bone_spheres",
    "bounding_sphere",
    "compile_take",
    "compress",
    "encoding",
    "final_poses",
    "load",
    "local_matrices",
    "make_additive",
    "pose_palette",
    "reduce",
    "reorder_parent_first",
    "rest_to_root",
    "sample",
    "sample_palette",
    "save",
    "skin",
    "to_root",
]
