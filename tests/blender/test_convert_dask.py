"""scripts/convert.py on Dask clusters with Blender-backed conversion workers, on this machine's loopback: a
``LocalCluster`` gives the local pool's outputs and report; a scheduler and two workers started as processes lose no
file when one worker is killed mid-batch. (The bpy-free cluster runs, the crash and hang retries, are in
tests/cli/test_convert.py.)"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_convert import _comparable

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "convert.py"
ASSETS = ROOT.parent / "shared" / "assets"
DASK = Path(sys.executable).with_name("dask")

pytest.importorskip("bpy")
pytest.importorskip("distributed")


def _assets() -> Path:
    if not ASSETS.is_dir():
        pytest.skip(f"shared assets not found at {ASSETS}")
    return ASSETS


def _run(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], cwd=cwd, capture_output=True, text=True,
                          timeout=900, check=False)


@pytest.fixture
def mixed_inputs(tmp_path) -> Path:
    """glTF and FBX (Blender's importers), .x (bpy-free to .dfly), and bad files."""
    assets = _assets()
    inputs = tmp_path / "in"
    (inputs / "gltf").mkdir(parents=True)
    shutil.copy(assets / "gltf" / "RiggedSimple" / "RiggedSimple.glb", inputs / "gltf")
    shutil.copy(assets / "gltf" / "RiggedFigure" / "RiggedFigure.glb", inputs / "gltf")
    shutil.copy(assets / "fbx" / "huesitos.fbx", inputs)
    shutil.copy(assets / "x" / "anim_test.x", inputs)
    (inputs / "gltf" / "broken.glb").write_bytes(b"glTF\x02\x00\x00\x00" + bytes(range(256)) * 4)
    (inputs / "garbage.x").write_bytes(bytes(range(7, 256)) * 3)
    return inputs


def test_a_local_dask_cluster_gives_the_local_pools_outputs_and_report(mixed_inputs, tmp_path):
    runs = {}
    for name, where in (("pool", ("--jobs", "2")), ("dask", ("--scheduler", "local:2"))):
        out, report_path = tmp_path / name, tmp_path / f"{name}.json"
        result = _run(str(mixed_inputs), "--to", "dfly", "--out", str(out), *where, "--report", str(report_path),
                      cwd=tmp_path)
        assert result.returncode == 1, result.stdout + result.stderr
        assert "4 converted, 0 skipped, 2 failed" in result.stdout and "done, 2 failed" in result.stderr
        # glTF has a bpy-free reader: its own message, naming the byte
        assert (f"FAILED {mixed_inputs / 'gltf' / 'broken.glb'}: DragonflyFormatError: "
                f"{mixed_inputs / 'gltf' / 'broken.glb'}: byte 8: GLB length") in result.stderr
        assert not [p for p in out.rglob(".*")], "a staging folder was left behind"
        runs[name] = _comparable(json.loads(report_path.read_text()), out)
    # .dfly bytes are a function of the model: the same files, byte for byte, and the same report rows
    assert runs["dask"] == runs["pool"]
    again = _run(str(mixed_inputs), "--to", "dfly", "--out", str(tmp_path / "dask"), "--scheduler", "local:2",
                 "--quiet", cwd=tmp_path)
    assert again.returncode == 1 and "0 converted, 4 skipped, 2 failed" in again.stdout


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _start(*args: str, log: Path) -> subprocess.Popen:
    with log.open("ab") as stream:
        return subprocess.Popen([str(DASK), *args], stdout=stream, stderr=subprocess.STDOUT,
                                start_new_session=True)


def _wait_for_workers(address: str, count: int, deadline: float) -> None:
    from distributed import Client

    with Client(address, timeout=60) as client:
        client.wait_for_workers(count, timeout=max(1.0, deadline - time.monotonic()))


def _children(pid: int) -> list[int]:
    import psutil

    try:
        return [child.pid for child in psutil.Process(pid).children()]
    except psutil.NoSuchProcess:
        return []


def test_a_worker_killed_mid_batch_loses_no_file(tmp_path):
    assets = _assets()
    inputs = tmp_path / "in"
    inputs.mkdir()
    sources = ["gltf/RiggedSimple/RiggedSimple.glb", "gltf/RiggedFigure/RiggedFigure.glb", "fbx/huesitos.fbx"]
    for i in range(9):
        source = assets / sources[i % len(sources)]
        shutil.copy(source, inputs / f"{i:02d}_{source.name}")
    (inputs / "broken.glb").write_bytes(b"glTF\x02\x00\x00\x00" + bytes(range(256)) * 4)
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    processes = [_start("scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard",
                        log=tmp_path / "scheduler.log")]
    try:
        _wait_port = time.monotonic() + 60
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                if time.monotonic() > _wait_port:
                    pytest.fail(f"dask scheduler did not start: {(tmp_path / 'scheduler.log').read_text()}")
                time.sleep(0.2)
        workers = [_start("worker", address, "--host", "127.0.0.1", "--nthreads", "1", "--no-nanny",
                          "--no-dashboard", log=tmp_path / f"worker-{i}.log") for i in range(2)]
        processes += workers
        _wait_for_workers(address, 2, time.monotonic() + 120)

        out, report_path = tmp_path / "out", tmp_path / "report.json"
        batch = subprocess.Popen([sys.executable, str(SCRIPT), str(inputs), "--to", "dfly", "--out", str(out),
                                  "--scheduler", address, "--quiet", "--report", str(report_path)],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        processes.append(batch)
        # kill the first worker once it is converting: its converter has started and a file is being staged
        victim = workers[0]
        deadline = time.monotonic() + 300
        while not (_children(victim.pid) and list(out.glob(".*.converting")) and list(out.glob("*.dfly"))):
            assert batch.poll() is None, "the batch ended before a worker could be killed"
            assert time.monotonic() < deadline, "the first worker never converted a file"
            time.sleep(0.05)
        converters = _children(victim.pid)
        victim.send_signal(signal.SIGKILL)
        victim.wait()
        stdout, stderr = batch.communicate(timeout=600)

        assert batch.returncode == 1, stdout + stderr  # broken.glb
        report = json.loads(report_path.read_text())
        names = [Path(f["source"]).name for f in report["files"]]
        assert sorted(names) == sorted(p.name for p in inputs.iterdir()), "a file was lost or reported twice"
        statuses = {Path(f["source"]).name: f for f in report["files"]}
        assert statuses["broken.glb"]["status"] == "failed"
        assert (report["converted"], report["failed"]) == (9, 1), [(n, f["status"], f["reason"])
                                                                   for n, f in statuses.items()]
        from dragonfly_addon.core import dfly

        for name, entry in statuses.items():
            if entry["status"] == "converted":
                output = Path(entry["output"])
                assert output.stat().st_size == entry["output_bytes"] > 0
                assert dfly.load(output).skeleton.bone_count > 0, name  # whole files only
        assert sorted(p.name for p in out.iterdir()) == sorted(f"{Path(n).stem}.dfly" for n in names
                                                               if n != "broken.glb"), "a staging or stray file"
        # the killed worker's converters did not outlive it (convert.py's parent watchdog)
        import psutil

        time.sleep(1.0)
        assert not [pid for pid in converters if psutil.pid_exists(pid)
                    and psutil.Process(pid).status() != psutil.STATUS_ZOMBIE]
    finally:
        for process in reversed(processes):
            if process.poll() is None:
                process.send_signal(signal.SIGTERM)
                try:
                    process.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait()
    assert os.path.exists(report_path)
