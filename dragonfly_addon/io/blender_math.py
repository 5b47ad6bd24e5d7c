"""Conversions at the Blender boundary: quaternion order, matrix layout, scene frame rate, shear of a basis.

Blender's mathutils quaternions are scalar-first ``(w, x, y, z)``; the core's are scalar-last ``(x, y, z, w)``.
This module is the one place that converts between them, in functions whose names say ``wxyz``.
Blender stores 4x4 matrices column-major in ``foreach_get``/``foreach_set`` buffers; the core uses row-major
``(..., 4, 4)`` arrays with column vectors. Nothing here imports bpy: it works on numpy arrays.
"""

from __future__ import annotations

import numpy as np

from ..core.transforms import SHEAR_TOLERANCE


def wxyz_to_xyzw(quaternions) -> np.ndarray:
    """Blender ``(..., 4)`` ``(w, x, y, z)`` quaternions -> core ``(x, y, z, w)``."""
    q = np.asarray(quaternions, dtype=np.float64)
    return np.concatenate([q[..., 1:4], q[..., :1]], axis=-1)


def xyzw_to_wxyz(quaternions) -> np.ndarray:
    """Core ``(..., 4)`` ``(x, y, z, w)`` quaternions -> Blender ``(w, x, y, z)``."""
    q = np.asarray(quaternions, dtype=np.float64)
    return np.concatenate([q[..., 3:4], q[..., :3]], axis=-1)


def matrices_from_blender_buffer(flat, count: int) -> np.ndarray:
    """A flat ``foreach_get`` buffer of ``count`` Blender 4x4 matrices (column-major) -> (count, 4, 4) row-major."""
    return np.asarray(flat, dtype=np.float64).reshape(count, 4, 4).transpose(0, 2, 1).copy()


def scene_fps(scene) -> float:
    """Frames per second of a Blender scene: ``render.fps / render.fps_base``."""
    return float(scene.render.fps) / float(scene.render.fps_base)


def shear_and_scale(matrix3) -> tuple[float, bool]:
    """How far a 3x3 basis is from ``R @ diag(s)`` (relative shear), and whether its scale is non-uniform."""
    m = np.asarray(matrix3, dtype=np.float64)
    lengths = np.linalg.norm(m, axis=0)
    safe = np.where(lengths > 1e-300, lengths, 1.0)
    unit = m / safe
    gram = unit.T @ unit
    shear = float(np.max(np.abs(gram - np.eye(3))))
    non_uniform = bool(np.ptp(lengths) > SHEAR_TOLERANCE * max(float(lengths.max()), 1e-300))
    return shear, non_uniform
