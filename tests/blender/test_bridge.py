"""The Blender bridge: API, bad input, round trips (core -> scene -> core, .dfly -> Blender -> .dfly), the File menu
operators, the FBX light workaround and the Khronos glTF validator on an exported bridged model."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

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
    probe_frames,
    record_error,
    reset_blender,
    skin_to_rig,
)

from dragonfly_addon.core import (
    AnimatedModel,
    Channel,
    Geometry,
    Interpolation,
    Material,
    Skeleton,
    Take,
    Track,
    dfly,
    pose_palette,
    sample,
    skin,
    to_root,
)
from dragonfly_addon.core.errors import DragonflyError
from dragonfly_addon.io import export_file, fbx_workaround, import_file
from dragonfly_addon.io.animation import SLERP_TOLERANCE, take_to_action
from dragonfly_addon.io.armature import find_armature, pose_armature
from dragonfly_addon.io.blender_math import wxyz_to_xyzw, xyzw_to_wxyz
from dragonfly_addon.io.model import armature_to_model, model_to_scene

__all__ = ["clean_blender"]
ROOT = Path(__file__).resolve().parents[2]


def _datablock_counts():
    return {kind: len(getattr(bpy.data, kind)) for kind in ("objects", "armatures", "meshes", "materials", "actions")}


def _skinned_rig(frames=(1, 10, 24)):
    rig = build_rig(chain_bones(4))
    mesh = grid_mesh("Skin", size=(0.5, 0.5, 5.0), segments=(2, 2, 10))
    skin_to_rig(mesh, rig)
    rng = np.random.default_rng(7)
    for frame in frames:
        key_pose(rig, frame, {pb.name: {"rotation": (0.9, *rng.normal(size=3) * 0.4), "location": (0.0, 0.1, 0.0)}
                              for pb in rig.pose.bones}, interpolation="LINEAR")
    return rig, mesh


def _core_model(rest_scale=(1.0, 1.0, 1.0)):
    """A generated core model: two roots, a branch, non-uniform rest scale on one bone, three interpolations."""
    names = ["hip", "spine", "head", "arm", "tail_root"]
    parents = [-1, 0, 1, 1, -1]
    rest_t = np.array([[0, 0, 1], [0, 0, 1], [0, 0, 1], [0.5, 0, 0.5], [2, 0, 0]], dtype=float)
    angle = 0.3
    rest_q = np.tile([0.0, 0.0, 0.0, 1.0], (5, 1))
    rest_q[3] = [np.sin(angle / 2), 0, 0, np.cos(angle / 2)]
    rest_s = np.ones((5, 3))
    rest_s[2] = rest_scale
    skeleton = Skeleton(names, parents, rest_t, rest_q, rest_s)
    # a rigid bind (Blender bones are rigid), the rest pose keeps its scale through constant keys
    from dragonfly_addon.core import rest_to_root
    from dragonfly_addon.core.transforms import compose, decompose
    t, q, _ = decompose(rest_to_root(skeleton))
    skeleton = Skeleton(names, parents, rest_t, rest_q, rest_s, inverse_bind=np.linalg.inv(compose(t, q, np.ones((5, 3)))))
    times = np.array([0.0, 0.5, 1.0, 1.5])
    qs = np.array([[0, 0, 0, 1], [0.2, 0, 0, 0.98], [0, 0.3, 0, 0.95], [0, 0, 0.1, 0.99]], dtype=float)
    tracks = [
        Track("spine", rotation=Channel(times, qs, Interpolation.LINEAR)),
        Track("head", rotation=Channel(times, qs[::-1], Interpolation.STEP),
              translation=Channel(times[:2], [[0, 0, 1], [0, 0.2, 1]], Interpolation.LINEAR)),
        Track("arm", rotation=Channel(times, qs, Interpolation.CUBICSPLINE, np.zeros((4, 4)), np.full((4, 4), 0.1))),
        Track("tail_root", translation=Channel(times, [[2, 0, 0], [2, 0.5, 0], [2, 0.5, 0.5], [2, 0, 0]],
                                               Interpolation.NEAREST), scale=Channel(times[:2], [[1, 1, 1], [1.2, 0.8, 1]])),
    ]
    take = Take("walk", tracks)
    take2 = Take("idle", [Track("hip", translation=Channel([0.0, 1.0], [[0, 0, 1], [0, 0, 1.2]]))])
    from dragonfly_addon.core import rest_to_root as r2r
    heads = r2r(skeleton)[:, :3, 3]
    rng = np.random.default_rng(1)
    positions = heads[rng.integers(0, 5, 200)] + rng.normal(scale=0.3, size=(200, 3))
    joints = rng.integers(0, 5, (200, 4))
    weights = rng.uniform(0, 1, (200, 4))
    indices = np.stack([np.arange(198), np.arange(1, 199), np.arange(2, 200)], axis=1)
    normals = rng.normal(size=(200, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    geometry = Geometry(positions, indices, normals=normals, uv0=rng.uniform(size=(200, 2)), joints=joints,
                        weights=weights, material_indices=(np.arange(200) >= 100).astype(int))
    materials = [Material("red", diffuse=(1, 0, 0, 1)), Material("blue", diffuse=(0, 0, 1, 1))]
    return AnimatedModel(skeleton, geometry, materials, [take, take2], name="generated")


def _pose_error(model_a, take_a, model_b, take_b, times) -> float:
    a = to_root(sample(take_a, model_a.skeleton, times), model_a.skeleton)
    b = to_root(sample(take_b, model_b.skeleton, times), model_b.skeleton)
    perm = [model_b.skeleton.index(n) for n in model_a.skeleton.names]
    return float(np.abs(a - b[:, perm]).max())


# --- small pieces ----------------------------------------------------------------------------------------------

def test_wxyz_round_trip():
    q = np.random.default_rng(0).normal(size=(5, 4))
    assert np.array_equal(xyzw_to_wxyz(wxyz_to_xyzw(q)), q)
    assert np.array_equal(wxyz_to_xyzw([1.0, 2.0, 3.0, 4.0]), [2.0, 3.0, 4.0, 1.0])


def test_find_armature(clean_blender):
    context = clean_blender
    with pytest.raises(DragonflyError, match="no active object"):
        find_armature(context)
    rig, mesh = _skinned_rig()
    context.view_layer.objects.active = mesh
    assert find_armature(context) == rig
    context.view_layer.objects.active = rig
    assert find_armature(context) == rig
    lonely = grid_mesh("Lonely")
    context.view_layer.objects.active = lonely
    with pytest.raises(DragonflyError, match="'Lonely' is not deformed"):
        find_armature(context)
    empty = bpy.data.objects.new("Empty", None)
    context.scene.collection.objects.link(empty)
    context.view_layer.objects.active = empty
    with pytest.raises(DragonflyError, match="'Empty' is a empty"):
        find_armature(context)
    with pytest.raises(DragonflyError, match="expected an armature"):
        armature_to_model(lonely)


# --- bad input -------------------------------------------------------------------------------------------------

def test_armature_without_mesh_is_skeleton_only(clean_blender):
    rig = build_rig(chain_bones(3))
    before = _datablock_counts()
    model, report = armature_to_model(rig)
    assert model.geometry is None and model.skeleton.bone_count == 3
    assert any("deforms no mesh" in w and "'Rig'" in w for w in report.warnings)
    assert _datablock_counts() == before


def test_mesh_without_weights_and_zero_weight_vertices(clean_blender):
    context = clean_blender
    rig, mesh = _skinned_rig()
    unweighted = grid_mesh("NoWeights", size=(0.3, 0.3, 1.0), segments=(1, 1, 2), origin=(3, 0, 0))
    unweighted.modifiers.new("Armature", "ARMATURE").object = rig
    zero = [0, 1, 2, 3, 4]
    for group in mesh.vertex_groups:
        group.remove(zero)
    model, report = armature_to_model(rig)
    assert any("'NoWeights' has no weights" in w and f"{len(unweighted.data.vertices)} vertices" in w
               for w in report.warnings)
    assert any(f"{len(zero)} of {len(mesh.data.vertices)} vertices have no weight" in w for w in report.warnings)
    # and those vertices stay at rest in both
    take = model.takes[0]
    context.scene.frame_set(10)
    core = skin(pose_palette(sample(take, model.skeleton, 10 / 24), model.skeleton), model.geometry)[0]
    for m, obj in enumerate(bpy.data.objects[n] for n in report.meshes):
        rows = report.vertex_object == m
        blender = evaluated_positions(context, obj, rig)[report.vertex_source[rows]]
        assert np.abs(core[rows] - blender).max() < 1e-5


def test_non_uniform_object_scale_and_shear_are_baked(clean_blender):
    context = clean_blender
    rig, mesh = _skinned_rig()
    holder = bpy.data.objects.new("Holder", None)  # shear comes from a rotated child of a non-uniform parent
    context.scene.collection.objects.link(holder)
    holder.scale = (1.5, 0.6, 1.1)
    mesh.parent = holder
    mesh.rotation_euler = (0.4, 0.3, 0.2)
    context.view_layer.update()
    model, report = armature_to_model(rig)
    assert any("'Skin'" in w and "shear" in w for w in report.warnings)
    context.scene.frame_set(17)
    core = skin(pose_palette(sample(model.takes[0], model.skeleton, 17 / 24), model.skeleton), model.geometry)[0]
    blender = evaluated_positions(context, mesh, rig)[report.vertex_source]
    assert np.abs(core - blender).max() < 1e-5


def test_more_than_four_influences_kept(clean_blender):
    rig = build_rig(chain_bones(6))
    mesh = grid_mesh("Skin", size=(0.5, 0.5, 6.0), segments=(2, 2, 8))
    skin_to_rig(mesh, rig, max_influences=6, falloff=0.2)
    model, report = armature_to_model(rig)
    assert any("more than 4 influences" in w for w in report.warnings)
    assert model.geometry.extra_joints is not None and model.geometry.extra_joints.shape[1] == 4


def test_conversion_leaves_blend_unchanged(clean_blender):
    rig, _ = _skinned_rig()
    rig.pose.bones["b1"].constraints.new("COPY_ROTATION").target = rig  # forces an evaluated bake
    context = clean_blender
    context.scene.frame_set(5)
    before = (_datablock_counts(), context.scene.frame_current, rig.animation_data.action.name)
    model, report = armature_to_model(rig)
    assert any("constraint" in w for w in report.warnings) and model.takes[0].metadata["baked"]
    assert (_datablock_counts(), context.scene.frame_current, rig.animation_data.action.name) == before


def test_failed_model_to_scene_removes_everything(clean_blender, monkeypatch):
    before = _datablock_counts()

    def broken(*args, **kwargs):
        raise DragonflyError("boom")

    from dragonfly_addon.io import model as bridge_model

    monkeypatch.setattr(bridge_model, "take_to_action", broken)  # model_to_scene writes each take with it
    with pytest.raises(DragonflyError, match="boom"):
        model_to_scene(clean_blender, _core_model())
    assert _datablock_counts() == before


def test_export_refuses_unknown_extensions_and_non_armatures(clean_blender, tmp_path):
    armature = model_to_scene(clean_blender, _core_model())
    with pytest.raises(DragonflyError, match=r"cannot export \.xyz \(known: .*\.dfly"):
        export_file(clean_blender, armature, tmp_path / "model.xyz")
    with pytest.raises(DragonflyError, match="cannot export files without an extension"):
        export_file(clean_blender, armature, tmp_path / "model")
    with pytest.raises(DragonflyError, match="needs an armature object, got nothing"):
        export_file(clean_blender, None, tmp_path / "model.dfly")
    assert not any(tmp_path.iterdir())


def test_import_refuses_unknown_and_corrupt_files(clean_blender, tmp_path):
    with pytest.raises(DragonflyError, match="cannot import .xyz"):
        import_file(clean_blender, tmp_path / "model.xyz")
    with pytest.raises(DragonflyError, match="no such file"):
        import_file(clean_blender, tmp_path / "missing.dfly")
    bad = tmp_path / "bad.dfly"
    bad.write_bytes(b"not a dragonfly file at all" * 10)
    before = _datablock_counts()
    with pytest.raises(DragonflyError):
        import_file(clean_blender, bad)
    assert _datablock_counts() == before


# --- core -> scene ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("rest_scale", [(1.0, 1.0, 1.0), (1.5, 0.7, 1.2)], ids=["uniform", "nonuniform_rest_scale"])
def test_core_to_scene_plays_like_the_core(clean_blender, rest_scale):
    context = clean_blender
    model = _core_model(rest_scale)
    # parity between keys needs Blender's lerp of quaternion keys within 1e-7 rad of the core's slerp (the default,
    # SLERP_TOLERANCE, is 1e-4 rad: test_default_slerp_tolerance_bounds_playback)
    armature = model_to_scene(context, model, slerp_tolerance=1e-7)
    anim = armature.animation_data
    assert anim.action.name == "walk" and anim.action_slot is not None
    assert bpy.data.actions["idle"].use_fake_user
    mesh = next(o for o in bpy.data.objects if o.type == "MESH")
    assert [g.name for g in mesh.vertex_groups] and mesh.modifiers[0].object == armature
    diagonal = np.linalg.norm(np.ptp(model.geometry.positions, axis=0))
    worst = 0.0
    take = model.takes[0]
    for frame in (0, 5, 6.5, 12, 17.25, 30, 40):
        whole = int(np.floor(frame))
        context.scene.frame_set(whole, subframe=frame - whole)
        core = skin(pose_palette(sample(take, model.skeleton, frame / 24), model.skeleton), model.geometry)[0]
        worst = max(worst, np.abs(core - evaluated_positions(context, mesh, armature)).max() / diagonal)
    record_error(f"core_to_scene:{'uniform' if rest_scale == (1.0, 1.0, 1.0) else 'nonuniform_rest_scale'}", worst)
    assert worst <= 1e-5


def test_core_scene_core_round_trip(clean_blender):
    context = clean_blender
    model = _core_model((1.5, 0.7, 1.2))
    armature = model_to_scene(context, model)
    back, report = armature_to_model(armature)
    assert [t.name for t in back.takes] == ["walk", "idle"]
    times = np.linspace(-0.2, 2.0, 45)
    for take in model.takes:
        err = _pose_error(model, take, back, back.take(take.name), times)
        assert err <= 1e-6, (take.name, err)
    # the take's own keys come back, interpolation included (NEAREST is written as CONSTANT keys at the midpoints)
    for bone, kind in (("spine", "rotation"), ("head", "rotation"), ("head", "translation"), ("arm", "rotation"),
                       ("tail_root", "translation"), ("tail_root", "scale")):
        original = getattr(model.takes[0].track(bone), kind)
        read = getattr(back.takes[0].track(bone), kind)
        assert read.interpolation == original.interpolation, (bone, kind)
        assert np.allclose(read.times, original.times, rtol=0, atol=1e-6), (bone, kind)
    # vertices shared by triangles of both materials are split (Blender's materials are per face)
    assert model.geometry.vertex_count <= back.geometry.vertex_count <= model.geometry.vertex_count + 4
    source = report.vertex_source
    assert np.allclose(back.geometry.positions, model.geometry.positions[source], atol=1e-6)
    def dense(g):
        out = np.zeros((g.vertex_count, 5))
        np.add.at(out, (np.arange(g.vertex_count)[:, None].repeat(4, 1), g.joints), g.normalized_weights())
        return out

    assert np.allclose(dense(back.geometry), dense(model.geometry)[source], atol=1e-6)
    assert [m.name for m in back.materials] == ["red", "blue"]
    assert np.mean(back.geometry.material_indices == model.geometry.material_indices[source]) > 0.99


def test_pose_armature_sets_a_core_pose(clean_blender):
    context = clean_blender
    model = _core_model()
    armature = model_to_scene(context, model)
    armature.animation_data.action = None
    pose = sample(model.takes[0], model.skeleton, 0.77)
    pose_armature(armature, pose, model.skeleton)
    context.view_layer.update()
    heads = np.array([armature.pose.bones[n].head for n in model.skeleton.names])
    assert np.abs(heads - to_root(pose, model.skeleton)[:, :3, 3]).max() < 1e-5


def test_take_to_action_overwrites_and_is_bulk(clean_blender):
    context = clean_blender
    model = _core_model()
    armature = model_to_scene(context, model)
    action = armature.animation_data.action
    new = Take("walk", [Track("spine", rotation=Channel([0.0, 2.0], [[0, 0, 0, 1], [0, 0, 0.2, 0.98]]))])
    take_to_action(armature, new, model.skeleton, 24.0, action=action)
    back, _ = armature_to_model(armature, actions=[action], include_geometry=False)
    assert _pose_error(model, new, back, back.takes[0], np.linspace(0, 2, 9)) < 1e-6


def test_take_to_action_keeps_keys_blender_would_merge(clean_blender):
    """Keys 0.005 frames apart (merged key times of several channels, an IK bake's first frames jumping by 90 degrees):
    Blender's FCurve.update() merges keys within 0.01 frames into one (the first frame, the last value), which lost
    the take's first pose; the writer leaves such keys out instead, so the keys Blender plays are the take's."""
    context = clean_blender
    model = _core_model()
    armature = model_to_scene(context, model)
    action = armature.animation_data.action
    s = np.sqrt(0.5)
    times = np.array([0.0, 0.005, 0.009, 0.5, 1.0, 1.004]) / 24.0
    values = [[0, 0, 0, 1], [0, 0, s, s], [0, 0, s, s], [0, 0, 0.2, 0.98], [0, 0, 0, 1], [0, 0, 0.1, 0.995]]
    new = Take("jump", [Track("spine", rotation=Channel(times, np.array(values) / np.linalg.norm(values, axis=-1,
                                                                                               keepdims=True)))])
    take_to_action(armature, new, model.skeleton, 24.0, action=action)
    back, _ = armature_to_model(armature, actions=[action], include_geometry=False)
    # the first and last keys are kept, the ones within 0.0105 frames of the key before them are left out
    kept = back.takes[0].track("spine").rotation.times
    np.testing.assert_allclose(kept * 24.0, [0.0, 0.5, 1.004], atol=1e-5)
    assert _pose_error(model, new, back, back.takes[0], kept) < 1e-5  # float32 keys
    armature.animation_data.action = action
    context.scene.frame_set(0)
    context.view_layer.update()
    heads = np.array([armature.pose.bones[n].head for n in model.skeleton.names])
    expected = to_root(sample(new, model.skeleton, 0.0), model.skeleton)[:, :3, 3]
    assert np.abs(heads - expected).max() < 1e-5  # Blender plays the take's first pose at its first frame


def test_write_bone_channels_rewrites_only_the_named_bones(clean_blender):
    from dragonfly_addon.io.animation import armature_channelbag, mark_bone_channels, write_bone_channels

    context = clean_blender
    model = _core_model()
    armature = model_to_scene(context, model)
    action = armature.animation_data.action
    bag = armature_channelbag(armature, action)
    assert bag is not None and bag == armature_channelbag(armature, action, ensure=True)

    def keys(name):
        path = f'pose.bones["{name}"].'
        return {(c.data_path, c.array_index): np.array([k.co[:] for k in c.keyframe_points])
                for c in bag.fcurves if c.data_path.startswith(path)}

    others = {name: keys(name) for name in model.skeleton.names if name != "spine"}
    swing = Channel([0.0, 1.0, 2.0], [[0, 0, 0, 1], [0, 0, 0.6, 0.8], [0, 0.6, 0, 0.8]])
    edited = Take("walk", [Track("spine", rotation=swing)], start=model.takes[0].start,
                  duration=model.takes[0].duration, loop=model.takes[0].loop)
    records = write_bone_channels(bag, model.skeleton, edited, ["spine"], 24.0, armature_obj=armature)
    mark_bone_channels(action, records, ["spine"])
    for name, before in others.items():  # untouched, key for key
        after = keys(name)
        assert after.keys() == before.keys() and all(np.array_equal(after[k], before[k]) for k in before), name
    assert {path.rsplit(".", 1)[1] for path, _ in keys("spine")} == {"rotation_quaternion"}  # rest keys dropped
    back, _ = armature_to_model(armature, actions=[action], include_geometry=False)
    spine = next(t for t in back.takes[0].tracks if t.bone == "spine")
    assert spine.rotation.interpolation == Interpolation.LINEAR and len(spine.rotation.times) == 3  # the take's keys
    assert np.abs(np.abs(np.einsum("ki,ki->k", spine.rotation.values, swing.values)) - 1).max() < 1e-6


def test_reader_and_writer_share_the_slot_rule(clean_blender):
    from dragonfly_addon.io.animation import armature_action_slot

    context = clean_blender
    model = _core_model()
    armature = model_to_scene(context, model)
    action = bpy.data.actions[model.takes[1].name]  # kept with a fake user, not assigned
    slot = armature_action_slot(armature, action)
    assert slot is not None and slot.identifier == "OB" + armature.name
    # another object using that slot makes it theirs: the writer then adds a slot, and the reader finds that one
    other = bpy.data.objects.new("Other", None)
    context.scene.collection.objects.link(other)
    other.animation_data_create().action = action
    other.animation_data.action_slot = slot
    assert armature_action_slot(armature, action) is None
    take_to_action(armature, model.takes[1], model.skeleton, 24.0, action=action)
    written = armature_action_slot(armature, action)
    assert written is not None and written != slot
    back, _ = armature_to_model(armature, actions=[action], include_geometry=False)
    assert _pose_error(model, model.takes[1], back, back.takes[0], np.linspace(0, 1, 5)) < 1e-6


# --- .dfly round trip, files and operators ---------------------------------------------------------------------

def _asset(path):
    full = ASSETS / path
    if not full.exists():
        pytest.skip(f"shared asset {path} not found under {ASSETS}")
    return full


def test_dfly_blender_dfly_is_stable(clean_blender, tmp_path):
    context = clean_blender
    armature = import_file(context, _asset("gltf/CesiumMan/CesiumMan.glb"))
    first = tmp_path / "first.dfly"
    export_file(context, armature, first)
    model1 = dfly.load(first)
    context = reset_blender()
    armature = import_file(context, first)
    second = tmp_path / "second.dfly"
    export_file(context, armature, second)
    model2 = dfly.load(second)
    context = reset_blender()
    export_file(context, import_file(context, second), tmp_path / "third.dfly")
    model3 = dfly.load(tmp_path / "third.dfly")
    times = np.linspace(0, model1.takes[0].end + 0.5, 40)
    assert _pose_error(model1, model1.takes[0], model2, model2.takes[0], times) < 1e-6
    assert _pose_error(model2, model2.takes[0], model3, model3.takes[0], times) < 1e-6
    assert np.allclose(model1.geometry.positions, model2.geometry.positions, atol=1e-6)
    assert np.array_equal(model2.geometry.indices, model3.geometry.indices)
    assert np.allclose(model2.geometry.positions, model3.geometry.positions, atol=1e-6)


def test_operators_import_export_headless(clean_blender, tmp_path):
    from dragonfly_addon.operators import files as operators

    operators.register()
    try:
        import_menu = bpy.types.TOPBAR_MT_file_import._dyn_ui_initialize()
        assert operators.menu_import_dfly in import_menu
        rig, _ = _skinned_rig()
        clean_blender.view_layer.objects.active = rig
        path = tmp_path / "rig.dfly"
        assert bpy.ops.dragonfly.export_dfly(filepath=str(path)) == {"FINISHED"}
        saved = dfly.load(path)
        assert saved.skeleton.bone_count == 4 and saved.geometry.vertex_count > 0
        reset_blender()
        assert bpy.ops.dragonfly.import_dfly(filepath=str(path)) == {"FINISHED"}
        assert any(o.type == "ARMATURE" for o in bpy.data.objects)
        with pytest.raises(RuntimeError, match="no such file"):
            bpy.ops.dragonfly.import_dfly(filepath=str(tmp_path / "missing.dfly"))
    finally:
        operators.unregister()


def test_fbx_with_a_light_imports(clean_blender, tmp_path):
    context = clean_blender
    _skinned_rig()
    light = bpy.data.objects.new("Lamp", bpy.data.lights.new("Lamp", "POINT"))
    context.scene.collection.objects.link(light)
    path = tmp_path / "with_light.fbx"
    assert bpy.ops.export_scene.fbx(filepath=str(path), add_leaf_bones=False) == {"FINISHED"}
    context = reset_blender()
    if fbx_workaround.needs_workaround():  # the bug is still there: Blender's importer alone fails
        with pytest.raises(RuntimeError, match="cast_shadow"):
            bpy.ops.import_scene.fbx(filepath=str(path))
        context = reset_blender()
    armature = import_file(context, path)
    assert armature.type == "ARMATURE" and "Lamp" in bpy.data.lights
    assert not fbx_workaround.needs_workaround() or "cast_shadow" not in type(
        bpy.data.lights["Lamp"].cycles).bl_rna.properties  # patch removed again
    model, _ = armature_to_model(armature)
    assert model.geometry is not None and model.takes


def _validator():
    candidate = os.environ.get("DRAGONFLY_GLTF_VALIDATOR") or shutil.which("gltf_validator")
    local = ROOT / ".tools" / "bin" / "gltf_validator"
    if not candidate and local.exists():
        candidate = str(local)
    return candidate


@pytest.mark.parametrize("source", ["generated", "gltf/CesiumMan/CesiumMan.glb"])
def test_exported_gltf_passes_khronos_validator(clean_blender, tmp_path, source):
    validator = _validator()
    if not validator:
        pytest.skip("Khronos glTF-Validator not installed (make tools: npm install --prefix .tools gltf-validator)")
    context = clean_blender
    if source == "generated":
        model = _core_model()
    else:
        model, _ = armature_to_model(import_file(context, _asset(source)))
        context = reset_blender()
    armature = model_to_scene(context, model)
    out = tmp_path / "bridged.glb"
    export_file(context, armature, out)
    result = subprocess.run([validator, str(out)], capture_output=True, text=True, timeout=120, check=False)
    report = json.loads(result.stdout)
    assert report["issues"]["numErrors"] == 0, report["issues"]["messages"][:5]
    assert result.returncode == 0


def test_probe_frames_cover_between_and_past_keys():
    take = Take("t", [Track("a", translation=Channel([0.0, 1.0], [[0, 0, 0], [1, 0, 0]]))])
    frames = probe_frames(take, 24.0)
    assert frames[0] == 0.0 and frames[-1] > 24.0 and any(f != int(f) for f in frames)


@pytest.mark.parametrize("extension", [".glb", ".gltf", ".fbx", ".bvh"])
def test_export_then_import_through_blender_formats(clean_blender, tmp_path, extension):
    context = clean_blender
    model = _core_model()
    armature = model_to_scene(context, model)
    path = tmp_path / f"out{extension}"
    export_file(context, armature, path)
    assert path.stat().st_size > 0
    context = reset_blender()
    back = import_file(context, path)
    assert back.type == "ARMATURE" and len(back.data.bones) >= model.skeleton.bone_count - 1
    converted, _ = armature_to_model(back, context=context)
    assert converted.takes


def test_armature_without_bones_is_refused(clean_blender):
    data = bpy.data.armatures.new("Bare")
    obj = bpy.data.objects.new("Bare", data)
    clean_blender.scene.collection.objects.link(obj)
    with pytest.raises(DragonflyError, match="armature 'Bare' has no bones"):
        armature_to_model(obj)


def test_skeleton_only_round_trip(clean_blender):
    context = clean_blender
    armature = import_file(context, _asset("bvh/131_01.bvh"))
    model, _ = armature_to_model(armature, reduce_baked=False)
    context = reset_blender()
    rebuilt = model_to_scene(context, model)
    assert not [o for o in bpy.data.objects if o.type == "MESH"]
    back, _ = armature_to_model(rebuilt, reduce_baked=False)
    times = np.linspace(model.takes[0].start, model.takes[0].end, 97)
    # Blender keeps F-curves in float32: compare relative to the skeleton's size (about 26 units here)
    assert _pose_error(model, model.takes[0], back, back.takes[0], times) / model.skeleton.height() < 1e-6


def test_actions_of_another_armature_are_not_taken(clean_blender):
    first, _ = _skinned_rig()
    second = build_rig(chain_bones(4), name="Other")
    key_pose(second, 1, {"b0": {"location": (1.0, 0.0, 0.0)}})
    model, _ = armature_to_model(first)
    assert [t.name for t in model.takes] == [first.animation_data.action.name]
    unused = bpy.data.actions.new("Spare")  # an action nobody uses, animating these bone names, is offered
    slot = unused.slots.new(id_type="OBJECT", name="Spare")
    bag = unused.layers.new("Layer").strips.new(type="KEYFRAME").channelbag(slot, ensure=True)
    curve = bag.fcurves.new('pose.bones["b1"].location', index=0)
    curve.keyframe_points.insert(1, 0.5)
    model, _ = armature_to_model(first)
    assert "Spare" in [t.name for t in model.takes]


# --- what a .dfly shows in Blender: its own keys, its loop mode and framing ------------------------------------

def _wide_swing_model(loop=None, start=0.0, duration=None, metadata=None):
    """``_core_model`` with a take whose LINEAR rotation segments are 80 degrees (Blender's lerp is far off slerp)."""
    from dragonfly_addon.core import LoopMode
    from dragonfly_addon.core.transforms import quat_multiply

    model = _core_model()
    times = np.linspace(0.0, 2.0, 9)
    angle = 1.4 * np.sin(np.pi * times)  # up to 80 degrees between keys
    swing = np.stack([np.sin(angle / 2), np.zeros_like(angle), np.zeros_like(angle), np.cos(angle / 2)], axis=1)
    spine = model.skeleton.index("spine")
    rotation = quat_multiply(model.skeleton.rest_rotations[spine], swing)
    take = Take("swing", [Track("spine", rotation=Channel(times, rotation, Interpolation.LINEAR)),
                          Track("arm", rotation=Channel(times, rotation[::-1], Interpolation.NEAREST))],
                start=start, duration=duration, loop=loop if loop is not None else LoopMode.CLAMP,
                metadata=metadata or {})
    return AnimatedModel(model.skeleton, model.geometry, model.materials, [take], name="swing")


def _key_points(action):
    bag = action.layers[0].strips[0].channelbag(action.slots[0])
    return sum(len(c.keyframe_points) for c in bag.fcurves)


def test_default_slerp_tolerance_bounds_playback(clean_blender):
    """At the default tolerance (1e-4 rad) Blender shows the take's own keys (slerp as BEZIER arcs), and plays
    within the bound; 1e-7 rad adds keys only on the widest segments."""
    context = clean_blender
    model = _wide_swing_model()
    counts = {}
    for tolerance in (None, SLERP_TOLERANCE, 1e-7):
        context = reset_blender()
        armature = model_to_scene(context, model, slerp_tolerance=tolerance)
        counts[tolerance] = _key_points(armature.animation_data.action)
    assert counts[None] == counts[SLERP_TOLERANCE] < counts[1e-7] < 2 * counts[None]
    take = model.takes[0]
    worst = 0.0
    for frame in (3.0, 4.5, 9.0, 16.5, 25.0, 31.0, 44.0):  # keys every 6 frames: mostly between keys
        whole = int(np.floor(frame))
        context.scene.frame_set(whole, subframe=frame - whole)
        pose = to_root(sample(take, model.skeleton, frame / 24), model.skeleton)
        for bone, name in enumerate(model.skeleton.names):
            matrix = np.array(armature.pose.bones[name].matrix)
            rotation = matrix[:3, :3] / np.linalg.norm(matrix[:3, :3], axis=0)
            core = pose[bone, :3, :3] / np.linalg.norm(pose[bone, :3, :3], axis=0)
            # ||R1 - R2||_F = 2 sqrt(2) sin(angle / 2): well conditioned at small angles (arccos of the trace is not)
            worst = max(worst, float(2 * np.arcsin(min(1.0, np.linalg.norm(rotation - core) / (2 * np.sqrt(2))))))
    assert worst <= SLERP_TOLERANCE + 2e-6, worst  # one animated bone per chain; float32 keys


@pytest.mark.parametrize("tolerance", [SLERP_TOLERANCE, 1e-7], ids=["default", "densified"])
def test_round_trip_returns_the_takes_own_keys(clean_blender, tolerance):
    """core -> scene -> core gives the take's keys back: same times, LINEAR stays LINEAR, NEAREST stays NEAREST."""
    context = clean_blender
    model = _wide_swing_model()
    armature = model_to_scene(context, model, slerp_tolerance=tolerance)
    action = armature.animation_data.action
    curve = action.layers[0].strips[0].channelbag(action.slots[0]).fcurves.find(
        'pose.bones["spine"].rotation_quaternion', index=1)
    assert (len(curve.keyframe_points) == 9) == (tolerance == SLERP_TOLERANCE)
    assert curve.keyframe_points[0].interpolation == "BEZIER"
    back, _ = armature_to_model(armature, include_geometry=False)
    take, got = model.takes[0], back.takes[0]
    for bone in ("spine", "arm"):
        original, read = take.track(bone).rotation, got.track(bone).rotation
        assert read.interpolation == original.interpolation
        assert np.allclose(read.times, original.times, rtol=0, atol=1e-12)
        assert np.abs(np.abs(np.einsum("ki,ki->k", read.values, original.values)) - 1).max() < 1e-6
    # identical keys: the same poses everywhere, not only at the keys
    assert _pose_error(model, take, back, got, np.linspace(-0.2, 2.3, 101)) <= 1e-6
    # a channel edited in Blender is read from its curves as Blender plays them (the record no longer matches):
    # a handle dragged in the graph editor, a key moved
    curve.keyframe_points[3].handle_right.y += 0.05
    curve.update()
    edited, _ = armature_to_model(armature, include_geometry=False)
    assert edited.takes[0].track("spine").rotation.interpolation == Interpolation.CUBICSPLINE
    curve.keyframe_points[3].co.y += 0.05
    curve.update()
    edited, _ = armature_to_model(armature, include_geometry=False)
    assert edited.takes[0].track("spine").rotation.interpolation == Interpolation.CUBICSPLINE


@pytest.mark.parametrize("loop", ["CLAMP", "REPEAT", "PING_PONG"])
def test_loop_mode_and_framing_survive_blender_and_a_saved_blend(clean_blender, tmp_path, loop):
    from dragonfly_addon.core import LoopMode

    context = clean_blender
    metadata = {"author": "test", "beats": [1, 2, 3], "nested": {"fps": 30}}
    model = _wide_swing_model(LoopMode[loop], start=0.25, duration=2.5, metadata=metadata)
    armature = model_to_scene(context, model)
    action = armature.animation_data.action
    assert action.use_cyclic == (loop == "REPEAT") and action["dragonfly_loop"] == loop
    path = tmp_path / "saved.blend"
    name = armature.name
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=str(path))
    back, _ = armature_to_model(bpy.data.objects[name], include_geometry=False)
    take = back.takes[0]
    assert take.loop == LoopMode[loop]
    assert take.start == 0.25 and take.duration == 2.5
    assert take.metadata == metadata
    original = model.takes[0]
    assert _pose_error(model, original, back, take, np.linspace(-1.0, 6.0, 71)) <= 1e-6  # loops past the end too


def test_blender_settings_changed_after_import_win(clean_blender):
    """A user who makes the action cyclic (or changes its frame range) in Blender gets that, not the record."""
    from dragonfly_addon.core import LoopMode

    context = clean_blender
    armature = model_to_scene(context, _wide_swing_model(LoopMode.CLAMP, start=0.25, duration=2.5))
    action = armature.animation_data.action
    action.use_cyclic = True
    action.frame_end = 48.0
    take = armature_to_model(armature, include_geometry=False)[0].takes[0]
    assert take.loop == LoopMode.REPEAT
    assert take.start == pytest.approx(0.0) and take.duration == pytest.approx(2.0)
    # a Blender-authored cyclic action (no Dragonfly record) is REPEAT too
    rig, _ = _skinned_rig()
    rig.animation_data.action.use_cyclic = True
    assert armature_to_model(rig, include_geometry=False)[0].takes[0].loop == LoopMode.REPEAT


def test_dfly_blender_dfly_keeps_keys_loop_and_framing(clean_blender, tmp_path):
    from dragonfly_addon.core import LoopMode

    context = clean_blender
    model = _wide_swing_model(LoopMode.REPEAT, start=0.0, duration=2.0, metadata={"source": "test"})
    first = tmp_path / "first.dfly"
    dfly.save(model, first)
    export_file(context, import_file(context, first), tmp_path / "second.dfly")
    again = dfly.load(tmp_path / "second.dfly")
    take, got = model.takes[0], again.takes[0]
    assert (got.name, got.loop, got.start, got.duration) == (take.name, LoopMode.REPEAT, 0.0, 2.0)
    assert got.metadata == take.metadata
    for bone in ("spine", "arm"):
        assert got.track(bone).rotation.interpolation == take.track(bone).rotation.interpolation
        assert np.allclose(got.track(bone).rotation.times, take.track(bone).rotation.times, rtol=0, atol=1e-6)
    assert _pose_error(model, take, again, got, np.linspace(-0.5, 5.0, 67)) <= 1e-6
