"""The compressed-take format and its decoder: what ``core.compress`` produces and ``.dfly`` version 2 stores.

An :class:`EncodedTake` holds a take's keys as time bases, per-channel codes (verbatim float64, or a lattice whose
integer indices are predicted and Rice coded in blocks) and two bit streams; :func:`decode` turns it back into an
ordinary read-only :class:`~dragonfly_addon.core.animation.Take` that remembers it (:func:`encoding`).
Decoding needs nothing from the encoder (``core.offline.compression``) or the file format (``core.formats.dfly``),
which both build on this module; :func:`take_record_size` is the byte count a take's ``.dfly`` record takes.
The design is in ``docs/compression.md``, the stored layout in ``docs/dfly-format.md``.
"""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import dataclass, field

import numpy as np

from .animation import CHANNEL_WIDTH, Channel, Interpolation, Take, Track
from .errors import DragonflyFormatError
from .transforms import quat_multiply

#: keys per residual block, each block with its own Rice parameter (32: within 1 % of 64 on the CMU clips, 3 % better
#: than 16)
BLOCK = 32
#: widest residual, in bits (an encoder stores a channel that would need more verbatim)
MAX_WIDTH = 31
#: bits per stored block parameter (0 .. MAX_WIDTH), packed like the residuals
WIDTH_BITS = 5
#: a decoded residual's unary part may not exceed this (a value above 2**63 cannot come from an encoder)
MAX_QUOTIENT = 2 ** 32
#: largest lattice index (an encoder stores a channel whose range needs more steps verbatim)
MAX_LEVEL = 2 ** 31 - 1

RAW = 0  #: codec: values (and tangents) verbatim, float64
LATTICE = 1  #: codec: bit-packed lattice residuals

PLAIN = 0  #: lattice form: every component on the lattice (translation, scale; rotation: x, y, z, w)
RELATIVE = 1  #: lattice form: rotation x, y, z relative to ``reference``, w rebuilt

UNIFORM = 0  #: time base: ``start + step * arange(count)``
GRID = 1  #: time base: ``start + step * indices``
EXPLICIT = 2  #: time base: ``times`` as stored
UNIFORM_RATE = 3  #: time base: ``(start + arange(count)) / step``: frame numbers over a frame rate, as Blender's
GRID_RATE = 4  #: time base: ``(start + indices) / step``
GRID_KINDS = (UNIFORM, GRID, UNIFORM_RATE, GRID_RATE)  #: kinds stored as start and step (and indices)
INDEXED_KINDS = (GRID, GRID_RATE)  #: kinds with a uint32 index per key


@dataclass(eq=False)
class TimeBase:
    """Key times shared by channels: see ``UNIFORM``, ``GRID``, ``UNIFORM_RATE``, ``GRID_RATE``, ``EXPLICIT``."""

    kind: int
    count: int
    start: float = 0.0
    step: float = 0.0
    indices: np.ndarray | None = None  #: (count,) uint32, strictly increasing (GRID, GRID_RATE)
    times: np.ndarray | None = None  #: (count,) float64 (EXPLICIT)

    def materialise(self) -> np.ndarray:
        if self.kind == EXPLICIT:
            return np.asarray(self.times, dtype=np.float64)
        n = self.indices.astype(np.float64) if self.kind in INDEXED_KINDS else np.arange(self.count, dtype=np.float64)
        if self.kind in (UNIFORM, GRID):
            return self.start + self.step * n
        return (self.start + n) / self.step


@dataclass(eq=False)
class ChannelCode:
    """One channel of a compressed take: where its keys are and how they are coded."""

    kind: str  #: "translation", "rotation" or "scale"
    interpolation: Interpolation
    time_base: int  #: index into :attr:`EncodedTake.time_bases`
    codec: int  #: RAW or LATTICE
    values: np.ndarray | None = None  #: RAW: (K, C) float64
    in_tangents: np.ndarray | None = None  #: RAW CUBICSPLINE
    out_tangents: np.ndarray | None = None
    form: int = PLAIN  #: LATTICE: PLAIN or RELATIVE
    reference: np.ndarray | None = None  #: LATTICE RELATIVE: (4,) unit quaternion
    base: np.ndarray | None = None  #: LATTICE: (C',) per-component minimum
    #: LATTICE: lattice spacing, > 0: one for every component (float) or one per component ((C',) float64)
    step: float | np.ndarray = 0.0
    #: LATTICE RELATIVE: (4,) unit quaternion whose rotated axes the lattice's x, y, z are measured along (None: the
    #: reference's own axes); see :func:`dequantize`
    basis: np.ndarray | None = None
    orders: np.ndarray | None = None  #: LATTICE: (C',) prediction order 0, 1 or 2
    initial: np.ndarray | None = None  #: LATTICE: (C', 2) int64: first index; first difference (order 2)

    @property
    def components(self) -> int:
        return 0 if self.base is None else len(self.base)


@dataclass(eq=False)
class EncodedTrack:
    bone: str
    channels: list[ChannelCode]  #: in ``CHANNELS`` order, at most one per kind


@dataclass(eq=False)
class EncodedTake:
    """A take's compressed keys: time bases, channel codes, the blocks' Rice parameters and the two bit streams.

    Lattice components appear in ``widths`` and ``stream`` in track, channel, component order; component ``c`` of
    a channel with ``K`` keys and order ``n`` has ``ceil((K - n) / BLOCK)`` blocks. The low part of residual ``i``
    occupies bits ``[offset_i, offset_i + k_i)`` of ``stream`` read as one little-endian integer (bit 0 is the
    lowest bit of byte 0); its high part is the number of 0 bits before the ``i``-th 1 bit of ``unary`` (after the
    previous one), in the same bit order. Both streams end with zero padding to a whole byte.
    """

    tracks: list[EncodedTrack]
    time_bases: list[TimeBase]
    #: (blocks,) uint8 Rice parameters k, each at most MAX_WIDTH (stored packed: :func:`pack_widths`)
    widths: np.ndarray
    stream: np.ndarray  #: (bytes,) uint8: every residual's low k bits, exactly ceil(total bits / 8) bytes
    unary: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint8))  #: (bytes,) uint8: the high parts
    tolerance: float = 0.0  #: what the encoder was asked for (take units); informative
    distance: float = 0.0



# ----------------------------------------------------------------------------------------------------- decoding


def _fail(where: str, message: str) -> DragonflyFormatError:
    return DragonflyFormatError(f"{where}: {message}")


def block_layout(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For lattice components with ``counts`` residuals each: block count per component, keys per block."""
    blocks = -(-counts // BLOCK)
    owner = np.repeat(np.arange(len(counts)), blocks)
    first = np.repeat(np.cumsum(blocks) - blocks, blocks)
    within = np.arange(int(blocks.sum())) - first
    return blocks, np.minimum(BLOCK, counts[owner] - BLOCK * within)


#: residuals decoded per pass: bounds the decoder's temporaries to a few tens of MB whatever the take's size
UNPACK_CHUNK = 1 << 20


def unpack_bits(stream: np.ndarray, widths: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """Every residual (uint64): ``sizes[b]`` values of ``widths[b]`` bits per block, LSB first."""
    per_value = np.repeat(widths.astype(np.uint8), sizes)
    out = np.zeros(len(per_value), dtype=np.uint64)
    if per_value.size == 0 or not per_value.any():
        return out
    padded = np.concatenate([stream, np.zeros(8, dtype=np.uint8)])
    windows = np.lib.stride_tricks.sliding_window_view(padded, 8)  # row i: bytes i .. i + 7, no copy
    start = 0
    for begin in range(0, len(per_value), UNPACK_CHUNK):
        part = per_value[begin:begin + UNPACK_CHUNK].astype(np.int64)
        offsets = np.cumsum(part) - part + start
        start = int(offsets[-1] + part[-1])
        words = np.ascontiguousarray(windows[offsets >> 3]).view("<u8").reshape(-1)  # 8 bytes covering each value
        masks = (np.uint64(1) << part.astype(np.uint64)) - np.uint64(1)
        out[begin:begin + len(part)] = (words >> (offsets & 7).astype(np.uint64)) & masks
    return out


def pack_bits(values: np.ndarray, widths: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """The inverse of :func:`unpack_bits`: ``values`` (uint64, each below 2**width) as bytes."""
    per_value = np.repeat(widths.astype(np.int64), sizes)
    total = int(per_value.sum())
    if total == 0:
        return np.zeros(0, dtype=np.uint8)
    starts = np.repeat(np.cumsum(per_value) - per_value, per_value)
    shift = (np.arange(total, dtype=np.int64) - starts).astype(np.uint64)
    bits = ((np.repeat(values.astype(np.uint64), per_value) >> shift) & np.uint64(1)).astype(np.uint8)
    return np.packbits(bits, bitorder="little")


def reconstruct(residuals: np.ndarray, order: int, initial: np.ndarray, count: int) -> np.ndarray:
    """Lattice indices (count,) int64 from one component's residuals (uint64) and initial values."""
    if order == 0:
        return residuals.astype(np.int64)
    signed = (residuals >> np.uint64(1)).astype(np.int64) ^ -(residuals & np.uint64(1)).astype(np.int64)
    with np.errstate(over="ignore"):
        if order == 1:
            steps = signed
        else:
            steps = np.concatenate([[initial[1]], initial[1] + np.cumsum(signed)]) if count > 1 else signed[:0]
        return np.concatenate([[initial[0]], initial[0] + np.cumsum(steps)])[:count]


def basis_matrix(basis: np.ndarray) -> np.ndarray:
    """The rotation matrix (3, 3) of the unit quaternion ``basis`` (x, y, z, w), float64."""
    x, y, z, w = (float(v) for v in basis)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def in_basis(values: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """``values`` (..., 3) measured along a basis's axes, as vectors of the frame the basis is in: ``matrix @ v``
    element by element (no BLAS, whose summation order and fused operations may differ between array shapes: the
    sampler's windows and the decoder get the same numbers bit for bit)."""
    x, y, z = values[..., 0], values[..., 1], values[..., 2]
    return np.stack([matrix[r, 0] * x + matrix[r, 1] * y + matrix[r, 2] * z for r in range(3)], axis=-1)


def dequantize(code: ChannelCode, q: np.ndarray) -> np.ndarray:
    """Values (K, width) of a lattice channel from its indices (K, C').

    ``base + q * step`` per component; a RELATIVE rotation's three are the vector part of a rotation relative to
    ``reference``, measured along ``basis``'s axes when it has one (turned into the reference's frame by
    :func:`in_basis`), its ``w`` rebuilt as ``sqrt(1 - |xyz|**2)``, then multiplied by ``reference`` on the left.
    """
    values = code.base + q.astype(np.float64) * code.step
    if code.form != RELATIVE:
        return values
    if code.basis is not None:
        values = in_basis(values, basis_matrix(code.basis))
    w = np.sqrt(np.maximum(0.0, 1.0 - np.einsum("ki,ki->k", values, values)))[:, None]
    relative = np.concatenate([values, w], axis=1)
    return quat_multiply(np.broadcast_to(code.reference, relative.shape), relative)


def build_track(bone: str, channels: dict[str, tuple]) -> Track:
    """A track of read-only arrays from ``{kind: (times, values, interpolation, in_tangents, out_tangents)}``.

    (Rotation keys that are unit already keep their exact numbers, by Channel's own rule, so a verbatim channel is
    stored losslessly.)
    """
    track = Track(bone, **{kind: Channel(*args) for kind, args in channels.items()})
    for _, channel in track.channels():
        for array in (channel.times, channel.values, channel.in_tangents, channel.out_tangents):
            if array is not None:
                array.flags.writeable = False
    return track


def lattice_counts(tracks: list[EncodedTrack], time_bases: list[TimeBase]) -> np.ndarray:
    """Residuals per lattice component (track, channel, component order); codes must reference valid time bases."""
    counts = []
    for track in tracks:
        for code in track.channels:
            if code.codec == LATTICE and 0 <= code.time_base < len(time_bases):
                keys = time_bases[code.time_base].count
                counts.extend(max(0, keys - int(o)) for o in code.orders)
    return np.asarray(counts, dtype=np.int64)


def block_count(tracks: list[EncodedTrack], time_bases: list[TimeBase]) -> int:
    """Residual blocks the codes call for (no allocation for the keys themselves)."""
    return int((-(-lattice_counts(tracks, time_bases) // BLOCK)).sum())


def pack_widths(widths: np.ndarray) -> np.ndarray:
    """Block widths as ``WIDTH_BITS``-bit fields, the form stored in a file."""
    return pack_bits(widths.astype(np.uint64), np.array([WIDTH_BITS], np.uint8), np.array([len(widths)], np.int64))


def unpack_widths(packed: np.ndarray, blocks: int) -> np.ndarray:
    """The inverse of :func:`pack_widths`; ``packed`` must hold exactly ``ceil(WIDTH_BITS * blocks / 8)`` bytes."""
    if len(packed) != -(-WIDTH_BITS * blocks // 8):
        raise _fail("residuals", f"{len(packed)} bytes of block widths stored, {blocks} blocks need "
                                 f"{-(-WIDTH_BITS * blocks // 8)}")
    return unpack_bits(packed, np.array([WIDTH_BITS], np.uint8), np.array([blocks], np.int64)).astype(np.uint8)


def check_structure(encoded: EncodedTake) -> None:
    """Raise :class:`DragonflyFormatError` naming the channel when the codes do not fit together.

    Checked before anything is allocated for the keys: every time base is used, counts fit the block parameters
    and low-bit stream actually present, orders, parameters and steps are in range. (The unary parts, checked by
    the decoder, hold at least one bit per residual: a count field cannot make it allocate for more.)
    """
    used = np.zeros(len(encoded.time_bases), dtype=bool)
    counts = []
    for track in encoded.tracks:
        for code in track.channels:
            where = f"bone {track.bone!r} {code.kind}"
            if not 0 <= code.time_base < len(encoded.time_bases):
                raise _fail(where, f"time base {code.time_base} out of range (take has {len(encoded.time_bases)})")
            used[code.time_base] = True
            keys = encoded.time_bases[code.time_base].count
            if code.codec == RAW:
                if code.values is None or len(code.values) != keys:
                    raise _fail(where, f"{0 if code.values is None else len(code.values)} values for {keys} key times")
                continue
            if code.codec != LATTICE:
                raise _fail(where, f"unknown codec {code.codec}")
            expected = 3 if code.form == RELATIVE else CHANNEL_WIDTH[code.kind]
            if code.form not in (PLAIN, RELATIVE) or (code.form == RELATIVE and code.kind != "rotation"):
                raise _fail(where, f"lattice form {code.form} is not valid for {code.kind}")
            if code.components != expected:
                raise _fail(where, f"{code.components} lattice components, expected {expected}")
            steps = np.asarray(code.step, dtype=np.float64)
            if not (np.isfinite(steps).all() and (steps > 0).all()) or steps.shape not in ((), (code.components,)):
                raise _fail(where, f"lattice step {code.step} must be finite and positive, one or one per component")
            if keys < 2:
                raise _fail(where, f"a lattice channel needs at least 2 keys, its time base has {keys}")
            for c, order in enumerate(code.orders):
                if order > 2:
                    raise _fail(where, f"component {c}: prediction order {int(order)} (0, 1 or 2 allowed)")
                counts.append(keys - int(order))
    for t, base in enumerate(encoded.time_bases):
        if not used[t]:
            raise _fail(f"time base {t}", "is not used by any channel")
    blocks = -(-np.asarray(counts, dtype=np.int64) // BLOCK)
    if int(blocks.sum()) != len(encoded.widths):
        raise _fail("residuals", f"{len(encoded.widths)} block widths stored, the channels need {int(blocks.sum())}")
    wide = np.flatnonzero(encoded.widths > MAX_WIDTH)
    if len(wide):
        raise _fail("residuals", f"block {int(wide[0])} is {int(encoded.widths[wide[0]])} bits wide "
                                 f"(at most {MAX_WIDTH})")
    _, sizes = block_layout(np.asarray(counts, dtype=np.int64))
    bits = int((encoded.widths.astype(np.int64) * sizes).sum())
    if len(encoded.stream) != -(-bits // 8):
        raise _fail("residuals", f"{len(encoded.stream)} stream bytes stored, the block widths need {-(-bits // 8)}")


def quotients(unary: np.ndarray, count: int) -> np.ndarray:
    """The ``count`` unary numbers (uint64) in ``unary``: each is its run of 0 bits, ended by a 1 bit.

    After the last 1 bit only zero padding to the end of its byte may follow.
    """
    if count == 0:
        if len(unary):
            raise _fail("unary parts", f"{len(unary)} bytes stored where no residual is coded")
        return np.zeros(0, dtype=np.uint64)
    ones = np.flatnonzero(np.unpackbits(unary, bitorder="little"))
    if len(ones) < count:
        raise _fail("unary parts", f"they end after {len(ones)} of {count} residuals")
    if len(ones) > count or len(unary) != ones[count - 1] // 8 + 1:
        raise _fail("unary parts", f"{len(unary)} bytes stored, {count} residuals need {ones[count - 1] // 8 + 1}")
    quotients = np.diff(ones, prepend=-1) - 1
    if quotients.max(initial=0) >= MAX_QUOTIENT:
        raise _fail("unary parts", f"one of {int(quotients.max())} bits (at most {MAX_QUOTIENT - 1})")
    return quotients.astype(np.uint64)


def rice_decode(encoded: EncodedTake, sizes: np.ndarray) -> np.ndarray:
    """Every residual: its unary high part shifted over its block's ``k`` low bits."""
    low = unpack_bits(encoded.stream, encoded.widths, sizes)
    high = quotients(encoded.unary, len(low))
    shift = np.repeat(encoded.widths.astype(np.uint64), sizes)
    return (high << shift) | low


def decode_tracks(encoded: EncodedTake) -> list[Track]:
    """The tracks (read-only arrays) an encoding stands for; raises :class:`DragonflyFormatError` naming the channel."""
    check_structure(encoded)
    lattice = [(track, code, encoded.time_bases[code.time_base].count) for track in encoded.tracks
               for code in track.channels if code.codec == LATTICE]
    counts = lattice_counts(encoded.tracks, encoded.time_bases)
    _, sizes = block_layout(counts)
    residuals = rice_decode(encoded, sizes)
    bounds = np.concatenate([[0], np.cumsum(counts)])
    component = 0
    decoded: dict[int, np.ndarray] = {}
    for track, code, keys in lattice:
        where = f"bone {track.bone!r} {code.kind}"
        q = np.empty((keys, code.components), dtype=np.int64)
        for c in range(code.components):
            part = residuals[bounds[component]:bounds[component + 1]]
            q[:, c] = reconstruct(part, int(code.orders[c]), code.initial[c], keys)
            component += 1
        bad = np.flatnonzero(((q < 0) | (q > MAX_LEVEL)).any(axis=1))
        if len(bad):
            raise _fail(where, f"key #{int(bad[0])}: lattice index out of range [0, {MAX_LEVEL}]")
        values = dequantize(code, q)
        if not np.isfinite(values).all():
            raise _fail(where, "lattice values overflow")
        decoded[id(code)] = values
    times = {}
    tracks = []
    for track in encoded.tracks:
        channels = {}
        for code in track.channels:
            if code.time_base not in times:
                t = encoded.time_bases[code.time_base].materialise()
                if not np.isfinite(t).all() or (len(t) > 1 and not (np.diff(t) > 0).all()):
                    raise _fail(f"time base {code.time_base}", "key times are not finite and strictly increasing")
                times[code.time_base] = t
            values = code.values if code.codec == RAW else decoded[id(code)]
            channels[code.kind] = (times[code.time_base], values, code.interpolation, code.in_tangents,
                                   code.out_tangents)
        try:
            tracks.append(build_track(track.bone, channels))
        except ValueError as error:
            raise _fail(f"bone {track.bone!r}", str(error)) from None
    return tracks


def decode(encoded: EncodedTake, name: str, start: float = 0.0, duration: float | None = None, loop=0,
           metadata: dict | None = None) -> Take:
    """The :class:`Take` an encoding stands for, remembering the encoding (see :func:`encoding`)."""
    tracks = decode_tracks(encoded)
    take = Take(name, tracks, start=start, duration=duration, loop=loop, metadata=dict(metadata or {}))
    attach(take, encoded)
    return take


def attach(take: Take, encoded: EncodedTake) -> None:
    take._encoding = (encoded, tuple(take.tracks), tuple(tuple(c for _, c in t.channels()) for t in take.tracks))


def encoding(take: Take) -> EncodedTake | None:
    """The encoding a compressed take was decoded from, or None (an ordinary take, or one whose tracks changed)."""
    pending = getattr(take, "pending_encoding", None)  # a CompressedTake whose keys were never decoded
    if pending is not None and pending() is not None:
        return pending()
    attached = getattr(take, "_encoding", None)
    if attached is None:
        return None
    encoded, tracks, channels = attached
    if len(tracks) != len(take.tracks) or any(a is not b for a, b in zip(tracks, take.tracks)):
        return None
    for track, kept in zip(take.tracks, channels):
        now = tuple(c for _, c in track.channels())
        if len(now) != len(kept) or any(a is not b for a, b in zip(now, kept)):
            return None
        if any(c.values.flags.writeable or c.times.flags.writeable for c in now):
            return None
    return encoded




# ------------------------------------------------------------------------------------------- the stored record

#: array data in a ``.dfly`` file starts on a multiple of this many bytes (``formats.dfly.ALIGN`` is this)
RECORD_ALIGN = 16


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (tuple, set, frozenset)):
        return list(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def metadata_json(take: Take) -> str:
    """``take.metadata`` as the JSON text a take record stores; raises :class:`DragonflyFormatError` if it has none."""
    try:
        return json.dumps(take.metadata, default=_json_default, ensure_ascii=False)
    except (TypeError, ValueError) as error:
        raise DragonflyFormatError(f"take {take.name!r}: metadata cannot be stored as JSON: {error}") from None


def _string_size(text: str) -> int:
    return 4 + len(text.encode("utf-8"))  # u32 byte count, UTF-8


def _array_end(pos: int, array, itemsize: int, shape: tuple | None = None) -> int:
    """Where the record of ``array`` (or of one of ``shape``) starting at byte ``pos`` ends: header, ndim u64
    dimensions, zero padding to the alignment, data; an absent array (None) is its header alone."""
    if array is None and shape is None:
        return pos + 4
    shape = shape or np.shape(array) or (1,)  # the writer stores at least one dimension
    pos += 4 + 8 * len(shape)
    pos += -pos % RECORD_ALIGN
    return pos + itemsize * math.prod(shape)


def _keys_record_end(pos: int, take: Take) -> int:
    pos += 4  # track count
    for track in take.tracks:
        pos += _string_size(track.bone) + 1  # bone, channel mask
        for _, channel in track.channels():
            pos = _array_end(pos + 1, channel.times, 8)  # after the interpolation byte
            pos = _array_end(pos, channel.values, 8)
            if channel.interpolation == Interpolation.CUBICSPLINE:
                pos = _array_end(_array_end(pos, channel.in_tangents, 8), channel.out_tangents, 8)
    return pos


def _encoded_record_end(pos: int, encoded: EncodedTake) -> int:
    pos += 8 + 8 + 4  # tolerance, distance, time base count
    for base in encoded.time_bases:
        pos += 1 + 4 + (16 if base.kind in GRID_KINDS else 0)  # kind, count; start and step
        if base.kind in INDEXED_KINDS:
            pos = _array_end(pos, base.indices, 4)
        elif base.kind == EXPLICIT:
            pos = _array_end(pos, base.times, 8)
    pos += 4  # track count
    for track in encoded.tracks:
        pos += _string_size(track.bone) + 1
        for code in track.channels:
            pos += 1 + 1 + 4  # interpolation, codec, time base
            if code.codec == RAW:
                pos = _array_end(pos, code.values, 8)
                if code.interpolation == Interpolation.CUBICSPLINE:
                    pos = _array_end(_array_end(pos, code.in_tangents, 8), code.out_tangents, 8)
                continue
            pos += 1 + 8 + 8 * code.components + (32 if code.form == RELATIVE else 0)  # form, step, base, reference
            pos += (1 + 8 + 8) * len(code.orders)  # per component: order, initial index and difference
    pos = _array_end(pos, None, 1, (-(-WIDTH_BITS * len(encoded.widths) // 8),))  # packed widths
    return _array_end(_array_end(pos, encoded.stream, 1), encoded.unary, 1)


# ----------------------------------------------------------------------------- the compact record (encoding 2)

#: take encoding byte of the compact record (``docs/dfly-format.md``): float32 lattice bases, steps and reference
#: rotations, varint counts and initial values, arrays without headers or alignment. Encoding 1 (the first record,
#: float64 and int64 fields) stays readable and is still written for encodings whose numbers float32 cannot hold.
COMPACT_ENCODING = 2
#: the longest varint a compact record holds (a u64)
VARINT_BYTES = 10


def reference_from_float32(stored: np.ndarray) -> np.ndarray:
    """The unit reference rotation (float64) a compact record's four float32 numbers stand for: normalised in
    float64, the same arithmetic in the encoder and the decoder, so both use the same quaternion bit for bit."""
    r = np.asarray(stored, dtype=np.float32).astype(np.float64)
    return r / math.sqrt(float(r @ r))


def float32_floor(values: np.ndarray) -> np.ndarray:
    """The largest float32 numbers (as float64) at or below ``values``: a lattice base a compact record holds."""
    rounded = np.asarray(values, dtype=np.float64).astype(np.float32)
    rounded = np.where(rounded.astype(np.float64) > values, np.nextafter(rounded, np.float32(-np.inf)), rounded)
    return rounded.astype(np.float64)


def _float32_exact(values) -> bool:
    values = np.asarray(values, dtype=np.float64)
    with np.errstate(over="ignore"):
        return bool(np.array_equal(values.astype(np.float32).astype(np.float64), values))


def compact_exact(encoded: EncodedTake) -> bool:
    """Whether the compact record holds ``encoded`` exactly: every lattice step and base a float32, every reference
    rotation :func:`reference_from_float32` of its float32 numbers, initial values only where the orders use them."""
    for track in encoded.tracks:
        for code in track.channels:
            if code.codec != LATTICE:
                continue
            if np.ndim(code.step) or code.basis is not None:  # one float32 step, no basis: the compact record's
                return False
            if not (_float32_exact([code.step]) and _float32_exact(code.base)) or code.components > 4:
                return False
            if code.form == RELATIVE and not np.array_equal(
                    reference_from_float32(code.reference.astype(np.float32)), code.reference):
                return False
            orders, initial = np.asarray(code.orders), np.asarray(code.initial)
            if (initial[orders < 1, 0] != 0).any() or (initial[orders < 2, 1] != 0).any():
                return False
    return True


def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte, value = value & 0x7F, value >> 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def _zigzag(value: int) -> int:
    return (value << 1) if value >= 0 else ((-value << 1) - 1)


def _raw_bytes(code: ChannelCode) -> bytes:
    """A verbatim channel's values (and CUBICSPLINE tangents) as the compact records store them: float64."""
    arrays = [code.values]
    if code.interpolation == Interpolation.CUBICSPLINE:
        arrays += [code.in_tangents, code.out_tangents]
    return b"".join(np.asarray(a, "<f8").tobytes() for a in arrays)


def compact_record(encoded: EncodedTake) -> bytes:
    """The compact record of ``encoded`` (which must be :func:`compact_exact`), as ``.dfly`` stores it after the
    take's encoding byte 2; the layout is in ``docs/dfly-format.md``."""
    out = bytearray(np.array([encoded.tolerance, encoded.distance], "<f8").tobytes())
    out += _varint(len(encoded.time_bases))
    for base in encoded.time_bases:
        out += bytes([base.kind]) + _varint(base.count)
        if base.kind in GRID_KINDS:
            out += np.array([base.start, base.step], "<f8").tobytes()
        if base.kind in INDEXED_KINDS:
            indices = np.asarray(base.indices, dtype=np.int64)
            out += b"".join(_varint(int(v)) for v in np.concatenate([indices[:1], np.diff(indices) - 1]))
        elif base.kind == EXPLICIT:
            out += np.asarray(base.times, "<f8").tobytes()
    out += _varint(len(encoded.tracks))
    for track in encoded.tracks:
        name = track.bone.encode("utf-8")
        out += _varint(len(name)) + name
        out.append(sum({"translation": 1, "rotation": 2, "scale": 4}[code.kind] for code in track.channels))
        for code in track.channels:
            out += bytes([int(code.interpolation), code.codec]) + _varint(code.time_base)
            if code.codec == RAW:
                out += _raw_bytes(code)
                continue
            orders = [int(o) for o in code.orders]
            out += bytes([code.form, sum(o << (2 * c) for c, o in enumerate(orders))])
            out += np.array([code.step, *code.base], "<f4").tobytes()
            if code.form == RELATIVE:
                out += np.asarray(code.reference, "<f4").tobytes()
            for order, (first, second) in zip(orders, code.initial):
                if order >= 1:
                    out += _varint(_zigzag(int(first)))
                if order == 2:
                    out += _varint(_zigzag(int(second)))
    out += pack_widths(encoded.widths).tobytes() + np.asarray(encoded.stream, np.uint8).tobytes()
    out += _varint(len(encoded.unary)) + np.asarray(encoded.unary, np.uint8).tobytes()
    return bytes(out)


# ------------------------------------------------------------------------------ the packed record (encoding 3)

#: take encoding byte of the packed record (``.dfly`` version 5, ``docs/dfly-format.md``): bit fields for each
#: channel's codes, steps of 16 bits (one, or one per component), bases as integer multiples of the step, rotations
#: (reference, basis) as three int16, tracks named by the skeleton's bones, block parameters coded as differences
PACKED_ENCODING = 3
#: a stored rotation's x, y, z are int16 numbers over this (w >= 0 rebuilt): :func:`rotation_from_int16`
ROTATION_SCALE = 32767
#: significant bits of a base's integer multiple B (with a step's 8 significant bits, B * step is a float32)
BASE_BITS = 16
#: largest |B| a reader accepts (B * step is exact in float64)
MAX_BASE = 2 ** 53
#: a block parameter's difference code is at most this many bits long (zigzag 62 -> 6 zeros, a 1, 5 bits)
_DELTA_PREFIX = 5


def _bfloat16(values) -> np.ndarray:
    """``values`` (float64) rounded to the nearest 16-bit float (the top half of a float32: sign, exponent, 7
    mantissa bits; ties to even), as float64; overflow gives inf."""
    with np.errstate(over="ignore", under="ignore", invalid="ignore"):
        bits = np.atleast_1d(np.asarray(values, dtype=np.float64)).astype(np.float32).view(np.uint32)
    rounded = (bits.astype(np.uint64) + 0x7FFF + ((bits >> 16) & 1)) >> 16
    return (rounded.astype(np.uint32) << 16).view(np.float32).astype(np.float64)


def step_bits(steps) -> np.ndarray:
    """The stored u16 of each step (which must be a 16-bit float: :func:`record_step`)."""
    return (np.atleast_1d(np.asarray(steps, dtype=np.float64)).astype(np.float32).view(np.uint32) >> 16).astype("<u2")


def steps_from_bits(bits: np.ndarray) -> np.ndarray:
    """The steps (float64) of stored u16 numbers."""
    return (np.asarray(bits, dtype=np.uint32) << 16).view(np.float32).astype(np.float64)


def rotation_from_int16(stored) -> np.ndarray:
    """The unit quaternion (x, y, z, w), float64, of a record's three int16 numbers.

    Each is divided by ``ROTATION_SCALE`` in float32; ``w = sqrt(max(0, 1 - x*x - y*y - z*z))`` (float64 from the
    float32 numbers) is rounded to float32; the four are normalised in float64, one number at a time (Python floats:
    the same bits on every machine, in the encoder and the decoder)."""
    a, b, c = (np.float32(int(v)) / np.float32(ROTATION_SCALE) for v in stored)
    x, y, z = float(a), float(b), float(c)
    w = float(np.float32(math.sqrt(max(0.0, 1.0 - ((x * x + y * y) + z * z)))))
    norm = math.sqrt(((x * x + y * y) + z * z) + w * w)
    return np.array([x / norm, y / norm, z / norm, w / norm])


def rotation_int16(rotation) -> tuple[int, int, int] | None:
    """The three int16 numbers a record stores for ``rotation``, or None when it is not exactly
    :func:`rotation_from_int16` of any."""
    q = np.asarray(rotation, dtype=np.float64)
    if q.shape != (4,) or not np.isfinite(q).all():
        return None
    for sign in ((1.0, -1.0) if q[3] == 0 else (1.0 if q[3] > 0 else -1.0,)):
        stored = np.rint(sign * q[:3] * ROTATION_SCALE)
        if (np.abs(stored) <= ROTATION_SCALE).all():
            triple = tuple(int(v) for v in stored)
            if rotation_from_int16(triple).tobytes() == q.tobytes():
                return triple
    return None


def _float32_table_exact(rotation: np.ndarray) -> bool:
    """Whether a float32 table holds ``rotation`` (as :func:`reference_from_float32` of its float32 numbers)."""
    return bool(np.array_equal(reference_from_float32(np.asarray(rotation).astype(np.float32)), rotation))


# The numbers the record stores for a lattice. The encoder quantises against exactly these (so the lattice it measures
# is the one played back): each function returns, in float64, what the decoder will have.

def record_step(step):
    """The lattice step(s) nearest ``step`` (a float or (C',) array) that the record stores: 16-bit floats."""
    rounded = _bfloat16(step)
    return rounded if np.ndim(step) else float(rounded[0])


def record_rotation(rotation: np.ndarray) -> np.ndarray:
    """The unit quaternion near ``rotation`` (a reference rotation or a basis) that the record stores:
    :func:`rotation_from_int16` of three int16 numbers. Of the int16 triples next to the nearest one, the first
    whose quaternion a float32 table also holds is taken (a loaded take's tables stay float32)."""
    q = np.asarray(rotation, dtype=np.float64)
    q = q / np.linalg.norm(q)
    if q[3] < 0:
        q = -q
    centre = np.clip(np.rint(q[:3] * ROTATION_SCALE), -ROTATION_SCALE, ROTATION_SCALE).astype(np.int64)
    first = None
    for offset in _NEIGHBOURS:
        triple = np.clip(centre + offset, -ROTATION_SCALE, ROTATION_SCALE)
        candidate = rotation_from_int16(triple)
        if first is None:
            first = candidate
        if _float32_table_exact(candidate):
            return candidate
    return first


#: the int16 triples :func:`record_rotation` tries, nearest first
_NEIGHBOURS = sorted(((a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)),
                     key=lambda o: (sum(v * v for v in o), o))


def _base_multiples(minimum, step) -> np.ndarray:
    """The integers B (int64, at most ``BASE_BITS`` significant bits) with ``B * step`` at or below ``minimum``."""
    minimum = np.atleast_1d(np.asarray(minimum, dtype=np.float64))
    steps = np.broadcast_to(np.asarray(step, dtype=np.float64), minimum.shape)
    with np.errstate(over="ignore", invalid="ignore"):
        b = np.floor(minimum / steps)
    b = np.clip(np.nan_to_num(b, nan=0.0), -MAX_BASE, MAX_BASE).astype(np.int64)
    b -= (b.astype(np.float64) * steps > minimum)  # division rounded up
    drop = np.maximum(0, np.array([int(abs(int(v))).bit_length() for v in b]) - BASE_BITS)
    return (b >> drop) << drop  # floor to BASE_BITS significant bits (towards -inf)


def record_base(minimum: np.ndarray, step) -> np.ndarray:
    """A lattice base (C',) at or below ``minimum`` (per component) that the record stores, for lattice ``step``:
    ``B * step`` with B an integer of at most ``BASE_BITS`` significant bits (stored as B)."""
    steps = np.broadcast_to(np.asarray(step, dtype=np.float64), np.shape(np.atleast_1d(minimum)))
    return _base_multiples(minimum, step).astype(np.float64) * steps


def _packed_lattice(code: ChannelCode):
    """``(steps (n,) u16, multiples (C',) int64, reference triple, basis triple)`` of a lattice the packed record
    holds exactly, or None."""
    steps = np.atleast_1d(np.asarray(code.step, dtype=np.float64))
    if code.components not in (3, 4) or steps.shape not in ((1,), (code.components,)):
        return None
    if not (np.isfinite(steps).all() and (steps > 0).all()) or not np.array_equal(_bfloat16(steps), steps):
        return None
    if len(steps) > 1 and (steps == steps[0]).all():
        steps = steps[:1]
    per = np.broadcast_to(steps, (code.components,))
    base = np.asarray(code.base, dtype=np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        multiples = base / per
    if not (np.isfinite(multiples).all() and (np.abs(multiples) <= MAX_BASE).all()):
        return None
    multiples = multiples.astype(np.int64)
    if (multiples.astype(np.float64) * per).tobytes() != base.tobytes():
        return None
    reference = basis = None
    if code.form == RELATIVE:
        reference = rotation_int16(code.reference)
        if reference is None:
            return None
    if code.basis is not None:
        basis = rotation_int16(code.basis)
        if basis is None or code.form != RELATIVE:
            return None
    orders, initial = np.asarray(code.orders), np.asarray(code.initial)
    if (orders > 2).any() or (initial[orders < 1, 0] != 0).any() or (initial[orders < 2, 1] != 0).any():
        return None
    if (initial[:, 0] < 0).any() or (initial[:, 0] > MAX_LEVEL).any():
        return None
    return step_bits(steps), multiples, reference, basis


def packed_exact(encoded: EncodedTake) -> bool:
    """Whether the packed record holds ``encoded`` exactly: every lattice step a 16-bit float (:func:`record_step`),
    every base an integer multiple of its step, every reference rotation and basis :func:`rotation_from_int16` of
    three int16 numbers, initial values only where the orders use them."""
    return all(code.codec != LATTICE or _packed_lattice(code) is not None
               for track in encoded.tracks for code in track.channels)


def table_float32(encoded: EncodedTake) -> bool:
    """Whether a loaded take's float32 tables hold ``encoded``'s lattice numbers (the first step, the bases, the
    reference rotations as :func:`reference_from_float32` of their float32 numbers; per-component steps and bases
    are kept apart in float64): true of the compact record's numbers, and of the packed record's as
    :func:`record_step`, :func:`record_base` and :func:`record_rotation` make them."""
    numbers, references = [], []
    for track in encoded.tracks:
        for code in track.channels:
            if code.codec == LATTICE:
                numbers.append(np.ravel(code.step)[:1])
                numbers.append(np.ravel(code.base))
                if code.form == RELATIVE:
                    references.append(np.asarray(code.reference, dtype=np.float64))
    if numbers and not _float32_exact(np.concatenate(numbers)):
        return False
    return all(_float32_table_exact(row) for row in references)


def _integral(value: float, signed: bool) -> bool:
    """Whether a time base's start (``signed``) or step is stored as a varint: an integer below 2**53 (not -0.0)."""
    if not (math.isfinite(value) and value.is_integer() and abs(value) < 2 ** 53):
        return False
    return (value > 0 or (signed and value < 0)) or (value == 0 and signed and math.copysign(1.0, value) > 0)


def bone_positions(encoded: EncodedTake, bones) -> list[int | None]:
    """Each track's bone as an index into ``bones`` (the file's skeleton's names), None where it is not one."""
    index = {} if bones is None else {name: i for i, name in enumerate(bones)}
    return [index.get(track.bone) for track in encoded.tracks]


def _as_bitmap(positions: list[int | None]) -> bool:
    return all(p is not None for p in positions) and all(a < b for a, b in itertools.pairwise(positions))


def width_deltas(widths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The block parameters as the packed record codes them: per block the difference from the block before (the
    first from 0), zigzagged, plus one, in Elias-gamma form: ``(prefix lengths n, values v)``, ``v`` of n + 1
    bits."""
    w = np.asarray(widths, dtype=np.int64)
    d = np.diff(w, prepend=0)
    v = np.where(d >= 0, 2 * d, -2 * d - 1) + 1
    n = np.floor(np.log2(np.maximum(v, 1))).astype(np.int64)
    return n, v


def pack_width_deltas(widths: np.ndarray) -> bytes:
    """The block parameters' bit string: per block ``n`` 0 bits and a 1 bit, then after every block's prefix the
    ``n`` low bits of each ``v`` (least significant first), zero padding to a whole byte."""
    n, v = width_deltas(widths)
    if not len(n):
        return b""
    prefix = np.zeros(int((n + 1).sum()), dtype=np.uint8)
    prefix[np.cumsum(n + 1) - 1] = 1
    total = int(n.sum())
    starts = np.repeat(np.cumsum(n) - n, n)
    shift = (np.arange(total, dtype=np.int64) - starts).astype(np.uint64)
    tails = ((np.repeat(v.astype(np.uint64), n) >> shift) & np.uint64(1)).astype(np.uint8)
    return np.packbits(np.concatenate([prefix, tails]), bitorder="little").tobytes()


def unpack_width_deltas(bits: np.ndarray, blocks: int) -> tuple[np.ndarray, int]:
    """The inverse of :func:`pack_width_deltas` from ``bits`` (uint8 0/1, at least the code's bits): the widths
    (int64, unchecked) and the code's length in bits. Raises :class:`DragonflyFormatError` ("block parameters")."""
    if blocks == 0:
        return np.zeros(0, dtype=np.int64), 0
    ones = np.flatnonzero(bits[:(_DELTA_PREFIX + 1) * blocks + 1])
    if len(ones) < blocks:
        raise _fail("block parameters", f"they end after {len(ones)} of {blocks} blocks")
    ends = ones[:blocks]
    n = np.diff(ends, prepend=-1) - 1
    long = np.flatnonzero(n > _DELTA_PREFIX)
    if len(long):
        raise _fail("block parameters", f"block {int(long[0])}: a difference code of {int(n[long[0]])} "
                                        f"prefix bits (at most {_DELTA_PREFIX})")
    start = int(ends[-1]) + 1
    length = start + int(n.sum())
    if len(bits) < length:
        raise _fail("block parameters", f"{length} bits needed, {len(bits)} present")
    first = start + np.cumsum(n) - n
    v = np.ones(blocks, dtype=np.int64) << n
    for j in range(_DELTA_PREFIX):
        take = n > j
        v[take] |= bits[first[take] + j].astype(np.int64) << j
    zz = v - 1
    return np.cumsum((zz >> 1) ^ -(zz & 1)), length


def packed_record(encoded: EncodedTake, bones=None, parts: dict | None = None) -> bytes:
    """The packed record of ``encoded`` (which must be :func:`packed_exact`), as ``.dfly`` stores it after the
    take's encoding byte 3; ``bones`` are the file skeleton's bone names (tracks of those bones are named by
    index). The layout is in ``docs/dfly-format.md``. ``parts``, when given, receives the bytes of each part
    (``header``, ``time bases``, ``tracks``, ``channels``, ``block parameters``, ``residuals``, ``unary parts``)."""
    positions = bone_positions(encoded, bones)
    bitmap = bones is not None and _as_bitmap(positions)
    out = bytearray([1 if bitmap else 0])
    out += np.array([encoded.tolerance, encoded.distance], "<f8").tobytes()
    ends = {"header": len(out)}
    out += _varint(len(encoded.time_bases))
    for base in encoded.time_bases:
        start, step = float(base.start), float(base.step)
        whole = base.kind in GRID_KINDS and (_integral(start, True), _integral(step, False))
        out += bytes([base.kind | (16 if whole and whole[0] else 0) | (32 if whole and whole[1] else 0)])
        out += _varint(base.count)
        if base.kind in GRID_KINDS:
            out += _varint(_zigzag(int(start))) if whole[0] else np.float64(start).astype("<f8").tobytes()
            out += _varint(int(step)) if whole[1] else np.float64(step).astype("<f8").tobytes()
        if base.kind in INDEXED_KINDS:
            indices = np.asarray(base.indices, dtype=np.int64)
            out += b"".join(_varint(int(v)) for v in np.concatenate([indices[:1], np.diff(indices) - 1]))
        elif base.kind == EXPLICIT:
            out += np.asarray(base.times, "<f8").tobytes()
    ends["time bases"] = len(out)
    if bitmap:
        present = np.zeros(-(-len(bones) // 8) * 8, dtype=np.uint8)
        present[positions] = 1
        out += np.packbits(present, bitorder="little").tobytes()
    else:
        out += _varint(len(encoded.tracks))
        for track, position in zip(encoded.tracks, positions):
            if position is not None:
                out += _varint(position + 1)
            else:
                name = track.bone.encode("utf-8")
                out += _varint(0) + _varint(len(name)) + name
    masks = [sum({"translation": 1, "rotation": 2, "scale": 4}[code.kind] for code in track.channels)
             for track in encoded.tracks]
    out += pack_bits(np.asarray(masks, np.uint64), np.array([3], np.uint8), np.array([len(masks)], np.int64)).tobytes()
    ends["tracks"] = len(out)
    previous = 0
    for track in encoded.tracks:
        for code in track.channels:
            head = int(code.interpolation) | (code.codec << 2)
            if code.time_base != previous:
                head |= 8 if code.time_base == previous + 1 else 16
            lattice = _packed_lattice(code) if code.codec == LATTICE else None
            if lattice is not None:
                steps, multiples, reference, basis = lattice
                head |= (32 if code.form == RELATIVE else 0) | (64 if basis is not None else 0)
                head |= 128 if len(steps) > 1 else 0
            out.append(head)
            if head & 16:
                out += _varint(code.time_base)
            previous = code.time_base
            if code.codec == RAW:
                out += _raw_bytes(code)
                continue
            orders = [int(o) for o in code.orders]
            out.append(sum(o << (2 * c) for c, o in enumerate(orders)))
            out += steps.tobytes()
            out += b"".join(_varint(_zigzag(int(b))) for b in multiples)
            for triple in (reference, basis):
                if triple is not None:
                    out += np.asarray(triple, "<i2").tobytes()
            for order, (first, second) in zip(orders, code.initial):
                if order >= 1:
                    out += _varint(int(first))
                if order == 2:
                    out += _varint(_zigzag(int(second)))
    ends["channels"] = len(out)
    out += pack_width_deltas(encoded.widths)
    ends["block parameters"] = len(out)
    out += np.asarray(encoded.stream, np.uint8).tobytes()
    ends["residuals"] = len(out)
    out += _varint(len(encoded.unary)) + np.asarray(encoded.unary, np.uint8).tobytes()
    ends["unary parts"] = len(out)
    if parts is not None:
        starts = [0, *ends.values()]
        parts.update({part: end - begin for (part, end), begin in zip(ends.items(), starts)})
    return bytes(out)


def record_encoding(encoded: EncodedTake | None, version: int) -> int:
    """The take encoding byte a ``.dfly`` file of format ``version`` stores ``encoded`` in: 3 the packed record
    (version 5), 2 the compact record (version 3), 1 the first record (version 2), 0 the keys (an ordinary take,
    or an encoding that none of the records this version has holds)."""
    if encoded is None or version < 2:
        return 0
    if version >= PACKED_VERSION and packed_exact(encoded):
        return PACKED_ENCODING
    if version >= 3 and compact_exact(encoded):
        return COMPACT_ENCODING
    plain = all(code.codec != LATTICE or (np.ndim(code.step) == 0 and code.basis is None)
                for track in encoded.tracks for code in track.channels)
    return 1 if plain else 0


#: the ``.dfly`` format version of the packed record (``formats.dfly.PACKED_CODEC_VERSION`` is this)
PACKED_VERSION = 5


def take_record_size(take: Take, skeleton=None, version: int = PACKED_VERSION) -> int:
    """Bytes ``take`` occupies in a ``.dfly`` TAKE section of format ``version`` (2 or later, laid out from an
    aligned offset): its compressed record when it has an encoding (:func:`encoding`; the record
    :func:`record_encoding` picks), its keys otherwise. ``skeleton`` (a Skeleton or its bone names) is the file's:
    the packed record names the tracks of its bones by index (without it, by name).

    ``formats.dfly`` writes exactly this many bytes; the encoder measures its results with it.
    """
    pos = _string_size(take.name) + 8 + 8 + 1 + _string_size(metadata_json(take)) + 1  # times, loop; encoding
    encoded = encoding(take)
    kind = record_encoding(encoded, version)
    if kind == 0:
        return _keys_record_end(pos, take)
    if kind == PACKED_ENCODING:
        return pos + len(packed_record(encoded, getattr(skeleton, "names", skeleton)))
    return pos + len(compact_record(encoded)) if kind == COMPACT_ENCODING else _encoded_record_end(pos, encoded)


__all__ = [
    "BASE_BITS",
    "BLOCK",
    "COMPACT_ENCODING",
    "EXPLICIT",
    "GRID",
    "GRID_KINDS",
    "GRID_RATE",
    "INDEXED_KINDS",
    "LATTICE",
    "MAX_BASE",
    "MAX_LEVEL",
    "MAX_QUOTIENT",
    "MAX_WIDTH",
    "PACKED_ENCODING",
    "PACKED_VERSION",
    "PLAIN",
    "RAW",
    "RECORD_ALIGN",
    "RELATIVE",
    "ROTATION_SCALE",
    "UNIFORM",
    "UNIFORM_RATE",
    "VARINT_BYTES",
    "WIDTH_BITS",
    "ChannelCode",
    "EncodedTake",
    "EncodedTrack",
    "TimeBase",
    "attach",
    "block_count",
    "block_layout",
    "bone_positions",
    "build_track",
    "check_structure",
    "compact_exact",
    "compact_record",
    "decode",
    "decode_tracks",
    "dequantize",
    "encoding",
    "float32_floor",
    "lattice_counts",
    "metadata_json",
    "pack_bits",
    "pack_width_deltas",
    "pack_widths",
    "packed_exact",
    "packed_record",
    "quotients",
    "reconstruct",
    "record_base",
    "record_encoding",
    "record_rotation",
    "record_step",
    "reference_from_float32",
    "rice_decode",
    "rotation_from_int16",
    "rotation_int16",
    "step_bits",
    "steps_from_bits",
    "table_float32",
    "take_record_size",
    "unpack_bits",
    "unpack_width_deltas",
    "unpack_widths",
    "width_deltas",
]
