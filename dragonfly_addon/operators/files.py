"""File > Import / File > Export operators and menu entries: "Dragonfly (.dfly)" and "DirectX (.x)".

Thin: each reads its properties, calls :mod:`dragonfly_addon.io` (``files`` dispatches by extension, ``directx_x``
does the ``.x`` axis conversion) and reports.
"""

from __future__ import annotations

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, StringProperty
from bpy_extras.io_utils import ExportHelper, ImportHelper, orientation_helper

from ..core.errors import DragonflyError
from ..io.armature import find_armature
from ..io.directx_x import export_x, import_x
from ..io.files import export_file, import_file


def import_dfly(context, filepath: str):
    """Read a .dfly file into the scene; returns the armature object."""
    return import_file(context, filepath)


def export_dfly(context, filepath: str, **options) -> list:
    """Write the active armature (or the active mesh's armature) to a .dfly file; returns compression reports."""
    return export_file(context, find_armature(context), filepath, **options)


# --- Dragonfly (.dfly) -----------------------------------------------------------------------------------------

class DRAGONFLY_OT_import_dfly(bpy.types.Operator, ImportHelper):
    """Import a Dragonfly model (.dfly): armature, skinned mesh, materials and one action per take"""

    bl_idname = "dragonfly.import_dfly"
    bl_label = "Import Dragonfly (.dfly)"
    bl_options = {"REGISTER", "UNDO", "PRESET"}  # noqa: RUF012 (Blender API)

    filename_ext = ".dfly"
    filter_glob: StringProperty(name="File Filter", description="Files shown in the browser",
                                default="*.dfly", options={"HIDDEN"})

    def execute(self, context):
        try:
            armature = import_dfly(context, self.filepath)
        except (DragonflyError, OSError) as error:
            self.report({"ERROR"}, str(error))
            return {"CANCELLED"}
        self.report({"INFO"}, f"Imported {armature.name!r} from {self.filepath}")
        return {"FINISHED"}


class DRAGONFLY_OT_export_dfly(bpy.types.Operator, ExportHelper):
    """Export the active armature, the meshes it deforms and its actions as a Dragonfly model (.dfly)"""

    bl_idname = "dragonfly.export_dfly"
    bl_label = "Export Dragonfly (.dfly)"
    bl_options = {"REGISTER"}  # noqa: RUF012 (Blender API)

    filename_ext = ".dfly"
    filter_glob: StringProperty(name="File Filter", description="Files shown in the browser",
                                default="*.dfly", options={"HIDDEN"})

    compress: BoolProperty(
        name="Compress Takes",
        description="Store every take quantised and bit-packed (core.compress), within the tolerance below",
        default=False)
    tolerance: FloatProperty(
        name="Tolerance",
        description="Largest displacement of any bone's virtual vertices at any key, as a fraction of the "
                    "skeleton's height",
        default=0.0003, min=0.0, soft_max=0.01, precision=5, step=0.001)
    effort: EnumProperty(
        name="Effort",
        items=[("best", "Best", "Per-channel steps: smallest files, a few seconds per long take"),
               ("fast", "Fast", "One step factor for all channels")],
        default="best")

    @classmethod
    def poll(cls, context):
        obj = context.active_object
        if obj is None or obj.type not in {"ARMATURE", "MESH"}:
            cls.poll_message_set("Select an armature or a mesh deformed by one")
            return False
        return True

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.prop(self, "compress")
        column = layout.column()
        column.enabled = self.compress
        column.prop(self, "tolerance")
        column.prop(self, "effort")

    def execute(self, context):
        options = {"compress": self.tolerance, "effort": self.effort} if self.compress else {}
        try:
            reports = export_dfly(context, self.filepath, **options)
        except (DragonflyError, OSError) as error:
            self.report({"ERROR"}, str(error))
            return {"CANCELLED"}
        if reports:
            before = sum(r.bytes_before for r in reports)
            after = sum(r.bytes_after for r in reports)
            self.report({"INFO"}, f"Exported {self.filepath}: {len(reports)} take(s) compressed "
                                  f"{before / max(after, 1):.1f}:1")
        else:
            self.report({"INFO"}, f"Exported {self.filepath}")
        return {"FINISHED"}


# --- DirectX (.x) ----------------------------------------------------------------------------------------------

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


# --- menus and registration -------------------------------------------------------------------------------------

def menu_import_dfly(self, context):
    self.layout.operator(DRAGONFLY_OT_import_dfly.bl_idname, text="Dragonfly (.dfly)")


def menu_export_dfly(self, context):
    self.layout.operator(DRAGONFLY_OT_export_dfly.bl_idname, text="Dragonfly (.dfly)")


def menu_import_x(self, context):
    self.layout.operator(DRAGONFLY_OT_import_x.bl_idname, text="DirectX (.x)")


def menu_export_x(self, context):
    self.layout.operator(DRAGONFLY_OT_export_x.bl_idname, text="DirectX (.x)")


classes = (DRAGONFLY_OT_import_dfly, DRAGONFLY_OT_export_dfly, DRAGONFLY_OT_import_x, DRAGONFLY_OT_export_x)
_register_classes, _unregister_classes = bpy.utils.register_classes_factory(classes)
_IMPORT_MENUS = (menu_import_dfly, menu_import_x)
_EXPORT_MENUS = (menu_export_dfly, menu_export_x)


def register() -> None:
    _register_classes()
    for menu in _IMPORT_MENUS:
        bpy.types.TOPBAR_MT_file_import.append(menu)
    for menu in _EXPORT_MENUS:
        bpy.types.TOPBAR_MT_file_export.append(menu)


def unregister() -> None:
    for menu in reversed(_EXPORT_MENUS):
        bpy.types.TOPBAR_MT_file_export.remove(menu)
    for menu in reversed(_IMPORT_MENUS):
        bpy.types.TOPBAR_MT_file_import.remove(menu)
    _unregister_classes()
