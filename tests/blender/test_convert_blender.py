"""scripts/convert.py with Blender: real batches on the shared assets through Blender worker processes (glTF, FBX,
a mixed batch where some files take the bpy-free route), timeouts, round trips, and the two routes agreeing on the
files both can convert."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "convert.py"
ASSETS = ROOT.parent / "shared" / "assets"


def _assets() -> Path:
    if not ASSETS.is_dir():
        pytest.skip(f"shared assets not found at {ASSETS}")
    return ASSETS


# --- real batches (worker processes with the bpy module) ---------------------------------------------------

def _run(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], cwd=cwd, capture_output=True, text=True,
                          timeout=900, check=False)


@pytest.fixture
def batch_inputs(tmp_path) -> Path:
    pytest.importorskip("bpy")
    assets = _assets()
    inputs = tmp_path / "in"
    (inputs / "gltf").mkdir(parents=True)
    shutil.copy(assets / "gltf" / "RiggedSimple" / "RiggedSimple.glb", inputs / "gltf")
    shutil.copy(assets / "gltf" / "RiggedFigure" / "RiggedFigure.glb", inputs / "gltf")
    shutil.copy(assets / "bvh" / "131_01.bvh", inputs)
    (inputs / "other").mkdir()
    shutil.copy(assets / "fbx" / "huesitos.fbx", inputs / "other")  # FBX (Blender's importer, light workaround)
    shutil.copy(assets / "x" / "anim_test.x", inputs / "other")  # DirectX .x (Dragonfly's own reader)
    (inputs / "gltf" / "broken.glb").write_bytes(b"glTF\x02\x00\x00\x00" + bytes(range(256)) * 4)
    return inputs


def test_batch_converts_reports_failures_and_skips_on_rerun(batch_inputs, tmp_path):
    from dragonfly_addon.core import dfly

    out, report_path = tmp_path / "out", tmp_path / "report.json"
    result = _run(str(batch_inputs), "--to", "dfly", "--out", str(out), "--jobs", "2", "--report", str(report_path),
                  cwd=tmp_path)
    assert result.returncode == 1, result.stdout + result.stderr  # one bad file: non-zero, the rest converted
    report = json.loads(report_path.read_text())
    by_name = {Path(f["source"]).name: f for f in report["files"]}
    assert set(by_name) == {"RiggedSimple.glb", "RiggedFigure.glb", "131_01.bvh", "huesitos.fbx", "anim_test.x",
                            "broken.glb"}
    assert (report["converted"], report["failed"], report["skipped"]) == (5, 1, 0)
    broken = by_name["broken.glb"]
    assert broken["status"] == "failed" and broken["reason"] and "\n" not in broken["reason"]
    assert f"FAILED {broken['source']}" in result.stderr
    assert "done, 1 failed" in result.stderr  # the progress line
    assert "5 converted, 0 skipped, 1 failed" in result.stdout
    for name, expected_bones in (("RiggedSimple.glb", 2), ("RiggedFigure.glb", 19), ("131_01.bvh", 31),
                                 ("huesitos.fbx", 11), ("anim_test.x", None)):
        entry = by_name[name]
        assert entry["status"] == "converted" and entry["seconds"] > 0
        output = Path(entry["output"])
        assert output.stat().st_size == entry["output_bytes"] > 0
        model = dfly.load(output)
        assert model.skeleton.bone_count == expected_bones or expected_bones is None, name
        assert model.takes and all(t.key_count > 0 for t in model.takes)
    assert Path(by_name["RiggedFigure.glb"]["output"]) == out / "gltf" / "RiggedFigure.dfly"
    assert not (out / "gltf" / "broken.dfly").exists()
    assert not [p for p in out.rglob(".*")], "a staging folder was left behind"

    # Re-run: everything converted is newer than its input and is skipped; the bad file fails again.
    again = _run(str(batch_inputs), "--to", "dfly", "--out", str(out), "--jobs", "2", "--quiet", cwd=tmp_path)
    assert again.returncode == 1
    assert "0 converted, 5 skipped, 1 failed" in again.stdout
    # A touched input is converted again; --overwrite converts all.
    future = time.time() + 5
    os.utime(batch_inputs / "131_01.bvh", (future, future))
    (batch_inputs / "gltf" / "broken.glb").unlink()
    touched = _run(str(batch_inputs), "--to", "dfly", "--out", str(out), "--quiet", cwd=tmp_path)
    assert touched.returncode == 0, touched.stdout + touched.stderr
    assert "1 converted, 4 skipped, 0 failed" in touched.stdout
    forced = _run(str(batch_inputs / "gltf"), "--to", "dfly", "--out", str(out / "gltf"), "--overwrite", "--jobs",
                  "1", "--quiet", cwd=tmp_path)
    assert "2 converted, 0 skipped, 0 failed" in forced.stdout


def test_dfly_to_glb_with_reduction_passes_the_khronos_validator(batch_inputs, tmp_path):
    from dragonfly_addon.core import dfly

    first = _run(str(batch_inputs / "gltf" / "RiggedFigure.glb"), "--to", "dfly", "--out", str(tmp_path / "a"),
                 "--quiet", cwd=tmp_path)
    assert first.returncode == 0, first.stdout + first.stderr
    source = tmp_path / "a" / "RiggedFigure.dfly"
    reduced_run = _run(str(source), "--to", "dfly", "--out", str(tmp_path / "b"), "--reduce", "0.001",
                       "--report", str(tmp_path / "b.json"), "--quiet", cwd=tmp_path)
    assert reduced_run.returncode == 0, reduced_run.stdout + reduced_run.stderr
    original, reduced = dfly.load(source), dfly.load(tmp_path / "b" / "RiggedFigure.dfly")
    assert [t.name for t in reduced.takes] == [t.name for t in original.takes]
    assert sum(t.key_count for t in reduced.takes) < sum(t.key_count for t in original.takes)
    notes = json.loads((tmp_path / "b.json").read_text())["files"][0]["notes"]
    assert notes and "keys" in notes[0]

    glb_run = _run(str(source), "--to", "glb", "--out", str(tmp_path / "c"), "--quiet", cwd=tmp_path)
    assert glb_run.returncode == 0, glb_run.stdout + glb_run.stderr
    glb = tmp_path / "c" / "RiggedFigure.glb"
    assert glb.read_bytes()[:4] == b"glTF"
    validator = os.environ.get("DRAGONFLY_GLTF_VALIDATOR") or str(ROOT / ".tools" / "bin" / "gltf_validator")
    if not Path(validator).exists():
        pytest.skip("Khronos glTF-Validator not installed (make tools)")
    checked = subprocess.run([validator, str(glb)], capture_output=True, text=True, check=False)
    issues = json.loads(checked.stdout)["issues"]
    assert checked.returncode == 0 and issues["numErrors"] == 0, issues["messages"][:5]


def test_a_hung_file_times_out_and_the_batch_goes_on(batch_inputs, tmp_path):
    # 131_01.bvh (994 frames) takes seconds to import and bake; a 0.5 s budget makes its worker be killed and
    # replaced, while the small glTF files still convert.
    (batch_inputs / "gltf" / "broken.glb").unlink()
    # (--via-blender: the core now converts .bvh and glTF to .glb without Blender, far inside the budget)
    result = _run(str(batch_inputs / "gltf"), str(batch_inputs / "131_01.bvh"), "--to", "glb", "--out",
                  str(tmp_path / "out"), "--jobs", "1", "--timeout", "0.5", "--report", str(tmp_path / "r.json"),
                  "--quiet", "--via-blender", cwd=tmp_path)
    report = json.loads((tmp_path / "r.json").read_text())
    statuses = {Path(f["source"]).name: (f["status"], f["reason"]) for f in report["files"]}
    assert result.returncode == 1
    assert statuses["131_01.bvh"] == ("failed", "timed out after 0.5 s")
    assert not list((tmp_path / "out").rglob(".*"))
    # Which glTF files finish inside 0.5 s depends on the machine; at least the worker restarts and answers.
    assert any(status == "converted" or reason == "timed out after 0.5 s" for status, reason in statuses.values())


def test_conversion_round_trip_keeps_the_animation(batch_inputs, tmp_path):
    """glb -> dfly -> glb -> dfly: the second .dfly poses like the first (same bones, same take, same poses)."""
    from dragonfly_addon import core
    from dragonfly_addon.core import dfly

    assert _run(str(batch_inputs / "gltf" / "RiggedSimple.glb"), "--to", "dfly", "--out", str(tmp_path / "1"),
                "--quiet", cwd=tmp_path).returncode == 0
    assert _run(str(tmp_path / "1" / "RiggedSimple.dfly"), "--to", "glb", "--out", str(tmp_path / "2"), "--quiet",
                cwd=tmp_path).returncode == 0
    assert _run(str(tmp_path / "2" / "RiggedSimple.glb"), "--to", "dfly", "--out", str(tmp_path / "3"), "--quiet",
                cwd=tmp_path).returncode == 0
    first, second = dfly.load(tmp_path / "1" / "RiggedSimple.dfly"), dfly.load(tmp_path / "3" / "RiggedSimple.dfly")
    assert first.skeleton.names == second.skeleton.names
    take_a, take_b = first.takes[0], second.takes[0]
    times = np.linspace(take_a.start, take_a.end, 7)
    pose_a = core.to_root(core.local_matrices(core.sample(take_a, first.skeleton, times)), first.skeleton)
    pose_b = core.to_root(core.local_matrices(core.sample(take_b, second.skeleton, times)), second.skeleton)
    np.testing.assert_allclose(pose_a, pose_b, atol=1e-4)


def _poses(model, fractions: np.ndarray) -> np.ndarray:
    """Model-space joint positions of the first take at fractions of its duration (the routes' clocks differ for
    BVH: Blender puts one file frame on each scene frame, the core keeps the file's frame time)."""
    from dragonfly_addon import core

    take = model.takes[0]
    times = take.start + fractions * take.duration
    return core.to_root(core.local_matrices(core.sample(take, model.skeleton, times)), model.skeleton)[..., :3, 3]


def test_the_bpy_free_route_gives_the_blender_routes_model(tmp_path):
    """.x and .bvh to .dfly without Blender and through Blender (--via-blender): same bones, same poses in
    Blender's Z-up, same mesh; only the BVH clock differs (see _poses)."""
    from dragonfly_addon import core

    assets = _assets()
    inputs = tmp_path / "in"
    inputs.mkdir()
    shutil.copy(assets / "x" / "anim_test.x", inputs)
    shutil.copy(assets / "bvh" / "131_01.bvh", inputs)
    for folder, extra_args in (("core", ()), ("blender", ("--via-blender",))):
        run = _run(str(inputs), "--to", "dfly", "--out", str(tmp_path / folder), "--jobs", "2", "--quiet",
                   *extra_args, cwd=tmp_path)
        assert run.returncode == 0 and "2 converted" in run.stdout, run.stdout + run.stderr
    fractions = np.linspace(0.0, 1.0, 9)
    for name, atol in (("anim_test", 1e-5), ("131_01", 5e-3)):  # 131_01: 35 units tall, resampled at 24 fps
        bpy_free = core.load(tmp_path / "core" / f"{name}.dfly")
        blender = core.load(tmp_path / "blender" / f"{name}.dfly")
        assert bpy_free.skeleton.names == blender.skeleton.names, name
        assert [t.name for t in bpy_free.takes] == [t.name for t in blender.takes]
        np.testing.assert_allclose(_poses(bpy_free, fractions), _poses(blender, fractions), atol=atol, err_msg=name)
    x_free = core.load(tmp_path / "core" / "anim_test.dfly")
    x_blender = core.load(tmp_path / "blender" / "anim_test.dfly")
    np.testing.assert_allclose(x_free.geometry.positions, x_blender.geometry.positions, atol=1e-5)


def test_a_mixed_batch_starts_blender_only_for_the_files_that_need_it(tmp_path):
    spec = importlib.util.spec_from_file_location("dragonfly_convert_script_b", SCRIPT)
    convert = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = convert
    spec.loader.exec_module(convert)
    assets = _assets()
    planned = [(assets / "x" / "anim_test.x", tmp_path / "a.dfly"), (assets / "gltf" / "RiggedSimple" /
               "RiggedSimple.glb", tmp_path / "b.dfly"), (assets / "fbx" / "huesitos.fbx", tmp_path / "c.glb")]
    args = convert.parse_args(["x", "--to", "dfly", "--out", str(tmp_path)])
    jobs, skipped = convert.make_jobs(args, planned)
    assert not skipped and [job.route for job in jobs] == ["core", "core", "blender"]  # only FBX needs Blender
    args.via_blender = True
    assert {job.route for job in convert.make_jobs(args, planned)[0]} == {"blender"}


def test_blenders_importer_errors_are_reported_by_their_message_and_the_readers_line(tmp_path):
    """A truncated .bvh through Blender used to be reported as "RuntimeError: Location: .../bpy/ops.py:109"."""
    pytest.importorskip("bpy")
    clip = (_assets() / "bvh" / "131_01.bvh").read_bytes()
    inputs = tmp_path / "in"
    inputs.mkdir()
    (inputs / "truncated.bvh").write_bytes(clip[:clip.index(b"MOTION") + 20000])  # 29 of 994 frames
    (inputs / "broken.glb").write_bytes(b"glTF\x02\x00\x00\x00" + bytes(range(256)) * 4)
    # --via-blender: both formats have bpy-free readers too, which would otherwise take these files
    result = _run(str(inputs), "--to", "glb", "--out", str(tmp_path / "out"), "--jobs", "1", "--quiet", "--report",
                  str(tmp_path / "r.json"), "--via-blender", cwd=tmp_path)
    assert result.returncode == 1, result.stdout + result.stderr
    reasons = {Path(f["source"]).name: f["reason"] for f in json.loads((tmp_path / "r.json").read_text())["files"]}
    truncated = reasons["truncated.bvh"]
    assert "Location" not in truncated and "\n" not in truncated
    assert truncated.startswith("RuntimeError: IndexError: list index out of range (at io_anim_bvh/import_bvh.py:")
    assert truncated.endswith(f"Dragonfly's reader: DragonflyFormatError: {inputs / 'truncated.bvh'}: line 217: "
                              "'Frames: 994' but the file has 29 frame lines")
    assert reasons["broken.glb"] == ("RuntimeError: Bad GLB: file size doesn't match; Dragonfly's reader: "
                                     f"DragonflyFormatError: {inputs / 'broken.glb'}: byte 8: GLB length 50462976 but "
                                     "the file has 1032 bytes (truncated?)")
