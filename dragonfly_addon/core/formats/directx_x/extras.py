"""``DragonflyExtras``: Dragonfly's own data object for what ``.x`` cannot say.

Each take's start, duration, loop mode and metadata, the bone order and the model name, as URL-quoted JSON in an
object whose template the file declares (so D3DX accepts it and assimp skips it).
"""

from __future__ import annotations

import json
import urllib.parse

import numpy as np

from ...animation import LoopMode, Take
from ...model import AnimatedModel, Geometry
from ...skeleton import Skeleton
from .tree import Context, DataObject

EXTRAS_GUID = "8d3c4a2e-5b71-4f0e-9c6a-1e2f3d4b5a60"
EXTRAS_TEMPLATE = "DragonflyExtras"


def extras_declaration() -> str:
    """The template line that declares the object, so readers that do not know it skip it."""
    return f"template {EXTRAS_TEMPLATE} {{ <{EXTRAS_GUID}> STRING json; }}"


def extras_object(model: AnimatedModel, bone_names: list[str], take_names: list[str]) -> str:
    """The object's line for ``model``, whose bones and takes are written under ``bone_names`` and ``take_names``."""
    info = {
        "version": 1, "model": model.name, "bones": bone_names,
        "takes": [{"name": n, "start": t.start, "duration": t.duration, "loop": int(t.loop),
                   "metadata": t.metadata} for t, n in zip(model.takes, take_names)],
    }
    encoded = urllib.parse.quote(json.dumps(info, default=str, separators=(",", ":")), safe="")
    return f'{EXTRAS_TEMPLATE} {{ "{encoded}"; }}'


def apply_extras(ctx: Context, obj: DataObject, model: AnimatedModel) -> AnimatedModel:
    """Dragonfly's own object: exact take clock, loop mode and metadata, bone order and model name."""
    strings = obj.strings()
    if not strings:
        return model
    try:
        extras = json.loads(urllib.parse.unquote(strings[0][0]))
    except ValueError:
        ctx.note(obj.pos, "unreadable DragonflyExtras ignored")
        return model
    new_takes = []
    info = {t.get("name"): t for t in extras.get("takes", []) if isinstance(t, dict)}
    for take in model.takes:
        t = info.get(take.name)
        if t is None:
            new_takes.append(take)
            continue
        new_takes.append(Take(take.name, take.tracks, start=float(t.get("start", take.start)),
                              duration=float(t.get("duration", take.duration)),
                              loop=LoopMode(int(t.get("loop", take.loop))), metadata=dict(t.get("metadata", {}))))
    skeleton, geometry = model.skeleton, model.geometry
    order_names = extras.get("bones")
    if isinstance(order_names, list) and sorted(order_names) == sorted(skeleton.names) \
            and order_names != skeleton.names:
        position = {n: i for i, n in enumerate(skeleton.names)}
        order = np.array([position[n] for n in order_names])
        new_index = np.empty_like(order)
        new_index[order] = np.arange(len(order))
        old_parents = skeleton.parents[order]
        parents = np.where(old_parents < 0, -1, new_index[np.maximum(old_parents, 0)])
        if np.all(parents < np.arange(len(parents))):
            skeleton = Skeleton(order_names, parents, skeleton.rest_translations[order],
                                skeleton.rest_rotations[order], skeleton.rest_scales[order],
                                skeleton.inverse_bind[order])
            if geometry is not None:
                g = geometry
                geometry = Geometry(g.positions, g.indices, g.normals, g.uv0, g.uv1, new_index[g.joints], g.weights,
                                    None if g.extra_joints is None else new_index[g.extra_joints], g.extra_weights,
                                    g.material_indices)
    name = extras.get("model") or model.name
    return AnimatedModel(skeleton, geometry, model.materials, new_takes, name=str(name))
