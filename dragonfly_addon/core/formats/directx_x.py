"""DirectX ``.x`` models <-> :class:`AnimatedModel` (the seed thesis's native format), no bpy.

Reads text (``xof 0303txt``), binary (``bin``) and MSZIP-compressed (``tzip``, ``bzip``) files as real exporters
write them; writes all four, and the reader (and assimp) read them back.

Conventions (details and reasons in ``docs/directx-x.md``):

- ``.x`` stores row vectors in a left-handed frame. Every matrix becomes ``M_core = F @ M_file.T @ F`` with
  ``F = diag(1, 1, -1, 1)``: transposed to column vectors, then Z mirrored to go right-handed. Points and directions
  get ``z -> -z``; rotation keys (``w, x, y, z`` in the file) become core
  ``(x, y, -z, w)``; triangles flip winding ``(a, b, c) -> (c, b, a)``; texture ``v -> 1 - v`` (bottom-left
  origin, as Blender and assimp). This is exactly what assimp's X importer does, and the writer applies the inverse.
- Frames become bones in file order (depth first, so parents come first). ``SkinWeights`` offset matrices are the
  inverse bind matrices; a skinned mesh's vertices are used as stored (D3DX ignores the mesh frame's transform for
  skinned meshes), a mesh without ``SkinWeights`` is bound rigidly to its frame, a top-level mesh without weights
  stays unweighted. Faces with more than three vertices are triangulated as fans; vertices are split where a
  position is used with several normals or materials.
- Key times are ticks / ``AnimTicksPerSecond``. A file without ``AnimTicksPerSecond`` uses 4800 (3ds Max's tick
  rate, the usual D3DX default; assimp leaves the rate 0, "unknown"). Every channel is ``LINEAR``; the writer
  bakes other modes.
- Tolerant by default of what real exporters write: ``//`` and ``#`` comments, missing or extra separators,
  ``template`` declarations and unknown data objects (skipped), references ``{ Name }``. A ``SkinWeights`` or
  ``Animation`` naming a frame that does not exist (assimp's own ``anim_test.x`` has two) gets a static root bone
  (resp. is dropped) with a message; ``strict=True`` refuses it instead.

The text is split by one regular expression into structure tokens (names, braces, strings) and runs of numbers,
each run converted by numpy in one call, so a mesh of any size costs a handful of Python steps; binary number lists
are read with ``np.frombuffer``. Errors raise :class:`DragonflyFormatError` naming the line (the byte offset in
binary data).
"""

from __future__ import annotations

import json
import os
import re
import tempfile
import urllib.parse
import warnings
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..animation import Channel, Interpolation, LoopMode, Take, Track
from ..errors import DragonflyError, DragonflyFormatError
from ..model import AnimatedModel, Geometry, Material
from ..pose import rest_to_root
from ..sampling import sample
from ..skeleton import Skeleton
from ..transforms import compose, decompose

#: ticks per second assumed when a file has no ``AnimTicksPerSecond`` (3ds Max's tick rate; see docs/directx-x.md)
DEFAULT_TICKS_PER_SECOND = 4800
#: rates the writer tries, smallest first, until every key time is a whole number of ticks
TICK_RATES = (24, 25, 30, 48, 50, 60, 100, 120, 240, 480, 1000, 2400, 4800, 9600, 48000, 96000, 192000)

_SIGNS = np.array([1.0, 1.0, -1.0, 1.0])
_FLIP = np.outer(_SIGNS, _SIGNS)  # F @ M @ F for F = diag(1, 1, -1, 1), as an elementwise sign pattern
_EXTRAS_GUID = "8d3c4a2e-5b71-4f0e-9c6a-1e2f3d4b5a60"
_EXTRAS_TEMPLATE = "DragonflyExtras"


# ----------------------------------------------------------------------------------------------------------------
# Coordinate conversion (one place; the writer uses the exact inverses)

def matrix_from_x(rows: np.ndarray) -> np.ndarray:
    """File matrices (..., 16) or (..., 4, 4) (row vectors, left-handed) -> core (..., 4, 4) (column, right-handed)."""
    m = np.asarray(rows, dtype=np.float64)
    if m.shape[-1] == 16:
        m = m.reshape(m.shape[:-1] + (4, 4))
    return np.swapaxes(m, -1, -2) * _FLIP


def matrix_to_x(matrices: np.ndarray) -> np.ndarray:
    """Core matrices (..., 4, 4) -> file matrices (..., 4, 4), row-major as written (inverse of matrix_from_x)."""
    return np.swapaxes(np.asarray(matrices, dtype=np.float64) * _FLIP, -1, -2)


def vectors_from_x(v: np.ndarray) -> np.ndarray:
    """Points or directions (..., 3): mirror Z (its own inverse, so also the writer's conversion)."""
    out = np.array(v, dtype=np.float64, copy=True)
    out[..., 2] *= -1.0
    return out


vectors_to_x = vectors_from_x


def quat_wxyz_from_x(wxyz: np.ndarray) -> np.ndarray:
    """File rotation keys ``(w, x, y, z)`` -> core ``(x, y, z, w)``.

    The ordinary matrix of a key's quaternion is the row-vector matrix (``.x`` keys are the conjugate of D3DX's
    own quaternion; assimp: "needs quat inversion"). Transposing it conjugates the quaternion, mirroring Z negates
    x and y again: ``(x, y, -z, w)``.
    """
    q = np.asarray(wxyz, dtype=np.float64)
    return np.stack([q[..., 1], q[..., 2], -q[..., 3], q[..., 0]], axis=-1)


def quat_wxyz_to_x(xyzw: np.ndarray) -> np.ndarray:
    """Core ``(x, y, z, w)`` -> file ``(w, x, y, z)`` (inverse of :func:`quat_wxyz_from_x`)."""
    q = np.asarray(xyzw, dtype=np.float64)
    return np.stack([q[..., 3], q[..., 0], q[..., 1], -q[..., 2]], axis=-1)


# ----------------------------------------------------------------------------------------------------------------
# Tokenising and the object tree

_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_NAME_CHAR = r'[^\s{};,"<>]'
_TOKEN_RE = re.compile(
    # a run of number characters and separators is one token (a vertex list costs one match); it ends on a
    # separator or before a non-name character, so it never swallows the start of a name ("end", "3DSMesh");
    # fromstring checks that the run really is numbers
    rf"(?P<data>[\d\s.,;+\-eE]*[\s,;]|[\d\s.,;+\-eE]+(?!{_NAME_CHAR}))"
    r"|(?P<comment>(?://|\#)[^\n]*)"
    r'|(?P<string>"[^"]*")'
    r"|(?P<open>\{)"
    r"|(?P<close>\})"
    r"|(?P<guid><[^>\n]*>)"
    # a name may start with a digit ("3DSMesh") but is never a number, nor the tail of one ("1.5e-3")
    rf"|(?P<name>(?<![\w.+\-])(?!{_NUMBER}(?!{_NAME_CHAR}))\w{_NAME_CHAR}*)"
)
_DATA_RE = re.compile(r"[^\s;,]")
_FIELD_RE = re.compile(r"[^\s;,]+")
_SEPARATORS = str.maketrans(";,", "  ")
_HEADER_RE = re.compile(rb"xof (\d\d)(\d\d)(txt |bin |tzip|bzip)(\d{4})")


@dataclass(eq=False)
class _Object:
    """A data object: ``kind`` (template name, lower case), optional ``name``, items in file order."""

    kind: str
    display: str
    name: str | None
    pos: int
    items: list = field(default_factory=list)  # ("num", start, end) | ("str", text, pos) | ("ref", name, pos) | _Object

    def objects(self, kind: str | None = None) -> list[_Object]:
        return [i for i in self.items if isinstance(i, _Object) and (kind is None or i.kind == kind)]

    def strings(self) -> list[tuple[str, int]]:
        return [(i[1], i[2]) for i in self.items if isinstance(i, tuple) and i[0] == "str"]

    def refs(self) -> list[tuple[str, int]]:
        return [(i[1], i[2]) for i in self.items if isinstance(i, tuple) and i[0] == "ref"]

    def label(self) -> str:
        return f"{self.display} {self.name!r}" if self.name else self.display


class _Context:
    """The text (or binary token data) being read, position lookup and message collection.

    Positions are character offsets in text files (reported as line numbers) and byte offsets in binary files.
    """

    def __init__(self, text: str | None, source: str, strict: bool, messages: list[str] | None,
                 body: bytes | None = None, float_size: int = 4):
        self.text = text
        self.source = source
        self.strict = strict
        self.messages = messages if messages is not None else []
        self.body = np.frombuffer(body, dtype=np.uint8) if body is not None else None
        self.float_dtype = np.dtype("<f4" if float_size == 4 else "<f8")

    def where(self, pos: int) -> str:
        if self.text is None:
            return f"byte {pos}"
        return f"line {self.text.count(chr(10), 0, pos) + 1}"

    def error(self, pos: int, message: str) -> DragonflyFormatError:
        return DragonflyFormatError(f"{self.source}: {self.where(pos)}: {message}")

    def note(self, pos: int, message: str) -> None:
        self.messages.append(f"{self.source}: {self.where(pos)}: {message}")

    def numbers(self, obj: _Object) -> _Cursor:
        items = [i for i in obj.items if isinstance(i, tuple) and i[0] in ("num", "bin")]
        if items and items[0][0] == "bin":
            values, counts = self._binary_numbers(items)
            return _Cursor(self, obj, values, [(i[4], None) for i in items], counts)
        arrays = [self._parse_span(i[1], i[2]) for i in items]
        values = np.concatenate(arrays) if arrays else np.zeros(0)
        return _Cursor(self, obj, values, [(i[1], i[2]) for i in items], [len(a) for a in arrays])

    def _binary_numbers(self, items) -> tuple[np.ndarray, list[int]]:
        """All number lists of one object, gathered from the byte buffer in one vectorised read per kind."""
        counts = np.array([i[3] for i in items], dtype=np.int64)
        firsts = np.cumsum(counts) - counts
        out = np.empty(int(counts.sum()))
        for kind, dtype in (("i", np.dtype("<u4")), ("f", self.float_dtype)):
            chosen = np.array([i[1] == kind for i in items])
            if not chosen.any():
                continue
            starts = np.array([i[2] for i in items], dtype=np.int64)[chosen]
            n = counts[chosen]
            within = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
            offsets = np.repeat(starts, n) + within * dtype.itemsize
            raw = self.body[offsets[:, None] + np.arange(dtype.itemsize)]
            out[np.repeat(firsts[chosen], n) + within] = raw.view(dtype).ravel()
        bad = np.flatnonzero(~np.isfinite(out))
        if len(bad):
            item = int(np.searchsorted(firsts, bad[0], side="right")) - 1
            raise self.error(items[item][4], f"number #{int(bad[0] - firsts[item])} of the list is not finite")
        return out, counts.tolist()

    def _parse_span(self, start: int, end: int) -> np.ndarray:
        chunk = self.text[start:end].translate(_SEPARATORS)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            try:
                values = np.fromstring(chunk, sep=" ")
            except (DeprecationWarning, ValueError):
                values = None
        if values is not None:
            bad = np.flatnonzero(~np.isfinite(values))
            if len(bad) == 0:
                return values
            for k, m in enumerate(_FIELD_RE.finditer(self.text, start, end)):
                if k == bad[0]:
                    raise self.error(m.start(), f"{m.group(0)[:40]!r} is not a finite number")
        for m in _FIELD_RE.finditer(self.text, start, end):
            try:
                float(m.group(0))
            except ValueError:
                raise self.error(m.start(), f"expected a number, found {m.group(0)[:40]!r}") from None
        raise self.error(start, "unreadable numbers")


class _Cursor:
    """Numbers of one object, consumed in order, with counts checked and line numbers on error."""

    def __init__(self, ctx: _Context, obj: _Object, values: np.ndarray, spans, counts):
        self.ctx, self.obj, self.values, self.spans, self.counts = ctx, obj, values, spans, counts
        self.position = 0

    @property
    def remaining(self) -> int:
        return len(self.values) - self.position

    def pos_of(self, index: int) -> int:
        """Character offset of number ``index`` (for line numbers)."""
        for (start, end), count in zip(self.spans, self.counts):
            if index < count:
                if end is None:  # a binary number list: the list token's offset
                    return start
                for k, m in enumerate(_FIELD_RE.finditer(self.ctx.text, start, end)):
                    if k == index:
                        return m.start()
                return start
            index -= count
        if not self.spans:
            return self.obj.pos
        start, end = self.spans[-1]
        return start if end is None else end

    def error(self, index: int, message: str) -> DragonflyFormatError:
        return self.ctx.error(self.pos_of(index), f"{self.obj.label()}: {message}")

    def take(self, count: int, what: str) -> np.ndarray:
        if count > self.remaining:
            raise self.error(len(self.values), f"{what}: expected {count} numbers, found {self.remaining} "
                                               "(a count does not match the data)")
        out = self.values[self.position:self.position + count]
        self.position += count
        return out

    def count(self, what: str) -> int:
        index = self.position
        value = float(self.take(1, what)[0])
        if value < 0 or value != int(value) or value > 2**32:
            raise self.error(index, f"{what} must be a non-negative integer, got {value:g}")
        return int(value)

    def indices(self, count: int, limit: int, what: str) -> np.ndarray:
        start = self.position
        raw = self.take(count, what)
        values = raw.astype(np.int64)
        bad = np.flatnonzero((raw != values) | (values < 0) | (values >= limit))
        if len(bad):
            raise self.error(start + int(bad[0]), f"{what} #{int(bad[0])} is {raw[bad[0]]:g}, out of range "
                                                  f"[0, {limit})")
        return values

    def finish(self) -> None:
        if self.remaining:
            raise self.error(self.position, f"{self.remaining} numbers left over (a count does not match the data)")


class _TreeBuilder:
    """The brace structure both tokenizers share: pending names, ``{ Name }`` references, skipped templates.

    ``fold_template_case``: the text tokenizer skips ``Template``/``TEMPLATE`` declarations too; the binary one
    only the lower-case keyword (its template token, or a name spelled exactly ``template``).
    """

    __slots__ = ("fold_template_case", "pending", "reference", "reference_pos", "root", "skip", "stack")

    def __init__(self, start: int, fold_template_case: bool):
        self.root = _Object("", "file", None, start)
        self.stack = [self.root]
        self.pending: list[tuple[str, int]] = []
        self.reference: list[str] | None = None
        self.reference_pos = 0
        self.skip = 0  # depth inside a template declaration
        self.fold_template_case = fold_template_case

    def name(self, ctx: _Context, value: str, at: int) -> None:
        if self.reference is not None:
            self.reference.append(value)
            return
        pending = self.pending
        pending.append((value, at))
        if len(pending) > 2:
            raise ctx.error(at, f"unexpected name {value!r} after {' '.join(p[0] for p in pending[:-1])!r}")

    def open(self, ctx: _Context, at: int) -> None:
        if self.skip:
            self.skip += 1
        elif self.pending:
            pending = self.pending
            display, obj_pos = pending[0]
            name = pending[1][0] if len(pending) > 1 else None
            self.pending = []
            if (display.lower() if self.fold_template_case else display) == "template":
                self.skip = 1
                return
            obj = _Object(display.lower(), display, name, obj_pos)
            self.stack[-1].items.append(obj)
            self.stack.append(obj)
        elif self.reference is not None:
            raise ctx.error(at, "'{' inside a reference { Name }")
        elif len(self.stack) == 1:
            raise ctx.error(at, "'{' without an object name")
        else:
            self.reference, self.reference_pos = [], at

    def close(self, ctx: _Context, at: int) -> None:
        if self.skip:
            self.skip -= 1
        elif self.reference is not None:
            reference = self.reference
            if len(reference) > 1:
                raise ctx.error(self.reference_pos, f"reference names several objects: {' '.join(reference)}")
            if reference:
                self.stack[-1].items.append(("ref", reference[0], self.reference_pos))
            self.reference = None
        elif self.pending:
            raise ctx.error(self.pending[-1][1], f"{self.pending[-1][0]!r} is not followed by '{{'")
        elif len(self.stack) == 1:
            raise ctx.error(at, "unbalanced braces: '}' without a matching '{'")
        else:
            self.stack.pop()

    def finish(self, ctx: _Context, end: int) -> _Object:
        if self.skip:
            raise ctx.error(end, "unbalanced braces: a template declaration is never closed")
        if self.reference is not None:
            raise ctx.error(self.reference_pos, "unbalanced braces: reference '{' is never closed")
        if self.pending:
            raise ctx.error(self.pending[-1][1], f"{self.pending[-1][0]!r} is not followed by '{{'")
        if len(self.stack) > 1:
            raise ctx.error(self.stack[-1].pos, f"unbalanced braces: {self.stack[-1].label()} is never closed")
        return self.root


def _parse_tree(ctx: _Context, start: int) -> _Object:
    """Structure tokens -> object tree; the text between tokens is kept as spans of numbers."""
    text = ctx.text
    tree = _TreeBuilder(start, fold_template_case=True)
    last = start

    def data(begin: int, end: int) -> None:
        found = _DATA_RE.search(text, begin, end)
        if found is None or tree.skip:
            return
        if tree.reference is not None:
            raise ctx.error(found.start(), "unexpected data inside a reference { Name }")
        pending = tree.pending
        if pending:
            raise ctx.error(pending[-1][1], f"unexpected {pending[-1][0]!r}: not a number, and no '{{' follows it")
        if len(tree.stack) == 1:
            raise ctx.error(found.start(), f"data outside any object: {text[found.start():found.start() + 20]!r}")
        tree.stack[-1].items.append(("num", begin, end))

    for m in _TOKEN_RE.finditer(text, start):
        kind = m.lastgroup
        if m.start() > last and not tree.skip:  # text no token matches: not a number, name, string or brace
            raise ctx.error(last, f"expected a number, found {text[last:m.start() + 1].split()[0][:40]!r}")
        last = m.end()
        if kind == "data":
            data(m.start(), m.end())
            continue
        if kind == "comment" or (tree.skip and kind not in ("open", "close")):
            continue
        if kind == "name":
            tree.name(ctx, m.group(0), m.start())
        elif kind == "guid":
            if tree.pending:
                raise ctx.error(m.start(), f"unexpected {m.group(0)} after {tree.pending[-1][0]!r}")
        elif kind == "string":
            if tree.reference is not None or tree.pending:
                raise ctx.error(m.start(), f"unexpected string {m.group(0)[:40]}")
            if len(tree.stack) == 1:
                raise ctx.error(m.start(), "string outside any object")
            tree.stack[-1].items.append(("str", m.group(0)[1:-1], m.start()))
        elif kind == "open":
            tree.open(ctx, m.start())
        else:  # close
            tree.close(ctx, m.start())
    if last < len(text) and not tree.skip:
        raise ctx.error(last, f"expected a number, found {text[last:].split()[0][:40]!r}")
    return tree.finish(ctx, len(text))


# Binary .x: a stream of little-endian WORD token codes (DirectX's "binary format"), numbers in lists
_BIN_NAME, _BIN_STRING, _BIN_INTEGER, _BIN_GUID, _BIN_INTEGER_LIST, _BIN_FLOAT_LIST = 1, 2, 3, 5, 6, 7
_BIN_OPEN, _BIN_CLOSE, _BIN_COMMA, _BIN_SEMICOLON, _BIN_TEMPLATE = 10, 11, 19, 20, 31
_BIN_PUNCTUATION = frozenset(range(12, 21))  # ( ) [ ] < > . , ;
_BIN_KEYWORDS = {"WORD": 40, "DWORD": 41, "FLOAT": 42, "DOUBLE": 43, "CHAR": 44, "UCHAR": 45, "SWORD": 46,
                 "SDWORD": 47, "VOID": 48, "STRING": 49, "UNICODE": 50, "CSTRING": 51, "ARRAY": 52}
_BIN_KEYWORD_CODES = frozenset(_BIN_KEYWORDS.values())


def _parse_binary_tree(ctx: _Context, body: bytes, float_size: int) -> _Object:
    """Binary tokens -> the same object tree the text tokenizer builds (numbers as arrays, byte offsets)."""
    base, n, pos = 16, len(body), 0
    tree = _TreeBuilder(base, fold_template_case=False)

    def need(count: int, what: str) -> None:
        if pos + count > n:
            raise ctx.error(base + pos, f"truncated binary .x: {what} needs {count} bytes, {n - pos} left")

    def u32() -> int:
        need(4, "a count")
        return int.from_bytes(body[pos:pos + 4], "little")

    def numbers(kind: str, start: int, count: int, at: int) -> None:
        if tree.skip:
            return
        if tree.reference is not None or tree.pending or len(tree.stack) == 1:
            where = ("inside a reference { Name }" if tree.reference is not None else
                     f"after {tree.pending[-1][0]!r}" if tree.pending else "outside any object")
            raise ctx.error(at, f"unexpected numbers {where}")
        tree.stack[-1].items.append(("bin", kind, start, count, at))  # read later, per object, in one gather

    while pos < n:
        at = base + pos
        need(2, "a token")
        token = int.from_bytes(body[pos:pos + 2], "little")
        pos += 2
        if token in (_BIN_NAME, _BIN_STRING):
            length = u32()
            pos += 4
            need(length, "a name" if token == _BIN_NAME else "a string")
            value = _text_of(body[pos:pos + length])
            pos += length
            if token == _BIN_STRING and pos + 2 <= n and body[pos:pos + 2] in (b"\x13\x00", b"\x14\x00"):
                pos += 2  # the string's terminator token
            if tree.skip:
                continue
            if token == _BIN_STRING:
                if tree.reference is not None or tree.pending or len(tree.stack) == 1:
                    raise ctx.error(at, f"unexpected string {value[:40]!r}")
                tree.stack[-1].items.append(("str", value, at))
            else:
                tree.name(ctx, value, at)
        elif token == _BIN_INTEGER:
            need(4, "an integer")
            numbers("i", pos, 1, at)
            pos += 4
        elif token == _BIN_GUID:
            need(16, "a GUID")
            pos += 16
            if tree.pending and not tree.skip:
                raise ctx.error(at, f"unexpected GUID after {tree.pending[-1][0]!r}")
        elif token in (_BIN_INTEGER_LIST, _BIN_FLOAT_LIST):
            count = u32()
            pos += 4
            width = 4 if token == _BIN_INTEGER_LIST else float_size
            need(count * width, f"a list of {count} numbers")
            numbers("i" if token == _BIN_INTEGER_LIST else "f", pos, count, at)
            pos += count * width
        elif token == _BIN_OPEN:
            tree.open(ctx, at)
        elif token == _BIN_CLOSE:
            tree.close(ctx, at)
        elif token == _BIN_TEMPLATE:
            if not tree.skip:
                tree.pending.append(("template", at))
        elif token in _BIN_PUNCTUATION or token in _BIN_KEYWORD_CODES:
            if not tree.skip and token in _BIN_KEYWORD_CODES:
                raise ctx.error(at, f"type keyword token {token} outside a template declaration")
        else:
            raise ctx.error(at, f"unknown binary token {token}")
    return tree.finish(ctx, base + n)


# ----------------------------------------------------------------------------------------------------------------
# Reading: objects -> intermediate data

@dataclass
class _Frame:
    name: str
    parent: int
    matrix: np.ndarray  # core convention
    pos: int


@dataclass
class _Skin:
    bone: str
    vertices: np.ndarray
    weights: np.ndarray
    offset: np.ndarray  # core convention (the inverse bind matrix)
    pos: int


@dataclass
class _Mesh:
    obj: _Object
    frame: int  # -1: top level
    positions: np.ndarray
    counts: np.ndarray  # vertices per face
    flat: np.ndarray  # position index per face corner
    normals: np.ndarray | None = None
    normal_flat: np.ndarray | None = None
    uvs: list = field(default_factory=list)
    face_materials: np.ndarray | None = None
    materials: list = field(default_factory=list)
    skins: list = field(default_factory=list)


def _faces(cur: _Cursor, face_count: int, vertex_count: int, what: str) -> tuple[np.ndarray, np.ndarray]:
    """Face list ``n; i0, i1, ...`` x ``face_count`` -> (counts (F,), flat corner indices)."""
    start = cur.position
    rest = cur.values[start:]
    for n in (3, 4):  # fast paths: all triangles / all quads
        size = face_count * (n + 1)
        if len(rest) >= size and face_count and np.all(rest[:size:n + 1] == n):
            block = cur.take(size, what).reshape(face_count, n + 1)[:, 1:]
            counts = np.full(face_count, n, dtype=np.int64)
            cur.position = start
            flat = _check_indices(cur, block.ravel(), vertex_count, what, stride=n + 1, lead=1)
            cur.position = start + size
            return counts, flat
    counts = np.zeros(face_count, dtype=np.int64)
    flat_parts = []
    for f in range(face_count):  # mixed polygon sizes: one step per face (the fast paths cover the usual meshes)
        n_index = cur.position
        n = cur.count(f"{what} #{f} vertex count")
        if n < 3:
            raise cur.error(n_index, f"{what} #{f} has {n} vertices (at least 3 needed)")
        counts[f] = n
        flat_parts.append(cur.indices(n, vertex_count, f"{what} #{f} vertex index"))
    flat = np.concatenate(flat_parts) if flat_parts else np.zeros(0, dtype=np.int64)
    return counts, flat


def _check_indices(cur: _Cursor, raw: np.ndarray, limit: int, what: str, stride: int, lead: int) -> np.ndarray:
    values = raw.astype(np.int64)
    bad = np.flatnonzero((raw != values) | (values < 0) | (values >= limit))
    if len(bad):
        k = int(bad[0])
        per = stride - lead
        index = cur.position + (k // per) * stride + lead + k % per
        raise cur.error(index, f"{what} #{k // per} refers to vertex {raw[k]:g}, out of range [0, {limit})")
    return values


def _read_material(ctx: _Context, obj: _Object) -> Material:
    cur = ctx.numbers(obj)
    diffuse = cur.take(4, "faceColor")
    power = float(cur.take(1, "power")[0])
    specular = cur.take(3, "specularColor")
    emissive = cur.take(3, "emissiveColor")
    cur.finish()
    texture = ""
    for child in obj.objects():
        if child.kind == "texturefilename":
            strings = child.strings()
            if strings:
                texture = strings[0][0]
    try:
        return Material(name=obj.name or "", ambient=tuple(emissive), diffuse=tuple(diffuse),
                        specular=tuple(specular), specular_power=power, texture=texture)
    except DragonflyError as exc:
        raise ctx.error(obj.pos, str(exc)) from None


def _read_mesh(ctx: _Context, obj: _Object, frame: int, global_materials: dict) -> _Mesh:
    cur = ctx.numbers(obj)
    nv = cur.count("vertex count")
    positions = cur.take(3 * nv, "vertices").reshape(nv, 3)
    nf = cur.count("face count")
    counts, flat = _faces(cur, nf, nv, "face")
    cur.finish()
    mesh = _Mesh(obj, frame, positions, counts, flat)
    for child in obj.objects():
        if child.kind == "meshnormals":
            c = ctx.numbers(child)
            nn = c.count("normal count")
            normals = c.take(3 * nn, "normals").reshape(nn, 3)
            nfn = c.count("face count")
            if nfn != nf:
                raise c.error(c.position - 1, f"has {nfn} faces but the mesh has {nf}")
            ncounts, nflat = _faces(c, nfn, nn, "normal face")
            c.finish()
            mismatch = np.flatnonzero(ncounts != counts)
            if len(mismatch):
                raise ctx.error(child.pos, f"{child.label()}: face #{int(mismatch[0])} has {ncounts[mismatch[0]]} "
                                           f"normals for {counts[mismatch[0]]} vertices")
            mesh.normals, mesh.normal_flat = normals, nflat
        elif child.kind == "meshtexturecoords":
            c = ctx.numbers(child)
            nt = c.count("texture coordinate count")
            if nt != nv:
                raise c.error(0, f"has {nt} texture coordinates for {nv} vertices")
            mesh.uvs.append(c.take(2 * nt, "texture coordinates").reshape(nt, 2))
            c.finish()
        elif child.kind == "meshmateriallist":
            c = ctx.numbers(child)
            nm = c.count("material count")
            ni_index = c.position
            ni = c.count("face index count")
            if ni > nf:
                raise c.error(ni_index, f"has {ni} face material indices for {nf} faces")
            indices = c.indices(ni, max(nm, 1), "face material index")
            c.finish()
            if ni == 0:
                indices = np.zeros(nf, dtype=np.int64)
            elif ni < nf:  # exporters write one index for "all faces"; repeat the last one
                indices = np.concatenate([indices, np.full(nf - ni, indices[-1])])
            materials = []
            for item in child.items:
                if isinstance(item, _Object) and item.kind == "material":
                    materials.append(_read_material(ctx, item))
                elif isinstance(item, tuple) and item[0] == "ref":
                    if item[1] not in global_materials:
                        raise ctx.error(item[2], f"{child.label()}: unknown material {item[1]!r}")
                    materials.append(global_materials[item[1]])
            if len(materials) < nm and indices.size and int(indices.max()) >= len(materials):
                raise ctx.error(child.pos, f"{child.label()}: declares {nm} materials but defines {len(materials)}")
            mesh.face_materials, mesh.materials = indices, materials[:max(nm, len(materials))]
        elif child.kind == "skinweights":
            strings = child.strings()
            if not strings:
                raise ctx.error(child.pos, "SkinWeights without a frame name")
            c = ctx.numbers(child)
            n = c.count("weight count")
            vertices = c.indices(n, nv, "vertex index")
            w_index = c.position
            weights = c.take(n, "weights").copy()
            negative = np.flatnonzero(weights < 0)
            if len(negative):
                raise c.error(w_index + int(negative[0]), f"weight #{int(negative[0])} is negative")
            offset = matrix_from_x(c.take(16, "offset matrix"))
            c.finish()
            mesh.skins.append(_Skin(strings[0][0], vertices, weights, offset, strings[0][1]))
    return mesh


def _collect_frames(ctx: _Context, root: _Object, global_meshes: dict):
    frames: list[_Frame] = []
    meshes: list[tuple[_Object, int]] = []
    used_global: set[str] = set()
    seen: dict[str, int] = {}
    stack = [(obj, -1) for obj in reversed(root.objects("frame"))]
    while stack:
        obj, parent = stack.pop()
        index = len(frames)
        name = obj.name or f"Frame{index}"
        if name in seen:
            if ctx.strict:
                raise ctx.error(obj.pos, f"duplicate frame name {name!r} (first at {ctx.where(frames[seen[name]].pos)})")
            unique = next(f"{name}.{k:03d}" for k in range(1, 10**6) if f"{name}.{k:03d}" not in seen)
            ctx.note(obj.pos, f"duplicate frame name {name!r} renamed {unique!r}")
            name = unique
        seen[name] = index
        matrix = np.eye(4)
        matrices = obj.objects("frametransformmatrix")
        if matrices:
            cur = ctx.numbers(matrices[0])
            matrix = matrix_from_x(cur.take(16, "matrix"))
            cur.finish()
        frames.append(_Frame(name, parent, matrix, obj.pos))
        for item in obj.items:
            if isinstance(item, _Object) and item.kind == "mesh":
                meshes.append((item, index))
            elif isinstance(item, tuple) and item[0] == "ref" and item[1] in global_meshes:
                meshes.append((global_meshes[item[1]], index))
                used_global.add(item[1])
        stack.extend((child, index) for child in reversed(obj.objects("frame")))
    return frames, meshes, used_global


def _read_key_block(ctx: _Context, key: _Object, ticks: float):
    cur = ctx.numbers(key)
    key_type = cur.count("key type")
    count = cur.count("key count")
    width = {0: 4, 1: 3, 2: 3, 3: 16, 4: 16}.get(key_type)
    if width is None:
        raise cur.error(0, f"unknown key type {key_type} (0 rotation, 1 scale, 2 position, 4 matrix)")
    first = cur.position
    records = cur.take(count * (2 + width), f"{count} keys of {width} values").reshape(count, 2 + width)
    cur.finish()
    bad = np.flatnonzero(records[:, 1] != width)
    if len(bad):
        raise cur.error(first + int(bad[0]) * (2 + width) + 1,
                        f"key #{int(bad[0])} has {records[bad[0], 1]:g} values, expected {width} for type {key_type}")
    times = records[:, 0] / ticks
    steps = np.flatnonzero(np.diff(times) <= 0)
    if len(steps):
        k = int(steps[0]) + 1
        raise cur.error(first + k * (2 + width), f"key #{k} at tick {records[k, 0]:g} does not follow tick "
                                                  f"{records[k - 1, 0]:g} (times must increase)")
    return key_type, times, records[:, 2:], cur, first


def _read_take(ctx: _Context, obj: _Object, name: str, ticks: float, bones: set[str]) -> Take | None:
    tracks: dict[str, dict] = {}
    loops = []
    for anim in obj.objects("animation"):
        refs = anim.refs()
        target = refs[0][0] if refs else None
        if target is None:
            frames = anim.objects("frame")  # some exporters nest the frame itself
            target = frames[0].name if frames else None
        if target is None:
            raise ctx.error(anim.pos, f"{anim.label()} in {obj.label()} names no frame")
        if target not in bones:
            if ctx.strict:
                raise ctx.error(refs[0][1] if refs else anim.pos, f"{anim.label()} animates unknown frame {target!r}")
            ctx.note(anim.pos, f"animation of unknown frame {target!r} dropped")
            continue
        channels = tracks.setdefault(target, {})
        for key in anim.objects("animationkey"):
            key_type, times, values, cur, first = _read_key_block(ctx, key, ticks)
            if key_type in (3, 4):
                with np.errstate(divide="ignore", invalid="ignore"):  # singular keys fail validation below
                    t, r, s = decompose(matrix_from_x(values))
                parts = {"translation": t, "rotation": r, "scale": s}
            elif key_type == 0:
                parts = {"rotation": quat_wxyz_from_x(values)}
            elif key_type == 1:
                parts = {"scale": values.copy()}
            else:
                parts = {"translation": vectors_from_x(values)}
            for channel, data in parts.items():
                if channel in channels:
                    raise ctx.error(key.pos, f"frame {target!r} has two {channel} key sets in {obj.label()}")
                if channel == "rotation":
                    zero = np.flatnonzero(np.linalg.norm(data, axis=-1) < 1e-12)
                    if len(zero):
                        raise cur.error(first + int(zero[0]) * 6, f"rotation key #{int(zero[0])} is a zero quaternion")
                channels[channel] = Channel(times, data, Interpolation.LINEAR)
        for options in anim.objects("animationoptions"):
            cur = ctx.numbers(options)
            if cur.remaining:
                loops.append(int(cur.take(1, "openclosed")[0]) == 0)
    try:
        built = [Track(bone, **channels) for bone, channels in tracks.items()]
        loop = LoopMode.REPEAT if loops and all(loops) else LoopMode.CLAMP
        return Take(name, built, start=0.0, loop=loop)
    except DragonflyError as exc:
        raise ctx.error(obj.pos, f"{obj.label()}: {exc}") from None


# ----------------------------------------------------------------------------------------------------------------
# Reading: intermediate data -> core model

def _triangulate(counts: np.ndarray, flat: np.ndarray) -> np.ndarray:
    """Each polygon reversed (the winding flip that goes with the Z mirror, as assimp does), then fanned: (T, 3).

    A triangle ``(a, b, c)`` becomes ``(c, b, a)``; a quad ``(a, b, c, d)`` becomes ``(d, c, b), (d, b, a)``.
    """
    ends = np.cumsum(counts).astype(np.int64) - 1  # last corner of each face: the first once reversed
    per_face = counts - 2
    face = np.repeat(np.arange(len(counts)), per_face)
    k = np.arange(len(face)) - np.repeat(np.cumsum(per_face) - per_face, per_face) + 1
    last = ends[face]
    return np.stack([flat[last], flat[last - k], flat[last - k - 1]], axis=-1)


def _weld(mesh: _Mesh, material_offset: int):
    """Per-corner (position, normal, material) triples -> core vertices; returns sources and triangles.

    A position used with one normal and material keeps its index; other combinations are appended.
    """
    nv = len(mesh.positions)
    pos = _triangulate(mesh.counts, mesh.flat).ravel()
    normal_count = len(mesh.normals) if mesh.normals is not None else 1
    nrm = _triangulate(mesh.counts, mesh.normal_flat).ravel() if mesh.normals is not None else np.zeros_like(pos)
    face_of_corner = np.repeat(np.repeat(np.arange(len(mesh.counts)), mesh.counts - 2), 3)
    mat = mesh.face_materials[face_of_corner] if mesh.face_materials is not None else np.zeros_like(pos)
    material_count = max(len(mesh.materials), 1)
    key = (pos * normal_count + nrm) * material_count + mat
    unique, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    upos = pos[first]
    order = np.lexsort((first, upos))
    primary = np.ones(len(unique), dtype=bool)
    primary[order[1:]] = upos[order[1:]] != upos[order[:-1]]
    vertex = np.empty(len(unique), dtype=np.int64)
    vertex[primary] = upos[primary]
    extra = np.flatnonzero(~primary)
    extra = extra[np.argsort(first[extra], kind="stable")]
    vertex[extra] = nv + np.arange(len(extra))
    source = np.concatenate([np.arange(nv), upos[extra]])
    normal_source = np.arange(nv) if mesh.normals is None else np.where(np.arange(nv) < normal_count,
                                                                           np.arange(nv), -1)
    material = np.zeros(nv + len(extra), dtype=np.int64)
    normal_source = np.concatenate([normal_source, np.zeros(len(extra), dtype=np.int64)])
    normal_source[vertex] = nrm[first]
    material[vertex] = mat[first]
    triangles = vertex[inverse.ravel()].reshape(-1, 3)
    return source, normal_source, material + material_offset, triangles


def _influences(skins_resolved, vertex_count: int):
    """(vertex, bone, weight) triples -> dense joints/weights (V, 4k), strongest first."""
    if not skins_resolved:
        return None, None
    vertices = np.concatenate([v for v, _, _ in skins_resolved])
    bones = np.concatenate([np.full(len(v), b, dtype=np.int64) for v, b, _ in skins_resolved])
    weights = np.concatenate([w for _, _, w in skins_resolved])
    keep = weights > 0
    vertices, bones, weights = vertices[keep], bones[keep], weights[keep]
    order = np.lexsort((bones, -weights, vertices))
    vertices, bones, weights = vertices[order], bones[order], weights[order]
    counts = np.bincount(vertices, minlength=vertex_count)
    width = max(4, -(-int(counts.max(initial=0)) // 4) * 4)
    slot = np.arange(len(vertices)) - np.repeat(np.cumsum(counts) - counts, counts)
    joints_out = np.zeros((vertex_count, width), dtype=np.int32)
    weights_out = np.zeros((vertex_count, width))
    joints_out[vertices, slot] = bones
    weights_out[vertices, slot] = weights
    return joints_out, weights_out


def _build_model(ctx: _Context, root: _Object, name: str) -> AnimatedModel:
    ticks = float(DEFAULT_TICKS_PER_SECOND)
    global_meshes: dict[str, _Object] = {}
    global_materials: dict[str, Material] = {}
    for obj in root.objects():
        if obj.kind == "animtickspersecond":
            cur = ctx.numbers(obj)
            ticks = float(cur.count("ticks per second"))
            if ticks <= 0:
                raise cur.error(0, "AnimTicksPerSecond must be positive")
        elif obj.kind == "mesh" and obj.name:
            global_meshes[obj.name] = obj
        elif obj.kind == "material":
            material = _read_material(ctx, obj)
            global_materials[obj.name or f"material{len(global_materials)}"] = material
    frames, frame_meshes, used_global = _collect_frames(ctx, root, global_meshes)
    mesh_objects = list(frame_meshes)
    mesh_objects += [(o, -1) for o in root.objects("mesh") if not (o.name and o.name in used_global)]
    meshes = [_read_mesh(ctx, obj, frame, global_materials) for obj, frame in mesh_objects]

    names = [f.name for f in frames]
    parents = [f.parent for f in frames]
    matrices = [f.matrix for f in frames]
    index = {n: i for i, n in enumerate(names)}
    phantom: dict[str, np.ndarray] = {}
    for mesh in meshes:
        for skin in mesh.skins:
            if skin.bone not in index:
                if ctx.strict:
                    raise ctx.error(skin.pos, f"SkinWeights refers to unknown frame {skin.bone!r}")
                ctx.note(skin.pos, f"SkinWeights refers to unknown frame {skin.bone!r}: added as a static root bone")
                index[skin.bone] = len(names)
                names.append(skin.bone)
                parents.append(-1)
                matrices.append(_inverse(ctx, skin.offset, skin.pos))
                phantom[skin.bone] = skin.offset
    if not names:
        names, parents, matrices = ["root"], [-1], [np.eye(4)]
    with np.errstate(divide="ignore", invalid="ignore"):  # singular frames are refused just below
        t, r, s = decompose(np.array(matrices))
    try:
        skeleton = Skeleton(names, np.array(parents), t, r, s)
    except DragonflyError as exc:
        raise ctx.error(frames[0].pos if frames else 0, str(exc)) from None
    rest_back = compose(t, r, s)
    original = np.array(matrices)
    scale = np.maximum(np.abs(original[:, :3, :3]).max(axis=(-1, -2)), 1.0)
    sheared = np.flatnonzero(np.abs(rest_back - original)[:, :3, :3].max(axis=(-1, -2)) > 1e-6 * scale)
    for i in sheared:
        ctx.note(frames[i].pos if i < len(frames) else 0, f"frame {names[i]!r}: shear in its matrix dropped")

    # inverse bind matrices from the offsets; meshes whose offsets disagree with earlier meshes by one common
    # matrix C (a mesh stored in another space) get their vertices moved by C
    inverse_bind = skeleton.inverse_bind.copy()
    assigned = np.zeros(len(names), dtype=bool)
    corrections = []
    for mesh in meshes:
        correction = None
        for skin in mesh.skins:
            b = index[skin.bone]
            if assigned[b]:
                c = np.linalg.solve(inverse_bind[b], skin.offset)
                if correction is None:
                    correction = c
                elif np.abs(c - correction).max() > 1e-6:
                    raise ctx.error(skin.pos, f"SkinWeights {skin.bone!r}: its offset matrix disagrees with another "
                                              "mesh's (the core keeps one inverse bind matrix per bone)")
        for skin in mesh.skins:
            b = index[skin.bone]
            if not assigned[b]:
                inverse_bind[b] = skin.offset if correction is None else skin.offset @ np.linalg.inv(correction)
                assigned[b] = True
        corrections.append(correction)
    try:
        skeleton = Skeleton(names, skeleton.parents, t, r, s, inverse_bind=inverse_bind)
    except DragonflyError as exc:
        raise ctx.error(meshes[0].skins[0].pos if meshes and meshes[0].skins else 0, str(exc)) from None

    geometry, materials = _build_geometry(ctx, meshes, corrections, skeleton, index)
    takes = []
    bone_set = set(names)
    set_objects = root.objects("animationset")
    loose = root.objects("animation")
    if loose:  # Animation objects outside any AnimationSet: one take
        set_objects.append(_Object("animationset", "AnimationSet", None, loose[0].pos, list(loose)))
    used_names: set[str] = set()
    for k, obj in enumerate(set_objects):
        take_name = obj.name or f"AnimationSet{k}"
        if take_name in used_names:
            unique = next(f"{take_name}.{j:03d}" for j in range(1, 10**6) if f"{take_name}.{j:03d}" not in used_names)
            ctx.note(obj.pos, f"duplicate AnimationSet name {take_name!r} renamed {unique!r}")
            take_name = unique
        used_names.add(take_name)
        takes.append(_read_take(ctx, obj, take_name, ticks, bone_set))
    model = AnimatedModel(skeleton, geometry, materials, takes, name=name)
    for obj in root.objects(_EXTRAS_TEMPLATE.lower()):
        model = _apply_extras(ctx, obj, model)
    return model


def _inverse(ctx: _Context, matrix: np.ndarray, pos: int) -> np.ndarray:
    if abs(np.linalg.det(matrix[:3, :3])) < 1e-12:
        raise ctx.error(pos, "offset matrix is singular")
    return np.linalg.inv(matrix)


def _build_geometry(ctx: _Context, meshes: list[_Mesh], corrections, skeleton: Skeleton, index: dict):
    if not meshes:
        return None, []
    parts = []
    materials: list[Material] = []
    bind = np.linalg.inv(skeleton.inverse_bind)
    any_normals = any(m.normals is not None for m in meshes)
    any_materials = any(m.materials for m in meshes)
    uv_sets = max(len(m.uvs) for m in meshes)
    vertex_offset = 0
    for mesh, correction in zip(meshes, corrections):
        if not mesh.materials and any_materials:  # keep material indices valid for the meshes that have none
            mesh.materials = [Material("")]
            mesh.face_materials = np.zeros(len(mesh.counts), dtype=np.int64)
        source, normal_source, material, triangles = _weld(mesh, len(materials))
        if mesh.materials:
            for mat in mesh.materials:
                if not mat.name:  # unnamed in the file: named by its place in the model's list
                    mat = Material(f"material{len(materials)}", mat.ambient, mat.diffuse, mat.specular,
                                   mat.specular_power, mat.texture, mat.image)
                materials.append(mat)
        positions = vectors_from_x(mesh.positions)[source]
        normals = None
        if mesh.normals is not None:
            normals = np.where(normal_source[:, None] >= 0, vectors_from_x(mesh.normals)[normal_source], 0.0)
        elif any_normals:
            normals = np.zeros_like(positions)
        uvs = []
        for k in range(min(uv_sets, 2)):
            if k < len(mesh.uvs):
                uv = mesh.uvs[k][source].copy()
                uv[:, 1] = 1.0 - uv[:, 1]
            else:
                uv = np.zeros((len(source), 2))
            uvs.append(uv)
        if mesh.skins:
            resolved = [(s.vertices, index[s.bone], s.weights) for s in mesh.skins]
            joints, weights = _influences(resolved, len(mesh.positions))
            joints, weights = joints[source], weights[source]
            transform = correction
        elif mesh.frame >= 0:  # rigid mesh: every vertex follows its frame
            joints = np.zeros((len(source), 4), dtype=np.int32)
            weights = np.zeros((len(source), 4))
            joints[:, 0], weights[:, 0] = mesh.frame, 1.0
            transform = bind[mesh.frame]
        else:
            joints = np.zeros((len(source), 4), dtype=np.int32)
            weights = np.zeros((len(source), 4))
            transform = None
        if transform is not None:
            positions = positions @ transform[:3, :3].T + transform[:3, 3]
            if normals is not None:
                normals = normals @ np.linalg.inv(transform[:3, :3])
                length = np.linalg.norm(normals, axis=-1, keepdims=True)
                normals = normals / np.where(length > 0, length, 1.0)
        parts.append((positions, normals, uvs, joints, weights, material, triangles + vertex_offset))
        vertex_offset += len(positions)
    width = max(p[3].shape[1] for p in parts)
    joints = np.concatenate([np.pad(p[3], ((0, 0), (0, width - p[3].shape[1]))) for p in parts]).astype(np.int32)
    weights = np.concatenate([np.pad(p[4], ((0, 0), (0, width - p[4].shape[1]))) for p in parts])
    try:
        geometry = Geometry(
            positions=np.concatenate([p[0] for p in parts]),
            indices=np.concatenate([p[6] for p in parts]),
            normals=np.concatenate([p[1] for p in parts]) if any_normals else None,
            uv0=np.concatenate([p[2][0] for p in parts]) if uv_sets > 0 else None,
            uv1=np.concatenate([p[2][1] for p in parts]) if uv_sets > 1 else None,
            joints=joints[:, :4], weights=weights[:, :4],
            extra_joints=joints[:, 4:] if width > 4 else None, extra_weights=weights[:, 4:] if width > 4 else None,
            material_indices=np.concatenate([p[5] for p in parts]),
        )
    except DragonflyError as exc:
        raise ctx.error(meshes[0].obj.pos, str(exc)) from None
    return geometry, materials


def _apply_extras(ctx: _Context, obj: _Object, model: AnimatedModel) -> AnimatedModel:
    """Dragonfly's own object: exact take clock, loop mode and metadata, bone order and model name."""
    strings = obj.strings()
    if not strings:
        return model
    try:
        extras = json.loads(urllib.parse.unquote(strings[0][0]))
    except ValueError:
        ctx.note(obj.pos, "unreadable DragonflyExtras ignored")
        return model
    new_takes = []
    info = {t.get("name"): t for t in extras.get("takes", []) if isinstance(t, dict)}
    for take in model.takes:
        t = info.get(take.name)
        if t is None:
            new_takes.append(take)
            continue
        new_takes.append(Take(take.name, take.tracks, start=float(t.get("start", take.start)),
                              duration=float(t.get("duration", take.duration)),
                              loop=LoopMode(int(t.get("loop", take.loop))), metadata=dict(t.get("metadata", {}))))
    skeleton, geometry = model.skeleton, model.geometry
    order_names = extras.get("bones")
    if isinstance(order_names, list) and sorted(order_names) == sorted(skeleton.names) \
            and order_names != skeleton.names:
        position = {n: i for i, n in enumerate(skeleton.names)}
        order = np.array([position[n] for n in order_names])
        new_index = np.empty_like(order)
        new_index[order] = np.arange(len(order))
        old_parents = skeleton.parents[order]
        parents = np.where(old_parents < 0, -1, new_index[np.maximum(old_parents, 0)])
        if np.all(parents < np.arange(len(parents))):
            skeleton = Skeleton(order_names, parents, skeleton.rest_translations[order],
                                skeleton.rest_rotations[order], skeleton.rest_scales[order],
                                skeleton.inverse_bind[order])
            if geometry is not None:
                g = geometry
                geometry = Geometry(g.positions, g.indices, g.normals, g.uv0, g.uv1, new_index[g.joints], g.weights,
                                    None if g.extra_joints is None else new_index[g.extra_joints], g.extra_weights,
                                    g.material_indices)
    name = extras.get("model") or model.name
    return AnimatedModel(skeleton, geometry, model.materials, new_takes, name=str(name))


# ----------------------------------------------------------------------------------------------------------------
# Axis change (for hosts that are Z-up, e.g. Blender)

def rotate_model(model: AnimatedModel, rotation: np.ndarray) -> AnimatedModel:
    """The model turned by a proper rotation (3, 3) about the origin: ``p' = R @ p`` for every point and pose.

    Root bones' rest and keys are pre-multiplied by R, inverse binds post-multiplied by R^-1, vertices and normals
    rotated; child bones are untouched. Used to go between ``.x``'s Y-up and Blender's Z-up.
    """
    from ..transforms import matrix3_to_quat, quat_multiply

    rotation = np.asarray(rotation, dtype=np.float64)
    if rotation.shape != (3, 3) or np.abs(rotation @ rotation.T - np.eye(3)).max() > 1e-9 \
            or np.linalg.det(rotation) < 0:
        raise DragonflyError(f"rotate_model: expected a proper 3x3 rotation, got {rotation.tolist()}")
    q = matrix3_to_quat(rotation)
    r4 = np.eye(4)
    r4[:3, :3] = rotation
    s = model.skeleton
    roots = s.parents < 0
    t = np.where(roots[:, None], s.rest_translations @ rotation.T, s.rest_translations)
    r = np.where(roots[:, None], quat_multiply(q, s.rest_rotations), s.rest_rotations)
    skeleton = Skeleton(s.names, s.parents, t, r, s.rest_scales, s.inverse_bind @ r4.T)
    geometry = model.geometry
    if geometry is not None:
        g = geometry
        geometry = Geometry(g.positions @ rotation.T, g.indices, None if g.normals is None else g.normals @ rotation.T,
                            g.uv0, g.uv1, g.joints, g.weights, g.extra_joints, g.extra_weights, g.material_indices)
    root_names = {s.names[i] for i in np.flatnonzero(roots)}

    def turned(channel: Channel | None, kind: str) -> Channel | None:
        if channel is None:
            return None
        if kind == "translation":
            def f(v):
                return v @ rotation.T
        else:
            def f(v):
                return quat_multiply(q, v)
        tangents = [None if x is None else f(x) for x in (channel.in_tangents, channel.out_tangents)]
        return Channel(channel.times, f(channel.values), channel.interpolation, *tangents)

    takes = []
    for take in model.takes:
        tracks = [Track(tr.bone, turned(tr.translation, "translation"), turned(tr.rotation, "rotation"), tr.scale)
                  if tr.bone in root_names else tr for tr in take.tracks]
        takes.append(Take(take.name, tracks, take.start, take.duration, take.loop, dict(take.metadata)))
    return AnimatedModel(skeleton, geometry, model.materials, takes, name=model.name)


# ----------------------------------------------------------------------------------------------------------------
# Public reading API

def _check_header(data: bytes, source: str) -> tuple[str, int]:
    """``(kind, float bytes)`` of a header ``xof 0303txt 0032``; kind is "txt ", "bin ", "tzip" or "bzip"."""
    header = _HEADER_RE.match(data[:16])
    if header is None:
        raise DragonflyFormatError(f"{source}: line 1: not a DirectX .x file (expected a header like "
                                   f"'xof 0303txt 0032', got {data[:16]!r})")
    float_bits = int(header.group(4))
    if float_bits not in (32, 64):
        raise DragonflyFormatError(f"{source}: line 1: float size {float_bits} in the header (expected 0032 or 0064)")
    return header.group(3).decode(), float_bits // 8


def _mszip(data: bytes, source: str) -> bytes:
    """Inflate an MSZIP-compressed body (after the 16-byte header), as D3DX writes it (layout per Wine's d3dxof):
    ``DWORD size of the whole uncompressed file``, then blocks ``WORD uncompressed size, WORD compressed size,
    'CK', raw deflate`` where each block may refer to the previous 32 KiB of output."""
    if len(data) < 4:
        raise DragonflyFormatError(f"{source}: byte 16: compressed .x file is truncated")
    total = int.from_bytes(data[:4], "little")
    pos, out, history = 4, [], b""
    while pos < len(data):
        if pos + 4 > len(data):
            raise DragonflyFormatError(f"{source}: byte {16 + pos}: truncated MSZIP block header")
        size = int.from_bytes(data[pos:pos + 2], "little")
        packed = int.from_bytes(data[pos + 2:pos + 4], "little")
        block = data[pos + 4:pos + 4 + packed]
        if len(block) != packed or block[:2] != b"CK":
            raise DragonflyFormatError(f"{source}: byte {16 + pos}: bad MSZIP block (expected 'CK' and {packed} "
                                       f"bytes, found {block[:2]!r} and {len(block)})")
        try:
            inflater = zlib.decompressobj(-15, zdict=history) if history else zlib.decompressobj(-15)
            chunk = inflater.decompress(block[2:], size + 1) + inflater.flush()
        except zlib.error as exc:
            raise DragonflyFormatError(f"{source}: byte {16 + pos}: MSZIP block does not inflate: {exc}") from None
        if len(chunk) != size:
            raise DragonflyFormatError(f"{source}: byte {16 + pos}: MSZIP block inflates to {len(chunk)} bytes, "
                                       f"its header says {size}")
        out.append(chunk)
        history = (history + chunk)[-32768:]
        pos += 4 + packed
    body = b"".join(out)
    if len(body) + 16 != total:
        raise DragonflyFormatError(f"{source}: byte 16: compressed file inflates to {len(body) + 16} bytes, "
                                   f"its header says {total}")
    return body


_SPECIAL_FLOATS = re.compile(r"-?1\.#(?:IND|QNAN|INF)0*")


def _text_of(data: bytes) -> str:
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1")


def _parse(data: bytes, source: str, strict: bool, messages: list[str] | None) -> tuple[_Context, _Object]:
    """Header check, decompression, then the text or binary tokenizer: the object tree and its context."""
    data = data.removeprefix(b"\xef\xbb\xbf")
    kind, float_size = _check_header(data, source)
    body = _mszip(data[16:], source) if kind in ("tzip", "bzip") else data[16:]
    if kind in ("txt ", "tzip"):
        text = " " * 16 + _text_of(body)  # keep offsets (and so line numbers) of uncompressed files
        if "#IND" in text or "#QNAN" in text or "#INF" in text:
            # MSVC's printf of NaN/inf (old Blender exporters write it); assimp reads these as 0, so do we
            count = len(_SPECIAL_FLOATS.findall(text))
            text = _SPECIAL_FLOATS.sub(lambda m: "0".ljust(len(m.group(0))), text)
            if messages is not None:
                messages.append(f"{source}: {count} non-finite numbers (1.#IND, 1.#QNAN) read as 0")
        ctx = _Context(text, source, strict, messages)
        return ctx, _parse_tree(ctx, 16)
    ctx = _Context(None, source, strict, messages, body=body, float_size=float_size)
    return ctx, _parse_binary_tree(ctx, body, float_size)


def read_x_text(text: str | bytes, name: str = "model", *, strict: bool = False, messages: list[str] | None = None,
                source: str | None = None) -> AnimatedModel:
    """Parse a ``.x`` file's content (header included; text, or bytes of any kind) into an :class:`AnimatedModel`.

    ``messages`` (a list) receives notes about what was repaired or dropped; ``strict=True`` raises instead.
    """
    source = source or name
    ctx, root = _parse(text.encode("utf-8") if isinstance(text, str) else bytes(text), source, strict, messages)
    return _build_model(ctx, root, name)


def read_x(path: str | os.PathLike, *, strict: bool = False, messages: list[str] | None = None) -> AnimatedModel:
    """Read a DirectX ``.x`` file (text, binary or MSZIP-compressed); the model is named after the file."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DragonflyFormatError(f"{path}: cannot read: {exc.strerror or exc}") from None
    ctx, root = _parse(data, path.name, strict, messages)
    return _build_model(ctx, root, path.stem)


# ----------------------------------------------------------------------------------------------------------------
# Writing

def _number_strings(values: np.ndarray) -> list[str]:
    if np.issubdtype(values.dtype, np.integer):
        return list(map(str, values.ravel().tolist()))
    return list(map(repr, values.astype(np.float64).ravel().tolist()))  # shortest text that reads back exactly


def _rows(values: np.ndarray, separators: list[str], last: str, indent: str) -> str:
    """Rows of numbers with per-column separators (the last one ends the row), joined without a Python loop."""
    values = np.asarray(values)
    if values.size == 0:
        return ""
    rows = values.reshape(len(values), -1)
    strings = _number_strings(rows)
    seps = list(separators[:-1]) + [separators[-1] + "\n" + indent]
    all_seps = seps * len(rows)
    all_seps[-1] = last + "\n"
    out = [""] * (2 * len(strings))
    out[0::2] = strings
    out[1::2] = all_seps
    return indent + "".join(out)


class _Writer:
    def __init__(self):
        self.parts: list[str] = []

    def line(self, depth: int, text: str) -> None:
        self.parts.append("  " * depth + text + "\n")

    def raw(self, text: str) -> None:
        self.parts.append(text)

    def matrix(self, depth: int, matrix: np.ndarray) -> None:
        self.raw("  " * depth + ",".join(_number_strings(matrix_to_x(matrix).ravel())) + ";;\n")


_INVALID_NAME = re.compile(r'[\s{};,"<>]')
_NUMBER_ONLY = re.compile(rf"{_NUMBER}$")


def _x_names(names: list[str], messages: list[str], what: str) -> list[str]:
    """Names as the reader will read them back: no spaces or separators, never a number; unique."""
    out, seen = [], set()
    for name in names:
        clean = _INVALID_NAME.sub("_", name) or "_"
        if not re.match(r"\w", clean) or _NUMBER_ONLY.match(clean) or clean.lower() == "template":
            clean = "_" + clean
        base, k = clean, 1
        while clean in seen:
            clean = f"{base}.{k:03d}"
            k += 1
        if clean != name:
            messages.append(f"{what} {name!r} written as {clean!r}")
        seen.add(clean)
        out.append(clean)
    return out


def _choose_ticks(times: np.ndarray, messages: list[str]) -> int:
    if times.size == 0:
        return DEFAULT_TICKS_PER_SECOND
    for rate in TICK_RATES:
        x = times * rate
        if np.abs(x - np.rint(x)).max() <= 1e-6:
            return rate
    error = np.abs(times * DEFAULT_TICKS_PER_SECOND - np.rint(times * DEFAULT_TICKS_PER_SECOND)).max()
    messages.append(f"key times are not whole ticks at any usual rate; rounded to 1/{DEFAULT_TICKS_PER_SECOND} s "
                    f"(max error {error / DEFAULT_TICKS_PER_SECOND:.3g} s)")
    return DEFAULT_TICKS_PER_SECOND


def _linear_keys(bone: str, kind: str, channel: Channel, ticks: int, messages: list[str]):
    """A channel as LINEAR keys: as is when LINEAR, else sampled at every tick (at most 240 per second)."""
    if channel.interpolation == Interpolation.LINEAR or channel.key_count == 1:
        return channel.times, channel.values
    rate = min(ticks, 240)
    t0, t1 = float(channel.times[0]), float(channel.times[-1])
    grid = np.arange(np.ceil(t0 * rate), np.floor(t1 * rate) + 1) / rate
    times = np.unique(np.rint(np.concatenate([grid, channel.times]) * ticks)) / ticks
    skeleton = Skeleton([bone], [-1])
    take = Take("bake", [Track(bone, **{kind: channel})])
    pose = sample(take, skeleton, times)
    values = {"translation": pose.translations, "rotation": pose.rotations, "scale": pose.scales}[kind][:, 0]
    messages.append(f"bone {bone!r} {kind}: {channel.interpolation.name} keys baked to {len(times)} LINEAR keys "
                    "(.x keys are linear)")
    return times, values


def write_x_text(model: AnimatedModel, *, extras: bool = True, messages: list[str] | None = None) -> str:
    """The model as the text of a ``.x`` file; :func:`read_x_text` of it reproduces the model.

    ``extras`` adds a ``DragonflyExtras`` object (declared by a template, so D3DX and assimp skip it) holding
    what ``.x`` cannot say: each take's start, duration, loop mode and metadata, the bone order, the model name.
    ``messages`` receives notes on anything the format forced to change (baked curves, renamed bones).
    """
    messages = messages if messages is not None else []
    skeleton = model.skeleton
    names = _x_names(skeleton.names, messages, "bone")
    rename = dict(zip(skeleton.names, names))
    w = _Writer()
    w.line(0, "xof 0303txt 0032")
    w.line(0, "// written by Dragonfly: right-handed column-vector data converted to .x (see docs/directx-x.md)")
    if extras:
        w.line(0, f"template {_EXTRAS_TEMPLATE} {{ <{_EXTRAS_GUID}> STRING json; }}")

    all_times = [c.times for take in model.takes for track in take.tracks for _, c in track.channels()]
    times_all = np.concatenate(all_times) if all_times else np.zeros(0)
    if times_all.size and times_all.min() < 0:
        raise DragonflyError(f"a take has keys before 0 s ({times_all.min():.6g} s); .x key times are unsigned ticks")
    ticks = _choose_ticks(times_all, messages)
    take_names = _x_names([t.name for t in model.takes], messages, "take")
    key_plan = []  # (take, name, [(bone, [(type, kind, times, values)])])
    for take, take_name in zip(model.takes, take_names):
        tracks = []
        for track in take.tracks:
            keys = []
            for kind, key_type in (("rotation", 0), ("scale", 1), ("translation", 2)):
                channel = getattr(track, kind)
                if channel is not None:
                    times, values = _linear_keys(track.bone, kind, channel, ticks, messages)
                    keys.append((key_type, kind, times, values))
            tracks.append((rename[track.bone], keys))
        key_plan.append((take, take_name, tracks))
    if model.takes:
        w.line(0, f"AnimTicksPerSecond {{ {ticks}; }}")

    # frames, depth first with children in index order
    local = skeleton.rest_local()
    children: list[list[int]] = [[] for _ in names]
    roots = []
    for i, p in enumerate(skeleton.parents.tolist()):
        (roots if p < 0 else children[p]).append(i)
    stack: list[tuple[int, int, bool]] = [(r, 0, False) for r in reversed(roots)]
    while stack:
        bone, depth, closing = stack.pop()
        if closing:
            w.line(depth, "}")
            continue
        w.line(depth, f"Frame {names[bone]} {{")
        w.line(depth + 1, "FrameTransformMatrix {")
        w.matrix(depth + 2, local[bone])
        w.line(depth + 1, "}")
        stack.append((bone, depth, True))
        stack.extend((c, depth + 1, False) for c in reversed(children[bone]))

    if model.geometry is not None and model.geometry.vertex_count:
        _write_mesh(w, model, names, messages)

    for take, take_name, tracks in key_plan:
        w.line(0, f"AnimationSet {take_name} {{")
        for bone, keys in tracks:
            w.line(1, "Animation {")
            w.line(2, f"{{ {bone} }}")
            for key_type, kind, times, values in keys:
                if kind == "rotation":
                    values = quat_wxyz_to_x(values)
                elif kind == "translation":
                    values = vectors_to_x(values)
                width = values.shape[1]
                tick_values = np.rint(np.asarray(times) * ticks).astype(np.int64)
                w.line(2, "AnimationKey {")
                w.line(3, f"{key_type};")
                w.line(3, f"{len(times)};")
                time_text = _number_strings(tick_values)
                value_text = _number_strings(values)
                out = [""] * (len(times) * (2 * width + 4))
                stride = 2 * width + 4
                out[0::stride] = time_text
                out[1::stride] = [";"] * len(times)
                out[2::stride] = [str(width)] * len(times)
                out[3::stride] = [";"] * len(times)
                for c in range(width):
                    out[4 + 2 * c::stride] = value_text[c::width]
                    out[5 + 2 * c::stride] = [","] * len(times) if c < width - 1 else [";;,\n      "] * len(times)
                out[-1] = ";;;\n"
                w.raw("      " + "".join(out))
                w.line(2, "}")
            w.line(2, "AnimationOptions {")
            w.line(3, f"{0 if take.loop == LoopMode.REPEAT else 1};")
            w.line(3, "1;")
            w.line(2, "}")
            w.line(1, "}")
        w.line(0, "}")
        if take.loop == LoopMode.PING_PONG:
            messages.append(f"take {take.name!r}: PING_PONG has no .x equivalent (kept in DragonflyExtras only)")

    if extras:
        info = {
            "version": 1, "model": model.name, "bones": names,
            "takes": [{"name": n, "start": t.start, "duration": t.duration, "loop": int(t.loop),
                       "metadata": t.metadata} for t, n in zip(model.takes, take_names)],
        }
        encoded = urllib.parse.quote(json.dumps(info, default=str, separators=(",", ":")), safe="")
        w.line(0, f'{_EXTRAS_TEMPLATE} {{ "{encoded}"; }}')
    return "".join(w.parts)


def _write_mesh(w: _Writer, model: AnimatedModel, names: list[str], messages: list[str]) -> None:
    g = model.geometry
    mesh_name = _x_names([f"{model.name}_mesh"], [], "mesh")[0]
    v, f = g.vertex_count, g.triangle_count
    faces = np.column_stack([np.full(f, 3), g.indices[:, ::-1]])  # winding flipped back: (a, b, c) -> (c, b, a)
    face_rows = _rows(faces, [";", ",", ",", ";,"], ";;", "    ") if f else "    ;\n"
    w.line(0, f"Mesh {mesh_name} {{")
    w.line(1, f"{v};")
    w.raw(_rows(vectors_to_x(g.positions), [";", ";", ";,"], ";;", "    "))
    w.line(1, f"{f};")
    w.raw(face_rows)
    if g.normals is not None:
        w.line(1, "MeshNormals {")
        w.line(2, f"{v};")
        w.raw(_rows(vectors_to_x(g.normals), [";", ";", ";,"], ";;", "    "))
        w.line(2, f"{f};")
        w.raw(face_rows)
        w.line(1, "}")
    uv_sets = [uv for uv in (g.uv0, g.uv1) if uv is not None]
    if g.uv0 is None and g.uv1 is not None:
        messages.append("uv1 without uv0 is written as the first texture coordinate set")
    for uv in uv_sets:
        flipped = uv.copy()
        flipped[:, 1] = 1.0 - flipped[:, 1]
        w.line(1, "MeshTextureCoords {")
        w.line(2, f"{v};")
        w.raw(_rows(flipped, [";", ";,"], ";;", "    "))
        w.line(1, "}")
    if model.materials:
        face_material = g.material_indices[g.indices[:, 0]] if f else np.zeros(0, dtype=np.int64)
        if f and np.any(g.material_indices[g.indices] != face_material[:, None]):
            messages.append("triangles whose vertices use different materials take their first vertex's material")
        material_names = _x_names([m.name for m in model.materials], messages, "material")
        w.line(1, "MeshMaterialList {")
        w.line(2, f"{len(model.materials)};")
        w.line(2, f"{f};")
        if f:
            w.raw(_rows(face_material.astype(np.int64)[:, None], [","], ";", "    "))
        for mat, mat_name in zip(model.materials, material_names):
            w.line(2, f"Material {mat_name} {{")
            w.line(3, ";".join(_number_strings(np.array(mat.diffuse))) + ";;")
            w.line(3, repr(float(mat.specular_power)) + ";")
            w.line(3, ";".join(_number_strings(np.array(mat.specular))) + ";;")
            w.line(3, ";".join(_number_strings(np.array(mat.ambient))) + ";;")
            if mat.texture:
                texture = mat.texture.replace('"', "'")
                w.line(3, f'TextureFilename {{ "{texture}"; }}')
            if mat.image is not None:
                messages.append(f"material {mat.name!r}: embedded image not written (.x refers to texture files)")
            w.line(2, "}")
        w.line(1, "}")
    _write_skin(w, model, names)
    w.line(0, "}")


def _write_skin(w: _Writer, model: AnimatedModel, names: list[str]) -> None:
    g, skeleton = model.geometry, model.skeleton
    joints, weights = g.all_influences()
    v = g.vertex_count
    mask = weights > 0
    vertex = np.broadcast_to(np.arange(v)[:, None], joints.shape)[mask]
    bone = joints[mask].astype(np.int64)
    key, inverse = np.unique(bone * v + vertex, return_inverse=True)
    summed = np.bincount(inverse.ravel(), weights[mask])  # one entry per (bone, vertex), sorted by bone then vertex
    bone, vertex = key // v, key % v
    default = np.linalg.inv(rest_to_root(skeleton))
    differs = np.abs(skeleton.inverse_bind - default).max(axis=(-1, -2)) > 1e-9
    written = np.flatnonzero(np.isin(np.arange(skeleton.bone_count), bone) | differs)
    if len(written) == 0:
        return
    per_vertex = np.bincount(vertex, minlength=v)
    tri_bones = np.where(mask[g.indices].reshape(len(g.indices), -1), joints[g.indices].reshape(len(g.indices), -1),
                         -1)
    tri_bones.sort(axis=1)
    distinct = ((np.diff(tri_bones, axis=1) != 0) & (tri_bones[:, 1:] >= 0)).sum(axis=1) + (tri_bones[:, 0] >= 0)
    w.line(1, "XSkinMeshHeader {")
    w.line(2, f"{int(per_vertex.max(initial=0))};")
    w.line(2, f"{int(distinct.max(initial=0))};")
    w.line(2, f"{len(written)};")
    w.line(1, "}")
    starts = np.searchsorted(bone, written, side="left")
    ends = np.searchsorted(bone, written, side="right")
    for b, s, e in zip(written.tolist(), starts.tolist(), ends.tolist()):
        w.line(1, "SkinWeights {")
        w.line(2, f'"{names[b]}";')
        w.line(2, f"{e - s};")
        if e > s:
            w.raw(_rows(vertex[s:e, None], [","], ";", "    "))
            w.raw(_rows(summed[s:e, None], [","], ";", "    "))
        w.matrix(2, skeleton.inverse_bind[b])
        w.line(1, "}")


_INT_RE = re.compile(r"[-+]?\d+$")


def text_to_binary(text: str) -> bytes:
    """The binary form (``xof 0303bin 0064``) of a text ``.x`` written by :func:`write_x_text`.

    Numbers written without a decimal point or exponent become integer lists, the others float lists (doubles,
    so nothing is lost); names, strings, GUIDs, braces and template declarations map to their tokens.
    """
    import uuid

    if not text.startswith("xof "):
        raise DragonflyError("text_to_binary: not .x text (no 'xof ' header)")
    out = [b"xof " + text[4:8].encode() + b"bin 0064"]

    def word(code: int) -> bytes:
        return code.to_bytes(2, "little")

    def number_tokens(fields: list[str]) -> None:
        start = 0
        while start < len(fields):
            integer = bool(_INT_RE.match(fields[start]))
            end = start
            while end < len(fields) and bool(_INT_RE.match(fields[end])) == integer:
                end += 1
            group = fields[start:end]
            if integer:
                out.append(word(_BIN_INTEGER_LIST) + len(group).to_bytes(4, "little")
                           + np.array([int(f) for f in group], dtype="<u4").tobytes())
            else:
                out.append(word(_BIN_FLOAT_LIST) + len(group).to_bytes(4, "little")
                           + np.array(group, dtype="<f8").tobytes())
            start = end

    in_template = 0
    for m in _TOKEN_RE.finditer(text, 16):
        kind, value = m.lastgroup, m.group(0)
        if kind == "comment":
            continue
        if kind == "data":
            fields = value.translate(_SEPARATORS).split()
            if in_template:
                out.extend(word(_BIN_SEMICOLON) for _ in range(value.count(";")))
            elif fields:
                number_tokens(fields)
        elif kind == "name":
            if value == "template":
                out.append(word(_BIN_TEMPLATE))
                in_template = -1  # until its '{'
            elif in_template > 0 and value.upper() in _BIN_KEYWORDS:
                out.append(word(_BIN_KEYWORDS[value.upper()]))
            else:
                raw = value.encode("utf-8")
                out.append(word(_BIN_NAME) + len(raw).to_bytes(4, "little") + raw)
        elif kind == "string":
            raw = value[1:-1].encode("utf-8")
            out.append(word(_BIN_STRING) + len(raw).to_bytes(4, "little") + raw + word(_BIN_SEMICOLON))
        elif kind == "guid":
            out.append(word(_BIN_GUID) + uuid.UUID(value[1:-1]).bytes_le)
        elif kind == "open":
            out.append(word(_BIN_OPEN))
            if in_template:
                in_template = abs(in_template) + (in_template > 0)
        else:
            out.append(word(_BIN_CLOSE))
            if in_template > 0:
                in_template -= 1
    return b"".join(out)


def compress_mszip(data: bytes) -> bytes:
    """MSZIP-compress a ``.x`` file (text or binary): header ``tzip``/``bzip``, 32 KiB blocks as D3DX writes."""
    kind = data[8:12]
    packed_kind = {b"txt ": b"tzip", b"bin ": b"bzip"}.get(kind)
    if packed_kind is None:
        raise DragonflyError(f"compress_mszip: expected a text or binary .x, got header {data[:16]!r}")
    body = data[16:]
    out = [data[:8] + packed_kind + data[12:16], (len(data)).to_bytes(4, "little")]
    history = b""
    for start in range(0, len(body), 32768):
        chunk = body[start:start + 32768]
        packer = (zlib.compressobj(9, zlib.DEFLATED, -15, zdict=history) if history
                  else zlib.compressobj(9, zlib.DEFLATED, -15))
        packed = b"CK" + packer.compress(chunk) + packer.flush()
        out.append(len(chunk).to_bytes(2, "little") + len(packed).to_bytes(2, "little") + packed)
        history = (history + chunk)[-32768:]
    return b"".join(out)


#: ``format`` values of :func:`write_x`
X_FORMATS = ("text", "binary", "compressed_text", "compressed_binary")


def write_x_bytes(model: AnimatedModel, *, format: str = "text", extras: bool = True,
                  messages: list[str] | None = None) -> bytes:
    """The bytes of a ``.x`` file in ``format`` (see :data:`X_FORMATS`)."""
    if format not in X_FORMATS:
        raise DragonflyError(f"unknown .x format {format!r} (use one of {', '.join(X_FORMATS)})")
    text = write_x_text(model, extras=extras, messages=messages)
    data = text_to_binary(text) if format.endswith("binary") else text.encode("utf-8")
    return compress_mszip(data) if format.startswith("compressed") else data


def write_x(model: AnimatedModel, path: str | os.PathLike, *, format: str = "text",
            extras: bool = True, messages: list[str] | None = None) -> None:
    """Write ``model`` as a ``.x`` file, atomically (a temporary file in the same folder, then renamed).

    ``format``: ``"text"`` (default), ``"binary"`` (doubles), ``"compressed_text"`` or ``"compressed_binary"``.
    """
    data = write_x_bytes(model, format=format, extras=extras, messages=messages)
    path = Path(path)
    fd, temp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as stream:
            stream.write(data)
        os.replace(temp, path)
    except BaseException:
        try:
            os.unlink(temp)
        except OSError:
            pass
        raise
