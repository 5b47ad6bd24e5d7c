"""Binary ``.x`` (``bin``, and ``bzip`` once inflated): little-endian WORD token codes, numbers in lists.

:func:`parse_binary_tree` builds the same object tree as the text tokenizer (number lists are gathered later with
one vectorised read per object); :func:`text_to_binary` converts text the writer wrote into this form.
"""

from __future__ import annotations

import re
import uuid

import numpy as np

from ...errors import DragonflyError
from .text import TOKEN_RE
from .tree import SEPARATORS, Context, DataObject, TreeBuilder, text_of

# token codes of DirectX's "binary format"
_BIN_NAME, _BIN_STRING, _BIN_INTEGER, _BIN_GUID, _BIN_INTEGER_LIST, _BIN_FLOAT_LIST = 1, 2, 3, 5, 6, 7
_BIN_OPEN, _BIN_CLOSE, _BIN_COMMA, _BIN_SEMICOLON, _BIN_TEMPLATE = 10, 11, 19, 20, 31
_BIN_PUNCTUATION = frozenset(range(12, 21))  # ( ) [ ] < > . , ;
_BIN_KEYWORDS = {"WORD": 40, "DWORD": 41, "FLOAT": 42, "DOUBLE": 43, "CHAR": 44, "UCHAR": 45, "SWORD": 46,
                 "SDWORD": 47, "VOID": 48, "STRING": 49, "UNICODE": 50, "CSTRING": 51, "ARRAY": 52}
_BIN_KEYWORD_CODES = frozenset(_BIN_KEYWORDS.values())


def parse_binary(body: bytes, source: str, strict: bool, messages: list[str] | None,
                 float_size: int) -> tuple[Context, DataObject]:
    """The body of a binary file (after its 16-byte header) -> its reading context and object tree."""
    ctx = Context(None, source, strict, messages, body=body, float_size=float_size)
    return ctx, parse_binary_tree(ctx, body, float_size)


def parse_binary_tree(ctx: Context, body: bytes, float_size: int) -> DataObject:
    """Binary tokens -> the same object tree the text tokenizer builds (numbers as arrays, byte offsets)."""
    base, n, pos = 16, len(body), 0
    tree = TreeBuilder(base, fold_template_case=False)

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
            value = text_of(body[pos:pos + length])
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


_INT_RE = re.compile(r"[-+]?\d+$")


def text_to_binary(text: str) -> bytes:
    """The binary form (``xof 0303bin 0064``) of a text ``.x`` written by :func:`write_x_text`.

    Numbers written without a decimal point or exponent become integer lists, the others float lists (doubles,
    so nothing is lost); names, strings, GUIDs, braces and template declarations map to their tokens.
    """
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
    for m in TOKEN_RE.finditer(text, 16):
        kind, value = m.lastgroup, m.group(0)
        if kind == "comment":
            continue
        if kind == "data":
            fields = value.translate(SEPARATORS).split()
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
