"""`bone_map` on Rigify's own rigs, made by Blender's bundled Rigify add-on headless: the human metarig
(``armature_human_metarig_add``: ``spine`` is the hips, ``spine.001``.. the spine, ``shoulder.L``, ``upper_arm.L``,
``forearm.L``, ``hand.L``, ``palm.01.L`` > ``f_index.01.L``.., ``thigh.L``, ``shin.L``, ``foot.L``, ``toe.L``, a face)
and the deform skeleton of the rig it generates (``rigify_generate``, the ``DEF-`` bones re-parented to each other
as a game export keeps them: ``DEF-upper_arm.L`` > ``DEF-upper_arm.L.001`` > ``DEF-forearm.L``...). Mapped against
Mixamo, CMU, the glTF characters, the Unreal and VRM rigs, both ways, and retargeted through."""

from __future__ import annotations

import numpy as np
import pytest
from naming_rigs import FINGERS, unreal_mannequin, vrm_humanoid
from test_bone_map_schemes import LIMBS, OTHERS, _frame, check_twins
from test_retarget import bone_directions, wobble_take

bpy = pytest.importorskip("bpy")

from dragonfly_addon.core.offline import bone_map, retarget
from dragonfly_addon.core.offline.bone_map import skeleton_roles
from dragonfly_addon.io.model import armature_to_model

METARIG_ROLES = {"hips": "spine", "head": "spine.006", "left_shoulder": "shoulder.L", "left_upper_arm": "upper_arm.L",
                 "left_lower_arm": "forearm.L", "left_hand": "hand.L", "right_shoulder": "shoulder.R",
                 "right_upper_arm": "upper_arm.R", "right_lower_arm": "forearm.R", "right_hand": "hand.R",
                 "left_upper_leg": "thigh.L", "left_lower_leg": "shin.L", "left_foot": "foot.L", "left_toes": "toe.L",
                 "right_upper_leg": "thigh.R", "right_lower_leg": "shin.R", "right_foot": "foot.R",
                 "right_toes": "toe.R"}
DEFORM_ROLES = {role: f"DEF-{name}" for role, name in METARIG_ROLES.items()}


def _rigify():
    import addon_utils

    bpy.ops.wm.read_factory_settings(use_empty=True)
    addon_utils.enable("rigify", default_set=True)
    if not hasattr(bpy.ops.object, "armature_human_metarig_add"):
        pytest.skip("Blender's Rigify add-on is not available")
    bpy.ops.object.armature_human_metarig_add()
    return bpy.context.active_object


@pytest.fixture(scope="module")
def rigify_skeletons():
    return build_rigify_skeletons()


def build_rigify_skeletons():
    metarig = _rigify()
    meta = armature_to_model(metarig, actions=[], include_geometry=False)[0].skeleton
    assert bpy.ops.pose.rigify_generate() == {"FINISHED"}
    rig = bpy.context.active_object
    bpy.ops.object.mode_set(mode="EDIT")
    bones = rig.data.edit_bones
    for bone in [b for b in bones if b.name.startswith("DEF-")]:
        parent = bone.parent
        while parent is not None and not parent.name.startswith("DEF-"):
            twin = bones.get("DEF-" + parent.name.split("-", 1)[-1])  # ORG-shoulder.L stands for DEF-shoulder.L
            parent = twin if twin is not None and twin != bone else parent.parent
        bone.parent = parent
    for bone in [b for b in bones if not b.name.startswith("DEF-")]:
        bones.remove(bone)
    bpy.ops.object.mode_set(mode="OBJECT")
    deform = armature_to_model(rig, actions=[], include_geometry=False)[0].skeleton
    return {"metarig": (meta, METARIG_ROLES), "deform": (deform, DEFORM_ROLES)}


@pytest.mark.parametrize("rig", ["metarig", "deform"])
def test_the_structure_reads_rigify(rigify_skeletons, rig):
    skeleton, roles = rigify_skeletons[rig]
    found = skeleton_roles(skeleton)
    prefix = "DEF-" if rig == "deform" else ""
    expected = {r: [b] for r, b in roles.items()}
    if rig == "deform":  # Rigify's deform limbs come in two segments each: both belong to the limb's role
        for role in ("upper_arm", "lower_arm", "upper_leg", "lower_leg"):
            for side in ("left", "right"):
                expected[f"{side}_{role}"].append(expected[f"{side}_{role}"][0] + ".001")
    assert {r: found.get(r) for r in roles} == expected
    assert found["spine"] == [f"{prefix}spine.00{k}" for k in (1, 2, 3)]
    assert found["neck"] == [f"{prefix}spine.004", f"{prefix}spine.005"]
    for side, s in (("left", "L"), ("right", "R")):
        for finger, name in zip(FINGERS, ("thumb", "f_index", "f_middle", "f_ring", "f_pinky"), strict=True):
            assert found[f"{side}_{finger}"] == [f"{prefix}{name}.0{k}.{s}" for k in (1, 2, 3)], (side, finger)


@pytest.mark.parametrize("other", sorted(OTHERS))
@pytest.mark.parametrize("rig", ["metarig", "deform"])
def test_bone_map_finds_rigify_twins_both_ways(rigify_skeletons, rig, other):
    skeleton, roles = rigify_skeletons[rig]
    them, their_roles = OTHERS[other][0](), OTHERS[other][1]
    check_twins(them, their_roles, skeleton, roles)
    check_twins(skeleton, roles, them, their_roles)


def test_rigify_fingers_and_names(rigify_skeletons):
    """Rigify's palms are metacarpals (UE5 has them too, VRM none); its ``spine`` is the hips (Mixamo's ``Spine`` is
    the first spine bone: structure decides); the metarig maps onto its own deform rig name by name."""
    meta, _ = rigify_skeletons["metarig"]
    deform, _ = rigify_skeletons["deform"]
    found = bone_map(unreal_mannequin(5), meta)
    assert found.mapping["palm.02.L"] == "middle_metacarpal_l" and found.mapping["f_middle.01.L"] == "middle_01_l"
    assert found.mapping["f_pinky.03.R"] == "pinky_03_r" and found.mapping["thumb.01.L"] == "thumb_01_l"
    found = bone_map(vrm_humanoid(1), meta)
    assert found.mapping["f_ring.02.L"] == "leftRingIntermediate" and "palm.03.L" in found.unmapped_target
    from test_retarget import a_pose_mixamo

    found = bone_map(a_pose_mixamo(), meta)
    assert found.mapping["spine"] == "Hips" and found.mapping["spine.001"] == "Spine"
    found = bone_map(meta, deform)
    for name in ("DEF-upper_arm.L", "DEF-forearm.R", "DEF-thigh.L", "DEF-shin.R", "DEF-f_index.02.L", "DEF-spine.003"):
        assert found.mapping[name] == name.removeprefix("DEF-"), name


@pytest.mark.parametrize(("source", "target"), [(a, b) for a in ("mixamo", "unreal5", "vrm1", "metarig", "deform")
                                               for b in ("metarig", "deform", "unreal5", "vrm0") if a != b])
def test_retarget_through_rigify_follows_every_limb_exactly(rigify_skeletons, source, target):
    """Every limb's world direction follows the source's (through the fitted frame) within 1e-6 at every key."""
    rigs = {**{k: (OTHERS[k][0], OTHERS[k][1]) for k in ("mixamo", "unreal5", "vrm1", "vrm0")},
            **{k: (lambda k=k: rigify_skeletons[k][0], rigify_skeletons[k][1]) for k in ("metarig", "deform")}}
    s, s_roles = rigs[source][0](), rigs[source][1]
    t, t_roles = rigs[target][0](), rigs[target][1]
    take = wobble_take(s, frames=12)
    out = retarget(take, s, t, bone_map(s, t))
    times = take.tracks[0].rotation.times
    frame = _frame(s, t)
    # a target limb bone follows the bone its source role starts with: on Rigify's deform rig that is the limb's
    # first segment (``DEF-upper_arm.L``), whose own direction ends at its ``.001`` segment
    def end_of(skeleton, roles, a, b):
        segment = roles[a] + ".001"
        return skeleton.index(segment if segment in skeleton.names else roles[b])

    pairs_s = [(s.index(s_roles[a]), end_of(s, s_roles, a, b)) for a, b in LIMBS]
    pairs_t = [(t.index(t_roles[a]), t.index(t_roles[b])) for a, b in LIMBS]
    np.testing.assert_allclose(bone_directions(out, t, pairs_t, times),
                               bone_directions(take, s, pairs_s, times) @ frame.T, atol=1e-6)

