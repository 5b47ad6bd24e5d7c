"""Bone poses: local matrices, to-root (model-space) poses and the skinning palette (final poses).

Column vectors: ``to_root[i] = to_root[parent[i]] @ local[i]`` and ``final[i] = to_root[i] @ inverse_bind[i]``
(the thesis's row-vector ``ToRoot_i = ToParent_i * ToRoot_p`` transposed).
"""

from __future__ import annotations

import math

import numpy as np

from .errors import DragonflyValidationError
from .skeleton import Skeleton
from .transforms import OFF_DIAGONAL_TERMS, compose


def local_matrices(pose) -> np.ndarray:
    """Local 4x4 matrices (..., J, 4, 4) of a :class:`LocalPose`."""
    return compose(pose.translations, pose.rotations, pose.scales)


#: up to this many poses per call, to-root uses pointer jumping (log2(depth) steps over all bones) instead of one
#: step per depth level: fewer numpy calls for one character, more arithmetic for a crowd
JUMP_MAX_BATCH = 4


def _jump_plan(skeleton: Skeleton) -> list[np.ndarray]:
    """Ancestor indices per pointer-jumping step (``J`` means none: an identity pad)."""
    cached = skeleton.__dict__.get("_jump_plan")
    if cached is None:
        j = skeleton.bone_count
        ancestor = np.where(skeleton.parents < 0, j, skeleton.parents).astype(np.intp)
        ancestor = np.append(ancestor, j)
        cached = []
        while np.any(ancestor[:j] < j):
            cached.append(ancestor[:j].copy())
            ancestor = ancestor[ancestor]
        skeleton.__dict__["_jump_plan"] = cached
    return cached


_IDENTITY = np.eye(4)
#: bones per chunk when a large batch goes level by level: a chunk's matrices stay in the L2 cache
CHUNK_BONES = 4096
#: from this many chunks on, chunks run on the worker threads of :mod:`.skinning`
THREAD_MIN_CHUNKS = 4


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
    if count <= JUMP_MAX_BATCH:
        buffer = np.empty((count, j + 1, 4, 4))
        buffer[:, :j] = flat if parts is None else compose(*parts)
        buffer[:, j] = _IDENTITY
        for ancestor in _jump_plan(skeleton):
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
    """Bone-major local matrices (J, n, 4, 4) from component-major (3|4, J, n) translations, rotations, scales."""
    x, y, z, w = q
    twice = s * 2.0
    out = np.empty(x.shape + (4, 4))
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    for i, (a, b) in enumerate(((yy, zz), (xx, zz), (xx, yy))):  # diagonal: s (1 - 2 (a + b))
        term = a + b
        term *= twice[i]
        np.subtract(s[i], term, out=out[..., i, i])
    products = {"xy": xy, "xz": xz, "yz": yz, "wx": wx, "wy": wy, "wz": wz}
    for (i, j), (a, b, sign) in OFF_DIAGONAL_TERMS.items():  # off-diagonal: 2 (a +- b) s_j
        a, b = products[a], products[b]
        term = a + b if sign > 0 else a - b
        np.multiply(term, twice[j], out=out[..., i, j])
    for i in range(3):
        out[..., i, 3] = t[i]
    out[..., 3, :] = (0.0, 0.0, 0.0, 1.0)
    return out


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

    starts = list(range(0, count, step))
    from .skinning import run_shared, thread_count  # the shared worker pool (numpy releases the GIL here)

    def run_all(share) -> None:
        for c0 in share:
            run(c0)

    if len(starts) >= THREAD_MIN_CHUNKS and thread_count() > 1:
        run_shared(run_all, starts, thread_count())
    else:
        run_all(starts)
    return out


def sample_palette(take, skeleton: Skeleton, times) -> np.ndarray:
    """Skinning palettes (..., J, 4, 4) of ``take`` at ``times``: sample, to-root and final fused.

    The same result as ``final_poses(to_root(sample(take, skeleton, times), skeleton), skeleton)``; for a crowd the
    three jobs run one cache-sized chunk of characters at a time, so the intermediate poses never leave the cache.
    """
    from .sampling import compile_take

    compiled = compile_take(take, skeleton)
    times = np.asarray(times, dtype=np.float64)
    batch = times.shape
    flat = compiled.local_times(times.reshape(-1))
    count = len(flat)
    j = skeleton.bone_count
    if count <= JUMP_MAX_BATCH or j == 0:
        return pose_palette(compiled.sample_local(flat), skeleton).reshape(batch + (j, 4, 4))

    def chunk(c0: int, c1: int) -> np.ndarray:
        components = compiled.sample_components(flat[c0:c1], cache_key=(count, c0))
        if components is not None:
            return _compose_components(*components)
        pose = compiled.sample_local(flat[c0:c1], cache_key=(count, c0))
        return _compose_bone_major(pose.translations, pose.rotations, pose.scales)

    return _chunked(chunk, count, skeleton, skeleton.inverse_bind).reshape(batch + (j, 4, 4))


def rest_to_root(skeleton: Skeleton) -> np.ndarray:
    """Model-space matrices of the rest pose (J, 4, 4)."""
    return to_root(skeleton.rest_local(), skeleton)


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
