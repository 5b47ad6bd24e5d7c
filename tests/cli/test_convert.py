"""scripts/convert.py without Blender: planning, the format lists, and real batches of .x / .bvh / .dfly files by the
bpy-free route (run in a subprocess whose ``bpy`` import fails, so Blender cannot have been used). The batches that
need Blender are in ``tests/blender/test_convert_blender.py``."""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from dragonfly_addon import core
from dragonfly_addon.core.formats import Y_UP_TO_Z_UP, read_model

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
    assert convert.one_line_reason(error) == ("RuntimeError: AttributeError: 'Light' object has no attribute 'cycles' "
                                              "(at x.py:3)")
    assert convert.one_line_reason(ValueError("bad\nthing")) == "ValueError: bad thing"


#: what bpy 5.0's BVH importer raises on a truncated clip (copied from a real run): the traceback, then the line
#: where the operator was called, which the report used to show as the reason
BLENDER_BVH_ERROR = """Error: Python: Traceback (most recent call last):
  File "/venv/bpy/5.0/scripts/addons_core/io_anim_bvh/__init__.py", line 134, in execute
    return import_bvh.load(context, report=self.report, **keywords)
           ^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^
  File "/venv/bpy/5.0/scripts/addons_core/io_anim_bvh/import_bvh.py", line 288, in read_bvh
    rx = radians(float(line[channels[3]]))
                       ~~~~^^^^^^^^^^^^^
IndexError: list index out of range
Location: /venv/bpy/5.0/scripts/modules/bpy/ops.py:109
"""


def test_one_line_reason_of_blender_operator_errors_is_the_importers_message_not_the_location():
    assert convert.one_line_reason(RuntimeError(BLENDER_BVH_ERROR)) == \
        "RuntimeError: IndexError: list index out of range (at io_anim_bvh/import_bvh.py:288 in read_bvh)"
    report = RuntimeError("Error: Bad GLB: file size doesn't match\n")  # an operator's report, no traceback
    assert convert.one_line_reason(report) == "RuntimeError: Bad GLB: file size doesn't match"
    located = RuntimeError("Error: Cannot open file\nLocation: /venv/bpy/ops.py:109\n")
    assert convert.one_line_reason(located) == "RuntimeError: Cannot open file"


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


def test_format_lists_come_from_the_core_registry_and_blenders_importers(monkeypatch):
    from dragonfly_addon.core import formats
    from dragonfly_addon.io import EXPORTERS, IMPORTERS

    assert set(convert.input_suffixes()) == {e for e, f in formats.FORMATS.items() if f.read} | set(IMPORTERS)
    assert set(convert.output_formats()) == {e.lstrip(".") for e, f in formats.FORMATS.items() if f.write} \
        | {e.lstrip(".") for e in EXPORTERS}
    assert {"dfly", "x", "glb", "fbx", "bvh"} <= set(convert.output_formats())
    monkeypatch.setattr(formats, "FORMATS", dict(formats.FORMATS))
    formats.register_format(".dfx", "test (.dfx)", read=lambda path: None, write=lambda model, path: None)
    assert ".dfx" in convert.input_suffixes() and "dfx" in convert.output_formats()
    assert convert.parse_args(["a.x", "--to", "dfx", "--out", "o"]).to == "dfx"


def test_the_route_is_bpy_free_exactly_when_the_core_reads_and_writes():
    route = convert.core_route
    assert route(Path("a.x"), Path("a.dfly")) and route(Path("a.BVH"), Path("a.x"))
    assert route(Path("a.dfly"), Path("b.x"))
    assert route(Path("a.glb"), Path("a.dfly")) and route(Path("a.x"), Path("a.gltf"))  # the core reads and writes glTF
    assert not route(Path("a.fbx"), Path("a.dfly"))  # only Blender reads FBX
    assert not route(Path("a.dfly"), Path("a.bvh"))  # the core reads .bvh but has no writer


def test_a_failed_write_leaves_no_file_under_the_final_name(tmp_path):
    target = tmp_path / "out" / "model.dfly"
    job = convert.Job(str(tmp_path / "model.x"), str(target), "dfly", route="core")

    def half_written(staged: Path):
        staged.write_bytes(b"DFLY partial")
        raise OSError("disk full")

    result = convert._staged(job, half_written, log=False)
    assert (result.status, result.reason) == ("failed", "OSError: disk full")
    assert not target.exists() and not list((tmp_path / "out").iterdir())


# --- real batches by the bpy-free route ----------------------------------------------------------------------

#: run the script with ``import bpy`` failing in this process and in every Python it starts (sitecustomize)
NO_BPY = "import sys\nsys.modules['bpy'] = None\nsys.modules['mathutils'] = None\n"


def _run_without_bpy(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    site = cwd / "no-bpy-site"
    site.mkdir(exist_ok=True)
    (site / "sitecustomize.py").write_text(NO_BPY)
    path = [str(site), str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(path))
    return subprocess.run([sys.executable, str(SCRIPT), *args], cwd=cwd, capture_output=True, text=True,
                          timeout=600, check=False, env=env)


def _rotated(points: np.ndarray) -> np.ndarray:
    return points @ np.array(Y_UP_TO_Z_UP).T


def _joints(model, times=None) -> np.ndarray:
    """Model-space joint positions (times, bones, 3) over the first take (or the rest pose)."""
    take = model.takes[0]
    times = np.linspace(take.start, take.end, 5) if times is None else times
    return core.to_root(core.local_matrices(core.sample(take, model.skeleton, times)), model.skeleton)[..., :3, 3]


@pytest.fixture
def core_inputs(tmp_path) -> Path:
    assets = _assets()
    inputs = tmp_path / "in"
    (inputs / "bvh").mkdir(parents=True)
    shutil.copy(assets / "x" / "anim_test.x", inputs)
    shutil.copy(assets / "bvh" / "01_01.bvh", inputs / "bvh")
    shutil.copy(assets / "bvh" / "131_01.bvh", inputs / "bvh")
    from test_dfly import build_model

    core.save(build_model(), inputs / "built.dfly")
    clip = (assets / "bvh" / "131_01.bvh").read_bytes()
    (inputs / "bvh" / "truncated.bvh").write_bytes(clip[:clip.index(b"MOTION") + 20000])  # 29 of 994 frames
    (inputs / "garbage.x").write_bytes(bytes(range(7, 256)) * 3)
    return inputs


@pytest.mark.parametrize("jobs", [1, 2])  # in this process; on plain-Python worker processes
def test_bpy_free_batch_converts_reports_bad_files_and_skips_on_rerun(core_inputs, tmp_path, jobs):
    out, report_path = tmp_path / "out", tmp_path / "report.json"
    result = _run_without_bpy(str(core_inputs), "--to", "dfly", "--out", str(out), "--jobs", str(jobs), "--report",
                              str(report_path), cwd=tmp_path)
    assert result.returncode == 1, result.stdout + result.stderr
    report = json.loads(report_path.read_text())
    by_name = {Path(f["source"]).name: f for f in report["files"]}
    assert (report["converted"], report["failed"], report["skipped"]) == (4, 2, 0)
    assert "4 converted, 0 skipped, 2 failed" in result.stdout
    assert "done, 2 failed" in result.stderr  # the progress line
    # the readers' own messages: the file and the line
    truncated, garbage = by_name["truncated.bvh"], by_name["garbage.x"]
    assert truncated["status"] == garbage["status"] == "failed"
    assert truncated["reason"] == (f"DragonflyFormatError: {core_inputs / 'bvh' / 'truncated.bvh'}: line 217: "
                                   "'Frames: 994' but the file has 29 frame lines")
    assert garbage["reason"].startswith("DragonflyFormatError: garbage.x: line 1: not a DirectX .x file")
    assert f"FAILED {truncated['source']}: {truncated['reason']}" in result.stderr
    assert "Traceback" not in result.stderr
    assert not (out / "bvh" / "truncated.dfly").exists() and not (out / "garbage.dfly").exists()
    assert not [p for p in out.rglob(".*")], "a staging folder was left behind"

    for name in ("anim_test.x", "01_01.bvh", "131_01.bvh", "built.dfly"):
        entry = by_name[name]
        source, output = Path(entry["source"]), Path(entry["output"])
        assert entry["status"] == "converted" and output.stat().st_size == entry["output_bytes"] > 0
        assert output == out / source.relative_to(core_inputs).with_suffix(".dfly")
        original, written = read_model(source), core.load(output)
        assert written.skeleton.names == original.skeleton.names
        assert [(t.name, t.key_count) for t in written.takes] == [(t.name, t.key_count) for t in original.takes]
        # .x and .bvh are Y-up: turned to Blender's Z-up as the Blender route turns them; .dfly stays as it is
        expected = _rotated(_joints(original)) if source.suffix in (".x", ".bvh") else _joints(original)
        np.testing.assert_allclose(_joints(written), expected, atol=1e-5)

    again = _run_without_bpy(str(core_inputs), "--to", "dfly", "--out", str(out), "--jobs", str(jobs), "--quiet",
                             cwd=tmp_path)
    assert again.returncode == 1 and "0 converted, 4 skipped, 2 failed" in again.stdout


def test_bpy_free_batch_to_x_round_trips_and_the_no_bpy_wrapper_bites(core_inputs, tmp_path):
    out = tmp_path / "x"
    core.save(read_model(core_inputs / "anim_test.x"), core_inputs / "from_x.dfly")  # what .x holds, in a .dfly
    result = _run_without_bpy(str(core_inputs / "anim_test.x"), str(core_inputs / "from_x.dfly"), "--to", "x",
                              "--out", str(out), "--jobs", "2", "--quiet", cwd=tmp_path)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "2 converted, 0 skipped, 0 failed" in result.stdout
    # .x -> .x: turned to Z-up and back, the same model
    original, written = read_model(core_inputs / "anim_test.x"), read_model(out / "anim_test.x")
    np.testing.assert_allclose(_joints(written), _joints(original), atol=1e-5)
    np.testing.assert_allclose(written.geometry.positions, original.geometry.positions, atol=1e-5)
    # .dfly (Z-up) -> .x (Y-up): turned back
    dfly_model, dfly_x = core.load(core_inputs / "from_x.dfly"), read_model(out / "from_x.x")
    np.testing.assert_allclose(_rotated(_joints(dfly_x)), _joints(dfly_model), atol=1e-5)
    # A file only Blender converts, under the same wrapper: its Blender worker cannot start, so the runs above did
    # not use Blender without failing.
    fbx = tmp_path / "model.fbx"
    fbx.write_bytes(b"Kaydara FBX Binary  \0")
    blocked = _run_without_bpy(str(fbx), "--to", "dfly", "--out", str(tmp_path / "fbx"), "--quiet", cwd=tmp_path)
    assert blocked.returncode != 0 and "a worker could not start" in blocked.stderr + blocked.stdout


def test_bpy_free_reduce_and_compress_notes(core_inputs, tmp_path):
    report_path = tmp_path / "r.json"
    result = _run_without_bpy(str(core_inputs / "anim_test.x"), str(core_inputs / "built.dfly"), "--to", "dfly",
                              "--out", str(tmp_path / "out"), "--reduce", "0.001", "--compress", "0.001", "--jobs",
                              "1", "--quiet", "--report", str(report_path), cwd=tmp_path)
    assert result.returncode == 0, result.stdout + result.stderr
    files = {Path(f["source"]).name: f for f in json.loads(report_path.read_text())["files"]}
    built = core.load(core_inputs / "built.dfly")
    notes = files["built.dfly"]["notes"]
    assert len(notes) == 2 * len(built.takes)
    for take, reduced, compressed in zip(built.takes, notes[:len(built.takes)], notes[len(built.takes):], strict=True):
        assert re.fullmatch(rf"{re.escape(take.name)}: {take.key_count} -> \d+ keys, max error \S+", reduced)
        assert re.fullmatch(rf"{re.escape(take.name)}: compressed \d+\.\d:1 \(\d+ -> \d+ bytes\), max error \S+",
                            compressed)
    written = core.load(tmp_path / "out" / "built.dfly")
    assert all(core.encoding(t) is not None for t in written.takes if t.key_count)
    np.testing.assert_allclose(_joints(written), _joints(built), atol=0.01)


@pytest.mark.parametrize("jobs", [1, 2])
def test_bpy_free_timeout_fails_the_file_and_leaves_nothing(core_inputs, tmp_path, jobs):
    # compressing the 994-frame clip at a tight tolerance takes seconds: a 0.3 s budget ends it, in this process
    # (SIGALRM) or by killing its worker; the small .x still converts (given a budget it can meet).
    clips = tmp_path / "clips"
    clips.mkdir()
    shutil.copy(core_inputs / "bvh" / "131_01.bvh", clips / "a.bvh")
    shutil.copy(core_inputs / "bvh" / "131_01.bvh", clips / "b.bvh")
    report_path = tmp_path / "r.json"
    result = _run_without_bpy(str(clips), "--to", "dfly", "--out", str(tmp_path / "out"), "--compress", "0.0001",
                              "--timeout", "0.3", "--jobs", str(jobs), "--quiet", "--report", str(report_path),
                              cwd=tmp_path)
    assert result.returncode == 1, result.stdout + result.stderr
    files = json.loads(report_path.read_text())["files"]
    assert [(f["status"], f["reason"]) for f in files] == [("failed", "timed out after 0.3 s")] * 2
    assert not list((tmp_path / "out").iterdir())


# --- the same batches on a Dask cluster (--scheduler local:N), bpy-free route ------------------------------------

def _comparable(report: dict, out: Path) -> list[tuple]:
    """What must not depend on where a batch ran: each file's name, status, reason, output size and bytes."""
    rows = []
    for f in report["files"]:
        output = Path(f["output"])
        content = output.read_bytes() if f["status"] == "converted" else None
        rows.append((Path(f["source"]).name, output.relative_to(out).as_posix(), f["status"], f["reason"],
                     f["output_bytes"], f["notes"], content))
    return rows


def test_bpy_free_batch_on_a_local_dask_cluster_matches_the_local_pool(core_inputs, tmp_path):
    pytest.importorskip("distributed")
    runs = {}
    for name, where in (("pool", ("--jobs", "2")), ("dask", ("--scheduler", "local:2"))):
        out, report_path = tmp_path / name, tmp_path / f"{name}.json"
        result = _run_without_bpy(str(core_inputs), "--to", "dfly", "--out", str(out), *where, "--report",
                                  str(report_path), cwd=tmp_path)
        assert result.returncode == 1, result.stdout + result.stderr
        assert "4 converted, 0 skipped, 2 failed" in result.stdout and "done, 2 failed" in result.stderr
        assert not [p for p in out.rglob(".*")], "a staging folder was left behind"
        runs[name] = _comparable(json.loads(report_path.read_text()), out)
    assert runs["dask"] == runs["pool"]
    again = _run_without_bpy(str(core_inputs), "--to", "dfly", "--out", str(tmp_path / "dask"), "--scheduler",
                             "local:2", "--quiet", cwd=tmp_path)
    assert again.returncode == 1 and "0 converted, 4 skipped, 2 failed" in again.stdout


def _converter_parents(dask_worker) -> list[int]:
    """(On a Dask worker) the parent process of each idle converter its plugin holds."""
    import psutil

    plugin = dask_worker.plugins["dragonfly-convert"]
    return [psutil.Process(c.process.pid).ppid() for idle in plugin.idle.values() for c in idle]


def test_local_n_is_a_local_cluster_of_n_worker_processes_each_owning_its_converters(core_inputs, tmp_path,
                                                                                     monkeypatch):
    """``--scheduler local:N``'s cluster: N nanny-run worker processes (not threads of this one), each started with
    the plugin, whose converters are its own children; the Dask settings reach the workers."""
    pytest.importorskip("distributed")
    import dask

    monkeypatch.syspath_prepend(str(SCRIPT.parent))  # the workers are spawned with this sys.path: convert_dask
    import convert_dask
    with dask.config.set(convert_dask.LOCAL_CONFIG):
        plugin = convert_dask.ConversionWorkers(str(SCRIPT), {"core": 2}, wait=False)
        client, cluster = convert_dask.connect("local:2", plugin)
    try:
        assert cluster.processes and len(cluster.workers) == 2
        pids = client.run(os.getpid)
        assert len(set(pids.values())) == 2 and os.getpid() not in pids.values()
        parents = client.run(_converter_parents)
        assert {address: [pids[address]] for address in pids} == parents  # one converter each, the worker's child
        assert set(client.run(dask.config.get, "distributed.worker.profile.enabled").values()) == {False}
        job = asdict(convert.Job(str(core_inputs / "anim_test.x"), str(tmp_path / "anim_test.dfly"), "dfly",
                                 route="core"))
        answer = client.submit(convert_dask.convert_on_worker, job, 60.0, pure=False).result()
        assert answer["result"]["status"] == "converted", answer
        assert read_model(tmp_path / "anim_test.dfly").skeleton.bone_count > 0
    finally:
        client.close()
        cluster.close()


def test_a_file_that_crashes_its_worker_every_time_fails_after_one_retry_and_the_batch_goes_on(core_inputs,
                                                                                                 tmp_path,
                                                                                                 monkeypatch):
    pytest.importorskip("distributed")
    shutil.copy(core_inputs / "anim_test.x", core_inputs / "crash.x")
    # the conversion worker given crash.x exits at once (convert.CRASH_HOOK), on every Dask worker, every time
    monkeypatch.setenv(convert.CRASH_HOOK, "crash.x")
    report_path = tmp_path / "r.json"
    result = _run_without_bpy(str(core_inputs), "--to", "dfly", "--out", str(tmp_path / "out"), "--scheduler",
                              "local:2", "--quiet", "--report", str(report_path), cwd=tmp_path)
    assert result.returncode == 1, result.stdout + result.stderr
    files = {Path(f["source"]).name: f for f in json.loads(report_path.read_text())["files"]}
    assert files["crash.x"]["status"] == "failed"
    assert files["crash.x"]["reason"] == "worker crashed (exit code 70) (tried twice)"
    assert sorted(n for n, f in files.items() if f["status"] == "converted") == ["01_01.bvh", "131_01.bvh",
                                                                               "anim_test.x", "built.dfly"]
    assert "4 converted, 0 skipped, 3 failed" in result.stdout
    assert not (tmp_path / "out" / "crash.dfly").exists()
    assert not [p for p in (tmp_path / "out").rglob(".*")]


def test_a_file_that_hangs_past_the_timeout_is_retried_once_then_failed(core_inputs, tmp_path, monkeypatch):
    pytest.importorskip("distributed")
    clips = tmp_path / "clips"
    clips.mkdir()
    shutil.copy(core_inputs / "bvh" / "131_01.bvh", clips / "stuck.bvh")  # never answered (convert.HANG_HOOK)
    shutil.copy(core_inputs / "garbage.x", clips)  # fails at once, by the reader: not retried, reported as is
    monkeypatch.setenv(convert.HANG_HOOK, "stuck.bvh")
    report_path = tmp_path / "r.json"
    result = _run_without_bpy(str(clips), "--to", "dfly", "--out", str(tmp_path / "out"), "--timeout", "8",
                              "--scheduler", "local:2", "--quiet", "--report", str(report_path), cwd=tmp_path)
    assert result.returncode == 1, result.stdout + result.stderr
    files = {Path(f["source"]).name: f for f in json.loads(report_path.read_text())["files"]}
    assert (files["stuck.bvh"]["status"], files["stuck.bvh"]["reason"]) == ("failed",
                                                                            "timed out after 8 s (tried twice)")
    assert files["garbage.x"]["reason"].startswith("DragonflyFormatError: garbage.x: line 1: not a DirectX .x file")
    assert not list((tmp_path / "out").iterdir())


def test_scheduler_addresses_are_checked():
    with pytest.raises(SystemExit):
        convert.parse_args(["x.x", "--to", "dfly", "--out", "o", "--scheduler", "127.0.0.1:8786"])
    with pytest.raises(SystemExit):
        convert.parse_args(["x.x", "--to", "dfly", "--out", "o", "--scheduler", "local:0"])
    assert convert.parse_args(["x.x", "--to", "dfly", "--out", "o", "--scheduler", "local:3"]).scheduler == "local:3"
