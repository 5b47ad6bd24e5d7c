"""Blender F-curves as numpy arrays, and what the core can represent exactly.

A Blender F-curve is a 2-D Bezier curve through (frame, value) keys. Each segment's interpolation is that of its
left key. The core represents a channel exactly when every segment of every component is:

- ``CONSTANT`` -> core ``STEP``;
- ``LINEAR`` -> core ``LINEAR`` (or a cubic with tangents equal to the slope);
- ``BEZIER`` with both handles at 1/3 of the segment in time: then frame is linear in the Bezier parameter, so
  the value is a cubic Hermite in time with tangents ``3 * (handle - key) / segment`` (glTF's CUBICSPLINE).

Flat segments (all control values equal) fit any of these. Components with different key times are evaluated at
the union of their key times: piecewise linear, constant and cubic curves stay exact when split (the value and the
one-sided derivatives at the split points are the exact tangents). Anything else (easing modes, free handles,
F-curve modifiers) is baked by the caller. Frames are Blender frames; tangents here are per frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CONSTANT, LINEAR, BEZIER = 0, 1, 2  # Blender's Keyframe.interpolation enum values
KIND_STEP, KIND_LINEAR, KIND_CUBIC, KIND_OTHER, KIND_FLAT = 0, 1, 2, 3, 4


@dataclass
class CurveData:
    """One F-curve's keys: ``frames`` (K,), ``values`` (K,), handles (K, 2) as (frame, value), interpolation (K,)."""

    frames: np.ndarray
    values: np.ndarray
    handle_left: np.ndarray
    handle_right: np.ndarray
    interpolation: np.ndarray
    linear_extrapolation: bool = False
    has_modifiers: bool = False
    fcurve: object = None  #: the bpy F-curve, for ``evaluate`` of segments numpy cannot do

    @classmethod
    def from_fcurve(cls, fcurve) -> CurveData:
        points = fcurve.keyframe_points
        count = len(points)
        co = np.empty(2 * count, dtype=np.float32)
        left = np.empty(2 * count, dtype=np.float32)
        right = np.empty(2 * count, dtype=np.float32)
        interpolation = np.empty(count, dtype=np.int32)
        points.foreach_get("co", co)
        points.foreach_get("handle_left", left)
        points.foreach_get("handle_right", right)
        points.foreach_get("interpolation", interpolation)
        co = co.reshape(count, 2).astype(np.float64)
        return cls(co[:, 0].copy(), co[:, 1].copy(), left.reshape(count, 2).astype(np.float64),
                   right.reshape(count, 2).astype(np.float64), interpolation,
                   fcurve.extrapolation == "LINEAR", any(not m.mute for m in fcurve.modifiers), fcurve)

    @classmethod
    def constant(cls, value: float, frame: float = 0.0) -> CurveData:
        """A single-key curve holding ``value`` at ``frame`` (for channels the action does not animate)."""
        one = np.array([[float(frame), float(value)]])
        return cls(np.array([float(frame)]), np.array([float(value)]), one, one, np.array([LINEAR], dtype=np.int32))

    @property
    def key_count(self) -> int:
        return len(self.frames)

    def segment_kinds(self) -> np.ndarray:
        """Kind (KIND_*) of each of the K-1 segments."""
        if self.key_count < 2:
            return np.zeros(0, dtype=np.int32)
        x0, x1 = self.frames[:-1], self.frames[1:]
        y0, y1 = self.values[:-1], self.values[1:]
        span = x1 - x0
        mode = self.interpolation[:-1]
        kinds = np.full(len(span), KIND_OTHER, dtype=np.int32)
        kinds[mode == CONSTANT] = KIND_STEP
        kinds[mode == LINEAR] = KIND_LINEAR
        h_out = self.handle_right[:-1]
        h_in = self.handle_left[1:]
        # float32 frames: allow a few ulps of the frame magnitude besides a tight relative tolerance
        slack = 1e-6 * span + 8 * np.finfo(np.float32).eps * np.maximum(np.abs(x0), np.abs(x1))
        third = (np.abs(h_out[:, 0] - (x0 + span / 3)) <= slack) & (np.abs(h_in[:, 0] - (x1 - span / 3)) <= slack)
        kinds[(mode == BEZIER) & third] = KIND_CUBIC
        flat_values = (y0 == y1)
        flat_bezier = flat_values & (h_out[:, 1] == y0) & (h_in[:, 1] == y0)
        kinds[(mode == CONSTANT) & flat_values] = KIND_FLAT
        kinds[(mode == LINEAR) & flat_values] = KIND_FLAT
        kinds[(mode == BEZIER) & flat_bezier] = KIND_FLAT
        return kinds

    def numpy_exact(self) -> bool:
        """True when :meth:`evaluate` computes this curve exactly (no easing, free handles or modifiers)."""
        return not self.has_modifiers and not np.any(self.segment_kinds() == KIND_OTHER)

    def evaluate(self, frames, side: str = "right") -> tuple[np.ndarray, np.ndarray]:
        """Values and derivatives (per frame) at ``frames``; ``side`` picks the segment at a key ("left"/"right").

        Exact for STEP/LINEAR/1/3-handle BEZIER segments; outside the keys the value is held (derivative 0).
        For other segments use :meth:`evaluate_blender`.
        """
        t = np.asarray(frames, dtype=np.float64)
        x, y = self.frames, self.values
        if self.key_count < 2:
            return np.full(t.shape, y[0]), np.zeros(t.shape)
        seg = np.searchsorted(x, t, side="right" if side == "right" else "left") - 1
        seg = np.clip(seg, 0, len(x) - 2)
        x0, x1 = x[seg], x[seg + 1]
        span = x1 - x0
        a = np.clip((t - x0) / span, 0.0, 1.0)
        p0, p3 = y[seg], y[seg + 1]
        p1, p2 = self.handle_right[seg, 1], self.handle_left[seg + 1, 1]
        mode = self.interpolation[seg]
        b = 1.0 - a
        cubic = b ** 3 * p0 + 3 * b * b * a * p1 + 3 * b * a * a * p2 + a ** 3 * p3
        d_cubic = 3 * (b * b * (p1 - p0) + 2 * b * a * (p2 - p1) + a * a * (p3 - p2)) / span
        linear = p0 + (p3 - p0) * a
        d_linear = (p3 - p0) / span
        step = np.where(a >= 1.0, p3, p0)
        value = np.where(mode == CONSTANT, step, np.where(mode == LINEAR, linear, cubic))
        slope = np.where(mode == CONSTANT, 0.0, np.where(mode == LINEAR, d_linear, d_cubic))
        outside = (t < x[0]) | (t > x[-1])
        value = np.where(t < x[0], y[0], np.where(t > x[-1], y[-1], value))
        slope = np.where(outside, 0.0, slope)
        return value, slope

    def evaluate_blender(self, frames) -> np.ndarray:
        """Values at ``frames`` by Blender's own ``FCurve.evaluate`` (one call per frame; used for baking only)."""
        frames = np.asarray(frames, dtype=np.float64)
        if self.fcurve is None or self.numpy_exact():
            return self.evaluate(frames)[0]
        evaluate = self.fcurve.evaluate
        return np.fromiter((evaluate(f) for f in frames.tolist()), dtype=np.float64, count=len(frames))


@dataclass
class ExactChannel:
    """A channel the core represents exactly: kind (KIND_STEP/LINEAR/CUBIC), key frames, values, tangents/frame."""

    kind: int
    frames: np.ndarray
    values: np.ndarray
    in_tangents: np.ndarray | None = None
    out_tangents: np.ndarray | None = None


def union_frames(curves: list[CurveData]) -> np.ndarray:
    return np.unique(np.concatenate([c.frames for c in curves]))


def exact_channel(curves: list[CurveData]) -> ExactChannel | None:
    """The components ``curves`` (one per vector component) as one exact channel, or None if it must be baked."""
    if any(c.has_modifiers for c in curves):
        return None
    frames = union_frames(curves)
    kinds = set()
    for curve in curves:
        segment = curve.segment_kinds()
        if len(segment) == 0:
            continue
        if np.any(segment == KIND_OTHER):
            return None
        kinds.update(np.unique(segment).tolist())
    kinds.discard(KIND_FLAT)
    if not kinds or kinds == {KIND_LINEAR}:
        kind = KIND_LINEAR
    elif kinds == {KIND_STEP}:
        kind = KIND_STEP
    elif kinds <= {KIND_LINEAR, KIND_CUBIC}:
        kind = KIND_CUBIC
    else:
        return None
    values = np.stack([c.evaluate(frames, "right")[0] for c in curves], axis=-1)
    if kind != KIND_CUBIC:
        return ExactChannel(kind, frames, values)
    out_tangents = np.stack([c.evaluate(frames, "right")[1] for c in curves], axis=-1)
    in_tangents = np.stack([c.evaluate(frames, "left")[1] for c in curves], axis=-1)
    return ExactChannel(kind, frames, values, in_tangents, out_tangents)


def bake_frames(curves: list[CurveData]) -> np.ndarray:
    """Frames to bake a channel at: every key, plus every whole frame between the first and last key."""
    keys = union_frames(curves)
    whole = np.arange(np.ceil(keys[0]), np.floor(keys[-1]) + 1.0)
    return np.unique(np.concatenate([keys, whole]))


def linear_quaternion_deviation(raw_wxyz: np.ndarray, samples: int = 9) -> float:
    """Largest angle (radians) between Blender's component-wise lerp of quaternion keys and the core's slerp.

    ``raw_wxyz`` (K, 4) are the keys as Blender lerps them (any order; the angle test is order-free). Returns
    ``inf`` when consecutive keys have a negative dot product (Blender then takes the long way round).
    """
    q = np.asarray(raw_wxyz, dtype=np.float64)
    if len(q) < 2:
        return 0.0
    a, b = q[:-1], q[1:]
    na = a / np.linalg.norm(a, axis=-1, keepdims=True)
    nb = b / np.linalg.norm(b, axis=-1, keepdims=True)
    dot = np.einsum("ki,ki->k", na, nb)
    if np.any(dot < 0):
        return float("inf")
    u = np.linspace(0.0, 1.0, samples + 2)[1:-1][:, None, None]
    lerp = a + (b - a) * u
    lerp /= np.linalg.norm(lerp, axis=-1, keepdims=True)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))[None, :, None]
    sin_theta = np.sin(theta)
    small = sin_theta < 1e-9
    wa = np.where(small, 1 - u, np.sin((1 - u) * theta) / np.where(small, 1.0, sin_theta))
    wb = np.where(small, u, np.sin(u * theta) / np.where(small, 1.0, sin_theta))
    slerp = wa * na + wb * nb
    slerp /= np.linalg.norm(slerp, axis=-1, keepdims=True)
    cos_half = np.clip(np.abs(np.einsum("ski,ski->sk", lerp, slerp)), 0.0, 1.0)
    return float(2.0 * np.arccos(cos_half).max())


def piece_fractions(pieces: np.ndarray) -> np.ndarray:
    """``[0, 1/n, ..., (n-1)/n]`` for each n in ``pieces``, concatenated (no Python loop over segments)."""
    pieces = np.asarray(pieces, dtype=np.int64)
    starts = np.repeat(np.cumsum(pieces) - pieces, pieces)
    return (np.arange(int(pieces.sum())) - starts) / np.repeat(pieces, pieces)


# --- what Dragonfly wrote into an action (read back so core -> scene -> core returns the original keys) -----------

TAKE_PROPERTY = "dragonfly_take"  #: action custom property: JSON record of the take written (see animation.mark_action)
LOOP_PROPERTY = "dragonfly_loop"  #: action custom property: the take's loop mode by name (REPEAT also sets use_cyclic)
MARK_VERSION = 1


def curves_fingerprint(frames: np.ndarray, values: np.ndarray, interpolation: np.ndarray,
                       handles: np.ndarray | None = None) -> str:
    """Digest of F-curve keys as Blender stores them (float32 ``co``, int interpolation, and the handles of BEZIER
    curves: ``handles`` (K, C, 4) = left (frame, value), right (frame, value)).

    ``frames`` (K,) are shared, ``values`` (K, C) one column per component, ``interpolation`` (K,) or (K, C).
    A channel whose curves still hash to what was written has not been edited in Blender since.
    """
    import hashlib

    values = np.asarray(values)
    interpolation = np.broadcast_to(np.asarray(interpolation, dtype=np.int32).reshape(len(frames), -1),
                                    values.shape)
    digest = hashlib.blake2b(digest_size=12)
    frames32 = np.ascontiguousarray(frames, dtype=np.float32)
    for component in range(values.shape[1]):
        digest.update(frames32.tobytes())
        digest.update(np.ascontiguousarray(values[:, component], dtype=np.float32).tobytes())
        digest.update(np.ascontiguousarray(interpolation[:, component], dtype=np.int32).tobytes())
        if np.any(interpolation[:, component] == BEZIER) and handles is not None:
            digest.update(np.ascontiguousarray(handles[:, component], dtype=np.float32).tobytes())
    return digest.hexdigest()


def read_fingerprint(curves: list[CurveData | None]) -> str | None:
    """:func:`curves_fingerprint` of one channel's component curves, or None when they differ in key frames."""
    if not curves or any(c is None for c in curves):
        return None
    frames = curves[0].frames.astype(np.float32)
    if any(c.key_count != len(frames) or not np.array_equal(c.frames.astype(np.float32), frames) for c in curves):
        return None
    values = np.stack([c.values for c in curves], axis=-1)
    interpolation = np.stack([c.interpolation for c in curves], axis=-1)
    handles = np.stack([np.concatenate([c.handle_left, c.handle_right], axis=1) for c in curves], axis=1)
    return curves_fingerprint(frames, values, interpolation, handles)
