"""Axes: the ``.x`` file's row-vector, left-handed data <-> the core's column-vector, right-handed data.

One place for every conversion (``M_core = F @ M_file.T @ F``, ``F = diag(1, 1, -1, 1)``; points mirror Z;
rotation keys ``(w, x, y, z)`` -> ``(x, y, -z, w)``); the writer uses the exact inverses. :func:`rotate_model` turns a
whole model, for hosts that are Z-up (Blender). Reasons in ``docs/directx-x.md``.
"""

from __future__ import annotations

import numpy as np

from ...animation import Channel, Take, Track
from ...errors import DragonflyError
from ...model import AnimatedModel, Geometry
from ...skeleton import Skeleton
from ...transforms import matrix3_to_quat, quat_multiply

_SIGNS = np.array([1.0, 1.0, -1.0, 1.0])
_FLIP = np.outer(_SIGNS, _SIGNS)  # F @ M @ F for F = diag(1, 1, -1, 1), as an elementwise sign pattern


def matrix_from_x(rows: np.ndarray) -> np.ndarray:
    """File matrices (..., 16) or (..., 4, 4) (row vectors, left-handed) -> core (..., 4, 4) (column, right-handed)."""
    m = np.asarray(rows, dtype=np.float64)
    if m.shape[-1] == 16:
        m = m.reshape(m.shape[:-1] + (4, 4))
    return np.swapaxes(m, -1, -2) * _FLIP


def matrix_to_x(matrices: np.ndarray) -> np.ndarray:
    """Core matrices (..., 4, 4) -> file matrices (..., 4, 4), row-major as written (inverse of matrix_from_x)."""
    return np.swapaxes(np.asarray(matrices, dtype=np.float64) * _FLIP, -1, -2)


def vectors_from_x(v: np.ndarray) -> np.ndarray:
    """Points or directions (..., 3): mirror Z (its own inverse, so also the writer's conversion)."""
    out = np.array(v, dtype=np.float64, copy=True)
    out[..., 2] *= -1.0
    return out


vectors_to_x = vectors_from_x


def quat_wxyz_from_x(wxyz: np.ndarray) -> np.ndarray:
    """File rotation keys ``(w, x, y, z)`` -> core ``(x, y, z, w)``.

    The ordinary matrix of a key's quaternion is the row-vector matrix (``.x`` keys are the conjugate of D3DX's
    own quaternion; assimp: "needs quat inversion"). Transposing it conjugates the quaternion, mirroring Z negates
    x and y again: ``(x, y, -z, w)``.
    """
    q = np.asarray(wxyz, dtype=np.float64)
    return np.stack([q[..., 1], q[..., 2], -q[..., 3], q[..., 0]], axis=-1)


def quat_wxyz_to_x(xyzw: np.ndarray) -> np.ndarray:
    """Core ``(x, y, z, w)`` -> file ``(w, x, y, z)`` (inverse of :func:`quat_wxyz_from_x`)."""
    q = np.asarray(xyzw, dtype=np.float64)
    return np.stack([q[..., 3], q[..., 0], q[..., 1], -q[..., 2]], axis=-1)


def rotate_model(model: AnimatedModel, rotation: np.ndarray) -> AnimatedModel:
    """The model turned by a proper rotation (3, 3) about the origin: ``p' = R @ p`` for every point and pose.

    Root bones' rest and keys are pre-multiplied by R, inverse binds post-multiplied by R^-1, vertices and normals
    rotated; child bones are untouched. Used to go between ``.x``'s Y-up and Blender's Z-up.
    """
    rotation = np.asarray(rotation, dtype=np.float64)
    if rotation.shape != (3, 3) or np.abs(rotation @ rotation.T - np.eye(3)).max() > 1e-9 \
            or np.linalg.det(rotation) < 0:
        raise DragonflyError(f"rotate_model: expected a proper 3x3 rotation, got {rotation.tolist()}")
    q = matrix3_to_quat(rotation)
    r4 = np.eye(4)
    r4[:3, :3] = rotation
    s = model.skeleton
    roots = s.parents < 0
    t = np.where(roots[:, None], s.rest_translations @ rotation.T, s.rest_translations)
    r = np.where(roots[:, None], quat_multiply(q, s.rest_rotations), s.rest_rotations)
    skeleton = Skeleton(s.names, s.parents, t, r, s.rest_scales, s.inverse_bind @ r4.T)
    geometry = model.geometry
    if geometry is not None:
        g = geometry
        geometry = Geometry(g.positions @ rotation.T, g.indices, None if g.normals is None else g.normals @ rotation.T,
                            g.uv0, g.uv1, g.joints, g.weights, g.extra_joints, g.extra_weights, g.material_indices)
    root_names = {s.names[i] for i in np.flatnonzero(roots)}

    def turned(channel: Channel | None, kind: str) -> Channel | None:
        if channel is None:
            return None
        if kind == "translation":
            def f(v):
                return v @ rotation.T
        else:
            def f(v):
                return quat_multiply(q, v)
        tangents = [None if x is None else f(x) for x in (channel.in_tangents, channel.out_tangents)]
        return Channel(channel.times, f(channel.values), channel.interpolation, *tangents)

    takes = []
    for take in model.takes:
        tracks = [Track(tr.bone, turned(tr.translation, "translation"), turned(tr.rotation, "rotation"), tr.scale)
                  if tr.bone in root_names else tr for tr in take.tracks]
        takes.append(Take(take.name, tracks, take.start, take.duration, take.loop, dict(take.metadata)))
    return AnimatedModel(skeleton, geometry, model.materials, takes, name=model.name)
