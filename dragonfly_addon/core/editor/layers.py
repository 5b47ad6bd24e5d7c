"""Delta layers of an edited take: sparse offsets with their own keys, a time range and an ease-in/ease-out falloff.

A layer holds keys at its own times (L,) for every bone (arrays [key, bone, ...], identity where a bone is not
keyed) and a mask of the channels it drives. Its value at a time is its keys interpolated (lerp, shortest-path
slerp, lerp; held before the first and after the last key), scaled by ``weight * envelope(t)``: the envelope is 1
on ``[range_start, range_end]``, eases in over the ``falloff`` seconds before the range and out over those after
(smoothstep), and is 0 elsewhere. On top of what plays (``original (+) delta``) a layer's value composes like the
delta: rotation post-multiplied, translation added, scale multiplied; layers compose in their order. Which layers
play: the soloed ones if any is soloed, else every one not muted. Everything here is vectorised over keys and
bones; no bpy.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..animation import CHANNELS
from ..errors import DragonflyEditError
from ..layers import LayerData
from ..sampling import LocalPose
from ..transforms import IDENTITY_QUAT, quat_multiply, quat_normalize

#: the ``animated`` mask's channel order (translation, rotation, scale)
_FIELDS = ("translations", "rotations", "scales")


def identity_pose(keys: int, bones: int) -> LocalPose:
    return LocalPose(np.zeros((keys, bones, 3)), np.broadcast_to(IDENTITY_QUAT, (keys, bones, 4)).copy(),
                     np.ones((keys, bones, 3)))


def _slerp_rows(a: np.ndarray, b: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Shortest-path slerp of quaternion rows ``a``, ``b`` (..., 4) by ``u`` (...,)."""
    dot = np.einsum("...i,...i->...", a, b)
    b = np.where((dot < 0)[..., None], -b, b)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin = np.sin(theta)
    small = sin < 1e-9
    safe = np.where(small, 1.0, sin)
    wa = np.where(small, 1.0 - u, np.sin((1.0 - u) * theta) / safe)
    wb = np.where(small, u, np.sin(u * theta) / safe)
    return quat_normalize(wa[..., None] * a + wb[..., None] * b)


@dataclass(eq=False)
class Layer:
    """One named delta layer (see the module docstring)."""

    name: str
    times: np.ndarray
    values: LocalPose
    animated: np.ndarray
    weight: float = 1.0
    mute: bool = False
    solo: bool = False
    range_start: float = -np.inf
    range_end: float = np.inf
    falloff: float = 0.0

    @classmethod
    def empty(cls, name: str, bones: int) -> Layer:
        return cls(name, np.zeros(0), identity_pose(0, bones), np.zeros((bones, 3), dtype=bool))

    @property
    def key_count(self) -> int:
        return len(self.times)

    def copy(self, name: str | None = None) -> Layer:
        return Layer(name or self.name, self.times.copy(), self.values.copy(), self.animated.copy(), self.weight,
                     self.mute, self.solo, self.range_start, self.range_end, self.falloff)

    def envelope(self, times) -> np.ndarray:
        """Weight (0..1) of the range and falloff at ``times`` (smoothstep ease in and out)."""
        t = np.asarray(times, dtype=np.float64)
        inside = (t >= self.range_start) & (t <= self.range_end)
        if self.falloff <= 0:
            return inside.astype(np.float64)
        before = np.clip((t - (self.range_start - self.falloff)) / self.falloff, 0.0, 1.0)
        after = np.clip(((self.range_end + self.falloff) - t) / self.falloff, 0.0, 1.0)
        u = np.where(t < self.range_start, before, np.where(t > self.range_end, after, 1.0))
        return u * u * (3.0 - 2.0 * u)

    def interpolate(self, times) -> LocalPose:
        """The layer's keys interpolated at ``times`` (T,) -> (T, J) (held outside its keys; identity if none)."""
        t = np.asarray(times, dtype=np.float64).reshape(-1)
        bones = self.animated.shape[0]
        if self.key_count == 0:
            return identity_pose(len(t), bones)
        if self.key_count == 1:
            return LocalPose(*(np.repeat(getattr(self.values, f), len(t), axis=0) for f in _FIELDS))
        k = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, self.key_count - 2)
        t0, t1 = self.times[k], self.times[k + 1]
        u = np.clip((t - t0) / (t1 - t0), 0.0, 1.0)
        v = self.values
        lerp = (lambda a: a[k] + (a[k + 1] - a[k]) * u[:, None, None])
        uu = np.broadcast_to(u[:, None], (len(t), bones))
        return LocalPose(lerp(v.translations), _slerp_rows(v.rotations[k], v.rotations[k + 1], uu), lerp(v.scales))

    def columns(self, bones) -> Layer:
        """The layer restricted to the bones at indices ``bones`` (views of its arrays)."""
        b = np.asarray(bones, dtype=np.intp)
        v = self.values
        return replace(self, values=LocalPose(v.translations[:, b], v.rotations[:, b], v.scales[:, b]),
                       animated=self.animated[b])

    def contribution(self, times) -> LocalPose:
        """What the layer adds at ``times``: its value weighted by ``weight * envelope`` (identity where 0)."""
        t = np.asarray(times, dtype=np.float64).reshape(-1)
        value = self.interpolate(t)
        w = (self.weight * self.envelope(t))[:, None]
        bones = self.animated.shape[0]
        mask = [np.broadcast_to(self.animated[:, c], (len(t), bones)) for c in range(3)]
        translations = np.where(mask[0][..., None], value.translations * w[..., None], 0.0)
        identity = np.broadcast_to(IDENTITY_QUAT, value.rotations.shape)
        rotations = np.where(mask[1][..., None], _slerp_rows(identity, value.rotations, np.broadcast_to(w, (
            len(t), bones))), identity)
        scales = np.where(mask[2][..., None], 1.0 + (value.scales - 1.0) * w[..., None], 1.0)
        return LocalPose(translations, rotations, scales)

    def key_at(self, time: float, tolerance: float) -> int:
        """Index of the layer key at ``time``, inserting one (the layer's interpolated value there) if none."""
        if self.key_count:
            i = int(np.argmin(np.abs(self.times - time)))
            if abs(self.times[i] - time) <= tolerance:
                return i
        new = self.interpolate(np.array([time]))
        k = int(np.searchsorted(self.times, time))
        self.times = np.insert(self.times, k, time)
        for f in _FIELDS:
            setattr(self.values, f, np.insert(getattr(self.values, f), k, getattr(new, f), axis=0))
        return k

    def to_data(self, names) -> LayerData:
        """The layer as plain data (only the channels it drives, by bone name ``names[j]``) for files."""
        tracks = {}
        for j in np.flatnonzero(self.animated.any(axis=1)):
            tracks[names[j]] = {kind: getattr(self.values, _FIELDS[c])[:, j].copy()
                                for c, kind in enumerate(CHANNELS) if self.animated[j, c]}
        return LayerData(self.name, self.times.copy(), tracks, self.weight, self.mute, self.solo, self.range_start,
                         self.range_end, self.falloff)

    @classmethod
    def from_data(cls, data: LayerData, names) -> Layer:
        """Inverse of :meth:`to_data` on a skeleton of bones ``names`` (a bone it does not have is refused)."""
        index = {name: j for j, name in enumerate(names)}
        layer = cls.empty(data.name, len(names))
        layer.times = data.times.copy()
        layer.values = identity_pose(len(data.times), len(names))
        for bone, channels in data.tracks.items():
            if bone not in index:
                raise DragonflyEditError(f"layer {data.name!r}: no bone called {bone!r}")
            for c, kind in enumerate(CHANNELS):
                if kind in channels:
                    getattr(layer.values, _FIELDS[c])[:, index[bone]] = channels[kind]
                    layer.animated[index[bone], c] = True
        layer.weight, layer.mute, layer.solo = data.weight, data.mute, data.solo
        layer.range_start, layer.range_end, layer.falloff = data.range_start, data.range_end, data.falloff
        return layer

    def edge_times(self) -> np.ndarray:
        """Where the layer's own motion has corners: its keys and the ends of its range and falloff."""
        edges = [self.range_start - self.falloff, self.range_start, self.range_end, self.range_end + self.falloff]
        return np.concatenate([self.times, [e for e in edges if np.isfinite(e)]])


@dataclass(eq=False)
class LayerStack:
    """The layers of one take, in composition order, and which one edits go to."""

    layers: list[Layer] = field(default_factory=list)
    active: int = 0

    def copy(self) -> LayerStack:
        return LayerStack([layer.copy() for layer in self.layers], self.active)

    def playing(self) -> list[Layer]:
        """The layers that play: the soloed ones if any, else all not muted (weight 0 and empty ones left out)."""
        solo = [layer for layer in self.layers if layer.solo]
        chosen = solo if solo else [layer for layer in self.layers if not layer.mute]
        return [layer for layer in chosen if layer.weight != 0.0 and layer.animated.any()]

    def index(self, name: str) -> int:
        for i, layer in enumerate(self.layers):
            if layer.name == name:
                return i
        raise DragonflyEditError(f"no layer called {name!r}")


def compose(pose: LocalPose, layers: list[Layer], times: np.ndarray) -> LocalPose:
    """``pose`` (T, J) at ``times`` with ``layers`` composed on top, in order (a new pose)."""
    t, r, s = pose.translations.copy(), pose.rotations.copy(), pose.scales.copy()
    for layer in layers:
        add = layer.contribution(times)
        t += add.translations
        r = quat_multiply(r, add.rotations)
        s *= add.scales
    return LocalPose(t, quat_normalize(r), s)
