"""Blender side of the message runtime: the main thread's loop as a modal timer operator, and pose receivers.

bpy may be touched only on Blender's main thread, so that thread is captured as a :class:`~..core.runtime.Thread`
and ``dragonfly.runtime_loop`` (a modal timer operator) is its loop: on every TIMER event it calls :func:`step`,
which drains the main thread's queue into receivers that write to Blender, then runs its workers. Worker threads
(started with :func:`start_thread`) compute and send results back as messages.

The module API the editor uses: :func:`main_thread`, :func:`start_thread`, :func:`ensure_loop`, :func:`step`,
:func:`stop_all`, :class:`PoseReceiver`. The loop ends on ESC, on cancel, on file load (a persistent ``load_pre``
handler calls :func:`stop_all`), when the main thread is stopped, and on unregister; no runtime thread outlives it.
"""

from __future__ import annotations

import logging

import bpy
import numpy as np
from bpy.app.handlers import persistent

from ..core.pose import local_matrices, rest_to_root, to_root
from ..core.runtime import InitManager, Message, PoseData, Receiver, Thread, Worker
from ..core.transforms import invert_affine

logger = logging.getLogger("dragonfly.runtime")

TIMER_INTERVAL = 1.0 / 60.0  #: default seconds between two loop steps (one Blender TIMER event each)
STOP_TIMEOUT = 2.0  #: seconds :func:`stop_all` waits for each worker thread


class _Loop:
    """State of one running modal loop (plain Python, so nothing dangles when Blender frees the operator)."""

    def __init__(self, window_manager, timer):
        self.window_manager = window_manager
        self.timer = timer
        self.ended = False
        self.steps = 0

    def on_event(self, context, event_type: str) -> set[str]:
        """The modal operator's reaction to one event: step on TIMER, stop everything on ESC, pass the rest."""
        if self.ended:
            return {'CANCELLED'}
        if event_type == 'ESC':
            stop_all()
            return {'CANCELLED'}
        if event_type == 'TIMER':
            main = _bridge.main
            before = main.stats.delivered if main is not None else 0
            alive = step()
            self.steps += 1
            if main is not None and main.stats.delivered != before:
                _tag_redraw(context)
            if not alive:
                self.end()
                return {'FINISHED'}
        return {'PASS_THROUGH'}

    def end(self) -> None:
        """Remove the timer (once); the operator returns on its next event."""
        if self.ended:
            return
        self.ended = True
        timer, self.timer = self.timer, None
        if timer is not None:
            try:
                self.window_manager.event_timer_remove(timer)
            except (ReferenceError, RuntimeError) as error:  # the window manager went with a loaded file
                logger.debug("runtime loop: timer already gone (%s)", error)
        if _bridge.loop is self:
            _bridge.loop = None


class _Bridge:
    def __init__(self):
        self.main: Thread | None = None
        self.threads = InitManager("dragonfly runtime")
        self.started: list[Thread] = []
        self.loop: _Loop | None = None


_bridge = _Bridge()


def _tag_redraw(context) -> None:
    screen = getattr(context, "screen", None)
    if screen is None:
        return
    for area in screen.areas:
        if area.type == 'VIEW_3D':
            area.tag_redraw()


# --- module API -----------------------------------------------------------------------------------------------


def main_thread() -> Thread:
    """The captured main thread (captured on first use, and again after :func:`stop_all`)."""
    if _bridge.main is None or not _bridge.main.is_alive:
        _bridge.main = Thread.capture_current("blender main")
    return _bridge.main


def start_thread(thread: Thread) -> Thread:
    """Start a new worker ``thread`` that :func:`stop_all` (and unregister, and file load) will stop.

    The caller may stop it earlier itself; ended threads are forgotten here on the next call.
    """
    _bridge.threads.prune()
    _bridge.started = [t for t in _bridge.started if t.is_alive]
    _bridge.threads.add(thread)
    _bridge.started.append(thread)
    _bridge.threads.start()
    return thread


def step() -> bool:
    """One iteration of the main thread's loop: deliver queued messages, run its workers. False once it stopped."""
    main = _bridge.main
    if main is None:
        return False
    return main.run_once()


def loop_running() -> bool:
    return _bridge.loop is not None and not _bridge.loop.ended


def ensure_loop(context=None, interval: float = TIMER_INTERVAL) -> bool:
    """Start ``dragonfly.runtime_loop`` unless it runs; True if the loop is running afterwards."""
    main_thread()
    if loop_running():
        return True
    if context is not None and context.window is None:
        return False
    result = bpy.ops.dragonfly.runtime_loop(interval=interval)
    return 'RUNNING_MODAL' in result and loop_running()


def stop_all(timeout: float = STOP_TIMEOUT) -> list[str]:
    """Stop the worker threads (last started first), then the main thread, and end the modal loop.

    Returns the names of threads that did not end within ``timeout`` (logged as errors; empty when all did).
    """
    failed = _bridge.threads.stop(timeout=timeout)
    _bridge.started = [t for t in _bridge.started if t.is_alive]
    main, _bridge.main = _bridge.main, None
    if main is not None:
        main.stop()
    if _bridge.loop is not None:
        _bridge.loop.end()
    return failed


def live_threads() -> list[Thread]:
    """Worker threads started here that are still running (after :func:`stop_all`: ones that overran)."""
    return [t for t in _bridge.started if t.is_alive]


# --- receivers that write to Blender --------------------------------------------------------------------------


class PoseReceiver(Receiver, Worker):
    """Writes :class:`PoseData` into the pose bones of the armature object ``object_name``.

    It is a receiver (keeps the latest pose of each batch) and a worker registered last (writes it once per
    step), so a burst of poses costs one write. Bones map by name. The Blender rest pose may differ from the
    core's by a per-bone change of axes (Blender bones point along +Y): the mapping uses Blender's own rest
    matrices, so a bone's deformation (``pose_bone.matrix @ bone.matrix_local.inverted()``) equals the core's
    skinning matrix ``to_root @ inverse(rest to_root)``.
    """

    def __init__(self, object_name: str, skeleton, name: str = "pose receiver"):
        self.object_name = object_name
        self.skeleton = skeleton
        self.name = name
        self.latest: PoseData | None = None
        self.written = 0
        self.rid: int | None = None
        self.thread: Thread | None = None
        self._layout_key = None
        self._warned = False

    def attach(self, thread: Thread) -> int:
        """Register in ``thread`` as receiver and as its last worker; returns the receiver id."""
        self.thread = thread
        self.rid = thread.register_receiver(self)
        thread.register_worker(self, last=True)
        return self.rid

    def detach(self) -> None:
        if self.thread is not None and self.rid is not None:
            self.thread.unregister_receiver(self.rid)
            self.thread.unregister_worker(self)
        self.thread = self.rid = None

    def receive(self, message: Message) -> None:
        self.latest = message.data

    def update(self) -> bool:
        data, self.latest = self.latest, None
        if data is not None:
            self.apply(data.pose)
        return True

    def _layout(self, obj):
        """Index maps between the core skeleton and the armature (cached per armature bone list)."""
        bones = obj.data.bones
        key = (obj.data.name_full, tuple(b.name for b in bones))
        if key == self._layout_key:
            return self._cached
        count = len(bones)
        rest = np.empty(count * 16, dtype=np.float32)
        bones.foreach_get("matrix_local", rest)
        rest = rest.reshape(count, 4, 4).transpose(0, 2, 1).astype(np.float64)  # foreach is column-major
        names = [b.name for b in bones]
        position = {n: i for i, n in enumerate(names)}
        parent = np.array([position[b.parent.name] if b.parent else -1 for b in bones], dtype=np.int64)
        index = {n: i for i, n in enumerate(self.skeleton.names)}
        core = np.array([index.get(n, -1) for n in names], dtype=np.int64)
        mapped = core >= 0
        # correction[i] = rest_to_root^-1 @ blender rest: Blender's bone axes relative to the core bone's.
        core_rest = rest_to_root(self.skeleton)
        correction = np.tile(np.eye(4), (count, 1, 1))
        correction[mapped] = invert_affine(core_rest[core[mapped]]) @ rest[mapped]
        parent_rest = np.where((parent >= 0)[:, None, None], rest[np.maximum(parent, 0)], np.eye(4))
        # basis = B^-1 @ B_parent @ P_parent^-1 @ P: the first two factors are constant per armature.
        fixed = invert_affine(rest) @ parent_rest
        self._cached = (count, rest, parent, core, mapped, correction, fixed)
        self._layout_key = key
        return self._cached

    def basis_matrices(self, obj, pose) -> tuple[np.ndarray, np.ndarray]:
        """``matrix_basis`` (B, 4, 4) for every pose bone of ``obj`` for a core local pose, and the mapped mask."""
        _, rest, parent, core, mapped, correction, fixed = self._layout(obj)
        model = to_root(local_matrices(pose), self.skeleton)  # (J, 4, 4) core model space
        target = rest.copy()  # unmapped bones stay at rest
        target[mapped] = model[core[mapped]] @ correction[mapped]
        parent_target = np.where((parent >= 0)[:, None, None], target[np.maximum(parent, 0)], np.eye(4))
        return fixed @ invert_affine(parent_target) @ target, mapped

    def apply(self, pose) -> bool:
        """Write one local pose into the armature; False (logged once) if the object is gone or not an armature."""
        obj = bpy.data.objects.get(self.object_name)
        if obj is None or obj.type != 'ARMATURE':
            if not self._warned:
                logger.warning("pose receiver: no armature object %r; poses are dropped", self.object_name)
                self._warned = True
            return False
        basis, mapped = self.basis_matrices(obj, pose)
        pose_bones = obj.pose.bones
        current = np.empty(len(pose_bones) * 16, dtype=np.float32)
        pose_bones.foreach_get("matrix_basis", current)
        current = current.reshape(-1, 4, 4)
        current[mapped] = basis[mapped].transpose(0, 2, 1)
        pose_bones.foreach_set("matrix_basis", current.ravel())
        obj.update_tag()
        self.written += 1
        return True


# --- the operator ---------------------------------------------------------------------------------------------


class DRAGONFLY_OT_runtime_loop(bpy.types.Operator):
    """Run Dragonfly's message loop on Blender's main thread: deliver results of worker threads into the scene"""

    bl_idname = "dragonfly.runtime_loop"
    bl_label = "Dragonfly Runtime Loop"
    bl_options = {'INTERNAL'}  # noqa: RUF012 (Blender reads this class attribute)

    interval: bpy.props.FloatProperty(
        name="Interval", description="Seconds between two steps of the loop", default=TIMER_INTERVAL,
        min=0.001, max=1.0)
    steps: bpy.props.IntProperty(
        name="Steps", description="Run this many steps now and finish instead of looping (0: loop until stopped)",
        default=0, min=0)

    @classmethod
    def poll(cls, context):
        if context.window_manager is None:
            cls.poll_message_set("No window manager")
            return False
        return True

    def execute(self, context):
        if self.steps:
            main_thread()
            for _ in range(self.steps):
                if not step():
                    break
            return {'FINISHED'}
        if loop_running():
            return {'CANCELLED'}
        if context.window is None:
            self.report({'ERROR'}, "The runtime loop needs a window (its timer events come from one)")
            return {'CANCELLED'}
        main_thread()
        window_manager = context.window_manager
        timer = window_manager.event_timer_add(self.interval, window=context.window)
        if not window_manager.modal_handler_add(self):
            window_manager.event_timer_remove(timer)
            self.report({'ERROR'}, "Could not add the runtime loop's modal handler")
            return {'CANCELLED'}
        self._loop = _bridge.loop = _Loop(window_manager, timer)
        return {'RUNNING_MODAL'}

    def invoke(self, context, event):
        return self.execute(context)

    def modal(self, context, event):
        return self._loop.on_event(context, event.type)

    def cancel(self, context):
        # Blender cancels a modal operator when its window or file goes away: nobody would drain the main
        # thread's queue any more, so the workers feeding it stop too.
        if not self._loop.ended:
            stop_all()
        self._loop.end()


@persistent
def _on_load_pre(*_args) -> None:
    """A file is about to replace the scene: the threads writing into it stop first."""
    stop_all()


classes = (DRAGONFLY_OT_runtime_loop,)
_register_classes, _unregister_classes = bpy.utils.register_classes_factory(classes)


def register() -> None:
    _register_classes()
    if _on_load_pre not in bpy.app.handlers.load_pre:
        bpy.app.handlers.load_pre.append(_on_load_pre)


def unregister() -> None:
    failed = stop_all()
    if failed:
        logger.error("dragonfly: threads still running at unregister: %s", ", ".join(failed))
    if _on_load_pre in bpy.app.handlers.load_pre:
        bpy.app.handlers.load_pre.remove(_on_load_pre)
    _unregister_classes()
