"""glTF accessors -> numpy arrays: component types, normalized integers, byte strides, matrix column padding,
sparse substitution and KHR_mesh_quantization's integer attributes.

Every byte range is checked against its buffer view and buffer before anything is allocated, so a huge ``count``
in a small file is refused (naming ``/accessors/12/count``) rather than tried.
"""

from __future__ import annotations

import numpy as np

from .container import Document, integer

COMPONENT_DTYPES = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32,
                    5126: np.float32}
TYPE_SIZES = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
#: normalised integers -> floats, as the spec says: max(c / 127, -1) for signed bytes and so on
NORMALIZED_SCALE = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0, 5125: 4294967295.0}
#: an accessor without a buffer view is zeros (plus sparse values); it may not hold more than this many bytes
ZERO_ACCESSOR_LIMIT = 1 << 28


def _view_bytes(doc: Document, index, where: str) -> tuple[memoryview, int | None, str]:
    """Buffer view ``index``'s bytes (checked against its buffer once per document), its stride and its path."""
    known = doc.view_cache.get(index) if isinstance(index, int) and not isinstance(index, bool) else None
    if known is not None:
        return known
    view = doc.item("bufferViews", index, where)
    path = f"/bufferViews/{index}"
    buffer = doc.buffer(integer(doc, view, "buffer", path), f"{path}/buffer")
    offset = integer(doc, view, "byteOffset", path, default=0)
    length = integer(doc, view, "byteLength", path, minimum=1)
    if offset + length > len(buffer):
        raise doc.fail(path, f"bytes {offset}..{offset + length} run past the end of its buffer ({len(buffer)} "
                       "bytes)")
    stride = view.get("byteStride")
    if stride is not None:
        stride = integer(doc, view, "byteStride", path, minimum=4, maximum=252)
    doc.view_cache[index] = known = (buffer[offset:offset + length], stride, path)
    return known


_LITTLE = {component: np.dtype(dtype).newbyteorder("<") for component, dtype in COMPONENT_DTYPES.items()}


def _element_layout(component: int, kind: str) -> tuple[int, int, int]:
    """(columns, rows per column, padded column bytes) of one element; matrices of 1- and 2-byte components
    start each column on a 4-byte boundary."""
    itemsize = np.dtype(COMPONENT_DTYPES[component]).itemsize
    if kind in ("MAT2", "MAT3", "MAT4"):
        rows = int(kind[-1])
        column = rows * itemsize
        return rows, rows, (column + 3) // 4 * 4
    size = TYPE_SIZES[kind]
    return 1, size, size * itemsize


_LAYOUTS = {(component, kind): _element_layout(component, kind) for component in COMPONENT_DTYPES
            for kind in TYPE_SIZES}


def _strided(doc, data: memoryview, offset: int, count: int, component: int, kind: str, stride: int | None,
             where: str) -> np.ndarray:
    """``count`` elements from ``data`` at ``offset`` (checked), as a (count, components) array of the file's
    component type: a read-only view on the file's bytes when the elements are packed (no copy), a copy only when a
    byte stride or matrix column padding leaves gaps."""
    dtype, columns, rows, column_bytes, element, step = _strided_range(doc, data, offset, count, component, kind,
                                                                      stride, where)
    width = columns * rows
    if step == element and column_bytes == rows * dtype.itemsize:  # packed: a view on the file's bytes
        return np.frombuffer(data, dtype=dtype, count=count * width, offset=offset).reshape(count, width)
    strided = np.ndarray(shape=(count, columns, rows), dtype=dtype, buffer=data, offset=offset,
                         strides=(step, column_bytes, dtype.itemsize))
    return strided.reshape(count, width)  # the gaps make this a copy


def _strided_range(doc, data: memoryview, offset: int, count: int, component: int, kind: str, stride: int | None,
                   where: str):
    """The checks of :func:`_strided` (alignment, stride, the byte range inside the view) and the layout they
    give: (dtype, columns, rows, column bytes, element bytes, step)."""
    dtype = _LITTLE[component]
    columns, rows, column_bytes = _LAYOUTS[component, kind]
    element = columns * column_bytes
    if stride is not None and stride < element:
        raise doc.fail(where, f"byteStride {stride} is smaller than the element ({element} bytes)")
    step = element if stride is None else stride
    if offset % dtype.itemsize:
        raise doc.fail(f"{where}/byteOffset", f"{offset} is not a multiple of the component size {dtype.itemsize}")
    end = offset + step * (count - 1) + element
    if end > len(data):
        raise doc.fail(f"{where}/count", f"{count} elements of {element} bytes (stride {step}) from byte {offset} "
                       f"need {end} bytes but the buffer view has {len(data)}")
    if step % dtype.itemsize:
        raise doc.fail(where, f"byteStride {step} is not a multiple of the component size {dtype.itemsize}")
    return dtype, columns, rows, column_bytes, element, step


def _all_finite(values: np.ndarray) -> bool:
    """Whether every number is finite, in one pass: the sum of float32-range numbers in float64 is finite exactly
    when they all are (inf and nan propagate; no overflow below 10^270 elements)."""
    return bool(np.isfinite(np.add.reduce(values, axis=None)))


def read_accessor(doc: Document, index, where: str, *, kinds=None, components=None, raw: bool = False,
                  cache: bool = True) -> np.ndarray:
    """Accessor ``index`` as (count, components) float64 (floats and normalized integers) or int64 (others).

    ``kinds``/``components``, when given, are the types and component types the caller accepts (named in the
    error otherwise). MAT types come back as (count, n * n) in the file's column-major order. With ``raw`` the
    integers of a non-normalized integer accessor come back in the file's own type (often a read-only view on
    the file's bytes), for callers that convert them themselves in one pass.

    With ``cache`` each accessor is decoded once per document: a second reader of the same accessor (samplers
    sharing their key times) gets the same read-only array. Without it (vertex attributes, read once and handed to
    the geometry) the array is the caller's own, writeable unless ``raw`` left it a view on the file.
    """
    key = (index, raw) if cache and isinstance(index, int) and not isinstance(index, bool) else None
    if key is not None and key in doc.accessor_cache:
        return _cached(doc, key, where, kinds, components)
    accessor, path, component, kind, normalized, count, width = _header(doc, index, where, kinds, components)
    view_index = accessor.get("bufferView")
    if view_index is None:
        if count * width * 8 > ZERO_ACCESSOR_LIMIT:
            raise doc.fail(f"{path}/count", f"{count} elements without a buffer view exceed the "
                           f"{ZERO_ACCESSOR_LIMIT} byte limit")
        values = np.zeros((count, width), dtype=COMPONENT_DTYPES[component])
    else:
        data, stride, _ = _view_bytes(doc, view_index, f"{path}/bufferView")
        offset = integer(doc, accessor, "byteOffset", path, default=0)
        values = _strided(doc, data, offset, count, component, kind, stride, path)
    sparse = accessor.get("sparse")
    if sparse is not None:
        values = _apply_sparse(doc, values, sparse, component, kind, f"{path}/sparse")
    if component == 5126:
        out = values.astype(np.float64)
        if not _all_finite(out):
            bad = np.flatnonzero(~np.isfinite(out).all(axis=1))
            raise doc.fail(path, f"element {bad[0]} is not finite")
    elif normalized:
        out = values.astype(np.float64)
        out /= NORMALIZED_SCALE[component]
        if component in (5120, 5122):  # only signed integers reach below -1
            np.maximum(out, -1.0, out=out)
    elif raw:
        out = values
    else:
        out = values.astype(np.int64)
    if key is not None:
        out.flags.writeable = False
        doc.accessor_cache[key] = (component, kind, out)
    return out


def _cached(doc: Document, key, where: str, kinds, components) -> np.ndarray:
    """A decoded accessor of the document's cache, its type checked against what this reader accepts."""
    component, kind, values = doc.accessor_cache[key]
    if kinds is not None and kind not in kinds:
        raise doc.fail(f"/accessors/{key[0]}/type", f"{kind} where {where} needs {' or '.join(kinds)}")
    if components is not None and component not in components:
        raise doc.fail(f"/accessors/{key[0]}/componentType", f"{component} is not allowed for {where}")
    return values


def _header(doc: Document, index, where: str, kinds, components):
    """(entry, path, component type, type, normalized, count, width) of accessor ``index``, every field checked."""
    accessor = doc.item("accessors", index, where)
    path = f"/accessors/{index}"
    component = integer(doc, accessor, "componentType", path)
    if component not in COMPONENT_DTYPES:
        raise doc.fail(f"{path}/componentType", f"unknown component type {component}")
    kind = accessor.get("type")
    if kind not in TYPE_SIZES:
        raise doc.fail(f"{path}/type", f"unknown type {kind!r}"[:200])
    if kinds is not None and kind not in kinds:
        raise doc.fail(f"{path}/type", f"{kind} where {where} needs {' or '.join(kinds)}")
    if components is not None and component not in components:
        raise doc.fail(f"{path}/componentType", f"{component} is not allowed for {where}")
    normalized = accessor.get("normalized", False)
    if not isinstance(normalized, bool) or (normalized and component == 5126):
        raise doc.fail(f"{path}/normalized", f"{normalized!r} is not valid for component type {component}")
    count = integer(doc, accessor, "count", path, minimum=1)
    return accessor, path, component, kind, normalized, count, TYPE_SIZES[kind]


#: bytes a batch may convert beyond what its accessors hold (gaps between them in one buffer view)
BATCH_SLACK = 1 << 16


_FLOAT_WIDTHS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


def _packed_float(doc: Document, accessors: list, index, kinds, components):
    """(buffer view, type, byte offset, count, width) of a float accessor packed in a buffer view already checked,
    when every check of :func:`_header`, :func:`_view_bytes` and :func:`_strided_range` holds for it; else None
    (the caller then runs those checks, which name what is wrong)."""
    entry = accessors[index] if type(index) is int and 0 <= index < len(accessors) else None
    if type(entry) is not dict or entry.get("componentType") != 5126 or "sparse" in entry or \
            entry.get("normalized", False) is not False:
        return None
    kind, count, offset = entry.get("type"), entry.get("count"), entry.get("byteOffset", 0)
    width = _FLOAT_WIDTHS.get(kind) if type(kind) is str else None
    view_index = entry.get("bufferView")
    known = doc.view_cache.get(view_index) if type(view_index) is int else None
    if width is None or known is None or (kinds is not None and kind not in kinds) or \
            (components is not None and 5126 not in components) or type(count) is not int or count < 1 or \
            type(offset) is not int or offset < 0 or offset % 4 or (known[1] is not None and known[1] != 4 * width) \
            or offset + 4 * width * count > len(known[0]):
        return None
    return view_index, kind, offset, count, width


def read_accessors(doc: Document, requests) -> list[np.ndarray]:
    """Many accessors at once: ``requests`` are ``(index, where, kinds, components)``; the result is what
    :func:`read_accessor` (cached) gives for each, in order.

    The float accessors laid out packed in one buffer view (an animation's key times and values, as exporters
    write them) are converted to float64 and tested for finiteness in one pass over the bytes they span, each then
    a read-only slice of it; every other accessor (integers, strides, sparse, no buffer view) goes through
    :func:`read_accessor`. Every field and byte range is checked as there, with the same messages.
    """
    out: list = [None] * len(requests)
    groups: dict = {}  # buffer view -> [(request position, index, path, offset, count, width)]
    seen: dict = {}  # accessor index -> (component type, type) of the accessors batched here
    later = []  # requests of an accessor batched by an earlier request: filled in at the end
    accessors = doc.array("accessors")
    for n, (index, where, kinds, components) in enumerate(requests):
        types = seen.get(index) if type(index) is int else None
        if types is not None:  # a second sampler of the same key times: its type checked, its keys shared
            if kinds is not None and types[1] not in kinds:
                raise doc.fail(f"/accessors/{index}/type", f"{types[1]} where {where} needs {' or '.join(kinds)}")
            if components is not None and types[0] not in components:
                raise doc.fail(f"/accessors/{index}/componentType", f"{types[0]} is not allowed for {where}")
            later.append((n, index))
            continue
        fast = _packed_float(doc, accessors, index, kinds, components)
        if fast is not None:  # the usual accessor of a buffer view already checked: every check passes as below
            view_index, kind, offset, count, width = fast
            groups.setdefault(view_index, []).append((n, index, kind, f"/accessors/{index}", offset, count, width))
            seen[index] = (5126, kind)
            continue
        key = (index, False) if isinstance(index, int) and not isinstance(index, bool) else None
        if key is None or key in doc.accessor_cache:
            out[n] = read_accessor(doc, index, where, kinds=kinds, components=components)
            continue
        accessor, path, component, kind, _, count, width = _header(doc, index, where, kinds, components)
        view_index = accessor.get("bufferView")
        if component != 5126 or view_index is None or accessor.get("sparse") is not None or kind.startswith("MAT"):
            out[n] = read_accessor(doc, index, where, kinds=kinds, components=components)
            continue
        data, stride, _ = _view_bytes(doc, view_index, f"{path}/bufferView")
        offset = integer(doc, accessor, "byteOffset", path, default=0)
        if stride is not None and stride != 4 * width:
            out[n] = read_accessor(doc, index, where, kinds=kinds, components=components)
            continue
        _strided_range(doc, data, offset, count, component, kind, stride, path)  # the checks, no array yet
        groups.setdefault(view_index, []).append((n, index, kind, path, offset, count, width))
        seen[index] = (component, kind)
    for view_index, members in groups.items():
        data = doc.view_cache[view_index][0]
        low = min(m[4] for m in members)
        high = max(m[4] + 4 * m[5] * m[6] for m in members)
        if high - low > 2 * sum(4 * m[5] * m[6] for m in members) + BATCH_SLACK:  # sparse use of a big view
            for n, index, _, _, _, _, _ in members:
                out[n] = read_accessor(doc, index, requests[n][1], kinds=requests[n][2], components=requests[n][3])
            continue
        floats = np.frombuffer(data, dtype=_LITTLE[5126], count=(high - low) // 4, offset=low).astype(np.float64)
        finite = _all_finite(floats)
        floats.flags.writeable = False
        for n, index, kind, path, offset, count, width in members:
            start = (offset - low) // 4
            values = floats[start:start + count * width].reshape(count, width)
            if not finite and not _all_finite(values):
                bad = np.flatnonzero(~np.isfinite(values).all(axis=1))
                raise doc.fail(path, f"element {bad[0]} is not finite")
            doc.accessor_cache[index, False] = (5126, kind, values)
            out[n] = values
    for n, index in later:
        out[n] = doc.accessor_cache[index, False][2]
    return out


def _apply_sparse(doc, values: np.ndarray, sparse, component: int, kind: str, path: str) -> np.ndarray:
    if not isinstance(sparse, dict):
        raise doc.fail(path, "expected an object")
    count = integer(doc, sparse, "count", path, minimum=1, maximum=len(values))
    indices, values_entry = sparse.get("indices"), sparse.get("values")
    if not isinstance(indices, dict) or not isinstance(values_entry, dict):
        raise doc.fail(path, "needs indices and values objects")
    index_type = integer(doc, indices, "componentType", f"{path}/indices")
    if index_type not in (5121, 5123, 5125):
        raise doc.fail(f"{path}/indices/componentType", f"{index_type} is not an unsigned integer type")
    data, _, _ = _view_bytes(doc, indices.get("bufferView"), f"{path}/indices/bufferView")
    where = np.asarray(_strided(doc, data, integer(doc, indices, "byteOffset", f"{path}/indices", default=0), count,
                                index_type, "SCALAR", None, f"{path}/indices")[:, 0], dtype=np.int64)
    if where.max() >= len(values):
        raise doc.fail(f"{path}/indices", f"index {int(where.max())} out of range [0, {len(values)})")
    data, _, _ = _view_bytes(doc, values_entry.get("bufferView"), f"{path}/values/bufferView")
    substitutes = _strided(doc, data, integer(doc, values_entry, "byteOffset", f"{path}/values", default=0), count,
                           component, kind, None, f"{path}/values")
    values = np.array(values)  # the view on the file is read-only
    values[where] = substitutes
    return values
