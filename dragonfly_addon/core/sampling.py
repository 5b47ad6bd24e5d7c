"""Sampling: a take at one or many times -> local bone poses.

A take is compiled once per skeleton (:class:`CompiledTake`, cached on the take): every bone gets a translation,
a rotation and a scale track (missing ones become a single key holding the rest value), and the keys of all tracks
are packed into flat arrays with per-key precomputed interval data (reciprocal length, aligned next rotation and
slerp angle). Tracks that share the same key times (the usual case for baked or exported animation) share one
key search: a single ``searchsorted`` finds the keys of every bone at every requested time, and a forward-playback
cache of the last key indices skips even that when time moves by less than a key interval. So one character costs
a few dozen numpy calls and a crowd costs one vectorised call.

Keys are chosen by exact comparison with each time base's own key times, and a time within ``KEY_SNAP_ULPS`` ulps
of a key *is* that key (STEP and NEAREST play it, LINEAR gives its value): a clip end ``start + duration`` that
misses the last key by a rounding step plays the last key, whichever other channels share the take.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from . import kernels
from .animation import CHANNELS, Interpolation, LoopMode, Take
from .errors import DragonflyValidationError
from .parallel import thread_count
from .skeleton import Skeleton
from .transforms import quat_normalize

#: the float32 crowd path's floor for slerp angles (sin(a x) / sin(x) is a to float32 precision below it)
_TINY_ANGLE_32 = 1e-12
#: a time within this many ulps (of the key's magnitude) of a key time is that key time (STEP, NEAREST, LINEAR alike)
KEY_SNAP_ULPS = 4
#: slerp angle used for intervals whose two keys are the same rotation: sin(a * tiny) / sin(tiny) == a exactly
_TINY_ANGLE = 1e-150
#: from this many times on, the numba sampler spreads them over threads
KERNEL_THREAD_MIN_TIMES = 64


@dataclass
class LocalPose:
    """Local (parent-relative) bone transforms: translations (..., J, 3), rotations (..., J, 4), scales (..., J, 3)."""

    translations: np.ndarray
    rotations: np.ndarray
    scales: np.ndarray

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return self.translations.shape[:-2]

    def __getitem__(self, index) -> LocalPose:
        return LocalPose(self.translations[index], self.rotations[index], self.scales[index])

    def copy(self) -> LocalPose:
        return LocalPose(self.translations.copy(), self.rotations.copy(), self.scales.copy())

    @classmethod
    def rest(cls, skeleton: Skeleton, batch_shape: tuple[int, ...] = ()) -> LocalPose:
        """The rest pose, broadcast to ``batch_shape``."""
        def tile(a):
            return np.broadcast_to(a, batch_shape + a.shape).copy()
        return cls(tile(skeleton.rest_translations), tile(skeleton.rest_rotations), tile(skeleton.rest_scales))


#: the attributes of a key table :meth:`_KeyTable._build_groups` sets (on first use)
_GROUPED = frozenset({"constant", "constant_slice", "constant_values", "groups", "flat", "whole", "flat_rot",
                      "flat_lerp"})


class _KeyTable:
    """All tracks of a compiled take, in slot order: rotations of bones 0..J-1, then translations, then scales.

    Keys live in one flat array; ``first``/``last`` index each track's run. Tracks with identical key times share
    a *time base*; searches run per base, and ``first[track] + local index`` gives the global key.
    """

    def __init__(self, channels: list, rest_values: np.ndarray, base_keys: list | None = None):
        slots = len(channels)
        bases: dict[bytes, int] = {}
        base_times: list[np.ndarray] = []
        rest_key = np.zeros(1).tobytes()  # a missing channel: one key at time 0 holding the rest value
        base_of, counts, modes = [], [], []
        known: dict[int, int] = {}  # id of a times array -> its base (channels often share one array)
        held = []  # the arrays ``known`` names, kept alive so that no id is reused while it is in use
        for channel in channels:
            if channel is None:
                times, mode = None, Interpolation.STEP
                base = known.get(0)
            else:
                times, mode = channel.times, Interpolation(channel.interpolation)
                base = known.get(id(times))
            if base is None or base_keys is not None:
                key = rest_key if times is None else times.tobytes() if base_keys is None else base_keys[len(base_of)]
                base = bases.get(key)
                if base is None:
                    base = bases[key] = len(base_times)
                    base_times.append(np.zeros(1) if times is None else times)
                known[0 if times is None else id(times)] = base
                held.append(times)
            base_of.append(base)
            counts.append(1 if times is None else len(times))
            modes.append(int(mode))
        self.base_of = np.array(base_of, dtype=np.intp)
        modes = np.array(modes, dtype=np.int64)
        counts = np.array(counts, dtype=np.intp)
        self.first = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.intp)
        self.last = self.first + counts - 1
        # (keys, 4): each slot's keys padded with zeros to 4 components, one slot after another
        self.values = np.zeros((int(counts.sum()), 4))
        cubic = modes == Interpolation.CUBICSPLINE
        if cubic.any():
            in_tan, out_tan = np.zeros_like(self.values), np.zeros_like(self.values)
        for slot, (channel, first) in enumerate(zip(channels, self.first.tolist())):
            if channel is None:
                continue
            end = first + len(channel.times)
            width = channel.values.shape[1]
            self.values[first:end, :width] = channel.values
            if cubic[slot]:
                in_tan[first:end, :width] = channel.in_tangents
                out_tan[first:end, :width] = channel.out_tangents
        missing = np.array([channel is None for channel in channels], dtype=bool)
        self.values[self.first[missing]] = rest_values[missing]
        self.modes = modes
        key_count = len(self.values)
        track_of_key = np.repeat(np.arange(slots), counts)
        self.next_key = np.minimum(np.arange(key_count) + 1, self.last[track_of_key])
        self.delta = self.values[self.next_key] - self.values  # lerp: v0 + alpha * delta

        # Time bases: one sorted run per base, separated by offsets larger than any time difference.
        self.base_count = len(base_times)
        base_counts = np.array([len(t) for t in base_times], dtype=np.intp)
        self.base_first = np.concatenate([[0], np.cumsum(base_counts)[:-1]]).astype(np.intp)
        self.base_last = self.base_first + base_counts - 1
        self.base_key_times = np.concatenate(base_times)
        self.base_t_first = self.base_key_times[self.base_first]
        self.base_t_last = self.base_key_times[self.base_last]
        span = max(float(np.max(np.abs(self.base_key_times))), 1.0)
        self.base_offsets = np.arange(self.base_count, dtype=np.float64) * (4.0 * span + 4.0)
        self.base_keyed = self.base_key_times + np.repeat(self.base_offsets, base_counts)
        base_of_key = np.repeat(np.arange(self.base_count), base_counts)
        nxt = np.minimum(np.arange(len(self.base_key_times)) + 1, self.base_last[base_of_key])
        interval = self.base_key_times[nxt] - self.base_key_times
        self.base_inv_dt = np.where(interval > 0, 1.0 / np.where(interval > 0, interval, 1.0), 0.0)
        self.base_dt = interval
        self.base_next = nxt
        # upper end of each key's interval (the next key's time; the last key's is +inf)
        self.base_t_hi = np.where(nxt > np.arange(len(nxt)), self.base_key_times[nxt], np.inf)
        # snap windows: a time within KEY_SNAP_ULPS ulps of a key is that key; per key interval, times at or below
        # ``base_snap_lo`` are its own key, times at or above ``base_snap_hi`` the next key
        window = KEY_SNAP_ULPS * np.spacing(np.abs(self.base_key_times))
        self.base_snap_lo = self.base_key_times + window
        self.base_snap_hi = np.where(nxt > np.arange(len(nxt)), self.base_key_times[nxt] - window[nxt], np.inf)
        self.local_first = self.first - self.base_first[self.base_of]  # global key = local_first + base key

        # Rotation slots are the first ``rotation_slots``: precompute per key the aligned next key and the angle.
        self.rotation_slots = slots // 3
        rot_keys = slice(0, int(self.first[self.rotation_slots]) if self.rotation_slots < slots else key_count)
        q0 = self.values[rot_keys]
        q1 = self.values[self.next_key[rot_keys]]
        dot = np.einsum("ki,ki->k", q0, q1)
        sign = np.where(dot < 0, -1.0, 1.0)
        self.rot_next = q1 * sign[:, None]
        theta = np.arccos(np.minimum(np.abs(dot), 1.0))
        theta = np.where(theta > 0, theta, _TINY_ANGLE)
        self.rot_theta = theta
        self.rot_inv_sin = 1.0 / np.sin(theta)
        self.step = np.flatnonzero(modes == Interpolation.STEP)
        self.step = self.step[counts[self.step] > 1]  # single keys need no special case
        self.nearest = np.flatnonzero(modes == Interpolation.NEAREST)
        self.cubic = np.flatnonzero(modes == Interpolation.CUBICSPLINE)
        if len(self.cubic):
            self.in_tangents, self.out_tangents = in_tan, out_tan
        self._slots = slots
        self._groups_lock = threading.Lock()  # the frame-major groups are built on first use (see __getattr__)
        self._cache_lock = threading.Lock()
        self._cache: dict[int, np.ndarray] = {}
        self._bases_cache: dict[int, np.ndarray] = {}

    def __getattr__(self, name: str):
        """The attributes :meth:`_build_groups` sets, built on first use: the numpy sampler reads them, the numba
        kernels never do (their tables are :func:`~._kernels_numba.table_arrays`), so a table sampled by the
        kernels never holds the groups' frame-major copies."""
        if name in _GROUPED and "_groups_lock" in self.__dict__:
            with self._groups_lock:
                if "groups" not in self.__dict__:
                    self._build_groups(self._slots)
            return self.__dict__[name]
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def _build_groups(self, slots: int) -> None:
        """Frame-major copies for the big time bases: one contiguous row of every slot's values per key.

        Sampling a base then gathers whole rows (one memcpy per time) instead of one small row per slot; slots of
        small bases and CUBICSPLINE slots go through the flat per-slot path.
        """
        cubic = np.zeros(slots, dtype=bool)
        cubic[self.cubic] = True
        # single-key slots (missing channels hold the rest value, static channels) are constants: one broadcast
        constant = (self.first == self.last) & ~cubic
        self.constant = np.flatnonzero(constant)
        self.constant_slice = _as_slice(self.constant)
        self.constant_values = self.values[self.first[self.constant]]
        sizes = np.bincount(self.base_of[~constant], minlength=self.base_count)
        order = np.argsort(-sizes, kind="stable")
        groups = []  # (``self.groups`` is set last: another thread waits for it in __getattr__)
        grouped = constant.copy()
        for base in order[:8]:
            members = np.flatnonzero((self.base_of == base) & ~cubic & ~constant)
            if len(members) < max(4, slots // 16):
                break
            grouped[members] = True
            rot = members[members < self.rotation_slots]
            lerp = members[members >= self.rotation_slots]
            count = int(self.base_last[base] - self.base_first[base] + 1)
            local = np.arange(count)
            rot_keys = self.first[rot][None, :] + local[:, None]  # (K, R) global keys
            lerp_keys = self.first[lerp][None, :] + local[:, None]
            group = {
                "base": int(base), "base_first": int(self.base_first[base]), "rot": rot, "lerp": lerp,
                "rot_slice": _as_slice(rot), "lerp_slice": _as_slice(lerp),
                # rotations component-major (K, 4, R): the slerp's per-slot weights then broadcast along long rows
                "rot_values": np.ascontiguousarray(self.values[rot_keys].transpose(0, 2, 1)),
                "rot_next": np.ascontiguousarray(self.rot_next[rot_keys].transpose(0, 2, 1)),
                "rot_theta": np.ascontiguousarray(self.rot_theta[rot_keys]),
                "rot_inv_sin": np.ascontiguousarray(self.rot_inv_sin[rot_keys]),
                "lerp_values": np.ascontiguousarray(self.values[lerp_keys]),
                "lerp_delta": np.ascontiguousarray(self.delta[lerp_keys]),
                "rot_step": np.flatnonzero(np.isin(rot, self.step)), "rot_nearest": np.flatnonzero(np.isin(rot, self.nearest)),
                "lerp_step": np.flatnonzero(np.isin(lerp, self.step)),
                "lerp_nearest": np.flatnonzero(np.isin(lerp, self.nearest)),
            }
            groups.append(group)
        self.flat = np.flatnonzero(~grouped & ~cubic)
        j = self.rotation_slots
        whole = groups[0] if len(groups) == 1 else None
        if (whole is not None and whole["rot_slice"] == slice(0, j) and whole["lerp_slice"] == slice(j, 3 * j)
                and not len(self.flat) and not len(self.cubic) and not len(self.constant)):
            self.whole = whole
        else:
            self.whole = None
        self.flat_rot = self.flat[self.flat < self.rotation_slots]
        self.flat_lerp = self.flat[self.flat >= self.rotation_slots]
        self.groups = groups

    def drop_flat_keys(self) -> bool:
        """Build the frame-major groups and drop the flat per-key arrays when the numpy sampler reads none of them
        (every slot grouped or constant, none CUBICSPLINE): ``values``, ``delta``, ``next_key``, ``rot_next``,
        ``rot_theta``, ``rot_inv_sin``. The numba kernels read exactly those (:func:`~._kernels_numba.table_arrays`),
        so a table that dropped them (``numpy_only``) must not be given to the kernels. Returns whether it did."""
        self.groups  # noqa: B018 (built on first use)
        if len(self.flat) or len(self.cubic) or "_kernel_arrays" in self.__dict__:
            return False
        for name in ("values", "delta", "next_key", "rot_next", "rot_theta", "rot_inv_sin"):
            self.__dict__.pop(name, None)
        self.numpy_only = True
        return True

    def base_keys(self, local_times: np.ndarray, cache_key=None) -> tuple[np.ndarray, np.ndarray]:
        """Clipped (and key-snapped) times (B, U) and the key of each time base starting each time's interval (B, U).

        The key is chosen by exact comparison with the base's real key times: the fast search on the offset axis
        (``time + base offset``) rounds, so its answer is corrected against ``base_key_times`` and a time a hair
        before a key never plays that key on one time base and the previous one on another. Then a time within
        rounding of a key (``|t - key| <= KEY_SNAP_ULPS`` ulps of ``|key|``, e.g. a clamped clip end
        ``start + (last_key - start)`` that misses the last key by one rounding step) is that key: its index, and
        the key's own time, so STEP and NEAREST play that key and LINEAR gives its value exactly. The
        forward-playback cache holds the exact (unsnapped) keys, so cached and searched paths agree.
        """
        t = np.minimum(np.maximum(local_times[:, None], self.base_t_first), self.base_t_last)
        batch = t.shape[0]
        slot = batch if cache_key is None else cache_key
        cached = self._cache.get(slot)
        if cached is not None and cached.shape != t.shape:
            cached = None
        if cached is not None:
            # fast path: every time strictly inside its cached interval and clear of both keys' snap windows
            if ((self.base_snap_lo[cached] < t) & (t < self.base_snap_hi[cached])).all():
                return t, cached
            # forward playback: a time past its interval's end most often lies in the next interval
            keys = cached + (t >= self.base_t_hi[cached])  # (the last key's interval never ends)
            if not ((self.base_key_times[keys] <= t) & (t < self.base_t_hi[keys])).all():
                keys = self._search(t.reshape(-1), self._bases(batch)).reshape(t.shape)
        else:
            keys = self._search(t.reshape(-1), self._bases(batch)).reshape(t.shape)
        with self._cache_lock:
            if len(self._cache) > 64:
                self._cache.clear()
            self._cache[slot] = keys
        return self._snap(t, keys)

    def cursor(self, key, batch: int) -> np.ndarray:
        """The compiled path's forward-playback cursor (B, bases) for ``key``: each time's last key per base (-1:
        none yet). Kernels only take a cursor's key after checking it, so threads sharing one stay correct."""
        cursors = self.__dict__.setdefault("_cursors", {})
        cursor = cursors.get(key)
        if cursor is None or cursor.shape[0] != batch:
            cursor = np.full((batch, self.base_count), -1, dtype=np.int64)
            with self._cache_lock:
                if len(cursors) > 64:
                    cursors.clear()
                cursors[key] = cursor
        return cursor

    def _bases(self, batch: int) -> np.ndarray:
        """The time base of each flat (batch, base) entry."""
        bases = self._bases_cache.get(batch)
        if bases is None:
            bases = np.tile(np.arange(self.base_count), batch)
            if len(self._bases_cache) > 16:
                self._bases_cache.clear()
            self._bases_cache[batch] = bases
        return bases

    def _search(self, t: np.ndarray, base: np.ndarray) -> np.ndarray:
        """The last key of ``base`` whose time is <= ``t`` (flat arrays; ``t`` already clipped to the base)."""
        keys = np.searchsorted(self.base_keyed, t + self.base_offsets[base], side="right") - 1
        first, last = self.base_first[base], self.base_last[base]
        keys = np.minimum(np.maximum(keys, first), last)
        # the offset axis rounds: step to the exact key (a rounding error moves the answer by a key at most,
        # but dense keys could be several, so loop until no time is on the wrong side)
        while True:
            low = (self.base_key_times[keys] > t) & (keys > first)
            high = t >= self.base_t_hi[keys]
            if not (low.any() or high.any()):
                return keys
            keys = keys - low + high

    def _snap(self, t: np.ndarray, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Times within rounding of a key become that key (see :meth:`base_keys`); returns ``(t, keys)``."""
        up = t >= self.base_snap_hi[keys]  # within the next key's window: that key
        down = t <= self.base_snap_lo[keys]
        if up.any():
            keys = np.where(up, self.base_next[keys], keys)
            down |= up
        if down.any():
            t = np.where(down, self.base_key_times[keys], t)
        return t, keys

    def evaluate(self, local_times: np.ndarray, cache_key=None) -> np.ndarray:
        """Values (B, slots, 4) at the flat local times (B,); ``cache_key`` names the forward-playback slot."""
        compiled = kernels.kernels()
        if compiled is not None:
            out = np.empty((len(local_times), len(self.first), 4))
            threads = thread_count() if len(local_times) >= KERNEL_THREAD_MIN_TIMES else 1
            compiled.run(compiled.sample_serial, compiled.sample_parallel, threads,
                         np.ascontiguousarray(local_times, dtype=np.float64),
                         self.cursor(len(local_times) if cache_key is None else cache_key, len(local_times)),
                         *compiled.table_arrays(self), out)
            return out
        t, base_key = self.base_keys(local_times, cache_key)
        base_alpha = (t - self.base_key_times[base_key]) * self.base_inv_dt[base_key]  # (B, U)
        batch = base_key.shape[0]
        out = np.empty((batch, len(self.first), 4))
        if len(self.constant):
            out[:, self.constant if self.constant_slice is None else self.constant_slice] = self.constant_values
        for group in self.groups:
            self._evaluate_group(group, base_key, base_alpha, out)
        if len(self.flat) or len(self.cubic):
            keys = base_key[:, self.base_of] + self.local_first  # (B, slots) global keys
            alpha = base_alpha[:, self.base_of]
            if len(self.step) or len(self.nearest):
                alpha[:, self.step] = 0.0
                alpha[:, self.nearest] = alpha[:, self.nearest] >= 0.5
            if len(self.flat_lerp):
                k = keys[:, self.flat_lerp]
                out[:, self.flat_lerp] = self.values[k] + self.delta[k] * alpha[:, self.flat_lerp, None]
            if len(self.flat_rot):
                k = keys[:, self.flat_rot]
                out[:, self.flat_rot] = _slerp_keys(self.values[k], self.rot_next[k], self.rot_theta[k],
                                                    self.rot_inv_sin[k], alpha[:, self.flat_rot])
            if len(self.cubic):
                self._cubic(out, keys, alpha)
        return out

    @staticmethod
    def _evaluate_group(group: dict, base_key: np.ndarray, base_alpha: np.ndarray, out: np.ndarray) -> None:
        value, rotation = _KeyTable._group_values(group, base_key, base_alpha)
        if value is not None:
            target = group["lerp_slice"]
            out[:, group["lerp"] if target is None else target] = value
        if rotation is not None:
            target = group["rot_slice"]
            out[:, group["rot"] if target is None else target] = rotation.transpose(0, 2, 1)

    @staticmethod
    def _group_values(group: dict, base_key: np.ndarray, base_alpha: np.ndarray):
        """A group's lerped values (B, L, 4) and slerped rotations, component-major (B, 4, R) (None if absent)."""
        base = group["base"]
        key = base_key[:, base] - group["base_first"]  # (B,) key of this base per time
        alpha = base_alpha[:, base, None]  # (B, 1)
        value = q0 = None
        if len(group["lerp"]):
            a = alpha
            if len(group["lerp_step"]) or len(group["lerp_nearest"]):
                a = np.repeat(alpha, len(group["lerp"]), axis=1)
                a[:, group["lerp_step"]] = 0.0
                a[:, group["lerp_nearest"]] = a[:, group["lerp_nearest"]] >= 0.5
            value = group["lerp_delta"].take(key, axis=0)  # (B, L, 4)
            value *= a[..., None]
            value += group["lerp_values"].take(key, axis=0)
        if len(group["rot"]):
            a = alpha
            if len(group["rot_step"]) or len(group["rot_nearest"]):
                a = np.repeat(alpha, len(group["rot"]), axis=1)
                a[:, group["rot_step"]] = 0.0
                a[:, group["rot_nearest"]] = a[:, group["rot_nearest"]] >= 0.5
            q0 = group["rot_values"].take(key, axis=0)  # (B, 4, R)
            q1 = group["rot_next"].take(key, axis=0)
            theta = group["rot_theta"].take(key, axis=0)  # (B, R)
            inv_sin = group["rot_inv_sin"].take(key, axis=0)
            wa = np.sin((1.0 - a) * theta)
            wa *= inv_sin
            wb = np.sin(a * theta)
            wb *= inv_sin
            q0 *= wa[:, None, :]
            q1 *= wb[:, None, :]
            q0 += q1
            norm = np.einsum("bir,bir->br", q0, q0)
            np.sqrt(norm, out=norm)
            q0 /= norm[:, None, :]
        return value, q0

    def evaluate_components(self, local_times: np.ndarray, cache_key=None):
        """``(translations (3, J, B), rotations (4, J, B), scales (3, J, B))`` component-major, or None.

        Only when one time base animates every channel of every bone (baked or exported animation): then the
        values go straight from the key rows to the layout the crowd's matrix build wants, without ``out``.
        """
        group = self.whole
        if group is None:
            return None
        t, base_key = self.base_keys(local_times, cache_key)
        base_alpha = (t - self.base_key_times[base_key]) * self.base_inv_dt[base_key]
        value, rotation = self._group_values(group, base_key, base_alpha)
        j = self.rotation_slots
        lerped = np.ascontiguousarray(value.transpose(2, 1, 0))  # (4, 2J, B)
        return lerped[:3, :j], np.ascontiguousarray(rotation.transpose(1, 2, 0)), lerped[:3, j:]

    def components32(self, local_times: np.ndarray, order: np.ndarray, cache_key=None):
        """float32 ``(translations (3, J, B), rotations (4, J, B), scales (3, J, B))``, bones in ``order``, or None.

        The crowd's float32 path (see :func:`.pose.sample_palette`): only when one time base animates every channel
        (as :meth:`evaluate_components`). Keys and interpolation weights come from float64 times (the same key
        search and forward cache as the float64 path); the values, slerp and normalisation are float32.
        """
        return self.component_planes(local_times, order, np.float32, cache_key)

    def component_planes(self, local_times: np.ndarray, order: np.ndarray, dtype, cache_key=None):
        """:meth:`evaluate_components` as planes gathered straight from keys-last tables, bones in ``order``.

        float64 performs exactly the operations of :meth:`_group_values` (so the same bits) without its
        transposes; float32 is :meth:`components32`. None unless one time base animates every channel.
        """
        group = self.whole
        if group is None:
            return None
        tables = self._plane_tables(group, order, np.dtype(dtype))
        t, base_key = self.base_keys(local_times, cache_key)
        alpha = (t - self.base_key_times[base_key]) * self.base_inv_dt[base_key]  # (B, 1)
        if tables["dtype"] == np.float32:
            alpha = alpha.astype(np.float32)
        key = base_key[:, group["base"]] - group["base_first"]
        a_lerp = a_rot = alpha[:, 0]  # (B,): broadcasts along the planes' last axis
        if tables["modes"] is not None:
            a_lerp, a_rot = _mode_alpha(a_rot, tables["modes"])
        values = tables["lerp_delta"].take(key, axis=2)  # (6, J, B): translations x y z, scales x y z
        values *= a_lerp
        values += tables["lerp_values"].take(key, axis=2)
        q0 = tables["rot_values"].take(key, axis=2)  # (4, J, B)
        q1 = tables["rot_next"].take(key, axis=2)
        theta = tables["rot_theta"].take(key, axis=1)  # (J, B)
        inv_sin = tables["rot_inv_sin"].take(key, axis=1)
        wa = np.multiply(np.subtract(tables["one"], a_rot), theta)
        np.sin(wa, out=wa)
        wa *= inv_sin
        wb = np.multiply(a_rot, theta, out=theta)
        np.sin(wb, out=wb)
        wb *= inv_sin
        q0 *= wa
        q1 *= wb
        q0 += q1
        norm = np.einsum("cjb,cjb->jb", q0, q0)
        np.sqrt(norm, out=norm)
        q0 /= norm
        return values[:3], q0, values[3:]

    def _plane_tables(self, group: dict, order: np.ndarray, dtype: np.dtype) -> dict:
        """Key tables of the whole-take group, (C, J, K) (keys last: a gather yields planes), bones in ``order``,
        in ``dtype`` (cached)."""
        cache = group.setdefault("planes", {})
        tag = (order.tobytes(), dtype.str)
        tables = cache.get(tag)
        if tables is not None:
            return tables
        j = self.rotation_slots
        single = dtype == np.float32

        def lerp_table(array: np.ndarray) -> np.ndarray:  # (K, 2J, 4) -> (6, J, K)
            both = np.concatenate([array[:, :j, :3], array[:, j:, :3]], axis=2)  # (K, J, 6)
            return np.ascontiguousarray(both[:, order].transpose(2, 1, 0), dtype=dtype)

        modes = np.zeros(3 * j, dtype=np.int8)  # slots: rotations, translations, scales (group member order)
        modes[group["rot"][group["rot_step"]]] = 1
        modes[group["rot"][group["rot_nearest"]]] = 2
        modes[group["lerp"][group["lerp_step"]]] = 1
        modes[group["lerp"][group["lerp_nearest"]]] = 2
        per_bone = modes.reshape(3, j)[:, order]
        theta = np.ascontiguousarray(group["rot_theta"][:, order])
        inv_sin = np.ascontiguousarray(group["rot_inv_sin"][:, order])
        if single:  # equal keys' slerp angle (1e-150) underflows float32: any angle this small gives those weights
            theta = np.maximum(theta, _TINY_ANGLE_32)
            inv_sin = 1.0 / np.sin(theta)
        tables = {
            "dtype": dtype, "one": dtype.type(1.0),
            "lerp_values": lerp_table(group["lerp_values"]), "lerp_delta": lerp_table(group["lerp_delta"]),
            "rot_values": np.ascontiguousarray(group["rot_values"][:, :, order].transpose(1, 2, 0), dtype=dtype),
            "rot_next": np.ascontiguousarray(group["rot_next"][:, :, order].transpose(1, 2, 0), dtype=dtype),
            "rot_theta": np.ascontiguousarray(theta.T, dtype=dtype),
            "rot_inv_sin": np.ascontiguousarray(inv_sin.T, dtype=dtype),
            "modes": per_bone if per_bone.any() else None,
        }
        cache[tag] = tables
        return tables

    def _cubic(self, out: np.ndarray, keys: np.ndarray, alpha: np.ndarray) -> None:
        """glTF's cubic Hermite spline for the CUBICSPLINE slots (rotations normalised)."""
        c = self.cubic
        g = keys[:, c]
        n = self.next_key[g]
        s = alpha[:, c, None]
        s2, s3 = s * s, s * s * s
        base_key = g - self.local_first[c]
        d = self.base_dt[base_key][..., None]
        hermite = ((2 * s3 - 3 * s2 + 1) * self.values[g] + (s3 - 2 * s2 + s) * d * self.out_tangents[g]
                   + (-2 * s3 + 3 * s2) * self.values[n] + (s3 - s2) * d * self.in_tangents[n])
        rotation = c < self.rotation_slots
        if rotation.any():
            hermite[:, rotation] = quat_normalize(hermite[:, rotation])
        out[:, c] = hermite


def _mode_alpha(alpha: np.ndarray, modes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-slot weights for the lerp (6, J, B) and slerp (J, B) planes of a group with STEP (1) and NEAREST (2)
    slots; ``modes`` is (3, J): rotations, translations, scales per bone; ``alpha`` is (B,)."""
    nearest = (alpha >= 0.5).astype(alpha.dtype)
    mode = modes[:, :, None]
    a = np.where(mode == 1, alpha.dtype.type(0.0), np.where(mode == 2, nearest, alpha))  # (3, J, B)
    return np.repeat(a[1:], 3, axis=0), a[0]


def _as_slice(indices: np.ndarray) -> slice | None:
    """``indices`` as a slice when they are a contiguous run (basic indexing avoids a gather)."""
    if len(indices) and np.array_equal(indices, np.arange(indices[0], indices[0] + len(indices))):
        return slice(int(indices[0]), int(indices[0]) + len(indices))
    return None


def _slerp_keys(q0: np.ndarray, q1: np.ndarray, theta: np.ndarray, inv_sin: np.ndarray, alpha: np.ndarray):
    """Slerp from q0 to the hemisphere-aligned q1 (..., 4) with precomputed angle and 1/sin(angle), normalised."""
    wa = np.sin((1.0 - alpha) * theta)
    wa *= inv_sin
    wb = np.sin(alpha * theta)
    wb *= inv_sin
    q0 *= wa[..., None]
    q1 *= wb[..., None]
    q0 += q1
    q0 /= np.sqrt(np.einsum("...i,...i->...", q0, q0))[..., None]
    return q0


class SlotChannel(NamedTuple):
    """One slot's keys for :meth:`CompiledTake.from_slots` (the fields of a :class:`~.animation.Channel`)."""

    times: np.ndarray
    values: np.ndarray
    interpolation: Interpolation
    in_tangents: np.ndarray | None = None
    out_tangents: np.ndarray | None = None


class CompiledTake:
    """A take bound to a skeleton: bone names resolved, channels packed (see the module docstring)."""

    def __init__(self, take: Take, skeleton: Skeleton):
        index = {name: i for i, name in enumerate(skeleton.names)}
        j = skeleton.bone_count
        by_kind: dict[str, list] = {kind: [None] * j for kind in CHANNELS}
        for track in take.tracks:
            if track.bone not in index:
                raise DragonflyValidationError(f"take {take.name!r}: track for unknown bone {track.bone!r}")
            for kind in CHANNELS:
                by_kind[kind][index[track.bone]] = getattr(track, kind)
        self._setup(take, skeleton, by_kind["rotation"] + by_kind["translation"] + by_kind["scale"])

    @classmethod
    def from_slots(cls, take: Take, skeleton: Skeleton, channels: list,
                   base_keys: list | None = None) -> CompiledTake:
        """A compiled take of already-checked channels in slot order (rotations of bones 0..J-1, then translations,
        then scales; None: the rest value), without ``take``'s tracks: ``take`` gives only the clock (name, start,
        duration, loop). A channel is anything with ``times``, ``values``, ``interpolation``, ``in_tangents`` and
        ``out_tangents`` (:class:`SlotChannel`); the tables are exactly those of a take holding those channels.
        ``base_keys`` (one hashable per slot, None for a missing one) say which slots share a time base, in place of
        their key times' bytes: a window of a longer take's keys shares a base where the whole take does.
        """
        compiled = object.__new__(cls)
        compiled._setup(take, skeleton, channels, base_keys)
        return compiled

    def _setup(self, take: Take, skeleton: Skeleton, channels: list, base_keys: list | None = None) -> None:
        self.skeleton = skeleton
        self.take = take
        j = skeleton.bone_count
        rest = np.zeros((3 * j, 4))
        rest[:j] = skeleton.rest_rotations
        rest[j:2 * j, :3] = skeleton.rest_translations
        rest[2 * j:, :3] = skeleton.rest_scales
        self.table = _KeyTable(channels, rest, base_keys) if j else None
        self._start = take.start
        self._duration = take.duration
        self._loop = take.loop

    def local_times(self, times: np.ndarray) -> np.ndarray:
        """Clock times (flat) -> times on the take's clock (the take's loop mode)."""
        if times.shape == (1,):  # one character: plain float arithmetic is much cheaper than numpy calls
            return np.array([self._local_time_scalar(float(times[0]))])
        return self.take.local_time(times)

    def _local_time_scalar(self, t: float) -> float:
        u = t - self._start
        d = self._duration
        if d <= 0 or not math.isfinite(u):
            return float(self.take.local_time(t))
        if self._start <= t <= self._start + d:
            return t
        if self._loop == LoopMode.CLAMP:
            u = min(max(u, 0.0), d)
        elif self._loop == LoopMode.REPEAT:
            u = u % d  # Python's float modulo is numpy's np.mod
        else:
            m = u % (2.0 * d)
            u = m if m <= d else 2.0 * d - m
        return self._start + u

    def sample_components(self, local_times: np.ndarray, cache_key=None):
        """Component-major ``(translations (3, J, B), rotations (4, J, B), scales (3, J, B))`` at flat times on
        the take's clock, when every channel shares one time base; otherwise None (use :meth:`sample_local`)."""
        if self.table is None:
            return None
        return self.table.evaluate_components(local_times, cache_key)

    def sample_local(self, local_times: np.ndarray, cache_key=None) -> LocalPose:
        """Pose (B, J, C) at flat times already on the take's clock (see :meth:`local_times`)."""
        j = self.skeleton.bone_count
        if self.table is None:
            return LocalPose.rest(self.skeleton, local_times.shape)
        values = self.table.evaluate(local_times, cache_key).reshape(local_times.shape + (3, j, 4))
        return LocalPose(values[..., 1, :, :3], values[..., 0, :, :], values[..., 2, :, :3])

    def sample(self, times, out: LocalPose | None = None) -> LocalPose:
        """Local pose at ``times`` (scalar or any shape) -> arrays (..., J, C); ``out`` (flat batch) is filled."""
        times = np.asarray(times, dtype=np.float64)
        batch = times.shape
        flat = self.local_times(times.reshape(-1))
        skeleton = self.skeleton
        j = skeleton.bone_count
        if self.table is None:
            pose = LocalPose.rest(skeleton, batch)
        else:
            values = self.table.evaluate(flat).reshape(batch + (3, j, 4))
            pose = LocalPose(values[..., 1, :, :3], values[..., 0, :, :], values[..., 2, :, :3])
        if out is not None:
            shape = out.translations.shape
            out.translations[...] = pose.translations.reshape(shape)
            out.rotations[...] = pose.rotations.reshape(out.rotations.shape)
            out.scales[...] = pose.scales.reshape(out.scales.shape)
            return out
        return pose


def compile_take(take: Take, skeleton: Skeleton) -> CompiledTake:
    """The packed form of ``take`` for ``skeleton``, cached on the take."""
    cached = getattr(take, "_compiled", None)
    if cached is not None and cached.skeleton is skeleton:
        return cached
    build = getattr(take, "compile_for", None)  # a compressed take brings its own sampler (compressed_sampling)
    compiled = CompiledTake(take, skeleton) if build is None else build(skeleton)
    take._compiled = compiled
    return compiled


def sample(take: Take, skeleton: Skeleton, times) -> LocalPose:
    """Local pose of ``skeleton`` playing ``take`` at ``times`` (scalar or any shape (...)) -> arrays (..., J, C).

    Bones without a track hold their rest transform; times outside the clip follow the take's loop mode; a time
    within ``KEY_SNAP_ULPS`` ulps of a key time is that key (see the module docstring).
    """
    return compile_take(take, skeleton).sample(times)
