"""Key-frame animation data: channels of keys, per-bone tracks, and takes (the thesis's animation takes).

A take's key times are seconds on the take's own clock; ``start`` and ``duration`` frame the clip and the loop
mode says what happens outside it. Treat instances as immutable: build new ones (``dataclasses.replace``) to edit,
because sampling caches a compiled, packed form of each take.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

from .errors import DragonflyValidationError
from .transforms import quat_normalize


class Interpolation(enum.IntEnum):
    """How a channel is evaluated between keys."""

    STEP = 0  #: the preceding key (the thesis's "last, preceding key-frame"); glTF STEP
    NEAREST = 1  #: the closest key (the thesis's "closest key-frame"); ties take the later key
    LINEAR = 2  #: lerp; shortest-path slerp for rotations, normalised
    CUBICSPLINE = 3  #: glTF's cubic Hermite spline with per-key in/out tangents (per second)


class LoopMode(enum.IntEnum):
    """What a take does before ``start`` and after ``start + duration``."""

    CLAMP = 0  #: hold the first / last pose
    REPEAT = 1  #: wrap around
    PING_PONG = 2  #: play forward, then backward


def _all_finite(array: np.ndarray) -> bool:
    """Whether every number is finite: one test and one reduction, the position of a bad one found only on failure."""
    return bool(np.isfinite(array).all())


CHANNELS = ("translation", "rotation", "scale")
CHANNEL_WIDTH = {"translation": 3, "rotation": 4, "scale": 3}


@dataclass(eq=False)
class Channel:
    """The keys of one property of one bone: ``times`` (K,) strictly increasing, ``values`` (K, C).

    For ``CUBICSPLINE`` ``in_tangents`` and ``out_tangents`` (K, C) are required (glTF's a_k and b_k, in value units
    per second). Rotation keys of non-cubic channels are normalised on construction.
    """

    times: np.ndarray
    values: np.ndarray
    interpolation: Interpolation = Interpolation.LINEAR
    in_tangents: np.ndarray | None = None
    out_tangents: np.ndarray | None = None

    def validate(self, width: int, where: str, is_rotation: bool = False) -> None:
        if self._is_valid(width, is_rotation):
            return
        if type(self.interpolation) is not Interpolation:
            self.interpolation = Interpolation(self.interpolation)
        times = np.asarray(self.times, dtype=np.float64)
        if times.ndim != 1 or len(times) == 0:
            raise DragonflyValidationError(f"{where}: times must be a non-empty 1-D array, got shape {times.shape}")
        if not _all_finite(times):
            bad = np.flatnonzero(~np.isfinite(times))
            raise DragonflyValidationError(f"{where}: key #{bad[0]} has a non-finite time {times[bad[0]]}")
        if len(times) > 1 and not (times[1:] > times[:-1]).all():
            steps = np.flatnonzero(np.diff(times) <= 0)
            k = steps[0] + 1
            raise DragonflyValidationError(
                f"{where}: key times must be strictly increasing; key #{k} at t={times[k]:.6g}s follows "
                f"t={times[k - 1]:.6g}s")
        values = self._checked(self.values, width, len(times), where, "values")
        if self.interpolation == Interpolation.CUBICSPLINE:
            if self.in_tangents is None or self.out_tangents is None:
                raise DragonflyValidationError(f"{where}: CUBICSPLINE needs in_tangents and out_tangents")
            self.in_tangents = self._checked(self.in_tangents, width, len(times), where, "in_tangents")
            self.out_tangents = self._checked(self.out_tangents, width, len(times), where, "out_tangents")
        else:
            self.in_tangents = None
            self.out_tangents = None
            if is_rotation:
                norms = np.sqrt(np.add.reduce(values * values, axis=-1))  # np.linalg.norm's arithmetic
                zero = np.flatnonzero(norms < 1e-12)
                if len(zero):
                    raise DragonflyValidationError(
                        f"{where}: rotation key at t={times[zero[0]]:.6g}s is a zero quaternion")
                # keys that are unit already keep their numbers (and their array: a channel shared by two tracks,
                # or read-only decoded keys, stay as they are); renormalising them would only move last bits
                if np.max(np.abs(norms - 1.0)) > 1e-15:
                    values = quat_normalize(values)
        self.times = times
        self.values = values
        self._mark_valid(width, is_rotation)

    def _mark_valid(self, width: int, is_rotation: bool) -> None:
        """Remember that these very arrays passed :meth:`validate` (a second validation of them, a track built of
        an already checked channel, returns at once; any field set anew is checked again)."""
        self.__dict__["_valid"] = (width, is_rotation, self.interpolation, self.times, self.values, self.in_tangents,
                                   self.out_tangents)

    def _is_valid(self, width: int, is_rotation: bool) -> bool:
        valid = self.__dict__.get("_valid")
        return valid is not None and valid[0] == width and valid[1] == is_rotation and \
            valid[2] is self.interpolation and valid[3] is self.times and valid[4] is self.values and \
            valid[5] is self.in_tangents and valid[6] is self.out_tangents

    @staticmethod
    def _checked(array, width: int, count: int, where: str, label: str) -> np.ndarray:
        array = np.asarray(array, dtype=np.float64)
        if array.shape != (count, width):
            raise DragonflyValidationError(f"{where}: {label} expected ({count}, {width}), got {array.shape}")
        if not _all_finite(array):
            bad = np.flatnonzero(~np.isfinite(array).all(axis=-1))
            raise DragonflyValidationError(f"{where}: {label} of key #{bad[0]} is not finite")
        return array

    @property
    def key_count(self) -> int:
        return len(self.times)


def validate_channels(items) -> None:
    """:meth:`Channel.validate` of many channels at once: ``items`` are ``(channel, width, where, is_rotation)``.

    The same rules and the same result as validating each channel (rotation keys of non-cubic channels normalised
    unless already unit), in a few numpy passes over all keys instead of a dozen calls per channel; key times
    shared by several channels (one array) are checked once. When anything fails, the channels are validated one
    by one, so the error is the one :meth:`Channel.validate` gives for the first bad channel.
    """
    pending = []
    cubic_mode = Interpolation.CUBICSPLINE
    for channel, width, where, is_rotation in items:
        if channel._is_valid(width, is_rotation):
            continue
        if type(channel.interpolation) is not Interpolation:
            channel.interpolation = Interpolation(channel.interpolation)
        times, values = channel.times, channel.values
        if type(times) is not np.ndarray or times.dtype != np.float64:
            times = np.asarray(times, dtype=np.float64)
        if type(values) is not np.ndarray or values.dtype != np.float64:
            values = np.asarray(values, dtype=np.float64)
        shape = (len(times), width) if times.ndim == 1 else None
        if shape is None or not shape[0] or values.shape != shape:
            return _validate_each(items)
        cubic = channel.interpolation is cubic_mode
        if cubic:
            if channel.in_tangents is None or channel.out_tangents is None:
                return _validate_each(items)
            arrays = [values, np.asarray(channel.in_tangents, dtype=np.float64),
                      np.asarray(channel.out_tangents, dtype=np.float64)]
            if arrays[1].shape != shape or arrays[2].shape != shape:
                return _validate_each(items)
        else:
            arrays = [values]
        pending.append((channel, width, is_rotation, is_rotation and not cubic, times, arrays))
    if not pending:
        return
    unique = {id(p[4]): p[4] for p in pending}
    times = list(unique.values())
    flat = np.concatenate(times) if len(times) > 1 else times[0]
    increasing = flat[1:] > flat[:-1]
    increasing[np.cumsum([len(t) for t in times])[:-1] - 1] = True  # one channel's last key, the next one's first
    by_width: dict[int, list] = {}
    for p in pending:
        by_width.setdefault(p[1], []).extend(p[5])
    if not (_all_finite(flat) and increasing.all() and all(_all_finite(np.concatenate(arrays)) for arrays in
                                                            by_width.values())):
        return _validate_each(items)
    rotations = [p for p in pending if p[3]]
    normalised = {}
    if rotations:
        keys = np.concatenate([p[5][0] for p in rotations])
        norms = np.sqrt(np.add.reduce(keys * keys, axis=-1))
        if (norms < 1e-12).any():
            return _validate_each(items)
        off = np.abs(norms - 1.0) > 1e-15
        if off.any():
            counts = [len(p[4]) for p in rotations]
            starts = np.cumsum([0] + counts[:-1])
            unit = keys / norms[:, None]  # quat_normalize's arithmetic (no zero keys here)
            for p, start, count, any_off in zip(rotations, starts.tolist(), counts,
                                                np.logical_or.reduceat(off, starts).tolist()):
                if any_off:
                    normalised[id(p[0])] = unit[start:start + count]
    for channel, width, is_rotation, _, times, arrays in pending:
        channel.times = times
        channel.values = normalised.get(id(channel), arrays[0])
        if len(arrays) == 3:
            channel.in_tangents, channel.out_tangents = arrays[1], arrays[2]
        else:
            channel.in_tangents = channel.out_tangents = None
        channel._mark_valid(width, is_rotation)
    return None


def _validate_each(items) -> None:
    for channel, width, where, is_rotation in items:
        channel.validate(width, where, is_rotation=is_rotation)


@dataclass(eq=False)
class Track:
    """The animation of one bone (by name) in one take: optional translation, rotation and scale channels."""

    bone: str
    translation: Channel | None = None
    rotation: Channel | None = None
    scale: Channel | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.bone, str) or not self.bone:
            raise DragonflyValidationError(f"track bone must be a non-empty name, got {self.bone!r}")
        for name in CHANNELS:
            channel = getattr(self, name)
            if channel is not None:
                if not isinstance(channel, Channel):
                    raise DragonflyValidationError(f"track {self.bone!r}: {name} must be a Channel")
                channel.validate(CHANNEL_WIDTH[name], f"bone {self.bone!r} {name}", is_rotation=name == "rotation")

    def channels(self):
        """``(name, channel)`` pairs of the channels present."""
        return [(name, getattr(self, name)) for name in CHANNELS if getattr(self, name) is not None]

    @property
    def key_count(self) -> int:
        return sum(c.key_count for _, c in self.channels())

    def time_range(self) -> tuple[float, float] | None:
        channels = [c for _, c in self.channels()]
        if not channels:
            return None
        return min(float(c.times[0]) for c in channels), max(float(c.times[-1]) for c in channels)


@dataclass(eq=False)
class Take:
    """A named clip: tracks (one per animated bone), ``start`` (s), ``duration`` (s), ``loop`` mode.

    ``duration`` defaults to the last key time minus ``start``. ``metadata`` holds free-form notes
    (for example ``{"baked": True}`` when the bridge had to bake curves the core cannot represent). ``layers``
    (a :class:`~dragonfly_addon.core.layers.TakeLayers`, or None) are the editor's layers of the take: the tracks
    are what plays, layers included; samplers never look at them.
    """

    name: str
    tracks: list[Track] = field(default_factory=list)
    start: float = 0.0
    duration: float | None = None
    loop: LoopMode = LoopMode.CLAMP
    metadata: dict = field(default_factory=dict)
    layers: object | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise DragonflyValidationError(f"take name must be a non-empty string, got {self.name!r}")
        self.tracks = list(self.tracks)
        seen = set()
        for track in self.tracks:
            if not isinstance(track, Track):
                raise DragonflyValidationError(f"take {self.name!r}: tracks must be Track objects, got {track!r}")
            if track.bone in seen:
                raise DragonflyValidationError(f"take {self.name!r}: bone {track.bone!r} has two tracks")
            seen.add(track.bone)
        self.loop = LoopMode(self.loop)
        self.start = float(self.start)
        if not np.isfinite(self.start):
            raise DragonflyValidationError(f"take {self.name!r}: start {self.start} is not finite")
        if self.duration is None:
            ends = [r[1] for r in (t.time_range() for t in self.tracks) if r is not None]
            self.duration = max(0.0, max(ends, default=self.start) - self.start)
        self.duration = float(self.duration)
        if not np.isfinite(self.duration) or self.duration < 0:
            raise DragonflyValidationError(f"take {self.name!r}: duration {self.duration} must be finite and >= 0")
        self._compiled = None

    @property
    def end(self) -> float:
        return self.start + self.duration

    @property
    def key_count(self) -> int:
        return sum(t.key_count for t in self.tracks)

    def track(self, bone: str) -> Track | None:
        for track in self.tracks:
            if track.bone == bone:
                return track
        return None

    def local_time(self, times) -> np.ndarray:
        """Map clock times (s) into ``[start, start + duration]`` by the loop mode.

        Times inside the clip come back unchanged (bit for bit, so a key time still hits its key).
        """
        times = np.asarray(times, dtype=np.float64)
        u = times - self.start
        d = self.duration
        if d <= 0:
            u = np.zeros_like(u)
        elif self.loop == LoopMode.CLAMP:
            u = np.clip(u, 0.0, d)
        elif self.loop == LoopMode.REPEAT:
            u = np.mod(u, d)
        else:
            m = np.mod(u, 2.0 * d)
            u = np.where(m <= d, m, 2.0 * d - m)
        inside = (times >= self.start) & (times <= self.start + d)
        return np.where(inside, times, self.start + u)
