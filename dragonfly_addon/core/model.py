"""Geometry, materials and the animated model (geometry + materials + skeleton + takes).

Weights rule (documented, the same as Blender's Armature modifier): stored weights are kept exactly as given,
and skinning divides each vertex's influences by their sum, so weights that do not sum to 1 (CesiumMan has sums
down to 0.185) deform as if normalised; a vertex whose weights sum to (almost) zero keeps its rest position.
Use :meth:`Geometry.normalized_weights` to get the weights skinning actually uses.
"""

from __future__ import annotations

from dataclasses import InitVar, dataclass, field

import numpy as np

from .animation import Take
from .errors import DragonflyValidationError
from .skeleton import Skeleton

#: below this weight sum a vertex is treated as unweighted and keeps its rest position (Blender uses 1e-4 too)
ZERO_WEIGHT_SUM = 1e-4


def normalize_weights(weights, total=None) -> tuple[np.ndarray, np.ndarray]:
    """The weights rule, in one place: ``weights`` (..., K) divided by their sum (or by ``total`` (..., 1), the sum
    of every influence set), zero where that sum is at most :data:`ZERO_WEIGHT_SUM`. Returns the normalised
    weights (float64) and the boolean mask (...) of unweighted vertices."""
    weights = np.asarray(weights, dtype=np.float64)
    total = weights.sum(axis=-1, keepdims=True) if total is None else np.asarray(total, dtype=np.float64)
    weighted = total > ZERO_WEIGHT_SUM
    return np.where(weighted, weights / np.where(total > 0, total, 1.0), 0.0), ~weighted[..., 0]


def _all_finite(array: np.ndarray) -> bool:
    """One pass for the usual case: a finite sum means every number is finite (an inf or nan makes it inf or nan);
    a sum that overflows (huge finite numbers) falls back to the element-wise test."""
    with np.errstate(over="ignore", invalid="ignore"):
        if np.isfinite(np.add.reduce(array, axis=None)):
            return True
    return bool(np.isfinite(array).all())


def _array(label, value, shape_tail, dtype, count=None, allow_none=True, adopt=False):
    """``value`` checked and converted; copied unless ``adopt`` and it is already an array of ``dtype``."""
    if value is None:
        if allow_none:
            return None
        raise DragonflyValidationError(f"geometry: {label} is required")
    array = np.asarray(value)
    if array.ndim != 1 + len(shape_tail) or array.shape[1:] != shape_tail:
        raise DragonflyValidationError(f"geometry: {label} expected (N, {', '.join(map(str, shape_tail))}), "
                                       f"got {array.shape}")
    if count is not None and array.shape[0] != count:
        raise DragonflyValidationError(f"geometry: {label} has {array.shape[0]} rows for {count} vertices")
    if np.issubdtype(np.dtype(dtype), np.floating):
        array = array.astype(dtype, copy=not adopt)
        if _all_finite(array):
            return array
        bad = np.flatnonzero(~np.isfinite(array).all(axis=tuple(range(1, array.ndim))))
        if len(bad):
            raise DragonflyValidationError(f"geometry: {label} of vertex {bad[0]} is not finite")
    else:
        if array.size and not np.issubdtype(array.dtype, np.integer):
            raise DragonflyValidationError(f"geometry: {label} must be integers, got {array.dtype}")
        array = array.astype(dtype, copy=not adopt)
    return array


@dataclass(eq=False)
class Geometry:
    """A triangle mesh with skinning data, all per vertex.

    ``positions``/``normals`` (V,3), ``uv0``/``uv1`` (V,2) optional, ``joints`` (V,4) bone indices and
    ``weights`` (V,4), ``extra_joints``/``extra_weights`` (V,4k) for influences beyond four (optional),
    ``material_indices`` (V,) int, ``indices`` (T,3) triangle vertex indices.

    The arrays are copied on construction, so the caller's stay its own; ``adopt=True`` (for readers that built
    fresh arrays for the geometry alone) takes arrays already of the stored dtype as they are, checked the same.
    """

    positions: np.ndarray
    indices: np.ndarray
    normals: np.ndarray | None = None
    uv0: np.ndarray | None = None
    uv1: np.ndarray | None = None
    joints: np.ndarray | None = None
    weights: np.ndarray | None = None
    extra_joints: np.ndarray | None = None
    extra_weights: np.ndarray | None = None
    material_indices: np.ndarray | None = None
    adopt: InitVar[bool] = False

    def __post_init__(self, adopt: bool) -> None:
        self.positions = _array("positions", self.positions, (3,), np.float64, allow_none=False, adopt=adopt)
        v = len(self.positions)
        self.indices = _array("indices", self.indices, (3,), np.int64, allow_none=False, adopt=adopt)
        if self.indices.size:
            lo, hi = int(self.indices.min()), int(self.indices.max())
            if lo < 0 or hi >= v:
                tri = int(np.flatnonzero((self.indices < 0).any(-1) | (self.indices >= v).any(-1))[0])
                raise DragonflyValidationError(f"geometry: triangle {tri} has vertex index out of range [0, {v})")
        self.normals = _array("normals", self.normals, (3,), np.float64, v, adopt=adopt)
        self.uv0 = _array("uv0", self.uv0, (2,), np.float64, v, adopt=adopt)
        self.uv1 = _array("uv1", self.uv1, (2,), np.float64, v, adopt=adopt)
        if (self.joints is None) != (self.weights is None):
            raise DragonflyValidationError("geometry: joints and weights must be given together")
        if self.joints is None:
            self.joints = np.zeros((v, 4), dtype=np.int32)
            self.weights = np.zeros((v, 4))
        self.joints = _array("joints", self.joints, (4,), np.int32, v, adopt=adopt)
        self.weights = _array("weights", self.weights, (4,), np.float64, v, adopt=adopt)
        if (self.extra_joints is None) != (self.extra_weights is None):
            raise DragonflyValidationError("geometry: extra_joints and extra_weights must be given together")
        if self.extra_joints is not None:
            ej = np.asarray(self.extra_joints)
            if ej.ndim != 2 or ej.shape[1] % 4:
                raise DragonflyValidationError(f"geometry: extra_joints expected (V, 4k), got {ej.shape}")
            self.extra_joints = _array("extra_joints", ej, (ej.shape[1],), np.int32, v, adopt=adopt)
            self.extra_weights = _array("extra_weights", self.extra_weights, (ej.shape[1],), np.float64, v, adopt=adopt)
        for label, w in (("weights", self.weights), ("extra_weights", self.extra_weights)):
            if w is not None and w.size and w.min() < 0:
                vert = int(np.flatnonzero((w < 0).any(-1))[0])
                raise DragonflyValidationError(f"geometry: vertex {vert} has a negative {label[:-1]}")
        if self.material_indices is None:
            self.material_indices = np.zeros(v, dtype=np.int32)
        else:
            mi = np.asarray(self.material_indices)
            if mi.shape != (v,):
                raise DragonflyValidationError(f"geometry: material_indices expected ({v},), got {mi.shape}")
            if mi.size and not np.issubdtype(mi.dtype, np.integer):
                raise DragonflyValidationError("geometry: material_indices must be integers")
            self.material_indices = mi.astype(np.int32, copy=not adopt)

    @property
    def vertex_count(self) -> int:
        return len(self.positions)

    @property
    def triangle_count(self) -> int:
        return len(self.indices)

    def all_influences(self) -> tuple[np.ndarray, np.ndarray]:
        """Joints and weights (V, 4 + extra) including the extra influence sets."""
        if self.extra_joints is None:
            return self.joints, self.weights
        return (np.concatenate([self.joints, self.extra_joints], axis=1),
                np.concatenate([self.weights, self.extra_weights], axis=1))

    def normalized_weights(self) -> np.ndarray:
        """The four weights skinning uses: divided by the sum of all influences; zero where that sum is ~0."""
        total = self.all_influences()[1].sum(axis=1, keepdims=True)
        return normalize_weights(self.weights, total)[0]


@dataclass(eq=False)
class Material:
    """Phong-style material as in the thesis: ambient, diffuse (RGBA), specular colours, power, texture."""

    name: str = "material"
    ambient: tuple = (0.0, 0.0, 0.0)
    diffuse: tuple = (0.8, 0.8, 0.8, 1.0)
    specular: tuple = (0.0, 0.0, 0.0)
    specular_power: float = 0.0
    texture: str = ""  #: texture file name ("" for none)
    image: bytes | None = None  #: embedded image bytes (PNG/JPEG), optional

    def __post_init__(self) -> None:
        for label, n in (("ambient", 3), ("diffuse", 4), ("specular", 3)):
            value = np.asarray(getattr(self, label), dtype=np.float64).reshape(-1)
            if label == "diffuse" and value.shape == (3,):
                value = np.append(value, 1.0)
            if value.shape != (n,) or not np.all(np.isfinite(value)):
                raise DragonflyValidationError(f"material {self.name!r}: {label} must be {n} finite numbers")
            setattr(self, label, tuple(float(x) for x in value))
        self.specular_power = float(self.specular_power)
        if not np.isfinite(self.specular_power):
            raise DragonflyValidationError(f"material {self.name!r}: specular_power is not finite")
        self.texture = str(self.texture or "")
        if self.image is not None:
            self.image = bytes(self.image)


@dataclass(eq=False)
class AnimatedModel:
    """Geometry + materials + skeleton + takes: what a file holds and what the editor edits."""

    skeleton: Skeleton
    geometry: Geometry | None = None
    materials: list[Material] = field(default_factory=list)
    takes: list[Take] = field(default_factory=list)
    name: str = "model"

    def __post_init__(self) -> None:
        if not isinstance(self.skeleton, Skeleton):
            raise DragonflyValidationError("model: skeleton must be a Skeleton")
        self.materials = list(self.materials)
        self.takes = list(self.takes)
        j = self.skeleton.bone_count
        g = self.geometry
        if g is not None:
            joints, _ = g.all_influences()
            if joints.size and (int(joints.min()) < 0 or int(joints.max()) >= j):
                bad = (joints < 0) | (joints >= j)
                vert = int(np.flatnonzero(bad.any(-1))[0])
                raise DragonflyValidationError(
                    f"model {self.name!r}: vertex {vert} refers to bone index {joints[vert].tolist()} "
                    f"outside the skeleton's {j} bones")
            if g.vertex_count and self.materials and int(g.material_indices.max()) >= len(self.materials):
                vert = int(np.argmax(g.material_indices))
                raise DragonflyValidationError(
                    f"model {self.name!r}: vertex {vert} uses material {g.material_indices[vert]} "
                    f"but there are {len(self.materials)} materials")
            if g.vertex_count and g.material_indices.min() < 0:
                raise DragonflyValidationError(f"model {self.name!r}: negative material index")
        names = set()
        for take in self.takes:
            if take.name in names:
                raise DragonflyValidationError(f"model {self.name!r}: duplicate take name {take.name!r}")
            names.add(take.name)
            known = set(self.skeleton.names)
            bones = getattr(take, "bones", None)  # a compressed take names its bones without decoding its keys
            for bone in bones() if bones is not None else (track.bone for track in take.tracks):
                if bone not in known:
                    raise DragonflyValidationError(
                        f"model {self.name!r}: take {take.name!r} has a track for unknown bone {bone!r}")

    def take(self, name: str) -> Take:
        for take in self.takes:
            if take.name == name:
                return take
        raise DragonflyValidationError(
            f"unknown take {name!r}; the model has {', '.join(repr(t.name) for t in self.takes) or 'no takes'}")
