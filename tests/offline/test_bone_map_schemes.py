"""`bone_map` on the naming schemes it claims, Unreal mannequins (UE4, UE5) and VRM humanoids (0.x, 1.0) built as
those rigs are (naming_rigs.py cites the name lists), against Mixamo, CMU and the glTF sample characters, both ways:
every twin found, structure deciding where names lie, and retargeting through the found map exact. Rigify's real
metarig and generated deform rig are tested in tests/blender/test_bone_map_rigify.py."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import ASSETS
from naming_rigs import (
    CMU_131_ROLES,
    FINGERS,
    MIXAMO_ROLES,
    RIGGED_FIGURE_ROLES,
    UNREAL_ROLES,
    VRM_ROLES,
    unreal_mannequin,
    vrm_humanoid,
)
from test_retarget import a_pose_mixamo, bone_directions, wobble_take

from dragonfly_addon.core.offline import bone_map, retarget
from dragonfly_addon.core.offline.bone_map import skeleton_roles

CESIUM_MAN_ROLES = {"hips": "node_2", "head": "node_20", "neck": "node_19", "left_upper_arm": "node_16",
                    "left_lower_arm": "node_17", "left_hand": "node_18", "right_upper_arm": "node_13",
                    "right_lower_arm": "node_14", "right_hand": "node_15", "left_upper_leg": "node_7",
                    "left_lower_leg": "node_8", "left_foot": "node_9", "left_toes": "node_10",
                    "right_upper_leg": "node_3", "right_lower_leg": "node_4", "right_foot": "node_5",
                    "right_toes": "node_6"}

SCHEMES = {"unreal5": (lambda: unreal_mannequin(5), UNREAL_ROLES), "unreal4": (lambda: unreal_mannequin(4), UNREAL_ROLES),
           "vrm1": (lambda: vrm_humanoid(1), VRM_ROLES), "vrm0": (lambda: vrm_humanoid(0), VRM_ROLES)}


def _asset_skeleton(relative: str):
    from dragonfly_addon.core import read_model

    path = ASSETS / relative
    if not path.exists():
        pytest.skip(f"{path} is absent")
    return read_model(path).skeleton


OTHERS = {"mixamo": (a_pose_mixamo, MIXAMO_ROLES),
          "cmu_01": (lambda: _asset_skeleton("bvh/01_01.bvh"), MIXAMO_ROLES),  # CMU 01 uses Mixamo's meanings
          "cmu_131": (lambda: _asset_skeleton("bvh/131_01.bvh"), CMU_131_ROLES),
          "cesium_man": (lambda: _asset_skeleton("gltf/CesiumMan/CesiumMan.glb"), CESIUM_MAN_ROLES),
          "rigged_figure": (lambda: _asset_skeleton("gltf/RiggedFigure/RiggedFigure.glb"), RIGGED_FIGURE_ROLES),
          **SCHEMES}


def check_twins(source, source_roles, target, target_roles) -> None:
    """Every key bone the two rigs share a role for maps onto its twin (``bone_map(source, target)``)."""
    found = bone_map(source, target)
    shared = sorted(set(source_roles) & set(target_roles))
    assert len(shared) >= 15, shared
    wrong = {target_roles[r]: (found.mapping.get(target_roles[r]), source_roles[r]) for r in shared
             if found.mapping.get(target_roles[r]) != source_roles[r]}
    assert not wrong, (wrong, found.ambiguous)


@pytest.mark.parametrize("scheme", sorted(SCHEMES))
def test_the_structure_finds_every_key_bone_of_the_scheme(scheme):
    make, roles = SCHEMES[scheme]
    skeleton = make()
    found = skeleton_roles(skeleton)
    assert {r: found.get(r) for r in roles} == {r: [b] for r, b in roles.items()}
    for side in ("left", "right"):
        for finger in FINGERS:
            assert len(found[f"{side}_{finger}"]) == 3, (side, finger, found.get(f"{side}_{finger}"))
    assert len(found["spine"]) == {"unreal5": 5, "unreal4": 3}.get(scheme, 3)


@pytest.mark.parametrize(("scheme", "other"), [(a, b) for a in sorted(SCHEMES) for b in sorted(OTHERS) if a != b])
def test_bone_map_finds_every_twin_both_ways(scheme, other):
    rig, rig_roles = SCHEMES[scheme][0](), SCHEMES[scheme][1]
    them, their_roles = OTHERS[other][0](), OTHERS[other][1]
    check_twins(them, their_roles, rig, rig_roles)
    check_twins(rig, rig_roles, them, their_roles)


def test_fingers_pair_phalanx_by_phalanx_across_metacarpals():
    """UE5 has index..pinky metacarpals, VRM none: the first phalanges pair (``index_01_l`` with
    ``leftIndexProximal``), ``pinky`` is ``Little``, and the metacarpals stay unmapped."""
    found = bone_map(vrm_humanoid(0), unreal_mannequin(5))
    for ue, vrm in (("index", "Index"), ("middle", "Middle"), ("ring", "Ring"), ("pinky", "Little")):
        for k, segment in ((1, "Proximal"), (2, "Intermediate"), (3, "Distal")):
            for s, side in (("l", "left"), ("r", "right")):
                assert found.mapping[f"{ue}_{k:02d}_{s}"] == f"{side}{vrm}{segment}"
        assert f"{ue}_metacarpal_l" in found.unmapped_target
    for k, segment in ((1, "Proximal"), (2, "Intermediate"), (3, "Distal")):
        assert found.mapping[f"thumb_{k:02d}_l"] == f"leftThumb{segment}"
    back = bone_map(unreal_mannequin(5), vrm_humanoid(1))
    assert back.mapping["leftThumbMetacarpal"] == "thumb_01_l" and back.mapping["leftIndexProximal"] == "index_01_l"


def test_names_lie_structure_decides():
    """VRM's and Unreal's shoulder is the clavicle; CMU 131's LeftShoulder is the upper arm: structure maps it, and
    the shared name is reported. Unreal's IK helper bones (copies of the hands and feet under the root) stay
    unmapped, as do the twist bones onto a rig without them."""
    cmu = _asset_skeleton("bvh/131_01.bvh")
    found = bone_map(cmu, vrm_humanoid(1))
    assert found.mapping["leftShoulder"] == "LeftCollar" and found.mapping["leftUpperArm"] == "LeftShoulder"
    assert any("'leftShoulder'" in note and "share a name" in note for note in found.ambiguous), found.ambiguous
    found = bone_map(a_pose_mixamo(), unreal_mannequin(5))
    for helper in ("ik_foot_l", "ik_foot_r", "ik_hand_l", "ik_hand_r", "ik_hand_gun", "upperarm_twist_01_l"):
        assert helper in found.unmapped_target
    assert found.mapping["pelvis"] == "Hips" and "root" in found.unmapped_target


LIMBS = [(f"{side}_{a}", f"{side}_{b}") for side in ("left", "right")
         for a, b in (("upper_arm", "lower_arm"), ("lower_arm", "hand"), ("upper_leg", "lower_leg"),
                      ("lower_leg", "foot"), ("foot", "toes"))]


@pytest.mark.parametrize(("source_scheme", "target_scheme"),
                         [(a, b) for a in ["mixamo", *sorted(SCHEMES)] for b in sorted(SCHEMES) if a != b])
def test_retarget_through_the_found_map_follows_every_limb_exactly(source_scheme, target_scheme):
    """A Mixamo / scheme take onto each scheme (T-pose onto A-pose, Y-up onto Z-up, other bone axes, other spine
    and neck counts, an animated unmapped root): every limb's world direction equals the source's (through the
    fitted frame) within 1e-6 at every key."""
    source, source_roles = OTHERS[source_scheme][0](), OTHERS[source_scheme][1]
    target, target_roles = SCHEMES[target_scheme][0](), SCHEMES[target_scheme][1]
    found = bone_map(source, target)
    take = wobble_take(source, frames=24)
    out = retarget(take, source, target, found)
    # at the keys: between them each take interpolates its own local rotations, and a target bone standing for
    # several source bones (five UE5 spine bones onto VRM's three) slerps their product, not the product of slerps
    times = take.tracks[0].rotation.times
    frame = _frame(source, target)
    pairs_s = [(source.index(source_roles[a]), source.index(source_roles[b])) for a, b in LIMBS]
    pairs_t = [(target.index(target_roles[a]), target.index(target_roles[b])) for a, b in LIMBS]
    expected = bone_directions(take, source, pairs_s, times) @ frame.T
    np.testing.assert_allclose(bone_directions(out, target, pairs_t, times), expected, atol=1e-6)


def _frame(source, target) -> np.ndarray:
    from dragonfly_addon.core.offline.retarget import RetargetReport

    report = RetargetReport(np.eye(3), 1.0, {})
    retarget(wobble_take(source, frames=2), source, target, report=report)
    assert np.allclose(report.frame @ report.frame.T, np.eye(3), atol=1e-12)
    return report.frame
