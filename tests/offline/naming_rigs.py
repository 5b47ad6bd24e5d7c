"""Skeletons that reproduce the naming schemes `bone_map` claims, for tests: the Unreal mannequins and VRM humanoids
(none is in the shared assets; Rigify's comes from Blender itself, see tests/blender/test_bone_map_rigify.py).

Name lists and hierarchies, from the schemes' own references:
- Unreal Engine 5 "Manny"/"Quinn" (``SK_Mannequin``, Epic's UE5 template skeleton): ``root`` > ``pelvis`` >
  ``spine_01``..``spine_05`` > ``neck_01`` > ``neck_02`` > ``head``; ``clavicle_l`` > ``upperarm_l`` >
  ``lowerarm_l`` > ``hand_l`` > ``thumb_01_l``.., ``index_metacarpal_l`` > ``index_01_l``.. (likewise middle,
  ring, pinky); twist bones ``upperarm_twist_01_l``/``_02_l`` under the upper arm, ``lowerarm_twist_01_l``/``_02_l``
  under the forearm; ``thigh_l`` > ``calf_l`` > ``foot_l`` > ``ball_l``, ``thigh_twist_01_l``, ``calf_twist_01_l``;
  the IK helpers ``ik_foot_root`` > ``ik_foot_l``/``_r`` and ``ik_hand_root`` > ``ik_hand_gun`` > ``ik_hand_l``/``_r``
  under ``root``. UE4's mannequin (``SK_Mannequin``, UE4 third-person template) is the same with ``spine_01``..
  ``spine_03``, one ``neck_01``, fingers without metacarpals and one twist bone per limb segment. Laid out as the
  FBX export shows it in Blender: Z up, facing -Y, the character's left at +X; arms in the mannequins' A-pose.
- VRM humanoid (vrm-c/vrm-specification, ``specification/0.0/README.md`` "humanoid" bone list, and
  ``VRMC_vrm-1.0/humanoid.md``): ``hips`` > ``spine`` > ``chest`` > ``upperChest`` > ``neck`` > ``head``
  (> ``leftEye``, ``rightEye``, ``jaw``); ``leftShoulder`` > ``leftUpperArm`` > ``leftLowerArm`` > ``leftHand`` >
  ``leftThumbProximal``/``Intermediate``/``Distal`` (VRM 1.0: ``leftThumbMetacarpal``/``Proximal``/``Distal``),
  ``leftIndexProximal``.., ``leftMiddle``, ``leftRing``, ``leftLittle``; ``leftUpperLeg`` > ``leftLowerLeg`` >
  ``leftFoot`` > ``leftToes``. VRM requires a T-pose, Y up; VRM 0.x models face -Z, VRM 1.0 models +Z.
"""

from __future__ import annotations

import numpy as np

from dragonfly_addon.core import Skeleton
from dragonfly_addon.core.ik import arc_quat, axis_angle_quat
from dragonfly_addon.core.transforms import quat_conjugate, quat_multiply, quat_rotate

FINGERS = ("thumb", "index", "middle", "ring", "little")


def build(bones, *, y_axis_along_bones: bool = True) -> Skeleton:
    """A skeleton from ``(name, parent or None, head)`` rows (model space); each bone's +Y along its first child
    (as Blender and FBX rigs have it) when ``y_axis_along_bones``, else identity model rotations."""
    names = [b[0] for b in bones]
    parents = [-1 if b[1] is None else names.index(b[1]) for b in bones]
    heads = np.array([b[2] for b in bones], dtype=np.float64)
    children = {i: [j for j, p in enumerate(parents) if p == i] for i in range(len(names))}
    model_q = []
    for i in range(len(names)):
        if not y_axis_along_bones:
            model_q.append(np.array([0.0, 0.0, 0.0, 1.0]))
            continue
        tail = heads[children[i][0]] if children[i] else heads[i] + 0.05 * _away(heads, parents, i)
        along = tail - heads[i]
        model_q.append(arc_quat(np.array([0.0, 1.0, 0.0]), along) if np.linalg.norm(along) > 1e-9
                       else np.array([0.0, 0.0, 0.0, 1.0]))
    model_q = np.array(model_q)
    local_t, local_q = heads.copy(), model_q.copy()
    for i, p in enumerate(parents):
        if p >= 0:
            local_t[i] = quat_rotate(quat_conjugate(model_q[p]), heads[i] - heads[p])
            local_q[i] = quat_multiply(quat_conjugate(model_q[p]), model_q[i])
    return Skeleton(names, parents, rest_translations=local_t, rest_rotations=local_q)


def _away(heads, parents, i):
    p = parents[i]
    d = heads[i] - heads[p] if p >= 0 else np.array([0.0, 0.0, 1.0])
    n = np.linalg.norm(d)
    return d / n if n > 1e-9 else np.array([0.0, 0.0, 1.0])


def _joints(arm_drop_degrees: float) -> dict[str, tuple[float, float, float]]:
    """Canonical joint heads, Z up, facing -Y, left at +X (metres); arms lowered by ``arm_drop_degrees``."""
    j = {"hips": (0.0, 0.0, 1.0), "head": (0.0, 0.0, 1.62), "head_end": (0.0, 0.0, 1.82)}
    for side, x in (("l", 1.0), ("r", -1.0)):
        j[f"clavicle_{side}"] = (0.03 * x, -0.02, 1.45)
        j[f"upper_leg_{side}"] = (0.1 * x, 0.0, 0.95)
        j[f"lower_leg_{side}"] = (0.1 * x, -0.01, 0.52)
        j[f"foot_{side}"] = (0.1 * x, 0.02, 0.09)
        j[f"toes_{side}"] = (0.1 * x, -0.12, 0.01)
        shoulder = np.array([0.17 * x, 0.0, 1.44])
        down = axis_angle_quat(np.array([0.0, 1.0, 0.0]), x * np.radians(arm_drop_degrees))
        arm = {"upper_arm": 0.0, "lower_arm": 0.28, "hand": 0.54}
        arm.update({f"{finger}_{k}": 0.58 + 0.03 * k for finger in FINGERS for k in (1, 2, 3)})
        for key, reach in arm.items():
            offset = np.array([reach * x, 0.0, 0.0])
            if "_" in key and key.split("_")[0] in FINGERS:
                finger = FINGERS.index(key.split("_")[0])
                offset += (0.0, -0.04 + 0.02 * finger, -0.02 if finger == 0 else 0.0)
                if finger == 0:
                    offset[0] -= 0.02 * x
            j[f"{key}_{side}"] = tuple(shoulder + quat_rotate(down, offset))
    return j


def _spine(count: int) -> list[tuple[float, float, float]]:
    return [(0.0, 0.01, 1.05 + 0.4 * k / count) for k in range(count)]


def unreal_mannequin(version: int = 5) -> Skeleton:
    """UE5 Manny (``version=5``) or the UE4 mannequin (``version=4``), as their FBX exports show in Blender."""
    j = _joints(45.0 if version == 5 else 40.0)
    spines = 5 if version == 5 else 3
    bones = [("root", None, (0.0, 0.0, 0.0)), ("pelvis", "root", j["hips"])]
    bones += [(f"spine_{k + 1:02d}", "pelvis" if k == 0 else f"spine_{k:02d}", p) for k, p in enumerate(_spine(spines))]
    chest = f"spine_{spines:02d}"
    bones.append(("neck_01", chest, (0.0, 0.0, 1.5)))
    neck = "neck_01"
    if version == 5:
        bones.append(("neck_02", "neck_01", (0.0, 0.0, 1.56)))
        neck = "neck_02"
    bones.append(("head", neck, j["head"]))
    finger_names = {"thumb": "thumb", "index": "index", "middle": "middle", "ring": "ring", "little": "pinky"}
    for s in ("l", "r"):
        bones += [(f"clavicle_{s}", chest, j[f"clavicle_{s}"]), (f"upperarm_{s}", f"clavicle_{s}", j[f"upper_arm_{s}"]),
                  (f"lowerarm_{s}", f"upperarm_{s}", j[f"lower_arm_{s}"]), (f"hand_{s}", f"lowerarm_{s}", j[f"hand_{s}"])]
        for segment, (a, b) in (("upperarm", ("upper_arm", "lower_arm")), ("lowerarm", ("lower_arm", "hand"))):
            for k in (1, 2) if version == 5 else (1,):
                at = np.add(j[f"{a}_{s}"], (np.subtract(j[f"{b}_{s}"], j[f"{a}_{s}"])) * k / 3)
                bones.append((f"{segment}_twist_{k:02d}_{s}", f"{segment}_{s}", tuple(at)))
        for finger in FINGERS:
            name = finger_names[finger]
            parent = f"hand_{s}"
            if version == 5 and finger != "thumb":
                parent = f"{name}_metacarpal_{s}"
                bones.append((parent, f"hand_{s}", tuple(np.add(j[f"hand_{s}"], np.subtract(j[f"{finger}_1_{s}"],
                                                                                         j[f"hand_{s}"]) * 0.3))))
            for k in (1, 2, 3):
                bones.append((f"{name}_{k:02d}_{s}", parent, j[f"{finger}_{k}_{s}"]))
                parent = f"{name}_{k:02d}_{s}"
        bones += [(f"thigh_{s}", "pelvis", j[f"upper_leg_{s}"]), (f"calf_{s}", f"thigh_{s}", j[f"lower_leg_{s}"]),
                  (f"foot_{s}", f"calf_{s}", j[f"foot_{s}"]), (f"ball_{s}", f"foot_{s}", j[f"toes_{s}"]),
                  (f"thigh_twist_01_{s}", f"thigh_{s}", tuple(np.add(j[f"upper_leg_{s}"], (0.0, 0.0, -0.15)))),
                  (f"calf_twist_01_{s}", f"calf_{s}", tuple(np.add(j[f"lower_leg_{s}"], (0.0, 0.0, -0.15))))]
    bones += [("ik_foot_root", "root", (0.0, 0.0, 0.0)), ("ik_foot_l", "ik_foot_root", j["foot_l"]),
              ("ik_foot_r", "ik_foot_root", j["foot_r"]), ("ik_hand_root", "root", (0.0, 0.0, 0.0)),
              ("ik_hand_gun", "ik_hand_root", j["hand_r"]), ("ik_hand_l", "ik_hand_gun", j["hand_l"]),
              ("ik_hand_r", "ik_hand_gun", j["hand_r"])]
    return build(bones)


UNREAL_ROLES = {"hips": "pelvis", "head": "head", "left_upper_arm": "upperarm_l", "left_lower_arm": "lowerarm_l",
                "left_hand": "hand_l", "left_shoulder": "clavicle_l", "right_upper_arm": "upperarm_r",
                "right_lower_arm": "lowerarm_r", "right_hand": "hand_r", "right_shoulder": "clavicle_r",
                "left_upper_leg": "thigh_l", "left_lower_leg": "calf_l", "left_foot": "foot_l", "left_toes": "ball_l",
                "right_upper_leg": "thigh_r", "right_lower_leg": "calf_r", "right_foot": "foot_r",
                "right_toes": "ball_r"}


def vrm_humanoid(version: int = 1) -> Skeleton:
    """A VRM humanoid (``version`` 0 or 1): T-pose, Y up, facing +Z (1.0) or -Z (0.x), model rotations identity
    (VRM normalises its bones' rotations)."""
    j = _joints(0.0)
    facing = 1.0 if version == 1 else -1.0
    # Blender layout (Z up, facing -Y, left +X) -> glTF Y up: (x, y, z) -> (x, z, -y); VRM 0.x turned half round
    def to_vrm(p):
        x, y, z = p
        return (facing * x, z, -facing * y)
    spine = _spine(3)
    bones = [("hips", None, j["hips"]), ("spine", "hips", spine[0]), ("chest", "spine", spine[1]),
             ("upperChest", "chest", spine[2]), ("neck", "upperChest", (0.0, 0.0, 1.5)), ("head", "neck", j["head"]),
             ("leftEye", "head", (0.03, -0.08, 1.7)), ("rightEye", "head", (-0.03, -0.08, 1.7)),
             ("jaw", "head", (0.0, -0.05, 1.6))]
    segments = ("Proximal", "Intermediate", "Distal")
    thumb_segments = ("Metacarpal", "Proximal", "Distal") if version == 1 else segments
    for side, s in (("left", "l"), ("right", "r")):
        bones += [(f"{side}Shoulder", "upperChest", j[f"clavicle_{s}"]),
                  (f"{side}UpperArm", f"{side}Shoulder", j[f"upper_arm_{s}"]),
                  (f"{side}LowerArm", f"{side}UpperArm", j[f"lower_arm_{s}"]),
                  (f"{side}Hand", f"{side}LowerArm", j[f"hand_{s}"])]
        for finger in FINGERS:
            parent = f"{side}Hand"
            for k, segment in enumerate(thumb_segments if finger == "thumb" else segments, start=1):
                name = f"{side}{finger.capitalize()}{segment}"
                bones.append((name, parent, j[f"{finger}_{k}_{s}"]))
                parent = name
        bones += [(f"{side}UpperLeg", "hips", j[f"upper_leg_{s}"]),
                  (f"{side}LowerLeg", f"{side}UpperLeg", j[f"lower_leg_{s}"]),
                  (f"{side}Foot", f"{side}LowerLeg", j[f"foot_{s}"]), (f"{side}Toes", f"{side}Foot", j[f"toes_{s}"])]
    return build([(n, p, to_vrm(h)) for n, p, h in bones], y_axis_along_bones=False)


VRM_ROLES = {"hips": "hips", "head": "head", "neck": "neck", "left_shoulder": "leftShoulder",
             "left_upper_arm": "leftUpperArm", "left_lower_arm": "leftLowerArm", "left_hand": "leftHand",
             "right_shoulder": "rightShoulder", "right_upper_arm": "rightUpperArm",
             "right_lower_arm": "rightLowerArm", "right_hand": "rightHand", "left_upper_leg": "leftUpperLeg",
             "left_lower_leg": "leftLowerLeg", "left_foot": "leftFoot", "left_toes": "leftToes",
             "right_upper_leg": "rightUpperLeg", "right_lower_leg": "rightLowerLeg", "right_foot": "rightFoot",
             "right_toes": "rightToes"}

#: the key bones of the other skeletons the tests map against (their structure's roles, checked by hand)
MIXAMO_ROLES = {"hips": "Hips", "head": "Head", "neck": "Neck", "left_shoulder": "LeftShoulder",
                "left_upper_arm": "LeftArm", "left_lower_arm": "LeftForeArm", "left_hand": "LeftHand",
                "right_shoulder": "RightShoulder", "right_upper_arm": "RightArm", "right_lower_arm": "RightForeArm",
                "right_hand": "RightHand", "left_upper_leg": "LeftUpLeg", "left_lower_leg": "LeftLeg",
                "left_foot": "LeftFoot", "left_toes": "LeftToeBase", "right_upper_leg": "RightUpLeg",
                "right_lower_leg": "RightLeg", "right_foot": "RightFoot", "right_toes": "RightToeBase"}
CMU_131_ROLES = {"hips": "Hips", "head": "Head", "left_shoulder": "LeftCollar", "left_upper_arm": "LeftShoulder",
                 "left_lower_arm": "LeftElbow", "left_hand": "LeftWrist", "right_shoulder": "RightCollar",
                 "right_upper_arm": "RightShoulder", "right_lower_arm": "RightElbow", "right_hand": "RightWrist",
                 "left_upper_leg": "LeftHip", "left_lower_leg": "LeftKnee", "left_foot": "LeftAnkle",
                 "left_toes": "LeftToe", "right_upper_leg": "RightHip", "right_lower_leg": "RightKnee",
                 "right_foot": "RightAnkle", "right_toes": "RightToe"}
RIGGED_FIGURE_ROLES = {"hips": "torso_joint_1", "head": "neck_joint_2", "neck": "neck_joint_1",
                       **{f"{side}_{role}": f"{kind}_joint_{s}_{k}" for side, s in (("left", "L"), ("right", "R"))
                          for role, kind, k in (("upper_arm", "arm", 1), ("lower_arm", "arm", 2), ("hand", "arm", 3),
                                                ("upper_leg", "leg", 1), ("lower_leg", "leg", 2),
                                                ("foot", "leg", 3), ("toes", "leg", 5))}}
