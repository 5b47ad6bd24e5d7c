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


def to_root(local, skeleton: Skeleton) -> np.ndarray:
    """Model-space bone matrices (..., J, 4, 4) from local matrices (..., J, 4, 4) or a :class:`LocalPose`.

    One vectorised matrix product per depth level of the hierarchy.
    """
    if not isinstance(local, np.ndarray):
        local = local_matrices(local)
    if local.shape[-3:] != (skeleton.bone_count, 4, 4):
        raise DragonflyValidationError(
            f"to_root: expected (..., {skeleton.bone_count}, 4, 4), got {local.shape}")
    out = np.array(local, dtype=np.float64, copy=True)
    parents = skeleton.parents
    for level in skeleton.levels()[1:]:
        out[..., level, :, :] = out[..., parents[level], :, :] @ local[..., level, :, :]
    return out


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
