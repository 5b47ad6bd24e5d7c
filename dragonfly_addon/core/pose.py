"""Bone poses: local matrices, to-root (model-space) poses and the skinning palette (final poses).

Column vectors: ``to_root[i] = to_root[parent[i]] @ local[i]`` and ``final[i] = to_root[i] @ inverse_bind[i]``
(the thesis's row-vector ``ToRoot_i = ToParent_i * ToRoot_p`` transposed).
"""

from __future__ import annotations

import numpy as np

from .errors import DragonflyValidationError
from .skeleton import Skeleton
from .transforms import compose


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


def to_root(local, skeleton: Skeleton) -> np.ndarray:
    """Model-space bone matrices (..., J, 4, 4) from local matrices (..., J, 4, 4) or a :class:`LocalPose`.

    ``to_root[i] = to_root[parent[i]] @ local[i]``. Large batches take one vectorised matrix product per depth
    level of the hierarchy, computed bone-major (bones on the first axis, so each level gathers contiguous
    blocks); the result may then be a transposed view. Small batches use pointer jumping (ceil(log2(depth)) steps).
    """
    j = skeleton.bone_count
    if isinstance(local, np.ndarray):
        if local.shape[-3:] != (j, 4, 4):
            raise DragonflyValidationError(f"to_root: expected (..., {j}, 4, 4), got {local.shape}")
        batch = local.shape[:-3]
        count = int(np.prod(batch, dtype=np.int64))
        flat = np.asarray(local, dtype=np.float64).reshape((count, j, 4, 4))
        bone_major = None
    else:
        translations = np.asarray(local.translations, dtype=np.float64)
        if translations.shape[-2:] != (j, 3):
            raise DragonflyValidationError(f"to_root: expected a pose of (..., {j}, 3) translations, "
                                           f"got {translations.shape}")
        batch = translations.shape[:-2]
        count = int(np.prod(batch, dtype=np.int64))
        if j == 0 or count == 0:
            return np.zeros(batch + (j, 4, 4))
        parts = [np.asarray(a, dtype=np.float64).reshape((count, j, a.shape[-1]))
                 for a in (translations, local.rotations, local.scales)]
        if count <= JUMP_MAX_BATCH:
            flat = compose(*parts)
            bone_major = None
        else:  # compose straight into the bone-major layout
            bone_major = compose(*(np.swapaxes(a, 0, 1) for a in parts))
    if j == 0 or count == 0:
        return np.zeros(batch + (j, 4, 4))
    if count <= JUMP_MAX_BATCH and bone_major is None:
        buffer = np.empty((count, j + 1, 4, 4))
        buffer[:, :j] = flat
        buffer[:, j] = np.eye(4)
        for ancestor in _jump_plan(skeleton):
            buffer[:, :j] = np.matmul(np.take(buffer, ancestor, axis=1), buffer[:, :j])
        return buffer[:, :j].reshape(batch + (j, 4, 4))
    if bone_major is None:
        bone_major = np.ascontiguousarray(np.swapaxes(flat, 0, 1))
    parents = skeleton.parents
    for level in skeleton.levels()[1:]:
        # bones of this level still hold their local matrices: update them in place
        bone_major[level] = np.matmul(np.take(bone_major, parents[level], axis=0), bone_major[level])
    return np.swapaxes(bone_major, 0, 1).reshape(batch + (j, 4, 4))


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
    """Local pose -> skinning palette in one call (sample, to-root and final composed)."""
    return final_poses(to_root(pose, skeleton), skeleton.inverse_bind)
