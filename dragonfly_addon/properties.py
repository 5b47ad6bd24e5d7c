"""Property groups of the editor, stored in the .blend so save, reload and undo keep the adapter's state.

``Object.dragonfly`` (:class:`DRAGONFLY_PG_editor`) on the armature object holds the adapter: the skeleton, one
:class:`DRAGONFLY_PG_take` per take (its original, dense, and its delta, sparse, each as base64 bytes, so an edit of
one bone rewrites only a small delta string) and the active take; :mod:`.io.editor_store` reads and writes it.
``state_token`` changes with every write, so the store's decoded adapter is valid exactly while the token matches
(after ``ed.undo`` it does not, and the adapter is decoded again from the restored strings). ``Scene.dragonfly``
holds editor settings. Each take mirrors its delta layers (:class:`DRAGONFLY_PG_layer`, stored in the delta string)
for the panel's layer list; changing a layer's weight, mute or solo there edits the adapter.

The delta fields of the active bone (``delta_rotation`` / ``delta_translation`` / ``delta_scale``) are computed
properties: they read the adapter at the key-frame under the current frame, and setting them runs the same edit as
``dragonfly.rotate_bone`` etc. (Blender pushes the undo step for a property edit in the UI).
"""

import bpy
from bpy.props import (
    BoolProperty,
    CollectionProperty,
    FloatProperty,
    FloatVectorProperty,
    IntProperty,
    PointerProperty,
    StringProperty,
)

from .io import editor_store


class DRAGONFLY_PG_keyframe(bpy.types.PropertyGroup):
    """One key-frame of a take (mirrors the adapter, for the key-frame list)."""

    time: FloatProperty(name="Time", description="Key-frame time in seconds", unit="TIME_ABSOLUTE")
    frame: FloatProperty(name="Frame", description="Key-frame time in scene frames")


def _layer_update(self, context) -> None:
    editor_store.layer_item_changed(self)


class DRAGONFLY_PG_layer(bpy.types.PropertyGroup):
    """One delta layer of a take (mirrors the adapter, for the layer list; edits go through the store)."""

    weight: FloatProperty(name="Weight", description="How much of the layer plays (1: as keyed)", default=1.0,
                          soft_min=0.0, soft_max=1.0, update=_layer_update)
    mute: BoolProperty(name="Mute", description="The layer does not play", default=False, update=_layer_update)
    solo: BoolProperty(name="Solo", description="Only soloed layers play", default=False, update=_layer_update)
    range_start: FloatProperty(name="Range Start", description="Start of the layer's range (seconds)",
                               options={"HIDDEN"})
    range_end: FloatProperty(name="Range End", description="End of the layer's range (seconds)", options={"HIDDEN"})
    falloff: FloatProperty(name="Falloff", description="Seconds of ease in before and ease out after the range",
                           options={"HIDDEN"})
    keys: IntProperty(name="Keys", description="The layer's own keys", options={"HIDDEN"})


def _active_layer_update(self, context) -> None:
    editor_store.layer_list_changed(self)


def _take_name_update(self, context) -> None:
    editor_store.take_name_changed(self)


class DRAGONFLY_PG_take(bpy.types.PropertyGroup):
    """One take of the adapter: its stored original and delta, its action and its key-frames."""

    name: StringProperty(name="Name", description="Take name (the action's name); edit to rename the take",
                         update=_take_name_update)
    take_name: StringProperty(name="Take", description="The adapter's name of this take (internal)",
                              options={"HIDDEN"})
    original: StringProperty(name="Original", description="The take's original key values (base64)",
                             options={"HIDDEN"})
    delta: StringProperty(name="Delta", description="The take's delta (sparse, base64)", options={"HIDDEN"})
    action: PointerProperty(name="Action", type=bpy.types.Action,
                            description="The action that carries this take's edited animation")
    keyframes: CollectionProperty(type=DRAGONFLY_PG_keyframe, name="Key-frames")
    active_keyframe_index: IntProperty(name="Active Key-frame", default=0, min=0,
                                       description="Key-frame selected in the list")
    layers: CollectionProperty(type=DRAGONFLY_PG_layer, name="Layers")  # mirror of the adapter's (issue 15)
    active_layer_index: IntProperty(name="Active Layer", default=0, min=0, update=_active_layer_update,
                                    description="The layer range edits go to")


def _active_take_update(self, context) -> None:
    editor_store.take_list_changed(self.id_data)


def _get_delta(kind: str):
    def getter(self):
        return editor_store.delta_at_frame(bpy.context.scene, self.id_data, kind)
    return getter


def _set_delta(kind: str):
    def setter(self, value):
        editor_store.set_delta_at_frame(bpy.context.scene, self.id_data, kind, tuple(value))
    return setter


class DRAGONFLY_PG_editor(bpy.types.PropertyGroup):
    """The Dragonfly editor's state on an armature object (the model adapter, stored in the .blend)."""

    editing: BoolProperty(name="Editing", description="Dragonfly is editing this armature", default=False)
    skeleton: StringProperty(name="Skeleton", description="The core skeleton (JSON)", options={"HIDDEN"})
    fps: FloatProperty(name="FPS", description="Scene frames per second when editing began", default=24.0)
    takes: CollectionProperty(type=DRAGONFLY_PG_take, name="Takes")
    active_take_index: IntProperty(name="Active Take", description="The take being edited and played", default=0,
                                   min=0, update=_active_take_update)
    state_token: StringProperty(name="State", description="Changes with every write (cache key)",
                                options={"HIDDEN"})
    delta_rotation: FloatVectorProperty(
        name="Rotation", description="Delta rotation of the active bone at this key-frame (Euler XYZ, from the "
        "original)", size=3, subtype="EULER", unit="ROTATION", get=_get_delta("rotation"),
        set=_set_delta("rotation"))
    delta_translation: FloatVectorProperty(
        name="Translation", description="Delta translation of the active bone at this key-frame (bone space, added "
        "to the original)", size=3, subtype="TRANSLATION", unit="LENGTH", get=_get_delta("translation"),
        set=_set_delta("translation"))
    delta_scale: FloatVectorProperty(
        name="Scale", description="Delta scale of the active bone at this key-frame (multiplies the original)",
        size=3, subtype="XYZ", get=_get_delta("scale"), set=_set_delta("scale"))


class DRAGONFLY_PG_scene(bpy.types.PropertyGroup):
    """Scene-wide Dragonfly editor settings."""

    playing: BoolProperty(name="Playing", description="dragonfly.play is running", default=False,
                          options={"SKIP_SAVE"})
    loop: BoolProperty(name="Loop", description="Loop playback of the active take", default=True)
    pick_radius: FloatProperty(name="Bone Radius", description="Pick radius of a bone, relative to its length",
                               default=0.1, min=0.001, max=1.0)
    show_all_keyframes: BoolProperty(name="All Key-frames", default=False,
                                     description="List every key-frame (otherwise the list scrolls)")


# --- retargeting: the bone mapping, saved with the .blend ----------------------------------------------------

class DRAGONFLY_PG_bone_pair(bpy.types.PropertyGroup):
    """One mapped bone: this armature's bone driven by the source's."""

    target: StringProperty(name="Bone", description="Bone of this armature")
    source: StringProperty(name="Source Bone", description="Bone of the source it follows (empty: keeps its rest)")
    role: StringProperty(name="Role", description="What the mapper found the bone to be (hips, left_foot...)")


class DRAGONFLY_PG_retarget(bpy.types.PropertyGroup):
    """Retargeting settings of an armature: where the motion comes from and the bone mapping."""

    source_object: PointerProperty(type=bpy.types.Object, name="Source Armature",
                                   description="Armature whose active action is retargeted onto this one",
                                   poll=lambda self, obj: obj.type == "ARMATURE")
    source_file: StringProperty(name="Source File", subtype="FILE_PATH",
                                description="Motion file read through Dragonfly's importers (used when no source "
                                            "armature is set)")
    pairs: CollectionProperty(type=DRAGONFLY_PG_bone_pair, name="Bone Map")
    active_pair: IntProperty(name="Active Pair", default=0)
    foot_ik: BoolProperty(name="Foot IK", default=True,
                          description="Put the feet where the scaled source puts them (planted feet stay planted)")
    hand_ik: BoolProperty(name="Hand IK", default=False, description="Put the hands where the scaled source does")


classes = (DRAGONFLY_PG_keyframe, DRAGONFLY_PG_layer, DRAGONFLY_PG_take, DRAGONFLY_PG_editor, DRAGONFLY_PG_scene,
           DRAGONFLY_PG_bone_pair, DRAGONFLY_PG_retarget)
_register_classes, _unregister_classes = bpy.utils.register_classes_factory(classes)


def register() -> None:
    _register_classes()
    bpy.types.Object.dragonfly = PointerProperty(type=DRAGONFLY_PG_editor, name="Dragonfly")
    bpy.types.Scene.dragonfly = PointerProperty(type=DRAGONFLY_PG_scene, name="Dragonfly")
    bpy.types.Object.dragonfly_retarget = PointerProperty(type=DRAGONFLY_PG_retarget, name="Dragonfly Retarget")


def unregister() -> None:
    del bpy.types.Object.dragonfly_retarget
    del bpy.types.Scene.dragonfly
    del bpy.types.Object.dragonfly
    _unregister_classes()
