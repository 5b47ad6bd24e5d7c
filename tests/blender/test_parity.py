"""Parity: the core against Blender's Armature modifier (Blender is the oracle).

Every glTF/GLB, BVH and FBX file in ../shared/assets is imported with Blender's own importer, converted with the
bridge, and compared at several frames (on keys, between keys, past the last key): core ``skin()`` positions
against the evaluated mesh in armature space, or for BVH the core's to-root bone heads/tails against
``pose_bone.head/tail`` plus a generated box skinned to the rig. Generated rigs cover chains, branching trees,
several roots, non-uniform scale, Euler modes, Bezier/constant curves. Max errors go to out/parity_errors.json.
"""

from __future__ import annotations

import math
import zlib

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from blender_fixtures import (
    ASSETS,
    build_rig,
    chain_bones,
    clean_blender,
    evaluated_positions,
    grid_mesh,
    key_pose,
    parity_error,
    pose_heads_tails,
    probe_frames,
    record_error,
    set_interpolation,
    skin_to_rig,
)

from dragonfly_addon.core import sample, to_root
from dragonfly_addon.io import import_file
from dragonfly_addon.io.model import armature_to_model

__all__ = ["clean_blender"]
TOLERANCE = 1e-5  # of the bounding-box diagonal



def _assets(*patterns):
    if not ASSETS.is_dir():
        return [pytest.param(None, marks=pytest.mark.skip(reason=f"shared assets not found at {ASSETS}"))]
    found = sorted({p for pattern in patterns for p in ASSETS.rglob(pattern)})
    return [pytest.param(p, id=str(p.relative_to(ASSETS))) for p in found]


@pytest.mark.parametrize("path", _assets("*.glb", "*.gltf", "*.fbx"))
def test_asset_mesh_parity(clean_blender, path):
    context = clean_blender
    armature = import_file(context, path)  # Blender's importer (FBX through the light workaround)
    model, report = armature_to_model(armature, context=context)
    assert model.geometry is not None and model.takes, report.warnings
    worst = 0.0
    for take in model.takes:
        action = bpy.data.actions[take.name]
        armature.animation_data.action = action
        model_take, _ = armature_to_model(armature, context=context, actions=[action], include_geometry=False)
        error = parity_error(context, model, report, armature, model_take.takes[0],
                             probe_frames(take, report.fps))
        worst = max(worst, error)
    record_error(str(path.relative_to(ASSETS)), worst, vertices=model.geometry.vertex_count,
                 bones=model.skeleton.bone_count, takes=len(model.takes))
    assert worst <= TOLERANCE


def _bone_error(context, armature, model, take, frames) -> float:
    skeleton = model.skeleton
    names = skeleton.names
    lengths = np.array([armature.data.bones[n].length for n in names])
    fps = context.scene.render.fps / context.scene.render.fps_base
    worst = 0.0
    for frame in frames:
        whole = math.floor(frame)
        context.scene.frame_set(whole, subframe=frame - whole)
        matrices = to_root(sample(take, skeleton, frame / fps), skeleton)
        heads = matrices[:, :3, 3]
        tails = heads + matrices[:, :3, 1] * lengths[:, None]
        blender_heads, blender_tails = pose_heads_tails(armature, names)
        points = np.concatenate([blender_heads, blender_tails])
        diagonal = np.linalg.norm(points.max(0) - points.min(0))
        err = max(np.linalg.norm(heads - blender_heads, axis=1).max(), np.linalg.norm(tails - blender_tails, axis=1).max())
        worst = max(worst, float(err / diagonal))
    return worst


@pytest.mark.parametrize("path", _assets("*.bvh"))
def test_bvh_parity(clean_blender, path):
    context = clean_blender
    armature = import_file(context, path)
    model, report = armature_to_model(armature, context=context)
    assert model.geometry is None and any("skeleton-only" in w for w in report.warnings)
    take = model.takes[0]
    assert take.metadata.get("baked") and take.name in report.baked_takes  # Euler curves are baked
    frames = probe_frames(take, report.fps) + [101.0, 101.5, 333.25]
    bone_error = _bone_error(context, armature, model, take, frames)
    # a generated box bound to the rig
    box = grid_mesh("Box", size=(20.0, 20.0, 60.0), segments=(4, 4, 12), origin=(0.0, 0.0, -5.0))
    skin_to_rig(box, armature, falloff=0.2)
    skinned, skinned_report = armature_to_model(armature, context=context)
    mesh_error = parity_error(context, skinned, skinned_report, armature, skinned.takes[0], frames)
    record_error(str(path.relative_to(ASSETS)), max(bone_error, mesh_error), bone_error=bone_error,
                 box_error=mesh_error, bones=model.skeleton.bone_count)
    assert bone_error <= TOLERANCE
    assert mesh_error <= TOLERANCE


# --- generated rigs --------------------------------------------------------------------------------------------

def _quat(axis, angle):
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    return (math.cos(angle / 2), *(axis * math.sin(angle / 2)))


def _animate(rig, frames, rng, *, location=True, scale=False, angle=1.2):
    for frame in frames:
        values = {}
        for pb in rig.pose.bones:
            channels = {"rotation": (tuple(rng.uniform(-angle, angle, 3)) if pb.rotation_mode not in
                                     ("QUATERNION", "AXIS_ANGLE") else
                                     (_quat(rng.normal(size=3), rng.uniform(-angle, angle))
                                      if pb.rotation_mode == "QUATERNION"
                                      else (rng.uniform(-angle, angle), *rng.normal(size=3))))}
            if location:
                channels["location"] = tuple(rng.uniform(-0.3, 0.3, 3))
            if scale:
                channels["scale"] = tuple(rng.uniform(0.6, 1.5, 3))
            values[pb.name] = channels
        key_pose(rig, frame, values, interpolation=None)


def _generated(kind):
    rng = np.random.default_rng(zlib.crc32(kind.encode()))
    interpolation = "LINEAR"
    if kind == "chain":
        rig = build_rig(chain_bones(6))
        _animate(rig, [1, 12, 30], rng)
    elif kind == "tree_euler_bezier":
        bones = [("root", None, (0, 0, 0), (0, 0, 1), 0.0)]
        for branch, direction in enumerate([(1, 0, 1), (-1, 0, 1), (0, 1, 1)]):
            bones += chain_bones(3, prefix=f"br{branch}_", origin=(0, 0, 1), step=direction, parent="root")
        modes = {name: mode for (name, *_), mode in zip(bones, ["XYZ", "ZXY", "YZX", "XZY", "ZYX", "YXZ"] * 3)}
        rig = build_rig(bones, rotation_modes=modes)
        _animate(rig, [1, 8, 20, 27], rng)
        interpolation = "BEZIER"
    elif kind == "roots_constant":
        bones = chain_bones(3, prefix="a") + chain_bones(3, prefix="b", origin=(2.0, 0.0, 0.0))
        rig = build_rig(bones)
        _animate(rig, [1, 10, 19], rng)
        interpolation = "CONSTANT"
    elif kind == "nonuniform_scale":
        from mathutils import Matrix
        rig = build_rig(chain_bones(4), matrix_world=Matrix.Diagonal((1.0, 2.0, 0.5, 1.0)))
        _animate(rig, [1, 15, 25], rng, scale=True)
    elif kind == "axis_angle_quaternion_mix":
        rig = build_rig(chain_bones(4), rotation_modes={"b1": "AXIS_ANGLE", "b3": "XYZ"})
        _animate(rig, [1, 9, 21], rng)
        interpolation = "BEZIER"
    else:
        raise AssertionError(kind)
    set_interpolation(rig.animation_data.action, interpolation)
    mesh = grid_mesh("Skin", size=(0.6, 0.6, 8.0), segments=(3, 3, 24), origin=(0.0, 0.0, 0.0))
    if kind == "nonuniform_scale":
        from mathutils import Matrix
        mesh.matrix_world = Matrix.Diagonal((1.0, 2.0, 0.5, 1.0)) @ Matrix.Diagonal((1.3, 0.7, 1.0, 1.0))
    if kind == "roots_constant":
        second = grid_mesh("Skin2", size=(0.6, 0.6, 4.0), segments=(3, 3, 12), origin=(2.0, 0.0, 0.0))
        skin_to_rig(second, rig, bone_names=["b0", "b1", "b2"])
        skin_to_rig(mesh, rig, bone_names=["a0", "a1", "a2"])
    else:
        skin_to_rig(mesh, rig)
    return rig


@pytest.mark.parametrize("kind", ["chain", "tree_euler_bezier", "roots_constant", "nonuniform_scale",
                                  "axis_angle_quaternion_mix"])
def test_generated_rig_parity(clean_blender, kind):
    context = clean_blender
    rig = _generated(kind)
    model, report = armature_to_model(rig, context=context)
    take = model.takes[0]
    frames = probe_frames(take, report.fps) + [5.5, 13.25]
    if kind == "roots_constant":  # constant curves jump at keys: probe away from the jumps
        frames = [1.0, 4.5, 9.75, 10.0, 12.5, 19.0, 22.0]
    error = parity_error(context, model, report, rig, take, frames)
    record_error(f"generated:{kind}", error, vertices=model.geometry.vertex_count, bones=model.skeleton.bone_count,
                 baked=bool(take.metadata.get("baked")))
    assert error <= TOLERANCE


def test_constant_interpolation_is_exact_step(clean_blender):
    rig = build_rig(chain_bones(2))
    _animate(rig, [1, 10], np.random.default_rng(3))
    set_interpolation(rig.animation_data.action, "CONSTANT")
    model, _ = armature_to_model(rig)
    channels = [c for t in model.takes[0].tracks for _, c in t.channels()]
    assert {c.interpolation.name for c in channels} == {"STEP"}
    assert not model.takes[0].metadata.get("baked")


def test_evaluated_positions_helper_matches_rest(clean_blender):
    rig = build_rig(chain_bones(3))
    mesh = grid_mesh("Skin", size=(0.5, 0.5, 3.0), segments=(2, 2, 6))
    skin_to_rig(mesh, rig)
    model, report = armature_to_model(rig)
    rest = evaluated_positions(clean_blender, mesh, rig)
    assert np.allclose(rest[report.vertex_source], model.geometry.positions, atol=1e-6)


def test_weight_rule_matches_blender(clean_blender):
    """Blender's Armature modifier divides by the weight sum and leaves vertices with a sum <= 1e-4 at rest;
    groups of non-deforming bones and of no bone do not count. The core does the same."""
    context = clean_blender
    rig = build_rig(chain_bones(3))
    rig.data.bones["b2"].use_deform = False
    mesh = grid_mesh("Skin", size=(0.5, 0.5, 3.0), segments=(2, 2, 6))
    count = len(mesh.data.vertices)
    groups = {name: mesh.vertex_groups.new(name=name) for name in ("b0", "b1", "b2", "not_a_bone")}
    rng = np.random.default_rng(5)
    cases = np.array_split(np.arange(count), 6)
    groups["b0"].add(cases[0].tolist(), 0.3, "REPLACE")  # sum < 1: normalised
    groups["b1"].add(cases[0].tolist(), 0.2, "REPLACE")
    groups["b0"].add(cases[1].tolist(), 0.00005, "REPLACE")  # sum 5e-5 <= 1e-4: rest
    groups["b0"].add(cases[2].tolist(), 0.0002, "REPLACE")  # sum 2e-4 > 1e-4: fully deformed by b0
    groups["b2"].add(cases[3].tolist(), 1.0, "REPLACE")  # only a non-deforming bone: rest
    groups["b1"].add(cases[4].tolist(), 0.5, "REPLACE")  # plus non-deforming and non-bone groups: ignored
    groups["b2"].add(cases[4].tolist(), 1.0, "REPLACE")
    groups["not_a_bone"].add(cases[4].tolist(), 1.0, "REPLACE")
    for v in cases[5].tolist():
        groups["b0"].add([v], float(rng.uniform(0.1, 1)), "REPLACE")
        groups["b1"].add([v], float(rng.uniform(0.1, 1)), "REPLACE")
    mesh.modifiers.new("Armature", "ARMATURE").object = rig
    for frame, angle in ((1, 0.0), (10, 1.0)):
        key_pose(rig, frame, {"b0": {"rotation": (np.cos(angle / 2), np.sin(angle / 2), 0, 0),
                                     "location": (0.2 * angle, 0, 0)},
                              "b1": {"location": (0.3 * angle, 0, 0)}})
    model, report = armature_to_model(rig, context=context)
    error = parity_error(context, model, report, rig, model.takes[0], [1, 4.5, 10, 12])
    record_error("generated:weight_rule", error)
    assert error <= TOLERANCE
    context.scene.frame_set(10)
    moved = np.linalg.norm(evaluated_positions(context, mesh, rig) - evaluated_positions_rest(mesh, rig), axis=1)
    assert np.all(moved[cases[1]] < 1e-7) and np.all(moved[cases[3]] < 1e-7)  # Blender: at rest
    assert np.all(moved[cases[2]] > 1e-3)


def evaluated_positions_rest(mesh, rig):
    co = np.empty(3 * len(mesh.data.vertices))
    mesh.data.vertices.foreach_get("co", co)
    matrix = np.linalg.inv(np.array(rig.matrix_world)) @ np.array(mesh.matrix_world)
    return co.reshape(-1, 3) @ matrix[:3, :3].T + matrix[:3, 3]


def test_preserve_volume_matches_dual_quaternion_skinning(clean_blender):
    context = clean_blender
    rig = _generated("chain")
    rig_mesh = next(o for o in bpy.data.objects if o.type == "MESH")
    rig_mesh.modifiers["Armature"].use_deform_preserve_volume = True
    model, report = armature_to_model(rig, context=context)
    assert report.skinning_method == "dual_quaternion"
    error = parity_error(context, model, report, rig, model.takes[0], [1, 6.5, 12, 20, 31],
                         method="dual_quaternion")
    record_error("generated:chain_preserve_volume", error)
    assert error <= TOLERANCE


def test_constraints_are_baked_from_the_evaluated_pose(clean_blender):
    context = clean_blender
    rig = _generated("chain")
    constraint = rig.pose.bones["b3"].constraints.new("DAMPED_TRACK")
    target = bpy.data.objects.new("Target", None)
    context.scene.collection.objects.link(target)
    target.location = (2.0, 1.0, 3.0)
    constraint.target = target
    model, report = armature_to_model(rig, context=context)
    assert model.takes[0].metadata["baked"] and any("constraint" in w for w in report.warnings)
    error = parity_error(context, model, report, rig, model.takes[0], [1, 5.5, 6, 12, 17.25, 20, 30, 33])
    record_error("generated:chain_with_constraint", error)
    assert error <= TOLERANCE


def test_connected_bones_and_local_location(clean_blender):
    context = clean_blender
    bones = chain_bones(4)
    rig = build_rig(bones)
    bpy.context.view_layer.objects.active = rig
    bpy.ops.object.mode_set(mode="EDIT")
    for name in ("b1", "b2"):
        rig.data.edit_bones[name].use_connect = True
    bpy.ops.object.mode_set(mode="OBJECT")
    mesh = grid_mesh("Skin", size=(0.5, 0.5, 5.0), segments=(2, 2, 10))
    skin_to_rig(mesh, rig)
    rng = np.random.default_rng(11)
    for frame in (1, 9, 17):
        key_pose(rig, frame, {pb.name: {"rotation": _quat(rng.normal(size=3), 0.8), "location": (0.1, 0.2, 0.0),
                                        "scale": (1.0, 1.2, 0.9)} for pb in rig.pose.bones})
    model, report = armature_to_model(rig, context=context)
    error = parity_error(context, model, report, rig, model.takes[0], [1, 4.5, 9, 13.3, 17, 20])
    record_error("generated:connected_bones", error)
    assert error <= TOLERANCE


def test_bone_parented_mesh_is_rigidly_skinned(clean_blender):
    context = clean_blender
    rig = _generated("chain")
    prop = grid_mesh("Prop", size=(0.3, 0.3, 0.5), segments=(1, 1, 2), origin=(0.5, 0.0, 2.0))
    context.scene.frame_set(7)  # parent while posed, convert at another frame
    prop.parent = rig
    prop.parent_type = "BONE"
    prop.parent_bone = "b2"
    context.scene.frame_set(12)
    model, report = armature_to_model(rig, context=context)
    assert "Prop" in report.meshes and any("rigid skinning" in w for w in report.warnings)
    error = parity_error(context, model, report, rig, model.takes[0], [1, 5.5, 7, 12, 20, 31])
    record_error("generated:bone_parented_prop", error)
    assert error <= TOLERANCE
