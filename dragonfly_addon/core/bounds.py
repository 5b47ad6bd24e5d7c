"""Bounding spheres of the rest mesh and of the animated model."""

from __future__ import annotations

import numpy as np

from .errors import DragonflyValidationError


def bounding_sphere(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A sphere ``(center (..., 3), radius (...))`` containing every point of ``points`` (..., N, 3).

    Centre: the middle of the axis-aligned box (refined once toward the farthest point, Ritter-style), radius: the
    distance to the farthest point, so containment is exact; batched over leading axes.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim < 2 or points.shape[-1] != 3:
        raise DragonflyValidationError(f"bounding_sphere: expected (..., N, 3), got {points.shape}")
    if points.shape[-2] == 0:
        raise DragonflyValidationError("bounding_sphere: no points")
    center = 0.5 * (points.max(axis=-2) + points.min(axis=-2))
    radius = np.linalg.norm(points - center[..., None, :], axis=-1).max(axis=-1)
    return center, radius


def bone_spheres(positions: np.ndarray, joints: np.ndarray, weights: np.ndarray, bone_count: int,
                 inverse_bind: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per bone, a sphere in that bone's bind space around every vertex it influences (radius -1 if none)."""
    positions = np.asarray(positions, dtype=np.float64)
    hom = np.concatenate([positions, np.ones((len(positions), 1))], axis=1)
    centers = np.zeros((bone_count, 3))
    radii = np.full(bone_count, -1.0)
    used = (np.asarray(weights) > 0)
    vert_idx, slot = np.nonzero(used)
    bones = np.asarray(joints)[vert_idx, slot]
    if len(bones) == 0:
        return centers, radii
    # bind-space position of each (vertex, bone) influence pair
    local = np.einsum("nij,nj->ni", inverse_bind[bones], hom[vert_idx])[:, :3]
    lo = np.full((bone_count, 3), np.inf)
    hi = np.full((bone_count, 3), -np.inf)
    np.minimum.at(lo, bones, local)
    np.maximum.at(hi, bones, local)
    has = np.isfinite(lo[:, 0])
    centers[has] = 0.5 * (lo[has] + hi[has])
    dist = np.linalg.norm(local - centers[bones], axis=1)
    r = np.full(bone_count, -1.0)
    np.maximum.at(r, bones, dist)
    radii = r
    return centers, radii


def animated_bounding_sphere(palette: np.ndarray, centers: np.ndarray, radii: np.ndarray,
                             rest_points: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A sphere containing every linearly-skinned vertex for palettes (..., J, 4, 4), without skinning.

    Each skinned vertex is a convex combination of its bones' transforms of it, and each of those lies in that
    bone's sphere moved by the palette; so the sphere around all moved bone spheres contains the mesh.
    ``rest_points`` adds unweighted vertices (they do not move).
    """
    palette = np.asarray(palette, dtype=np.float64)
    use = radii >= 0
    used = palette[..., use, :3, :]  # one advanced index, so the bone axis stays in place for batched palettes
    moved = np.einsum("...jik,jk->...ji", used[..., :3], centers[use]) + used[..., 3]
    stretch = np.linalg.norm(used[..., :3], ord=2, axis=(-2, -1))
    r = radii[use] * stretch
    lo = (moved - r[..., None]).min(axis=-2)
    hi = (moved + r[..., None]).max(axis=-2)
    if rest_points is not None and len(rest_points):
        lo = np.minimum(lo, rest_points.min(axis=0))
        hi = np.maximum(hi, rest_points.max(axis=0))
    center = 0.5 * (lo + hi)
    radius = (np.linalg.norm(moved - center[..., None, :], axis=-1) + r).max(axis=-1)
    if rest_points is not None and len(rest_points):
        radius = np.maximum(radius, np.linalg.norm(rest_points - center[..., None, :], axis=-1).max(axis=-1))
    return center, radius
