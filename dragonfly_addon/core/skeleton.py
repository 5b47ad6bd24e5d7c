"""The skeleton: bones as flat arrays, parents before children (a forest: several roots allowed)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import DragonflyValidationError
from .transforms import IDENTITY_QUAT, check_shape, compose


def reorder_parent_first(parents: np.ndarray | list[int], names: list[str] | None = None) -> np.ndarray:
    """Return a permutation ``order`` such that ``parents`` re-indexed by it lists every parent before its child.

    ``new_bone[i] = old_bone[order[i]]``; remap parents with ``np.argsort(order)[old_parents[order]]``
    (see :meth:`Skeleton.from_unordered`). Raises on cycles and parents out of range.
    """
    parents = np.asarray(parents, dtype=np.int64)
    count = len(parents)
    label = (lambda i: repr(names[i])) if names is not None else (lambda i: f"#{i}")
    for i, p in enumerate(parents):
        if p < -1 or p >= count:
            raise DragonflyValidationError(f"bone {label(i)}: parent index {p} out of range [-1, {count})")
    children: list[list[int]] = [[] for _ in range(count)]
    roots = []
    for i, p in enumerate(parents):
        (roots if p < 0 else children[p]).append(i)
    order: list[int] = []
    stack = list(reversed(roots))
    while stack:  # depth first, so each subtree is contiguous
        bone = stack.pop()
        order.append(bone)
        stack.extend(reversed(children[bone]))
    if len(order) != count:
        stuck = sorted(set(range(count)) - set(order))
        raise DragonflyValidationError(f"bones {', '.join(label(i) for i in stuck)} form a cycle (no root above them)")
    return np.asarray(order, dtype=np.int64)


@dataclass(eq=False)
class Skeleton:
    """Bones: ``names``, ``parents`` (int32, -1 for a root), rest local TRS and ``inverse_bind`` (J,4,4).

    ``rest_translations`` (J,3), ``rest_rotations`` (J,4) (x, y, z, w), ``rest_scales`` (J,3) are each bone's
    rest transform relative to its parent; ``inverse_bind[i]`` takes model space to bone i's space at bind time
    (the thesis's bone *offset*). When ``inverse_bind`` is omitted it is the inverse of the rest to-root pose.
    """

    names: list[str]
    parents: np.ndarray
    rest_translations: np.ndarray | None = None
    rest_rotations: np.ndarray | None = None
    rest_scales: np.ndarray | None = None
    inverse_bind: np.ndarray | None = None
    depth: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.names = [str(n) for n in self.names]
        count = len(self.names)
        parents = np.asarray(self.parents)
        if parents.shape != (count,):
            raise DragonflyValidationError(f"parents: expected ({count},) for {count} bones, got {parents.shape}")
        if parents.size and not np.issubdtype(parents.dtype, np.integer):
            raise DragonflyValidationError(f"parents: expected integers, got {parents.dtype}")
        self.parents = parents.astype(np.int32)
        seen: dict[str, int] = {}
        for i, name in enumerate(self.names):
            if not name:
                raise DragonflyValidationError(f"bone #{i} has an empty name")
            if name in seen:
                raise DragonflyValidationError(f"duplicate bone name {name!r} (bones #{seen[name]} and #{i})")
            seen[name] = i
        for i, p in enumerate(self.parents.tolist()):
            if p < -1 or p >= count:
                raise DragonflyValidationError(f"bone {self.names[i]!r}: parent index {p} out of range [-1, {count})")
            if p == i:
                raise DragonflyValidationError(f"bone {self.names[i]!r} is its own parent (a cycle)")
            if p > i:
                raise DragonflyValidationError(
                    f"bone {self.names[i]!r} (#{i}) is listed before its parent {self.names[p]!r} (#{p}); "
                    "use reorder_parent_first() / Skeleton.from_unordered()"
                )
        self.rest_translations = self._array("rest_translations", self.rest_translations, (3,), np.zeros((count, 3)))
        self.rest_rotations = self._array("rest_rotations", self.rest_rotations, (4,), np.tile(IDENTITY_QUAT, (count, 1)))
        self.rest_scales = self._array("rest_scales", self.rest_scales, (3,), np.ones((count, 3)))
        norms = np.linalg.norm(self.rest_rotations, axis=-1)
        for i in np.flatnonzero(np.abs(norms - 1.0) > 1e-6):
            raise DragonflyValidationError(f"bone {self.names[i]!r}: rest rotation is not a unit quaternion "
                                           f"(norm {norms[i]:.6g})")
        for i in np.flatnonzero(np.any(np.abs(self.rest_scales) < 1e-12, axis=-1)):
            raise DragonflyValidationError(f"bone {self.names[i]!r}: rest scale {self.rest_scales[i].tolist()} "
                                           "is zero on an axis (singular)")
        depth = np.zeros(count, dtype=np.int32)
        for i, p in enumerate(self.parents.tolist()):
            if p >= 0:
                depth[i] = depth[p] + 1
        self.depth = depth
        if self.inverse_bind is None:
            self.inverse_bind = np.linalg.inv(self.rest_to_root())
        else:
            self.inverse_bind = self._array("inverse_bind", self.inverse_bind, (4, 4), None)
            basis = self.inverse_bind[:, :3, :3]
            dets = np.linalg.det(basis) if count else np.zeros(0)
            # Relative test: |det| against the product of the column lengths, so a long chain of scaled bones
            # (tiny but well-conditioned matrices) is not mistaken for a singular one.
            lengths = np.prod(np.linalg.norm(basis, axis=-2), axis=-1) if count else np.zeros(0)
            for i in np.flatnonzero(np.abs(dets) <= 1e-12 * lengths + 1e-300):
                raise DragonflyValidationError(f"bone {self.names[i]!r}: inverse bind matrix is singular "
                                               f"(determinant {dets[i]:.3g})")
            bottom = self.inverse_bind[:, 3, :] if count else np.zeros((0, 4))
            for i in np.flatnonzero(np.any(np.abs(bottom - [0, 0, 0, 1]) > 1e-9, axis=-1)):
                raise DragonflyValidationError(f"bone {self.names[i]!r}: inverse bind matrix is not affine "
                                               f"(last row {bottom[i].tolist()})")

    def _array(self, label: str, value, tail: tuple[int, ...], default) -> np.ndarray:
        count = len(self.names)
        if value is None:
            return default
        array = check_shape(label, value, tail)
        if array.shape != (count,) + tail:
            raise DragonflyValidationError(f"{label}: expected {(count,) + tail} for {count} bones, got {array.shape}")
        bad = ~np.isfinite(array.reshape(count, -1)).all(axis=-1)
        for i in np.flatnonzero(bad):
            raise DragonflyValidationError(f"bone {self.names[i]!r}: {label} is not finite")
        return array.copy()

    @classmethod
    def from_unordered(cls, names: list[str], parents, **arrays) -> tuple[Skeleton, np.ndarray]:
        """Build a skeleton from bones in any order; returns it and the permutation ``order`` applied."""
        order = reorder_parent_first(parents, list(names))
        parents = np.asarray(parents, dtype=np.int64)
        new_index = np.empty(len(order), dtype=np.int64)
        new_index[order] = np.arange(len(order))
        old_parents = parents[order]
        new_parents = np.where(old_parents < 0, -1, new_index[np.maximum(old_parents, 0)])
        reordered = {k: (None if v is None else np.asarray(v)[order]) for k, v in arrays.items()}
        return cls([names[i] for i in order], new_parents, **reordered), order

    @property
    def bone_count(self) -> int:
        return len(self.names)

    def __len__(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        """Index of the bone called ``name``; raises naming it if unknown."""
        try:
            return self.names.index(name)
        except ValueError:
            raise DragonflyValidationError(f"unknown bone {name!r}") from None

    def rest_local(self) -> np.ndarray:
        """Rest local matrices (J, 4, 4)."""
        return compose(self.rest_translations, self.rest_rotations, self.rest_scales)

    def children(self, bone: int) -> np.ndarray:
        return np.flatnonzero(self.parents == bone)

    def levels(self) -> list[np.ndarray]:
        """Bone indices grouped by depth (roots first): one vectorised step per level in to-root passes."""
        cached = getattr(self, "_levels", None)
        if cached is None:
            cached = [np.flatnonzero(self.depth == d) for d in range(int(self.depth.max(initial=-1)) + 1)]
            self._levels = cached
        return cached

    def jump_plan(self) -> list[np.ndarray]:
        """Ancestor indices per pointer-jumping step of a to-root pass (``J`` means none: an identity pad)."""
        cached = getattr(self, "_jump_plan", None)
        if cached is None:
            j = self.bone_count
            ancestor = np.append(np.where(self.parents < 0, j, self.parents).astype(np.intp), j)
            cached = []
            while np.any(ancestor[:j] < j):
                cached.append(ancestor[:j].copy())
                ancestor = ancestor[ancestor]
            self._jump_plan = cached
        return cached

    def level_plan(self) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int, np.ndarray]]]:
        """Bones in level order (``order``; ``inverse`` undoes it) and per non-root level ``(first, end, parents)``
        in that order, so each level's bones are one contiguous run of a bone-major array."""
        cached = getattr(self, "_level_plan", None)
        if cached is None:
            levels = self.levels()
            order = np.concatenate(levels).astype(np.intp) if levels else np.zeros(0, dtype=np.intp)
            inverse = np.empty_like(order)
            inverse[order] = np.arange(len(order))
            steps = []
            first = len(levels[0]) if levels else 0
            for level in levels[1:]:
                steps.append((first, first + len(level), inverse[self.parents[level]]))
                first += len(level)
            cached = order, inverse, steps
            self._level_plan = cached
        return cached

    def inverse_bind32(self) -> np.ndarray:
        """``inverse_bind`` as contiguous float32 (J, 4, 4), for the float32 crowd path (cached)."""
        cached = getattr(self, "_inverse_bind32", None)
        if cached is None:
            cached = np.ascontiguousarray(self.inverse_bind, dtype=np.float32)
            self._inverse_bind32 = cached
        return cached

    def rest_to_root(self) -> np.ndarray:
        """Model-space matrices of the rest pose (J, 4, 4): one pointer-jumping pass over the rest local matrices
        (the same arithmetic as :func:`.pose.to_root` for one pose)."""
        j = self.bone_count
        buffer = np.empty((j + 1, 4, 4))
        buffer[:j] = self.rest_local()
        buffer[j] = np.eye(4)
        for ancestor in self.jump_plan():
            buffer[:j] = np.matmul(buffer[ancestor], buffer[:j])
        return buffer[:j].copy()

    def height(self) -> float:
        """Extent of the rest skeleton (bounding-box diagonal of bone heads), for relative tolerances."""
        heads = self.rest_to_root()[:, :3, 3]
        if len(heads) == 0:
            return 0.0
        return float(np.linalg.norm(heads.max(axis=0) - heads.min(axis=0)))
