"""Offline room: optimisers that build data (key-frame reduction, the compression encoder); no bpy.

Like ozz's ``offline/``: nothing in the runtime jobs (the core's base) imports this room.
"""

from .compression import CompressionReport, compress
from .reduction import ReductionReport, reduce

__all__ = ["CompressionReport", "ReductionReport", "compress", "reduce"]
