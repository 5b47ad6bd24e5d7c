"""Playing a compressed take without decoding it whole: :class:`CompressedTake` and its sampler.

A :class:`CompressedTake` holds its encoding as one byte buffer and no per-channel objects: the lattice numbers
(float32 when they are a record's), a narrow int table (channels; per lattice component its prediction order and
initial values; the names' ends), the time bases, verbatim channels' values and the parts' file offsets (float64),
the block widths (4 bits each when they fit), the bit streams and the bone names: about the stored record's bytes
(``memory_bytes``). Loading checks the structure only (counts, sizes and offsets against the bytes, in
``formats.dfly`` and :func:`~.compressed.check_structure`); the contents (unary parts, lattice ranges, key times) are
checked when the take is first sampled, which walks the streams once and keeps a *checkpoint* per component every
``CHECKPOINT`` keys (its bit in the unary parts and the prediction state; its bit in the residual stream follows
from the component's first bit and the blocks' widths).
``tracks`` decodes every key (once) for the jobs that want keys (editing, exporting).

``sample`` and ``sample_palette`` never ask for the tracks: :func:`~.sampling.compile_take` calls
:meth:`CompressedTake.compile_for`, a :class:`CompressedSampler`. The take's clock is cut into time segments of
about ``SEGMENT`` keys of its densest time base; the times of a request fall in segments ``s0 .. s1``, whose keys
(with a margin of a few keys each side) are decoded from the checkpoints before them into an ordinary compiled take
of just those keys (a *window*; on the numpy path without the flat per-key arrays only the numba kernels read),
kept in an LRU cache bounded by ``CACHE_BYTES``. Each interval's result depends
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
    TimeBase,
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
    unpack_bits,
)
from .errors import DragonflyError, DragonflyFormatError, DragonflyValidationError
from .sampling import CompiledTake, LocalPose, SlotChannel
from .skeleton import Skeleton
from .transforms import quat_multiply, quat_normalize

#: keys between two checkpoints of a component (a window is decoded from the checkpoint before it)
CHECKPOINT = 128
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
_LOCKS = threading.Lock()  # makes a take's own lock on first use
_KINDS = ("translation", "rotation", "scale")
_KIND_CODE = {kind: i for i, kind in enumerate(_KINDS)}
_WIDTHS = np.array([CHANNEL_WIDTH[kind] for kind in _KINDS])
_SLOT_KIND = (1, 0, 2)  # a compiled take's slots: rotations, translations, scales
# columns of the channel table: track, kind, interpolation, time base, codec, lattice form, first lattice component,
# first number (a lattice's in ``_floats``, a verbatim channel's values in ``_wide``), flags
_TRACK, _KIND, _INTERP, _BASE, _CODEC, _FORM, _COMP0, _NUM0, _FLAGS = range(9)
_COLUMNS = 9
_STEPS, _BASIS = 1, 2  # flags: one step per component, a basis
# The take holds one byte buffer: ``_wide`` (float64), ``_floats`` (the lattice numbers, float32 or float64),
# ``_channels`` (the channel table) and ``_ints`` (per lattice component its order and initial values, the names'
# ends), the last two in the narrowest int type that holds them, each part padded to 8 bytes; then the block widths,
# the residual low bits, the unary parts, 8 zero bytes and the bone names. ``_wide`` starts with: the codec's
# tolerance and distance; channels, lattice components, time bases; blocks, the bytes of block widths, of residuals,
# of unary parts, of names; the least of the parts' file offsets (-1: none known); the numbers ``_wide`` holds; the
# numbers and type (``_TYPES``) of ``_floats``, ``_channels``, ``_ints`` and the file offsets (from the least); then a
# row per time base:
_HEAD = 20
_TYPES = (np.uint8, np.int16, np.uint16, np.int32, np.int64, np.float32, np.float64)
_BASE_ROW = 5  # kind, count, start, step, first extra number (indices or times; -1: none)


def _small_int(values: np.ndarray) -> np.ndarray:
    """``values`` as int32 when every one fits, int64 otherwise (the tables' bytes)."""
    values = np.asarray(values, dtype=np.int64)
    if values.size == 0 or (values.min() >= -2 ** 31 and values.max() < 2 ** 31):
        return values.astype(np.int32)
    return values


def _narrow_int(values: np.ndarray, unsigned: bool = False) -> np.ndarray:
    """``values`` in the narrowest of int16, int32, int64 that holds every one (uint16 too when ``unsigned``)."""
    values = np.asarray(values, dtype=np.int64)
    if values.size == 0 or (values.min() >= -2 ** 15 and values.max() < 2 ** 15):
        return values.astype(np.int16)
    if unsigned and values.min() >= 0 and values.max() < 2 ** 16:
        return values.astype(np.uint16)
    return _small_int(values)


def _rotation32(rotation: np.ndarray) -> bool:
    """Whether unit quaternion ``rotation`` is :func:`~.compressed.reference_from_float32` of its float32 numbers
    (what a record stores of a reference rotation or a basis)."""
    rotation = np.asarray(rotation, dtype=np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        return bool(np.array_equal(reference_from_float32(rotation.astype(np.float32)), rotation))


def _float32_exact(values) -> bool:
    values = np.asarray(values, dtype=np.float64)
    with np.errstate(over="ignore"):
        return bool(np.array_equal(values.astype(np.float32).astype(np.float64), values))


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
        self._store(encoded, locations)
        self._locations = None if locations is None else fail  #: the reader's error builder (the offsets: _wide)
        self._index = None
        self._decoded = None
        self._lock = None  # made on first use (_guard)
        if duration is None:
            ends = [float(self._times_of(b, [c - 1])[0]) if c else float("-inf")
                    for b, c in enumerate(self._base_counts().tolist())]
            duration = max(0.0, max(ends, default=float(start)) - float(start))
        self._decoded = []  # Take's own checks see no tracks (the encoding's were checked above)
        metadata = {} if metadata is None else metadata if type(metadata) is dict else dict(metadata)
        Take.__init__(self, name, [], start=start, duration=duration, loop=loop, metadata=metadata)
        self._decoded = None

    # ------------------------------------------------------------------------------------ the tables

    def _store(self, encoded: EncodedTake, locations: dict | None = None) -> None:
        """Keep ``encoded`` as a few flat arrays and no per-channel objects: one byte buffer (block widths, two per
        byte when they fit 4 bits; residual low bits; unary parts), one narrow int table (channel rows, component
        rows: prediction order and initial values, the bone names' ends), the lattice numbers in one flat array
        (float32 when every number is one the records store: steps, bases, rotations as
        :func:`~.compressed.reference_from_float32` of four float32), and one float64 array (the codec's numbers,
        a row per time base and its indices or times, the verbatim channels' values, the parts' offsets in the
        file for the errors first sampling raises: ``locations``)."""
        names = [track.bone.encode("utf-8") for track in encoded.tracks]
        lattice = [code for track in encoded.tracks for code in track.channels if code.codec != RAW]
        single = all(_float32_exact(np.ravel(code.step)) and _float32_exact(code.base)
                     and (code.form != RELATIVE or _rotation32(code.reference))
                     and (code.basis is None or _rotation32(code.basis)) for code in lattice)
        wide = [np.zeros(_HEAD)]
        extras = []
        at = _HEAD + _BASE_ROW * len(encoded.time_bases)
        for base in encoded.time_bases:
            extra = base.indices if base.kind in INDEXED_KINDS else base.times if base.kind == EXPLICIT else None
            wide.append(np.array([base.kind, base.count, base.start, base.step, -1 if extra is None else at]))
            if extra is not None:
                extras.append(np.asarray(extra, dtype=np.float64).reshape(-1))
                at += len(extras[-1])
        wide.extend(extras)
        rows, numbers, components, orders = [], [], [], []
        floats = 0
        for t, track in enumerate(encoded.tracks):
            for code in track.channels:
                row = [t, _KIND_CODE[code.kind], int(code.interpolation), code.time_base, code.codec, 0, 0, 0, 0]
                if code.codec == RAW:
                    row[_NUM0] = at
                    for part in (code.values, code.in_tangents, code.out_tangents):
                        if part is not None:
                            wide.append(np.asarray(part, dtype=np.float64).reshape(-1))
                            at += len(wide[-1])
                else:
                    n = code.components
                    steps = np.ravel(np.asarray(code.step, dtype=np.float64))
                    flags = (_STEPS if np.ndim(code.step) else 0) | (0 if code.basis is None else _BASIS)
                    parts = [np.broadcast_to(steps, (n,)) if flags & _STEPS else steps[:1],
                             np.asarray(code.base, dtype=np.float64)]
                    for rotation in (code.reference if code.form == RELATIVE else None, code.basis):
                        if rotation is not None:
                            rotation = np.asarray(rotation, dtype=np.float64)
                            parts.append(rotation.astype(np.float32).astype(np.float64) if single else rotation)
                    row[_FORM], row[_COMP0], row[_NUM0], row[_FLAGS] = code.form, len(components), floats, flags
                    numbers.extend(parts)
                    floats += sum(len(part) for part in parts)
                    initial = np.asarray(code.initial, dtype=np.int64).reshape(n, 2)
                    components.extend(zip(*initial.T.tolist()))
                    orders.extend(np.asarray(code.orders, dtype=np.int64).tolist())
                rows.append(row)
        ends = np.cumsum([len(n) for n in names], dtype=np.int64)
        located, places = -1, np.zeros(0, np.int16)
        if locations is not None:  # (from the least known offset, -1: unknown, in the narrowest int type)
            labels = [f"bone {track.bone!r} {code.kind}" for track in encoded.tracks for code in track.channels]
            labels += [f"time base {b}" for b in range(len(encoded.time_bases))] + ["residuals", "unary parts"]
            places = np.array([locations.get(label, -1) for label in labels], dtype=np.int64)
            known = places >= 0
            located = int(places[known].min()) if known.any() else 0
            places = _narrow_int(np.where(known, places - located, -1))
        table = np.concatenate([np.array(rows, dtype=np.int64).reshape(-1), np.array(orders, dtype=np.int64)])
        table = table.astype(np.uint8) if not len(table) or table.max() < 256 else _narrow_int(table, unsigned=True)
        ints = _narrow_int(np.concatenate([np.array(components, dtype=np.int64).reshape(-1), ends]))
        floats = np.concatenate(numbers).astype(np.float32 if single else np.float64) if numbers else \
            np.zeros(0, np.float32)
        wide = np.concatenate(wide)
        widths = np.asarray(encoded.widths, dtype=np.uint8)
        packed = len(widths) and int(widths.max()) < 16
        if packed:  # two 4-bit widths per byte (the first in the low half)
            pairs = np.zeros(2 * (-(-len(widths) // 2)), np.uint8)
            pairs[:len(widths)] = widths
            widths = pairs[0::2] | (pairs[1::2] << 4)
        names = b"".join(names)
        wide[:11] = [encoded.tolerance, encoded.distance, len(rows), len(components), len(encoded.time_bases),
                     len(encoded.widths), len(widths), len(encoded.stream), len(encoded.unary), len(names), located]
        wide[11:_HEAD] = [len(wide), *(v for part in (floats, table, ints, places)
                                       for v in (len(part), _TYPES.index(part.dtype.type)))]

        def aligned(array):
            data = array.view(np.uint8).reshape(-1)
            return np.concatenate([data, np.zeros(-len(data) % 8, np.uint8)])

        # 8 zero bytes after the unary parts: a window reads any bit field as one unaligned 8-byte word
        self._buffer = np.concatenate([aligned(wide), aligned(floats), aligned(table), aligned(ints), aligned(places),
                                       widths,
                                       np.asarray(encoded.stream, np.uint8), np.asarray(encoded.unary, np.uint8),
                                       np.zeros(_PAD, np.uint8), np.frombuffer(names, np.uint8)])

    @property
    def _wide(self) -> np.ndarray:
        """float64: the head, the time bases, verbatim channels' values."""
        count = int(self._buffer[8 * 11:8 * 12].view(np.float64)[0])
        return self._buffer[:8 * count].view(np.float64)

    def _table_at(self) -> tuple[int, int, int, int, int, int, int]:
        """Byte offsets in the buffer of ``_floats``, ``_channels``, ``_ints``, the parts' file offsets, the block
        widths, the residuals, the unary parts."""
        head = self._buffer[:8 * _HEAD].view(np.float64).tolist()
        at = [8 * int(head[11])]
        for k in (12, 14, 16, 18):
            at.append(at[-1] + -(-int(head[k]) * np.dtype(_TYPES[int(head[k + 1])]).itemsize // 8) * 8)
        return (*at, at[4] + int(head[6]), at[4] + int(head[6]) + int(head[7]))

    def _part(self, k: int) -> np.ndarray:
        """Part ``k`` of the buffer: 0 ``_floats``, 1 the channel table, 2 ``_ints``, 3 the parts' file offsets
        (from the least, ``_wide[10]``)."""
        head = self._buffer[8 * (12 + 2 * k):8 * (14 + 2 * k)].view(np.float64).tolist()
        at = self._table_at()[k]
        kind = _TYPES[int(head[1])]
        return self._buffer[at:at + int(head[0]) * np.dtype(kind).itemsize].view(kind)

    @property
    def _floats(self) -> np.ndarray:
        return self._part(0)

    @property
    def _ints(self) -> np.ndarray:
        return self._part(2)

    @property
    def _counts(self) -> tuple[int, int, int]:
        """(channels, lattice components, time bases)."""
        return tuple(int(v) for v in self._wide[2:5].tolist())

    @property
    def _sizes(self) -> tuple[int, int, int, int]:
        """(blocks, the buffer's bytes of block widths, of residuals, of unary parts): the buffer's parts."""
        return tuple(int(v) for v in self._wide[5:9].tolist())

    def _end(self) -> int:
        """The end of the unary parts in the buffer (the pad and the names follow)."""
        return len(self._buffer) - _PAD - int(self._buffer[8 * 9:8 * 10].view(np.float64)[0])

    def _location(self, i: int) -> int:
        """File offset of part ``i`` (channels, time bases, the residuals, the unary parts), -1: unknown."""
        located = int(self._wide[10])
        place = -1 if located < 0 else int(self._part(3)[i])
        return -1 if place < 0 else located + place

    # (views of the buffer's parts: made when asked, so the take holds one array)
    @property
    def _channels(self) -> np.ndarray:
        """(channels, 9) the channel table (``_TRACK`` .. ``_FLAGS``)."""
        return self._part(1)[:_COLUMNS * self._counts[0]].reshape(-1, _COLUMNS)

    @property
    def _orders(self) -> np.ndarray:
        """(components,) each lattice component's prediction order (after the channel table)."""
        return self._part(1)[_COLUMNS * self._counts[0]:]

    @property
    def _initial(self) -> np.ndarray:
        """(components, 2) each lattice component's initial values."""
        return self._ints[:2 * self._counts[1]].reshape(-1, 2)

    @property
    def _name_ends(self) -> np.ndarray:
        return self._ints[2 * self._counts[1]:]

    def _base_counts(self) -> np.ndarray:
        """(bases,) int64 keys per time base."""
        return self._wide[_HEAD + 1:_HEAD + _BASE_ROW * self._base_total():_BASE_ROW].astype(np.int64)

    def _base_total(self) -> int:
        return self._counts[2]

    def _times_of(self, b: int, keys: np.ndarray) -> np.ndarray:
        """Key times of time base ``b`` at key indices ``keys``: the very numbers ``TimeBase.materialise`` gives
        there."""
        kind, _, start, step, extra = self._wide[_HEAD + _BASE_ROW * b:_HEAD + _BASE_ROW * (b + 1)].tolist()
        kind, keys = int(kind), np.asarray(keys, dtype=np.int64)
        if kind == EXPLICIT:
            return self._wide[int(extra) + keys]
        n = self._wide[int(extra) + keys] if kind in INDEXED_KINDS else keys.astype(np.float64)
        if kind in (UNIFORM, 1):  # UNIFORM, GRID
            return start + step * n
        return (start + n) / step

    @property
    def _bases(self) -> list:
        """The time bases (:class:`~.compressed.TimeBase`), made when asked."""
        out = []
        for b in range(self._base_total()):
            kind, count, start, step, extra = self._wide[_HEAD + _BASE_ROW * b:_HEAD + _BASE_ROW * (b + 1)].tolist()
            kind, count, extra = int(kind), int(count), int(extra)
            base = TimeBase(kind, count, start, step)
            if kind in INDEXED_KINDS:
                base.indices = self._wide[extra:extra + count].astype(np.uint32)
            elif kind == EXPLICIT:
                base.times = self._wide[extra:extra + count].copy()
            out.append(base)
        return out

    def _raw_channel(self, i: int) -> tuple:
        """(values, in tangents, out tangents) (keys, width) of verbatim channel ``i`` (views of ``_wide``)."""
        row = self._channels[i]
        keys = int(self._wide[_HEAD + _BASE_ROW * int(row[_BASE]) + 1])
        width = CHANNEL_WIDTH[_KINDS[row[_KIND]]]
        at, size = int(row[_NUM0]), keys * width
        values = self._wide[at:at + size].reshape(keys, width)
        if row[_INTERP] != Interpolation.CUBICSPLINE:
            return values, None, None
        return (values, self._wide[at + size:at + 2 * size].reshape(keys, width),
                self._wide[at + 2 * size:at + 3 * size].reshape(keys, width))

    def _widths(self) -> np.ndarray:
        """(blocks,) uint8 the residual blocks' widths (unpacked when the buffer holds them two per byte)."""
        blocks, held = self._sizes[:2]
        at = self._table_at()[4]
        if blocks == held:
            return self._buffer[at:at + blocks]
        packed = self._buffer[at:at + held]
        out = np.empty(2 * held, np.uint8)
        np.bitwise_and(packed, 15, out=out[0::2])
        np.right_shift(packed, 4, out=out[1::2])
        return out[:blocks]

    def _stream(self) -> np.ndarray:
        stream, unary = self._table_at()[5:]
        return self._buffer[stream:unary]

    def _unary(self) -> np.ndarray:
        return self._buffer[self._table_at()[6]:self._end()]

    def _words(self, first: int) -> np.ndarray:
        """Overlapping unaligned little-endian uint64 view of the buffer from byte ``first``: word k is bytes
        k .. k + 7."""
        count = max(self._end() + 1 - first, 0)
        return np.ndarray((count,), dtype="<u8", buffer=self._buffer, offset=first, strides=(1,))

    def _lattice(self, i: int) -> SimpleNamespace:
        """Channel ``i``'s lattice numbers as the decoder's ``dequantize`` wants them (float64)."""
        row = self._channels[i].tolist()
        form, flags = row[_FORM], row[_FLAGS]
        n = 3 if form == RELATIVE else CHANNEL_WIDTH[_KINDS[row[_KIND]]]
        steps = n if flags & _STEPS else 1
        length = steps + n + (4 if form == RELATIVE else 0) + (4 if flags & _BASIS else 0)
        numbers = self._floats[row[_NUM0]:row[_NUM0] + length]
        single = numbers.dtype == np.float32

        def rotation(at):
            part = numbers[at:at + 4]
            return reference_from_float32(part) if single else part.astype(np.float64)

        step = numbers[:n].astype(np.float64) if flags & _STEPS else float(numbers[0])
        reference = rotation(steps + n) if form == RELATIVE else None
        basis = rotation(length - 4) if flags & _BASIS else None
        return SimpleNamespace(form=form, step=step, base=numbers[steps:steps + n].astype(np.float64),
                               reference=reference, basis=basis, components=n)

    def _encoding(self) -> EncodedTake:
        """The :class:`EncodedTake` the tables stand for (the same numbers the take was built from)."""
        tracks = [EncodedTrack(bone, []) for bone in self.bones()]
        orders, initial = self._orders, self._initial
        for i, row in enumerate(self._channels.tolist()):
            t, kind, interpolation, base, codec, form, comp0 = row[:_NUM0]
            code = ChannelCode(_KINDS[kind], Interpolation(interpolation), base, codec)
            if codec == RAW:
                code.values, code.in_tangents, code.out_tangents = (None if a is None else a.copy()
                                                                    for a in self._raw_channel(i))
            else:
                lattice = self._lattice(i)
                n = lattice.components
                code.form, code.step, code.base, code.reference = form, lattice.step, lattice.base, lattice.reference
                code.basis = lattice.basis
                code.orders = orders[comp0:comp0 + n].astype(np.uint8)
                code.initial = initial[comp0:comp0 + n].astype(np.int64)
            tracks[t].channels.append(code)
        tolerance, distance = self._wide[:2].tolist()
        return EncodedTake(tracks, self._bases, self._widths().copy(), self._stream().copy(),
                           self._unary().copy(), tolerance, distance)

    # ------------------------------------------------------------------------------------ the Take interface

    @property
    def tracks(self):
        if self._decoded is None:
            with self._guard():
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
        counts = self._base_counts()
        return int(counts[self._channels[:, _BASE]].sum())

    def bones(self) -> list[str]:
        """The animated bones' names, in track order (without decoding the keys)."""
        ends = self._name_ends.tolist()
        names = self._buffer[self._end() + _PAD:].tobytes()
        return [names[a:b].decode("utf-8") for a, b in zip([0, *ends[:-1]], ends)]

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
        """Bytes of the take's buffer (all its numpy data) and, once sampled, of its index and per-base plans."""
        total = self._buffer.nbytes
        if self._index is not None:
            total += sum(a.nbytes for a in self._index.arrays())
        plans = {} if self._index is None else self._index.plans
        for components, groups in plans.values():  # the windows' per-base plans
            total += components.nbytes + sum(g[2].nbytes + g[3].nbytes + g[4].nbytes + g[5].nbytes
                                             + 72 * len(g[6]) for g in groups)
        return total

    def __getstate__(self):
        state = dict(self.__dict__)
        state.pop("_lock", None)
        state["_compiled"] = None
        state["_index"] = None  # (the copy builds its own on first sampling)
        state["_locations"] = None  # (its error builder is the reader's; a copy's errors name the part only)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._lock = None

    def _guard(self) -> threading.RLock:
        """The take's lock (decoding, the index), made on first use."""
        lock = self._lock
        if lock is None:
            with _LOCKS:
                if self._lock is None:
                    self._lock = threading.RLock()
                lock = self._lock
        return lock

    # ------------------------------------------------------------------------------------ checking, the index

    def checkpoints(self) -> _Index:
        """Check every stream (raising :class:`DragonflyFormatError` naming the part, as the decoder does) and keep
        the checkpoints the sampler decodes from (once)."""
        if self._index is None:
            with self._guard():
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
        return _location_error(self, str(error))


def _location_error(take: CompressedTake, message: str) -> DragonflyFormatError:
    """The reader's error (``take._locations(message, offset)``) for first sampling's ``message``, at the byte
    offset in the file of the part it names: a channel, a time base, the residual stream or the unary parts."""
    channels, _, bases = take._counts
    offset = -1
    if message.startswith("bone "):  # the eager decoder's name of a channel
        labels = [_channel_name(take, i).split(" ", 2)[2] for i in range(channels)]
        named = [i for i, label in enumerate(labels) if message.startswith(f"{label}:")]
        offset = take._location(named[0]) if named else -1
    elif message.startswith("residuals:"):
        offset = take._location(channels + bases)
    elif message.startswith("unary parts:"):
        offset = take._location(channels + bases + 1)
    elif message.startswith("time base "):
        b = message[len("time base "):].split(":")[0]
        offset = take._location(channels + int(b)) if b.isdigit() and int(b) < bases else -1
    elif message.startswith("channel #"):
        i = message[len("channel #"):].split(" ")[0]
        offset = take._location(int(i)) if i.isdigit() and int(i) < channels else -1
        message = message.split(" ", 2)[2]  # the channel's name follows its number
    offset = take._location(channels + bases) if offset < 0 else offset
    return take._locations(f"take {take.name!r}: {message}", offset)


def lazy_take(encoded: EncodedTake, name: str, start: float = 0.0, duration: float | None = None, loop=0,
              metadata: dict | None = None, locations: dict | None = None, fail=None) -> CompressedTake:
    """A :class:`CompressedTake` of ``encoded`` (structure checked; the streams are checked on first sampling).

    ``locations`` (``{"bone 'hip' rotation": offset, "time base 0": offset, "residuals": offset, ...}``) and
    ``fail(message, offset)`` make the errors first sampling raises name the byte offset in the file."""
    return CompressedTake(name, start, duration, LoopMode(loop), metadata, encoded=encoded, locations=locations,
                          fail=fail)


class _Index:
    """What first sampling keeps: per component its checkpoints' bit offsets in both streams, the prediction
    state at each checkpoint after the first, and the time segments' key ranges per time base."""

    __slots__ = ("_references", "bits", "block_starts", "first", "length", "low", "normalise", "plans",
                 "segment_keys", "segments", "spacing", "state", "t0", "unary0")

    def __init__(self, first, bits, state, segment_keys, t0, length, segments, normalise, spacing, low, unary0):
        self.low = low  #: (components,) bit of each component's first residual in ``stream`` (the blocks' widths
        #: give the bit of any residual from it)
        self.spacing = spacing  #: keys between two checkpoints (``CHECKPOINT`` when the index was built)
        self.first = first  #: (components + 1,) row of each component's first checkpoint in ``bits``
        self.bits = bits  #: (rows,) bit offset of each checkpoint's first residual from its component's first
        self.unary0 = unary0  #: (components + 1,) bit offset in ``unary`` of each component's first residual (and
        #: the end of the last one's)
        self.state = state  #: (q, q - q_prev) (rows - components,) each at the key before checkpoints 1, 2, ...
        #: (``bits`` and both of ``state`` in the narrowest int type that holds them)
        self.segment_keys = segment_keys  #: (bases, segments + 1) last key at or before each segment's start
        self.t0, self.length, self.segments = t0, length, segments
        self.normalise = normalise  #: (channels,) bool: rotation channels whose decoded keys are normalised
        self._references = None
        self.plans: dict = {}  #: the window builds' per-base plans (:func:`_base_plan`)
        self.block_starts = None  #: each lattice component's first residual block (:func:`_block_starts`)

    def references(self, take: CompressedTake) -> np.ndarray:
        """(channels, 4) float64: each RELATIVE lattice channel's reference rotation (as the decoder has it)."""
        if self._references is None:
            table = take._channels
            refs = np.zeros((len(table), 4))
            for i in np.flatnonzero((table[:, _CODEC] == LATTICE) & (table[:, _FORM] == RELATIVE)).tolist():
                refs[i] = take._lattice(i).reference
            self._references = refs
        return self._references

    def states(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(q, q - q_prev) int64 at the key before the checkpoints of ``state`` rows ``rows``."""
        return self.state[0][rows].astype(np.int64), self.state[1][rows].astype(np.int64)

    def unary_bits(self, comps: np.ndarray, h: int) -> np.ndarray:
        """(len(comps),) int64 bit offset in ``unary`` of components ``comps``' checkpoint ``h`` (past a
        component's last checkpoint: the end of its unary parts)."""
        first = self.first[comps].astype(np.int64)
        count = self.first[comps + 1].astype(np.int64) - first
        inside = h < count
        bits = self.unary0[comps + 1].astype(np.int64)
        bits[inside] = self.unary0[comps[inside]] + self.bits[first[inside] + h].astype(np.int64)
        return bits

    def arrays(self):
        return (self.first, self.bits, *self.state, self.segment_keys, self.normalise, self.low, self.unary0) + \
            tuple(a for a in (self._references, self.block_starts) if a is not None)


def _build_index(take: CompressedTake) -> _Index:
    """Walk the streams once: check every lattice channel (as the eager decoder does) and keep its checkpoints."""
    channels = take._channels
    base_counts = take._base_counts()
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
    for i in np.flatnonzero(channels[:, _CODEC] == RAW).tolist():
        values = take._raw_channel(i)[0]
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
    for b, count in enumerate(base_counts.tolist()):
        t = take._times_of(b, np.arange(count))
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
    # each component's checkpoints' unary bits from its first one's (bounded by the component's unary bits)
    unary0 = np.append(bits[first[:-1]], int(closing[-1]) + 1 if len(closing) else 0)
    bits -= np.repeat(unary0[:-1], checkpoints)
    state = (_narrow_int(state[:, 0], unsigned=True), _narrow_int(state[:, 1]))
    return _Index(_small_int(first), _narrow_int(bits), state, _small_int(segment_keys),
                  t_first if times else 0.0, length, segments, normalise, spacing,
                  _small_int(low_start[block_start[:-1]]), _small_int(unary0))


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
    """``channel #i bone 'hip' rotation``: how first sampling's errors name a channel (``_location_error`` reads it)."""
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
        if last is not None and last[0][0] <= span[0] and span[1] <= last[0][1] and _usable(last[1]):
            return last[1]
        with self._lock:
            key = self._covering.get(span[0])
            if key is not None and span[1] <= key[1] and _usable(self._windows[key][0]):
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
            stale = self._windows.get(span)
            if stale is not None and not _usable(stale[0]):  # (built for the numpy sampler alone)
                del self._windows[span]
                self._cached_bytes -= stale[1]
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
        for b, count in enumerate(self.take._base_counts().tolist()):
            lo = 0 if s0 == 0 else max(int(index.segment_keys[b, s0]) - MARGIN, 0)
            hi = count if s1 == index.segments - 1 else min(int(index.segment_keys[b, s1 + 1]) + MARGIN + 1, count)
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
            # which slots share a time base in the decoded take's table: those whose whole key times are the same
            # numbers (a window's key ranges of two bases may be equal where their whole times are not)
            same: dict = {}
            base_keys = []
            for b, count in enumerate(take._base_counts().tolist()):
                whole = take._times_of(b, np.arange(count)).tobytes()
                base_keys.append(whole if count == 1 else ("time base", same.setdefault(whole, b)))
            self._plan = (lattice, [(row[:5], _SLOT_KIND[row[_KIND]] * j + slot_of[row[_TRACK]],
                                     Interpolation(row[_INTERP]), bool(index.normalise[i]))
                                    for i, row in enumerate(take._channels.tolist())],
                          Take(take.name, [], start=take.start, duration=take.duration, loop=take.loop), base_keys)
        lattice, channel_rows, clock, base_keys = self._plan
        slots: list = [None] * (3 * self.skeleton.bone_count)
        slot_keys: list = [None] * len(slots)
        for i, (row, slot, interpolation, normalise) in enumerate(channel_rows):
            b, codec = row[3], row[4]
            lo, hi = ranges[b]
            if b not in times:
                times[b] = take._times_of(b, np.arange(lo, hi))
            tangents = (None, None)
            if codec == RAW:
                values, inner, outer = take._raw_channel(i)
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
            slot_keys[slot] = base_keys[b]
        # the tables straight from the decoded arrays (no tracks kept: ``clock`` is the take's clock alone)
        compiled = CompiledTake.from_slots(clock, self.skeleton, slots, slot_keys)
        kernel = kernels.kernels()
        if compiled.table is not None:  # what sampling will build, now: the window's bytes count it
            if kernel is not None:
                kernel.table_arrays(compiled.table)
            else:  # the numpy path's frame-major groups, without the flat per-key arrays only the kernels read
                compiled.table.drop_flat_keys()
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


def _usable(window: CompiledTake) -> bool:
    """Whether ``window`` can be sampled now: one built for the numpy sampler alone (its flat per-key arrays
    dropped) cannot go to the numba kernels (``kernels.numpy_only`` ended, or ``DRAGONFLY_NUMBA`` changed)."""
    return window.table is None or not getattr(window.table, "numpy_only", False) or kernels.kernels() is None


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
    for n, form, members, rows, steps, bases, matrices in groups:
        q = np.ascontiguousarray(q_of[rows].reshape(len(members), n, e - a).transpose(0, 2, 1))  # (ch, keys, n)
        values = q.astype(np.float64)
        values *= steps[:, None, :]
        values += bases[:, None, :]
        if form == RELATIVE:
            reference = index.references(take)[members]
            for k, matrix in matrices:
                values[k] = in_basis(values[k], matrix)
            flat = values.reshape(-1, n)
            w = np.sqrt(np.maximum(0.0, 1.0 - np.einsum("ki,ki->k", flat, flat)))[:, None]
            values = quat_multiply(np.repeat(reference, e - a, axis=0),
                                   np.concatenate([flat, w], axis=1)).reshape(len(members), e - a, 4)
        for i, v in zip(members.tolist(), values):
            out[i] = v
    return out


def _base_plan(take: CompressedTake, index: _Index, channels: list[int]):
    """(components, groups) of lattice ``channels`` of one time base: their components in order, and per kind of
    lattice (width, form) the channels, their rows among the components and their lattice numbers: steps and
    bases (channels, width) and the bases' matrices (kept on the take: the same for every window)."""
    plans = index.plans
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
            members = np.asarray(channels)[group]
            lattices = [take._lattice(i) for i in members.tolist()]
            # (in the take's number type: float32 numbers widen to float64 exactly in the arithmetic)
            steps = np.array([np.broadcast_to(lattice.step, (n,)) for lattice in lattices], take._floats.dtype)
            bases = np.array([lattice.base for lattice in lattices], dtype=take._floats.dtype)
            matrices = [(k, basis_matrix(lattice.basis)) for k, lattice in enumerate(lattices)
                        if lattice.basis is not None]
            groups.append((n, form, _small_int(members), _small_int(rows), steps, bases, matrices))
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
        starts = _block_starts(take, index)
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
        stream_at, unary_at = take._table_at()[5:]
        low = _gather_words(take, stream_at, pos, w)
        # unary parts: the first n one bits of each component's span from the checkpoint, found byte by byte (the
        # ones each byte holds, their running count, the byte holding the k-th one and its place in that byte)
        unary = take._unary()
        u0 = index.unary_bits(comps, h)
        u1 = index.unary_bits(comps, -(-e // spacing))
        first_byte = u0 >> 3
        span = max(int(((u1 + 7 >> 3) - first_byte).max()), 1)
        byte = first_byte[:, None] + np.arange(span)[None, :]
        bytes_ = take._buffer[unary_at + np.minimum(byte, len(unary))]  # (m, span)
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
            q_prev, d_prev = index.states(first[comps[predicted]] - comps[predicted] + h - 1)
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
    starts = _block_starts(take, index).astype(np.int64)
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
        q_prev, d_prev = index.states(np.maximum(first[comps] - comps + h - 1, 0))
    out = np.empty((len(comps), e - start), dtype=np.int64)
    stream_at, unary_at = take._table_at()[5:]
    kernel.lattice_keys(take._buffer, stream_at, unary_at, 8 * (take._end() - unary_at), widths_all, starts[comps], r0, low0,
                        index.unary_bits(comps, h), orders, q_prev, d_prev, start == 0, BLOCK, out)
    return out[:, a - start:e - start]


def _gather_words(take: CompressedTake, first: int, pos: np.ndarray, widths: np.ndarray) -> np.ndarray:
    """The ``widths``-bit fields (uint64) at bit offsets ``pos`` of the take's buffer from byte ``first`` (the
    residual stream), LSB first: one unaligned 8-byte word each (a field is at most 31 bits)."""
    words = take._words(first)
    if len(words) == 0:
        return np.zeros(pos.shape, dtype=np.uint64)
    # (a component without residuals reads nothing: its columns are not used, and its offsets may lie outside)
    word = words.take(np.clip(pos >> 3, 0, len(words) - 1))
    word >>= (pos & 7).astype(np.uint64)
    return word & ((np.uint64(1) << widths.astype(np.uint64)) - np.uint64(1))


def _block_starts(take: CompressedTake, index: _Index) -> np.ndarray:
    """The first residual block of each lattice component (blocks are laid out component after component)."""
    starts = index.block_starts
    if starts is None:
        counts = lattice_counts_of(take)
        starts = _small_int(np.concatenate([[0], np.cumsum(-(-counts // BLOCK))]))
        index.block_starts = starts
    return starts


def lattice_counts_of(take: CompressedTake) -> np.ndarray:
    """Residuals per lattice component of ``take`` (as :func:`~.compressed.lattice_counts` of its encoding)."""
    base_counts = take._base_counts()
    lattice = take._channels[take._channels[:, _CODEC] == LATTICE]
    n = np.where(lattice[:, _FORM] == RELATIVE, 3, [CHANNEL_WIDTH[_KINDS[k]] for k in lattice[:, _KIND]]) \
        if len(lattice) else np.zeros(0, np.int64)
    keys = np.repeat(base_counts[lattice[:, _BASE]], n.astype(np.int64))
    return np.maximum(keys - take._orders.astype(np.int64), 0)


__all__ = ["CACHE_BYTES", "CHECKPOINT", "CROWD_SEGMENTS", "FORWARD_SEGMENTS", "MARGIN", "SEGMENT", "CompressedSampler", "CompressedTake", "lazy_take"]
