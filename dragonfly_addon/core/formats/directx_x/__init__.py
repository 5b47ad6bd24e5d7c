"""DirectX ``.x`` models <-> :class:`AnimatedModel` (the seed thesis's native format), no bpy.

Reads text (``xof 0303txt``), binary (``bin``) and MSZIP-compressed (``tzip``, ``bzip``) files as real exporters
write them; writes all four, and the reader (and assimp) read them back. Conventions, the modules' jobs and the
reasons for both are in ``docs/directx-x.md``.
"""

from .axes import (
    matrix_from_x,
    matrix_to_x,
    quat_wxyz_from_x,
    quat_wxyz_to_x,
    rotate_model,
    vectors_from_x,
    vectors_to_x,
)
from .binary import text_to_binary
from .mszip import compress_mszip
from .reader import DEFAULT_TICKS_PER_SECOND, read_x, read_x_text
from .writer import TICK_RATES, X_FORMATS, write_x, write_x_bytes, write_x_text

__all__ = [
    "DEFAULT_TICKS_PER_SECOND",
    "TICK_RATES",
    "X_FORMATS",
    "compress_mszip",
    "matrix_from_x",
    "matrix_to_x",
    "quat_wxyz_from_x",
    "quat_wxyz_to_x",
    "read_x",
    "read_x_text",
    "rotate_model",
    "text_to_binary",
    "vectors_from_x",
    "vectors_to_x",
    "write_x",
    "write_x_bytes",
    "write_x_text",
]
