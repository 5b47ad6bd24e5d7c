"""Editor room: the thesis's model adapter (original takes + delta, and named sparse delta layers with ranges and
falloff, :mod:`.layers`) and its serialisation; no bpy.

Operators in the Blender extension edit through :class:`ModelAdapter`; the .blend storage of its state lives in
``dragonfly_addon.io.editor_store`` (the Blender side), which stores the strings of :mod:`.serialisation`.
"""

from .adapter import KEY_TOLERANCE, EditTake, ModelAdapter, combine
from .layers import Layer, LayerStack
from .serialisation import (
    decode_delta,
    decode_layers,
    decode_skeleton,
    decode_take,
    delta_to_text,
    encode_delta,
    encode_skeleton,
    encode_take,
    skeleton_from_text,
    skeleton_to_text,
    take_from_text,
    take_to_text,
)

__all__ = ["KEY_TOLERANCE", "EditTake", "Layer", "LayerStack", "ModelAdapter", "combine", "decode_delta",
           "decode_layers", "decode_skeleton", "decode_take",
           "delta_to_text", "encode_delta", "encode_skeleton", "encode_take", "skeleton_from_text",
           "skeleton_to_text", "take_from_text", "take_to_text"]
