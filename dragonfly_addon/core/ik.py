"""Inverse kinematics jobs: two-bone IK and aim, batched (leading axes), like ozz's IKTwoBoneJob and IKAimJob.

Inputs are model-space: bone matrices (..., 4, 4) from :func:`.pose.to_root`, targets and pole vectors (..., 3).
Outputs are *local* corrections (x, y, z, w): multiply a bone's local rotation by its correction on the right
(``local' = local * correction``) to turn it in model space by the job's result. :func:`corrected_overrides`
makes :class:`.blending.BoneOverride` objects of them, so IK runs after a blend (the thesis's "aim while running").

Each job is a plain object: inputs as fields, ``validate()``, ``run()`` (which validates first).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .blending import BoneOverride
from .errors import DragonflyValidationError
from .transforms import (
    IDENTITY_QUAT,
    check_shape,
    matrix3_to_quat,
    quat_conjugate,
    quat_multiply,
    quat_normalize,
    quat_rotate,
    slerp,
)

_EPS = 1e-12


def _unit(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors of ``v`` and their lengths (zero vectors stay zero)."""
    length = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(length > _EPS, length, 1.0), length[..., 0]


def _any_perpendicular(v: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to each unit ``v`` (the world axis least aligned with it, crossed)."""
    axes = np.eye(3)[np.argmin(np.abs(v), axis=-1)]
    return _unit(np.cross(v, axes))[0]


def axis_angle_quat(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Quaternions of rotations by ``angle`` (radians, ...) about unit ``axis`` (..., 3)."""
    half = 0.5 * np.asarray(angle, dtype=np.float64)[..., None]
    return np.concatenate([np.asarray(axis) * np.sin(half), np.cos(half)], axis=-1)


def arc_quat(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The shortest rotation taking direction ``a`` onto direction ``b`` (both (..., 3), any length).

    Opposite directions turn by half a turn about an axis perpendicular to ``a``; a zero vector gives the identity.
    """
    a = _unit(np.asarray(a, dtype=np.float64))[0]
    b = _unit(np.asarray(b, dtype=np.float64))[0]
    a, b = np.broadcast_arrays(a, b)
    dot = np.sum(a * b, axis=-1)
    axis = np.cross(a, b)
    q = np.concatenate([axis, (1.0 + dot)[..., None]], axis=-1)
    opposite = (dot < -1.0 + 1e-12)[..., None]
    flip = np.concatenate([_any_perpendicular(np.where(np.linalg.norm(a, axis=-1, keepdims=True) > 0, a,
                                                       [1.0, 0.0, 0.0])), np.zeros(a.shape[:-1] + (1,))], axis=-1)
    return quat_normalize(np.where(opposite, flip, q))


def _twist_onto_plane(axis: np.ndarray, current: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """Rotation about unit ``axis`` taking ``current``'s component perpendicular to it onto ``wanted``'s
    (the identity where either is parallel to the axis)."""
    c = current - axis * np.sum(current * axis, axis=-1, keepdims=True)
    w = wanted - axis * np.sum(wanted * axis, axis=-1, keepdims=True)
    c, c_len = _unit(c)
    w, w_len = _unit(w)
    angle = np.arctan2(np.sum(np.cross(c, w) * axis, axis=-1), np.sum(c * w, axis=-1))
    angle = np.where((c_len > 1e-9) & (w_len > 1e-9), angle, 0.0)
    return axis_angle_quat(axis, angle)


def _model_rotation(matrices: np.ndarray) -> np.ndarray:
    basis = matrices[..., :3, :3]
    return matrix3_to_quat(basis / np.linalg.norm(basis, axis=-2, keepdims=True))


def _to_local(model_rotation: np.ndarray, model_delta: np.ndarray) -> np.ndarray:
    """The local correction ``R^-1 D R`` of a model-space turn ``D`` of a bone whose model rotation is ``R``."""
    return quat_normalize(quat_multiply(quat_conjugate(model_rotation), quat_multiply(model_delta, model_rotation)))


def _weighted(correction: np.ndarray, weight: np.ndarray) -> np.ndarray:
    return slerp(np.broadcast_to(IDENTITY_QUAT, correction.shape), correction, weight[..., None])


@dataclass
class TwoBoneIKJob:
    """Bend a chain ``start`` -> ``mid`` -> ``end`` so that ``end`` reaches ``target``, the mid joint on the
    side of ``pole_vector``.

    ``start``, ``mid``, ``end``: model matrices (..., 4, 4) of the three joints (the end's matrix only gives its
    position); ``target`` (..., 3) and ``pole_vector`` (..., 3) in model space (the pole is a direction: the plane
    of the chain turns to contain it). ``weight`` in [0, 1] blends from no correction to the full one. ``soften``
    in (0, 1]: from ``soften * (l1 + l2)`` on, the reach approaches full extension smoothly instead of snapping
    straight (1 disables it). A target beyond the chain's length is pointed at with the chain fully extended.

    ``run()`` returns ``(start_correction, mid_correction, reached)``: local corrections (..., 4) to right-multiply
    onto the local rotations of ``start`` and ``mid`` (``mid`` must be ``start``'s child), and where the end
    reaches the target (within ``1e-9`` of the chain's length).
    """

    start: np.ndarray
    mid: np.ndarray
    end: np.ndarray
    target: np.ndarray
    pole_vector: np.ndarray
    weight: float | np.ndarray = 1.0
    soften: float | np.ndarray = 1.0

    def validate(self) -> None:
        for name in ("start", "mid", "end"):
            setattr(self, name, check_shape(f"TwoBoneIKJob.{name}", getattr(self, name), (4, 4)))
        self.target = check_shape("TwoBoneIKJob.target", self.target, (3,))
        self.pole_vector = check_shape("TwoBoneIKJob.pole_vector", self.pole_vector, (3,))
        self.weight = np.asarray(self.weight, dtype=np.float64)
        self.soften = np.asarray(self.soften, dtype=np.float64)
        for name in ("start", "mid", "end", "target", "pole_vector", "weight", "soften"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise DragonflyValidationError(f"TwoBoneIKJob.{name} is not finite")
        if np.any((self.weight < 0) | (self.weight > 1)):
            raise DragonflyValidationError(f"TwoBoneIKJob.weight must be in [0, 1], got {self.weight.tolist()}")
        if np.any((self.soften <= 0) | (self.soften > 1)):
            raise DragonflyValidationError(f"TwoBoneIKJob.soften must be in (0, 1], got {self.soften.tolist()}")
        try:
            np.broadcast_shapes(self.start.shape[:-2], self.mid.shape[:-2], self.end.shape[:-2],
                                self.target.shape[:-1], self.pole_vector.shape[:-1], self.weight.shape,
                                self.soften.shape)
        except ValueError:
            raise DragonflyValidationError(
                f"TwoBoneIKJob: batch shapes do not broadcast: start {self.start.shape}, mid {self.mid.shape}, "
                f"end {self.end.shape}, target {self.target.shape}, pole_vector {self.pole_vector.shape}, "
                f"weight {self.weight.shape}, soften {self.soften.shape}") from None

    def run(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        self.validate()
        a, b, c = self.start[..., :3, 3], self.mid[..., :3, 3], self.end[..., :3, 3]
        ab, l1 = _unit(b - a)
        bc, l2 = _unit(c - b)
        at, distance = _unit(self.target - a)
        reach = l1 + l2
        # soften: past soften * reach, approach the full reach along an exponential instead of a hard stop
        knee = self.soften * reach
        span = reach - knee
        safe_span = np.where(span > _EPS, span, 1.0)
        softened = knee + span * (1.0 - np.exp(-(distance - knee) / safe_span))
        wanted = np.where((distance > knee) & (span > _EPS), softened, distance)
        wanted = np.clip(wanted, np.abs(l1 - l2), reach)
        reached = np.abs(wanted - distance) <= 1e-9 * np.maximum(reach, 1.0)
        # 1. bend the mid joint: the interior angle at mid from the law of cosines
        denominator = np.where(l1 * l2 > _EPS, 2.0 * l1 * l2, 1.0)
        interior = np.arccos(np.clip((l1 * l1 + l2 * l2 - wanted * wanted) / denominator, -1.0, 1.0))
        current = np.arccos(np.clip(np.sum(-ab * bc, axis=-1), -1.0, 1.0))
        normal, normal_len = _unit(np.cross(ab, bc))
        fallback = _unit(np.cross(ab, self.pole_vector))[0]
        fallback = np.where(np.linalg.norm(fallback, axis=-1, keepdims=True) > 0.5, fallback, _any_perpendicular(ab))
        # with the chain straight the bend axis is free: bend towards the pole (the twist below finishes the job)
        normal = np.where((normal_len > 1e-9)[..., None], normal, -fallback)
        bend = axis_angle_quat(normal, current - interior)  # model space, about the mid joint
        c_bent = b + quat_rotate(bend, c - b)
        # 2. swing the chain from the start joint so the end lies on the line to the target
        swing = arc_quat(c_bent - a, np.where((distance > _EPS)[..., None], at, c_bent - a))
        # 3. twist about that line so the mid joint is on the pole's side
        line = _unit(quat_rotate(swing, c_bent - a))[0]
        twist = _twist_onto_plane(line, quat_rotate(swing, b - a), self.pole_vector)
        start_delta = quat_multiply(twist, swing)
        start_rotation = _model_rotation(self.start)
        mid_rotation = _model_rotation(self.mid)
        start_correction = _to_local(start_rotation, start_delta)
        mid_correction = _to_local(mid_rotation, bend)
        shape = np.broadcast_shapes(start_correction.shape[:-1], self.weight.shape)
        weight = np.broadcast_to(self.weight, shape)
        return (_weighted(np.broadcast_to(start_correction, shape + (4,)), weight),
                _weighted(np.broadcast_to(mid_correction, shape + (4,)), weight),
                np.broadcast_to(reached, np.broadcast_shapes(reached.shape, shape)))


@dataclass
class AimIKJob:
    """Turn a bone so its local ``forward`` axis points at ``target``, its local ``up`` axis towards ``pole_vector``.

    ``joint``: model matrices (..., 4, 4); ``target`` and ``pole_vector`` (..., 3) in model space; ``forward`` and
    ``up`` (..., 3) in the bone's space (need not be perpendicular: up only decides the twist about the aim line).
    ``run()`` returns the local correction (..., 4) to right-multiply onto the bone's local rotation.
    """

    joint: np.ndarray
    target: np.ndarray
    forward: np.ndarray = (0.0, 1.0, 0.0)
    up: np.ndarray = (0.0, 0.0, 1.0)
    pole_vector: np.ndarray = (0.0, 0.0, 1.0)
    weight: float | np.ndarray = 1.0

    def validate(self) -> None:
        self.joint = check_shape("AimIKJob.joint", self.joint, (4, 4))
        for name in ("target", "forward", "up", "pole_vector"):
            setattr(self, name, check_shape(f"AimIKJob.{name}", getattr(self, name), (3,)))
        self.weight = np.asarray(self.weight, dtype=np.float64)
        for name in ("joint", "target", "forward", "up", "pole_vector", "weight"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise DragonflyValidationError(f"AimIKJob.{name} is not finite")
        if np.any(np.linalg.norm(self.forward, axis=-1) < _EPS):
            raise DragonflyValidationError("AimIKJob.forward must not be a zero vector")
        if np.any((self.weight < 0) | (self.weight > 1)):
            raise DragonflyValidationError(f"AimIKJob.weight must be in [0, 1], got {self.weight.tolist()}")

    def run(self) -> np.ndarray:
        self.validate()
        rotation = _model_rotation(self.joint)
        position = self.joint[..., :3, 3]
        forward = quat_rotate(rotation, self.forward)
        aim = self.target - position
        swing = arc_quat(forward, aim)
        aim_unit, aim_len = _unit(aim)
        aim_unit = np.where((aim_len > _EPS)[..., None], aim_unit, _unit(quat_rotate(swing, forward))[0])
        up = quat_rotate(quat_multiply(swing, rotation), self.up)
        twist = _twist_onto_plane(aim_unit, up, self.pole_vector)
        correction = _to_local(rotation, quat_multiply(twist, swing))
        weight = np.broadcast_to(self.weight, np.broadcast_shapes(correction.shape[:-1], self.weight.shape))
        return _weighted(np.broadcast_to(correction, weight.shape + (4,)), weight)


def corrected_overrides(local_rotations: np.ndarray, bones, corrections, weight: float = 1.0) -> list[BoneOverride]:
    """:class:`.blending.BoneOverride` objects setting each bone's rotation to ``local * correction``.

    ``local_rotations`` (..., J, 4) are the pose's local rotations (the pose the corrections were computed on);
    ``bones`` their indices; ``corrections`` (..., 4) each, from a job's ``run()``.
    """
    local_rotations = check_shape("corrected_overrides.local_rotations", local_rotations, (4,))
    return [BoneOverride(int(bone), rotation=quat_normalize(quat_multiply(local_rotations[..., int(bone), :], fix)),
                         weight=weight) for bone, fix in zip(bones, corrections, strict=True)]
