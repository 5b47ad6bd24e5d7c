"""The editor's work, shared by the operators and the panel's fields: adapter <-> .blend, edits, action writes.

The authoritative state is ``Object.dragonfly`` (see :mod:`..properties`); this module keeps only a cache of the
decoded adapter keyed by the stored ``state_token`` (a fresh token on every write), so undo, redo, save and reload
always read what the .blend holds. Every public function either completes or raises :class:`DragonflyError`
(refusals from the adapter, which changes nothing) with the Blender data unchanged; operators turn that into
``self.report``.
"""

from __future__ import annotations

import base64
import json
import uuid

import bpy
import numpy as np

from ..core.editor.adapter import ModelAdapter, decode_skeleton, decode_take, encode_delta, encode_skeleton, encode_take
from ..core.animation import Take, Track
from ..core.errors import DragonflyEditError, DragonflyError
from ..core.picking import pick
from ..core.pose import rest_to_root, to_root
from ..core.skeleton import Skeleton
from ..core.transforms import quat_to_euler

_cache: dict[str, ModelAdapter] = {}
#: callables ``hook(context, obj)`` run after every successful edit (playback restarts with the edited take)
after_edit_hooks: list = []
_CACHE_SIZE = 4
_syncing = False  # set while this module writes properties whose update callbacks would edit again


# ------------------------------------------------------------------------------------------- state <-> .blend

def editor(obj):
    return obj.dragonfly


def is_editing(obj) -> bool:
    return obj is not None and obj.type == "ARMATURE" and obj.dragonfly.editing


def edited_armature(context):
    """The active object if it is an armature Dragonfly is editing, else None."""
    obj = getattr(context, "active_object", None) or getattr(context, "object", None)
    return obj if is_editing(obj) else None


def load_adapter(obj) -> ModelAdapter:
    """The adapter stored on ``obj`` (decoded once per stored state; cached by its token)."""
    state = obj.dragonfly
    if not state.editing:
        raise DragonflyEditError(f"Dragonfly is not editing {obj.name!r} (run Begin Editing)")
    hit = _cache.get(state.state_token)
    if hit is not None:
        return hit
    try:
        skeleton = decode_skeleton(json.loads(state.skeleton))
        takes = [decode_take(base64.b64decode(t.original), skeleton.bone_count, delta=base64.b64decode(t.delta))
                 for t in state.takes]
        index = min(state.active_take_index, len(takes) - 1)
        adapter = ModelAdapter.from_parts(skeleton, takes, takes[index].name if takes else None)
    except (ValueError, KeyError, IndexError, TypeError) as error:
        raise DragonflyEditError(f"the stored Dragonfly state of {obj.name!r} is not readable: {error}") from None
    _remember(state.state_token, adapter)
    return adapter


def _remember(token: str, adapter: ModelAdapter) -> None:
    for key in [k for k, v in _cache.items() if v is adapter]:
        del _cache[key]  # the adapter changes in place: an old token must not find the new state
    _cache[token] = adapter
    while len(_cache) > _CACHE_SIZE:
        del _cache[next(iter(_cache))]


def forget(obj) -> None:
    """Drop the cached adapter of ``obj`` (the next read decodes the stored state)."""
    _cache.pop(obj.dragonfly.state_token, None)


def store(obj, adapter: ModelAdapter, takes=None, *, deltas_only: bool = False) -> None:
    """Write the adapter into ``obj.dragonfly``: the takes named in ``takes`` (all when None), the take list, the
    active take, and a new state token. ``deltas_only`` rewrites only those takes' (small) delta strings."""
    global _syncing
    state = obj.dragonfly
    names = adapter.take_names
    chosen = set(names if takes is None else takes)
    _syncing = True
    try:
        if not state.skeleton:
            state.skeleton = json.dumps(encode_skeleton(adapter.skeleton))
        for i in reversed(range(len(state.takes))):
            if state.takes[i].take_name not in names:
                state.takes.remove(i)
        existing = {t.take_name: t for t in state.takes}
        for name in names:
            item = existing.get(name)
            new = item is None
            if new:
                item = state.takes.add()
                item.take_name = name
                item.name = name
                item.action = bpy.data.actions.get(name)
                chosen.add(name)
            if name not in chosen:
                continue
            edit = adapter.edit_take(name)
            if new or not deltas_only:  # (reading item.original would copy the whole blob: avoid it)
                item.original = base64.b64encode(encode_take(edit, with_delta=False)).decode("ascii")
                _mirror_keyframes(item, edit.times, state.fps)
            item.delta = base64.b64encode(encode_delta(edit)).decode("ascii")
        for target, name in enumerate(names):  # same order as the adapter
            current = next(i for i, t in enumerate(state.takes) if t.take_name == name)
            if current != target:
                state.takes.move(current, target)
        state.active_take_index = names.index(adapter.active_take)
        state.state_token = uuid.uuid4().hex
    finally:
        _syncing = False
    _remember(state.state_token, adapter)


def _mirror_keyframes(item, times: np.ndarray, fps: float) -> None:
    keys = item.keyframes
    while len(keys) > len(times):
        keys.remove(len(keys) - 1)
    while len(keys) < len(times):
        keys.add()
    frames = times * fps
    keys.foreach_set("time", times.astype(np.float32))
    keys.foreach_set("frame", frames.astype(np.float32))
    item.active_keyframe_index = min(item.active_keyframe_index, len(times) - 1)


def take_item(obj, name: str):
    for item in obj.dragonfly.takes:
        if item.take_name == name:
            return item
    raise DragonflyEditError(f"no take called {name!r}")


# ------------------------------------------------------------------------------------------- actions

def take_action(obj, name: str):
    """The action of take ``name`` (its stored pointer, else the action of that name), or None."""
    item = take_item(obj, name)
    return item.action if item.action is not None else bpy.data.actions.get(name)


def write_actions(obj, adapter: ModelAdapter, takes, *, progress=None) -> None:
    """Write ``original (+) delta`` of ``takes`` into their actions (created when missing) via the bridge."""
    from ..io import core_to_scene

    state = obj.dragonfly
    takes = list(takes)
    items = {t.take_name: t for t in state.takes}
    for i, name in enumerate(takes):
        item = items.get(name)
        action = item.action if item is not None and item.action is not None else bpy.data.actions.get(name)
        # keys at the editor's key-frames only (no extra slerp keys): what the Dope Sheet shows is what the list shows
        action = core_to_scene.take_to_action(obj, adapter.playing_take(name), adapter.skeleton, state.fps,
                                              action=action, slerp_tolerance=None)
        if action.name != name:
            action.name = name
        action.update_tag()
        if item is not None:
            item.action = action
        if progress is not None:
            progress(i + 1, len(takes))


_PROPERTIES = {"translation": ("location",), "rotation": ("rotation_quaternion", "rotation_euler",
                                                             "rotation_axis_angle"), "scale": ("scale",)}


def write_bone_channels(obj, adapter: ModelAdapter, take: str, bone: str, kinds=("translation", "rotation", "scale"),
                        ) -> bool:
    """Rewrite only ``bone``'s F-curves of ``kinds`` in the take's action (the fast path of a transform edit).

    The bridge's ``take_to_action`` writes a one-track take into a scratch action (so every conversion -- rest
    space, quaternion hemispheres, interpolation, Bezier handles -- is the bridge's own), then those curves are
    copied into the take's action, replacing the bone's curves of those channels. Other bones' curves are left as
    they are: they already play the adapter's animation (a take the adapter has not touched plays the original).
    Returns False (nothing written) when the take has no action yet; the caller then writes the whole take.
    """
    from ..io import core_to_scene

    action = take_action(obj, take)
    if action is None:
        return False
    partial = adapter.playing_take(take, bones=[bone])
    if partial.tracks:  # only the channels being rewritten
        track = partial.tracks[0]
        channels = {kind: getattr(track, kind) for kind in kinds if getattr(track, kind) is not None}
        partial = Take(partial.name, [Track(bone, **channels)] if channels else [], partial.start, partial.duration,
                       partial.loop)
    # The bone and its parent are all the bridge needs to convert the bone's keys into Blender's rest space.
    skeleton = adapter.skeleton
    index = skeleton.index(bone)
    parent = int(skeleton.parents[index])
    keep = [index] if parent < 0 else [parent, index]
    local = Skeleton([skeleton.names[i] for i in keep], np.array([-1, 0][:len(keep)]),
                     skeleton.rest_translations[keep], skeleton.rest_rotations[keep], skeleton.rest_scales[keep],
                     skeleton.inverse_bind[keep])
    scratch = bpy.data.actions.new("dragonfly scratch")
    try:
        core_to_scene.take_to_action(obj, partial, local, obj.dragonfly.fps, action=scratch, slerp_tolerance=None)
        source = core_to_scene._channelbag_for(scratch, core_to_scene._slot_for(scratch, obj))
        target = core_to_scene._channelbag_for(action, core_to_scene._slot_for(action, obj))
        base = f'pose.bones["{bpy.utils.escape_identifier(bone)}"]'
        paths = [f"{base}.{prop}" for kind in kinds for prop in _PROPERTIES[kind]]
        written = {(c.data_path, c.array_index) for c in source.fcurves if c.data_path in paths}
        for path in paths:  # curves of these channels the new keys do not have (e.g. Euler after quaternion)
            for component in range(4):
                curve = target.fcurves.find(path, index=component)
                if curve is not None and (path, component) not in written:
                    target.fcurves.remove(curve)
        for curve in source.fcurves:
            if curve.data_path in paths:
                _copy_curve(curve, target, bone)
    finally:
        bpy.data.actions.remove(scratch)
    action.update_tag()
    return True


def _copy_curve(curve, bag, group: str) -> None:
    """Copy ``curve``'s keys into the curve of the same path in ``bag``, in place when it exists (adding or removing
    F-curves makes Blender rebuild the depsgraph relations; rewriting keys does not)."""
    points = curve.keyframe_points
    count = len(points)
    copy = bag.fcurves.find(curve.data_path, index=curve.array_index)
    if copy is None:
        copy = bag.fcurves.new(curve.data_path, index=curve.array_index, group_name=group)
    if len(copy.keyframe_points) != count:
        copy.keyframe_points.clear()
        copy.keyframe_points.add(count)
    for name, width, dtype in (("co", 2, np.float32), ("handle_left", 2, np.float32),
                               ("handle_right", 2, np.float32), ("interpolation", 1, np.int32),
                               ("handle_left_type", 1, np.int32), ("handle_right_type", 1, np.int32)):
        buffer = np.empty(count * width, dtype=dtype)
        points.foreach_get(name, buffer)
        copy.keyframe_points.foreach_set(name, buffer)
    copy.update()


def show_active_take(obj, adapter: ModelAdapter) -> None:
    """Assign the active take's action to the armature (slot included) so Blender plays it."""
    action = take_action(obj, adapter.active_take)
    if action is None:
        return
    if obj.animation_data is None:
        obj.animation_data_create()
    ad = obj.animation_data
    if ad.action != action:
        ad.action = action
    if getattr(ad, "action_slot", None) is None and len(action.slots):
        suitable = list(getattr(ad, "action_suitable_slots", [])) or list(action.slots)
        ad.action_slot = suitable[0]
    # re-evaluate the animation with the rewritten curves (the writers tag the action; this covers the object)
    obj.update_tag(refresh={"OBJECT"})


def active_take_changed(context, obj, state) -> None:
    """Update callback of ``active_take_index`` (the take list): the adapter and the armature follow."""
    if _syncing or not state.editing or not len(state.takes):
        return
    try:
        adapter = load_adapter(obj)
        index = min(state.active_take_index, len(state.takes) - 1)
        name = state.takes[index].take_name
        if name != adapter.active_take:
            adapter.set_active_take(name)
            store(obj, adapter, [])
        show_active_take(obj, adapter)
    except DragonflyError as error:
        print(f"Dragonfly: {error}")


# ------------------------------------------------------------------------------------------- resolving input

def current_time(context, obj) -> float:
    scene = context.scene
    return (scene.frame_current + scene.frame_subframe) / obj.dragonfly.fps


def resolve_take(adapter: ModelAdapter, take: str) -> str:
    name = take or adapter.active_take
    adapter.edit_take(name)
    return name


def resolve_time(context, obj, time: float) -> float:
    return current_time(context, obj) if time < 0 else float(time)


def active_bone_name(obj) -> str | None:
    bone = obj.data.bones.active
    return bone.name if bone is not None else None


def resolve_bone(obj, bone: str) -> str:
    name = bone or active_bone_name(obj)
    if not name:
        raise DragonflyEditError("no bone given and no active bone (pick one first)")
    return name


# ------------------------------------------------------------------------------------------- edits

def run_edit(context, obj, take: str, operation, *, structure: bool, bone: str | None = None,
             kinds=("translation", "rotation", "scale")) -> ModelAdapter:
    """Apply ``operation(adapter, take)`` and write the result into the take's action and the .blend.

    ``operation`` returns the names of the takes it changed (None: just ``take``). A transform edit names its
    ``bone`` (and channel ``kinds``), so only that bone's curves are rewritten.
    """
    adapter = load_adapter(obj)
    name = resolve_take(adapter, take)
    result = operation(adapter, name)
    try:
        changed = [name] if result is None else list(result)
        if structure or bone is None or not write_bone_channels(obj, adapter, name, bone, kinds):
            write_actions(obj, adapter, [n for n in changed if adapter.has_take(n)])
        store(obj, adapter, changed, deltas_only=not structure)
        show_active_take(obj, adapter)
    except Exception:
        forget(obj)  # the adapter changed in place but the .blend may not have: read it back next time
        raise
    for hook in after_edit_hooks:
        hook(context, obj)
    return adapter


def transform_bone(context, obj, kind: str, value, *, take: str = "", bone: str = "", time: float = -1.0,
                   relative: bool = False) -> str:
    """``rotate`` / ``translate`` / ``scale`` one bone at one key-frame; returns a short summary."""
    bone_name = resolve_bone(obj, bone)
    at = resolve_time(context, obj, time)

    def operation(adapter, name):
        getattr(adapter, kind)(name, bone_name, at, value, relative=relative)
    channel = {"rotate": "rotation", "translate": "translation", "scale": "scale"}[kind]
    run_edit(context, obj, take, operation, structure=False, bone=bone_name, kinds=(channel,))
    return f"{kind} {bone_name!r} at t={at:.4g}s"


def reset_bone(context, obj, *, take: str = "", bone: str = "", time: float = -1.0, all_keys: bool = False) -> str:
    bone_name = resolve_bone(obj, bone)
    at = None if all_keys else resolve_time(context, obj, time)

    def operation(adapter, name):
        adapter.reset(name, bone_name, at)
    run_edit(context, obj, take, operation, structure=False, bone=bone_name)
    return f"reset {bone_name!r}" + ("" if at is None else f" at t={at:.4g}s")


def add_keyframe(context, obj, *, take: str = "", time: float = -1.0) -> float:
    at = resolve_time(context, obj, time)

    def operation(adapter, name):
        adapter.add_keyframe(name, at)
    run_edit(context, obj, take, operation, structure=True)
    return at


def delete_keyframe(context, obj, *, take: str = "", time: float = -1.0) -> float:
    at = resolve_time(context, obj, time)

    def operation(adapter, name):
        adapter.delete_keyframe(name, at)
    run_edit(context, obj, take, operation, structure=True)
    return at


def _free_action_name(name: str, own=None) -> None:
    existing = bpy.data.actions.get(name)
    if existing is not None and existing != own:
        raise DragonflyEditError(f"an action called {name!r} already exists")


def _unused_name(adapter: ModelAdapter, name: str) -> str:
    """``name`` or the next ``name.NNN`` free both as a take and as an action."""
    def used(n):
        return adapter.has_take(n) or bpy.data.actions.get(n) is not None
    if not used(name):
        return name
    stem = name[:-4] if len(name) > 4 and name[-4] == "." and name[-3:].isdigit() else name
    n = 1
    while used(f"{stem}.{n:03d}"):
        n += 1
    return f"{stem}.{n:03d}"


def create_take(context, obj, *, take: str = "", name: str = "") -> str:
    """A copy of ``take`` called ``name`` (unique ``take.001`` when empty); its action is a copy of the source's
    action (so curves Dragonfly does not edit come along), then carries the copied take. The copy becomes active."""
    adapter = load_adapter(obj)
    source = resolve_take(adapter, take)
    if name:
        _free_action_name(name)
    name = name or _unused_name(adapter, source)
    source_action = take_action(obj, source)
    copy = None
    if source_action is not None:
        copy = source_action.copy()
        copy.name = name

    def operation(adapter, src):
        adapter.create_take(src, name)
        adapter.set_active_take(name)
        return [name]
    try:
        run_edit(context, obj, source, operation, structure=True)
    except DragonflyError:
        if copy is not None and not adapter.has_take(name):
            bpy.data.actions.remove(copy)
        raise
    return name


def delete_take(context, obj, *, take: str = "") -> str:
    """Delete a take and its action (the last take cannot be deleted)."""
    adapter = load_adapter(obj)
    name = resolve_take(adapter, take)
    action = take_action(obj, name)

    def operation(adapter, n):
        adapter.delete_take(n)
        return []
    run_edit(context, obj, name, operation, structure=True)
    if action is not None:
        ad = obj.animation_data
        if ad is not None and ad.action == action:
            ad.action = None
        bpy.data.actions.remove(action)
    show_active_take(obj, load_adapter(obj))
    return name


def rename_take(context, obj, *, take: str = "", name: str = "") -> str:
    """Rename a take and its action; refuses a name another take or action has."""
    global _syncing
    adapter = load_adapter(obj)
    old = resolve_take(adapter, take)
    action = take_action(obj, old)
    _free_action_name(name, own=action)
    adapter.rename_take(old, name)
    item = take_item(obj, old)
    _syncing = True
    try:
        item.take_name = name
        item.name = name
    finally:
        _syncing = False
    if action is not None:
        action.name = name
        item.action = action
    store(obj, adapter, [name])
    return name


def rename_from_ui(context, item) -> None:
    """Update callback of a take's name in the list: rename the take (or put the old name back if refused)."""
    global _syncing
    if _syncing:
        return
    obj = item.id_data
    wanted, old = item.name, item.take_name
    try:
        rename_take(context, obj, take=old, name=wanted)
    except DragonflyError as error:
        print(f"Dragonfly: {error}")
        _syncing = True
        try:
            item.name = old
        finally:
            _syncing = False


# ------------------------------------------------------------------------------------------- panel fields

def _panel_key(obj):
    adapter = load_adapter(obj)
    bone = active_bone_name(obj)
    if bone is None or bone not in adapter.skeleton.names:
        return None
    time = current_time(bpy.context, obj)
    if adapter.find_key(adapter.active_take, time) is None:
        return None
    return adapter, bone, time


def delta_for_panel(obj, kind: str):
    """Value of a delta field: the active bone's delta at the key-frame under the current frame (or identity)."""
    identity = (1.0, 1.0, 1.0) if kind == "scale" else (0.0, 0.0, 0.0)
    try:
        found = _panel_key(obj) if is_editing(obj) else None
        if found is None:
            return identity
        adapter, bone, time = found
        values = adapter.bone_values(adapter.active_take, bone, time)["delta"]
    except DragonflyError:
        return identity
    if kind == "rotation":
        return tuple(float(v) for v in quat_to_euler(values[1], "XYZ"))
    return tuple(float(v) for v in values[0 if kind == "translation" else 2])


def bone_report(obj, context) -> dict | None:
    """What the panel shows for the active bone at the current frame (None when there is nothing to show)."""
    if not is_editing(obj):
        return None
    try:
        adapter = load_adapter(obj)
    except DragonflyError:
        return None
    bone = active_bone_name(obj)
    time = current_time(context, obj)
    info = {"bone": bone, "time": time, "take": adapter.active_take, "key": None}
    if bone is None or bone not in adapter.skeleton.names:
        return info
    key = adapter.find_key(adapter.active_take, time)
    info["key"] = key
    if key is not None:
        values = adapter.bone_values(adapter.active_take, bone, time)
        t, r, s = values["original"]
        info["original"] = {"rotation": np.degrees(quat_to_euler(r, "XYZ")), "translation": t, "scale": s}
    return info


def set_delta_from_panel(context, obj, kind: str, value) -> None:
    try:
        if _panel_key(obj) is None:
            raise DragonflyEditError("no key-frame at the current frame (add one first)")
        transform_bone(context, obj, {"rotation": "rotate", "translation": "translate", "scale": "scale"}[kind],
                       value)
    except DragonflyError as error:
        print(f"Dragonfly: {error}")


# ------------------------------------------------------------------------------------------- begin / end / pick

def begin(context, obj) -> tuple[ModelAdapter, list[str]]:
    """Snapshot the armature's actions as the original and start editing; returns the adapter and warnings."""
    from ..io import scene_to_core

    actions = scene_to_core.armature_actions(obj)
    if not actions:
        # A rig with no animation yet: one take over the scene's frame range, one key-frame (the rest pose) at
        # its start; its action is created by the first edit.
        scene = context.scene
        fps = scene.render.fps / scene.render.fps_base
        skeleton, _ = scene_to_core.skeleton_from_armature(obj)
        name = obj.name + "Action"
        while bpy.data.actions.get(name) is not None:
            name = _next_free_action_name(name)
        take = Take(name, [], start=scene.frame_start / fps,
                    duration=max(0.0, (scene.frame_end - scene.frame_start) / fps))
        note = f"{obj.name!r} had no action: new take {name!r} with one key-frame"
        return _start(context, obj, ModelAdapter(skeleton, [take]), [note])
    takes, warnings, skeleton = [], [], None
    wm = context.window_manager
    wm.progress_begin(0, len(actions))
    try:
        for done, action in enumerate(actions, 1):  # one action at a time, so the progress bar moves
            model, report = scene_to_core.armature_to_model(obj, context=context, include_geometry=False,
                                                            actions=[action])
            skeleton = skeleton or model.skeleton
            takes.extend(model.takes)
            warnings.extend(str(w) for w in getattr(report, "warnings", []))
            wm.progress_update(done)
    finally:
        wm.progress_end()
    if not takes:
        raise DragonflyEditError(f"{obj.name!r} has no action animating its bones (nothing to edit)")
    return _start(context, obj, ModelAdapter(skeleton, takes), warnings)


def _next_free_action_name(name: str) -> str:
    stem = name[:-4] if len(name) > 4 and name[-4] == "." and name[-3:].isdigit() else name
    n = 1
    while bpy.data.actions.get(f"{stem}.{n:03d}") is not None:
        n += 1
    return f"{stem}.{n:03d}"


def _start(context, obj, adapter: ModelAdapter, warnings: list[str]) -> tuple[ModelAdapter, list[str]]:
    active = obj.animation_data.action if obj.animation_data is not None else None
    if active is not None and adapter.has_take(active.name):
        adapter.set_active_take(active.name)
    state = obj.dragonfly
    state.takes.clear()
    state.skeleton = json.dumps(encode_skeleton(adapter.skeleton))
    state.fps = context.scene.render.fps / context.scene.render.fps_base
    state.editing = True
    store(obj, adapter)
    for item in state.takes:
        item.action = bpy.data.actions.get(item.take_name)
    show_active_take(obj, adapter)
    return adapter, list(dict.fromkeys(warnings))


def end(obj) -> None:
    """Stop editing: the actions keep the edited animation; the stored state is dropped."""
    forget(obj)
    state = obj.dragonfly
    for item in state.takes:
        # the take list's pointer was this action's only user: keep it from being dropped on save
        if item.action is not None and item.action.users <= 1 and not item.action.use_fake_user:
            item.action.use_fake_user = True
    state.takes.clear()
    state.skeleton = ""
    state.state_token = ""
    state.editing = False


def bone_tails(obj, adapter: ModelAdapter) -> np.ndarray:
    """Each core bone's Blender tail in that bone's core rest frame (J, 3)."""
    bones = obj.data.bones
    tails = np.zeros((len(bones), 3), dtype=np.float32)
    bones.foreach_get("tail_local", tails.reshape(-1))
    by_name = {b.name: i for i, b in enumerate(bones)}
    rest = rest_to_root(adapter.skeleton)
    out = np.zeros((adapter.skeleton.bone_count, 3))
    for j, name in enumerate(adapter.skeleton.names):
        if name in by_name:
            inv = np.linalg.inv(rest[j])
            out[j] = (inv[:3, :3] @ tails[by_name[name]]) + inv[:3, 3]
    return out


def bone_visibility(obj, adapter: ModelAdapter) -> np.ndarray:
    bones = obj.data.bones
    visible = np.ones(adapter.skeleton.bone_count, dtype=bool)
    for j, name in enumerate(adapter.skeleton.names):
        bone = bones.get(name)
        if bone is None or bone.hide:
            visible[j] = False
            continue
        collections = list(getattr(bone, "collections", []))
        if collections and not any(getattr(c, "is_visible", True) for c in collections):
            visible[j] = False
    return visible


def pick_bone(context, obj, origin_world, direction_world, radius_scale: float = 0.1) -> tuple[str | None, float]:
    """Pick the bone under a world-space ray on the skeleton posed at the current frame; make it active."""
    adapter = load_adapter(obj)
    time = current_time(context, obj)
    pose = to_root(adapter.sample(adapter.active_take, time), adapter.skeleton)
    world = np.array(obj.matrix_world, dtype=np.float64)
    inverse = np.linalg.inv(world)
    origin = inverse[:3, :3] @ np.asarray(origin_world, dtype=np.float64) + inverse[:3, 3]
    direction = inverse[:3, :3] @ np.asarray(direction_world, dtype=np.float64)
    index, distance = pick(origin, direction, pose, adapter.skeleton, tails=bone_tails(obj, adapter),
                           visible=bone_visibility(obj, adapter), radius_scale=radius_scale)
    if index < 0:
        return None, distance
    name = adapter.skeleton.names[index]
    bone = obj.data.bones.get(name)
    if bone is not None:
        obj.data.bones.active = bone
        for other in obj.data.bones:
            if hasattr(other, "select"):
                other.select = other == bone
        pose_bone = obj.pose.bones.get(name)
        if pose_bone is not None and hasattr(pose_bone, "select"):
            for other in obj.pose.bones:
                other.select = other == pose_bone
    # world distance: the hit point moved back to world space
    hit = origin + direction / np.linalg.norm(direction) * distance
    hit_world = world[:3, :3] @ hit + world[:3, 3]
    return name, float(np.linalg.norm(hit_world - np.asarray(origin_world, dtype=np.float64)))
