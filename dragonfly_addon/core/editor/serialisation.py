"""The adapter's stored form: a skeleton as JSON, each take as an ``.npz`` original (dense) and a sparse delta.

This is the byte layout the Blender extension keeps in a .blend (``io.editor_store``: one string per skeleton,
two per take, so an edit of one bone rewrites only a small delta string); ``*_to_text`` / ``*_from_text`` are the
base64 / JSON strings stored there. Every decoder either returns valid data or raises :class:`DragonflyEditError`
naming what is unreadable; none lets a ``KeyError`` or ``IndexError`` of damaged data through.
"""

from __future__ import annotations

import base64
import binascii
import io
import json
import zipfile

import numpy as np

from ..animation import Interpolation, LoopMode
from ..errors import DragonflyEditError, DragonflyError
from ..sampling import LocalPose
from ..skeleton import Skeleton
from ..transforms import IDENTITY_QUAT
from .adapter import EditTake, identity_delta
from .layers import Layer, LayerStack

_FIELDS = ("translations", "rotations", "scales")
_WIDTH = {"translations": 3, "rotations": 4, "scales": 3}
#: what damaged bytes or JSON raise inside numpy, zipfile, json and base64
_UNREADABLE = (OSError, EOFError, ValueError, KeyError, IndexError, TypeError, AttributeError, zipfile.BadZipFile,
               binascii.Error)
_MODES = {int(mode) for mode in Interpolation}


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def _unreadable(what: str, error: Exception) -> DragonflyEditError:
    if isinstance(error, DragonflyError):
        return error
    detail = f"missing {error}" if isinstance(error, KeyError) else str(error) or type(error).__name__
    return DragonflyEditError(f"{what} is not readable: {detail}")


# ----------------------------------------------------------------------------------------------- skeleton

def encode_skeleton(skeleton: Skeleton) -> dict:
    """JSON-able dict of a skeleton (float64 arrays as base64)."""
    def arr(a):
        return _b64(np.ascontiguousarray(a, dtype="<f8").tobytes())
    return {"names": list(skeleton.names), "parents": [int(p) for p in skeleton.parents],
            "rest_translations": arr(skeleton.rest_translations), "rest_rotations": arr(skeleton.rest_rotations),
            "rest_scales": arr(skeleton.rest_scales), "inverse_bind": arr(skeleton.inverse_bind)}


def decode_skeleton(data: dict) -> Skeleton:
    """Inverse of :func:`encode_skeleton`."""
    try:
        if not isinstance(data, dict):
            raise TypeError(f"expected a JSON object, got {type(data).__name__}")
        names = data["names"]
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise TypeError("names must be a list of strings")
        j = len(names)

        def arr(key, tail):
            return np.frombuffer(base64.b64decode(data[key], validate=True), dtype="<f8").reshape((j,) + tail).copy()
        return Skeleton(names, np.array(data["parents"], dtype=np.int32), arr("rest_translations", (3,)),
                        arr("rest_rotations", (4,)), arr("rest_scales", (3,)), arr("inverse_bind", (4, 4)))
    except _UNREADABLE as error:
        raise _unreadable("stored skeleton", error) from None


def skeleton_to_text(skeleton: Skeleton) -> str:
    return json.dumps(encode_skeleton(skeleton))


def skeleton_from_text(text: str) -> Skeleton:
    try:
        data = json.loads(text)
    except (ValueError, TypeError) as error:
        raise _unreadable("stored skeleton", error) from None
    return decode_skeleton(data)


# ----------------------------------------------------------------------------------------------- takes

def encode_take(edit: EditTake, *, with_delta: bool = True) -> bytes:
    """Bytes of one take: its original (dense) and, with ``with_delta``, its delta (see :func:`encode_delta`)."""
    arrays = {"times": edit.times, "animated": edit.animated, "interpolation": edit.interpolation}
    for name in _FIELDS:
        arrays["original_" + name] = getattr(edit.original, name)
        if edit.in_tangents is not None:
            arrays["in_" + name] = edit.in_tangents[name]
            arrays["out_" + name] = edit.out_tangents[name]
    meta = {"name": edit.name, "start": edit.start, "duration": edit.duration, "loop": int(edit.loop),
            "metadata": edit.metadata, "cubic": edit.in_tangents is not None}
    buffer = io.BytesIO()
    np.savez(buffer, meta=np.frombuffer(json.dumps(meta).encode("utf-8"), dtype=np.uint8), **arrays)
    body = buffer.getvalue()
    delta = encode_delta(edit) if with_delta else b""
    return len(body).to_bytes(8, "little") + body + delta


def encode_delta(edit: EditTake) -> bytes:
    """Bytes of a take's delta, sparse: only the (key, bone) entries that are not identity; and its layers."""
    d = edit.delta
    moved = (np.any(d.translations != 0.0, axis=-1) | np.any(d.rotations != IDENTITY_QUAT, axis=-1)
             | np.any(d.scales != 1.0, axis=-1))
    keys, bones = np.nonzero(moved)
    buffer = io.BytesIO()
    np.savez(buffer, shape=np.array(moved.shape, dtype=np.int64), keys=keys.astype(np.int32),
             bones=bones.astype(np.int32), translations=d.translations[keys, bones],
             rotations=d.rotations[keys, bones], scales=d.scales[keys, bones], **_layer_arrays(edit.layers))
    return buffer.getvalue()


def _layer_arrays(stack: LayerStack) -> dict:
    """The layers as npz arrays: ``layers`` (JSON: names, flags, active), ``layer<i>_<field>`` per layer."""
    if not stack.layers:
        return {}
    meta = {"active": stack.active, "layers": [{"name": layer.name, "weight": layer.weight, "mute": layer.mute,
                                                "solo": layer.solo} for layer in stack.layers]}
    arrays = {"layers": np.frombuffer(json.dumps(meta).encode("utf-8"), dtype=np.uint8)}
    for i, layer in enumerate(stack.layers):
        arrays[f"layer{i}_times"] = layer.times
        arrays[f"layer{i}_range"] = np.array([layer.range_start, layer.range_end, layer.falloff])
        arrays[f"layer{i}_animated"] = layer.animated
        for name in _FIELDS:
            arrays[f"layer{i}_{name}"] = getattr(layer.values, name)
    return arrays


def decode_layers(data: bytes, bones: int) -> LayerStack:
    """The layers stored with a delta by :func:`encode_delta` (none in deltas written before layers existed)."""
    if not data:
        return LayerStack()
    try:
        with np.load(io.BytesIO(bytes(data)), allow_pickle=False) as npz:
            if "layers" not in npz.files:
                return LayerStack()
            meta = json.loads(npz["layers"].tobytes().decode("utf-8"))
            layers = []
            for i, info in enumerate(meta["layers"]):
                name = info["name"]
                if not isinstance(name, str) or not name:
                    raise DragonflyEditError(f"stored layer {i} has no name")
                times = npz[f"layer{i}_times"].astype(np.float64)
                start, end, falloff = (float(v) for v in npz[f"layer{i}_range"])
                animated = npz[f"layer{i}_animated"].astype(bool)
                values = LocalPose(*(npz[f"layer{i}_{field}"].astype(np.float64) for field in _FIELDS))
                n = len(times)
                if times.ndim != 1 or (n > 1 and np.any(np.diff(times) <= 0)) or not np.all(np.isfinite(times)):
                    raise DragonflyEditError(f"stored layer {name!r}: key times are not increasing finite numbers")
                if animated.shape != (bones, 3) or any(getattr(values, f).shape != (n, bones, _WIDTH[f])
                                                       for f in _FIELDS):
                    raise DragonflyEditError(f"stored layer {name!r}: arrays do not match {n} keys on {bones} bones")
                if not (end >= start and falloff >= 0 and np.isfinite(falloff)):
                    raise DragonflyEditError(f"stored layer {name!r}: range [{start}, {end}] falloff {falloff} is "
                                             "not valid")
                layers.append(Layer(name, times, values, animated, float(info["weight"]), bool(info["mute"]),
                                    bool(info["solo"]), start, end, falloff))
            active = int(meta["active"])
            if layers and not 0 <= active < len(layers):
                raise DragonflyEditError(f"stored layers: active layer {active} out of range")
    except _UNREADABLE as error:
        raise _unreadable("stored layers", error) from None
    return LayerStack(layers, active if layers else 0)


def decode_delta(data: bytes, keys: int, bones: int) -> LocalPose:
    """Inverse of :func:`encode_delta` for a take of ``keys`` key-frames on ``bones`` bones."""
    delta = identity_delta(keys, bones)
    if not data:
        return delta
    try:
        with np.load(io.BytesIO(bytes(data)), allow_pickle=False) as npz:
            if tuple(npz["shape"]) != (keys, bones):
                raise DragonflyEditError(f"stored delta has shape {tuple(npz['shape'])}, the take {(keys, bones)}")
            k, b = npz["keys"].astype(np.int64), npz["bones"].astype(np.int64)
            if k.shape != b.shape or k.ndim != 1 or np.any((k < 0) | (k >= keys) | (b < 0) | (b >= bones)):
                raise DragonflyEditError(f"stored delta indexes a key or bone outside the take {(keys, bones)}")
            for name in _FIELDS:
                values = npz[name]
                if values.shape != (len(k), _WIDTH[name]):
                    raise DragonflyEditError(f"stored delta {name} has shape {values.shape}, expected "
                                             f"{(len(k), _WIDTH[name])}")
                getattr(delta, name)[k, b] = values
    except _UNREADABLE as error:
        raise _unreadable("stored delta", error) from None
    return delta


def decode_take(data: bytes, bone_count: int, delta: bytes | None = None) -> EditTake:
    """Inverse of :func:`encode_take`; ``delta`` overrides the delta stored with it (None: use the stored one)."""
    data = bytes(data)
    name = None
    try:
        if len(data) < 8:
            raise DragonflyEditError(f"stored take is not readable: {len(data)} bytes")
        size = int.from_bytes(data[:8], "little")
        with np.load(io.BytesIO(data[8:8 + size]), allow_pickle=False) as npz:
            meta = json.loads(npz["meta"].tobytes().decode("utf-8"))
            if not isinstance(meta, dict):
                raise TypeError("its header is not a JSON object")
            name = meta["name"]
            if not isinstance(name, str):
                raise TypeError(f"take name {name!r} is not a string")
            times = npz["times"].astype(np.float64)
            original = LocalPose(*(npz["original_" + field].astype(np.float64) for field in _FIELDS))
            animated = npz["animated"].astype(bool)
            interpolation = npz["interpolation"].astype(np.int8)
            in_t = out_t = None
            if meta.get("cubic"):
                in_t = {field: npz["in_" + field].astype(np.float64) for field in _FIELDS}
                out_t = {field: npz["out_" + field].astype(np.float64) for field in _FIELDS}
            start, duration, loop = float(meta["start"]), float(meta["duration"]), LoopMode(meta["loop"])
            metadata = meta.get("metadata", {})
            if not isinstance(metadata, dict):
                raise TypeError("its metadata is not a JSON object")
        keys = len(times)
        if times.ndim != 1 or keys == 0:
            raise DragonflyEditError(f"stored take {name!r} has key times of shape {times.shape}")
        for field in _FIELDS:
            expected = (keys, bone_count, _WIDTH[field])
            arrays = [getattr(original, field)] + ([] if in_t is None else [in_t[field], out_t[field]])
            if any(array.shape != expected for array in arrays):
                raise DragonflyEditError(f"stored take {name!r}: {field} have shape "
                                         f"{getattr(original, field).shape}, the take {expected} (bones of the "
                                         f"skeleton: {bone_count})")
        if animated.shape != (bone_count, 3) or interpolation.shape != (bone_count, 3):
            raise DragonflyEditError(f"stored take {name!r}: channel masks of shape {animated.shape}, expected "
                                     f"{(bone_count, 3)}")
        if not set(np.unique(interpolation).tolist()) <= _MODES:
            raise DragonflyEditError(f"stored take {name!r}: unknown interpolation modes")
        delta_bytes = data[8 + size:] if delta is None else delta
        delta_pose = decode_delta(delta_bytes, keys, bone_count)
        layers = decode_layers(delta_bytes, bone_count)
    except _UNREADABLE as error:
        raise _unreadable("stored take" if name is None else f"stored take {name!r}", error) from None
    return EditTake(name, times, original, delta_pose, animated, interpolation, start, duration, loop, metadata,
                    in_t, out_t, layers)


def take_to_text(edit: EditTake) -> str:
    """A take's original (no delta) as the base64 string the .blend stores."""
    return _b64(encode_take(edit, with_delta=False))


def delta_to_text(edit: EditTake) -> str:
    """A take's delta as the (small) base64 string the .blend stores beside its original."""
    return _b64(encode_delta(edit))


def take_from_text(original: str, delta: str, bone_count: int) -> EditTake:
    """The take stored as the strings of :func:`take_to_text` and :func:`delta_to_text`."""
    try:
        original_bytes = base64.b64decode(original, validate=True)
        delta_bytes = base64.b64decode(delta, validate=True)
    except (ValueError, TypeError) as error:
        raise _unreadable("stored take", error) from None
    return decode_take(original_bytes, bone_count, delta=delta_bytes)
