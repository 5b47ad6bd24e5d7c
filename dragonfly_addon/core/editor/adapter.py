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
from ..sampling import LocalPose, sample
from ..skeleton import Skeleton
from ..transforms import IDENTITY_QUAT, euler_to_quat, quat_conjugate, quat_multiply, quat_normalize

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
                        json.loads(json.dumps(self.metadata)), tangents(self.in_tangents), tangents(self.out_tangents))

    def playing(self) -> LocalPose:
        """Key values (K, J) of ``original (+) delta``."""
        return combine(self.original, self.delta)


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
            _edit_takes = [_normalise_take(t, skeleton) for t in given]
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

    def playing_take(self, take: str, bones=None) -> Take:
        """``original (+) delta`` as a core take (only ``bones``' tracks when given; the full take is cached)."""
        if bones is not None:
            edit = self.edit_take(take)
            chosen = [self.bone_index(b) for b in bones]
            values = combine(edit.original[:, chosen], edit.delta[:, chosen])  # only those bones' columns
            return _to_core_take(edit, self.skeleton, values, bones=chosen,
                                 columns={bone: i for i, bone in enumerate(chosen)})
        return self._cached(take, "playing", lambda e: _to_core_take(e, self.skeleton, e.playing()))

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

    def rotate(self, take: str, bone: str | int, time: float, rotation, *, relative: bool = False) -> np.ndarray:
        """Set (or with ``relative``, compose after) the delta rotation of ``bone`` at a key-frame.

        ``rotation`` is Euler XYZ (3,) in radians or a quaternion (4,) (x, y, z, w). Returns the new delta quaternion.
        """
        edit, k, b = self._target(take, bone, time)
        value = _finite_vector("rotation", rotation, (3, 4))
        if value.shape == (3,):
            quat = euler_to_quat(value, "XYZ")
        else:
            if np.linalg.norm(value) < 1e-12:
                raise DragonflyEditError("rotation: zero quaternion")
            quat = quat_normalize(value)
        current = edit.delta.rotations[k, b]
        new = quat_normalize(quat_multiply(current, quat)) if relative else quat
        edit.delta.rotations[k, b] = new
        self._animate(edit, b, ROTATION)
        self._touched(take)
        return new.copy()

    def translate(self, take: str, bone: str | int, time: float, translation, *, relative: bool = False) -> np.ndarray:
        """Set (or with ``relative``, add to) the delta translation of ``bone`` at a key-frame (local space)."""
        edit, k, b = self._target(take, bone, time)
        value = _finite_vector("translation", translation, (3,))
        new = edit.delta.translations[k, b] + value if relative else value
        edit.delta.translations[k, b] = new
        self._animate(edit, b, TRANSLATION)
        self._touched(take)
        return new.copy()

    def scale(self, take: str, bone: str | int, time: float, scale, *, relative: bool = False) -> np.ndarray:
        """Set (or with ``relative``, multiply) the delta scale of ``bone`` at a key-frame. Zero scale is refused."""
        edit, k, b = self._target(take, bone, time)
        value = _finite_vector("scale", scale, (3,))
        if np.any(np.abs(value) < 1e-9):
            raise DragonflyEditError(f"scale {value.tolist()} is zero on an axis")
        new = edit.delta.scales[k, b] * value if relative else value
        edit.delta.scales[k, b] = new
        self._animate(edit, b, SCALE)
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

    def _animate(self, edit: EditTake, bone: int, channel: int) -> None:
        if not edit.animated[bone, channel]:
            edit.animated[bone, channel] = True
            edit.interpolation[bone, channel] = int(Interpolation.LINEAR)

    def add_keyframe(self, take: str, time: float) -> int:
        """Insert a key-frame at ``time``: a copy of the original and of the delta as they play at that time.

        Returns the new key's index. Refuses a time that is already a key-frame or lies outside the take.
        """
        edit = self.edit_take(take)
        time = _finite_time(time)
        if self.find_key(take, time) is not None:
            raise DragonflyEditError(f"take {take!r} already has a key-frame at t={time:.6g}s")
        if time < edit.start - KEY_TOLERANCE or time > edit.end + KEY_TOLERANCE:
            raise DragonflyEditError(f"t={time:.6g}s is outside take {take!r} "
                                     f"[{edit.start:.6g}s, {edit.end:.6g}s]")
        original = sample(self.original_take(take), self.skeleton, np.array([time]))
        delta_take = self._cached(take, "delta", lambda e: _to_core_take(e, self.skeleton, e.delta,
                                                                          tangents=False))
        delta = sample(delta_take, self.skeleton, np.array([time]))
        # The new key plays what played there before: delta = original^-1 (+) playing, so the motion is unchanged
        # (slerp, lerp and the lerp of a product split exactly at a point they pass through).
        playing = sample(self.playing_take(take), self.skeleton, np.array([time]))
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
            for name in _FIELDS:
                slope = (getattr(ahead, name) - getattr(behind, name)) / (2 * h)
                edit.in_tangents[name] = np.insert(edit.in_tangents[name], k, slope, axis=0)
                edit.out_tangents[name] = np.insert(edit.out_tangents[name], k, slope, axis=0)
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


def _check_name(name) -> None:
    if not isinstance(name, str) or not name.strip():
        raise DragonflyEditError("a take needs a non-empty name")
    if len(name) > 63:
        raise DragonflyEditError(f"take name {name[:20]!r}... is longer than 63 characters (Blender's limit)")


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
