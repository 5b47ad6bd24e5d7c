"""Bone poses: local matrices, to-root (model-space) poses and the skinning palette (final poses).

Column vectors: ``to_root[i] = to_root[parent[i]] @ local[i]`` and ``final[i] = to_root[i] @ inverse_bind[i]``
(the thesis's row-vector ``ToRoot_i = ToParent_i * ToRoot_p`` transposed).
"""

from __future__ import annotations

import math

import numpy as np

from . import kernels
from .errors import DragonflyValidationError
from .parallel import pull_chunks, thread_count
from .sampling import _TINY_ANGLE_32, compile_take
from .skeleton import Skeleton
from .transforms import OFF_DIAGONAL_TERMS, compose


def local_matrices(pose) -> np.ndarray:
    """Local 4x4 matrices (..., J, 4, 4) of a :class:`LocalPose`."""
    return compose(pose.translations, pose.rotations, pose.scales)


#: up to this many poses per call, to-root uses pointer jumping (log2(depth) steps over all bones) instead of one
#: step per depth level: fewer numpy calls for one character, more arithmetic for a crowd
JUMP_MAX_BATCH = 4


_IDENTITY = np.eye(4)
#: bones per chunk when a large batch goes level by level: a chunk's matrices (2 MB) stay in the L2 cache (per core)
CHUNK_BONES = 16384
#: from this many chunks on, chunks run on the worker threads of :mod:`.parallel`
THREAD_MIN_CHUNKS = 2
#: from this many characters on, the numba kernels spread characters over threads
KERNEL_THREAD_MIN_POSES = 64


def to_root(local, skeleton: Skeleton) -> np.ndarray:
    """Model-space bone matrices (..., J, 4, 4) from local matrices (..., J, 4, 4) or a :class:`LocalPose`.

    ``to_root[i] = to_root[parent[i]] @ local[i]``. Small batches use pointer jumping (ceil(log2(depth)) steps
    over all bones); large batches take one vectorised matrix product per depth level of the hierarchy, bone-major
    (bones on the first axis, so each level gathers contiguous blocks), a cache-sized chunk of poses at a time.
    """
    return _model_space(local, skeleton, None)


def _model_space(local, skeleton: Skeleton, inverse_bind: np.ndarray | None) -> np.ndarray:
    """to_root, and with ``inverse_bind`` the palette ``to_root @ inverse_bind`` computed chunk by chunk."""
    j = skeleton.bone_count
    parts = None
    if isinstance(local, np.ndarray):
        if local.shape[-3:] != (j, 4, 4):
            raise DragonflyValidationError(f"to_root: expected (..., {j}, 4, 4), got {local.shape}")
        batch = local.shape[:-3]
        count = math.prod(batch)
        flat = np.asarray(local, dtype=np.float64).reshape((count, j, 4, 4))
    else:
        translations = np.asarray(local.translations, dtype=np.float64)
        if translations.shape[-2:] != (j, 3):
            raise DragonflyValidationError(f"to_root: expected a pose of (..., {j}, 3) translations, "
                                           f"got {translations.shape}")
        arrays = [translations, np.asarray(local.rotations, dtype=np.float64),
                  np.asarray(local.scales, dtype=np.float64)]
        batch = translations.shape[:-2]
        if not arrays[1].shape[:-2] == arrays[2].shape[:-2] == batch:  # components with different batch shapes
            batch = np.broadcast_shapes(*(a.shape[:-2] for a in arrays))
            arrays = [np.broadcast_to(a, batch + a.shape[-2:]) for a in arrays]
        count = math.prod(batch)
        if j == 0 or count == 0:
            return np.zeros(batch + (j, 4, 4))
        parts = [a.reshape((count, j, a.shape[-1])) for a in arrays]
    if j == 0 or count == 0:
        return np.zeros(batch + (j, 4, 4))
    compiled = kernels.kernels()
    if compiled is not None:
        out = np.empty((count, j, 4, 4))
        bind = skeleton.inverse_bind if inverse_bind is None else np.ascontiguousarray(inverse_bind,
                                                                                      dtype=np.float64)
        threads = thread_count() if count >= KERNEL_THREAD_MIN_POSES else 1
        parents = np.ascontiguousarray(skeleton.parents, dtype=np.int32)
        if parts is None:
            compiled.run(compiled.matrices_serial, compiled.matrices_parallel, threads, np.ascontiguousarray(flat),
                         parents, bind, inverse_bind is not None, out)
        else:
            compiled.run(compiled.pose_serial, compiled.pose_parallel, threads,
                         *(np.ascontiguousarray(a) for a in parts), parents, bind, inverse_bind is not None, out)
        return out.reshape(batch + (j, 4, 4))
    if count <= JUMP_MAX_BATCH:
        buffer = np.empty((count, j + 1, 4, 4))
        buffer[:, :j] = flat if parts is None else compose(*parts)
        buffer[:, j] = _IDENTITY
        for ancestor in skeleton.jump_plan():
            buffer[:, :j] = np.matmul(buffer.take(ancestor, axis=1), buffer[:, :j])
        result = buffer[:, :j]
        if inverse_bind is not None:
            result = np.matmul(result, inverse_bind)
        return result.reshape(batch + (j, 4, 4))
    if parts is None:
        def chunk(c0: int, c1: int) -> np.ndarray:
            return np.ascontiguousarray(flat[c0:c1].swapaxes(0, 1))
    else:
        def chunk(c0: int, c1: int) -> np.ndarray:
            return _compose_bone_major(*(a[c0:c1] for a in parts))
    return _chunked(chunk, count, skeleton, inverse_bind).reshape(batch + (j, 4, 4))


def _compose_bone_major(translations: np.ndarray, rotations: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """Local matrices (J, n, 4, 4), bone-major, of n poses given as (n, J, 3|4) arrays.

    Each component is first copied into a contiguous (J, n) row, so every entry of the matrices is one long
    vectorised expression (the same arithmetic as :func:`compose`).
    """
    return _compose_components(*(np.ascontiguousarray(a.transpose(2, 1, 0)) for a in (translations, rotations, scales)))


def _compose_components(t: np.ndarray, q: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Bone-major local matrices (J, n, 4, 4) from component-major (3|4, J, n) translations, rotations, scales.

    Every entry is computed into its own contiguous (J, n) plane, then one transposing copy lays the matrices
    out (sixteen strided passes over a chunk larger than the cache cost more than that copy).
    """
    planes = np.empty((4, 4) + q.shape[1:])
    _compose_planes(t, q, s, planes)
    planes[3, :3] = 0.0
    planes[3, 3] = 1.0
    return np.ascontiguousarray(planes.transpose(2, 3, 0, 1))


def _chunked(chunk, count: int, skeleton: Skeleton, inverse_bind: np.ndarray | None) -> np.ndarray:
    """Level-by-level to-root (and palette) of ``count`` poses; ``chunk(c0, c1)`` gives bone-major local matrices."""
    j = skeleton.bone_count
    out = np.empty((count, j, 4, 4))
    parents = skeleton.parents
    levels = skeleton.levels()[1:]
    step = max(1, CHUNK_BONES // j)

    def run(c0: int) -> None:
        c1 = min(count, c0 + step)
        bone_major = chunk(c0, c1)
        for level in levels:
            # bones of this level still hold their local matrices: update them in place
            bone_major[level] = np.matmul(bone_major.take(parents[level], axis=0), bone_major[level])
        if inverse_bind is None:
            out[c0:c1] = bone_major.swapaxes(0, 1)
        else:
            np.matmul(bone_major.swapaxes(0, 1), inverse_bind, out=out[c0:c1])

    starts = range(0, count, step)
    if len(starts) >= THREAD_MIN_CHUNKS:
        pull_chunks(run, starts)
    else:
        for c0 in starts:
            run(c0)
    return out


def sample_palette(take, skeleton: Skeleton, times, dtype=np.float64) -> np.ndarray:
    """Skinning palettes (..., J, 4, 4) of ``take`` at ``times``: sample, to-root and final fused.

    The same result as ``final_poses(to_root(sample(take, skeleton, times), skeleton), skeleton)``; for a crowd the
    three jobs run one cache-sized chunk of characters at a time, so the intermediate poses never leave the cache.

    ``dtype=np.float32`` is the crowd path (:func:`_palette32`): the same key choice and interpolation weights
    (computed from float64 times), then values, slerp, matrices, to-root and final in float32 arithmetic on
    component planes; palettes come back float32. Its error against the float64 result is a few float32 rounding
    steps of the model-space extent (``benchmarks/bench_core.py`` prints the measured maximum). With the numba
    kernels both dtypes are one pass per character (float32: values, slerp and matrices in float32 throughout),
    and a scalar time (one character, float64) goes straight to the kernel with arguments kept on the compiled take.
    """
    compiled = compile_take(take, skeleton)
    if type(times) in _SCALARS and dtype is np.float64:
        kernel = kernels.kernels()
        if kernel is not None and compiled.table is not None and getattr(compiled, "window", None) is None:
            return _one_palette(kernel, compiled, skeleton, float(times))
    times = np.asarray(times, dtype=np.float64)
    batch = times.shape
    flat = compiled.local_times(times.reshape(-1))
    if np.dtype(dtype) not in (np.float32, np.float64):
        raise DragonflyValidationError(f"sample_palette: dtype must be float64 or float32, got {np.dtype(dtype)}")
    groups = getattr(compiled, "groups", None)
    if groups is not None:  # a compressed take: ordinary compiled takes of just the keys these times need
        parts = groups(flat)
        if len(parts) == 1:
            compiled = parts[0][1]
        else:  # a crowd spread over the take: window by window
            j = skeleton.bone_count
            out = np.empty((len(flat), j, 4, 4), dtype=dtype)
            for rows, window in parts:
                out[rows] = _palettes(window, flat[rows], skeleton, dtype, crowd=len(flat))
            return out.reshape(batch + (j, 4, 4))
    return _palettes(compiled, flat, skeleton, dtype).reshape(batch + (skeleton.bone_count, 4, 4))


def _palettes(compiled, flat: np.ndarray, skeleton: Skeleton, dtype, crowd: int | None = None) -> np.ndarray:
    """:func:`sample_palette` of an ordinary compiled take at flat times on its clock -> (n, J, 4, 4); ``crowd``:
    the whole crowd's size when these are a part of it (the path, and so the arithmetic, is the whole crowd's)."""
    batch = flat.shape
    count = len(flat)
    crowd = count if crowd is None else crowd
    j = skeleton.bone_count
    kernel = kernels.kernels()
    if kernel is not None and j and count:
        # one pass per character: sample, compose, to-root and palette (float64, or float32 throughout)
        out = np.empty((count, j, 4, 4), dtype=dtype)
        table = compiled.table
        threads = thread_count() if count >= KERNEL_THREAD_MIN_POSES else 1
        parents = np.ascontiguousarray(skeleton.parents, dtype=np.int32)
        if out.dtype == np.float32:
            arguments = (np.ascontiguousarray(flat), table.cursor(("palette32", count), count),
                         *kernel.table_arrays32(table, _TINY_ANGLE_32), parents, skeleton.inverse_bind32(), out)
            if threads > 1:
                # one share per thread, pulled: a thread the machine does not schedule leaves its share to the
                # others (measured on the shared 2-core machine: finer shares, or numba's static prange shares,
                # made the median call wait for a descheduled thread)
                share = -(-count // threads)
                pull_chunks(lambda c0: kernel.palette32_range(c0, min(count, c0 + share), *arguments),
                            list(range(0, count, share)), threads)
            else:
                kernel.palette32_serial(*arguments)
        else:
            kernel.run(kernel.palette_serial, kernel.palette_parallel, threads, np.ascontiguousarray(flat),
                       table.cursor(("palette", count), count), *kernel.table_arrays(table), parents,
                       skeleton.inverse_bind, out)
        return out.reshape(batch + (j, 4, 4))
    if np.dtype(dtype) == np.float32:
        if j == 0 or count == 0:
            return np.zeros(batch + (j, 4, 4), dtype=np.float32)
        return _palette32(compiled, flat, skeleton).reshape(batch + (j, 4, 4))
    if crowd <= JUMP_MAX_BATCH or j == 0:
        return pose_palette(compiled.sample_local(flat), skeleton).reshape(batch + (j, 4, 4))

    table = compiled.table
    bone_order = np.arange(j)

    def chunk(c0: int, c1: int) -> np.ndarray:
        # planes straight from keys-last tables: the same arithmetic as sample_components, without its transposes
        components = table.component_planes(flat[c0:c1], bone_order, np.float64, cache_key=(count, c0))
        if components is not None:
            return _compose_components(*components)
        pose = compiled.sample_local(flat[c0:c1], cache_key=(count, c0))
        return _compose_bone_major(pose.translations, pose.rotations, pose.scales)

    return _chunked(chunk, count, skeleton, skeleton.inverse_bind).reshape(batch + (j, 4, 4))


#: time types of :func:`sample_palette`'s one-character fast path
_SCALARS = (float, int, np.float64, np.float32)


def _one_palette(kernel, compiled, skeleton: Skeleton, t: float) -> np.ndarray:
    """One character's float64 palette (J, 4, 4) at clock time ``t`` on the compiled path, without per-call
    Python work beyond the kernel call: the kernel's arguments are kept on the compiled take (built once per
    skeleton; the cursor is the forward-playback one of a batch of one)."""
    state = compiled.__dict__.get("_one_palette")
    if state is None or state[0] is not skeleton or state[1] is not skeleton.parents:
        table = compiled.table
        state = (skeleton, skeleton.parents, np.ascontiguousarray(skeleton.parents, dtype=np.int32),
                 table.cursor(("palette", 1), 1), kernel.table_arrays(table), kernel.palette_serial)
        compiled._one_palette = state
    _, _, parents, cursor, arrays, serial = state
    out = np.empty((1, skeleton.bone_count, 4, 4))
    serial(np.array([compiled._local_time_scalar(t)]), cursor, *arrays, parents,
           np.ascontiguousarray(skeleton.inverse_bind, dtype=np.float64), out)
    return out[0]


#: characters per chunk of the float32 crowd path: its planes (12 x J x chunk floats) stay in the L2 cache
CHUNK_CHARACTERS_32 = 256


def _compose_planes(t: np.ndarray, q: np.ndarray, s: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Rows 0..2 of local matrices as planes ``out`` (3|4, 4, J, n) from (3|4, J, n) translations, rotations,
    scales: :func:`.transforms.compose`'s arithmetic (``T @ R @ S``), one long expression per matrix entry."""
    x, y, z, w = q
    twice = s * 2.0
    xx, yy, zz = x * x, y * y, z * z
    products = {"xy": x * y, "xz": x * z, "yz": y * z, "wx": w * x, "wy": w * y, "wz": w * z}
    for i, (a, b) in enumerate(((yy, zz), (xx, zz), (xx, yy))):  # diagonal: s (1 - 2 (a + b))
        term = np.add(a, b, out=out[i, i])
        term *= twice[i]
        np.subtract(s[i], term, out=term)
    for (i, j), (a, b, sign) in OFF_DIAGONAL_TERMS.items():  # off-diagonal: 2 (a +- b) s_j
        term = np.add(products[a], products[b], out=out[i, j]) if sign > 0 else \
            np.subtract(products[a], products[b], out=out[i, j])
        term *= twice[j]
    out[:3, 3] = t
    return out


def _palette32(compiled, flat: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """The float32 crowd palettes (n, J, 4, 4) at flat take-clock times (see :func:`sample_palette`).

    Works on component planes: every matrix entry of every bone of a chunk of characters is one contiguous
    (J, n) float32 array, bones in level order, so compose and each to-root level (a contiguous run of bones times
    the gathered parents) are a few long vectorised expressions over the whole chunk; the final product with
    ``inverse_bind`` is one tall matrix product per bone. About 150 numpy calls per chunk of characters.
    """
    j = skeleton.bone_count
    count = len(flat)
    out = np.empty((count, j, 4, 4), dtype=np.float32)
    step = CHUNK_CHARACTERS_32
    def run(c0: int) -> None:
        c1 = min(count, c0 + step)
        _palette32_chunk(compiled, flat[c0:c1], skeleton, out[c0:c1], cache_key=("f32", count, c0))

    pull_chunks(run, range(0, count, step))
    return out


def _palette32_chunk(compiled, flat: np.ndarray, skeleton: Skeleton, out: np.ndarray, cache_key) -> None:
    """One chunk of :func:`_palette32`: palettes of the characters at ``flat`` into ``out`` (n, J, 4, 4)."""
    j = skeleton.bone_count
    n = len(flat)
    order, inverse, steps = skeleton.level_plan()
    table = compiled.table
    components = None if table is None else table.components32(flat, order, cache_key=cache_key)
    if components is None:  # several time bases, cubic or constant channels: float64 sampling, then float32
        pose = compiled.sample_local(flat, cache_key=cache_key)
        components = [np.ascontiguousarray(a[:, order].transpose(2, 1, 0), dtype=np.float32)
                      for a in (pose.translations, pose.rotations, pose.scales)]
    planes = _compose_planes(*components, out=np.empty((3, 4, j, n), dtype=np.float32))
    widest = max((end - first for first, end, _ in steps), default=0)
    product = np.empty((3, 4, widest, n), dtype=np.float32)
    term = np.empty((3, 4, widest, n), dtype=np.float32)
    for first, end, parents in steps:
        size = end - first
        parent = planes.take(parents, axis=2)  # (3, 4, L, n)
        local = planes[:, :, first:end]
        result, scratch = product[:, :, :size], term[:, :, :size]
        np.multiply(parent[:, 0:1], local[None, 0], out=result)
        for k in (1, 2):
            np.multiply(parent[:, k:k + 1], local[None, k], out=scratch)
            result += scratch
        result[:, 3] += parent[:, 3]
        local[...] = result
    # final = to_root @ inverse_bind: bone-major (J, n, 3, 4) rows in bone order, then per bone one tall matrix
    # product (3n, 4) @ (4, 4) (a single BLAS call each), then blocks of rows into the character-major palette
    model = np.take(planes.transpose(2, 3, 0, 1), inverse, axis=0)  # (J, n, 3, 4)
    bind = skeleton.inverse_bind32()
    rows = np.matmul(model.reshape(j, 3 * n, 4), bind).reshape(j, n, 3, 4)
    out[:, :, :3, :] = rows.transpose(1, 0, 2, 3)
    out[:, :, 3, :] = bind[:, 3, :]  # row 3 of to_root is (0, 0, 0, 1)


def rest_to_root(skeleton: Skeleton) -> np.ndarray:
    """Model-space matrices of the rest pose (J, 4, 4)."""
    return skeleton.rest_to_root()


def bind_pose(skeleton: Skeleton) -> np.ndarray:
    """Model-space bind matrices (J, 4, 4): the inverses of the inverse bind matrices."""
    return np.linalg.inv(skeleton.inverse_bind)


def final_poses(to_root_matrices: np.ndarray, inverse_bind: np.ndarray | Skeleton) -> np.ndarray:
    """The skinning palette ``to_root @ inverse_bind`` (..., J, 4, 4)."""
    if isinstance(inverse_bind, Skeleton):
        inverse_bind = inverse_bind.inverse_bind
    return np.matmul(to_root_matrices, inverse_bind)


def pose_palette(pose, skeleton: Skeleton) -> np.ndarray:
    """Local pose (or local matrices) -> skinning palette in one call: to-root and final fused, chunk by chunk."""
    return _model_space(pose, skeleton, skeleton.inverse_bind)
