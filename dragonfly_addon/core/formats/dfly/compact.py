"""Reading the compact compressed-take records: take encoding 2 (format version ``COMPACT_CODEC_VERSION``) and the
packed record, take encoding 3 (``PACKED_CODEC_VERSION``).

Field by field, each checked against the bytes the section has left before anything is allocated for it; the
layouts are in ``docs/dfly-format.md``, and :func:`~dragonfly_addon.core.compressed.compact_record` and
:func:`~dragonfly_addon.core.compressed.packed_record` write them.
"""

from __future__ import annotations

import math
import struct

import numpy as np

from ... import compressed as codec
from ...animation import CHANNEL_WIDTH, Interpolation
from ...errors import DragonflyFormatError
from .sections import _min_size, _SectionReader, _track_codes


def _varint(r: _SectionReader, what: str, limit: int = 2 ** 64 - 1) -> int:
    """An unsigned LEB128 number (at most ``VARINT_BYTES`` bytes), refused above ``limit``."""
    at, value, shift = r.pos, 0, 0
    for _ in range(codec.VARINT_BYTES):
        r.need(1, what)
        byte = r.data[r.pos]
        r.pos += 1
        value |= (byte & 0x7F) << shift
        shift += 7
        if not byte & 0x80:
            if value > limit:
                raise r.fail(f"{what}: {value} is out of range (at most {limit})", at)
            return value
    raise r.fail(f"{what}: a number longer than {codec.VARINT_BYTES} bytes", at)


def _signed(r: _SectionReader, what: str) -> int:
    value = _varint(r, what, 2 ** 63 - 1)
    return (value >> 1) ^ -(value & 1)


def _floats(r: _SectionReader, count: int, dtype: str, what: str) -> np.ndarray:
    """``count`` little-endian floats, checked finite."""
    size = np.dtype(dtype).itemsize * count
    r.need(size, what)
    at = r.pos
    values = np.frombuffer(r.data, dtype=dtype, count=count, offset=r.pos).astype(np.float64)
    r.pos += size
    bad = np.flatnonzero(~np.isfinite(values))
    if len(bad):
        raise r.fail(f"{what}: number {int(bad[0])} is not finite ({values[bad[0]]})", at + size // count * int(bad[0]))
    return values


def _bytes(r: _SectionReader, count: int, what: str) -> np.ndarray:
    r.need(count, what)
    out = np.frombuffer(r.data, dtype=np.uint8, count=count, offset=r.pos).copy()
    r.pos += count
    return out


def _bone_name(r, where: str, t: int, track_at: int, bones) -> str:
    """Track ``t``'s bone name (a varint length, then UTF-8), which must be one of ``bones``."""
    length = _varint(r, f"{where} track #{t} bone name length")
    raw = bytes(_bytes(r, length, f"{where} track #{t} bone name ({length} bytes)"))
    try:
        bone = raw.decode("utf-8")
    except UnicodeDecodeError as error:
        raise r.fail(f"{where} track #{t} bone name is not valid UTF-8 ({error.reason})", track_at) from None
    if bone not in bones:
        raise r.fail(f"{where}: track for unknown bone {bone!r}", track_at)
    return bone


def _raw_values(r: _SectionReader, code: codec.ChannelCode, keys: int, width: int, label: str) -> codec.ChannelCode:
    """A verbatim channel's float64 values (and CUBICSPLINE tangents), the size checked before reading."""
    arrays = 3 if code.interpolation == Interpolation.CUBICSPLINE else 1
    _min_size(r, keys, 8 * width * arrays, f"{label} values")
    parts = [_floats(r, keys * width, "<f8", f"{label} values").reshape(keys, width) for _ in range(arrays)]
    code.values = parts[0]
    if arrays == 3:
        code.in_tangents, code.out_tangents = parts[1:]
    return code


def _codec_header(r: _SectionReader, where: str) -> tuple[float, float, int]:
    """A compressed record's tolerance and distance (float64, >= 0) and its time base count."""
    header_at = r.pos
    tolerance, distance = _floats(r, 2, "<f8", f"{where} codec header")
    for label, value, offset in (("tolerance", tolerance, header_at), ("distance", distance, header_at + 8)):
        if value < 0:
            raise r.fail(f"{where}: codec {label} {value} must be finite and >= 0", offset)
    base_count = _varint(r, f"{where} time base count")
    _min_size(r, base_count, 2, f"time bases of {where}")
    return tolerance, distance, base_count


def read_compact(r: _SectionReader, name: str, bones: set) -> tuple[codec.EncodedTake, dict[str, int]]:
    """A compact record and the byte offset of each part it names (as ``takes._read_encoded``)."""
    where = f"take {name!r}"
    tolerance, distance, base_count = _codec_header(r, where)
    offsets: dict[str, int] = {}
    bases = [_time_base(r, f"{where} time base #{b}", b, offsets) for b in range(base_count)]
    track_count = _varint(r, f"{where} track count")
    _min_size(r, track_count, 3, f"tracks of {where}")
    tracks, seen, used = [], set(), set()
    for t in range(track_count):
        track_at = r.pos
        bone = _bone_name(r, where, t, track_at, bones)
        if bone in seen:
            raise r.fail(f"{where}: bone {bone!r} has two tracks", track_at)
        seen.add(bone)
        offsets[f"bone {bone!r}"] = track_at
        mask = r.u8(f"{where} track {bone!r} channel mask")
        codes = _track_codes(r, where, bone, mask, offsets, used,
                             lambda r, label, kind: _channel_code(r, label, kind, bases))
        tracks.append(codec.EncodedTrack(bone, codes))
    unused = sorted(set(range(base_count)) - used)
    if unused:
        raise r.fail(f"{where} time base #{unused[0]}: not used by any channel", offsets[f"time base {unused[0]}"])
    counts = codec.lattice_counts(tracks, bases)
    blocks, sizes = codec.block_layout(counts)
    widths_at = r.pos
    packed = _bytes(r, -(-codec.WIDTH_BITS * int(blocks.sum()) // 8), f"{where} block widths")
    widths = codec.unpack_widths(packed, int(blocks.sum()))
    wide = np.flatnonzero(widths > codec.MAX_WIDTH)
    if len(wide):
        raise r.fail(f"{where}: residuals: block {int(wide[0])} is {int(widths[wide[0]])} bits wide "
                     f"(at most {codec.MAX_WIDTH})", widths_at)
    offsets["residuals"] = r.pos
    bits = int((widths.astype(np.int64) * sizes).sum())
    stream = _bytes(r, -(-bits // 8), f"{where} residual stream")
    unary_length = _varint(r, f"{where} unary parts length")
    offsets["unary parts"] = r.pos
    unary = _bytes(r, unary_length, f"{where} unary parts")
    return codec.EncodedTake(tracks, bases, widths, stream, unary, float(tolerance), float(distance)), offsets


def _time_base(r: _SectionReader, label: str, b: int, offsets: dict[str, int]) -> codec.TimeBase:
    at = r.pos
    offsets[f"time base {b}"] = at
    kind = r.u8(f"{label} kind")
    if kind != codec.EXPLICIT and kind not in codec.GRID_KINDS:
        raise r.fail(f"{label}: unknown kind {kind} (0 uniform, 1 grid, 2 explicit, 3 uniform over a rate, "
                     f"4 grid over a rate)", at)
    keys = _varint(r, f"{label} key count", 2 ** 32 - 1)
    if keys == 0:
        raise r.fail(f"{label}: a time base needs at least one key", at)
    if kind == codec.EXPLICIT:
        _min_size(r, keys, 8, f"{label} times")
        times_at = r.pos
        times = _floats(r, keys, "<f8", f"{label} times")
        steps = np.flatnonzero(np.diff(times) <= 0)
        if len(steps):
            raise r.fail(f"{label}: key times must be strictly increasing; #{int(steps[0]) + 1} "
                         f"({times[steps[0] + 1]}) follows {times[steps[0]]}", times_at + 8 * int(steps[0] + 1))
        return codec.TimeBase(kind, keys, times=times)
    start, step = _floats(r, 2, "<f8", f"{label} start and step")
    if not step > 0:
        raise r.fail(f"{label}: start {start} and step {step} must be finite, the step positive", at)
    indices = _grid_indices(r, label, keys, at) if kind in codec.INDEXED_KINDS else None
    return codec.TimeBase(kind, keys, float(start), float(step), indices=indices)


def _grid_indices(r: _SectionReader, label: str, keys: int, at: int) -> np.ndarray:
    """A grid's ``keys`` indices (uint32): the first, then each gap minus one, as varints."""
    _min_size(r, keys, 1, f"{label} indices")
    gaps = np.array([_varint(r, f"{label} index #{i}", 2 ** 32 - 1) for i in range(keys)], dtype=np.int64)
    gaps[1:] += 1
    indices = np.cumsum(gaps)
    if indices[-1] > 2 ** 32 - 1:
        raise r.fail(f"{label}: grid index {int(indices[-1])} is out of range (at most {2 ** 32 - 1})", at)
    return indices.astype(np.uint32)


def _channel_code(r: _SectionReader, label: str, kind: str, bases: list[codec.TimeBase]) -> codec.ChannelCode:
    at = r.pos
    mode, kind_code = r.unpack("BB", f"{label} code")
    if mode not in Interpolation._value2member_map_:
        raise r.fail(f"{label}: unknown interpolation mode {mode}", at)
    if kind_code not in (codec.RAW, codec.LATTICE):
        raise r.fail(f"{label}: unknown codec {kind_code} (0 verbatim, 1 lattice)", at + 1)
    base_index = _varint(r, f"{label} time base")
    if base_index >= len(bases):
        raise r.fail(f"{label}: time base {base_index} out of range (the take has {len(bases)})", at + 2)
    code = codec.ChannelCode(kind, Interpolation(mode), base_index, kind_code)
    keys, width = bases[base_index].count, CHANNEL_WIDTH[kind]
    if kind_code == codec.RAW:
        return _raw_values(r, code, keys, width, label)
    if code.interpolation == Interpolation.CUBICSPLINE:
        raise r.fail(f"{label}: a CUBICSPLINE channel cannot be on a lattice", at)
    if keys < 2:
        raise r.fail(f"{label}: a lattice channel needs at least 2 keys, time base #{base_index} has {keys}", at)
    form_at = r.pos
    form, packed_orders = r.unpack("BB", f"{label} lattice form and orders")
    if form not in (codec.PLAIN, codec.RELATIVE) or (form == codec.RELATIVE and kind != "rotation"):
        raise r.fail(f"{label}: lattice form {form} is not valid for {kind}", form_at)
    components = 3 if form == codec.RELATIVE else width
    orders = np.array([(packed_orders >> (2 * c)) & 3 for c in range(components)], dtype=np.uint8)
    if (orders > 2).any() or packed_orders >> (2 * components):
        c = int(np.argmax(orders > 2)) if (orders > 2).any() else components
        raise r.fail(f"{label}: component {c}: prediction order {packed_orders >> (2 * c) & 3} (0, 1 or 2 allowed)",
                     form_at + 1)
    step_at = r.pos
    numbers = _floats(r, 1 + components, "<f4", f"{label} lattice step and base")
    if not numbers[0] > 0:
        raise r.fail(f"{label}: lattice step {numbers[0]} must be finite and positive", step_at)
    code.form, code.step, code.base, code.orders = form, float(numbers[0]), numbers[1:], orders
    if form == codec.RELATIVE:
        reference_at = r.pos
        stored = _floats(r, 4, "<f4", f"{label} reference rotation")
        norm = float(np.linalg.norm(stored))
        if abs(norm - 1.0) > 1e-6:
            raise r.fail(f"{label}: reference rotation is not a unit quaternion (norm {norm:.9g})", reference_at)
        code.reference = codec.reference_from_float32(stored.astype(np.float32))
    initial = np.zeros((components, 2), dtype=np.int64)
    for c, order in enumerate(orders):
        if order >= 1:
            initial[c, 0] = _signed(r, f"{label} component {c} initial index")
        if order == 2:
            initial[c, 1] = _signed(r, f"{label} component {c} initial difference")
    code.initial = initial
    return code


# ------------------------------------------------------------------------------ the packed record (encoding 3)


def read_packed(r: _SectionReader, name: str, bones: list[str]) -> tuple[codec.EncodedTake, dict[str, int]]:
    """A packed record (format version ``PACKED_CODEC_VERSION``, take encoding 3) and the byte offset of each part it
    names; ``bones`` are the skeleton's bone names, in order (tracks may name them by index)."""
    where = f"take {name!r}"
    flags_at = r.pos
    flags = r.u8(f"{where} record flags")
    if flags & ~1:
        raise r.fail(f"{where}: unknown record flags {flags:#x} (bit 0: tracks by a bitmap of the skeleton)", flags_at)
    tolerance, distance, base_count = _codec_header(r, where)
    offsets: dict[str, int] = {}
    bases = [_packed_time_base(r, f"{where} time base #{b}", b, offsets) for b in range(base_count)]
    names = _packed_bones(r, where, flags & 1, bones)
    masks_at = r.pos
    masks = codec.unpack_bits(_bytes(r, -(-3 * len(names) // 8), f"{where} channel masks"),
                              np.array([3], np.uint8), np.array([len(names)], np.int64)).astype(int)
    _check_padding(r, masks_at, 3 * len(names), f"{where} channel masks")
    empty = np.flatnonzero(masks == 0)
    if len(empty):
        raise r.fail(f"{where} track {names[empty[0]][1]!r}: channel mask 0 (bits 1, 2, 4, at least one)",
                     masks_at + 3 * int(empty[0]) // 8)
    tracks, used, state = [], set(), {"previous": 0}
    for (track_at, bone), mask in zip(names, masks):
        offsets[f"bone {bone!r}"] = track_at
        codes = _track_codes(r, where, bone, int(mask), offsets, used,
                             lambda r, label, kind: _packed_code(r, label, kind, bases, state))
        tracks.append(codec.EncodedTrack(bone, codes))
    unused = sorted(set(range(base_count)) - used)
    if unused:
        raise r.fail(f"{where} time base #{unused[0]}: not used by any channel", offsets[f"time base {unused[0]}"])
    counts = codec.lattice_counts(tracks, bases)
    blocks = int((-(-counts // codec.BLOCK)).sum())
    widths_at = r.pos
    offsets["block parameters"] = widths_at
    if blocks > 8 * (r.end - r.pos):  # every block's code is at least one bit
        raise r.fail(f"{where}: block parameters: {blocks} blocks need at least {-(-blocks // 8)} bytes, the section "
                     f"has {r.end - r.pos} left", widths_at)
    available = min(r.end - r.pos, -(-(2 * codec._DELTA_PREFIX + 1) * blocks // 8))
    bits = np.unpackbits(np.frombuffer(r.data, np.uint8, available, r.pos), bitorder="little")
    try:
        widths, length = codec.unpack_width_deltas(bits, blocks)
    except DragonflyFormatError as error:
        raise r.fail(f"{where}: {error}", widths_at) from None
    bad = np.flatnonzero((widths < 0) | (widths > codec.MAX_WIDTH))
    if len(bad):
        raise r.fail(f"{where}: block parameters: block {int(bad[0])} is {int(widths[bad[0]])} bits wide "
                     f"(0 to {codec.MAX_WIDTH})", widths_at)
    r.pos += -(-length // 8)
    _check_padding(r, widths_at, length, f"{where} block parameters")
    widths = widths.astype(np.uint8)
    _, sizes = codec.block_layout(counts)
    offsets["residuals"] = r.pos
    stream = _bytes(r, -(-int((widths.astype(np.int64) * sizes).sum()) // 8), f"{where} residual stream")
    unary_length = _varint(r, f"{where} unary parts length")
    offsets["unary parts"] = r.pos
    unary = _bytes(r, unary_length, f"{where} unary parts")
    return codec.EncodedTake(tracks, bases, widths, stream, unary, float(tolerance), float(distance)), offsets


def _check_padding(r: _SectionReader, at: int, bits: int, what: str) -> None:
    """The bits after the first ``bits`` of the bytes from ``at`` up to the reader's position must be 0."""
    if bits % 8 and r.data[at + bits // 8] >> (bits % 8):
        raise r.fail(f"{what}: padding bits after the last field are not 0", at + bits // 8)


def _packed_bones(r: _SectionReader, where: str, bitmap: int, bones: list[str]) -> list[tuple[int, str]]:
    """Each track's offset and bone: a bitmap over the skeleton's bones, or per track a bone index or name."""
    at = r.pos
    if bitmap:
        present = np.unpackbits(_bytes(r, -(-len(bones) // 8), f"{where} track bitmap"), bitorder="little")
        if present[len(bones):].any():
            raise r.fail(f"{where}: track bitmap: bit {len(bones) + int(np.argmax(present[len(bones):]))} is set, the "
                         f"skeleton has {len(bones)} bones", at)
        return [(at, bones[i]) for i in np.flatnonzero(present)]
    count = _varint(r, f"{where} track count")
    _min_size(r, count, 1, f"tracks of {where}")
    out, seen = [], set()
    for t in range(count):
        track_at = r.pos
        index = _varint(r, f"{where} track #{t} bone", len(bones))
        if index:
            bone = bones[index - 1]
        else:
            bone = _bone_name(r, where, t, track_at, bones)
        if bone in seen:
            raise r.fail(f"{where}: bone {bone!r} has two tracks", track_at)
        seen.add(bone)
        out.append((track_at, bone))
    return out


def _packed_time_base(r: _SectionReader, label: str, b: int, offsets: dict[str, int]) -> codec.TimeBase:
    at = r.pos
    byte = r.u8(f"{label} kind")
    kind, whole_start, whole_step = byte & 7, byte & 16, byte & 32
    if (kind != codec.EXPLICIT and kind not in codec.GRID_KINDS) or byte & 8 or (
            kind == codec.EXPLICIT and byte & 48):
        raise r.fail(f"{label}: unknown kind byte {byte:#x} (kinds 0 uniform, 1 grid, 2 explicit, 3 uniform over a "
                     f"rate, 4 grid over a rate; bit 4 an integer start, bit 5 an integer step)", at)
    if kind == codec.EXPLICIT:
        r.pos = at  # as the compact record stores it
        return _time_base(r, label, b, offsets)
    r.pos = at + 1
    keys = _varint(r, f"{label} key count", 2 ** 32 - 1)
    if keys == 0:
        raise r.fail(f"{label}: a time base needs at least one key", at)
    offsets[f"time base {b}"] = at
    start = float(_signed(r, f"{label} start")) if whole_start else _floats(r, 1, "<f8", f"{label} start")[0]
    step = float(_varint(r, f"{label} step")) if whole_step else _floats(r, 1, "<f8", f"{label} step")[0]
    if not step > 0 or (whole_start and abs(start) >= 2 ** 53):
        raise r.fail(f"{label}: start {start} and step {step} must be finite, the step positive", at)
    indices = None
    if kind in codec.INDEXED_KINDS:
        indices = _grid_indices(r, label, keys, at)
    return codec.TimeBase(kind, keys, float(start), float(step), indices=indices)


def _packed_code(r: _SectionReader, label: str, kind: str, bases: list[codec.TimeBase],
                 state: dict) -> codec.ChannelCode:
    at = r.pos
    head = r.u8(f"{label} code")
    mode, lattice, base_mode = head & 3, head >> 2 & 1, head >> 3 & 3
    if base_mode == 3:
        raise r.fail(f"{label}: time base mode 3 (0 the previous channel's, 1 the next one, 2 a number follows)", at)
    base_index = state["previous"] + (base_mode == 1)
    if base_mode == 2:
        base_index = _varint(r, f"{label} time base")
    if base_index >= len(bases):
        raise r.fail(f"{label}: time base {base_index} out of range (the take has {len(bases)})", at)
    state["previous"] = base_index
    code = codec.ChannelCode(kind, Interpolation(mode), base_index, codec.LATTICE if lattice else codec.RAW)
    keys, width = bases[base_index].count, CHANNEL_WIDTH[kind]
    if not lattice:
        if head & 0xE0:
            raise r.fail(f"{label}: verbatim channel with lattice bits {head & 0xE0:#x}", at)
        return _raw_values(r, code, keys, width, label)
    relative, has_basis, per_component = head >> 5 & 1, head >> 6 & 1, head >> 7 & 1
    if code.interpolation == Interpolation.CUBICSPLINE:
        raise r.fail(f"{label}: a CUBICSPLINE channel cannot be on a lattice", at)
    if keys < 2:
        raise r.fail(f"{label}: a lattice channel needs at least 2 keys, time base #{base_index} has {keys}", at)
    if relative and kind != "rotation":
        raise r.fail(f"{label}: lattice form {codec.RELATIVE} is not valid for {kind}", at)
    if has_basis and not relative:
        raise r.fail(f"{label}: a basis needs the relative form", at)
    components = 3 if relative else width
    orders_at = r.pos
    packed_orders = r.u8(f"{label} prediction orders")
    orders = [(packed_orders >> (2 * c)) & 3 for c in range(components)]
    if 3 in orders or packed_orders >> (2 * components):
        c = orders.index(3) if 3 in orders else components
        raise r.fail(f"{label}: component {c}: prediction order {packed_orders >> (2 * c) & 3} (0, 1 or 2 allowed)",
                     orders_at)
    step_at = r.pos
    count = components if per_component else 1
    r.need(2 * count, f"{label} lattice steps")
    # a 16-bit step is the top half of a float32 (struct reads it as one, exactly)
    steps = struct.unpack_from(f"<{count}f", b"".join(b"\0\0" + bytes(r.data[r.pos + 2 * i:r.pos + 2 * i + 2])
                                                       for i in range(count)))
    r.pos += 2 * count
    for i, step in enumerate(steps):
        if not (math.isfinite(step) and step > 0):
            raise r.fail(f"{label}: lattice step {step} must be finite and positive", step_at + 2 * i)
    base_at = r.pos
    multiples = [_signed(r, f"{label} component {c} base") for c in range(components)]
    if max(abs(m) for m in multiples) > codec.MAX_BASE:
        raise r.fail(f"{label}: lattice base multiple out of range (at most 2**53)", base_at)
    per = steps if per_component else steps * components
    code.form = codec.RELATIVE if relative else codec.PLAIN
    code.step = np.array(steps) if per_component else steps[0]
    code.base = np.array([float(m) * s for m, s in zip(multiples, per)])  # below 2**53 * 2**128: finite
    code.orders = np.array(orders, dtype=np.uint8)
    for part, wanted in (("reference", relative), ("basis", has_basis)):
        if wanted:
            r.need(6, f"{label} {part} rotation")
            triple = struct.unpack_from("<3h", r.data, r.pos)
            r.pos += 6
            setattr(code, part, codec.rotation_from_int16(triple))
    initial = [[0, 0] for _ in range(components)]
    for c, order in enumerate(orders):
        if order >= 1:
            initial[c][0] = _varint(r, f"{label} component {c} initial index", codec.MAX_LEVEL)
        if order == 2:
            initial[c][1] = _signed(r, f"{label} component {c} initial difference")
    initial = np.array(initial, dtype=np.int64)
    code.initial = initial
    return code
