"""The Retarget sub-panel of the Dragonfly sidebar: source, bone mapping (editable, saved with the .blend), actions."""

from __future__ import annotations

import bpy


class DRAGONFLY_UL_bone_pairs(bpy.types.UIList):
    """Bone map rows: this armature's bone <- the source bone it follows."""

    def draw_item(self, context, layout, data, item, icon, active_data, active_property, index=0, flt_flag=0):
        row = layout.row(align=True)
        row.label(text=item.target, icon="BONE_DATA")
        row.prop(item, "source", text="")


class DRAGONFLY_PT_retarget(bpy.types.Panel):
    """Retarget takes between skeletons, extract root motion, bake IK and aim"""

    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Dragonfly"
    bl_parent_id = "DRAGONFLY_PT_main"
    bl_label = "Retarget"
    bl_options = {"DEFAULT_CLOSED"}  # noqa: RUF012 (Blender reads this class attribute)

    @classmethod
    def poll(cls, context):
        obj = context.active_object
        return obj is not None and obj.type == "ARMATURE"

    def draw(self, context):
        layout = self.layout
        settings = context.active_object.dragonfly_retarget
        layout.prop(settings, "source_object")
        if settings.source_object is None:
            layout.prop(settings, "source_file")
        row = layout.row(align=True)
        row.prop(settings, "foot_ik")
        row.prop(settings, "hand_ik")
        layout.operator("dragonfly.retarget_map", icon="GROUP_BONE")
        if settings.pairs:
            layout.template_list("DRAGONFLY_UL_bone_pairs", "", settings, "pairs", settings, "active_pair", rows=6)
        layout.operator("dragonfly.retarget_take", icon="ARMATURE_DATA")
        layout.separator()
        layout.operator("dragonfly.extract_root_motion", icon="CON_LOCLIKE")
        layout.operator("dragonfly.ik_bake", icon="CON_KINEMATIC")


classes = (DRAGONFLY_UL_bone_pairs, DRAGONFLY_PT_retarget)
register, unregister = bpy.utils.register_classes_factory(classes)
