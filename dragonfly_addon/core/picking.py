"""Bone picking: the nearest bone shape hit by a ray (the thesis's ``Pick`` over its ``Bones`` shapes).

Each bone is a capsule (every point within ``radius`` of the segment from its head to its tail) posed by the bone's
to-root matrix, with a radius relative to the bone's length, like Blender's octahedral bone display. Heads are the
to-root translations; tails are given in each bone's local space (Blender's bone tails), or default to the head of
the bone's children (their mean when several), leaf bones continuing their parent's direction for half its length.
All bones are tested at once (vectorised), in the space of ``to_root`` (model / armature space): transform a world
ray by the inverse of the object's matrix first.
"""

from __future__ import annotations

import numpy as np

from .errors import DragonflyValidationError
from .skeleton import Skeleton

#: capsule radius as a fraction of the bone's length (Blender's octahedron is about 0.1 wide per unit length)
RADIUS_SCALE = 0.1
#: lower bound of the radius as a fraction of the skeleton's extent, so short and zero-length bones stay pickable
MIN_RADIUS_SCALE = 0.01


def bone_segments(to_root: np.ndarray, skeleton: Skeleton, tails: np.ndarray | None = None,
                  radius_scale: float = RADIUS_SCALE,
                  min_radius: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Posed bone shapes: heads (..., J, 3), tails (..., J, 3), radii (..., J).

    ``tails`` (J, 3): each bone's tail in its own local space (for example ``(0, length, 0)`` for Blender bones);
    default: derived from the hierarchy (see the module docstring).
    """
    to_root = np.asarray(to_root, dtype=np.float64)
    j = skeleton.bone_count
    if to_root.shape[-3:] != (j, 4, 4):
        raise DragonflyValidationError(f"pick: to_root expected (..., {j}, 4, 4), got {to_root.shape}")
    heads = to_root[..., :3, 3]
    parents = skeleton.parents.astype(np.int64)
    if tails is not None:
        tails = np.asarray(tails, dtype=np.float64)
        if tails.shape != (j, 3):
            raise DragonflyValidationError(f"pick: tails expected ({j}, 3), got {tails.shape}")
        tail_points = np.einsum("...jik,jk->...ji", to_root[..., :3, :3], tails) + heads
    else:
        has_parent = parents >= 0
        child_sum = np.zeros(heads.shape)
        counts = np.zeros(j)
        children = np.flatnonzero(has_parent)
        np.add.at(counts, parents[children], 1.0)
        # sum child heads per parent along the bone axis (batch axes kept by moving the bone axis first)
        moved = np.moveaxis(child_sum, -2, 0)
        np.add.at(moved, parents[children], np.moveaxis(heads, -2, 0)[children])
        child_sum = np.moveaxis(moved, 0, -2)
        has_children = counts > 0
        tail_points = heads.copy()
        tail_points[..., has_children, :] = child_sum[..., has_children, :] / counts[has_children, None]
        leaves = ~has_children & has_parent
        parent_heads = heads[..., np.maximum(parents, 0), :]
        tail_points[..., leaves, :] = heads[..., leaves, :] + 0.5 * (heads[..., leaves, :]
                                                                     - parent_heads[..., leaves, :])
    lengths = np.linalg.norm(tail_points - heads, axis=-1)
    if min_radius is None:
        extent = np.linalg.norm(heads.max(axis=-2) - heads.min(axis=-2), axis=-1)
        extent = np.maximum(extent, np.max(lengths, axis=-1))
        min_radius = MIN_RADIUS_SCALE * np.where(extent > 0, extent, 1.0)
    radii = np.maximum(radius_scale * lengths, np.asarray(min_radius)[..., None])
    return heads, tail_points, radii


def ray_capsule_distance(origin: np.ndarray, direction: np.ndarray, heads: np.ndarray, tails: np.ndarray,
                         radii: np.ndarray) -> np.ndarray:
    """Distance along a unit-direction ray to each capsule (N,) (inf when missed, 0 when the origin is inside)."""
    o = np.asarray(origin, dtype=np.float64)
    d = np.asarray(direction, dtype=np.float64)
    axis = tails - heads
    length = np.linalg.norm(axis, axis=-1)
    safe = np.where(length > 1e-12, length, 1.0)
    u = axis / safe[:, None]
    r2 = radii * radii
    best = np.full(len(heads), np.inf)

    def keep(s, valid):
        nonlocal best
        ok = valid & (s >= 0)
        best = np.where(ok & (s < best), s, best)

    for center in (heads, tails):  # spherical caps
        oc = o - center
        b = oc @ d
        c = np.einsum("ij,ij->i", oc, oc) - r2
        disc = b * b - c
        root = np.sqrt(np.maximum(disc, 0.0))
        keep(-b - root, disc >= 0)
    # cylinder body between the caps
    oa = o - heads
    du = u @ d
    d_perp = d - du[:, None] * u
    oa_u = np.einsum("ij,ij->i", oa, u)
    oc_perp = oa - oa_u[:, None] * u
    a = np.einsum("ij,ij->i", d_perp, d_perp)
    b = np.einsum("ij,ij->i", d_perp, oc_perp)
    c = np.einsum("ij,ij->i", oc_perp, oc_perp) - r2
    disc = b * b - a * c
    usable = (a > 1e-18) & (disc >= 0) & (length > 1e-12)
    s = (-b - np.sqrt(np.maximum(disc, 0.0))) / np.where(a > 1e-18, a, 1.0)
    along = oa_u + s * du
    keep(s, usable & (along >= 0) & (along <= length))
    # origin inside a capsule: distance 0
    t = np.clip(oa_u, 0.0, length)
    nearest = heads + t[:, None] * u
    inside = np.einsum("ij,ij->i", o - nearest, o - nearest) <= r2
    return np.where(inside, 0.0, best)


def pick(ray_origin, ray_direction, to_root: np.ndarray, skeleton: Skeleton, *, tails: np.ndarray | None = None,
         visible: np.ndarray | None = None, radius_scale: float = RADIUS_SCALE,
         min_radius: float | None = None) -> tuple[int, float]:
    """The bone whose posed shape the ray hits first: ``(bone index, distance along the ray)`` or ``(-1, inf)``.

    ``ray_origin`` and ``ray_direction`` (3,) are in the space of ``to_root`` (J, 4, 4); the direction need not be
    unit length (distances are in that space's units). ``visible`` (J,) bools leaves hidden bones out.
    """
    origin = np.asarray(ray_origin, dtype=np.float64).reshape(-1)
    direction = np.asarray(ray_direction, dtype=np.float64).reshape(-1)
    if origin.shape != (3,) or direction.shape != (3,):
        raise DragonflyValidationError(f"pick: ray origin and direction expected (3,), got {origin.shape} and "
                                       f"{direction.shape}")
    if not (np.all(np.isfinite(origin)) and np.all(np.isfinite(direction))):
        raise DragonflyValidationError("pick: the ray is not finite")
    norm = np.linalg.norm(direction)
    if norm < 1e-12:
        raise DragonflyValidationError("pick: the ray direction is zero")
    to_root = np.asarray(to_root, dtype=np.float64)
    if to_root.ndim != 3:
        raise DragonflyValidationError(f"pick: to_root expected ({skeleton.bone_count}, 4, 4), got {to_root.shape}")
    heads, tail_points, radii = bone_segments(to_root, skeleton, tails, radius_scale, min_radius)
    distances = ray_capsule_distance(origin, direction / norm, heads, tail_points, radii)
    if visible is not None:
        visible = np.asarray(visible, dtype=bool)
        if visible.shape != (skeleton.bone_count,):
            raise DragonflyValidationError(f"pick: visible expected ({skeleton.bone_count},), got {visible.shape}")
        distances = np.where(visible, distances, np.inf)
    if not np.any(np.isfinite(distances)):
        return -1, float("inf")
    # ties (nested capsules at the same depth): the thinner bone, which is the more specific choice
    order = np.lexsort((radii, distances))
    best = int(order[0])
    return best, float(distances[best])
