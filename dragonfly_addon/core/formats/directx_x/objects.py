"""Data objects -> plain records: frames, meshes (normals, texture coordinates, materials, skin weights), takes.

Numbers are converted to the core's conventions here (:mod:`.axes`); joining the records into one model is
:mod:`.reader`'s job, and meshes into one :class:`Geometry` :mod:`.geometry`'s.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ...animation import Channel, Interpolation, LoopMode, Take, Track
from ...errors import DragonflyError
from ...model import Material
from ...transforms import decompose
from .axes import matrix_from_x, quat_wxyz_from_x, vectors_from_x
from .tree import Context, Cursor, DataObject


@dataclass
class Frame:
    """A ``Frame`` (a bone to be): its parent's index in file order, -1 for a root."""

    name: str
    parent: int
    matrix: np.ndarray  # core convention
    pos: int


@dataclass
class Skin:
    """One ``SkinWeights``: the frame it names, its (vertex, weight) pairs and offset matrix."""

    bone: str
    vertices: np.ndarray
    weights: np.ndarray
    offset: np.ndarray  # core convention (the inverse bind matrix)
    pos: int


@dataclass
class Mesh:
    """One ``Mesh`` as stored: polygons as (counts, flat corner indices), with what its child objects add."""

    obj: DataObject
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


def _faces(cur: Cursor, face_count: int, vertex_count: int, what: str) -> tuple[np.ndarray, np.ndarray]:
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


def _check_indices(cur: Cursor, raw: np.ndarray, limit: int, what: str, stride: int, lead: int) -> np.ndarray:
    """Corner indices as integers, the first one out of range refused naming its face."""
    values = raw.astype(np.int64)
    bad = np.flatnonzero((raw != values) | (values < 0) | (values >= limit))
    if len(bad):
        k = int(bad[0])
        per = stride - lead
        index = cur.position + (k // per) * stride + lead + k % per
        raise cur.error(index, f"{what} #{k // per} refers to vertex {raw[k]:g}, out of range [0, {limit})")
    return values


def read_material(ctx: Context, obj: DataObject) -> Material:
    """A ``Material`` object -> :class:`Material` (the file's emissive colour goes to the ambient slot)."""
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


def read_mesh(ctx: Context, obj: DataObject, frame: int, global_materials: dict) -> Mesh:
    """A ``Mesh`` object and its normals, texture coordinates, material list and skin weights."""
    cur = ctx.numbers(obj)
    nv = cur.count("vertex count")
    positions = cur.take(3 * nv, "vertices").reshape(nv, 3)
    nf = cur.count("face count")
    counts, flat = _faces(cur, nf, nv, "face")
    cur.finish()
    mesh = Mesh(obj, frame, positions, counts, flat)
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
                if isinstance(item, DataObject) and item.kind == "material":
                    materials.append(read_material(ctx, item))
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
            mesh.skins.append(Skin(strings[0][0], vertices, weights, offset, strings[0][1]))
    return mesh


def collect_frames(ctx: Context, root: DataObject, global_meshes: dict):
    """Frames depth first (parents first), duplicate names made unique, and the meshes each holds.

    Returns ``(frames, [(mesh object, frame index)], names of top-level meshes referenced by a frame)``.
    """
    frames: list[Frame] = []
    meshes: list[tuple[DataObject, int]] = []
    used_global: set[str] = set()
    seen: dict[str, int] = {}
    stack = [(obj, -1) for obj in reversed(root.objects("frame"))]
    while stack:
        obj, parent = stack.pop()
        index = len(frames)
        name = obj.name or f"Frame{index}"
        if name in seen:
            if ctx.strict:
                first = ctx.where(frames[seen[name]].pos)
                raise ctx.error(obj.pos, f"duplicate frame name {name!r} (first at {first})")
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
        frames.append(Frame(name, parent, matrix, obj.pos))
        for item in obj.items:
            if isinstance(item, DataObject) and item.kind == "mesh":
                meshes.append((item, index))
            elif isinstance(item, tuple) and item[0] == "ref" and item[1] in global_meshes:
                meshes.append((global_meshes[item[1]], index))
                used_global.add(item[1])
        stack.extend((child, index) for child in reversed(obj.objects("frame")))
    return frames, meshes, used_global


def _read_key_block(ctx: Context, key: DataObject, ticks: float):
    """One ``AnimationKey``: ``(key type, times in seconds, values, cursor, index of the first key)``."""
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


def read_take(ctx: Context, obj: DataObject, name: str, ticks: float, bones: set[str]) -> Take:
    """An ``AnimationSet`` -> a take of LINEAR channels; matrix keys are decomposed into the three channels."""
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
