"""The runtime's Blender bridge (operators.runtime_bridge) with the bpy module, headless.

Headless Blender runs no event loop, so the modal operator never receives TIMER (or ESC) events from Blender:
these tests start the real operator (modal handler and timer are really added), then feed its loop object the
event types it would get and pump :func:`step` directly; file load, cancel and unregister are real.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from dragonfly_addon.core import Channel, Skeleton, Take, Track, pose_palette, sample
from dragonfly_addon.core.runtime import FunctionReceiver, Message, TakePlayer, Thread
from dragonfly_addon.core.transforms import compose
from dragonfly_addon.operators import runtime_bridge as bridge

BOUND = 10.0


def runtime_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("dragonfly:")]


@pytest.fixture
def registered():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bridge.register()
    state = {"registered": True}
    yield state
    if state["registered"]:
        bridge.unregister()
    assert runtime_threads() == []


def quat_about(axis, angle):
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    return np.concatenate([axis * np.sin(angle / 2), [np.cos(angle / 2)]])


def make_skeleton() -> Skeleton:
    """A four-bone tree with rotated rest poses, so bone axes are not the armature's."""
    return Skeleton(
        ["hips", "spine", "head", "tail"], np.array([-1, 0, 1, 0]),
        rest_translations=np.array([[0, 0, 1], [0, 0.5, 0], [0, 0.6, 0], [0, -0.4, 0]], dtype=float),
        rest_rotations=np.stack([quat_about([1, 0, 0], 0.3), quat_about([0, 0, 1], -0.4),
                                 quat_about([1, 1, 0], 0.5), quat_about([0, 0, 1], np.pi)]))


def make_take() -> Take:
    times = np.linspace(0.0, 2.0, 9)
    spin = np.stack([quat_about([0, 1, 0.3], a) for a in np.linspace(0, 2.5, 9)])
    nod = np.stack([quat_about([1, 0, 0], a) for a in np.sin(np.linspace(0, 6, 9))])
    sway = np.stack([0.2 * np.sin(times), 0 * times, 0.1 * times], axis=-1)
    return Take("dance", [Track("hips", translation=Channel(times, sway), rotation=Channel(times, spin)),
                          Track("head", rotation=Channel(times, nod)),
                          Track("tail", scale=Channel(times, 1 + 0.2 * np.stack([times] * 3, axis=-1)))])


def build_armature(skeleton: Skeleton, name: str, axis_change: np.ndarray | None = None):
    """An armature whose bone i rests at the core rest to-root matrix (times ``axis_change``, Blender's axes)."""
    from mathutils import Matrix

    from dragonfly_addon.core import rest_to_root

    armature = bpy.data.armatures.new(name)
    obj = bpy.data.objects.new(name, armature)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode='EDIT')
    rest = rest_to_root(skeleton)
    if axis_change is not None:
        rest = rest @ axis_change
    edit_bones = []
    for i, bone_name in enumerate(skeleton.names):
        edit_bone = armature.edit_bones.new(bone_name)
        edit_bone.head = (0, 0, 0)
        edit_bone.tail = (0, 0.3, 0)
        edit_bone.matrix = Matrix(rest[i].tolist())
        parent = skeleton.parents[i]
        if parent >= 0:
            edit_bone.parent = edit_bones[parent]
        edit_bones.append(edit_bone)
    bpy.ops.object.mode_set(mode='OBJECT')
    return obj


def deformation(obj) -> dict[str, np.ndarray]:
    """Each bone's ``pose matrix @ rest^-1`` in armature space (what an Armature modifier applies)."""
    bpy.context.view_layer.update()
    return {pb.name: np.array(pb.matrix) @ np.linalg.inv(np.array(pb.bone.matrix_local)) for pb in obj.pose.bones}


class ShownPoseReceiver(bridge.PoseReceiver):
    """The bridge's receiver, also remembering which sample time it last wrote."""

    shown_time = None

    def update(self) -> bool:
        if self.latest is not None:
            self.shown_time = self.latest.time
        return super().update()


@pytest.mark.parametrize("axis_change", [None, compose([0, 0, 0], quat_about([1, 0, 0], np.pi / 2), [1, 1, 1])],
                         ids=["core-axes", "blender-axes"])
def test_worker_thread_samples_and_main_thread_sets_pose_bones(registered, axis_change):
    skeleton, take = make_skeleton(), make_take()
    obj = build_armature(skeleton, "Dancer", axis_change)
    assert {k: np.allclose(v, np.eye(4), atol=1e-6) for k, v in deformation(obj).items()} == \
        dict.fromkeys(skeleton.names, True)
    main = bridge.main_thread()
    receiver = ShownPoseReceiver(obj.name, skeleton)
    rid = receiver.attach(main)
    times = np.linspace(0.0, 1.7, 40).tolist()
    playback = bridge.start_thread(Thread("playback", period=0.0))
    playback.register_worker(TakePlayer(take, skeleton, main, rid, times=times))
    for _ in range(100_000):
        assert bridge.step()
        if receiver.shown_time == times[-1]:
            break
    assert receiver.shown_time == times[-1]
    expected = pose_palette(sample(take, skeleton, times[-1]), skeleton)  # inverse_bind = rest to-root^-1
    shown = deformation(obj)
    for i, bone_name in enumerate(skeleton.names):
        np.testing.assert_allclose(shown[bone_name], expected[i], atol=2e-5, err_msg=bone_name)
    assert not np.allclose(expected[0], np.eye(4))  # the check above is not trivially at rest
    assert bridge.stop_all() == []
    assert runtime_threads() == []
    assert not playback.is_alive


def test_samples_are_computed_off_the_main_thread(registered):
    skeleton, take = make_skeleton(), make_take()
    main = bridge.main_thread()
    seen = []
    rid = main.register_receiver(FunctionReceiver(lambda m: seen.append(m.data)))

    class Recording(TakePlayer):
        def update(self):
            self.ident = threading.get_ident()
            return super().update()

    player = Recording(take, skeleton, main, rid, times=[0.5])
    bridge.start_thread(Thread("playback")).register_worker(player)
    for _ in range(100_000):
        bridge.step()
        if seen:
            break
    assert player.ident != threading.get_ident()
    np.testing.assert_allclose(seen[0].pose.rotations, sample(take, skeleton, 0.5).rotations)


def test_modal_loop_runs_steps_and_ends_on_esc(registered):
    assert bridge.ensure_loop(bpy.context)
    loop = bridge._bridge.loop
    assert bridge.loop_running() and loop.timer is not None
    assert bridge.ensure_loop(bpy.context)  # already running: no second loop
    assert bridge._bridge.loop is loop
    main = bridge.main_thread()
    got = []
    rid = main.register_receiver(FunctionReceiver(lambda m: got.append(m.data)))
    main.send(Message(rid, "frame"))
    assert loop.on_event(bpy.context, 'MOUSEMOVE') == {'PASS_THROUGH'}
    assert got == []
    assert loop.on_event(bpy.context, 'TIMER') == {'PASS_THROUGH'}
    assert got == ["frame"]
    worker = bridge.start_thread(Thread("compute"))
    assert loop.on_event(bpy.context, 'ESC') == {'CANCELLED'}
    assert loop.ended and loop.timer is None and not bridge.loop_running()
    assert not worker.is_alive and runtime_threads() == []
    assert loop.on_event(bpy.context, 'TIMER') == {'CANCELLED'}  # an ended loop only ends


def test_loop_finishes_when_the_main_thread_is_stopped(registered):
    assert bridge.ensure_loop(bpy.context)
    loop = bridge._bridge.loop
    bridge.main_thread().remote_stop()
    assert loop.on_event(bpy.context, 'TIMER') == {'FINISHED'}
    assert loop.ended and not bridge.loop_running()
    assert bridge.main_thread().is_alive  # a fresh main thread is captured on demand


def test_stop_all_ends_loop_and_threads(registered):
    assert bridge.ensure_loop(bpy.context)
    loop = bridge._bridge.loop
    threads = [bridge.start_thread(Thread(f"worker {i}")) for i in range(3)]
    assert len(runtime_threads()) == 3
    assert bridge.stop_all() == []
    assert loop.ended and not bridge.loop_running()
    assert not any(t.is_alive for t in threads) and runtime_threads() == []


def test_file_load_ends_loop_and_threads(registered, tmp_path):
    path = str(tmp_path / "empty.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    assert bridge.ensure_loop(bpy.context)
    loop = bridge._bridge.loop
    worker = bridge.start_thread(Thread("compute"))
    bpy.ops.wm.open_mainfile(filepath=path)  # load_pre stops everything; Blender then cancels the operator
    assert loop.ended and not bridge.loop_running()
    assert not worker.is_alive and runtime_threads() == []
    assert bridge.ensure_loop(bpy.context)  # and the loop starts again in the new file
    assert bridge.stop_all() == []


def test_blender_cancelling_the_operator_ends_loop_and_threads(registered, tmp_path):
    """Without the load_pre handler, the file load reaches the operator only as Blender's cancel()."""
    path = str(tmp_path / "empty.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.app.handlers.load_pre.remove(bridge._on_load_pre)
    try:
        assert bridge.ensure_loop(bpy.context)
        loop = bridge._bridge.loop
        worker = bridge.start_thread(Thread("compute"))
        bpy.ops.wm.open_mainfile(filepath=path)
        assert loop.ended and not bridge.loop_running()
        assert not worker.is_alive and runtime_threads() == []
    finally:
        bpy.app.handlers.load_pre.append(bridge._on_load_pre)


def test_unregister_stops_everything(registered):
    assert bridge.ensure_loop(bpy.context)
    loop = bridge._bridge.loop
    bridge.start_thread(Thread("compute"))
    bridge.unregister()
    registered["registered"] = False
    assert loop.ended and runtime_threads() == []
    assert not hasattr(bpy.types, "DRAGONFLY_OT_runtime_loop")
    assert bridge._on_load_pre not in bpy.app.handlers.load_pre


def test_steps_runs_the_loop_body_without_a_modal(registered):
    main = bridge.main_thread()
    got = []
    rid = main.register_receiver(FunctionReceiver(lambda m: got.append(m.data)))
    for i in range(3):
        main.send(Message(rid, i))
    assert bpy.ops.dragonfly.runtime_loop(steps=2) == {'FINISHED'}
    assert got == [0, 1, 2] and not bridge.loop_running()


def test_pose_receiver_ignores_a_missing_armature(registered, caplog):
    skeleton = make_skeleton()
    receiver = bridge.PoseReceiver("Nobody", skeleton)
    main = bridge.main_thread()
    receiver.attach(main)
    assert receiver.apply(sample(make_take(), skeleton, 0.0)) is False
    assert any("Nobody" in r.getMessage() for r in caplog.records)
    receiver.detach()
    assert main.run_once()
    assert main.workers == [] and main.receivers == {}


def test_threads_stopped_by_their_owner_are_forgotten(registered):
    early = bridge.start_thread(Thread("early"))
    assert early.stop(timeout=BOUND)
    later = bridge.start_thread(Thread("later"))
    assert bridge._bridge.threads.names == ["later"]
    assert bridge.live_threads() == [later]
    assert bridge.stop_all() == [] and runtime_threads() == []


def test_addon_unregister_leaves_no_runtime_thread():
    """Through the package's register()/unregister() (every module of the add-on), as Blender does it."""
    import dragonfly_addon

    bpy.ops.wm.read_factory_settings(use_empty=True)
    dragonfly_addon.register()
    try:
        assert hasattr(bpy.types, "DRAGONFLY_OT_runtime_loop")
        assert bridge.ensure_loop(bpy.context)
        bridge.start_thread(Thread("compute"))
        assert len(runtime_threads()) == 1
    finally:
        dragonfly_addon.unregister()
    assert runtime_threads() == [] and not bridge.loop_running()
    assert not hasattr(bpy.types, "DRAGONFLY_OT_runtime_loop")
