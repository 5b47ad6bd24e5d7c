"""The ``.dfly`` layout: magic, versions, header and table structs, section tags, array dtype codes."""

from __future__ import annotations

import struct

import numpy as np

from ...compressed import PACKED_VERSION, RECORD_ALIGN

MAGIC = b"DFLY\r\n\x1a\n"  #: like PNG's: catches text-mode transfers (CRLF / LF conversion) and truncation to 7 bits
#: the version of files with compressed takes: a take encoding byte and the first compressed take record
COMPRESSED_VERSION = 2
#: the version that adds the compact compressed-take record (take encoding 2, ``compressed.compact_record``)
COMPACT_CODEC_VERSION = 3
#: the version of files whose takes carry editor layers: the optional LAYR section (written only then)
LAYERS_VERSION = 4
#: the version that adds the packed compressed-take record (take encoding 3, ``compressed.packed_record``): what new
#: files with compressed takes are written in
PACKED_CODEC_VERSION = PACKED_VERSION
VERSION = PACKED_CODEC_VERSION  #: the newest format version this module reads and writes; newer files are refused
#: the version written for models without compressed takes (readable by every Dragonfly); version 2 adds a take
#: encoding byte and the compressed take record (``core.compress``)
BASE_VERSION = 1
ALIGN = RECORD_ALIGN  #: array data starts on a multiple of this many bytes from the start of the file

_HEADER = struct.Struct("<8sIIQII")  # magic, version, flags, file size, section count, CRC-32 of header + table
_ENTRY = struct.Struct("<4sIQQQ")  # tag, CRC-32 of the section's bytes, offset, size, element count
_ARRAY = struct.Struct("<BBH")  # dtype code, ndim, flags (0); then ndim u64 dimensions, zero padding, data
_MATERIAL_FLOATS = 11  # ambient 3, diffuse 4, specular 3, specular power

#: section tags in the order they must appear; VERT, INDX and ATTR are present together or not at all
SECTIONS = (b"MODL", b"VERT", b"INDX", b"ATTR", b"MATL", b"BONE", b"TAKE", b"LAYR")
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
