"""Sampling: a take at one or many times -> local bone poses.

All tracks of a channel kind are packed into flat arrays once per (take, skeleton); one ``searchsorted`` then
finds the keys of every bone at every requested time, so a crowd of characters costs one vectorised call.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .animation import CHANNELS, Interpolation, Take
from .errors import DragonflyValidationError
from .skeleton import Skeleton
from .transforms import quat_normalize


@dataclass
class LocalPose:
    """Local (parent-relative) bone transforms: translations (..., J, 3), rotations (..., J, 4), scales (..., J, 3)."""

    translations: np.ndarray
    rotations: np.ndarray
    scales: np.ndarray

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return self.translations.shape[:-2]

    def __getitem__(self, index) -> "LocalPose":
        return LocalPose(self.translations[index], self.rotations[index], self.scales[index])

    def copy(self) -> "LocalPose":
        return LocalPose(self.translations.copy(), self.rotations.copy(), self.scales.copy())

    @classmethod
    def rest(cls, skeleton: Skeleton, batch_shape: tuple[int, ...] = ()) -> "LocalPose":
        """The rest pose, broadcast to ``batch_shape``."""
        def tile(a):
            return np.broadcast_to(a, batch_shape + a.shape).copy()
        return cls(tile(skeleton.rest_translations), tile(skeleton.rest_rotations), tile(skeleton.rest_scales))


class _PackedChannel:
    """Every track's keys of one channel kind, concatenated; offsets make one sorted array for searchsorted."""

    def __init__(self, bones, channels, width: int, is_rotation: bool):
        self.bones = np.asarray(bones, dtype=np.int64)
        self.width = width
        self.is_rotation = is_rotation
        counts = np.array([len(c.times) for c in channels], dtype=np.int64)
        self.first = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        self.last = self.first + counts - 1
        self.times = np.concatenate([c.times for c in channels])
        self.values = np.concatenate([c.values for c in channels])
        modes = np.array([int(c.interpolation) for c in channels], dtype=np.int64)
        self.modes = modes
        self.t_first = self.times[self.first]
        self.t_last = self.times[self.last]
        span = max(float(np.max(np.abs(self.times))), 1.0)
        # Separate tracks by more than any time difference so each track's keys form its own sorted run;
        # queries get the same offset added, so equal times stay equal after rounding.
        self.offsets = np.arange(len(channels), dtype=np.float64) * (4.0 * span + 4.0)
        self.keyed = self.times + np.repeat(self.offsets, counts)
        self.cubic = np.flatnonzero(modes == Interpolation.CUBICSPLINE)
        if len(self.cubic):
            zeros = np.zeros((width,))
            self.in_tangents = np.concatenate(
                [c.in_tangents if c.in_tangents is not None else np.broadcast_to(zeros, c.values.shape)
                 for c in channels])
            self.out_tangents = np.concatenate(
                [c.out_tangents if c.out_tangents is not None else np.broadcast_to(zeros, c.values.shape)
                 for c in channels])
        self.linear_like = np.all(modes != Interpolation.CUBICSPLINE)

    def evaluate(self, local_times: np.ndarray) -> np.ndarray:
        """Values (B, N, C) of the N packed tracks at times (B,)."""
        t = np.clip(local_times[:, None], self.t_first, self.t_last)  # (B, N)
        g = np.searchsorted(self.keyed, t + self.offsets, side="right") - 1
        g = np.clip(g, self.first, self.last)
        n = np.minimum(g + 1, self.last)
        t0 = self.times[g]
        dt = self.times[n] - t0
        alpha = np.where(dt > 0, (t - t0) / np.where(dt > 0, dt, 1.0), 0.0)
        modes = self.modes
        alpha = np.where(modes == Interpolation.STEP, 0.0, alpha)
        alpha = np.where(modes == Interpolation.NEAREST, (alpha >= 0.5).astype(np.float64), alpha)
        v0 = self.values[g]
        v1 = self.values[n]
        a = alpha[..., None]
        if self.is_rotation:
            out = _slerp_fast(v0, v1, a)
        else:
            out = v0 + (v1 - v0) * a
        if len(self.cubic):
            c = self.cubic
            s = alpha[:, c, None]
            s2, s3 = s * s, s * s * s
            d = dt[:, c, None]
            hermite = ((2 * s3 - 3 * s2 + 1) * v0[:, c] + (s3 - 2 * s2 + s) * d * self.out_tangents[g[:, c]]
                       + (-2 * s3 + 3 * s2) * v1[:, c] + (s3 - s2) * d * self.in_tangents[n[:, c]])
            if self.is_rotation:
                hermite = quat_normalize(hermite)
            out[:, c] = hermite
        return out


def _slerp_fast(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Shortest-path slerp of unit quaternions (normalised), vectorised for the sampler."""
    dot = np.einsum("...i,...i->...", a, b)[..., None]
    sign = np.where(dot < 0, -1.0, 1.0)
    dot = dot * sign
    theta = np.arccos(np.minimum(dot, 1.0))
    sin_theta = np.sin(theta)
    close = sin_theta < 1e-6
    inv = 1.0 / np.where(close, 1.0, sin_theta)
    wa = np.where(close, 1.0 - t, np.sin((1.0 - t) * theta) * inv)
    wb = np.where(close, t, np.sin(t * theta) * inv) * sign
    q = wa * a + wb * b
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


class CompiledTake:
    """A take bound to a skeleton: bone names resolved, channels packed."""

    def __init__(self, take: Take, skeleton: Skeleton):
        index = {name: i for i, name in enumerate(skeleton.names)}
        self.skeleton = skeleton
        self.take = take
        self.packed: dict[str, _PackedChannel | None] = {}
        for kind in CHANNELS:
            bones, channels = [], []
            for track in take.tracks:
                channel = getattr(track, kind)
                if channel is None:
                    continue
                if track.bone not in index:
                    raise DragonflyValidationError(
                        f"take {take.name!r}: track for unknown bone {track.bone!r}")
                bones.append(index[track.bone])
                channels.append(channel)
            width = 4 if kind == "rotation" else 3
            self.packed[kind] = _PackedChannel(bones, channels, width, kind == "rotation") if channels else None
        for track in take.tracks:
            if track.bone not in index:
                raise DragonflyValidationError(f"take {take.name!r}: track for unknown bone {track.bone!r}")

    def sample(self, times, out: LocalPose | None = None) -> LocalPose:
        times = np.asarray(times, dtype=np.float64)
        batch = times.shape
        flat = self.take.local_time(times.reshape(-1))
        skeleton = self.skeleton
        pose = out if out is not None else LocalPose.rest(skeleton, (flat.shape[0],))
        if out is not None:
            pose.translations[...] = skeleton.rest_translations
            pose.rotations[...] = skeleton.rest_rotations
            pose.scales[...] = skeleton.rest_scales
        targets = {"translation": pose.translations, "rotation": pose.rotations, "scale": pose.scales}
        for kind, packed in self.packed.items():
            if packed is not None:
                targets[kind][:, packed.bones] = packed.evaluate(flat)
        if out is not None:
            return out
        j = skeleton.bone_count
        return LocalPose(pose.translations.reshape(batch + (j, 3)), pose.rotations.reshape(batch + (j, 4)),
                         pose.scales.reshape(batch + (j, 3)))


def compile_take(take: Take, skeleton: Skeleton) -> CompiledTake:
    """The packed form of ``take`` for ``skeleton``, cached on the take."""
    cached = getattr(take, "_compiled", None)
    if cached is not None and cached.skeleton is skeleton:
        return cached
    compiled = CompiledTake(take, skeleton)
    take._compiled = compiled
    return compiled


def sample(take: Take, skeleton: Skeleton, times) -> LocalPose:
    """Local pose of ``skeleton`` playing ``take`` at ``times`` (scalar or any shape (...)) -> arrays (..., J, C).

    Bones without a track hold their rest transform; times outside the clip follow the take's loop mode.
    """
    return compile_take(take, skeleton).sample(times)
