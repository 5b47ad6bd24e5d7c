"""Writing ``.dfly``: each section's bytes laid out at their final offsets, then written or renamed into place."""

from __future__ import annotations

import os
import struct
import zlib

import numpy as np

from ... import compressed as codec
from ...animation import Interpolation, Take
from ...compressed import take_record_size
from ...errors import DragonflyFormatError
from ...model import AnimatedModel, Geometry, Material
from ...skeleton import Skeleton
from ..atomic import replace_file
from .layout import (
    _ARRAY,
    _CHANNEL_BITS,
    _CODES,
    _ENTRY,
    _F8,
    _HEADER,
    _MATERIAL_FLOATS,
    BASE_VERSION,
    COMPACT_CODEC_VERSION,
    COMPRESSED_VERSION,
    LAYERS_VERSION,
    MAGIC,
    PACKED_CODEC_VERSION,
    SECTIONS,
    VERSION,
    _align,
)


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


def _write_takes(section: _SectionWriter, takes: list[Take], version: int = BASE_VERSION,
                 bones: list[str] | None = None) -> None:
    for take in takes:
        _write_take(section, take, version, bones)


def _write_take(section: _SectionWriter, take: Take, version: int, bones: list[str] | None = None) -> None:
    metadata = codec.metadata_json(take)  # the record's size is computed in the base: one serialisation for both
    section.string(take.name)
    section.pack("ddB", take.start, take.duration, int(take.loop))
    section.string(metadata)
    encoded = codec.encoding(take) if version >= 2 else None
    record = codec.record_encoding(encoded, version)
    if version >= 2:
        section.pack("B", record)
    if record == codec.PACKED_ENCODING:
        section.raw(codec.packed_record(encoded, bones))
    elif record == codec.COMPACT_ENCODING:
        section.raw(codec.compact_record(encoded))
    elif record == 1:
        _write_encoded(section, encoded)
    else:
        _write_keyed_tracks(section, take.tracks)


def _write_keyed_tracks(section: _SectionWriter, tracks) -> None:
    """Tracks stored as keys: count, then per track its bone, channel mask and channels."""
    section.pack("I", len(tracks))
    for track in tracks:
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
def _write_layers(section: _SectionWriter, takes: list[Take]) -> None:
    """The LAYR section (version 4): per layered take its name, active layer, base tracks and layers."""
    for take in takes:
        stack = take.layers
        section.string(take.name)
        section.pack("II", stack.active, len(stack.layers))
        _write_keyed_tracks(section, stack.base.tracks)
        for layer in stack.layers:
            section.string(layer.name)
            section.pack("ddddBB", layer.weight, layer.range_start, layer.range_end, layer.falloff, layer.mute,
                         layer.solo)
            section.array(layer.times, np.dtype("<f8"))
            section.pack("I", len(layer.tracks))
            for bone, channels in layer.tracks.items():
                section.string(bone)
                section.pack("B", layer.channel_mask(bone))
                for kind in ("translation", "rotation", "scale"):
                    if kind in channels:
                        section.array(channels[kind], np.dtype("<f8"))


def _layout(model: AnimatedModel, limit: int | None = None) -> tuple[bytes, list[_SectionWriter]]:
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
             (b"TAKE", len(model.takes), lambda s: _write_takes(s, model.takes, version, model.skeleton.names))]
    layered = [take for take in model.takes if getattr(take, "layers", None) is not None]
    if layered:
        plan.append((b"LAYR", len(layered), lambda s: _write_layers(s, layered)))
    if limit is not None:
        if not (isinstance(limit, int) and BASE_VERSION <= limit <= VERSION):
            raise DragonflyFormatError(f"save: format version must be {BASE_VERSION} to {VERSION}, got {limit!r}")
        if layered and limit < LAYERS_VERSION:
            raise DragonflyFormatError(f"save: take {layered[0].name!r} has editor layers, which need format version "
                                       f"{LAYERS_VERSION} (asked for {limit})")
    # the oldest version that holds every take as the newest record at most ``limit`` stores it (a take whose
    # encoding no such record holds is stored as keys)
    version = LAYERS_VERSION if layered else BASE_VERSION
    for take in model.takes:
        record = codec.record_encoding(codec.encoding(take), VERSION if limit is None else limit)
        version = max(version, {0: BASE_VERSION, 1: COMPRESSED_VERSION, codec.COMPACT_ENCODING: COMPACT_CODEC_VERSION,
                                codec.PACKED_ENCODING: PACKED_CODEC_VERSION}[record])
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


def _write(stream, model: AnimatedModel, version: int | None = None) -> int:
    head, sections = _layout(model, version)
    stream.write(head)
    pos = len(head)
    for section in sections:
        stream.write(bytes(section.start - pos))
        for chunk in section.chunks:
            stream.write(chunk)
        pos = section.pos
    return pos


def dumps(model: AnimatedModel, *, version: int | None = None) -> bytes:
    """The ``.dfly`` bytes of ``model``: the oldest format version that holds it, or at most ``version`` (for older
    readers: version 2 stores compressed takes in the first compressed record, version 1 stores them as keys)."""
    head, sections = _layout(model, version)
    parts = [head]
    pos = len(head)
    for section in sections:
        parts.append(bytes(section.start - pos))
        parts.extend(section.chunks)
        pos = section.pos
    return b"".join(parts)


def save(model: AnimatedModel, path: str | os.PathLike, *, version: int | None = None) -> None:
    """Write ``model`` to ``path`` as ``.dfly`` (``version`` as for :func:`dumps`): into a temporary file in the
    same folder, then renamed over it."""
    replace_file(path, lambda stream: _write(stream, model) if version is None else _write(stream, model, version))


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


__all__ = ["dumps", "reseal", "save", "take_record_size"]
