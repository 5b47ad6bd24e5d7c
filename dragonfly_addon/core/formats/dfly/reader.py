"""Reading ``.dfly``: header, section table and checksums, then each section into the model it describes.

The reader checks every count and size against the bytes really present before it creates anything, so a damaged
or hostile file raises :class:`DragonflyFormatError` naming the section and byte offset (its ``section`` and
``offset`` attributes hold them too) and nothing else escapes.
"""

from __future__ import annotations

import mmap
import os
import struct
import zlib
from collections.abc import Callable

import numpy as np

from ...errors import DragonflyError, DragonflyFormatError
from ...model import AnimatedModel, Geometry, Material
from ...skeleton import Skeleton
from .layers import _read_layers
from .layout import (
    _ARRAY,
    _BYTE_CODES,
    _ENTRY,
    _FLOAT_CODES,
    _GEOMETRY,
    _HEADER,
    _INT_CODES,
    _MATERIAL_FLOATS,
    _REQUIRED,
    _SIGNED_CODES,
    ALIGN,
    BASE_VERSION,
    LAYERS_VERSION,
    MAGIC,
    SECTIONS,
    VERSION,
)
from .sections import _Converting, _error, _min_size, _SectionReader
from .takes import _read_takes

#: ``fail(section, offset, message)``: the error to raise, prefixed with the file's name
_Fail = Callable[[str, int, str], DragonflyFormatError]
#: section tag -> (CRC-32, offset, size, element count), from the section table
_Entries = dict[bytes, tuple[int, int, int, int]]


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


def _parse(data: memoryview, verify_checksums: bool, source: str | None, progress: dict) -> AnimatedModel:
    size = len(data)

    def fail(section: str, offset: int, message: str) -> DragonflyFormatError:
        return _error(section, offset, message, source)

    version, section_count, table_crc = _check_header(data, fail)
    table_end = _HEADER.size + _ENTRY.size * section_count
    if table_end > size:
        raise fail("section table", size, f"truncated: {section_count} sections need a table ending at byte "
                                          f"{table_end}, the file has {size} bytes")
    if verify_checksums:
        actual = zlib.crc32(data[_HEADER.size:table_end], zlib.crc32(data[:_HEADER.size - 4]))
        if actual != table_crc:
            raise fail("header", 28, f"checksum mismatch (stored {table_crc:#010x}, computed {actual:#010x}): "
                                     "the header or section table is damaged")
    entries = _read_table(data, section_count, table_end, fail)
    if verify_checksums:
        _verify_sections(data, entries, fail)
    return _read_sections(data, entries, version, source, progress)


def _check_header(data: memoryview, fail: _Fail) -> tuple[int, int, int]:
    """The header's format version, section count and CRC-32, once magic, version, flags and size check out."""
    size = len(data)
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
    return version, section_count, table_crc


def _read_table(data: memoryview, section_count: int, table_end: int, fail: _Fail) -> _Entries:
    """The section table: known tags in order, each section aligned and inside the file, the required ones there."""
    size = len(data)
    entries: _Entries = {}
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
    return entries


def _verify_sections(data: memoryview, entries: _Entries, fail: _Fail) -> None:
    for tag, (crc, offset, length, _count) in entries.items():
        actual = zlib.crc32(data[offset:offset + length])
        if actual != crc:
            raise fail(tag.decode(), offset, f"checksum mismatch (stored {crc:#010x}, computed {actual:#010x}): "
                                             "the section's bytes are damaged")


def _read_sections(data: memoryview, entries: _Entries, version: int, source: str | None,
                   progress: dict) -> AnimatedModel:
    """The model the sections describe, read in file order (``progress["reader"]``: the section being read)."""

    def reader(tag: bytes) -> tuple[_SectionReader, int]:
        _crc, offset, length, count = entries[tag]
        r = _SectionReader(data, tag.decode(), offset, offset + length, source)
        progress["reader"] = r
        return r, count

    r, count = reader(b"MODL")
    name = _read_model(r, count)
    r.finish()
    geometry = _read_geometry(reader, entries, progress) if b"VERT" in entries else None
    r, count = reader(b"MATL")
    materials = _read_materials(r, count)
    r, count = reader(b"BONE")
    skeleton = _read_skeleton(r, count)
    r, count = reader(b"TAKE")
    takes = _read_takes(r, count, skeleton, version)
    if b"LAYR" in entries:
        if version < LAYERS_VERSION:
            raise _error("section table", _HEADER.size, f"a LAYR section in a version {version} file (layers "
                                                        f"need version {LAYERS_VERSION})", source)
        r, count = reader(b"LAYR")
        _read_layers(r, count, takes, set(skeleton.names))
    with _Converting(r, 0, "model"):
        return AnimatedModel(skeleton, geometry, materials, takes, name)


def _read_geometry(reader: Callable[[bytes], tuple[_SectionReader, int]], entries: _Entries,
                   progress: dict) -> Geometry:
    """The VERT, INDX and ATTR sections as one :class:`Geometry`."""
    bone_count = entries[b"BONE"][3]
    material_count = entries[b"MATL"][3]
    vertices, vertex_count = reader(b"VERT")
    arrays = _read_vertices(vertices, vertex_count, bone_count)
    r, count = reader(b"INDX")
    indices = _read_indices(r, count, vertex_count)
    r, count = reader(b"ATTR")
    material_indices = _read_attributes(r, count, vertex_count, material_count)
    progress["reader"] = vertices
    try:
        return Geometry(indices=indices, material_indices=material_indices, **arrays)
    except (ValueError, TypeError) as error:
        vertices.check_deferred()  # a non-finite value: name its byte offset
        raise vertices.fail(f"geometry: {error}", entries[b"VERT"][1]) from error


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


__all__ = ["load", "loads"]
