"""Skinning: deform positions and normals by a palette of final bone matrices.

Linear blend skinning with four influences is what a GPU vertex shader does, vectorised over vertices and any
leading batch axes. Weights are divided by their sum (see :mod:`.model`); unweighted vertices keep their rest
position. Normals are transformed by the blended 3x3 and renormalised (exact for rotations and uniform scale, as
in a shader). Dual quaternion skinning follows Blender's "Preserve Volume": the rigid part of each matrix blends
as a dual quaternion, the remaining scale/shear part blends linearly and is applied first.
"""

from __future__ import annotations

import numpy as np

from .errors import DragonflyValidationError
from .model import ZERO_WEIGHT_SUM, Geometry
from .transforms import matrix3_to_quat, quat_multiply, quat_rotate


def _influences(geometry: Geometry, joints, weights):
    if joints is None:
        joints, weights = geometry.all_influences()
    joints = np.asarray(joints)
    weights = np.asarray(weights, dtype=np.float64)
    total = weights.sum(axis=-1, keepdims=True)
    unweighted = total[..., 0] <= ZERO_WEIGHT_SUM
    weights = np.where(total > ZERO_WEIGHT_SUM, weights / np.where(total > 0, total, 1.0), 0.0)
    return joints, weights, unweighted


def skin(palette: np.ndarray, geometry: Geometry | None = None, *, positions=None, normals=None, joints=None,
         weights=None, method: str = "linear", dtype=np.float64):
    """Skinned ``(positions, normals)`` (..., V, 3) for palettes (..., J, 4, 4); normals is None if absent.

    Pass a :class:`Geometry`, or ``positions``/``normals``/``joints``/``weights`` arrays directly.
    ``method`` is ``"linear"`` (LBS) or ``"dual_quaternion"``. ``dtype=np.float32`` halves memory traffic.
    """
    palette = np.asarray(palette)
    if palette.ndim < 3 or palette.shape[-2:] != (4, 4):
        raise DragonflyValidationError(f"skin: palette expected (..., J, 4, 4), got {palette.shape}")
    if geometry is not None:
        positions = geometry.positions if positions is None else positions
        normals = geometry.normals if normals is None else normals
    if positions is None:
        raise DragonflyValidationError("skin: no positions (pass a Geometry or positions=)")
    joints, weights, unweighted = _influences(geometry, joints, weights)
    if joints.size and (joints.min() < 0 or joints.max() >= palette.shape[-3]):
        raise DragonflyValidationError(
            f"skin: joint index {int(joints.max())} out of range for a palette of {palette.shape[-3]} bones")
    positions = np.asarray(positions, dtype=dtype)
    if method == "linear":
        blended = blend_matrices(palette, joints, weights, unweighted, dtype)
        out_p = _apply(blended, positions, translate=True)
        out_n = None
        if normals is not None:
            out_n = _apply(blended, np.asarray(normals, dtype=dtype), translate=False)
            length = np.linalg.norm(out_n, axis=-1, keepdims=True)
            out_n = out_n / np.where(length > 0, length, 1.0)
        return out_p, out_n
    if method == "dual_quaternion":
        return _skin_dq(palette, positions, normals, joints, weights, unweighted, dtype)
    raise DragonflyValidationError(f"skin: unknown method {method!r} (use 'linear' or 'dual_quaternion')")


def blend_matrices(palette, joints, weights, unweighted, dtype=np.float64) -> np.ndarray:
    """Per-vertex blended 3x4 matrices (..., V, 3, 4): sum over influences of weight * palette[joint]."""
    rows = np.ascontiguousarray(palette[..., :3, :], dtype=dtype)  # (..., J, 3, 4)
    w = weights.astype(dtype)
    blended = rows[..., joints[:, 0], :, :] * w[:, 0, None, None]
    for k in range(1, joints.shape[1]):  # loop over influence slots (4), not vertices
        blended += rows[..., joints[:, k], :, :] * w[:, k, None, None]
    if unweighted.any():
        blended[..., unweighted, :, :] = np.eye(3, 4, dtype=dtype)
    return blended


def _apply(blended: np.ndarray, vectors: np.ndarray, translate: bool) -> np.ndarray:
    out = np.einsum("...vij,vj->...vi", blended[..., :3], vectors)
    if translate:
        out += blended[..., 3]
    return out


def matrices_to_dual_quaternions(matrices: np.ndarray):
    """Split affine matrices into (real, dual) unit dual quaternions of their rigid part and the 3x3 remainder.

    ``M = [R S | t]`` with R the rotation of the normalised basis (as Blender's ``mat4_to_dquat`` does).
    """
    basis = matrices[..., :3, :3]
    lengths = np.linalg.norm(basis, axis=-2, keepdims=True)
    rotation_matrix = basis / np.where(lengths > 0, lengths, 1.0)
    real = matrix3_to_quat(rotation_matrix)
    rotation_matrix = _quat_matrix(real)
    remainder = np.swapaxes(rotation_matrix, -1, -2) @ basis
    t = np.concatenate([matrices[..., :3, 3], np.zeros(matrices.shape[:-2] + (1,))], axis=-1)
    dual = 0.5 * quat_multiply(t, real)
    return real, dual, remainder


def _quat_matrix(q):
    from .transforms import quat_to_matrix3
    return quat_to_matrix3(q)


def _skin_dq(palette, positions, normals, joints, weights, unweighted, dtype):
    real, dual, remainder = matrices_to_dual_quaternions(np.asarray(palette, dtype=np.float64))
    r = real[..., joints, :]  # (..., V, K, 4)
    d = dual[..., joints, :]
    pivot = r[..., :1, :]
    sign = np.where(np.sum(r * pivot, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    w = weights[..., None] * sign
    br = (r * w).sum(axis=-2)
    bd = (d * w).sum(axis=-2)
    bs = (remainder[..., joints, :, :] * weights[..., None, None]).sum(axis=-3)
    norm = np.linalg.norm(br, axis=-1, keepdims=True)
    norm = np.where(norm > 0, norm, 1.0)
    br, bd = br / norm, bd / norm
    # Unweighted vertices: identity rotation, no translation, identity remainder.
    br = np.where(unweighted[..., None], [0.0, 0.0, 0.0, 1.0], br)
    bd = np.where(unweighted[..., None], 0.0, bd)
    bs = np.where(unweighted[..., None, None], np.eye(3), bs)
    conj = np.concatenate([-br[..., :3], br[..., 3:]], axis=-1)
    translation = 2.0 * quat_multiply(bd, conj)[..., :3]
    p = np.einsum("...ij,...j->...i", bs, np.asarray(positions, dtype=np.float64))
    out_p = (quat_rotate(br, p) + translation).astype(dtype)
    out_n = None
    if normals is not None:
        n = np.einsum("...ij,...j->...i", bs, np.asarray(normals, dtype=np.float64))
        n = quat_rotate(br, n)
        length = np.linalg.norm(n, axis=-1, keepdims=True)
        out_n = (n / np.where(length > 0, length, 1.0)).astype(dtype)
    return out_p, out_n
