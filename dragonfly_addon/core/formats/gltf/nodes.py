"""The glTF node tree: local matrices (``matrix`` or TRS), parents (checked: one parent each, no cycles), world
matrices, and which nodes become bones (every skin's joints, plus the non-joint ancestors that cannot be folded
into the bone below them: animated ones and ones that are not a similarity)."""

from __future__ import annotations

import numpy as np

from ...transforms import compose, decompose, quat_normalize
from .container import Document, integer

_NUMBER_TYPES = frozenset((int, float))  # JSON numbers; not bool (a subclass of int, so types, not isinstance)


def _numbers(doc: Document, node: dict, key: str, where: str, count: int, default):
    """``node[key]`` as a list of ``count`` numbers (``default`` when absent); finiteness is checked by the caller,
    for every node at once."""
    value = node.get(key)
    if value is None:
        return default
    if not isinstance(value, list) or len(value) != count or not _NUMBER_TYPES.issuperset(map(type, value)):
        raise doc.fail(f"{where}/{key}", f"expected {count} numbers")
    return value


def _finite(doc: Document, rows: list, nodes: list[int], key: str, width: int) -> np.ndarray:
    """(len(rows), width) float64 of the nodes' ``key`` lists, naming the first node whose numbers are not finite."""
    array = np.asarray(rows, dtype=np.float64).reshape(len(rows), width)
    bad = np.flatnonzero(~np.isfinite(array).all(axis=1))
    if len(bad):
        raise doc.fail(f"/nodes/{nodes[bad[0]]}/{key}", "is not finite")
    return array


_NEXT, _AFTER = [1, 2, 0], [2, 0, 1]


def _cofactors(basis: np.ndarray) -> np.ndarray:
    """Rows cross(r1, r2), cross(r2, r0), cross(r0, r1) of (..., 3, 3) matrices (the adjugate's transpose), all
    three in a few whole-array operations; each component is ``a_j+1 b_j+2 - a_j+2 b_j+1``, as a cross product
    written out (``np.cross`` costs more in checks than a 3x3 costs)."""
    a, b = basis[..., _NEXT, :], basis[..., _AFTER, :]
    return a[..., _NEXT] * b[..., _AFTER] - a[..., _AFTER] * b[..., _NEXT]


def det3(basis: np.ndarray) -> np.ndarray:
    """Determinants of (..., 3, 3) matrices in closed form (LAPACK's per-call cost, milliseconds when its threads
    are contended, dwarfs the arithmetic of a 3x3)."""
    return (basis[..., 0, :] * _cofactors(basis)[..., 0, :]).sum(axis=-1)


def inverse3(basis: np.ndarray) -> np.ndarray:
    """Inverses of (..., 3, 3) matrices by the adjugate (rows of the inverse's transpose are cross products)."""
    adjugate_t = _cofactors(basis)
    det = (basis[..., 0, :] * adjugate_t[..., 0, :]).sum(axis=-1)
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
        parents = [-1] * count
        self.children: list[list[int]] = [[] for _ in range(count)]
        self.entries: list[dict] = []
        names, used = [], set()
        trs_nodes, trs = [], ([], [], [])
        matrix_nodes, matrices = [], []
        identity = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]
        for i in range(count):
            where = f"/nodes/{i}"
            node = doc.item("nodes", i, where)
            self.entries.append(node)
            if "matrix" in node:  # checked and decomposed below, for every matrix node at once
                matrix_nodes.append(i)
                matrices.append(_numbers(doc, node, "matrix", where, 16, identity))
            else:  # composed below, for every TRS node at once
                trs_nodes.append(i)
                trs[0].append(_numbers(doc, node, "translation", where, 3, (0.0, 0.0, 0.0)))
                trs[1].append(_numbers(doc, node, "rotation", where, 4, (0.0, 0.0, 0.0, 1.0)))
                trs[2].append(_numbers(doc, node, "scale", where, 3, (1.0, 1.0, 1.0)))
            kids = node.get("children", [])
            if not isinstance(kids, list):
                raise doc.fail(f"{where}/children", "expected an array")
            for k, child in enumerate(kids):
                if type(child) is not int or not 0 <= child < count:  # the usual file: no call
                    child = integer(doc, {"c": child}, "c", f"{where}/children/{k}", maximum=count - 1)
                if child == i or parents[child] >= 0:
                    raise doc.fail(f"{where}/children/{k}", f"node {child} already has a parent (or is itself)")
                parents[child] = i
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
        self.parent_list = parents  # parents as ints, for the loops over nodes
        self.parents = np.asarray(parents, dtype=np.int64).reshape(count)
        if matrix_nodes:
            local = _finite(doc, matrices, matrix_nodes, "matrix", 16).reshape(-1, 4, 4).transpose(0, 2, 1)
            bad = np.flatnonzero((np.abs(local[:, 3] - [0, 0, 0, 1]).max(axis=1) > 1e-6) |
                                 (np.abs(det3(local[:, :3, :3])) < 1e-30))
            if len(bad):
                raise doc.fail(f"/nodes/{matrix_nodes[bad[0]]}/matrix", "is not an invertible affine transform")
            t, r, s = decompose(local)
            self.local[matrix_nodes] = local
            self.translations[matrix_nodes], self.rotations[matrix_nodes], self.scales[matrix_nodes] = t, r, s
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
        stack = [i for i in range(count) if parents[i] < 0][::-1]
        while stack:
            i = stack.pop()
            order.append(i)
            stack.extend(reversed(self.children[i]))
        if len(order) != count:
            stuck = sorted(set(range(count)) - set(order))
            raise doc.fail(f"/nodes/{stuck[0]}", "is part of a cycle of children")
        self.order = order
        self.world = world = np.empty((count, 4, 4))
        local = self.local
        for i in order:
            p = parents[i]
            world[i] = local[i] if p < 0 else world[p] @ local[i]

    def ancestors(self, node: int) -> list[int]:
        out = []
        parents = self.parent_list
        p = parents[node]
        while p >= 0:
            out.append(p)
            p = parents[p]
        return out

    def subtree(self, roots) -> list[int]:
        out, stack = [], list(roots)[::-1]
        while stack:
            i = stack.pop()
            out.append(i)
            stack.extend(reversed(self.children[i]))
        return out


def _gram(matrix: np.ndarray) -> tuple[float, float, float]:
    """(f^2, largest deviation of B^T B from f^2 I, det B) of one matrix's 3x3 B, in Python floats (a handful of
    numpy calls on a 3x3 cost more than the arithmetic)."""
    (a, b, c), (d, e, f), (g, h, i) = matrix[:3, :3].tolist()
    g00, g11, g22 = a * a + d * d + g * g, b * b + e * e + h * h, c * c + f * f + i * i
    f2 = (g00 + g11 + g22) / 3.0
    deviation = max(abs(g00 - f2), abs(g11 - f2), abs(g22 - f2), abs(a * b + d * e + g * h),
                    abs(a * c + d * f + g * i), abs(b * c + e * f + h * i))
    return f2, deviation, a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


def is_similarity(matrix: np.ndarray, tolerance: float = 1e-6) -> bool:
    """Whether ``matrix``'s 3x3 is a positive multiple of a rotation (no reflection, shear or uneven scale)."""
    f2, deviation, det = _gram(matrix)
    return f2 > 0 and deviation <= tolerance * f2 and det > 0


def similarity(matrix: np.ndarray, tolerance: float = 1e-6) -> tuple[float, np.ndarray] | None:
    """``(f, q)`` when ``matrix``'s 3x3 is f times the rotation q (f > 0), else None."""
    f2, deviation, det = _gram(matrix)
    if not (f2 > 0 and deviation <= tolerance * f2 and det > 0):
        return None
    return float(np.sqrt(f2)), decompose(matrix)[1]
