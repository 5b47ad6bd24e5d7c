"""Blender action -> core take: the curves of the armature's slot (the rule of :mod:`.animation`) read exactly where
the core can represent them, baked and reduced where it cannot.

Pose channels are relative to the rest, so the core local transform is ``rest_local @ TRS(channels)``: translation
``rest_t + R_rest @ location``, rotation ``q_rest * q_channel``, scale the channel's scale; both maps are linear, so
keys and tangents convert exactly. Curves the core represents exactly (see :mod:`.curves`) become tracks key for
key; Blender's linear quaternion curves (component-wise lerp, then normalise) become core LINEAR when that differs
from slerp by less than ``bake_tolerance`` radians, otherwise a CUBICSPLINE whose tangents are the slopes. Euler /
axis-angle curves, easing modes, free Bezier handles and F-curve modifiers are baked at every frame (and key);
constraints, drivers and partial inheritance by letting Blender evaluate the pose; baked channels are then reduced.
Channels still exactly as Dragonfly wrote them (:func:`.animation.mark_action`) return the take's own keys.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..core import Channel, Interpolation, LoopMode, Skeleton, Take, Track
from ..core.transforms import compose, decompose, euler_to_quat, quat_multiply, quat_normalize, quat_rotate
from . import curves as fc
from .animation import armature_action_slot
from .blender_math import matrices_from_blender_buffer, wxyz_to_xyzw, xyzw_to_wxyz
from .report import ConversionReport

_KIND_TO_INTERPOLATION = {fc.KIND_STEP: Interpolation.STEP, fc.KIND_LINEAR: Interpolation.LINEAR,
                          fc.KIND_CUBIC: Interpolation.CUBICSPLINE}


def _bone_fcurves(armature_obj, action, slot) -> dict[tuple[str, int], object]:
    from bpy_extras.anim_utils import action_get_channelbag_for_slot

    bag = action_get_channelbag_for_slot(action, slot)
    if bag is None:
        return {}
    return {(c.data_path, c.array_index): c for c in bag.fcurves if not c.mute and len(c.keyframe_points)}


def armature_actions(armature_obj) -> list:
    """Actions that animate bones of ``armature_obj``: the assigned one first, then the others in file order."""
    import bpy

    result = []
    anim = armature_obj.animation_data
    if anim is not None and anim.action is not None:
        result.append(anim.action)
    names = {f'pose.bones["{bpy.utils.escape_identifier(b.name)}"]' for b in armature_obj.data.bones}
    for action in bpy.data.actions:
        if action in result:
            continue
        slot = armature_action_slot(armature_obj, action)
        if slot is None:
            continue
        curves = _bone_fcurves(armature_obj, action, slot)
        if any(path.rsplit(".", 1)[0] in names for path, _ in curves):
            result.append(action)
    return result


def _needs_evaluated_bake(armature_obj) -> str | None:
    """Why pose channels alone cannot give the pose (constraints, drivers, special inheritance), or None."""
    for pose_bone in armature_obj.pose.bones:
        active = [c for c in pose_bone.constraints if c.enabled and c.influence > 0]
        if active:
            return f"bone {pose_bone.name!r} has constraint {active[0].name!r}"
    for bone in armature_obj.data.bones:
        if bone.inherit_scale != "FULL" or not bone.use_inherit_rotation or not bone.use_local_location:
            return f"bone {bone.name!r} does not fully inherit its parent's transform"
    anim = armature_obj.animation_data
    if anim is not None and any(d.data_path.startswith("pose.bones[") for d in anim.drivers):
        return "the armature has drivers on pose bones"
    return None


def _adaptive_bake(frames: np.ndarray, evaluate, rotation: bool, tolerance: float,
                   max_pieces: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """Sample ``evaluate`` (frames -> (N, C) values) at ``frames``, adding sub-frame samples where the core's
    interpolation between samples (lerp, or slerp for xyzw quaternions) strays from Blender's curve by more than
    ``tolerance`` at the segment midpoint; the error falls with the square of the pieces, so one pass suffices."""
    values = evaluate(frames)
    if len(frames) < 2 or tolerance <= 0:
        return frames, values
    mid = 0.5 * (frames[:-1] + frames[1:])
    blender = evaluate(mid)
    if rotation:
        core = quat_normalize(_short_slerp_half(values[:-1], values[1:]))
        deviation = 2.0 * np.arccos(np.clip(np.abs(np.einsum("ki,ki->k", core, quat_normalize(blender))), 0.0, 1.0))
    else:
        deviation = np.linalg.norm(0.5 * (values[:-1] + values[1:]) - blender, axis=1)
    pieces = np.clip(np.ceil(np.sqrt(deviation / tolerance)), 1, max_pieces).astype(np.int64)
    if np.all(pieces == 1):
        return frames, values
    seg = np.repeat(np.arange(len(pieces)), pieces)
    local = fc.piece_fractions(pieces)
    frames = np.concatenate([frames[:-1][seg] + np.diff(frames)[seg] * local, frames[-1:]])
    return frames, evaluate(frames)


def _short_slerp_half(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    b = np.where((np.einsum("ki,ki->k", a, b) < 0)[:, None], -b, b)
    return a + b  # the normalised sum is the slerp midpoint


def _exact_or_baked(curves: list[fc.CurveData | None], defaults, tolerance: float = 1e-5, rotation: bool = False,
                    first_frame: float = 0.0) -> tuple[fc.ExactChannel | None, tuple | None]:
    present = [c for c in curves if c is not None]
    filled = [c if c is not None else fc.CurveData.constant(d) for c, d in zip(curves, defaults)]
    exact = fc.exact_channel(present) if present else None
    if exact is not None and len(present) != len(curves):
        frames = exact.frames
        values = np.stack([c.evaluate(frames)[0] for c in filled], axis=-1)
        tangents_out = tangents_in = None
        if exact.kind == fc.KIND_CUBIC:
            tangents_out = np.stack([c.evaluate(frames, "right")[1] for c in filled], axis=-1)
            tangents_in = np.stack([c.evaluate(frames, "left")[1] for c in filled], axis=-1)
        exact = fc.ExactChannel(exact.kind, frames, values, tangents_in, tangents_out)
    if not present:  # a value no curve animates: one key at the action's start
        frames = np.array([float(first_frame)])
        return fc.ExactChannel(fc.KIND_LINEAR, frames, np.asarray(defaults, dtype=np.float64)[None, :]), None
    if exact is not None:
        return exact, None
    if rotation:
        def evaluate(at):
            return wxyz_to_xyzw(np.stack([c.evaluate_blender(at) for c in filled], axis=-1))
    else:
        def evaluate(at):
            return np.stack([c.evaluate_blender(at) for c in filled], axis=-1)
    frames, values = _adaptive_bake(fc.bake_frames(present), evaluate, rotation, tolerance)
    return None, (frames, xyzw_to_wxyz(values) if rotation else values)


@dataclass
class _ActionReading:
    """What reading one action for one armature shares across its bones."""

    action: object
    curves: dict  #: (data_path, index) -> F-curve of the armature's slot (unmuted, with keys)
    fps: float
    bake_tolerance: float
    angle_tolerance: float  #: baking samples tighter than the tolerance: errors of parent bones add up along chains
    length_tolerance: float
    first_frame: float
    use_current: bool  #: Blender keeps the current value of channels the assigned action does not key
    marked: dict  #: the mark's channel records per bone
    report: ConversionReport


def _bone_curve_data(reading: _ActionReading, base: str, prop: str, count: int) -> list:
    found = [reading.curves.get((f"{base}.{prop}", i)) for i in range(count)]
    return [fc.CurveData.from_fcurve(c) if c is not None else None for c in found]


def _read_translation(reading: _ActionReading, pose_bone, loc, rest_t, rest_q):
    """(translation channel or None, baked?) of one bone."""
    name = pose_bone.name
    current = tuple(pose_bone.location) if reading.use_current else (0.0, 0.0, 0.0)
    if pose_bone.bone.use_connect:  # Blender ignores the location of a connected bone
        if any(c is not None for c in loc):
            reading.report.warn(f"action {reading.action.name!r}: bone {name!r} is connected; its location keys "
                                "have no effect in Blender and are not converted")
        loc, current = [None, None, None], (0.0, 0.0, 0.0)
    own = _marked_channel(reading.marked.get(name, {}).get("translation"), loc, reading.fps,
                          lambda v: rest_t + quat_rotate(rest_q, v))
    if own is not None:
        return own, False
    if not any(c is not None for c in loc) and not any(abs(x) > 0 for x in current):
        return None, False
    exact, bake = _exact_or_baked(loc, current, reading.length_tolerance, first_frame=reading.first_frame)
    return _translation_channel(exact, bake, rest_t, rest_q, reading.fps), bake is not None


def _read_scale(reading: _ActionReading, pose_bone, scale):
    """(scale channel or None, baked?) of one bone."""
    current = tuple(pose_bone.scale) if reading.use_current else (1.0, 1.0, 1.0)
    own = _marked_channel(reading.marked.get(pose_bone.name, {}).get("scale"), scale, reading.fps, lambda v: v)
    if own is not None:
        return own, False
    if not any(c is not None for c in scale) and not any(x != 1.0 for x in current):
        return None, False
    exact, bake = _exact_or_baked(scale, current, 0.1 * reading.bake_tolerance, first_frame=reading.first_frame)
    return _vector_channel(exact, bake, reading.fps), bake is not None


def _read_quaternion(reading: _ActionReading, pose_bone, rot, rest_q):
    """(rotation channel or None, baked?) of a bone in quaternion mode."""
    fps = reading.fps
    current = tuple(pose_bone.rotation_quaternion) if reading.use_current else (1.0, 0.0, 0.0, 0.0)
    own = _marked_channel(reading.marked.get(pose_bone.name, {}).get("rotation"), rot, fps,
                          lambda v: _rotation_from_basis(np.zeros(len(v)), wxyz_to_xyzw(v), rest_q, fps).values)
    if own is not None:
        return own, False
    if not any(c is not None for c in rot) and current == (1.0, 0.0, 0.0, 0.0):
        return None, False
    exact, bake = _exact_or_baked(rot, current, reading.angle_tolerance, rotation=True,
                                  first_frame=reading.first_frame)
    return _quaternion_channel(exact, bake, rest_q, fps, reading.bake_tolerance)


def _axis_angle_to_xyzw(angle_axis: np.ndarray) -> np.ndarray:
    axis = angle_axis[:, 1:]
    norm = np.linalg.norm(axis, axis=1, keepdims=True)
    axis = axis / np.where(norm > 0, norm, 1.0)
    half = 0.5 * angle_axis[:, :1]
    return np.concatenate([axis * np.sin(half), np.cos(half)], axis=1)


def _read_baked_rotation(reading: _ActionReading, pose_bone, rot, rest_q):
    """(rotation channel or None, baked?) of a bone in axis-angle or Euler mode: baked (adaptively) to quaternions."""
    mode = pose_bone.rotation_mode
    if mode == "AXIS_ANGLE":
        current = tuple(pose_bone.rotation_axis_angle) if reading.use_current else (0.0, 0.0, 1.0, 0.0)
        animated = current[0] != 0.0
    else:
        current = tuple(pose_bone.rotation_euler) if reading.use_current else (0.0, 0.0, 0.0)
        animated = any(x != 0.0 for x in current)
    if not any(c is not None for c in rot) and not animated:
        return None, False
    frames = fc.bake_frames([c for c in rot if c is not None] or [fc.CurveData.constant(0.0, reading.first_frame)])
    filled = [c if c is not None else fc.CurveData.constant(d) for c, d in zip(rot, current)]

    def evaluate(at):
        values = np.stack([c.evaluate_blender(at) for c in filled], axis=-1)
        return _axis_angle_to_xyzw(values) if mode == "AXIS_ANGLE" else euler_to_quat(values, mode)

    frames, q = _adaptive_bake(frames, evaluate, True, reading.angle_tolerance)
    return _rotation_from_basis(frames, q, rest_q, reading.fps), True


def _rotation_property(mode: str) -> str:
    return {"QUATERNION": "rotation_quaternion", "AXIS_ANGLE": "rotation_axis_angle"}.get(mode, "rotation_euler")


def _read_bone(reading: _ActionReading, pose_bone, base: str, rest_t, rest_q) -> tuple[dict, set]:
    """One bone's channels ``{kind: Channel}`` and the kinds that were baked."""
    rotation_prop = _rotation_property(pose_bone.rotation_mode)
    props = {prop: _bone_curve_data(reading, base, prop, 4 if prop in ("rotation_quaternion", "rotation_axis_angle")
                                    else 3) for prop in ("location", rotation_prop, "scale")}
    for prop, data in props.items():
        if any(c is not None and c.linear_extrapolation for c in data):
            reading.report.warn(f"action {reading.action.name!r}: bone {pose_bone.name!r} {prop} extrapolates "
                                "linearly past its keys; the core holds the end keys")
    read_rotation = _read_quaternion if rotation_prop == "rotation_quaternion" else _read_baked_rotation
    found = {"translation": _read_translation(reading, pose_bone, props["location"], rest_t, rest_q),
             "scale": _read_scale(reading, pose_bone, props["scale"]),
             "rotation": read_rotation(reading, pose_bone, props[rotation_prop], rest_q)}
    channels = {kind: channel for kind, (channel, _) in found.items() if channel is not None}
    baked = {kind for kind, (channel, was_baked) in found.items() if channel is not None and was_baked}
    return channels, baked


def action_to_take(armature_obj, action, skeleton: Skeleton, fps: float, *, bake_tolerance: float = 1e-5,
                   slot=None, report: ConversionReport | None = None, context=None, reduce_baked: bool = True) -> Take:
    """One take from ``action`` as it animates ``armature_obj`` (times in seconds = frame / fps).

    ``bake_tolerance`` is in radians for rotations and armature units for translation and scale: it bounds the
    slerp-vs-Blender difference accepted without baking and the key-frame reduction of baked channels
    (``reduce_baked=False`` keeps every baked sample: faster, since reduction dominates the cost of baking).
    ``slot`` defaults to :func:`.animation.armature_action_slot`.
    """
    import bpy

    report = report if report is not None else ConversionReport(fps=fps)
    slot = slot if slot is not None else armature_action_slot(armature_obj, action)
    why = _needs_evaluated_bake(armature_obj)
    if why is not None:
        take = _bake_evaluated(armature_obj, action, slot, skeleton, fps, context or bpy.context, bake_tolerance,
                               report)
        report.warn(f"action {action.name!r}: baked from the evaluated pose because {why}")
        return _finish_baked(take, bake_tolerance, report, skeleton, reduce=reduce_baked)
    mark = _read_mark(action, fps, report)
    anim = armature_obj.animation_data
    reading = _ActionReading(
        action=action, curves=_bone_fcurves(armature_obj, action, slot), fps=fps, bake_tolerance=bake_tolerance,
        angle_tolerance=0.1 * bake_tolerance, length_tolerance=0.1 * bake_tolerance * (skeleton.height() or 1.0),
        first_frame=float(action.frame_range[0]), use_current=anim is not None and anim.action == action,
        marked=mark.get("channels", {}) if mark else {}, report=report)
    index = {name: i for i, name in enumerate(skeleton.names)}
    rest_t, rest_q = skeleton.rest_translations, skeleton.rest_rotations
    tracks = []
    baked_channels: set[tuple[str, str]] = set()
    for pose_bone in armature_obj.pose.bones:
        name = pose_bone.name
        bone = index[name]
        base = f'pose.bones["{bpy.utils.escape_identifier(name)}"]'
        channels, baked = _read_bone(reading, pose_bone, base, rest_t[bone], rest_q[bone])
        baked_channels.update((name, kind) for kind in baked)
        if channels:
            tracks.append(Track(name, **channels))
    tracks.sort(key=lambda t: index[t.bone])
    take = _take_with_range(action, tracks, fps, mark)
    if baked_channels:
        return _finish_baked(take, bake_tolerance, report, skeleton, baked_channels, reduce=reduce_baked)
    return take

def _take_with_range(action, tracks, fps, mark: dict | None = None):
    """The take of ``tracks``: framing from Dragonfly's record on the action where Blender's settings still match it,
    else from the action's frame range (widened to the keys) and ``use_cyclic`` (REPEAT)."""
    first, last = (float(x) for x in action.frame_range)
    ranges = [t.time_range() for t in tracks if t.time_range() is not None]
    start = min([first / fps] + [r[0] for r in ranges])
    end = max([last / fps] + [r[1] for r in ranges])
    duration = max(0.0, end - start)
    loop = LoopMode.REPEAT if action.use_cyclic else LoopMode.CLAMP
    metadata = {"fps": fps, "frame_range": [first, last]}
    if mark:
        same_range = (bool(action.use_frame_range) == mark.get("use_frame_range")
                      and np.allclose([first, last], mark.get("frame_range", [np.nan, np.nan]), rtol=0, atol=1e-4))
        if same_range and abs(float(mark.get("fps", fps)) - fps) < 1e-9:
            start, duration = float(mark["start"]), float(mark["duration"])
        if bool(action.use_cyclic) == mark.get("use_cyclic") and mark.get("loop") in LoopMode.__members__:
            loop = LoopMode[mark["loop"]]
        if mark.get("metadata_value") is not None:
            metadata = mark["metadata_value"]
    return Take(action.name, tracks, start=start, duration=duration, loop=loop, metadata=metadata)


def _read_mark(action, fps: float, report: ConversionReport) -> dict | None:
    """Dragonfly's record of the take written into ``action`` (:func:`.animation.mark_action`), or None."""
    import json

    raw = action.get(fc.TAKE_PROPERTY)
    if not isinstance(raw, str):
        return None
    try:
        mark = json.loads(raw)
    except ValueError:
        report.warn(f"action {action.name!r}: unreadable {fc.TAKE_PROPERTY!r} property ignored")
        return None
    if not isinstance(mark, dict) or mark.get("version") != fc.MARK_VERSION:
        return None
    if abs(float(mark.get("fps", fps)) - fps) > 1e-9:  # scene fps changed: key times no longer mean the same
        mark["channels"] = {}
    loop_name = action.get(fc.LOOP_PROPERTY)
    if isinstance(loop_name, str) and loop_name in LoopMode.__members__ and loop_name != mark.get("loop"):
        mark["loop"] = loop_name  # the user set the visible property
        mark["use_cyclic"] = bool(action.use_cyclic)
    if isinstance(mark.get("metadata"), str):
        try:
            mark["metadata_value"] = json.loads(mark["metadata"])
        except ValueError:
            pass
    return mark


def _marked_channel(record: dict | None, curves: list, fps: float, to_core) -> Channel | None:
    """The take's own keys when ``curves`` are still exactly what Dragonfly wrote (fingerprint), else None.

    LINEAR rotations stay LINEAR (slerp) with the take's key times, without the slerp keys or BEZIER arcs written for
    Blender; NEAREST gets its key times back. ``to_core`` maps the curves' values (K, C) to core values. Other
    interpolations read exactly from the curves anyway (None).
    """
    if not record or record.get("interpolation") not in ("LINEAR", "NEAREST"):
        return None
    data = [fc.CurveData.from_fcurve(c) if c is not None and not isinstance(c, fc.CurveData) else c for c in curves]
    if any(c is None or c.has_modifiers for c in data) or fc.read_fingerprint(data) != record.get("hash"):
        return None
    frames = data[0].frames
    keep = np.asarray(record.get("keep", np.arange(len(frames))), dtype=np.int64)
    if len(keep) == 0 or keep.max() >= len(frames) or keep.min() < 0:
        return None
    times = np.asarray(record["times"], dtype=np.float64) if "times" in record else frames[keep] / fps
    if len(times) != len(keep):
        return None
    values = np.stack([c.values for c in data], axis=-1)[keep]
    return Channel(times, to_core(values), Interpolation[record["interpolation"]])


def _translation_channel(exact, bake, rest_t, rest_q, fps) -> Channel:
    def to_core(v):
        return rest_t + quat_rotate(rest_q, v)

    def rotate(v):
        return quat_rotate(rest_q, v) * fps  # per frame -> per second

    if exact is not None:
        times = exact.frames / fps
        if exact.kind == fc.KIND_CUBIC:
            return Channel(times, to_core(exact.values), Interpolation.CUBICSPLINE, rotate(exact.in_tangents),
                           rotate(exact.out_tangents))
        return Channel(times, to_core(exact.values), _KIND_TO_INTERPOLATION[exact.kind])
    frames, values = bake
    return Channel(frames / fps, to_core(values), Interpolation.LINEAR)


def _vector_channel(exact, bake, fps) -> Channel:
    if exact is not None:
        times = exact.frames / fps
        if exact.kind == fc.KIND_CUBIC:
            return Channel(times, exact.values, Interpolation.CUBICSPLINE, exact.in_tangents * fps,
                           exact.out_tangents * fps)
        return Channel(times, exact.values, _KIND_TO_INTERPOLATION[exact.kind])
    frames, values = bake
    return Channel(frames / fps, values, Interpolation.LINEAR)


def _rotation_from_basis(frames, q_basis_xyzw, rest_q, fps) -> Channel:
    q = quat_normalize(quat_multiply(rest_q, q_basis_xyzw))
    # Keep consecutive keys in the same hemisphere so the core's slerp is continuous (the sign is irrelevant).
    flips = np.concatenate([[False], np.einsum("ki,ki->k", q[1:], q[:-1]) < 0])
    q = np.where((np.cumsum(flips) % 2 == 1)[:, None], -q, q)
    return Channel(np.asarray(frames) / fps, q, Interpolation.LINEAR)


def _quaternion_channel(exact, bake, rest_q, fps, tolerance) -> tuple[Channel, bool]:
    if exact is None:
        frames, values = bake
        return _rotation_from_basis(frames, wxyz_to_xyzw(values), rest_q, fps), True
    times = exact.frames / fps
    raw = wxyz_to_xyzw(exact.values)
    if np.any(np.linalg.norm(raw, axis=1) < 1e-12):
        frames = exact.frames
        return Channel(times, np.tile(rest_q, (len(times), 1)), Interpolation.STEP), False
    left = quat_multiply(rest_q, raw)  # left multiplication by a unit quaternion: linear and norm-preserving
    if exact.kind == fc.KIND_STEP:
        return Channel(times, left, Interpolation.STEP), False
    if exact.kind == fc.KIND_LINEAR:
        if fc.linear_quaternion_deviation(exact.values) <= tolerance:
            return Channel(times, left, Interpolation.LINEAR), False
        # Blender lerps components and normalises: a cubic with the segment slopes as tangents, exactly.
        slopes = np.diff(left, axis=0) / np.diff(times)[:, None]
        out_t = np.concatenate([slopes, slopes[-1:]])
        in_t = np.concatenate([slopes[:1], slopes])
        return Channel(times, left, Interpolation.CUBICSPLINE, in_t, out_t), False
    in_t = quat_multiply(rest_q, wxyz_to_xyzw(exact.in_tangents)) * fps
    out_t = quat_multiply(rest_q, wxyz_to_xyzw(exact.out_tangents)) * fps
    return Channel(times, left, Interpolation.CUBICSPLINE, in_t, out_t), False


def _finish_baked(take: Take, tolerance: float, report: ConversionReport, skeleton: Skeleton,
                  baked_channels: set | None = None, reduce: bool = True) -> Take:
    """Mark ``take`` baked and reduce its baked channels (only those: exact channels stay key for key).

    Reduction tolerance: ``0.1 * tolerance * skeleton.height()`` model-space displacement (see core.reduction).
    """
    metadata = dict(take.metadata)
    metadata["baked"] = True
    reducer = None
    if reduce:
        try:
            from ..core.offline.reduction import reduce as reducer
        except ImportError:
            report.warn(f"take {take.name!r}: baked keys kept (no key-frame reduction available)")
    if reducer is not None:
        baked_channels = baked_channels if baked_channels is not None else {
            (t.bone, kind) for t in take.tracks for kind, _ in t.channels()}
        sub_tracks = []
        for track in take.tracks:
            kinds = {kind: ch for kind, ch in track.channels() if (track.bone, kind) in baked_channels}
            if kinds:
                sub_tracks.append(Track(track.bone, **kinds))
        if sub_tracks:
            sub = Take(take.name, sub_tracks, start=take.start, duration=take.duration, loop=take.loop)
            height = skeleton.height() or 1.0
            reduced, _ = reducer(sub, skeleton, 0.1 * tolerance * height)
            replaced = {t.bone: t for t in reduced.tracks}
            tracks = []
            for track in take.tracks:
                channels = dict(track.channels())
                new = replaced.get(track.bone)
                if new is not None:
                    channels.update(dict(new.channels()))
                tracks.append(Track(track.bone, **channels))
            take = replace(take, tracks=tracks)
    take = replace(take, metadata=metadata)
    if take.name not in report.baked_takes:
        report.baked_takes.append(take.name)
    return take


def _bake_evaluated(armature_obj, action, slot, skeleton: Skeleton, fps: float, context,
                    tolerance: float = 1e-5, report: ConversionReport | None = None) -> Take:
    """Bake by letting Blender evaluate the pose (constraints, drivers) at every frame, adding sub-frame samples
    where the core's interpolation strays from Blender's pose by more than the tolerance; restores the scene."""
    scene = context.scene
    anim = armature_obj.animation_data or armature_obj.animation_data_create()
    saved = (anim.action, anim.action_slot, scene.frame_current, scene.frame_subframe)
    first, last = (float(x) for x in action.frame_range)
    count = len(armature_obj.pose.bones)
    order = [armature_obj.pose.bones.find(name) for name in skeleton.names]
    parents = skeleton.parents
    buffer = np.empty(16 * count, dtype=np.float32)

    def local_poses(frames):
        poses = np.empty((len(frames), len(order), 4, 4))
        for i, frame in enumerate(frames.tolist()):
            whole = int(np.floor(frame))
            scene.frame_set(whole, subframe=frame - whole)
            armature_obj.pose.bones.foreach_get("matrix", buffer)
            poses[i] = matrices_from_blender_buffer(buffer, count)[order]
        parent_pose = np.where((parents >= 0)[None, :, None, None], poses[:, np.maximum(parents, 0)], np.eye(4))
        return np.linalg.inv(parent_pose) @ poses

    angle_tolerance = 0.1 * tolerance
    length_tolerance = 0.1 * tolerance * (skeleton.height() or 1.0)
    try:
        anim.action = action
        if slot is not None:
            anim.action_slot = slot
        frames = np.arange(np.floor(first), np.ceil(last) + 1.0)
        local = local_poses(frames)
        if len(frames) > 1:
            t, q, sc = decompose(local)
            mid_t, mid_q, mid_s = decompose(local_poses(0.5 * (frames[:-1] + frames[1:])))
            q1 = np.where((np.einsum("kji,kji->kj", q[:-1], q[1:]) < 0)[..., None], -q[1:], q[1:])
            core_q = quat_normalize(q[:-1] + q1)
            angle = 2 * np.arccos(np.clip(np.abs(np.einsum("kji,kji->kj", core_q, mid_q)), 0, 1)).max(axis=1)
            shift = np.linalg.norm(0.5 * (t[:-1] + t[1:]) - mid_t, axis=-1).max(axis=1)
            stretch = np.abs(0.5 * (sc[:-1] + sc[1:]) - mid_s).max(axis=(1, 2))
            need = np.maximum.reduce([angle / angle_tolerance, shift / length_tolerance, stretch / angle_tolerance])
            pieces = np.clip(np.ceil(np.sqrt(need)), 1, 16).astype(np.int64)
            if np.any(pieces > 1):
                seg = np.repeat(np.arange(len(pieces)), pieces)
                frames = np.concatenate([frames[:-1][seg] + np.diff(frames)[seg] * fc.piece_fractions(pieces),
                                         frames[-1:]])
                local = local_poses(frames)
    finally:
        anim.action = saved[0]
        if saved[0] is not None and saved[1] is not None:
            anim.action_slot = saved[1]
        scene.frame_set(saved[2], subframe=saved[3])
    translations, rotations, scales = decompose(local)
    rebuilt = compose(translations, rotations, scales)
    sheared = np.abs(rebuilt[..., :3, :3] - local[..., :3, :3]).max(axis=(0, 2, 3))
    if report is not None:
        for bone in np.flatnonzero(sheared > 1e-5)[:3]:
            report.warn(f"action {action.name!r}: bone {skeleton.names[bone]!r} has shear in its evaluated local "
                        f"pose (up to {sheared[bone]:.2g}); the core keeps translation, rotation and scale")
    times = frames / fps
    tracks = []
    for bone, name in enumerate(skeleton.names):
        rotation = _rotation_from_basis(frames, rotations[:, bone], np.array([0.0, 0.0, 0.0, 1.0]), fps)
        tracks.append(Track(name, Channel(times, translations[:, bone]), rotation, Channel(times, scales[:, bone])))
    return _take_with_range(action, tracks, fps, _read_mark(action, fps, report or ConversionReport(fps=fps)))
