"""The glTF node tree: local matrices (``matrix`` or TRS), parents (checked: one parent each, no cycles), world
matrices, and which nodes become bones (every skin's joints, plus the non-joint ancestors that cannot be folded
into the bone below them: animated ones and ones that are not a similarity)."""

from __future__ import annotations

import numpy as np

from ...transforms import compose, decompose, quat_normalize
from .container import Document, integer


def _numbers(doc: Document, node: dict, key: str, where: str, count: int, default):
    """``node[key]`` as a list of ``count`` numbers (``default`` when absent); finiteness is checked by the caller,
    for every node at once."""
    value = node.get(key)
    if value is None:
        return default
    if not isinstance(value, list) or len(value) != count or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        raise doc.fail(f"{where}/{key}", f"expected {count} numbers")
    return value


def _finite(doc: Document, rows: list, nodes: list[int], key: str, width: int) -> np.ndarray:
    """(len(rows), width) float64 of the nodes' ``key`` lists, naming the first node whose numbers are not finite."""
    array = np.asarray(rows, dtype=np.float64).reshape(len(rows), width)
    bad = np.flatnonzero(~np.isfinite(array).all(axis=1))
    if len(bad):
        raise doc.fail(f"/nodes/{nodes[bad[0]]}/{key}", "is not finite")
    return array


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross products of (..., 3) vectors, written out (``np.cross`` costs more in checks than a 3x3 costs)."""
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=-1)


def det3(basis: np.ndarray) -> np.ndarray:
    """Determinants of (..., 3, 3) matrices in closed form (LAPACK's per-call cost, milliseconds when its threads
    are contended, dwarfs the arithmetic of a 3x3)."""
    return (basis[..., 0, :] * _cross(basis[..., 1, :], basis[..., 2, :])).sum(axis=-1)


def inverse3(basis: np.ndarray) -> np.ndarray:
    """Inverses of (..., 3, 3) matrices by the adjugate (rows of the inverse's transpose are cross products)."""
    r0, r1, r2 = basis[..., 0, :], basis[..., 1, :], basis[..., 2, :]
    c12 = _cross(r1, r2)
    adjugate_t = np.stack([c12, _cross(r2, r0), _cross(r0, r1)], axis=-2)
    det = (r0 * c12).sum(axis=-1)
    return np.swapaxes(adjugate_t, -1, -2) / det[..., None, None]


def inverse_affine(matrix: np.ndarray) -> np.ndarray:
    """Inverses of affine (..., 4, 4) matrices (last row 0 0 0 1) in closed form."""
    basis = inverse3(matrix[..., :3, :3])
    out = np.zeros(np.shape(matrix))
    out[..., :3, :3] = basis
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", basis, matrix[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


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
        trs_nodes, trs = [], ([], [], [])
        identity = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]
        for i in range(count):
            where = f"/nodes/{i}"
            node = doc.item("nodes", i, where)
            self.entries.append(node)
            if "matrix" in node:
                matrix = _finite(doc, [_numbers(doc, node, "matrix", where, 16, identity)], [i], "matrix", 16)
                matrix = matrix.reshape(4, 4).T
                if np.abs(matrix[3] - [0, 0, 0, 1]).max() > 1e-6 or abs(det3(matrix[:3, :3])) < 1e-30:
                    raise doc.fail(f"{where}/matrix", "is not an invertible affine transform")
                t, r, s = decompose(matrix)
                self.local[i] = matrix
                self.translations[i], self.rotations[i], self.scales[i] = t, r, s
            else:  # composed below, for every TRS node at once
                trs_nodes.append(i)
                trs[0].append(_numbers(doc, node, "translation", where, 3, (0.0, 0.0, 0.0)))
                trs[1].append(_numbers(doc, node, "rotation", where, 4, (0.0, 0.0, 0.0, 1.0)))
                trs[2].append(_numbers(doc, node, "scale", where, 3, (1.0, 1.0, 1.0)))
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
        if trs_nodes:
            t, r, s = (_finite(doc, rows, trs_nodes, key, width) for rows, key, width in
                       zip(trs, ("translation", "rotation", "scale"), (3, 4, 3)))
            norms = np.sqrt(np.add.reduce(r * r, axis=-1))
            zero = np.flatnonzero(norms < 1e-12)
            if len(zero):
                raise doc.fail(f"/nodes/{trs_nodes[zero[0]]}/rotation", "is a zero quaternion")
            off = np.abs(norms - 1.0) > 1e-15
            if off.any():
                r[off] = quat_normalize(r[off])
            self.local[trs_nodes] = compose(t, r, s)
            self.translations[trs_nodes], self.rotations[trs_nodes], self.scales[trs_nodes] = t, r, s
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
    return f2 > 0 and float(np.abs(gram - f2 * np.eye(3)).max()) <= tolerance * f2 and det3(basis) > 0


def similarity(matrix: np.ndarray, tolerance: float = 1e-6) -> tuple[float, np.ndarray] | None:
    """``(f, q)`` when ``matrix``'s 3x3 is f times the rotation q (f > 0), else None."""
    if not is_similarity(matrix, tolerance):
        return None
    basis = matrix[:3, :3]
    f = float(np.sqrt(np.trace(basis.T @ basis) / 3.0))
    return f, decompose(matrix)[1]
