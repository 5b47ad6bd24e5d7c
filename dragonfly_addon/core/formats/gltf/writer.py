""":class:`AnimatedModel` -> glTF 2.0 (``.glb``, or ``.gltf`` with its buffer as a data URI), written atomically.

One node per bone (rest TRS), one skinned mesh node at the scene root, one primitive per material sharing the
vertex accessors, one animation per take (STEP, LINEAR and CUBICSPLINE as they are; NEAREST as STEP keys at the
midpoints). glTF stores float32: values round to float32. The weights written are the normalised ones skinning
uses (glTF wants sums of 1); vertices with no weight are bound to an extra static joint (node extras
``{"dragonfly": "rest"}``) so they stay put, as in the core. Phong colours, take start/duration/loop and metadata
go to ``extras.dragonfly`` so the core reads them back; other readers ignore them. ``cubic_tolerance`` writes
CUBICSPLINE channels as LINEAR keys within it instead, for readers that drop CUBICSPLINE tangents (Blender's).
"""

from __future__ import annotations

import base64
import json
import os
import struct
from pathlib import Path

import numpy as np

from ...animation import Channel, Interpolation, Take, Track
from ...errors import DragonflyFormatError
from ...model import AnimatedModel, normalize_weights
from ...sampling import sample
from ...skeleton import Skeleton
from ...transforms import slerp
from ..atomic import replace_file
from .container import CHUNK_BIN, CHUNK_JSON, GLB_MAGIC
from .reader import MATERIAL_ATTRIBUTE

MODES = {Interpolation.STEP: "STEP", Interpolation.LINEAR: "LINEAR", Interpolation.CUBICSPLINE: "CUBICSPLINE"}
REST_JOINT = "dragonfly_rest"


class _Builder:
    def __init__(self):
        self.blob = bytearray()
        self.json: dict = {"asset": {"version": "2.0", "generator": "Dragonfly core glTF writer"},
                           "buffers": [], "bufferViews": [], "accessors": []}

    def view(self, data: bytes, target: int | None = None) -> int:
        while len(self.blob) % 4:
            self.blob.append(0)
        entry = {"buffer": 0, "byteOffset": len(self.blob), "byteLength": len(data)}
        if target is not None:
            entry["target"] = target
        self.blob.extend(data)
        self.json["bufferViews"].append(entry)
        return len(self.json["bufferViews"]) - 1

    def accessor(self, array: np.ndarray, kind: str, component: int, target: int | None = None,
                 bounds: bool = False) -> int:
        dtype = {5121: np.uint8, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}[component]
        data = np.ascontiguousarray(array, dtype=dtype)
        entry = {"bufferView": self.view(data.tobytes(), target), "componentType": component,
                 "count": len(data), "type": kind}
        if bounds:
            flat = data.reshape(len(data), -1)
            cast = float if component == 5126 else int
            entry["min"] = [cast(v) for v in flat.min(axis=0)]
            entry["max"] = [cast(v) for v in flat.max(axis=0)]
        self.json["accessors"].append(entry)
        return len(self.json["accessors"]) - 1


def _jsonable(value):
    try:
        json.dumps(value, allow_nan=False)
        return True
    except (TypeError, ValueError):
        return False


def _float32_times(times: np.ndarray, where: str) -> np.ndarray:
    out = np.asarray(times, dtype=np.float32)
    if len(out) > 1 and (np.diff(out) <= 0).any():
        k = int(np.flatnonzero(np.diff(out) <= 0)[0]) + 1
        raise DragonflyFormatError(f"{where}: key #{k} at t={times[k]!r}s is not after the previous key in float32 "
                                   "(glTF stores float32 times)")
    return out


def build(model: AnimatedModel, cubic_tolerance: float | None = None) -> tuple[dict, bytes]:
    """The glTF JSON and binary buffer of ``model`` (``cubic_tolerance``: see :func:`write_gltf`)."""
    b = _Builder()
    skeleton = model.skeleton
    names = skeleton.names
    count = skeleton.bone_count
    nodes = []
    for i in range(count):
        node = {"name": names[i]}
        t, r, s = skeleton.rest_translations[i], skeleton.rest_rotations[i], skeleton.rest_scales[i]
        if np.any(t != 0):
            node["translation"] = [float(v) for v in np.float32(t)]
        if np.any(r != [0, 0, 0, 1]):
            r32 = np.float32(r)
            node["rotation"] = [float(v) for v in (r32 / np.linalg.norm(r32.astype(np.float64)))]
        if np.any(s != 1):
            node["scale"] = [float(v) for v in np.float32(s)]
        children = np.flatnonzero(skeleton.parents == i)
        if len(children):
            node["children"] = [int(c) for c in children]
        nodes.append(node)
    roots = [int(i) for i in np.flatnonzero(skeleton.parents < 0)]
    g = model.geometry
    scene_nodes = list(roots)
    need_rest = g is not None and g.vertex_count and (
        count == 0 or (normalize_weights(g.all_influences()[1])[1]).any())
    common = None
    if len(roots) > 1 or need_rest:  # a skin's joints need one common root: an identity node (folded on reading)
        nodes.append({"name": f"{model.name} skeleton", "children": list(roots)})
        common = len(nodes) - 1
        scene_nodes = [common]
    if (g is None or not g.vertex_count) and count:  # a skeleton alone: a skin keeps its joints and binds
        b.json["skins"] = [{"joints": list(range(count)), "inverseBindMatrices": b.accessor(
            skeleton.inverse_bind.transpose(0, 2, 1).reshape(-1, 16), "MAT4", 5126)}]
    if g is not None and g.vertex_count:
        joint_nodes = list(range(count))
        joints, weights = g.all_influences()
        total = weights.sum(axis=1, keepdims=True)
        normalized, unweighted = normalize_weights(weights, total)
        # rows that already sum to 1 (to float32) are kept as they are, so writing what was read changes nothing
        weights = np.where(np.abs(total - 1.0) <= 1e-7, weights, normalized)
        ibm = skeleton.inverse_bind.copy()
        if need_rest:
            rest = len(nodes)
            nodes.append({"name": REST_JOINT, "extras": {"dragonfly": "rest"}})
            nodes[common]["children"].append(rest)
            joint_nodes.append(rest)
            ibm = np.concatenate([ibm, np.eye(4)[None]])
            joints = joints.copy()
            joints[unweighted] = 0
            joints[unweighted, 0] = len(joint_nodes) - 1
            weights[unweighted] = 0.0
            weights[unweighted, 0] = 1.0
        joints, weights = _unique_influences(joints, weights)
        big = len(joint_nodes) > 255
        attributes = {"POSITION": b.accessor(g.positions, "VEC3", 5126, 34962, bounds=True)}
        if g.normals is not None:
            length = np.linalg.norm(g.normals, axis=1, keepdims=True)
            # unit normals (to float32) are kept as they are, so writing what was read changes nothing
            normals = np.where(np.abs(length - 1.0) <= 1e-6, g.normals, g.normals / np.maximum(length, 1e-30))
            normals[length[:, 0] == 0] = (0.0, 0.0, 1.0)
            attributes["NORMAL"] = b.accessor(normals, "VEC3", 5126, 34962)
        for k, uv in enumerate((g.uv0, g.uv1)):
            if uv is not None:
                attributes[f"TEXCOORD_{k}"] = b.accessor(uv, "VEC2", 5126, 34962)
        w32 = weights.astype(np.float32)
        # sums of exactly 1 in float32 (the validator's rule): the largest weight takes up the rounding
        largest = np.argmax(w32, axis=1)
        rows = np.arange(len(w32))
        w32[rows, largest] += np.float32(1.0) - w32.sum(axis=1, dtype=np.float32)
        for k in range(joints.shape[1] // 4):
            attributes[f"JOINTS_{k}"] = b.accessor(joints[:, 4 * k:4 * k + 4], "VEC4", 5123 if big else 5121, 34962)
            attributes[f"WEIGHTS_{k}"] = b.accessor(w32[:, 4 * k:4 * k + 4], "VEC4", 5126, 34962)
        triangle_material = g.material_indices[g.indices[:, 0]] if g.triangle_count else np.zeros(0, np.int32)
        from_triangles = np.zeros(g.vertex_count, dtype=np.int32)
        primitives = []
        material_count = max(len(model.materials), 1)
        for m in range(material_count):
            chosen = g.indices[triangle_material == m]
            if not len(chosen):
                continue
            from_triangles[chosen.ravel()] = m
            index_type = 5125 if g.vertex_count > 65535 else 5123
            primitives.append({"attributes": attributes,
                               "indices": b.accessor(chosen.ravel(), "SCALAR", index_type, 34963),
                               "material": m})
        if not np.array_equal(from_triangles, g.material_indices):  # exact per-vertex materials back in the core
            attributes[MATERIAL_ATTRIBUTE] = b.accessor(g.material_indices, "SCALAR", 5126)
        if not primitives:
            primitives.append({"attributes": attributes, "mode": 0})
        b.json["meshes"] = [{"name": model.name, "primitives": primitives}]
        skin = {"joints": joint_nodes, "inverseBindMatrices": b.accessor(ibm.transpose(0, 2, 1).reshape(-1, 16),
                                                                          "MAT4", 5126)}
        if roots:
            skin["skeleton"] = roots[0] if len(roots) == 1 else None
            if skin["skeleton"] is None:
                del skin["skeleton"]
        b.json["skins"] = [skin]
        mesh_node = len(nodes)
        nodes.append({"name": model.name, "mesh": 0, "skin": 0})
        scene_nodes.append(mesh_node)
        _materials(b, model)
    _animations(b, model, cubic_tolerance)
    b.json["nodes"] = nodes
    b.json["scenes"] = [{"nodes": scene_nodes}]
    b.json["scene"] = 0
    if not nodes:
        del b.json["nodes"]
        b.json["scenes"] = [{}]
    if b.blob:
        b.json["buffers"] = [{"byteLength": len(b.blob)}]
    for key in ("buffers", "bufferViews", "accessors"):
        if not b.json[key]:
            del b.json[key]
    return b.json, bytes(b.blob)


def _unique_influences(joints: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """glTF forbids a joint twice in one vertex: the weights of repeats are added to the first, the repeats get
    weight 0 and joint 0 (the skinned result is the same)."""
    joints, weights = joints.copy(), weights.copy()
    k = joints.shape[1]
    for i in range(1, k):  # over influence columns, not vertices
        for j in range(i):
            same = (joints[:, i] == joints[:, j]) & (weights[:, i] > 0) & (weights[:, j] > 0)
            weights[same, j] += weights[same, i]
            weights[same, i] = 0.0
    joints[weights == 0] = 0
    return joints, weights


def _materials(b: _Builder, model: AnimatedModel) -> None:
    out, images, textures = [], [], []
    for material in model.materials or []:
        entry = {"name": material.name,
                 "pbrMetallicRoughness": {"baseColorFactor": [min(max(float(c), 0.0), 1.0) for c in
                                                              material.diffuse],
                                          "metallicFactor": 0.0},
                 "extras": {"dragonfly": {"ambient": list(material.ambient), "specular": list(material.specular),
                                          "specular_power": material.specular_power}}}
        if material.image is not None and not material.image:  # no image can be empty in glTF: say so in extras
            entry["extras"]["dragonfly"]["empty_image"] = True
        if material.texture:
            entry["extras"]["dragonfly"]["texture"] = material.texture  # a name without bytes stays a name
        if material.image:
            image = {"name": os.path.splitext(material.texture or material.name)[0]}
            mime = "image/jpeg" if material.image[:3] == b"\xff\xd8\xff" else "image/png"
            image.update(bufferView=b.view(material.image), mimeType=mime)
            images.append(image)
            textures.append({"source": len(images) - 1})
            entry["pbrMetallicRoughness"]["baseColorTexture"] = {"index": len(textures) - 1}
        out.append(entry)
    if not out:
        out.append({"name": "default"})
    b.json["materials"] = out
    if images:
        b.json["images"] = images
        b.json["textures"] = textures


#: at most this many LINEAR pieces per CUBICSPLINE segment, none shorter than MIN_PIECE seconds (float32 times)
MAX_PIECES = 4096
MIN_PIECE = 1e-4
_POSE_FIELD = {"translation": "translations", "rotation": "rotations", "scale": "scales"}


def cubic_as_linear(channel: Channel, path: str, bone: str, skeleton: Skeleton, tolerance: float,
                    length: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(times, values) of LINEAR keys that glTF plays (lerp; slerp for rotations) within ``tolerance`` of a
    CUBICSPLINE channel as the core plays it: radians for rotations, ``tolerance * length`` for translations,
    ``tolerance`` for scales. The channel's own keys are kept; each segment gets as many evenly spaced samples as
    its curve needs (checked at a quarter, half and three quarters of every piece, refined until it holds), at most
    :data:`MAX_PIECES` a segment and none closer than :data:`MIN_PIECE` seconds."""
    one = Take("cubic", [Track(bone, **{path: channel})])
    column = skeleton.index(bone)

    def curve(at):
        return getattr(sample(one, skeleton, at), _POSE_FIELD[path])[:, column]

    times = channel.times
    span = np.diff(times)
    most = np.clip(np.floor(span / MIN_PIECE), 1, MAX_PIECES).astype(np.int64)
    pieces = np.ones(len(span), dtype=np.int64)
    bound = tolerance * (length if path == "translation" else 1.0)
    while True:
        segment = np.repeat(np.arange(len(span)), pieces)
        starts = np.repeat(np.cumsum(pieces) - pieces, pieces)
        local = (np.arange(int(pieces.sum())) - starts) / pieces[segment]
        knots = np.concatenate([times[:-1][segment] + span[segment] * local, times[-1:]])
        values = curve(knots)
        worst = np.zeros(len(knots) - 1)
        for f in (0.25, 0.5, 0.75):
            actual = curve(knots[:-1] + f * np.diff(knots))
            if path == "rotation":
                played = slerp(values[:-1], values[1:], np.full((len(actual), 1), f))
                error = 2.0 * np.arccos(np.clip(np.abs(np.einsum("ki,ki->k", played, actual)), 0.0, 1.0))
            else:
                error = np.linalg.norm(values[:-1] + f * (values[1:] - values[:-1]) - actual, axis=1)
            worst = np.maximum(worst, error)
        per_segment = np.maximum.reduceat(worst, np.cumsum(pieces) - pieces)
        grow = (per_segment > bound) & (pieces < most)
        if not grow.any():
            return knots, values
        # linear interpolation's error falls with the square of the piece: one step usually suffices
        wanted = np.ceil(pieces[grow] * np.sqrt(per_segment[grow] / bound) * 1.1).astype(np.int64)
        pieces[grow] = np.minimum(np.maximum(wanted, pieces[grow] + 1), most[grow])


def _animations(b: _Builder, model: AnimatedModel, cubic_tolerance: float | None = None) -> None:
    index = {name: i for i, name in enumerate(model.skeleton.names)}
    length = model.skeleton.height() or 1.0 if cubic_tolerance is not None else 1.0
    animations = []
    for take in model.takes:
        channels, samplers = [], []
        for track in take.tracks:
            for path, channel in track.channels():
                where = f"take {take.name!r} bone {track.bone!r} {path}"
                times, values, mode = channel.times, channel.values, Interpolation(channel.interpolation)
                if mode == Interpolation.CUBICSPLINE and cubic_tolerance is not None and len(times) > 1:
                    times, values = cubic_as_linear(channel, path, track.bone, model.skeleton, cubic_tolerance,
                                                    length)
                    mode = Interpolation.LINEAR
                if mode == Interpolation.NEAREST and len(times) > 1:  # closest key == STEP from the midpoints
                    times = np.concatenate([times[:1], 0.5 * (times[:-1] + times[1:])])
                    mode = Interpolation.STEP
                elif mode == Interpolation.NEAREST:
                    mode = Interpolation.STEP
                if mode == Interpolation.CUBICSPLINE and len(times) == 1:  # one cubic key is a constant
                    mode = Interpolation.STEP
                if mode == Interpolation.CUBICSPLINE:
                    values = np.stack([channel.in_tangents, values, channel.out_tangents], axis=1).reshape(
                        -1, values.shape[1])
                kind = "VEC4" if path == "rotation" else "VEC3"
                sampler = {"input": b.accessor(_float32_times(times, where), "SCALAR", 5126, bounds=True),
                           "output": b.accessor(values, kind, 5126), "interpolation": MODES[mode]}
                samplers.append(sampler)
                channels.append({"sampler": len(samplers) - 1, "target": {"node": index[track.bone], "path": path}})
        if not channels:
            continue
        extras = {"start": take.start, "duration": take.duration, "loop": int(take.loop)}
        metadata = {k: v for k, v in take.metadata.items() if _jsonable(v)}
        if metadata:
            extras["metadata"] = metadata
        animations.append({"name": take.name, "channels": channels, "samplers": samplers,
                           "extras": {"dragonfly": extras}})
    if animations:
        b.json["animations"] = animations


def glb_bytes(document: dict, blob: bytes) -> bytes:
    text = json.dumps(document, separators=(",", ":"), allow_nan=False).encode("utf-8")
    text += b" " * (-len(text) % 4)
    parts = [struct.pack("<II", len(text), CHUNK_JSON), text]
    if blob:
        blob = blob + b"\0" * (-len(blob) % 4)
        parts += [struct.pack("<II", len(blob), CHUNK_BIN), blob]
    body = b"".join(parts)
    return GLB_MAGIC + struct.pack("<II", 2, 12 + len(body)) + body


def write_gltf(model: AnimatedModel, path: str | os.PathLike, *, cubic_tolerance: float | None = None) -> None:
    """``.glb`` or ``.gltf`` (by the extension; the .gltf's buffer is a base64 data URI), atomically.

    Every channel is written as it is (STEP, LINEAR slerp, CUBICSPLINE with its tangents), unless
    ``cubic_tolerance`` is given: CUBICSPLINE channels are then written as LINEAR keys that play within that many
    radians (rotations; translations: times the skeleton's height) of the curve (:func:`cubic_as_linear`), for
    readers that ignore CUBICSPLINE tangents, such as Blender's glTF importer.
    """
    if cubic_tolerance is not None and not (np.isfinite(cubic_tolerance) and cubic_tolerance > 0):
        raise DragonflyFormatError(f"cubic_tolerance must be a positive number, got {cubic_tolerance!r}")
    path = Path(path)
    document, blob = build(model, cubic_tolerance)
    if path.suffix.lower() == ".gltf":
        if blob:
            document["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(blob).decode()
        data = json.dumps(document, indent=1, allow_nan=False).encode("utf-8")
    else:
        data = glb_bytes(document, blob)
    replace_file(path, lambda stream: stream.write(data))
