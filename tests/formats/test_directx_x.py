"""DirectX .x reader/writer: assimp cross-check on anim_test.x, round trips, one refusal per kind of bad input."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from dragonfly_addon.core import (
    AnimatedModel,
    Channel,
    DragonflyFormatError,
    Geometry,
    Interpolation,
    LoopMode,
    Material,
    Skeleton,
    Take,
    Track,
    final_poses,
    sample,
    skin,
    to_root,
)
from dragonfly_addon.core.formats import directx_x as dx
from dragonfly_addon.core.transforms import euler_to_quat

ASSETS = Path(__file__).resolve().parents[2] / ".." / "shared" / "assets"
ANIM_TEST = ASSETS / "x" / "anim_test.x"
needs_asset = pytest.mark.skipif(not ANIM_TEST.exists(), reason=f"test asset {ANIM_TEST} not present")
needs_assimp = pytest.mark.skipif(shutil.which("assimp") is None,
                                  reason="assimp CLI not installed (apt-get install assimp-utils)")
SAMPLE_TIMES = (0.0, 0.1, 0.3, 1 / 3, 0.5, 0.62, 0.77, 0.9, 1.0)


# ----------------------------------------------------------------------------------------------------------------
# helpers

def model_size(model: AnimatedModel) -> float:
    p = model.geometry.positions
    return float(np.linalg.norm(p.max(axis=0) - p.min(axis=0)))


def skinned(model: AnimatedModel, take: Take, times) -> np.ndarray:
    pose = sample(take, model.skeleton, np.asarray(times))
    return skin(final_poses(to_root(pose, model.skeleton), model.skeleton), model.geometry)[0]


def influence_map(joints, weights, names) -> list[dict[str, float]]:
    """Per vertex {bone name: weight} without zero entries, for order-independent comparison."""
    out = []
    for j, w in zip(joints.tolist(), weights.tolist()):
        d: dict[str, float] = {}
        for b, x in zip(j, w):
            if x > 0:
                d[names[b]] = d.get(names[b], 0.0) + x
        out.append(d)
    return out


def assert_models_equal(a: AnimatedModel, b: AnimatedModel, atol: float = 1e-9) -> None:
    sa, sb = a.skeleton, b.skeleton
    assert sa.names == sb.names
    np.testing.assert_array_equal(sa.parents, sb.parents)
    np.testing.assert_allclose(sa.rest_local(), sb.rest_local(), atol=atol)
    np.testing.assert_allclose(sa.inverse_bind, sb.inverse_bind, atol=atol)
    assert (a.geometry is None) == (b.geometry is None)
    if a.geometry is not None:
        ga, gb = a.geometry, b.geometry
        np.testing.assert_array_equal(ga.indices, gb.indices)
        np.testing.assert_allclose(ga.positions, gb.positions, atol=atol)
        for label in ("normals", "uv0", "uv1"):
            x, y = getattr(ga, label), getattr(gb, label)
            assert (x is None) == (y is None), label
            if x is not None:
                np.testing.assert_allclose(x, y, atol=atol, err_msg=label)
        np.testing.assert_array_equal(ga.material_indices, gb.material_indices)
        ma = influence_map(*ga.all_influences(), sa.names)
        mb = influence_map(*gb.all_influences(), sb.names)
        assert ma == mb
    assert [m.__dict__ for m in a.materials] == [m.__dict__ for m in b.materials]
    assert [t.name for t in a.takes] == [t.name for t in b.takes]
    for ta, tb in zip(a.takes, b.takes):
        assert (ta.start, ta.duration) == pytest.approx((tb.start, tb.duration))
        assert (ta.loop, ta.metadata) == (tb.loop, tb.metadata)
        assert [t.bone for t in ta.tracks] == [t.bone for t in tb.tracks]
        for xa, xb in zip(ta.tracks, tb.tracks):
            assert [k for k, _ in xa.channels()] == [k for k, _ in xb.channels()]
            for (kind, ca), (_, cb) in zip(xa.channels(), xb.channels()):
                np.testing.assert_allclose(ca.times, cb.times, atol=1e-12, err_msg=f"{xa.bone} {kind}")
                np.testing.assert_allclose(ca.values, cb.values, atol=atol, err_msg=f"{xa.bone} {kind}")
                assert ca.interpolation == cb.interpolation


# ----------------------------------------------------------------------------------------------------------------
# assimp, an independent reader

def assimp_json(path: Path, tmp_path: Path) -> dict:
    out = tmp_path / (path.stem + ".json")
    # no post-processing flags: assimp's X importer itself mirrors Z, transposes and flips winding
    subprocess.run(["assimp", "export", str(path), str(out), "-fassjson"], check=True, capture_output=True)
    return json.loads(out.read_text())


def assimp_nodes(scene: dict) -> tuple[list[str], list[str | None], dict[str, np.ndarray]]:
    names, parents, local = [], [], {}
    root = scene["rootnode"]
    stack = [(c, None) for c in reversed(root["children"])] if root["name"] == "$dummy_root" else [(root, None)]
    while stack:
        node, parent = stack.pop()
        names.append(node["name"])
        parents.append(parent)
        local[node["name"]] = np.array(node["transformation"], dtype=np.float64).reshape(4, 4)
        stack.extend((c, node["name"]) for c in reversed(node.get("children", [])))
    return names, parents, local


def _slerp(a: np.ndarray, b: np.ndarray, t: float) -> np.ndarray:
    if np.dot(a, b) < 0:
        b = -b
    d = min(float(np.dot(a, b)), 1.0)
    theta = np.arccos(d)
    if theta < 1e-9:
        q = a + (b - a) * t
    else:
        q = (np.sin((1 - t) * theta) * a + np.sin(t * theta) * b) / np.sin(theta)
    return q / np.linalg.norm(q)


def _key_at(keys: list, tick: float, rotation: bool) -> np.ndarray:
    times = np.array([k[0] for k in keys], dtype=np.float64)
    values = np.array([k[1] for k in keys], dtype=np.float64)
    if tick <= times[0]:
        return values[0]
    if tick >= times[-1]:
        return values[-1]
    i = int(np.searchsorted(times, tick, side="right")) - 1
    t = (tick - times[i]) / (times[i + 1] - times[i])
    return _slerp(values[i], values[i + 1], t) if rotation else values[i] + (values[i + 1] - values[i]) * t


def _wxyz_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def assimp_skinned(scene: dict, seconds: float) -> tuple[np.ndarray, np.ndarray]:
    """Skinned corner positions (faces flattened) as an assimp user computes them; bones without a node stay put."""
    names, parents, local = assimp_nodes(scene)
    animation = scene["animations"][0]
    tick = seconds * (animation["tickspersecond"] or 25.0)
    for channel in animation["channels"]:
        m = np.eye(4)
        rotation = _wxyz_matrix(_key_at(channel["rotationkeys"], tick, True))
        scale = _key_at(channel["scalingkeys"], tick, False)
        m[:3, :3] = rotation * scale
        m[:3, 3] = _key_at(channel["positionkeys"], tick, False)
        local[channel["name"]] = m
    world = {}
    for name, parent in zip(names, parents):
        world[name] = local[name] if parent is None else world[parent] @ local[name]
    mesh = scene["meshes"][0]
    vertices = np.array(mesh["vertices"], dtype=np.float64).reshape(-1, 3)
    out = np.zeros_like(vertices)
    for bone in mesh["bones"]:
        offset = np.array(bone["offsetmatrix"], dtype=np.float64).reshape(4, 4)
        final = world[bone["name"]] @ offset if bone["name"] in world else np.eye(4)
        idx = np.array([w[0] for w in bone["weights"]], dtype=np.int64)
        wt = np.array([w[1] for w in bone["weights"]], dtype=np.float64)
        out[idx] += wt[:, None] * (vertices[idx] @ final[:3, :3].T + final[:3, 3])
    faces = np.array(mesh["faces"], dtype=np.int64)
    return out[faces.ravel()], vertices[faces.ravel()]


@pytest.fixture(scope="module")
def anim_test():
    if not ANIM_TEST.exists():
        pytest.skip(f"test asset {ANIM_TEST} not present")
    messages: list[str] = []
    return dx.read_x(ANIM_TEST, messages=messages), messages


@pytest.fixture(scope="module")
def assimp_scene(tmp_path_factory):
    if shutil.which("assimp") is None:
        pytest.skip("assimp CLI not installed (apt-get install assimp-utils)")
    if not ANIM_TEST.exists():
        pytest.skip(f"test asset {ANIM_TEST} not present")
    return assimp_json(ANIM_TEST, tmp_path_factory.mktemp("assimp"))


# ----------------------------------------------------------------------------------------------------------------
# anim_test.x

@needs_asset
def test_anim_test_reads_skins_and_plays(anim_test):
    model, messages = anim_test
    assert model.skeleton.names == ["pCylinder1", "joint1", "joint2", "ikHandle1", "joint3", "joint4"]
    assert model.skeleton.parents.tolist() == [-1, -1, 1, -1, -1, -1]
    # the file skins to two frames it never defines; they become static roots, and the reader says so
    assert len(messages) == 2 and all("unknown frame" in m for m in messages)
    g = model.geometry
    assert g.triangle_count == 840 and g.vertex_count == 1720
    assert g.normals is not None and g.uv0 is not None
    np.testing.assert_allclose(g.weights.sum(axis=1), 1.0, atol=1e-4)
    (take,) = model.takes
    assert take.name == "cylinder_test" and take.duration == pytest.approx(1.0)  # 24 ticks at 24 per second
    assert {t.bone for t in take.tracks} == {"pCylinder1", "joint1", "joint2", "ikHandle1"}
    positions = skinned(model, take, [0.0, 0.5, 1.0])
    size = model_size(model)
    assert np.abs(positions[1] - positions[0]).max() > 0.05 * size  # it bends
    assert np.abs(positions[2] - positions[1]).max() > 0.05 * size


@needs_asset
def test_anim_test_strict_refuses_unknown_frames():
    with pytest.raises(DragonflyFormatError, match=r"line 26539: .*unknown frame 'joint3'"):
        dx.read_x(ANIM_TEST, strict=True)


@needs_asset
@needs_assimp
def test_hierarchy_matches_assimp(anim_test, assimp_scene):
    model, _ = anim_test
    names, parents, local = assimp_nodes(assimp_scene)
    skeleton = model.skeleton
    framed = [n for n in skeleton.names if n in names]
    assert framed == names  # same frames, same depth-first order
    for name, parent in zip(names, parents):
        p = skeleton.parents[skeleton.index(name)]
        assert (skeleton.names[p] if p >= 0 else None) == parent
        # rest matrices agree once both are in right-handed column-vector form (assimp prints 6 digits)
        np.testing.assert_allclose(skeleton.rest_local()[skeleton.index(name)], local[name], atol=2e-5)
    bones = {b["name"] for b in assimp_scene["meshes"][0]["bones"]}
    assert bones - set(names) == set(skeleton.names) - set(names) == {"joint3", "joint4"}


@needs_asset
@needs_assimp
def test_weights_match_assimp(anim_test, assimp_scene):
    model, _ = anim_test
    g, names = model.geometry, model.skeleton.names
    mesh = assimp_scene["meshes"][0]
    corners = np.array(mesh["faces"], dtype=np.int64)
    assert corners.shape == g.indices.shape  # same triangles, same order and winding
    bone_names = [b["name"] for b in mesh["bones"]]
    dense_assimp = np.zeros((len(mesh["vertices"]) // 3, len(bone_names)))
    for k, bone in enumerate(mesh["bones"]):
        idx = np.array([w[0] for w in bone["weights"]])
        dense_assimp[idx, k] = [w[1] for w in bone["weights"]]
    ours = np.zeros((g.vertex_count, len(bone_names)))
    column = np.array([bone_names.index(n) if n in bone_names else -1 for n in names])
    joints, weights = g.all_influences()
    for slot in range(joints.shape[1]):
        np.add.at(ours, (np.arange(g.vertex_count), column[joints[:, slot]]), weights[:, slot])
    np.testing.assert_allclose(ours[g.indices.ravel()], dense_assimp[corners.ravel()], atol=1e-6)
    # same positions per corner at rest
    rest_assimp = np.array(mesh["vertices"]).reshape(-1, 3)[corners.ravel()]
    np.testing.assert_allclose(g.positions[g.indices.ravel()], rest_assimp, atol=1e-5)


@needs_asset
@needs_assimp
def test_skinned_positions_match_assimp(anim_test, assimp_scene):
    model, _ = anim_test
    size = model_size(model)
    ours = skinned(model, model.takes[0], SAMPLE_TIMES)[:, model.geometry.indices.ravel()]
    worst = 0.0
    for k, seconds in enumerate(SAMPLE_TIMES):
        theirs, _ = assimp_skinned(assimp_scene, seconds)
        worst = max(worst, float(np.abs(ours[k] - theirs).max()))
    print(f"anim_test.x vs assimp: max skinned position difference {worst:.3g} "
          f"({worst / size:.3g} of the model size {size:.3g}) over {len(SAMPLE_TIMES)} times")
    assert worst <= 1e-4 * size


@needs_asset
def test_anim_test_round_trip(anim_test, tmp_path):
    model, _ = anim_test
    path = tmp_path / "again.x"
    dx.write_x(model, path)
    again = dx.read_x(path, strict=True)  # the written file defines every frame it uses
    assert_models_equal(model, again)


@needs_asset
@needs_assimp
@pytest.mark.parametrize("fmt", dx.X_FORMATS)
def test_assimp_reads_what_we_write(anim_test, tmp_path, fmt):
    model, _ = anim_test
    path = tmp_path / "written.x"
    dx.write_x(model, path, format=fmt)
    scene = assimp_json(path, tmp_path)
    size = model_size(model)
    ours = skinned(model, model.takes[0], SAMPLE_TIMES)[:, model.geometry.indices.ravel()]
    for k, seconds in enumerate(SAMPLE_TIMES):
        theirs, _ = assimp_skinned(scene, seconds)
        assert np.abs(ours[k] - theirs).max() <= 1e-4 * size


# ----------------------------------------------------------------------------------------------------------------
# generated models

def generated_model() -> AnimatedModel:
    rng = np.random.default_rng(7)
    names = ["root", "spine", "arm.L", "hand.L", "arm R", "tail"]
    parents = [-1, 0, 1, 2, 1, 0]
    rotations = euler_to_quat(rng.uniform(-1, 1, (6, 3)))
    skeleton = Skeleton(names, parents, rng.uniform(-1, 1, (6, 3)), rotations, rng.uniform(0.5, 1.5, (6, 3)))
    v = 40
    joints = np.stack([rng.permutation(6)[:4] for _ in range(v)]).astype(np.int32)
    weights = -np.sort(-rng.uniform(0.01, 1, (v, 4)), axis=1)
    weights[:5, 2:] = 0.0  # some vertices with two influences
    weights[5] = 0.0  # one unweighted vertex
    normals = rng.normal(size=(v, 3))
    geometry = Geometry(
        positions=rng.normal(size=(v, 3)), indices=rng.integers(0, v, (30, 3)),
        normals=normals / np.linalg.norm(normals, axis=1, keepdims=True),
        uv0=rng.uniform(0, 1, (v, 2)), uv1=rng.uniform(0, 1, (v, 2)), joints=joints, weights=weights,
        material_indices=np.zeros(v, dtype=np.int32))
    materials = [Material("skin", (0.1, 0.2, 0.3), (0.9, 0.8, 0.7, 0.5), (1, 1, 1), 32.0, "skin.png")]
    times = np.array([0.0, 0.25, 0.5, 1.0])
    tracks = [
        Track("root", translation=Channel(times, rng.normal(size=(4, 3)))),
        Track("spine", rotation=Channel(times, euler_to_quat(rng.uniform(-2, 2, (4, 3))))),
        Track("hand.L", scale=Channel(times[:2], rng.uniform(0.5, 2, (2, 3))),
              rotation=Channel(times[1:], euler_to_quat(rng.uniform(-2, 2, (3, 3))))),
    ]
    takes = [Take("walk", tracks, loop=LoopMode.REPEAT, metadata={"source": "test"}),
             Take("idle", [Track("tail", rotation=Channel([0.5], [[0, 0, 0, 1.0]]))], start=0.5, duration=2.0)]
    return AnimatedModel(skeleton, geometry, materials, takes, name="generated")


def test_generated_round_trip():
    model = generated_model()
    messages: list[str] = []
    text = dx.write_x_text(model, messages=messages)
    assert messages == ["bone 'arm R' written as 'arm_R'"]
    again = dx.read_x_text(text, name="other", strict=True)
    assert again.name == "generated"  # from the DragonflyExtras object
    model.skeleton.names[4] = "arm_R"  # the one name .x cannot hold
    assert_models_equal(model, again)


def test_generated_without_extras_keeps_geometry_and_keys():
    model = generated_model()
    again = dx.read_x_text(dx.write_x_text(model, extras=False), name="plain")
    assert again.name == "plain"
    assert again.takes[0].loop == LoopMode.REPEAT  # AnimationOptions openclosed 0
    assert again.takes[1].start == 0.0 and again.takes[1].duration == 0.5  # .x has no clip range
    np.testing.assert_allclose(again.geometry.positions, model.geometry.positions, atol=1e-12)


def test_non_linear_channels_are_baked():
    model = generated_model()
    step = Channel([0.0, 0.5, 1.0], [[0, 0, 0], [1, 0, 0], [2, 0, 0]], Interpolation.STEP)
    take = Take("steps", [Track("root", translation=step)])
    model = AnimatedModel(model.skeleton, model.geometry, model.materials, [take], name="steps")
    messages: list[str] = []
    again = dx.read_x_text(dx.write_x_text(model, messages=messages), strict=True)
    assert any("STEP keys baked" in m for m in messages)
    times = np.linspace(0, 1, 41)
    ours = sample(again.takes[0], again.skeleton, times).translations[:, 0]
    want = sample(take, model.skeleton, times).translations[:, 0]
    off = np.abs(ours - want).max(axis=1) > 1e-9
    assert off.sum() <= 2  # only inside the one-tick ramps before each step


def test_quaternion_and_matrix_conventions_are_inverse():
    rng = np.random.default_rng(1)
    m = rng.normal(size=(5, 4, 4))
    np.testing.assert_array_equal(dx.matrix_from_x(dx.matrix_to_x(m)), m)
    q = rng.normal(size=(5, 4))
    np.testing.assert_array_equal(dx.quat_wxyz_from_x(dx.quat_wxyz_to_x(q)), q)
    # a rotation key and the same rotation as a matrix key read to the same core rotation
    from dragonfly_addon.core.transforms import quat_to_matrix3
    wxyz = np.array([0.9, 0.1, -0.3, 0.2]) / np.linalg.norm([0.9, 0.1, -0.3, 0.2])
    core_q = dx.quat_wxyz_from_x(wxyz)
    # .x keys are the conjugate of D3DX's quaternion, so the ordinary matrix of (w, x, y, z) is the row-vector
    # matrix a FrameTransformMatrix would hold (assimp: "needs quat inversion"; anim_test.x's keys agree)
    file_matrix = np.eye(4)
    file_matrix[:3, :3] = _wxyz_matrix(wxyz)
    np.testing.assert_allclose(quat_to_matrix3(core_q), dx.matrix_from_x(file_matrix)[:3, :3], atol=1e-12)


# ----------------------------------------------------------------------------------------------------------------
# tolerance of real exporters

TOLERANT = """xof 0303txt 0032
// a comment
# another comment
template Dummy { <00000000-0000-0000-0000-000000000000> DWORD x; }
Header { 1; 0; 1; }
Material Red { 1.0;0.0;0.0;1.0;; 5.0; 0.5;0.5;0.5;; 0.0;0.0;0.0;; TextureFilename { "red.png"; } }
Mesh Quad {
  4
  0 0 0  1 0 0  1 1 0  0 1 0
  1
  4 0 1 2 3
}
Frame Root {
  FrameTransformMatrix { 1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,2,1;; }
  { Quad }
  Frame 3DSChild {
    Mesh {
      3;
      0.0;0.0;0.0;, 1.0;0.0;0.0;, 0.0;1.0;0.0;;
      1;
      3;0,1,2;;
      MeshMaterialList { 1; 1; 0;; { Red } }
      MeshNormals { 1; 0;0;1;; 1; 3;0,0,0;; }
    }
  }
}
AnimationSet { Animation Anim1 { { 3DSChild } AnimationKey { 4; 1; 0; 16; 1,0,0,0,0,1,0,0,0,0,1,0,1.5e+0,0,0,1;;; } } }
"""


def test_tolerant_of_real_exporter_text():
    model = dx.read_x_text(TOLERANT, name="tolerant", strict=True)
    assert model.skeleton.names == ["Root", "3DSChild"]
    g = model.geometry
    assert g.triangle_count == 3  # quad (2) + triangle (1)
    # rigid meshes follow their frames: the quad (in Root, z = 2 in the file) sits at z = -2 in the core
    np.testing.assert_allclose(g.positions[:4, 2], -2.0)
    np.testing.assert_array_equal(g.joints[:4, 0], 0)
    np.testing.assert_array_equal(g.joints[4:, 0], 1)
    # the mesh without normals gets zero normals once another mesh has them
    np.testing.assert_allclose(g.normals[4:], [[0, 0, -1]] * 3)
    # the quad has no material: it gets a default one so material indices stay valid
    assert [m.name for m in model.materials] == ["material0", "Red"] and model.materials[1].texture == "red.png"
    np.testing.assert_array_equal(g.material_indices, [0, 0, 0, 0, 1, 1, 1])
    assert model.takes[0].name == "AnimationSet0"
    (track,) = model.takes[0].tracks
    np.testing.assert_allclose(track.translation.values, [[1.5, 0, 0]])
    # winding flipped with the mirror: the quad (0, 1, 2, 3) is reversed, then fanned
    np.testing.assert_array_equal(g.indices[:2], [[3, 2, 1], [3, 1, 0]])


def test_default_ticks_per_second_is_4800():
    text = ("xof 0303txt 0032\nFrame A { }\nAnimationSet S { Animation { {A} AnimationKey { 2; 2; "
            "0;3;0,0,0;;, 4800;3;1,0,0;;; } } }\n")
    model = dx.read_x_text(text)
    assert model.takes[0].tracks[0].translation.times.tolist() == [0.0, 1.0]


def test_bad_headers_are_refused():
    with pytest.raises(DragonflyFormatError, match="not a DirectX .x file"):
        dx.read_x_text("hello world, not a model")
    with pytest.raises(DragonflyFormatError, match="line 1: float size 16"):
        dx.read_x_text("xof 0303txt 0016\nFrame A {}\n")


@pytest.mark.parametrize("fmt", dx.X_FORMATS)
def test_every_encoding_round_trips(fmt):
    model = generated_model()
    data = dx.write_x_bytes(model, format=fmt)
    assert data[8:12] == {"text": b"txt ", "binary": b"bin ", "compressed_text": b"tzip",
                          "compressed_binary": b"bzip"}[fmt]
    again = dx.read_x_text(data, name="x", strict=True)
    model.skeleton.names[4] = "arm_R"
    assert_models_equal(model, again)


def test_compressed_files_use_32k_blocks_with_history(tmp_path):
    model = generated_model()
    text = dx.write_x_text(model).encode()
    packed = dx.compress_mszip(text)
    assert int.from_bytes(packed[16:20], "little") == len(text)
    assert packed[24:26] == b"CK"
    big = text + b"//" + b" padding" * 20000 + b"\n"  # several blocks
    again = dx.read_x_text(dx.compress_mszip(big), strict=True)
    assert again.skeleton.names == dx.read_x_text(text).skeleton.names


def test_binary_and_compressed_corruption_is_refused():
    model = generated_model()
    binary = dx.write_x_bytes(model, format="binary")
    with pytest.raises(DragonflyFormatError, match=r"byte \d+: truncated binary .x"):
        dx.read_x_text(binary[:len(binary) // 2])
    with pytest.raises(DragonflyFormatError, match=r"byte 16: unknown binary token 999"):
        dx.read_x_text(binary[:16] + (999).to_bytes(2, "little") + binary[16:])
    with pytest.raises(DragonflyFormatError, match=r"byte \d+: unbalanced braces"):
        dx.read_x_text(binary + (11).to_bytes(2, "little"))
    packed = dx.write_x_bytes(model, format="compressed_text")
    with pytest.raises(DragonflyFormatError, match=r"byte 20: bad MSZIP block"):
        dx.read_x_text(packed[:24] + b"XX" + packed[26:])
    with pytest.raises(DragonflyFormatError, match=r"byte 20: MSZIP block does not inflate"):
        dx.read_x_text(packed[:26] + bytes(len(packed) - 26))
    with pytest.raises(DragonflyFormatError, match=r"byte 16: compressed file inflates to \d+ bytes, its header says 7"):
        dx.read_x_text(packed[:16] + (7).to_bytes(4, "little") + packed[20:])


def test_msvc_nan_strings_read_as_zero():
    messages: list[str] = []
    text = GOOD.replace("  0;1;0;;", "  0;1.#QNAN0;-1.#IND00;;")
    model = dx.read_x_text(text, messages=messages)
    np.testing.assert_array_equal(model.geometry.positions[2], [0, 0, 0])
    assert messages == ["model: 2 non-finite numbers (1.#IND, 1.#QNAN) read as 0"]


# ----------------------------------------------------------------------------------------------------------------
# one refusal per kind of bad input, each naming the line

GOOD = """xof 0303txt 0032
Frame Bone {
  FrameTransformMatrix { 1,0,0,0,0,1,0,0,0,0,1,0,0,0,0,1;; }
}
Mesh M {
  3;
  0;0;0;,
  1;0;0;,
  0;1;0;;
  1;
  3;0,1,2;;
  SkinWeights {
    "Bone";
    3;
    0,1,2;
    1,1,1;
    1,0,0,0,0,1,0,0,0,0,1,0,0,0,0,1;;
  }
}
AnimationSet S {
  Animation { { Bone }
    AnimationKey { 0; 2; 0;4;1,0,0,0;;, 10;4;1,0,0,0;;; }
  }
}
"""


def test_good_input_reads():
    model = dx.read_x_text(GOOD, strict=True)
    assert model.geometry.vertex_count == 3 and model.takes[0].duration == pytest.approx(10 / 4800)


@pytest.mark.parametrize("old, new, pattern", [
    ("1,0,0,0;;; }\n  }\n}\n", "1,0,0,0;;; }\n  }\n", r"line 20: unbalanced braces: AnimationSet 'S' is never closed"),
    ("0,0,0,1;; }\n}", "0,0,0,1;; }\n}}", r"line 4: unbalanced braces: '}' without a matching '{'"),
    ("  3;\n  0;0;0;", "  2;\n  0;0;0;", r"line 9: Mesh 'M': .*left over \(a count does not match the data"),
    ("  1;\n  3;0,1,2;;", "  2;\n  3;0,1,2;;", r"line \d+: Mesh 'M': .*count does not match the data"),
    ("3;0,1,2;;", "3;0,1,7;;", r"line 11: Mesh 'M': face #0 refers to vertex 7, out of range \[0, 3\)"),
    ("0,1,2;\n    1,1,1", "0,1,5;\n    1,1,1", r"line 15: SkinWeights: vertex index #2 is 5, out of range"),
    ('"Bone";', '"Nobody";', r"line 13: SkinWeights refers to unknown frame 'Nobody'"),
    ("{ Bone }", "{ Nobody }", r"line 21: Animation animates unknown frame 'Nobody'"),
    ("10;4;1,0,0,0", "0;4;1,0,0,0", r"line 22: AnimationKey: key #1 at tick 0 does not follow tick 0"),
    ("0;4;1,0,0,0;;,", "0;3;1,0,0,0;;,", r"line 22: AnimationKey: key #0 has 3 values, expected 4"),
    ("AnimationKey { 0;", "AnimationKey { 7;", r"line 22: AnimationKey: unknown key type 7"),
    ("1,1,1;", "1,-1,1;", r"line 16: SkinWeights: weight #1 is negative"),
    ("  0;1;0;;", "  0;1;zero;;", r"line 9: unexpected 'zero': not a number"),
    ("  0;1;0;;", "  0;1;+-0;;", r"line 9: expected a number, found '\+-0'"),
    ("Mesh M {", "42;\nMesh M {", r"line 5: data outside any object"),
    ("  0;1;0;;", "  0;1;1e309;;", r"line 9: '1e309' is not a finite number"),
    ("  SkinWeights {", "  MeshNormals { 1; 0;0;1;; 1; 4;0,0,0,0;; }\n  SkinWeights {",
     r"line 12: MeshNormals: face #0 has 4 normals for 3 vertices"),
    ("  SkinWeights {", "  MeshNormals { 1; 0;0;1;; 1; 3;0,0,1;; }\n  SkinWeights {",
     r"line 12: MeshNormals: normal face #0 refers to vertex 1, out of range \[0, 1\)"),
    ("  SkinWeights {", "  MeshTextureCoords { 2; 0;0;, 1;1;; }\n  SkinWeights {",
     r"line 12: MeshTextureCoords: has 2 texture coordinates for 3 vertices"),
    ("  SkinWeights {", "  MeshMaterialList { 1; 1; 3;; Material { 1;1;1;1;; 0; 0;0;0;; 0;0;0;; } }\n  SkinWeights {",
     r"line 12: MeshMaterialList: face material index #0 is 3, out of range \[0, 1\)"),
    ("    1,0,0,0,0,1,0,0,0,0,1,0,0,0,0,1;;", "    0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,1;;",
     r"line 13: .*inverse bind matrix is singular"),
])
def test_corruption_is_refused_with_line(old, new, pattern):
    assert old in GOOD
    with pytest.raises(DragonflyFormatError, match=pattern):
        dx.read_x_text(GOOD.replace(old, new, 1), strict=True)


def test_atomic_write_leaves_no_partial_file(tmp_path):
    model = generated_model()
    path = tmp_path / "model.x"
    path.write_text("old")
    bad = AnimatedModel(model.skeleton, model.geometry, model.materials,
                        [Take("neg", [Track("root", translation=Channel([-1.0, 0.0], np.zeros((2, 3))))])])
    with pytest.raises(Exception, match="before 0 s"):
        dx.write_x(bad, path)
    assert path.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["model.x"]
    dx.write_x(model, path)
    assert dx.read_x(path).skeleton.bone_count == 6


def test_write_goes_through_a_temporary_file_in_the_same_folder(tmp_path, monkeypatch):
    import os

    model = generated_model()
    path = tmp_path / "model.x"
    path.write_text("old")
    real_replace, replaced = os.replace, []

    def replace(source, target):
        assert Path(target) == path and path.read_text() == "old"  # the file is untouched until the rename
        replaced.append(Path(source))
        real_replace(source, target)

    monkeypatch.setattr(os, "replace", replace)
    dx.write_x(model, path, format="binary")
    assert [p.parent for p in replaced] == [tmp_path] and replaced[0].name.startswith(".model.x.")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.x"]
    assert dx.read_x(path, strict=True).skeleton.bone_count == 6


def test_a_write_failing_on_disk_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    import os

    model = generated_model()
    path = tmp_path / "model.x"
    path.write_text("old")

    def fsync(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", fsync)  # the temporary file is written, then the disk fails
    with pytest.raises(OSError, match="No space left"):
        dx.write_x(model, path)
    assert path.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["model.x"]


def test_written_files_get_ordinary_permissions(tmp_path):
    import os

    model = generated_model()
    umask = os.umask(0o022)
    try:
        dx.write_x(model, tmp_path / "new.x")  # not mkstemp's 0600
        assert (tmp_path / "new.x").stat().st_mode & 0o777 == 0o644
        kept = tmp_path / "kept.x"
        kept.write_text("old")
        kept.chmod(0o640)
        dx.write_x(model, kept)  # a replaced file keeps its mode
        assert kept.stat().st_mode & 0o777 == 0o640
    finally:
        os.umask(umask)


def test_rotate_model_turns_every_pose():
    model = generated_model()
    rotation = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # Y-up -> Z-up
    turned = dx.rotate_model(model, rotation)
    for take in model.takes:
        times = np.linspace(take.start, take.end, 7)
        before = skinned(model, take, times)
        after = skinned(turned, turned.take(take.name), times)
        np.testing.assert_allclose(after, before @ rotation.T, atol=1e-9)
    back = dx.rotate_model(turned, rotation.T)
    assert_models_equal(model, back, atol=1e-9)
    with pytest.raises(Exception, match="proper 3x3 rotation"):
        dx.rotate_model(model, np.diag([1.0, 1.0, -1.0]))


@needs_assimp
@pytest.mark.parametrize("source", ["gltf/RiggedFigure/RiggedFigure.glb", "gltf/CesiumMan/CesiumMan.glb",
                                    "collada/box_nested_animation.dae", "fbx/huesitos.fbx"])
def test_reads_assimp_written_files(source, tmp_path):
    """assimp's own .x writer (frames, meshes, materials; no skin): rigid meshes sit where assimp puts them."""
    src = ASSETS / source
    if not src.exists():
        pytest.skip(f"test asset {src} not present")
    path = tmp_path / "model.x"
    subprocess.run(["assimp", "export", str(src), str(path), "-fx"], check=True, capture_output=True)
    messages: list[str] = []
    model = dx.read_x(path, strict=True, messages=messages)
    assert messages == []
    scene = assimp_json(path, tmp_path)
    names, parents, local = assimp_nodes(scene)
    assert [n for n in model.skeleton.names] == names
    world = {}
    for name, parent in zip(names, parents):
        world[name] = local[name] if parent is None else world[parent] @ local[name]
    corners = []
    stack = [scene["rootnode"]]
    while stack:
        node = stack.pop()
        stack.extend(node.get("children", []))
        for k in node.get("meshes", []):
            mesh = scene["meshes"][k]
            v = np.array(mesh["vertices"], dtype=np.float64).reshape(-1, 3)
            m = world.get(node["name"], np.eye(4))
            fans = [[f[0], f[k], f[k + 1]] for f in mesh["faces"] for k in range(1, len(f) - 1)]
            corners.append((v @ m[:3, :3].T + m[:3, 3])[np.array(fans, dtype=np.int64).ravel()])
    theirs = np.concatenate(corners)
    g = model.geometry
    ours = g.positions[g.indices.ravel()]
    assert ours.shape == theirs.shape
    size = model_size(model)
    ours, theirs = ours[np.lexsort(np.round(ours / size, 5).T)], theirs[np.lexsort(np.round(theirs / size, 5).T)]
    assert np.abs(ours - theirs).max() <= 1e-5 * size


@needs_asset
def test_cli_info_reads_x(tmp_path):
    import sys

    done = subprocess.run([sys.executable, "-m", "dragonfly_addon.core.cli", "info", "--json", str(ANIM_TEST)],
                          check=False, capture_output=True, text=True, cwd=Path(__file__).resolve().parents[2])
    assert done.returncode == 0, done.stderr
    info = json.loads(done.stdout)
    assert info["format"] == "x" and info["name"] == "anim_test"
    assert "cylinder_test" in json.dumps(info["takes"])
    bad = tmp_path / "bad.x"
    bad.write_text("xof 0303txt 0032\nFrame A {\n")
    done = subprocess.run([sys.executable, "-m", "dragonfly_addon.core.cli", "info", str(bad)],
                          check=False, capture_output=True, text=True, cwd=Path(__file__).resolve().parents[2])
    assert done.returncode != 0 and "bad.x: line 2: unbalanced braces" in done.stderr


def test_mutated_text_only_ever_raises_format_errors():
    """Random edits of valid files either read or raise DragonflyFormatError: never another exception."""
    import random
    import warnings

    seeds = [GOOD, TOLERANT, dx.write_x_text(generated_model())]
    binaries = [dx.write_x_bytes(generated_model(), format=f) for f in ("binary", "compressed_binary")]
    pieces = list("{};,\"<>0123456789.-+e #/\nabc") + ["Frame", "Mesh", "SkinWeights", "AnimationKey", "template",
                                                         "{ }", "-1", "1e309", "nan", "99999999", "4;"]
    rng = random.Random(2026)
    outcomes = {"read": 0, "refused": 0}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no numpy warnings either
        for _ in range(600):
            text = rng.choice(seeds)
            for _ in range(rng.randint(1, 4)):
                p = rng.randrange(16, len(text))
                op = rng.random()
                if op < 0.33:
                    text = text[:p] + text[p + rng.randint(1, 8):]
                elif op < 0.66:
                    text = text[:p] + rng.choice(pieces) + text[p:]
                else:
                    text = text[:p] + rng.choice(pieces) + text[p + 1:]
            try:
                dx.read_x_text(text, strict=rng.random() < 0.5)
                outcomes["read"] += 1
            except DragonflyFormatError as exc:
                assert "line " in str(exc)
                outcomes["refused"] += 1
        for _ in range(300):  # binary and compressed: flipped, dropped and inserted bytes
            data = bytearray(rng.choice(binaries))
            for _ in range(rng.randint(1, 3)):
                p = rng.randrange(16, len(data))
                op = rng.random()
                if op < 0.33:
                    del data[p:p + rng.randint(1, 6)]
                elif op < 0.66:
                    data[p:p] = bytes([rng.randrange(256)])
                else:
                    data[p] = rng.randrange(256)
            try:
                dx.read_x_text(bytes(data))
                outcomes["read"] += 1
            except DragonflyFormatError as exc:
                assert "line " in str(exc) or "byte " in str(exc)
                outcomes["refused"] += 1
    assert outcomes["read"] > 50 and outcomes["refused"] > 300


def test_bone_order_that_is_not_depth_first_comes_back():
    # breadth-first order (root, a, b, a1, b1) is parent-first but not the depth-first order frames are written in
    skeleton = Skeleton(["root", "a", "b", "a1", "b1"], [-1, 0, 0, 1, 2],
                        rest_translations=np.arange(15, dtype=float).reshape(5, 3))
    geometry = Geometry(np.eye(3), [[0, 1, 2]], joints=[[3, 0, 0, 0], [4, 0, 0, 0], [1, 2, 0, 0]],
                        weights=[[1, 0, 0, 0], [1, 0, 0, 0], [0.5, 0.5, 0, 0]])
    take = Take("t", [Track("b1", translation=Channel([0.0, 1.0], [[0, 0, 0], [1, 2, 3]]))])
    model = AnimatedModel(skeleton, geometry, [], [take], name="bfs")
    again = dx.read_x_text(dx.write_x_text(model), strict=True)
    assert_models_equal(model, again)
    plain = dx.read_x_text(dx.write_x_text(model, extras=False))
    assert plain.skeleton.names == ["root", "a", "a1", "b", "b1"]  # without extras: depth first
    np.testing.assert_allclose(skinned(plain, plain.takes[0], [0.5]), skinned(model, take, [0.5]), atol=1e-12)


TWO_MESHES = """xof 0303txt 0032
Frame Bone { FrameTransformMatrix { 1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1;; } }
Mesh A { 1; 1;0;0;; 0;; SkinWeights { "Bone"; 1; 0; 1.0; 1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1;; } }
Mesh B { 1; 1;0;0;; 0;; SkinWeights { "Bone"; 1; 0; 1.0; 1,0,0,0, 0,1,0,0, 0,0,1,0, 5,0,0,1;; } }
Animation { { Bone } AnimationKey { 2; 2; 0;3;0,0,0;;, 4800;3;0,1,0;;; } }
"""


def test_meshes_in_different_spaces_are_moved_into_one():
    model = dx.read_x_text(TWO_MESHES, strict=True)
    # mesh B's offset puts its vertex 5 further along x: it is moved there so one inverse bind serves both
    np.testing.assert_allclose(model.geometry.positions, [[1, 0, 0], [6, 0, 0]])
    np.testing.assert_allclose(model.skeleton.inverse_bind[0], np.eye(4))
    (take,) = model.takes  # loose Animation objects: one take
    assert take.name == "AnimationSet0" and take.duration == pytest.approx(1.0)
    positions = skinned(model, take, [1.0])[0]
    np.testing.assert_allclose(positions, [[1, 1, 0], [6, 1, 0]])


def test_meshes_with_inconsistent_offsets_are_refused():
    three = TWO_MESHES.replace('Animation {', 'Frame Other { }\nMesh C { 2; 0;0;0;, 1;0;0;; 0;; '
                               'SkinWeights { "Bone"; 1; 0; 1.0; 1,0,0,0, 0,1,0,0, 0,0,1,0, 5,0,0,1;; } '
                               'SkinWeights { "Other"; 1; 1; 1.0; 1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1;; } }\n'
                               'Mesh D { 1; 1;0;0;; 0;; SkinWeights { "Bone"; 1; 0; 1.0; 1,0,0,0, 0,1,0,0, 0,0,1,0, '
                               '7,0,0,1;; } SkinWeights { "Other"; 1; 0; 1.0; 1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1;; } }\n'
                               'Animation {')
    with pytest.raises(DragonflyFormatError, match=r"line 7: SkinWeights 'Other': its offset matrix disagrees"):
        dx.read_x_text(three, strict=True)
