"""The Dragonfly editor in Blender (bpy module, headless): what a user does, step by step, checked both in the
adapter and in Blender's evaluated pose; every refusal through the operators; panels; playback.

Undo headless: the stack only exists after a first ``ed.undo_push``, and an operator called from Python pushes its
undo step only when called with the ``undo`` flag (``bpy.ops.dragonfly.x('EXEC_DEFAULT', True, ...)``), which is
what :func:`op` does. Then ``ed.undo`` / ``ed.redo`` work and restore the adapter stored in the .blend.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from blender_fixtures import ASSETS

from dragonfly_addon.core.pose import rest_to_root, to_root
from dragonfly_addon.core.transforms import euler_to_quat, quat_multiply

FIGURE = ASSETS / "gltf" / "RiggedFigure" / "RiggedFigure.glb"
TAKE = "Anim_0"
BONE = "arm_joint_L_2"

pytestmark = pytest.mark.skipif(not FIGURE.exists(), reason=f"shared asset {FIGURE} not found")


def store():
    from dragonfly_addon.io import editor_store
    return editor_store


def armature():
    return bpy.data.objects["Armature"]  # fetched again after every undo / reload (old references die)


def adapter():
    return store().load_adapter(armature())


def stored(a) -> bytes:
    """Everything the .blend stores of adapter ``a`` (skeleton, each take with its delta, the active take)."""
    from dragonfly_addon.core.editor import encode_take, skeleton_to_text

    parts = [skeleton_to_text(a.skeleton).encode(), a.active_take.encode()]
    return b"\0".join(parts + [encode_take(a.edit_take(name)) for name in a.take_names])


def op(operator: str, /, **properties):
    """Run ``dragonfly.<name>`` as a script would, pushing its undo step."""
    return getattr(bpy.ops.dragonfly, operator)("EXEC_DEFAULT", True, **properties)


@pytest.fixture
def editor():
    import dragonfly_addon

    bpy.ops.wm.read_factory_settings(use_empty=True)
    dragonfly_addon.register()
    try:
        bpy.ops.import_scene.gltf(filepath=str(FIGURE))
        bpy.context.view_layer.objects.active = armature()
        bpy.ops.ed.undo_push(message="imported")
        assert op("edit_begin") == {"FINISHED"}
        yield bpy.context
    finally:
        store().forget()
        dragonfly_addon.unregister()
        bpy.ops.wm.read_factory_settings(use_empty=True)


def blender_deformation(context, frame: float, obj=None) -> dict[str, np.ndarray]:
    """Per bone ``pose_bone.matrix @ bone.matrix_local^-1`` of the evaluated armature at ``frame``."""
    whole = math.floor(frame)
    context.scene.frame_set(whole, subframe=frame - whole)
    obj = obj or armature()
    evaluated = obj.evaluated_get(context.evaluated_depsgraph_get())
    return {pb.name: np.array(pb.matrix) @ np.linalg.inv(np.array(obj.data.bones[pb.name].matrix_local))
            for pb in evaluated.pose.bones}


def core_deformation(take: str, time: float) -> dict[str, np.ndarray]:
    a = adapter()
    deform = to_root(a.sample(take, time), a.skeleton) @ np.linalg.inv(rest_to_root(a.skeleton))
    return dict(zip(a.skeleton.names, deform))


def assert_blender_plays_the_adapter(context, take: str | None = None, tolerance: float = 2e-4) -> None:
    """At every key-frame of the take Blender's evaluated pose equals the adapter's (float32 curves)."""
    a = adapter()
    take = take or a.active_take
    assert armature().animation_data.action.name == take
    fps = armature().dragonfly.fps
    for time in a.key_times(take):
        blender = blender_deformation(context, time * fps)
        core = core_deformation(take, time)
        worst = max(float(np.abs(blender[n] - core[n]).max()) for n in core)
        assert worst < tolerance, f"take {take!r} t={time}: Blender differs from the adapter by {worst:.3g}"


def bone_world_segment(context, name: str) -> tuple[np.ndarray, np.ndarray]:
    evaluated = armature().evaluated_get(context.evaluated_depsgraph_get())
    world = np.array(armature().matrix_world)
    pb = evaluated.pose.bones[name]
    head = world @ np.r_[np.array(pb.head), 1.0]
    tail = world @ np.r_[np.array(pb.tail), 1.0]
    return head[:3], tail[:3]


def test_a_user_session(editor, tmp_path):
    context = editor
    a = adapter()
    assert a.take_names == [TAKE]
    assert a.key_times(TAKE).tolist() == [0.0, 1.25]  # frames 0 and 30 at 24 fps
    original = {name: m.copy() for name, m in core_deformation(TAKE, 1.25).items()}

    # pick the left forearm with a ray from the front through its middle
    context.scene.frame_set(30)
    head, tail = bone_world_segment(context, BONE)
    middle = 0.5 * (head + tail)
    assert op("pick_bone", ray_origin=tuple(middle + [0, -10, 0]), ray_direction=(0, 1, 0)) == {"FINISHED"}
    assert armature().data.bones.active.name == BONE

    # rotate it 30 degrees about X at the last key (the active bone, the current frame's key)
    assert op("rotate_bone", rotation=(math.radians(30), 0, 0)) == {"FINISHED"}
    values = adapter().bone_values(TAKE, BONE, 1.25)
    assert np.allclose(values["delta"][1], euler_to_quat(np.radians([30.0, 0, 0])))
    assert np.allclose(values["playing"][1], quat_multiply(values["original"][1], values["delta"][1]))
    assert_blender_plays_the_adapter(context)
    moved = core_deformation(TAKE, 1.25)
    assert not np.allclose(moved[BONE], original[BONE], atol=1e-3)  # the edit shows in Blender's pose
    assert np.allclose(moved["torso_joint_1"], original["torso_joint_1"], atol=1e-9)  # others untouched
    # the panel's field shows the delta in the bone's Euler angles
    assert np.allclose(armature().dragonfly.delta_rotation, [math.radians(30), 0, 0], atol=1e-6)

    # add a key-frame between the two others: the animation is unchanged by it
    before = blender_deformation(context, 15.0)
    assert op("add_keyframe", time=0.625) == {"FINISHED"}
    assert adapter().key_times(TAKE).tolist() == [0.0, 0.625, 1.25]
    assert [k.frame for k in armature().dragonfly.takes[TAKE].keyframes] == [0.0, 15.0, 30.0]
    after = blender_deformation(context, 15.0)
    assert max(float(np.abs(after[n] - before[n]).max()) for n in after) < 1e-3
    assert_blender_plays_the_adapter(context)

    # copy the take: a new action, active, playing the same animation
    assert op("create_take", take=TAKE, name="Wave") == {"FINISHED"}
    assert adapter().take_names == [TAKE, "Wave"]
    assert adapter().active_take == "Wave"
    assert "Wave" in bpy.data.actions
    assert_blender_plays_the_adapter(context, "Wave")
    assert op("rotate_bone", take="Wave", time=0.0, bone="neck_joint_1", rotation=(0, 0, 0.5)) == {"FINISHED"}
    assert_blender_plays_the_adapter(context, "Wave")

    # delete it again: its action goes too, the first take is active again
    assert op("delete_take", take="Wave") == {"FINISHED"}
    assert adapter().take_names == [TAKE]
    assert "Wave" not in bpy.data.actions
    assert_blender_plays_the_adapter(context, TAKE)

    # undo the delete, then the key-frame, then redo both
    assert bpy.ops.ed.undo() == {"FINISHED"}
    assert adapter().take_names == [TAKE, "Wave"] and "Wave" in bpy.data.actions
    assert_blender_plays_the_adapter(context, "Wave")
    for _ in range(3):  # rotate on Wave, create Wave, add key-frame
        assert bpy.ops.ed.undo() == {"FINISHED"}
    assert adapter().take_names == [TAKE]
    assert adapter().key_times(TAKE).tolist() == [0.0, 1.25]
    assert "Wave" not in bpy.data.actions
    assert_blender_plays_the_adapter(context, TAKE)
    assert bpy.ops.ed.redo() == {"FINISHED"}
    assert adapter().key_times(TAKE).tolist() == [0.0, 0.625, 1.25]
    assert_blender_plays_the_adapter(context, TAKE)
    assert np.allclose(adapter().bone_values(TAKE, BONE, 1.25)["delta"][1],
                       euler_to_quat(np.radians([30.0, 0, 0])))

    # save and reload: the adapter comes back from the .blend
    path = tmp_path / "edited.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    expected = stored(adapter())
    bpy.ops.wm.read_factory_settings(use_empty=True)
    store().forget()
    bpy.ops.wm.open_mainfile(filepath=str(path))
    bpy.context.view_layer.objects.active = armature()
    assert armature().dragonfly.editing
    assert stored(adapter()) == expected
    assert_blender_plays_the_adapter(bpy.context, TAKE)
    # and editing goes on
    assert op("translate_bone", bone=BONE, time=0.625, translation=(0, 0.01, 0)) == {"FINISHED"}
    assert np.allclose(adapter().bone_values(TAKE, BONE, 0.625)["delta"][0], [0, 0.01, 0])
    assert_blender_plays_the_adapter(bpy.context, TAKE)


def test_scale_translate_reset_relative(editor):
    context = editor
    assert op("scale_bone", bone=BONE, time=0.0, scale=(1.5, 1, 1)) == {"FINISHED"}
    assert op("scale_bone", bone=BONE, time=0.0, scale=(2, 1, 1), relative=True) == {"FINISHED"}
    assert np.allclose(adapter().bone_values(TAKE, BONE, 0.0)["delta"][2], [3, 1, 1])
    assert op("translate_bone", bone=BONE, time=0.0, translation=(0, 0.1, 0)) == {"FINISHED"}
    assert op("translate_bone", bone=BONE, time=0.0, translation=(0, 0.1, 0), relative=True) == {"FINISHED"}
    assert np.allclose(adapter().bone_values(TAKE, BONE, 0.0)["delta"][0], [0, 0.2, 0])
    assert op("rotate_bone", bone=BONE, time=0.0, rotation=(0.2, 0, 0)) == {"FINISHED"}
    assert op("rotate_bone", bone=BONE, time=0.0, rotation=(0.1, 0, 0), relative=True) == {"FINISHED"}
    assert np.allclose(adapter().bone_values(TAKE, BONE, 0.0)["delta"][1], euler_to_quat(np.array([0.3, 0, 0])))
    assert_blender_plays_the_adapter(context)
    assert op("reset_bone", bone=BONE, time=0.0) == {"FINISHED"}
    delta = adapter().bone_values(TAKE, BONE, 0.0)["delta"]
    assert np.allclose(delta[0], 0) and np.allclose(delta[1], [0, 0, 0, 1]) and np.allclose(delta[2], 1)
    assert op("rotate_bone", bone=BONE, time=1.25, rotation=(0.2, 0, 0)) == {"FINISHED"}
    assert op("reset_bone", bone=BONE, all_keys=True) == {"FINISHED"}
    assert np.allclose(adapter().playing_keys(TAKE).rotations, adapter().edit_take(TAKE).original.rotations)
    assert_blender_plays_the_adapter(context)


def test_the_viewport_shows_an_edit_without_a_frame_change(editor):
    """After the operator (bpy.ops updates the view layer) the evaluated pose already carries the edit."""
    context = editor
    context.scene.frame_set(30)
    for rotation in ((0.4, 0, 0), (0, 0.3, 0)):
        assert op("rotate_bone", bone=BONE, time=1.25, rotation=rotation) == {"FINISHED"}
        evaluated = armature().evaluated_get(context.evaluated_depsgraph_get())
        pose_bone = evaluated.pose.bones[BONE]
        shown = np.array(pose_bone.matrix) @ np.linalg.inv(np.array(armature().data.bones[BONE].matrix_local))
        assert np.abs(shown - core_deformation(TAKE, 1.25)[BONE]).max() < 2e-4


def test_rename_take_renames_the_action(editor):
    assert op("rename_take", take=TAKE, name="Idle") == {"FINISHED"}
    assert adapter().take_names == ["Idle"]
    assert "Idle" in bpy.data.actions and TAKE not in bpy.data.actions
    # renaming in the list (the take's name field) does the same
    armature().dragonfly.takes[0].name = "Walk"
    assert adapter().take_names == ["Walk"] and "Walk" in bpy.data.actions
    bpy.data.actions.new("Taken")
    armature().dragonfly.takes[0].name = "Taken"  # refused: the name goes back
    assert armature().dragonfly.takes[0].name == "Walk" and adapter().take_names == ["Walk"]


def test_choosing_a_take_in_the_list_plays_its_action(editor, tmp_path):
    context = editor
    assert op("create_take", take=TAKE, name="Run") == {"FINISHED"}
    assert op("rotate_bone", take="Run", bone=BONE, time=1.25, rotation=(0.7, 0, 0)) == {"FINISHED"}
    armature().dragonfly.active_take_index = 0  # what clicking the first row of the list does
    assert adapter().active_take == TAKE
    assert armature().animation_data.action.name == TAKE
    assert_blender_plays_the_adapter(context, TAKE)
    armature().dragonfly.active_take_index = 1
    assert adapter().active_take == "Run" and armature().animation_data.action.name == "Run"
    assert_blender_plays_the_adapter(context, "Run")
    # both takes' actions survive a save and reload, whichever is assigned
    armature().dragonfly.active_take_index = 0
    path = tmp_path / "two.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    store().forget()
    bpy.ops.wm.open_mainfile(filepath=str(path))
    bpy.context.view_layer.objects.active = armature()
    assert {TAKE, "Run"} <= set(bpy.data.actions.keys())
    assert adapter().take_names == [TAKE, "Run"] and adapter().active_take == TAKE
    armature().dragonfly.active_take_index = 1
    assert_blender_plays_the_adapter(bpy.context, "Run")
    # ending the edit keeps every take's action (a fake user where the list was the only one)
    assert op("edit_end") == {"FINISHED"}
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path))
    assert {TAKE, "Run"} <= set(bpy.data.actions.keys())


def test_panel_fields_edit_the_delta(editor):
    context = editor
    context.scene.frame_set(30)
    armature().data.bones.active = armature().data.bones[BONE]
    armature().dragonfly.delta_rotation = (0.0, 0.25, 0.0)
    assert np.allclose(adapter().bone_values(TAKE, BONE, 1.25)["delta"][1], euler_to_quat(np.array([0, 0.25, 0])))
    armature().dragonfly.delta_translation = (0.0, 0.0, 0.05)
    armature().dragonfly.delta_scale = (1.0, 2.0, 1.0)
    values = adapter().bone_values(TAKE, BONE, 1.25)["delta"]
    assert np.allclose(values[0], [0, 0, 0.05]) and np.allclose(values[2], [1, 2, 1])
    assert np.allclose(armature().dragonfly.delta_scale, [1, 2, 1])
    assert_blender_plays_the_adapter(context)
    context.scene.frame_set(10)  # not a key-frame: identity shown, edits refused
    assert np.allclose(armature().dragonfly.delta_rotation, 0)
    armature().dragonfly.delta_rotation = (1.0, 0, 0)
    assert np.allclose(adapter().bone_values(TAKE, BONE, 1.25)["delta"][1], euler_to_quat(np.array([0, 0.25, 0])))


def _refusal_cases():
    return [
        ("rotate_bone", {"bone": "tail", "time": 0.0, "rotation": (1, 0, 0)}, "no bone called 'tail'"),
        ("rotate_bone", {"take": "Ghost", "bone": BONE, "time": 0.0}, "no take called 'Ghost'"),
        ("rotate_bone", {"bone": BONE, "time": 0.3, "rotation": (1, 0, 0)}, "no key-frame at t=0.3s"),
        ("rotate_bone", {"bone": BONE, "time": 0.0, "rotation": (float("nan"), 0, 0)}, "not finite"),
        ("rotate_bone", {"time": 0.0, "rotation": (1, 0, 0)}, "no active bone"),
        ("scale_bone", {"bone": BONE, "time": 0.0, "scale": (0, 1, 1)}, "zero on an axis"),
        ("scale_bone", {"bone": BONE, "time": 0.7, "scale": (2, 1, 1)}, "no key-frame"),
        ("translate_bone", {"bone": BONE, "time": 0.0, "translation": (float("nan"), 0, 0)}, "not finite"),
        ("translate_bone", {"bone": "nobody", "time": 0.0}, "no bone"),
        ("reset_bone", {"bone": BONE, "time": 0.5}, "no key-frame"),
        ("reset_bone", {"bone": "nobody", "time": 0.0}, "no bone"),
        ("add_keyframe", {"time": 1.25}, "already has a key-frame at t=1.25s"),
        ("add_keyframe", {"time": 5.0}, "outside take 'Anim_0'"),
        ("add_keyframe", {"time": float("nan")}, "not finite"),
        ("add_keyframe", {"take": "Ghost", "time": 0.5}, "no take"),
        ("delete_keyframe", {"time": 0.5}, "no key-frame at t=0.5s"),
        ("create_take", {"take": "Ghost"}, "no take"),
        ("create_take", {"take": TAKE, "name": TAKE}, "already exists"),
        ("delete_take", {"take": TAKE}, "at least one take"),
        ("delete_take", {"take": "Ghost"}, "no take"),
        ("rename_take", {"take": TAKE, "name": ""}, "non-empty name"),
        ("rename_take", {"take": "Ghost", "name": "X"}, "no take"),
        ("pick_bone", {"ray_origin": (0, -10, 0), "ray_direction": (0, 0, 0)}, "no ray"),
        ("pick_bone", {"ray_origin": (100, -10, 0), "ray_direction": (0, 1, 0)}, "no bone under the ray"),
        ("edit_begin", {}, "already editing"),
    ]


@pytest.mark.parametrize("name, properties, message", _refusal_cases(), ids=lambda v: v if isinstance(v, str) else "")
def test_refusals_report_and_change_nothing(editor, name, properties, message):
    armature().data.bones.active = None
    token = armature().dragonfly.state_token
    before = stored(adapter())
    actions = sorted(a.name for a in bpy.data.actions)
    # Blender turns the operator's ERROR report (with {'CANCELLED'}) into a RuntimeError for Python callers
    with pytest.raises(RuntimeError, match=message.replace("(", r"\(").replace(")", r"\)")):
        op(name, **properties)
    assert armature().dragonfly.state_token == token
    assert stored(adapter()) == before
    assert sorted(a.name for a in bpy.data.actions) == actions


def test_refuse_deleting_the_last_key_frame(editor):
    assert op("delete_keyframe", time=0.0) == {"FINISHED"}
    with pytest.raises(RuntimeError, match="at least one key-frame"):
        op("delete_keyframe", time=1.25)
    assert adapter().key_times(TAKE).tolist() == [1.25]


def test_rename_to_an_existing_action_is_refused(editor):
    bpy.data.actions.new("Other")
    with pytest.raises(RuntimeError, match="an action called 'Other' already exists"):
        op("rename_take", take=TAKE, name="Other")
    with pytest.raises(RuntimeError, match="already exists"):
        op("create_take", take=TAKE, name="Other")
    assert adapter().take_names == [TAKE]


def test_polls_say_why(editor):
    assert bpy.ops.dragonfly.rotate_bone.poll()
    bpy.context.view_layer.objects.active = None
    for name in ("rotate_bone", "pick_bone", "add_keyframe", "play", "apply", "edit_end", "edit_begin"):
        assert not getattr(bpy.ops.dragonfly, name).poll()
    with pytest.raises(RuntimeError, match="must be an armature"):
        bpy.ops.dragonfly.rotate_bone(rotation=(1, 0, 0))
    bpy.context.view_layer.objects.active = armature()
    assert op("edit_end") == {"FINISHED"}
    with pytest.raises(RuntimeError, match="not editing"):
        bpy.ops.dragonfly.add_keyframe(time=0.5)
    assert bpy.ops.dragonfly.edit_begin.poll()


def test_edit_end_keeps_the_edited_actions(editor):
    context = editor
    assert op("rotate_bone", bone=BONE, time=1.25, rotation=(0.5, 0, 0)) == {"FINISHED"}
    edited = core_deformation(TAKE, 1.25)
    assert op("apply") == {"FINISHED"}
    assert op("edit_end") == {"FINISHED"}
    assert not armature().dragonfly.editing and not len(armature().dragonfly.takes)
    blender = blender_deformation(context, 30.0)
    assert max(float(np.abs(blender[n] - edited[n]).max()) for n in edited) < 2e-4
    # editing again starts from the edited actions with an identity delta
    assert op("edit_begin") == {"FINISHED"}
    assert np.allclose(adapter().bone_values(TAKE, BONE, 1.25)["delta"][1], [0, 0, 0, 1])
    assert np.allclose(core_deformation(TAKE, 1.25)[BONE], edited[BONE], atol=2e-4)
    # restart: drop the delta, snapshot the actions again
    assert op("rotate_bone", bone=BONE, time=1.25, rotation=(0.1, 0, 0)) == {"FINISHED"}
    assert op("edit_begin", restart=True) == {"FINISHED"}
    assert np.allclose(adapter().bone_values(TAKE, BONE, 1.25)["delta"][1], [0, 0, 0, 1])


def test_play_samples_in_a_worker_and_poses_on_the_main_thread(editor):
    import time

    from dragonfly_addon.operators import runtime_bridge

    context = editor
    assert op("rotate_bone", bone=BONE, time=1.25, rotation=(1.0, 0, 0)) == {"FINISHED"}
    assert bpy.ops.dragonfly.play() == {"FINISHED"}
    assert context.scene.dragonfly.playing
    pose_bone = armature().pose.bones[BONE]
    start = np.array(pose_bone.matrix_basis)
    deadline = time.perf_counter() + 5.0
    changed = False
    while time.perf_counter() < deadline and not changed:
        time.sleep(0.02)
        runtime_bridge.step()  # headless there are no TIMER events: pump the main thread's loop
        changed = not np.allclose(np.array(armature().pose.bones[BONE].matrix_basis), start, atol=1e-6)
    assert changed, "playback never posed the armature"
    first = runtime_bridge.live_threads()
    # an edit while playing restarts playback with the edited take
    assert op("rotate_bone", bone=BONE, time=1.25, rotation=(0.2, 0, 0)) == {"FINISHED"}
    assert context.scene.dragonfly.playing and runtime_bridge.live_threads() != first
    assert bpy.ops.dragonfly.play() == {"FINISHED"}  # again: stop
    assert not context.scene.dragonfly.playing
    assert runtime_bridge.live_threads() == []


def test_pick_from_the_3d_view_builds_the_ray_from_the_mouse(editor):
    """The ray through a pixel of the (startup file's perspective) 3D view picks the bone drawn at that pixel.

    Headless, ``RegionView3D.update()`` crashes (no GPU context), so the view cannot be switched to orthographic or
    camera here; the view's stored matrices are used as they are. An INVOKE_DEFAULT call from Python gets no event
    headless, so Blender runs ``execute`` (no ray: refused with a report); the pixel -> ray path that ``invoke``
    uses (:func:`ray_from_region`) is tested directly.
    """
    from bpy_extras import view3d_utils

    from dragonfly_addon.operators.editor import ray_from_region, region_under_mouse

    context = editor
    area = next(a for a in context.screen.areas if a.type == "VIEW_3D")
    region = next(r for r in area.regions if r.type == "WINDOW")
    rv3d = area.spaces.active.region_3d
    context.scene.frame_set(30)
    head, tail = bone_world_segment(context, BONE)
    coord = tuple(view3d_utils.location_3d_to_region_2d(region, rv3d, 0.5 * (head + tail)))
    # the modal (eyedropper) pick finds the 3D view under a window pixel
    found = region_under_mouse(context.screen, region.x + int(coord[0]), region.y + int(coord[1]))
    assert found is not None and found[1] == region and found[2] == (int(coord[0]), int(coord[1]))
    assert region_under_mouse(context.screen, -5, -5) is None
    origin, direction = ray_from_region(region, rv3d, coord)
    back = view3d_utils.location_3d_to_region_2d(region, rv3d, np.array(origin) + 3.0 * np.array(direction))
    assert np.allclose(tuple(back), coord, atol=0.5)  # pixels (mathutils works in float32)
    assert op("pick_bone", ray_origin=origin, ray_direction=direction) == {"FINISHED"}
    picked = armature().data.bones.active
    assert picked.name == BONE or BONE in (picked.parent.name if picked.parent else "", *picked.children.keys())
    with context.temp_override(area=area, region=region, space_data=area.spaces.active):
        try:
            result = bpy.ops.dragonfly.pick_bone("INVOKE_DEFAULT")
        except RuntimeError as error:
            # Headless there is no event, so Blender runs execute without invoke: no ray, a report, not a crash.
            assert "no ray" in str(error) or "no bone under the ray" in str(error)
            result = {"CANCELLED"}
    assert result in ({"FINISHED"}, {"CANCELLED"})


_DRAW_SCRIPT = r"""
import json, os, sys, traceback
sys.path.insert(0, sys.argv[1])
import bpy
import dragonfly_addon
bpy.ops.wm.read_factory_settings(use_empty=True)
dragonfly_addon.register()
bpy.ops.import_scene.gltf(filepath=sys.argv[2])
arm = bpy.data.objects["Armature"]
bpy.context.view_layer.objects.active = arm
bpy.ops.dragonfly.edit_begin()
arm.data.bones.active = arm.data.bones[sys.argv[3]]
names = ["DRAGONFLY_PT_main", "DRAGONFLY_PT_takes", "DRAGONFLY_PT_keyframes", "DRAGONFLY_PT_bone"]
area = next(a for a in bpy.context.screen.areas if a.type == "VIEW_3D")
sidebar = next(r for r in area.regions if r.type == "UI")


class Drawn:
    def __init__(self, layout):
        self.layout = layout


def draw(menu, context):
    result = {"drawn": [], "errors": []}
    try:
        for frame in (30, 10):  # a key-frame (delta fields) and between key-frames (add button)
            context.scene.frame_set(frame)
            for name in names:
                panel = getattr(bpy.types, name)
                if panel.poll(context):
                    panel.draw(Drawn(menu.layout.box()), context)
                    result["drawn"].append(name)
        bpy.ops.dragonfly.edit_end()
        for name in names:
            panel = getattr(bpy.types, name)
            if panel.poll(context):
                panel.draw(Drawn(menu.layout.box()), context)
                result["drawn"].append(name + ":not editing")
    except Exception:
        result["errors"].append(traceback.format_exc())
    print("RESULT " + json.dumps(result), flush=True)
    os._exit(0)  # leave before the popup block ends: ending it crashes headless Blender


with bpy.context.temp_override(area=area, region=sidebar):
    bpy.context.window_manager.popup_menu(draw, title="Dragonfly")
print("RESULT " + json.dumps({"drawn": [], "errors": ["the popup did not call draw"]}), flush=True)
"""


def test_panels_register_poll_and_draw(editor):
    """Panels register and poll here; their ``draw`` runs against a real ``UILayout`` in a child Blender.

    Headless (bpy 5.0.1, background) Blender draws no regions, so the only real layout is a popup's: a draw
    callback of ``popup_menu`` gets one, but ending the popup block then crashes Blender (any popup, even one
    label; ``wm.call_panel`` too). So the draw runs in a child process that leaves from inside the callback.
    """
    import json
    import subprocess
    import sys
    from pathlib import Path

    context = editor
    names = ["DRAGONFLY_PT_main", "DRAGONFLY_PT_takes", "DRAGONFLY_PT_keyframes", "DRAGONFLY_PT_bone"]
    panels = [getattr(bpy.types, n) for n in names]
    assert all(p.bl_category == "Dragonfly" and p.bl_region_type == "UI" and p.bl_space_type == "VIEW_3D"
               for p in panels)
    assert all(p.poll(context) for p in panels)
    assert all(getattr(bpy.types, n, None) is not None for n in ("DRAGONFLY_UL_takes", "DRAGONFLY_UL_keyframes"))
    bpy.context.view_layer.objects.active = None
    assert not any(p.poll(bpy.context) for p in panels)

    repo = Path(__file__).resolve().parents[2]
    child = subprocess.run([sys.executable, "-c", _DRAW_SCRIPT, str(repo), str(FIGURE), BONE],
                           check=False, capture_output=True, text=True, timeout=120)
    lines = [line for line in child.stdout.splitlines() if line.startswith("RESULT ")]
    assert lines, f"no result from the child Blender (exit {child.returncode}): {child.stderr[-2000:]}"
    result = json.loads(lines[-1][len("RESULT "):])
    assert result["errors"] == []
    assert result["drawn"] == names * 2 + ["DRAGONFLY_PT_main:not editing"]


def test_a_rig_without_animation_gets_a_take():
    """Begin editing a rig that has no action: one take over the scene range, rest pose at its first frame."""
    from blender_fixtures import build_rig, chain_bones

    import dragonfly_addon

    bpy.ops.wm.read_factory_settings(use_empty=True)
    dragonfly_addon.register()
    try:
        rig = build_rig(chain_bones(3), name="Rig")
        bpy.context.view_layer.objects.active = rig
        scene = bpy.context.scene
        scene.frame_start, scene.frame_end = 1, 48
        assert op("edit_begin") == {"FINISHED"}
        a = store().load_adapter(rig)
        assert a.take_names == ["RigAction"]
        fps = rig.dragonfly.fps
        assert a.key_times("RigAction").tolist() == [1 / fps]
        assert op("add_keyframe", time=24 / fps) == {"FINISHED"}
        assert op("rotate_bone", bone="b1", time=24 / fps, rotation=(0.5, 0, 0)) == {"FINISHED"}
        assert "RigAction" in bpy.data.actions
        assert rig.animation_data.action.name == "RigAction"
        deform = blender_deformation(bpy.context, 24.0, rig)
        core = to_root(a.sample("RigAction", 24 / fps), a.skeleton) @ np.linalg.inv(rest_to_root(a.skeleton))
        assert np.abs(deform["b1"] - core[1]).max() < 2e-4
        assert not np.allclose(deform["b1"], np.eye(4), atol=1e-3)
    finally:
        store().forget()
        dragonfly_addon.unregister()
        bpy.ops.wm.read_factory_settings(use_empty=True)


def _npz_b64(**arrays) -> str:
    import base64
    import io

    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return base64.b64encode(buffer.getvalue()).decode("ascii")


@pytest.mark.parametrize("damage, message", [
    # each of these used to reach the operators as an IndexError / KeyError / TypeError
    (lambda state: setattr(state.takes[0], "delta", _npz_b64(
        shape=np.array([2, len(armature().data.bones)]), keys=np.array([7], np.int32), bones=np.array([0], np.int32),
        translations=np.zeros((1, 3)), rotations=np.array([[0, 0, 0, 1.0]]), scales=np.ones((1, 3)))),
     "outside the take"),
    (lambda state: setattr(state, "skeleton", '{"names": ["a"]}'), "missing 'parents'"),
    (lambda state: setattr(state, "skeleton", '["names"]'), "skeleton is not readable"),
    (lambda state: setattr(state.takes[0], "original", ""), "stored take is not readable"),
    (lambda state: state.takes.clear(), "at least one take"),
])
def test_a_damaged_stored_state_is_reported(editor, damage, message):
    damage(armature().dragonfly)
    armature().dragonfly.state_token = "damaged"  # what undo to a damaged state would look like
    with pytest.raises(RuntimeError, match=f"not readable: .*{message}"):
        op("rotate_bone", bone=BONE, time=0.0, rotation=(0.1, 0, 0))


def test_picking_on_a_flattened_armature_is_refused(editor):
    armature().scale = (1.0, 0.0, 1.0)
    bpy.context.view_layer.update()
    with pytest.raises(RuntimeError, match="zero scale"):
        op("pick_bone", ray_origin=(0, -10, 0), ray_direction=(0, 1, 0))


def test_a_bug_is_not_reported_as_a_refusal(editor, monkeypatch):
    """Only a DragonflyError is a user's mistake; anything else propagates (as a Python error, not an ERROR
    report), so a bug cannot pass for a refused edit."""
    from dragonfly_addon.io import editor_store

    def broken(*args, **kwargs):
        raise KeyError("a bug")
    monkeypatch.setattr(editor_store, "transform_bone", broken)
    with pytest.raises(RuntimeError) as caught:
        op("rotate_bone", bone=BONE, time=0.0, rotation=(0.1, 0, 0))
    assert "KeyError" in str(caught.value) and "a bug" in str(caught.value)


def test_an_edit_in_a_panel_field_restarts_playback_too(editor):
    import time

    from dragonfly_addon.operators import runtime_bridge

    context = editor
    context.scene.frame_set(30)
    armature().data.bones.active = armature().data.bones[BONE]
    assert bpy.ops.dragonfly.play() == {"FINISHED"}
    first = runtime_bridge.live_threads()
    runtime_bridge.step()
    assert runtime_bridge.live_threads() == first  # no edit: the same playback goes on
    armature().dragonfly.delta_rotation = (0.0, 0.4, 0.0)  # the panel's field, not an operator
    deadline = time.perf_counter() + 5.0
    while runtime_bridge.live_threads() == first and time.perf_counter() < deadline:
        runtime_bridge.step()  # headless: pump the main thread's loop, as its TIMER events would
        time.sleep(0.01)
    assert context.scene.dragonfly.playing and runtime_bridge.live_threads() != first
    armature().dragonfly.active_take_index = 0  # choosing a take is no edit: playback goes on
    again = runtime_bridge.live_threads()
    runtime_bridge.step()
    assert runtime_bridge.live_threads() == again
    assert bpy.ops.dragonfly.play() == {"FINISHED"}
    assert runtime_bridge.live_threads() == []
