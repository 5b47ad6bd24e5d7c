"""Writing ``.x``: the model as text (the reader's exact inverse), then binary and MSZIP from that text.

Numbers are written with ``repr`` (read back bit for bit); key times are whole ticks at the smallest usual rate
that holds them; curves that are not linear are baked. Files are replaced atomically.
"""

from __future__ import annotations

import os
import re

import numpy as np

from ...animation import Channel, Interpolation, LoopMode, Take, Track
from ...errors import DragonflyError
from ...model import AnimatedModel
from ...pose import rest_to_root
from ...sampling import sample
from ...skeleton import Skeleton
from ..atomic import replace_file
from .axes import matrix_to_x, quat_wxyz_to_x, vectors_to_x
from .binary import text_to_binary
from .extras import extras_declaration, extras_object
from .mszip import compress_mszip
from .reader import DEFAULT_TICKS_PER_SECOND
from .text import NUMBER

#: rates the writer tries, smallest first, until every key time is a whole number of ticks
TICK_RATES = (24, 25, 30, 48, 50, 60, 100, 120, 240, 480, 1000, 2400, 4800, 9600, 48000, 96000, 192000)


def _number_strings(values: np.ndarray) -> list[str]:
    """Integers as integers, floats as the shortest text that reads back exactly."""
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
    """The text being written, as a list of parts joined once at the end."""

    def __init__(self):
        self.parts: list[str] = []

    def line(self, depth: int, text: str) -> None:
        self.parts.append("  " * depth + text + "\n")

    def raw(self, text: str) -> None:
        self.parts.append(text)

    def matrix(self, depth: int, matrix: np.ndarray) -> None:
        self.raw("  " * depth + ",".join(_number_strings(matrix_to_x(matrix).ravel())) + ";;\n")


_INVALID_NAME = re.compile(r'[\s{};,"<>]')
_NUMBER_ONLY = re.compile(rf"{NUMBER}$")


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
    """The smallest of :data:`TICK_RATES` at which every key time is whole, else the default (with a message)."""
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
    names = _x_names(model.skeleton.names, messages, "bone")
    ticks, take_names, key_plan = _plan_keys(model, names, messages)
    w = _Writer()
    w.line(0, "xof 0303txt 0032")
    w.line(0, "// written by Dragonfly: right-handed column-vector data converted to .x (see docs/directx-x.md)")
    if extras:
        w.line(0, extras_declaration())
    if model.takes:
        w.line(0, f"AnimTicksPerSecond {{ {ticks}; }}")
    _write_frames(w, model.skeleton, names)
    if model.geometry is not None and model.geometry.vertex_count:
        _write_mesh(w, model, names, messages)
    _write_animation_sets(w, key_plan, ticks, messages)
    if extras:
        w.line(0, extras_object(model, names, take_names))
    return "".join(w.parts)


def _plan_keys(model: AnimatedModel, names: list[str], messages: list[str]):
    """Every take's keys as LINEAR keys, and the one tick rate that holds all their times.

    Returns ``(ticks, take names, [(take, take name, [(bone name, [(key type, kind, times, values)])])])``.
    """
    all_times = [c.times for take in model.takes for track in take.tracks for _, c in track.channels()]
    times_all = np.concatenate(all_times) if all_times else np.zeros(0)
    if times_all.size and times_all.min() < 0:
        raise DragonflyError(f"a take has keys before 0 s ({times_all.min():.6g} s); .x key times are unsigned ticks")
    ticks = _choose_ticks(times_all, messages)
    take_names = _x_names([t.name for t in model.takes], messages, "take")
    rename = dict(zip(model.skeleton.names, names))
    key_plan = []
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
    return ticks, take_names, key_plan


def _write_frames(w: _Writer, skeleton: Skeleton, names: list[str]) -> None:
    """The bones as nested ``Frame`` objects with their rest matrices, depth first with children in index order."""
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


def _write_animation_sets(w: _Writer, key_plan, ticks: int, messages: list[str]) -> None:
    """One ``AnimationSet`` per take, one ``Animation`` per track (see :func:`_plan_keys`)."""
    for take, take_name, tracks in key_plan:
        w.line(0, f"AnimationSet {take_name} {{")
        for bone, keys in tracks:
            w.line(1, "Animation {")
            w.line(2, f"{{ {bone} }}")
            for key_type, kind, times, values in keys:
                _write_animation_key(w, key_type, kind, times, values, ticks)
            w.line(2, "AnimationOptions {")
            w.line(3, f"{0 if take.loop == LoopMode.REPEAT else 1};")
            w.line(3, "1;")
            w.line(2, "}")
            w.line(1, "}")
        w.line(0, "}")
        if take.loop == LoopMode.PING_PONG:
            messages.append(f"take {take.name!r}: PING_PONG has no .x equivalent (kept in DragonflyExtras only)")


def _write_animation_key(w: _Writer, key_type: int, kind: str, times: np.ndarray, values: np.ndarray,
                         ticks: int) -> None:
    """One ``AnimationKey``: ``tick; width; v0, v1, ...;;,`` per key, interleaved without a per-key loop."""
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
    stride = 2 * width + 4
    out = [""] * (len(times) * stride)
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


def _write_mesh(w: _Writer, model: AnimatedModel, names: list[str], messages: list[str]) -> None:
    """The geometry as one top-level ``Mesh`` with normals, texture coordinates, materials and skin."""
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
    """``XSkinMeshHeader`` and one ``SkinWeights`` per bone with weights or a non-default inverse bind."""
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
    The whole file is built before anything touches the disk, so an error leaves an existing file as it was.
    """
    data = write_x_bytes(model, format=format, extras=extras, messages=messages)
    replace_file(path, lambda stream: stream.write(data))
