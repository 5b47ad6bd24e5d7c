"""The core's glTF 2.0 reader and writer (no bpy): shared assets, round trips, the Khronos validator, and the parts
of the format the assets do not use (sparse and quantized accessors, strides, several skins, more than four
influences, morph channels, required extensions, bad input naming its JSON path)."""

from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest
from test_dfly import build_model

from dragonfly_addon.core import (
    AnimatedModel,
    Channel,
    DragonflyFormatError,
    Geometry,
    Interpolation,
    Material,
    Skeleton,
    Take,
    Track,
    pose_palette,
    sample,
    skin,
)
from dragonfly_addon.core.formats import FORMATS, read_model, write_model
from dragonfly_addon.core.formats.gltf import GltfWarning, load_gltf, load_gltf_bytes, write_gltf
from dragonfly_addon.core.formats.gltf.writer import build, glb_bytes

ASSETS = Path(__file__).resolve().parents[2] / ".." / "shared" / "assets" / "gltf"
VALIDATOR = os.environ.get("DRAGONFLY_GLTF_VALIDATOR") or shutil.which("gltf_validator") or \
    ("/work/main/.tools/bin/gltf_validator" if Path("/work/main/.tools/bin/gltf_validator").exists() else None)
EXPECTED = {"CesiumMan.glb": (19, 3273, 4672), "RiggedFigure.glb": (19, 370, 256), "RiggedSimple.glb": (2, 160, 188),
            "SimpleSkin.gltf": (2, 10, 8)}


def assets():
    if not ASSETS.is_dir():
        return [pytest.param(None, marks=pytest.mark.skip(reason=f"shared assets not found at {ASSETS}"))]
    return [pytest.param(p, id=str(p.relative_to(ASSETS))) for p in sorted(ASSETS.rglob("*.gl*"))]


def validate(path: Path) -> dict:
    if VALIDATOR is None:
        pytest.skip("Khronos gltf_validator not found (set DRAGONFLY_GLTF_VALIDATOR)")
    report_path = path.with_suffix(".report.json")
    with open(report_path, "w") as stream:  # a file, not a pipe: the validator's node script may cut a pipe short
        subprocess.run([VALIDATOR, str(path)], stdout=stream, check=False, timeout=120)
    return json.loads(report_path.read_text())["issues"]


def png(width: int = 2, height: int = 2) -> bytes:
    """A real (decodable) RGB PNG, for the validator checks embedded images."""
    import zlib

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    rows = b"".join(b"\0" + bytes([200, 30, 30]) * width for _ in range(height))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""))


def build_valid_model(**kwargs) -> AnimatedModel:
    """test_dfly's model with its fake image bytes replaced by a real PNG."""
    model = build_model(**kwargs)
    for material in model.materials:
        if material.image:
            material.image = png()
    return model


def skinned(model: AnimatedModel, time: float) -> np.ndarray:
    take = model.takes[0]
    return skin(pose_palette(sample(take, model.skeleton, time), model.skeleton), model.geometry)[0]


def assert_close32(a, b, label):
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    assert a.shape == b.shape, label
    scale = max(1.0, float(np.abs(a).max(initial=0.0)))
    assert np.abs(a - b).max(initial=0.0) <= 4e-7 * scale, label


def assert_models_close32(a: AnimatedModel, b: AnimatedModel) -> None:
    """Equal to float32 (glTF's precision): names, structure and every array; indices exactly."""
    assert a.skeleton.names == b.skeleton.names and np.array_equal(a.skeleton.parents, b.skeleton.parents)
    for field in ("rest_translations", "rest_rotations", "rest_scales", "inverse_bind"):
        assert_close32(getattr(a.skeleton, field), getattr(b.skeleton, field), field)
    for field in ("positions", "normals", "uv0", "uv1", "weights", "extra_weights"):
        x, y = getattr(a.geometry, field), getattr(b.geometry, field)
        assert (x is None) == (y is None), field
        if x is not None:
            assert_close32(x, y, field)
    for field in ("indices", "joints", "extra_joints", "material_indices"):
        assert np.array_equal(getattr(a.geometry, field), getattr(b.geometry, field)), field
    assert [(m.name, m.texture, m.image) for m in a.materials] == [(m.name, m.texture, m.image) for m in b.materials]
    assert [(t.name, t.start, t.duration, t.loop, t.metadata) for t in a.takes] == \
        [(t.name, t.start, t.duration, t.loop, t.metadata) for t in b.takes]
    for ta, tb in zip(a.takes, b.takes):
        assert [t.bone for t in ta.tracks] == [t.bone for t in tb.tracks]
        for ka, kb in zip(ta.tracks, tb.tracks):
            assert [n for n, _ in ka.channels()] == [n for n, _ in kb.channels()]
            for (name, ca), (_, cb) in zip(ka.channels(), kb.channels()):
                assert ca.interpolation == cb.interpolation and np.array_equal(ca.times, cb.times), name
                assert_close32(ca.values, cb.values, f"{ta.name}/{ka.bone}/{name}")


# ----------------------------------------------------------------------------------------------------- assets


@pytest.mark.parametrize("path", assets())
def test_assets_read(path):
    model = read_model(path)
    bones, vertices, triangles = EXPECTED[path.name]
    g = model.geometry
    assert (model.skeleton.bone_count, g.vertex_count, g.triangle_count) == (bones, vertices, triangles)
    assert len(model.takes) == 1 and model.takes[0].duration > 0
    # the rest mesh is the bind mesh: skinning the rest pose leaves it (to float32 of the matrices)
    from dragonfly_addon.core import LocalPose
    rest = skin(pose_palette(LocalPose.rest(model.skeleton), model.skeleton), g)[0]
    diagonal = np.linalg.norm(g.positions.max(0) - g.positions.min(0))
    assert np.abs(rest - g.positions).max() < 1e-6 * diagonal
    assert FORMATS[path.suffix.lower()].up_axis == "Y"


def test_cesium_man_texture_is_embedded():
    path = ASSETS / "CesiumMan" / "CesiumMan.glb"
    if not path.exists():
        pytest.skip("CesiumMan absent")
    material = read_model(path).materials[0]
    assert material.image[:3] == b"\xff\xd8\xff" and material.texture.endswith(".jpg")
    assert len(material.image) == 209908


@pytest.mark.parametrize("path", assets())
@pytest.mark.parametrize("extension", [".glb", ".gltf"])
def test_asset_round_trip_and_validator(path, extension, tmp_path):
    model = read_model(path)
    out = tmp_path / ("copy" + extension)
    write_model(model, out)
    issues = validate(out)
    assert issues["numErrors"] == 0, issues["messages"][:5]
    back = read_model(out)
    for time in (0.0, model.takes[0].duration * 0.37, model.takes[0].duration):
        assert_close32(skinned(model, time), skinned(back, time), f"skinned at {time}")
    again = tmp_path / ("again" + extension)
    write_model(back, again)
    assert_models_close32(back, read_model(again))


# ----------------------------------------------------------------------------------------------------- round trips


def test_generated_model_round_trip(tmp_path):
    """core -> glb -> core equals to float32, and a second trip is bit for bit."""
    model = build_valid_model(vertices=60, bones=6)
    out = tmp_path / "model.glb"
    write_gltf(model, out)
    assert validate(out)["numErrors"] == 0
    back = read_model(out)
    assert back.skeleton.names == model.skeleton.names
    for field in ("rest_translations", "rest_scales", "inverse_bind"):
        assert_close32(getattr(model.skeleton, field), getattr(back.skeleton, field), field)
    g, h = model.geometry, back.geometry
    for field in ("positions", "normals", "uv0", "uv1"):
        if getattr(g, field) is not None:
            expected = getattr(g, field)
            if field == "normals":
                expected = expected / np.linalg.norm(expected, axis=1, keepdims=True)
            assert_close32(expected, getattr(h, field), field)
    # triangles come back grouped by material (one primitive each), in their order within each material
    order = np.argsort(g.material_indices[g.indices[:, 0]], kind="stable")
    assert np.array_equal(g.indices[order], h.indices) and np.array_equal(g.material_indices, h.material_indices)
    for time in (0.1, 0.5):  # weights: repeated joints of a vertex are merged (glTF forbids them), same skinning
        assert_close32(skinned(model, time), skinned(back, time), f"skinned at {time}")
    assert [m.name for m in back.materials] == [m.name for m in model.materials]
    for a, b in zip(model.materials, back.materials):
        assert (a.ambient, a.specular, a.texture, a.image) == (b.ambient, b.specular, b.texture, b.image)
    for a, b in zip(model.takes, back.takes):
        assert (a.name, a.start, a.duration, a.loop) == (b.name, b.start, b.duration, b.loop)
        times = np.linspace(a.start, a.end, 23)
        assert_close32(sample(a, model.skeleton, times).rotations * np.sign(
            np.sum(sample(a, model.skeleton, times).rotations * sample(b, back.skeleton, times).rotations, -1,
                   keepdims=True)), sample(b, back.skeleton, times).rotations, f"take {a.name}")
    again = tmp_path / "again.glb"
    write_gltf(back, again)
    assert_models_close32(back, read_model(again))


def test_unweighted_vertices_stay_put_and_more_than_four_influences(tmp_path):
    model = build_valid_model(vertices=30, bones=6)
    g = model.geometry
    validate_out = tmp_path / "plain.glb"
    write_gltf(model, validate_out)
    joints = np.tile(np.arange(6) % 6, (30, 1))[:, :4]
    extra_j = np.tile([4, 5, 0, 0], (30, 1))
    weights = np.full((30, 4), 0.15)
    extra_w = np.tile([0.2, 0.2, 0.0, 0.0], (30, 1))
    weights[:3] = 0.0
    extra_w[:3] = 0.0
    geometry = Geometry(g.positions, g.indices, g.normals, g.uv0, None, joints, weights, extra_j, extra_w,
                        g.material_indices)
    model = AnimatedModel(model.skeleton, geometry, model.materials, model.takes, name="many")
    out = tmp_path / "many.glb"
    write_gltf(model, out)
    assert validate(out)["numErrors"] == 0
    back = read_model(out)
    assert back.skeleton.names == model.skeleton.names  # the static rest joint is not a bone
    assert back.geometry.extra_joints.shape == (30, 4)
    for time in (0.0, 0.4):
        assert_close32(skinned(model, time), skinned(back, time), "skinned")
    assert np.array_equal(skinned(back, 0.4)[:3], back.geometry.positions[:3])


def test_cubic_step_and_nearest_channels(tmp_path):
    skeleton = Skeleton(["root", "arm"], [-1, 0], rest_translations=[[0, 0, 0], [0, 1, 0]])
    times = np.array([0.0, 0.5, 1.0, 2.0])
    rotations = np.array([[0, 0, 0, 1], [0, 0, 0.3826834, 0.9238795], [0, 0, 0.7071068, 0.7071068], [0, 0, 1, 0]])
    tangent = np.full((4, 3), 0.25)
    take = Take("mixed", [
        Track("root", translation=Channel(times, np.cumsum(np.ones((4, 3)), 0), Interpolation.CUBICSPLINE,
                                          tangent, -tangent),
              rotation=Channel(times, rotations, Interpolation.STEP)),
        Track("arm", scale=Channel(times, 1 + np.arange(12.0).reshape(4, 3) / 10, Interpolation.NEAREST))])
    model = AnimatedModel(skeleton, takes=[take], name="channels")
    out = tmp_path / "channels.gltf"
    write_gltf(model, out)
    assert validate(out)["numErrors"] == 0
    back = read_model(out)
    probe = np.linspace(-0.1, 2.3, 97) + 0.0013  # off the NEAREST midpoints (ties)
    a, b = sample(take, skeleton, probe), sample(back.takes[0], back.skeleton, probe)
    assert_close32(a.translations, b.translations, "cubic translation")
    assert_close32(a.rotations, b.rotations, "step rotation")
    assert_close32(a.scales, b.scales, "nearest scale as step")
    document = json.loads(out.read_text())
    assert {s["interpolation"] for s in document["animations"][0]["samplers"]} == {"CUBICSPLINE", "STEP"}


def _angles(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return 2.0 * np.arccos(np.clip(np.abs(np.einsum("...i,...i->...", a, b)), 0.0, 1.0))


@pytest.mark.parametrize("tolerance", [1e-4, 1e-6])
def test_cubic_channels_written_as_linear_keys_within_the_tolerance(tmp_path, tolerance):
    """``cubic_tolerance``: CUBICSPLINE channels become LINEAR keys that glTF plays (slerp, lerp) within the
    tolerance of the core's curve: a component-wise linear quaternion path (Blender's LINEAR rule, as the bridge
    holds it) over wide segments, and a cubic translation; the channel's own keys are among the written ones."""
    skeleton = Skeleton(["root", "arm"], [-1, 0], rest_translations=[[0, 0, 0], [0, 1, 0]])
    times = np.array([0.0, 1.25, 1.5, 3.0])
    keys = np.array([[0, 0, 0, 1.0], [0.6, 0, 0, 0.8], [0.6, 0.3, 0, 0.74], [0, 0.8, 0.1, 0.59]])
    keys /= np.linalg.norm(keys, axis=1, keepdims=True)
    slopes = np.diff(keys, axis=0) / np.diff(times)[:, None]
    nlerp = Channel(times, keys, Interpolation.CUBICSPLINE, np.concatenate([slopes[:1], slopes]),
                    np.concatenate([slopes, slopes[-1:]]))
    tangents = np.array([[0.0, 2, 0], [1, -1, 0], [0, 0, 3], [0.5, 0.5, 0.5]])
    moved = Channel(times, np.cumsum(np.ones((4, 3)), 0), Interpolation.CUBICSPLINE, tangents, -tangents)
    take = Take("wide", [Track("root", translation=moved), Track("arm", rotation=nlerp)])
    model = AnimatedModel(skeleton, takes=[take], name="cubic")
    out = tmp_path / "linear.glb"
    write_gltf(model, out, cubic_tolerance=tolerance)
    assert validate(out)["numErrors"] == 0
    back = read_model(out)
    written = {t.bone: t for t in back.takes[0].tracks}
    for channel in (written["root"].translation, written["arm"].rotation):
        assert channel.interpolation == Interpolation.LINEAR and channel.key_count > 4
        assert np.isin(times.astype(np.float32), channel.times.astype(np.float32)).all()
    probe = np.linspace(0.0, 3.0, 3001)
    a, b = sample(take, skeleton, probe), sample(back.takes[0], back.skeleton, probe)
    assert _angles(a.rotations[:, 1], b.rotations[:, 1]).max() <= tolerance + 1e-6  # float32 keys
    height = skeleton.height()
    assert np.linalg.norm(a.translations[:, 0] - b.translations[:, 0], axis=1).max() <= tolerance * height + 1e-5
    # without the option the same model keeps its CUBICSPLINE channels as they are
    write_gltf(model, tmp_path / "exact.glb")
    again = read_model(tmp_path / "exact.glb").takes[0]
    assert {c.interpolation for t in again.tracks for _, c in t.channels()} == {Interpolation.CUBICSPLINE}
    with pytest.raises(DragonflyFormatError, match="cubic_tolerance must be a positive number"):
        write_gltf(model, tmp_path / "bad.glb", cubic_tolerance=0.0)
    assert not (tmp_path / "bad.glb").exists()


def _animated_file(change) -> bytes:
    """A written model with a take whose samplers share their key times, changed by ``change(document, blob)``."""
    skeleton = Skeleton(["root", "arm"], [-1, 0], rest_translations=[[0, 0, 0], [0, 1, 0]])
    times = np.array([0.0, 0.5, 1.0])
    turns = np.array([[0, 0, 0, 1.0], [0, 0, 0.38268343, 0.92387953], [0, 0, 0.70710678, 0.70710678]])
    take = Take("walk", [Track("root", translation=Channel(times, np.arange(9.0).reshape(3, 3)), rotation=Channel(
        times, turns)), Track("arm", rotation=Channel(times, turns[::-1]))])
    document, blob = build(AnimatedModel(skeleton, takes=[take], name="animated"))
    samplers = document["animations"][0]["samplers"]
    for sampler in samplers:  # as exporters often write them: one key-times accessor for every sampler
        sampler["input"] = samplers[0]["input"]
    blob = bytearray(blob)
    change(document, blob)
    return glb_bytes(document, bytes(blob))


def _sampler_accessor(document, sampler: int, key: str) -> tuple[int, int]:
    """(accessor index, its first byte in the blob) of a sampler's input or output."""
    index = document["animations"][0]["samplers"][sampler][key]
    accessor = document["accessors"][index]
    return index, document["bufferViews"][accessor["bufferView"]].get("byteOffset", 0) + accessor.get("byteOffset", 0)


def test_animation_keys_read_in_one_batch_name_their_accessor():
    """The batched read of an animation's keys keeps the per-accessor errors: a non-finite value, a times accessor
    of the wrong type (shared by several samplers), key times that go back, a count beyond the buffer view."""
    back = load_gltf_bytes(_animated_file(lambda d, b: None))[0].takes[0]
    shared = {id(c.times) for t in back.tracks for _, c in t.channels()}
    assert len(shared) == 1  # one key-times accessor, read once, one array for every channel

    def nan_value(document, blob):
        index, at = _sampler_accessor(document, 1, "output")
        struct.pack_into("<f", blob, at + 4 * 5, float("nan"))  # element 1 (VEC4), component 1
        nan_value.index = index
    data = _animated_file(nan_value)
    with pytest.raises(DragonflyFormatError, match=f"/accessors/{nan_value.index}: element 1 is not finite"):
        load_gltf_bytes(data)

    def wrong_type(document, blob):
        document["animations"][0]["samplers"][2]["input"] = document["animations"][0]["samplers"][0]["output"]
    with pytest.raises(DragonflyFormatError, match=r"/accessors/\d+/type: VEC3 where /animations/0/samplers/2/input"):
        load_gltf_bytes(_animated_file(wrong_type))

    def backwards(document, blob):
        _, at = _sampler_accessor(document, 0, "input")
        struct.pack_into("<f", blob, at + 8, 0.25)  # the third key time before the second
    with pytest.raises(DragonflyFormatError, match=r"/animations/0: .*key times must be strictly increasing; key #2"):
        load_gltf_bytes(_animated_file(backwards))

    def too_many(document, blob):
        index, _ = _sampler_accessor(document, 2, "output")
        document["accessors"][index]["count"] = 10 ** 6
        too_many.index = index
    data = _animated_file(too_many)
    with pytest.raises(DragonflyFormatError, match=f"/accessors/{too_many.index}/count"):
        load_gltf_bytes(data)


def test_write_is_atomic(tmp_path):
    out = tmp_path / "keep.glb"
    out.write_bytes(b"old")
    bad = build_model()
    bad.takes[0].tracks[0].rotation.times[1] = bad.takes[0].tracks[0].rotation.times[0] + 1e-12
    with pytest.raises(DragonflyFormatError, match="float32"):
        write_gltf(bad, out)
    assert out.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["keep.glb"]


# ------------------------------------------------------------------------------ hand-made files: accessor features


def _gltf(buffers: dict, document: dict) -> bytes:
    blob = bytearray()
    views = []
    for data in buffers:
        while len(blob) % 4:
            blob.append(0)
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(data)})
        blob.extend(data)
    document = {"asset": {"version": "2.0"}, "buffers": [{"byteLength": len(blob)}], "bufferViews": views,
                **document}
    for extra in document.pop("_views", []):
        views[extra[0]].update(extra[1])
    return glb_bytes(document, bytes(blob))


def _triangle_file(position_bytes: bytes, position_accessor: dict, extra=None, sparse=None) -> bytes:
    """One skinned triangle on two joints; position accessor and views given by the caller."""
    joints = np.array([[0, 0, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0]], np.uint8).tobytes()
    weights = np.array([[1, 0, 0, 0]] * 3, np.float32).tobytes()
    ibm = np.stack([np.eye(4), np.linalg.inv(np.array([[1, 0, 0, 0], [0, 1, 0, 1], [0, 0, 1, 0], [0, 0, 0, 1.0]]))]
                   ).transpose(0, 2, 1).astype(np.float32).tobytes()
    times = np.array([0.0, 1.0], np.float32).tobytes()
    rotations = np.array([[0, 0, 0, 1], [0, 0, 0.7071068, 0.7071068]], np.float32).tobytes()
    weights_anim = np.array([0.0, 1.0], np.float32).tobytes()
    buffers = [position_bytes, joints, weights, ibm, times, rotations, weights_anim] + (extra or [])
    accessors = [position_accessor,
                 {"bufferView": 1, "componentType": 5121, "count": 3, "type": "VEC4"},
                 {"bufferView": 2, "componentType": 5126, "count": 3, "type": "VEC4"},
                 {"bufferView": 3, "componentType": 5126, "count": 2, "type": "MAT4"},
                 {"bufferView": 4, "componentType": 5126, "count": 2, "type": "SCALAR", "min": [0], "max": [1]},
                 {"bufferView": 5, "componentType": 5126, "count": 2, "type": "VEC4"},
                 {"bufferView": 6, "componentType": 5126, "count": 2, "type": "SCALAR"}]
    document = {
        "scene": 0, "scenes": [{"nodes": [0, 2]}],
        "nodes": [{"name": "hip", "children": [1], "matrix": [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]},
                  {"name": "knee", "translation": [0, 1, 0]},
                  {"name": "mesh", "mesh": 0, "skin": 0}],
        "skins": [{"joints": [0, 1], "inverseBindMatrices": 3}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "JOINTS_0": 1, "WEIGHTS_0": 2}}],
                    "weights": [0.0]}],
        "accessors": accessors,
        "animations": [{"name": "bend", "samplers": [{"input": 4, "output": 5}, {"input": 4, "output": 6}],
                        "channels": [{"sampler": 0, "target": {"node": 1, "path": "rotation"}},
                                     {"sampler": 1, "target": {"node": 2, "path": "weights"}}]}],
    }
    if sparse:
        document["_views"] = sparse
    return _gltf(buffers, document)


POSITIONS = np.array([[0, 0, 0], [1, 1, 0], [0, 1.5, 0]], np.float32)


def _read(data: bytes):
    with pytest.warns(GltfWarning, match="morph-target weights"):
        return load_gltf_bytes(data)


def test_plain_triangle_and_morph_channel_reported():
    model, report = _read(_triangle_file(POSITIONS.tobytes(), {"bufferView": 0, "componentType": 5126, "count": 3,
                                                               "type": "VEC3", "min": [0, 0, 0], "max": [1, 1.5, 0]}))
    assert np.allclose(model.geometry.positions, POSITIONS)
    assert any("/animations/0/channels/1" in line for line in report.warnings)
    assert model.takes[0].metadata["skipped"] == report.warnings
    bent = skinned(model, 1.0)
    assert np.allclose(bent[1], [0, 2, 0]) and np.allclose(bent[2], [-0.5, 1, 0], atol=1e-6)


def test_byte_stride_interleaved_positions():
    interleaved = np.zeros((3, 5), np.float32)
    interleaved[:, :3] = POSITIONS
    data = _triangle_file(interleaved.tobytes(), {"bufferView": 0, "componentType": 5126, "count": 3,
                                                  "type": "VEC3"}, sparse=[(0, {"byteStride": 20})])
    assert np.allclose(_read(data)[0].geometry.positions, POSITIONS)


def test_quantized_normalized_positions():
    quantized = np.round(POSITIONS / 1.5 * 32767).astype(np.int16)
    padded = np.zeros((3, 4), np.int16)
    padded[:, :3] = quantized
    data = _triangle_file(padded.tobytes(), {"bufferView": 0, "componentType": 5122, "normalized": True,
                                             "count": 3, "type": "VEC3"}, sparse=[(0, {"byteStride": 8})])
    positions = _read(data)[0].geometry.positions
    assert np.allclose(positions * 1.5, POSITIONS, atol=1e-4)


def test_sparse_positions_without_buffer_view():
    indices = np.array([1, 2], np.uint16).tobytes()
    values = POSITIONS[1:].tobytes()
    accessor = {"componentType": 5126, "count": 3, "type": "VEC3",
                "sparse": {"count": 2, "indices": {"bufferView": 7, "componentType": 5123},
                           "values": {"bufferView": 8}}}
    data = _triangle_file(b"\0" * 4, accessor, extra=[indices, values])
    assert np.allclose(_read(data)[0].geometry.positions, POSITIONS)


def _mutated(change) -> bytes:
    data = _triangle_file(POSITIONS.tobytes(), {"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3"})
    length = struct.unpack_from("<I", data, 12)[0]
    document = json.loads(data[20:20 + length])
    change(document)
    blob_at = 20 + length
    return glb_bytes(document, data[blob_at + 8:])


@pytest.mark.parametrize("change, words", [
    (lambda d: d["accessors"][0].update(count=12), "/accessors/0/count"),
    (lambda d: d["accessors"][0].update(count=10 ** 12), "/accessors/0/count"),
    (lambda d: d["accessors"][3].update(type="MAT3"), "/accessors/3/type"),
    (lambda d: d["bufferViews"][2].update(byteLength=10 ** 9), "/bufferViews/2"),
    (lambda d: d["nodes"][1].update(children=[0]), "cycle"),
    (lambda d: d["meshes"][0]["primitives"][0].update(indices=99), "/meshes/0/primitives/0/indices"),
    (lambda d: d.update(extensionsRequired=["KHR_draco_mesh_compression"]), "KHR_draco_mesh_compression"),
    (lambda d: d.update(extensionsRequired=["EXT_meshopt_compression"]), "EXT_meshopt_compression"),
    (lambda d: d["animations"][0]["samplers"][0].update(interpolation="SMOOTH"), "/animations/0/samplers/0"),
    (lambda d: d["asset"].update(version="1.0"), "/asset/version"),
    (lambda d: d["skins"][0].update(joints=[0, 7]), "/skins/0/joints/1"),
])
def test_bad_input_names_the_json_path(change, words):
    with pytest.raises(DragonflyFormatError, match=words.replace("/", "/").replace(".", r"\.")):
        load_gltf_bytes(_mutated(change))


def test_truncated_glb_names_the_byte_offset():
    data = _triangle_file(POSITIONS.tobytes(), {"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3"})
    with pytest.raises(DragonflyFormatError, match="byte 8: GLB length"):
        load_gltf_bytes(data[:-10])


def test_external_buffer_and_missing_file(tmp_path):
    model = build_model(vertices=12, bones=3)
    document, blob = build(model)
    (tmp_path / "data.bin").write_bytes(blob)
    document["buffers"][0]["uri"] = "data.bin"
    (tmp_path / "split.gltf").write_text(json.dumps(document))
    back, _ = load_gltf(tmp_path / "split.gltf")
    assert back.geometry.vertex_count == 12
    (tmp_path / "data.bin").unlink()
    with pytest.raises(DragonflyFormatError, match="/buffers/0/uri: cannot read 'data.bin'"):
        load_gltf(tmp_path / "split.gltf")


def test_two_skins_merge_on_one_skeleton(tmp_path):
    """Two meshes with their own skins over shared joints (the second bound in another space) -> one skeleton."""
    model = build_model(vertices=20, bones=4)
    document, blob = build(model)
    mesh = document["meshes"][0]
    document["meshes"].append(json.loads(json.dumps(mesh)))
    skin = dict(document["skins"][0])
    ibm = np.frombuffer(blob, np.float32, 16 * 4, document["bufferViews"][document["accessors"][
        skin["inverseBindMatrices"]]["bufferView"]]["byteOffset"]).reshape(4, 4, 4).transpose(0, 2, 1)
    shift = np.eye(4)
    shift[:3, 3] = (0.0, 2.0, 0.0)
    moved = (ibm.astype(np.float64) @ np.linalg.inv(shift)).astype(np.float32)
    offset = len(blob)
    blob = blob + moved.transpose(0, 2, 1).tobytes()
    document["bufferViews"].append({"buffer": 0, "byteOffset": offset, "byteLength": 256})
    document["accessors"].append({"bufferView": len(document["bufferViews"]) - 1, "componentType": 5126,
                                  "count": 4, "type": "MAT4"})
    skin["inverseBindMatrices"] = len(document["accessors"]) - 1
    document["skins"].append(skin)
    document["buffers"][0]["byteLength"] = len(blob)
    document["nodes"].append({"name": "second", "mesh": 1, "skin": 1})
    document["scenes"][0]["nodes"].append(len(document["nodes"]) - 1)
    both, _ = load_gltf_bytes(glb_bytes(document, blob))
    assert both.skeleton.names == model.skeleton.names and both.geometry.vertex_count == 40
    ours = skinned(model, 0.3)
    merged = skinned(both, 0.3)
    assert_close32(merged[:20], ours, "first skin")
    # the second skin binds 2 up: its vertices deform as the first skin's vertices 2 lower
    assert np.abs(merged[20:] - skinned(AnimatedModel(model.skeleton, Geometry(
        model.geometry.positions - (0, 2, 0), model.geometry.indices, joints=model.geometry.joints,
        weights=model.geometry.weights), takes=model.takes), 0.3)).max() < 1e-5


def test_materials_base_colour_and_default(tmp_path):
    model = build_model(vertices=12, bones=3)
    model.materials[0] = Material("red", diffuse=(1.0, 0.0, 0.0, 0.5), image=png(),
                                  texture="red.png")
    out = tmp_path / "m.glb"
    write_gltf(model, out)
    back = read_model(out).materials[0]
    assert back.diffuse == (1.0, 0.0, 0.0, 0.5) and back.image == model.materials[0].image
    assert back.texture == "red.png"
