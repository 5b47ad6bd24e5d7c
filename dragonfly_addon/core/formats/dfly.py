"""The ``.dfly`` binary model file: save and load an :class:`AnimatedModel` safely, fast and bit-exactly.

Layout (full table in ``docs/dfly-format.md``): a 32-byte header (magic, format version, total byte count, section
count, CRC-32 of header and table), a section table (tag, CRC-32, offset, size, element count per section), then
the sections in the thesis's depth-first order: ``MODL`` (name), ``VERT`` (vertex arrays), ``INDX`` (triangles),
``ATTR`` (per-vertex material indices: the thesis's attribute buffer), ``MATL`` (materials), ``BONE`` (skeleton),
``TAKE`` (takes, their tracks and keys). Everything is little-endian. Arrays are raw numpy buffers whose data
starts on a 16-byte boundary of the file, read with :func:`numpy.frombuffer`; strings are length-prefixed UTF-8.

The reader checks every count and size against the bytes really present before it creates anything, so a damaged
or hostile file raises :class:`DragonflyFormatError` naming the section and byte offset (its ``section`` and
``offset`` attributes hold them too) and nothing else escapes. Saving writes a temporary file in the target's
folder and renames it over the target, so a crash never leaves half a file.
"""

from __future__ import annotations

import json
import mmap
import os
import struct
import tempfile
import zlib
from pathlib import Path

import numpy as np

from .. import compressed as codec
from ..animation import CHANNEL_WIDTH, CHANNELS, Channel, Interpolation, LoopMode, Take, Track
from ..errors import DragonflyError, DragonflyFormatError
from ..model import AnimatedModel, Geometry, Material
from ..skeleton import Skeleton

MAGIC = b"DFLY\r\n\x1a\n"  #: like PNG's: catches text-mode transfers (CRLF / LF conversion) and truncation to 7 bits
VERSION = 2  #: the newest format version this module reads and writes; files with a newer version are refused
#: the version written for models without compressed takes (readable by every Dragonfly); version 2 adds a take
#: encoding byte and the compressed take record (``core.compress``)
BASE_VERSION = 1
ALIGN = 16  #: array data starts on a multiple of this many bytes from the start of the file

_HEADER = struct.Struct("<8sIIQII")  # magic, version, flags, file size, section count, CRC-32 of header + table
_ENTRY = struct.Struct("<4sIQQQ")  # tag, CRC-32 of the section's bytes, offset, size, element count
_ARRAY = struct.Struct("<BBH")  # dtype code, ndim, flags (0); then ndim u64 dimensions, zero padding, data
_MATERIAL_FLOATS = 11  # ambient 3, diffuse 4, specular 3, specular power

#: section tags in the order they must appear; VERT, INDX and ATTR are present together or not at all
SECTIONS = (b"MODL", b"VERT", b"INDX", b"ATTR", b"MATL", b"BONE", b"TAKE")
_REQUIRED = {b"MODL", b"MATL", b"BONE", b"TAKE"}
_GEOMETRY = (b"VERT", b"INDX", b"ATTR")

#: array dtype codes (code 0 marks an absent optional array)
DTYPES = {1: np.dtype("<u1"), 2: np.dtype("<u2"), 3: np.dtype("<u4"), 4: np.dtype("<i4"), 5: np.dtype("<i8"),
          6: np.dtype("<f4"), 7: np.dtype("<f8")}
_CODES = {dtype: code for code, dtype in DTYPES.items()}
_FLOAT_CODES = frozenset({6, 7})
_INT_CODES = frozenset({1, 2, 3, 4, 5})
_SIGNED_CODES = frozenset({4, 5})
_BYTE_CODES = frozenset({1})
_CHANNEL_BITS = {"translation": 1, "rotation": 2, "scale": 4}
_F8 = np.dtype("<f8")


def _align(offset: int) -> int:
    return -offset % ALIGN


# ----------------------------------------------------------------------------------------------------- writing


class _SectionWriter:
    """Collects one section's bytes as chunks (small ``bytes`` and large array buffers, never copied)."""

    def __init__(self, offset: int):
        self.start = offset
        self.pos = offset
        self.chunks: list = []
        self.crc = 0

    def raw(self, data) -> None:
        self.chunks.append(data)
        self.crc = zlib.crc32(data, self.crc)
        self.pos += len(data) if isinstance(data, (bytes, bytearray)) else data.nbytes

    def pack(self, fmt: str, *values) -> None:
        self.raw(struct.pack("<" + fmt, *values))

    def string(self, text: str) -> None:
        data = text.encode("utf-8")
        self.raw(struct.pack("<I", len(data)) + data)

    def array(self, array: np.ndarray | None, dtype: np.dtype = _F8) -> None:
        """An array record (an absent one for None); floats go in as ``<f8``, indices as the ``dtype`` given."""
        if array is None:
            self.raw(_ARRAY.pack(0, 0, 0))
            return
        array = np.ascontiguousarray(array, dtype=dtype)
        header = _ARRAY.pack(_CODES[array.dtype], array.ndim, 0) + struct.pack(f"<{array.ndim}Q", *array.shape)
        self.raw(header + bytes(_align(self.pos + len(header))))
        if array.size:
            self.raw(array.reshape(-1).view(np.uint8))

    @property
    def size(self) -> int:
        return self.pos - self.start


def _index_dtype(array: np.ndarray) -> np.dtype:
    """The smallest unsigned dtype holding every (non-negative) index; the reader widens it back exactly."""
    if array.size == 0 or array.min() < 0:
        return np.dtype("<i8") if array.dtype.itemsize > 4 else np.dtype("<i4")
    top = int(array.max())
    return np.dtype("<u1") if top < 256 else np.dtype("<u2") if top < 65536 else (
        np.dtype("<u4") if top < 2**32 else np.dtype("<i8"))


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (tuple, set, frozenset)):
        return list(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _write_model(section: _SectionWriter, model: AnimatedModel) -> None:
    section.string(model.name)


def _write_vertices(section: _SectionWriter, g: Geometry) -> None:
    for array in (g.positions, g.normals, g.uv0, g.uv1):
        section.array(array)
    section.array(g.joints, _index_dtype(g.joints))
    section.array(g.weights)
    section.array(g.extra_joints, None if g.extra_joints is None else _index_dtype(g.extra_joints))
    section.array(g.extra_weights)


def _write_materials(section: _SectionWriter, materials: list[Material]) -> None:
    for m in materials:
        section.string(m.name)
        section.pack(f"{_MATERIAL_FLOATS}d", *m.ambient, *m.diffuse, *m.specular, m.specular_power)
        section.string(m.texture)
        section.array(None if m.image is None else np.frombuffer(m.image, dtype=np.uint8), np.dtype("<u1"))


def _write_skeleton(section: _SectionWriter, skeleton: Skeleton) -> None:
    for name in skeleton.names:
        section.string(name)
    section.array(skeleton.parents, np.dtype("<i4"))
    for array in (skeleton.rest_translations, skeleton.rest_rotations, skeleton.rest_scales, skeleton.inverse_bind):
        section.array(array, np.dtype("<f8"))


def _write_takes(section: _SectionWriter, takes: list[Take], version: int = BASE_VERSION) -> None:
    for take in takes:
        _write_take(section, take, version)


def _write_take(section: _SectionWriter, take: Take, version: int) -> None:
    try:
        metadata = json.dumps(take.metadata, default=_json_default, ensure_ascii=False)
    except (TypeError, ValueError) as error:
        raise DragonflyFormatError(f"take {take.name!r}: metadata cannot be stored as JSON: {error}") from None
    section.string(take.name)
    section.pack("ddB", take.start, take.duration, int(take.loop))
    section.string(metadata)
    encoded = codec.encoding(take) if version >= 2 else None
    if version >= 2:
        section.pack("B", 0 if encoded is None else 1)
    if encoded is not None:
        _write_encoded(section, encoded)
        return
    section.pack("I", len(take.tracks))
    for track in take.tracks:
        section.string(track.bone)
        channels = track.channels()
        section.pack("B", sum(_CHANNEL_BITS[name] for name, _ in channels))
        for _name, channel in channels:
            section.pack("B", int(channel.interpolation))
            section.array(channel.times, np.dtype("<f8"))
            section.array(channel.values, np.dtype("<f8"))
            if channel.interpolation == Interpolation.CUBICSPLINE:
                section.array(channel.in_tangents, np.dtype("<f8"))
                section.array(channel.out_tangents, np.dtype("<f8"))


def _write_encoded(section: _SectionWriter, encoded: codec.EncodedTake) -> None:
    """A compressed take's record (version 2): time bases, channel codes, block widths, residual stream."""
    section.pack("ddI", encoded.tolerance, encoded.distance, len(encoded.time_bases))
    for base in encoded.time_bases:
        section.pack("BI", base.kind, base.count)
        if base.kind in codec.GRID_KINDS:
            section.pack("dd", base.start, base.step)
        if base.kind in codec.INDEXED_KINDS:
            section.array(base.indices, np.dtype("<u4"))
        elif base.kind == codec.EXPLICIT:
            section.array(base.times, np.dtype("<f8"))
    section.pack("I", len(encoded.tracks))
    for track in encoded.tracks:
        section.string(track.bone)
        section.pack("B", sum(_CHANNEL_BITS[code.kind] for code in track.channels))
        for code in track.channels:
            section.pack("BBI", int(code.interpolation), code.codec, code.time_base)
            if code.codec == codec.RAW:
                section.array(code.values, np.dtype("<f8"))
                if code.interpolation == Interpolation.CUBICSPLINE:
                    section.array(code.in_tangents, np.dtype("<f8"))
                    section.array(code.out_tangents, np.dtype("<f8"))
                continue
            section.pack("Bd", code.form, code.step)
            section.pack(f"{code.components}d", *code.base)
            if code.form == codec.RELATIVE:
                section.pack("4d", *code.reference)
            for order, (first, second) in zip(code.orders, code.initial):
                section.pack("Bqq", int(order), int(first), int(second))
    section.array(codec.pack_widths(encoded.widths), np.dtype("<u1"))
    section.array(encoded.stream, np.dtype("<u1"))
    section.array(encoded.unary, np.dtype("<u1"))


def take_record_size(take: Take) -> int:
    """Bytes ``take`` occupies in a ``.dfly`` TAKE section (version 2 layout, laid out from an aligned offset)."""
    section = _SectionWriter(0)
    _write_take(section, take, VERSION)
    return section.size


def _layout(model: AnimatedModel) -> tuple[bytes, list[_SectionWriter]]:
    """Header + table bytes and every section's chunks, at their final offsets."""
    if not isinstance(model, AnimatedModel):
        raise DragonflyFormatError(f"save: expected an AnimatedModel, got {type(model).__name__}")
    g = model.geometry
    plan = [(b"MODL", 1, lambda s: _write_model(s, model))]
    if g is not None:
        plan += [(b"VERT", g.vertex_count, lambda s: _write_vertices(s, g)),
                 (b"INDX", g.triangle_count, lambda s: s.array(g.indices, _index_dtype(g.indices))),
                 (b"ATTR", g.vertex_count, lambda s: s.array(g.material_indices, _index_dtype(g.material_indices)))]
    plan += [(b"MATL", len(model.materials), lambda s: _write_materials(s, model.materials)),
             (b"BONE", model.skeleton.bone_count, lambda s: _write_skeleton(s, model.skeleton)),
             (b"TAKE", len(model.takes), lambda s: _write_takes(s, model.takes, version))]
    version = VERSION if any(codec.encoding(take) is not None for take in model.takes) else BASE_VERSION
    offset = _HEADER.size + _ENTRY.size * len(plan)
    sections, table = [], b""
    for tag, count, fill in plan:
        offset += _align(offset)
        section = _SectionWriter(offset)
        fill(section)
        sections.append(section)
        table += _ENTRY.pack(tag, section.crc, section.start, section.size, count)
        offset = section.pos
    head = _HEADER.pack(MAGIC, version, 0, offset, len(plan), 0)[:-4]
    return head + struct.pack("<I", zlib.crc32(table, zlib.crc32(head))) + table, sections


def _write(stream, model: AnimatedModel) -> int:
    head, sections = _layout(model)
    stream.write(head)
    pos = len(head)
    for section in sections:
        stream.write(bytes(section.start - pos))
        for chunk in section.chunks:
            stream.write(chunk)
        pos = section.pos
    return pos


def dumps(model: AnimatedModel) -> bytes:
    """The ``.dfly`` bytes of ``model``."""
    head, sections = _layout(model)
    parts = [head]
    pos = len(head)
    for section in sections:
        parts.append(bytes(section.start - pos))
        parts.extend(section.chunks)
        pos = section.pos
    return b"".join(parts)


def save(model: AnimatedModel, path: str | os.PathLike) -> None:
    """Write ``model`` to ``path`` as ``.dfly``: into a temporary file in the same folder, then renamed over it."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(handle, "wb") as stream:
            _write(stream, model)
            stream.flush()
            os.fsync(stream.fileno())
        try:
            mode = path.stat().st_mode & 0o7777
        except FileNotFoundError:
            umask = os.umask(0)
            os.umask(umask)
            mode = 0o666 & ~umask
        os.chmod(temporary, mode)
        os.replace(temporary, path)
    except BaseException:
        try:
            os.unlink(temporary)
        except OSError:
            pass
        raise


# ----------------------------------------------------------------------------------------------------- reading


def _error(section: str, offset: int, message: str, source: str | None = None) -> DragonflyFormatError:
    prefix = f"{source}: " if source else ""
    error = DragonflyFormatError(f"{prefix}{section} section, byte {offset}: {message}")
    error.section = section
    error.offset = offset
    return error


class _SectionReader:
    """Bounds-checked reads inside one section of the file; every failure names the section and byte offset."""

    def __init__(self, data: memoryview, name: str, start: int, end: int, source: str | None = None):
        self.data = data
        self.source = source
        self.name = name
        self.pos = start
        self.end = end
        self.last_offset = start
        self.deferred: list[tuple[str, np.ndarray, int]] = []

    def fail(self, message: str, offset: int | None = None) -> DragonflyFormatError:
        return _error(self.name, self.pos if offset is None else offset, message, self.source)

    def need(self, size: int, what: str) -> None:
        if size > self.end - self.pos:
            raise self.fail(f"{what} needs {size} bytes but the section has only {self.end - self.pos} left")

    def unpack(self, fmt: str, what: str) -> tuple:
        layout = struct.Struct("<" + fmt)
        self.need(layout.size, what)
        values = layout.unpack_from(self.data, self.pos)
        self.pos += layout.size
        return values

    def u8(self, what: str) -> int:
        return self.unpack("B", what)[0]

    def u32(self, what: str) -> int:
        return self.unpack("I", what)[0]

    def string(self, what: str) -> str:
        start = self.pos
        length = self.u32(f"length of {what}")
        self.need(length, f"{what} ({length} bytes)")
        raw = bytes(self.data[self.pos:self.pos + length])
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as error:
            raise self.fail(f"{what} is not valid UTF-8 ({error.reason} at byte {self.pos + error.start})",
                            start) from None
        self.pos += length
        return text

    def array(self, what: str, codes: frozenset, tail: tuple | None, rows: int | None = None,
              optional: bool = False, finite: bool | str = True) -> np.ndarray | None:
        """An array record: dtype and shape checked against ``codes``/``rows``/``tail`` before any view is made.

        ``tail`` None accepts any 2-D shape (the extra influence sets). The result is a view of the file's bytes;
        ``last_offset`` holds the byte offset of its data. Float arrays must be finite; ``finite="defer"`` leaves
        that to :meth:`check_deferred` (the geometry, which the core checks anyway: only its failures pay twice).
        """
        start = self.pos
        code, ndim, flags = self.unpack("BBH", f"{what} header")
        if code == 0:
            if not optional:
                raise self.fail(f"{what} is required but marked absent", start)
            if ndim or flags:
                raise self.fail(f"{what}: absent array with ndim {ndim}, flags {flags}", start)
            return None
        if code not in codes:
            allowed = ", ".join(str(DTYPES[c]) for c in sorted(codes))
            raise self.fail(f"{what}: dtype code {code} ({DTYPES.get(code, 'unknown')}) "
                            f"not allowed here (expected {allowed})", start)
        if flags:
            raise self.fail(f"{what}: unknown array flags {flags:#x}", start)
        expected_ndim = 2 if tail is None else 1 + len(tail)
        if ndim != expected_ndim:
            raise self.fail(f"{what}: {ndim} dimensions, expected {expected_ndim}", start)
        shape = self.unpack(f"{ndim}Q", f"{what} shape")
        if rows is not None and shape[0] != rows:
            raise self.fail(f"{what}: {shape[0]} rows where the section table says {rows}", start)
        if tail is not None and tuple(shape[1:]) != tail:
            raise self.fail(f"{what}: shape {shape}, expected (N, {', '.join(map(str, tail))})", start)
        self.pos += _align(self.pos)
        dtype = DTYPES[code]
        count = 1
        for n in shape:
            count *= n
        self.need(count * dtype.itemsize, f"{what} data of shape {shape}")
        if self.pos > self.end:
            raise self.fail(f"{what}: padding runs past the end of the section")
        if count == 0:
            array = np.zeros(shape, dtype=dtype)
        else:
            array = np.frombuffer(self.data, dtype=dtype, count=count, offset=self.pos).reshape(shape)
        if finite == "defer":
            self.deferred.append((what, array, self.pos))
        elif finite and code in _FLOAT_CODES and count:
            self._check_finite(what, array, self.pos)
        self.last_offset = self.pos
        self.pos += count * dtype.itemsize
        return array

    def _check_finite(self, what: str, array: np.ndarray, offset: int) -> None:
        if array.dtype.kind != "f" or array.size == 0:
            return
        bad = ~np.isfinite(array.reshape(-1))
        if bad.any():
            first = int(np.argmax(bad))
            raise self.fail(f"{what}: non-finite value {array.reshape(-1)[first]} at element {first}",
                            offset + first * array.dtype.itemsize)

    def check_deferred(self) -> None:
        for what, array, offset in self.deferred:
            self._check_finite(what, array, offset)

    def finish(self) -> None:
        if self.pos != self.end:
            raise self.fail(f"{self.end - self.pos} unexpected bytes at the end of the section")

    def check_range(self, array: np.ndarray, lo, hi, what: str, data_offset: int) -> None:
        """Raise naming the first element outside [lo, hi) and its byte offset; ``hi`` may be an array."""
        if array.size == 0:
            return
        flat = array.reshape(-1)
        bad = (flat < lo) | (flat >= hi)
        if bad.any():
            first = int(np.argmax(bad))
            raise self.fail(f"{what} {int(flat[first])} at element {first} is out of range",
                            data_offset + first * array.dtype.itemsize)


class _Converting:
    """Turns core validation errors raised while building objects into format errors naming section and offset."""

    def __init__(self, reader: _SectionReader, offset: int, what: str):
        self.reader, self.offset, self.what = reader, offset, what

    def __enter__(self):
        return self

    def __exit__(self, kind, error, traceback):
        # plain ValueErrors too: a core constructor that trips over odd but well-formed data (say, zero vertices)
        if isinstance(error, (ValueError, TypeError)) and not isinstance(error, DragonflyFormatError):
            raise self.reader.fail(f"{self.what}: {error}", self.offset) from error
        return False


def _min_size(reader: _SectionReader, count: int, per_element: int, what: str) -> None:
    """Refuse element counts the section cannot hold, before anything is created for them."""
    available = reader.end - reader.pos
    if count * per_element > available:
        raise reader.fail(f"{count} {what} need at least {count * per_element} bytes but the section has {available}")


def _read_model(r: _SectionReader, count: int) -> str:
    if count != 1:
        raise r.fail(f"element count {count}, expected 1")
    return r.string("model name")


def _read_vertices(r: _SectionReader, count: int, bone_count: int) -> dict:
    _min_size(r, count, 32, "vertices")
    floats, ints = _FLOAT_CODES, _INT_CODES
    arrays = {"positions": r.array("positions", floats, (3,), count, finite="defer")}
    for name, width in (("normals", 3), ("uv0", 2), ("uv1", 2)):
        arrays[name] = r.array(name, floats, (width,), count, optional=True, finite="defer")
    arrays["joints"] = r.array("joints", ints, (4,), count)
    r.check_range(arrays["joints"], 0, bone_count, f"joints: bone index (of {bone_count} bones)", r.last_offset)
    arrays["weights"] = r.array("weights", floats, (4,), count, finite="defer")
    start = r.pos
    arrays["extra_joints"] = extra = r.array("extra_joints", ints, None, count, optional=True)
    if extra is not None:
        if extra.shape[1] % 4:
            raise r.fail(f"extra_joints: width {extra.shape[1]} is not a multiple of 4", start)
        r.check_range(extra, 0, bone_count, f"extra_joints: bone index (of {bone_count} bones)", r.last_offset)
    start = r.pos
    arrays["extra_weights"] = extra_weights = r.array("extra_weights", floats, None, count, optional=True,
                                                      finite="defer")
    if (extra is None) != (extra_weights is None) or (extra is not None and extra.shape != extra_weights.shape):
        raise r.fail("extra_weights must match extra_joints in presence and shape", start)
    r.finish()
    return arrays


def _read_indices(r: _SectionReader, count: int, vertex_count: int) -> np.ndarray:
    _min_size(r, count, 3, "triangles")
    indices = r.array("indices", _INT_CODES, (3,), count)
    r.check_range(indices, 0, vertex_count, f"indices: vertex index (of {vertex_count} vertices)", r.last_offset)
    r.finish()
    return indices


def _read_attributes(r: _SectionReader, count: int, vertex_count: int, material_count: int) -> np.ndarray:
    if count != vertex_count:
        raise r.fail(f"{count} material indices for {vertex_count} vertices")
    _min_size(r, count, 1, "material indices")
    material_indices = r.array("material indices", _INT_CODES, (), count)
    # as in the core: any non-negative index is accepted when the model has no materials
    r.check_range(material_indices, 0, material_count or 2**63, f"material index (of {material_count} materials)",
                  r.last_offset)
    r.finish()
    return material_indices


def _read_materials(r: _SectionReader, count: int) -> list[Material]:
    _min_size(r, count, 4 + 8 * _MATERIAL_FLOATS + 4 + _ARRAY.size, "materials")
    materials = []
    for i in range(count):
        start = r.pos
        name = r.string(f"material #{i} name")
        numbers = r.unpack(f"{_MATERIAL_FLOATS}d", f"material {name!r} colours")
        for k, value in enumerate(numbers):
            if not np.isfinite(value):
                raise r.fail(f"material {name!r}: non-finite colour value {value}", r.pos - 8 * (_MATERIAL_FLOATS - k))
        texture = r.string(f"material {name!r} texture file name")
        image = r.array(f"material {name!r} image", _BYTE_CODES, (), optional=True)
        with _Converting(r, start, f"material #{i}"):
            materials.append(Material(name=name, ambient=numbers[0:3], diffuse=numbers[3:7], specular=numbers[7:10],
                                      specular_power=numbers[10], texture=texture,
                                      image=None if image is None else image.tobytes()))
    r.finish()
    return materials


def _read_skeleton(r: _SectionReader, count: int) -> Skeleton:
    _min_size(r, count, 4 + 4 + 4 * (3 + 4 + 3 + 16), "bones")
    start = r.pos
    names = [r.string(f"bone #{i} name") for i in range(count)]
    parents = r.array("parents", _SIGNED_CODES, (), count)
    if count:
        bad = (parents < -1) | (parents >= np.arange(count))
        if bad.any():
            i = int(np.argmax(bad))
            raise r.fail(f"bone {names[i]!r} (#{i}): parent index {int(parents[i])} out of range (must be -1 or a "
                         f"bone listed before it)", r.last_offset + i * parents.dtype.itemsize)
    arrays = {}
    for name, tail in (("rest_translations", (3,)), ("rest_rotations", (4,)), ("rest_scales", (3,)),
                       ("inverse_bind", (4, 4))):
        arrays[name] = r.array(name, _FLOAT_CODES, tail, count)
    r.finish()
    with _Converting(r, start, "skeleton"):
        return Skeleton(names, parents, **arrays)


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
    header_at = r.pos
    tolerance, distance, base_count = r.unpack("ddI", f"{where} codec header")
    for label, value, offset in (("tolerance", tolerance, header_at), ("distance", distance, header_at + 8)):
        if not (np.isfinite(value) and value >= 0):
            raise r.fail(f"{where}: codec {label} {value} must be finite and >= 0", offset)
    _min_size(r, base_count, 5, f"time bases of {where}")
    offsets: dict[str, int] = {}
    bases = []
    for b in range(base_count):
        at = r.pos
        kind, keys = r.unpack("BI", f"{where} time base #{b}")
        label = f"{where} time base #{b}"
        offsets[f"time base {b}"] = at
        if kind != codec.EXPLICIT and kind not in codec.GRID_KINDS:
            raise r.fail(f"{label}: unknown kind {kind} (0 uniform, 1 grid, 2 explicit, 3 uniform over a rate, "
                         f"4 grid over a rate)", at)
        if keys == 0:
            raise r.fail(f"{label}: a time base needs at least one key", at)
        if kind == codec.EXPLICIT:
            times = _counted(r, r.array(f"{label} times", _FLOAT_CODES, ()), keys, f"{label}: times")
            _increasing(r, times, r.last_offset, f"{label}: key times")
            bases.append(codec.TimeBase(kind, keys, times=np.array(times, dtype=np.float64)))
            continue
        start, step = r.unpack("dd", f"{label} start and step")
        if not (np.isfinite(start) and np.isfinite(step) and step > 0):
            raise r.fail(f"{label}: start {start} and step {step} must be finite, the step positive", at)
        indices = None
        if kind in codec.INDEXED_KINDS:
            indices = _counted(r, r.array(f"{label} indices", frozenset({3}), ()), keys, f"{label}: indices")
            _increasing(r, indices.astype(np.int64), r.last_offset, f"{label}: grid indices", indices.itemsize)
            indices = np.array(indices, dtype=np.uint32)
        bases.append(codec.TimeBase(kind, keys, float(start), float(step), indices=indices))
    track_count = r.u32(f"{where} track count")
    _min_size(r, track_count, 5, f"tracks of {where}")
    tracks, seen, used = [], set(), set()
    for t in range(track_count):
        track_at, bone, mask = _track_header(r, where, t, bones, seen)
        offsets[f"bone {bone!r}"] = track_at
        if mask & ~7 or not mask:
            raise r.fail(f"{where} track {bone!r}: channel mask {mask:#x} (bits 1, 2, 4, at least one)", r.pos - 1)
        codes = []
        for kind in CHANNELS:
            if not mask & _CHANNEL_BITS[kind]:
                continue
            label = f"{where} bone {bone!r} {kind}"
            at = r.pos
            offsets[f"bone {bone!r} {kind}"] = at
            mode, kind_code, base_index = r.unpack("BBI", f"{label} code")
            if mode not in Interpolation._value2member_map_:
                raise r.fail(f"{label}: unknown interpolation mode {mode}", at)
            if kind_code not in (codec.RAW, codec.LATTICE):
                raise r.fail(f"{label}: unknown codec {kind_code} (0 verbatim, 1 lattice)", at + 1)
            if base_index >= base_count:
                raise r.fail(f"{label}: time base {base_index} out of range (the take has {base_count})", at + 2)
            used.add(base_index)
            keys = bases[base_index].count
            width = (CHANNEL_WIDTH[kind],)
            code = codec.ChannelCode(kind, Interpolation(mode), base_index, kind_code)
            if kind_code == codec.RAW:
                arrays = []
                for part in ("values", "in tangents", "out tangents")[:3 if mode == Interpolation.CUBICSPLINE else 1]:
                    array = r.array(f"{label} {part}", _FLOAT_CODES, width)
                    arrays.append(np.array(_counted(r, array, keys, f"{label}: {part}", base_index), np.float64))
                code.values = arrays[0]
                if mode == Interpolation.CUBICSPLINE:
                    code.in_tangents, code.out_tangents = arrays[1:]
                codes.append(code)
                continue
            if mode == Interpolation.CUBICSPLINE:
                raise r.fail(f"{label}: a CUBICSPLINE channel cannot be on a lattice", at)
            if keys < 2:
                raise r.fail(f"{label}: a lattice channel needs at least 2 keys, time base #{base_index} has "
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
                    raise r.fail(f"{label}: reference rotation is not a unit quaternion (norm {norm:.9g})",
                                 reference_at)
            prediction = []
            for c in range(components):
                order_at = r.pos
                prediction.append(r.unpack("Bqq", f"{label} component {c} prediction"))
                if prediction[-1][0] > 2:
                    raise r.fail(f"{label}: component {c}: prediction order {prediction[-1][0]} (0, 1 or 2 "
                                 f"allowed)", order_at)
            code.orders = np.array([p[0] for p in prediction], dtype=np.uint8)
            code.initial = np.array([p[1:] for p in prediction], dtype=np.int64).reshape(components, 2)
            codes.append(code)
        tracks.append(codec.EncodedTrack(bone, codes))
    unused = sorted(set(range(base_count)) - used)
    if unused:
        raise r.fail(f"{where} time base #{unused[0]}: not used by any channel", offsets[f"time base {unused[0]}"])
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
    return codec.EncodedTake(tracks, bases, widths, stream, unary, float(tolerance), float(distance)), offsets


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
    for i in range(count):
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
        encoding = 0
        if version >= 2:
            encoding = r.u8(f"take {name!r} encoding")
            if encoding not in (0, 1):
                raise r.fail(f"take {name!r}: unknown encoding {encoding} (0 keys, 1 compressed)", r.pos - 1)
        if encoding == 1:
            encoded, offsets = _read_encoded(r, name, bones)
            try:
                takes.append(codec.decode(encoded, name, take_start, duration, LoopMode(loop), metadata))
            except DragonflyError as error:
                # the decoder names the part ("bone 'hip' rotation: ..."): point at its record
                message = str(error)
                named = [part for part in offsets if message.startswith(f"{part}:")]
                offset = offsets[max(named, key=len)] if named else start
                raise r.fail(f"take {name!r}: {message}", offset) from None
            continue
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
        with _Converting(r, start, f"take {name!r}"):
            takes.append(Take(name, tracks, start=take_start, duration=duration, loop=LoopMode(loop),
                              metadata=metadata))
    r.finish()
    return takes


def _parse(data: memoryview, verify_checksums: bool, source: str | None, progress: dict) -> AnimatedModel:
    size = len(data)

    def fail(section: str, offset: int, message: str) -> DragonflyFormatError:
        return _error(section, offset, message, source)

    if size < _HEADER.size:
        if bytes(data[:len(MAGIC)]) != MAGIC[:min(size, len(MAGIC))]:
            raise fail("header", 0, f"not a .dfly file: starts with {bytes(data[:8])!r}, expected {MAGIC!r}")
        raise fail("header", size, f"truncated file: {size} bytes, the header alone needs {_HEADER.size}")
    magic, version, flags, file_size, section_count, table_crc = _HEADER.unpack_from(data, 0)
    if magic != MAGIC:
        hint = " (line endings converted by a text-mode transfer?)" if magic[:4] == MAGIC[:4] else ""
        raise fail("header", 0, f"not a .dfly file: magic {magic!r}, expected {MAGIC!r}{hint}")
    if version > VERSION:
        raise fail("header", 8, f"format version {version} is newer than this reader (it reads versions "
                                f"{BASE_VERSION} to {VERSION}); upgrade Dragonfly")
    if version == 0:
        raise fail("header", 8, "format version 0 is not valid")
    if flags:
        raise fail("header", 12, f"unknown header flags {flags:#x}")
    if file_size != size:
        if size < file_size:
            raise fail("header", size, f"truncated file: the header says {file_size} bytes but there are {size}")
        raise fail("header", file_size, f"{size - file_size} bytes of unexpected data after the end of the file "
                                        f"({file_size} bytes)")
    if not len(_REQUIRED) <= section_count <= len(SECTIONS):
        raise fail("header", 24, f"section count {section_count} out of range [{len(_REQUIRED)}, {len(SECTIONS)}]")
    table_end = _HEADER.size + _ENTRY.size * section_count
    if table_end > size:
        raise fail("section table", size, f"truncated: {section_count} sections need a table ending at byte "
                                          f"{table_end}, the file has {size} bytes")
    if verify_checksums:
        actual = zlib.crc32(data[_HEADER.size:table_end], zlib.crc32(data[:_HEADER.size - 4]))
        if actual != table_crc:
            raise fail("header", 28, f"checksum mismatch (stored {table_crc:#010x}, computed {actual:#010x}): "
                                     "the header or section table is damaged")
    entries: dict[bytes, tuple[int, int, int, int]] = {}
    previous_rank, previous_end = -1, table_end
    for i in range(section_count):
        at = _HEADER.size + _ENTRY.size * i
        tag, crc, offset, length, count = _ENTRY.unpack_from(data, at)
        label = tag.decode("ascii", "replace")
        if tag not in SECTIONS:
            raise fail("section table", at, f"unknown section tag {tag!r}")
        rank = SECTIONS.index(tag)
        if rank <= previous_rank:
            raise fail("section table", at, f"section {label} is duplicated or out of order (expected order "
                                            f"{', '.join(t.decode() for t in SECTIONS)})")
        if offset % ALIGN or offset < previous_end or offset > size or length > size - offset:
            raise fail("section table", at, f"section {label} at bytes [{offset}, {offset + length}) does not fit: "
                                            f"it must be {ALIGN}-aligned, after byte {previous_end} and end by "
                                            f"byte {size}")
        entries[tag] = (crc, offset, length, count)
        previous_rank, previous_end = rank, offset + length
    missing = [t.decode() for t in SECTIONS if t in _REQUIRED and t not in entries]
    if missing:
        raise fail("section table", _HEADER.size, f"missing section(s) {', '.join(missing)}")
    present = [t in entries for t in _GEOMETRY]
    if any(present) and not all(present):
        raise fail("section table", _HEADER.size, "VERT, INDX and ATTR must be present together (geometry) or "
                                                  "not at all (a model without geometry)")
    if verify_checksums:
        for tag, (crc, offset, length, _count) in entries.items():
            actual = zlib.crc32(data[offset:offset + length])
            if actual != crc:
                raise fail(tag.decode(), offset, f"checksum mismatch (stored {crc:#010x}, computed {actual:#010x}): "
                                                 "the section's bytes are damaged")

    def reader(tag: bytes) -> tuple[_SectionReader, int]:
        _crc, offset, length, count = entries[tag]
        r = _SectionReader(data, tag.decode(), offset, offset + length, source)
        progress["reader"] = r
        return r, count

    r, count = reader(b"MODL")
    name = _read_model(r, count)
    r.finish()
    bone_count = entries[b"BONE"][3]
    material_count = entries[b"MATL"][3]
    geometry = None
    if b"VERT" in entries:
        vertices, vertex_count = reader(b"VERT")
        arrays = _read_vertices(vertices, vertex_count, bone_count)
        r, count = reader(b"INDX")
        indices = _read_indices(r, count, vertex_count)
        r, count = reader(b"ATTR")
        material_indices = _read_attributes(r, count, vertex_count, material_count)
        progress["reader"] = vertices
        try:
            geometry = Geometry(indices=indices, material_indices=material_indices, **arrays)
        except (ValueError, TypeError) as error:
            vertices.check_deferred()  # a non-finite value: name its byte offset
            raise vertices.fail(f"geometry: {error}", entries[b"VERT"][1]) from error
    r, count = reader(b"MATL")
    materials = _read_materials(r, count)
    r, count = reader(b"BONE")
    skeleton = _read_skeleton(r, count)
    r, count = reader(b"TAKE")
    takes = _read_takes(r, count, skeleton, version)
    with _Converting(r, 0, "model"):
        return AnimatedModel(skeleton, geometry, materials, takes, name)


def loads(data: bytes | bytearray | memoryview, *, verify_checksums: bool = True,
          source: str | None = None) -> AnimatedModel:
    """The :class:`AnimatedModel` stored in ``.dfly`` bytes; raises :class:`DragonflyFormatError` on bad input.

    ``verify_checksums=False`` skips the CRC-32 checks (structure, counts and values are still checked).
    ``source`` (a file name) prefixes error messages.
    """
    progress: dict = {}
    try:
        view = memoryview(data).cast("B")
    except TypeError:
        raise _error("header", 0, f"expected bytes, got {type(data).__name__}", source) from None
    try:
        with np.errstate(all="ignore"):  # huge but finite values in a damaged file: refused, not warned about
            return _parse(view, verify_checksums, source, progress)
    except DragonflyFormatError:
        raise
    except DragonflyError as error:  # a core rule the reader did not check itself
        r = progress.get("reader")
        raise _error(r.name if r else "header", r.pos if r else 0, str(error), source) from error
    except (ValueError, TypeError, IndexError, KeyError, OverflowError, ArithmeticError, struct.error, UnicodeError,
            MemoryError, RecursionError) as error:
        # a safety net: the checks above should make this unreachable; fuzzing asserts it stays so
        r = progress.get("reader")
        wrapped = _error(r.name if r else "header", r.pos if r else 0,
                         f"unreadable data ({type(error).__name__}: {error})", source)
        wrapped.unexpected = True
        raise wrapped from error


def load(path: str | os.PathLike, *, verify_checksums: bool = True, memory_map: bool = False) -> AnimatedModel:
    """Read the ``.dfly`` file at ``path``; raises :class:`DragonflyFormatError` naming section and byte offset.

    ``memory_map=True`` maps the file instead of reading it (about a quarter faster on large models, since the
    arrays are copied once, straight from the page cache); only use it on files no other program truncates while
    they load, because reading a mapping whose file shrank kills the process (SIGBUS) instead of raising.
    """
    source = os.fspath(path)
    with open(path, "rb") as stream:
        mapped = None
        if memory_map:
            try:
                mapped = mmap.mmap(stream.fileno(), 0, access=mmap.ACCESS_READ)
            except (OSError, ValueError):  # empty files and files that cannot be mapped are read instead
                mapped = None
        if mapped is None:
            return loads(stream.read(), verify_checksums=verify_checksums, source=source)
    try:
        return loads(mapped, verify_checksums=verify_checksums, source=source)
    finally:
        try:
            mapped.close()
        except BufferError:  # an exception's traceback still holds a view; the mapping closes when it is freed
            pass


def reseal(data: bytes) -> bytes:
    """``data`` with the header's byte count and every CRC-32 recomputed (tests and fuzzers use it to get past
    those checks to the structural ones).

    Best effort: a header or table too damaged to locate the checksums is returned unchanged.
    """
    out = bytearray(data)
    if len(out) < _HEADER.size:
        return bytes(out)
    struct.pack_into("<Q", out, 16, len(out))
    section_count = struct.unpack_from("<I", out, 24)[0]
    table_end = _HEADER.size + _ENTRY.size * section_count
    if section_count > len(SECTIONS) or table_end > len(out):
        return bytes(out)
    for i in range(section_count):
        at = _HEADER.size + _ENTRY.size * i
        _tag, _crc, offset, length, _count = _ENTRY.unpack_from(out, at)
        if offset <= len(out) and length <= len(out) - offset:
            struct.pack_into("<I", out, at + 4, zlib.crc32(out[offset:offset + length]))
    crc = zlib.crc32(out[_HEADER.size:table_end], zlib.crc32(out[:_HEADER.size - 4]))
    struct.pack_into("<I", out, _HEADER.size - 4, crc)
    return bytes(out)
