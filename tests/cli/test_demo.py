"""scripts/demo.py without Blender: the dragonfly it builds, its PNG writer and contact sheet (the Blender run of the
whole demo is in ``tests/blender/test_demo_blender.py``)."""

from __future__ import annotations

import importlib.util
import itertools
import struct
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest

from dragonfly_addon import core

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "demo.py"


def _load_demo():
    spec = importlib.util.spec_from_file_location("dragonfly_demo_script", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


demo = _load_demo()


@pytest.fixture(scope="module")
def model() -> core.AnimatedModel:
    return demo.build_dragonfly()


def _palette(model, take: str, time: float) -> np.ndarray:
    return core.pose_palette(core.sample(model.take(take), model.skeleton, time), model.skeleton)


def _positions(model, take: str, time: float) -> np.ndarray:
    skinned = core.skin(_palette(model, take, time), model.geometry)
    return skinned[0] if isinstance(skinned, tuple) else skinned


# --- the model, no bpy -------------------------------------------------------------------------------------

def test_dragonfly_has_a_body_chain_a_head_and_four_wings(model):
    names, parents = model.skeleton.names, model.skeleton.parents
    assert "head" in names and len(demo.WINGS) == 4 and set(demo.WINGS) <= set(names)
    chain = [names.index(n) for n in demo.ABDOMEN]
    assert len(chain) >= 3 and all(parents[b] == a for a, b in itertools.pairwise(chain))
    thorax = names.index("thorax")
    assert all(parents[names.index(w)] == thorax for w in demo.WINGS)
    assert [t.name for t in model.takes] == ["hover", "turn"]


def test_mesh_is_closed_skinned_and_outward(model):
    g = model.geometry
    weights = g.normalized_weights()
    np.testing.assert_allclose(weights.sum(axis=1), 1.0)
    assert set(np.unique(g.joints[weights > 0])) == set(range(model.skeleton.bone_count)) - {0}  # root drives none
    # every edge is shared by exactly two triangles: each ellipsoid is a closed surface
    edges = np.sort(np.concatenate([g.indices[:, [0, 1]], g.indices[:, [1, 2]], g.indices[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts == 2)
    a, b, c = (g.positions[g.indices[:, k]] for k in range(3))
    face_normals = np.cross(b - a, c - a)
    vertex_normals = g.normals[g.indices].sum(axis=1)
    assert np.all(np.einsum("ij,ij->i", face_normals, vertex_normals) > 0), "a triangle faces inward"
    np.testing.assert_allclose(np.linalg.norm(g.normals, axis=1), 1.0)
    assert set(np.unique(g.material_indices)) == set(range(len(model.materials)))


def test_rest_pose_skins_to_the_mesh(model):
    rest = core.skin(core.final_poses(core.rest_to_root(model.skeleton), model.skeleton), model.geometry)
    rest = rest[0] if isinstance(rest, tuple) else rest
    np.testing.assert_allclose(rest, model.geometry.positions, atol=1e-12)


def test_hover_loops_and_flaps_symmetrically(model):
    hover = model.take("hover")
    assert hover.loop == core.LoopMode.REPEAT and hover.duration == 1.0
    np.testing.assert_allclose(_positions(model, "hover", 0.0), _positions(model, "hover", 1.0), atol=1e-12)
    wing = model.geometry.joints[:, 0] == model.skeleton.names.index("wing_front_L")
    level, up, down = (_positions(model, "hover", t)[wing, 2] for t in (0.0, 0.125, 0.375))
    assert up.max() > level.max() + 0.2 and down.min() < level.min() - 0.2  # up at a quarter beat, then down
    for t in (0.1, 0.3, 0.55):
        positions = _positions(model, "hover", t)
        left = positions[model.geometry.joints[:, 0] == model.skeleton.names.index("wing_back_L")]
        right = positions[model.geometry.joints[:, 0] == model.skeleton.names.index("wing_back_R")]
        np.testing.assert_allclose(np.sort(left[:, 2]), np.sort(right[:, 2]), atol=1e-9)  # mirror images


def test_turn_ends_a_quarter_turn_left(model):
    start, end = (core.to_root(core.local_matrices(core.sample(model.take("turn"), model.skeleton, t)),
                               model.skeleton) for t in (0.0, 2.0))
    root = model.skeleton.names.index("root")
    np.testing.assert_allclose(end[root][:3, :3] @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(start[root][:3, :3], np.eye(3), atol=1e-12)


def test_png_writer_and_contact_sheet_layout(tmp_path):
    frames = [[np.full((3, 5, 4), 10 * (r * 4 + c), np.uint8) for c in range(4)] for r in range(2)]
    sheet = demo.tile(frames, gap=2)
    assert sheet.shape == (2 + 2 * (3 + 2), 2 + 4 * (5 + 2), 4)
    assert (sheet[2 + 5, 2 + 7 * 3] == 70).all()  # row 1, column 3
    marked = demo.tile(frames, gap=2, highlight={(1, 3)}, highlight_color=(1, 2, 3, 255))
    np.testing.assert_array_equal(marked[2 + 5 - 1, 2 + 7 * 3], [1, 2, 3, 255])  # border just above that frame
    assert (marked[2 + 5:2 + 5 + 3, 2 + 7 * 3:2 + 7 * 3 + 5] == 70).all()  # the frame itself is untouched
    path = tmp_path / "sheet.png"
    demo.write_png(path, sheet)
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = struct.unpack(">II", data[16:24])
    assert (width, height) == (sheet.shape[1], sheet.shape[0])
    idat = data[data.index(b"IDAT") + 4:data.index(b"IEND") - 8]
    rows = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(height, 1 + width * 4)
    assert (rows[:, 0] == 0).all()
    np.testing.assert_array_equal(rows[:, 1:].reshape(sheet.shape), sheet)
