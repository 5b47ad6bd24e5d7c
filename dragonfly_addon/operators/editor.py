"""The editor's operators (ids fixed for scripts): begin/end editing, pick, transform, key-frames, takes, play, apply.

Scripting contract: ``take`` (name; empty = the active take), ``time`` (seconds; negative = the current frame's
time), ``bone`` (name; empty = the active bone). Rotations are Euler XYZ in radians; ``relative`` composes the
rotation after the current delta, adds the translation, multiplies the scale; otherwise the delta is set.
``range_start`` / ``range_end`` / ``falloff`` (seconds; a range edit when the range ends after it starts) put the
transform into the take's active delta layer instead (created when the take has none), over that range with an
ease in and out; the ``*_layer`` operators add, select, delete, weight / mute / solo and apply (bake) layers. The
operators only gather input, call :mod:`..io.editor_store` and report; a refused edit (a :class:`DragonflyError`)
reports an ERROR and returns ``{'CANCELLED'}`` (called from Python, Blender turns an ERROR report into a
``RuntimeError`` carrying the message). Any other exception is a bug and propagates. A playback of the armature
restarts with the edited take after every edit.
"""

import time as _time

import bpy
import numpy as np
from bpy.props import BoolProperty, FloatProperty, FloatVectorProperty, StringProperty

from ..core.errors import DragonflyError
from ..core.runtime import Worker
from ..io import editor_store as store


def _poll_armature(cls, context) -> bool:
    obj = getattr(context, "active_object", None)
    if obj is None or obj.type != "ARMATURE":
        cls.poll_message_set("The active object must be an armature")
        return False
    return True


def _poll_editing(cls, context) -> bool:
    if not _poll_armature(cls, context):
        return False
    if not context.active_object.dragonfly.editing:
        cls.poll_message_set("Dragonfly is not editing this armature (Begin Editing first)")
        return False
    return True


class _EditOperator:
    """Mixin: poll for an edited armature, run ``self.work`` and turn refusals into reports."""

    @classmethod
    def poll(cls, context):
        return _poll_editing(cls, context)

    def execute(self, context):
        obj = context.active_object
        try:
            message = self.work(context, obj)
        except DragonflyError as error:
            self.report({"ERROR"}, str(error))
            return {"CANCELLED"}
        if message:
            self.report({"INFO"}, message)
        return {"FINISHED"}


def _take_prop():
    return StringProperty(name="Take", description="Take name (empty: the active take)", default="")


def _time_prop():
    return FloatProperty(name="Time", description="Seconds (negative: the current frame's time)", default=-1.0)


def _bone_prop():
    return StringProperty(name="Bone", description="Bone name (empty: the active bone)", default="")


def _range_start_prop():
    return FloatProperty(name="Range Start", default=0.0, unit="TIME_ABSOLUTE", options={"SKIP_SAVE"},
                         description="Start of a range edit in seconds (range edits go to the take's active layer)")


def _range_end_prop():
    return FloatProperty(name="Range End", default=0.0, unit="TIME_ABSOLUTE", options={"SKIP_SAVE"},
                         description="End of a range edit in seconds (not after Range Start: an edit at a key-frame)")


def _falloff_prop():
    return FloatProperty(name="Falloff", default=0.0, min=0.0, unit="TIME_ABSOLUTE", options={"SKIP_SAVE"},
                         description="Seconds of ease in before and ease out after the range")


def _relative_prop():
    return BoolProperty(name="Relative", description="Add to the current delta instead of setting it",
                        default=False)


class DRAGONFLY_OT_edit_begin(bpy.types.Operator):
    """Start editing the active armature with Dragonfly: its actions become the original takes"""

    bl_idname = "dragonfly.edit_begin"
    bl_label = "Begin Editing"
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012 (Blender reads this class attribute)

    restart: BoolProperty(name="Restart", default=False,
                          description="If already editing, drop the current delta and start again from the actions")

    @classmethod
    def poll(cls, context):
        return _poll_armature(cls, context)

    def execute(self, context):
        obj = context.active_object
        if obj.dragonfly.editing and not self.restart:
            self.report({"ERROR"}, f"already editing {obj.name!r} (End Editing first, or use Restart)")
            return {"CANCELLED"}
        if obj.mode == "EDIT":
            bpy.ops.object.mode_set(mode="POSE")
        try:
            if obj.dragonfly.editing:
                store.end(obj)
            adapter, warnings = store.begin(context, obj)
        except DragonflyError as error:
            self.report({"ERROR"}, str(error))
            return {"CANCELLED"}
        for warning in warnings:
            self.report({"WARNING"}, warning)
        self.report({"INFO"}, f"editing {obj.name!r}: {len(adapter.take_names)} takes, "
                              f"{adapter.skeleton.bone_count} bones")
        return {"FINISHED"}


class DRAGONFLY_OT_edit_end(_EditOperator, bpy.types.Operator):
    """Stop editing: the actions keep the edited animation, Dragonfly's stored original and delta are dropped"""

    bl_idname = "dragonfly.edit_end"
    bl_label = "End Editing"
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012 (Blender reads this class attribute)

    def work(self, context, obj):
        _stop_playback(context)
        adapter = store.load_adapter(obj)
        _apply_all(context, obj, adapter)
        store.end(obj)
        return f"stopped editing {obj.name!r}"


class DRAGONFLY_OT_pick_bone(_EditOperator, bpy.types.Operator):
    """Make the bone under the mouse (or under the given ray) the active bone"""

    bl_idname = "dragonfly.pick_bone"
    bl_label = "Pick Bone"
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012 (Blender reads this class attribute)

    ray_origin: FloatVectorProperty(name="Ray Origin", size=3, subtype="XYZ", unit="LENGTH",
                                    description="Ray origin in world space")
    ray_direction: FloatVectorProperty(name="Ray Direction", size=3, subtype="XYZ",
                                       description="Ray direction in world space")
    radius: FloatProperty(name="Bone Radius", default=0.1, min=0.001, max=1.0,
                          description="Pick radius of a bone, relative to its length")

    def invoke(self, context, event):
        self.radius = context.scene.dragonfly.pick_radius
        region = context.region
        if context.area is not None and context.area.type == "VIEW_3D" and region is not None \
                and region.type == "WINDOW":
            return self._pick_at(context, context.area, region, (event.mouse_region_x, event.mouse_region_y))
        if context.window is None:
            return self.execute(context)
        # From a button (the sidebar): wait for a click in a 3D view, like an eyedropper.
        context.window.cursor_modal_set("EYEDROPPER")
        context.window_manager.modal_handler_add(self)
        context.workspace.status_text_set("Click a bone in the 3D view (Esc / right click: cancel)")
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type in {"ESC", "RIGHTMOUSE"} and event.value == "PRESS":
            self._end_modal(context)
            return {"CANCELLED"}
        if event.type == "LEFTMOUSE" and event.value == "PRESS":
            self._end_modal(context)
            found = region_under_mouse(context.screen, event.mouse_x, event.mouse_y)
            if found is None:
                self.report({"ERROR"}, "click in a 3D view to pick a bone")
                return {"CANCELLED"}
            area, region, coord = found
            with context.temp_override(area=area, region=region):
                return self._pick_at(context, area, region, coord)
        return {"RUNNING_MODAL"}

    def _end_modal(self, context) -> None:
        context.window.cursor_modal_restore()
        context.workspace.status_text_set(None)

    def _pick_at(self, context, area, region, coord):
        rv3d = area.spaces.active.region_3d
        self.ray_origin, self.ray_direction = ray_from_region(region, rv3d, coord)
        return self.execute(context)

    def work(self, context, obj):
        if np.linalg.norm(np.array(self.ray_direction)) < 1e-12:
            raise DragonflyError("no ray: give ray_direction, or invoke from the 3D view")
        name, distance = store.pick_bone(context.scene, obj, self.ray_origin, self.ray_direction, self.radius)
        if name is None:
            raise DragonflyError("no bone under the ray")
        return f"picked {name!r} at distance {distance:.4g}"


def region_under_mouse(screen, x: int, y: int):
    """``(area, window region, region coordinates)`` of the 3D view under window pixel ``(x, y)``, or None."""
    for area in screen.areas:
        if area.type != "VIEW_3D":
            continue
        for region in area.regions:
            if region.type == "WINDOW" and region.x <= x < region.x + region.width \
                    and region.y <= y < region.y + region.height:
                return area, region, (x - region.x, y - region.y)
    return None


def ray_from_region(region, rv3d, coord) -> tuple[tuple, tuple]:
    """World-space ray through a region pixel (perspective, orthographic and camera views alike)."""
    from bpy_extras import view3d_utils

    origin = view3d_utils.region_2d_to_origin_3d(region, rv3d, coord)
    direction = view3d_utils.region_2d_to_vector_3d(region, rv3d, coord)
    return tuple(origin), tuple(direction)


class _AtKeyOperator(_EditOperator):
    """Mixin: an edit at one key-frame of a take (the inputs ``take`` and ``time``, first and in that order)."""

    take: _take_prop()
    time: _time_prop()


class _BoneAtKeyOperator(_AtKeyOperator):
    """Mixin: an edit of one bone at one key-frame (``bone`` follows ``take`` and ``time``)."""

    bone: _bone_prop()


class _TransformBoneOperator(_BoneAtKeyOperator):
    """Mixin: set or compose one delta component.

    A subclass names the component (``_kind``) and its vector property, and declares that property and then
    ``relative`` itself: Blender lists a mixin's properties first, and this keeps each operator's order.
    """

    _kind = ""  # "rotate" | "scale" | "translate", as :func:`..io.editor_store.transform_bone` takes it
    _value_property = ""

    def work(self, context, obj):
        bone = store.resolve_bone(obj, self.bone)
        at = store.resolve_time(context.scene, obj, self.time)
        ranged = {}
        if self.range_end > self.range_start:  # a range edit, in the take's active layer
            ranged = {"range_start": self.range_start, "range_end": self.range_end, "falloff": self.falloff}
        store.transform_bone(obj, self._kind, tuple(getattr(self, self._value_property)), take=self.take, bone=bone,
                             time=at, relative=self.relative, **ranged)
        follow_edits(context)
        where = f"over [{self.range_start:.4g}s, {self.range_end:.4g}s]" if ranged else f"at t={at:.4g}s"
        return f"{self._kind} {bone!r} {where}"


class DRAGONFLY_OT_rotate_bone(_TransformBoneOperator, bpy.types.Operator):
    """Set the delta rotation (Euler XYZ, from the original) of a bone at a key-frame"""

    bl_idname = "dragonfly.rotate_bone"
    bl_label = "Rotate Bone"
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012 (Blender reads this class attribute)
    _kind, _value_property = "rotate", "rotation"

    rotation: FloatVectorProperty(name="Rotation", size=3, subtype="EULER", unit="ROTATION",
                                  description="Euler XYZ rotation in radians (bone space, after the original)")
    relative: _relative_prop()
    range_start: _range_start_prop()
    range_end: _range_end_prop()
    falloff: _falloff_prop()


class DRAGONFLY_OT_scale_bone(_TransformBoneOperator, bpy.types.Operator):
    """Set the delta scale (multiplying the original) of a bone at a key-frame"""

    bl_idname = "dragonfly.scale_bone"
    bl_label = "Scale Bone"
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012 (Blender reads this class attribute)
    _kind, _value_property = "scale", "scale"

    scale: FloatVectorProperty(name="Scale", size=3, subtype="XYZ", default=(1.0, 1.0, 1.0),
                               description="Scale factors (bone space, multiplying the original)")
    relative: _relative_prop()
    range_start: _range_start_prop()
    range_end: _range_end_prop()
    falloff: _falloff_prop()


class DRAGONFLY_OT_translate_bone(_TransformBoneOperator, bpy.types.Operator):
    """Set the delta translation (added to the original, parent space) of a bone at a key-frame"""

    bl_idname = "dragonfly.translate_bone"
    bl_label = "Translate Bone"
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012 (Blender reads this class attribute)
    _kind, _value_property = "translate", "translation"

    translation: FloatVectorProperty(name="Translation", size=3, subtype="TRANSLATION", unit="LENGTH",
                                     description="Offset added to the original translation")
    relative: _relative_prop()
    range_start: _range_start_prop()
    range_end: _range_end_prop()
    falloff: _falloff_prop()


class DRAGONFLY_OT_reset_bone(_BoneAtKeyOperator, bpy.types.Operator):
    """Reset a bone to its original pose at a key-frame (or at every key-frame)"""

    bl_idname = "dragonfly.reset_bone"
    bl_label = "Reset Bone"
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012 (Blender reads this class attribute)

    all_keys: BoolProperty(name="All Key-frames", default=False, description="Reset at every key-frame of the take")

    def work(self, context, obj):
        bone = store.resolve_bone(obj, self.bone)
        at = None if self.all_keys else store.resolve_time(context.scene, obj, self.time)
        store.reset_bone(obj, take=self.take, bone=bone, time=at)
        follow_edits(context)
        return f"reset {bone!r}" + ("" if at is None else f" at t={at:.4g}s")


class DRAGONFLY_OT_add_keyframe(_AtKeyOperator, bpy.types.Operator):
    """Add a key-frame to a take: a copy of the pose at that time"""

    bl_idname = "dragonfly.add_keyframe"
    bl_label = "Add Key-frame"
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012 (Blender reads this class attribute)

    def work(self, context, obj):
        at = store.resolve_time(context.scene, obj, self.time)
        store.add_keyframe(obj, take=self.take, time=at)
        follow_edits(context)
        return f"added a key-frame at t={at:.4g}s"


class DRAGONFLY_OT_delete_keyframe(_AtKeyOperator, bpy.types.Operator):
    """Delete a key-frame of a take (a take keeps at least one)"""

    bl_idname = "dragonfly.delete_keyframe"
    bl_label = "Delete Key-frame"
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012 (Blender reads this class attribute)

    def work(self, context, obj):
        at = store.resolve_time(context.scene, obj, self.time)
        store.delete_keyframe(obj, take=self.take, time=at)
        follow_edits(context)
        return f"deleted the key-frame at t={at:.4g}s"


class DRAGONFLY_OT_jump_to_keyframe(_EditOperator, bpy.types.Operator):
    """Move the current frame to a key-frame of the active take"""

    bl_idname = "dragonfly.jump_to_keyframe"
    bl_label = "Jump to Key-frame"
    bl_options = {"REGISTER"}  # noqa: RUF012 (Blender reads this class attribute)

    time: FloatProperty(name="Time", description="Key-frame time in seconds", default=0.0)

    def work(self, context, obj):
        frame = self.time * obj.dragonfly.fps
        whole = int(np.floor(frame + 1e-6))
        context.scene.frame_set(whole, subframe=max(0.0, float(frame - whole)))
        return ""


class DRAGONFLY_OT_create_take(_EditOperator, bpy.types.Operator):
    """Create a take as a copy of another (with its action) and make it active"""

    bl_idname = "dragonfly.create_take"
    bl_label = "Copy Take"
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012 (Blender reads this class attribute)

    take: _take_prop()
    name: StringProperty(name="Name", description="Name of the new take (empty: a unique copy name)", default="")

    def work(self, context, obj):
        name = store.create_take(obj, take=self.take, name=self.name)
        follow_edits(context)
        return f"created take {name!r}"


class DRAGONFLY_OT_delete_take(_EditOperator, bpy.types.Operator):
    """Delete a take and its action (the model keeps at least one take)"""

    bl_idname = "dragonfly.delete_take"
    bl_label = "Delete Take"
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012 (Blender reads this class attribute)

    take: _take_prop()

    def work(self, context, obj):
        name = store.delete_take(obj, take=self.take)
        follow_edits(context)
        return f"deleted take {name!r}"


class DRAGONFLY_OT_rename_take(_EditOperator, bpy.types.Operator):
    """Rename a take and its action"""

    bl_idname = "dragonfly.rename_take"
    bl_label = "Rename Take"
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012 (Blender reads this class attribute)

    take: _take_prop()
    name: StringProperty(name="Name", description="New name", default="")

    def invoke(self, context, event):
        if not self.name:
            self.name = store.load_adapter(context.active_object).active_take
        return context.window_manager.invoke_props_dialog(self)

    def work(self, context, obj):
        return f"renamed to {store.rename_take(obj, take=self.take, name=self.name)!r}"


# ----------------------------------------------------------------------------------------------- layers

def _layer_prop():
    return StringProperty(name="Layer", description="Layer name (empty: the take's active layer)", default="")


class DRAGONFLY_OT_add_layer(_EditOperator, bpy.types.Operator):
    """Add a delta layer on top of the take (range edits go to it)"""

    bl_idname = "dragonfly.add_layer"
    bl_label = "Add Layer"
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012 (Blender reads this class attribute)

    take: _take_prop()
    name: StringProperty(name="Name", description="Name of the new layer (empty: Layer, Layer.001, ...)",
                         default="")

    def work(self, context, obj):
        name = store.add_layer(obj, take=self.take, name=self.name)
        follow_edits(context)
        return f"added layer {name!r}"


class DRAGONFLY_OT_select_layer(_EditOperator, bpy.types.Operator):
    """Make a layer the take's active layer (range edits go to it)"""

    bl_idname = "dragonfly.select_layer"
    bl_label = "Select Layer"
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012 (Blender reads this class attribute)

    take: _take_prop()
    layer: _layer_prop()

    def work(self, context, obj):
        store.select_layer(obj, take=self.take, name=self.layer)
        return f"layer {self.layer!r} is active"


class DRAGONFLY_OT_delete_layer(_EditOperator, bpy.types.Operator):
    """Delete a delta layer (its edits stop playing)"""

    bl_idname = "dragonfly.delete_layer"
    bl_label = "Delete Layer"
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012 (Blender reads this class attribute)

    take: _take_prop()
    layer: _layer_prop()

    def work(self, context, obj):
        name = store.delete_layer(obj, take=self.take, name=self.layer)
        follow_edits(context)
        return f"deleted layer {name!r}"


class DRAGONFLY_OT_set_layer(_EditOperator, bpy.types.Operator):
    """Set a layer's weight, mute and solo"""

    bl_idname = "dragonfly.set_layer"
    bl_label = "Set Layer"
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012 (Blender reads this class attribute)

    take: _take_prop()
    layer: _layer_prop()
    weight: FloatProperty(name="Weight", default=1.0, soft_min=0.0, soft_max=1.0, options={"SKIP_SAVE"},
                          description="How much of the layer plays (1: as keyed; unset: unchanged)")
    mute: BoolProperty(name="Mute", default=False, options={"SKIP_SAVE"},
                       description="The layer does not play (unset: unchanged)")
    solo: BoolProperty(name="Solo", default=False, options={"SKIP_SAVE"},
                       description="Only soloed layers play (unset: unchanged)")

    def work(self, context, obj):
        given = {name: getattr(self, name) for name in ("weight", "mute", "solo")
                 if self.properties.is_property_set(name)}  # only what the caller set changes
        store.set_layer(obj, take=self.take, name=self.layer, **given)
        follow_edits(context)
        return f"layer {self.layer or 'active'!r}: " + ", ".join(f"{k} {v}" for k, v in given.items())


class DRAGONFLY_OT_apply_layer(_EditOperator, bpy.types.Operator):
    """Bake a layer into the take (the delta at its key-frames) and delete the layer"""

    bl_idname = "dragonfly.apply_layer"
    bl_label = "Apply Layer"
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012 (Blender reads this class attribute)

    take: _take_prop()
    layer: _layer_prop()

    def work(self, context, obj):
        name = store.apply_layer(obj, take=self.take, name=self.layer)
        follow_edits(context)
        return f"applied layer {name!r}"


# ----------------------------------------------------------------------------------------------- play / apply

class _Playback:
    """The running playback (plain Python: nothing of it is saved): its worker thread, pose receiver, the main
    thread's follower and the armature's edit count it plays."""

    thread = None
    receiver = None
    follower = None  # on the main thread the receiver is attached to
    object_name = ""
    edits = 0


class _EditFollower(Worker):
    """On the main thread's loop: an edit made outside the operators (a panel field) restarts the playback too."""

    def update(self) -> bool:
        try:
            follow_edits(bpy.context, drain=False)  # inside the loop's step: no nested step
        except DragonflyError as error:
            print(f"Dragonfly: {error}")
        return True


def _stop_playback(context, *, drain: bool = True) -> bool:
    from . import runtime_bridge

    was = _Playback.thread is not None
    if _Playback.receiver is not None:
        if _Playback.follower is not None and _Playback.receiver.thread is not None:
            _Playback.receiver.thread.unregister_worker(_Playback.follower)
        _Playback.receiver.detach()
    if _Playback.thread is not None:
        _Playback.thread.stop(timeout=2.0)
    _Playback.thread = _Playback.receiver = _Playback.follower = None
    scene = getattr(context, "scene", None)
    if scene is not None and hasattr(scene, "dragonfly"):
        scene.dragonfly.playing = False
    if drain:
        runtime_bridge.step()  # deliver nothing stale later: the receiver is gone
    return was


def follow_edits(context, *, drain: bool = True) -> None:
    """If the playing armature was edited since its playback started, play the edited take from now on."""
    if _Playback.thread is None:
        return
    obj = bpy.data.objects.get(_Playback.object_name)
    if obj is not None and store.is_editing(obj) and store.edit_count(obj) != _Playback.edits:
        start_playback(context, obj, drain=drain)


def start_playback(context, obj, *, drain: bool = True) -> None:
    """Play the active take: a worker thread samples it, the main thread's loop writes the poses."""
    from ..core.runtime import TakePlayer, Thread, Timer
    from . import runtime_bridge

    _stop_playback(context, drain=drain)
    adapter = store.load_adapter(obj)
    take = adapter.playing_take(adapter.active_take)
    start, duration = take.start, take.duration
    loop = context.scene.dragonfly.loop
    clock = Timer()
    offset = max(0.0, store.current_time(context.scene, obj) - start)

    def playback_time() -> float:
        t = clock.since_start() + offset
        if duration <= 0:
            return start
        return start + (np.mod(t, duration) if loop else min(t, duration))

    main = runtime_bridge.main_thread()
    receiver = runtime_bridge.PoseReceiver(obj.name, adapter.skeleton, name="dragonfly playback")
    receiver.attach(main)
    follower = main.register_worker(_EditFollower())
    worker = Thread("dragonfly playback", period=1.0 / 60.0)
    worker.register_worker(TakePlayer(take, adapter.skeleton, main, receiver.rid, clock=playback_time))
    runtime_bridge.start_thread(worker)
    _Playback.thread, _Playback.receiver, _Playback.follower = worker, receiver, follower
    _Playback.object_name, _Playback.edits = obj.name, store.edit_count(obj)
    context.scene.dragonfly.playing = True
    runtime_bridge.ensure_loop(context)


class DRAGONFLY_OT_play(_EditOperator, bpy.types.Operator):
    """Play the active take in the viewport (again to stop); a worker thread samples, the main thread poses"""

    bl_idname = "dragonfly.play"
    bl_label = "Play / Stop"
    bl_options = {"REGISTER"}  # noqa: RUF012 (Blender reads this class attribute)

    stop: BoolProperty(name="Stop", default=False, description="Only stop a running playback")

    def work(self, context, obj):
        if self.stop or _Playback.thread is not None:
            stopped = _stop_playback(context)
            scene = context.scene
            scene.frame_set(scene.frame_current, subframe=scene.frame_subframe)  # the action's pose again
            return "stopped" if stopped else ""
        start_playback(context, obj)
        return f"playing {store.load_adapter(obj).active_take!r}"


def _apply_all(context, obj, adapter) -> None:
    wm = context.window_manager
    names = adapter.take_names
    wm.progress_begin(0, len(names))
    try:
        store.write_actions(obj, adapter, names, progress=lambda done, total: wm.progress_update(done))
        store.show_active_take(obj, adapter)
    finally:
        wm.progress_end()


class DRAGONFLY_OT_apply(_EditOperator, bpy.types.Operator):
    """Write every take (original combined with delta) into its action again"""

    bl_idname = "dragonfly.apply"
    bl_label = "Apply to Actions"
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012 (Blender reads this class attribute)

    def work(self, context, obj):
        started = _time.perf_counter()
        adapter = store.load_adapter(obj)
        _apply_all(context, obj, adapter)
        return f"applied {len(adapter.take_names)} takes in {_time.perf_counter() - started:.2f}s"


classes = (DRAGONFLY_OT_edit_begin, DRAGONFLY_OT_edit_end, DRAGONFLY_OT_pick_bone, DRAGONFLY_OT_rotate_bone,
           DRAGONFLY_OT_scale_bone, DRAGONFLY_OT_translate_bone, DRAGONFLY_OT_reset_bone, DRAGONFLY_OT_add_keyframe,
           DRAGONFLY_OT_delete_keyframe, DRAGONFLY_OT_jump_to_keyframe, DRAGONFLY_OT_create_take,
           DRAGONFLY_OT_delete_take, DRAGONFLY_OT_rename_take, DRAGONFLY_OT_play, DRAGONFLY_OT_apply,
           DRAGONFLY_OT_add_layer, DRAGONFLY_OT_select_layer, DRAGONFLY_OT_delete_layer, DRAGONFLY_OT_set_layer,
           DRAGONFLY_OT_apply_layer)
_register_classes, _unregister_classes = bpy.utils.register_classes_factory(classes)


def register() -> None:
    _register_classes()


def unregister() -> None:
    try:
        _stop_playback(bpy.context)
    except (AttributeError, RuntimeError, ReferenceError):  # restricted context while Blender quits
        pass
    _unregister_classes()
