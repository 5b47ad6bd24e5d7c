"""Retargeting (core.offline.retarget) and bone mapping (core.offline.bone_map): exact cases on built skeletons,
then real CMU mocap onto other skeletons (the glTF characters are covered by tests/blender/test_retarget_blender.py).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import ASSETS

from dragonfly_addon.core import Channel, Interpolation, Skeleton, Take, Track, sample, to_root
from dragonfly_addon.core.errors import DragonflyValidationError
from dragonfly_addon.core.formats.bvh import read_bvh
from dragonfly_addon.core.ik import arc_quat, axis_angle_quat
from dragonfly_addon.core.offline import bone_map, retarget
from dragonfly_addon.core.offline.bone_map import skeleton_roles, split_name
from dragonfly_addon.core.transforms import quat_conjugate, quat_multiply, quat_rotate

#: a small humanoid (names in the DAZ / Poser BVH style), Y up, facing +Z, T-pose: (name, parent, head position)
HUMANOID = [
    ("hip", None, (0, 1.0, 0)), ("abdomen", "hip", (0, 1.1, 0)), ("chest", "abdomen", (0, 1.3, 0.02)),
    ("neck", "chest", (0, 1.5, 0)), ("head", "neck", (0, 1.6, 0.02)), ("head_end", "head", (0, 1.8, 0.02)),
    ("lCollar", "chest", (0.05, 1.45, 0)), ("lShldr", "lCollar", (0.18, 1.45, 0)),
    ("lForeArm", "lShldr", (0.46, 1.45, 0)), ("lHand", "lForeArm", (0.72, 1.45, 0)),
    ("rCollar", "chest", (-0.05, 1.45, 0)), ("rShldr", "rCollar", (-0.18, 1.45, 0)),
    ("rForeArm", "rShldr", (-0.46, 1.45, 0)), ("rHand", "rForeArm", (-0.72, 1.45, 0)),
    ("lThigh", "hip", (0.1, 0.95, 0)), ("lShin", "lThigh", (0.1, 0.52, 0.01)), ("lFoot", "lShin", (0.1, 0.08, 0)),
    ("lToe", "lFoot", (0.1, 0.0, 0.14)),
    ("rThigh", "hip", (-0.1, 0.95, 0)), ("rShin", "rThigh", (-0.1, 0.52, 0.01)), ("rFoot", "rShin", (-0.1, 0.08, 0)),
    ("rToe", "rFoot", (-0.1, 0.0, 0.14)),
]
MIXAMO = {"hip": "Hips", "abdomen": "Spine", "chest": "Spine1", "neck": "Neck", "head": "Head",
          "head_end": "HeadTop_End", "lCollar": "LeftShoulder", "lShldr": "LeftArm", "lForeArm": "LeftForeArm",
          "lHand": "LeftHand", "lThigh": "LeftUpLeg", "lShin": "LeftLeg", "lFoot": "LeftFoot", "lToe": "LeftToeBase"}
MIXAMO.update({k.replace("l", "r", 1): v.replace("Left", "Right") for k, v in list(MIXAMO.items()) if k[0] == "l"})


def skeleton_from_heads(names, parents, heads, model_rotations_=None) -> Skeleton:
    """A skeleton with bone heads at ``heads`` (model space) and model rest rotations (identity by default)."""
    heads = np.asarray(heads, dtype=np.float64)
    count = len(names)
    model_q = np.tile([0.0, 0.0, 0.0, 1.0], (count, 1)) if model_rotations_ is None else np.asarray(model_rotations_)
    local_t = heads.copy()
    local_q = model_q.copy()
    for i, p in enumerate(parents):
        if p >= 0:
            local_t[i] = quat_rotate(quat_conjugate(model_q[p]), heads[i] - heads[p])
            local_q[i] = quat_multiply(quat_conjugate(model_q[p]), model_q[i])
    return Skeleton(names, parents, rest_translations=local_t, rest_rotations=local_q)


def humanoid(scale: float = 1.0) -> Skeleton:
    names = [n for n, _, _ in HUMANOID]
    parents = [-1 if p is None else names.index(p) for _, p, _ in HUMANOID]
    return skeleton_from_heads(names, parents, np.array([h for _, _, h in HUMANOID]) * scale)


def a_pose_mixamo() -> Skeleton:
    """The humanoid renamed to Mixamo names, arms lowered 40 degrees (A-pose), every bone's +Y along the bone and
    a different roll per bone: only the structure and the names' meaning are shared with :func:`humanoid`."""
    names = [MIXAMO[n] for n, _, _ in HUMANOID]
    parents = [-1 if p is None else [n for n, _, _ in HUMANOID].index(p) for _, p, _ in HUMANOID]
    heads = np.array([h for _, _, h in HUMANOID], dtype=np.float64)
    for side, shoulder in ((1, "lShldr"), (-1, "rShldr")):
        i = [n for n, _, _ in HUMANOID].index(shoulder)
        down = axis_angle_quat(np.array([0.0, 0.0, 1.0]), -side * np.radians(40))
        pivot = heads[i].copy()
        arm = [j for j, (n, _, _) in enumerate(HUMANOID) if n[0] == shoulder[0] and n[1:] in ("ForeArm", "Hand")]
        heads[arm] = pivot + quat_rotate(down, heads[arm] - pivot)
    children = {i: [j for j, p in enumerate(parents) if p == i] for i in range(len(names))}
    rng = np.random.default_rng(7)
    model_q = []
    for i in range(len(names)):
        tail = heads[children[i][0]] if children[i] else heads[i] + (heads[i] - heads[parents[i]])
        along = arc_quat(np.array([0.0, 1.0, 0.0]), tail - heads[i])
        model_q.append(quat_multiply(along, axis_angle_quat(np.array([0.0, 1.0, 0.0]), rng.uniform(-np.pi, np.pi))))
    return skeleton_from_heads(names, parents, heads, np.array(model_q))


def wobble_take(skeleton: Skeleton, frames: int = 48, seed: int = 3) -> Take:
    """Mocap-shaped: a rotation key per frame on every bone (rest times a smooth wobble), translation on the root."""
    rng = np.random.default_rng(seed)
    times = np.arange(frames) / 30.0
    tracks = []
    for i, name in enumerate(skeleton.names):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = 0.6 * np.sin(2 * np.pi * (times / 1.6 + rng.uniform()))
        q = quat_multiply(skeleton.rest_rotations[i], axis_angle_quat(axis, angle))
        track = Track(name, rotation=Channel(times, q, Interpolation.LINEAR))
        if skeleton.parents[i] < 0:
            path = skeleton.rest_translations[i] + np.stack([np.sin(times), 0.05 * np.cos(3 * times), times], -1)
            track.translation = Channel(times, path, Interpolation.LINEAR)
        tracks.append(track)
    return Take("wobble", tracks)


def world(take: Take, skeleton: Skeleton, times) -> np.ndarray:
    return to_root(sample(take, skeleton, times), skeleton)


def test_split_name_handles_the_naming_schemes():
    assert split_name("mixamorig:LeftForeArm") == (1, "forearm")
    assert split_name("DEF-forearm.L") == (1, "forearm")
    assert split_name("lowerarm_r") == (-1, "lowerarm")
    assert split_name("J_Bip_L_UpperArm") == (1, "upperarm")
    assert split_name("RightHand") == (-1, "hand")
    assert split_name("Hips") == (0, "hips")
    assert split_name("leg_joint_R_2") == (-1, "legjoint2")


def test_same_skeleton_gives_the_take_back():
    skeleton = humanoid()
    take = wobble_take(skeleton)
    mapping = bone_map(skeleton, skeleton)
    assert mapping.mapping == {n: n for n in skeleton.names}
    assert not mapping.unmapped_target
    out = retarget(take, skeleton, skeleton, mapping)
    times = np.linspace(0, take.duration, 97)
    np.testing.assert_allclose(world(out, skeleton, times), world(take, skeleton, times), atol=1e-9)


def test_uniformly_scaled_copy_scales_world_positions_exactly():
    source, target = humanoid(), humanoid(2.5)
    take = wobble_take(source)
    out = retarget(take, source, target)
    times = np.linspace(0, take.duration, 61)
    expected = world(take, source, times)[..., :3, 3] * 2.5
    np.testing.assert_allclose(world(out, target, times)[..., :3, 3], expected, atol=1e-9)


def bone_directions(take, skeleton, pairs, times):
    m = world(take, skeleton, times)[..., :3, 3]
    d = np.stack([m[:, c] - m[:, p] for p, c in pairs], axis=1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def test_t_pose_drives_a_pose_with_other_axes_and_mixamo_names():
    source, target = humanoid(), a_pose_mixamo()
    found = bone_map(source, target)
    assert found.mapping == {MIXAMO[n]: n for n in source.names}, found.ambiguous
    assert not found.unmapped_target and not found.unmapped_source
    take = wobble_take(source)
    out = retarget(take, source, target, found)
    times = np.linspace(0, take.duration, 73)
    source_pairs = [(source.parents[i], i) for i in range(1, source.bone_count)]
    target_pairs = [(target.index(MIXAMO[source.names[p]]), target.index(MIXAMO[source.names[c]]))
                    for p, c in source_pairs]
    np.testing.assert_allclose(bone_directions(out, target, target_pairs, times),
                               bone_directions(take, source, source_pairs, times), atol=1e-6)


def test_explicit_map_overrides_and_json_file(tmp_path):
    source, target = humanoid(), a_pose_mixamo()
    path = tmp_path / "map.json"
    path.write_text(json.dumps({"LeftHand": None, "HeadTop_End": "head"}))
    found = bone_map(source, target, path)
    assert "LeftHand" in found.unmapped_target
    assert found.mapping["HeadTop_End"] == "head" and found.how["HeadTop_End"] == "explicit"
    with pytest.raises(DragonflyValidationError, match="'Nope'"):
        bone_map(source, target, {"Nope": "hip"})
    with pytest.raises(DragonflyValidationError, match="source has no bone 'nope'"):
        bone_map(source, target, {"Hips": "nope"})


def test_unmapped_target_bones_keep_their_rest_pose():
    source, target = humanoid(), a_pose_mixamo()
    take = wobble_take(source)
    out = retarget(take, source, target, {"Hips": "hip", "Spine": "abdomen"})
    assert sorted(t.bone for t in out.tracks) == ["Hips", "Spine"]
    pose = sample(out, target, [0.3])
    np.testing.assert_allclose(pose.rotations[0, 2:], target.rest_rotations[2:], atol=0)
    with pytest.raises(DragonflyValidationError, match="'Ghost'"):
        retarget(take, source, target, {"Ghost": "hip"})


def cmu(name: str):
    path = ASSETS / "bvh" / name
    if not path.exists():
        pytest.skip(f"{path} is absent")
    return read_bvh(path)


def test_cmu_names_lie_structure_decides():
    """01_01 says LeftShoulder for the clavicle (Mixamo's meaning), 131_01 for the upper arm (ASF's)."""
    roles_01 = skeleton_roles(cmu("01_01.bvh").skeleton)
    roles_131 = skeleton_roles(cmu("131_01.bvh").skeleton)
    assert roles_01["left_shoulder"] == ["LeftShoulder"] and roles_01["left_upper_arm"] == ["LeftArm"]
    assert roles_131["left_shoulder"] == ["LeftCollar"] and roles_131["left_upper_arm"] == ["LeftShoulder"]
    assert roles_131["left_hand"] == ["LeftWrist"] and roles_131["right_lower_leg"] == ["RightKnee"]
    found = bone_map(cmu("01_01.bvh").skeleton, cmu("131_01.bvh").skeleton)
    assert found.mapping["LeftShoulder"] == "LeftArm" and found.mapping["LeftCollar"] == "LeftShoulder"
    assert any("'LeftShoulder'" in note and "share a name" in note for note in found.ambiguous)


def limb_sanity(out: Take, target: Skeleton, times) -> np.ndarray:
    m = world(out, target, times)
    assert np.isfinite(m).all()
    pose = sample(out, target, times)
    np.testing.assert_allclose(np.linalg.norm(pose.rotations, axis=-1), 1.0, atol=1e-9)
    return m


def test_cmu_t_pose_clip_onto_a_pose_cmu_skeleton_follows_directions():
    """Real mocap: 01_01 (T-pose rest) onto 131_01's skeleton (arms hanging, other names and proportions)."""
    source_model, target_model = cmu("01_01.bvh"), cmu("131_01.bvh")
    source, target = source_model.skeleton, target_model.skeleton
    found = bone_map(source, target)
    take = source_model.takes[0]
    out = retarget(take, source, target, found)
    times = key_times_subset(take)
    limb_sanity(out, target, times)
    pairs_t = [(target.index("LeftShoulder"), target.index("LeftElbow")),
               (target.index("RightKnee"), target.index("RightAnkle")), (target.index("Chest"), target.index("Chest2"))]
    pairs_s = [(source.index(found.mapping[target.names[p]]), source.index(found.mapping[target.names[c]]))
               for p, c in pairs_t]
    np.testing.assert_allclose(bone_directions(out, target, pairs_t, times),
                               bone_directions(take, source, pairs_s, times), atol=1e-6)


def key_times_subset(take: Take) -> np.ndarray:
    times = take.tracks[0].rotation.times
    return times[:: max(1, len(times) // 200)]


def test_cmu_foot_ik_keeps_planted_feet_planted():
    """01_01 onto 131_01's skeleton (other leg proportions): foot speed while the source foot is planted, without
    and with foot IK; and IK puts the feet on their goals (the scaled source's)."""
    from dragonfly_addon.core.offline.retarget import RetargetReport, foot_sliding
    source_model, target_model = cmu("01_01.bvh"), cmu("131_01.bvh")
    source, target = source_model.skeleton, target_model.skeleton
    take = source_model.takes[0]
    found = bone_map(source, target)
    plain = retarget(take, source, target, found)
    report = RetargetReport(np.eye(3), 1.0, {})
    planted = retarget(take, source, target, found, foot_ik=True, report=report)
    assert len(report.ik_chains) == 2, report.notes
    times = key_times_subset(take)
    m = limb_sanity(planted, target, times)
    feet = {"LeftAnkle": "LeftFoot", "RightAnkle": "RightFoot"}
    without, with_ik = (foot_sliding(take, source, out, target, feet, contact_speed=0.02) for out in (plain, planted))
    own = foot_sliding(take, source, take, source, {s: s for s in feet.values()}, contact_speed=0.02)
    print(f"\nfoot sliding (units/s while the source foot is planted): source {own}, target without IK {without}, "
          f"with IK {with_ik} (scale {report.scale:.4f})")
    assert min(with_ik[f] / without[f] for f in feet) < 0.5  # the left leg's proportions differ: it slid 3x
    for foot, source_foot in feet.items():
        assert with_ik[foot] <= without[foot]
        assert with_ik[foot] <= 1.05 * report.scale * own[source_foot]  # no more than the source's own slide
    # knees bend the way the source's do (both skeletons are Y-up, facing +Z: the frame is the identity)
    np.testing.assert_allclose(report.frame, np.eye(3), atol=1e-12)
    sm = world(take, source, times)
    for names_t, names_s in ((("LeftHip", "LeftKnee", "LeftAnkle"), ("LeftUpLeg", "LeftLeg", "LeftFoot")),
                             (("RightHip", "RightKnee", "RightAnkle"), ("RightUpLeg", "RightLeg", "RightFoot"))):
        a, b, c = (m[:, target.index(n), :3, 3] for n in names_t)
        sa, sb, sc = (sm[:, source.index(n), :3, 3] for n in names_s)
        bend, source_bend = b - 0.5 * (a + c), sb - 0.5 * (sa + sc)
        bent = np.linalg.norm(source_bend, axis=-1) > 0.02 * np.linalg.norm(sc - sa, axis=-1)
        assert np.mean(np.sum(bend * source_bend, -1)[bent] > 0) > 0.95


@pytest.mark.parametrize("character", ["CesiumMan/CesiumMan.glb", "RiggedFigure/RiggedFigure.glb"])
def test_foot_ik_onto_gltf_characters_keeps_the_knees_bending(character):
    """01_01's rest has splayed legs and the clip starts facing away from its rest: foot IK must still bend the
    characters' knees as the source does (goals measured in the retarget pose, turned with the hips' heading),
    not stretch every leg straight towards an out-of-reach goal."""
    from dragonfly_addon.core import read_model

    path = ASSETS / "gltf" / character
    if not path.exists():
        pytest.skip(f"{path} is absent")
    source_model, hero = cmu("01_01.bvh"), read_model(path)
    source, target = source_model.skeleton, hero.skeleton
    take = source_model.takes[0]
    found = bone_map(source, target)
    role = {r: t for t, r in found.roles.items()}
    times = key_times_subset(take)
    planted = retarget(take, source, target, found, foot_ik=True)
    m, sm = limb_sanity(planted, target, times)[..., :3, 3], world(take, source, times)[..., :3, 3]

    def knee_cosine(positions, skeleton, names):
        a, b, c = (positions[:, skeleton.index(n)] for n in names)
        u, v = b - a, c - b
        return np.sum(u * v, -1) / np.linalg.norm(u, axis=-1) / np.linalg.norm(v, axis=-1)

    for side in ("left", "right"):
        names = [role[f"{side}_{part}"] for part in ("upper_leg", "lower_leg", "foot")]
        ours, theirs = knee_cosine(m, target, names), knee_cosine(sm, source, [found.mapping[n] for n in names])
        bent = theirs < 0.97
        assert bent.mean() > 0.2, "the clip should bend its knees"
        assert np.mean(ours[bent] > 0.999) < 0.05, f"{side} knee stretched straight where the source's bends"
        # other thigh/shin ratios bend the knee a little differently for the same hip-to-ankle reach (measured:
        # 0.043 CesiumMan, 0.072 RiggedFigure); stretched legs were 0.1-0.35 off
        assert np.mean(np.abs(ours - theirs)) < 0.1, np.mean(np.abs(ours - theirs))
