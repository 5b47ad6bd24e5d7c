"""Editor room: the thesis's model adapter (original takes + delta layers) and its serialisation; no bpy.

Operators in the Blender extension edit through :class:`ModelAdapter`; the .blend storage of its state lives in
``dragonfly_addon.io`` (the Blender side), which calls the ``encode_*`` / ``decode_*`` functions here.
"""

from .adapter import (
    KEY_TOLERANCE,
    EditTake,
    ModelAdapter,
    combine,
    decode_delta,
    decode_skeleton,
    decode_take,
    encode_delta,
    encode_skeleton,
    encode_take,
)

__all__ = ["KEY_TOLERANCE", "EditTake", "ModelAdapter", "combine", "decode_delta", "decode_skeleton", "decode_take",
           "encode_delta", "encode_skeleton", "encode_take"]
