"""The glTF node tree: local matrices (``matrix`` or TRS), parents (checked: one parent each, no cycles), world
matrices, and which nodes become bones (every skin's joints, plus the non-joint ancestors that cannot be folded
into the bone below them: animated ones and ones that are not a similarity)."""

from __future__ import annotations

import numpy as np

from ...transforms import compose, decompose, quat_normalize
from .container import Document, integer


def _numbers(doc: Document, node: dict, key: str, where: str, count: int, default):
    value = node.get(key)
    if value is None:
        return np.asarray(default, dtype=np.float64)
    array = np.asarray(value, dtype=object) if isinstance(value, list) else None
    if array is None or array.shape != (count,) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        raise doc.fail(f"{where}/{key}", f"expected {count} numbers")
    array = np.asarray(value, dtype=np.float64)
    if not np.isfinite(array).all():
        raise doc.fail(f"{where}/{key}", "is not finite")
    return array


class NodeTree:
    """Every node of the file: ``names`` (unique, Blender-like ``.001`` suffixes), ``parents`` (-1 for roots),
    ``local`` (N, 4, 4), ``trs`` (translation, rotation, scale per node), ``world`` (N, 4, 4), ``order``
    (parents first)."""

    def __init__(self, doc: Document):
        nodes = doc.array("nodes")
        count = len(nodes)
        self.count = count
        self.local = np.tile(np.eye(4), (count, 1, 1))
        self.translations = np.zeros((count, 3))
        self.rotations = np.tile([0.0, 0.0, 0.0, 1.0], (count, 1))
        self.scales = np.ones((count, 3))
        self.parents = np.full(count, -1, dtype=np.int64)
        self.children: list[list[int]] = [[] for _ in range(count)]
        self.entries: list[dict] = []
        names, used = [], set()
        for i in range(count):
            where = f"/nodes/{i}"
            node = doc.item("nodes", i, where)
            self.entries.append(node)
            if "matrix" in node:
                matrix = _numbers(doc, node, "matrix", where, 16, np.eye(4).ravel()).reshape(4, 4).T
                if np.abs(matrix[3] - [0, 0, 0, 1]).max() > 1e-6 or abs(np.linalg.det(matrix[:3, :3])) < 1e-30:
                    raise doc.fail(f"{where}/matrix", "is not an invertible affine transform")
                t, r, s = decompose(matrix)
                self.local[i] = matrix
            else:
                t = _numbers(doc, node, "translation", where, 3, (0.0, 0.0, 0.0))
                r = _numbers(doc, node, "rotation", where, 4, (0.0, 0.0, 0.0, 1.0))
                s = _numbers(doc, node, "scale", where, 3, (1.0, 1.0, 1.0))
                if np.linalg.norm(r) < 1e-12:
                    raise doc.fail(f"{where}/rotation", "is a zero quaternion")
                if np.abs(np.linalg.norm(r) - 1.0) > 1e-15:
                    r = quat_normalize(r)
                self.local[i] = compose(t, r, s)
            self.translations[i], self.rotations[i], self.scales[i] = t, r, s
            kids = node.get("children", [])
            if not isinstance(kids, list):
                raise doc.fail(f"{where}/children", "expected an array")
            for k, child in enumerate(kids):
                child = integer(doc, {"c": child}, "c", f"{where}/children/{k}", maximum=count - 1)
                if child == i or self.parents[child] >= 0:
                    raise doc.fail(f"{where}/children/{k}", f"node {child} already has a parent (or is itself)")
                self.parents[child] = i
                self.children[i].append(child)
            name = node.get("name")
            name = name if isinstance(name, str) and name else f"node_{i}"
            unique, n = name, 0
            while unique in used:
                n += 1
                unique = f"{name}.{n:03d}"
            used.add(unique)
            names.append(unique)
        self.names = names
        order: list[int] = []
        stack = [i for i in range(count) if self.parents[i] < 0][::-1]
        while stack:
            i = stack.pop()
            order.append(i)
            stack.extend(reversed(self.children[i]))
        if len(order) != count:
            stuck = sorted(set(range(count)) - set(order))
            raise doc.fail(f"/nodes/{stuck[0]}", "is part of a cycle of children")
        self.order = order
        self.world = np.empty((count, 4, 4))
        for i in order:
            p = self.parents[i]
            self.world[i] = self.local[i] if p < 0 else self.world[p] @ self.local[i]

    def ancestors(self, node: int) -> list[int]:
        out = []
        p = self.parents[node]
        while p >= 0:
            out.append(int(p))
            p = self.parents[p]
        return out

    def subtree(self, roots) -> list[int]:
        out, stack = [], list(roots)[::-1]
        while stack:
            i = stack.pop()
            out.append(i)
            stack.extend(reversed(self.children[i]))
        return out


def is_similarity(matrix: np.ndarray, tolerance: float = 1e-6) -> bool:
    """Whether ``matrix``'s 3x3 is a positive multiple of a rotation (no reflection, shear or uneven scale)."""
    basis = matrix[:3, :3]
    gram = basis.T @ basis
    f2 = float(gram[0, 0] + gram[1, 1] + gram[2, 2]) / 3.0
    return f2 > 0 and float(np.abs(gram - f2 * np.eye(3)).max()) <= tolerance * f2 and np.linalg.det(basis) > 0


def similarity(matrix: np.ndarray, tolerance: float = 1e-6) -> tuple[float, np.ndarray] | None:
    """``(f, q)`` when ``matrix``'s 3x3 is f times the rotation q (f > 0), else None."""
    if not is_similarity(matrix, tolerance):
        return None
    basis = matrix[:3, :3]
    f = float(np.sqrt(np.trace(basis.T @ basis) / 3.0))
    return f, decompose(matrix)[1]
