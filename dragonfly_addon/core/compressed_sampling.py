"""Playing a compressed take without decoding it whole: :class:`CompressedTake` and its sampler.

A :class:`CompressedTake` holds only its :class:`~.compressed.EncodedTake` (the streams as stored); its ``tracks``
are decoded on first access, for the jobs that want keys (editing, exporting). ``sample`` and ``sample_palette``
never ask for them: :func:`~.sampling.compile_take` calls :meth:`CompressedTake.compile_for`, which returns a
:class:`CompressedSampler`. On first use the sampler walks the streams once, checks every channel as the eager
decoder does and keeps a *checkpoint* per component every ``CHECKPOINT`` keys (the prediction state and both
streams' bit offsets, 32 bytes); a request then decodes only the ``SEGMENT``-key segments its times need (from the
nearest checkpoint, kept in a small LRU cache), builds an ordinary take of just those keys (``window``) and
samples it with the ordinary compiled sampler. Each interval's result depends only on its two keys, the key times
and values are the decoded ones bit for bit, so the result equals sampling the decoded take bit for bit; forward
playback reuses the window (and its forward cache) until a time leaves it. Design: ``docs/compression.md``.
"""

from __future__ import annotations

import threading
from collections import OrderedDict

import numpy as np

from .animation import Interpolation, LoopMode, Take
from .compressed import (
    BLOCK,
    EXPLICIT,
    GRID,
    INDEXED_KINDS,
    LATTICE,
    MAX_LEVEL,
    RAW,
    UNIFORM,
    UNIFORM_RATE,
    EncodedTake,
    _fail,
    attach,
    block_layout,
    build_track,
    check_structure,
    decode_tracks,
    dequantize,
    lattice_counts,
    quotients,
    reconstruct,
    unpack_bits,
)
from .errors import DragonflyValidationError
from .sampling import CompiledTake
from .skeleton import Skeleton

#: keys between two checkpoints of a component (a segment is decoded from the checkpoint before it)
CHECKPOINT = 256
#: keys per decoded segment (the unit of the window and of the cache)
SEGMENT = 32
#: keys whose values are checked per pass when the streams are first walked
CHECK_CHUNK = 1 << 16
#: decoded segments kept (each holds every channel's values on its time base for SEGMENT keys)
CACHE_SEGMENTS = 4


class CompressedTake(Take):
    """A take that keeps its keys compressed; ``tracks`` decodes them (once) when something asks for them.

    Built by :func:`lazy_take` (``core.load`` of a compressed ``.dfly``). ``dataclasses.replace`` of it, or a take
    built from its tracks, is an ordinary take.
    """

    def __new__(cls, *args, **kwargs):
        if "encoded" not in kwargs:  # dataclasses.replace, copy: an ordinary take
            return Take(*args, **kwargs)
        return object.__new__(cls)

    def __init__(self, name: str, start: float, duration: float | None, loop, metadata: dict | None, *,
                 encoded: EncodedTake):
        check_structure(encoded)
        self._pending = encoded
        self._checkpoints = None
        self._decoded = None
        self._lock = threading.RLock()
        if duration is None:
            ends = [_time_base_end(encoded, b) for b in range(len(encoded.time_bases))]
            duration = max(0.0, max(ends, default=float(start)) - float(start))
        self._decoded = []  # Take's own checks see no tracks (the encoding's were checked above)
        Take.__init__(self, name, [], start=start, duration=duration, loop=loop, metadata=dict(metadata or {}))
        self._decoded = None

    @property
    def tracks(self):
        if self._decoded is None:
            with self._lock:
                if self._decoded is None:
                    decoded = decode_tracks(self._pending)
                    self._decoded = decoded
                    attach(self, self._pending)
        return self._decoded

    @tracks.setter
    def tracks(self, value):  # replaces the keys (Take.__init__ sets its empty list)
        self._decoded = list(value)

    @property
    def key_count(self) -> int:
        encoded = self._pending
        return sum(encoded.time_bases[code.time_base].count for track in encoded.tracks for code in track.channels)

    def checkpoints(self) -> dict:
        """Check every stream (raising :class:`DragonflyFormatError` naming the channel, as the decoder does) and
        keep the checkpoints the sampler decodes from (once; about 32 bytes per component per CHECKPOINT keys)."""
        if self._checkpoints is None:
            with self._lock:
                if self._checkpoints is None:
                    self._checkpoints = _build_index(self._pending)
        return self._checkpoints

    def bones(self) -> list[str]:
        """The animated bones' names, in track order (without decoding the keys)."""
        return [track.bone for track in self._pending.tracks]

    def compile_for(self, skeleton: Skeleton) -> CompressedSampler:
        return CompressedSampler(self, skeleton)

    def pending_encoding(self) -> EncodedTake | None:
        """The encoding while the keys have not been decoded (``compressed.encoding`` asks this first)."""
        return self._pending if self._decoded is None else None

    def __getstate__(self):
        state = dict(self.__dict__)
        state.pop("_lock", None)
        state["_compiled"] = None
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._lock = threading.RLock()


def lazy_take(encoded: EncodedTake, name: str, start: float = 0.0, duration: float | None = None, loop=0,
              metadata: dict | None = None) -> CompressedTake:
    """A :class:`CompressedTake` of ``encoded`` (structure checked; the streams are checked on first sampling)."""
    return CompressedTake(name, start, duration, LoopMode(loop), metadata, encoded=encoded)


def _time_base_end(encoded: EncodedTake, b: int) -> float:
    base = encoded.time_bases[b]
    return float(_base_times(base, np.array([base.count - 1]))[0]) if base.count else float("-inf")


def _base_times(base, keys: np.ndarray) -> np.ndarray:
    """Key times of ``base`` at key indices ``keys``: the very numbers ``TimeBase.materialise`` gives there."""
    if base.kind == EXPLICIT:
        return np.asarray(base.times, dtype=np.float64)[keys]
    n = base.indices[keys].astype(np.float64) if base.kind in INDEXED_KINDS else keys.astype(np.float64)
    if base.kind in (UNIFORM, GRID):
        return base.start + base.step * n
    return (base.start + n) / base.step


class _Component:
    """One lattice component's place in the streams and its checkpoints."""

    __slots__ = ("first_block", "initial", "low", "order", "state", "unary")

    def __init__(self, order, initial, first_block, low, unary, state):
        self.order, self.initial, self.first_block = order, initial, first_block
        self.low = low  #: (checkpoints,) int64 bit offset in ``stream`` of each checkpoint's first residual
        self.unary = unary  #: (checkpoints + 1,) int64 bit offset in ``unary`` (the last: where the next starts)
        self.state = state  #: (checkpoints, 2) int64: q and q - q_prev at the key before each checkpoint


def _build_index(encoded: EncodedTake) -> dict[int, list[_Component]]:
    """Walk the streams once: check every lattice channel (as the eager decoder) and keep its checkpoints."""
    if True:
        if True:
            counts = lattice_counts(encoded.tracks, encoded.time_bases)
            blocks, sizes = block_layout(counts)
            widths = encoded.widths.astype(np.int64)
            block_bits = widths * sizes
            low_start = np.concatenate([[0], np.cumsum(block_bits)])
            block_start = np.concatenate([[0], np.cumsum(blocks)])
            ones = quotients(encoded.unary, int(counts.sum())).astype(np.int64)  # checked as the decoder does
            ones += 1
            np.cumsum(ones, out=ones)
            ones -= 1  # the bit of each residual's closing 1
            residual_start = np.concatenate([[0], np.cumsum(counts)])
            out: dict[int, list[_Component]] = {}
            component = 0
            for track in encoded.tracks:
                for code in track.channels:
                    if code.codec != LATTICE:
                        continue
                    keys = encoded.time_bases[code.time_base].count
                    q = np.empty((keys, code.components), dtype=np.int64)
                    parts = []
                    marks = np.arange(0, keys, CHECKPOINT)
                    for c in range(code.components):
                        order = int(code.orders[c])
                        b0, b1 = block_start[component], block_start[component + 1]
                        r0, r1 = residual_start[component], residual_start[component + 1]
                        closing = ones[r0:r1]
                        high = (np.diff(closing, prepend=ones[r0 - 1] if r0 else -1) - 1).astype(np.uint64)
                        residuals = _residuals(encoded, widths[b0:b1], sizes[b0:b1], int(low_start[b0]), high)
                        del high, closing
                        q[:, c] = reconstruct(residuals, order, code.initial[c], keys)
                        first = np.maximum(marks - order, 0)  # residual of each checkpoint's first key
                        block = np.minimum(b0 + first // BLOCK, max(len(widths) - 1, 0))
                        low_bits = low_start[b0 + first // BLOCK] + (first % BLOCK) * (widths[block] if len(widths)
                                                                                        else 0)
                        g = r0 + first  # global residual index
                        unary_bits = np.where(g > 0, ones[np.maximum(g - 1, 0)] + 1 if len(ones) else 0, 0)
                        end = int(ones[r1 - 1]) + 1 if r1 > 0 else 0
                        unary_bits = np.append(unary_bits, end)
                        before = np.maximum(marks - 1, 0)
                        prev = np.maximum(marks - 2, 0)
                        state = np.stack([q[before, c], q[before, c] - q[prev, c]], axis=1)
                        parts.append(_Component(order, np.array(code.initial[c]), int(b0), low_bits.astype(np.int64),
                                                unary_bits.astype(np.int64), state))
                        component += 1
                    where = f"bone {track.bone!r} {code.kind}"
                    bad = np.flatnonzero(((q < 0) | (q > MAX_LEVEL)).any(axis=1))
                    if len(bad):
                        raise _fail(where, f"key #{int(bad[0])}: lattice index out of range [0, {MAX_LEVEL}]")
                    for begin in range(0, keys, CHECK_CHUNK):  # bounded temporaries
                        if not np.isfinite(dequantize(code, q[begin:begin + CHECK_CHUNK])).all():
                            raise _fail(where, "lattice values overflow")
                    del q
                    out[id(code)] = parts
            for b, base in enumerate(encoded.time_bases):
                t = _base_times(base, np.arange(base.count))
                if not np.isfinite(t).all() or (len(t) > 1 and not (np.diff(t) > 0).all()):
                    raise _fail(f"time base {b}", "key times are not finite and strictly increasing")
            return out


class CompressedSampler:
    """What :func:`~.sampling.compile_take` returns for a :class:`CompressedTake`: the ``CompiledTake`` interface
    (``local_times``, ``sample``, ``sample_local``, ``table``) over windows of decoded segments."""

    def __init__(self, take: CompressedTake, skeleton: Skeleton):
        names = set(skeleton.names)
        encoded = take._pending
        for track in encoded.tracks:
            if track.bone not in names:
                raise DragonflyValidationError(f"take {take.name!r}: track for unknown bone {track.bone!r}")
        self.take, self.skeleton, self.encoded = take, skeleton, encoded
        self.clock = CompiledTake(Take(take.name, [], start=take.start, duration=take.duration, loop=take.loop),
                                  skeleton)
        self._lock = threading.RLock()
        self._segments: OrderedDict = OrderedDict()
        self._window = None  # (segments per base: dict base -> frozenset, CompiledTake)
        self.table = _TableView(self)

    # ------------------------------------------------------------------------------------------- the index

    def _index(self) -> dict[int, list[_Component]]:
        return self.take.checkpoints()

    # --------------------------------------------------------------------------------------- segments

    def _segment(self, b: int, s: int) -> dict[int, np.ndarray]:
        """Values of every channel on time base ``b`` at the keys of segment ``s``, or of every key with ``s = -1``
        (the whole base, one piece) (cached)."""
        key = (b, s)
        with self._lock:
            found = self._segments.get(key)
            if found is not None:
                self._segments.move_to_end(key)
                return found
        components = self._index()
        encoded = self.encoded
        count = encoded.time_bases[b].count
        a, e = (0, count) if s < 0 else (s * SEGMENT, min((s + 1) * SEGMENT, count))
        values = {}
        for track in encoded.tracks:
            for code in track.channels:
                if code.time_base != b:
                    continue
                if code.codec == RAW:
                    values[id(code)] = code.values[a:e]
                    continue
                q = np.stack([_component_keys(encoded, part, a, e) for part in components[id(code)]], axis=1)
                values[id(code)] = dequantize(code, q)
        with self._lock:
            self._segments[key] = values
            while len(self._segments) > CACHE_SEGMENTS:
                self._segments.popitem(last=False)
        return values

    def _needed(self, local_times: np.ndarray) -> dict[int, frozenset]:
        """Segments of each time base the times need: those of keys i - 1 .. i + 2 around each time."""
        needed = {}
        for b, base in enumerate(self.encoded.time_bases):
            if base.count <= SEGMENT or self._whole_base(b):
                needed[b] = frozenset([-1])  # the whole base, one piece
                continue
            if base.kind in (UNIFORM, UNIFORM_RATE):
                n = (local_times - base.start) / base.step if base.kind == UNIFORM else local_times * base.step - base.start
                with np.errstate(invalid="ignore"):
                    i = np.floor(np.nan_to_num(n, nan=0.0, posinf=base.count, neginf=-1.0))
            else:
                t = _base_times(base, np.arange(base.count))
                i = np.searchsorted(t, local_times, side="right") - 1.0
            i = np.clip(i, 0, base.count - 1).astype(np.int64)
            low = np.clip(i - 2, 0, base.count - 1) // SEGMENT
            high = np.clip(i + 3, 0, base.count - 1) // SEGMENT
            spans = [low + k for k in range(int((high - low).max(initial=0)) + 1)]  # every segment low .. high
            needed[b] = frozenset(np.unique(np.concatenate([np.minimum(x, high) for x in spans])).tolist())
        return needed

    def _whole_base(self, b: int) -> bool:
        """Bases kept whole: those of CUBICSPLINE channels (tangents) and of single keys."""
        return any(code.time_base == b and code.interpolation == Interpolation.CUBICSPLINE
                   for track in self.encoded.tracks for code in track.channels)

    def window(self, local_times: np.ndarray) -> CompiledTake:
        """An ordinary compiled take holding exactly the decoded keys ``local_times`` need."""
        local_times = np.asarray(local_times, dtype=np.float64).reshape(-1)
        needed = self._needed(local_times)
        current = self._window
        if current is not None and all(needed[b] <= current[0][b] for b in needed):
            return current[1]
        encoded = self.encoded
        keys_of, parts = {}, {}
        for b, segments in needed.items():
            base = encoded.time_bases[b]
            if -1 in segments:
                keys_of[b] = np.arange(base.count)
                parts[b] = [self._segment(b, -1)]
                continue
            order = sorted(segments)
            keys_of[b] = np.concatenate([np.arange(s * SEGMENT, min((s + 1) * SEGMENT, base.count)) for s in order])
            parts[b] = [self._segment(b, s) for s in order]
        tracks = []
        for track in encoded.tracks:
            channels = {}
            for code in track.channels:
                b = code.time_base
                keys = keys_of[b]
                values = np.concatenate([p[id(code)] for p in parts[b]]) if len(parts[b]) > 1 else parts[b][0][id(code)]
                channels[code.kind] = (_base_times(encoded.time_bases[b], keys), values, code.interpolation,
                                       code.in_tangents, code.out_tangents)
            tracks.append(build_track(track.bone, channels))
        take = self.take
        compiled = CompiledTake(Take(take.name, tracks, start=take.start, duration=take.duration, loop=take.loop),
                                self.skeleton)
        self._window = (needed, compiled)
        return compiled

    # ------------------------------------------------------------------------------- CompiledTake's interface

    def local_times(self, times: np.ndarray) -> np.ndarray:
        return self.clock.local_times(times)

    def sample_local(self, local_times: np.ndarray, cache_key=None):
        return self.window(local_times).sample_local(local_times, cache_key)

    def sample_components(self, local_times: np.ndarray, cache_key=None):
        return self.window(local_times).sample_components(local_times, cache_key)

    def sample(self, times, out=None):
        times = np.asarray(times, dtype=np.float64)
        flat = self.clock.local_times(times.reshape(-1))
        return self.window(flat).sample(times, out)

    def memory_bytes(self) -> int:
        """Bytes the sampler holds beyond the encoding: checkpoints and cached segments (the window aside)."""
        total = 0
        for parts in (self.take._checkpoints or {}).values():
            total += sum(p.low.nbytes + p.unary.nbytes + p.state.nbytes for p in parts)
        for values in self._segments.values():
            total += sum(v.nbytes for v in values.values())
        return total


class _TableView:
    """``compiled.table`` of a :class:`CompressedSampler`: each call goes to the window its times need."""

    def __init__(self, sampler: CompressedSampler):
        self._sampler = sampler

    def __getattr__(self, name: str):
        def call(local_times, *args, **kwargs):
            table = self._sampler.window(local_times).table
            return None if table is None else getattr(table, name)(local_times, *args, **kwargs)
        return call


def _residuals(encoded: EncodedTake, widths: np.ndarray, sizes: np.ndarray, low_bit: int, high: np.ndarray):
    """Residuals (uint64) of consecutive blocks starting at bit ``low_bit`` of ``stream``, with their unary parts."""
    total = int((widths * sizes).sum())
    first = low_bit // 8
    chunk = encoded.stream[first:-(-(low_bit + total) // 8)]
    low = _unpack_from(chunk, low_bit - 8 * first, widths, sizes)
    shift = np.repeat(widths.astype(np.uint64), sizes)
    return (high << shift) | low


def _unpack_from(chunk: np.ndarray, skip: int, widths: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """``unpack_bits`` of values starting ``skip`` bits into ``chunk``."""
    if skip == 0:
        return unpack_bits(chunk, widths, sizes)
    lead = np.array([skip], dtype=np.uint8)
    values = unpack_bits(chunk, np.concatenate([lead, widths.astype(np.uint8)]),
                         np.concatenate([[1], sizes]).astype(np.int64))
    return values[1:]


def _component_keys(encoded: EncodedTake, part: _Component, a: int, e: int) -> np.ndarray:
    """Lattice indices (e - a,) int64 of one component at keys ``[a, e)``, from the checkpoint before ``a``."""
    h = a // CHECKPOINT
    start = h * CHECKPOINT
    order = part.order
    r0 = max(start - order, 0)  # first residual decoded
    r1 = max(e - order, 0)
    if r1 > r0:
        within0 = r0 - (r0 // BLOCK) * BLOCK
        b0, b1 = r0 // BLOCK, -(-r1 // BLOCK)
        widths = encoded.widths[part.first_block + b0:part.first_block + b1].astype(np.int64)
        sizes = np.full(b1 - b0, BLOCK, dtype=np.int64)
        sizes[0] -= within0
        sizes[-1] -= b1 * BLOCK - r1
        if b1 - b0 == 1:
            sizes[0] = r1 - r0
        u0 = int(part.unary[h])
        u1 = int(part.unary[min(-(-e // CHECKPOINT), len(part.unary) - 1)])
        bits = np.unpackbits(encoded.unary[u0 // 8:-(-u1 // 8)], bitorder="little")[u0 % 8:]
        ones = np.flatnonzero(bits)[:r1 - r0]
        high = (np.diff(ones, prepend=-1) - 1).astype(np.uint64)
        residuals = _residuals(encoded, widths, sizes, int(part.low[h]), high)
    else:
        residuals = np.zeros(0, dtype=np.uint64)
    if start == 0:
        q = reconstruct(residuals, order, part.initial, e)
        return q[a:e]
    if order == 0:
        q = residuals.astype(np.int64)
    else:
        signed = (residuals >> np.uint64(1)).astype(np.int64) ^ -(residuals & np.uint64(1)).astype(np.int64)
        q_prev, d_prev = part.state[h]
        with np.errstate(over="ignore"):
            steps = signed if order == 1 else d_prev + np.cumsum(signed)
            q = q_prev + np.cumsum(steps)
    return q[a - start:e - start]


__all__ = ["CACHE_SEGMENTS", "CHECKPOINT", "SEGMENT", "CompressedSampler", "CompressedTake", "lazy_take"]
