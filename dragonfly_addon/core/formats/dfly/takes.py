"""Reading ``.dfly``: the TAKE section, takes stored as keys and compressed takes (format versions 2, 3 and 5).

A compressed take's record is read field by field, each checked against the bytes present before anything is
allocated for its keys, then decoded by :func:`~dragonfly_addon.core.compressed.decode`.
"""

from __future__ import annotations

import json

import numpy as np

from ... import compressed as codec
from ...animation import CHANNEL_WIDTH, CHANNELS, Channel, Interpolation, LoopMode, Take, Track
from ...compressed_sampling import lazy_take
from ...errors import DragonflyError, DragonflyFormatError
from ...skeleton import Skeleton
from .compact import read_compact, read_packed
from .layout import (
    _BYTE_CODES,
    _CHANNEL_BITS,
    _FLOAT_CODES,
    BASE_VERSION,
    COMPACT_CODEC_VERSION,
    PACKED_CODEC_VERSION,
)
from .sections import _Converting, _error, _min_size, _SectionReader, _track_codes


def _read_channel(r: _SectionReader, kind: str, where: str) -> Channel:
    start = r.pos
    mode = r.u8(f"{where} interpolation")
    if mode not in Interpolation._value2member_map_:
        raise r.fail(f"{where}: unknown interpolation mode {mode}", start)
    times = r.array(f"{where} times", _FLOAT_CODES, ())
    width = (CHANNEL_WIDTH[kind],)
    values = r.array(f"{where} values", _FLOAT_CODES, width, len(times))
    tangents = [None, None]
    if mode == Interpolation.CUBICSPLINE:
        tangents = [r.array(f"{where} {side} tangents", _FLOAT_CODES, width, len(times)) for side in ("in", "out")]
    if len(times) == 0:
        raise r.fail(f"{where}: a channel needs at least one key", start)
    steps = np.flatnonzero(np.diff(times) <= 0)
    if len(steps):
        k = int(steps[0]) + 1
        raise r.fail(f"{where}: key times must be strictly increasing; key #{k} at t={times[k]:.6g}s follows "
                     f"t={times[k - 1]:.6g}s", start)
    copy = [None if a is None else np.array(a, dtype=np.float64) for a in (times, values, *tangents)]
    return Channel(copy[0], copy[1], Interpolation(mode), copy[2], copy[3])


def _read_encoded(r: _SectionReader, name: str, bones: set) -> tuple[codec.EncodedTake, dict[str, int]]:
    """A compressed take's record and the byte offset of each part (``"time base 3"``, ``"bone 'hip' rotation"``,
    ``"residuals"``) for the errors :func:`codec.decode` raises naming them.

    Every field is checked where it is read, against the bytes present, before anything is allocated for the
    keys; :func:`codec.check_structure` checks the codes together again when decoding.
    """
    where = f"take {name!r}"
    tolerance, distance, base_count = _read_codec_header(r, where)
    offsets: dict[str, int] = {}
    bases = [_read_time_base(r, f"{where} time base #{b}", b, offsets) for b in range(base_count)]
    tracks, used = _read_encoded_tracks(r, where, bones, bases, offsets)
    unused = sorted(set(range(base_count)) - used)
    if unused:
        raise r.fail(f"{where} time base #{unused[0]}: not used by any channel", offsets[f"time base {unused[0]}"])
    widths, stream, unary = _read_residuals(r, where, tracks, bases, offsets)
    return codec.EncodedTake(tracks, bases, widths, stream, unary, float(tolerance), float(distance)), offsets


def _read_codec_header(r: _SectionReader, where: str) -> tuple[float, float, int]:
    """The encoder's tolerance and distance (finite, >= 0) and the time base count (which the section can hold)."""
    header_at = r.pos
    tolerance, distance, base_count = r.unpack("ddI", f"{where} codec header")
    for label, value, offset in (("tolerance", tolerance, header_at), ("distance", distance, header_at + 8)):
        if not (np.isfinite(value) and value >= 0):
            raise r.fail(f"{where}: codec {label} {value} must be finite and >= 0", offset)
    _min_size(r, base_count, 5, f"time bases of {where}")
    return tolerance, distance, base_count


def _read_time_base(r: _SectionReader, label: str, b: int, offsets: dict[str, int]) -> codec.TimeBase:
    """Time base ``b``: explicit strictly increasing times, or a grid's start and step (and its indices)."""
    at = r.pos
    kind, keys = r.unpack("BI", label)
    offsets[f"time base {b}"] = at
    if kind != codec.EXPLICIT and kind not in codec.GRID_KINDS:
        raise r.fail(f"{label}: unknown kind {kind} (0 uniform, 1 grid, 2 explicit, 3 uniform over a rate, "
                     f"4 grid over a rate)", at)
    if keys == 0:
        raise r.fail(f"{label}: a time base needs at least one key", at)
    if kind == codec.EXPLICIT:
        times = _counted(r, r.array(f"{label} times", _FLOAT_CODES, ()), keys, f"{label}: times")
        _increasing(r, times, r.last_offset, f"{label}: key times")
        return codec.TimeBase(kind, keys, times=np.array(times, dtype=np.float64))
    start, step = r.unpack("dd", f"{label} start and step")
    if not (np.isfinite(start) and np.isfinite(step) and step > 0):
        raise r.fail(f"{label}: start {start} and step {step} must be finite, the step positive", at)
    indices = None
    if kind in codec.INDEXED_KINDS:
        indices = _counted(r, r.array(f"{label} indices", frozenset({3}), ()), keys, f"{label}: indices")
        _increasing(r, indices.astype(np.int64), r.last_offset, f"{label}: grid indices", indices.itemsize)
        indices = np.array(indices, dtype=np.uint32)
    return codec.TimeBase(kind, keys, float(start), float(step), indices=indices)


def _read_encoded_tracks(r: _SectionReader, where: str, bones: set, bases: list[codec.TimeBase],
                         offsets: dict[str, int]) -> tuple[list[codec.EncodedTrack], set[int]]:
    """Every track's channel codes, and the time bases they use."""
    track_count = r.u32(f"{where} track count")
    _min_size(r, track_count, 5, f"tracks of {where}")
    tracks, seen, used = [], set(), set()
    for t in range(track_count):
        track_at, bone, mask = _track_header(r, where, t, bones, seen)
        offsets[f"bone {bone!r}"] = track_at
        codes = _track_codes(r, where, bone, mask, offsets, used,
                             lambda r, label, kind: _read_channel_code(r, label, kind, bases))
        tracks.append(codec.EncodedTrack(bone, codes))
    return tracks, used


def _read_channel_code(r: _SectionReader, label: str, kind: str, bases: list[codec.TimeBase]) -> codec.ChannelCode:
    """One channel's code: interpolation, codec and time base, then its verbatim arrays or its lattice."""
    at = r.pos
    mode, kind_code, base_index = r.unpack("BBI", f"{label} code")
    if mode not in Interpolation._value2member_map_:
        raise r.fail(f"{label}: unknown interpolation mode {mode}", at)
    if kind_code not in (codec.RAW, codec.LATTICE):
        raise r.fail(f"{label}: unknown codec {kind_code} (0 verbatim, 1 lattice)", at + 1)
    if base_index >= len(bases):
        raise r.fail(f"{label}: time base {base_index} out of range (the take has {len(bases)})", at + 2)
    code = codec.ChannelCode(kind, Interpolation(mode), base_index, kind_code)
    keys = bases[base_index].count
    if kind_code == codec.RAW:
        _read_verbatim(r, label, code, keys)
    else:
        _read_lattice(r, label, code, keys, at)
    return code


def _read_verbatim(r: _SectionReader, label: str, code: codec.ChannelCode, keys: int) -> None:
    """A verbatim code's values (and CUBICSPLINE tangents), one row per key of its time base."""
    cubic = code.interpolation == Interpolation.CUBICSPLINE
    width = (CHANNEL_WIDTH[code.kind],)
    arrays = []
    for part in ("values", "in tangents", "out tangents")[:3 if cubic else 1]:
        array = r.array(f"{label} {part}", _FLOAT_CODES, width)
        arrays.append(np.array(_counted(r, array, keys, f"{label}: {part}", code.time_base), np.float64))
    code.values = arrays[0]
    if cubic:
        code.in_tangents, code.out_tangents = arrays[1:]


def _read_lattice(r: _SectionReader, label: str, code: codec.ChannelCode, keys: int, at: int) -> None:
    """A lattice code's form, step, base, reference rotation (RELATIVE) and per-component prediction;
    ``at`` is the code's offset."""
    kind = code.kind
    if code.interpolation == Interpolation.CUBICSPLINE:
        raise r.fail(f"{label}: a CUBICSPLINE channel cannot be on a lattice", at)
    if keys < 2:
        raise r.fail(f"{label}: a lattice channel needs at least 2 keys, time base #{code.time_base} has "
                     f"{keys}", at + 2)
    form, step = r.unpack("Bd", f"{label} lattice form and step")
    if form not in (codec.PLAIN, codec.RELATIVE) or (form == codec.RELATIVE and kind != "rotation"):
        raise r.fail(f"{label}: lattice form {form} is not valid for {kind}", at + 6)
    if not (np.isfinite(step) and step > 0):
        raise r.fail(f"{label}: lattice step {step} must be finite and positive", at + 7)
    components = 3 if form == codec.RELATIVE else CHANNEL_WIDTH[kind]
    code.form, code.step = form, float(step)
    base_at = r.pos
    code.base = np.array(r.unpack(f"{components}d", f"{label} lattice base"), dtype=np.float64)
    _finite(r, code.base, base_at, f"{label}: lattice base")
    if form == codec.RELATIVE:
        reference_at = r.pos
        code.reference = np.array(r.unpack("4d", f"{label} reference rotation"), dtype=np.float64)
        _finite(r, code.reference, reference_at, f"{label}: reference rotation")
        norm = float(np.linalg.norm(code.reference))
        if abs(norm - 1.0) > 1e-9:
            raise r.fail(f"{label}: reference rotation is not a unit quaternion (norm {norm:.9g})", reference_at)
    prediction = []
    for c in range(components):
        order_at = r.pos
        prediction.append(r.unpack("Bqq", f"{label} component {c} prediction"))
        if prediction[-1][0] > 2:
            raise r.fail(f"{label}: component {c}: prediction order {prediction[-1][0]} (0, 1 or 2 allowed)",
                         order_at)
    code.orders = np.array([p[0] for p in prediction], dtype=np.uint8)
    code.initial = np.array([p[1:] for p in prediction], dtype=np.int64).reshape(components, 2)


def _read_residuals(r: _SectionReader, where: str, tracks: list[codec.EncodedTrack], bases: list[codec.TimeBase],
                    offsets: dict[str, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The block widths (as many as the codes call for), the low-bit stream (as long as the widths need) and the
    unary parts."""
    packed = r.array(f"{where} block widths", _BYTE_CODES, ())
    try:
        widths = codec.unpack_widths(np.asarray(packed), codec.block_count(tracks, bases))
    except DragonflyFormatError as error:
        raise r.fail(f"{where}: {error}", r.last_offset) from None
    stream = np.array(r.array(f"{where} residual stream", _BYTE_CODES, ()), dtype=np.uint8)
    offsets["residuals"] = r.last_offset
    _, sizes = codec.block_layout(codec.lattice_counts(tracks, bases))
    bits = int((widths.astype(np.int64) * sizes).sum())
    if len(stream) != -(-bits // 8):
        raise r.fail(f"{where}: residuals: {len(stream)} stream bytes stored, the block widths need "
                     f"{-(-bits // 8)}", r.last_offset)
    unary = np.array(r.array(f"{where} unary parts", _BYTE_CODES, ()), dtype=np.uint8)
    offsets["unary parts"] = r.last_offset
    return widths, stream, unary


def _counted(r: _SectionReader, array: np.ndarray, keys: int, what: str, base: int | None = None) -> np.ndarray:
    """``array`` when it has one row per key of its time base; refused (at the array's record) otherwise."""
    if len(array) != keys:
        of = "" if base is None else f" of time base #{base}"
        raise r.fail(f"{what}: {len(array)} values for {keys} key times{of}", r.last_offset)
    return array


def _increasing(r: _SectionReader, values: np.ndarray, data_offset: int, what: str, itemsize: int = 8) -> None:
    steps = np.flatnonzero(np.diff(values) <= 0)
    if len(steps):
        k = int(steps[0]) + 1
        raise r.fail(f"{what} must be strictly increasing; #{k} ({values[k]}) follows {values[k - 1]}",
                     data_offset + k * itemsize)


def _finite(r: _SectionReader, numbers: np.ndarray, offset: int, what: str) -> None:
    bad = np.flatnonzero(~np.isfinite(numbers))
    if len(bad):
        raise r.fail(f"{what} component {int(bad[0])} is not finite ({numbers[bad[0]]})", offset + 8 * int(bad[0]))


def _track_header(r: _SectionReader, where: str, t: int, bones: set, seen: set) -> tuple[int, str, int]:
    """A track's start offset, bone name (a known bone, one track per bone: added to ``seen``) and channel mask."""
    track_at = r.pos
    bone = r.string(f"{where} track #{t} bone name")
    if bone not in bones:
        raise r.fail(f"{where}: track for unknown bone {bone!r}", track_at)
    if bone in seen:
        raise r.fail(f"{where}: bone {bone!r} has two tracks", track_at)
    seen.add(bone)
    return track_at, bone, r.u8(f"{where} track {bone!r} channel mask")


def _read_takes(r: _SectionReader, count: int, skeleton: Skeleton, version: int = BASE_VERSION) -> list[Take]:
    _min_size(r, count, 4 + 17 + 4 + 4, "takes")
    bones = set(skeleton.names)
    takes, names = [], set()
    known = (0, 1) + ((codec.COMPACT_ENCODING,) if version >= COMPACT_CODEC_VERSION else ()) + (
        (codec.PACKED_ENCODING,) if version >= PACKED_CODEC_VERSION else ())
    labels = {0: "0 keys", 1: "1 compressed", codec.COMPACT_ENCODING: f"{codec.COMPACT_ENCODING} compact compressed",
              codec.PACKED_ENCODING: f"{codec.PACKED_ENCODING} packed compressed"}
    for i in range(count):
        start = r.pos
        name, take_start, duration, loop, metadata = _read_take_header(r, i, names)
        encoding = 0
        if version >= 2:
            encoding = r.u8(f"take {name!r} encoding")
            if encoding not in known:
                raise r.fail(f"take {name!r}: unknown encoding {encoding} ({', '.join(labels[k] for k in known)})",
                             r.pos - 1)
        if encoding:
            takes.append(_read_compressed_take(r, start, name, bones, take_start, duration, loop, metadata,
                                               record=encoding, names=skeleton.names))
            continue
        tracks = _read_keyed_tracks(r, name, bones)
        with _Converting(r, start, f"take {name!r}"):
            takes.append(Take(name, tracks, start=take_start, duration=duration, loop=LoopMode(loop),
                              metadata=metadata))
    r.finish()
    return takes


def _read_take_header(r: _SectionReader, i: int, names: set) -> tuple[str, float, float, int, dict]:
    """Take ``i``'s name (a new one: added to ``names``), start, duration, loop mode and metadata (a JSON object)."""
    start = r.pos
    name = r.string(f"take #{i} name")
    if name in names:
        raise r.fail(f"duplicate take name {name!r}", start)
    names.add(name)
    take_start, duration, loop = r.unpack("ddB", f"take {name!r} times")
    if loop not in LoopMode._value2member_map_:
        raise r.fail(f"take {name!r}: unknown loop mode {loop}", r.pos - 1)
    metadata_at = r.pos
    text = r.string(f"take {name!r} metadata")
    try:
        metadata = json.loads(text)
    except (ValueError, RecursionError) as error:
        raise r.fail(f"take {name!r}: metadata is not valid JSON ({str(error)[:80]})", metadata_at) from None
    if not isinstance(metadata, dict):
        raise r.fail(f"take {name!r}: metadata must be a JSON object, got {type(metadata).__name__}", metadata_at)
    return name, take_start, duration, loop, metadata


def _read_compressed_take(r: _SectionReader, start: int, name: str, bones: set, take_start: float, duration: float,
                          loop: int, metadata: dict, record: int = 1, names: list[str] = ()) -> Take:
    """A compressed take's record (take encoding ``record``: the first, the compact or the packed one; ``names``
    the skeleton's bones in order), its structure checked; a structural error points at the record of the part it
    names (a take whose streams are damaged raises on first sampling)."""
    try:
        if record == codec.PACKED_ENCODING:
            encoded, offsets = read_packed(r, name, list(names))
        elif record == codec.COMPACT_ENCODING:
            encoded, offsets = read_compact(r, name, bones)
        else:
            encoded, offsets = _read_encoded(r, name, bones)
    except DragonflyFormatError as error:
        if getattr(error, "offset", None) is not None:
            raise
        raise r.fail(f"take {name!r}: {error}") from None
    section, source = r.name, r.source  # (not the reader: the take must not keep the file's bytes alive)

    def fail(message: str, offset: int) -> DragonflyFormatError:
        return _error(section, offset, message, source)

    try:
        # the structure is checked now; the streams' contents when the take is first sampled (or decoded), where
        # an error names the byte offset of the part it is about as well
        return lazy_take(encoded, name, take_start, duration, LoopMode(loop), metadata, offsets, fail)
    except DragonflyError as error:
        # the decoder names the part ("bone 'hip' rotation: ..."): point at its record
        message = str(error)
        named = [part for part in offsets if message.startswith(f"{part}:")]
        offset = offsets[max(named, key=len)] if named else start
        raise r.fail(f"take {name!r}: {message}", offset) from None


def _read_keyed_tracks(r: _SectionReader, name: str, bones: set) -> list[Track]:
    """A take's tracks stored as keys: each a known bone's channels."""
    track_count = r.u32(f"take {name!r} track count")
    _min_size(r, track_count, 5, f"tracks of take {name!r}")
    tracks, seen = [], set()
    for t in range(track_count):
        track_at, bone, mask = _track_header(r, f"take {name!r}", t, bones, seen)
        if mask & ~7:
            raise r.fail(f"take {name!r} track {bone!r}: unknown channel bits {mask:#x}", r.pos - 1)
        # saved rotation keys are unit already: Channel keeps the file's bits (it renormalises only keys whose
        # norm is more than 1e-15 off)
        channels = {kind: _read_channel(r, kind, f"take {name!r} bone {bone!r} {kind}")
                    for kind in CHANNELS if mask & _CHANNEL_BITS[kind]}
        with _Converting(r, track_at, f"take {name!r} track {bone!r}"):
            tracks.append(Track(bone, **channels))
    return tracks
