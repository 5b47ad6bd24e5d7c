"""The ``.dfly`` binary model file: save and load an :class:`AnimatedModel` safely, fast and bit-exactly.

Layout (full table in ``docs/dfly-format.md``): a 32-byte header (magic, format version, total byte count, section
count, CRC-32 of header and table), a section table (tag, CRC-32, offset, size, element count per section), then
the sections in the thesis's depth-first order: ``MODL`` (name), ``VERT`` (vertex arrays), ``INDX`` (triangles),
``ATTR`` (per-vertex material indices: the thesis's attribute buffer), ``MATL`` (materials), ``BONE`` (skeleton),
``TAKE`` (takes, their tracks and keys), and from version 4 the optional ``LAYR`` (editor layers of some takes, see
:mod:`dragonfly_addon.core.layers`; module ``layers``). Everything is little-endian. Arrays are raw numpy buffers whose data
starts on a 16-byte boundary of the file, read with :func:`numpy.frombuffer`; strings are length-prefixed UTF-8.

The reader checks every count and size against the bytes really present before it creates anything, so a damaged
or hostile file raises :class:`DragonflyFormatError` naming the section and byte offset (its ``section`` and
``offset`` attributes hold them too) and nothing else escapes. Saving writes a temporary file in the target's
folder and renames it over the target, so a crash never leaves half a file.

Modules: ``layout`` (constants and structs), ``writer``, ``sections`` (bounds-checked section reads), ``reader``
(header, table, model sections), ``takes`` (the TAKE section, compressed takes included). A compressed take's
format and decoder are the base's (:mod:`dragonfly_addon.core.compressed`), as is :func:`take_record_size`.
"""

from .layout import (
    ALIGN,
    BASE_VERSION,
    COMPACT_CODEC_VERSION,
    COMPRESSED_VERSION,
    DTYPES,
    LAYERS_VERSION,
    MAGIC,
    PACKED_CODEC_VERSION,
    SECTIONS,
    VERSION,
)
from .reader import load, loads
from .writer import dumps, reseal, save, take_record_size

__all__ = ["ALIGN", "BASE_VERSION", "COMPACT_CODEC_VERSION", "COMPRESSED_VERSION", "DTYPES", "LAYERS_VERSION", "MAGIC",
           "PACKED_CODEC_VERSION", "SECTIONS", "VERSION", "dumps", "load", "loads", "reseal",
           "save", "take_record_size"]
