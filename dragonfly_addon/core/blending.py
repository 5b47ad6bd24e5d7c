"""Blending of several local poses: weights, per-bone masks, additive layers and per-bone overrides."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .errors import DragonflyValidationError
from .sampling import LocalPose
from .skeleton import Skeleton
from .transforms import IDENTITY_QUAT, quat_conjugate, quat_multiply, quat_normalize, slerp


@dataclass
class AdditiveLayer:
    """A pose applied on top of the blend as a difference from ``reference`` (for example a take's first frame)."""

    pose: LocalPose
    reference: LocalPose
    weight: float = 1.0
    mask: np.ndarray | None = None  #: per-bone weight (J,), 1 everywhere when None


@dataclass
class BoneOverride:
    """A transform forced onto one bone after blending (the thesis's "aim while running").

    Components left as ``None`` keep the blended value; ``weight`` < 1 moves only part of the way.
    """

    bone: int | str
    translation: np.ndarray | None = None
    rotation: np.ndarray | None = None
    scale: np.ndarray | None = None
    weight: float = 1.0


def make_additive(pose: LocalPose, reference: LocalPose) -> LocalPose:
    """The difference ``reference^-1 * pose`` per bone: translation and rotation deltas, scale ratios."""
    return LocalPose(
        pose.translations - reference.translations,
        quat_normalize(quat_multiply(quat_conjugate(reference.rotations), pose.rotations)),
        pose.scales / np.where(reference.scales == 0, 1.0, reference.scales),
    )


def blend(skeleton: Skeleton, poses: Sequence[LocalPose], weights, masks=None, threshold: float = 1e-4,
          additive: Sequence[AdditiveLayer] = (), overrides: Sequence[BoneOverride] = ()) -> LocalPose:
    """Weighted blend of ``poses`` -> one local pose.

    ``weights`` (N,) or (..., N); ``masks`` (N, J) multiplies them per bone (partial blending, e.g. the upper body
    from one take). Per bone the effective weights are renormalised; where their sum is below ``threshold`` the bone
    falls back to its rest transform. Rotations blend by normalised weighted sum, aligned to the first pose's
    hemisphere. Additive layers then apply their delta (scaled by weight and mask) and overrides replace components.
    """
    poses = list(poses)
    if not poses and not additive and not overrides:
        raise DragonflyValidationError("blend: no poses given")
    j = skeleton.bone_count
    weights = np.asarray(weights, dtype=np.float64)
    if poses:
        if weights.shape[-1:] != (len(poses),):
            raise DragonflyValidationError(f"blend: expected {len(poses)} weights, got shape {weights.shape}")
        if not np.all(np.isfinite(weights)):
            raise DragonflyValidationError("blend: weights must be finite")
        if np.any(weights < 0):
            raise DragonflyValidationError(f"blend: negative weight in {weights.tolist()}")
        t = np.stack([np.asarray(p.translations, dtype=np.float64) for p in poses], axis=-3)  # (..., N, J, 3)
        r = np.stack([np.asarray(p.rotations, dtype=np.float64) for p in poses], axis=-3)
        s = np.stack([np.asarray(p.scales, dtype=np.float64) for p in poses], axis=-3)
        w = np.broadcast_to(weights[..., :, None], weights.shape + (j,))
        if masks is not None:
            masks = np.asarray(masks, dtype=np.float64)
            if masks.shape != (len(poses), j):
                raise DragonflyValidationError(f"blend: masks expected ({len(poses)}, {j}), got {masks.shape}")
            w = w * masks
        total = w.sum(axis=-2)  # (..., J)
        use = total >= threshold
        wn = w / np.where(use, total, 1.0)[..., None, :]
        wn3 = wn[..., None]
        out_t = (t * wn3).sum(axis=-3)
        out_s = (s * wn3).sum(axis=-3)
        sign = np.where(np.sum(r * r[..., :1, :, :], axis=-1, keepdims=True) < 0, -1.0, 1.0)
        out_r = quat_normalize((r * sign * wn3).sum(axis=-3))
        rest = LocalPose.rest(skeleton, out_t.shape[:-2])
        u = use[..., None]
        result = LocalPose(np.where(u, out_t, rest.translations), np.where(u, out_r, rest.rotations),
                           np.where(u, out_s, rest.scales))
    else:
        result = LocalPose.rest(skeleton)
    for layer in additive:
        delta = make_additive(layer.pose, layer.reference)
        lw = np.full(j, float(layer.weight)) if layer.mask is None else float(layer.weight) * np.asarray(layer.mask)
        if lw.shape != (j,):
            raise DragonflyValidationError(f"blend: additive mask expected ({j},), got {lw.shape}")
        lw3 = lw[:, None]
        result = LocalPose(
            result.translations + delta.translations * lw3,
            quat_normalize(quat_multiply(result.rotations, slerp(IDENTITY_QUAT, delta.rotations, lw3))),
            result.scales * (1.0 + (delta.scales - 1.0) * lw3),
        )
    if overrides:
        result = result.copy()
        for override in overrides:
            bone = skeleton.index(override.bone) if isinstance(override.bone, str) else int(override.bone)
            if not 0 <= bone < j:
                raise DragonflyValidationError(f"blend: override bone index {bone} out of range [0, {j})")
            ow = float(override.weight)
            if override.translation is not None:
                cur = result.translations[..., bone, :]
                result.translations[..., bone, :] = cur + (np.asarray(override.translation) - cur) * ow
            if override.rotation is not None:
                result.rotations[..., bone, :] = slerp(result.rotations[..., bone, :],
                                                       quat_normalize(override.rotation), ow)
            if override.scale is not None:
                cur = result.scales[..., bone, :]
                result.scales[..., bone, :] = cur + (np.asarray(override.scale) - cur) * ow
    return result
