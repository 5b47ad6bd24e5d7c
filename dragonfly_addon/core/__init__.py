"""Dragonfly core: key-frame skeletal animation in numpy, importable with no Blender.

Conventions: column vectors (``p' = M @ p``, ``M[..., :3, 3]`` is translation), quaternions ``(x, y, z, w)``,
seconds. Every job accepts leading batch axes, so one call animates a crowd.

The modules directly in this package are the base: data (skeleton, animation, model) and the runtime jobs
(sampling, blending, pose, skinning, bounds, picking). Above the base, each room imports only downwards:
``offline/`` (reduction, compression encoder), ``formats/`` (the file-format registry, .dfly, BVH, .x),
``editor/`` (the model adapter), ``runtime/`` (message-based threads) and ``cli/`` (the ``dragonfly`` command).
The names below are the library's public face, re-exported from wherever they live.
"""

from .animation import CHANNELS, Channel, Interpolation, LoopMode, Take, Track
from .blending import AdditiveLayer, BoneOverride, blend, make_additive
from .bounds import animated_bounding_sphere, bone_spheres, bounding_sphere
from .compressed import encoding
from .errors import DragonflyEditError, DragonflyError, DragonflyFormatError, DragonflyValidationError
from .formats import FORMATS, dfly, read_model, register_format, write_model
from .formats.dfly import load, save
from .ik import AimIKJob, TwoBoneIKJob
from .model import AnimatedModel, Geometry, Material
from .offline import BoneMap, apply_root_motion, bone_map, extract_root_motion, retarget
from .offline.compression import CompressionReport, compress
from .offline.reduction import ReductionReport, reduce
from .pose import bind_pose, final_poses, local_matrices, pose_palette, rest_to_root, sample_palette, to_root
from .sampling import LocalPose, compile_take, sample
from .skeleton import Skeleton, reorder_parent_first
from .skinning import skin

__all__ = [
    "CHANNELS",
    "FORMATS",
    "AdditiveLayer",
    "AimIKJob",
    "AnimatedModel",
    "BoneMap",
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
    "TwoBoneIKJob",
    "animated_bounding_sphere",
    "apply_root_motion",
    "bind_pose",
    "blend",
    "bone_map",
    "bone_spheres",
    "bounding_sphere",
    "compile_take",
    "compress",
    "dfly",
    "encoding",
    "extract_root_motion",
    "final_poses",
    "load",
    "local_matrices",
    "make_additive",
    "pose_palette",
    "read_model",
    "reduce",
    "register_format",
    "reorder_parent_first",
    "rest_to_root",
    "retarget",
    "sample",
    "sample_palette",
    "save",
    "skin",
    "to_root",
    "write_model",
]
