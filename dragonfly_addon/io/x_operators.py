"""File > Import / Export > DirectX (.x): Dragonfly's bpy-free ``.x`` reader/writer through the scene bridge.

``.x`` files are Y-up (DirectX); the reader gives them right-handed with Z mirrored (docs/directx-x.md). The
operators turn them to Blender's Z-up with the usual Forward/Up options (default ``-Z`` forward, ``Y`` up, as
Blender's FBX and OBJ importers), and export turns back the same way, so import then export re-reads the same model.
"""

import bpy
import numpy as np
from bpy.props import BoolProperty, EnumProperty, StringProperty
from bpy_extras.io_utils import ExportHelper, ImportHelper, axis_conversion, orientation_helper

from ..core.errors import DragonflyError
from ..core.formats import directx_x


def _rotation(forward: str, up: str, *, to_blender: bool) -> np.ndarray:
    if to_blender:
        matrix = axis_conversion(from_forward=forward, from_up=up)
    else:
        matrix = axis_conversion(to_forward=forward, to_up=up)
    return np.array(matrix, dtype=np.float64)


def import_x(context, filepath: str, *, axis_forward: str = "-Z", axis_up: str = "Y", strict: bool = False,
             messages: list[str] | None = None):
    """Read ``filepath`` and build it in ``context``'s scene; returns the armature object."""
    from .core_to_scene import model_to_scene

    messages = messages if messages is not None else []
    model = directx_x.read_x(filepath, strict=strict, messages=messages)
    model = directx_x.rotate_model(model, _rotation(axis_forward, axis_up, to_blender=True))
    return model_to_scene(context, model, warnings=messages)


def export_x(context, filepath: str, armature_obj=None, *, axis_forward: str = "-Z", axis_up: str = "Y",
             file_format: str = "text", extras: bool = True, messages: list[str] | None = None):
    """Write ``armature_obj`` (default: the active armature or the armature deforming the active mesh) with the
    meshes it deforms and its actions to ``filepath``; returns the model written."""
    from .scene_to_core import armature_to_model, find_armature

    messages = messages if messages is not None else []
    armature_obj = armature_obj if armature_obj is not None else find_armature(context)
    model, report = armature_to_model(armature_obj, context=context)
    messages.extend(getattr(report, "warnings", []) or [])
    model = directx_x.rotate_model(model, _rotation(axis_forward, axis_up, to_blender=False))
    directx_x.write_x(model, filepath, format=file_format, extras=extras, messages=messages)
    return model


def _report_messages(operator, messages: list[str]) -> None:
    for message in messages[:20]:
        operator.report({"WARNING"}, message)
    if len(messages) > 20:
        operator.report({"WARNING"}, f"... and {len(messages) - 20} more notes (see the console)")
        for message in messages[20:]:
            print(f"Dragonfly .x: {message}")


@orientation_helper(axis_forward="-Z", axis_up="Y")
class DRAGONFLY_OT_import_x(bpy.types.Operator, ImportHelper):
    """Import a DirectX .x model (frames, skinned mesh, materials, animation sets) as an armature and mesh"""

    bl_idname = "dragonfly.import_x"
    bl_label = "Import DirectX (.x)"
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012 (Blender reads this class attribute)

    filename_ext = ".x"
    filter_glob: StringProperty(default="*.x", options={"HIDDEN"})
    strict: BoolProperty(
        name="Strict",
        description="Refuse files whose skin or animation names frames they never define, instead of adding "
                    "static bones for them and dropping such animations",
        default=False,
    )

    def execute(self, context):
        messages: list[str] = []
        try:
            import_x(context, self.filepath, axis_forward=self.axis_forward, axis_up=self.axis_up,
                     strict=self.strict, messages=messages)
        except DragonflyError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        _report_messages(self, messages)
        return {"FINISHED"}


@orientation_helper(axis_forward="-Z", axis_up="Y")
class DRAGONFLY_OT_export_x(bpy.types.Operator, ExportHelper):
    """Export the active armature, the meshes it deforms and its actions as a text DirectX .x file"""

    bl_idname = "dragonfly.export_x"
    bl_label = "Export DirectX (.x)"
    bl_options = {"REGISTER"}  # noqa: RUF012 (Blender reads this class attribute)

    filename_ext = ".x"
    filter_glob: StringProperty(default="*.x", options={"HIDDEN"})
    file_format: EnumProperty(
        name="Format",
        description="How the .x file is encoded",
        items=(("text", "Text", "Readable text (xof txt)"),
               ("binary", "Binary", "Binary tokens with 64-bit floats (xof bin)"),
               ("compressed_text", "Compressed Text", "MSZIP-compressed text (xof tzip)"),
               ("compressed_binary", "Compressed Binary", "MSZIP-compressed binary (xof bzip)")),
        default="text",
    )
    extras: BoolProperty(
        name="Dragonfly Extras",
        description="Also store what .x cannot (take start, duration, loop mode, bone order) in an object other "
                    "readers skip",
        default=True,
    )

    @classmethod
    def poll(cls, context):
        from .scene_to_core import find_armature

        try:
            find_armature(context)
        except DragonflyError as exc:
            cls.poll_message_set(str(exc))
            return False
        return True

    def execute(self, context):
        messages: list[str] = []
        try:
            export_x(context, self.filepath, axis_forward=self.axis_forward, axis_up=self.axis_up,
                     file_format=self.file_format, extras=self.extras, messages=messages)
        except DragonflyError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        _report_messages(self, messages)
        return {"FINISHED"}


def menu_import(self, context):
    self.layout.operator(DRAGONFLY_OT_import_x.bl_idname, text="DirectX (.x)")


def menu_export(self, context):
    self.layout.operator(DRAGONFLY_OT_export_x.bl_idname, text="DirectX (.x)")


classes = (DRAGONFLY_OT_import_x, DRAGONFLY_OT_export_x)
_register_classes, _unregister_classes = bpy.utils.register_classes_factory(classes)


def register() -> None:
    _register_classes()
    bpy.types.TOPBAR_MT_file_import.append(menu_import)
    bpy.types.TOPBAR_MT_file_export.append(menu_export)


def unregister() -> None:
    bpy.types.TOPBAR_MT_file_export.remove(menu_export)
    bpy.types.TOPBAR_MT_file_import.remove(menu_import)
    _unregister_classes()
