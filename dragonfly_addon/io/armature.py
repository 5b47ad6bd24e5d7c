"""Core skeleton <-> Blender armature: the rest skeleton of an armature, an armature built from a skeleton, the
Blender rest that pose channels are relative to, and posing an armature from one core pose.

Blender bones are rigid at rest, so each bone's rest (``matrix_local``) is the rigid part of the core's bind matrix
``inverse_bind^-1``. Pose channels are relative to the Blender rest: ``basis = rest_local^-1 @ core_local`` (a rigid
map, so translation, rotation and tangents convert linearly and keys stay keys).
"""

from __future__ import annotations

import numpy as np

from ..core import AnimatedModel, LocalPose, Skeleton
from ..core.errors import DragonflyError
from ..core.pose import bind_pose
from ..core.transforms import compose, decompose, quat_conjugate, quat_multiply, quat_rotate, quat_to_euler
from .blender_math import matrices_from_blender_buffer, xyzw_to_wxyz


def find_armature(context):
    """The active armature, or the armature deforming the active mesh; raises DragonflyError saying why not."""
    obj = context.active_object if context is not None else None
    if obj is None:
        raise DragonflyError("no active object: select an armature or a mesh deformed by one")
    if obj.type == "ARMATURE":
        return obj
    if obj.type == "MESH":
        for modifier in obj.modifiers:
            if modifier.type == "ARMATURE" and modifier.object is not None:
                return modifier.object
        if obj.parent is not None and obj.parent.type == "ARMATURE":
            return obj.parent
        raise DragonflyError(f"mesh {obj.name!r} is not deformed by an armature (no Armature modifier or parent)")
    raise DragonflyError(f"active object {obj.name!r} is a {obj.type.lower()}, not an armature or a skinned mesh")


def _bone_matrices(armature_data) -> np.ndarray:
    """Every bone's ``matrix_local`` (armature space, rest) as (B, 4, 4), in Blender's bone order."""
    bones = armature_data.bones
    flat = np.empty(16 * len(bones), dtype=np.float32)
    bones.foreach_get("matrix_local", flat)
    return matrices_from_blender_buffer(flat, len(bones))


def _rest_local(matrix_local: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """Rest local matrices ``parent.matrix_local^-1 @ bone.matrix_local`` (roots: their ``matrix_local``)."""
    parent_matrix = np.where((parents >= 0)[:, None, None], matrix_local[np.maximum(parents, 0)], np.eye(4))
    return np.linalg.inv(parent_matrix) @ matrix_local


def skeleton_from_armature(armature_obj) -> tuple[Skeleton, np.ndarray]:
    """The rest skeleton in armature space, and ``order`` (core bone i is Blender bone ``order[i]``)."""
    bones = armature_obj.data.bones
    if len(bones) == 0:
        raise DragonflyError(f"armature {armature_obj.name!r} has no bones")
    names = [b.name for b in bones]
    index = {name: i for i, name in enumerate(names)}
    parents = np.array([index[b.parent.name] if b.parent is not None else -1 for b in bones], dtype=np.int64)
    matrix_local = _bone_matrices(armature_obj.data)
    translations, rotations, _ = decompose(_rest_local(matrix_local, parents))
    skeleton, order = Skeleton.from_unordered(
        names, parents, rest_translations=translations, rest_rotations=rotations,
        rest_scales=np.ones((len(names), 3)), inverse_bind=np.linalg.inv(matrix_local))
    return skeleton, order


def blender_rest_local(armature_obj, skeleton: Skeleton) -> np.ndarray:
    """Blender rest local matrices (J, 4, 4) in ``skeleton``'s order; raises DragonflyError for a missing bone."""
    bones = armature_obj.data.bones
    order = np.array([bones.find(name) for name in skeleton.names], dtype=np.int64)
    if np.any(order < 0):
        missing = [n for n in skeleton.names if bones.find(n) < 0]
        raise DragonflyError(f"armature {armature_obj.name!r} has no bone {missing[0]!r}")
    return _rest_local(_bone_matrices(armature_obj.data)[order], skeleton.parents)


def blender_rest(armature_obj, skeleton: Skeleton) -> tuple[np.ndarray, np.ndarray]:
    """(rest_t (J, 3), rest_q (J, 4) xyzw) of the Blender rest, for ``basis = rest^-1 @ core_local`` per bone."""
    t, q, _ = decompose(blender_rest_local(armature_obj, skeleton))
    return t, q


def to_basis_translation(values, rest_t, rest_q) -> np.ndarray:
    """Core local translations -> Blender ``location`` (relative to the rest ``rest_t``, ``rest_q``)."""
    return quat_rotate(quat_conjugate(rest_q), np.asarray(values) - rest_t)


def to_basis_rotation(values, rest_q) -> np.ndarray:
    """Core local rotations (xyzw) -> Blender ``rotation_quaternion`` relative to the rest (still xyzw)."""
    return quat_multiply(quat_conjugate(rest_q), values)


def _bone_lengths(bind: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """Display lengths of bones with heads at ``bind``: the mean distance to their children, else half the
    parent's (leaves), never below 5% of the skeleton's extent times 0.01."""
    heads = bind[:, :3, 3]
    count = len(heads)
    extent = float(np.linalg.norm(heads.max(0) - heads.min(0))) if count else 1.0
    default = max(extent * 0.05, 1e-3)
    lengths = np.full(count, np.nan)
    for bone in range(count):
        children = np.flatnonzero(parents == bone)
        if len(children):
            distance = float(np.linalg.norm(heads[children] - heads[bone], axis=1).mean())
            if distance > 1e-6 * max(extent, 1e-9):
                lengths[bone] = distance
    for bone in range(count):  # leaves (and bones with coincident children): half the parent's length
        if np.isnan(lengths[bone]):
            p = parents[bone]
            lengths[bone] = 0.5 * lengths[p] if p >= 0 and not np.isnan(lengths[p]) else default
    return np.maximum(lengths, default * 0.01)


def build_armature(context, model: AnimatedModel, name: str, collection, warnings: list[str]):
    """A new armature object for ``model.skeleton`` (rests = the rigid part of the bind matrices), linked to
    ``collection``; returns ``(armature object, the previously active object)``."""
    import bpy
    from mathutils import Matrix

    skeleton = model.skeleton
    bind = bind_pose(skeleton)
    t, q, s = decompose(bind)
    scaled = np.flatnonzero(np.any(np.abs(s - 1.0) > 1e-5, axis=1))
    if len(scaled):
        warnings.append(f"{len(scaled)} bind matrices have scale (e.g. bone {skeleton.names[scaled[0]]!r}); Blender "
                        "bones are rigid, so their scale is dropped from the rest and skinning will differ")
    rigid = compose(t, q, np.ones_like(s))
    lengths = _bone_lengths(rigid, skeleton.parents)
    data = bpy.data.armatures.new(name)
    obj = bpy.data.objects.new(name, data)
    collection.objects.link(obj)
    view_layer = context.view_layer
    previous_active = view_layer.objects.active
    previous_mode = previous_active.mode if previous_active is not None else "OBJECT"
    if previous_active is not None and previous_mode != "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")
    view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        edit_bones = []
        for i, bone_name in enumerate(skeleton.names):
            eb = data.edit_bones.new(bone_name)
            eb.head = (0.0, 0.0, 0.0)
            eb.tail = (0.0, float(lengths[i]), 0.0)
            eb.matrix = Matrix(rigid[i].tolist())
            edit_bones.append(eb)
        for i, p in enumerate(skeleton.parents.tolist()):
            if p >= 0:
                edit_bones[i].parent = edit_bones[p]
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
    return obj, previous_active


def pose_armature(armature_obj, local_pose: LocalPose, skeleton: Skeleton) -> None:
    """Set every pose bone from one core LocalPose (J,·) (for playback); rotation modes are respected."""
    rest_t, rest_q = blender_rest(armature_obj, skeleton)
    translation = to_basis_translation(local_pose.translations, rest_t, rest_q)
    rotation = to_basis_rotation(local_pose.rotations, rest_q)
    scale = np.asarray(local_pose.scales, dtype=np.float64)
    bones = armature_obj.pose.bones
    order = np.array([bones.find(n) for n in skeleton.names])
    count = len(bones)
    loc = np.zeros((count, 3), dtype=np.float32)
    quat = np.tile(np.array([1.0, 0.0, 0.0, 0.0], dtype=np.float32), (count, 1))
    scl = np.ones((count, 3), dtype=np.float32)
    loc[order] = translation
    quat[order] = xyzw_to_wxyz(rotation)
    scl[order] = scale
    bones.foreach_set("location", loc.reshape(-1))
    bones.foreach_set("rotation_quaternion", quat.reshape(-1))
    bones.foreach_set("scale", scl.reshape(-1))
    modes = [pb.rotation_mode for pb in bones]
    euler = np.zeros((count, 3), dtype=np.float32)
    if any(m not in ("QUATERNION", "AXIS_ANGLE") for m in modes):
        xyzw = np.empty((count, 4))
        xyzw[order] = rotation
        for mode in set(modes) - {"QUATERNION", "AXIS_ANGLE"}:
            rows = np.array([i for i, m in enumerate(modes) if m == mode])
            euler[rows] = quat_to_euler(xyzw[rows], mode)
        bones.foreach_set("rotation_euler", euler.reshape(-1))
    for i, mode in enumerate(modes):
        if mode == "AXIS_ANGLE":  # rare; per bone
            bones[i].rotation_axis_angle = _axis_angle_wxyz(quat[i])
    armature_obj.update_tag()


def _axis_angle_wxyz(q_wxyz):
    w, x, y, z = (float(v) for v in q_wxyz)
    angle = 2.0 * np.arccos(np.clip(w, -1.0, 1.0))
    s = np.sqrt(max(1.0 - w * w, 0.0))
    axis = (x / s, y / s, z / s) if s > 1e-12 else (0.0, 1.0, 0.0)
    return (angle, *axis)
