"""Core take -> Blender action, and the one rule for which action slot animates an armature and which channel bag
holds its curves (the reader, :mod:`.animation_reader`, and the editor store use the same rule).

Interpolation: STEP -> CONSTANT, LINEAR -> LINEAR, CUBICSPLINE -> BEZIER with handles at 1/3 of each segment
(exactly glTF's Hermite curve), NEAREST -> CONSTANT keys at the midpoints. Blender lerps quaternion components
where the core slerps: a LINEAR rotation channel whose lerp strays more than ``slerp_tolerance`` (radians, default
:data:`SLERP_TOLERANCE`) from the slerp is written as BEZIER keys whose handles are slerp's own end tangents; only
segments that arc cannot follow within the tolerance get slerp keys between. ``slerp_tolerance=None``: plain LINEAR.
Every action records the take it was written from (:func:`mark_action`), so reading it back returns the take's own
keys and framing for everything not edited in Blender since. Bones the take does not animate but whose core rest
differs from the Blender rest get constant keys, so the action plays the core pose.
"""

from __future__ import annotations

import numpy as np

from ..core import Channel, Interpolation, LoopMode, Skeleton, Take
from ..core.errors import DragonflyError
from ..core.transforms import quat_conjugate, quat_multiply, quat_rotate, slerp
from .armature import blender_rest, to_basis_rotation, to_basis_translation
from .blender_math import xyzw_to_wxyz
from .curves import (
    BEZIER,
    CONSTANT,
    LINEAR,
    LOOP_PROPERTY,
    MARK_VERSION,
    TAKE_PROPERTY,
    curves_fingerprint,
    linear_quaternion_deviation,
    piece_fractions,
)

_FREE = 0  # Blender's handle type enum value
#: Default bound (radians) on Blender's component lerp of quaternion keys vs the core's slerp, between keys: 1e-4 rad
#: (0.006 degree, 1e-4 of a bone's length at its tip). nlerp differs from slerp by about 2e-5 rad on a 10 degree
#: segment and 1.7e-4 rad on a 20 degree one, so only segments over ~17 degrees get extra keys.
SLERP_TOLERANCE = 1e-4
# Blender's FCurve.update() merges keys 0.01 frames apart or closer into one (the first key's frame, the last one's
# value), so a key written that close to its neighbour is lost; keys are written more than this far apart (in
# float32 frames, as Blender stores them; a small margin over Blender's threshold).
MIN_KEY_SPACING = 0.0105
#: The channels of a track, in the order they are written.
KINDS = ("translation", "rotation", "scale")
#: The pose-bone properties each channel kind may be keyed on (what rewriting a channel replaces).
KIND_PROPERTIES = {"translation": ("location",),
                   "rotation": ("rotation_quaternion", "rotation_euler", "rotation_axis_angle"),
                   "scale": ("scale",)}


# --- the slot / channel bag rule -------------------------------------------------------------------------------

def _bone_curves_in(action, slot) -> bool:
    from bpy_extras.anim_utils import action_get_channelbag_for_slot

    bag = action_get_channelbag_for_slot(action, slot)
    return bag is not None and any(c.data_path.startswith("pose.bones[") for c in bag.fcurves)


def armature_action_slot(armature_obj, action, *, ensure: bool = False):
    """The slot of ``action`` that animates ``armature_obj``, or None (``ensure``: a new object slot then).

    In order: the slot assigned with the action; an object slot this armature uses; among object slots no other
    ID uses, the one named after the armature (``"OB" + name``), else the first with pose-bone curves. Slots other
    objects use are theirs, never this armature's.
    """
    anim = armature_obj.animation_data
    if anim is not None and anim.action == action and anim.action_slot is not None:
        return anim.action_slot
    candidates = [s for s in action.slots if s.target_id_type in ("OBJECT", "UNSPECIFIED")]
    for slot in candidates:
        if armature_obj in slot.users():
            return slot
    free = [s for s in candidates if not s.users()]
    for slot in free:
        if slot.identifier == "OB" + armature_obj.name:
            return slot
    for slot in free:
        if _bone_curves_in(action, slot):
            return slot
    if ensure:
        return action.slots.new(id_type="OBJECT", name=armature_obj.name)
    return None


def armature_channelbag(armature_obj, action, ensure: bool = False):
    """The channel bag of ``action`` holding ``armature_obj``'s curves (the first one of its
    :func:`armature_action_slot`), or None; ``ensure`` creates the slot, layer, strip and bag when missing."""
    from bpy_extras.anim_utils import action_ensure_channelbag_for_slot, action_get_channelbag_for_slot

    slot = armature_action_slot(armature_obj, action, ensure=ensure)
    if slot is None:
        return None
    bag = action_get_channelbag_for_slot(action, slot)
    if bag is None and ensure:
        bag = action_ensure_channelbag_for_slot(action, slot)
    return bag


# --- core channels as Blender keys -----------------------------------------------------------------------------

def _lerp_within(values, tolerance) -> bool:
    """True when Blender's component lerp of the quaternion keys ``values`` (K, 4), taken in one hemisphere, stays
    within ``tolerance`` radians of the core's slerp on every segment."""
    if len(values) < 2:
        return True
    dot = np.abs(np.einsum("ki,ki->k", values[:-1], values[1:]))
    # the difference grows with the segment angle (like omega^3): measure it once on the widest segment
    big = float(np.arccos(np.clip(dot, -1.0, 1.0)).max())
    if big < 1e-4:
        return True
    return linear_quaternion_deviation(np.array([[1.0, 0.0, 0.0, 0.0], [np.cos(big), np.sin(big), 0.0, 0.0]])) \
        <= tolerance


def _hermite_arc_error(omega: np.ndarray, samples: int = 33) -> np.ndarray:
    """Rotation angle (radians) between slerp over a quaternion angle ``omega`` (K,) and the cubic Hermite through
    its ends with slerp's end tangents, component-wise then normalised (what Blender plays of BEZIER keys)."""
    omega = np.asarray(omega, dtype=np.float64)[:, None]
    u = np.linspace(0.0, 1.0, samples)[None, :]
    h10, h01, h11 = u ** 3 - 2 * u ** 2 + u, -2 * u ** 3 + 3 * u ** 2, u ** 3 - u ** 2
    h00 = 1.0 - h01
    # in the plane of the arc: a = (1, 0), b = (cos w, sin w), tangents w * (0, 1) and w * (-sin w, cos w)
    x = h00 + h01 * np.cos(omega) - h11 * omega * np.sin(omega)
    y = h10 * omega + h01 * np.sin(omega) + h11 * omega * np.cos(omega)
    return 2.0 * np.abs(np.arctan2(y, x) - u * omega).max(axis=1)


def _one_hemisphere(q: np.ndarray) -> np.ndarray:
    """Quaternion keys (K, 4) with signs flipped so neighbours are in one hemisphere (Blender lerps components)."""
    flips = np.concatenate([[False], np.einsum("ki,ki->k", q[1:], q[:-1]) < 0])
    return np.where((np.cumsum(flips) % 2 == 1)[:, None], -q, q)


def _arc_pieces(omega: np.ndarray, tolerance: float, most=256) -> np.ndarray:
    """Pieces per segment so that each piece's Hermite arc follows the slerp within ``tolerance``, at most ``most``
    (an int or one per segment)."""
    pieces = np.ones(len(omega), dtype=np.int64)
    most = np.broadcast_to(np.asarray(most, dtype=np.int64), pieces.shape)
    for _ in range(12):  # a few rounds over segments only (the error falls like pieces^-5)
        over = (_hermite_arc_error(omega / pieces) > tolerance) & (pieces < most)
        if not over.any():
            break
        pieces[over] = np.minimum(most[over], np.ceil(pieces[over] * np.maximum(
            (_hermite_arc_error(omega[over] / pieces[over]) / tolerance) ** 0.2, 1.01))).astype(np.int64)
    return pieces


def _spaced(frames: np.ndarray) -> np.ndarray:
    """Mask of the keys at ``frames`` (sorted) to write so that no two are within :data:`MIN_KEY_SPACING` (which
    Blender would merge): a key closer than that to the key before it is dropped; the first and last keys stay."""
    frames = np.asarray(frames, dtype=np.float32).astype(np.float64)  # what Blender will compare
    mask = np.ones(len(frames), dtype=bool)
    if len(frames) < 2:
        return mask
    mask[1:] = np.diff(frames) > MIN_KEY_SPACING  # each kept key is that far from its predecessor, kept or not
    if not mask[-1]:  # keep the last key (the take's end) instead of the kept key just before it
        mask[-1] = True
        before = np.flatnonzero(mask[:-1])[-1]
        if before > 0 and frames[-1] - frames[before] <= MIN_KEY_SPACING:
            mask[before] = False
        elif before == 0:
            mask[-1] = False
    return mask


def _spaced_channel(channel, fps):
    """``channel`` without the keys Blender could not keep apart (see :func:`_spaced`); itself when none are."""
    mask = _spaced(channel.times * fps)
    if mask.all():
        return channel
    tangents = {name: getattr(channel, name)[mask] for name in ("in_tangents", "out_tangents")
                if getattr(channel, name) is not None}
    return Channel(channel.times[mask], channel.values[mask], channel.interpolation, **tangents)


def _slerp_as_bezier(times, values, tolerance, min_spacing=0.0):
    """LINEAR (slerp) quaternion keys as Blender BEZIER keys: per segment a component-wise cubic Hermite with
    slerp's own end tangents, which Blender plays within ``tolerance`` radians of the slerp for segments up to
    ~80 degrees at 1e-4 rad (the error grows like angle^5, nlerp's like angle^3), so the keys stay the take's own;
    longer segments get slerp keys between. Returns ``(times, values, in_tangents/s, out_tangents/s, keep)``.
    """
    q = _one_hemisphere(np.asarray(values, dtype=np.float64))
    keep = None
    omega = np.arccos(np.clip(np.einsum("ki,ki->k", q[:-1], q[1:]), -1.0, 1.0))
    if np.any(_hermite_arc_error(omega) > tolerance):
        # no piece shorter than min_spacing (seconds): Blender would merge its keys
        most = np.clip(np.floor(np.diff(times) / (2.0 * min_spacing)), 1, 256) if min_spacing > 0 else 256
        pieces = _arc_pieces(omega, tolerance, most)
        seg = np.repeat(np.arange(len(omega)), pieces)
        local = piece_fractions(pieces)
        times = np.concatenate([times[:-1][seg] + (times[1:] - times[:-1])[seg] * local, times[-1:]])
        q = _one_hemisphere(np.concatenate([slerp(q[:-1][seg], q[1:][seg], local[:, None]), q[-1:]]))
        keep = np.concatenate([[0], np.cumsum(pieces)])
        omega = np.arccos(np.clip(np.einsum("ki,ki->k", q[:-1], q[1:]), -1.0, 1.0))
    a, b = q[:-1], q[1:]
    dt = np.diff(times)[:, None]
    sin = np.sin(omega)[:, None]
    cos = np.cos(omega)[:, None]
    small = sin < 1e-9
    rate = np.where(small, 1.0, omega[:, None] / np.where(small, 1.0, sin)) / dt
    start = np.where(small, b - a, b - a * cos) * rate  # d slerp / dt at the segment's start
    end = np.where(small, b - a, b * cos - a) * rate  # ... and at its end
    out_t = np.concatenate([start, end[-1:]])
    in_t = np.concatenate([start[:1], end])
    return times, q, in_t, out_t, keep


def _channel_keys(channel, fps, slerp_tolerance, is_rotation):
    """(frames, values, in_tangents/s, out_tangents/s, blender interpolation, keep) of a core channel.

    ``keep`` indexes the channel's own keys among the written ones when slerp keys were added (else None).
    """
    times = channel.times
    values = channel.values
    mode = channel.interpolation
    if mode == Interpolation.CUBICSPLINE:
        return times * fps, values, channel.in_tangents, channel.out_tangents, BEZIER, None
    if mode == Interpolation.STEP:
        return times * fps, values, None, None, CONSTANT, None
    if mode == Interpolation.NEAREST:
        mid = np.concatenate([times[:1], 0.5 * (times[:-1] + times[1:])])
        return mid * fps, values, None, None, CONSTANT, None
    if is_rotation and slerp_tolerance is not None and len(times) > 1:
        if _lerp_within(values, slerp_tolerance):  # Blender's lerp is close enough
            return times * fps, values, None, None, LINEAR, None
        times, values, in_t, out_t, keep = _slerp_as_bezier(times, values, slerp_tolerance, MIN_KEY_SPACING / fps)
        return times * fps, values, in_t, out_t, BEZIER, keep
    return times * fps, values, None, None, LINEAR, None


def _to_basis(kind: str, values, in_t, out_t, rest_t, rest_q):
    """A channel's values and tangents in Blender's basis (relative to the bone's rest), Blender's layout."""
    if kind == "translation":
        basis = to_basis_translation(values, rest_t, rest_q)

        def tangent(v):
            return quat_rotate(quat_conjugate(rest_q), v)
    elif kind == "rotation":
        basis = to_basis_rotation(values, rest_q)

        def tangent(v):
            return quat_multiply(quat_conjugate(rest_q), v)
    else:
        basis = np.asarray(values, dtype=np.float64)

        def tangent(v):
            return np.asarray(v, dtype=np.float64)
    in_b = tangent(in_t) if in_t is not None else None
    out_b = tangent(out_t) if out_t is not None else None
    if kind == "rotation":
        return xyzw_to_wxyz(basis), *(xyzw_to_wxyz(t) if t is not None else None for t in (in_b, out_b))
    return basis, in_b, out_b


def _is_rest(kind: str, basis: np.ndarray) -> bool:
    """Whether one Blender basis value (wxyz for rotations) is the rest (what Blender plays without a curve)."""
    if kind == "rotation":
        return abs(abs(float(basis[0])) - 1.0) < 1e-12
    identity = np.zeros(3) if kind == "translation" else np.ones(3)
    return bool(np.allclose(basis, identity, rtol=0, atol=1e-12))


def _bezier_handles(frames, values, in_b, out_b, fps) -> np.ndarray:
    """(K, C, 4) handles [left frame, left value, right frame, right value] at 1/3 of each neighbouring segment."""
    dt = np.diff(frames) / fps  # seconds
    before = np.concatenate([dt[:1], dt]) if len(dt) else np.ones(1)
    after = np.concatenate([dt, dt[-1:]]) if len(dt) else np.ones(1)
    shape = values.shape
    handles = np.empty((*shape, 4))
    handles[..., 0] = np.broadcast_to((frames - before * fps / 3)[:, None], shape)
    handles[..., 1] = values - in_b * before[:, None] / 3
    handles[..., 2] = np.broadcast_to((frames + after * fps / 3)[:, None], shape)
    handles[..., 3] = values + out_b * after[:, None] / 3
    return handles


def _fill_curve(bag, data_path, index, group, frames, values, interpolation, handles=None):
    """Write keys into ``bag``'s curve (``data_path``, ``index``), in place when it exists (adding F-curves makes
    Blender rebuild depsgraph relations; rewriting keys does not). ``handles`` (K, 4) for BEZIER keys."""
    curve = bag.fcurves.find(data_path, index=index)
    if curve is None:
        curve = bag.fcurves.new(data_path, index=index, group_name=group)
    else:
        curve.keyframe_points.clear()
    count = len(frames)
    points = curve.keyframe_points
    points.add(count)
    co = np.empty((count, 2), dtype=np.float32)
    co[:, 0] = frames
    co[:, 1] = values
    points.foreach_set("co", co.reshape(-1))
    points.foreach_set("interpolation", np.full(count, interpolation, dtype=np.int32))
    if handles is not None:
        points.foreach_set("handle_left_type", np.full(count, _FREE, dtype=np.int32))
        points.foreach_set("handle_right_type", np.full(count, _FREE, dtype=np.int32))
        points.foreach_set("handle_left", np.ascontiguousarray(handles[:, :2], dtype=np.float32).reshape(-1))
        points.foreach_set("handle_right", np.ascontiguousarray(handles[:, 2:], dtype=np.float32).reshape(-1))
    curve.update()
    return curve


def _bone_keys(kind, channel, rest_value, start_frame, fps, slerp_tolerance, rest_t, rest_q):
    """The Blender keys of one bone's channel (``channel`` None: the core rest ``rest_value`` at the take's start,
    None when that is the Blender rest): (frames, values, interpolation, handles or None, keep, channel written).

    Keys closer than :data:`MIN_KEY_SPACING` frames to the one before are left out (Blender would merge them);
    the channel returned is the one written, which the record describes."""
    if channel is None:
        frames, values, in_t, out_t, interp, keep = (np.array([start_frame]), rest_value[None, :], None, None,
                                                     LINEAR, None)
    else:
        channel = _spaced_channel(channel, fps)
        frames, values, in_t, out_t, interp, keep = _channel_keys(channel, fps, slerp_tolerance, kind == "rotation")
    basis, in_b, out_b = _to_basis(kind, values, in_t, out_t, rest_t, rest_q)
    if channel is None and _is_rest(kind, basis[0]):
        return None
    if kind == "rotation" and interp != BEZIER:  # keep neighbours in one hemisphere: Blender lerps components
        basis = _one_hemisphere(basis)
    handles = _bezier_handles(frames, basis, in_b, out_b, fps) if interp == BEZIER else None
    return frames, basis, interp, handles, keep, channel


def _channel_record(channel, frames, basis, interp, handles, keep) -> dict:
    """What :func:`mark_action` stores of a rotation or NEAREST channel (see there)."""
    handles = handles if handles is not None else np.zeros((*basis.shape, 4))
    record = {"hash": curves_fingerprint(frames, basis, np.full(len(frames), interp), handles),
              "interpolation": channel.interpolation.name}
    if keep is not None or channel.interpolation == Interpolation.NEAREST:
        record["keep"] = (keep if keep is not None else np.arange(len(channel.times))).tolist()
        record["times"] = channel.times.tolist()
    return record


def _bone_path(name: str) -> str:
    import bpy

    return f'pose.bones["{bpy.utils.escape_identifier(name)}"]'


def write_bone_channels(channelbag, skeleton: Skeleton, take: Take, bone_names, fps: float, *, armature_obj,
                        slerp_tolerance: float | None = SLERP_TOLERANCE, kinds=KINDS) -> dict[str, dict]:
    """(Re)write the F-curves of ``bone_names``' channels of ``kinds`` in ``channelbag`` from ``take``, with the
    rules of :func:`take_to_action`; returns their :func:`mark_action` records ``{bone: {kind: record}}``.

    ``armature_obj`` gives the Blender rest the keys are relative to (its bones named as ``skeleton``'s) and gets
    quaternion rotation mode on rewritten rotations. Those bones' other curves of ``kinds``' properties (rest keys
    no longer needed, Euler curves after quaternion ones) are removed; curves rewritten keep their F-curve. Other
    bones' curves are left as they are. Bulk: ``keyframe_points.add`` + ``foreach_set``; no per-key Python.
    """
    rest_t, rest_q = blender_rest(armature_obj, skeleton)
    rest_values = {"translation": skeleton.rest_translations, "rotation": skeleton.rest_rotations,
                   "scale": skeleton.rest_scales}
    start_frame = take.start * fps
    by_bone = {track.bone: track for track in take.tracks}
    records: dict[str, dict] = {}
    for name in bone_names:
        bone = skeleton.index(name)
        pose_bone = armature_obj.pose.bones.get(name)
        if pose_bone is None:
            raise DragonflyError(f"armature {armature_obj.name!r} has no bone {name!r}")
        base = _bone_path(name)
        track = by_bone.get(name)
        written = set()
        for kind in kinds:
            channel = getattr(track, kind) if track is not None else None
            keys = _bone_keys(kind, channel, rest_values[kind][bone], start_frame, fps, slerp_tolerance,
                              rest_t[bone], rest_q[bone])
            if keys is None:
                continue
            frames, basis, interp, handles, keep, channel = keys
            if kind == "rotation":
                if pose_bone.rotation_mode != "QUATERNION":
                    pose_bone.rotation_mode = "QUATERNION"
                prop = "rotation_quaternion"
            else:
                prop = "location" if kind == "translation" else "scale"
            for component in range(basis.shape[1]):
                _fill_curve(channelbag, f"{base}.{prop}", component, name, frames, basis[:, component], interp,
                            None if handles is None else handles[:, component])
                written.add((f"{base}.{prop}", component))
            if channel is not None and (kind == "rotation" or channel.interpolation == Interpolation.NEAREST):
                records.setdefault(name, {})[kind] = _channel_record(channel, frames, basis, interp, handles, keep)
        paths = {f"{base}.{prop}" for kind in kinds for prop in KIND_PROPERTIES[kind]}
        for curve in [c for c in channelbag.fcurves if c.data_path in paths]:
            if (curve.data_path, curve.array_index) not in written:
                channelbag.fcurves.remove(curve)
    return records


def take_to_action(armature_obj, take: Take, skeleton: Skeleton, fps: float, *, action=None,
                   slerp_tolerance: float | None = SLERP_TOLERANCE):
    """Create (or overwrite) ``action``'s F-curves for ``armature_obj``'s slot from ``take``; returns the action.

    Key times: frame = seconds * fps. Every bone whose core pose differs from the Blender rest is keyed, so the
    action plays the core pose; pose-bone curves of bones or properties the take no longer has are removed.
    ``slerp_tolerance`` (radians, None: never) bounds Blender's lerp of quaternion keys against the core's slerp;
    LINEAR rotation segments beyond it get extra slerp keys. The take is recorded on the action (:func:`mark_action`).
    """
    import bpy

    if action is None:
        action = bpy.data.actions.new(take.name)
    bag = armature_channelbag(armature_obj, action, ensure=True)
    records = write_bone_channels(bag, skeleton, take, skeleton.names, fps, armature_obj=armature_obj,
                                  slerp_tolerance=slerp_tolerance)
    ours = {_bone_path(name) for name in skeleton.names}
    for curve in [c for c in bag.fcurves if c.data_path.startswith("pose.bones[")]:
        if curve.data_path.rsplit(".", 1)[0] not in ours or not curve.data_path.endswith(
                (".location", ".rotation_quaternion", ".scale")):
            bag.fcurves.remove(curve)
    first, last = take.start * fps, take.end * fps
    # Snap float32 key-time noise (50/24 s stored as 2.0833330 s is frame 49.99999): exporters that sample whole
    # frames up to int(frame_end), such as glTF's, would otherwise drop the last key.
    first, last = (float(np.round(f)) if abs(f - np.round(f)) < 1e-3 else f for f in (first, last))
    if last > first:
        action.frame_start, action.frame_end = first, last
        action.use_frame_range = True
    mark_action(action, take, fps, records)
    return action


# --- the record of the take written ----------------------------------------------------------------------------

def mark_action(action, take: Take, fps: float, channels: dict[str, dict] | None = None) -> None:
    """Record ``take``'s framing on ``action`` so that reading the action back restores it.

    ``action["dragonfly_loop"]`` is the loop mode's name (REPEAT also sets Blender's ``use_cyclic``, which is what a
    cyclic action is in Blender; the F-curves get no Cycles modifiers, so Blender still holds the ends past the frame
    range). ``action["dragonfly_take"]`` is JSON: start, duration, metadata, the frame range and ``use_cyclic`` as
    written (a user changing them in Blender wins over the record) and ``channels[bone][kind]`` for every rotation
    and NEAREST channel: the fingerprint of the written keys, the take's interpolation and, when slerp keys were added
    or NEAREST keys moved to the midpoints, the indices of the take's own keys and their times.
    """
    import json

    metadata = take.metadata
    try:
        metadata_json = json.dumps(metadata, default=_jsonable)
    except (TypeError, ValueError):
        metadata_json = None
    action.use_cyclic = take.loop == LoopMode.REPEAT
    record = {"version": MARK_VERSION, "name": take.name, "start": take.start, "duration": take.duration,
              "loop": take.loop.name, "fps": fps, "frame_range": [float(x) for x in action.frame_range],
              "use_frame_range": bool(action.use_frame_range), "use_cyclic": bool(action.use_cyclic),
              "metadata": metadata_json, "channels": channels or {}}
    action[TAKE_PROPERTY] = json.dumps(record)
    action[LOOP_PROPERTY] = take.loop.name


def mark_bone_channels(action, records: dict[str, dict], bone_names, kinds=KINDS) -> None:
    """Update the channel records of ``bone_names`` x ``kinds`` in ``action``'s :func:`mark_action` record after
    :func:`write_bone_channels` rewrote them (``records`` is what it returned); no-op on an unmarked action."""
    import json

    raw = action.get(TAKE_PROPERTY)
    if not isinstance(raw, str):
        return
    try:
        mark = json.loads(raw)
    except ValueError:
        return
    channels = mark.setdefault("channels", {})
    for name in bone_names:
        bone = channels.setdefault(name, {})
        for kind in kinds:
            if kind in records.get(name, {}):
                bone[kind] = records[name][kind]
            else:
                bone.pop(kind, None)
        if not bone:
            del channels[name]
    action[TAKE_PROPERTY] = json.dumps(mark)


def _jsonable(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (set, tuple)):
        return list(value)
    raise TypeError(type(value).__name__)
