"""Plain data of a take's editor layers (what ``.dfly`` stores and the editor's layers convert to and from).

A :class:`TakeLayers` hangs on :attr:`Take.layers`: the take's own tracks are what plays (layers included, so every
player plays the edited motion), ``base`` is the motion under the layers, and ``layers`` are named sparse offsets
on top of it in composition order (see :mod:`dragonfly_addon.core.editor.layers` for how they compose). A
:class:`LayerData` holds its key times and, per bone it drives, the keys of the channels it drives (by bone name),
its weight, mute, solo, range (seconds; infinite ends: unbounded) and falloff. No bpy, no editor.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .animation import CHANNEL_WIDTH, CHANNELS, Take
from .errors import DragonflyValidationError


@dataclass(eq=False)
class LayerData:
    """One layer: ``times`` (L,) strictly increasing; ``tracks`` bone name -> {channel: (L, width) keys}."""

    name: str
    times: np.ndarray
    tracks: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    weight: float = 1.0
    mute: bool = False
    solo: bool = False
    range_start: float = -np.inf
    range_end: float = np.inf
    falloff: float = 0.0

    def __post_init__(self) -> None:
        where = f"layer {self.name!r}"
        if not isinstance(self.name, str) or not self.name:
            raise DragonflyValidationError(f"a layer needs a non-empty name, got {self.name!r}")
        self.times = np.asarray(self.times, dtype=np.float64)
        n = len(self.times)
        if self.times.ndim != 1 or not np.all(np.isfinite(self.times)) or np.any(np.diff(self.times) <= 0):
            raise DragonflyValidationError(f"{where}: key times must be strictly increasing finite numbers")
        for bone, channels in self.tracks.items():
            for kind, keys in list(channels.items()):
                if kind not in CHANNEL_WIDTH:
                    raise DragonflyValidationError(f"{where} bone {bone!r}: unknown channel {kind!r}")
                keys = np.asarray(keys, dtype=np.float64)
                if keys.shape != (n, CHANNEL_WIDTH[kind]) or not np.all(np.isfinite(keys)):
                    raise DragonflyValidationError(f"{where} bone {bone!r} {kind}: expected ({n}, "
                                                   f"{CHANNEL_WIDTH[kind]}) finite keys, got {keys.shape}")
                channels[kind] = keys
        self.weight, self.falloff = float(self.weight), float(self.falloff)
        self.range_start, self.range_end = float(self.range_start), float(self.range_end)
        if not np.isfinite(self.weight):
            raise DragonflyValidationError(f"{where}: weight {self.weight} is not finite")
        if np.isnan(self.range_start) or np.isnan(self.range_end) or self.range_end < self.range_start:
            raise DragonflyValidationError(f"{where}: range [{self.range_start}, {self.range_end}] is not valid")
        if not (np.isfinite(self.falloff) and self.falloff >= 0):
            raise DragonflyValidationError(f"{where}: falloff {self.falloff} must be finite and >= 0")
        self.mute, self.solo = bool(self.mute), bool(self.solo)

    def channel_mask(self, bone: str) -> int:
        """Bits 1, 2, 4 for the translation, rotation, scale keys the layer has for ``bone``."""
        return sum(1 << c for c, kind in enumerate(CHANNELS) if kind in self.tracks.get(bone, {}))


@dataclass(eq=False)
class TakeLayers:
    """A take's editor layers: ``base`` (the motion under them), ``layers`` in order, the ``active`` one."""

    base: Take
    layers: list[LayerData] = field(default_factory=list)
    active: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.base, Take):
            raise DragonflyValidationError("take layers: base must be a Take")
        self.layers = list(self.layers)
        names = [layer.name for layer in self.layers]
        if len(set(names)) != len(names):
            raise DragonflyValidationError(f"take {self.base.name!r}: two layers have the same name")
        if self.layers and not 0 <= self.active < len(self.layers):
            raise DragonflyValidationError(f"take {self.base.name!r}: active layer {self.active} out of range")
