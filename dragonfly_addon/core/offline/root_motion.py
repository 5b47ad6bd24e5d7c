"""Root motion: take a root bone's travel (horizontal translation and yaw by default) out of a take, as its own
track, and put it back (``apply_root_motion(extract_root_motion(...))`` reproduces the take at its key times).

The motion ``M(f)`` is a model-space transform: a turn ``Y(f)`` about ``up`` (the swing-twist twist of the root's
turn from its rest) and a translation ``T(f)`` on the chosen axes, ``T = mask(t) - Y mask(t_rest)``, so the in-place
root keeps its rest position on those axes. The in-place root is ``M^-1 P`` (``P`` its model transform); a root
with a parent is carried through the parent's (sampled) model transform.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..animation import Channel, Interpolation, Take, Track
from ..errors import DragonflyValidationError
from ..pose import to_root
from ..sampling import sample
from ..skeleton import Skeleton
from ..transforms import matrix3_to_quat, quat_conjugate, quat_multiply, quat_normalize, quat_rotate

_AXES = {"x": 0, "y": 1, "z": 2}


@dataclass
class RootMotion:
    """The extracted motion: ``track`` (bone = the root's name; translation and rotation channels, LINEAR) and
    the ``up`` axis and translation ``mask`` it was extracted with."""

    track: Track
    up: np.ndarray
    mask: np.ndarray

    def transforms(self, times) -> tuple[np.ndarray, np.ndarray]:
        """``(translations (F, 3), rotations (F, 4))`` of the motion at ``times`` (linear between keys)."""
        probe = Skeleton([self.track.bone], [-1])
        pose = sample(Take("motion", [self.track]), probe, times)
        return pose.translations[..., 0, :], pose.rotations[..., 0, :]


def _axis_vector(up) -> np.ndarray:
    if isinstance(up, str):
        if up.lower() not in _AXES:
            raise DragonflyValidationError(f"root motion: up must be 'x', 'y', 'z' or a vector, got {up!r}")
        vector = np.zeros(3)
        vector[_AXES[up.lower()]] = 1.0
        return vector
    vector = np.asarray(up, dtype=np.float64)
    if vector.shape != (3,) or not np.all(np.isfinite(vector)) or np.linalg.norm(vector) < 1e-12:
        raise DragonflyValidationError(f"root motion: up must be a non-zero 3-vector, got {up!r}")
    return vector / np.linalg.norm(vector)


def _mask(translation_axes, up_name) -> np.ndarray:
    if translation_axes is None:
        if not isinstance(up_name, str):
            raise DragonflyValidationError("root motion: give translation_axes when up is a vector")
        return np.array([axis != up_name.lower() for axis in "xyz"], dtype=np.float64)
    if isinstance(translation_axes, str):
        bad = set(translation_axes.lower()) - set("xyz")
        if bad:
            raise DragonflyValidationError(f"root motion: translation_axes {translation_axes!r}: unknown axes {bad}")
        return np.array([axis in translation_axes.lower() for axis in "xyz"], dtype=np.float64)
    mask = np.asarray(translation_axes, dtype=np.float64)
    if mask.shape != (3,):
        raise DragonflyValidationError(f"root motion: translation_axes expected 3 flags, got {mask.shape}")
    return (mask != 0).astype(np.float64)


def _twist(q: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """The twist of ``q`` about ``axis`` (swing-twist decomposition); the identity where it is undefined."""
    projected = np.sum(q[..., :3] * axis, axis=-1, keepdims=True) * axis
    twist = np.concatenate([projected, q[..., 3:]], axis=-1)
    norm = np.linalg.norm(twist, axis=-1, keepdims=True)
    return np.where(norm > 1e-12, twist / np.where(norm > 1e-12, norm, 1.0), [0.0, 0.0, 0.0, 1.0])


def _root_times(take: Take, skeleton: Skeleton, root: int) -> np.ndarray:
    bones = set()
    b = root
    while b >= 0:
        bones.add(skeleton.names[b])
        b = skeleton.parents[b]
    times = [c.times for t in take.tracks if t.bone in bones for _, c in t.channels()]
    return np.unique(np.concatenate(times)) if times else np.array([take.start])


def _model_of(take: Take, skeleton: Skeleton, times: np.ndarray, root: int):
    matrices = to_root(sample(take, skeleton, times), skeleton)
    parent = skeleton.parents[root]
    return matrices[:, root], (matrices[:, parent] if parent >= 0 else None)


def _set_root(take: Take, skeleton: Skeleton, root: int, times, local_t, local_q, name: str) -> Take:
    bone = skeleton.names[root]
    old = take.track(bone)
    scale = old.scale if old is not None else None
    track = Track(bone, translation=Channel(times, local_t, Interpolation.LINEAR),
                  rotation=Channel(times, local_q, Interpolation.LINEAR), scale=scale)
    tracks = [track if t.bone == bone else t for t in take.tracks]
    if old is None:
        tracks.append(track)
    return replace(take, name=name, tracks=tracks, duration=take.duration, metadata=dict(take.metadata))


def _local(parent, translation, rotation):
    if parent is None:
        return translation, rotation
    basis = parent[:, :3, :3]
    scale = np.linalg.norm(basis, axis=-2)
    parent_q = matrix3_to_quat(basis / scale[:, None, :])
    inverse_t = quat_rotate(quat_conjugate(parent_q), translation - parent[:, :3, 3]) / scale
    return inverse_t, quat_normalize(quat_multiply(quat_conjugate(parent_q), rotation))


def extract_root_motion(take: Take, skeleton: Skeleton, root: str | int, translation_axes=None,
                        rotation: str = "yaw", up="z", name: str | None = None) -> tuple[Take, RootMotion]:
    """An in-place copy of ``take`` and the root's motion (see the module docstring).

    ``translation_axes``: the model axes to take out (``"xy"``, flags, default: the two axes other than ``up``);
    ``rotation``: ``"yaw"`` (the turn about ``up``) or ``"none"``; ``up``: ``"x"``/``"y"``/``"z"`` or a vector
    (Blender's Z by default; the formats' readers give Y-up models).
    """
    index = skeleton.index(root) if isinstance(root, str) else int(root)
    if not 0 <= index < skeleton.bone_count:
        raise DragonflyValidationError(f"root motion: bone index {index} out of range")
    if rotation not in ("yaw", "none"):
        raise DragonflyValidationError(f"root motion: rotation must be 'yaw' or 'none', got {rotation!r}")
    axis = _axis_vector(up)
    mask = _mask(translation_axes, up)
    times = _root_times(take, skeleton, index)
    model, parent = _model_of(take, skeleton, times, index)
    basis = model[:, :3, :3]
    scale = np.linalg.norm(basis, axis=-2)
    rot = matrix3_to_quat(basis / scale[:, None, :])
    position = model[:, :3, 3]
    rest = skeleton.rest_to_root()[index]
    rest_q = matrix3_to_quat(rest[:3, :3] / np.linalg.norm(rest[:3, :3], axis=-2))
    if rotation == "yaw":
        yaw = _twist(quat_multiply(rot, quat_conjugate(rest_q)), axis)
    else:
        yaw = np.tile([0.0, 0.0, 0.0, 1.0], (len(times), 1))
    travel = position * mask - quat_rotate(yaw, rest[:3, 3] * mask)
    # in place: M^-1 P
    inverse = quat_conjugate(yaw)
    in_place_t = quat_rotate(inverse, position - travel)
    in_place_q = quat_normalize(quat_multiply(inverse, rot))
    local_t, local_q = _local(parent, in_place_t, in_place_q)
    in_place = _set_root(take, skeleton, index, times, local_t, local_q, name or f"{take.name}_in_place")
    motion = Track(skeleton.names[index], translation=Channel(times, travel, Interpolation.LINEAR),
                   rotation=Channel(times, yaw, Interpolation.LINEAR))
    return in_place, RootMotion(motion, axis, mask)


def apply_root_motion(take: Take, skeleton: Skeleton, motion: RootMotion, root: str | int | None = None,
                      name: str | None = None) -> Take:
    """``take`` with ``motion`` put back onto its root (the inverse of :func:`extract_root_motion`)."""
    index = skeleton.index(motion.track.bone if root is None else root) if isinstance(root, (str, type(None))) \
        else int(root)
    times = np.union1d(_root_times(take, skeleton, index), motion.track.translation.times)
    model, parent = _model_of(take, skeleton, times, index)
    basis = model[:, :3, :3]
    scale = np.linalg.norm(basis, axis=-2)
    rot = matrix3_to_quat(basis / scale[:, None, :])
    travel, yaw = motion.transforms(times)
    moved_t = quat_rotate(yaw, model[:, :3, 3]) + travel
    moved_q = quat_normalize(quat_multiply(yaw, rot))
    local_t, local_q = _local(parent, moved_t, moved_q)
    return _set_root(take, skeleton, index, times, local_t, local_q, name or f"{take.name}_with_root_motion")
