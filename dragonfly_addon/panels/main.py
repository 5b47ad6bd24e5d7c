"""View3D > Sidebar > Dragonfly: takes, key-frames of the active take, the active bone's delta, playback."""

import bpy

from ..io import editor_store as store


def _edited(context):
    obj = getattr(context, "active_object", None)
    return obj if store.is_editing(obj) else None


def _active_take_item(obj):
    takes = obj.dragonfly.takes
    if not len(takes):
        return None
    return takes[min(obj.dragonfly.active_take_index, len(takes) - 1)]


class DRAGONFLY_UL_takes(bpy.types.UIList):
    """The adapter's takes (double-click a name to rename the take and its action)."""

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index=0):
        row = layout.row(align=True)
        row.prop(item, "name", text="", emboss=False, icon="ACTION")
        row.label(text=f"{len(item.keyframes)} keys")


class DRAGONFLY_UL_keyframes(bpy.types.UIList):
    """Key-frames of the active take: frame, time, jump."""

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index=0):
        row = layout.row(align=True)
        current = context.scene.frame_current + context.scene.frame_subframe
        marker = "KEYFRAME_HLT" if abs(item.frame - current) < 1e-3 else "KEYFRAME"
        row.label(text=f"{item.frame:g}", icon=marker)
        row.label(text=f"{item.time:.3f} s")
        jump = row.operator("dragonfly.jump_to_keyframe", text="", icon="TIME", emboss=False)
        jump.time = item.time


class _DragonflyPanel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Dragonfly"


class DRAGONFLY_PT_main(_DragonflyPanel, bpy.types.Panel):
    """Dragonfly editor: begin/end editing the active armature, apply, play."""

    bl_label = "Dragonfly"
    bl_idname = "DRAGONFLY_PT_main"

    @classmethod
    def poll(cls, context):
        obj = getattr(context, "active_object", None)
        return obj is not None and obj.type == "ARMATURE"

    def draw(self, context):
        layout = self.layout
        obj = context.active_object
        if not obj.dragonfly.editing:
            layout.operator("dragonfly.edit_begin", icon="PLAY")
            return
        row = layout.row(align=True)
        playing = context.scene.dragonfly.playing
        row.operator("dragonfly.play", text="Stop" if playing else "Play", icon="PAUSE" if playing else "PLAY")
        row.prop(context.scene.dragonfly, "loop", text="", icon="FILE_REFRESH")
        row = layout.row(align=True)
        row.operator("dragonfly.apply", icon="CHECKMARK")
        row.operator("dragonfly.edit_end", icon="X")


class _EditingSubPanel(_DragonflyPanel):
    """A sub-panel of the main one, shown only while Dragonfly edits the active armature."""

    bl_parent_id = "DRAGONFLY_PT_main"

    @classmethod
    def poll(cls, context):
        return _edited(context) is not None


class DRAGONFLY_PT_takes(_EditingSubPanel, bpy.types.Panel):
    """The takes of the edited armature."""

    bl_label = "Takes"
    bl_idname = "DRAGONFLY_PT_takes"

    def draw(self, context):
        layout = self.layout
        obj = _edited(context)
        editor = obj.dragonfly
        row = layout.row()
        row.template_list("DRAGONFLY_UL_takes", "", editor, "takes", editor, "active_take_index", rows=3)
        column = row.column(align=True)
        column.operator("dragonfly.create_take", text="", icon="DUPLICATE")
        column.operator("dragonfly.delete_take", text="", icon="REMOVE")
        column.operator("dragonfly.rename_take", text="", icon="GREASEPENCIL")


class DRAGONFLY_PT_keyframes(_EditingSubPanel, bpy.types.Panel):
    """Key-frames of the active take."""

    bl_label = "Key-frames"
    bl_idname = "DRAGONFLY_PT_keyframes"

    def draw(self, context):
        layout = self.layout
        obj = _edited(context)
        item = _active_take_item(obj)
        if item is None:
            layout.label(text="No takes")
            return
        row = layout.row()
        row.template_list("DRAGONFLY_UL_keyframes", "", item, "keyframes", item, "active_keyframe_index", rows=4)
        column = row.column(align=True)
        column.operator("dragonfly.add_keyframe", text="", icon="ADD")
        keys = item.keyframes
        if len(keys):
            selected = keys[min(item.active_keyframe_index, len(keys) - 1)]
            delete = column.operator("dragonfly.delete_keyframe", text="", icon="REMOVE")
            delete.time = selected.time
            jump = column.operator("dragonfly.jump_to_keyframe", text="", icon="TIME")
            jump.time = selected.time
        layout.label(text=f"Frame {context.scene.frame_current}: add key-frame adds here")


class DRAGONFLY_PT_bone(_EditingSubPanel, bpy.types.Panel):
    """The active bone at the key-frame under the current frame: its delta (editable) and the original."""

    bl_label = "Active Bone"
    bl_idname = "DRAGONFLY_PT_bone"

    def draw(self, context):
        layout = self.layout
        obj = _edited(context)
        info = store.bone_report(context.scene, obj)
        layout.operator("dragonfly.pick_bone", icon="RESTRICT_SELECT_OFF")
        if info is None or info["bone"] is None:
            layout.label(text="No active bone: pick one in the viewport")
            return
        layout.label(text=f"{info['bone']}  ({info['take']})", icon="BONE_DATA")
        if info["key"] is None:
            layout.label(text=f"No key-frame at frame {context.scene.frame_current}", icon="INFO")
            layout.operator("dragonfly.add_keyframe", icon="ADD")
            return
        editor = obj.dragonfly
        original = info["original"]
        for prop, label, values, unit in (
                ("delta_rotation", "Rotation", original["rotation"], "\N{DEGREE SIGN}"),
                ("delta_translation", "Translation", original["translation"], ""),
                ("delta_scale", "Scale", original["scale"], "")):
            box = layout.box()
            split = box.split(factor=0.6)
            split.column().prop(editor, prop, text=label)
            column = split.column()
            column.label(text="Original")
            for value in values:
                column.label(text=f"{value:.3f}{unit}")
        row = layout.row(align=True)
        row.operator("dragonfly.reset_bone", icon="LOOP_BACK")
        reset_all = row.operator("dragonfly.reset_bone", text="Reset All Keys")
        reset_all.all_keys = True


# --- delta layers (issue 15) -------------------------------------------------------------------------------------

class DRAGONFLY_UL_layers(bpy.types.UIList):
    """The delta layers of the active take: name, weight, mute, solo (editing them edits the adapter)."""

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index=0):
        row = layout.row(align=True)
        row.label(text=item.name, icon="RENDERLAYERS")
        row.prop(item, "weight", text="")
        row.prop(item, "mute", text="", icon="HIDE_ON" if item.mute else "HIDE_OFF", emboss=False)
        row.prop(item, "solo", text="", icon="SOLO_ON" if item.solo else "SOLO_OFF", emboss=False)


class DRAGONFLY_PT_layers(_EditingSubPanel, bpy.types.Panel):
    """Delta layers of the active take: range edits (rotate / translate / scale with a range) go to the active one."""

    bl_label = "Layers"
    bl_idname = "DRAGONFLY_PT_layers"

    def draw(self, context):
        layout = self.layout
        item = _active_take_item(_edited(context))
        if item is None:
            layout.label(text="No takes")
            return
        row = layout.row()
        row.template_list("DRAGONFLY_UL_layers", "", item, "layers", item, "active_layer_index", rows=3)
        column = row.column(align=True)
        column.operator("dragonfly.add_layer", text="", icon="ADD")
        if len(item.layers):
            active = item.layers[min(item.active_layer_index, len(item.layers) - 1)]
            column.operator("dragonfly.delete_layer", text="", icon="REMOVE").layer = active.name
            column.operator("dragonfly.apply_layer", text="", icon="CHECKMARK").layer = active.name
            if active.range_end - active.range_start < 1e8:
                layout.label(text=f"{active.keys} keys, [{active.range_start:.3g}s, {active.range_end:.3g}s], "
                                  f"falloff {active.falloff:.3g}s")


classes = (DRAGONFLY_UL_takes, DRAGONFLY_UL_keyframes, DRAGONFLY_PT_main, DRAGONFLY_PT_takes,
           DRAGONFLY_PT_keyframes, DRAGONFLY_PT_bone, DRAGONFLY_UL_layers, DRAGONFLY_PT_layers)
register, unregister = bpy.utils.register_classes_factory(classes)
