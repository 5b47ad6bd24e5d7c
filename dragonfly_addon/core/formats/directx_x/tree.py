"""The object tree both tokenizers build, and the reading context its numbers are read through.

A :class:`DataObject` is one ``Name [name] { ... }`` of the file; its numbers stay unparsed spans (text) or byte
ranges (binary) until :meth:`Context.numbers` converts all of one object's numbers in one numpy call.
:class:`Cursor` consumes them with counts checked; errors name the line (the byte offset in binary data).
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass, field

import numpy as np

from ...errors import DragonflyFormatError

#: one number (or whatever stands where a number belongs) of a text span, and the separators between them
FIELD_RE = re.compile(r"[^\s;,]+")
SEPARATORS = str.maketrans(";,", "  ")


@dataclass(eq=False)
class DataObject:
    """A data object: ``kind`` (template name, lower case), optional ``name``, items in file order."""

    kind: str
    display: str
    name: str | None
    pos: int
    #: ("num", start, end) | ("bin", kind, start, count, pos) | ("str", text, pos) | ("ref", name, pos) | DataObject
    items: list = field(default_factory=list)

    def objects(self, kind: str | None = None) -> list[DataObject]:
        return [i for i in self.items if isinstance(i, DataObject) and (kind is None or i.kind == kind)]

    def strings(self) -> list[tuple[str, int]]:
        return [(i[1], i[2]) for i in self.items if isinstance(i, tuple) and i[0] == "str"]

    def refs(self) -> list[tuple[str, int]]:
        return [(i[1], i[2]) for i in self.items if isinstance(i, tuple) and i[0] == "ref"]

    def label(self) -> str:
        return f"{self.display} {self.name!r}" if self.name else self.display


class Context:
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

    def numbers(self, obj: DataObject) -> Cursor:
        items = [i for i in obj.items if isinstance(i, tuple) and i[0] in ("num", "bin")]
        if items and items[0][0] == "bin":
            values, counts = self._binary_numbers(items)
            return Cursor(self, obj, values, [(i[4], None) for i in items], counts)
        arrays = [self._parse_span(i[1], i[2]) for i in items]
        values = np.concatenate(arrays) if arrays else np.zeros(0)
        return Cursor(self, obj, values, [(i[1], i[2]) for i in items], [len(a) for a in arrays])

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
        chunk = self.text[start:end].translate(SEPARATORS)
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
            for k, m in enumerate(FIELD_RE.finditer(self.text, start, end)):
                if k == bad[0]:
                    raise self.error(m.start(), f"{m.group(0)[:40]!r} is not a finite number")
        for m in FIELD_RE.finditer(self.text, start, end):
            try:
                float(m.group(0))
            except ValueError:
                raise self.error(m.start(), f"expected a number, found {m.group(0)[:40]!r}") from None
        raise self.error(start, "unreadable numbers")


class Cursor:
    """Numbers of one object, consumed in order, with counts checked and line numbers on error."""

    def __init__(self, ctx: Context, obj: DataObject, values: np.ndarray, spans, counts):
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
                for k, m in enumerate(FIELD_RE.finditer(self.ctx.text, start, end)):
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


class TreeBuilder:
    """The brace structure both tokenizers share: pending names, ``{ Name }`` references, skipped templates.

    ``fold_template_case``: the text tokenizer skips ``Template``/``TEMPLATE`` declarations too; the binary one
    only the lower-case keyword (its template token, or a name spelled exactly ``template``).
    """

    __slots__ = ("fold_template_case", "pending", "reference", "reference_pos", "root", "skip", "stack")

    def __init__(self, start: int, fold_template_case: bool):
        self.root = DataObject("", "file", None, start)
        self.stack = [self.root]
        self.pending: list[tuple[str, int]] = []
        self.reference: list[str] | None = None
        self.reference_pos = 0
        self.skip = 0  # depth inside a template declaration
        self.fold_template_case = fold_template_case

    def name(self, ctx: Context, value: str, at: int) -> None:
        if self.reference is not None:
            self.reference.append(value)
            return
        pending = self.pending
        pending.append((value, at))
        if len(pending) > 2:
            raise ctx.error(at, f"unexpected name {value!r} after {' '.join(p[0] for p in pending[:-1])!r}")

    def open(self, ctx: Context, at: int) -> None:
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
            obj = DataObject(display.lower(), display, name, obj_pos)
            self.stack[-1].items.append(obj)
            self.stack.append(obj)
        elif self.reference is not None:
            raise ctx.error(at, "'{' inside a reference { Name }")
        elif len(self.stack) == 1:
            raise ctx.error(at, "'{' without an object name")
        else:
            self.reference, self.reference_pos = [], at

    def close(self, ctx: Context, at: int) -> None:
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

    def finish(self, ctx: Context, end: int) -> DataObject:
        if self.skip:
            raise ctx.error(end, "unbalanced braces: a template declaration is never closed")
        if self.reference is not None:
            raise ctx.error(self.reference_pos, "unbalanced braces: reference '{' is never closed")
        if self.pending:
            raise ctx.error(self.pending[-1][1], f"{self.pending[-1][0]!r} is not followed by '{{'")
        if len(self.stack) > 1:
            raise ctx.error(self.stack[-1].pos, f"unbalanced braces: {self.stack[-1].label()} is never closed")
        return self.root


def text_of(data: bytes) -> str:
    """Names and strings as written: UTF-8, else Latin-1 (old exporters write the local code page)."""
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1")
