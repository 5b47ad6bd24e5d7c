"""The editor's model adapter (the thesis's ``AnimatedModelAdapter``): original takes, a delta, and edits.

The adapter holds, per take, the **original** key values (never changed by transform edits) and a **delta** of the
same shape (identity at first). What plays is ``original (+) delta`` per bone per key, in the bone's local
(parent-relative) space: ``rotation = original @ delta``, ``translation = original + delta``,
``scale = original * delta``. Structural edits (add/delete a key-frame, create/delete a take) change original and
delta together, so they never drift apart. Invariant: at least one take, each with at least one key-frame.

Key-frames. A core take keeps keys per channel (a bone's translation, rotation and scale may be keyed at different
times). The editor works on key-frames the way Blender's Dope Sheet summary shows them: the key-frames of a take are
the union of all its key times, and the adapter normalises every animated channel to those times when it is built
(each channel is sampled at the times it did not have, which leaves LINEAR, STEP and CUBICSPLINE curves unchanged;
NEAREST curves can move their switch points). Channels the take did not animate stay un-animated (they hold the rest
pose) until an edit touches them: an edit of a bone's rotation at a key-frame animates that bone's rotation channel,
starting from the rest value at every key-frame, the way Blender inserts a key on a bone that had none.

Conventions: quaternions (x, y, z, w), Euler angles XYZ in radians (Blender's convention, see
:func:`transforms.euler_to_quat`), seconds; times match a key-frame within :data:`KEY_TOLERANCE`. Every refused edit
raises :class:`DragonflyEditError` with a short message naming the take, bone or time, and changes nothing.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from ..animation import CHANNELS, Channel, Interpolation, LoopMode, Take, Track
from ..errors import DragonflyEditError, DragonflyError
from ..layers import TakeLayers
from ..sampling import LocalPose, sample
from ..skeleton import Skeleton
from ..transforms import IDENTITY_QUAT, euler_to_quat, quat_conjugate, quat_multiply, quat_normalize
from .layers import Layer, LayerStack, compose

#: two times closer than this (seconds) are the same key-frame (well below one frame at 1000 fps)
KEY_TOLERANCE = 1e-4
#: channel index of translation / rotation / scale in the ``animated`` and ``interpolation`` masks
TRANSLATION, ROTATION, SCALE = 0, 1, 2
_FIELDS = ("translations", "rotations", "scales")
_WIDTH = (3, 4, 3)


def identity_delta(keys: int, bones: int) -> LocalPose:
    """The identity delta of a take of ``keys`` key-frames on ``bones`` bones."""
    return LocalPose(np.zeros((keys, bones, 3)), np.broadcast_to(IDENTITY_QUAT, (keys, bones, 4)).copy(),
                     np.ones((keys, bones, 3)))


def combine(original: LocalPose, delta: LocalPose) -> LocalPose:
    """``original (+) delta``: rotation ``original @ delta``, translation ``original + delta``, scale product."""
    return LocalPose(original.translations + delta.translations,
                     quat_multiply(original.rotations, delta.rotations), original.scales * delta.scales)


@dataclass(eq=False)
class EditTake:
    """One take in editable, key-frame-normalised form (arrays indexed [key, bone, ...]).

    ``animated`` (J, 3) says which channels (translation, rotation, scale) the take drives; ``interpolation`` (J, 3)
    their modes; ``in_tangents``/``out_tangents`` hold per-kind (K, J, C) tangents of CUBICSPLINE channels of the
    original (None when the take has none).
    """

    name: str
    times: np.ndarray
    original: LocalPose
    delta: LocalPose
    animated: np.ndarray
    interpolation: np.ndarray
    start: float = 0.0
    duration: float = 0.0
    loop: LoopMode = LoopMode.CLAMP
    metadata: dict = field(default_factory=dict)
    in_tangents: dict | None = None
    out_tangents: dict | None = None
    layers: LayerStack = field(default_factory=LayerStack)

    @property
    def key_count(self) -> int:
        return len(self.times)

    @property
    def end(self) -> float:
        return self.start + self.duration

    def copy(self, name: str | None = None) -> EditTake:
        tangents = (lambda d: None if d is None else {k: v.copy() for k, v in d.items()})
        return EditTake(name or self.name, self.times.copy(), self.original.copy(), self.delta.copy(),
                        self.animated.copy(), self.interpolation.copy(), self.start, self.duration, self.loop,
                        json.loads(json.dumps(self.metadata)), tangents(self.in_tangents), tangents(self.out_tangents),
                        self.layers.copy())

    def playing(self) -> LocalPose:
        """Key values (K, J) of ``original (+) delta``."""
        return combine(self.original, self.delta)

    def columns(self, bones) -> EditTake:
        """The take restricted to the bones at indices ``bones`` (views of its arrays; its layers restricted too),
        for work on a few bones' curves: bone ``i`` of the result is ``bones[i]`` here."""
        b = np.asarray(bones, dtype=np.intp)
        pick = (lambda pose: LocalPose(pose.translations[:, b], pose.rotations[:, b], pose.scales[:, b]))
        tangents = (lambda d: None if d is None else {k: v[:, b] for k, v in d.items()})
        stack = LayerStack([layer.columns(b) for layer in self.layers.layers], self.layers.active)
        return EditTake(self.name, self.times, pick(self.original), pick(self.delta), self.animated[b],
                        self.interpolation[b], self.start, self.duration, self.loop, self.metadata,
                        tangents(self.in_tangents), tangents(self.out_tangents), stack)


def _normalise_take(take: Take, skeleton: Skeleton) -> EditTake:
    """A core take -> :class:`EditTake` with every animated channel keyed at the union of the take's key times."""
    index = {name: i for i, name in enumerate(skeleton.names)}
    j = skeleton.bone_count
    animated = np.zeros((j, 3), dtype=bool)
    interpolation = np.full((j, 3), int(Interpolation.LINEAR), dtype=np.int8)
    all_times = []
    for track in take.tracks:
        if track.bone not in index:
            raise DragonflyEditError(f"take {take.name!r}: track for unknown bone {track.bone!r}")
        for kind, channel in track.channels():
            all_times.append(channel.times)
    if all_times:
        times = np.unique(np.concatenate(all_times))
        keep = np.concatenate([[True], np.diff(times) > 1e-7])  # times from different channels that are equal
        times = times[keep]
    else:
        times = np.array([take.start])  # a take with no tracks still has one key-frame: the rest pose
    original = sample(take, skeleton, times)
    original = LocalPose(original.translations.copy(), original.rotations.copy(), original.scales.copy())
    cubic = [(track, kind, channel) for track in take.tracks for kind, channel in track.channels()
             if channel.interpolation == Interpolation.CUBICSPLINE]
    in_tangents = out_tangents = None
    if cubic:
        # Tangents at the key-frame times a cubic channel did not have: the curve's derivative there (numerical).
        h = 1e-5
        ahead, behind = sample(take, skeleton, times + h), sample(take, skeleton, times - h)
        in_tangents, out_tangents = {}, {}
        for c, name in enumerate(_FIELDS):
            slope = (getattr(ahead, name) - getattr(behind, name)) / (2 * h)
            in_tangents[name] = slope.copy()
            out_tangents[name] = slope.copy()
    for track in take.tracks:
        bone = index[track.bone]
        for kind, channel in track.channels():
            c = CHANNELS.index(kind)
            animated[bone, c] = True
            interpolation[bone, c] = int(channel.interpolation)
            at = np.searchsorted(times, channel.times - 2e-7)
            name = _FIELDS[c]
            getattr(original, name)[at, bone] = channel.values  # exact values at the channel's own keys
            if channel.interpolation == Interpolation.CUBICSPLINE:
                in_tangents[name][at, bone] = channel.in_tangents
                out_tangents[name][at, bone] = channel.out_tangents
    metadata = json.loads(json.dumps(take.metadata, default=str))  # stored as JSON with the take
    return EditTake(take.name, times, original, identity_delta(len(times), j), animated, interpolation,
                    take.start, float(take.duration), take.loop, metadata, in_tangents, out_tangents)


def _normalise_layered(take: Take, skeleton: Skeleton) -> EditTake:
    """:func:`_normalise_take`, of the take's layer base with its layers when it has them (``Take.layers``)."""
    stored = getattr(take, "layers", None)
    if stored is None:
        return _normalise_take(take, skeleton)
    edit = _normalise_take(stored.base, skeleton)
    edit.name = take.name
    edit.layers = LayerStack([Layer.from_data(data, skeleton.names) for data in stored.layers], stored.active)
    return edit


def _bones_only(skeleton: Skeleton, bones: list[int]) -> Skeleton:
    """The bones at indices ``bones`` with their names and rest values, each a root: enough to sample their local
    channels (local sampling does not look at parents)."""
    return Skeleton([skeleton.names[b] for b in bones], np.full(len(bones), -1),
                    skeleton.rest_translations[bones], skeleton.rest_rotations[bones], skeleton.rest_scales[bones])


def _to_core_take(edit: EditTake, skeleton: Skeleton, values: LocalPose, name: str | None = None,
                  bones=None, tangents: bool = True, columns: dict | None = None) -> Take:
    """Core take of key values (K, J) with the take's channel masks and modes (only ``bones`` if given).

    ``columns`` maps a bone to its column of ``values`` when ``values`` holds only some bones.
    """
    tracks = []
    chosen = range(skeleton.bone_count) if bones is None else bones
    for bone in chosen:
        channels = {}
        for c, kind in enumerate(CHANNELS):
            if not edit.animated[bone, c]:
                continue
            mode = Interpolation(int(edit.interpolation[bone, c]))
            name_c = _FIELDS[c]
            if mode == Interpolation.CUBICSPLINE and (not tangents or edit.in_tangents is None):
                mode = Interpolation.LINEAR
            kwargs = {}
            if mode == Interpolation.CUBICSPLINE:
                kwargs = {"in_tangents": _delta_tangent(edit, edit.in_tangents[name_c], c, bone),
                          "out_tangents": _delta_tangent(edit, edit.out_tangents[name_c], c, bone)}
            column = bone if columns is None else columns[bone]
            channels[kind] = Channel(edit.times, getattr(values, name_c)[:, column], mode, **kwargs)
        if channels:
            tracks.append(Track(skeleton.names[bone], **channels))
    return Take(name or edit.name, tracks, edit.start, edit.duration, edit.loop, dict(edit.metadata))


def _delta_tangent(edit: EditTake, tangent: np.ndarray, c: int, bone: int) -> np.ndarray:
    """Tangents of the combined curve, taking the delta as locally constant (exact where the delta is identity)."""
    if c == TRANSLATION:
        return tangent[:, bone]
    if c == SCALE:
        return tangent[:, bone] * edit.delta.scales[:, bone]
    return quat_multiply(tangent[:, bone], edit.delta.rotations[:, bone])


def _split_cubic(edit: EditTake, k: int, time: float, original: LocalPose, delta: LocalPose, slopes: dict) -> None:
    """A new key at ``time`` between keys ``k - 1`` and ``k`` of the CUBICSPLINE channels that splits their Hermite
    segment exactly: the new key's value is the segment's (un-normalised) value there and its in and out tangents
    the segment's derivative there. The core keeps glTF's tangents per second (the Hermite multiplies them by the
    segment's duration), so the neighbours' tangents, per second, are the same on the shorter segments: the two
    halves are the same cubic. The delta at the new key is its neighbours' when they are equal (exact), else
    interpolated (the delta counts as locally constant in a cubic channel, as in :func:`_delta_tangent`).
    ``original``, ``delta`` (1, J) and ``slopes`` (1, J, C) are changed in place."""
    t0, t1 = edit.times[k - 1], edit.times[k]
    d = t1 - t0
    s = (time - t0) / d
    s2, s3 = s * s, s * s * s
    for c, name in enumerate(_FIELDS):
        bones = np.flatnonzero(edit.animated[:, c] & (edit.interpolation[:, c] == int(Interpolation.CUBICSPLINE)))
        if not len(bones):
            continue
        v0, v1 = getattr(edit.original, name)[k - 1, bones], getattr(edit.original, name)[k, bones]
        b0, a1 = edit.out_tangents[name][k - 1, bones], edit.in_tangents[name][k, bones]
        value = ((2 * s3 - 3 * s2 + 1) * v0 + (s3 - 2 * s2 + s) * d * b0 + (-2 * s3 + 3 * s2) * v1
                 + (s3 - s2) * d * a1)
        slope = ((6 * s2 - 6 * s) * v0 + (3 * s2 - 4 * s + 1) * d * b0 + (-6 * s2 + 6 * s) * v1
                 + (3 * s2 - 2 * s) * d * a1) / d
        getattr(original, name)[0, bones] = value
        slopes[name][0, bones] = slope
        d0, d1 = getattr(edit.delta, name)[k - 1, bones], getattr(edit.delta, name)[k, bones]
        same = np.all(d0 == d1, axis=-1)
        getattr(delta, name)[0, bones[same]] = d0[same]


def _hermite(times: np.ndarray, values: dict, in_tangents: dict, out_tangents: dict, at: np.ndarray) -> tuple:
    """Raw (un-normalised) value and derivative, per field, of the Hermite segments keyed at ``times`` (K,) with
    ``values`` and per-second tangents (each (K, J, C)) at the times ``at`` (T,): the core's CUBICSPLINE before its
    quaternion normalisation. At a key time the segment to its right is used (its out tangent)."""
    at = np.asarray(at, dtype=np.float64)
    if len(times) < 2:
        return ({n: np.repeat(v[:1], len(at), axis=0) for n, v in values.items()},
                {n: np.zeros((len(at),) + v.shape[1:]) for n, v in values.items()})
    k = np.clip(np.searchsorted(times, at, side="right") - 1, 0, len(times) - 2)
    d = (times[k + 1] - times[k])
    s = ((at - times[k]) / d)[:, None, None]
    d = d[:, None, None]
    s2, s3 = s * s, s * s * s
    value, slope = {}, {}
    for n, v in values.items():
        v0, v1, b0, a1 = v[k], v[k + 1], out_tangents[n][k], in_tangents[n][k + 1]
        value[n] = (2 * s3 - 3 * s2 + 1) * v0 + (s3 - 2 * s2 + s) * d * b0 + (-2 * s3 + 3 * s2) * v1 \
            + (s3 - s2) * d * a1
        slope[n] = ((6 * s2 - 6 * s) * v0 + (3 * s2 - 4 * s + 1) * d * b0 + (-6 * s2 + 6 * s) * v1
                    + (3 * s2 - 2 * s) * d * a1) / d
    return value, slope


def _base_tangents(edit: EditTake, skeleton: Skeleton) -> list[dict]:
    """In and out tangents (K, J, C) of ``original (+) delta`` (:func:`_delta_tangent` for every bone)."""
    return [{name: np.stack([_delta_tangent(edit, source[name], c, b) for b in range(skeleton.bone_count)], axis=1)
             for c, name in enumerate(_FIELDS)} for source in (edit.in_tangents, edit.out_tangents)]


def _layered_keys(edit: EditTake, skeleton: Skeleton, base: Take, layers: list[Layer]) -> tuple:
    """Key times, key values and (for a take with CUBICSPLINE channels) in/out tangents of the layered take.

    The times are the take's key-frames plus the layers' own keys and range corners inside the take. In
    CUBICSPLINE channels the values are the base's raw Hermite values and the tangents its own (its in and out
    tangents at its key-frames, the segment's derivative at an added time), times the layers' value there (taken
    as locally constant, like the delta's), and rotations are left un-normalised as the Hermite needs: where the
    layers' value is constant the layered curve is exactly the base's, and a split at any time is exact."""
    first, last = edit.times[0], edit.times[-1]
    extra = np.concatenate([layer.edge_times() for layer in layers])
    extra = extra[(extra > first) & (extra < last)]
    if len(extra):
        near = np.abs(extra[:, None] - edit.times[None, :]).min(axis=1) <= KEY_TOLERANCE
        extra = np.unique(extra[~near])
    cubic = edit.in_tangents is not None and np.any(edit.interpolation == int(Interpolation.CUBICSPLINE))
    keyed = edit.playing()
    tangents = None
    if len(extra) == 0:
        times = edit.times
        pose = keyed
        if cubic:
            tangents = _base_tangents(edit, skeleton)
    else:
        times = np.union1d(edit.times, extra)
        pose = sample(base, skeleton, times)
        if cubic:
            own = _base_tangents(edit, skeleton)
            raw, slope = _hermite(edit.times, {n: getattr(keyed, n) for n in _FIELDS}, own[0], own[1], times)
            at_keys = np.searchsorted(times, edit.times)
            tangents = [slope, {name: value.copy() for name, value in slope.items()}]
            for t, source in zip(tangents, own):
                for name in _FIELDS:
                    t[name][at_keys] = source[name]
            for c, name in enumerate(_FIELDS):
                bones = np.flatnonzero(edit.interpolation[:, c] == int(Interpolation.CUBICSPLINE))
                getattr(pose, name)[:, bones] = raw[name][:, bones]
    layered = compose(pose, layers, times)
    if tangents is not None:  # the layers' value taken as locally constant (like the delta's)
        add = compose(LocalPose(np.zeros_like(pose.translations), np.broadcast_to(IDENTITY_QUAT, pose.rotations.shape)
                                .copy(), np.ones_like(pose.scales)), layers, times)
        for t in tangents:
            t["rotations"] = quat_multiply(t["rotations"], add.rotations)
            t["scales"] = t["scales"] * add.scales
        bones = np.flatnonzero(edit.interpolation[:, ROTATION] == int(Interpolation.CUBICSPLINE))
        layered.rotations[:, bones] = quat_multiply(pose.rotations[:, bones], add.rotations[:, bones])
    return times, layered, tangents


def _keep_layered_cubic(edit: EditTake, skeleton: Skeleton, base: Take, layers: list[Layer], time: float,
                        original: LocalPose, delta: LocalPose, slopes: dict) -> None:
    """The new key at ``time`` in the CUBICSPLINE channels the playing ``layers`` drive: its base value and tangent
    are the layered Hermite's value and derivative there with the layers' value taken off (as a LINEAR channel's
    new key keeps the layered pose), so the layered take splits exactly. ``original`` and ``slopes`` (the new
    key's original value and tangents, (1, J, C)) are changed in place; ``delta`` (1, J) is read."""
    times, layered, tangents = _layered_keys(edit, skeleton, base, layers)
    value, slope = _hermite(times, {n: getattr(layered, n) for n in _FIELDS}, tangents[0], tangents[1], [time])
    at = np.array([time])
    add = compose(LocalPose(np.zeros((1, skeleton.bone_count, 3)), np.tile(IDENTITY_QUAT, (1, skeleton.bone_count, 1)),
                            np.ones((1, skeleton.bone_count, 3))), layers, at)
    driven = np.zeros_like(edit.animated)
    for layer in layers:
        driven |= layer.animated
    cubic = driven & edit.animated & (edit.interpolation == int(Interpolation.CUBICSPLINE))
    b = np.flatnonzero(cubic[:, TRANSLATION])
    original.translations[0, b] = value["translations"][0, b] - add.translations[0, b] - delta.translations[0, b]
    slopes["translations"][0, b] = slope["translations"][0, b]
    b = np.flatnonzero(cubic[:, ROTATION])
    original.rotations[0, b] = quat_multiply(value["rotations"][0, b], quat_conjugate(add.rotations[0, b]))
    original.rotations[0, b] = quat_multiply(original.rotations[0, b], quat_conjugate(delta.rotations[0, b]))
    slopes["rotations"][0, b] = quat_multiply(quat_multiply(slope["rotations"][0, b],
                                                            quat_conjugate(add.rotations[0, b])),
                                              quat_conjugate(delta.rotations[0, b]))
    b = np.flatnonzero(cubic[:, SCALE])
    scale = np.where(np.abs(add.scales[0, b] * delta.scales[0, b]) > 1e-12, add.scales[0, b] * delta.scales[0, b], 1.0)
    original.scales[0, b] = value["scales"][0, b] / scale
    slopes["scales"][0, b] = slope["scales"][0, b] / scale


def _layered_take(edit: EditTake, skeleton: Skeleton, base: Take) -> Take:
    """``base`` (``original (+) delta``) with the take's playing layers composed on top, keyed as
    :func:`_layered_keys` says (vectorised over keys and bones)."""
    layers = edit.layers.playing()
    if not layers:
        return base
    times, layered, tangents = _layered_keys(edit, skeleton, base, layers)
    tracks = []
    for bone in range(skeleton.bone_count):
        channels = {}
        for c, kind in enumerate(CHANNELS):
            if not edit.animated[bone, c]:
                continue
            mode = Interpolation(int(edit.interpolation[bone, c]))
            name_c = _FIELDS[c]
            kwargs = {}
            if mode == Interpolation.CUBICSPLINE:
                if tangents is None:
                    mode = Interpolation.LINEAR
                else:
                    kwargs = {"in_tangents": tangents[0][name_c][:, bone], "out_tangents": tangents[1][name_c][:, bone]}
            channels[kind] = Channel(times, getattr(layered, name_c)[:, bone], mode, **kwargs)
        if channels:
            tracks.append(Track(skeleton.names[bone], **channels))
    return Take(edit.name, tracks, edit.start, edit.duration, edit.loop, dict(edit.metadata))


class ModelAdapter:
    """Original takes + delta, and the editor's operations on them (see the module docstring).

    Read-only views return copies. ``revision`` counts successful edits (a cache key for callers).
    """

    def __init__(self, skeleton: Skeleton, takes: list[Take] | None = None, active_take: str | None = None,
                 *, _edit_takes: list[EditTake] | None = None):
        if not isinstance(skeleton, Skeleton):
            raise DragonflyEditError("adapter: skeleton must be a Skeleton")
        if skeleton.bone_count == 0:
            raise DragonflyEditError("adapter: the skeleton has no bones")
        self.skeleton = skeleton
        self._bone_index = {name: i for i, name in enumerate(skeleton.names)}
        given = list(takes or []) if _edit_takes is None else list(_edit_takes)
        if not given:
            raise DragonflyEditError("adapter: a model needs at least one take to edit")
        names = [t.name for t in given]
        for name in names:
            if names.count(name) > 1:
                raise DragonflyEditError(f"adapter: two takes are called {name!r}")
        if _edit_takes is None:
            _edit_takes = [_normalise_layered(t, skeleton) for t in given]
        self._takes: dict[str, EditTake] = {t.name: t for t in _edit_takes}
        self.active_take = active_take if active_take in self._takes else next(iter(self._takes))
        self.revision = 0
        self._take_revision: dict[str, int] = {name: 0 for name in self._takes}
        self._cache: dict = {}
        self.check_invariants()

    # ----------------------------------------------------------------------------------------------- queries

    @property
    def take_names(self) -> list[str]:
        return list(self._takes)

    def has_take(self, name: str) -> bool:
        return name in self._takes

    def edit_take(self, name: str) -> EditTake:
        """The editable take (internal arrays: do not modify; use the edit methods)."""
        take = self._takes.get(name) if isinstance(name, str) else None
        if take is None:
            raise DragonflyEditError(f"no take called {name!r}")
        return take

    def key_times(self, take: str) -> np.ndarray:
        return self.edit_take(take).times.copy()

    def bone_index(self, bone: str | int) -> int:
        if isinstance(bone, (int, np.integer)) and not isinstance(bone, bool):
            if 0 <= int(bone) < self.skeleton.bone_count:
                return int(bone)
            raise DragonflyEditError(f"bone index {bone} out of range [0, {self.skeleton.bone_count})")
        index = self._bone_index.get(bone) if isinstance(bone, str) else None
        if index is None:
            raise DragonflyEditError(f"no bone called {bone!r}")
        return index

    def find_key(self, take: str, time: float) -> int | None:
        """Index of the key-frame of ``take`` at ``time`` (within :data:`KEY_TOLERANCE`), or None."""
        edit = self.edit_take(take)
        time = _finite_time(time)
        i = int(np.argmin(np.abs(edit.times - time)))
        return i if abs(edit.times[i] - time) <= KEY_TOLERANCE else None

    def key_index(self, take: str, time: float) -> int:
        """Like :meth:`find_key` but refuses a time that is not a key-frame."""
        i = self.find_key(take, time)
        if i is None:
            raise DragonflyEditError(f"take {take!r} has no key-frame at t={float(time):.6g}s "
                                     "(add one first)")
        return i

    def bone_values(self, take: str, bone: str | int, time: float) -> dict[str, tuple[np.ndarray, ...]]:
        """``{"original"|"delta"|"playing": (translation, rotation, scale)}`` of one bone at one key-frame."""
        edit = self.edit_take(take)
        b = self.bone_index(bone)
        k = self.key_index(take, time)
        out = {}
        for label, pose in (("original", edit.original), ("delta", edit.delta)):
            out[label] = (pose.translations[k, b].copy(), pose.rotations[k, b].copy(), pose.scales[k, b].copy())
        o, d = out["original"], out["delta"]
        out["playing"] = (o[0] + d[0], quat_multiply(o[1], d[1]), o[2] * d[2])
        return out

    def is_animated(self, take: str, bone: str | int) -> np.ndarray:
        """(3,) bools: whether the take drives the bone's translation, rotation, scale."""
        return self.edit_take(take).animated[self.bone_index(bone)].copy()

    def playing_keys(self, take: str) -> LocalPose:
        """Key values (K, J) of ``original (+) delta`` (bones and channels the take does not drive included)."""
        return self.edit_take(take).playing()

    def original_take(self, take: str) -> Take:
        """The original as a core take (cached until the take changes)."""
        return self._cached(take, "original", lambda e: _to_core_take(e, self.skeleton, e.original))

    def base_take(self, take: str) -> Take:
        """``original (+) delta`` (no layers) as a core take (cached until the take changes)."""
        return self._cached(take, "base", lambda e: _to_core_take(e, self.skeleton, e.playing()))

    def playing_take(self, take: str, bones=None) -> Take:
        """What plays: ``original (+) delta`` with the playing layers on top, as a core take (only ``bones``' tracks
        when given; the full take is cached)."""
        edit = self.edit_take(take)
        if edit.layers.playing():
            hit = self._cache.get((take, "playing"))
            if bones is None or (hit is not None and hit[0] == self._take_revision[take]):
                full = self._cached(take, "playing", lambda e: _layered_take(e, self.skeleton, self.base_take(take)))
                if bones is None:
                    return full
                names = {self.skeleton.names[self.bone_index(b)] for b in bones}
                return Take(full.name, [t for t in full.tracks if t.bone in names], full.start, full.duration,
                            full.loop, dict(full.metadata))
            # only those bones: the layered take's curves of a bone depend on its own channels and the layers'
            # knots (the same for every bone), so the bones' columns alone give the same tracks
            chosen = sorted({self.bone_index(b) for b in bones})
            part = edit.columns(chosen)
            sub = _bones_only(self.skeleton, chosen)
            return _layered_take(part, sub, _to_core_take(part, sub, part.playing()))
        if bones is not None:
            chosen = [self.bone_index(b) for b in bones]
            values = combine(edit.original[:, chosen], edit.delta[:, chosen])  # only those bones' columns
            return _to_core_take(edit, self.skeleton, values, bones=chosen,
                                 columns={bone: i for i, bone in enumerate(chosen)})
        return self.base_take(take)

    def export_take(self, take: str) -> Take:
        """What plays (:meth:`playing_take`), carrying the take's layers (``Take.layers``: the base and the layers
        as plain data) when it has any, for files that store them (``.dfly``); a new take each call."""
        full = self.playing_take(take)
        out = Take(full.name, full.tracks, full.start, full.duration, full.loop, dict(full.metadata))
        edit = self.edit_take(take)
        if edit.layers.layers:
            names = self.skeleton.names
            out.layers = TakeLayers(self.base_take(take), [layer.to_data(names) for layer in edit.layers.layers],
                                    edit.layers.active)
        return out

    def sample(self, take: str, times) -> LocalPose:
        """Local pose of the playing animation of ``take`` at ``times`` (any shape)."""
        return sample(self.playing_take(take), self.skeleton, times)

    def _cached(self, take: str, kind: str, build):
        edit = self.edit_take(take)
        key = (take, kind)
        hit = self._cache.get(key)
        if hit is not None and hit[0] == self._take_revision[take]:
            return hit[1]
        value = build(edit)
        self._cache[key] = (self._take_revision[take], value)
        return value

    def check_invariants(self) -> None:
        """Raise :class:`DragonflyError` if the adapter's data is inconsistent (used by tests and after loads)."""
        if not self._takes:
            raise DragonflyError("adapter invariant: no takes")
        j = self.skeleton.bone_count
        for name, edit in self._takes.items():
            k = edit.key_count
            if k < 1:
                raise DragonflyError(f"adapter invariant: take {name!r} has no key-frames")
            if edit.name != name:
                raise DragonflyError(f"adapter invariant: take {name!r} is stored as {edit.name!r}")
            if k > 1 and np.any(np.diff(edit.times) <= 0):
                raise DragonflyError(f"adapter invariant: take {name!r} key times are not increasing")
            for pose in (edit.original, edit.delta):
                for fname, width in zip(_FIELDS, _WIDTH):
                    array = getattr(pose, fname)
                    if array.shape != (k, j, width):
                        raise DragonflyError(f"adapter invariant: take {name!r} {fname} has shape {array.shape}, "
                                             f"expected {(k, j, width)}")
                    if not np.all(np.isfinite(array)):
                        raise DragonflyError(f"adapter invariant: take {name!r} {fname} is not finite")
            if edit.animated.shape != (j, 3) or edit.interpolation.shape != (j, 3):
                raise DragonflyError(f"adapter invariant: take {name!r} channel masks have the wrong shape")
            for layer in edit.layers.layers:
                n = layer.key_count
                if layer.animated.shape != (j, 3) or any(getattr(layer.values, f).shape != (n, j, w)
                                                         for f, w in zip(_FIELDS, _WIDTH)):
                    raise DragonflyError(f"adapter invariant: take {name!r} layer {layer.name!r} has the wrong shape")
                if n > 1 and np.any(np.diff(layer.times) <= 0):
                    raise DragonflyError(f"adapter invariant: take {name!r} layer {layer.name!r} key times are not "
                                         "increasing")
        if self.active_take not in self._takes:
            raise DragonflyError(f"adapter invariant: active take {self.active_take!r} does not exist")

    # ----------------------------------------------------------------------------------------------- edits

    def _touched(self, take: str) -> None:
        self.revision += 1
        self._take_revision[take] = self._take_revision.get(take, 0) + 1

    def _target(self, take: str, bone, time) -> tuple[EditTake, int, int]:
        edit = self.edit_take(take)
        b = self.bone_index(bone)
        k = self.key_index(take, time)
        return edit, k, b

    def _range_target(self, take: str, bone, time, range_start, range_end, falloff, layer):
        """For a range edit: ``(edit, layer values, key, bone, layer)`` with the layer's range set and a layer key at
        ``time`` (inserted if needed); None for an edit at a key-frame (no range given)."""
        if range_start is None and range_end is None:
            return None
        edit = self.edit_take(take)
        b = self.bone_index(bone)
        time = _finite_time(time)
        start = edit.start if range_start is None else _finite_time(range_start)
        end = edit.end if range_end is None else _finite_time(range_end)
        if end < start:
            raise DragonflyEditError(f"range [{start:.6g}s, {end:.6g}s] ends before it starts")
        ease = _finite_time(falloff)
        if ease < 0:
            raise DragonflyEditError(f"falloff {ease:.6g}s is negative")
        if not edit.layers.layers:
            self.add_layer(take)
        target = edit.layers.layers[edit.layers.index(layer) if layer else edit.layers.active]
        target.range_start, target.range_end, target.falloff = start, end, ease
        k = target.key_at(min(max(time, start), end), KEY_TOLERANCE)
        return edit, target.values, k, b, target

    def rotate(self, take: str, bone: str | int, time: float, rotation, *, relative: bool = False,
               range_start: float | None = None, range_end: float | None = None, falloff: float = 0.0,
               layer: str | None = None) -> np.ndarray:
        """Set (or with ``relative``, compose after) the delta rotation of ``bone`` at a key-frame.

        ``rotation`` is Euler XYZ (3,) in radians or a quaternion (4,) (x, y, z, w). Returns the new delta quaternion.
        With ``range_start`` / ``range_end`` (seconds; one given: the other is the take's end) it is a range edit
        instead: the value goes to a key at ``time`` (clamped into the range) of ``layer`` (default the active layer,
        created when the take has none), whose range and ``falloff`` (seconds of ease in and out) are set.
        """
        ranged = self._range_target(take, bone, time, range_start, range_end, falloff, layer)
        value = _finite_vector("rotation", rotation, (3, 4))
        if value.shape == (3,):
            quat = euler_to_quat(value, "XYZ")
        else:
            if np.linalg.norm(value) < 1e-12:
                raise DragonflyEditError("rotation: zero quaternion")
            quat = quat_normalize(value)
        edit, pose, k, b, target = ranged or (*self._target_pose(take, bone, time), None)
        current = pose.rotations[k, b]
        new = quat_normalize(quat_multiply(current, quat)) if relative else quat
        pose.rotations[k, b] = new
        self._animate(edit, b, ROTATION, target)
        self._touched(take)
        return new.copy()

    def translate(self, take: str, bone: str | int, time: float, translation, *, relative: bool = False,
                  range_start: float | None = None, range_end: float | None = None, falloff: float = 0.0,
                  layer: str | None = None) -> np.ndarray:
        """Set (or with ``relative``, add to) the delta translation of ``bone`` at a key-frame (local space); a range
        edit with ``range_start`` / ``range_end`` (see :meth:`rotate`)."""
        ranged = self._range_target(take, bone, time, range_start, range_end, falloff, layer)
        value = _finite_vector("translation", translation, (3,))
        edit, pose, k, b, target = ranged or (*self._target_pose(take, bone, time), None)
        new = pose.translations[k, b] + value if relative else value
        pose.translations[k, b] = new
        self._animate(edit, b, TRANSLATION, target)
        self._touched(take)
        return new.copy()

    def scale(self, take: str, bone: str | int, time: float, scale, *, relative: bool = False,
              range_start: float | None = None, range_end: float | None = None, falloff: float = 0.0,
              layer: str | None = None) -> np.ndarray:
        """Set (or with ``relative``, multiply) the delta scale of ``bone`` at a key-frame (a range edit with
        ``range_start`` / ``range_end``, see :meth:`rotate`). Zero scale is refused."""
        value = _finite_vector("scale", scale, (3,))
        if np.any(np.abs(value) < 1e-9):
            raise DragonflyEditError(f"scale {value.tolist()} is zero on an axis")
        ranged = self._range_target(take, bone, time, range_start, range_end, falloff, layer)
        edit, pose, k, b, target = ranged or (*self._target_pose(take, bone, time), None)
        new = pose.scales[k, b] * value if relative else value
        pose.scales[k, b] = new
        self._animate(edit, b, SCALE, target)
        self._touched(take)
        return new.copy()

    def reset(self, take: str, bone: str | int, time: float | None = None) -> None:
        """Reset the delta of ``bone`` to identity at one key-frame (or at every key-frame when ``time`` is None)."""
        edit = self.edit_take(take)
        b = self.bone_index(bone)
        keys = slice(None) if time is None else self.key_index(take, time)
        edit.delta.translations[keys, b] = 0.0
        edit.delta.rotations[keys, b] = IDENTITY_QUAT
        edit.delta.scales[keys, b] = 1.0
        self._touched(take)

    def _target_pose(self, take: str, bone, time) -> tuple[EditTake, LocalPose, int, int]:
        edit, k, b = self._target(take, bone, time)
        return edit, edit.delta, k, b

    def _animate(self, edit: EditTake, bone: int, channel: int, layer: Layer | None = None) -> None:
        if layer is not None:
            layer.animated[bone, channel] = True
        if not edit.animated[bone, channel]:
            edit.animated[bone, channel] = True
            edit.interpolation[bone, channel] = int(Interpolation.LINEAR)

    def add_keyframe(self, take: str, time: float) -> int:
        """Insert a key-frame at ``time``: a copy of the original, and a delta such that what plays does not change.

        With playing layers, what plays at ``time`` (the layered take, layers included) is kept: the new key's base
        (``original (+) delta``) is that pose with the layers' value there taken off, so base + layers at ``time``
        is what played. The layered take is keyed at the key-frames plus the layers' own keys and range corners;
        those corners inside the two key-frames around ``time`` become key-frames first (each keeps the pose it
        played, exactly), so the new key splits a plain segment and the motion on either side of it is unchanged
        too (slerp and lerp split exactly at a point they pass through).

        Returns the new key's index. Refuses a time that is already a key-frame or lies outside the take.
        """
        edit = self.edit_take(take)
        time = _finite_time(time)
        if self.find_key(take, time) is not None:
            raise DragonflyEditError(f"take {take!r} already has a key-frame at t={time:.6g}s")
        if time < edit.start - KEY_TOLERANCE or time > edit.end + KEY_TOLERANCE:
            raise DragonflyEditError(f"t={time:.6g}s is outside take {take!r} "
                                     f"[{edit.start:.6g}s, {edit.end:.6g}s]")
        layers = edit.layers.playing()
        if layers and edit.key_count >= 1:
            k = int(np.searchsorted(edit.times, time))
            lo = edit.times[k - 1] if k > 0 else -np.inf
            hi = edit.times[k] if k < edit.key_count else np.inf
            corners = np.unique(np.concatenate([layer.edge_times() for layer in layers]))
            corners = corners[(corners > max(lo, edit.times[0]) + KEY_TOLERANCE)
                              & (corners < min(hi, edit.times[-1]) - KEY_TOLERANCE)
                              & (np.abs(corners - time) > KEY_TOLERANCE)]
            for corner in corners:
                self._insert_keyframe(take, float(corner))
        return self._insert_keyframe(take, time)

    def _insert_keyframe(self, take: str, time: float) -> int:
        edit = self.edit_take(take)
        original = sample(self.original_take(take), self.skeleton, np.array([time]))
        delta_take = self._cached(take, "delta", lambda e: _to_core_take(e, self.skeleton, e.delta,
                                                                          tangents=False))
        delta = sample(delta_take, self.skeleton, np.array([time]))
        # The new key plays what played there before: delta = original^-1 (+) playing, so the motion is unchanged
        # (slerp, lerp and the lerp of a product split exactly at a point they pass through).
        playing = sample(self.base_take(take), self.skeleton, np.array([time]))
        layers = edit.layers.playing()
        if layers:  # the layered pose that played, with the layers' value at ``time`` taken off
            layered = sample(self.playing_take(take), self.skeleton, np.array([time]))
            add = compose(identity_delta(1, self.skeleton.bone_count), layers, np.array([time]))
            driven = np.zeros_like(edit.animated)
            for layer in layers:
                driven |= layer.animated
            base = LocalPose(layered.translations - add.translations,
                             quat_normalize(quat_multiply(layered.rotations, quat_conjugate(add.rotations))),
                             layered.scales / np.where(np.abs(add.scales) > 1e-12, add.scales, 1.0))
            for c, name in enumerate(_FIELDS):  # only the channels a layer drives (elsewhere base is exact)
                getattr(playing, name)[:, driven[:, c]] = getattr(base, name)[:, driven[:, c]]
        delta.translations[:] = playing.translations - original.translations
        delta.rotations[:] = quat_normalize(quat_multiply(quat_conjugate(original.rotations), playing.rotations))
        delta.rotations[np.all(original.rotations == playing.rotations, axis=-1)] = IDENTITY_QUAT  # unedited: exact
        safe = np.abs(original.scales) > 1e-12
        delta.scales[:] = np.where(safe, playing.scales / np.where(safe, original.scales, 1.0), delta.scales)
        # Channels the take does not animate hold whatever the arrays hold (rest, identity); the sampler gives
        # rest for them, which is what the arrays hold too, except for the delta of un-animated channels.
        delta.translations[:, ~edit.animated[:, TRANSLATION]] = 0.0
        delta.rotations[:, ~edit.animated[:, ROTATION]] = IDENTITY_QUAT
        delta.scales[:, ~edit.animated[:, SCALE]] = 1.0
        rest = self.skeleton
        for c, field_name in enumerate(_FIELDS):
            still = ~edit.animated[:, c]
            getattr(original, field_name)[:, still] = getattr(rest, "rest_" + field_name)[still]
        k = int(np.searchsorted(edit.times, time))
        if edit.in_tangents is not None:
            h = 1e-5
            orig = self.original_take(take)
            ahead, behind = sample(orig, rest, np.array([time + h])), sample(orig, rest, np.array([time - h]))
            slopes = {name: (getattr(ahead, name) - getattr(behind, name)) / (2 * h) for name in _FIELDS}
            if 0 < k < edit.key_count:
                _split_cubic(edit, k, time, original, delta, slopes)
                if layers:
                    _keep_layered_cubic(edit, self.skeleton, self.base_take(take), layers, time, original, delta,
                                        slopes)
            for name in _FIELDS:
                edit.in_tangents[name] = np.insert(edit.in_tangents[name], k, slopes[name], axis=0)
                edit.out_tangents[name] = np.insert(edit.out_tangents[name], k, slopes[name], axis=0)
        edit.times = np.insert(edit.times, k, time)
        for pose, new in ((edit.original, original), (edit.delta, delta)):
            for name in _FIELDS:
                setattr(pose, name, np.insert(getattr(pose, name), k, getattr(new, name), axis=0))
        self._touched(take)
        return k

    def delete_keyframe(self, take: str, time: float) -> None:
        """Delete the key-frame at ``time``; refuses to delete the take's last key-frame."""
        edit = self.edit_take(take)
        k = self.key_index(take, time)
        if edit.key_count <= 1:
            raise DragonflyEditError(f"take {take!r} must keep at least one key-frame")
        edit.times = np.delete(edit.times, k)
        for pose in (edit.original, edit.delta):
            for name in _FIELDS:
                setattr(pose, name, np.delete(getattr(pose, name), k, axis=0))
        if edit.in_tangents is not None:
            for tangents in (edit.in_tangents, edit.out_tangents):
                for name in _FIELDS:
                    tangents[name] = np.delete(tangents[name], k, axis=0)
        self._touched(take)

    # ----------------------------------------------------------------------------------------------- layers

    def layers(self, take: str) -> list[Layer]:
        """The take's layers in composition order (internal objects: change them with the layer methods)."""
        return list(self.edit_take(take).layers.layers)

    def active_layer(self, take: str) -> str | None:
        stack = self.edit_take(take).layers
        return stack.layers[stack.active].name if stack.layers else None

    def add_layer(self, take: str, name: str = "") -> str:
        """A new empty layer on top (``Layer``, ``Layer.001``, ... when ``name`` is empty); it becomes active."""
        edit = self.edit_take(take)
        taken = {layer.name for layer in edit.layers.layers}
        if name:
            _check_name(name, "layer")
            if name in taken:
                raise DragonflyEditError(f"take {take!r} already has a layer called {name!r}")
        else:
            name, n = "Layer", 0
            while name in taken:
                n += 1
                name = f"Layer.{n:03d}"
        edit.layers.layers.append(Layer.empty(name, self.skeleton.bone_count))
        edit.layers.active = len(edit.layers.layers) - 1
        self._touched(take)
        return name

    def set_active_layer(self, take: str, name: str) -> None:
        stack = self.edit_take(take).layers
        stack.active = stack.index(name)
        self._touched(take)

    def set_layer(self, take: str, name: str, *, weight: float | None = None, mute: bool | None = None,
                  solo: bool | None = None, range_start: float | None = None, range_end: float | None = None,
                  falloff: float | None = None) -> None:
        """Change a layer's weight (any finite number; 1 = as keyed), mute, solo, range or falloff."""
        stack = self.edit_take(take).layers
        layer = stack.layers[stack.index(name)]
        start = layer.range_start if range_start is None else _finite_time(range_start)
        end = layer.range_end if range_end is None else _finite_time(range_end)
        if end < start:
            raise DragonflyEditError(f"layer {name!r}: range [{start:.6g}s, {end:.6g}s] ends before it starts")
        if falloff is not None and (not np.isfinite(falloff) or falloff < 0):
            raise DragonflyEditError(f"layer {name!r}: falloff {falloff!r} must be a finite number >= 0")
        if weight is not None and not np.isfinite(weight):
            raise DragonflyEditError(f"layer {name!r}: weight {weight!r} is not finite")
        layer.range_start, layer.range_end = start, end
        if falloff is not None:
            layer.falloff = float(falloff)
        if weight is not None:
            layer.weight = float(weight)
        if mute is not None:
            layer.mute = bool(mute)
        if solo is not None:
            layer.solo = bool(solo)
        self._touched(take)

    def delete_layer(self, take: str, name: str) -> None:
        stack = self.edit_take(take).layers
        i = stack.index(name)
        del stack.layers[i]
        stack.active = max(0, min(stack.active if stack.active < i else stack.active - 1, len(stack.layers) - 1))
        self._touched(take)

    def apply_layer(self, take: str, name: str) -> None:
        """Bake a layer (as it plays with its weight and range, muted or not) into the delta at the take's
        key-frames, then delete it."""
        edit = self.edit_take(take)
        layer = edit.layers.layers[edit.layers.index(name)]
        add = layer.contribution(edit.times)
        d = edit.delta
        d.translations += add.translations
        d.rotations[:] = quat_normalize(quat_multiply(d.rotations, add.rotations))
        d.scales *= add.scales
        edit.animated |= layer.animated
        self.delete_layer(take, name)

    def unique_take_name(self, base: str) -> str:
        """``base`` if free, else ``base.001``, ``base.002``, ... (Blender's convention)."""
        if base not in self._takes:
            return base
        stem = base
        if len(base) > 4 and base[-4] == "." and base[-3:].isdigit():
            stem = base[:-4]
        n = 1
        while f"{stem}.{n:03d}" in self._takes:
            n += 1
        return f"{stem}.{n:03d}"

    def create_take(self, source: str, name: str | None = None) -> str:
        """A copy of take ``source`` (original and delta) called ``name`` (a unique ``source.001`` when empty)."""
        edit = self.edit_take(source)
        if name:
            _check_name(name)
            if name in self._takes:
                raise DragonflyEditError(f"a take called {name!r} already exists")
        else:
            name = self.unique_take_name(source)
        self._takes[name] = edit.copy(name)
        self._take_revision[name] = 0
        self._touched(name)
        return name

    def delete_take(self, name: str) -> None:
        """Delete a take; refuses to delete the last one. The active take moves to a neighbour."""
        self.edit_take(name)
        if len(self._takes) <= 1:
            raise DragonflyEditError(f"cannot delete {name!r}: the model must keep at least one take")
        names = list(self._takes)
        position = names.index(name)
        del self._takes[name]
        self._take_revision.pop(name, None)
        for key in [k for k in self._cache if k[0] == name]:
            del self._cache[key]
        if self.active_take == name:
            rest = list(self._takes)
            self.active_take = rest[min(position, len(rest) - 1)]
        self.revision += 1

    def rename_take(self, old: str, new: str) -> None:
        """Rename a take (order and active take kept); refuses empty or taken names."""
        edit = self.edit_take(old)
        _check_name(new)
        if new == old:
            return
        if new in self._takes:
            raise DragonflyEditError(f"a take called {new!r} already exists")
        self._takes = {(new if k == old else k): v for k, v in self._takes.items()}
        edit.name = new
        self._take_revision[new] = self._take_revision.pop(old, 0)
        for key in [k for k in self._cache if k[0] == old]:
            del self._cache[key]
        if self.active_take == old:
            self.active_take = new
        self._touched(new)

    def set_active_take(self, name: str) -> None:
        self.edit_take(name)
        self.active_take = name

    # ----------------------------------------------------------------------------------------------- storage

    @classmethod
    def from_parts(cls, skeleton: Skeleton, takes: list[EditTake], active_take: str | None = None) -> ModelAdapter:
        """Adapter over already-normalised takes (for example decoded with :func:`.serialisation.decode_take`)."""
        return cls(skeleton, active_take=active_take, _edit_takes=list(takes))


def _check_name(name, what: str = "take") -> None:
    if not isinstance(name, str) or not name.strip():
        raise DragonflyEditError(f"a {what} needs a non-empty name")
    if len(name) > 63:
        raise DragonflyEditError(f"{what} name {name[:20]!r}... is longer than 63 characters (Blender's limit)")


def _finite_time(time) -> float:
    try:
        value = float(time)
    except (TypeError, ValueError):
        raise DragonflyEditError(f"time {time!r} is not a number") from None
    if not np.isfinite(value):
        raise DragonflyEditError(f"time {value} is not finite")
    return value


def _finite_vector(label: str, value, sizes: tuple[int, ...]) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise DragonflyEditError(f"{label} {value!r} is not a vector of numbers") from None
    if array.shape[0] not in sizes:
        raise DragonflyEditError(f"{label}: expected {' or '.join(map(str, sizes))} numbers, got {array.shape[0]}")
    if not np.all(np.isfinite(array)):
        raise DragonflyEditError(f"{label} {array.tolist()} is not finite")
    return array
