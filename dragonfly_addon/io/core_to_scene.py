"""Core model -> Blender scene: armature, skinned mesh, materials and one action per take.

Blender bones are rigid at rest, so each bone's rest (``matrix_local``) is the rigid part of the core's bind
matrix ``inverse_bind^-1``; Blender then skins with ``pose_matrix @ matrix_local^-1`` exactly as the core does with
``to_root @ inverse_bind``. Pose channels are relative to the Blender rest: ``basis = rest_local^-1 @ core_local``
(a rigid map, so translation, rotation and tangents convert linearly and keys stay keys). Bones the take does not
animate but whose core rest differs from the Blender rest get constant keys, so the action plays the core pose.

Interpolation: STEP -> CONSTANT, LINEAR -> LINEAR, CUBICSPLINE -> BEZIER with handles at 1/3 of each segment
(exactly glTF's Hermite curve), NEAREST -> CONSTANT keys at the midpoints. Blender lerps quaternion components
where the core slerps: a LINEAR rotation channel whose lerp strays more than ``slerp_tolerance`` (radians, default
:data:`SLERP_TOLERANCE` = 1e-4) from the slerp is written as BEZIER keys at the same times whose handles are slerp's
own end tangents (a cubic arc: 1.4e-6 rad off on a 34 degree segment, 1e-4 on an 80 degree one); only segments the
arc cannot follow within the tolerance get slerp keys between. ``slerp_tolerance=None`` writes plain LINEAR keys.

Every action records the take it was written from (:func:`mark_action`: loop mode, start, duration, metadata and, per
rotation, a fingerprint of the keys written and which are the take's own), so ``scene_to_core.action_to_take``
returns the take's own keys and framing for everything not edited in Blender since.
"""

from __future__ import annotations

import numpy as np

from ..core import AnimatedModel, Interpolation, LocalPose, LoopMode, Skeleton, Take
from ..core.errors import DragonflyError
from ..core.pose import bind_pose
from ..core.transforms import compose, decompose, quat_conjugate, quat_multiply, quat_rotate, quat_to_euler, slerp
from .blender_math import matrices_from_blender_buffer, xyzw_to_wxyz
from .animation import SLERP_TOLERANCE, armature_action_slot, armature_channelbag, mark_action, take_to_action  # noqa: F401
from .curves import LOOP_PROPERTY, MARK_VERSION, TAKE_PROPERTY, curves_fingerprint, piece_fractions

_CONSTANT, _LINEAR, _BEZIER = 0, 1, 2
_FREE = 0
#: Default bound (radians) on Blender's component lerp of quaternion keys vs the core's slerp, between keys: 1e-4 rad
#: (0.006 degree, 1e-4 of a bone's length at its tip). nlerp differs from slerp by about 2e-5 rad on a 10 degree
#: segment and 1.7e-4 rad on a 20 degree one, so only segments over ~17 degrees get extra keys.


def _bone_lengths(bind: np.ndarray, parents: np.ndarray) -> np.ndarray:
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


def _blender_rest_local(armature_obj, skeleton: Skeleton) -> np.ndarray:
    """Blender rest local matrices (J, 4, 4) in skeleton order: ``parent.matrix_local^-1 @ bone.matrix_local``."""
    bones = armature_obj.data.bones
    flat = np.empty(16 * len(bones), dtype=np.float32)
    bones.foreach_get("matrix_local", flat)
    matrix_local = matrices_from_blender_buffer(flat, len(bones))
    try:
        order = np.array([bones.find(name) for name in skeleton.names])
    except Exception:  # noqa: BLE001
        order = None
    if order is None or np.any(order < 0):
        missing = [n for n in skeleton.names if bones.find(n) < 0]
        raise DragonflyError(f"armature {armature_obj.name!r} has no bone {missing[0]!r}")
    ml = matrix_local[order]
    parents = skeleton.parents
    parent_matrix = np.where((parents >= 0)[:, None, None], ml[np.maximum(parents, 0)], np.eye(4))
    return np.linalg.inv(parent_matrix) @ ml


def _basis_converter(armature_obj, skeleton: Skeleton):
    """(rest_t, rest_q) of the Blender rest, for ``basis = rest^-1 @ core_local`` per bone."""
    rest = _blender_rest_local(armature_obj, skeleton)
    t, q, _ = decompose(rest)
    return t, q


def _to_basis_translation(values, rest_t, rest_q):
    return quat_rotate(quat_conjugate(rest_q), np.asarray(values) - rest_t)


def _to_basis_rotation(values, rest_q):
    return quat_multiply(quat_conjugate(rest_q), values)


def _channelbag_for(action, slot):
    if not action.layers:
        layer = action.layers.new("Layer")
    else:
        layer = action.layers[0]
    strip = layer.strips[0] if layer.strips else layer.strips.new(type="KEYFRAME")
    return strip.channelbag(slot, ensure=True)


def _slot_for(action, armature_obj):
    for slot in action.slots:
        if slot.target_id_type == "OBJECT" and (armature_obj in slot.users()
                                                or slot.identifier == "OB" + armature_obj.name):
            return slot
    return action.slots.new(id_type="OBJECT", name=armature_obj.name)


def _lerp_within(values, tolerance) -> bool:
    """True when Blender's component lerp of the quaternion keys ``values`` (K, 4), taken in one hemisphere, stays
    within ``tolerance`` radians of the core's slerp on every segment."""
    from .curves import linear_quaternion_deviation

    if len(values) < 2:
        return True
    dot = np.abs(np.einsum("ki,ki->k", values[:-1], values[1:]))
    # the difference grows with the segment angle (like omega^3): measure it once on the widest segment
    big = float(np.arccos(np.clip(dot, -1.0, 1.0)).max())
    if big < 1e-4:
        return True
    return linear_quaternion_deviation(np.array([[1.0, 0.0, 0.0, 0.0], [np.cos(big), np.sin(big), 0.0, 0.0]])) \
        <= tolerance


def _hermite_arc_error(omega: np.ndarray, samples: int = 33) -> np.ndarray:
    """Rotation angle (radians) between slerp over a quaternion angle ``omega`` (K,) and the cubic Hermite through
    its ends with slerp's end tangents, component-wise then normalised (what Blender plays of BEZIER keys)."""
    omega = np.asarray(omega, dtype=np.float64)[:, None]
    u = np.linspace(0.0, 1.0, samples)[None, :]
    h10, h01, h11 = u ** 3 - 2 * u ** 2 + u, -2 * u ** 3 + 3 * u ** 2, u ** 3 - u ** 2
    h00 = 1.0 - h01
    # in the plane of the arc: a = (1, 0), b = (cos w, sin w), tangents w * (0, 1) and w * (-sin w, cos w)
    x = h00 + h01 * np.cos(omega) - h11 * omega * np.sin(omega)
    y = h10 * omega + h01 * np.sin(omega) + h11 * omega * np.cos(omega)
    return 2.0 * np.abs(np.arctan2(y, x) - u * omega).max(axis=1)


def _slerp_as_bezier(times, values, tolerance):
    """LINEAR (slerp) quaternion keys as Blender BEZIER keys: per segment a component-wise cubic Hermite with
    slerp's own end tangents, which Blender plays within ``tolerance`` radians of the slerp for segments up to
    ~80 degrees at 1e-4 rad (the error grows like angle^5, nlerp's like angle^3), so the keys stay the take's own;
    longer segments get slerp keys between. Returns ``(times, values, in_tangents/s, out_tangents/s, keep)``.
    """
    q = np.asarray(values, dtype=np.float64)
    flips = np.concatenate([[False], np.einsum("ki,ki->k", q[1:], q[:-1]) < 0])  # one hemisphere: short arcs
    q = np.where((np.cumsum(flips) % 2 == 1)[:, None], -q, q)
    keep = None
    omega = np.arccos(np.clip(np.einsum("ki,ki->k", q[:-1], q[1:]), -1.0, 1.0))
    error = _hermite_arc_error(omega)
    if np.any(error > tolerance):
        pieces = np.ones(len(omega), dtype=np.int64)
        for _ in range(12):  # a few rounds over segments only (the error falls like pieces^-5)
            over = _hermite_arc_error(omega / pieces) > tolerance
            if not over.any():
                break
            pieces[over] = np.minimum(256, np.ceil(pieces[over] * np.maximum(
                (_hermite_arc_error(omega[over] / pieces[over]) / tolerance) ** 0.2, 1.01))).astype(np.int64)
        seg = np.repeat(np.arange(len(omega)), pieces)
        local = piece_fractions(pieces)
        times = np.concatenate([times[:-1][seg] + (times[1:] - times[:-1])[seg] * local, times[-1:]])
        q = np.concatenate([slerp(q[:-1][seg], q[1:][seg], local[:, None]), q[-1:]])
        flips = np.concatenate([[False], np.einsum("ki,ki->k", q[1:], q[:-1]) < 0])
        q = np.where((np.cumsum(flips) % 2 == 1)[:, None], -q, q)
        keep = np.concatenate([[0], np.cumsum(pieces)])
        omega = np.arccos(np.clip(np.einsum("ki,ki->k", q[:-1], q[1:]), -1.0, 1.0))
    a, b = q[:-1], q[1:]
    dt = np.diff(times)[:, None]
    sin = np.sin(omega)[:, None]
    cos = np.cos(omega)[:, None]
    small = sin < 1e-9
    rate = np.where(small, 1.0, omega[:, None] / np.where(small, 1.0, sin)) / dt
    start = np.where(small, b - a, b - a * cos) * rate  # d slerp / dt at the segment's start
    end = np.where(small, b - a, b * cos - a) * rate  # ... and at its end
    out_t = np.concatenate([start, end[-1:]])
    in_t = np.concatenate([start[:1], end])
    return times, q, in_t, out_t, keep


def _fill_curve(bag, data_path, index, group, frames, values, interpolation, left=None, right=None):
    curve = bag.fcurves.find(data_path, index=index)
    if curve is None:
        curve = bag.fcurves.new(data_path, index=index, group_name=group)
    else:
        curve.keyframe_points.clear()
    count = len(frames)
    points = curve.keyframe_points
    points.add(count)
    co = np.empty((count, 2), dtype=np.float32)
    co[:, 0] = frames
    co[:, 1] = values
    points.foreach_set("co", co.reshape(-1))
    points.foreach_set("interpolation", np.full(count, interpolation, dtype=np.int32))
    if left is not None:
        points.foreach_set("handle_left_type", np.full(count, _FREE, dtype=np.int32))
        points.foreach_set("handle_right_type", np.full(count, _FREE, dtype=np.int32))
        points.foreach_set("handle_left", np.ascontiguousarray(left, dtype=np.float32).reshape(-1))
        points.foreach_set("handle_right", np.ascontiguousarray(right, dtype=np.float32).reshape(-1))
    curve.update()
    return curve


def _channel_keys(channel, fps, slerp_tolerance, is_rotation):
    """(frames, values, in_tangents/s, out_tangents/s, blender interpolation, keep) of a core channel.

    ``keep`` indexes the channel's own keys among the written ones when slerp keys were added (else None).
    """
    times = channel.times
    values = channel.values
    mode = channel.interpolation
    if mode == Interpolation.CUBICSPLINE:
        return times * fps, values, channel.in_tangents, channel.out_tangents, _BEZIER, None
    if mode == Interpolation.STEP:
        return times * fps, values, None, None, _CONSTANT, None
    if mode == Interpolation.NEAREST:
        mid = np.concatenate([times[:1], 0.5 * (times[:-1] + times[1:])])
        return mid * fps, values, None, None, _CONSTANT, None
    keep = None
    if is_rotation and slerp_tolerance is not None and len(times) > 1:
        if _lerp_within(values, slerp_tolerance):  # Blender's lerp is close enough
            return times * fps, values, None, None, _LINEAR, None
        times, values, in_t, out_t, keep = _slerp_as_bezier(times, values, slerp_tolerance)
        return times * fps, values, in_t, out_t, _BEZIER, keep
    return times * fps, values, None, None, _LINEAR, keep


def pose_armature(armature_obj, local_pose: LocalPose, skeleton: Skeleton) -> None:
    """Set every pose bone from one core LocalPose (J,·) (for playback); rotation modes are respected."""
    rest_t, rest_q = _basis_converter(armature_obj, skeleton)
    translation = _to_basis_translation(local_pose.translations, rest_t, rest_q)
    rotation = _to_basis_rotation(local_pose.rotations, rest_q)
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


def _build_armature(context, model: AnimatedModel, name: str, collection, warnings: list[str]):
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


def _build_materials(model: AnimatedModel):
    import bpy

    out = []
    for material in model.materials:
        blender = bpy.data.materials.new(material.name)
        blender.diffuse_color = material.diffuse
        blender.specular_intensity = float(np.mean(material.specular))
        blender.roughness = float(np.clip(1.0 - material.specular_power / 128.0, 0.0, 1.0))
        if blender.node_tree is None:  # Blender < 5 creates materials without nodes
            blender.use_nodes = True
        bsdf = next((n for n in blender.node_tree.nodes if n.type == "BSDF_PRINCIPLED"), None)
        if bsdf is not None:
            bsdf.inputs["Base Color"].default_value = material.diffuse
            if material.image:
                image = bpy.data.images.new(material.texture or material.name, 1, 1)
                image.pack(data=material.image, data_len=len(material.image))
                image.source = "FILE"
                node = blender.node_tree.nodes.new("ShaderNodeTexImage")
                node.image = image
                blender.node_tree.links.new(node.outputs["Color"], bsdf.inputs["Base Color"])
        out.append(blender)
    return out


def _build_mesh(context, model: AnimatedModel, armature_obj, name: str, collection, materials):
    import bpy

    g = model.geometry
    mesh = bpy.data.meshes.new(name)
    v, t = g.vertex_count, g.triangle_count
    mesh.vertices.add(v)
    mesh.vertices.foreach_set("co", g.positions.astype(np.float32).reshape(-1))
    mesh.loops.add(3 * t)
    mesh.loops.foreach_set("vertex_index", g.indices.astype(np.int32).reshape(-1))
    mesh.polygons.add(t)
    mesh.polygons.foreach_set("loop_start", np.arange(0, 3 * t, 3, dtype=np.int32))
    for material in materials:
        mesh.materials.append(material)
    if materials and t:
        mesh.polygons.foreach_set("material_index", g.material_indices[g.indices[:, 0]].astype(np.int32))
    corner = g.indices.reshape(-1)
    for k, uv in enumerate((g.uv0, g.uv1)):
        if uv is not None:
            layer = mesh.uv_layers.new(name=f"UVMap{'' if k == 0 else '.001'}")
            layer.uv.foreach_set("vector", uv[corner].astype(np.float32).reshape(-1))
    mesh.update()
    mesh.validate(clean_customdata=False)
    if g.normals is not None and len(mesh.vertices) == v:
        mesh.normals_split_custom_set_from_vertices(g.normals.astype(np.float32))
    obj = bpy.data.objects.new(name, mesh)
    collection.objects.link(obj)
    obj.parent = armature_obj
    joints, weights = g.all_influences()
    weights = g.normalized_weights() if g.extra_joints is None else weights / np.where(
        weights.sum(1, keepdims=True) > 1e-4, weights.sum(1, keepdims=True), np.inf)
    for bone, bone_name in enumerate(model.skeleton.names):
        column = np.where(joints == bone, weights, 0.0).sum(axis=1)
        if not np.any(column > 0):
            continue
        attribute = mesh.attributes.new("dragonfly_weight", "FLOAT", "POINT")
        attribute.data.foreach_set("value", column.astype(np.float32))
        mesh.attributes.active = attribute
        with context.temp_override(object=obj, active_object=obj):
            bpy.ops.geometry.attribute_convert(mode="VERTEX_GROUP")
        obj.vertex_groups[-1].name = bone_name
    modifier = obj.modifiers.new("Armature", "ARMATURE")
    modifier.object = armature_obj
    return obj


def model_to_scene(context, model: AnimatedModel, *, name: str | None = None, collection=None,
                   warnings: list[str] | None = None, slerp_tolerance: float | None = SLERP_TOLERANCE):
    """Build ``model`` in Blender: armature, skinned mesh (vertex groups + Armature modifier), materials and one
    action per take (the first assigned through its slot, the others kept with a fake user). Returns the armature.

    On any failure every datablock created so far is removed, so the .blend is never left half-changed.
    """
    import bpy

    name = name or model.name or "Dragonfly"
    collection = collection if collection is not None else context.scene.collection
    warnings = warnings if warnings is not None else []
    fps = context.scene.render.fps / context.scene.render.fps_base
    before = {kind: set(getattr(bpy.data, kind)) for kind in ("objects", "armatures", "meshes", "materials",
                                                             "actions", "images")}
    try:
        armature_obj, _ = _build_armature(context, model, name, collection, warnings)
        materials = _build_materials(model)
        if model.geometry is not None and model.geometry.vertex_count:
            _build_mesh(context, model, armature_obj, f"{name}_mesh", collection, materials)
        anim = armature_obj.animation_data_create()
        for i, take in enumerate(model.takes):
            action = take_to_action(armature_obj, take, model.skeleton, fps, slerp_tolerance=slerp_tolerance)
            action.name = take.name
            if i == 0:
                anim.action = action
                anim.action_slot = armature_action_slot(armature_obj, action)
            else:
                action.use_fake_user = True
        context.view_layer.objects.active = armature_obj
    except Exception:
        for kind, old in before.items():
            collection_data = getattr(bpy.data, kind)
            for block in [b for b in collection_data if b not in old]:
                collection_data.remove(block)
        raise
    return armature_obj
