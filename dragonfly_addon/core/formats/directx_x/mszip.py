"""MSZIP, the compression of ``tzip`` and ``bzip`` files: 32 KiB raw-deflate blocks sharing a 32 KiB history.

Layout as in Wine's d3dxof and assimp: after the 16-byte header a DWORD with the uncompressed file size, then
blocks ``WORD uncompressed size, WORD compressed size, "CK", raw deflate``.
"""

from __future__ import annotations

import zlib

from ...errors import DragonflyError, DragonflyFormatError

_BLOCK = 32768  # the block size and the history each block may refer to


def inflate_mszip(data: bytes, source: str) -> bytes:
    """The body (after the 16-byte header) of a ``tzip``/``bzip`` file, inflated; every size is checked."""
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
        history = (history + chunk)[-_BLOCK:]
        pos += 4 + packed
    body = b"".join(out)
    if len(body) + 16 != total:
        raise DragonflyFormatError(f"{source}: byte 16: compressed file inflates to {len(body) + 16} bytes, "
                                   f"its header says {total}")
    return body


def compress_mszip(data: bytes) -> bytes:
    """MSZIP-compress a ``.x`` file (text or binary): header ``tzip``/``bzip``, 32 KiB blocks as D3DX writes."""
    kind = data[8:12]
    packed_kind = {b"txt ": b"tzip", b"bin ": b"bzip"}.get(kind)
    if packed_kind is None:
        raise DragonflyError(f"compress_mszip: expected a text or binary .x, got header {data[:16]!r}")
    body = data[16:]
    out = [data[:8] + packed_kind + data[12:16], (len(data)).to_bytes(4, "little")]
    history = b""
    for start in range(0, len(body), _BLOCK):
        chunk = body[start:start + _BLOCK]
        packer = (zlib.compressobj(9, zlib.DEFLATED, -15, zdict=history) if history
                  else zlib.compressobj(9, zlib.DEFLATED, -15))
        packed = b"CK" + packer.compress(chunk) + packer.flush()
        out.append(len(chunk).to_bytes(2, "little") + len(packed).to_bytes(2, "little") + packed)
        history = (history + chunk)[-_BLOCK:]
    return b"".join(out)
