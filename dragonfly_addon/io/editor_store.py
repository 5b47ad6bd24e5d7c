"""The editor's store: an armature's model adapter <-> ``Object.dragonfly`` in the .blend, and the edits on it.

What the .blend holds is authoritative (see :mod:`..properties`): the skeleton as JSON and, per take, its original
and its sparse delta as base64 strings (:mod:`..core.editor.serialisation`). The store keeps the decoded adapter of
each armature while the stored ``state_token`` matches (every write makes a new token; undo, redo and reload bring
back an older one, and the adapter is decoded again). An edit changes the adapter, then writes it once: the edited
bones' F-curves in the take's action (:func:`.animation.write_bone_channels`; structural edits rewrite the whole
take), the take's delta string and a new token. The curves follow the core's sampling within
:data:`EDIT_SLERP_TOLERANCE` after every edit (LINEAR rotations as slerp-following BEZIER arcs, the rule of
:func:`.animation.take_to_action`), so Blender plays what the core plays between keys too. Every function completes or raises :class:`DragonflyError` with the
Blender data unchanged.
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass

import bpy
import numpy as np

from ..core.animation import Take
from ..core.editor import (
    ModelAdapter,
    delta_to_text,
    skeleton_from_text,
    skeleton_to_text,
    take_from_text,
    take_to_text,
)
from ..core.errors import DragonflyEditError, DragonflyError
from ..core.picking import pick
from ..core.pose import rest_to_root, to_root
from ..core.transforms import quat_to_euler
from .animation import (
    KINDS,
    armature_channelbag,
    mark_bone_channels,
    take_to_action,
    write_bone_channels,
)
from .armature import skeleton_from_armature

#: the channel a transform edit changes
TRANSFORM_CHANNELS = {"rotate": "rotation", "translate": "translation", "scale": "scale"}
_CACHE_SIZE = 8  # armatures whose decoded adapter is kept
#: The bound (radians) on Blender's playback of an edited rotation channel against the core's slerp. The issue's
#: bound is on vertices (1e-5 of the bounding-box diagonal): a bone's rotation error moves a vertex by at most the
#: angle times its distance from the bone, which is below the diagonal, so 2e-6 rad keeps even a few erring bones in
#: one chain inside it (:data:`.animation.SLERP_TOLERANCE`, 1e-4 rad, moved a leg's foot by 1.7e-5 of the diagonal).
#: Mocap's small per-frame segments stay BEZIER arcs with no extra keys (the arc's error grows like angle^5).
EDIT_SLERP_TOLERANCE = 2e-6


@dataclass
class _Decoded:
    token: str
    adapter: ModelAdapter


_cache: dict[int, _Decoded] = {}  # by the armature object's session_uid
_edits: dict[int, int] = {}  # edits run on each armature this session (playback follows them)
_syncing = False  # set while the store writes properties whose update callbacks would edit again


# ------------------------------------------------------------------------------------------- adapter <-> .blend

def is_editing(obj) -> bool:
    """Whether ``obj`` is an armature Dragonfly is editing (False where the add-on's properties are not registered,
    as for the bridge used from a script)."""
    state = getattr(obj, "dragonfly", None) if obj is not None and obj.type == "ARMATURE" else None
    return bool(state is not None and state.editing)


def load_adapter(obj) -> ModelAdapter:
    """The adapter stored on ``obj`` (decoded once per stored state)."""
    state = obj.dragonfly
    if not state.editing:
        raise DragonflyEditError(f"Dragonfly is not editing {obj.name!r} (run Begin Editing)")
    hit = _cache.get(obj.session_uid)
    if hit is not None and hit.token == state.state_token:
        return hit.adapter
    try:
        skeleton = skeleton_from_text(state.skeleton)
        takes = [take_from_text(t.original, t.delta, skeleton.bone_count) for t in state.takes]
        index = min(state.active_take_index, len(takes) - 1)
        adapter = ModelAdapter.from_parts(skeleton, takes, takes[index].name if takes else None)
    except DragonflyError as error:
        raise DragonflyEditError(f"the stored Dragonfly state of {obj.name!r} is not readable: {error}") from None
    _remember(obj, adapter)
    return adapter


def _remember(obj, adapter: ModelAdapter) -> None:
    key = obj.session_uid
    _cache.pop(key, None)
    _cache[key] = _Decoded(obj.dragonfly.state_token, adapter)
    while len(_cache) > _CACHE_SIZE:
        del _cache[next(iter(_cache))]


def forget(obj=None) -> None:
    """Drop the decoded adapter of ``obj`` (all armatures' when None): the next read decodes the .blend."""
    if obj is None:
        _cache.clear()
    else:
        _cache.pop(obj.session_uid, None)


def edit_count(obj) -> int:
    """How many edits ran on ``obj`` in this session (a playback restarts when it changes)."""
    return _edits.get(obj.session_uid, 0)


def _store(obj, adapter: ModelAdapter, takes=None, *, deltas_only: bool = False) -> None:
    """Write the adapter into ``obj.dragonfly``: the takes named in ``takes`` (all when None), the take list, the
    active take, and a new state token. ``deltas_only`` rewrites only those takes' (small) delta strings."""
    global _syncing
    state = obj.dragonfly
    names = adapter.take_names
    chosen = set(names if takes is None else takes)
    _syncing = True
    try:
        if not state.skeleton:
            state.skeleton = skeleton_to_text(adapter.skeleton)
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
                item.original = take_to_text(edit)
                _mirror_keyframes(item, edit.times, state.fps)
            item.delta = delta_to_text(edit)
            _mirror_layers(item, adapter, name)
        for target, name in enumerate(names):  # same order as the adapter
            current = next(i for i, t in enumerate(state.takes) if t.take_name == name)
            if current != target:
                state.takes.move(current, target)
        state.active_take_index = names.index(adapter.active_take)
        state.state_token = uuid.uuid4().hex
    finally:
        _syncing = False
    _remember(obj, adapter)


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


def _mirror_layers(item, adapter: ModelAdapter, take: str) -> None:
    """The take item's layer list mirrors the adapter's layers (names, flags, ranges, the active one)."""
    layers = adapter.layers(take)
    mirror = item.layers
    while len(mirror) > len(layers):
        mirror.remove(len(mirror) - 1)
    while len(mirror) < len(layers):
        mirror.add()
    for entry, layer in zip(mirror, layers):
        entry.name, entry.weight, entry.mute, entry.solo = layer.name, layer.weight, layer.mute, layer.solo
        entry.range_start = layer.range_start if np.isfinite(layer.range_start) else -1e9
        entry.range_end = layer.range_end if np.isfinite(layer.range_end) else 1e9
        entry.falloff, entry.keys = layer.falloff, layer.key_count
    active = adapter.active_layer(take)
    item.active_layer_index = next((i for i, layer in enumerate(layers) if layer.name == active), 0)


def _take_item(obj, name: str):
    for item in obj.dragonfly.takes:
        if item.take_name == name:
            return item
    raise DragonflyEditError(f"no take called {name!r}")


# ------------------------------------------------------------------------------------------- actions

def take_action(obj, name: str):
    """The action of take ``name`` (its stored pointer, else the action of that name), or None."""
    item = _take_item(obj, name)
    return item.action if item.action is not None else bpy.data.actions.get(name)


def write_actions(obj, adapter: ModelAdapter, takes, *, progress=None) -> None:
    """Write ``original (+) delta`` of ``takes`` into their actions (created when missing)."""
    state = obj.dragonfly
    takes = list(takes)
    items = {t.take_name: t for t in state.takes}
    for i, name in enumerate(takes):
        item = items.get(name)
        action = item.action if item is not None and item.action is not None else bpy.data.actions.get(name)
        # LINEAR rotations as BEZIER arcs that follow the core's slerp (extra keys only where an arc cannot)
        action = take_to_action(obj, adapter.playing_take(name), adapter.skeleton, state.fps, action=action,
                                slerp_tolerance=EDIT_SLERP_TOLERANCE)
        if action.name != name:
            action.name = name
        action.update_tag()
        if item is not None:
            item.action = action
        if progress is not None:
            progress(i + 1, len(takes))


def _write_bone(obj, adapter: ModelAdapter, take: str, bone: str, kinds) -> bool:
    """Rewrite only ``bone``'s F-curves of ``kinds`` in the take's action (the other bones' curves already play the
    adapter). False (nothing written) when the take has no action or the action no curves of this armature yet:
    the caller then writes the whole take."""
    action = take_action(obj, take)
    bag = armature_channelbag(obj, action) if action is not None else None
    if bag is None:
        return False
    records = write_bone_channels(bag, adapter.skeleton, adapter.playing_take(take, bones=[bone]), [bone],
                                  obj.dragonfly.fps, armature_obj=obj, slerp_tolerance=EDIT_SLERP_TOLERANCE,
                                  kinds=kinds)
    mark_bone_channels(action, records, [bone], kinds)
    action.update_tag()
    return True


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


# ------------------------------------------------------------------------------------------- resolving input

def current_time(scene, obj) -> float:
    return (scene.frame_current + scene.frame_subframe) / obj.dragonfly.fps


def resolve_time(scene, obj, time: float) -> float:
    """``time`` in seconds, or the current frame's time when negative (the operators' convention)."""
    return current_time(scene, obj) if time < 0 else float(time)


def active_bone_name(obj) -> str | None:
    bone = obj.data.bones.active
    return bone.name if bone is not None else None


def resolve_bone(obj, bone: str) -> str:
    """``bone``, or the active bone's name when empty."""
    name = bone or active_bone_name(obj)
    if not name:
        raise DragonflyEditError("no bone given and no active bone (pick one first)")
    return name


def _resolve_take(adapter: ModelAdapter, take: str) -> str:
    name = take or adapter.active_take
    adapter.edit_take(name)
    return name


# ------------------------------------------------------------------------------------------- edits

def _run_edit(obj, take: str, operation, *, structure: bool, bone: str | None = None, kinds=KINDS) -> ModelAdapter:
    """Apply ``operation(adapter, take)`` and write the result into the take's action and the .blend.

    ``operation`` returns the names of the takes it changed (None: just ``take``). A transform edit names its
    ``bone`` (and channel ``kinds``), so only those curves are rewritten.
    """
    adapter = load_adapter(obj)
    name = _resolve_take(adapter, take)
    result = operation(adapter, name)
    try:
        whole = isinstance(result, tuple)  # (None, True): this edit needs the whole take rewritten
        if whole:
            result = result[0]
        changed = [name] if result is None else list(result)
        if structure or whole or bone is None or not _write_bone(obj, adapter, name, bone, kinds):
            write_actions(obj, adapter, [n for n in changed if adapter.has_take(n)])
        _store(obj, adapter, changed, deltas_only=not structure)
        show_active_take(obj, adapter)
    except Exception:
        forget(obj)  # the adapter changed in place but the .blend may not have: read it back next time
        raise
    _edits[obj.session_uid] = edit_count(obj) + 1
    return adapter


def transform_bone(obj, kind: str, value, *, take: str, bone: str, time: float, relative: bool = False,
                   range_start: float | None = None, range_end: float | None = None, falloff: float = 0.0) -> None:
    """``rotate`` / ``translate`` / ``scale`` (``kind``) the delta of ``bone`` at the key-frame at ``time``; with
    ``range_start`` / ``range_end`` a range edit in the take's active layer (see ``ModelAdapter.rotate``)."""
    if kind not in TRANSFORM_CHANNELS:
        raise DragonflyEditError(f"unknown transform {kind!r} (expected one of {', '.join(TRANSFORM_CHANNELS)})")
    edit = {"rotate": ModelAdapter.rotate, "translate": ModelAdapter.translate, "scale": ModelAdapter.scale}[kind]

    ranged = {} if range_start is None and range_end is None else {
        "range_start": range_start, "range_end": range_end, "falloff": falloff}

    def operation(adapter, name):
        stack = adapter.edit_take(name).layers
        knots = _layer_knots(stack) if ranged else None
        edit(adapter, name, bone, time, value, relative=relative, **ranged)
        if ranged and not np.array_equal(knots, _layer_knots(stack)):
            return None, True  # a range, falloff or layer key moved: the other bones' layered curves change too
        return None
    _run_edit(obj, take, operation, structure=False, bone=bone, kinds=(TRANSFORM_CHANNELS[kind],))


def _layer_knots(stack) -> np.ndarray:
    """Where the playing layers put key-frames and corners, with each layer's weight and envelope: while these stay
    the same, a range edit changes only the edited bone's layered curves (the layered take is keyed at these times
    plus the take's key-frames, and an un-driven bone's curve splits exactly at any of them)."""
    rows = [np.concatenate([[layer.weight, layer.range_start, layer.range_end, layer.falloff], layer.edge_times()])
            for layer in stack.playing()]
    return np.concatenate(rows) if rows else np.zeros(0)


def _layer_edit(obj, take: str, operation) -> None:
    """A layer edit: the whole take's curves follow (a layer may drive several bones), its delta string too."""
    _run_edit(obj, take, operation, structure=False)


def add_layer(obj, *, take: str = "", name: str = "") -> str:
    """A new empty layer on the take (it becomes the active layer); returns its name."""
    made = []

    def operation(adapter, t):
        made.append(adapter.add_layer(t, name))
    _layer_edit(obj, take, operation)
    return made[0]


def select_layer(obj, *, take: str = "", name: str) -> None:
    _layer_edit(obj, take, lambda adapter, t: adapter.set_active_layer(t, name))


def delete_layer(obj, *, take: str = "", name: str = "") -> str:
    """Delete a layer (the active one when ``name`` is empty); returns its name."""
    gone = []

    def operation(adapter, t):
        gone.append(name or adapter.active_layer(t) or "")
        adapter.delete_layer(t, gone[0])
    _layer_edit(obj, take, operation)
    return gone[0]


def set_layer(obj, *, take: str = "", name: str = "", **values) -> None:
    """Set a layer's ``weight`` / ``mute`` / ``solo`` / ``range_start`` / ``range_end`` / ``falloff``."""
    def operation(adapter, t):
        adapter.set_layer(t, name or adapter.active_layer(t) or "", **values)
    _layer_edit(obj, take, operation)


def apply_layer(obj, *, take: str = "", name: str = "") -> str:
    """Bake a layer into the take (its delta) and delete it; returns its name."""
    done = []

    def operation(adapter, t):
        done.append(name or adapter.active_layer(t) or "")
        adapter.apply_layer(t, done[0])
    _layer_edit(obj, take, operation)
    return done[0]


def layer_item_changed(item) -> None:
    """A layer's weight, mute or solo was changed in the layer list: edit the adapter (or put the value back)."""
    if _syncing:
        return
    obj = item.id_data
    take = next((t for t in obj.dragonfly.takes if any(entry == item for entry in t.layers)), None)
    if take is None:
        return
    try:
        set_layer(obj, take=take.take_name, name=item.name, weight=item.weight, mute=item.mute, solo=item.solo)
    except DragonflyError as error:
        print(f"Dragonfly: {error}")
        forget(obj)


def layer_list_changed(take_item) -> None:
    """A click in the layer list: that layer becomes the active one."""
    if _syncing or not len(take_item.layers):
        return
    index = min(take_item.active_layer_index, len(take_item.layers) - 1)
    try:
        select_layer(take_item.id_data, take=take_item.take_name, name=take_item.layers[index].name)
    except DragonflyError as error:
        print(f"Dragonfly: {error}")


def reset_bone(obj, *, take: str, bone: str, time: float | None) -> None:
    """Reset the delta of ``bone`` at the key-frame at ``time`` (every key-frame when None)."""
    def operation(adapter, name):
        adapter.reset(name, bone, time)
    _run_edit(obj, take, operation, structure=False, bone=bone)


def add_keyframe(obj, *, take: str, time: float) -> None:
    def operation(adapter, name):
        adapter.add_keyframe(name, time)
    _run_edit(obj, take, operation, structure=True)


def delete_keyframe(obj, *, take: str, time: float) -> None:
    def operation(adapter, name):
        adapter.delete_keyframe(name, time)
    _run_edit(obj, take, operation, structure=True)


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


def create_take(obj, *, take: str = "", name: str = "") -> str:
    """A copy of ``take`` called ``name`` (unique ``take.001`` when empty); its action is a copy of the source's
    action (so curves Dragonfly does not edit come along), then carries the copied take. The copy becomes active."""
    adapter = load_adapter(obj)
    source = _resolve_take(adapter, take)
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
        _run_edit(obj, source, operation, structure=True)
    except DragonflyError:
        if copy is not None and not adapter.has_take(name):
            bpy.data.actions.remove(copy)
        raise
    return name


def delete_take(obj, *, take: str = "") -> str:
    """Delete a take and its action (the last take cannot be deleted)."""
    adapter = load_adapter(obj)
    name = _resolve_take(adapter, take)
    action = take_action(obj, name)

    def operation(adapter, n):
        adapter.delete_take(n)
        return []
    _run_edit(obj, name, operation, structure=True)
    if action is not None:
        ad = obj.animation_data
        if ad is not None and ad.action == action:
            ad.action = None
        bpy.data.actions.remove(action)
    show_active_take(obj, load_adapter(obj))
    return name


def rename_take(obj, *, take: str = "", name: str = "") -> str:
    """Rename a take and its action; refuses a name another take or action has."""
    global _syncing
    adapter = load_adapter(obj)
    old = _resolve_take(adapter, take)
    action = take_action(obj, old)
    _free_action_name(name, own=action)
    adapter.rename_take(old, name)
    item = _take_item(obj, old)
    _syncing = True
    try:
        item.take_name = name
        item.name = name
    finally:
        _syncing = False
    if action is not None:
        action.name = name
        item.action = action
    _store(obj, adapter, [name])
    return name


# ------------------------------------------------------------------------------------------- property callbacks

def take_list_changed(obj) -> None:
    """``active_take_index`` changed (a click in the take list): the adapter and the armature follow."""
    state = obj.dragonfly
    if _syncing or not state.editing or not len(state.takes):
        return
    try:
        adapter = load_adapter(obj)
        index = min(state.active_take_index, len(state.takes) - 1)
        name = state.takes[index].take_name
        if name != adapter.active_take:
            adapter.set_active_take(name)
            _store(obj, adapter, [])
        show_active_take(obj, adapter)
    except DragonflyError as error:
        print(f"Dragonfly: {error}")


def take_name_changed(item) -> None:
    """A take's name was edited in the list: rename the take (or put the old name back if refused)."""
    global _syncing
    if _syncing or item.name == item.take_name or not item.take_name:
        return
    wanted, old = item.name, item.take_name
    try:
        rename_take(item.id_data, take=old, name=wanted)
    except DragonflyError as error:
        print(f"Dragonfly: {error}")
        _syncing = True
        try:
            item.name = old
        finally:
            _syncing = False


def _key_under_frame(scene, obj):
    """``(adapter, bone, time)`` of the active bone at the key-frame under the current frame, or None."""
    adapter = load_adapter(obj)
    bone = active_bone_name(obj)
    if bone is None or bone not in adapter.skeleton.names:
        return None
    time = current_time(scene, obj)
    if adapter.find_key(adapter.active_take, time) is None:
        return None
    return adapter, bone, time


def delta_at_frame(scene, obj, kind: str) -> tuple[float, float, float]:
    """A delta field's value: the active bone's delta at the key-frame under the current frame (else identity);
    ``kind`` is ``rotation`` (Euler XYZ), ``translation`` or ``scale``."""
    identity = (1.0, 1.0, 1.0) if kind == "scale" else (0.0, 0.0, 0.0)
    try:
        found = _key_under_frame(scene, obj) if is_editing(obj) else None
        if found is None:
            return identity
        adapter, bone, time = found
        values = adapter.bone_values(adapter.active_take, bone, time)["delta"]
    except DragonflyError:
        return identity
    if kind == "rotation":
        return tuple(float(v) for v in quat_to_euler(values[1], "XYZ"))
    return tuple(float(v) for v in values[0 if kind == "translation" else 2])


def set_delta_at_frame(scene, obj, kind: str, value) -> None:
    """Setting a delta field: the same edit as ``dragonfly.rotate_bone`` etc. at the key-frame under the frame."""
    try:
        found = _key_under_frame(scene, obj)
        if found is None:
            raise DragonflyEditError("no key-frame at the current frame (add one first)")
        _, bone, time = found
        operation = {"rotation": "rotate", "translation": "translate", "scale": "scale"}[kind]
        transform_bone(obj, operation, value, take="", bone=bone, time=time)
    except DragonflyError as error:
        print(f"Dragonfly: {error}")


def bone_report(scene, obj) -> dict | None:
    """What the panel shows for the active bone at the current frame (None when there is nothing to show)."""
    if not is_editing(obj):
        return None
    try:
        adapter = load_adapter(obj)
    except DragonflyError:
        return None
    bone = active_bone_name(obj)
    time = current_time(scene, obj)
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


# ------------------------------------------------------------------------------------------- begin / end / pick

def attach_layers(obj, takes) -> None:
    """Give each of ``takes`` (read back from ``obj``'s actions) the layers its edited take has (``Take.layers``:
    the base under them and the layers as plain data), when ``obj`` is being edited."""
    if not is_editing(obj):
        return
    adapter = load_adapter(obj)
    for take in takes:
        if adapter.has_take(take.name) and adapter.layers(take.name):
            take.layers = adapter.export_take(take.name).layers


def begin(context, obj, layers: dict | None = None) -> tuple[ModelAdapter, list[str]]:
    """Snapshot the armature's actions as the original and start editing; returns the adapter and warnings.

    ``layers`` (take name -> :class:`~dragonfly_addon.core.layers.TakeLayers`, from a ``.dfly`` file): those takes
    are opened as their base with the layers on top (the actions hold what plays, layers included).
    """
    from .animation_reader import armature_actions
    from .model import armature_to_model

    actions = armature_actions(obj)
    if not actions:
        # A rig with no animation yet: one take over the scene's frame range, one key-frame (the rest pose) at
        # its start; its action is created by the first edit.
        scene = context.scene
        fps = scene.render.fps / scene.render.fps_base
        skeleton, _ = skeleton_from_armature(obj)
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
            model, report = armature_to_model(obj, context=context, include_geometry=False,
                                                            actions=[action])
            skeleton = skeleton or model.skeleton
            for take in model.takes:
                if layers and take.name in layers:
                    take.layers = layers[take.name]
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
    state.skeleton = skeleton_to_text(adapter.skeleton)
    state.fps = context.scene.render.fps / context.scene.render.fps_base
    state.editing = True
    _store(obj, adapter)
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


def _bone_tails(obj, adapter: ModelAdapter) -> np.ndarray:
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


def _bone_visibility(obj, adapter: ModelAdapter) -> np.ndarray:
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


def pick_bone(scene, obj, origin_world, direction_world, radius_scale: float = 0.1) -> tuple[str | None, float]:
    """Pick the bone under a world-space ray on the skeleton posed at the current frame; make it active."""
    adapter = load_adapter(obj)
    time = current_time(scene, obj)
    pose = to_root(adapter.sample(adapter.active_take, time), adapter.skeleton)
    world = np.array(obj.matrix_world, dtype=np.float64)
    if abs(np.linalg.det(world[:3, :3])) < 1e-12:
        raise DragonflyEditError(f"{obj.name!r} has zero scale: no bone can be picked")
    inverse = np.linalg.inv(world)
    origin = inverse[:3, :3] @ np.asarray(origin_world, dtype=np.float64) + inverse[:3, 3]
    direction = inverse[:3, :3] @ np.asarray(direction_world, dtype=np.float64)
    index, distance = pick(origin, direction, pose, adapter.skeleton, tails=_bone_tails(obj, adapter),
                           visible=_bone_visibility(obj, adapter), radius_scale=radius_scale)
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
