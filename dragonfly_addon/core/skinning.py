"""Skinning: deform positions and normals by a palette of final bone matrices.

Linear blend skinning with four influences is what a GPU vertex shader does, vectorised over vertices and any
leading batch axes. Weights are divided by their sum (see :mod:`.model`); unweighted vertices keep their rest
position. Normals are transformed by the blended 3x3 and renormalised (exact for rotations and uniform scale, as
in a shader). Dual quaternion skinning follows Blender's "Preserve Volume": the rigid part of each matrix blends
as a dual quaternion, the remaining scale/shear part blends linearly and is applied first.

Speed: the palette's top three rows are flattened to (J, 12) so one ``np.take`` gathers every influence of a block
of vertices; an ``einsum`` blends them and two more apply the blend. Vertices are processed in blocks that stay in
cache, spread over a small thread pool (numpy releases the GIL in these calls). A :class:`Geometry` keeps the
prepared per-vertex data (normalised weights, index arrays) in a plan cached on it, keyed by the identity of its
arrays: replace an array (``geometry.positions = new``) rather than writing into it after skinning.

With numba (:mod:`.kernels`) LBS is one fused pass per vertex: four influences (the usual layout) take a kernel
that keeps the blended 3x4 rows in registers and reads uint16 joints prepared once in the plan, one share of the
vertices per thread; other influence counts and dual quaternions take the block and per-vertex kernels.
"""

from __future__ import annotations

import numpy as np

from . import kernels
from .errors import DragonflyValidationError
from .model import Geometry, normalize_weights
from .parallel import pull_chunks, run_shared, thread_count
from .transforms import matrix3_to_quat, quat_multiply, quat_rotate

#: most vertices per block; many influences make blocks smaller so that a block's gathered influences
#: (block, K, 12) stay within BLOCK_BYTES (measured on the 2-core machine: 8192 vertices beat 4096 and matched 16384)
BLOCK_VERTICES = 8192
BLOCK_BYTES = 3 << 20
#: below this many skinned vertices (batch x V) everything is done in one vectorised pass on the calling thread
THREAD_MIN_VERTICES = 2 * BLOCK_VERTICES

def _influences(geometry: Geometry, joints, weights):
    if joints is None:
        joints, weights = geometry.all_influences()
    joints = np.asarray(joints)
    weights, unweighted = normalize_weights(weights)
    return joints, weights, unweighted


class _Plan:
    """Per-vertex data prepared once for a dtype: contiguous inputs, intp joints, normalised weights."""

    def __init__(self, positions, normals, joints, weights, dtype, sources=()):
        joints, weights64, unweighted = _influences(None, joints, weights)
        self.sources = sources
        self.positions = np.ascontiguousarray(positions, dtype=dtype)
        self.normals = None if normals is None else np.ascontiguousarray(normals, dtype=dtype)
        if self.positions.ndim != 2 or self.positions.shape[1] != 3:
            raise DragonflyValidationError(f"skin: positions expected (V, 3), got {self.positions.shape}")
        v = len(self.positions)
        if self.normals is not None and self.normals.shape != (v, 3):
            raise DragonflyValidationError(f"skin: normals expected ({v}, 3), got {self.normals.shape}")
        if joints.ndim != 2 or joints.shape[0] != v or weights64.shape != joints.shape:
            raise DragonflyValidationError(
                f"skin: joints and weights expected (V, K) for {v} vertices, got {joints.shape} and {weights64.shape}")
        if joints.size and not np.issubdtype(joints.dtype, np.integer):
            raise DragonflyValidationError(f"skin: joints must be integers, got {joints.dtype}")
        self.joints = np.ascontiguousarray(joints, dtype=np.intp)
        self.weights = np.ascontiguousarray(weights64, dtype=dtype)
        self.weights64 = weights64
        self.unweighted_mask = unweighted
        self.unweighted = np.flatnonzero(unweighted)
        self.joint_min = int(self.joints.min()) if self.joints.size else 0
        self.joint_max = int(self.joints.max()) if self.joints.size else -1
        self.dtype = np.dtype(dtype)


def _plan_for(geometry, positions, normals, joints, weights, dtype) -> _Plan:
    if geometry is None or joints is not None:
        if joints is None:
            raise DragonflyValidationError("skin: joints and weights are required without a Geometry")
        return _Plan(positions, normals, joints, weights, dtype)
    joints, weights = geometry.all_influences()
    sources = (positions, normals, geometry.joints, geometry.weights, geometry.extra_joints, geometry.extra_weights)
    cache = geometry.__dict__.setdefault("_skin_plans", {})
    key = np.dtype(dtype).str
    plan = cache.get(key)
    if plan is None or len(plan.sources) != len(sources) or any(a is not b for a, b in zip(plan.sources, sources)):
        plan = _Plan(positions, normals, joints, weights, dtype, sources)
        cache[key] = plan
    return plan


def skin(palette: np.ndarray, geometry: Geometry | None = None, *, positions=None, normals=None, joints=None,
         weights=None, method: str = "linear", dtype=np.float64, threads: int | None = None):
    """Skinned ``(positions, normals)`` (..., V, 3) for palettes (..., J, 4, 4); normals is None if absent.

    Pass a :class:`Geometry`, or ``positions``/``normals``/``joints``/``weights`` arrays directly.
    ``method`` is ``"linear"`` (LBS) or ``"dual_quaternion"``. ``dtype=np.float32`` halves memory traffic.
    ``threads``: 1 runs a large linear job on the calling thread, more spreads its blocks over the shared worker
    pool (default :func:`thread_count`).
    """
    palette = np.asarray(palette)
    if palette.ndim < 3 or palette.shape[-2:] != (4, 4):
        raise DragonflyValidationError(f"skin: palette expected (..., J, 4, 4), got {palette.shape}")
    if geometry is not None:
        positions = geometry.positions if positions is None else positions
        normals = geometry.normals if normals is None else normals
    if positions is None:
        raise DragonflyValidationError("skin: no positions (pass a Geometry or positions=)")
    if method not in ("linear", "dual_quaternion"):
        raise DragonflyValidationError(f"skin: unknown method {method!r} (use 'linear' or 'dual_quaternion')")
    plan = _plan_for(geometry, positions, normals, joints, weights, dtype)
    if plan.joints.size and (plan.joint_min < 0 or plan.joint_max >= palette.shape[-3]):
        bad = plan.joint_max if plan.joint_max >= palette.shape[-3] else plan.joint_min
        raise DragonflyValidationError(
            f"skin: joint index {bad} out of range for a palette of {palette.shape[-3]} bones")
    compiled = kernels.kernels()
    if compiled is not None:
        return _skin_compiled(compiled, palette, plan, method, threads)
    if method == "linear":
        return _skin_linear(palette, plan, threads)
    return _skin_dq(palette, plan.positions, plan.normals, plan.joints, plan.weights64, plan.unweighted_mask,
                    plan.dtype)


def _skin_linear(palette: np.ndarray, plan: _Plan, threads: int | None):
    dtype = plan.dtype
    batch = palette.shape[:-3]
    j = palette.shape[-3]
    rows = np.ascontiguousarray(palette[..., :3, :], dtype=dtype).reshape((-1, j, 12))  # (B, J, 12)
    b_count = rows.shape[0]
    v = len(plan.positions)
    out_p = np.empty((b_count, v, 3), dtype=dtype)
    out_n = None if plan.normals is None else np.empty((b_count, v, 3), dtype=dtype)
    if v and b_count:
        # Work items: (batch range, vertex range) blocks of about BLOCK_VERTICES skinned vertices.
        block = BLOCK_BYTES // (max(plan.joints.shape[1], 1) * 12 * dtype.itemsize)
        block = max(1024, min(BLOCK_VERTICES, block))
        per_block = max(1, block // v) if v < block else 1
        v_step = min(v, block)
        items = [(b0, min(b0 + per_block, b_count), v0, min(v0 + v_step, v))
                 for b0 in range(0, b_count, per_block) for v0 in range(0, v, v_step)]
        workers = thread_count() if threads is None else max(1, int(threads))
        def run(share) -> None:
            for item in share:
                _lbs_block(rows, plan, out_p, out_n, *item)

        if workers > 1 and len(items) > 1 and b_count * v >= THREAD_MIN_VERTICES:
            run_shared(run, items, workers)
        else:
            run(items)
        if len(plan.unweighted):
            out_p[:, plan.unweighted] = plan.positions[plan.unweighted]
            if out_n is not None:
                rest = plan.normals[plan.unweighted]
                length = np.sqrt(np.einsum("vi,vi->v", rest, rest))
                out_n[:, plan.unweighted] = rest / np.where(length > 0, length, 1)[:, None]
    out_p = out_p.reshape(batch + (v, 3))
    return out_p, (None if out_n is None else out_n.reshape(batch + (v, 3)))


def _skin_compiled(compiled, palette: np.ndarray, plan: _Plan, method: str, threads: int | None):
    """:func:`skin` by the numba kernels (:mod:`.kernels`): one fused pass per vertex, vertices over threads."""
    dtype = plan.dtype
    batch = palette.shape[:-3]
    j = palette.shape[-3]
    v = len(plan.positions)
    flat = palette.reshape((-1, j, 4, 4))
    b_count = flat.shape[0]
    with_normals = plan.normals is not None
    if plan.__dict__.get("joints32") is None:  # half the index traffic of intp
        plan.joints32 = np.ascontiguousarray(plan.joints, dtype=np.int32)
    workers = thread_count() if threads is None else max(1, int(threads))
    large = b_count * v >= THREAD_MIN_VERTICES
    workers = workers if large else 1
    if method == "linear" and plan.joints.shape[1] == 4 and v and b_count:
        return _skin_compiled4(compiled, flat, plan, batch, workers)
    if method == "linear":
        if plan.__dict__.get("joints_t") is None:  # influences by influence index (K, V): the LBS kernels' layout
            plan.joints_t = np.ascontiguousarray(plan.joints32.T)
            plan.weights_t = np.ascontiguousarray(plan.weights.T)
        positions, normals, weights, joints = plan.positions, plan.normals, plan.weights_t, plan.joints_t
        out_p = np.empty((b_count, v, 3), dtype=dtype)
        out_n = np.empty((b_count, v, 3), dtype=dtype) if with_normals else out_p
        rows = np.ascontiguousarray(flat[..., :3, :], dtype=dtype).reshape((b_count, j, 12))
        extra = (dtype.type(np.finfo(dtype).tiny),)
        serial, parallel = compiled.lbs_serial, compiled.lbs_parallel
    else:
        positions = np.ascontiguousarray(plan.positions, dtype=np.float64)
        normals = None if plan.normals is None else np.ascontiguousarray(plan.normals, dtype=np.float64)
        weights, joints = np.ascontiguousarray(plan.weights64), plan.joints32
        out_p = np.empty((b_count, v, 3), dtype=np.float64)
        out_n = np.empty((b_count, v, 3), dtype=np.float64) if with_normals else out_p
        real, dual, remainder = matrices_to_dual_quaternions(np.asarray(flat, dtype=np.float64))
        rows = (np.ascontiguousarray(real), np.ascontiguousarray(dual), np.ascontiguousarray(remainder))
        extra = ()
        serial, parallel = compiled.dq_serial, compiled.dq_parallel
    if v and b_count:
        arguments = (rows,) if method == "linear" else rows
        compiled.run(serial, parallel, workers, *arguments, positions, positions if normals is None else normals,
                     joints, weights, plan.unweighted_mask, out_p, out_n, with_normals, *extra, large=large)
    out_p = out_p.astype(dtype, copy=False).reshape(batch + (v, 3))
    out_n = out_n.astype(dtype, copy=False).reshape(batch + (v, 3)) if with_normals else None
    return out_p, out_n


def _skin_compiled4(compiled, flat: np.ndarray, plan: _Plan, batch: tuple, workers: int):
    """Four-influence LBS by the numba kernel that keeps a vertex's blended rows in registers: one call on this
    thread, or one contiguous share per thread pulled by the shared pool's threads (the kernel releases the GIL;
    measured on the shared 2-core machine: pulled shares finish sooner than numba's static ``prange`` shares when
    another process takes a core). Joints are read as uint16 when the palette allows (less index traffic)."""
    dtype = plan.dtype
    b_count, j = flat.shape[:2]
    v = len(plan.positions)
    if plan.__dict__.get("joints4") is None:
        plan.joints4 = plan.joints32.astype(np.uint16) if plan.joint_max < 1 << 16 else plan.joints32
    with_normals = plan.normals is not None
    rows = np.ascontiguousarray(flat[..., :3, :], dtype=dtype).reshape((b_count, j, 12))
    out_p = np.empty((b_count, v, 3), dtype=dtype)
    out_n = np.empty((b_count, v, 3), dtype=dtype) if with_normals else out_p
    normals = plan.normals if with_normals else plan.positions
    tiny = dtype.type(np.finfo(dtype).tiny)
    arguments = (plan.positions, normals, plan.joints4, plan.weights, plan.unweighted_mask, out_p, out_n,
                 with_normals, tiny)
    if workers > 1:
        # one share per thread (of each palette's vertices, or whole palettes), pulled: measured on the loaded
        # 2-core machine, finer chunks and numba's prange both made the median call wait for a descheduled thread
        chunk = v if b_count >= workers else -(-v // -(-workers // b_count))
        items = [(b, v0) for b in range(b_count) for v0 in range(0, v, chunk)]
        kernel = compiled.lbs4_range
        pull_chunks(lambda item: kernel(rows, item[0], item[1], min(v, item[1] + chunk), *arguments), items,
                    workers)
    else:
        compiled.lbs4_serial(rows, *arguments)
    out_p = out_p.reshape(batch + (v, 3))
    return out_p, (out_n.reshape(batch + (v, 3)) if with_normals else None)


def _unit_into(normal: np.ndarray, out: np.ndarray) -> None:
    """``out = normal / |normal|`` over the last axis; a zero normal stays zero (its length is clamped to tiny)."""
    length = np.einsum("...i,...i->...", normal, normal, optimize=False)
    np.sqrt(length, out=length)
    np.maximum(length, np.finfo(length.dtype).tiny, out=length)
    np.divide(normal, length[..., None], out=out)


def _lbs_block(rows, plan: _Plan, out_p, out_n, b0: int, b1: int, v0: int, v1: int) -> None:
    """Skin vertices v0:v1 for palettes b0:b1 into ``out_p``/``out_n`` (the hot loop; one block stays in cache)."""
    joints = plan.joints[v0:v1]
    weights = plan.weights[v0:v1]
    n = v1 - v0
    if b1 - b0 == 1:
        gathered = np.take(rows[b0], joints, axis=0)  # (n, K, 12)
        blended = np.einsum("vk,vkc->vc", weights, gathered, optimize=False).reshape(n, 3, 4)
        target = out_p[b0, v0:v1]
        np.einsum("vij,vj->vi", blended[..., :3], plan.positions[v0:v1], out=target, optimize=False)
        target += blended[..., 3]
        if out_n is not None:
            normal = np.einsum("vij,vj->vi", blended[..., :3], plan.normals[v0:v1], optimize=False)
            _unit_into(normal, out_n[b0, v0:v1])
        return
    gathered = np.take(rows[b0:b1], joints, axis=1)  # (nb, n, K, 12)
    blended = np.einsum("vk,bvkc->bvc", weights, gathered, optimize=False).reshape(b1 - b0, n, 3, 4)
    target = out_p[b0:b1, v0:v1]
    np.einsum("bvij,vj->bvi", blended[..., :3], plan.positions[v0:v1], out=target, optimize=False)
    target += blended[..., 3]
    if out_n is not None:
        normal = np.einsum("bvij,vj->bvi", blended[..., :3], plan.normals[v0:v1], optimize=False)
        _unit_into(normal, out_n[b0:b1, v0:v1])


def blend_matrices(palette, joints, weights, unweighted, dtype=np.float64) -> np.ndarray:
    """Per-vertex blended 3x4 matrices (..., V, 3, 4): sum over influences of weight * palette[joint]."""
    palette = np.asarray(palette)
    j = palette.shape[-3]
    rows = np.ascontiguousarray(palette[..., :3, :], dtype=dtype).reshape(palette.shape[:-3] + (j, 12))
    joints = np.asarray(joints, dtype=np.intp)
    gathered = np.take(rows, joints, axis=rows.ndim - 2)  # (..., V, K, 12)
    blended = np.einsum("vk,...vkc->...vc", np.asarray(weights, dtype=dtype), gathered, optimize=False)
    blended = blended.reshape(blended.shape[:-1] + (3, 4))
    unweighted = np.asarray(unweighted, dtype=bool)
    if unweighted.any():
        blended[..., unweighted, :, :] = np.eye(3, 4, dtype=dtype)
    return blended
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
