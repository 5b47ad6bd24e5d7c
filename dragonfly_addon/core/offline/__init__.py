"""Offline room: optimisers that build data (key-frame reduction, the compression encoder, retargeting); no bpy.

Like ozz's ``offline/``: nothing in the runtime jobs (the core's base) imports this room.
"""

from .bone_map import BoneMap, bone_map
from .compression import CompressionReport, compress
from .models import compress_model, reduce_model
from .reduction import ReductionReport, reduce
from .retarget import RetargetReport, retarget
from .root_motion import RootMotion, apply_root_motion, extract_root_motion

__all__ = [
    "BoneMap",
    "CompressionReport",
    "ReductionReport",
    "RetargetReport",
    "RootMotion",
    "apply_root_motion",
    "bone_map",
    "compress",
    "compress_model",
    "extract_root_motion",
    "reduce",
    "reduce_model",
    "retarget",
]
