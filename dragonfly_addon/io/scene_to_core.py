"""Blender scene -> core model: an armature, the meshes it deforms and its actions become one AnimatedModel.

Spaces: everything is in the armature's object space. A bone's rest local transform is
``parent.matrix_local^-1 @ bone.matrix_local``; pose channels (location, rotation, scale) are relative to the rest,
so the core local transform is ``rest_local @ TRS(channels)``. Because Blender bones are rigid at rest, the core's
translation is ``rest_t + R_rest @ location``, its rotation ``q_rest * q_channel`` and its scale the channel's scale:
both maps are linear, so keys and tangents convert exactly.

Curves the core represents exactly (see :mod:`.curves`) become tracks key for key; Blender's linear quaternion
curves (component-wise lerp, then normalise) become core LINEAR when that differs from slerp by less than
``bake_tolerance`` radians, otherwise a CUBICSPLINE whose tangents are the slopes (the core then normalises a linear
blend too, which is exactly what Blender does). Euler / axis-angle curves, easing modes, free Bezier handles,
F-curve modifiers, bone constraints and drivers are baked at every frame (and every key) and then reduced.

Weights follow Blender's Armature modifier (and the core's rule in :mod:`dragonfly_addon.core.model`): only vertex
groups named after deforming bones count, weights are divided by their sum, and a vertex whose sum is <= 1e-4 keeps
its rest position. All influences are kept (the 4 strongest in ``joints``/``weights``, the rest in the extra sets).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..core import AnimatedModel, Channel, Geometry, Interpolation, LoopMode, Material, Skeleton, Take, Track
from ..core.errors import DragonflyError
from ..core.transforms import compose, decompose, euler_to_quat, quat_multiply, quat_normalize, quat_rotate
from . import curves as fc
from .blender_math import matrices_from_blender_buffer, scene_fps, shear_and_scale, wxyz_to_xyzw, xyzw_to_wxyz

_KIND_TO_INTERPOLATION = {fc.KIND_STEP: Interpolation.STEP, fc.KIND_LINEAR: Interpolation.LINEAR,
                          fc.KIND_CUBIC: Interpolation.CUBICSPLINE}


@dataclass
class ConversionReport:
    """What :func:`armature_to_model` did: warnings, baked takes, and where each core vertex came from."""

    warnings: list[str] = field(default_factory=list)
    baked_takes: list[str] = field(default_factory=list)
    skipped_actions: list[str] = field(default_factory=list)
    meshes: list[str] = field(default_factory=list)  #: mesh objects merged, in order
    vertex_object: np.ndarray | None = None  #: (V,) index into ``meshes`` of each core vertex
    vertex_source: np.ndarray | None = None  #: (V,) that object's vertex index of each core vertex
    skinning_method: str = "linear"  #: "dual_quaternion" when an Armature modifier preserves volume
    fps: float = 24.0

    def warn(self, message: str) -> None:
        self.warnings.append(message)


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


# --- skeleton ------------------------------------------------------------------------------------------------

def _bone_matrices(armature_data) -> np.ndarray:
    bones = armature_data.bones
    flat = np.empty(16 * len(bones), dtype=np.float32)
    bones.foreach_get("matrix_local", flat)
    return matrices_from_blender_buffer(flat, len(bones))


def skeleton_from_armature(armature_obj) -> tuple[Skeleton, np.ndarray]:
    """The rest skeleton in armature space, and ``order`` (core bone i is Blender bone ``order[i]``)."""
    bones = armature_obj.data.bones
    if len(bones) == 0:
        raise DragonflyError(f"armature {armature_obj.name!r} has no bones")
    names = [b.name for b in bones]
    index = {name: i for i, name in enumerate(names)}
    parents = np.array([index[b.parent.name] if b.parent is not None else -1 for b in bones], dtype=np.int64)
    matrix_local = _bone_matrices(armature_obj.data)
    parent_matrix = np.where((parents >= 0)[:, None, None], matrix_local[np.maximum(parents, 0)], np.eye(4))
    rest_local = np.linalg.inv(parent_matrix) @ matrix_local
    translations, rotations, _ = decompose(rest_local)
    skeleton, order = Skeleton.from_unordered(
        names, parents, rest_translations=translations, rest_rotations=rotations,
        rest_scales=np.ones((len(names), 3)), inverse_bind=np.linalg.inv(matrix_local))
    return skeleton, order


# --- geometry ------------------------------------------------------------------------------------------------

def deformed_meshes(armature_obj, scene, report: ConversionReport | None = None) -> list:
    """Mesh objects of ``scene`` deformed by ``armature_obj``: an enabled Armature modifier, armature parenting, or
    parenting to one of its bones (converted as rigid skinning: every vertex weighted 1 to that bone)."""
    found = []
    for obj in scene.objects:
        if obj.type != "MESH":
            continue
        modifiers = [m for m in obj.modifiers if m.type == "ARMATURE" and m.object == armature_obj]
        legacy_parent = obj.parent == armature_obj and obj.parent_type == "ARMATURE"
        bone_parent = (obj.parent == armature_obj and obj.parent_type == "BONE"
                       and obj.parent_bone in armature_obj.data.bones)
        if not modifiers and not legacy_parent and not bone_parent:
            continue
        if modifiers and not any(m.show_viewport for m in modifiers):
            if report is not None:
                report.warn(f"mesh {obj.name!r}: its Armature modifier is disabled; mesh not converted")
            continue
        found.append(obj)
    return found


def _mesh_influences(obj, mesh, bone_index: dict[str, int], report: ConversionReport):
    """Per-vertex (bone, weight) pairs as flat arrays: vertex ids, core bone ids, weights.

    Blender 5.0 has no bulk (foreach_get) access to deform weights, so this is the one per-vertex loop of the
    bridge: a flat comprehension over ``vertex.groups`` (about 0.3 s per 100k vertices).
    Checked in 5.0.1: vertex groups are not in ``mesh.attributes``, nor in the evaluated mesh's; a Geometry Nodes
    modifier storing each group as a named float attribute (one Store Named Attribute per group, then one
    ``foreach_get`` each) reads the same weights but took 0.43 s against this loop's 0.33 s (100k vertices,
    64 groups, 4 weights each), as it copies a dense (groups, vertices) array, so the loop stays.
    """
    group_to_bone = np.full(max(len(obj.vertex_groups), 1), -1, dtype=np.int64)
    for group in obj.vertex_groups:
        bone = bone_index.get(group.name)
        if bone is not None:
            group_to_bone[group.index] = bone
    if not np.any(group_to_bone >= 0):
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    counts = np.fromiter((len(v.groups) for v in mesh.vertices), dtype=np.int64, count=len(mesh.vertices))
    total = int(counts.sum())
    pairs = np.fromiter((x for v in mesh.vertices for g in v.groups for x in (g.group, g.weight)),
                        dtype=np.float64, count=2 * total).reshape(total, 2)
    vertex = np.repeat(np.arange(len(counts)), counts)
    group = pairs[:, 0].astype(np.int64)
    bone = np.where(group < len(group_to_bone), group_to_bone[np.minimum(group, len(group_to_bone) - 1)], -1)
    keep = (bone >= 0) & (pairs[:, 1] > 0)
    return vertex[keep], bone[keep], pairs[keep, 1]


def _pack_influences(vertex_count: int, vertex, bone, weight):
    """(V, 4k) joints and weights, strongest first, from flat (vertex, bone, weight) triples."""
    if len(vertex) == 0:
        return np.zeros((vertex_count, 4), np.int32), np.zeros((vertex_count, 4))
    order = np.lexsort((-weight, vertex))
    vertex, bone, weight = vertex[order], bone[order], weight[order]
    counts = np.bincount(vertex, minlength=vertex_count)
    width = max(4, int(-(-counts.max() // 4) * 4))
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(len(vertex)) - starts[vertex]
    joints = np.zeros((vertex_count, width), np.int32)
    weights = np.zeros((vertex_count, width))
    joints[vertex, slot] = bone
    weights[vertex, slot] = weight
    return joints, weights


def _material_from_blender(material) -> Material:
    if material is None:
        return Material(name="default")
    diffuse = tuple(material.diffuse_color)
    texture, image = "", None
    specular = (material.specular_intensity,) * 3
    power = (1.0 - material.roughness) * 128.0
    if material.node_tree is not None:
        for node in material.node_tree.nodes:
            if node.type == "BSDF_PRINCIPLED":
                color = node.inputs["Base Color"]
                if not color.is_linked:
                    diffuse = tuple(color.default_value)
                for link in color.links:
                    source = link.from_node
                    if source.type == "TEX_IMAGE" and source.image is not None:
                        texture = source.image.name
                        if source.image.packed_file is not None:
                            image = bytes(source.image.packed_file.data)
                break
    return Material(name=material.name, diffuse=diffuse, specular=specular, specular_power=power,
                    texture=texture, image=image)


def geometry_from_meshes(armature_obj, meshes: list, skeleton: Skeleton, report: ConversionReport):
    """Merge ``meshes`` into one triangulated core Geometry in armature space, and the materials it uses."""
    bone_index = {name: i for i, name in enumerate(skeleton.names)}
    deforming = {b.name for b in armature_obj.data.bones if b.use_deform}
    bone_index = {name: i for name, i in bone_index.items() if name in deforming}
    import bpy

    depsgraph = bpy.context.evaluated_depsgraph_get()  # evaluated matrices: what the Armature modifier uses

    def world(obj):
        return np.array(obj.evaluated_get(depsgraph).matrix_world, dtype=np.float64)

    to_armature = np.linalg.inv(world(armature_obj))
    materials: list[Material] = []
    material_slot: dict = {}
    parts = []
    vertex_offset = 0
    for mesh_number, obj in enumerate(meshes):
        mesh = obj.data
        _check_modifiers(obj, armature_obj, report)
        v_count = len(mesh.vertices)
        if v_count == 0:
            report.warn(f"mesh {obj.name!r} has no vertices; skipped")
            continue
        matrix = to_armature @ world(obj)
        rigid_bone = None
        if (obj.parent == armature_obj and obj.parent_type == "BONE"
                and not any(m.type == "ARMATURE" for m in obj.modifiers)):
            # The object follows the posed bone: take it back to the rest pose, then skin it rigidly to the bone.
            rigid_bone = obj.parent_bone
            evaluated_bone = armature_obj.evaluated_get(depsgraph).pose.bones[rigid_bone]
            matrix = (np.array(armature_obj.data.bones[rigid_bone].matrix_local, dtype=np.float64)
                      @ np.linalg.inv(np.array(evaluated_bone.matrix, dtype=np.float64)) @ matrix)
        shear, non_uniform = shear_and_scale(matrix[:3, :3])
        if shear > 1e-6 or non_uniform:
            report.warn(f"mesh {obj.name!r}: object transform has {'shear' if shear > 1e-6 else 'non-uniform scale'}"
                        "; baked into the vertices (normals use the inverse transpose)")
        if np.linalg.det(matrix[:3, :3]) < 0:
            report.warn(f"mesh {obj.name!r}: object transform is mirrored (negative scale); triangles flipped")
        co = np.empty(3 * v_count, dtype=np.float32)
        mesh.vertices.foreach_get("co", co)
        co = co.reshape(-1, 3).astype(np.float64)
        mesh.calc_loop_triangles()
        t_count = len(mesh.loop_triangles)
        tri_loops = np.empty(3 * t_count, dtype=np.int32)
        mesh.loop_triangles.foreach_get("loops", tri_loops)
        tri_material = np.empty(t_count, dtype=np.int32)
        mesh.loop_triangles.foreach_get("material_index", tri_material)
        loop_count = len(mesh.loops)
        loop_vertex = np.empty(loop_count, dtype=np.int32)
        mesh.loops.foreach_get("vertex_index", loop_vertex)
        normals = np.empty(3 * loop_count, dtype=np.float32)
        mesh.corner_normals.foreach_get("vector", normals)
        normals = normals.reshape(-1, 3).astype(np.float64)
        uvs = []
        for layer in list(mesh.uv_layers)[:2]:
            uv = np.empty(2 * loop_count, dtype=np.float32)
            layer.uv.foreach_get("vector", uv)
            uvs.append(uv.reshape(-1, 2).astype(np.float64))
        if len(mesh.uv_layers) > 2:
            report.warn(f"mesh {obj.name!r}: {len(mesh.uv_layers)} UV maps, only the first two are kept")
        # Global material index of each of this mesh's slots (deduplicated by material datablock).
        slot_to_global = []
        slots = list(mesh.materials) or [None]
        for material in slots:
            key = material.name if material is not None else f"\0{obj.name}"
            if key not in material_slot:
                material_slot[key] = len(materials)
                materials.append(_material_from_blender(material) if material is not None
                                 else Material(name=f"{obj.name} (no material)"))
            slot_to_global.append(material_slot[key])
        slot_to_global = np.asarray(slot_to_global, dtype=np.int64)
        corner_loop = tri_loops
        corner_vertex = loop_vertex[corner_loop]
        corner_material = slot_to_global[np.clip(np.repeat(tri_material, 3), 0, len(slot_to_global) - 1)]
        attributes = np.concatenate([corner_material[:, None].astype(np.float64)]
                                    + [uv[corner_loop] for uv in uvs], axis=1)
        first, inverse = split_corners(corner_vertex, attributes, normals[corner_loop], v_count)
        new_vertex = corner_vertex[first]
        positions = co[new_vertex] @ matrix[:3, :3].T + matrix[:3, 3]
        normal_matrix = np.linalg.inv(matrix[:3, :3]).T
        new_normals = normals[corner_loop[first]] @ normal_matrix.T
        new_normals /= np.maximum(np.linalg.norm(new_normals, axis=1, keepdims=True), 1e-300)
        triangles = inverse.reshape(-1, 3).astype(np.int64)
        if np.linalg.det(matrix[:3, :3]) < 0:
            triangles = triangles[:, ::-1].copy()
        if rigid_bone is not None:
            vertex = np.arange(v_count)
            bone = np.full(v_count, skeleton.names.index(rigid_bone))
            weight = np.ones(v_count)
            report.warn(f"mesh {obj.name!r} is parented to bone {rigid_bone!r}: converted as rigid skinning")
        else:
            vertex, bone, weight = _mesh_influences(obj, mesh, bone_index, report)
        joints, weights = _pack_influences(v_count, vertex, bone, weight)
        totals = weights.sum(axis=1)
        if not len(vertex):
            report.warn(f"mesh {obj.name!r} has no weights for deforming bones of {armature_obj.name!r}: "
                        f"its {v_count} vertices keep their rest position")
        else:
            unweighted = int(np.count_nonzero(totals <= 1e-4))
            if unweighted:
                report.warn(f"mesh {obj.name!r}: {unweighted} of {v_count} vertices have no weight (sum <= 1e-4) "
                            "and keep their rest position, as in Blender")
        more = int(np.count_nonzero(np.count_nonzero(weights, axis=1) > 4))
        if more:
            report.warn(f"mesh {obj.name!r}: {more} vertices have more than 4 influences; kept in extra sets")
        # Normalise as Blender's modifier does; vertices with a sum <= 1e-4 stay unweighted (zero).
        safe = np.where(totals > 1e-4, totals, 1.0)[:, None]
        weights = np.where(totals[:, None] > 1e-4, weights / safe, 0.0)
        part = {
            "positions": positions, "normals": new_normals, "indices": triangles + vertex_offset,
            "joints": joints[new_vertex], "weights": weights[new_vertex],
            "material": corner_material[first], "object": np.full(len(first), mesh_number),
            "source": new_vertex, "uvs": [uv[corner_loop[first]] for uv in uvs],
        }
        parts.append(part)
        report.meshes.append(obj.name)
        vertex_offset += len(first)
    if not parts:
        return None, materials
    width = max(p["joints"].shape[1] for p in parts)

    def widen(array, dtype):
        return np.pad(array, ((0, 0), (0, width - array.shape[1]))).astype(dtype)

    joints = np.concatenate([widen(p["joints"], np.int32) for p in parts])
    weights = np.concatenate([widen(p["weights"], np.float64) for p in parts])
    uv_sets = []
    for k in range(2):
        if any(len(p["uvs"]) > k for p in parts):
            uv_sets.append(np.concatenate([p["uvs"][k] if len(p["uvs"]) > k else np.zeros((len(p["source"]), 2))
                                           for p in parts]))
        else:
            uv_sets.append(None)
    report.vertex_object = np.concatenate([p["object"] for p in parts])
    report.vertex_source = np.concatenate([p["source"] for p in parts])
    geometry = Geometry(
        positions=np.concatenate([p["positions"] for p in parts]),
        indices=np.concatenate([p["indices"] for p in parts]),
        normals=np.concatenate([p["normals"] for p in parts]),
        uv0=uv_sets[0], uv1=uv_sets[1],
        joints=joints[:, :4], weights=weights[:, :4],
        extra_joints=joints[:, 4:] if width > 4 else None, extra_weights=weights[:, 4:] if width > 4 else None,
        material_indices=np.concatenate([p["material"] for p in parts]))
    return geometry, materials


def split_corners(corner_vertex: np.ndarray, attributes: np.ndarray, corner_normal: np.ndarray,
                  vertex_count: int) -> tuple[np.ndarray, np.ndarray]:
    """Core vertices from triangle corners: one per source vertex, split where corners differ.

    Corners of one vertex that differ in ``attributes`` (material, UVs: UV seams, material borders) or in normal
    by more than ~0.26 degrees (sharp edges; smaller differences are Blender's compressed custom normals) become
    separate vertices. Returns ``first`` (a corner of each new vertex, ordered by source vertex then corner) and
    ``inverse`` (the new vertex of each corner). Only the differing corners go through a sort.
    """
    corners = len(corner_vertex)
    reference_of_vertex = np.full(vertex_count, -1, dtype=np.int64)
    reference_of_vertex[corner_vertex[::-1]] = np.arange(corners - 1, -1, -1)  # the first corner of each vertex
    reference = reference_of_vertex[corner_vertex]
    same = np.all(attributes == attributes[reference], axis=1)
    same &= np.einsum("ci,ci->c", corner_normal, corner_normal[reference]) >= 1.0 - 1e-5
    owner = np.where(same, reference, -1)  # corners equal to their vertex's first corner share its vertex
    odd = np.flatnonzero(~same)
    if len(odd):
        key = np.concatenate([corner_vertex[odd, None].astype(np.float64), attributes[odd],
                              np.round(corner_normal[odd], 3)], axis=1)
        _, odd_first, odd_inverse = np.unique(_rows(key), return_index=True, return_inverse=True)
        owner[odd] = odd[odd_first][odd_inverse.reshape(-1)]
    first = np.unique(owner)  # representative corners, one per new vertex
    order = np.lexsort((first, corner_vertex[first]))
    first = first[order]
    new_index = np.empty(corners, dtype=np.int64)
    new_index[first] = np.arange(len(first))
    return first, new_index[owner]


def _rows(key: np.ndarray) -> np.ndarray:
    key = np.ascontiguousarray(key, dtype=np.float64)
    return key.view(np.dtype((np.void, key.dtype.itemsize * key.shape[1]))).reshape(-1)


def _check_modifiers(obj, armature_obj, report: ConversionReport) -> None:
    for modifier in obj.modifiers:
        if not modifier.show_viewport:
            continue
        if modifier.type == "ARMATURE" and modifier.object == armature_obj:
            if modifier.use_deform_preserve_volume:
                report.skinning_method = "dual_quaternion"
                report.warn(f"mesh {obj.name!r}: Armature modifier preserves volume; skin with "
                            "method='dual_quaternion' to match Blender")
            if modifier.use_bone_envelopes:
                report.warn(f"mesh {obj.name!r}: bone envelopes are not converted (vertex groups only)")
            if not modifier.use_vertex_groups:
                report.warn(f"mesh {obj.name!r}: Armature modifier ignores vertex groups; converted weights differ")
            if modifier.vertex_group:
                report.warn(f"mesh {obj.name!r}: Armature modifier mask group {modifier.vertex_group!r} ignored")
        else:
            report.warn(f"mesh {obj.name!r}: modifier {modifier.name!r} ({modifier.type}) is not converted")
    if obj.data.shape_keys is not None:
        report.warn(f"mesh {obj.name!r}: shape keys are not converted (basis positions used)")


# --- animation -----------------------------------------------------------------------------------------------

def _channelbag(action, slot):
    for layer in action.layers:
        for strip in layer.strips:
            bag = strip.channelbag(slot)
            if bag is not None:
                return bag
    return None


def action_slot_for(armature_obj, action):
    """The slot of ``action`` that animates ``armature_obj`` (the assigned one, else by name, else the first)."""
    anim = armature_obj.animation_data
    if anim is not None and anim.action == action and anim.action_slot is not None:
        return anim.action_slot
    object_slots = [s for s in action.slots if s.target_id_type in ("OBJECT", "UNSPECIFIED")]
    for slot in object_slots:
        if armature_obj in slot.users():
            return slot
    # other objects' slots are theirs: only unused slots are candidates for this armature
    object_slots = [s for s in object_slots if not s.users()]
    for slot in object_slots:
        if slot.identifier == "OB" + armature_obj.name:
            return slot
    for slot in object_slots:
        bag = _channelbag(action, slot)
        if bag is not None and any(c.data_path.startswith("pose.bones[") for c in bag.fcurves):
            return slot
    return None


def _bone_fcurves(armature_obj, action, slot) -> dict[tuple[str, int], object]:
    bag = _channelbag(action, slot) if slot is not None else None
    if bag is None:
        return {}
    return {(c.data_path, c.array_index): c for c in bag.fcurves if not c.mute and len(c.keyframe_points)}


def armature_actions(armature_obj) -> list:
    """Actions that animate bones of ``armature_obj``: the assigned one first, then the others in file order."""
    import bpy

    result = []
    anim = armature_obj.animation_data
    if anim is not None and anim.action is not None:
        result.append(anim.action)
    names = {f'pose.bones["{bpy.utils.escape_identifier(b.name)}"]' for b in armature_obj.data.bones}
    for action in bpy.data.actions:
        if action in result:
            continue
        slot = action_slot_for(armature_obj, action)
        if slot is None:
            continue
        curves = _bone_fcurves(armature_obj, action, slot)
        if any(path.rsplit(".", 1)[0] in names for path, _ in curves):
            result.append(action)
    return result


def _needs_evaluated_bake(armature_obj) -> str | None:
    """Why pose channels alone cannot give the pose (constraints, drivers, special inheritance), or None."""
    for pose_bone in armature_obj.pose.bones:
        active = [c for c in pose_bone.constraints if c.enabled and c.influence > 0]
        if active:
            return f"bone {pose_bone.name!r} has constraint {active[0].name!r}"
    for bone in armature_obj.data.bones:
        if bone.inherit_scale != "FULL" or not bone.use_inherit_rotation or not bone.use_local_location:
            return f"bone {bone.name!r} does not fully inherit its parent's transform"
    anim = armature_obj.animation_data
    if anim is not None and any(d.data_path.startswith("pose.bones[") for d in anim.drivers):
        return "the armature has drivers on pose bones"
    return None


def _frames_to_take_times(frames, fps):
    return np.asarray(frames, dtype=np.float64) / fps


def _adaptive_bake(frames: np.ndarray, evaluate, rotation: bool, tolerance: float,
                   max_pieces: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """Sample ``evaluate`` (frames -> (N, C) values) at ``frames``, adding sub-frame samples where the core's
    interpolation between samples (lerp, or slerp for xyzw quaternions) strays from Blender's curve by more than
    ``tolerance`` at the segment midpoint; the error falls with the square of the pieces, so one pass suffices."""
    values = evaluate(frames)
    if len(frames) < 2 or tolerance <= 0:
        return frames, values
    mid = 0.5 * (frames[:-1] + frames[1:])
    blender = evaluate(mid)
    if rotation:
        core = quat_normalize(_short_slerp_half(values[:-1], values[1:]))
        deviation = 2.0 * np.arccos(np.clip(np.abs(np.einsum("ki,ki->k", core, quat_normalize(blender))), 0.0, 1.0))
    else:
        deviation = np.linalg.norm(0.5 * (values[:-1] + values[1:]) - blender, axis=1)
    pieces = np.clip(np.ceil(np.sqrt(deviation / tolerance)), 1, max_pieces).astype(np.int64)
    if np.all(pieces == 1):
        return frames, values
    seg = np.repeat(np.arange(len(pieces)), pieces)
    local = fc.piece_fractions(pieces)
    frames = np.concatenate([frames[:-1][seg] + np.diff(frames)[seg] * local, frames[-1:]])
    return frames, evaluate(frames)


def _short_slerp_half(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    b = np.where((np.einsum("ki,ki->k", a, b) < 0)[:, None], -b, b)
    return a + b  # the normalised sum is the slerp midpoint


def _exact_or_baked(curves: list[fc.CurveData | None], defaults, tolerance: float = 1e-5, rotation: bool = False,
                    first_frame: float = 0.0) -> tuple[fc.ExactChannel | None, tuple | None]:
    present = [c for c in curves if c is not None]
    filled = [c if c is not None else fc.CurveData.constant(d) for c, d in zip(curves, defaults)]
    exact = fc.exact_channel(present) if present else None
    if exact is not None and len(present) != len(curves):
        frames = exact.frames
        values = np.stack([c.evaluate(frames)[0] for c in filled], axis=-1)
        tangents_out = tangents_in = None
        if exact.kind == fc.KIND_CUBIC:
            tangents_out = np.stack([c.evaluate(frames, "right")[1] for c in filled], axis=-1)
            tangents_in = np.stack([c.evaluate(frames, "left")[1] for c in filled], axis=-1)
        exact = fc.ExactChannel(exact.kind, frames, values, tangents_in, tangents_out)
    if not present:  # a value no curve animates: one key at the action's start
        frames = np.array([float(first_frame)])
        return fc.ExactChannel(fc.KIND_LINEAR, frames, np.asarray(defaults, dtype=np.float64)[None, :]), None
    if exact is not None:
        return exact, None
    if rotation:
        def evaluate(at):
            return wxyz_to_xyzw(np.stack([c.evaluate_blender(at) for c in filled], axis=-1))
    else:
        def evaluate(at):
            return np.stack([c.evaluate_blender(at) for c in filled], axis=-1)
    frames, values = _adaptive_bake(fc.bake_frames(present), evaluate, rotation, tolerance)
    return None, (frames, xyzw_to_wxyz(values) if rotation else values)


def action_to_take(armature_obj, action, skeleton: Skeleton, fps: float, *, bake_tolerance: float = 1e-5,
                   slot=None, report: ConversionReport | None = None, context=None, reduce_baked: bool = True) -> Take:
    """One take from ``action`` as it animates ``armature_obj`` (times in seconds = frame / fps).

    ``bake_tolerance`` is in radians for rotations and armature units for translation and scale: it bounds the
    slerp-vs-Blender difference accepted without baking and the key-frame reduction of baked channels
    (``reduce_baked=False`` keeps every baked sample: faster, since reduction dominates the cost of baking).
    """
    import bpy

    report = report if report is not None else ConversionReport(fps=fps)
    slot = slot if slot is not None else action_slot_for(armature_obj, action)
    curves = _bone_fcurves(armature_obj, action, slot)
    why = _needs_evaluated_bake(armature_obj)
    if why is not None:
        take = _bake_evaluated(armature_obj, action, slot, skeleton, fps, context or bpy.context, bake_tolerance,
                               report)
        report.warn(f"action {action.name!r}: baked from the evaluated pose because {why}")
        return _finish_baked(take, bake_tolerance, report, skeleton, reduce=reduce_baked)
    index = {name: i for i, name in enumerate(skeleton.names)}
    mark = _read_mark(action, fps, report)
    marked_channels = mark.get("channels", {}) if mark else {}
    tracks = []
    baked_channels: set[tuple[str, str]] = set()
    # Blender keeps the current value of a channel no action keys: part of what the assigned action plays.
    anim = armature_obj.animation_data
    use_current = anim is not None and anim.action == action
    # Baking samples tighter than the tolerance: errors of parent bones add up along chains.
    angle_tolerance = 0.1 * bake_tolerance
    first_frame = float(action.frame_range[0])
    length_tolerance = 0.1 * bake_tolerance * (skeleton.height() or 1.0)
    rest_t, rest_q = skeleton.rest_translations, skeleton.rest_rotations
    for pose_bone in armature_obj.pose.bones:
        name = pose_bone.name
        bone = index[name]
        base = f'pose.bones["{bpy.utils.escape_identifier(name)}"]'

        read: dict[str, list] = {}

        def get(prop, count, base=base, read=read):
            if prop not in read:
                found = [curves.get((f"{base}.{prop}", i)) for i in range(count)]
                read[prop] = [fc.CurveData.from_fcurve(c) if c is not None else None for c in found]
            return read[prop]

        rotation_prop = {"QUATERNION": "rotation_quaternion", "AXIS_ANGLE": "rotation_axis_angle"}.get(
            pose_bone.rotation_mode, "rotation_euler")
        for prop in ("location", rotation_prop, "scale"):
            for curve in get(prop, 4 if prop in ("rotation_quaternion", "rotation_axis_angle") else 3):
                if curve is not None and curve.linear_extrapolation:
                    report.warn(f"action {action.name!r}: bone {name!r} {prop} extrapolates linearly past its keys; "
                                "the core holds the end keys")
                    break
        channels = {}
        marked = marked_channels.get(name, {})
        loc = get("location", 3)
        current_loc = tuple(pose_bone.location) if use_current else (0.0, 0.0, 0.0)
        if pose_bone.bone.use_connect:  # Blender ignores the location of a connected bone
            if any(c is not None for c in loc):
                report.warn(f"action {action.name!r}: bone {name!r} is connected; its location keys have no effect "
                            "in Blender and are not converted")
            loc, current_loc = [None, None, None], (0.0, 0.0, 0.0)
        own = _marked_channel(marked.get("translation"), loc, fps,
                              lambda v, t=rest_t[bone], q=rest_q[bone]: t + quat_rotate(q, v))
        if own is not None:
            channels["translation"] = own
        elif any(c is not None for c in loc) or any(abs(x) > 0 for x in current_loc):
            exact, bake = _exact_or_baked(loc, current_loc, length_tolerance, first_frame=first_frame)
            channels["translation"] = _translation_channel(exact, bake, rest_t[bone], rest_q[bone], fps)
            if bake is not None:
                baked_channels.add((name, "translation"))
        scale = get("scale", 3)
        current_scale = tuple(pose_bone.scale) if use_current else (1.0, 1.0, 1.0)
        own = _marked_channel(marked.get("scale"), scale, fps, lambda v: v)
        if own is not None:
            channels["scale"] = own
        elif any(c is not None for c in scale) or any(x != 1.0 for x in current_scale):
            exact, bake = _exact_or_baked(scale, current_scale, 0.1 * bake_tolerance,
                                          first_frame=first_frame)
            channels["scale"] = _vector_channel(exact, bake, fps)
            if bake is not None:
                baked_channels.add((name, "scale"))
        mode = pose_bone.rotation_mode
        if mode == "QUATERNION":
            rot = get("rotation_quaternion", 4)
            current = tuple(pose_bone.rotation_quaternion) if use_current else (1.0, 0.0, 0.0, 0.0)
            own = _marked_channel(marked.get("rotation"), rot, fps,
                                  lambda v, q=rest_q[bone]: _rotation_from_basis(np.zeros(len(v)), wxyz_to_xyzw(v),
                                                                                 q, fps).values)
            if own is not None:
                channels["rotation"] = own
            elif any(c is not None for c in rot) or current != (1.0, 0.0, 0.0, 0.0):
                exact, bake = _exact_or_baked(rot, current, angle_tolerance, rotation=True,
                                              first_frame=first_frame)
                channel, was_baked = _quaternion_channel(exact, bake, rest_q[bone], fps, bake_tolerance)
                channels["rotation"] = channel
                if was_baked:
                    baked_channels.add((name, "rotation"))
        elif mode == "AXIS_ANGLE":
            rot = get("rotation_axis_angle", 4)
            current = tuple(pose_bone.rotation_axis_angle) if use_current else (0.0, 0.0, 1.0, 0.0)
            if any(c is not None for c in rot) or current[0] != 0.0:
                frames = fc.bake_frames([c for c in rot if c is not None] or [fc.CurveData.constant(0.0, first_frame)])
                filled = [c if c is not None else fc.CurveData.constant(d) for c, d in zip(rot, current)]

                def axis_angle(at, filled=filled):
                    angle_axis = np.stack([c.evaluate_blender(at) for c in filled], axis=-1)
                    axis = angle_axis[:, 1:]
                    norm = np.linalg.norm(axis, axis=1, keepdims=True)
                    axis = axis / np.where(norm > 0, norm, 1.0)
                    half = 0.5 * angle_axis[:, :1]
                    return np.concatenate([axis * np.sin(half), np.cos(half)], axis=1)

                frames, q = _adaptive_bake(frames, axis_angle, True, angle_tolerance)
                channels["rotation"] = _rotation_from_basis(frames, q, rest_q[bone], fps)
                baked_channels.add((name, "rotation"))
        else:
            rot = get("rotation_euler", 3)
            current = tuple(pose_bone.rotation_euler) if use_current else (0.0, 0.0, 0.0)
            if any(c is not None for c in rot) or any(x != 0.0 for x in current):
                frames = fc.bake_frames([c for c in rot if c is not None] or [fc.CurveData.constant(0.0, first_frame)])
                filled = [c if c is not None else fc.CurveData.constant(d) for c, d in zip(rot, current)]

                def euler(at, filled=filled, mode=mode):
                    return euler_to_quat(np.stack([c.evaluate_blender(at) for c in filled], axis=-1), mode)

                frames, q = _adaptive_bake(frames, euler, True, angle_tolerance)
                channels["rotation"] = _rotation_from_basis(frames, q, rest_q[bone], fps)
                baked_channels.add((name, "rotation"))
        if channels:
            tracks.append(Track(name, **channels))
    tracks.sort(key=lambda t: index[t.bone])
    take = _take_with_range(action, tracks, fps, mark)
    if baked_channels:
        return _finish_baked(take, bake_tolerance, report, skeleton, baked_channels, reduce=reduce_baked)
    return take


def _take_with_range(action, tracks, fps, mark: dict | None = None):
    """The take of ``tracks``: framing from Dragonfly's record on the action where Blender's settings still match it,
    else from the action's frame range (widened to the keys) and ``use_cyclic`` (REPEAT)."""
    first, last = (float(x) for x in action.frame_range)
    ranges = [t.time_range() for t in tracks if t.time_range() is not None]
    start = min([first / fps] + [r[0] for r in ranges])
    end = max([last / fps] + [r[1] for r in ranges])
    duration = max(0.0, end - start)
    loop = LoopMode.REPEAT if action.use_cyclic else LoopMode.CLAMP
    metadata = {"fps": fps, "frame_range": [first, last]}
    if mark:
        same_range = (bool(action.use_frame_range) == mark.get("use_frame_range")
                      and np.allclose([first, last], mark.get("frame_range", [np.nan, np.nan]), rtol=0, atol=1e-4))
        if same_range and abs(float(mark.get("fps", fps)) - fps) < 1e-9:
            start, duration = float(mark["start"]), float(mark["duration"])
        if bool(action.use_cyclic) == mark.get("use_cyclic") and mark.get("loop") in LoopMode.__members__:
            loop = LoopMode[mark["loop"]]
        if mark.get("metadata_value") is not None:
            metadata = mark["metadata_value"]
    return Take(action.name, tracks, start=start, duration=duration, loop=loop, metadata=metadata)


def _read_mark(action, fps: float, report: ConversionReport) -> dict | None:
    """Dragonfly's record of the take written into ``action`` (``core_to_scene.mark_action``), or None."""
    import json

    raw = action.get(fc.TAKE_PROPERTY)
    if not isinstance(raw, str):
        return None
    try:
        mark = json.loads(raw)
    except ValueError:
        report.warn(f"action {action.name!r}: unreadable {fc.TAKE_PROPERTY!r} property ignored")
        return None
    if not isinstance(mark, dict) or mark.get("version") != fc.MARK_VERSION:
        return None
    if abs(float(mark.get("fps", fps)) - fps) > 1e-9:  # scene fps changed: key times no longer mean the same
        mark["channels"] = {}
    loop_name = action.get(fc.LOOP_PROPERTY)
    if isinstance(loop_name, str) and loop_name in LoopMode.__members__ and loop_name != mark.get("loop"):
        mark["loop"] = loop_name  # the user set the visible property
        mark["use_cyclic"] = bool(action.use_cyclic)
    if isinstance(mark.get("metadata"), str):
        try:
            mark["metadata_value"] = json.loads(mark["metadata"])
        except ValueError:
            pass
    return mark


def _marked_channel(record: dict | None, curves: list, fps: float, to_core) -> Channel | None:
    """The take's own keys when ``curves`` are still exactly what Dragonfly wrote (fingerprint), else None.

    LINEAR rotations stay LINEAR (slerp) with the take's key times, without the slerp keys or BEZIER arcs written for
    Blender; NEAREST gets its key times back. ``to_core`` maps the curves' values (K, C) to core values. Other
    interpolations read exactly from the curves anyway (None).
    """
    if not record or record.get("interpolation") not in ("LINEAR", "NEAREST"):
        return None
    data = [fc.CurveData.from_fcurve(c) if c is not None and not isinstance(c, fc.CurveData) else c for c in curves]
    if any(c is None or c.has_modifiers for c in data) or fc.read_fingerprint(data) != record.get("hash"):
        return None
    frames = data[0].frames
    keep = np.asarray(record.get("keep", np.arange(len(frames))), dtype=np.int64)
    if len(keep) == 0 or keep.max() >= len(frames) or keep.min() < 0:
        return None
    times = np.asarray(record["times"], dtype=np.float64) if "times" in record else frames[keep] / fps
    if len(times) != len(keep):
        return None
    values = np.stack([c.values for c in data], axis=-1)[keep]
    return Channel(times, to_core(values), Interpolation[record["interpolation"]])


def _translation_channel(exact, bake, rest_t, rest_q, fps) -> Channel:
    def to_core(v):
        return rest_t + quat_rotate(rest_q, v)

    def rotate(v):
        return quat_rotate(rest_q, v) * fps  # per frame -> per second

    if exact is not None:
        times = exact.frames / fps
        if exact.kind == fc.KIND_CUBIC:
            return Channel(times, to_core(exact.values), Interpolation.CUBICSPLINE, rotate(exact.in_tangents),
                           rotate(exact.out_tangents))
        return Channel(times, to_core(exact.values), _KIND_TO_INTERPOLATION[exact.kind])
    frames, values = bake
    return Channel(frames / fps, to_core(values), Interpolation.LINEAR)


def _vector_channel(exact, bake, fps) -> Channel:
    if exact is not None:
        times = exact.frames / fps
        if exact.kind == fc.KIND_CUBIC:
            return Channel(times, exact.values, Interpolation.CUBICSPLINE, exact.in_tangents * fps,
                           exact.out_tangents * fps)
        return Channel(times, exact.values, _KIND_TO_INTERPOLATION[exact.kind])
    frames, values = bake
    return Channel(frames / fps, values, Interpolation.LINEAR)


def _rotation_from_basis(frames, q_basis_xyzw, rest_q, fps) -> Channel:
    q = quat_normalize(quat_multiply(rest_q, q_basis_xyzw))
    # Keep consecutive keys in the same hemisphere so the core's slerp is continuous (the sign is irrelevant).
    flips = np.concatenate([[False], np.einsum("ki,ki->k", q[1:], q[:-1]) < 0])
    q = np.where((np.cumsum(flips) % 2 == 1)[:, None], -q, q)
    return Channel(np.asarray(frames) / fps, q, Interpolation.LINEAR)


def _quaternion_channel(exact, bake, rest_q, fps, tolerance) -> tuple[Channel, bool]:
    if exact is None:
        frames, values = bake
        return _rotation_from_basis(frames, wxyz_to_xyzw(values), rest_q, fps), True
    times = exact.frames / fps
    raw = wxyz_to_xyzw(exact.values)
    if np.any(np.linalg.norm(raw, axis=1) < 1e-12):
        frames = exact.frames
        return Channel(times, np.tile(rest_q, (len(times), 1)), Interpolation.STEP), False
    left = quat_multiply(rest_q, raw)  # left multiplication by a unit quaternion: linear and norm-preserving
    if exact.kind == fc.KIND_STEP:
        return Channel(times, left, Interpolation.STEP), False
    if exact.kind == fc.KIND_LINEAR:
        if fc.linear_quaternion_deviation(exact.values) <= tolerance:
            return Channel(times, left, Interpolation.LINEAR), False
        # Blender lerps components and normalises: a cubic with the segment slopes as tangents, exactly.
        slopes = np.diff(left, axis=0) / np.diff(times)[:, None]
        out_t = np.concatenate([slopes, slopes[-1:]])
        in_t = np.concatenate([slopes[:1], slopes])
        return Channel(times, left, Interpolation.CUBICSPLINE, in_t, out_t), False
    in_t = quat_multiply(rest_q, wxyz_to_xyzw(exact.in_tangents)) * fps
    out_t = quat_multiply(rest_q, wxyz_to_xyzw(exact.out_tangents)) * fps
    return Channel(times, left, Interpolation.CUBICSPLINE, in_t, out_t), False


def _finish_baked(take: Take, tolerance: float, report: ConversionReport, skeleton: Skeleton,
                  baked_channels: set | None = None, reduce: bool = True) -> Take:
    """Mark ``take`` baked and reduce its baked channels (only those: exact channels stay key for key).

    Reduction tolerance: ``0.1 * tolerance * skeleton.height()`` model-space displacement (see core.reduction).
    """
    metadata = dict(take.metadata)
    metadata["baked"] = True
    reducer = None
    if reduce:
        try:
            from ..core.offline.reduction import reduce as reducer
        except ImportError:
            report.warn(f"take {take.name!r}: baked keys kept (no key-frame reduction available)")
    if reducer is not None:
        baked_channels = baked_channels if baked_channels is not None else {
            (t.bone, kind) for t in take.tracks for kind, _ in t.channels()}
        sub_tracks = []
        for track in take.tracks:
            kinds = {kind: ch for kind, ch in track.channels() if (track.bone, kind) in baked_channels}
            if kinds:
                sub_tracks.append(Track(track.bone, **kinds))
        if sub_tracks:
            sub = Take(take.name, sub_tracks, start=take.start, duration=take.duration, loop=take.loop)
            height = skeleton.height() or 1.0
            reduced, _ = reducer(sub, skeleton, 0.1 * tolerance * height)
            replaced = {t.bone: t for t in reduced.tracks}
            tracks = []
            for track in take.tracks:
                channels = dict(track.channels())
                new = replaced.get(track.bone)
                if new is not None:
                    channels.update(dict(new.channels()))
                tracks.append(Track(track.bone, **channels))
            take = replace(take, tracks=tracks)
    take = replace(take, metadata=metadata)
    if take.name not in report.baked_takes:
        report.baked_takes.append(take.name)
    return take


def _bake_evaluated(armature_obj, action, slot, skeleton: Skeleton, fps: float, context,
                    tolerance: float = 1e-5, report: ConversionReport | None = None) -> Take:
    """Bake by letting Blender evaluate the pose (constraints, drivers) at every frame, adding sub-frame samples
    where the core's interpolation strays from Blender's pose by more than the tolerance; restores the scene."""
    scene = context.scene
    anim = armature_obj.animation_data or armature_obj.animation_data_create()
    saved = (anim.action, anim.action_slot, scene.frame_current, scene.frame_subframe)
    first, last = (float(x) for x in action.frame_range)
    count = len(armature_obj.pose.bones)
    order = [armature_obj.pose.bones.find(name) for name in skeleton.names]
    parents = skeleton.parents
    buffer = np.empty(16 * count, dtype=np.float32)

    def local_poses(frames):
        poses = np.empty((len(frames), len(order), 4, 4))
        for i, frame in enumerate(frames.tolist()):
            whole = int(np.floor(frame))
            scene.frame_set(whole, subframe=frame - whole)
            armature_obj.pose.bones.foreach_get("matrix", buffer)
            poses[i] = matrices_from_blender_buffer(buffer, count)[order]
        parent_pose = np.where((parents >= 0)[None, :, None, None], poses[:, np.maximum(parents, 0)], np.eye(4))
        return np.linalg.inv(parent_pose) @ poses

    angle_tolerance = 0.1 * tolerance
    length_tolerance = 0.1 * tolerance * (skeleton.height() or 1.0)
    try:
        anim.action = action
        if slot is not None:
            anim.action_slot = slot
        frames = np.arange(np.floor(first), np.ceil(last) + 1.0)
        local = local_poses(frames)
        if len(frames) > 1:
            t, q, sc = decompose(local)
            mid_t, mid_q, mid_s = decompose(local_poses(0.5 * (frames[:-1] + frames[1:])))
            q1 = np.where((np.einsum("kji,kji->kj", q[:-1], q[1:]) < 0)[..., None], -q[1:], q[1:])
            core_q = quat_normalize(q[:-1] + q1)
            angle = 2 * np.arccos(np.clip(np.abs(np.einsum("kji,kji->kj", core_q, mid_q)), 0, 1)).max(axis=1)
            shift = np.linalg.norm(0.5 * (t[:-1] + t[1:]) - mid_t, axis=-1).max(axis=1)
            stretch = np.abs(0.5 * (sc[:-1] + sc[1:]) - mid_s).max(axis=(1, 2))
            need = np.maximum.reduce([angle / angle_tolerance, shift / length_tolerance, stretch / angle_tolerance])
            pieces = np.clip(np.ceil(np.sqrt(need)), 1, 16).astype(np.int64)
            if np.any(pieces > 1):
                seg = np.repeat(np.arange(len(pieces)), pieces)
                frames = np.concatenate([frames[:-1][seg] + np.diff(frames)[seg] * fc.piece_fractions(pieces),
                                         frames[-1:]])
                local = local_poses(frames)
    finally:
        anim.action = saved[0]
        if saved[0] is not None and saved[1] is not None:
            anim.action_slot = saved[1]
        scene.frame_set(saved[2], subframe=saved[3])
    translations, rotations, scales = decompose(local)
    rebuilt = compose(translations, rotations, scales)
    sheared = np.abs(rebuilt[..., :3, :3] - local[..., :3, :3]).max(axis=(0, 2, 3))
    if report is not None:
        for bone in np.flatnonzero(sheared > 1e-5)[:3]:
            report.warn(f"action {action.name!r}: bone {skeleton.names[bone]!r} has shear in its evaluated local "
                        f"pose (up to {sheared[bone]:.2g}); the core keeps translation, rotation and scale")
    times = frames / fps
    tracks = []
    for bone, name in enumerate(skeleton.names):
        rotation = _rotation_from_basis(frames, rotations[:, bone], np.array([0.0, 0.0, 0.0, 1.0]), fps)
        tracks.append(Track(name, Channel(times, translations[:, bone]), rotation, Channel(times, scales[:, bone])))
    return _take_with_range(action, tracks, fps, _read_mark(action, fps, report or ConversionReport(fps=fps)))


# --- the whole model -----------------------------------------------------------------------------------------

def armature_to_model(armature_obj, *, context=None, bake_tolerance: float = 1e-5, actions=None,
                      include_geometry: bool = True, reduce_baked: bool = True
                      ) -> tuple[AnimatedModel, ConversionReport]:
    """``armature_obj``, the meshes it deforms and its actions as one AnimatedModel (armature object space).

    ``actions``: the Actions to convert (default: every action animating this armature's bones, the assigned one
    first). Reads the scene only; nothing in the .blend changes (except a temporary frame change when baking
    constraints, restored afterwards). Raises DragonflyError naming the object when it cannot convert.
    """
    import bpy

    context = context if context is not None else bpy.context
    if armature_obj is None or armature_obj.type != "ARMATURE":
        kind = "nothing" if armature_obj is None else f"{armature_obj.name!r} ({armature_obj.type.lower()})"
        raise DragonflyError(f"expected an armature object, got {kind}")
    fps = scene_fps(context.scene)
    report = ConversionReport(fps=fps)
    if armature_obj.mode == "EDIT":
        armature_obj.update_from_editmode()
    world = np.array(armature_obj.matrix_world, dtype=np.float64)
    shear, non_uniform = shear_and_scale(world[:3, :3])
    if shear > 1e-6 or non_uniform:
        report.warn(f"armature {armature_obj.name!r}: object transform has "
                    f"{'shear' if shear > 1e-6 else 'non-uniform scale'}; the model is in armature object space, "
                    "so it is not part of the model")
    anim = armature_obj.animation_data
    if anim is not None and any(not track.mute and len(track.strips) for track in anim.nla_tracks):
        report.warn(f"armature {armature_obj.name!r}: NLA tracks are not converted (each action becomes one take "
                    "as if played alone)")
    skeleton, _ = skeleton_from_armature(armature_obj)
    geometry, materials = None, []
    if include_geometry:
        meshes = deformed_meshes(armature_obj, context.scene, report)
        if not meshes:
            report.warn(f"armature {armature_obj.name!r} deforms no mesh: skeleton-only model")
        else:
            geometry, materials = geometry_from_meshes(armature_obj, meshes, skeleton, report)
    takes = []
    for action in (armature_actions(armature_obj) if actions is None else list(actions)):
        slot = action_slot_for(armature_obj, action)
        if slot is None:
            report.skipped_actions.append(action.name)
            report.warn(f"action {action.name!r} has no slot for an object; skipped")
            continue
        take = action_to_take(armature_obj, action, skeleton, fps, bake_tolerance=bake_tolerance, slot=slot,
                              report=report, context=context, reduce_baked=reduce_baked)
        if not take.tracks:
            report.skipped_actions.append(action.name)
            report.warn(f"action {action.name!r} animates no bone of {armature_obj.name!r}; skipped")
            continue
        takes.append(take)
    model = AnimatedModel(skeleton=skeleton, geometry=geometry, materials=materials, takes=takes,
                          name=armature_obj.name)
    return model, report
