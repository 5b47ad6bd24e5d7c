"""Retargeting in Blender: CMU BVH clips (read through Dragonfly's importers) onto the rigged glTF characters, the
mapping saved on the armature, root motion and IK bake as new actions; the source is never changed."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import ASSETS

bpy = pytest.importorskip("bpy")

from dragonfly_addon.core import sample, to_root
from dragonfly_addon.core.offline.bone_map import skeleton_axes
from dragonfly_addon.core.offline.retarget import foot_sliding, key_times
from dragonfly_addon.io.model import armature_to_model

CHARACTERS = ("gltf/CesiumMan/CesiumMan.glb", "gltf/RiggedFigure/RiggedFigure.glb")


def asset(relative: str):
    path = ASSETS / relative
    if not path.exists():
        pytest.skip(f"{path} is absent")
    return path


@pytest.fixture
def addon():
    import dragonfly_addon

    bpy.ops.wm.read_factory_settings(use_empty=True)
    dragonfly_addon.register()
    try:
        yield bpy.context
    finally:
        dragonfly_addon.unregister()


def character(context, relative: str):
    from dragonfly_addon.io.files import import_file

    rig = import_file(context, str(asset(relative)))
    context.view_layer.objects.active = rig
    return rig


def model_of(rig, action):
    model, _ = armature_to_model(rig, actions=[action], include_geometry=False)
    return model


@pytest.mark.parametrize("relative", CHARACTERS)
def test_cmu_clip_onto_gltf_character(addon, relative):
    bvh = asset("bvh/01_01.bvh")
    rig = character(addon, relative)
    before = rig.animation_data.action if rig.animation_data else None
    before_curves = len(before.fcurves) if before is not None and hasattr(before, "fcurves") else None
    settings = rig.dragonfly_retarget
    settings.source_file = str(bvh)
    settings.foot_ik = False
    assert bpy.ops.dragonfly.retarget_map() == {"FINISHED"}
    mapped = {p.target: p.source for p in settings.pairs if p.source}
    roles = {p.role for p in settings.pairs if p.source}
    assert {"hips", "left_foot", "right_foot", "left_hand", "right_hand", "head"} <= roles, roles
    assert len(mapped) >= 15
    assert bpy.ops.dragonfly.retarget_take() == {"FINISHED"}
    plain = rig.animation_data.action
    assert plain is not before and plain.name.startswith("01_01")
    settings.foot_ik = True
    assert bpy.ops.dragonfly.retarget_take() == {"FINISHED"}
    planted = rig.animation_data.action
    if before is not None and before_curves is not None:
        assert len(before.fcurves) == before_curves  # the character's own take is untouched
    # read back what Blender now plays: finite, unit rotations, feet above the floor
    # the source as the operator read it: Blender's BVH importer (one BVH frame per scene frame), Z-up
    from dragonfly_addon.io.files import import_file
    active = addon.view_layer.objects.active
    source_model = model_of((source_rig := import_file(addon, str(bvh))), source_rig.animation_data.action)
    addon.view_layer.objects.active = active
    results = {}
    for action in (plain, planted):
        model = model_of(rig, action)
        take = model.takes[0]
        times = key_times(take)[::12]
        pose = sample(take, model.skeleton, times)
        assert np.isfinite(pose.rotations).all() and np.isfinite(pose.translations).all()
        np.testing.assert_allclose(np.linalg.norm(pose.rotations, axis=-1), 1.0, atol=1e-6)
        heads = to_root(pose, model.skeleton)[..., :3, 3]
        up = skeleton_axes(model.skeleton)[0]  # the armature's up (a glTF armature space may be Y-up)
        rest = model.skeleton.rest_to_root()[:, :3, 3] @ up
        floor, height = rest.min(), np.ptp(rest)
        assert (heads @ up).min() > floor - 0.1 * height  # nobody sinks through the floor
        results[action.name] = (model, take)
    # foot sliding figure: the glTF feet vs the BVH feet
    feet = {t: s for t, s in mapped.items() if s in ("LeftFoot", "RightFoot")}
    source_rig_take = source_model.takes[0]
    figures = {}
    for name, (model, take) in results.items():
        figures[name] = foot_sliding(source_rig_take, source_model.skeleton, take, model.skeleton, feet,
                                     contact_speed=0.02)
    print(f"\n{relative}: foot sliding (units/s while the BVH foot is planted): {figures}")
    without, with_ik = figures[plain.name], figures[planted.name]
    own = foot_sliding(source_rig_take, source_model.skeleton, source_rig_take, source_model.skeleton,
                       {s: s for s in feet.values()}, contact_speed=0.02)
    print(f"source's own slide {own}")
    assert sum(with_ik.values()) <= sum(without.values())


def test_extract_root_motion_and_ik_bake_make_new_actions(addon):
    rig = character(addon, "gltf/RiggedFigure/RiggedFigure.glb")
    rig.dragonfly_retarget.source_file = str(asset("bvh/01_01.bvh"))
    assert bpy.ops.dragonfly.retarget_take() == {"FINISHED"}
    walk = rig.animation_data.action
    assert bpy.ops.dragonfly.extract_root_motion() == {"FINISHED"}
    in_place = rig.animation_data.action
    assert in_place is not walk and in_place.name.endswith("in_place")
    assert any(a.name.endswith("root_motion") for a in bpy.data.actions)
    walk_model, in_place_model = model_of(rig, walk), model_of(rig, in_place)
    hips = "torso_joint_1"
    up = np.abs(skeleton_axes(walk_model.skeleton)[0])
    flat = [i for i in range(3) if i != int(np.argmax(up))]
    travel = [to_root(sample(m.takes[0], m.skeleton, key_times(m.takes[0])), m.skeleton)[:, m.skeleton.index(hips),
                                                                                         flat, 3]
              for m in (walk_model, in_place_model)]
    assert np.ptp(travel[0], axis=0).max() > 10 * np.ptp(travel[1], axis=0).max()
    # IK bake: the left hand reaches a point in front of the chest
    skeleton = in_place_model.skeleton
    rest = skeleton.rest_to_root()[:, :3, 3]
    goal = rest[skeleton.index("arm_joint_L_1")] + 0.6 * (rest[skeleton.index("arm_joint_L_3")]
                                                         - rest[skeleton.index("arm_joint_L_1")])
    goal = goal + np.array([0.0, -0.05, 0.0])
    assert bpy.ops.dragonfly.ik_bake(bone="arm_joint_L_3", mode="IK", use_cursor=False,
                                     target=tuple(goal)) == {"FINISHED"}
    baked = model_of(rig, rig.animation_data.action)
    m = to_root(sample(baked.takes[0], baked.skeleton, key_times(baked.takes[0])), baked.skeleton)
    names = baked.skeleton.names
    shoulder, elbow, hand = (m[:, names.index(n), :3, 3] for n in ("arm_joint_L_1", "arm_joint_L_2", "arm_joint_L_3"))
    upper, lower = np.linalg.norm(elbow - shoulder, axis=-1), np.linalg.norm(hand - elbow, axis=-1)
    distance = np.linalg.norm(goal - shoulder, axis=-1)
    reachable = (distance < upper + lower - 1e-3) & (distance > np.abs(upper - lower) + 1e-3)
    print(f"\nIK bake: {reachable.mean():.0%} of the frames can reach the goal")
    assert reachable.mean() > 0.5
    # where the walk carries the shoulder out of reach the arm points at the goal fully extended instead
    # Blender keeps float32 keys: the hand is on the goal within 1e-4 of the character's height on every such frame
    height = np.ptp(rest @ np.abs(skeleton_axes(skeleton)[0]))
    miss = np.linalg.norm(hand[reachable] - goal, axis=-1)
    print(f"IK bake: the hand misses a reachable goal by at most {miss.max():.2e} (height {height:.3f})")
    assert miss.max() < 1e-4 * height
    # a goal out of reach on every frame: the arm points at it, fully extended
    rig.animation_data.action = in_place
    far = rest[skeleton.index("arm_joint_L_1")] + 4.0 * height * np.array([0.0, -1.0, 0.0])
    assert bpy.ops.dragonfly.ik_bake(bone="arm_joint_L_3", mode="IK", use_cursor=False,
                                     target=tuple(far)) == {"FINISHED"}
    baked = model_of(rig, rig.animation_data.action)
    m = to_root(sample(baked.takes[0], baked.skeleton, key_times(baked.takes[0])), baked.skeleton)
    shoulder, elbow, hand = (m[:, names.index(n), :3, 3] for n in ("arm_joint_L_1", "arm_joint_L_2", "arm_joint_L_3"))
    assert np.all(np.linalg.norm(far - shoulder, axis=-1) > upper.max() + lower.max())
    aim, arm = far - shoulder, hand - shoulder
    cos = np.sum(aim * arm, -1) / np.linalg.norm(aim, axis=-1) / np.linalg.norm(arm, axis=-1)
    assert np.all(cos > 1 - 1e-5)
    extended = np.linalg.norm(arm, axis=-1) / (np.linalg.norm(elbow - shoulder, axis=-1)
                                               + np.linalg.norm(hand - elbow, axis=-1))
    assert np.all(extended > 1 - 1e-4)


def test_operators_read_an_armature_in_edit_mode_with_its_edits(addon):
    """Blender's Edit Mode: the operators flush the edit bones (as Blender's own operators do), proceed and leave
    the armature in Edit Mode; the retarget uses the edited rest (a longer right shin here)."""
    rig = character(addon, "gltf/RiggedFigure/RiggedFigure.glb")
    rig.dragonfly_retarget.source_file = str(asset("bvh/01_01.bvh"))
    rig.dragonfly_retarget.foot_ik = False  # IK would put both feet on the source's: compare plain FK legs
    bpy.ops.object.mode_set(mode="EDIT")
    ankle = rig.data.edit_bones["leg_joint_R_3"]
    along = (ankle.head - rig.data.edit_bones["leg_joint_R_2"].head).normalized() * 0.1
    for bone in [ankle, *ankle.children_recursive]:  # the shin 0.1 longer, whatever the armature's axes
        bone.head += along
        bone.tail += along
    assert bpy.ops.dragonfly.retarget_map() == {"FINISHED"}
    assert bpy.ops.dragonfly.retarget_take() == {"FINISHED"}
    assert rig.mode == "EDIT" and rig.animation_data.action.name.startswith("01_01")
    bpy.ops.object.mode_set(mode="OBJECT")
    rest_foot = rig.data.bones["leg_joint_R_3"].head_local
    model = model_of(rig, rig.animation_data.action)
    rest = model.skeleton.rest_to_root()[:, :3, 3]
    np.testing.assert_allclose(rest[model.skeleton.index("leg_joint_R_3")], tuple(rest_foot), atol=1e-5)
    # the edit reached the armature's data before the operators read it: the retargeted take plays the longer shin
    m = to_root(sample(model.takes[0], model.skeleton, model.takes[0].start), model.skeleton)[:, :3, 3]
    names = model.skeleton.names
    shins = [np.linalg.norm(m[names.index(f"leg_joint_{side}_3")] - m[names.index(f"leg_joint_{side}_2")])
             for side in "LR"]
    assert abs(shins[1] - shins[0] - 0.1) < 0.01, shins


def test_operators_run_while_the_dragonfly_editor_edits_the_armature(addon):
    """The editor's session stays open and its takes unchanged; the operators read the edited action as it plays."""
    rig = character(addon, "gltf/RiggedFigure/RiggedFigure.glb")
    assert bpy.ops.dragonfly.edit_begin() == {"FINISHED"}
    take = rig.animation_data.action.name
    assert bpy.ops.dragonfly.rotate_bone(take=take, time=0.0, bone="arm_joint_L_1", rotation=(0.0, 0.0, 1.0),
                                         relative=True) == {"FINISHED"}
    edited = rig.animation_data.action
    edited_model = model_of(rig, edited)
    curves_before = [tuple(k.co) for fc in edited.layers[0].strips[0].channelbags[0].fcurves for k in fc.keyframe_points]
    assert bpy.ops.dragonfly.ik_bake(bone="arm_joint_L_3", mode="AIM", use_cursor=False,
                                     target=(0.0, -1.0, 1.0)) == {"FINISHED"}
    baked = rig.animation_data.action
    assert baked is not edited and rig.dragonfly.editing
    assert [tuple(k.co) for fc in edited.layers[0].strips[0].channelbags[0].fcurves
            for k in fc.keyframe_points] == curves_before
    # bones the bake did not touch play the edited take, the edit included
    baked_model = model_of(rig, baked)
    bone = baked_model.skeleton.index("arm_joint_L_1")
    np.testing.assert_allclose(sample(baked_model.takes[0], baked_model.skeleton, 0.0).rotations[bone],
                               sample(edited_model.takes[0], edited_model.skeleton, 0.0).rotations[bone], atol=1e-5)
