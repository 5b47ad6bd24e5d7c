"""Text ``.x`` (``txt``, and ``tzip`` once inflated): one regular expression splits structure from numbers.

Names, braces, strings and GUIDs are tokens; a run of numbers and separators is one token, so a mesh of any size
costs a handful of Python steps (numpy converts the runs later, per object).
"""

from __future__ import annotations

import re

from .tree import Context, DataObject, TreeBuilder, text_of

NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_NAME_CHAR = r'[^\s{};,"<>]'
TOKEN_RE = re.compile(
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
    rf"|(?P<name>(?<![\w.+\-])(?!{NUMBER}(?!{_NAME_CHAR}))\w{_NAME_CHAR}*)"
)
_DATA_RE = re.compile(r"[^\s;,]")
_SPECIAL_FLOATS = re.compile(r"-?1\.#(?:IND|QNAN|INF)0*")


def parse_text_tree(ctx: Context, start: int) -> DataObject:
    """Structure tokens -> object tree; the text between tokens is kept as spans of numbers."""
    text = ctx.text
    tree = TreeBuilder(start, fold_template_case=True)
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

    for m in TOKEN_RE.finditer(text, start):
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


def parse_text(body: bytes, source: str, strict: bool, messages: list[str] | None) -> tuple[Context, DataObject]:
    """The body of a text file (after its 16-byte header) -> its reading context and object tree."""
    text = " " * 16 + text_of(body)  # keep offsets (and so line numbers) of uncompressed files
    if "#IND" in text or "#QNAN" in text or "#INF" in text:
        # MSVC's printf of NaN/inf (old Blender exporters write it); assimp reads these as 0, so do we
        count = len(_SPECIAL_FLOATS.findall(text))
        text = _SPECIAL_FLOATS.sub(lambda m: "0".ljust(len(m.group(0))), text)
        if messages is not None:
            messages.append(f"{source}: {count} non-finite numbers (1.#IND, 1.#QNAN) read as 0")
    ctx = Context(text, source, strict, messages)
    return ctx, parse_text_tree(ctx, 16)
