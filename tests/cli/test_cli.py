"""The `dragonfly` command line, run in-process (main(argv)) and as a subprocess (python -m dragonfly_addon.core)."""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_dfly import ASSETS, build_model, build_skeleton, build_takes

from dragonfly_addon import core
from dragonfly_addon.core import AnimatedModel, Channel, DragonflyFormatError, Take, Track, cli, dfly, kernels
from dragonfly_addon.core.bounds import bounding_sphere
from dragonfly_addon.core.offline.reduction import DEFAULT_DISTANCE_FRACTION, key_times, virtual_vertex_error
from dragonfly_addon.core.pose import pose_palette
from dragonfly_addon.core.transforms import quat_normalize


@pytest.fixture
def model_path(tmp_path):
    path = tmp_path / "model.dfly"
    core.save(build_model(vertices=30, bones=5), path)
    return path


def run(*argv: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dragonfly_addon.core", *map(str, argv)], check=False,
                          capture_output=True, text=True, cwd=cwd, timeout=120)


def call(capsys, *argv) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def assert_one_error_line(err: str, pattern: str) -> None:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("dragonfly: error: ") and pattern in lines[0], err
    assert "Traceback" not in err


# ----------------------------------------------------------------------------------------------------- subprocess


def test_help_of_every_subcommand_in_a_subprocess():
    result = run("--help")
    assert result.returncode == 0 and "info" in result.stdout and "validate" in result.stdout
    assert "compress" in result.stdout
    for command in ("info", "skin", "reduce", "compress", "validate"):
        result = run(command, "--help")
        assert result.returncode == 0, result.stderr
        assert f"usage: dragonfly {command}" in result.stdout and "--json" in result.stdout


def test_info_in_a_subprocess_without_bpy(model_path):
    code = ("import sys; sys.modules['bpy'] = None; sys.modules['mathutils'] = None\n"
            "from dragonfly_addon.core.cli import main\n"
            f"sys.exit(main(['info', '--json', {str(model_path)!r}]))")
    result = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    info = json.loads(result.stdout)
    assert info["bones"] == 5 and info["vertices"] == 30


def test_errors_in_a_subprocess_are_one_line(tmp_path, model_path):
    result = run("info", tmp_path / "missing.dfly")
    assert result.returncode == 1 and result.stdout == ""
    assert_one_error_line(result.stderr, "missing.dfly: no such file")
    broken = tmp_path / "broken.dfly"
    broken.write_bytes(model_path.read_bytes()[:-10])
    result = run("validate", broken)
    assert result.returncode == 1
    assert_one_error_line(result.stderr, "broken.dfly: header section, byte")
    result = run("validate", "--debug", broken)
    assert result.returncode == 1 and "Traceback" in result.stderr and "DragonflyFormatError" in result.stderr
    result = run("info", "--bogus", model_path)
    assert result.returncode == 2 and "unrecognized arguments: --bogus" in result.stderr


def test_skin_in_a_subprocess(tmp_path, model_path):
    out = tmp_path / "pose.npy"
    result = run("skin", model_path, "--take", "take_repeat", "--time", "0.3", "--out", out, "--normals")
    assert result.returncode == 0, result.stderr
    model = core.load(model_path)
    take = model.take("take_repeat")
    # on the child's path (bit for bit): the Pythons the tests start take numpy unless DRAGONFLY_NUMBA says
    with kernels.numpy_only() if os.environ.get("DRAGONFLY_NUMBA", "").strip() == "0" else contextlib.nullcontext():
        positions, normals = core.skin(pose_palette(core.sample(take, model.skeleton, 0.3), model.skeleton),
                                       model.geometry)
    saved = np.load(out)
    assert saved.dtype == np.float64 and saved.shape == (30, 3)
    np.testing.assert_array_equal(saved, positions)
    np.testing.assert_array_equal(np.load(tmp_path / "pose_normals.npy"), normals)


def test_console_script_when_installed():
    script = Path(sys.executable).parent / "dragonfly"
    if not script.exists():
        script = shutil.which("dragonfly")
        if script is None:
            pytest.skip("the package is not installed with its console script in this Python")
    result = subprocess.run([str(script), "--help"], check=False, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0 and "usage: dragonfly" in result.stdout


# ----------------------------------------------------------------------------------------------------- info


def test_info_text(capsys, model_path):
    code, out, err = call(capsys, "info", model_path)
    assert code == 0 and err == ""
    model = core.load(model_path)
    assert f"bones: {model.skeleton.bone_count}" in out
    assert f"vertices: {model.geometry.vertex_count}, triangles: {model.geometry.triangle_count}" in out
    assert f"materials: {len(model.materials)}" in out and "skin (texture skin.png," in out
    for take in model.takes:
        assert re.search(rf"{take.name} +duration {take.duration:.6g} s  keys {take.key_count}  ", out), out
    _center, radius = bounding_sphere(model.geometry.positions)
    assert f"radius {radius:.6g} (of the rest mesh)" in out


def test_info_json(capsys, model_path):
    code, out, _ = call(capsys, "info", "--json", model_path)
    assert code == 0
    info = json.loads(out)
    model = core.load(model_path)
    assert info["bones"] == model.skeleton.bone_count and info["bone_names"] == model.skeleton.names
    assert info["vertices"] == model.geometry.vertex_count and info["uv_sets"] == 2 and info["normals"] is True
    assert [t["name"] for t in info["takes"]] == [t.name for t in model.takes]
    assert [t["keys"] for t in info["takes"]] == [t.key_count for t in model.takes]
    assert [t["duration"] for t in info["takes"]] == [t.duration for t in model.takes]
    assert [t["compressed"] for t in info["takes"]] == [False] * len(model.takes)
    assert [t["stored_bytes"] for t in info["takes"]] == [dfly.take_record_size(t, model.skeleton) for t in model.takes]
    assert [m["embedded_image_bytes"] for m in info["materials"]] == [
        None if m.image is None else len(m.image) for m in model.materials]
    center, radius = bounding_sphere(model.geometry.positions)
    assert info["bounding_sphere"] == {"center": center.tolist(), "radius": float(radius), "of": "rest mesh"}


def test_info_json_flag_before_the_command(capsys, model_path):
    code, out, _ = call(capsys, "--json", "info", model_path)
    assert code == 0 and json.loads(out)["bones"] == 5


def test_info_of_a_model_without_geometry(capsys, tmp_path):
    skeleton = build_skeleton(4)
    path = tmp_path / "mocap.dfly"
    core.save(AnimatedModel(skeleton, None, [], build_takes(skeleton)), path)
    code, out, _ = call(capsys, "info", path)
    assert code == 0 and "geometry: none" in out and "(of the rest skeleton joints)" in out


def test_info_of_real_assets(capsys):
    for path, module in ((ASSETS / "bvh" / "01_01.bvh", "bvh"), (ASSETS / "x" / "anim_test.x", "directx_x")):
        if not path.exists():
            continue
        pytest.importorskip(f"dragonfly_addon.core.formats.{module}")
        code, out, err = call(capsys, "info", "--json", path)
        assert code == 0, err
        info = json.loads(out)
        assert info["bones"] > 0 and info["takes"] and info["takes"][0]["keys"] > 0


# ----------------------------------------------------------------------------------------------------- skin


def test_skin_rest_pose_is_the_mesh(capsys, tmp_path, model_path):
    out = tmp_path / "rest.npy"
    code, stdout, _ = call(capsys, "skin", model_path, "--rest", "--out", out, "--json")
    assert code == 0 and json.loads(stdout)["rest"] is True
    model = core.load(model_path)
    np.testing.assert_allclose(np.load(out), model.geometry.positions, rtol=0, atol=1e-9)


def test_skin_appends_npy_and_takes_the_only_take(capsys, tmp_path):
    skeleton = build_skeleton(3)
    model = build_model(vertices=10, bones=3)
    path = tmp_path / "one.dfly"
    core.save(AnimatedModel(skeleton, model.geometry, model.materials, build_takes(skeleton)[:1]), path)
    code, out, _ = call(capsys, "skin", path, "--time", "0.1", "--out", tmp_path / "pose")
    assert code == 0 and (tmp_path / "pose.npy").exists() and "take 'take_clamp' at t=0.1 s" in out


def test_skin_errors(capsys, tmp_path, model_path):
    code, _, err = call(capsys, "skin", model_path, "--out", tmp_path / "x.npy")
    assert code == 1
    assert_one_error_line(err, "choose a take with --take (the model has 3 takes")
    code, _, err = call(capsys, "skin", model_path, "--take", "take_clamp", "--time", "nan", "--out", tmp_path / "x")
    assert code == 1
    assert_one_error_line(err, "--time must be a finite number of seconds, got nan")
    code, _, err = call(capsys, "skin", model_path, "--rest", "--out", tmp_path / "no" / "such" / "folder.npy")
    assert code == 1
    assert_one_error_line(err, "No such file or directory")
    code, _, err = call(capsys, "skin", model_path, "--take", "nope", "--out", tmp_path / "x.npy")
    assert code == 1
    assert_one_error_line(err, "unknown take 'nope'")
    skeleton = build_skeleton(3)
    mocap = tmp_path / "mocap.dfly"
    core.save(AnimatedModel(skeleton, None, [], build_takes(skeleton)), mocap)
    code, _, err = call(capsys, "skin", mocap, "--take", "take_clamp", "--out", tmp_path / "x.npy")
    assert code == 1
    assert_one_error_line(err, "has no geometry to skin")
    no_normals = tmp_path / "plain.dfly"
    core.save(build_model(normals=False), no_normals)
    code, _, err = call(capsys, "skin", no_normals, "--rest", "--normals", "--out", tmp_path / "x.npy")
    assert code == 1
    assert_one_error_line(err, "the model has no normals")


# ----------------------------------------------------------------------------------------------------- reduce


def test_reduce_writes_a_smaller_valid_model(capsys, tmp_path, model_path):
    out = tmp_path / "reduced.dfly"
    code, stdout, err = call(capsys, "reduce", model_path, out, "--tolerance", "0.01", "--json")
    if code == 1 and "not available" in err:
        pytest.skip(err)
    assert code == 0, err
    from dragonfly_addon.core.offline.reduction import reduce
    report = json.loads(stdout)
    original, reduced = core.load(model_path), core.load(out)
    assert [t.name for t in reduced.takes] == [t.name for t in original.takes]
    assert [r["take"] for r in report["takes"]] == [t.name for t in original.takes]
    for entry, before, after in zip(report["takes"], original.takes, reduced.takes):
        assert entry["keys_before"] == before.key_count and entry["keys_after"] == after.key_count
        if not entry["resampled"]:  # CUBICSPLINE channels are resampled to LINEAR first, which may add keys
            assert entry["keys_after"] <= entry["keys_before"] and entry["bytes_after"] <= entry["bytes_before"]
        assert 0 <= entry["p99_error"] <= entry["max_error"]
        _, direct = reduce(before, original.skeleton, 0.01)  # the CLI reports what the library measured
        assert entry["max_error"] == direct.max_error and entry["keys_after"] == direct.keys_after
    assert report["total"]["keys_before"] == sum(t.key_count for t in original.takes)
    assert np.array_equal(reduced.geometry.positions, original.geometry.positions)


def test_reduce_text_and_take_filter(capsys, tmp_path, model_path):
    out = tmp_path / "reduced.dfly"
    code, stdout, err = call(capsys, "reduce", model_path, out, "--tolerance", "0.001", "--relative",
                             "--take", "take_repeat", "--distance", "0.5")
    if code == 1 and "not available" in err:
        pytest.skip(err)
    assert code == 0, err
    assert "take_repeat" in stdout and "take_clamp" not in stdout and "of the skeleton's height" in stdout
    original, reduced = core.load(model_path), core.load(out)
    assert reduced.take("take_clamp").key_count == original.take("take_clamp").key_count


def test_reduce_errors(capsys, tmp_path, model_path):
    code, _, err = call(capsys, "reduce", model_path, tmp_path / "out.bin", "--tolerance", "1")
    assert code == 1
    assert_one_error_line(err, "reduce writes .dfly files")
    code, _, err = call(capsys, "reduce", model_path, tmp_path / "out.dfly", "--tolerance", "1", "--take", "nope")
    assert code == 1
    assert_one_error_line(err, "unknown take 'nope'")
    assert not (tmp_path / "out.dfly").exists()
    code, _, err = call(capsys, "reduce", model_path, tmp_path / "out.dfly", "--tolerance", "-1")
    assert code == 1
    assert "Traceback" not in err and err.startswith("dragonfly: error: ")


# ----------------------------------------------------------------------------------------------------- compress


def smooth_model(bones: int = 5, keys: int = 240) -> AnimatedModel:
    """Mocap-like takes on the test skeleton: every bone turns and moves smoothly, one key per 1/120 s."""
    skeleton = build_skeleton(bones)
    times = np.arange(keys) / 120.0
    phase = times[:, None] * 2 * np.pi

    def track(b: int, speed: float) -> Track:
        axis = np.array([np.sin(b + 1.0), np.cos(b + 2.0), 0.5])
        angle = 0.6 * np.sin(speed * phase + b)
        rotation = np.concatenate([np.sin(angle / 2) * axis / np.linalg.norm(axis), np.cos(angle / 2)], axis=1)
        translation = skeleton.rest_translations[b] + 0.1 * np.sin(speed * phase + np.arange(3) + b)
        return Track(skeleton.names[b], translation=Channel(times, translation),
                     rotation=Channel(times, quat_normalize(rotation)))

    takes = [Take("walk", [track(b, 1.0) for b in range(bones)]),
             Take("run", [track(b, 2.5) for b in range(bones)], start=0.5)]
    return AnimatedModel(skeleton, None, [], takes, name="smooth")


def assert_within(original: AnimatedModel, written: AnimatedModel, names, tolerance: float, distance: float):
    """Every named take of ``written`` is compressed and within ``tolerance`` of ``original``, measured here."""
    for name in names:
        before, after = original.take(name), written.take(name)
        assert core.encoding(after) is not None, name
        errors = virtual_vertex_error(before, after, original.skeleton, key_times(before), distance)
        assert errors.max() <= tolerance, (name, errors.max(), tolerance)


def test_compress_a_real_bvh_clip(capsys, tmp_path):
    path = ASSETS / "bvh" / "131_01.bvh"
    if not path.exists():
        pytest.skip(f"{path} not found (shared assets)")
    pytest.importorskip("dragonfly_addon.core.formats.bvh")
    out = tmp_path / "clip.dfly"
    code, stdout, err = call(capsys, "compress", path, out, "--tolerance", "0.0003", "--relative", "--effort", "fast",
                             "--json")
    assert code == 0, err
    report = json.loads(stdout)
    original = cli.load_model(path)
    written = core.load(out)
    height = original.skeleton.height()
    tolerance = 0.0003 * height
    assert report["tolerance"] == pytest.approx(tolerance, rel=1e-12) and report["effort"] == "fast"
    assert_within(original, written, [t.name for t in original.takes], tolerance, report["distance"])
    assert report["distance"] == pytest.approx(DEFAULT_DISTANCE_FRACTION * height, rel=1e-12)
    for entry, take in zip(report["takes"], written.takes):
        assert entry["take"] == take.name and entry["effort"] == "fast"
        assert entry["bytes_after"] == dfly.take_record_size(take, written.skeleton)
        assert entry["bytes_before"] > entry["bytes_after"] and entry["ratio"] > 1
        assert entry["quantized"] > 0 and 0 < entry["bits_per_value"] < 32
        assert 0 <= entry["p99_error"] <= entry["max_error"] <= tolerance
    assert dfly.loads(dfly.dumps(written)).takes[0].key_count == written.takes[0].key_count
    # a compressed take makes it the packed record's format version
    assert out.read_bytes()[8:12] == dfly.PACKED_CODEC_VERSION.to_bytes(4, "little")


def test_compress_a_synthetic_dfly_text_report(capsys, tmp_path):
    source = tmp_path / "smooth.dfly"
    original = smooth_model()
    core.save(original, source)
    out = tmp_path / "small.dfly"
    code, stdout, err = call(capsys, "compress", source, out, "--tolerance", "0.002")
    assert code == 0 and err == "", err
    written = core.load(out)
    distance = DEFAULT_DISTANCE_FRACTION * original.skeleton.height()
    assert_within(original, written, ["walk", "run"], 0.002, distance)
    assert "compressed 2 take(s)" in stdout and "effort best" in stdout and "q/v/f/d" in stdout
    for take in written.takes:
        record = dfly.take_record_size(take, written.skeleton)
        assert re.search(rf"^  {take.name} +{original.take(take.name).key_count} +{take.key_count} +\d+ +{record} ",
                         stdout, re.MULTILINE), stdout
    assert re.search(r"^  total ", stdout, re.MULTILINE)
    assert out.stat().st_size < source.stat().st_size
    code, stdout, _ = call(capsys, "info", "--json", out)
    assert code == 0
    assert [(t["compressed"], t["stored_bytes"]) for t in json.loads(stdout)["takes"]] == [
        (True, dfly.take_record_size(t, written.skeleton)) for t in written.takes]
    code, stdout, _ = call(capsys, "info", out)
    assert code == 0 and re.search(rf"walk .* compressed {dfly.take_record_size(written.take('walk'), written.skeleton)} bytes",
                                   stdout)


def test_compress_take_filter_distance_and_a_compressed_input(capsys, tmp_path):
    source = tmp_path / "smooth.dfly"
    original = smooth_model()
    core.save(original, source)
    first = tmp_path / "walk.dfly"
    code, stdout, err = call(capsys, "compress", source, first, "--tolerance", "0.0005", "--relative", "--take",
                             "walk", "--distance", "0.25", "--json")
    assert code == 0, err
    report = json.loads(stdout)
    assert [r["take"] for r in report["takes"]] == ["walk"] and report["distance"] == 0.25
    written = core.load(first)
    assert core.encoding(written.take("run")) is None
    assert written.take("run").key_count == original.take("run").key_count
    tolerance = 0.0005 * original.skeleton.height()
    assert_within(original, written, ["walk"], tolerance, 0.25)
    assert first.read_bytes()[8:12] == dfly.PACKED_CODEC_VERSION.to_bytes(4, "little")
    # compressing the other take of that file keeps the first one's encoding as it was
    second = tmp_path / "both.dfly"
    code, _, err = call(capsys, "compress", first, second, "--tolerance", str(tolerance), "--take", "run",
                        "--effort", "fast")
    assert code == 0, err
    both = core.load(second)
    assert all(core.encoding(t) is not None for t in both.takes)
    assert dfly.take_record_size(both.take("walk")) == dfly.take_record_size(written.take("walk"))
    for a, b in zip(both.take("walk").tracks, written.take("walk").tracks):
        for (_, ca), (_, cb) in zip(a.channels(), b.channels()):
            assert ca.values.tobytes() == cb.values.tobytes() and ca.times.tobytes() == cb.times.tobytes()


def test_compress_with_tolerance_zero_is_lossless(capsys, tmp_path):
    source = tmp_path / "smooth.dfly"
    original = smooth_model(keys=40)
    core.save(original, source)
    out = tmp_path / "lossless.dfly"
    code, stdout, err = call(capsys, "compress", source, out, "--tolerance", "0", "--json")
    assert code == 0, err
    assert all(r["max_error"] == 0.0 for r in json.loads(stdout)["takes"])
    written = core.load(out)
    for before, after in zip(original.takes, written.takes):
        assert core.encoding(after) is not None
        assert np.all(virtual_vertex_error(before, after, original.skeleton, key_times(before), 1.0) == 0.0)


def test_compress_without_bpy_in_a_subprocess(tmp_path):
    source = tmp_path / "smooth.dfly"
    core.save(smooth_model(keys=60), source)
    out = tmp_path / "out.dfly"
    code = ("import sys; sys.modules['bpy'] = None; sys.modules['mathutils'] = None\n"
            "from dragonfly_addon.core.cli import main\n"
            f"sys.exit(main(['compress', {str(source)!r}, {str(out)!r}, '--tolerance', '0.001', '--json']))")
    result = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert [r["take"] for r in json.loads(result.stdout)["takes"]] == ["walk", "run"]
    assert all(core.encoding(t) is not None for t in core.load(out).takes)
    result = run("compress", source, tmp_path / "x.dfly", "--tolerance", "-0.5")
    assert result.returncode == 1 and result.stdout == ""
    assert_one_error_line(result.stderr, "--tolerance must be a finite number >= 0, got -0.5")


def test_compress_errors(capsys, tmp_path, model_path):
    out = tmp_path / "out.dfly"
    cases = [
        (["compress", model_path, tmp_path / "out.bin", "--tolerance", "1"], "compress writes .dfly files"),
        (["compress", model_path, out, "--tolerance", "1", "--take", "nope"], "unknown take 'nope'"),
        (["compress", model_path, out, "--tolerance", "-1"], "--tolerance must be a finite number >= 0, got -1.0"),
        (["compress", model_path, out, "--tolerance", "inf"], "--tolerance must be a finite number >= 0, got inf"),
        (["compress", model_path, out, "--tolerance", "1", "--distance", "0"],
         "--distance must be a finite number > 0, got 0.0"),
        (["compress", tmp_path / "missing.bvh", out, "--tolerance", "1"], "missing.bvh: no such file"),
        (["compress", model_path, tmp_path / "no" / "folder.dfly", "--tolerance", "1"],
         "the output folder " + str(tmp_path / "no") + " does not exist"),
        (["compress", model_path, tmp_path, "--tolerance", "1"], "compress writes .dfly files"),
    ]
    for argv, pattern in cases:
        code, stdout, err = call(capsys, *argv)
        assert code == 1 and stdout == "", (argv, err)
        assert_one_error_line(err, pattern)
    assert not out.exists()
    folder = tmp_path / "folder.dfly"
    folder.mkdir()
    code, _, err = call(capsys, "compress", model_path, folder, "--tolerance", "1")
    assert code == 1
    assert_one_error_line(err, "is a folder, not a file")
    broken = tmp_path / "broken.dfly"
    broken.write_bytes(model_path.read_bytes()[:100])
    code, _, err = call(capsys, "compress", broken, out, "--tolerance", "1")
    assert code == 1
    assert_one_error_line(err, "broken.dfly: header section, byte")
    code, _, err = call(capsys, "compress", "--debug", broken, out, "--tolerance", "1")
    assert code == 1 and "Traceback" in err and "DragonflyFormatError" in err
    empty = tmp_path / "empty.dfly"
    skeleton = build_skeleton(3)
    core.save(AnimatedModel(skeleton, None, [], build_takes(skeleton)[:1]), empty)
    for argv, message in ((["--effort", "slow"], "invalid choice: 'slow'"), ([], "required: --tolerance"),
                          (["--tolerance", "abc"], "invalid float value: 'abc'"),
                          (["--tolerance", "1", "--resample", "0"], "a resampling rate must be a positive"),
                          (["--tolerance", "1", "--resample", "often"], "expected auto, none or a rate in Hz")):
        code, _, err = call(capsys, "compress", empty, out, *argv)
        assert code == 2 and message in err, err
    assert not out.exists()


@pytest.mark.parametrize("resample", ["auto", "none", "120"])
def test_compress_every_interpolation_mode(capsys, tmp_path, model_path, resample):
    """The test model's takes use STEP, LINEAR, NEAREST and CUBICSPLINE channels and every loop mode."""
    out = tmp_path / "out.dfly"
    code, stdout, err = call(capsys, "compress", model_path, out, "--tolerance", "0.01", "--json",
                             "--resample", resample)
    assert code == 0, err
    reports = json.loads(stdout)["takes"]
    if resample == "none":
        assert all(r["resampled"] == [] and r["sample_rate"] == 0 for r in reports)
    elif resample == "120":
        assert all(r["sample_rate"] in (0, 120) for r in reports)
    original, written = core.load(model_path), core.load(out)
    assert_within(original, written, [t.name for t in original.takes], 0.01, json.loads(stdout)["distance"])
    assert [t.loop for t in written.takes] == [t.loop for t in original.takes]
    assert [t.start for t in written.takes] == [t.start for t in original.takes]
    assert np.array_equal(written.geometry.positions, original.geometry.positions)


def test_readme_compression_example_runs(tmp_path, monkeypatch):
    """The README's compression example (its own section) runs as written, in a scratch folder."""
    readme = Path(__file__).resolve().parents[2] / "README.md"
    match = re.search(r"## Compression\n.*?```python\n(.*?)```", readme.read_text(encoding="utf-8"), re.DOTALL)
    assert match, "README has no Python example under '## Compression'"
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(compile(match.group(1), str(readme), "exec"), namespace)  # noqa: S102 (the README is ours)
    report = namespace["report"]
    assert report.max_error <= report.tolerance and core.encoding(namespace["small"]) is not None


# ----------------------------------------------------------------------------------------------------- validate


def test_validate(capsys, tmp_path, model_path):
    code, out, err = call(capsys, "validate", model_path)
    assert code == 0 and "valid (5 bones, 30 vertices, 3 materials, 3 takes)" in out and err == ""
    code, out, _ = call(capsys, "validate", "--json", model_path)
    assert code == 0 and json.loads(out)["valid"] is True
    data = bytearray(model_path.read_bytes())
    data[-3] ^= 0xFF
    broken = tmp_path / "broken.dfly"
    broken.write_bytes(bytes(data))
    code, out, err = call(capsys, "validate", broken)
    assert code == 1 and out == ""
    assert_one_error_line(err, "TAKE section, byte")
    with pytest.raises(DragonflyFormatError):
        dfly.load(broken)
    code, out, err = call(capsys, "validate", "--json", broken)
    assert code == 1 and json.loads(out)["valid"] is False and "checksum mismatch" in json.loads(out)["error"]


def test_validate_checks_every_stream_of_a_compressed_take(capsys, tmp_path):
    """Loading reads a compressed take's structure only; ``validate`` still checks its streams eagerly."""
    skeleton = build_skeleton()
    take, _ = core.compress(build_takes(skeleton)[0], skeleton, 1e-3, resample=None)
    data = bytearray(dfly.dumps(AnimatedModel(skeleton, takes=[take])))
    unary = core.encoding(take).unary.tobytes()
    at = bytes(data).rindex(unary)
    data[at:at + len(unary)] = bytes(len(unary))  # no residual ends
    broken = tmp_path / "streams.dfly"
    broken.write_bytes(dfly.reseal(bytes(data)))
    dfly.load(broken)  # loads: the structure is sound
    code, out, err = call(capsys, "validate", broken)
    assert code == 1 and out == ""
    assert_one_error_line(err, f"TAKE section, byte {at}: take {take.name!r}: unary parts")


# ----------------------------------------------------------------------------------------------------- registry


def test_unknown_extension(capsys, tmp_path):
    path = tmp_path / "model.fbx"
    path.write_bytes(b"")
    code, _, err = call(capsys, "info", path)
    assert code == 1
    assert_one_error_line(err, "unknown model format '.fbx'; known: .bvh, .dfly, .glb, .gltf, .x")


def private_registry(monkeypatch):
    """The format registry, restored after the test."""
    from dragonfly_addon.core import formats
    from dragonfly_addon.core.cli import commands

    monkeypatch.setattr(formats, "FORMATS", dict(formats.FORMATS))
    monkeypatch.setattr(commands, "FORMATS", formats.FORMATS)
    return formats


def test_registry_accepts_new_formats_and_refuses_write_only_ones(capsys, tmp_path, monkeypatch, model_path):
    formats = private_registry(monkeypatch)
    formats.register_format("DFX", "test (.dfx)", read=lambda path: core.load(model_path))
    other = tmp_path / "model.dfx"
    other.write_bytes(b"anything")
    code, out, _ = call(capsys, "info", "--json", other)
    assert code == 0 and json.loads(out)["bones"] == 5
    formats.register_format(".nope", "write only (.nope)", write=lambda model, path: None)
    missing = tmp_path / "model.nope"
    missing.write_bytes(b"")
    code, _, err = call(capsys, "info", missing)
    assert code == 1
    assert_one_error_line(err, "unknown model format '.nope'; known: .bvh, .dfly, .dfx, .glb, .gltf, .x")


def test_internal_errors_are_one_line_with_exit_3(capsys, tmp_path, monkeypatch):
    def broken_reader(path):
        raise RuntimeError("a bug\nover two lines")

    private_registry(monkeypatch).register_format(".bug", "broken (.bug)", read=broken_reader)
    path = tmp_path / "model.bug"
    path.write_bytes(b"")
    code, _, err = call(capsys, "info", path)
    assert code == 3
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("dragonfly: internal error: RuntimeError: a bug over two lines")
    code, _, err = call(capsys, "info", "--debug", path)
    assert code == 3 and "Traceback" in err


def test_loader_returning_something_else(capsys, tmp_path, monkeypatch):
    private_registry(monkeypatch).register_format(".odd", "odd (.odd)", read=lambda path: {"not": "a model"})
    path = tmp_path / "model.odd"
    path.write_bytes(b"")
    code, _, err = call(capsys, "validate", path)
    assert code == 1
    assert_one_error_line(err, "returned dict, not an AnimatedModel")


# ----------------------------------------------------------------------------------------------------- convert


def _cesium():
    path = ASSETS / "gltf" / "CesiumMan" / "CesiumMan.glb"
    if not path.exists():
        pytest.skip("CesiumMan absent")
    return path


def test_glb_goes_through_info_skin_validate(capsys, tmp_path):
    path = _cesium()
    code, out, _ = call(capsys, "info", path)
    assert code == 0 and "bones: 19" in out and "vertices: 3273" in out
    code, out, _ = call(capsys, "validate", path)
    assert code == 0 and "valid (19 bones, 3273 vertices" in out
    code, _, _ = call(capsys, "skin", path, "--time", "0.5", "--out", tmp_path / "p.npy")
    assert code == 0 and np.load(tmp_path / "p.npy").shape == (3273, 3)


def test_convert_glb_to_dfly_and_back_turns_the_axes(capsys, tmp_path):
    path = _cesium()
    code, out, _ = call(capsys, "convert", path, tmp_path / "c.dfly")
    assert code == 0 and "turned Y-up to Z-up" in out and "19 bones, 3273 vertices" in out
    original = core.read_model(path)
    dfly_model = core.load(tmp_path / "c.dfly")
    turn = np.array(core.formats.Y_UP_TO_Z_UP)
    assert np.allclose(dfly_model.geometry.positions, original.geometry.positions @ turn.T, atol=1e-12)
    code, out, _ = call(capsys, "convert", tmp_path / "c.dfly", tmp_path / "back.glb")
    assert code == 0 and "turned Z-up to Y-up" in out
    back = core.read_model(tmp_path / "back.glb")
    assert np.allclose(back.geometry.positions, original.geometry.positions, atol=1e-6)


@pytest.mark.parametrize("option", ["--reduce", "--compress"])
def test_convert_with_reduce_or_compress(capsys, tmp_path, option):
    path = _cesium()
    out_path = tmp_path / "small.glb"
    code, out, _ = call(capsys, "convert", path, out_path, option, "0.0003", "--relative", "--json")
    report = json.loads(out)
    assert code == 0 and report["job"] == ("reduced" if option == "--reduce" else "compressed")
    assert report["reports"][0]["keys_after"] <= report["reports"][0]["keys_before"]
    model = core.read_model(out_path)
    assert model.takes[0].key_count == report["reports"][0]["keys_after"]


def test_convert_bvh_to_gltf_and_x(capsys, tmp_path):
    bvh = ASSETS / "bvh" / "131_01.bvh"
    if not bvh.exists():
        pytest.skip("BVH asset absent")
    for target in ("clip.gltf", "clip.x"):
        code, out, _ = call(capsys, "convert", bvh, tmp_path / target)
        assert code == 0 and "bones" in out
        assert core.read_model(tmp_path / target).takes[0].duration > 0


def test_convert_refuses_bad_targets(capsys, tmp_path, model_path):
    code, _, err = call(capsys, "convert", model_path, tmp_path / "out.bvh")
    assert code == 1
    assert_one_error_line(err, "cannot write '.bvh'")
    code, _, err = call(capsys, "convert", model_path, tmp_path / "missing" / "out.glb")
    assert code == 1
    assert_one_error_line(err, "does not exist")
    code, _, err = call(capsys, "convert", model_path, tmp_path / "o.glb", "--reduce", "0.1", "--compress", "0.1")
    assert_one_error_line(err, "not both")
    assert not (tmp_path / "o.glb").exists()


def _cubic_model() -> AnimatedModel:
    """Two bones, a CUBICSPLINE rotation (Blender's component-wise LINEAR quaternions, as the bridge holds them)."""
    from dragonfly_addon.core import Interpolation, Skeleton

    skeleton = Skeleton(["root", "arm"], [-1, 0], rest_translations=[[0, 0, 0], [0, 1, 0]])
    times = np.array([0.0, 1.0, 2.5])
    keys = quat_normalize(np.array([[0, 0, 0, 1.0], [0.7, 0, 0, 0.7], [0, 0.6, 0.2, 0.77]]))
    slopes = np.diff(keys, axis=0) / np.diff(times)[:, None]
    rotation = Channel(times, keys, Interpolation.CUBICSPLINE, np.concatenate([slopes[:1], slopes]),
                       np.concatenate([slopes, slopes[-1:]]))
    return AnimatedModel(skeleton, takes=[Take("swing", [Track("arm", rotation=rotation)])], name="cubic")


def test_convert_cubic_as_linear_for_blender(capsys, tmp_path):
    """``--cubic-as-linear TOL`` (glTF outputs): CUBICSPLINE channels become LINEAR keys that glTF's slerp plays
    within TOL of the core's curve; without it they stay CUBICSPLINE; other outputs refuse the option."""
    from dragonfly_addon.core import Interpolation
    from dragonfly_addon.core.sampling import sample

    model = _cubic_model()
    source = tmp_path / "cubic.dfly"
    core.save(model, source)
    code, _, _ = call(capsys, "convert", source, tmp_path / "exact.glb")
    exact = core.read_model(tmp_path / "exact.glb").takes[0].tracks[0].rotation
    assert code == 0 and exact.interpolation == Interpolation.CUBICSPLINE
    code, out, _ = call(capsys, "convert", source, tmp_path / "linear.glb", "--cubic-as-linear", "1e-5")
    assert code == 0, out
    back = core.read_model(tmp_path / "linear.glb")
    rotation = back.takes[0].tracks[0].rotation
    assert rotation.interpolation == Interpolation.LINEAR and rotation.key_count > 3
    probe = np.linspace(0.0, 2.5, 2001)
    from dragonfly_addon.core.formats.directx_x import rotate_model

    back = rotate_model(back, np.array(core.formats.Y_UP_TO_Z_UP))  # glTF is Y-up, .dfly Z-up: turn it back
    a = sample(model.takes[0], model.skeleton, probe).rotations[:, 1]
    b = sample(back.takes[0], back.skeleton, probe).rotations[:, 1]
    angle = 2.0 * np.arccos(np.clip(np.abs(np.einsum("...i,...i->...", a, b)), 0.0, 1.0))
    assert angle.max() <= 1e-5 + 1e-6  # float32 keys
    for argv, message in ((("--cubic-as-linear", "1e-5"), "is for glTF outputs"),
                          (("--cubic-as-linear", "0"), "must be a finite number > 0")):
        target = tmp_path / ("x.dfly" if "1e-5" in argv else "y.glb")
        code, _, err = call(capsys, "convert", source, target, *argv)
        assert code == 1 and not target.exists()
        assert_one_error_line(err, message)
    with pytest.raises(ValueError, match="does not take cubic_tolerance"):
        core.write_model(model, tmp_path / "z.dfly", cubic_tolerance=1e-5)
    assert not (tmp_path / "z.dfly").exists()


def test_a_format_needs_a_known_up_axis():
    from dragonfly_addon.core import formats

    with pytest.raises(ValueError, match="up_axis must be 'Y' or 'Z', got 'X'"):
        formats.register_format(".nope", "nope (.nope)", up_axis="X")
    assert ".nope" not in formats.FORMATS
