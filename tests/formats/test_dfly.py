"""Round trips of the .dfly binary model: every array bit for bit, names, modes, materials, takes."""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np
import pytest

from dragonfly_addon import core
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
    dfly,
)
from dragonfly_addon.core.formats.dfly.sections import _SectionReader as SectionReader
from dragonfly_addon.core.transforms import quat_normalize

ASSETS = Path(__file__).resolve().parents[2] / ".." / "shared" / "assets"


# ----------------------------------------------------------------------------------------------------- builders


def build_skeleton(bones: int = 5, seed: int = 0) -> Skeleton:
    """A forest: bone 0 and bone ``bones - 1`` are roots, the rest a chain, with random rest TRS."""
    rng = np.random.default_rng(seed)
    parents = [-1] + list(range(bones - 2)) + ([-1] if bones > 1 else [])
    parents = parents[:bones]
    return Skeleton([f"bone_{i}" for i in range(bones)], parents,
                    rest_translations=rng.normal(size=(bones, 3)),
                    rest_rotations=quat_normalize(rng.normal(size=(bones, 4))),
                    rest_scales=rng.uniform(0.9, 1.1, size=(bones, 3)))


def build_geometry(vertices: int, bones: int, seed: int = 0, uvs: bool = True, normals: bool = True,
                   extra: bool = False, materials: int = 2) -> Geometry:
    rng = np.random.default_rng(seed)
    joints = rng.integers(0, bones, size=(vertices, 4))
    weights = rng.uniform(0, 1, size=(vertices, 4))
    kwargs = {}
    if extra:
        kwargs = {"extra_joints": rng.integers(0, bones, size=(vertices, 4)),
                  "extra_weights": rng.uniform(0, 1, size=(vertices, 4))}
    return Geometry(positions=rng.normal(size=(vertices, 3)),
                    indices=rng.integers(0, max(vertices, 1), size=(max(vertices - 2, 0), 3)),
                    normals=_unit(rng.normal(size=(vertices, 3))) if normals else None,
                    uv0=rng.uniform(size=(vertices, 2)) if uvs else None,
                    uv1=rng.uniform(size=(vertices, 2)) if uvs else None,
                    joints=joints, weights=weights, material_indices=rng.integers(0, max(materials, 1), vertices),
                    **kwargs)


def _unit(vectors: np.ndarray) -> np.ndarray:
    return vectors / np.linalg.norm(vectors, axis=-1, keepdims=True)


def build_channel(rng, width: int, keys: int, mode: Interpolation, rotation: bool = False) -> Channel:
    times = np.cumsum(rng.uniform(0.01, 0.1, size=keys))
    values = rng.normal(size=(keys, width))
    if rotation:
        values = quat_normalize(values)
    tangents = {}
    if mode == Interpolation.CUBICSPLINE:
        tangents = {"in_tangents": rng.normal(size=(keys, width)), "out_tangents": rng.normal(size=(keys, width))}
    return Channel(times, values, mode, **tangents)


def build_takes(skeleton: Skeleton, seed: int = 0) -> list[Take]:
    """One take per loop mode; the tracks use every interpolation mode on every channel kind."""
    rng = np.random.default_rng(seed)
    modes = list(Interpolation)
    takes = []
    for t, loop in enumerate(LoopMode):
        tracks = []
        for b, name in enumerate(skeleton.names):
            if b == 1 and t == 0:
                tracks.append(Track(name))  # a track with no channels
                continue
            mode = modes[(b + t) % len(modes)]
            tracks.append(Track(name,
                                translation=build_channel(rng, 3, 3 + b, mode),
                                rotation=build_channel(rng, 4, 2 + b, modes[(b + t + 1) % len(modes)], True),
                                scale=build_channel(rng, 3, 1 + b, modes[(b + t + 2) % len(modes)])
                                if b % 2 == 0 else None))
        takes.append(Take(f"take_{loop.name.lower()}", tracks, start=0.125 * t, loop=loop,
                          metadata={"index": t, "source": "test", "nested": {"ok": [1, 2.5, None]}}))
    return takes


def build_materials() -> list[Material]:
    return [Material("skin", ambient=(0.1, 0.2, 0.3), diffuse=(0.4, 0.5, 0.6, 0.7), specular=(0.8, 0.9, 1.0),
                     specular_power=12.5, texture="skin.png", image=b"\x89PNG\r\n\x1a\n fake image bytes"),
            Material("cloth", texture="cloth.jpg"),
            Material("empty image", image=b"")]


def build_model(vertices: int = 40, bones: int = 5, seed: int = 0, **geometry) -> AnimatedModel:
    skeleton = build_skeleton(bones, seed)
    materials = build_materials()
    return AnimatedModel(skeleton, build_geometry(vertices, bones, seed, materials=len(materials), **geometry),
                         materials, build_takes(skeleton, seed), name="test model")


# ----------------------------------------------------------------------------------------------------- comparing


def assert_bits_equal(a, b, label: str) -> None:
    if a is None or b is None:
        assert a is None and b is None, f"{label}: {a!r} vs {b!r}"
        return
    a, b = np.asarray(a), np.asarray(b)
    assert a.dtype == b.dtype and a.shape == b.shape, f"{label}: {a.dtype}{a.shape} vs {b.dtype}{b.shape}"
    assert a.tobytes() == b.tobytes(), f"{label}: values differ"


def assert_models_equal(a: AnimatedModel, b: AnimatedModel) -> None:
    assert a.name == b.name
    sa, sb = a.skeleton, b.skeleton
    assert sa.names == sb.names
    for field in ("parents", "rest_translations", "rest_rotations", "rest_scales", "inverse_bind"):
        assert_bits_equal(getattr(sa, field), getattr(sb, field), f"skeleton.{field}")
    assert (a.geometry is None) == (b.geometry is None)
    if a.geometry is not None:
        for field in ("positions", "indices", "normals", "uv0", "uv1", "joints", "weights", "extra_joints",
                      "extra_weights", "material_indices"):
            assert_bits_equal(getattr(a.geometry, field), getattr(b.geometry, field), f"geometry.{field}")
    assert len(a.materials) == len(b.materials)
    for ma, mb in zip(a.materials, b.materials):
        for field in ("name", "ambient", "diffuse", "specular", "specular_power", "texture", "image"):
            va, vb = getattr(ma, field), getattr(mb, field)
            assert va == vb and type(va) is type(vb), f"material {ma.name!r} {field}: {va!r} vs {vb!r}"
        assert_bits_equal(np.array(ma.ambient + ma.diffuse + ma.specular + (ma.specular_power,)),
                          np.array(mb.ambient + mb.diffuse + mb.specular + (mb.specular_power,)), "material floats")
    assert [t.name for t in a.takes] == [t.name for t in b.takes]
    for ta, tb in zip(a.takes, b.takes):
        assert_bits_equal(np.array([ta.start, ta.duration]), np.array([tb.start, tb.duration]), f"take {ta.name}")
        assert ta.loop == tb.loop and isinstance(tb.loop, LoopMode)
        assert ta.metadata == tb.metadata
        assert [t.bone for t in ta.tracks] == [t.bone for t in tb.tracks]
        for ka, kb in zip(ta.tracks, tb.tracks):
            for kind in ("translation", "rotation", "scale"):
                ca, cb = getattr(ka, kind), getattr(kb, kind)
                assert (ca is None) == (cb is None), f"{ta.name}/{ka.bone}/{kind} presence"
                if ca is None:
                    continue
                assert ca.interpolation == cb.interpolation and isinstance(cb.interpolation, Interpolation)
                for field in ("times", "values", "in_tangents", "out_tangents"):
                    assert_bits_equal(getattr(ca, field), getattr(cb, field), f"{ta.name}/{ka.bone}/{kind}.{field}")


# ----------------------------------------------------------------------------------------------------- tests


def test_exports_from_core():
    assert core.save is dfly.save and core.load is dfly.load


def test_round_trip_full_model(tmp_path):
    model = build_model(extra=True)
    path = tmp_path / "model.dfly"
    core.save(model, path)
    assert_models_equal(model, core.load(path))
    assert_models_equal(model, dfly.loads(dfly.dumps(model)))
    assert path.read_bytes() == dfly.dumps(model)


def test_round_trip_without_uvs_or_normals():
    model = build_model(uvs=False, normals=False)
    loaded = dfly.loads(dfly.dumps(model))
    assert loaded.geometry.uv0 is None and loaded.geometry.uv1 is None and loaded.geometry.normals is None
    assert loaded.geometry.extra_joints is None and loaded.geometry.extra_weights is None
    assert_models_equal(model, loaded)


def test_round_trip_uv0_only():
    model = build_model()
    model.geometry.uv1 = None
    loaded = dfly.loads(dfly.dumps(model))
    assert loaded.geometry.uv0 is not None and loaded.geometry.uv1 is None
    assert_models_equal(model, loaded)


def test_round_trip_without_geometry():
    skeleton = build_skeleton(7, seed=3)
    model = AnimatedModel(skeleton, None, [], build_takes(skeleton, 3), name="mocap")
    loaded = dfly.loads(dfly.dumps(model))
    assert loaded.geometry is None and loaded.materials == []
    assert_models_equal(model, loaded)


def test_round_trip_empty_geometry_stays_geometry():
    skeleton = build_skeleton(2)
    empty = Geometry(positions=np.zeros((0, 3)), indices=np.zeros((0, 3), int))
    model = AnimatedModel(skeleton, empty, [], [])
    loaded = dfly.loads(dfly.dumps(model))
    assert loaded.geometry is not None and loaded.geometry.vertex_count == 0
    assert_models_equal(model, loaded)


def test_round_trip_single_bone_no_takes():
    model = AnimatedModel(Skeleton(["only"], [-1]), None, [], [], name="")
    assert_models_equal(model, dfly.loads(dfly.dumps(model)))


def test_every_interpolation_and_loop_mode_is_exercised():
    model = build_model()
    modes = {c.interpolation for t in model.takes for k in t.tracks for _, c in k.channels()}
    assert modes == set(Interpolation)
    assert {t.loop for t in model.takes} == set(LoopMode)
    loaded = dfly.loads(dfly.dumps(model))
    assert_models_equal(model, loaded)
    times = np.linspace(-1.0, 3.0, 57)
    for a, b in zip(model.takes, loaded.takes):
        pa, pb = core.sample(a, model.skeleton, times), core.sample(b, loaded.skeleton, times)
        for field in ("translations", "rotations", "scales"):
            assert_bits_equal(getattr(pa, field), getattr(pb, field), f"sampled {a.name} {field}")


def test_rotation_keys_keep_their_bits_although_renormalising_would_move_them():
    rng = np.random.default_rng(11)
    keys = quat_normalize(rng.normal(size=(200, 4)))
    assert (quat_normalize(keys) != keys).any()  # otherwise this test proves nothing
    skeleton = Skeleton(["a"], [-1])
    take = Take("spin", [Track("a", rotation=Channel(np.arange(200) / 30.0, keys))])
    model = AnimatedModel(skeleton, None, [], [take])
    loaded = dfly.loads(dfly.dumps(model))
    assert_bits_equal(take.tracks[0].rotation.values, loaded.takes[0].tracks[0].rotation.values, "rotations")


def test_materials_image_none_and_empty_are_distinct():
    loaded = dfly.loads(dfly.dumps(build_model()))
    assert loaded.materials[0].image.startswith(b"\x89PNG")
    assert loaded.materials[1].image is None and loaded.materials[1].texture == "cloth.jpg"
    assert loaded.materials[2].image == b""


def test_unicode_names_survive():
    skeleton = Skeleton(["Wurzel", "Knöchel", "手首", "🦋"], [-1, 0, 1, 2])
    take = Take("Schritt – 歩く", [Track("🦋", translation=Channel([0.0], [[1.0, 2.0, 3.0]]))],
                metadata={"note": "ünïcödé ✓"})
    model = AnimatedModel(skeleton, None, [Material("Stoff ✓", texture="tëxture.png")], [take], name="Libelle 🦋")
    assert_models_equal(model, dfly.loads(dfly.dumps(model)))


def test_metadata_with_numpy_values_is_stored_as_json():
    skeleton = Skeleton(["a"], [-1])
    take = Take("t", [], metadata={"fps": np.float64(30.0), "frames": np.int64(12), "axis": np.array([0, 1, 0])})
    loaded = dfly.loads(dfly.dumps(AnimatedModel(skeleton, None, [], [take])))
    assert loaded.takes[0].metadata == {"fps": 30.0, "frames": 12, "axis": [0, 1, 0]}


def test_metadata_that_is_not_json_is_refused_on_save():
    take = Take("t", [], metadata={"object": object()})
    with pytest.raises(DragonflyFormatError, match="take 't': metadata"):
        dfly.dumps(AnimatedModel(Skeleton(["a"], [-1]), None, [], [take]))


def test_loaded_arrays_are_writable_copies_not_views_of_the_file():
    data = bytearray(dfly.dumps(build_model()))
    loaded = dfly.loads(data)
    arrays = [loaded.geometry.positions, loaded.skeleton.inverse_bind,
              loaded.takes[0].tracks[0].translation.times, loaded.takes[0].tracks[0].rotation.values]
    before = [a.copy() for a in arrays]
    data[:] = bytes(len(data))  # the file buffer is gone; the model must not change
    for a, b in zip(arrays, before):
        assert a.flags.writeable and np.array_equal(a, b)


def test_header_and_alignment():
    data = dfly.dumps(build_model())
    magic, version, flags, size, sections, _crc = struct.unpack_from("<8sIIQII", data)
    assert magic == dfly.MAGIC and version == dfly.BASE_VERSION and flags == 0 and size == len(data)
    tags = []
    for i in range(sections):
        tag, _crc, offset, length, count = struct.unpack_from("<4sIQQQ", data, 32 + 32 * i)
        tags.append(tag)
        assert offset % dfly.ALIGN == 0
        if tag in (b"VERT", b"BONE"):  # every array's data starts 16-aligned
            reader = SectionReader(memoryview(data), tag.decode(), offset, offset + length)
            if tag == b"BONE":
                for _ in range(count):
                    reader.string("name")
            while reader.pos < reader.end:
                array = _next_array(reader)
                if array is not None:  # aligned in the file, hence in memory: usable in place, no copy
                    assert reader.last_offset % dfly.ALIGN == 0
                    assert array.flags.aligned and (array.size == 0 or array.ctypes.data % dfly.ALIGN == 0)
    assert tags == [tag for tag in dfly.SECTIONS if tag != b"LAYR"]  # LAYR only when a take has layers


def _next_array(reader):
    """Read the next array record whatever its shape (test helper walking a section)."""
    _code, ndim, _flags = struct.unpack_from("<BBH", reader.data, reader.pos)
    tail = None if ndim == 2 else () if ndim == 1 else (4, 4) if ndim == 3 else None
    return reader.array("array", frozenset(dfly.DTYPES), tail, optional=True)


def test_save_replaces_atomically_and_leaves_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "model.dfly"
    first = build_model(seed=1)
    core.save(first, path)
    original = path.read_bytes()

    def crash(stream, model):
        stream.write(b"half a file")
        raise OSError("disk full")

    monkeypatch.setattr(dfly.writer, "_write", crash)
    with pytest.raises(OSError, match="disk full"):
        core.save(build_model(seed=2), path)
    assert path.read_bytes() == original
    assert os.listdir(tmp_path) == ["model.dfly"]


def test_save_keeps_the_permissions_of_an_existing_file(tmp_path):
    path = tmp_path / "model.dfly"
    path.write_bytes(b"old")
    path.chmod(0o640)
    core.save(build_model(), path)
    assert path.stat().st_mode & 0o777 == 0o640
    assert_models_equal(build_model(), core.load(path))


def test_load_names_the_file_in_errors(tmp_path):
    path = tmp_path / "broken.dfly"
    path.write_bytes(b"nonsense, not a model")
    with pytest.raises(DragonflyFormatError, match="broken.dfly: header section, byte 0: not a .dfly file"):
        core.load(path)


def test_compact_index_types_round_trip_exactly():
    for bones in (3, 300):  # joints fit in u1, then u2
        model = build_model(vertices=600, bones=bones)
        loaded = dfly.loads(dfly.dumps(model))
        assert loaded.geometry.joints.dtype == np.int32 and loaded.geometry.indices.dtype == np.int64
        assert_models_equal(model, loaded)


def test_real_bvh_clip_round_trips():
    from dragonfly_addon.core.formats import bvh
    clips = sorted((ASSETS / "bvh").glob("*.bvh"))
    if not clips:
        pytest.skip(f"no BVH clips in {ASSETS / 'bvh'}")
    for clip in clips:
        model = bvh.read_bvh(clip)
        assert isinstance(model, AnimatedModel)
        loaded = dfly.loads(dfly.dumps(model))
        assert_models_equal(model, loaded)
        assert loaded.skeleton.bone_count > 10 and loaded.takes and loaded.takes[0].key_count > 100


def test_real_directx_model_round_trips():
    from dragonfly_addon.core.formats import directx_x as directx
    path = ASSETS / "x" / "anim_test.x"
    if not path.exists():
        pytest.skip(f"{path} is absent")
    model = directx.read_x(path)
    assert isinstance(model, AnimatedModel)
    assert_models_equal(model, dfly.loads(dfly.dumps(model)))


def test_memory_mapped_load(tmp_path):
    model = build_model(extra=True)
    path = tmp_path / "model.dfly"
    core.save(model, path)
    assert_models_equal(model, core.load(path, memory_map=True))
    broken = tmp_path / "broken.dfly"
    data = bytearray(path.read_bytes())
    struct.pack_into("<d", data, data.index(struct.pack("<d", model.skeleton.inverse_bind[1, 0, 0])), np.nan)
    broken.write_bytes(dfly.reseal(bytes(data)))
    with pytest.raises(DragonflyFormatError, match="broken.dfly: BONE section, byte .*: inverse_bind: non-finite"):
        core.load(broken, memory_map=True)
    empty = tmp_path / "empty.dfly"
    empty.write_bytes(b"")
    with pytest.raises(DragonflyFormatError, match="truncated file: 0 bytes"):
        core.load(empty, memory_map=True)
    path.unlink()  # the mapping was closed: the file can go
