"""Playing a compressed take without decoding it whole: :class:`CompressedTake` and its sampler.

A :class:`CompressedTake` holds its encoding in table form: the bit streams as one byte buffer, a few numpy tables
(per channel: codes and lattice numbers; per lattice component: prediction order and initial values) and the bone
names as one string, about the stored record's bytes (``memory_bytes``). Loading checks the structure only (counts,
sizes and offsets against the bytes, in ``formats.dfly`` and :func:`~.compressed.check_structure`); the contents
(unary parts, lattice ranges, key times) are checked when the take is first sampled, which walks the streams once
and keeps a *checkpoint* per component every ``CHECKPOINT`` keys (its bit in the unary parts and the prediction
state; its bit in the residual stream follows from the component's first bit and the blocks' widths).
``tracks`` decodes every key (once) for the jobs that want keys (editing, exporting).

``sample`` and ``sample_palette`` never ask for the tracks: :func:`~.sampling.compile_take` calls
:meth:`CompressedTake.compile_for`, a :class:`CompressedSampler`. The take's clock is cut into time segments of
about ``SEGMENT`` keys of its densest time base; the times of a request fall in segments ``s0 .. s1``, whose keys
(with a margin of a few keys each side) are decoded from the checkpoints before them into an ordinary compiled take
of just those keys (a *window*), kept in an LRU cache bounded by ``CACHE_BYTES``. Each interval's result depends
only on its two keys and the key times and values are the decoded ones bit for bit, so the result equals sampling
the decoded take bit for bit. One character seeking reuses a segment's window (and its forward cursors); playing
forward into the next segment decodes ``FORWARD_SEGMENTS`` at once; a crowd spread over more than
``CROWD_SEGMENTS`` segments is sampled one aligned run of them at a time. Reading the keys from a checkpoint is one
vectorised pass for every component (numpy) or the ``lattice_keys`` kernel (numba). Design: ``docs/compression.md``.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from types import SimpleNamespace

import numpy as np

from . import kernels
from .animation import CHANNEL_WIDTH, Interpolation, LoopMode, Take
from .compressed import (
    BLOCK,
    EXPLICIT,
    INDEXED_KINDS,
    LATTICE,
    MAX_LEVEL,
    RAW,
    RELATIVE,
    UNIFORM,
    ChannelCode,
    EncodedTake,
    EncodedTrack,
    _fail,
    attach,
    basis_matrix,
    block_layout,
    check_structure,
    decode_tracks,
    dequantize,
    in_basis,
    quotients,
    reconstruct,
    reference_from_float32,
    table_float32,
    unpack_bits,
)
from .errors import DragonflyError, DragonflyFormatError, DragonflyValidationError
from .sampling import CompiledTake, LocalPose, SlotChannel
from .skeleton import Skeleton
from .transforms import quat_multiply, quat_normalize

#: keys between two checkpoints of a component (a window is decoded from the checkpoint before it)
CHECKPOINT = 256
#: keys of the densest time base per time segment (the unit of the window cache)
SEGMENT = 32
#: keys each side of a segment a window also holds (the key search may look one or two keys past an interval)
MARGIN = 3
#: bytes of decoded windows a sampler keeps (LRU); a window larger than this is used once and not kept
CACHE_BYTES = 1 << 20
#: segments a window spans when a request follows the last window's end (forward playback)
FORWARD_SEGMENTS = 4
#: segments per window of a crowd spread over more segments than this (aligned runs: each one's window is cached)
CROWD_SEGMENTS = 8
#: keys whose values are checked per pass when the streams are first walked
CHECK_CHUNK = 1 << 16

_PAD = 8  # zero bytes after a take's buffer
_KINDS = ("translation", "rotation", "scale")
_KIND_CODE = {kind: i for i, kind in enumerate(_KINDS)}
_WIDTHS = np.array([CHANNEL_WIDTH[kind] for kind in _KINDS])
_SLOT_KIND = (1, 0, 2)  # a compiled take's slots: rotations, translations, scales
# columns of the channel table
_TRACK, _KIND, _INTERP, _BASE, _CODEC, _FORM, _COMP0 = range(7)


def _small_int(values: np.ndarray) -> np.ndarray:
    """``values`` as int32 when every one fits, int64 otherwise (the tables' bytes)."""
    values = np.asarray(values, dtype=np.int64)
    if values.size == 0 or (values.min() >= -2 ** 31 and values.max() < 2 ** 31):
        return values.astype(np.int32)
    return values


class CompressedTake(Take):
    """A take that keeps its keys compressed; ``tracks`` decodes them (once) when something asks for them.

    Built by :func:`lazy_take` (``core.load`` of a compressed ``.dfly``). ``dataclasses.replace`` of it, or a take
    built from its tracks, is an ordinary take.
    """

    def __new__(cls, *args, **kwargs):
        if not args and not kwargs:  # unpickling, copy.copy: the state follows
            return object.__new__(cls)
        if "encoded" not in kwargs:  # dataclasses.replace: an ordinary take
            return Take(*args, **kwargs)
        return object.__new__(cls)

    def __init__(self, name: str, start: float, duration: float | None, loop, metadata: dict | None, *,
                 encoded: EncodedTake, locations: dict | None = None, fail=None):
        check_structure(encoded)
        self._store(encoded)
        self._locations = None if locations is None else _Locations(encoded, locations, fail)
        self._index = None
        self._decoded = None
        self._lock = threading.RLock()
        if duration is None:
            ends = [_time_base_end(base) for base in self._bases]
            duration = max(0.0, max(ends, default=float(start)) - float(start))
        self._decoded = []  # Take's own checks see no tracks (the encoding's were checked above)
        Take.__init__(self, name, [], start=start, duration=duration, loop=loop, metadata=dict(metadata or {}))
        self._decoded = None

    # ------------------------------------------------------------------------------------ the tables

    def _store(self, encoded: EncodedTake) -> None:
        """Keep ``encoded`` as tables: one byte buffer (widths, stream, unary), channel and component tables."""
        names = [track.bone for track in encoded.tracks]
        self._names = "".join(names)
        self._name_ends = _small_int(np.cumsum([len(n) for n in names], dtype=np.int64))
        self._bases = list(encoded.time_bases)
        exact = table_float32(encoded)
        rows, numbers, orders, initial, raw, extra = [], [], [], [], {}, {}
        component = 0
        for t, track in enumerate(encoded.tracks):
            for code in track.channels:
                row = [t, _KIND_CODE[code.kind], int(code.interpolation), code.time_base, code.codec, 0, -1]
                line = np.zeros(9)
                if code.codec == RAW:
                    raw[len(rows)] = (code.values, code.in_tangents, code.out_tangents)
                else:
                    row[_FORM], row[_COMP0] = code.form, component
                    n = code.components
                    line[0], line[1:1 + n] = np.ravel(code.step)[0], code.base
                    if code.form == RELATIVE:
                        line[5:9] = code.reference
                    if np.ndim(code.step) or code.basis is not None:  # per-component steps, a basis: kept apart
                        extra[len(rows)] = (np.broadcast_to(np.asarray(code.step, np.float64), (n,)).copy(),
                                            None if code.basis is None else np.asarray(code.basis, np.float64))
                    orders.extend(int(o) for o in code.orders)
                    initial.extend(np.asarray(code.initial, dtype=np.int64).reshape(n, 2).tolist())
                    component += n
                rows.append(row)
                numbers.append(line)
        self._channels = _small_int(np.array(rows, dtype=np.int64).reshape(-1, 7))
        # the compact and packed records' numbers are float32 (reference rotations float32 normalised: table_float32)
        self._numbers = np.array(numbers, dtype=np.float32 if exact else np.float64).reshape(-1, 9)
        self._orders = np.array(orders, dtype=np.uint8)
        self._initial = _small_int(np.array(initial, dtype=np.int64).reshape(-1, 2))
        self._raw = raw
        self._extra = extra  #: {channel: (steps (C',), basis (4,) or None)} of lattices with either
        widths = np.asarray(encoded.widths, dtype=np.uint8)
        self._sizes = (len(widths), len(encoded.stream), len(encoded.unary))
        # 8 zero bytes after the unary parts: a window reads any bit field as one unaligned 8-byte word
        self._buffer = np.concatenate([widths, np.asarray(encoded.stream, np.uint8), np.asarray(encoded.unary,
                                                                                                 np.uint8),
                                       np.zeros(_PAD, np.uint8)])
        self._codec_numbers = (float(encoded.tolerance), float(encoded.distance))

    def _widths(self) -> np.ndarray:
        return self._buffer[:self._sizes[0]]

    def _stream(self) -> np.ndarray:
        return self._buffer[self._sizes[0]:self._sizes[0] + self._sizes[1]]

    def _unary(self) -> np.ndarray:
        return self._buffer[self._sizes[0] + self._sizes[1]:len(self._buffer) - _PAD]

    def _words(self, first: int) -> np.ndarray:
        """(bytes, 8) overlapping view of the buffer from byte ``first``: row k is bytes k .. k + 7 (a little-endian
        uint64 once gathered)."""
        buffer = self._buffer[first:]
        return np.lib.stride_tricks.as_strided(buffer, shape=(max(len(buffer) - _PAD + 1, 0), 8),
                                               strides=(1, 1), writeable=False)

    def _lattice(self, i: int) -> SimpleNamespace:
        """Channel ``i``'s lattice numbers as the decoder's ``dequantize`` wants them (float64)."""
        row, line = self._channels[i], self._numbers[i]
        n = 3 if row[_FORM] == RELATIVE else CHANNEL_WIDTH[_KINDS[row[_KIND]]]
        reference = None
        if row[_FORM] == RELATIVE:
            reference = reference_from_float32(line[5:9]) if line.dtype == np.float32 else line[5:9].astype(np.float64)
        step, basis = self._extra.get(i, (float(line[0]), None))
        return SimpleNamespace(form=int(row[_FORM]), step=step, base=line[1:1 + n].astype(np.float64),
                               reference=reference, basis=basis, components=n)

    def _encoding(self) -> EncodedTake:
        """The :class:`EncodedTake` the tables stand for (the same numbers the take was built from)."""
        tracks = [EncodedTrack(bone, []) for bone in self.bones()]
        for i, row in enumerate(self._channels.tolist()):
            t, kind, interpolation, base, codec, form, comp0 = row
            code = ChannelCode(_KINDS[kind], Interpolation(interpolation), base, codec)
            if codec == RAW:
                code.values, code.in_tangents, code.out_tangents = self._raw[i]
            else:
                lattice = self._lattice(i)
                n = lattice.components
                code.form, code.step, code.base, code.reference = form, lattice.step, lattice.base, lattice.reference
                code.basis = lattice.basis
                code.orders = self._orders[comp0:comp0 + n].copy()
                code.initial = self._initial[comp0:comp0 + n].astype(np.int64)
            tracks[t].channels.append(code)
        return EncodedTake(tracks, list(self._bases), self._widths().copy(), self._stream().copy(),
                           self._unary().copy(), *self._codec_numbers)

    # ------------------------------------------------------------------------------------ the Take interface

    @property
    def tracks(self):
        if self._decoded is None:
            with self._lock:
                if self._decoded is None:
                    encoded = self._encoding()
                    try:
                        decoded = decode_tracks(encoded)
                    except DragonflyError as error:
                        raise self._located(error) from None
                    self._decoded = decoded
                    attach(self, encoded)
        return self._decoded

    @tracks.setter
    def tracks(self, value):  # replaces the keys (Take.__init__ sets its empty list)
        self._decoded = list(value)

    @property
    def key_count(self) -> int:
        counts = np.array([base.count for base in self._bases], dtype=np.int64)
        return int(counts[self._channels[:, _BASE]].sum())

    def bones(self) -> list[str]:
        """The animated bones' names, in track order (without decoding the keys)."""
        ends = self._name_ends.tolist()
        return [self._names[a:b] for a, b in zip([0, *ends[:-1]], ends)]

    def compile_for(self, skeleton: Skeleton) -> CompressedSampler:
        return CompressedSampler(self, skeleton)

    def pending_encoding(self) -> EncodedTake | None:
        """The encoding while the keys have not been decoded (``compressed.encoding`` asks this first)."""
        return self._encoding() if self._decoded is None else None

    def check(self) -> None:
        """Check every stream now (what first sampling does): raises :class:`DragonflyFormatError` naming the part
        (and, for a take read from a file, its byte offset)."""
        self.checkpoints()

    def memory_bytes(self) -> int:
        """Bytes of the take's tables and buffer (numpy data; the checkpoints once sampled)."""
        arrays = [self._buffer, self._channels, self._numbers, self._orders, self._initial, self._name_ends]
        total = sum(a.nbytes for a in arrays) + len(self._names.encode("utf-8"))
        total += sum(a.nbytes for v in self._raw.values() for a in v if a is not None)
        total += sum(a.nbytes for v in self._extra.values() for a in v if a is not None)
        total += sum(b.indices.nbytes if b.indices is not None else b.times.nbytes if b.times is not None else 0
                     for b in self._bases)
        if self._index is not None:
            total += sum(a.nbytes for a in self._index.arrays())
        for components, groups in self.__dict__.get("_plans", {}).values():  # the windows' per-base plans
            total += components.nbytes + sum(g[2].nbytes + g[3].nbytes for g in groups)
        return total

    def __getstate__(self):
        state = dict(self.__dict__)
        state.pop("_lock", None)
        state["_compiled"] = None
        state.pop("_plans", None)
        state["_locations"] = None  # (its error builder is the reader's; a copy's errors name the part only)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._lock = threading.RLock()

    # ------------------------------------------------------------------------------------ checking, the index

    def checkpoints(self) -> _Index:
        """Check every stream (raising :class:`DragonflyFormatError` naming the part, as the decoder does) and keep
        the checkpoints the sampler decodes from (once)."""
        if self._index is None:
            with self._lock:
                if self._index is None:
                    try:
                        self._index = _build_index(self)
                    except DragonflyError as error:
                        raise self._located(error) from None
        return self._index

    def _located(self, error: DragonflyError) -> DragonflyError:
        """``error`` with the byte offset of the part it names, for a take read from a file."""
        if self._locations is None or getattr(error, "offset", None) is not None:
            return error
        return self._locations.error(self, str(error))


class _Locations:
    """Byte offsets of a take's parts in its file, for the errors first sampling raises: per channel, per time
    base, the residual stream and the unary parts (``formats.dfly`` gives them; ``fail(message, offset)`` builds
    the file format's error)."""

    __slots__ = ("bases", "channels", "fail", "streams")

    def __init__(self, encoded: EncodedTake, offsets: dict, fail):
        labels = [f"bone {track.bone!r} {code.kind}" for track in encoded.tracks for code in track.channels]
        self.channels = np.array([offsets.get(label, -1) for label in labels], dtype=np.int64)
        self.bases = np.array([offsets.get(f"time base {b}", -1) for b in range(len(encoded.time_bases))], np.int64)
        self.streams = np.array([offsets.get("residuals", -1), offsets.get("unary parts", -1)], dtype=np.int64)
        self.fail = fail

    def error(self, take: CompressedTake, message: str) -> DragonflyFormatError:
        offset = -1
        if message.startswith("bone "):  # the eager decoder's name of a channel
            labels = [_channel_name(take, i).split(" ", 2)[2] for i in range(len(self.channels))]
            named = [i for i, label in enumerate(labels) if message.startswith(f"{label}:")]
            offset = int(self.channels[named[0]]) if named else -1
        elif message.startswith("residuals:"):
            offset = int(self.streams[0])
        elif message.startswith("unary parts:"):
            offset = int(self.streams[1])
        elif message.startswith("time base "):
            b = message[len("time base "):].split(":")[0]
            offset = int(self.bases[int(b)]) if b.isdigit() and int(b) < len(self.bases) else -1
        elif message.startswith("channel #"):
            i = message[len("channel #"):].split(" ")[0]
            offset = int(self.channels[int(i)]) if i.isdigit() and int(i) < len(self.channels) else -1
            message = message.split(" ", 2)[2]  # the channel's name follows its number
        offset = int(self.streams[0]) if offset < 0 else offset
        return self.fail(f"take {take.name!r}: {message}", offset)


def lazy_take(encoded: EncodedTake, name: str, start: float = 0.0, duration: float | None = None, loop=0,
              metadata: dict | None = None, locations: dict | None = None, fail=None) -> CompressedTake:
    """A :class:`CompressedTake` of ``encoded`` (structure checked; the streams are checked on first sampling).

    ``locations`` (``{"bone 'hip' rotation": offset, "time base 0": offset, "residuals": offset, ...}``) and
    ``fail(message, offset)`` make the errors first sampling raises name the byte offset in the file."""
    return CompressedTake(name, start, duration, LoopMode(loop), metadata, encoded=encoded, locations=locations,
                          fail=fail)


def _time_base_end(base) -> float:
    return float(_base_times(base, np.array([base.count - 1]))[0]) if base.count else float("-inf")


def _base_times(base, keys: np.ndarray) -> np.ndarray:
    """Key times of ``base`` at key indices ``keys``: the very numbers ``TimeBase.materialise`` gives there."""
    if base.kind == EXPLICIT:
        return np.asarray(base.times, dtype=np.float64)[keys]
    n = base.indices[keys].astype(np.float64) if base.kind in INDEXED_KINDS else keys.astype(np.float64)
    if base.kind in (UNIFORM, 1):  # UNIFORM, GRID
        return base.start + base.step * n
    return (base.start + n) / base.step


class _Index:
    """What first sampling keeps: per component its checkpoints' bit offsets in both streams, the prediction
    state at each checkpoint after the first, and the time segments' key ranges per time base."""

    __slots__ = ("_references", "bits", "first", "length", "low", "normalise", "segment_keys", "segments",
                 "spacing", "state", "t0")

    def __init__(self, first, bits, state, segment_keys, t0, length, segments, normalise, spacing, low):
        self.low = low  #: (components,) bit of each component's first residual in ``stream`` (the blocks' widths
        #: give the bit of any residual from it)
        self.spacing = spacing  #: keys between two checkpoints (``CHECKPOINT`` when the index was built)
        self.first = first  #: (components + 1,) row of each component's first checkpoint in ``bits``
        self.bits = bits  #: (rows,) bit offset in ``unary`` of each checkpoint's first residual
        self.state = state  #: (rows - components, 2) q and q - q_prev at the key before checkpoints 1, 2, ...
        self.segment_keys = segment_keys  #: (bases, segments + 1) last key at or before each segment's start
        self.t0, self.length, self.segments = t0, length, segments
        self.normalise = normalise  #: (channels,) bool: rotation channels whose decoded keys are normalised
        self._references = None

    def references(self, take: CompressedTake) -> np.ndarray:
        """(channels, 4) float64: each RELATIVE lattice channel's reference rotation (as the decoder has it)."""
        if self._references is None:
            table = take._channels
            refs = np.zeros((len(table), 4))
            for i in np.flatnonzero((table[:, _CODEC] == LATTICE) & (table[:, _FORM] == RELATIVE)).tolist():
                refs[i] = take._lattice(i).reference
            self._references = refs
        return self._references

    def arrays(self):
        return (self.first, self.bits, self.state, self.segment_keys, self.normalise, self.low) + (() if self._references is None else
                                                                        (self._references,))


def _build_index(take: CompressedTake) -> _Index:
    """Walk the streams once: check every lattice channel (as the eager decoder does) and keep its checkpoints."""
    bases, channels = take._bases, take._channels
    base_counts = np.array([b.count for b in bases], dtype=np.int64)
    lattice = [i for i in range(len(channels)) if channels[i, _CODEC] == LATTICE]
    orders = take._orders.astype(np.int64)
    keys_of = np.repeat(base_counts[channels[lattice, _BASE]] if lattice else np.zeros(0, np.int64),
                        [take._lattice(i).components for i in lattice]).astype(np.int64)
    counts = np.maximum(keys_of - orders, 0)
    blocks, sizes = block_layout(counts)
    widths = take._widths().astype(np.int64)
    low_start = np.concatenate([[0], np.cumsum(widths * sizes)])
    block_start = np.concatenate([[0], np.cumsum(blocks)])
    closing = quotients(take._unary(), int(counts.sum())).astype(np.int64)  # checked as the decoder does
    closing += 1
    np.cumsum(closing, out=closing)
    closing -= 1  # the bit of each residual's closing 1
    residual_start = np.concatenate([[0], np.cumsum(counts)])
    spacing = int(CHECKPOINT)
    if spacing < 4:  # (a checkpoint's first residual is its key minus the prediction order, at most 2)
        raise DragonflyValidationError(f"CHECKPOINT must be at least 4 keys, got {spacing}")
    checkpoints = -(-keys_of // spacing)
    first = np.concatenate([[0], np.cumsum(checkpoints)])
    bits = np.zeros(int(first[-1]), dtype=np.int64)
    state = np.zeros((int(first[-1]) - len(keys_of), 2), dtype=np.int64)
    stream = take._stream()
    normalise = np.zeros(len(channels), dtype=bool)
    for i, (values, _, _) in take._raw.items():
        if channels[i, _KIND] == _KIND_CODE["rotation"] and channels[i, _INTERP] != Interpolation.CUBICSPLINE:
            _check_rotations(take, i, values, 0, normalise)
    for i in lattice:
        lattice_numbers = take._lattice(i)
        comp0, n = int(channels[i, _COMP0]), lattice_numbers.components
        keys = int(base_counts[channels[i, _BASE]])
        q = np.empty((keys, n), dtype=np.int64)
        marks = np.arange(0, keys, spacing)
        for c in range(comp0, comp0 + n):
            order = int(orders[c])
            b0, b1 = block_start[c], block_start[c + 1]
            r0, r1 = residual_start[c], residual_start[c + 1]
            high = (np.diff(closing[r0:r1], prepend=closing[r0 - 1] if r0 else -1) - 1).astype(np.uint64)
            residuals = _residuals(stream, widths[b0:b1], sizes[b0:b1], int(low_start[b0]), high)
            q[:, c - comp0] = reconstruct(residuals, order, take._initial[c].astype(np.int64), keys)
            start = np.maximum(marks - order, 0)  # residual of each checkpoint's first key
            rows = slice(int(first[c]), int(first[c + 1]))
            g = r0 + start
            bits[rows] = np.where(g > 0, closing[np.maximum(g - 1, 0)] + 1 if len(closing) else 0, 0)
            before = marks[1:] - 1
            state_rows = slice(int(first[c]) - c, int(first[c + 1]) - c - 1)
            state[state_rows, 0] = q[before, c - comp0]
            state[state_rows, 1] = q[before, c - comp0] - q[np.maximum(before - 1, 0), c - comp0]
        bad = np.flatnonzero(((q < 0) | (q > MAX_LEVEL)).any(axis=1))
        if len(bad):
            raise _fail(_channel_name(take, i), f"key #{int(bad[0])}: lattice index out of range [0, {MAX_LEVEL}]")
        for begin in range(0, keys, CHECK_CHUNK):  # bounded temporaries
            values = dequantize(lattice_numbers, q[begin:begin + CHECK_CHUNK])
            if not np.isfinite(values).all():
                raise _fail(_channel_name(take, i), "lattice values overflow")
            if channels[i, _KIND] == _KIND_CODE["rotation"]:
                _check_rotations(take, i, values, begin, normalise)
        del q
    # time segments: about SEGMENT keys of the densest base each; the last key of every base at each one's start
    t_first, t_last = math.inf, -math.inf
    times = []
    for b, base in enumerate(bases):
        t = _base_times(base, np.arange(base.count))
        if not np.isfinite(t).all() or (len(t) > 1 and not (np.diff(t) > 0).all()):
            raise _fail(f"time base {b}", "key times are not finite and strictly increasing")
        times.append(t)
        t_first, t_last = min(t_first, float(t[0])), max(t_last, float(t[-1]))
    segments = max(1, -(-int(base_counts.max(initial=1)) // SEGMENT))
    length = (t_last - t_first) / segments if segments > 1 else 0.0
    if not (length > 0 and math.isfinite(length)):
        segments, length = 1, 0.0
    bounds = t_first + length * np.arange(segments + 1)
    segment_keys = np.stack([np.maximum(np.searchsorted(t, bounds, side="right") - 1, 0) for t in times]) \
        if times else np.zeros((0, segments + 1), np.int64)
    return _Index(_small_int(first), _small_int(bits), _small_int(state), _small_int(segment_keys),
                  t_first if times else 0.0, length, segments, normalise, spacing,
                  _small_int(low_start[block_start[:-1]]))


def _check_rotations(take: CompressedTake, i: int, values: np.ndarray, first: int, normalise: np.ndarray) -> None:
    """Rotation keys ``first ..`` of channel ``i``: none may be a zero quaternion; ``normalise[i]`` is set when one
    is more than 1e-15 off unit (``Channel``'s rule: then the decoded take normalises every key of the channel, and
    so does a window)."""
    with np.errstate(over="ignore"):
        norms = np.sqrt(np.add.reduce(values * values, axis=-1))  # Channel's arithmetic
    huge = np.flatnonzero(~np.isfinite(norms))
    if len(huge):
        raise _fail(_channel_name(take, i), f"rotation key #{first + int(huge[0])}: its norm overflows")
    zero = np.flatnonzero(norms < 1e-12)
    if len(zero):
        raise _fail(_channel_name(take, i), f"rotation key #{first + int(zero[0])} is a zero quaternion")
    if len(norms) and np.max(np.abs(norms - 1.0)) > 1e-15:
        normalise[i] = True


def _channel_name(take: CompressedTake, i: int) -> str:
    """``channel #i bone 'hip' rotation``: how first sampling's errors name a channel (``_Locations`` reads it)."""
    row = take._channels[i]
    return f"channel #{i} bone {take.bones()[row[_TRACK]]!r} {_KINDS[row[_KIND]]}"


class CompressedSampler:
    """What :func:`~.sampling.compile_take` returns for a :class:`CompressedTake`: the ``CompiledTake`` interface
    (``local_times``, ``sample``, ``sample_local``, ``sample_components``, ``table``) over windows of decoded
    segments, and ``window(local_times)``: the ordinary compiled take of just the keys those times need."""

    def __init__(self, take: CompressedTake, skeleton: Skeleton):
        names = set(skeleton.names)
        for bone in take.bones():
            if bone not in names:
                raise DragonflyValidationError(f"take {take.name!r}: track for unknown bone {bone!r}")
        self.take, self.skeleton = take, skeleton
        self.clock = CompiledTake(Take(take.name, [], start=take.start, duration=take.duration, loop=take.loop),
                                  skeleton)
        self._lock = threading.RLock()
        self._windows: OrderedDict = OrderedDict()  # (s0, s1) -> (compiled window, bytes)
        self._cached_bytes = 0
        self._covering: dict = {}  # segment -> the cached span (s0, s1) covering it
        self._plan = None  # what every window's build reads from the take's tables (once)
        self._last = None  # ((s0, s1), window): the last window used (no cache look-up for forward playback)
        self.table = _TableView(self)
        self.decoded_windows = 0  #: windows decoded so far (a measure for tests and benchmarks)

    # --------------------------------------------------------------------------------------- windows

    def _span(self, local_times: np.ndarray) -> tuple[int, int]:
        """The first and last time segment of ``local_times`` (every segment for times that are not finite)."""
        index = self.take.checkpoints()
        last = index.segments - 1
        if last == 0:
            return 0, 0
        if len(local_times) == 1:
            u = (float(local_times[0]) - index.t0) / index.length
            if not math.isfinite(u):
                return 0, last
            s = min(max(math.floor(u), 0), last)
            return s, s
        u = (local_times - index.t0) / index.length
        if not np.isfinite(u).all():
            return 0, last
        lo, hi = float(u.min()), float(u.max())
        return min(max(math.floor(lo), 0), last), min(max(math.floor(hi), 0), last)

    def groups(self, local_times: np.ndarray) -> list[tuple[np.ndarray | None, CompiledTake]]:
        """``[(indices, window), ...]``: the windows ``local_times`` need and which times each one samples
        (``indices`` None: all of them). Times within ``CROWD_SEGMENTS`` segments share one window; a crowd spread
        wider is cut by aligned runs of ``CROWD_SEGMENTS`` segments, one window each (so no window is larger than
        a run's keys and the cache bound holds); times that are not finite share a window of every segment."""
        local_times = np.asarray(local_times, dtype=np.float64).reshape(-1)
        s0, s1 = self._span(local_times)
        if s1 - s0 < CROWD_SEGMENTS:
            return [(None, self._window((s0, s1)))]
        index = self.take.checkpoints()
        u = (local_times - index.t0) / index.length
        finite = np.isfinite(u)
        run = np.full(len(u), -1, dtype=np.int64)
        run[finite] = np.clip(np.floor(u[finite]), 0, index.segments - 1).astype(np.int64) // CROWD_SEGMENTS
        order = np.argsort(run, kind="stable")
        runs, starts = np.unique(run[order], return_index=True)
        if len(runs) == 1:
            return [(None, self._window((s0, s1)))]
        ends = np.append(starts[1:], len(order))
        out = []
        for r, a, e in zip(runs.tolist(), starts.tolist(), ends.tolist()):
            span = (0, index.segments - 1) if r < 0 else \
                (r * CROWD_SEGMENTS, min((r + 1) * CROWD_SEGMENTS, index.segments) - 1)
            out.append((order[a:e], self._window(span, crowd=True)))
        return out

    def window(self, local_times: np.ndarray) -> CompiledTake:
        """An ordinary compiled take holding the decoded keys ``local_times`` (on the take's clock) need (one
        window of every segment they span; :meth:`groups` cuts a wide crowd into windows of a few segments)."""
        local_times = np.asarray(local_times, dtype=np.float64).reshape(-1)
        return self._window(self._span(local_times))

    def _window(self, span: tuple[int, int], crowd: bool = False) -> CompiledTake:
        """The window of segments ``span``: the last one used or a cached one covering it, else decoded. A request
        of the segment right after the last window's end (forward playback) decodes ``FORWARD_SEGMENTS``
        segments at once. A window larger than ``CACHE_BYTES`` is not cached; one of a crowd's runs (``crowd``)
        is then not kept at all (the next run's replaces it)."""
        last = self._last
        if last is not None and last[0][0] <= span[0] and span[1] <= last[0][1]:
            return last[1]
        with self._lock:
            key = self._covering.get(span[0])
            if key is not None and span[1] <= key[1]:
                found = self._windows[key]
                self._windows.move_to_end(key)
                self._last = (key, found[0])
                return found[0]
            if not crowd and last is not None and span[0] == span[1] == last[0][1] + 1:  # playing forward
                span = (span[0], min(span[0] + FORWARD_SEGMENTS, self.take.checkpoints().segments) - 1)
        compiled = self._build(*span)
        size = _window_bytes(compiled)
        with self._lock:
            self.decoded_windows += 1
            if size <= CACHE_BYTES and span not in self._windows:
                self._windows[span] = (compiled, size)
                self._cached_bytes += size
                for s in range(span[0], span[1] + 1):
                    self._covering[s] = span
                while self._cached_bytes > CACHE_BYTES:
                    dropped_span, (_, dropped) = self._windows.popitem(last=False)
                    self._cached_bytes -= dropped
                    for s in range(dropped_span[0], dropped_span[1] + 1):
                        if self._covering.get(s) == dropped_span:
                            del self._covering[s]
            if not crowd or size <= CACHE_BYTES:
                self._last = (span, compiled)
        return compiled

    def key_ranges(self, s0: int, s1: int) -> list[tuple[int, int]]:
        """Per time base, the keys ``[lo, hi)`` the window of time segments ``s0 .. s1`` holds."""
        index = self.take.checkpoints()
        ranges = []
        for b, base in enumerate(self.take._bases):
            lo = 0 if s0 == 0 else max(int(index.segment_keys[b, s0]) - MARGIN, 0)
            hi = base.count if s1 == index.segments - 1 else min(int(index.segment_keys[b, s1 + 1]) + MARGIN + 1,
                                                                base.count)
            ranges.append((lo, hi))
        return ranges

    def _build(self, s0: int, s1: int) -> CompiledTake:
        """The compiled window of time segments ``s0 .. s1``: every base's keys from a few before the first
        segment's start to a few after the last one's end."""
        take = self.take
        index = take.checkpoints()
        ranges = self.key_ranges(s0, s1)
        times, decoded = {}, {}
        if self._plan is None:  # per take: the lattice channels of each base, the bones, the channel rows
            lattice: dict = {}
            for i in np.flatnonzero(take._channels[:, _CODEC] == LATTICE).tolist():
                lattice.setdefault(int(take._channels[i, _BASE]), []).append(i)
            bone_index = {name: j for j, name in enumerate(self.skeleton.names)}
            j = self.skeleton.bone_count
            slot_of = []
            for bone in take.bones():  # as CompiledTake finds each track's bone
                if bone not in bone_index:
                    raise DragonflyValidationError(f"take {take.name!r}: track for unknown bone {bone!r}")
                slot_of.append(bone_index[bone])
            self._plan = (lattice, [(row[:5], _SLOT_KIND[row[_KIND]] * j + slot_of[row[_TRACK]],
                                     Interpolation(row[_INTERP]), bool(index.normalise[i]))
                                    for i, row in enumerate(take._channels.tolist())],
                          Take(take.name, [], start=take.start, duration=take.duration, loop=take.loop))
        lattice, channel_rows, clock = self._plan
        slots: list = [None] * (3 * self.skeleton.bone_count)
        for i, (row, slot, interpolation, normalise) in enumerate(channel_rows):
            b, codec = row[3], row[4]
            lo, hi = ranges[b]
            if b not in times:
                times[b] = _base_times(take._bases[b], np.arange(lo, hi))
            tangents = (None, None)
            if codec == RAW:
                values, inner, outer = take._raw[i]
                values = values[lo:hi]
                if inner is not None:
                    tangents = (inner[lo:hi], outer[lo:hi])
            else:
                if b not in decoded:
                    decoded[b] = _decode_base(take, index, lattice[b], lo, hi)
                values = decoded[b][i]
            if normalise:  # as Channel normalises the whole decoded channel
                values = quat_normalize(values)
            slots[slot] = SlotChannel(times[b], values, interpolation, *tangents)  # (a later track of a bone wins)
        # the tables straight from the decoded arrays (no tracks kept: ``clock`` is the take's clock alone)
        compiled = CompiledTake.from_slots(clock, self.skeleton, slots)
        kernel = kernels.kernels()
        if compiled.table is not None:  # what sampling will build, now: the window's bytes count it
            if kernel is not None:
                kernel.table_arrays(compiled.table)
            else:
                compiled.table.groups  # noqa: B018 (the numpy path's frame-major groups, built on first use)
        return compiled

    # ------------------------------------------------------------------------------- CompiledTake's interface

    def local_times(self, times: np.ndarray) -> np.ndarray:
        return self.clock.local_times(times)

    def sample_local(self, local_times: np.ndarray, cache_key=None):
        groups = self.groups(local_times)
        if len(groups) == 1:
            return groups[0][1].sample_local(local_times, cache_key)
        parts = [(rows, window.sample_local(local_times[rows])) for rows, window in groups]
        first = parts[0][1]
        pose = LocalPose(*(np.empty(local_times.shape + a.shape[1:]) for a in
                           (first.translations, first.rotations, first.scales)))
        for rows, part in parts:
            pose.translations[rows], pose.rotations[rows], pose.scales[rows] = \
                part.translations, part.rotations, part.scales
        return pose

    def sample_components(self, local_times: np.ndarray, cache_key=None):
        groups = self.groups(local_times)
        if len(groups) == 1:
            return groups[0][1].sample_components(local_times, cache_key)
        parts = [(rows, window.sample_components(local_times[rows])) for rows, window in groups]
        if any(part is None for _, part in parts):
            return None
        out = tuple(np.empty(a.shape[:-1] + local_times.shape) for a in parts[0][1])
        for rows, part in parts:
            for target, source in zip(out, part):
                target[..., rows] = source
        return out

    def sample(self, times, out=None):
        times = np.asarray(times, dtype=np.float64)
        flat = self.clock.local_times(times.reshape(-1))
        groups = self.groups(flat)
        if len(groups) == 1:
            return groups[0][1].sample(times, out)
        pose = self.sample_local(flat)  # what CompiledTake.sample computes, window by window
        batch = times.shape
        pose = LocalPose(pose.translations.reshape(batch + pose.translations.shape[1:]),
                         pose.rotations.reshape(batch + pose.rotations.shape[1:]),
                         pose.scales.reshape(batch + pose.scales.shape[1:]))
        if out is not None:
            out.translations[...] = pose.translations.reshape(out.translations.shape)
            out.rotations[...] = pose.rotations.reshape(out.rotations.shape)
            out.scales[...] = pose.scales.reshape(out.scales.shape)
            return out
        return pose

    def memory_bytes(self) -> int:
        """Bytes the sampler holds beyond the take's tables: its cached windows (at most ``CACHE_BYTES``, plus the
        last window used when it was too large to keep)."""
        with self._lock:
            last = self._last
            extra = 0 if last is None or last[0] in self._windows else _window_bytes(last[1])
            return self._cached_bytes + extra


class _TableView:
    """``compiled.table`` of a :class:`CompressedSampler`: each call goes to the window its times need."""

    def __init__(self, sampler: CompressedSampler):
        self._sampler = sampler

    def __getattr__(self, name: str):
        def call(local_times, *args, **kwargs):
            table = self._sampler.window(local_times).table
            return None if table is None else getattr(table, name)(local_times, *args, **kwargs)
        return call


def _window_bytes(window: CompiledTake) -> int:
    """Bytes of the arrays a window holds: its key table's (the frame-major groups' and the kernels' too), each
    array's memory once (views count as the array they view)."""
    owners: dict[int, int] = {}

    def add(value, depth=0):
        if isinstance(value, np.ndarray):
            while isinstance(value.base, np.ndarray):
                value = value.base
            owners[id(value)] = value.nbytes
        elif depth < 3 and isinstance(value, dict):
            for item in value.values():
                add(item, depth + 1)
        elif depth < 3 and isinstance(value, (list, tuple)):
            for item in value:
                add(item, depth + 1)
    if window.table is not None:
        add(vars(window.table))
    return sum(owners.values())


def _nbytes(value, seen=None, depth: int = 0) -> int:
    """Bytes of the numpy arrays ``value`` holds (through objects, dicts, lists and tuples, each array once)."""
    seen = set() if seen is None else seen
    if id(value) in seen or depth > 6:
        return 0
    seen.add(id(value))
    if isinstance(value, np.ndarray):
        return value.nbytes if value.base is None or id(value.base) not in seen else 0
    if isinstance(value, dict):
        return sum(_nbytes(v, seen, depth + 1) for v in value.values())
    if isinstance(value, (list, tuple)):
        return sum(_nbytes(v, seen, depth + 1) for v in value)
    if hasattr(value, "__dict__") and not isinstance(value, (type, Skeleton)):
        return _nbytes(vars(value), seen, depth + 1)
    if hasattr(value, "__slots__"):
        return sum(_nbytes(getattr(value, s, None), seen, depth + 1) for s in value.__slots__)
    return 0


def _residuals(stream: np.ndarray, widths: np.ndarray, sizes: np.ndarray, low_bit: int, high: np.ndarray):
    """Residuals (uint64) of consecutive blocks starting at bit ``low_bit`` of ``stream``, with their unary parts."""
    total = int((widths * sizes).sum())
    first = low_bit // 8
    chunk = stream[first:-(-(low_bit + total) // 8)]
    skip = low_bit - 8 * first
    if skip == 0:
        low = unpack_bits(chunk, widths, sizes)
    else:
        low = unpack_bits(chunk, np.concatenate([[skip], widths]).astype(np.uint8),
                          np.concatenate([[1], sizes]).astype(np.int64))[1:]
    shift = np.repeat(widths.astype(np.uint64), sizes)
    return (high << shift) | low


def _decode_base(take: CompressedTake, index: _Index, channels: list[int], a: int, e: int) -> dict[int, np.ndarray]:
    """Values (e - a, width) of lattice ``channels`` (all on one time base) at keys ``[a, e)``: every component at
    once (:func:`_component_keys`), each from the checkpoint before ``a``, then dequantized a kind of lattice at
    once (the per-base plan of which rows are which channel's is made once per take: :func:`_base_plan`)."""
    components, groups = _base_plan(take, index, channels)
    q_of = _component_keys(take, index, components, a, e)
    # dequantize (``compressed.dequantize``'s arithmetic, element by element the same) a kind of lattice at once
    out = {}
    for n, form, members, rows in groups:
        q = np.ascontiguousarray(q_of[rows].reshape(len(members), n, e - a).transpose(0, 2, 1))  # (ch, keys, n)
        numbers = take._numbers[members].astype(np.float64)  # a float32 table holds these exactly
        steps = np.repeat(numbers[:, :1], n, axis=1)
        for k, i in enumerate(members.tolist()):
            if i in take._extra:
                steps[k] = take._extra[i][0]
        values = numbers[:, 1:1 + n][:, None, :] + q.astype(np.float64) * steps[:, None, :]
        if form == RELATIVE:
            reference = index.references(take)[members]
            for k, i in enumerate(members.tolist()):
                basis = take._extra.get(i, (None, None))[1]
                if basis is not None:
                    values[k] = in_basis(values[k], basis_matrix(basis))
            flat = values.reshape(-1, n)
            w = np.sqrt(np.maximum(0.0, 1.0 - np.einsum("ki,ki->k", flat, flat)))[:, None]
            values = quat_multiply(np.repeat(reference, e - a, axis=0),
                                   np.concatenate([flat, w], axis=1)).reshape(len(members), e - a, 4)
        for i, v in zip(members.tolist(), values):
            out[i] = v
    return out


def _base_plan(take: CompressedTake, index: _Index, channels: list[int]):
    """(components, groups) of lattice ``channels`` of one time base: their components in order, and per kind of
    lattice (width, form) the channels, their rows among the components and their lattice numbers (kept on the
    take: the same for every window)."""
    plans = take.__dict__.setdefault("_plans", {})
    key = tuple(channels)
    plan = plans.get(key)
    if plan is not None:
        return plan
    table = take._channels
    comp0 = table[channels, _COMP0].astype(np.int64)
    width = np.where(table[channels, _FORM] == RELATIVE, 3, _WIDTHS[table[channels, _KIND]]).astype(np.int64)
    components = np.concatenate([np.arange(c, c + n) for c, n in zip(comp0, width)]) if channels else \
        np.zeros(0, np.int64)
    offsets = np.concatenate([[0], np.cumsum(width)])
    forms = table[channels, _FORM]
    groups = []
    for n in np.unique(width).tolist():
        for form in (0, RELATIVE):
            group = np.flatnonzero((width == n) & (forms == form))
            if not len(group):
                continue
            rows = (offsets[group][:, None] + np.arange(n)[None, :]).reshape(-1)
            groups.append((n, form, _small_int(np.asarray(channels)[group]), _small_int(rows)))
    plan = (_small_int(components), groups)
    plans[key] = plan
    return plan


def _component_keys(take: CompressedTake, index: _Index, comps: np.ndarray, a: int, e: int) -> np.ndarray:
    """Lattice indices (components, e - a) int64 of components ``comps`` (one time base, any prediction orders)
    at keys ``[a, e)``, decoded from the checkpoint before ``a``: one pass for all of them (columns are keys
    ``start .. e - 1``: a component of order o has its residual j at key j + o)."""
    spacing = index.spacing
    h = a // spacing
    start = h * spacing
    m, n = len(comps), e - start
    first = index.first.astype(np.int64)
    rows = first[comps] + h
    orders = take._orders[comps].astype(np.int64)
    # the first residual each row reads: the checkpoint's (start - order); from key 0, residual 0 (keys before
    # the order come from the initial values; the columns past a row's residuals are not used)
    r0 = np.maximum(start - orders, 0)
    kernel = kernels.kernels()
    if kernel is not None and n > 0 and m:
        return _component_keys_compiled(kernel, take, index, comps, orders, rows, r0, h, start, a, e)
    if n > 0 and m:
        starts = _block_starts(take)
        widths_all = take._widths()
        block = starts[comps].astype(np.int64)[:, None] + (r0[:, None] + np.arange(n)[None, :]) // BLOCK
        w = widths_all[np.minimum(block, max(len(widths_all) - 1, 0))].astype(np.int64) if len(widths_all) else \
            np.zeros((m, n), np.int64)
        pos = np.cumsum(w, axis=1)
        pos -= w
        # the checkpoint's bit in the residual stream: the component's first bit, then its full blocks before
        w0 = np.minimum(starts[comps].astype(np.int64) + r0 // BLOCK, max(len(widths_all) - 1, 0))
        before = np.concatenate([[0], np.cumsum(widths_all, dtype=np.int64)])
        pos += (index.low[comps] + BLOCK * (before[w0] - before[starts[comps]])
                + (r0 % BLOCK) * (widths_all[w0].astype(np.int64) if len(widths_all) else 0))[:, None]
        low = _gather_words(take, take._sizes[0], pos, w)
        # unary parts: the first n one bits of each component's span from the checkpoint, found byte by byte (the
        # ones each byte holds, their running count, the byte holding the k-th one and its place in that byte)
        unary = take._unary()
        u0 = index.bits[rows].astype(np.int64)
        end_rows = first[comps] + np.minimum(-(-e // spacing), first[comps + 1] - first[comps])
        u1 = np.where(end_rows < len(index.bits), index.bits[np.minimum(end_rows, len(index.bits) - 1)],
                      8 * len(unary)).astype(np.int64)
        first_byte = u0 >> 3
        span = max(int(((u1 + 7 >> 3) - first_byte).max()), 1)
        byte = first_byte[:, None] + np.arange(span)[None, :]
        bytes_ = take._buffer[take._sizes[0] + take._sizes[1] + np.minimum(byte, len(unary))]  # (m, span)
        bytes_[:, 0] &= (0xFF << (u0 & 7)).astype(np.uint8)  # before the first bit
        end_byte, end_bit = u1 >> 3, u1 & 7
        inside = byte < end_byte[:, None]
        last = byte == end_byte[:, None]
        bytes_[last] &= np.repeat(((1 << end_bit) - 1).astype(np.uint8), last.sum(axis=1))
        bytes_[~inside & ~last] = 0
        counts = np.cumsum(_POPCOUNT[bytes_], axis=1, dtype=np.int64)  # (m, span) ones up to each byte
        counts += (np.arange(m, dtype=np.int64) * (8 * span + 1))[:, None]  # rows apart: one sorted run
        target = (np.arange(m, dtype=np.int64) * (8 * span + 1))[:, None] + np.arange(1, n + 1)[None, :]
        flat = np.minimum(np.searchsorted(counts.reshape(-1), target.reshape(-1)), m * span - 1).reshape(m, n)
        within = target - np.where(flat % span > 0, counts.reshape(-1)[np.maximum(flat - 1, 0)],
                                   (np.arange(m, dtype=np.int64) * (8 * span + 1))[:, None])  # 1 .. 8
        chosen = bytes_.reshape(-1)[flat]
        closing = 8 * (flat % span) + _SELECT[chosen, np.clip(within - 1, 0, 7)] - (u0 & 7)[:, None]
        high = np.diff(closing, axis=1, prepend=-1) - 1
        with np.errstate(over="ignore", invalid="ignore"):
            residuals = (high.astype(np.uint64) << w.astype(np.uint64)) | low
    else:
        residuals = np.zeros((m, max(n, 0)), dtype=np.uint64)
    q = np.empty((m, max(n, 0)), dtype=np.int64)
    zero = orders == 0
    q[zero] = residuals[zero].astype(np.int64)
    predicted = np.flatnonzero(~zero)
    if len(predicted) and n > 0:
        res = residuals[predicted]
        signed = (res >> np.uint64(1)).astype(np.int64) ^ -(res & np.uint64(1)).astype(np.int64)
        o = orders[predicted]
        initial = take._initial[comps[predicted]].astype(np.int64)
        if start == 0:  # key-aligned: residual j at key j + o (the columns before hold no residual)
            for k in (1, 2):
                sel = o == k
                if sel.any():
                    shifted = np.zeros_like(signed[sel])
                    shifted[:, k:] = signed[sel][:, :n - k]
                    signed[sel] = shifted
            q_prev = np.where(o == 2, initial[:, 0] - initial[:, 1], initial[:, 0])
            d_prev = initial[:, 1]
        else:
            state = index.state[first[comps[predicted]] - comps[predicted] + h - 1].astype(np.int64)
            q_prev, d_prev = state[:, 0], state[:, 1]
        with np.errstate(over="ignore"):
            second = np.flatnonzero(o == 2)
            if len(second):  # the first differences
                steps = np.cumsum(signed[second], axis=1)
                steps += d_prev[second][:, None]
                signed[second] = steps
            values = np.cumsum(signed, axis=1)
            values += q_prev[:, None]
        q[predicted] = values
    return q[:, a - start:e - start]


_POPCOUNT = np.unpackbits(np.arange(256, dtype=np.uint8)[:, None], axis=1).sum(axis=1).astype(np.uint8)
# _SELECT[b, k]: the place (0..7, LSB first) of the k-th one bit of byte b (0 when b has fewer ones)
_SELECT = np.zeros((256, 8), dtype=np.int64)
for _b in range(256):
    _places = [i for i in range(8) if _b >> i & 1]
    _SELECT[_b, :len(_places)] = _places
del _b, _places


def _component_keys_compiled(kernel, take, index, comps, orders, rows, r0, h, start, a, e) -> np.ndarray:
    """:func:`_component_keys` by the numba kernel (``lattice_keys``): the same integers, one residual at a time."""
    starts = _block_starts(take).astype(np.int64)
    widths_all = take._widths()
    first = index.first.astype(np.int64)
    w0 = np.minimum(starts[comps] + r0 // BLOCK, max(len(widths_all) - 1, 0))
    before = np.concatenate([[0], np.cumsum(widths_all, dtype=np.int64)])
    low0 = index.low[comps].astype(np.int64) + BLOCK * (before[w0] - before[starts[comps]]) + \
        (r0 % BLOCK) * (widths_all[w0].astype(np.int64) if len(widths_all) else 0)
    initial = take._initial[comps].astype(np.int64).reshape(-1, 2)
    if start == 0:
        q_prev, d_prev = initial[:, 0].copy(), initial[:, 1].copy()
    else:
        state = index.state[np.maximum(first[comps] - comps + h - 1, 0)].astype(np.int64).reshape(-1, 2)
        q_prev, d_prev = state[:, 0].copy(), state[:, 1].copy()
    out = np.empty((len(comps), e - start), dtype=np.int64)
    w, stream = take._sizes[0], take._sizes[1]
    kernel.lattice_keys(take._buffer, w, w + stream, 8 * take._sizes[2], widths_all, starts[comps], r0, low0,
                        index.bits[rows].astype(np.int64), orders, q_prev, d_prev, start == 0, BLOCK, out)
    return out[:, a - start:e - start]


def _gather_words(take: CompressedTake, first: int, pos: np.ndarray, widths: np.ndarray) -> np.ndarray:
    """The ``widths``-bit fields (uint64) at bit offsets ``pos`` of the take's buffer from byte ``first`` (the
    residual stream), LSB first: one unaligned 8-byte word each (a field is at most 31 bits)."""
    words = take._words(first)
    if len(words) == 0:
        return np.zeros(pos.shape, dtype=np.uint64)
    # (a component without residuals reads nothing: its columns are not used, and its offsets may lie outside)
    word = words[np.clip(pos >> 3, 0, len(words) - 1)].copy().view("<u8")[..., 0]
    word >>= (pos & 7).astype(np.uint64)
    return word & ((np.uint64(1) << widths.astype(np.uint64)) - np.uint64(1))


def _block_starts(take: CompressedTake) -> np.ndarray:
    """The first residual block of each lattice component (blocks are laid out component after component)."""
    starts = take.__dict__.get("_block_starts")
    if starts is None:
        counts = lattice_counts_of(take)
        starts = _small_int(np.concatenate([[0], np.cumsum(-(-counts // BLOCK))]))
        take._block_starts = starts
    return starts


def lattice_counts_of(take: CompressedTake) -> np.ndarray:
    """Residuals per lattice component of ``take`` (as :func:`~.compressed.lattice_counts` of its encoding)."""
    base_counts = np.array([b.count for b in take._bases], dtype=np.int64)
    lattice = take._channels[take._channels[:, _CODEC] == LATTICE]
    n = np.where(lattice[:, _FORM] == RELATIVE, 3, [CHANNEL_WIDTH[_KINDS[k]] for k in lattice[:, _KIND]]) \
        if len(lattice) else np.zeros(0, np.int64)
    keys = np.repeat(base_counts[lattice[:, _BASE]], n.astype(np.int64))
    return np.maximum(keys - take._orders.astype(np.int64), 0)


__all__ = ["CACHE_BYTES", "CHECKPOINT", "CROWD_SEGMENTS", "FORWARD_SEGMENTS", "MARGIN", "SEGMENT", "CompressedSampler", "CompressedTake", "lazy_take"]
