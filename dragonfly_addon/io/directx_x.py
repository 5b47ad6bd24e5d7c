"""DirectX ``.x`` in Blender: the core's bpy-free reader/writer through the scene bridge, with the axis conversion.

``.x`` files are Y-up (DirectX); the reader gives them right-handed with Z mirrored (docs/directx-x.md). Import turns
them to Blender's Z-up with the usual Forward/Up choice (default ``-Z`` forward, ``Y`` up, as Blender's FBX and OBJ
importers) and export turns back the same way, so import then export re-reads the same model.
"""

from __future__ import annotations

import numpy as np


def axis_rotation(forward: str, up: str, *, to_blender: bool) -> np.ndarray:
    """The 3x3 rotation from a file's ``forward``/``up`` axes to Blender's (``to_blender``) or back."""
    from bpy_extras.io_utils import axis_conversion

    if to_blender:
        matrix = axis_conversion(from_forward=forward, from_up=up)
    else:
        matrix = axis_conversion(to_forward=forward, to_up=up)
    return np.array(matrix, dtype=np.float64)


def import_x(context, filepath: str, *, axis_forward: str = "-Z", axis_up: str = "Y", strict: bool = False,
             messages: list[str] | None = None):
    """Read ``filepath`` and build it in ``context``'s scene; returns the armature object."""
    from ..core.formats import directx_x
    from .model import model_to_scene

    messages = messages if messages is not None else []
    model = directx_x.read_x(filepath, strict=strict, messages=messages)
    model = directx_x.rotate_model(model, axis_rotation(axis_forward, axis_up, to_blender=True))
    return model_to_scene(context, model, warnings=messages)


def export_x(context, filepath: str, armature_obj=None, *, axis_forward: str = "-Z", axis_up: str = "Y",
             file_format: str = "text", extras: bool = True, messages: list[str] | None = None):
    """Write ``armature_obj`` (default: the active armature or the armature deforming the active mesh) with the
    meshes it deforms and its actions to ``filepath``; returns the model written."""
    from ..core.formats import directx_x
    from .armature import find_armature
    from .model import armature_to_model

    messages = messages if messages is not None else []
    armature_obj = armature_obj if armature_obj is not None else find_armature(context)
    model, report = armature_to_model(armature_obj, context=context)
    messages.extend(report.warnings)
    model = directx_x.rotate_model(model, axis_rotation(axis_forward, axis_up, to_blender=False))
    directx_x.write_x(model, filepath, format=file_format, extras=extras, messages=messages)
    return model
