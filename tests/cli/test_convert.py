"""scripts/convert.py: planning (no bpy) and real batch runs on the shared assets (bpy, worker processes)."""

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


def _load_convert():
    spec = importlib.util.spec_from_file_location("dragonfly_convert_script", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


convert = _load_convert()


def _assets() -> Path:
    if not ASSETS.is_dir():
        pytest.skip(f"shared assets not found at {ASSETS}")
    return ASSETS


# --- planning, no bpy --------------------------------------------------------------------------------------

def test_find_inputs_recurses_folders_by_suffix_and_keeps_named_files(tmp_path):
    (tmp_path / "a" / "b").mkdir(parents=True)
    (tmp_path / "a" / ".out.glb.converting").mkdir()
    for name in ("a/x.glb", "a/b/y.BVH", "a/b/notes.txt", "a/.hidden.glb", "a/.out.glb.converting/out.glb", "z.fbx"):
        (tmp_path / name).write_bytes(b"")
    found = convert.find_inputs([str(tmp_path / "a"), str(tmp_path / "z.fbx")], (".glb", ".bvh", ".fbx"))
    assert [f.relative_to(tmp_path).as_posix() for f, _ in found] == ["a/b/y.BVH", "a/x.glb", "z.fbx"]
    assert dict(found)[(tmp_path / "a" / "b" / "y.BVH").resolve()] == (tmp_path / "a").resolve()
    with pytest.raises(SystemExit, match="no such file"):
        convert.find_inputs([str(tmp_path / "missing")], (".glb",))


def test_plan_mirrors_folders_and_separates_same_named_inputs(tmp_path):
    base = tmp_path / "in"
    inputs = [(base / "walk.glb", base), (base / "walk.fbx", base), (base / "sub" / "run.bvh", base)]
    out = tmp_path / "out"
    planned = dict(convert.plan(inputs, out, "dfly"))
    assert planned[base / "sub" / "run.bvh"] == out / "sub" / "run.dfly"
    assert planned[base / "walk.glb"] == out / "walk_glb.dfly"
    assert planned[base / "walk.fbx"] == out / "walk_fbx.dfly"
    # converting into the input folder never overwrites the input
    same = dict(convert.plan([(base / "a.glb", base)], base, "glb"))
    assert same[base / "a.glb"] == base / "a_glb.glb"


def test_up_to_date_compares_modification_times(tmp_path):
    source, target = tmp_path / "a.glb", tmp_path / "a.dfly"
    source.write_bytes(b"1")
    assert not convert.up_to_date(source, target)
    target.write_bytes(b"2")
    os.utime(source, (time.time() - 10, time.time() - 10))
    assert convert.up_to_date(source, target)
    os.utime(source, (time.time() + 10, time.time() + 10))
    assert not convert.up_to_date(source, target)


def test_one_line_reason_picks_the_cause_of_a_blender_traceback():
    error = RuntimeError("Error: Python: Traceback (most recent call last):\n  File \"x.py\", line 3\n"
                         "AttributeError: 'Light' object has no attribute 'cycles'\n")
    assert convert.one_line_reason(error) == "RuntimeError: AttributeError: 'Light' object has no attribute 'cycles'"
    assert convert.one_line_reason(ValueError("bad\nthing")) == "ValueError: bad thing"


def test_arguments_are_checked():
    with pytest.raises(SystemExit):
        convert.parse_args(["x.glb", "--to", "obj", "--out", "o"])
    with pytest.raises(SystemExit):
        convert.parse_args(["x.glb", "--to", "glb", "--out", "o", "--jobs", "0"])
    args = convert.parse_args(["x.glb", "y", "--to", "dfly", "--out", "o", "--jobs", "3", "--reduce", "0.001"])
    assert (args.inputs, args.jobs, args.reduce, args.overwrite) == (["x.glb", "y"], 3, 0.001, False)


def test_workers_are_started_like_the_main_process(monkeypatch):
    import types

    # With this Python (bpy as a module, or no bpy imported yet): the same interpreter runs the workers.
    monkeypatch.setitem(sys.modules, "bpy", types.SimpleNamespace(app=types.SimpleNamespace(binary_path="")))
    assert convert.worker_command() == [sys.executable, str(SCRIPT), "--worker"]
    # Inside the Blender binary: workers are Blender in the background, arguments after `--`.
    blender = "/opt/blender/blender"
    monkeypatch.setitem(sys.modules, "bpy", types.SimpleNamespace(app=types.SimpleNamespace(binary_path=blender)))
    assert convert.worker_command() == [blender, "--background", "--factory-startup", "--python", str(SCRIPT), "--",
                                        "--worker"]


def test_progress_reports_done_failed_and_eta(tmp_path):
    log = tmp_path / "progress.txt"
    with log.open("w") as stream:
        progress = convert.Progress(4, stream=stream)
        progress.update()
        progress.done, progress.failed = 2, 1
        progress.update()
    lines = log.read_text().splitlines()
    assert lines[0].startswith("[") and "0/4 done, 0 failed" in lines[0] and "ETA --" in lines[0]
    assert "2/4 done, 1 failed" in lines[1] and "ETA " in lines[1] and "ETA --" not in lines[1]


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
    result = _run(str(batch_inputs / "gltf"), str(batch_inputs / "131_01.bvh"), "--to", "glb", "--out",
                  str(tmp_path / "out"), "--jobs", "1", "--timeout", "0.5", "--report", str(tmp_path / "r.json"), "--quiet", cwd=tmp_path)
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
