"""Retargeting operators: retarget a take from another armature or a file, extract root motion, bake IK / aim.

Each makes a new action (a new take) on the armature and never changes the source. The work is in the core
(:mod:`..core.offline.retarget`, :mod:`..core.offline.root_motion`, :mod:`..core.ik`); these operators read the
scene through the bridge (``io.model.armature_to_model``), call the core and write with ``io.animation``.
An armature in Blender's Edit Mode is read with its edits flushed (``update_from_editmode``, as Blender's own
operators that need the armature's data do) and stays in Edit Mode. An armature the Dragonfly editor is editing is
read as it plays (the editor keeps its actions current after every edit); the new action is the operator's own and
the editor's takes are left as they are.
"""

from __future__ import annotations

import bpy
import numpy as np
from bpy.props import EnumProperty, FloatVectorProperty, StringProperty

from ..core.animation import Channel, Interpolation, Take, Track
from ..core.errors import DragonflyError
from ..core.ik import AimIKJob, TwoBoneIKJob
from ..core.offline.bone_map import bone_map, skeleton_axes, skeleton_roles
from ..core.offline.retarget import key_times, retarget
from ..core.offline.root_motion import extract_root_motion
from ..core.pose import to_root
from ..core.sampling import sample
from ..core.transforms import quat_multiply
from ..io.animation import take_to_action
from ..io.blender_math import scene_fps
from ..io.files import import_file
from ..io.model import armature_to_model


def _active_take(obj):
    """``(model, take)`` of ``obj`` playing its assigned action."""
    action = obj.animation_data.action if obj.animation_data else None
    if action is None:
        raise DragonflyError(f"{obj.name!r} has no action to read")
    model, _ = armature_to_model(obj, actions=[action], include_geometry=False)
    if not model.takes:
        raise DragonflyError(f"{obj.name!r}: action {action.name!r} animates none of its bones")
    return model, model.takes[0]


def _write(obj, take: Take, skeleton, context) -> str:
    action = take_to_action(obj, take, skeleton, scene_fps(context.scene))
    if obj.animation_data is None:
        obj.animation_data_create()
    obj.animation_data.action = action
    return action.name


def read_source(context, settings):
    """The source armature's ``(model, take)``: the chosen armature, or the file imported then removed again."""
    if settings.source_object is not None:
        return _active_take(settings.source_object)
    if not settings.source_file:
        raise DragonflyError("choose a source armature or a source file")
    active = context.view_layer.objects.active
    imported = import_file(context, bpy.path.abspath(settings.source_file))
    try:
        return _active_take(imported)
    finally:
        context.view_layer.objects.active = active
        data = imported.data
        bpy.data.objects.remove(imported)
        if data.users == 0:
            bpy.data.armatures.remove(data)


def fill_mapping(context, obj) -> str:
    """Run the automatic bone mapper and store its result on ``obj`` (the panel shows and edits it)."""
    settings = obj.dragonfly_retarget
    source_model, _ = read_source(context, settings)
    target_model, _ = armature_to_model(obj, actions=[], include_geometry=False)
    found = bone_map(source_model.skeleton, target_model.skeleton)
    settings.pairs.clear()
    for name in target_model.skeleton.names:
        pair = settings.pairs.add()
        pair.target, pair.source = name, found.mapping.get(name, "")
        pair.role = found.roles.get(name, "")
    return found.summary()


def retarget_onto(context, obj) -> str:
    """A new action on ``obj``: the source's take retargeted with the stored (or an automatic) mapping."""
    settings = obj.dragonfly_retarget
    source_model, take = read_source(context, settings)
    target_model, _ = armature_to_model(obj, actions=[], include_geometry=False)
    mapping = {p.target: p.source for p in settings.pairs if p.source} or None
    out = retarget(take, source_model.skeleton, target_model.skeleton, mapping, foot_ik=settings.foot_ik,
                   hand_ik=settings.hand_ik, name=f"{take.name}_retarget")
    return _write(obj, out, target_model.skeleton, context)


def extract_root(context, obj, root: str) -> str:
    model, take = _active_take(obj)
    skeleton = model.skeleton
    if not root:
        hips = skeleton_roles(skeleton).get("hips")
        root = hips[0] if hips else skeleton.names[0]
    # the armature's own up (a glTF character's armature space may be Y-up): the model axis nearest feet-to-hips
    up = "xyz"[int(np.argmax(np.abs(skeleton_axes(skeleton)[0])))]
    in_place, motion = extract_root_motion(take, skeleton, root, up=up)
    _write(obj, Take(f"{take.name}_root_motion", [motion.track]), skeleton, context)
    return _write(obj, in_place, skeleton, context)


def bake_ik(context, obj, bone: str, mode: str, target_location) -> str:
    """A new action: ``bone`` reaching (two-bone IK on it, its parent and grandparent) or aiming (+Y) at a point."""
    model, take = _active_take(obj)
    skeleton = model.skeleton
    end = skeleton.index(bone)
    times = key_times(take)
    pose = sample(take, skeleton, times)
    matrices = to_root(pose, skeleton)
    goal = np.broadcast_to(np.asarray(target_location, dtype=np.float64), (len(times), 3))
    fixes = {}
    if mode == "AIM":
        fixes[end] = AimIKJob(matrices[:, end], goal, forward=(0, 1, 0), up=(0, 0, 1), pole_vector=(0, 0, 1)).run()
    else:
        mid = skeleton.parents[end]
        start = skeleton.parents[mid] if mid >= 0 else -1
        if start < 0:
            raise DragonflyError(f"two-bone IK on {bone!r} needs a parent and a grandparent")
        pole = matrices[:, mid, :3, 3] - 0.5 * (matrices[:, start, :3, 3] + matrices[:, end, :3, 3])
        fixes[start], fixes[mid], _ = TwoBoneIKJob(matrices[:, start], matrices[:, mid], matrices[:, end], goal,
                                                   pole + 1e-6).run()
    tracks = [t for t in take.tracks if skeleton.index(t.bone) not in fixes]
    for index, fix in fixes.items():
        old = take.track(skeleton.names[index])
        rotation = Channel(times, quat_multiply(pose.rotations[:, index], fix), Interpolation.LINEAR)
        tracks.append(Track(skeleton.names[index], translation=old.translation if old else None, rotation=rotation,
                            scale=old.scale if old else None))
    return _write(obj, Take(f"{take.name}_{mode.lower()}", tracks, start=take.start, duration=take.duration),
                  skeleton, context)


class _RetargetOperator:
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012 (Blender reads this class attribute)

    @classmethod
    def poll(cls, context):
        obj = context.active_object
        if obj is None or obj.type != "ARMATURE":
            cls.poll_message_set("Select an armature")
            return False
        return True

    def execute(self, context):
        target = context.active_object
        for obj in {target, getattr(target.dragonfly_retarget, "source_object", None)}:
            if obj is not None and obj.mode == "EDIT":
                obj.update_from_editmode()  # Edit Mode's bones into the armature's data, which the bridge reads
        mode = target.mode
        try:
            message = self.work(context, target)
        except DragonflyError as error:
            self.report({"ERROR"}, str(error))
            return {"CANCELLED"}
        finally:
            if target.mode != mode and context.view_layer.objects.active == target:
                bpy.ops.object.mode_set(mode=mode)  # a file's importer left the mode the user was in
        self.report({"INFO"}, message)
        return {"FINISHED"}


class DRAGONFLY_OT_retarget_map(_RetargetOperator, bpy.types.Operator):
    """Find the bone mapping from the source to this armature (by structure and names); edit it in the panel"""

    bl_idname = "dragonfly.retarget_map"
    bl_label = "Map Bones"

    def work(self, context, obj):
        return fill_mapping(context, obj)


class DRAGONFLY_OT_retarget_take(_RetargetOperator, bpy.types.Operator):
    """Retarget take from another armature or a motion file onto this armature, as a new action"""

    bl_idname = "dragonfly.retarget_take"
    bl_label = "Retarget Take From..."

    def work(self, context, obj):
        return f"retargeted into action {retarget_onto(context, obj)!r}"


class DRAGONFLY_OT_extract_root_motion(_RetargetOperator, bpy.types.Operator):
    """Extract root motion: a new in-place action, and the root's travel (horizontal and yaw) as its own action"""

    bl_idname = "dragonfly.extract_root_motion"
    bl_label = "Extract Root Motion"

    root: StringProperty(name="Root Bone", description="Bone carrying the travel (empty: the hips)", default="")

    def work(self, context, obj):
        return f"in-place action {extract_root(context, obj, self.root)!r}"


class DRAGONFLY_OT_ik_bake(_RetargetOperator, bpy.types.Operator):
    """Aim / IK bake: a new action where a bone reaches (two-bone IK) or aims its +Y axis at a point"""

    bl_idname = "dragonfly.ik_bake"
    bl_label = "Aim / IK Bake"

    bone: StringProperty(name="Bone", description="End bone (IK) or aiming bone (aim); empty: the active bone")
    mode: EnumProperty(name="Mode", items=[("IK", "Two-bone IK", "The bone, its parent and grandparent reach"),
                                           ("AIM", "Aim", "The bone's +Y axis points at the target")], default="IK")
    target: FloatVectorProperty(name="Target", description="Point in the armature's space (default: the 3D cursor)",
                                size=3, subtype="XYZ")
    use_cursor: bpy.props.BoolProperty(name="Use 3D Cursor", default=True,
                                       description="Aim at / reach for the 3D cursor")

    def work(self, context, obj):
        bone = self.bone or (context.active_pose_bone.name if context.active_pose_bone else "")
        if not bone:
            raise DragonflyError("choose a bone (or make one active)")
        target = self.target
        if self.use_cursor:
            target = obj.matrix_world.inverted() @ context.scene.cursor.location
        return f"baked into action {bake_ik(context, obj, bone, self.mode, tuple(target))!r}"


classes = (DRAGONFLY_OT_retarget_map, DRAGONFLY_OT_retarget_take, DRAGONFLY_OT_extract_root_motion,
           DRAGONFLY_OT_ik_bake)
register, unregister = bpy.utils.register_classes_factory(classes)
