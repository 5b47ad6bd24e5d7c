"""Offline room: optimisers that build data (key-frame reduction, the compression encoder, retargeting); no bpy.

Like ozz's ``offline/``: nothing in the runtime jobs (the core's base) imports this room.
"""

from .compression import CompressionReport, compress
from .models import compress_model, reduce_model
from .reduction import ReductionReport, reduce

from .bone_map import BoneMap, bone_map  # noqa: E402  (appended: retargeting)
from .retarget import RetargetReport, retarget  # noqa: E402
from .root_motion import RootMotion, apply_root_motion, extract_root_motion  # noqa: E402

__all__ = ["CompressionReport", "ReductionReport", "compress", "compress_model", "reduce", "reduce_model",
           "BoneMap", "RetargetReport", "RootMotion", "apply_root_motion", "bone_map", "extract_root_motion",
           "retarget"]
