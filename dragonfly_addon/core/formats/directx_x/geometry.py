"""Meshes read from the file -> the model's one :class:`Geometry`.

Polygons are reversed (the winding flip that goes with the Z mirror) and fanned into triangles; a position used
with several normals or materials is split; skinned meshes keep their vertices, rigid meshes follow their frame.
"""

from __future__ import annotations

import numpy as np

from ...errors import DragonflyError
from ...model import Geometry, Material
from ...skeleton import Skeleton
from .axes import vectors_from_x
from .objects import Mesh
from .tree import Context


def _triangulate(counts: np.ndarray, flat: np.ndarray) -> np.ndarray:
    """Each polygon reversed (the winding flip that goes with the Z mirror, as assimp does), then fanned: (T, 3).

    A triangle ``(a, b, c)`` becomes ``(c, b, a)``; a quad ``(a, b, c, d)`` becomes ``(d, c, b), (d, b, a)``.
    """
    ends = np.cumsum(counts).astype(np.int64) - 1  # last corner of each face: the first once reversed
    per_face = counts - 2
    face = np.repeat(np.arange(len(counts)), per_face)
    k = np.arange(len(face)) - np.repeat(np.cumsum(per_face) - per_face, per_face) + 1
    last = ends[face]
    return np.stack([flat[last], flat[last - k], flat[last - k - 1]], axis=-1)


def _weld(mesh: Mesh, material_offset: int):
    """Per-corner (position, normal, material) triples -> core vertices; returns sources and triangles.

    A position used with one normal and material keeps its index; other combinations are appended.
    """
    nv = len(mesh.positions)
    pos = _triangulate(mesh.counts, mesh.flat).ravel()
    normal_count = len(mesh.normals) if mesh.normals is not None else 1
    nrm = _triangulate(mesh.counts, mesh.normal_flat).ravel() if mesh.normals is not None else np.zeros_like(pos)
    face_of_corner = np.repeat(np.repeat(np.arange(len(mesh.counts)), mesh.counts - 2), 3)
    mat = mesh.face_materials[face_of_corner] if mesh.face_materials is not None else np.zeros_like(pos)
    material_count = max(len(mesh.materials), 1)
    key = (pos * normal_count + nrm) * material_count + mat
    unique, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    upos = pos[first]
    order = np.lexsort((first, upos))
    primary = np.ones(len(unique), dtype=bool)
    primary[order[1:]] = upos[order[1:]] != upos[order[:-1]]
    vertex = np.empty(len(unique), dtype=np.int64)
    vertex[primary] = upos[primary]
    extra = np.flatnonzero(~primary)
    extra = extra[np.argsort(first[extra], kind="stable")]
    vertex[extra] = nv + np.arange(len(extra))
    source = np.concatenate([np.arange(nv), upos[extra]])
    normal_source = np.arange(nv) if mesh.normals is None else np.where(np.arange(nv) < normal_count,
                                                                           np.arange(nv), -1)
    material = np.zeros(nv + len(extra), dtype=np.int64)
    normal_source = np.concatenate([normal_source, np.zeros(len(extra), dtype=np.int64)])
    normal_source[vertex] = nrm[first]
    material[vertex] = mat[first]
    triangles = vertex[inverse.ravel()].reshape(-1, 3)
    return source, normal_source, material + material_offset, triangles


def _influences(skins_resolved, vertex_count: int):
    """(vertex, bone, weight) triples -> dense joints/weights (V, 4k), strongest first."""
    if not skins_resolved:
        return None, None
    vertices = np.concatenate([v for v, _, _ in skins_resolved])
    bones = np.concatenate([np.full(len(v), b, dtype=np.int64) for v, b, _ in skins_resolved])
    weights = np.concatenate([w for _, _, w in skins_resolved])
    keep = weights > 0
    vertices, bones, weights = vertices[keep], bones[keep], weights[keep]
    order = np.lexsort((bones, -weights, vertices))
    vertices, bones, weights = vertices[order], bones[order], weights[order]
    counts = np.bincount(vertices, minlength=vertex_count)
    width = max(4, -(-int(counts.max(initial=0)) // 4) * 4)
    slot = np.arange(len(vertices)) - np.repeat(np.cumsum(counts) - counts, counts)
    joints_out = np.zeros((vertex_count, width), dtype=np.int32)
    weights_out = np.zeros((vertex_count, width))
    joints_out[vertices, slot] = bones
    weights_out[vertices, slot] = weights
    return joints_out, weights_out


def build_geometry(ctx: Context, meshes: list[Mesh], corrections, skeleton: Skeleton, index: dict):
    """All meshes merged into one geometry (None without meshes) and the model's material list.

    ``corrections``: per mesh, the matrix its vertices move by (see ``reader._bind_skeleton``) or None.
    """
    if not meshes:
        return None, []
    parts = []
    materials: list[Material] = []
    bind = np.linalg.inv(skeleton.inverse_bind)
    any_normals = any(m.normals is not None for m in meshes)
    any_materials = any(m.materials for m in meshes)
    uv_sets = max(len(m.uvs) for m in meshes)
    vertex_offset = 0
    for mesh, correction in zip(meshes, corrections):
        if not mesh.materials and any_materials:  # keep material indices valid for the meshes that have none
            mesh.materials = [Material("")]
            mesh.face_materials = np.zeros(len(mesh.counts), dtype=np.int64)
        source, normal_source, material, triangles = _weld(mesh, len(materials))
        if mesh.materials:
            for mat in mesh.materials:
                if not mat.name:  # unnamed in the file: named by its place in the model's list
                    mat = Material(f"material{len(materials)}", mat.ambient, mat.diffuse, mat.specular,
                                   mat.specular_power, mat.texture, mat.image)
                materials.append(mat)
        positions = vectors_from_x(mesh.positions)[source]
        normals = None
        if mesh.normals is not None:
            normals = np.where(normal_source[:, None] >= 0, vectors_from_x(mesh.normals)[normal_source], 0.0)
        elif any_normals:
            normals = np.zeros_like(positions)
        uvs = []
        for k in range(min(uv_sets, 2)):
            if k < len(mesh.uvs):
                uv = mesh.uvs[k][source].copy()
                uv[:, 1] = 1.0 - uv[:, 1]
            else:
                uv = np.zeros((len(source), 2))
            uvs.append(uv)
        if mesh.skins:
            resolved = [(s.vertices, index[s.bone], s.weights) for s in mesh.skins]
            joints, weights = _influences(resolved, len(mesh.positions))
            joints, weights = joints[source], weights[source]
            transform = correction
        elif mesh.frame >= 0:  # rigid mesh: every vertex follows its frame
            joints = np.zeros((len(source), 4), dtype=np.int32)
            weights = np.zeros((len(source), 4))
            joints[:, 0], weights[:, 0] = mesh.frame, 1.0
            transform = bind[mesh.frame]
        else:
            joints = np.zeros((len(source), 4), dtype=np.int32)
            weights = np.zeros((len(source), 4))
            transform = None
        if transform is not None:
            positions = positions @ transform[:3, :3].T + transform[:3, 3]
            if normals is not None:
                normals = normals @ np.linalg.inv(transform[:3, :3])
                length = np.linalg.norm(normals, axis=-1, keepdims=True)
                normals = normals / np.where(length > 0, length, 1.0)
        parts.append((positions, normals, uvs, joints, weights, material, triangles + vertex_offset))
        vertex_offset += len(positions)
    width = max(p[3].shape[1] for p in parts)
    joints = np.concatenate([np.pad(p[3], ((0, 0), (0, width - p[3].shape[1]))) for p in parts]).astype(np.int32)
    weights = np.concatenate([np.pad(p[4], ((0, 0), (0, width - p[4].shape[1]))) for p in parts])
    try:
        geometry = Geometry(
            positions=np.concatenate([p[0] for p in parts]),
            indices=np.concatenate([p[6] for p in parts]),
            normals=np.concatenate([p[1] for p in parts]) if any_normals else None,
            uv0=np.concatenate([p[2][0] for p in parts]) if uv_sets > 0 else None,
            uv1=np.concatenate([p[2][1] for p in parts]) if uv_sets > 1 else None,
            joints=joints[:, :4], weights=weights[:, :4],
            extra_joints=joints[:, 4:] if width > 4 else None, extra_weights=weights[:, 4:] if width > 4 else None,
            material_indices=np.concatenate([p[5] for p in parts]),
        )
    except DragonflyError as exc:
        raise ctx.error(meshes[0].obj.pos, str(exc)) from None
    return geometry, materials
