"""Reading ``.x``: header, decompression, tokenizer, then the records joined into one :class:`AnimatedModel`.

Frames become bones in file order, ``SkinWeights`` offsets the inverse bind matrices, meshes one geometry, each
``AnimationSet`` a take; what a real exporter gets wrong is repaired with a message, or refused with ``strict``.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from ...animation import Take
from ...errors import DragonflyError, DragonflyFormatError
from ...model import AnimatedModel, Material
from ...skeleton import Skeleton
from ...transforms import SHEAR_TOLERANCE, compose, decompose
from .binary import parse_binary
from .extras import EXTRAS_TEMPLATE, apply_extras
from .geometry import build_geometry
from .mszip import inflate_mszip
from .objects import Frame, Mesh, collect_frames, read_material, read_mesh, read_take
from .text import parse_text
from .tree import Context, DataObject

#: ticks per second assumed when a file has no ``AnimTicksPerSecond`` (3ds Max's tick rate; see docs/directx-x.md)
DEFAULT_TICKS_PER_SECOND = 4800
_HEADER_RE = re.compile(rb"xof (\d\d)(\d\d)(txt |bin |tzip|bzip)(\d{4})")


def _build_model(ctx: Context, root: DataObject, name: str) -> AnimatedModel:
    """The object tree -> the model: frames -> bones, skin offsets -> inverse binds, meshes, animation sets."""
    ticks, global_meshes, global_materials = _read_top_level(ctx, root)
    frames, frame_meshes, used_global = collect_frames(ctx, root, global_meshes)
    mesh_objects = list(frame_meshes)
    mesh_objects += [(o, -1) for o in root.objects("mesh") if not (o.name and o.name in used_global)]
    meshes = [read_mesh(ctx, obj, frame, global_materials) for obj, frame in mesh_objects]
    skeleton, index, rest = _rest_skeleton(ctx, frames, meshes)
    skeleton, corrections = _bind_skeleton(ctx, skeleton, rest, meshes, index)
    geometry, materials = build_geometry(ctx, meshes, corrections, skeleton, index)
    takes = _read_takes(ctx, root, ticks, set(skeleton.names))
    model = AnimatedModel(skeleton, geometry, materials, takes, name=name)
    for obj in root.objects(EXTRAS_TEMPLATE.lower()):
        model = apply_extras(ctx, obj, model)
    return model


def _read_top_level(ctx: Context, root: DataObject) -> tuple[float, dict[str, DataObject], dict[str, Material]]:
    """Ticks per second, and the top-level meshes and materials that ``{ Name }`` references may name."""
    ticks = float(DEFAULT_TICKS_PER_SECOND)
    global_meshes: dict[str, DataObject] = {}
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
            material = read_material(ctx, obj)
            global_materials[obj.name or f"material{len(global_materials)}"] = material
    return ticks, global_meshes, global_materials


def _rest_skeleton(ctx: Context, frames: list[Frame], meshes: list[Mesh]):
    """Frames (and the static root bones that skin weights naming no frame need) -> the rest skeleton.

    Returns the skeleton, the bone index by name and the rest ``(translations, rotations, scales)``.
    """
    names = [f.name for f in frames]
    parents = [f.parent for f in frames]
    matrices = [f.matrix for f in frames]
    index = {n: i for i, n in enumerate(names)}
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
    sheared = np.flatnonzero(np.abs(rest_back - original)[:, :3, :3].max(axis=(-1, -2)) > SHEAR_TOLERANCE * scale)
    for i in sheared:
        ctx.note(frames[i].pos if i < len(frames) else 0, f"frame {names[i]!r}: shear in its matrix dropped")
    return skeleton, index, (t, r, s)


def _bind_skeleton(ctx: Context, skeleton: Skeleton, rest, meshes: list[Mesh], index: dict[str, int]):
    """The skeleton with the skin offsets as inverse binds, and per mesh the matrix its vertices move by (or None).

    A mesh whose offsets disagree with earlier meshes' by one common matrix C (a mesh stored in another space)
    gets its vertices moved by C; any other disagreement is refused (the core keeps one inverse bind per bone).
    """
    inverse_bind = skeleton.inverse_bind.copy()
    assigned = np.zeros(skeleton.bone_count, dtype=bool)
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
        skeleton = Skeleton(skeleton.names, skeleton.parents, *rest, inverse_bind=inverse_bind)
    except DragonflyError as exc:
        raise ctx.error(meshes[0].skins[0].pos if meshes and meshes[0].skins else 0, str(exc)) from None
    return skeleton, corrections


def _read_takes(ctx: Context, root: DataObject, ticks: float, bones: set[str]) -> list[Take]:
    """One take per ``AnimationSet`` (and one for ``Animation`` objects outside any), names made unique."""
    set_objects = root.objects("animationset")
    loose = root.objects("animation")
    if loose:
        set_objects.append(DataObject("animationset", "AnimationSet", None, loose[0].pos, list(loose)))
    takes = []
    used_names: set[str] = set()
    for k, obj in enumerate(set_objects):
        take_name = obj.name or f"AnimationSet{k}"
        if take_name in used_names:
            unique = next(f"{take_name}.{j:03d}" for j in range(1, 10**6) if f"{take_name}.{j:03d}" not in used_names)
            ctx.note(obj.pos, f"duplicate AnimationSet name {take_name!r} renamed {unique!r}")
            take_name = unique
        used_names.add(take_name)
        takes.append(read_take(ctx, obj, take_name, ticks, bones))
    return takes


def _inverse(ctx: Context, matrix: np.ndarray, pos: int) -> np.ndarray:
    """The bind matrix of a bone that only an offset matrix defines; a singular offset is refused."""
    if abs(np.linalg.det(matrix[:3, :3])) < 1e-12:
        raise ctx.error(pos, "offset matrix is singular")
    return np.linalg.inv(matrix)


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


def _parse(data: bytes, source: str, strict: bool, messages: list[str] | None) -> tuple[Context, DataObject]:
    """Header check, decompression, then the text or binary tokenizer: the object tree and its context."""
    data = data.removeprefix(b"\xef\xbb\xbf")
    kind, float_size = _check_header(data, source)
    body = inflate_mszip(data[16:], source) if kind in ("tzip", "bzip") else data[16:]
    if kind in ("txt ", "tzip"):
        return parse_text(body, source, strict, messages)
    return parse_binary(body, source, strict, messages, float_size)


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
