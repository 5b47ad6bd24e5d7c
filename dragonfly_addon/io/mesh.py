"""Core geometry <-> Blender meshes: the meshes an armature deforms merged into one triangulated, skinned Geometry
(armature space), and a skinned mesh object built from a Geometry.

Weights follow Blender's Armature modifier (and the core's rule, :func:`dragonfly_addon.core.model.normalize_weights`):
only vertex groups named after deforming bones count, weights are divided by their sum, and a vertex whose sum is at
most ``ZERO_WEIGHT_SUM`` keeps its rest position. All influences are kept (the 4 strongest in ``joints``/``weights``,
the rest in the extra sets). Core vertices are split where triangle corners differ (UV seams, sharp edges).
"""

from __future__ import annotations

import numpy as np

from ..core import AnimatedModel, Geometry, Material, Skeleton
from ..core.model import normalize_weights
from ..core.transforms import SHEAR_TOLERANCE
from .blender_math import shear_and_scale
from .material import material_from_blender
from .report import ConversionReport

# --- Blender -> core -------------------------------------------------------------------------------------------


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


def _to_armature(obj, armature_obj, depsgraph, report: ConversionReport):
    """The matrix taking ``obj``'s vertices to armature space (evaluated matrices: what the Armature modifier
    uses), and the bone it is rigidly parented to (None when skinned); warns about shear and mirroring."""
    def world(o):
        return np.array(o.evaluated_get(depsgraph).matrix_world, dtype=np.float64)

    matrix = np.linalg.inv(world(armature_obj)) @ world(obj)
    rigid_bone = None
    if (obj.parent == armature_obj and obj.parent_type == "BONE"
            and not any(m.type == "ARMATURE" for m in obj.modifiers)):
        # The object follows the posed bone: take it back to the rest pose, then skin it rigidly to the bone.
        rigid_bone = obj.parent_bone
        evaluated_bone = armature_obj.evaluated_get(depsgraph).pose.bones[rigid_bone]
        matrix = (np.array(armature_obj.data.bones[rigid_bone].matrix_local, dtype=np.float64)
                  @ np.linalg.inv(np.array(evaluated_bone.matrix, dtype=np.float64)) @ matrix)
    shear, non_uniform = shear_and_scale(matrix[:3, :3])
    if shear > SHEAR_TOLERANCE or non_uniform:
        report.warn(f"mesh {obj.name!r}: object transform has "
                    f"{'shear' if shear > SHEAR_TOLERANCE else 'non-uniform scale'}"
                    "; baked into the vertices (normals use the inverse transpose)")
    if np.linalg.det(matrix[:3, :3]) < 0:
        report.warn(f"mesh {obj.name!r}: object transform is mirrored (negative scale); triangles flipped")
    return matrix, rigid_bone


def _read_mesh(obj, mesh, report: ConversionReport) -> dict:
    """The mesh's arrays, bulk-read: vertex positions, triangle loops and materials, loop vertices and normals,
    the first two UV maps (per loop)."""
    v_count, loop_count = len(mesh.vertices), len(mesh.loops)
    co = np.empty(3 * v_count, dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    mesh.calc_loop_triangles()
    t_count = len(mesh.loop_triangles)
    tri_loops = np.empty(3 * t_count, dtype=np.int32)
    mesh.loop_triangles.foreach_get("loops", tri_loops)
    tri_material = np.empty(t_count, dtype=np.int32)
    mesh.loop_triangles.foreach_get("material_index", tri_material)
    loop_vertex = np.empty(loop_count, dtype=np.int32)
    mesh.loops.foreach_get("vertex_index", loop_vertex)
    normals = np.empty(3 * loop_count, dtype=np.float32)
    mesh.corner_normals.foreach_get("vector", normals)
    uvs = []
    for layer in list(mesh.uv_layers)[:2]:
        uv = np.empty(2 * loop_count, dtype=np.float32)
        layer.uv.foreach_get("vector", uv)
        uvs.append(uv.reshape(-1, 2).astype(np.float64))
    if len(mesh.uv_layers) > 2:
        report.warn(f"mesh {obj.name!r}: {len(mesh.uv_layers)} UV maps, only the first two are kept")
    return {"co": co.reshape(-1, 3).astype(np.float64), "tri_loops": tri_loops, "tri_material": tri_material,
            "loop_vertex": loop_vertex, "normals": normals.reshape(-1, 3).astype(np.float64), "uvs": uvs}


def _slot_materials(obj, mesh, materials: list[Material], material_slot: dict) -> np.ndarray:
    """Global material index of each of ``mesh``'s slots, adding new materials to ``materials`` (deduplicated by
    material datablock through ``material_slot``; an empty slot list gets an object's own default material)."""
    slot_to_global = []
    for material in list(mesh.materials) or [None]:
        key = material.name if material is not None else f"\0{obj.name}"
        if key not in material_slot:
            material_slot[key] = len(materials)
            materials.append(material_from_blender(material) if material is not None
                             else Material(name=f"{obj.name} (no material)"))
        slot_to_global.append(material_slot[key])
    return np.asarray(slot_to_global, dtype=np.int64)


def _mesh_weights(obj, mesh, rigid_bone, bone_index, skeleton: Skeleton, armature_obj, report: ConversionReport):
    """(V, 4k) joints and normalised weights of ``mesh``'s vertices (rigid skinning when bone-parented)."""
    v_count = len(mesh.vertices)
    if rigid_bone is not None:
        vertex = np.arange(v_count)
        bone = np.full(v_count, skeleton.names.index(rigid_bone))
        weight = np.ones(v_count)
        report.warn(f"mesh {obj.name!r} is parented to bone {rigid_bone!r}: converted as rigid skinning")
    else:
        vertex, bone, weight = _mesh_influences(obj, mesh, bone_index, report)
    joints, weights = _pack_influences(v_count, vertex, bone, weight)
    more = int(np.count_nonzero(np.count_nonzero(weights, axis=1) > 4))
    weights, unweighted = normalize_weights(weights)  # as Blender's modifier does
    if not len(vertex):
        report.warn(f"mesh {obj.name!r} has no weights for deforming bones of {armature_obj.name!r}: "
                    f"its {v_count} vertices keep their rest position")
    elif np.any(unweighted):
        report.warn(f"mesh {obj.name!r}: {int(np.count_nonzero(unweighted))} of {v_count} vertices have no weight "
                    "(sum <= 1e-4) and keep their rest position, as in Blender")
    if more:
        report.warn(f"mesh {obj.name!r}: {more} vertices have more than 4 influences; kept in extra sets")
    return joints, weights


def _mesh_part(obj, matrix, arrays: dict, slot_to_global, joints, weights, mesh_number: int) -> dict:
    """One mesh's core vertices (split corners) in armature space, with its triangles, influences and sources."""
    corner_loop = arrays["tri_loops"]
    corner_vertex = arrays["loop_vertex"][corner_loop]
    corner_material = slot_to_global[np.clip(np.repeat(arrays["tri_material"], 3), 0, len(slot_to_global) - 1)]
    uvs, normals = arrays["uvs"], arrays["normals"]
    attributes = np.concatenate([corner_material[:, None].astype(np.float64)] + [uv[corner_loop] for uv in uvs],
                                axis=1)
    first, inverse = split_corners(corner_vertex, attributes, normals[corner_loop], len(arrays["co"]))
    new_vertex = corner_vertex[first]
    positions = arrays["co"][new_vertex] @ matrix[:3, :3].T + matrix[:3, 3]
    new_normals = normals[corner_loop[first]] @ np.linalg.inv(matrix[:3, :3])  # the inverse transpose
    new_normals /= np.maximum(np.linalg.norm(new_normals, axis=1, keepdims=True), 1e-300)
    triangles = inverse.reshape(-1, 3).astype(np.int64)
    if np.linalg.det(matrix[:3, :3]) < 0:
        triangles = triangles[:, ::-1].copy()
    return {"positions": positions, "normals": new_normals, "indices": triangles,
            "joints": joints[new_vertex], "weights": weights[new_vertex],
            "material": corner_material[first], "object": np.full(len(first), mesh_number),
            "source": new_vertex, "uvs": [uv[corner_loop[first]] for uv in uvs]}


def _merge_parts(parts: list[dict], report: ConversionReport) -> Geometry:
    """One Geometry from per-mesh parts (influence sets padded to the widest; missing UV maps zero)."""
    width = max(p["joints"].shape[1] for p in parts)

    def widen(array, dtype):
        return np.pad(array, ((0, 0), (0, width - array.shape[1]))).astype(dtype)

    offsets = np.cumsum([0] + [len(p["source"]) for p in parts])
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
    return Geometry(
        positions=np.concatenate([p["positions"] for p in parts]),
        indices=np.concatenate([p["indices"] + offset for p, offset in zip(parts, offsets)]),
        normals=np.concatenate([p["normals"] for p in parts]),
        uv0=uv_sets[0], uv1=uv_sets[1],
        joints=joints[:, :4], weights=weights[:, :4],
        extra_joints=joints[:, 4:] if width > 4 else None, extra_weights=weights[:, 4:] if width > 4 else None,
        material_indices=np.concatenate([p["material"] for p in parts]))


def geometry_from_meshes(armature_obj, meshes: list, skeleton: Skeleton, report: ConversionReport):
    """Merge ``meshes`` into one triangulated core Geometry in armature space, and the materials it uses."""
    import bpy

    deforming = {b.name for b in armature_obj.data.bones if b.use_deform}
    bone_index = {name: i for i, name in enumerate(skeleton.names) if name in deforming}
    depsgraph = bpy.context.evaluated_depsgraph_get()
    materials: list[Material] = []
    material_slot: dict = {}
    parts = []
    for mesh_number, obj in enumerate(meshes):
        mesh = obj.data
        _check_modifiers(obj, armature_obj, report)
        if len(mesh.vertices) == 0:
            report.warn(f"mesh {obj.name!r} has no vertices; skipped")
            continue
        matrix, rigid_bone = _to_armature(obj, armature_obj, depsgraph, report)
        arrays = _read_mesh(obj, mesh, report)
        slot_to_global = _slot_materials(obj, mesh, materials, material_slot)
        joints, weights = _mesh_weights(obj, mesh, rigid_bone, bone_index, skeleton, armature_obj, report)
        parts.append(_mesh_part(obj, matrix, arrays, slot_to_global, joints, weights, mesh_number))
        report.meshes.append(obj.name)
    if not parts:
        return None, materials
    return _merge_parts(parts, report), materials


# --- core -> Blender -------------------------------------------------------------------------------------------

def build_mesh(context, model: AnimatedModel, armature_obj, name: str, collection, materials):
    """A mesh object for ``model.geometry`` parented to ``armature_obj``: triangles, UVs, custom normals, one vertex
    group per influencing bone (normalised weights) and an Armature modifier."""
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
    _write_vertex_groups(context, obj, g, model.skeleton)
    modifier = obj.modifiers.new("Armature", "ARMATURE")
    modifier.object = armature_obj
    return obj


def _write_vertex_groups(context, obj, g: Geometry, skeleton: Skeleton) -> None:
    """One vertex group per bone with weight, written in bulk through a float attribute converted to a group."""
    import bpy

    joints, weights = g.all_influences()
    weights = normalize_weights(weights)[0]
    mesh = obj.data
    for bone, bone_name in enumerate(skeleton.names):
        column = np.where(joints == bone, weights, 0.0).sum(axis=1)
        if not np.any(column > 0):
            continue
        attribute = mesh.attributes.new("dragonfly_weight", "FLOAT", "POINT")
        attribute.data.foreach_set("value", column.astype(np.float32))
        mesh.attributes.active = attribute
        with context.temp_override(object=obj, active_object=obj):
            bpy.ops.geometry.attribute_convert(mode="VERTEX_GROUP")
        obj.vertex_groups[-1].name = bone_name
