"""Batched rigid-transform helpers.

Conventions: column vectors (``p' = M @ p``), row-major storage so ``M[..., :3, 3]`` is the translation;
quaternions are scalar-last ``(x, y, z, w)``; every function accepts leading batch axes (``...``).
"""

from __future__ import annotations

import math

import numpy as np

from .errors import DragonflyValidationError

IDENTITY_QUAT = np.array([0.0, 0.0, 0.0, 1.0])
#: relative size (against the matrix's scale) of the shear or non-uniform scale a decomposition to TRS may drop: above
#: it the matrix is reported as sheared (one rule for every reader and the Blender bridge)
SHEAR_TOLERANCE = 1e-6


def check_shape(name: str, array: np.ndarray, tail: tuple[int, ...]) -> np.ndarray:
    """Return ``array`` as float64, raising if its trailing axes are not ``tail``."""
    array = np.asarray(array, dtype=np.float64)
    if array.ndim < len(tail) or array.shape[array.ndim - len(tail):] != tail:
        expected = "(..., " + ", ".join(str(n) for n in tail) + ")"
        raise DragonflyValidationError(f"{name}: expected {expected}, got {array.shape}")
    return array


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternions; a zero quaternion becomes the identity."""
    q = np.asarray(q, dtype=np.float64)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    safe = np.where(norm > 1e-300, norm, 1.0)
    out = q / safe
    return np.where(norm > 1e-300, out, IDENTITY_QUAT)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` (apply ``b`` first, then ``a``)."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Conjugate (the inverse of a unit quaternion)."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([-q[..., :3], q[..., 3:]], axis=-1)


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v`` (..., 3) by unit quaternions ``q`` (..., 4)."""
    q = np.asarray(q, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    u = q[..., :3]
    w = q[..., 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def quat_to_matrix3(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4)."""
    q = np.asarray(q, dtype=np.float64)
    x, y, z, w = np.moveaxis(q, -1, 0)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    m = np.empty(q.shape[:-1] + (3, 3))
    m[..., 0, 0] = 1 - 2 * (yy + zz)
    m[..., 0, 1] = 2 * (xy - wz)
    m[..., 0, 2] = 2 * (xz + wy)
    m[..., 1, 0] = 2 * (xy + wz)
    m[..., 1, 1] = 1 - 2 * (xx + zz)
    m[..., 1, 2] = 2 * (yz - wx)
    m[..., 2, 0] = 2 * (xz - wy)
    m[..., 2, 1] = 2 * (yz + wx)
    m[..., 2, 2] = 1 - 2 * (xx + yy)
    return m


# matrix3_to_quat's four candidates (rows k, components x y z w) flattened to 16 entries of a 3x3's 9 numbers
# (index 3 * row + column): twelve are m[a] + sign * m[b]; three are 1 +- m00 +- m11 +- m22; one is 1 + trace
_M2Q_SUMS = [(0, 7, 5, -1), (1, 2, 6, -1), (2, 3, 1, -1), (5, 1, 3, 1), (6, 2, 6, 1), (7, 7, 5, -1),
             (8, 1, 3, 1), (10, 5, 7, 1), (11, 2, 6, -1), (12, 2, 6, 1), (13, 5, 7, 1), (15, 3, 1, -1)]
_M2Q_SUM_AT, _M2Q_A, _M2Q_B = (np.array([e[i] for e in _M2Q_SUMS]) for i in range(3))
_M2Q_SIGN = np.array([float(e[3]) for e in _M2Q_SUMS])
_M2Q_DIAGONAL_AT = np.array([4, 9, 14])
_M2Q_DIAGONAL_SIGN = np.array([[1.0, -1.0, -1.0], [-1.0, 1.0, -1.0], [-1.0, -1.0, 1.0]])


def matrix3_to_quat(m: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) of rotation matrices (..., 3, 3), with ``w >= 0``."""
    m = np.asarray(m, dtype=np.float64)
    lead = m.shape[:-2]
    m9 = m.reshape(lead + (9,))
    m00, m11, m22 = m9[..., 0], m9[..., 4], m9[..., 8]
    trace = m00 + m11 + m22
    # Four candidate formulas; pick per element the one with the largest (stable) divisor. Each entry is built by
    # gathers in whole-array operations (the same sums in the same order as writing them out one by one).
    cands = np.empty(lead + (16,))
    cands[..., _M2Q_SUM_AT] = m9[..., _M2Q_A] + _M2Q_SIGN * m9[..., _M2Q_B]
    diagonal = m9[..., None, [0, 4, 8]] * _M2Q_DIAGONAL_SIGN
    cands[..., _M2Q_DIAGONAL_AT] = ((1 + diagonal[..., 0]) + diagonal[..., 1]) + diagonal[..., 2]
    cands[..., 3] = 1 + trace
    choice = np.argmax(np.stack([trace, m00, m11, m22], axis=-1), axis=-1)
    q = np.take_along_axis(cands.reshape(lead + (4, 4)), choice[..., None, None], axis=-2)[..., 0, :]
    q = quat_normalize(q)
    return np.where(q[..., 3:4] < 0, -q, q)


def _quat_product_to_rotation() -> tuple[np.ndarray, np.ndarray]:
    """``R.flat = outer(q, q).flat @ A + b`` for unit quaternions (x, y, z, w): the matrix as one linear map."""
    a = np.zeros((4, 4, 3, 3))
    x, y, z, w = range(4)
    for (i, j), terms in {
        (0, 0): [(y, y, -2), (z, z, -2)], (1, 1): [(x, x, -2), (z, z, -2)], (2, 2): [(x, x, -2), (y, y, -2)],
        (0, 1): [(x, y, 2), (w, z, -2)], (1, 0): [(x, y, 2), (w, z, 2)],
        (0, 2): [(x, z, 2), (w, y, 2)], (2, 0): [(x, z, 2), (w, y, -2)],
        (1, 2): [(y, z, 2), (w, x, -2)], (2, 1): [(y, z, 2), (w, x, 2)],
    }.items():
        for p, q, c in terms:
            a[p, q, i, j] = c
    return a.reshape(16, 9), np.eye(3).reshape(9)


_QUAT_OUTER_TO_ROTATION, _ROTATION_CONSTANT = _quat_product_to_rotation()


def compose(translations: np.ndarray, rotations: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """4x4 matrices ``T @ R @ S`` from translations (...,3), rotations (...,4) and scales (...,3).

    The rotation is the quaternion's quadratic form applied as one matrix product (few numpy calls per batch).
    """
    translations = np.asarray(translations, dtype=np.float64)
    rotations = np.asarray(rotations, dtype=np.float64)
    scales = np.asarray(scales, dtype=np.float64)
    shape = rotations.shape[:-1]
    if not translations.shape[:-1] == scales.shape[:-1] == shape:  # (broadcast_shapes costs microseconds)
        shape = np.broadcast_shapes(translations.shape[:-1], rotations.shape[:-1], scales.shape[:-1])
    if rotations.shape[:-1] != shape:
        rotations = np.broadcast_to(rotations, shape + (4,))
    if len(rotations.shape) > 1 and math.prod(shape) >= _COMPOSE_COLUMNS_FROM:
        return _compose_columns(translations, rotations, scales, shape)
    q = np.ascontiguousarray(rotations).reshape(-1, 4)
    rot = np.einsum("ni,nj->nij", q, q).reshape(-1, 16) @ _QUAT_OUTER_TO_ROTATION  # 2-D: one BLAS call
    rot += _ROTATION_CONSTANT
    rot = rot.reshape(shape + (3, 3))
    rot *= scales[..., None, :]
    out = np.empty(shape + (4, 4))
    out[..., :3, :3] = rot
    out[..., :3, 3] = translations
    out[..., 3, :] = (0.0, 0.0, 0.0, 1.0)
    return out


#: rotation matrix entry (i, j) off the diagonal is 2 (a + sign b) for these quaternion products (x, y, z, w)
OFF_DIAGONAL_TERMS = {(0, 1): ("xy", "wz", -1), (1, 0): ("xy", "wz", 1), (0, 2): ("xz", "wy", 1),
                      (2, 0): ("xz", "wy", -1), (1, 2): ("yz", "wx", -1), (2, 1): ("yz", "wx", 1)}
#: from this many matrices on, :func:`compose` works column by column (long loops beat the per-matrix overhead)
_COMPOSE_COLUMNS_FROM = 512


def _compose_columns(translations, rotations, scales, shape) -> np.ndarray:
    """:func:`compose` for large batches: each matrix entry as one vectorised expression over all matrices."""
    x, y, z, w = (rotations[..., i] for i in range(4))
    scales = np.broadcast_to(scales, shape + (3,))
    twice = scales * 2.0
    out = np.empty(shape + (4, 4))
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    for i, (a, b) in enumerate(((yy, zz), (xx, zz), (xx, yy))):  # diagonal: s (1 - 2 (a + b))
        term = a + b
        term *= twice[..., i]
        np.subtract(scales[..., i], term, out=out[..., i, i])
    products = {"xy": xy, "xz": xz, "yz": yz, "wx": wx, "wy": wy, "wz": wz}
    for (i, j), (a, b, sign) in OFF_DIAGONAL_TERMS.items():
        a, b = products[a], products[b]
        term = a + b if sign > 0 else a - b
        np.multiply(term, twice[..., j], out=out[..., i, j])  # off-diagonal: 2 (a +- b) s_j
    out[..., :3, 3] = translations
    out[..., 3, :] = (0.0, 0.0, 0.0, 1.0)
    return out


def decompose(matrices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split affine matrices (..., 4, 4) into translation, rotation (x, y, z, w) and scale.

    Shear is dropped (the nearest ``T @ R @ S``); a negative determinant flips the sign of the x scale.
    """
    m = np.asarray(matrices, dtype=np.float64)
    translation = m[..., :3, 3].copy()
    basis = m[..., :3, :3]
    scale = np.linalg.norm(basis, axis=-2)
    det = np.linalg.det(basis)
    scale[..., 0] = np.where(det < 0, -scale[..., 0], scale[..., 0])
    safe = np.where(np.abs(scale) > 1e-300, scale, 1.0)
    rotation = matrix3_to_quat(basis / safe[..., None, :])
    return translation, rotation, scale


def invert_affine(m: np.ndarray) -> np.ndarray:
    """Inverse of affine matrices (..., 4, 4) with a last row of ``0 0 0 1``."""
    m = np.asarray(m, dtype=np.float64)
    inv3 = np.linalg.inv(m[..., :3, :3])
    out = np.zeros(m.shape)
    out[..., :3, :3] = inv3
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", inv3, m[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def slerp(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Shortest-path spherical interpolation of unit quaternions, normalised; ``t`` broadcasts as (..., 1)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    dot = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(dot < 0, -b, b)
    dot = np.abs(dot)
    close = dot > 0.9995
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    safe_sin = np.where(close, 1.0, sin_theta)
    wa = np.where(close, 1.0 - t, np.sin((1.0 - t) * theta) / safe_sin)
    wb = np.where(close, t, np.sin(t * theta) / safe_sin)
    return quat_normalize(wa * a + wb * b)


def nlerp(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Shortest-path normalised linear interpolation of quaternions."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    dot = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(dot < 0, -b, b)
    return quat_normalize(a + (b - a) * t)


def euler_to_quat(angles: np.ndarray, order: str = "XYZ") -> np.ndarray:
    """Quaternions of Euler angles (radians, ..., 3) in Blender's convention.

    ``order`` names the axes in the order they are applied (Blender's ``rotation_mode``), so "XYZ" means
    rotate about X first, then Y, then Z: ``R = Rz @ Ry @ Rx``. ``angles[..., i]`` is the angle about axis X, Y, Z
    for i = 0, 1, 2 whatever the order.
    """
    angles = np.asarray(angles, dtype=np.float64)
    order = order.upper()
    if sorted(order) != ["X", "Y", "Z"]:
        raise DragonflyValidationError(f"Euler order must be a permutation of XYZ, got {order!r}")
    result = np.broadcast_to(IDENTITY_QUAT, angles.shape[:-1] + (4,)).copy()
    for axis_name in order:
        axis = "XYZ".index(axis_name)
        half = angles[..., axis] * 0.5
        q = np.zeros(angles.shape[:-1] + (4,))
        q[..., axis] = np.sin(half)
        q[..., 3] = np.cos(half)
        result = quat_multiply(q, result)
    return result


def quat_to_euler(q: np.ndarray, order: str = "XYZ") -> np.ndarray:
    """Euler angles (radians, ..., 3, indexed X, Y, Z) of unit quaternions, inverse of :func:`euler_to_quat`."""
    order = order.upper()
    if sorted(order) != ["X", "Y", "Z"]:
        raise DragonflyValidationError(f"Euler order must be a permutation of XYZ, got {order!r}")
    m = quat_to_matrix3(q)
    i, j, k = ("XYZ".index(c) for c in order)
    # R = R_k R_j R_i; parity tells the sign pattern of the standard extraction.
    parity = 1.0 if (i, j, k) in ((0, 1, 2), (1, 2, 0), (2, 0, 1)) else -1.0
    sy = np.clip(-parity * m[..., k, i], -1.0, 1.0)
    a_j = np.arcsin(sy)
    cos_j = np.sqrt(m[..., k, j] ** 2 + m[..., k, k] ** 2)
    regular = cos_j > 1e-9
    a_i = np.where(regular, np.arctan2(parity * m[..., k, j], m[..., k, k]),
                   np.arctan2(-parity * m[..., j, k], m[..., j, j]))
    a_k = np.where(regular, np.arctan2(parity * m[..., j, i], m[..., i, i]), 0.0)
    out = np.empty(m.shape[:-2] + (3,))
    out[..., i] = a_i
    out[..., j] = a_j
    out[..., k] = a_k
    return out
