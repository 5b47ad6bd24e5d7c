"""Shared bpy test helpers: a clean Blender, generated rigs and skinned meshes, and Blender-as-oracle probes.

Import from tests as ``from blender_fixtures import ...``; every helper needs bpy (tests importorskip it first).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

ASSETS = Path(__file__).resolve().parents[2] / ".." / "shared" / "assets"
OUT = Path(__file__).resolve().parents[2] / "out"


@pytest.fixture
def clean_blender():
    """Factory settings with an empty scene; yields ``bpy.context``."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    yield bpy.context


def reset_blender():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return bpy.context


def link(obj, context=None):
    (context or bpy.context).scene.collection.objects.link(obj)
    return obj


def build_rig(bones, *, name="Rig", rotation_modes=None, matrix_world=None, context=None):
    """An armature from ``bones``: a list of ``(name, parent_name_or_None, head, tail, roll)``.

    ``rotation_modes`` maps bone name -> Blender rotation mode. Returns the armature object (object mode).
    """
    context = context or bpy.context
    data = bpy.data.armatures.new(name)
    obj = link(bpy.data.objects.new(name, data), context)
    if matrix_world is not None:
        obj.matrix_world = matrix_world
    context.view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    edit = {}
    for bone_name, parent, head, tail, roll in bones:
        eb = data.edit_bones.new(bone_name)
        eb.head, eb.tail, eb.roll = head, tail, roll
        if parent is not None:
            eb.parent = edit[parent]
        edit[bone_name] = eb
    bpy.ops.object.mode_set(mode="OBJECT")
    for bone_name, mode in (rotation_modes or {}).items():
        obj.pose.bones[bone_name].rotation_mode = mode
    return obj


def chain_bones(count, *, prefix="b", origin=(0.0, 0.0, 0.0), step=(0.0, 0.0, 1.0), parent=None, roll=0.1):
    out = []
    head = np.asarray(origin, dtype=float)
    for i in range(count):
        tail = head + np.asarray(step) * (1.0 + 0.1 * i)
        out.append((f"{prefix}{i}", parent if i == 0 else f"{prefix}{i - 1}", tuple(head), tuple(tail), roll * i))
        head = tail
    return out


def grid_mesh(name, *, size=(1.0, 1.0, 4.0), segments=(3, 3, 16), origin=(0.0, 0.0, 0.0), context=None):
    """A closed box mesh subdivided along z (quads), as an object linked to the scene."""
    import bmesh

    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=1.0)
    bmesh.ops.subdivide_edges(bm, edges=bm.edges[:], cuts=max(segments) - 1, use_grid_fill=True)
    for v in bm.verts:
        v.co.x = v.co.x * size[0] + origin[0]
        v.co.y = v.co.y * size[1] + origin[1]
        v.co.z = (v.co.z + 0.5) * size[2] + origin[2]
    mesh = bpy.data.meshes.new(name)
    bm.to_mesh(mesh)
    bm.free()
    return link(bpy.data.objects.new(name, mesh), context)


def skin_to_rig(mesh_obj, rig, *, falloff=1.5, max_influences=4, seed=0, bone_names=None):
    """Weight every vertex to its nearest bones (smooth falloff), add an Armature modifier and parent to ``rig``."""
    bones = [rig.data.bones[n] for n in (bone_names or [b.name for b in rig.data.bones])]
    world = np.array(mesh_obj.matrix_world)
    to_rig = np.linalg.inv(np.array(rig.matrix_world)) @ world
    co = np.empty(3 * len(mesh_obj.data.vertices))
    mesh_obj.data.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3) @ to_rig[:3, :3].T + to_rig[:3, 3]
    heads = np.array([b.head_local for b in bones])
    tails = np.array([b.tail_local for b in bones])
    seg = tails - heads
    t = np.clip(np.einsum("vbi,bi->vb", co[:, None] - heads, seg) / np.einsum("bi,bi->b", seg, seg), 0, 1)
    dist = np.linalg.norm(co[:, None] - (heads + t[..., None] * seg), axis=-1)
    weight = np.exp(-falloff * dist)
    rng = np.random.default_rng(seed)
    weight *= rng.uniform(0.5, 1.0, weight.shape)
    keep = np.argsort(-weight, axis=1)[:, :max_influences]
    for j, bone in enumerate(bones):
        group = mesh_obj.vertex_groups.new(name=bone.name)
        rows = np.flatnonzero((keep == j).any(axis=1))
        for v in rows.tolist():
            group.add([v], float(weight[v, j]), "REPLACE")
    modifier = mesh_obj.modifiers.new("Armature", "ARMATURE")
    modifier.object = rig
    return modifier


def key_pose(rig, frame, values, interpolation="LINEAR"):
    """Insert keys at ``frame``: ``values`` maps bone name -> dict(location=..., rotation=..., scale=...)."""
    for bone_name, channels in values.items():
        pb = rig.pose.bones[bone_name]
        for prop, value in channels.items():
            if prop == "rotation":
                if pb.rotation_mode == "QUATERNION":
                    pb.rotation_quaternion = value
                    prop = "rotation_quaternion"
                elif pb.rotation_mode == "AXIS_ANGLE":
                    pb.rotation_axis_angle = value
                    prop = "rotation_axis_angle"
                else:
                    pb.rotation_euler = value
                    prop = "rotation_euler"
            else:
                setattr(pb, prop, value)
            pb.keyframe_insert(prop, frame=frame)
    if interpolation is not None:
        set_interpolation(rig.animation_data.action, interpolation)


def set_interpolation(action, interpolation):
    for layer in action.layers:
        for strip in layer.strips:
            for bag in strip.channelbags:
                for curve in bag.fcurves:
                    for point in curve.keyframe_points:
                        point.interpolation = interpolation


def evaluated_positions(context, mesh_obj, armature_obj) -> np.ndarray:
    """Blender's deformed vertices of ``mesh_obj`` (depsgraph) in ``armature_obj``'s object space."""
    depsgraph = context.evaluated_depsgraph_get()
    evaluated = mesh_obj.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    try:
        co = np.empty(3 * len(mesh.vertices), dtype=np.float32)
        mesh.vertices.foreach_get("co", co)
    finally:
        evaluated.to_mesh_clear()
    matrix = np.linalg.inv(np.array(armature_obj.matrix_world)) @ np.array(mesh_obj.matrix_world)
    return co.reshape(-1, 3).astype(np.float64) @ matrix[:3, :3].T + matrix[:3, 3]


def pose_heads_tails(armature_obj, names) -> tuple[np.ndarray, np.ndarray]:
    heads = np.array([armature_obj.pose.bones[n].head for n in names])
    tails = np.array([armature_obj.pose.bones[n].tail for n in names])
    return heads, tails


def core_positions(model, take, time, method="linear"):
    """Core-skinned positions of ``model`` playing ``take`` at ``time`` seconds."""
    from dragonfly_addon.core import pose_palette, sample, skin

    pose = sample(take, model.skeleton, time)
    palette = pose_palette(pose, model.skeleton)
    return skin(palette, model.geometry, method=method)[0]


def parity_error(context, model, report, armature_obj, take, frames, method="linear") -> float:
    """Max distance between core skin() and Blender's evaluated meshes over ``frames``, relative to bbox diagonal."""
    scene = context.scene
    meshes = [bpy.data.objects[name] for name in report.meshes]
    positions = model.geometry.positions
    diagonal = float(np.linalg.norm(positions.max(0) - positions.min(0)))
    fps = scene.render.fps / scene.render.fps_base
    worst = 0.0
    for frame in frames:
        whole = math.floor(frame)
        scene.frame_set(whole, subframe=frame - whole)
        core = core_positions(model, take, frame / fps, method)
        for m, obj in enumerate(meshes):
            blender = evaluated_positions(context, obj, armature_obj)
            rows = report.vertex_object == m
            err = np.linalg.norm(core[rows] - blender[report.vertex_source[rows]], axis=1).max()
            worst = max(worst, float(err))
    return worst / diagonal


def probe_frames(take, fps, extra=2.5):
    """Frames to probe: keys, halfway between, a third of the way, and past the end."""
    first = take.start * fps
    last = take.end * fps
    span = max(last - first, 1.0)
    frames = [first, first + span * 0.137, first + span * 0.5, first + span * 0.5 + 0.5, first + span * 0.77 + 0.33,
              last, last + extra]
    return sorted({round(f, 6) for f in frames})


def record_error(name: str, value: float, **extra) -> None:
    """Print a parity figure (visible with -s) and merge it into out/parity_errors.json."""
    print(f"\nPARITY {name}: max error {value:.3e} of the bbox diagonal {extra or ''}")
    OUT.mkdir(exist_ok=True)
    path = OUT / "parity_errors.json"
    data = json.loads(path.read_text()) if path.exists() else {}
    data[name] = {"max_relative_error": value, **extra}
    path.write_text(json.dumps(data, indent=2, sort_keys=True))
