"""The numba kernels behind :mod:`.kernels`: one loop per job, compiled once (``cache=True``).

Each kernel does per vertex or per character what the numpy path does per block, with the same formulas in the
same order (same tolerance, not the same bits): fused LBS of positions and normals (any number of influences,
the arrays' own dtype), dual quaternion skinning, sampling (key search with a forward-playback cursor per time
base, the ulp snapping rule, STEP / NEAREST / LINEAR / CUBICSPLINE), local -> to-root -> palette in
parents-first order, and the float32 crowd (sample -> compose -> to-root -> palette in float32, one pass per
character; key choice and weights from the float64 times). Every job has a serial driver and a ``prange`` driver (parallel
over vertices or characters; the thread count is numba's, set by the caller from :func:`.parallel.thread_count`),
except four-influence LBS and the float32 crowd: their ``nogil`` range kernels run on the shared pool's threads
(:func:`.parallel.pull_chunks`), which a busy machine slows less than numba's static ``prange`` shares.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

import numba
import numpy as np
from numba import njit, prange

#: the compiled kernels are cached per user, not beside this file (unless ``NUMBA_CACHE_DIR`` says where): the
#: source tree and the Blender extension's folder stay clean (Blender's extension builder would pack the cache)
_CACHE_DIR_BEFORE = numba.config.CACHE_DIR
if not _CACHE_DIR_BEFORE:
    numba.config.CACHE_DIR = str(Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
                                 / "dragonfly" / "numba")

_STEP, _NEAREST, _LINEAR, _CUBIC = 0, 1, 2, 3
#: numba's default "workqueue" threading layer must not run two parallel kernels at once: a call that finds
#: another parallel kernel running takes the serial driver instead
_parallel_lock = threading.Lock()


def run(serial, parallel, threads: int, *args, large: bool = False) -> None:
    """``parallel(*args)`` on ``threads`` numba threads, or ``serial(*args)`` (one thread, or another parallel
    kernel already running in this process). ``large`` jobs take the parallel driver even on one thread: numba
    optimises a ``prange`` loop better (measured on the 2-core machine: 1M-vertex float32 LBS 70 ms serial, 31 ms
    by the parallel driver on one thread), and the launch costs nothing at that size."""
    threads = min(threads, numba.config.NUMBA_NUM_THREADS)
    if (threads > 1 or large) and _parallel_lock.acquire(blocking=False):
        try:
            numba.set_num_threads(threads)
            parallel(*args)
        finally:
            _parallel_lock.release()
    else:
        serial(*args)


# --- linear blend skinning ----------------------------------------------------------------------------------------

#: vertices per block of the LBS kernels: a block's blended matrices (12 x LBS_BLOCK) stay in the L1 cache
LBS_BLOCK = 512
#: floating-point freedoms of the LBS kernels: contraction to FMA, reassociation (SIMD sums), reciprocals; not
#: "no NaN / no inf", so zero-length normals and unweighted vertices keep their tests
_LBS_FASTMATH = {"contract", "reassoc", "arcp", "nsz"}


@njit(cache=True, error_model="numpy", fastmath=_LBS_FASTMATH)
def _lbs_block(rows, b, v0, positions, normals, joints_t, weights_t, unweighted, out_p, out_n, with_normals,
               tiny):
    """Vertices ``v0 : v0 + LBS_BLOCK`` for palette ``b``: influences by influence index (``joints_t`` and
    ``weights_t`` are (K, V)), blended 3x4 rows as 12 planes over the block, then positions and normals."""
    n = min(LBS_BLOCK, positions.shape[0] - v0)
    influences = joints_t.shape[0]
    m = np.zeros((12, LBS_BLOCK), dtype=rows.dtype)
    for k in range(influences):
        for i in range(n):
            j = joints_t[k, v0 + i]
            w = weights_t[k, v0 + i]
            for c in range(12):
                m[c, i] += w * rows[b, j, c]
    for i in range(n):
        v = v0 + i
        if unweighted[v] or influences == 0:
            out_p[b, v, 0] = positions[v, 0]
            out_p[b, v, 1] = positions[v, 1]
            out_p[b, v, 2] = positions[v, 2]
            if with_normals:
                nx, ny, nz = normals[v, 0], normals[v, 1], normals[v, 2]
                length = np.sqrt(nx * nx + ny * ny + nz * nz)
                if not length > 0:
                    length = 1.0
                out_n[b, v, 0] = nx / length
                out_n[b, v, 1] = ny / length
                out_n[b, v, 2] = nz / length
            continue
        px, py, pz = positions[v, 0], positions[v, 1], positions[v, 2]
        out_p[b, v, 0] = m[0, i] * px + m[1, i] * py + m[2, i] * pz + m[3, i]
        out_p[b, v, 1] = m[4, i] * px + m[5, i] * py + m[6, i] * pz + m[7, i]
        out_p[b, v, 2] = m[8, i] * px + m[9, i] * py + m[10, i] * pz + m[11, i]
        if with_normals:
            nx, ny, nz = normals[v, 0], normals[v, 1], normals[v, 2]
            x = m[0, i] * nx + m[1, i] * ny + m[2, i] * nz
            y = m[4, i] * nx + m[5, i] * ny + m[6, i] * nz
            z = m[8, i] * nx + m[9, i] * ny + m[10, i] * nz
            length = max(np.sqrt(x * x + y * y + z * z), tiny)
            out_n[b, v, 0] = x / length
            out_n[b, v, 1] = y / length
            out_n[b, v, 2] = z / length


@njit(cache=True, error_model="numpy")
def lbs_serial(rows, positions, normals, joints_t, weights_t, unweighted, out_p, out_n, with_normals, tiny):
    blocks = (positions.shape[0] + LBS_BLOCK - 1) // LBS_BLOCK
    for i in range(rows.shape[0] * blocks):
        b = i // blocks
        _lbs_block(rows, b, (i - b * blocks) * LBS_BLOCK, positions, normals, joints_t, weights_t, unweighted,
                   out_p, out_n, with_normals, tiny)


@njit(cache=True, error_model="numpy", parallel=True)
def lbs_parallel(rows, positions, normals, joints_t, weights_t, unweighted, out_p, out_n, with_normals, tiny):
    blocks = (positions.shape[0] + LBS_BLOCK - 1) // LBS_BLOCK
    for i in prange(rows.shape[0] * blocks):
        b = i // blocks
        _lbs_block(rows, b, (i - b * blocks) * LBS_BLOCK, positions, normals, joints_t, weights_t, unweighted,
                   out_p, out_n, with_normals, tiny)


@njit(cache=True, error_model="numpy", fastmath=_LBS_FASTMATH, boundscheck=False, nogil=True)
def lbs4_range(rows, b, v0, v1, positions, normals, joints, weights, unweighted, out_p, out_n, with_normals,
               tiny):
    """Vertices ``v0 : v1`` for palette ``b`` with exactly four influences, vertex by vertex (``joints`` and
    ``weights`` (V, 4)): the blended 3x4 rows are twelve scalars in registers (measured: 1.5x the block kernel
    per thread; numba's LLVM makes no gathers, so one vertex at a time is the fastest layout it compiles)."""
    for v in range(v0, v1):
        if unweighted[v]:
            _rest_vertex(b, v, positions, normals, out_p, out_n, with_normals)
            continue
        j0, j1, j2, j3 = joints[v, 0], joints[v, 1], joints[v, 2], joints[v, 3]
        w0, w1, w2, w3 = weights[v, 0], weights[v, 1], weights[v, 2], weights[v, 3]
        m0 = w0 * rows[b, j0, 0] + w1 * rows[b, j1, 0] + w2 * rows[b, j2, 0] + w3 * rows[b, j3, 0]
        m1 = w0 * rows[b, j0, 1] + w1 * rows[b, j1, 1] + w2 * rows[b, j2, 1] + w3 * rows[b, j3, 1]
        m2 = w0 * rows[b, j0, 2] + w1 * rows[b, j1, 2] + w2 * rows[b, j2, 2] + w3 * rows[b, j3, 2]
        m3 = w0 * rows[b, j0, 3] + w1 * rows[b, j1, 3] + w2 * rows[b, j2, 3] + w3 * rows[b, j3, 3]
        m4 = w0 * rows[b, j0, 4] + w1 * rows[b, j1, 4] + w2 * rows[b, j2, 4] + w3 * rows[b, j3, 4]
        m5 = w0 * rows[b, j0, 5] + w1 * rows[b, j1, 5] + w2 * rows[b, j2, 5] + w3 * rows[b, j3, 5]
        m6 = w0 * rows[b, j0, 6] + w1 * rows[b, j1, 6] + w2 * rows[b, j2, 6] + w3 * rows[b, j3, 6]
        m7 = w0 * rows[b, j0, 7] + w1 * rows[b, j1, 7] + w2 * rows[b, j2, 7] + w3 * rows[b, j3, 7]
        m8 = w0 * rows[b, j0, 8] + w1 * rows[b, j1, 8] + w2 * rows[b, j2, 8] + w3 * rows[b, j3, 8]
        m9 = w0 * rows[b, j0, 9] + w1 * rows[b, j1, 9] + w2 * rows[b, j2, 9] + w3 * rows[b, j3, 9]
        m10 = w0 * rows[b, j0, 10] + w1 * rows[b, j1, 10] + w2 * rows[b, j2, 10] + w3 * rows[b, j3, 10]
        m11 = w0 * rows[b, j0, 11] + w1 * rows[b, j1, 11] + w2 * rows[b, j2, 11] + w3 * rows[b, j3, 11]
        px, py, pz = positions[v, 0], positions[v, 1], positions[v, 2]
        out_p[b, v, 0] = m0 * px + m1 * py + m2 * pz + m3
        out_p[b, v, 1] = m4 * px + m5 * py + m6 * pz + m7
        out_p[b, v, 2] = m8 * px + m9 * py + m10 * pz + m11
        if with_normals:
            nx, ny, nz = normals[v, 0], normals[v, 1], normals[v, 2]
            x = m0 * nx + m1 * ny + m2 * nz
            y = m4 * nx + m5 * ny + m6 * nz
            z = m8 * nx + m9 * ny + m10 * nz
            length = max(np.sqrt(x * x + y * y + z * z), tiny)
            out_n[b, v, 0] = x / length
            out_n[b, v, 1] = y / length
            out_n[b, v, 2] = z / length


@njit(cache=True, error_model="numpy", inline="always")
def _rest_vertex(b, v, positions, normals, out_p, out_n, with_normals):
    """An unweighted vertex keeps its rest position and its normalised rest normal."""
    out_p[b, v, 0] = positions[v, 0]
    out_p[b, v, 1] = positions[v, 1]
    out_p[b, v, 2] = positions[v, 2]
    if with_normals:
        nx, ny, nz = normals[v, 0], normals[v, 1], normals[v, 2]
        length = np.sqrt(nx * nx + ny * ny + nz * nz)
        if not length > 0:
            length = 1.0
        out_n[b, v, 0] = nx / length
        out_n[b, v, 1] = ny / length
        out_n[b, v, 2] = nz / length


@njit(cache=True, error_model="numpy")
def lbs4_serial(rows, positions, normals, joints, weights, unweighted, out_p, out_n, with_normals, tiny):
    for b in range(rows.shape[0]):
        lbs4_range(rows, b, 0, positions.shape[0], positions, normals, joints, weights, unweighted, out_p, out_n,
                   with_normals, tiny)


# --- dual quaternion skinning -------------------------------------------------------------------------------------

@njit(cache=True, error_model="numpy", inline="always")
def _dq_vertex(real, dual, remainder, b, v, positions, normals, joints, weights, unweighted, out_p, out_n,
               with_normals):
    r = np.zeros(4)
    d = np.zeros(4)
    s = np.zeros((3, 3))
    if unweighted[v] or joints.shape[1] == 0:
        r[3] = 1.0
        s[0, 0] = s[1, 1] = s[2, 2] = 1.0
    else:
        pivot = joints[v, 0]
        for k in range(joints.shape[1]):
            j = joints[v, k]
            weight = weights[v, k]
            dot = 0.0
            for c in range(4):
                dot += real[b, j, c] * real[b, pivot, c]
            w = -weight if dot < 0 else weight
            for c in range(4):
                r[c] += real[b, j, c] * w
                d[c] += dual[b, j, c] * w
            for i in range(3):
                for c in range(3):
                    s[i, c] += remainder[b, j, i, c] * weight
        norm = np.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2] + r[3] * r[3])
        if not norm > 0:
            norm = 1.0
        for c in range(4):
            r[c] /= norm
            d[c] /= norm
    rx, ry, rz, rw = r[0], r[1], r[2], r[3]
    dx, dy, dz, dw = d[0], d[1], d[2], d[3]
    # translation = 2 (dual * conjugate(real)).xyz (Hamilton product, x y z w)
    tx = 2.0 * (dw * -rx + dx * rw + dy * -rz - dz * -ry)
    ty = 2.0 * (dw * -ry - dx * -rz + dy * rw + dz * -rx)
    tz = 2.0 * (dw * -rz + dx * -ry - dy * -rx + dz * rw)
    for which in range(2 if with_normals else 1):
        source = positions if which == 0 else normals
        p0 = s[0, 0] * source[v, 0] + s[0, 1] * source[v, 1] + s[0, 2] * source[v, 2]
        p1 = s[1, 0] * source[v, 0] + s[1, 1] * source[v, 1] + s[1, 2] * source[v, 2]
        p2 = s[2, 0] * source[v, 0] + s[2, 1] * source[v, 1] + s[2, 2] * source[v, 2]
        # quat_rotate: t = 2 u x p; p + w t + u x t
        c0 = 2.0 * (ry * p2 - rz * p1)
        c1 = 2.0 * (rz * p0 - rx * p2)
        c2 = 2.0 * (rx * p1 - ry * p0)
        q0 = p0 + rw * c0 + (ry * c2 - rz * c1)
        q1 = p1 + rw * c1 + (rz * c0 - rx * c2)
        q2 = p2 + rw * c2 + (rx * c1 - ry * c0)
        if which == 0:
            out_p[b, v, 0] = q0 + tx
            out_p[b, v, 1] = q1 + ty
            out_p[b, v, 2] = q2 + tz
        else:
            length = np.sqrt(q0 * q0 + q1 * q1 + q2 * q2)
            if not length > 0:
                length = 1.0
            out_n[b, v, 0] = q0 / length
            out_n[b, v, 1] = q1 / length
            out_n[b, v, 2] = q2 / length


@njit(cache=True, error_model="numpy")
def dq_serial(real, dual, remainder, positions, normals, joints, weights, unweighted, out_p, out_n, with_normals):
    vertices = positions.shape[0]
    for i in range(real.shape[0] * vertices):
        b = i // vertices
        _dq_vertex(real, dual, remainder, b, i - b * vertices, positions, normals, joints, weights, unweighted,
                   out_p, out_n, with_normals)


@njit(cache=True, error_model="numpy", parallel=True)
def dq_parallel(real, dual, remainder, positions, normals, joints, weights, unweighted, out_p, out_n, with_normals):
    vertices = positions.shape[0]
    for i in prange(real.shape[0] * vertices):
        b = i // vertices
        _dq_vertex(real, dual, remainder, b, i - b * vertices, positions, normals, joints, weights, unweighted,
                   out_p, out_n, with_normals)


# --- sampling -----------------------------------------------------------------------------------------------------
# A table is the tuple built by :func:`table_arrays`: per time-base key (6, Kb) float64 rows key time, interval end,
# snap-low, snap-high, 1 / interval, interval; the next key of each base key; per base (first, last); per slot
# (base, local first key, mode); per key (values, delta, in-tangents, out-tangents) (4, K, 4), or (2, K, 4) without
# CUBICSPLINE slots; the next key of each key; rotation keys' aligned next rotation (Kr, 4) and (angle, 1 / sin(angle)) (2, Kr).

def table_arrays(table) -> tuple:
    """The flat arrays of a :class:`.sampling._KeyTable` the sampling kernels read (built once per table)."""
    cached = getattr(table, "_kernel_arrays", None)
    if cached is None:
        base_f = np.ascontiguousarray(np.stack([table.base_key_times, table.base_t_hi, table.base_snap_lo,
                                                table.base_snap_hi, table.base_inv_dt, table.base_dt]))
        ranges = np.ascontiguousarray(np.stack([table.base_first, table.base_last]).astype(np.int64))
        slots = np.ascontiguousarray(np.stack([table.base_of, table.local_first, table.modes]).astype(np.int64))
        # the kernels read the tangents (rows 2, 3) of CUBICSPLINE slots only: without any, (2, K, 4)
        tangents = (table.in_tangents, table.out_tangents) if len(table.cubic) else ()
        keys_f = np.ascontiguousarray(np.stack([table.values, table.delta, *tangents]))
        table.values, table.delta = keys_f[0], keys_f[1]  # the same numbers, held once
        rot_f = np.ascontiguousarray(np.stack([table.rot_theta, table.rot_inv_sin]))
        cached = (base_f, np.ascontiguousarray(table.base_next, dtype=np.int64), ranges, slots, keys_f,
                  np.ascontiguousarray(table.next_key, dtype=np.int64), np.ascontiguousarray(table.rot_next),
                  rot_f, int(table.rotation_slots))
        table._kernel_arrays = cached
    return cached


@njit(cache=True, error_model="numpy", inline="always")
def _find_keys(t_local, b, cursor, base_f, base_next, ranges, base_key, base_alpha):
    """Per time base ``u``: the key ``base_key[u]`` at take-clock time ``t_local`` and the interpolation weight
    ``base_alpha[u]`` toward the next key; ``cursor[b]`` holds each base's last (unsnapped) key, so forward
    playback finds the next interval without a search. Float64 whatever the output type."""
    for u in range(ranges.shape[1]):
        first, last = ranges[0, u], ranges[1, u]
        t = min(max(t_local, base_f[0, first]), base_f[0, last])
        k = cursor[b, u]
        if not (first <= k <= last and base_f[0, k] <= t < base_f[1, k]):
            if first <= k < last and base_f[0, k + 1] <= t < base_f[1, k + 1]:
                k += 1  # forward playback: the next interval
            else:
                lo, hi = first, last
                while lo < hi:
                    mid = (lo + hi + 1) // 2
                    if base_f[0, mid] <= t:
                        lo = mid
                    else:
                        hi = mid - 1
                k = lo
        cursor[b, u] = k
        # a time within KEY_SNAP_ULPS ulps of a key is that key (the next key's window first)
        if t >= base_f[3, k]:
            k = base_next[k]
            t = base_f[0, k]
        elif t <= base_f[2, k]:
            t = base_f[0, k]
        base_key[u] = k
        base_alpha[u] = (t - base_f[0, k]) * base_f[4, k]


@njit(cache=True, error_model="numpy", inline="always")
def _slerp_store(q, r, wa, wb, out):
    """``out[:4] = normalise(q * wa + r * wb)``: the end of a slerp, for the float64 sampler and the float32 crowd
    (its arrays' own dtype)."""
    q0 = q[0] * wa + r[0] * wb
    q1 = q[1] * wa + r[1] * wb
    q2 = q[2] * wa + r[2] * wb
    q3 = q[3] * wa + r[3] * wb
    norm = np.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
    out[0] = q0 / norm
    out[1] = q1 / norm
    out[2] = q2 / norm
    out[3] = q3 / norm


@njit(cache=True, error_model="numpy", inline="always")
def _sample_one(t_local, b, cursor, base_f, base_next, ranges, slots, keys_f, next_key, rot_next, rot_f,
                rotation_slots, values):
    """Values (S, 4) of every slot at one take-clock time; ``cursor[b]`` holds each base's last (unsnapped) key."""
    bases = ranges.shape[1]
    base_key = np.empty(bases, dtype=np.int64)
    base_alpha = np.empty(bases)
    _find_keys(t_local, b, cursor, base_f, base_next, ranges, base_key, base_alpha)
    for slot in range(slots.shape[1]):
        u = slots[0, slot]
        g = slots[1, slot] + base_key[u]
        a = base_alpha[u]
        mode = slots[2, slot]
        if mode == _CUBIC:
            n = next_key[g]
            s2 = a * a
            s3 = a * a * a
            dt = base_f[5, base_key[u]]
            h00 = 2 * s3 - 3 * s2 + 1
            h10 = (s3 - 2 * s2 + a) * dt
            h01 = -2 * s3 + 3 * s2
            h11 = (s3 - s2) * dt
            for c in range(4):
                values[slot, c] = (h00 * keys_f[0, g, c] + h10 * keys_f[3, g, c] + h01 * keys_f[0, n, c]
                                   + h11 * keys_f[2, n, c])
            if slot < rotation_slots:
                norm = np.sqrt(values[slot, 0] ** 2 + values[slot, 1] ** 2 + values[slot, 2] ** 2
                               + values[slot, 3] ** 2)
                if norm > 1e-300:
                    for c in range(4):
                        values[slot, c] /= norm
                else:
                    values[slot, 0] = values[slot, 1] = values[slot, 2] = 0.0
                    values[slot, 3] = 1.0
            continue
        if mode == _STEP:
            a = 0.0
        elif mode == _NEAREST:
            a = 1.0 if a >= 0.5 else 0.0
        if slot < rotation_slots:
            theta = rot_f[0, g]
            _slerp_store(keys_f[0, g], rot_next[g], np.sin((1.0 - a) * theta) * rot_f[1, g],
                         np.sin(a * theta) * rot_f[1, g], values[slot])
        else:
            for c in range(4):
                values[slot, c] = keys_f[0, g, c] + keys_f[1, g, c] * a


@njit(cache=True, error_model="numpy")
def sample_serial(times, cursor, base_f, base_next, ranges, slots, keys_f, next_key, rot_next, rot_f,
                  rotation_slots, out):
    for b in range(times.shape[0]):
        _sample_one(times[b], b, cursor, base_f, base_next, ranges, slots, keys_f, next_key, rot_next, rot_f,
                    rotation_slots, out[b])


@njit(cache=True, error_model="numpy", parallel=True)
def sample_parallel(times, cursor, base_f, base_next, ranges, slots, keys_f, next_key, rot_next, rot_f,
                    rotation_slots, out):
    for b in prange(times.shape[0]):
        _sample_one(times[b], b, cursor, base_f, base_next, ranges, slots, keys_f, next_key, rot_next, rot_f,
                    rotation_slots, out[b])


# --- local -> to-root -> palette ----------------------------------------------------------------------------------

@njit(cache=True, error_model="numpy", inline="always")
def _compose_into(t, q, s, m):
    """Rows 0..2 of ``T @ R @ S`` into ``m`` (12,), the arithmetic of :func:`.pose._compose_planes`."""
    x, y, z, w = q[0], q[1], q[2], q[3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz, wx, wy, wz = x * y, x * z, y * z, w * x, w * y, w * z
    s0, s1, s2 = s[0] * 2.0, s[1] * 2.0, s[2] * 2.0
    m[0] = s[0] - (yy + zz) * s0
    m[1] = (xy - wz) * s1
    m[2] = (xz + wy) * s2
    m[3] = t[0]
    m[4] = (xy + wz) * s0
    m[5] = s[1] - (xx + zz) * s1
    m[6] = (yz - wx) * s2
    m[7] = t[1]
    m[8] = (xz - wy) * s0
    m[9] = (yz + wx) * s1
    m[10] = s[2] - (xx + yy) * s2
    m[11] = t[2]


@njit(cache=True, error_model="numpy", inline="always")
def _affine_to_root(parents, world):
    """``world`` (J, 12) local 3x4 rows -> to-root rows, parents first (``parents[i] < i``)."""
    for i in range(parents.shape[0]):
        p = parents[i]
        if p < 0:
            continue
        l0, l1, l2, l3 = world[i, 0], world[i, 1], world[i, 2], world[i, 3]
        l4, l5, l6, l7 = world[i, 4], world[i, 5], world[i, 6], world[i, 7]
        l8, l9, l10, l11 = world[i, 8], world[i, 9], world[i, 10], world[i, 11]
        for r in range(3):
            a, b, c, d = world[p, 4 * r], world[p, 4 * r + 1], world[p, 4 * r + 2], world[p, 4 * r + 3]
            world[i, 4 * r] = a * l0 + b * l4 + c * l8
            world[i, 4 * r + 1] = a * l1 + b * l5 + c * l9
            world[i, 4 * r + 2] = a * l2 + b * l6 + c * l10
            world[i, 4 * r + 3] = a * l3 + b * l7 + c * l11 + d


@njit(cache=True, error_model="numpy", inline="always")
def _affine_out(world, inverse_bind, use_bind, out):
    """Write to-root rows (J, 12) to ``out`` (J, 4, 4): as they are, or times ``inverse_bind`` (the palette)."""
    for i in range(world.shape[0]):
        for r in range(3):
            a, b, c, d = world[i, 4 * r], world[i, 4 * r + 1], world[i, 4 * r + 2], world[i, 4 * r + 3]
            for col in range(4):
                if use_bind:
                    out[i, r, col] = (a * inverse_bind[i, 0, col] + b * inverse_bind[i, 1, col]
                                      + c * inverse_bind[i, 2, col] + d * inverse_bind[i, 3, col])
                else:
                    out[i, r, col] = world[i, 4 * r + col]
        for col in range(4):
            out[i, 3, col] = inverse_bind[i, 3, col] if use_bind else (1.0 if col == 3 else 0.0)


@njit(cache=True, error_model="numpy", inline="always")
def _pose_one(b, translations, rotations, scales, parents, inverse_bind, use_bind, out):
    bones = parents.shape[0]
    world = np.empty((bones, 12))
    for i in range(bones):
        _compose_into(translations[b, i], rotations[b, i], scales[b, i], world[i])
    _affine_to_root(parents, world)
    _affine_out(world, inverse_bind, use_bind, out[b])


@njit(cache=True, error_model="numpy")
def pose_serial(translations, rotations, scales, parents, inverse_bind, use_bind, out):
    for b in range(out.shape[0]):
        _pose_one(b, translations, rotations, scales, parents, inverse_bind, use_bind, out)


@njit(cache=True, error_model="numpy", parallel=True)
def pose_parallel(translations, rotations, scales, parents, inverse_bind, use_bind, out):
    for b in prange(out.shape[0]):
        _pose_one(b, translations, rotations, scales, parents, inverse_bind, use_bind, out)


@njit(cache=True, error_model="numpy", inline="always")
def _matrices_one(b, local, parents, inverse_bind, use_bind, out):
    """General 4x4 to-root (and palette) of one pose of local matrices (J, 4, 4)."""
    bones = parents.shape[0]
    world = np.empty((bones, 4, 4))
    for i in range(bones):
        p = parents[i]
        if p < 0:
            world[i] = local[b, i]
        else:
            for r in range(4):
                for c in range(4):
                    world[i, r, c] = (world[p, r, 0] * local[b, i, 0, c] + world[p, r, 1] * local[b, i, 1, c]
                                      + world[p, r, 2] * local[b, i, 2, c] + world[p, r, 3] * local[b, i, 3, c])
    for i in range(bones):
        for r in range(4):
            for c in range(4):
                if use_bind:
                    out[b, i, r, c] = (world[i, r, 0] * inverse_bind[i, 0, c] + world[i, r, 1] * inverse_bind[i, 1, c]
                                       + world[i, r, 2] * inverse_bind[i, 2, c]
                                       + world[i, r, 3] * inverse_bind[i, 3, c])
                else:
                    out[b, i, r, c] = world[i, r, c]


@njit(cache=True, error_model="numpy")
def matrices_serial(local, parents, inverse_bind, use_bind, out):
    for b in range(out.shape[0]):
        _matrices_one(b, local, parents, inverse_bind, use_bind, out)


@njit(cache=True, error_model="numpy", parallel=True)
def matrices_parallel(local, parents, inverse_bind, use_bind, out):
    for b in prange(out.shape[0]):
        _matrices_one(b, local, parents, inverse_bind, use_bind, out)


# --- sample + to-root + palette fused -----------------------------------------------------------------------------

@njit(cache=True, error_model="numpy", inline="always")
def _palette_one(t_local, b, cursor, base_f, base_next, ranges, slots, keys_f, next_key, rot_next, rot_f,
                 rotation_slots, parents, inverse_bind, out):
    bones = parents.shape[0]
    values = np.empty((3 * bones, 4))
    _sample_one(t_local, b, cursor, base_f, base_next, ranges, slots, keys_f, next_key, rot_next, rot_f,
                rotation_slots, values)
    world = np.empty((bones, 12))
    for i in range(bones):
        _compose_into(values[bones + i], values[i], values[2 * bones + i], world[i])
    _affine_to_root(parents, world)
    _affine_out(world, inverse_bind, True, out[b])


@njit(cache=True, error_model="numpy")
def palette_serial(times, cursor, base_f, base_next, ranges, slots, keys_f, next_key, rot_next, rot_f,
                   rotation_slots, parents, inverse_bind, out):
    for b in range(times.shape[0]):
        _palette_one(times[b], b, cursor, base_f, base_next, ranges, slots, keys_f, next_key, rot_next, rot_f,
                     rotation_slots, parents, inverse_bind, out)


@njit(cache=True, error_model="numpy", parallel=True)
def palette_parallel(times, cursor, base_f, base_next, ranges, slots, keys_f, next_key, rot_next, rot_f,
                     rotation_slots, parents, inverse_bind, out):
    for b in prange(times.shape[0]):
        _palette_one(times[b], b, cursor, base_f, base_next, ranges, slots, keys_f, next_key, rot_next, rot_f,
                     rotation_slots, parents, inverse_bind, out)



# --- the float32 crowd: sample -> compose -> to-root -> palette in float32, one pass per character -----------------
# Key search and interpolation weights come from the float64 times (``base_f`` as above, the same cursors and the
# ulp snapping rule); key values, slerp, matrices and the palette product are float32. A table32 is the tuple built
# by :func:`table_arrays32`: per key (values, delta, in-tangents, out-tangents) (4, K, 4) float32; rotation keys'
# aligned next rotation (Kr, 4) and (angle, 1 / sin(angle)) (2, Kr) float32, the angle floored at
# :data:`.sampling._TINY_ANGLE_32` (equal keys' 1e-150 underflows float32; any angle this small gives those weights).

#: floating-point freedoms of the float32 crowd kernel: FMA contraction only (no reassociation: the sums keep the
#: numpy path's order, so its float32 tolerance holds; NaN and inf propagate as there)
_POSE32_FASTMATH = {"contract"}


def table_arrays32(table, tiny_angle: float) -> tuple:
    """The float32 key arrays of a :class:`.sampling._KeyTable` the float32 crowd kernel reads (built once).

    (Measured and left out: one 64-byte record per key in place of the three arrays, and a polynomial float32
    sine in place of ``sinf``; neither was faster on the mocap crowd.)"""
    cached = getattr(table, "_kernel_arrays32", None)
    if cached is None:
        base_f, base_next, ranges, slots, keys_f, next_key, rot_next, rot_f, rotation_slots = table_arrays(table)
        theta = np.maximum(rot_f[0], tiny_angle)
        rot32 = np.ascontiguousarray(np.stack([theta, 1.0 / np.sin(theta)]), dtype=np.float32)
        cached = (base_f, base_next, ranges, slots, np.ascontiguousarray(keys_f, dtype=np.float32), next_key,
                  np.ascontiguousarray(rot_next, dtype=np.float32), rot32, rotation_slots)
        table._kernel_arrays32 = cached
    return cached


@njit(cache=True, error_model="numpy", fastmath=_POSE32_FASTMATH, inline="always")
def _sample32(base_key, base_alpha, base_f, slots, keys_f, next_key, rot_next, rot_f, rotation_slots, values,
              order):
    """The float32 value of the slots ``order`` names into ``values`` (S, 4), from the keys and weights
    :func:`_find_keys` chose."""
    one = np.float32(1.0)
    for index in range(order.shape[0]):
        slot = order[index]
        u = slots[0, slot]
        k = base_key[u]
        g = slots[1, slot] + k
        mode = slots[2, slot]
        alpha = base_alpha[u]
        if mode == _CUBIC:
            a = np.float32(alpha)
            n = next_key[g]
            s2 = a * a
            s3 = a * a * a
            dt = np.float32(base_f[5, k])
            h00 = np.float32(2.0) * s3 - np.float32(3.0) * s2 + one
            h10 = (s3 - np.float32(2.0) * s2 + a) * dt
            h01 = np.float32(-2.0) * s3 + np.float32(3.0) * s2
            h11 = (s3 - s2) * dt
            for c in range(4):
                values[slot, c] = (h00 * keys_f[0, g, c] + h10 * keys_f[3, g, c] + h01 * keys_f[0, n, c]
                                   + h11 * keys_f[2, n, c])
            if slot < rotation_slots:
                norm = np.sqrt(values[slot, 0] ** 2 + values[slot, 1] ** 2 + values[slot, 2] ** 2
                               + values[slot, 3] ** 2)
                if norm > np.float32(1e-30):
                    for c in range(4):
                        values[slot, c] /= norm
                else:
                    values[slot, 0] = values[slot, 1] = values[slot, 2] = np.float32(0.0)
                    values[slot, 3] = one
            continue
        if mode == _STEP:
            alpha = 0.0
        elif mode == _NEAREST:
            alpha = 1.0 if alpha >= 0.5 else 0.0
        a = np.float32(alpha)
        if slot < rotation_slots:
            theta = rot_f[0, g]
            _slerp_store(keys_f[0, g], rot_next[g], np.sin((one - a) * theta) * rot_f[1, g],
                         np.sin(a * theta) * rot_f[1, g], values[slot])
        else:
            for c in range(3):
                values[slot, c] = keys_f[0, g, c] + keys_f[1, g, c] * a


@njit(cache=True, error_model="numpy", fastmath=_POSE32_FASTMATH, inline="always")
def _palette32_one(t_local, b, cursor, base_f, base_next, ranges, slots, keys_f, next_key, rot_next, rot_f,
                   rotation_slots, parents, inverse_bind, affine, out, world, base_key, base_alpha, values, order):
    """One character's float32 palette into ``out[b]``: every slot's value into ``values`` (S, 4), then per bone
    (parents first) compose ``T @ R @ S``, times the parent's finished to-root rows, times ``inverse_bind``
    (``affine``: every inverse bind's last row is 0 0 0 1, so its products with it are left out)."""
    bones = parents.shape[0]
    _find_keys(t_local, b, cursor, base_f, base_next, ranges, base_key, base_alpha)
    _sample32(base_key, base_alpha, base_f, slots, keys_f, next_key, rot_next, rot_f, rotation_slots, values,
              order)
    two = np.float32(2.0)
    for i in range(bones):
        x, y, z, w = values[i, 0], values[i, 1], values[i, 2], values[i, 3]
        sx, sy, sz = values[2 * bones + i, 0], values[2 * bones + i, 1], values[2 * bones + i, 2]
        xx, yy, zz = x * x, y * y, z * z
        xy, xz, yz, wx, wy, wz = x * y, x * z, y * z, w * x, w * y, w * z
        s0, s1, s2 = sx * two, sy * two, sz * two
        l0 = sx - (yy + zz) * s0
        l1 = (xy - wz) * s1
        l2 = (xz + wy) * s2
        l3 = values[bones + i, 0]
        l4 = (xy + wz) * s0
        l5 = sy - (xx + zz) * s1
        l6 = (yz - wx) * s2
        l7 = values[bones + i, 1]
        l8 = (xz - wy) * s0
        l9 = (yz + wx) * s1
        l10 = sz - (xx + yy) * s2
        l11 = values[bones + i, 2]
        p = parents[i]
        if p < 0:
            world[i, 0], world[i, 1], world[i, 2], world[i, 3] = l0, l1, l2, l3
            world[i, 4], world[i, 5], world[i, 6], world[i, 7] = l4, l5, l6, l7
            world[i, 8], world[i, 9], world[i, 10], world[i, 11] = l8, l9, l10, l11
        else:
            for r in range(3):
                pa, pb, pc, pd = world[p, 4 * r], world[p, 4 * r + 1], world[p, 4 * r + 2], world[p, 4 * r + 3]
                world[i, 4 * r] = pa * l0 + pb * l4 + pc * l8
                world[i, 4 * r + 1] = pa * l1 + pb * l5 + pc * l9
                world[i, 4 * r + 2] = pa * l2 + pb * l6 + pc * l10
                world[i, 4 * r + 3] = pa * l3 + pb * l7 + pc * l11 + pd
        for r in range(3):
            a, bb, c, d = world[i, 4 * r], world[i, 4 * r + 1], world[i, 4 * r + 2], world[i, 4 * r + 3]
            if affine:
                for col in range(3):
                    out[b, i, r, col] = (a * inverse_bind[i, 0, col] + bb * inverse_bind[i, 1, col]
                                         + c * inverse_bind[i, 2, col])
                out[b, i, r, 3] = (a * inverse_bind[i, 0, 3] + bb * inverse_bind[i, 1, 3] + c * inverse_bind[i, 2, 3]
                                   + d)
            else:
                for col in range(4):
                    out[b, i, r, col] = (a * inverse_bind[i, 0, col] + bb * inverse_bind[i, 1, col]
                                         + c * inverse_bind[i, 2, col] + d * inverse_bind[i, 3, col])
        for col in range(4):
            out[b, i, 3, col] = inverse_bind[i, 3, col]


@njit(cache=True, error_model="numpy", inline="always")
def _affine_binds(inverse_bind):
    """Whether every inverse bind matrix's last row is exactly 0 0 0 1."""
    for i in range(inverse_bind.shape[0]):
        if not (inverse_bind[i, 3, 0] == 0 and inverse_bind[i, 3, 1] == 0 and inverse_bind[i, 3, 2] == 0
                and inverse_bind[i, 3, 3] == 1):
            return False
    return True


@njit(cache=True, error_model="numpy", fastmath=_POSE32_FASTMATH, nogil=True)
def palette32_range(c0, c1, times, cursor, base_f, base_next, ranges, slots, keys_f, next_key, rot_next, rot_f,
                    rotation_slots, parents, inverse_bind, out):
    """Characters ``c0 : c1`` (the serial driver is the whole range; the shared pool's threads pull ranges). A slot
    whose time base has one key and is not CUBICSPLINE (an unkeyed channel's rest value, most slots of mocap) has
    the same value at every time: it is sampled for the first character only."""
    world = np.empty((parents.shape[0], 12), dtype=np.float32)
    base_key = np.empty(ranges.shape[1], dtype=np.int64)
    base_alpha = np.empty(ranges.shape[1])
    count = slots.shape[1]
    values = np.zeros((count, 4), dtype=np.float32)
    every = np.arange(count)
    varying = np.empty(count, dtype=np.int64)
    n = 0
    for slot in range(count):
        u = slots[0, slot]
        if slots[2, slot] == _CUBIC or ranges[0, u] != ranges[1, u]:
            varying[n] = slot
            n += 1
    varying = varying[:n]
    affine = _affine_binds(inverse_bind)
    for b in range(c0, c1):
        _palette32_one(times[b], b, cursor, base_f, base_next, ranges, slots, keys_f, next_key, rot_next, rot_f,
                       rotation_slots, parents, inverse_bind, affine, out, world, base_key, base_alpha, values,
                       every if b == c0 else varying)


@njit(cache=True, error_model="numpy", fastmath=_POSE32_FASTMATH)
def palette32_serial(times, cursor, base_f, base_next, ranges, slots, keys_f, next_key, rot_next, rot_f,
                     rotation_slots, parents, inverse_bind, out):
    palette32_range(0, times.shape[0], times, cursor, base_f, base_next, ranges, slots, keys_f, next_key, rot_next,
                    rot_f, rotation_slots, parents, inverse_bind, out)


@njit(cache=True, error_model="numpy", boundscheck=False, nogil=True)
def lattice_keys(buffer, stream_first, unary_first, unary_bits, widths, block0, r0, low0, unary0, orders, q_prev,
                 d_prev, from_start, block, out):
    """Lattice indices ``out`` (rows, n) int64 of compressed-take components read from their checkpoint
    (``compressed_sampling._component_keys``'s numpy arithmetic, one residual at a time): per row its first block
    ``block0``, first residual ``r0``, bit in the residual stream ``low0`` and in the unary parts ``unary0``, its
    prediction order and state; ``from_start``: the checkpoint is key 0 (the first ``order`` keys are the initial
    values ``q_prev``, ``d_prev``). ``buffer`` is the take's byte buffer (padded by 8 zero bytes)."""
    rows, n = out.shape
    last_byte = buffer.shape[0] - 1
    last_block = widths.shape[0] - 1
    for i in range(rows):
        order = orders[i]
        low_bit = low0[i]
        unary_bit = unary0[i]
        q = q_prev[i]
        d = d_prev[i]
        r = r0[i]
        for j in range(n):
            if from_start and j < order:  # keys before the first residual: the initial values
                if j == 1:
                    q = q + d
                out[i, j] = q
                continue
            b = block0[i] + r // block
            w = np.int64(widths[min(b, last_block)]) if last_block >= 0 else np.int64(0)
            byte = stream_first + (low_bit >> 3)
            word = np.uint64(0)
            for t in range(5):
                word |= np.uint64(buffer[min(byte + t, last_byte)]) << np.uint64(8 * t)
            word >>= np.uint64(low_bit & 7)
            low = word & ((np.uint64(1) << np.uint64(w)) - np.uint64(1))
            low_bit += w
            high = np.uint64(0)
            while unary_bit < unary_bits:
                bit = (buffer[unary_first + (unary_bit >> 3)] >> (unary_bit & 7)) & 1
                unary_bit += 1
                if bit:
                    break
                high += np.uint64(1)
            residual = (high << np.uint64(w)) | low
            r += 1
            if order == 0:
                out[i, j] = np.int64(residual)
                continue
            signed = np.int64(residual >> np.uint64(1)) ^ -np.int64(residual & np.uint64(1))
            if order == 2:
                d = d + signed
                q = q + d
            else:
                q = q + signed
            out[i, j] = q


numba.config.CACHE_DIR = _CACHE_DIR_BEFORE  # every kernel above has its cache: other numba users keep numba's default
