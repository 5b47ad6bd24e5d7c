"""What reading a Blender scene into the core did: :class:`ConversionReport` (warnings, baked takes, vertex sources)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class ConversionReport:
    """What :func:`~.model.armature_to_model` did: warnings, baked takes, and where each core vertex came from."""

    warnings: list[str] = field(default_factory=list)
    baked_takes: list[str] = field(default_factory=list)
    skipped_actions: list[str] = field(default_factory=list)
    meshes: list[str] = field(default_factory=list)  #: mesh objects merged, in order
    vertex_object: np.ndarray | None = None  #: (V,) index into ``meshes`` of each core vertex
    vertex_source: np.ndarray | None = None  #: (V,) that object's vertex index of each core vertex
    skinning_method: str = "linear"  #: "dual_quaternion" when an Armature modifier preserves volume
    fps: float = 24.0

    def warn(self, message: str) -> None:
        self.warnings.append(message)
