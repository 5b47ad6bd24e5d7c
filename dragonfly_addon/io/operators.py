"""File > Import / File > Export "Dragonfly (.dfly)" operators and their menu entries."""

from __future__ import annotations

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, StringProperty
from bpy_extras.io_utils import ExportHelper, ImportHelper

from ..core.errors import DragonflyError
from .files import export_file, import_file
from .scene_to_core import find_armature


def import_dfly(context, filepath: str):
    """Read a .dfly file into the scene; returns the armature object."""
    return import_file(context, filepath)


def export_dfly(context, filepath: str, **options) -> list:
    """Write the active armature (or the active mesh's armature) to a .dfly file; returns compression reports."""
    return export_file(context, find_armature(context), filepath, **options)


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


def _menu_import(self, context):
    self.layout.operator(DRAGONFLY_OT_import_dfly.bl_idname, text="Dragonfly (.dfly)")


def _menu_export(self, context):
    self.layout.operator(DRAGONFLY_OT_export_dfly.bl_idname, text="Dragonfly (.dfly)")


classes = (DRAGONFLY_OT_import_dfly, DRAGONFLY_OT_export_dfly)
_register_classes, _unregister_classes = bpy.utils.register_classes_factory(classes)


def register() -> None:
    _register_classes()
    bpy.types.TOPBAR_MT_file_import.append(_menu_import)
    bpy.types.TOPBAR_MT_file_export.append(_menu_export)


def unregister() -> None:
    bpy.types.TOPBAR_MT_file_export.remove(_menu_export)
    bpy.types.TOPBAR_MT_file_import.remove(_menu_import)
    _unregister_classes()
