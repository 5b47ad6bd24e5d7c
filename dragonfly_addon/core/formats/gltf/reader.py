"""glTF 2.0 -> :class:`AnimatedModel`: skins, meshes, materials and animations of the default scene.

- Skeleton: the joints of every skin, merged on one skeleton, parents first. A non-joint ancestor of a joint is
  folded into the bone below it (its transform composed into that bone's rest and keys) when it is a static
  similarity (rotation, translation, uniform scale); an animated one, or one with non-uniform scale, becomes a
  bone of its own with no weights. Inverse bind matrices come from the skins (identity when absent); a joint in
  two skins whose inverse binds differ by one matrix for the whole skin has that skin's vertices moved by it.
- Geometry: every mesh of the scene in one :class:`Geometry` (positions in scene space, glTF's Y-up metres).
  Skinned meshes keep their vertices (the node's own transform is ignored, as the spec says); an unskinned mesh
  below a bone is rigidly skinned to it, one elsewhere is placed by its world transform and left unweighted.
  Primitives sharing one set of attribute accessors share their vertices.
- Takes: one per animation; translation / rotation / scale channels keep STEP, LINEAR (slerp) and CUBICSPLINE.
  Channels the core cannot hold (morph-target ``weights``, nodes outside the skeleton) are listed in the report
  and in the take's ``metadata["skipped"]``, and warned about.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass, field

import numpy as np

from ...animation import CHANNEL_WIDTH, Channel, Interpolation, LoopMode, Take, Track, validate_channels
from ...errors import DragonflyError, DragonflyFormatError
from ...model import AnimatedModel, Geometry, Material
from ...skeleton import Skeleton
from ...transforms import quat_multiply
from .accessors import read_accessor, read_accessors
from .container import Document, integer
from .nodes import NodeTree, det3, inverse3, inverse_affine, is_similarity, similarity

INTERPOLATIONS = {"STEP": Interpolation.STEP, "LINEAR": Interpolation.LINEAR, "CUBICSPLINE": Interpolation.CUBICSPLINE}
PATHS = ("translation", "rotation", "scale", "weights")
#: the writer's per-vertex material attribute, used only when triangles alone do not give the vertex materials
MATERIAL_ATTRIBUTE = "_DRAGONFLY_MATERIAL"
FLOAT = (5126,)
_EYE4 = np.eye(4)
QUANTIZED = (5120, 5121, 5122, 5123, 5126)


class GltfWarning(UserWarning):
    """Something of the file the core model cannot hold (morph weights, lines, non-skeleton animation)."""


@dataclass
class GltfReport:
    """What reading left out: one line per skipped item, each naming its JSON path."""

    warnings: list[str] = field(default_factory=list)


def _extras(entry: dict) -> dict:
    extras = entry.get("extras")
    value = extras.get("dragonfly") if isinstance(extras, dict) else None
    return value if isinstance(value, dict) else {}


class _Bones:
    """Which nodes are bones, their folded rests and how keys of each bone are mapped (the folded transform)."""

    def __init__(self, doc: Document, tree: NodeTree, animated: set[int]):
        skins = doc.array("skins")
        joints_of: list[list[int]] = []
        for s in range(len(skins)):
            skin = doc.item("skins", s, f"/skins/{s}")
            joints = skin.get("joints")
            if not isinstance(joints, list) or not joints:
                raise doc.fail(f"/skins/{s}/joints", "expected a non-empty array of node indices")
            checked = joints if all(type(j) is int and 0 <= j < tree.count for j in joints) else \
                [integer(doc, {"j": j}, "j", f"/skins/{s}/joints/{k}", maximum=tree.count - 1)
                 for k, j in enumerate(joints)]
            if len(set(checked)) != len(checked):
                raise doc.fail(f"/skins/{s}/joints", "lists a node twice")
            joints_of.append(checked)
        self.joints_of = joints_of
        # the writer's static joint for unweighted vertices (node extras {"dragonfly": "rest"}) is no bone
        self.rest_nodes = {j for joints in joints_of for j in joints
                           if isinstance(tree.entries[j].get("extras"), dict)
                           and tree.entries[j]["extras"].get("dragonfly") == "rest" and not tree.children[j]}
        joint_set = {j for joints in joints_of for j in joints} - self.rest_nodes
        bones = set(joint_set)
        above = {a for j in joint_set for a in tree.ancestors(j)} - joint_set
        bones |= {a for a in above if a in animated or not is_similarity(tree.local[a])}
        self.nodes = [i for i in tree.order if i in bones]  # parents first
        self.index = {node: b for b, node in enumerate(self.nodes)}
        count = len(self.nodes)
        parents = np.full(count, -1, dtype=np.int32)
        self.fold = [None] * count  # (f, q, t) of the folded transform above the bone, or None (identity)
        t_rest, r_rest, s_rest = (tree.translations[self.nodes].copy(), tree.rotations[self.nodes].copy(),
                                  tree.scales[self.nodes].copy())
        for b, node in enumerate(self.nodes):
            folded = None  # the identity until a non-bone ancestor is folded in
            p = tree.parent_list[node]
            while p >= 0 and p not in self.index:
                folded = tree.local[p] if folded is None else tree.local[p] @ folded
                p = tree.parent_list[p]
            parents[b] = self.index[p] if p >= 0 else -1
            if folded is not None and np.abs(folded - _EYE4).max() > 0:
                f, q = similarity(folded)
                self.fold[b] = (f, q, folded[:3, 3].copy(), folded[:3, :3].copy())
                t_rest[b], r_rest[b], s_rest[b] = self.map_keys(b, "translation", t_rest[b:b + 1])[0], \
                    self.map_keys(b, "rotation", r_rest[b:b + 1])[0], s_rest[b] * f
        inverse_bind = inverse_affine(tree.world[self.nodes]) if count else np.zeros((0, 4, 4))
        self.skin_ibm: list[np.ndarray] = []
        assigned = np.zeros(count, dtype=bool)
        self.skin_fix: list[np.ndarray | None] = []
        for s, joints in enumerate(joints_of):
            skin = doc.array("skins")[s]
            if skin.get("inverseBindMatrices") is not None:
                ibm = read_accessor(doc, skin["inverseBindMatrices"], f"/skins/{s}/inverseBindMatrices",
                                    kinds=("MAT4",), components=FLOAT)
                if len(ibm) < len(joints):
                    raise doc.fail(f"/skins/{s}/inverseBindMatrices", f"{len(ibm)} matrices for {len(joints)} "
                                   "joints")
                ibm = ibm[:len(joints)].reshape(-1, 4, 4).transpose(0, 2, 1).copy()
            else:
                ibm = np.tile(np.eye(4), (len(joints), 1, 1))
            if np.abs(ibm[:, 3] - [0, 0, 0, 1]).max() > 1e-6 or (np.abs(det3(ibm[:, :3, :3])) < 1e-30).any():
                raise doc.fail(f"/skins/{s}/inverseBindMatrices", "holds a matrix that is not invertible affine")
            ibm[:, 3] = (0.0, 0.0, 0.0, 1.0)
            keep = [k for k, j in enumerate(joints) if j not in self.rest_nodes]
            ibm = ibm[keep]
            joints = [joints[k] for k in keep]
            rows = [self.index[j] for j in joints]
            if not rows:
                self.skin_ibm.append(ibm)
                self.skin_fix.append(None)
                continue
            # bound in the nodes' rest pose (world @ inverse bind the same matrix D for every joint, usually the
            # mesh node's world): move the vertices by D into scene space, so the rest mesh is the bind mesh
            bind = tree.world[joints] @ ibm
            fix = None
            if np.abs(bind - bind[0]).max() <= 1e-5 * max(1.0, np.abs(bind[0]).max()) and \
                    np.abs(bind[0] - np.eye(4)).max() > 1e-5:
                fix = bind[0]
                ibm = ibm @ inverse_affine(fix)
            taken = assigned[rows]
            if taken.any():
                # a joint already bound by an earlier skin: this skin's vertices move by one matrix, or we refuse
                deltas = inverse_affine(inverse_bind[rows][taken]) @ ibm[taken]
                if np.abs(deltas - deltas[0]).max() > 1e-5 * max(1.0, np.abs(deltas[0]).max()):
                    raise doc.fail(f"/skins/{s}/inverseBindMatrices", "binds a joint shared with an earlier skin "
                                   "differently, and not by one matrix for the whole skin")
                if np.abs(deltas[0] - np.eye(4)).max() > 1e-5:  # this skin's joints bind as the first skin's
                    ibm = ibm @ inverse_affine(deltas[0])
                    fix = deltas[0] if fix is None else deltas[0] @ fix
            new = ~taken
            inverse_bind[np.asarray(rows)[new]] = ibm[new]
            assigned[rows] = True
            self.skin_ibm.append(ibm)
            self.skin_fix.append(fix)
        self.inverse_bind = inverse_bind
        self.rest = (t_rest, r_rest, s_rest)
        self.parents = parents

    def map_keys(self, bone: int, path: str, values: np.ndarray, tangent: bool = False) -> np.ndarray:
        """Keys (or tangents) of a bone's node channel as keys of the bone (the folded transform applied)."""
        fold = self.fold[bone]
        if fold is None:
            return values
        f, q, t, basis = fold
        if path == "translation":
            return values @ basis.T + (0.0 if tangent else t)
        if path == "rotation":
            return quat_multiply(np.broadcast_to(q, values.shape), values)
        return values * f


def _triangles(doc, mode: int, indices: np.ndarray, where: str) -> np.ndarray:
    if mode == 4:
        if len(indices) % 3:
            raise doc.fail(where, f"{len(indices)} indices do not make whole triangles")
        return indices.reshape(-1, 3)
    if len(indices) < 3:
        return np.zeros((0, 3), dtype=np.int64)
    k = np.arange(len(indices) - 2)
    if mode == 5:  # strip: every other triangle flipped to keep the winding
        even = (k % 2) == 0
        return np.stack([indices[k], np.where(even, indices[k + 1], indices[k + 2]),
                         np.where(even, indices[k + 2], indices[k + 1])], axis=1)
    return np.stack([np.full(len(k), indices[0]), indices[k + 1], indices[k + 2]], axis=1)  # fan


def _smooth_normals(positions: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    a, b, c = (positions[triangles[:, i]] for i in range(3))
    face = np.cross(b - a, c - a)
    normals = np.zeros_like(positions)
    for i in range(3):
        np.add.at(normals, triangles[:, i], face)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.where(length > 0, normals / np.where(length > 0, length, 1.0), [0.0, 0.0, 1.0])


@dataclass
class _Block:
    positions: np.ndarray
    triangles: np.ndarray
    materials: np.ndarray
    normals: np.ndarray | None
    uvs: list
    joints: np.ndarray
    weights: np.ndarray


def _attribute(doc, attributes: dict, name: str, where: str, **kinds):
    if name not in attributes:
        return None
    return read_accessor(doc, attributes[name], f"{where}/attributes/{name}", cache=False, **kinds)


def _read_block(doc, mesh_index: int, group: list[int], primitives: list, materials_of, report) -> _Block | None:
    first = primitives[group[0]]
    where = f"/meshes/{mesh_index}/primitives/{group[0]}"
    attributes = first.get("attributes")
    if not isinstance(attributes, dict) or "POSITION" not in attributes:
        raise doc.fail(f"{where}/attributes", "needs POSITION")
    positions = _attribute(doc, attributes, "POSITION", where, kinds=("VEC3",), components=QUANTIZED)
    v = len(positions)
    normals = _attribute(doc, attributes, "NORMAL", where, kinds=("VEC3",), components=(5120, 5122, 5126))
    uvs = [_attribute(doc, attributes, f"TEXCOORD_{k}", where, kinds=("VEC2",), components=QUANTIZED)
           for k in (0, 1)]
    joint_sets, weight_sets = [], []
    k = 0
    while f"JOINTS_{k}" in attributes and f"WEIGHTS_{k}" in attributes:
        joint_sets.append(_attribute(doc, attributes, f"JOINTS_{k}", where, kinds=("VEC4",),
                                     components=(5121, 5123), raw=True))  # the file's bytes; mapped in one pass
        weight_sets.append(_attribute(doc, attributes, f"WEIGHTS_{k}", where, kinds=("VEC4",),
                                      components=(5121, 5123, 5126)))
        k += 1
    for label, array in [("NORMAL", normals), ("TEXCOORD_0", uvs[0]), ("TEXCOORD_1", uvs[1])] + \
            [(f"JOINTS_{i}", a) for i, a in enumerate(joint_sets)] + [(f"WEIGHTS_{i}", a) for i, a in
                                                                     enumerate(weight_sets)]:
        if array is not None and len(array) != v:
            raise doc.fail(f"{where}/attributes/{label}", f"{len(array)} elements for {v} positions")
    if len(joint_sets) == 1:  # the usual file: no concatenation copies
        joints, weights = joint_sets[0], weight_sets[0]
    else:
        joints = np.concatenate(joint_sets, axis=1) if joint_sets else np.zeros((v, 0), dtype=np.int64)
        weights = np.concatenate(weight_sets, axis=1) if weight_sets else np.zeros((v, 0))
    if weights.size and weights.min() < 0:
        raise doc.fail(f"{where}/attributes/WEIGHTS_{int(np.argmax((weights < 0).any(0))) // 4}", "negative weight")
    triangle_lists, material_lists = [], []
    vertex_material = np.zeros(v, dtype=np.int32)
    for p in group:
        primitive = primitives[p]
        pwhere = f"/meshes/{mesh_index}/primitives/{p}"
        mode = integer(doc, primitive, "mode", pwhere, default=4, maximum=6)
        if mode < 4:
            report.warnings.append(f"{pwhere}: mode {mode} (points or lines) skipped; only triangles are kept")
            continue
        if primitive.get("indices") is not None:
            indices = read_accessor(doc, primitive["indices"], f"{pwhere}/indices", kinds=("SCALAR",),
                                    components=(5121, 5123, 5125), raw=True, cache=False)[:, 0]
            if len(indices) and (indices.max() >= v):
                raise doc.fail(f"{pwhere}/indices", f"index {int(indices.max())} out of range [0, {v})")
            indices = indices.astype(np.int64)  # from the file's bytes, one pass
        else:
            indices = np.arange(v, dtype=np.int64)
        triangles = _triangles(doc, mode, indices, f"{pwhere}/indices")
        material = materials_of(primitive, pwhere)
        if material or len(group) > 1:  # zeros already say material 0 for a lone primitive
            vertex_material[triangles.ravel()] = material
        triangle_lists.append(triangles)
        material_lists.append(material)
    if not triangle_lists:
        return None
    explicit = attributes.get(MATERIAL_ATTRIBUTE)
    if explicit is not None:
        values = read_accessor(doc, explicit, f"{where}/attributes/{MATERIAL_ATTRIBUTE}", kinds=("SCALAR",),
                               components=(5121, 5123, 5125, 5126))[:, 0]
        if len(values) != v:
            raise doc.fail(f"{where}/attributes/{MATERIAL_ATTRIBUTE}", f"{len(values)} elements for {v} positions")
        vertex_material = values.astype(np.int32)
    triangles = triangle_lists[0] if len(triangle_lists) == 1 else np.concatenate(triangle_lists)
    return _Block(positions, triangles, vertex_material, normals, uvs, joints, weights)


class _Reader:
    def __init__(self, doc: Document, name: str):
        self.doc = doc
        self.name = name
        self.report = GltfReport()

    def read(self) -> AnimatedModel:
        doc = self.doc
        tree = NodeTree(doc)
        self.tree = tree
        animations = [doc.item("animations", a, f"/animations/{a}") for a in range(len(doc.array("animations")))]
        animated = set()
        for a, animation in enumerate(animations):
            channels = animation.get("channels")
            if not isinstance(channels, list):
                raise doc.fail(f"/animations/{a}/channels", "expected an array")
            for c, channel in enumerate(channels):
                target = channel.get("target") if isinstance(channel, dict) else None
                if not isinstance(target, dict):
                    raise doc.fail(f"/animations/{a}/channels/{c}/target", "expected an object")
                node = target.get("node")
                if node is not None and target.get("path") in PATHS[:3]:
                    animated.add(node if type(node) is int and 0 <= node < tree.count else
                                 integer(doc, target, "node", f"/animations/{a}/channels/{c}/target",
                                         maximum=tree.count - 1))
        bones = _Bones(doc, tree, animated)
        self.bones = bones
        t, r, s = bones.rest
        skeleton = Skeleton([tree.names[n] for n in bones.nodes], bones.parents, t, r, s, bones.inverse_bind)
        materials = self._materials()
        geometry = self._geometry(materials)
        takes = [self._take(a, animation, skeleton) for a, animation in enumerate(animations)]
        seen = set()
        for take in takes:
            base, n = take.name, 0
            while take.name in seen:
                n += 1
                take.name = f"{base}.{n:03d}"
            seen.add(take.name)
        return AnimatedModel(skeleton, geometry, materials, takes, name=self.name)

    # materials ---------------------------------------------------------------------------------------------------
    def _materials(self) -> list[Material]:
        doc = self.doc
        out = []
        for m in range(len(doc.array("materials"))):
            where = f"/materials/{m}"
            entry = doc.item("materials", m, where)
            pbr = entry.get("pbrMetallicRoughness", {})
            pbr = pbr if isinstance(pbr, dict) else {}
            factor = pbr.get("baseColorFactor", [1.0, 1.0, 1.0, 1.0])
            if not (isinstance(factor, list) and len(factor) == 4 and all(
                    isinstance(x, (int, float)) and not isinstance(x, bool) for x in factor)):
                raise doc.fail(f"{where}/pbrMetallicRoughness/baseColorFactor", "expected 4 numbers")
            texture, image = "", None
            info = pbr.get("baseColorTexture")
            if isinstance(info, dict):
                texture, image = self._image(info, f"{where}/pbrMetallicRoughness/baseColorTexture")
            extra = _extras(entry)
            if image is None and extra.get("empty_image") is True:
                image = b""
            if isinstance(extra.get("texture"), str):
                texture = extra["texture"]
            name = entry.get("name") if isinstance(entry.get("name"), str) and entry.get("name") else f"material_{m}"
            try:
                out.append(Material(name=name, diffuse=tuple(factor), texture=texture, image=image,
                                    ambient=extra.get("ambient", (0.0, 0.0, 0.0)),
                                    specular=extra.get("specular", (0.0, 0.0, 0.0)),
                                    specular_power=extra.get("specular_power", 0.0)))
            except (DragonflyError, TypeError, ValueError) as error:
                raise doc.fail(where, str(error)) from None
        self.default_material = None
        return out

    def _image(self, info: dict, where: str) -> tuple[str, bytes | None]:
        doc = self.doc
        t = integer(doc, info, "index", where)
        texture = doc.item("textures", t, f"{where}/index")
        source = texture.get("source")
        if source is None:
            return "", None
        i = integer(doc, texture, "source", f"/textures/{t}")
        image = doc.item("images", i, f"/textures/{t}/source")
        iwhere = f"/images/{i}"
        name = image.get("name") if isinstance(image.get("name"), str) else ""
        uri = image.get("uri")
        extension = {"image/png": ".png", "image/jpeg": ".jpg"}.get(image.get("mimeType"), "")
        if isinstance(uri, str) and not uri.startswith("data:"):
            return uri, None  # an external image: its name, as the .x and .dfly formats keep it
        if isinstance(uri, str):
            data = doc.load_uri(uri, f"{iwhere}/uri")
            extension = extension or {"image/png": ".png", "image/jpeg": ".jpg"}.get(uri[5:].split(";")[0], "")
        elif image.get("bufferView") is not None:
            from .accessors import _view_bytes
            data = bytes(_view_bytes(doc, image["bufferView"], f"{iwhere}/bufferView")[0])
        else:
            raise doc.fail(iwhere, "needs a uri or a bufferView")
        return (name if name else f"image_{i}") + ("" if name.lower().endswith(extension) else extension), data

    def _material_of(self, materials: list[Material]):
        def material_of(primitive: dict, where: str) -> int:
            if primitive.get("material") is None:
                if self.default_material is None:
                    self.default_material = len(materials)
                    materials.append(Material(name="default"))
                return self.default_material
            return integer(self.doc, primitive, "material", where, maximum=len(self.doc.array("materials")) - 1)
        return material_of

    # geometry ----------------------------------------------------------------------------------------------------
    def _scene_nodes(self) -> list[int]:
        doc, tree = self.doc, self.tree
        scenes = doc.array("scenes")
        if not scenes:
            return tree.order
        index = integer(doc, doc.json, "scene", "", default=0, maximum=len(scenes) - 1)
        scene = doc.item("scenes", index, "/scene")
        roots = scene.get("nodes", [])
        if not isinstance(roots, list):
            raise doc.fail(f"/scenes/{index}/nodes", "expected an array")
        roots = [integer(doc, {"n": n}, "n", f"/scenes/{index}/nodes/{k}", maximum=tree.count - 1)
                 for k, n in enumerate(roots)]
        return tree.subtree(roots)

    def _geometry(self, materials: list[Material]) -> Geometry | None:
        doc, tree, bones = self.doc, self.tree, self.bones
        material_of = self._material_of(materials)
        blocks: list[_Block] = []
        meshes = doc.array("meshes")
        for node in self._scene_nodes():
            entry = tree.entries[node]
            if entry.get("mesh") is None:
                continue
            m = integer(doc, entry, "mesh", f"/nodes/{node}", maximum=len(meshes) - 1)
            mesh = doc.item("meshes", m, f"/nodes/{node}/mesh")
            primitives = mesh.get("primitives")
            if not isinstance(primitives, list) or not primitives:
                raise doc.fail(f"/meshes/{m}/primitives", "expected a non-empty array")
            groups: dict[str, list[int]] = {}
            for p, primitive in enumerate(primitives):
                if not isinstance(primitive, dict):
                    raise doc.fail(f"/meshes/{m}/primitives/{p}", "expected an object")
                if primitive.get("targets"):
                    self.report.warnings.append(f"/meshes/{m}/primitives/{p}/targets: morph targets skipped "
                                                "(the core has no morph targets)")
                key = json.dumps(primitive.get("attributes"), sort_keys=True, default=str)
                groups.setdefault(key, []).append(p)
            skin = entry.get("skin")
            for group in groups.values():
                block = _read_block(doc, m, group, primitives, material_of, self.report)
                if block is None:
                    continue
                if skin is not None and block.joints.shape[1]:
                    self._skinned(block, integer(doc, entry, "skin", f"/nodes/{node}",
                                                 maximum=len(bones.joints_of) - 1), m, group[0])
                else:
                    self._rigid(block, node)
                blocks.append(block)
        if not blocks:
            return None
        return self._merge(blocks)

    def _skinned(self, block: _Block, s: int, m: int, p: int) -> None:
        joints = self.bones.joints_of[s]
        if block.joints.size and block.joints.max() >= len(joints):
            where = f"/meshes/{m}/primitives/{p}/attributes/JOINTS_{int(np.argmax(block.joints.max(0))) // 4}"
            raise self.doc.fail(where, f"joint {int(block.joints.max())} out of range for skin {s}'s "
                                f"{len(joints)} joints")
        table = np.asarray([self.bones.index.get(j, -1) for j in joints], dtype=np.int32)
        mapped = table[block.joints]  # the file's joint numbers -> bones, int32 as Geometry keeps them, one pass
        if table.min() < 0:  # joints that are no bones (the writer's rest joint) weigh nothing
            block.weights = np.where(mapped < 0, 0.0, block.weights)
            np.maximum(mapped, 0, out=mapped)
        block.joints = mapped
        fix = self.bones.skin_fix[s]
        if fix is not None:
            self._transform(block, fix)

    def _rigid(self, block: _Block, node: int) -> None:
        tree, bones = self.tree, self.bones
        bone = next((bones.index[a] for a in [node] + tree.ancestors(node) if a in bones.index), None)
        if bone is None:
            self._transform(block, tree.world[node])
            block.joints = np.zeros((len(block.positions), 4), dtype=np.int32)
            block.weights = np.zeros((len(block.positions), 4))
            return
        bone_node = bones.nodes[bone]
        matrix = inverse_affine(bones.inverse_bind[bone]) @ inverse_affine(tree.world[bone_node]) @ tree.world[node]
        self._transform(block, matrix)
        block.joints = np.zeros((len(block.positions), 4), dtype=np.int32)
        block.joints[:, 0] = bone
        block.weights = np.zeros((len(block.positions), 4))
        block.weights[:, 0] = 1.0

    @staticmethod
    def _transform(block: _Block, matrix: np.ndarray) -> None:
        if np.abs(matrix - np.eye(4)).max() == 0:
            return
        block.positions = block.positions @ matrix[:3, :3].T + matrix[:3, 3]
        if block.normals is not None:
            normals = block.normals @ inverse3(matrix[:3, :3])
            length = np.linalg.norm(normals, axis=1, keepdims=True)
            block.normals = normals / np.where(length > 0, length, 1.0)

    @staticmethod
    def _merge(blocks: list[_Block]) -> Geometry:
        if len(blocks) == 1 and blocks[0].joints.shape[1] <= 4:  # the usual file: no copies beyond Geometry's own
            b = blocks[0]
            v = len(b.positions)
            joints, weights = b.joints, b.weights
            if joints.shape[1] < 4:
                joints = np.concatenate([joints, np.zeros((v, 4 - joints.shape[1]), np.int32)], axis=1)
                weights = np.concatenate([weights, np.zeros((v, 4 - weights.shape[1]))], axis=1)
            normals = b.normals
            return Geometry(positions=b.positions, indices=b.triangles, normals=normals, uv0=b.uvs[0], uv1=b.uvs[1],
                            joints=joints, weights=weights, material_indices=b.materials, adopt=True)
        offsets = np.cumsum([0] + [len(b.positions) for b in blocks])
        width = max(max(b.joints.shape[1] for b in blocks), 4)
        width = (width + 3) // 4 * 4

        def padded(array, fill_dtype):
            out = np.zeros((len(array), width), dtype=fill_dtype)
            out[:, :array.shape[1]] = array
            return out

        joints = np.concatenate([padded(b.joints, np.int32) for b in blocks])
        weights = np.concatenate([padded(b.weights, np.float64) for b in blocks])
        any_normals = any(b.normals is not None for b in blocks)
        normals = None
        if any_normals:
            normals = np.concatenate([b.normals if b.normals is not None else _smooth_normals(b.positions, b.triangles)
                                      for b in blocks])
        uvs = []
        for k in (0, 1):
            if any(b.uvs[k] is not None for b in blocks):
                uvs.append(np.concatenate([b.uvs[k] if b.uvs[k] is not None else np.zeros((len(b.positions), 2))
                                           for b in blocks]))
            else:
                uvs.append(None)
        return Geometry(
            positions=np.concatenate([b.positions for b in blocks]),
            indices=np.concatenate([b.triangles + offsets[i] for i, b in enumerate(blocks)]),
            normals=normals, uv0=uvs[0], uv1=uvs[1], joints=joints[:, :4], weights=weights[:, :4],
            extra_joints=joints[:, 4:] if width > 4 else None, extra_weights=weights[:, 4:] if width > 4 else None,
            material_indices=np.concatenate([b.materials for b in blocks]), adopt=True)

    # animations --------------------------------------------------------------------------------------------------
    def _take(self, a: int, animation: dict, skeleton: Skeleton) -> Take:
        doc, bones, tree = self.doc, self.bones, self.tree
        where = f"/animations/{a}"
        samplers = animation.get("samplers")
        if not isinstance(samplers, list):
            raise doc.fail(f"{where}/samplers", "expected an array")
        per_bone: dict[int, dict[str, Channel]] = {}
        skipped = []
        kept = []  # (bone, path, sampler, its JSON path, interpolation name) of each channel the take keeps
        for c, channel in enumerate(animation["channels"]):
            cwhere = f"{where}/channels/{c}"
            target = channel["target"]
            path = target.get("path")
            if path not in PATHS:
                skipped.append(f"{cwhere}: unknown target path {path!r}"[:200])
                continue
            node = target.get("node")
            if path == "weights":
                skipped.append(f"{cwhere}: morph-target weights of node {node} skipped (the core has no morph "
                               "targets)")
                continue
            if node is None:
                skipped.append(f"{cwhere}: no target node")
                continue
            if type(node) is not int or not 0 <= node < tree.count:  # the usual file: no call
                node = integer(doc, target, "node", f"{cwhere}/target", maximum=tree.count - 1)
            if node not in bones.index:
                skipped.append(f"{cwhere}: {path} of node {node} ({tree.names[node]!r}) skipped: the node is not "
                               "part of the skeleton")
                continue
            bone = bones.index[node]
            s = channel.get("sampler")
            if type(s) is not int or not 0 <= s < len(samplers):
                s = integer(doc, channel, "sampler", cwhere, maximum=len(samplers) - 1)
            sampler = samplers[s]
            swhere = f"{where}/samplers/{s}"
            if not isinstance(sampler, dict):
                raise doc.fail(swhere, "expected an object")
            mode_name = sampler.get("interpolation", "LINEAR")
            if mode_name not in INTERPOLATIONS:
                raise doc.fail(f"{swhere}/interpolation", f"unknown interpolation {mode_name!r}"[:200])
            channels = per_bone.setdefault(bone, {})
            if path in channels:
                raise doc.fail(cwhere, f"a second {path} channel for node {node}")
            channels[path] = None
            kept.append((bone, path, sampler, swhere, mode_name))
        # the keys of every kept channel in one batch: one float64 conversion per buffer view, shared key times
        # decoded once; then one validation of all channels (times increasing, values finite, unit rotations)
        requests = [(sampler.get("input"), f"{swhere}/input", ("SCALAR",), FLOAT)
                    for _, _, sampler, swhere, _ in kept]
        requests += [(sampler.get("output"), f"{swhere}/output", ("VEC4",) if path == "rotation" else ("VEC3",),
                      QUANTIZED if path == "rotation" else FLOAT) for _, path, sampler, swhere, _ in kept]
        arrays = read_accessors(doc, requests)
        times_of: dict[int, np.ndarray] = {}  # one times array per input accessor, checked once
        checks = []
        for k, (bone, path, sampler, swhere, mode_name) in enumerate(kept):
            times = times_of.get(id(arrays[k]))
            if times is None:
                times = times_of[id(arrays[k])] = arrays[k][:, 0]
            values = arrays[len(kept) + k]
            mode = INTERPOLATIONS[mode_name]
            cubic = mode == Interpolation.CUBICSPLINE
            if len(values) != len(times) * (3 if cubic else 1):
                raise doc.fail(f"{swhere}/output", f"{len(values)} values for {len(times)} key times "
                               f"({mode_name})")
            folded = bones.fold[bone] is not None
            if cubic:
                values = values.reshape(len(times), 3, -1)
                keys = Channel(times, bones.map_keys(bone, path, values[:, 1]) if folded else values[:, 1], mode,
                               bones.map_keys(bone, path, values[:, 0], tangent=True) if folded else values[:, 0],
                               bones.map_keys(bone, path, values[:, 2], tangent=True) if folded else values[:, 2])
            else:
                keys = Channel(times, bones.map_keys(bone, path, values) if folded else values, mode)
            per_bone[bone][path] = keys
            checks.append((keys, CHANNEL_WIDTH[path], f"{swhere} (node {bones.nodes[bone]} {path})",
                           path == "rotation"))
        try:
            validate_channels(checks)
        except DragonflyError as error:
            raise doc.fail(where, str(error)) from None
        name = animation.get("name") if isinstance(animation.get("name"), str) and animation.get("name") \
            else f"animation_{a}"
        extra = _extras(animation)
        try:
            tracks = [Track(skeleton.names[b], **channels) for b, channels in sorted(per_bone.items())]
            metadata = dict(extra.get("metadata", {})) if isinstance(extra.get("metadata"), dict) else {}
            if skipped:
                metadata["skipped"] = skipped
            take = Take(name, tracks, start=float(extra.get("start", 0.0)),
                        duration=None if extra.get("duration") is None else float(extra["duration"]),
                        loop=LoopMode(int(extra.get("loop", 0))), metadata=metadata)
        except (DragonflyError, TypeError, ValueError) as error:
            raise doc.fail(where, str(error)) from None
        self.report.warnings.extend(skipped)
        return take


def read_document(doc: Document, name: str) -> tuple[AnimatedModel, GltfReport]:
    """The model of a parsed document and the report of what was skipped; any malformed part raises
    :class:`DragonflyFormatError` naming its JSON path."""
    reader = _Reader(doc, name)
    try:
        model = reader.read()
    except DragonflyFormatError:
        raise
    except DragonflyError as error:  # a core rule broken by the file's data
        raise doc.fail("/", str(error)) from None
    except (KeyError, TypeError, IndexError, ValueError, AttributeError, OverflowError, np.linalg.LinAlgError,
            RecursionError) as error:
        raise doc.fail("/", f"malformed glTF ({type(error).__name__}: {error})"[:300]) from None
    for line in reader.report.warnings:
        warnings.warn(f"{doc.source}: {line}", GltfWarning, stacklevel=3)
    return model, reader.report
