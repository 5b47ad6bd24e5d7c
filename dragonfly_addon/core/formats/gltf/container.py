"""glTF containers: a ``.glb`` (header, JSON chunk, BIN chunk) or a ``.gltf`` (JSON with external or ``data:``
buffers) -> the JSON document and its buffers, every length checked against the bytes there are.

Errors are :class:`DragonflyFormatError` naming the byte offset (GLB framing) or the JSON path (``/buffers/0``).
"""

from __future__ import annotations

import base64
import binascii
import json
import struct
import urllib.parse
from pathlib import Path

from ...errors import DragonflyFormatError

GLB_MAGIC = b"glTF"
CHUNK_JSON = 0x4E4F534A
CHUNK_BIN = 0x004E4942
#: extensions this reader understands; a file that *requires* any other is refused by name
SUPPORTED_EXTENSIONS = frozenset({"KHR_mesh_quantization"})


def fail(source: str, where: str, message: str) -> DragonflyFormatError:
    return DragonflyFormatError(f"{source}: {where}: {message}")


class Document:
    """The parsed JSON (``json``), its buffers loaded on first use, and ``source`` (the file name) for messages."""

    def __init__(self, source: str, data: dict, binary: bytes | None, folder: Path | None):
        self.source = source
        self.json = data
        self.binary = binary
        self.folder = folder
        self._buffers: dict[int, memoryview] = {}
        #: accessor index -> (component type, type, decoded read-only array): each accessor is decoded once
        self.accessor_cache: dict = {}
        #: buffer view index -> (its bytes, byteStride, JSON path), checked once
        self.view_cache: dict = {}

    def fail(self, where: str, message: str) -> DragonflyFormatError:
        return fail(self.source, where, message)

    # typed access to the JSON, each naming its path ------------------------------------------------------------
    def array(self, key: str) -> list:
        value = self.json.get(key, [])
        if not isinstance(value, list):
            raise self.fail(f"/{key}", f"expected an array, got {type(value).__name__}")
        return value

    def item(self, key: str, index, where: str) -> dict:
        items = self.array(key)
        if not isinstance(index, int) or isinstance(index, bool) or not 0 <= index < len(items):
            raise self.fail(where, f"{key} index {index!r} out of range [0, {len(items)})")
        value = items[index]
        if not isinstance(value, dict):
            raise self.fail(f"/{key}/{index}", f"expected an object, got {type(value).__name__}")
        return value

    def buffer(self, index: int, where: str) -> memoryview:
        if index in self._buffers:
            return self._buffers[index]
        entry = self.item("buffers", index, where)
        path = f"/buffers/{index}"
        length = integer(self, entry, "byteLength", path, minimum=1)
        uri = entry.get("uri")
        if uri is None:
            if index != 0 or self.binary is None:
                raise self.fail(path, "no uri and no GLB BIN chunk to refer to")
            data = self.binary
        elif not isinstance(uri, str):
            raise self.fail(f"{path}/uri", f"expected a string, got {type(uri).__name__}")
        else:
            data = self.load_uri(uri, f"{path}/uri")
        if len(data) < length:
            raise self.fail(f"{path}/byteLength", f"{length} bytes declared but the data holds {len(data)}")
        view = memoryview(data)[:length]
        self._buffers[index] = view
        return view

    def load_uri(self, uri: str, where: str) -> bytes:
        """The bytes of a ``data:`` URI or of a file relative to the .gltf's folder."""
        if uri.startswith("data:"):
            head, comma, payload = uri.partition(",")
            if not comma:
                raise self.fail(where, "data URI without a ','")
            if head.endswith(";base64"):
                try:
                    return base64.b64decode(payload, validate=True)
                except (binascii.Error, ValueError) as error:
                    raise self.fail(where, f"data URI is not valid base64 ({error})") from None
            return urllib.parse.unquote_to_bytes(payload)
        if "://" in uri:
            raise self.fail(where, f"refusing to fetch {uri!r}: only relative files and data: URIs are read")
        if self.folder is None:
            raise self.fail(where, f"external file {uri!r} in a .glb read from memory")
        path = self.folder / urllib.parse.unquote(uri)
        try:
            return path.read_bytes()
        except OSError as error:
            raise self.fail(where, f"cannot read {uri!r}: {error.strerror or error}") from None


def integer(doc: Document, entry: dict, key: str, where: str, default=None, minimum: int = 0,
            maximum: int | None = None) -> int:
    """``entry[key]`` as an int within [minimum, maximum], naming ``where/key`` otherwise."""
    value = entry.get(key, default)
    if type(value) is int and value >= minimum and (maximum is None or value <= maximum):  # the usual case
        return value
    if value is None:
        raise doc.fail(f"{where}/{key}", "is required")
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if not isinstance(value, int) or isinstance(value, bool):
        raise doc.fail(f"{where}/{key}", f"expected an integer, got {value!r}"[:200])
    if value < minimum or (maximum is not None and value > maximum):
        high = "" if maximum is None else f", {maximum}"
        raise doc.fail(f"{where}/{key}", f"{value} out of range [{minimum}{high}]")
    return value


def parse(data: bytes, source: str, folder: Path | None) -> Document:
    """A ``.glb`` (by its magic) or ``.gltf`` JSON text -> :class:`Document` (extensions checked)."""
    binary = None
    if data[:4] == GLB_MAGIC:
        text, binary = _split_glb(data, source)
    else:
        text = data
    try:
        parsed = json.loads(bytes(text).decode("utf-8"))
    except UnicodeDecodeError as error:
        raise fail(source, f"byte {error.start} of the JSON", "not UTF-8") from None
    except json.JSONDecodeError as error:
        raise fail(source, f"JSON line {error.lineno} column {error.colno}", error.msg) from None
    except RecursionError:
        raise fail(source, "JSON", "nested too deeply") from None
    if not isinstance(parsed, dict):
        raise fail(source, "/", f"expected a JSON object, got {type(parsed).__name__}")
    doc = Document(source, parsed, binary, folder)
    asset = parsed.get("asset")
    version = asset.get("version") if isinstance(asset, dict) else None
    if not isinstance(version, str) or not version.startswith("2."):
        raise doc.fail("/asset/version", f"expected glTF 2.x, got {version!r}")
    required = parsed.get("extensionsRequired", [])
    if not isinstance(required, list):
        raise doc.fail("/extensionsRequired", "expected an array")
    missing = [str(name) for name in required if name not in SUPPORTED_EXTENSIONS]
    if missing:
        raise doc.fail("/extensionsRequired", f"requires {', '.join(missing)}, which this reader does not "
                       f"support (supported: {', '.join(sorted(SUPPORTED_EXTENSIONS))})")
    return doc


def _split_glb(data: bytes, source: str) -> tuple[bytes, bytes | None]:
    if len(data) < 20:
        raise fail(source, "byte 0", f"GLB header needs 20 bytes, the file has {len(data)}")
    _, version, length = struct.unpack_from("<4sII", data, 0)
    if version != 2:
        raise fail(source, "byte 4", f"GLB version {version}, expected 2")
    if length > len(data):
        raise fail(source, "byte 8", f"GLB length {length} but the file has {len(data)} bytes (truncated?)")
    chunks = []
    offset = 12
    while offset < length:
        if offset + 8 > length:
            raise fail(source, f"byte {offset}", "chunk header runs past the end of the GLB")
        size, kind = struct.unpack_from("<II", data, offset)
        if offset + 8 + size > length:
            raise fail(source, f"byte {offset}", f"chunk of {size} bytes runs past the end of the GLB ({length})")
        chunks.append((kind, offset, memoryview(data)[offset + 8:offset + 8 + size]))
        offset += 8 + size
    if not chunks or chunks[0][0] != CHUNK_JSON:
        raise fail(source, "byte 12", "the first GLB chunk must be JSON")
    binary = next((payload for kind, _, payload in chunks[1:] if kind == CHUNK_BIN), None)
    return chunks[0][2], binary
