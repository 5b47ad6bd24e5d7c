"""Reading ``.dfly``: bounds-checked reads inside one section, and errors that name the section and byte offset."""

from __future__ import annotations

import struct

import numpy as np

from ...animation import CHANNELS
from ...errors import DragonflyFormatError
from .layout import _CHANNEL_BITS, _FLOAT_CODES, DTYPES, _align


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


def _track_codes(r: _SectionReader, where: str, bone: str, mask: int, offsets: dict[str, int], used: set[int],
                 read_code) -> list:
    """The channel codes of one compressed track whose channel ``mask`` was just read (both compressed records):
    the mask checked, then ``read_code(r, label, kind)`` for each channel it names, in CHANNELS order; each code's
    offset goes into ``offsets`` and its time base into ``used``."""
    if mask & ~7 or not mask:
        raise r.fail(f"{where} track {bone!r}: channel mask {mask:#x} (bits 1, 2, 4, at least one)", r.pos - 1)
    codes = []
    for kind in CHANNELS:
        if mask & _CHANNEL_BITS[kind]:
            offsets[f"bone {bone!r} {kind}"] = r.pos
            codes.append(read_code(r, f"{where} bone {bone!r} {kind}", kind))
            used.add(codes[-1].time_base)
    return codes
