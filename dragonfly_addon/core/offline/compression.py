"""Compressed takes: every key kept, each channel quantised on its own lattice and stored as Rice-coded residuals.

Key removal alone cannot reach high ratios on motion capture (its frame-to-frame jitter is far above a fine
tolerance, see ``benchmarks/bench_reduction.py``); the best codecs (ACL) keep the samples and spend few bits on each.
:func:`compress` does that, with the error measured where it shows (virtual vertices in model space, as
:func:`~dragonfly_addon.core.offline.reduction.reduce` does):

* **Lattice.** A channel's components ``v`` become integers ``q = rint((v - base) / step)`` (``base`` the
  per-component minimum), played back as ``base + q * step``: at most half a step off per component. Rotations
  are stored relative to a reference rotation ``r`` of their own (the normalised mean of the keys):
  ``conj(r) * v`` with ``w >= 0``, only its ``x, y, z`` on the lattice, ``w`` rebuilt as ``sqrt(1 - |xyz|**2)``.
  A rotation channel that turns more than about 145 degrees away from its reference (where rebuilding ``w``
  would amplify errors) keeps all four components, signs made continuous, and is renormalised.
* **Residuals.** Per component the integers are predicted from the previous one or two (order 0, 1 or 2: the
  value itself, its first or its second difference, whichever needs the fewest bits) and the residuals are
  zigzag coded (orders 1 and 2) and Rice coded in blocks of ``BLOCK`` keys: each block has a parameter ``k``
  (``WIDTH_BITS`` bits) and each residual ``v`` is its ``k`` low bits, bit-packed in one stream, and ``v >> k`` in
  unary (that many 0 bits, then a 1) in another, so both decode without a sequential scan. Prediction is in
  integers, so decoding (two cumulative sums) is exact and cannot drift. Smooth motion costs a few bits per key;
  noise costs what it costs.
* **Steps.** Each active channel's step starts from the share of the tolerance that the reducer's provable budget
  gives it (:func:`~dragonfly_addon.core.offline.reduction._budgets`, converted from displacement to value units), then
  one factor for all channels doubles, then grows by ``2 ** (1/2)`` and ``2 ** (1/4)``, while the *measured*
  largest virtual-vertex error at every key time stays within the tolerance (shrinks by halves if the start is
  already over); trials that change one channel re-evaluate only its bone's subtree. With ``effort="best"``
  each channel, the most expensive first, then tries coarser steps of its own (factors 2, 2**(1/2), 2**(1/4)),
  kept when the measured error still fits. The result is always measured: its largest error at every key time of
  the input (:func:`~dragonfly_addon.core.offline.reduction.key_times`) is within ``tolerance``, or the channels are
  stored verbatim (``tolerance`` 0 gives a lossless take).
* **Folding.** A channel equal to the rest pose (the reducer's rule) is dropped; one whose lattice values are all
  equal becomes one key; CUBICSPLINE channels, and channels no lattice of at most ``MAX_WIDTH`` bits per residual
  serves, are stored verbatim (float64).
* **Resampling.** CUBICSPLINE channels, and LINEAR channels whose key times follow no uniform grid (baked or
  hand-set keys), are also tried resampled as LINEAR keys on one uniform grid (the lowest rate tried whose
  resampling alone stays within ``RESAMPLE_SHARE`` of the tolerance, measured at the original's key times and at
  the grid's points and midpoints, where the codec's error is then measured too); whichever encoding is smaller
  is kept. If even that is larger than the take's own keys, or the take's poses overflow (no error can be
  measured), the take comes back as it was and the report says so (``encoded``, ``note``).
* **Times.** Key times are a time base shared by the channels that use it: a uniform grid (``start + step * i``
  or ``(first frame + i) / rate``), indices into such a grid (uint32 per key), or explicit float64 times, the
  first of those that reproduces every time bit for bit.

Tried and measured, not kept: closing the loop down the hierarchy (quantising each bone's rotation relative to
its parent's *quantised* model rotation, so errors do not accumulate) let the common step grow 19 % on the CMU
clips but cost the children as many bits as it saved (the parent's quantisation noise becomes theirs): 31,590
against 31,522 bytes on 131_01.

The compressed take is an ordinary :class:`~dragonfly_addon.core.animation.Take` whose keys are the decoded values
(its arrays are read-only), so every job samples, blends and skins it unchanged. It remembers its encoding
(:func:`encoding`); ``core.save`` stores that encoding in the ``.dfly`` file (format version 2) and ``core.load``
decodes it back to the very same numbers. A take built from it (``dataclasses.replace``, the editor) is an
ordinary take again.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..animation import Channel, Interpolation, Take, Track
from ..errors import DragonflyFormatError, DragonflyValidationError
from ..pose import to_root
from .reduction import (
    ReductionReport,
    _budgets,
    _check_arguments,
    _entries,
    _Entry,
    _sensitivities,
    key_times,
    take_bytes,
    virtual_vertex_error,
)
from ..sampling import compile_take, sample
from ..skeleton import Skeleton
from ..transforms import compose, quat_conjugate, quat_multiply

#: keys per residual block, each block with its own Rice parameter (32: within 1 % of 64 on the CMU clips, 3 % better
#: than 16)
BLOCK = 32
#: widest residual, in bits; a channel that would need more is stored verbatim
MAX_WIDTH = 31
#: bits per stored block parameter (0 .. MAX_WIDTH), packed like the residuals
WIDTH_BITS = 5
#: a decoded residual's unary part may not exceed this (a value above 2**63 cannot come from an encoder)
MAX_QUOTIENT = 2 ** 32
#: largest lattice index; a channel whose range needs more steps is stored verbatim
MAX_LEVEL = 2 ** 31 - 1
#: a rotation channel relative to its reference keeps ``w >= ROTATION_MIN_W`` to be stored as x, y, z only
ROTATION_MIN_W = 0.3
#: share of the tolerance the resampling of irregular or CUBICSPLINE channels may take (the codec gets the rest;
#: 0.5 halved the grid of a Blender-baked BVH clip against 0.25, 14.3:1 against 7.7:1, same elsewhere)
RESAMPLE_SHARE = 0.5
#: a resampling grid may hold at most this many keys per distinct key time of the resampled channels (or
#: ``RESAMPLE_MIN_KEYS``), so a sparse take of hand-set keys is not blown up
RESAMPLE_KEYS_PER_TIME = 8
RESAMPLE_MIN_KEYS = 64
#: no resampling grid, even at a rate asked for, has more keys than this
RESAMPLE_MAX_GRID = 10_000_000
#: times every step shrinks by 2**(-1/4) should the final measurement exceed the tolerance (then: verbatim)
FINAL_RETRIES = 8
#: ``effort`` values: "fast" scales all steps together; "best" then coarsens channel by channel
EFFORTS = ("fast", "best")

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

_WIDTH = {"translation": 3, "rotation": 4, "scale": 3}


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
    step: float = 0.0  #: LATTICE: lattice spacing, > 0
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
    widths: np.ndarray  #: (blocks,) uint8 Rice parameters k, each at most MAX_WIDTH (stored packed: :func:`pack_widths`)
    stream: np.ndarray  #: (bytes,) uint8: every residual's low k bits, exactly ceil(total bits / 8) bytes
    unary: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint8))  #: (bytes,) uint8: the high parts
    tolerance: float = 0.0  #: what the encoder was asked for (take units); informative
    distance: float = 0.0


@dataclass
class CompressionReport(ReductionReport):
    """What :func:`compress` did. ``bytes_after`` is the take's record in a ``.dfly`` file (names included)."""

    quantized: int = 0  #: channels stored on a lattice
    verbatim: int = 0  #: channels stored as float64 (CUBICSPLINE, folded constants, no lattice fine enough)
    stream_bytes: int = 0  #: packed residual bytes
    bits_per_value: float = 0.0  #: residual bits (block widths included) per lattice component value
    evaluations: int = 0  #: measured-error evaluations spent choosing steps
    effort: str = "best"
    encoded: bool = True  #: False when the take's own keys were smaller: it came back unchanged
    sample_rate: float = 0.0  #: the uniform rate (Hz) the ``resampled`` channels were resampled at, or 0
    note: str = ""  #: why the take came back as it was, when it did


# ----------------------------------------------------------------------------------------------------- decoding


def _fail(where: str, message: str) -> DragonflyFormatError:
    return DragonflyFormatError(f"{where}: {message}")


def _block_layout(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For lattice components with ``counts`` residuals each: block count per component, keys per block."""
    blocks = -(-counts // BLOCK)
    owner = np.repeat(np.arange(len(counts)), blocks)
    first = np.repeat(np.cumsum(blocks) - blocks, blocks)
    within = np.arange(int(blocks.sum())) - first
    return blocks, np.minimum(BLOCK, counts[owner] - BLOCK * within)


#: residuals decoded per pass: bounds the decoder's temporaries to a few tens of MB whatever the take's size
UNPACK_CHUNK = 1 << 20


def _unpack(stream: np.ndarray, widths: np.ndarray, sizes: np.ndarray) -> np.ndarray:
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


def _pack(values: np.ndarray, widths: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """The inverse of :func:`_unpack`: ``values`` (uint64, each below 2**width) as bytes."""
    per_value = np.repeat(widths.astype(np.int64), sizes)
    total = int(per_value.sum())
    if total == 0:
        return np.zeros(0, dtype=np.uint8)
    starts = np.repeat(np.cumsum(per_value) - per_value, per_value)
    shift = (np.arange(total, dtype=np.int64) - starts).astype(np.uint64)
    bits = ((np.repeat(values.astype(np.uint64), per_value) >> shift) & np.uint64(1)).astype(np.uint8)
    return np.packbits(bits, bitorder="little")


def _reconstruct(residuals: np.ndarray, order: int, initial: np.ndarray, count: int) -> np.ndarray:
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


def _dequantize(code: ChannelCode, q: np.ndarray) -> np.ndarray:
    """Values (K, width) of a lattice channel from its indices (K, C')."""
    values = code.base + q.astype(np.float64) * code.step
    if code.form != RELATIVE:
        return values
    w = np.sqrt(np.maximum(0.0, 1.0 - np.einsum("ki,ki->k", values, values)))[:, None]
    relative = np.concatenate([values, w], axis=1)
    return quat_multiply(np.broadcast_to(code.reference, relative.shape), relative)


def _build_track(bone: str, channels: dict[str, tuple]) -> Track:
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
    return _pack(widths.astype(np.uint64), np.array([WIDTH_BITS], np.uint8), np.array([len(widths)], np.int64))


def unpack_widths(packed: np.ndarray, blocks: int) -> np.ndarray:
    """The inverse of :func:`pack_widths`; ``packed`` must hold exactly ``ceil(WIDTH_BITS * blocks / 8)`` bytes."""
    if len(packed) != -(-WIDTH_BITS * blocks // 8):
        raise _fail("residuals", f"{len(packed)} bytes of block widths stored, {blocks} blocks need "
                                 f"{-(-WIDTH_BITS * blocks // 8)}")
    return _unpack(packed, np.array([WIDTH_BITS], np.uint8), np.array([blocks], np.int64)).astype(np.uint8)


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
            expected = 3 if code.form == RELATIVE else _WIDTH[code.kind]
            if code.form not in (PLAIN, RELATIVE) or (code.form == RELATIVE and code.kind != "rotation"):
                raise _fail(where, f"lattice form {code.form} is not valid for {code.kind}")
            if code.components != expected:
                raise _fail(where, f"{code.components} lattice components, expected {expected}")
            if not (math.isfinite(code.step) and code.step > 0):
                raise _fail(where, f"lattice step {code.step} must be finite and positive")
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
    _, sizes = _block_layout(np.asarray(counts, dtype=np.int64))
    bits = int((encoded.widths.astype(np.int64) * sizes).sum())
    if len(encoded.stream) != -(-bits // 8):
        raise _fail("residuals", f"{len(encoded.stream)} stream bytes stored, the block widths need {-(-bits // 8)}")


def _quotients(unary: np.ndarray, count: int) -> np.ndarray:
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


def _rice_decode(encoded: EncodedTake, sizes: np.ndarray) -> np.ndarray:
    """Every residual: its unary high part shifted over its block's ``k`` low bits."""
    low = _unpack(encoded.stream, encoded.widths, sizes)
    high = _quotients(encoded.unary, len(low))
    shift = np.repeat(encoded.widths.astype(np.uint64), sizes)
    return (high << shift) | low


def _rice_encode(values: np.ndarray, widths: np.ndarray, sizes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(low stream, unary stream)`` of ``values`` (uint64) with Rice parameters ``widths`` per block."""
    shift = np.repeat(widths.astype(np.uint64), sizes)
    low = values & ((np.uint64(1) << shift) - np.uint64(1))
    high = (values >> shift).astype(np.int64)
    if len(values) == 0:
        return _pack(low, widths, sizes), np.zeros(0, dtype=np.uint8)
    ends = np.cumsum(high + 1) - 1
    bits = np.zeros(int(ends[-1]) + 1, dtype=np.uint8)
    bits[ends] = 1
    return _pack(low, widths, sizes), np.packbits(bits, bitorder="little")


def decode_tracks(encoded: EncodedTake) -> list[Track]:
    """The tracks (read-only arrays) an encoding stands for; raises :class:`DragonflyFormatError` naming the channel."""
    check_structure(encoded)
    lattice = [(track, code, encoded.time_bases[code.time_base].count) for track in encoded.tracks
               for code in track.channels if code.codec == LATTICE]
    counts = lattice_counts(encoded.tracks, encoded.time_bases)
    _, sizes = _block_layout(counts)
    residuals = _rice_decode(encoded, sizes)
    bounds = np.concatenate([[0], np.cumsum(counts)])
    component = 0
    decoded: dict[int, np.ndarray] = {}
    for track, code, keys in lattice:
        where = f"bone {track.bone!r} {code.kind}"
        q = np.empty((keys, code.components), dtype=np.int64)
        for c in range(code.components):
            part = residuals[bounds[component]:bounds[component + 1]]
            q[:, c] = _reconstruct(part, int(code.orders[c]), code.initial[c], keys)
            component += 1
        bad = np.flatnonzero(((q < 0) | (q > MAX_LEVEL)).any(axis=1))
        if len(bad):
            raise _fail(where, f"key #{int(bad[0])}: lattice index out of range [0, {MAX_LEVEL}]")
        values = _dequantize(code, q)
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
            tracks.append(_build_track(track.bone, channels))
        except ValueError as error:
            raise _fail(f"bone {track.bone!r}", str(error)) from None
    return tracks


def decode(encoded: EncodedTake, name: str, start: float = 0.0, duration: float | None = None, loop=0,
           metadata: dict | None = None) -> Take:
    """The :class:`Take` an encoding stands for, remembering the encoding (see :func:`encoding`)."""
    tracks = decode_tracks(encoded)
    take = Take(name, tracks, start=start, duration=duration, loop=loop, metadata=dict(metadata or {}))
    _attach(take, encoded)
    return take


def _attach(take: Take, encoded: EncodedTake) -> None:
    take._encoding = (encoded, tuple(take.tracks), tuple(tuple(c for _, c in t.channels()) for t in take.tracks))


def encoding(take: Take) -> EncodedTake | None:
    """The encoding a compressed take was decoded from, or None (an ordinary take, or one whose tracks changed)."""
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


# ----------------------------------------------------------------------------------------------------- encoding


def _time_base(times: np.ndarray) -> TimeBase:
    """The most compact time base that reproduces ``times`` bit for bit.

    Tried in turn: a uniform grid ``start + step * i`` (how a BVH reader makes frame times), frames over a rate
    ``(first frame + i) / fps`` (how Blender's frames become seconds), then the same two with an index per key
    (a grid with gaps, say after key-frame reduction), then explicit times.
    """
    count = len(times)
    if count < 2:
        return TimeBase(EXPLICIT, count, times=np.array(times, dtype=np.float64))
    first, spacing = float(times[0]), float(np.min(np.diff(times)))
    if not spacing > 0:
        return TimeBase(EXPLICIT, count, times=np.array(times, dtype=np.float64))
    steps = [float(times[1] - times[0]), float((times[-1] - times[0]) / (count - 1)), spacing]
    rates = []
    for rate in (1.0 / spacing, 1.0 / float(times[1] - times[0])):
        rates += [rate, *(round(rate, digits) for digits in (0, 1, 2, 3))]
    limit = float(np.iinfo(np.uint32).max)
    for indexed in (False, True):
        for step in dict.fromkeys(steps):
            n = np.rint((times - first) / step) if indexed else np.arange(count, dtype=np.float64)
            if step > 0 and n[-1] <= limit and np.array_equal(first + step * n, times):
                if not indexed:
                    return TimeBase(UNIFORM, count, first, step)
                return TimeBase(GRID, count, first, step, indices=n.astype(np.uint32))
        for rate in dict.fromkeys(r for r in rates if math.isfinite(r) and r > 0):
            origin = float(np.rint(first * rate))
            for start in dict.fromkeys((origin, first * rate)):
                n = np.rint(times * rate - start) if indexed else np.arange(count, dtype=np.float64)
                if n[-1] <= limit and np.array_equal((start + n) / rate, times):
                    if not indexed:
                        return TimeBase(UNIFORM_RATE, count, start, rate)
                    return TimeBase(GRID_RATE, count, start, rate, indices=n.astype(np.uint32))
    return TimeBase(EXPLICIT, count, times=np.array(times, dtype=np.float64))


def _widths_of(residuals: np.ndarray) -> np.ndarray:
    """Block widths (blocks,) of unsigned residuals (n,): bits of each block's largest value."""
    blocks = -(-len(residuals) // BLOCK)
    if blocks == 0:
        return np.zeros(0, dtype=np.int64)
    padded = np.zeros(blocks * BLOCK, dtype=np.uint64)
    padded[:len(residuals)] = residuals
    top = padded.reshape(blocks, BLOCK).max(axis=1)
    widths = np.zeros(blocks, dtype=np.int64)
    nonzero = top > 0
    widths[nonzero] = np.floor(np.log2(top[nonzero].astype(np.float64))).astype(np.int64) + 1
    # log2 of a float can round up at 2**k - 1 for large k: correct from the integers themselves
    too_small = nonzero & (top >> widths.astype(np.uint64) != 0)
    widths[too_small] += 1
    return widths


def _rice_parameters(residuals: np.ndarray) -> tuple[np.ndarray, int]:
    """Each block's cheapest Rice parameter k (blocks,) and the total bits of the coded residuals (headers too).

    A value ``v`` costs ``(v >> k) + 1 + k`` bits; k runs up to the block's width (where the unary part is empty).
    """
    widths = _widths_of(residuals)
    blocks = len(widths)
    if blocks == 0:
        return widths, 0
    padded = np.zeros(blocks * BLOCK, dtype=np.uint64)
    padded[:len(residuals)] = residuals
    padded = padded.reshape(blocks, BLOCK)
    sizes = _block_sizes(len(residuals))
    best_k = widths.copy()
    best = sizes * (1 + widths)  # k = width: every unary part is empty (padding values are 0)
    for k in range(int(widths.max(initial=0))):
        cost = (padded >> np.uint64(k)).sum(axis=1).astype(np.int64) + sizes * (1 + k)
        better = (cost < best) & (k < widths)
        best = np.where(better, cost, best)
        best_k = np.where(better, k, best_k)
    return best_k, int(best.sum()) + WIDTH_BITS * blocks


def _zigzag(signed: np.ndarray) -> np.ndarray:
    return np.where(signed >= 0, 2 * signed, -2 * signed - 1).astype(np.uint64)


@dataclass(eq=False)
class _Lattice:
    """One channel at one step: its code, residual blocks, the channel it plays back and its size in bits."""

    code: ChannelCode
    residuals: list[np.ndarray] = field(default_factory=list)  #: per component, uint64
    widths: list[np.ndarray] = field(default_factory=list)  #: per component, block Rice parameters
    values: np.ndarray | None = None  #: decoded (K, width), before Channel validation
    bits: int = 0
    scale: float = 0.0  #: the step as a multiple of the channel's unit step (0: stored verbatim)


def _best_order(q: np.ndarray) -> tuple[int, int, np.ndarray, np.ndarray, np.ndarray]:
    """The cheapest prediction for one component's indices: (bits, order, initial (2,), residuals, parameters)."""
    best = None
    first = np.diff(q)
    candidates = [(0, np.zeros(2, np.int64), q.astype(np.uint64)),
                  (1, np.array([q[0], 0], np.int64), _zigzag(first))]
    if len(q) >= 2:
        candidates.append((2, np.array([q[0], first[0]], np.int64), _zigzag(np.diff(first))))
    for order, initial, residuals in candidates:
        widths, bits = _rice_parameters(residuals)
        if best is None or bits < best[0]:
            best = (bits, order, initial, residuals, widths)
    return best


def _block_sizes(count: int) -> np.ndarray:
    sizes = np.full(-(-count // BLOCK), BLOCK, dtype=np.int64)
    if count % BLOCK:
        sizes[-1] = count % BLOCK
    return sizes


def _reference(values: np.ndarray) -> np.ndarray:
    aligned = np.where((values @ values[0] < 0)[:, None], -values, values)
    mean = aligned.mean(axis=0)
    norm = np.linalg.norm(mean)
    return mean / norm if norm > 1e-6 else values[0].copy()


def _continuous_signs(values: np.ndarray) -> np.ndarray:
    flips = np.einsum("ki,ki->k", values[1:], values[:-1]) < 0
    sign = np.concatenate([[1.0], np.where(np.cumsum(flips) % 2 == 1, -1.0, 1.0)])
    return values * sign[:, None]


def _lattice(entry: _Entry, time_base: int, step: float) -> _Lattice | None:
    """``entry``'s channel on a lattice of spacing ``step`` (value units), or None when no lattice fits."""
    values = entry.values
    form, reference = PLAIN, None
    if entry.kind == "rotation":
        reference = _reference(values)
        relative = quat_multiply(np.broadcast_to(quat_conjugate(reference), values.shape), values)
        relative = np.where(relative[:, 3:4] < 0, -relative, relative)
        if relative[:, 3].min() >= ROTATION_MIN_W:
            form, values = RELATIVE, relative[:, :3]
        else:
            reference, values = None, _continuous_signs(values)
    base = values.min(axis=0)
    scaled = (values - base) / step
    if not np.isfinite(scaled).all() or scaled.max() > MAX_LEVEL:
        return None
    q = np.rint(scaled).astype(np.int64)
    orders, initial = np.zeros(q.shape[1], np.uint8), np.zeros((q.shape[1], 2), np.int64)
    out = _Lattice(ChannelCode(entry.kind, entry.mode, time_base, LATTICE, form=form, reference=reference,
                               base=base, step=float(step), orders=orders, initial=initial))
    for c in range(q.shape[1]):
        bits, order, init, residuals, widths = _best_order(q[:, c])
        if residuals.size and residuals.max() >> np.uint64(MAX_WIDTH):
            return None
        orders[c], initial[c] = order, init
        out.residuals.append(residuals)
        out.widths.append(widths)
        out.bits += bits + 136
    out.values = _dequantize(out.code, q)
    if (q == q[0]).all():  # one key plays the same everywhere
        out.code = ChannelCode(entry.kind, entry.mode, -1, RAW, values=out.values[:1].copy())
        out.residuals, out.widths, out.bits = [], [], 64 * out.values.shape[1] + 64
    return out


def _verbatim(entry: _Entry, source: Channel, time_base: int) -> _Lattice:
    code = ChannelCode(entry.kind, source.interpolation, time_base, RAW, values=np.array(source.values),
                       in_tangents=None if source.in_tangents is None else np.array(source.in_tangents),
                       out_tangents=None if source.out_tangents is None else np.array(source.out_tangents))
    arrays = 3 if source.interpolation == Interpolation.CUBICSPLINE else 1
    return _Lattice(code, values=code.values, bits=64 * arrays * code.values.size)


class _Encoder:
    """State of one :func:`compress` run: the take's active channels and the measured error of candidates."""

    def __init__(self, take: Take, skeleton: Skeleton, tolerance: float, distance: float,
                 original: Take | None = None, times: np.ndarray | None = None):
        """Channels come from ``take``; the error is measured against ``original`` (default ``take``) at
        ``times`` (default: the original's key times)."""
        self.take, self.skeleton, self.tolerance, self.distance = take, skeleton, tolerance, distance
        original = take if original is None else original
        entries, _ = _entries(take, skeleton)
        _sensitivities(entries, skeleton, distance)
        _budgets(entries, skeleton, tolerance)
        self.entries = entries
        self.active = [e for e in entries if e.active]
        self.sources = [getattr(take.tracks[e.track], e.kind) for e in self.active]
        self.times = key_times(original) if times is None else times
        self.reference = to_root(sample(original, skeleton, self.times), skeleton)[..., :3, :]  # (T, J, 3, 4)
        self.bases: list[TimeBase] = []
        self._base_index: dict[bytes, int] = {}
        self.base_of = [self._intern(s.times) for s in self.sources]
        self.unit = [self._unit_step(e) for e in self.active]
        self.evaluations = 0
        self._cache: dict[tuple[int, float], _Lattice | None] = {}
        order = np.concatenate(skeleton.levels()) if skeleton.bone_count else np.zeros(0, np.int64)
        depth_first = {int(b): k for k, b in enumerate(order)}
        self.subtrees = {}
        for b in range(skeleton.bone_count):  # each bone with its descendants, parents before children
            members = [b]
            for d in order:
                if int(skeleton.parents[d]) in members and int(d) not in members:
                    members.append(int(d))
            self.subtrees[b] = np.array(sorted(members, key=depth_first.get), dtype=np.int64)

    def _intern(self, times: np.ndarray) -> int:
        key = np.ascontiguousarray(times, dtype=np.float64).tobytes()
        if key not in self._base_index:
            self._base_index[key] = len(self.bases)
            self.bases.append(_time_base(np.asarray(times, dtype=np.float64)))
        return self._base_index[key]

    def _unit_step(self, entry: _Entry) -> float:
        """A lattice step whose half-step error stays, to first order, within the channel's provable budget."""
        limit = entry.budget / entry.sensitivity if entry.sensitivity > 0 else 0.0
        if entry.kind == "translation":
            return 2.0 * limit / math.sqrt(3.0)
        if entry.kind == "scale":
            return 2.0 * limit
        return limit / (2.0 * math.sqrt(3.0))  # rotation: x, y, z and the rebuilt w (w >= 0.3), doubled to angle

    def candidate(self, i: int, scale: float) -> _Lattice:
        entry, source = self.active[i], self.sources[i]
        if source.interpolation == Interpolation.CUBICSPLINE or self.unit[i] <= 0 or scale <= 0:
            return _verbatim(entry, source, self.base_of[i])
        key = (i, scale)
        if key not in self._cache:
            self._cache[key] = _lattice(entry, self.base_of[i], self.unit[i] * scale)
            if self._cache[key] is not None:
                self._cache[key].scale = scale
        found = self._cache[key]
        return _verbatim(entry, source, self.base_of[i]) if found is None else found

    def _track_args(self, i: int, lattice: _Lattice) -> tuple:
        code, source = lattice.code, self.sources[i]
        times = source.times[:1] if code.time_base < 0 else source.times
        values = lattice.values if code.codec == LATTICE else code.values
        return times, values, code.interpolation, code.in_tangents, code.out_tangents

    def take_of(self, chosen: list[_Lattice]) -> Take:
        tracks: dict[int, dict[str, tuple]] = {}
        for i, lattice in enumerate(chosen):
            tracks.setdefault(self.active[i].track, {})[self.active[i].kind] = self._track_args(i, lattice)
        built = [_build_track(self.take.tracks[t].bone, channels) for t, channels in sorted(tracks.items())]
        return Take(self.take.name, built, start=self.take.start, duration=self.take.duration, loop=self.take.loop)

    # Measuring. The state of the current choice is kept: its local pose and model matrices at every key time,
    # and each bone's largest virtual-vertex error. Changing one channel only moves its bone's subtree,
    # so a trial re-evaluates that channel and the subtree's model matrices, not the whole take.

    def _bone_errors(self, model: np.ndarray, bones) -> np.ndarray:
        """Each bone's largest virtual-vertex displacement (B,) over all key times; ``model`` is (T, B, 4, 4).

        Vertex ``a`` of a bone is ``head + distance * axis_a`` (the model matrix's column ``a``), so its
        displacement is ``d_head + distance * d_axis_a``: computed from the matrices' difference directly.
        """
        delta = model[..., :3, :] - self.reference[:, bones]
        head = delta[..., 3]
        worst = np.zeros(delta.shape[1])
        for axis in range(3):
            moved = delta[..., axis] * self.distance + head  # (T, B, 3)
            worst = np.maximum(worst, np.einsum("tbi,tbi->tb", moved, moved).max(axis=0, initial=0.0))
        return np.sqrt(worst)

    def measure(self, chosen: list[_Lattice]) -> tuple[float, dict]:
        """The largest error of a whole choice, and the state that :meth:`adopt` makes current."""
        self.evaluations += 1
        pose = sample(self.take_of(chosen), self.skeleton, self.times)
        model = to_root(pose, self.skeleton)
        errors = self._bone_errors(model, slice(None))
        state = {"pose": pose.copy(), "model": model, "errors": errors, "chosen": list(chosen)}
        return float(errors.max(initial=0.0)), state

    def adopt(self, state: dict) -> None:
        self.state = state

    def measure_one(self, i: int, lattice: _Lattice) -> tuple[float, dict]:
        """The largest error when channel ``i`` of the current choice becomes ``lattice``."""
        self.evaluations += 1
        entry, state = self.active[i], self.state
        bone = entry.bone
        one = Take(self.take.name, [_build_track(self.take.tracks[entry.track].bone,
                                                 {entry.kind: self._track_args(i, lattice)})],
                   start=self.take.start, duration=self.take.duration, loop=self.take.loop)
        component = getattr(sample(one, self.skeleton, self.times), entry.kind + "s")[:, bone]
        pose = state["pose"]
        parts = {kind: getattr(pose, kind + "s")[:, bone] for kind in ("translation", "rotation", "scale")}
        parts[entry.kind] = component
        local = compose(parts["translation"], parts["rotation"], parts["scale"])
        subtree = self.subtrees[bone]
        model = np.empty((len(self.times), len(subtree), 4, 4))
        where = {b: k for k, b in enumerate(subtree)}
        parents = self.skeleton.parents
        for k, b in enumerate(subtree):
            own = local if b == bone else compose(pose.translations[:, b], pose.rotations[:, b], pose.scales[:, b])
            p = int(parents[b])
            if p < 0:
                model[:, k] = own
            else:
                model[:, k] = np.matmul(model[:, where[p]] if p in where else state["model"][:, p], own)
        sub_errors = self._bone_errors(model, subtree)
        errors = state["errors"].copy()
        errors[subtree] = sub_errors
        change = {"i": i, "lattice": lattice, "kind": entry.kind, "bone": bone, "component": component,
                  "subtree": subtree, "model": model, "errors": errors}
        return float(errors.max(initial=0.0)), change

    def adopt_one(self, change: dict) -> None:
        state, bone = self.state, change["bone"]
        getattr(state["pose"], change["kind"] + "s")[:, bone] = change["component"]
        state["model"][:, change["subtree"]] = change["model"]
        state["errors"] = change["errors"]
        state["chosen"][change["i"]] = change["lattice"]

    def search(self, effort: str) -> list[_Lattice]:
        """Steps for every active channel: a common factor, then (``best``) channel by channel; see the module."""
        n = len(self.active)
        exact = [_verbatim(e, s, self.base_of[i]) for i, (e, s) in enumerate(zip(self.active, self.sources))]
        if n == 0 or self.tolerance <= 0:
            return exact
        # the search keeps a hair of the tolerance for rounding between its incremental products and the final,
        # independent measurement (which decides)
        limit = self.tolerance * (1.0 - 1e-9)

        def common(scale: float):
            return self.measure([self.candidate(i, scale) for i in range(n)])

        scale = 1.0
        error, state = common(scale)
        shrinks = 0
        while error > limit:
            shrinks += 1
            if shrinks > 24:
                return exact
            scale /= 2.0
            error, state = common(scale)
        if shrinks == 0:  # grow: double while it fits, then refine by 2**(1/2) and 2**(1/4)
            for factor in (2.0, 2 ** 0.5, 2 ** 0.25):
                for _ in range(40 if factor == 2.0 else 1):
                    trial_error, trial = common(scale * factor)
                    if trial_error > limit:
                        break
                    scale, state = scale * factor, trial
        self.adopt(state)
        if effort == "best":
            scales = [scale] * n
            for factor in (2.0, 2 ** 0.5, 2 ** 0.25):
                for i in sorted(range(n), key=lambda k: -self.state["chosen"][k].bits):
                    trial = self.candidate(i, scales[i] * factor)
                    if trial.bits >= self.state["chosen"][i].bits:
                        continue
                    error, change = self.measure_one(i, trial)
                    if error <= limit:
                        self.adopt_one(change)
                        scales[i] *= factor
        return list(self.state["chosen"])

    def encode(self, chosen: list[_Lattice]) -> EncodedTake:
        tracks: dict[int, list[ChannelCode]] = {}
        residuals, widths = [], []
        used: dict[int, int] = {}
        bases: list[TimeBase] = []

        singles: dict[float, int] = {}

        def base_index(original: int, single: float | None) -> int:
            if single is not None:  # a folded constant: one key at the channel's first time, shared
                if single not in singles:
                    singles[single] = len(bases)
                    bases.append(TimeBase(EXPLICIT, 1, times=np.array([single], dtype=np.float64)))
                return singles[single]
            if original not in used:
                used[original] = len(bases)
                bases.append(self.bases[original])
            return used[original]

        for i, lattice in enumerate(chosen):
            entry, source = self.active[i], self.sources[i]
            code = lattice.code
            single = float(source.times[0]) if code.time_base < 0 else None
            stored = ChannelCode(**{**code.__dict__, "time_base": base_index(self.base_of[i], single)})
            tracks.setdefault(entry.track, []).append(stored)
            residuals.extend(lattice.residuals)
            widths.extend(lattice.widths)
        block_widths = np.concatenate(widths).astype(np.uint8) if widths else np.zeros(0, np.uint8)
        values = np.concatenate(residuals) if residuals else np.zeros(0, np.uint64)
        counts = np.array([len(r) for r in residuals], dtype=np.int64)
        _, sizes = _block_layout(counts)
        stream, unary = _rice_encode(values, block_widths, sizes)
        order = {"translation": 0, "rotation": 1, "scale": 2}
        encoded_tracks = [EncodedTrack(self.take.tracks[t].bone, sorted(codes, key=lambda c: order[c.kind]))
                          for t, codes in sorted(tracks.items())]
        return EncodedTake(encoded_tracks, bases, block_widths, stream, unary, self.tolerance, self.distance)


def compress(take: Take, skeleton: Skeleton, tolerance: float, distance: float | None = None, *,
             effort: str = "best", resample: str | float | None = "auto") -> tuple[Take, CompressionReport]:
    """``take`` compressed so that no virtual vertex moves more than ``tolerance`` at any of its key times.

    ``tolerance`` and ``distance`` are as for :func:`~dragonfly_addon.core.offline.reduction.reduce` (take units; distance
    defaults to ``DEFAULT_DISTANCE_FRACTION`` of the skeleton's height). ``effort`` is ``"best"`` (the default;
    per-channel steps, a few dozen error evaluations per channel) or ``"fast"`` (one step factor for all).
    ``resample`` (``"auto"``, a rate in Hz, or None) also tries the take with its CUBICSPLINE channels and its
    LINEAR channels on irregular key times resampled as LINEAR keys on a uniform grid (see
    :func:`_resample_plan`); the smaller result is kept, its error measured at the original's key times and at the
    grid's points and midpoints. If the codec cannot beat the take's own keys (a handful of keys), the take comes
    back as it was, with ``report.encoded`` False.
    Returns the compressed take (same name, start, duration, loop mode, metadata and interpolation modes; its keys
    are the decoded values, see :func:`encoding`) and a :class:`CompressionReport`. Raises
    :class:`~dragonfly_addon.core.errors.DragonflyValidationError` naming a bad argument or an unknown bone.
    """
    started = time.perf_counter()
    tolerance, distance = _check_arguments(take, skeleton, tolerance, distance, "compress")
    if effort not in EFFORTS:
        raise DragonflyValidationError(f"compress: effort must be one of {', '.join(EFFORTS)}, got {effort!r}")
    if resample not in (None, "auto") and not (isinstance(resample, (int, float)) and math.isfinite(resample)
                                               and resample > 0):
        raise DragonflyValidationError(f"compress: resample must be None, 'auto' or a rate in Hz > 0, got "
                                       f"{resample!r}")
    compile_take(take, skeleton)  # resolves bone names, raising on unknown ones
    with np.errstate(over="ignore", invalid="ignore"):  # overflowing poses are reported in the note instead
        return _compress(take, skeleton, tolerance, distance, effort, resample, started)


def _compress(take: Take, skeleton: Skeleton, tolerance: float, distance: float, effort: str, resample,
              started: float) -> tuple[Take, CompressionReport]:
    from ..formats.dfly import take_record_size  # the file format knows its own layout

    outcomes = []
    plans = [None]
    if resample is not None and tolerance > 0:
        plan = _resample_plan(take, skeleton, tolerance, distance, None if resample == "auto" else float(resample))
        if plan is not None:
            plans.append(plan)
    note = ""
    for plan in plans:
        if plan is None:
            encoder = _Encoder(take, skeleton, tolerance, distance)
        else:
            encoder = _Encoder(plan.take, skeleton, tolerance, distance, original=take, times=plan.times)
        if not np.isfinite(encoder.reference).all():  # no error can be measured: keep the keys as they are
            where = np.argwhere(~np.isfinite(encoder.reference))[0]
            note = (f"the take's model-space pose of bone {skeleton.names[where[1]]!r} is not finite at "
                    f"t={encoder.times[where[0]]:.6g}s (overflowing scales?): stored as it was")
            outcomes = [{"encoder": encoder, "chosen": [], "encoded": None, "take": take, "plan": None,
                         "errors": np.zeros((len(encoder.times), skeleton.bone_count)), "size": math.inf}]
            break
        # with a choice to make, each candidate is first encoded fast; only the smaller gets the best effort
        outcome = _finish(encoder, encoder.search("fast" if len(plans) > 1 else effort), take, plan)
        outcome["size"] = take_record_size(outcome["take"])
        outcomes.append(outcome)
    best = min(outcomes, key=lambda o: o["size"])
    if len(outcomes) > 1 and effort == "best" and best["chosen"]:
        encoder = best["encoder"]
        refined = _finish(encoder, encoder.search("best"), take, best["plan"])
        refined["size"] = take_record_size(refined["take"])
        best = min(best, refined, key=lambda o: o["size"])
    evaluations = sum(o["encoder"].evaluations for o in outcomes)
    encoder, chosen, encoded, compressed, errors = (best[k] for k in ("encoder", "chosen", "encoded", "take",
                                                                        "errors"))
    raw_size = take_record_size(_plain(take))
    stored = best["size"] < raw_size
    if not stored:  # the codec cannot beat the keys as they are (a handful of keys, say): keep them
        compressed, errors = take, np.zeros((len(encoder.times), skeleton.bone_count))
    lattice_values = sum(len(r) for lat in chosen for r in lat.residuals) if stored else 0
    lattice_bits = 8 * (len(encoded.stream) + len(encoded.unary)) + WIDTH_BITS * len(encoded.widths) if stored else 0
    codes = [c for t in encoded.tracks for c in t.channels] if stored else []
    plan = best["plan"] if stored else None
    report = CompressionReport(
        take=take.name, tolerance=tolerance, distance=distance,
        keys_before=take.key_count, keys_after=compressed.key_count,
        bytes_before=take_bytes(take), bytes_after=best["size"] if stored else raw_size,
        max_error=float(errors.max(initial=0.0)),
        p99_error=float(np.percentile(errors, 99)) if errors.size else 0.0,
        channels_before=len(encoder.entries), channels_after=len(encoder.active) if stored else len(encoder.entries),
        folded=sum(lat.code.time_base < 0 for lat in chosen) if stored else 0,
        dropped=len(encoder.entries) - len(encoder.active) if stored else 0,
        resampled=[] if plan is None else plan.names,
        seconds=time.perf_counter() - started,
        quantized=sum(c.codec == LATTICE for c in codes), verbatim=sum(c.codec == RAW for c in codes),
        stream_bytes=len(encoded.stream) + len(encoded.unary) if stored else 0,
        bits_per_value=lattice_bits / lattice_values if lattice_values else 0.0,
        evaluations=evaluations, effort=effort, encoded=stored, sample_rate=0.0 if plan is None else plan.rate,
        note=note or ("" if stored else "stored as it was: its own keys are smaller than any encoding"))
    return compressed, report


def _plain(take: Take) -> Take:
    """``take`` as an ordinary take (what the file stores when it has no encoding)."""
    return Take(take.name, take.tracks, start=take.start, duration=take.duration, loop=take.loop,
                metadata=take.metadata)


def _finish(encoder: _Encoder, chosen: list[_Lattice], original: Take, plan) -> dict:
    """Encode, decode and measure against ``original``; should the measurement exceed the tolerance (rounding),
    shrink every step a notch and try again (at last, channels verbatim)."""
    for attempt in range(FINAL_RETRIES + 1):
        encoded = encoder.encode(chosen)
        compressed = decode(encoded, original.name, original.start, original.duration, original.loop,
                            original.metadata)
        errors = virtual_vertex_error(original, compressed, encoder.skeleton, encoder.times, encoder.distance)
        if errors.max(initial=0.0) <= encoder.tolerance:
            break
        chosen = [encoder.candidate(i, lat.scale * 2 ** -0.25) if lat.scale > 0 and attempt < FINAL_RETRIES
                  else encoder.candidate(i, 0.0) for i, lat in enumerate(chosen)]
    return {"encoder": encoder, "chosen": chosen, "encoded": encoded, "take": compressed, "errors": errors,
            "plan": plan}


@dataclass
class _Plan:
    take: Take  #: the take with its irregular or CUBICSPLINE channels resampled
    times: np.ndarray  #: where the error is measured: the original's key times, the grid and its midpoints
    rate: float
    names: list[str]  #: "bone/kind" of the resampled channels


def _resample_plan(take: Take, skeleton: Skeleton, tolerance: float, distance: float, rate: float | None
                   ) -> _Plan | None:
    """The take with its CUBICSPLINE channels and LINEAR channels on irregular times resampled as LINEAR keys on
    one uniform grid: the lowest rate tried whose resampling error alone, measured at the original's key times and
    at the grid's points and midpoints, is within ``RESAMPLE_SHARE`` of the tolerance; None when none is, or when
    every channel is uniform already. STEP and NEAREST channels keep their keys."""
    picked = []
    for t, track in enumerate(take.tracks):
        for kind, channel in track.channels():
            if channel.key_count < 2:
                continue
            if channel.interpolation == Interpolation.CUBICSPLINE or (
                    channel.interpolation == Interpolation.LINEAR
                    and _time_base(channel.times).kind not in (UNIFORM, UNIFORM_RATE)):
                picked.append((t, kind))
    if not picked:
        return None
    channels = [getattr(take.tracks[t], kind) for t, kind in picked]
    first = min(float(c.times[0]) for c in channels)
    last = max(float(c.times[-1]) for c in channels)
    distinct = np.unique(np.concatenate([c.times for c in channels]))
    if last <= first:
        return None
    if rate is not None:
        rates = [rate]
    else:
        natural = 1.0 / float(np.median(np.diff(distinct)))
        fps = take.metadata.get("fps") if isinstance(take.metadata, dict) else None
        rates = [natural * 2.0 ** m for m in (-2, -1, 0, 1, 2)]
        if isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0:
            rates += [float(fps) * 2.0 ** m for m in range(5)]
        rates = sorted(set(rates))
    limit = max(RESAMPLE_MIN_KEYS, RESAMPLE_KEYS_PER_TIME * len(distinct))
    index = {name: i for i, name in enumerate(skeleton.names)}
    originals = key_times(take)
    for r in rates:
        count = math.ceil((last - first) * r - 1e-9) + 1
        if count > limit and rate is None or count > RESAMPLE_MAX_GRID:
            break
        step = 1.0 / r
        grid = first + step * np.arange(count, dtype=np.float64)
        clock = Take(take.name, take.tracks, start=first, duration=float(grid[-1] - first))  # no loop mapping
        pose = sample(clock, skeleton, grid)
        tracks = []
        for t, track in enumerate(take.tracks):
            replaced = {kind: Channel(grid, getattr(pose, kind + "s")[:, index[track.bone]].copy())
                        for (tt, kind) in picked if tt == t}
            kept = {kind: c for kind, c in track.channels() if kind not in replaced}
            tracks.append(Track(track.bone, **kept, **replaced) if replaced else track)
        resampled = Take(take.name, tracks, start=take.start, duration=take.duration, loop=take.loop,
                         metadata=take.metadata)
        middle = grid[:-1] + 0.5 * step
        times = np.unique(np.concatenate([originals, take.local_time(np.concatenate([grid, middle]))]))
        error = virtual_vertex_error(take, resampled, skeleton, times, distance).max(initial=0.0)
        if error <= RESAMPLE_SHARE * tolerance:
            names = [f"{take.tracks[t].bone}/{kind}" for t, kind in picked]
            return _Plan(resampled, times, r, names)
    return None


__all__ = ["BLOCK", "ChannelCode", "CompressionReport", "EncodedTake", "EncodedTrack", "TimeBase", "block_count",
           "check_structure", "compress", "decode", "decode_tracks", "encoding", "pack_widths", "unpack_widths"]
