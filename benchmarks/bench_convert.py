"""Batch conversion throughput: files per minute with 1 and 2 worker processes (scripts/convert.py).

The shared assets that Blender's importers and the bridge read (glTF/GLB, one BVH clip) are copied until the
batch holds a few dozen files, then converted to ``--to`` (default dfly) with ``--jobs 1`` and ``--jobs 2``. The
baseline, measured in the same run, is the same files converted one after another in this process (one Blender,
factory settings per file, no workers): the pool's cost (process start, a Blender per worker) and its gain show
as ratios against it. Run: ``python benchmarks/bench_convert.py [--files 36] [--to dfly]``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "convert.py"
ASSETS = ROOT.parent / "shared" / "assets"
SOURCES = ["gltf/RiggedSimple/RiggedSimple.glb", "gltf/RiggedFigure/RiggedFigure.glb", "gltf/CesiumMan/CesiumMan.glb",
           "gltf/SimpleSkin/SimpleSkin.gltf", "bvh/131_01.bvh"]


def _convert_module():
    spec = importlib.util.spec_from_file_location("dragonfly_convert_script", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def make_batch(folder: Path, count: int) -> list[Path]:
    files = []
    for i in range(count):
        source = ASSETS / SOURCES[i % len(SOURCES)]
        target = folder / f"{i:03d}_{source.name}"
        shutil.copy(source, target)
        files.append(target)
    return files


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def run_pool(inputs: Path, out: Path, to: str, jobs: int) -> tuple[float, dict, float]:
    """Wall seconds, the JSON report, and the CPU seconds the main process and its workers used."""
    report = out.with_suffix(".json")
    cpu = _children_cpu()
    started = time.perf_counter()
    result = subprocess.run([sys.executable, str(SCRIPT), str(inputs), "--to", to, "--out", str(out), "--jobs",
                             str(jobs), "--overwrite", "--quiet", "--report", str(report)],
                            capture_output=True, text=True, check=False)
    seconds = time.perf_counter() - started
    cpu = _children_cpu() - cpu
    summary = json.loads(report.read_text()) if report.exists() else {}
    if result.returncode not in (0, 1) or not summary:
        raise SystemExit(f"convert.py failed ({result.returncode}):\n{result.stdout}\n{result.stderr}")
    return seconds, summary, cpu


def run_in_process(files: list[Path], out: Path, to: str) -> tuple[float, int, float]:
    convert = _convert_module()
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    quiet = os.open(os.devnull, os.O_WRONLY)
    os.dup2(quiet, 1)  # Blender's importers talk; the workers' logs swallow that, so do the same here
    os.dup2(quiet, 2)
    try:
        cpu = time.process_time()
        started = time.perf_counter()
        failed = 0
        for source in files:
            result = convert.convert(convert.Job(str(source), str(out / f"{source.stem}.{to}"), to))
            failed += result.status == "failed"
        return time.perf_counter() - started, failed, time.process_time() - cpu
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, quiet):
            os.close(fd)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--files", type=int, default=36, help="batch size (shared assets repeated)")
    parser.add_argument("--to", default="dfly", help="output format (dfly, glb, ...)")
    args = parser.parse_args()
    try:
        import bpy  # noqa: F401
    except ImportError:
        print("bench_convert: needs the bpy module; skipped")
        return 0
    if not ASSETS.is_dir():
        print(f"bench_convert: shared assets not found at {ASSETS}; skipped")
        return 0
    load = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="dragonfly-bench-convert-") as tmp:
        tmp = Path(tmp)
        inputs = tmp / "in"
        inputs.mkdir()
        files = make_batch(inputs, args.files)
        print(f"batch: {len(files)} files ({', '.join(Path(s).name for s in SOURCES)} repeated) -> .{args.to}, "
              f"{os.cpu_count()} cores")
        base_out = tmp / "baseline"
        base_out.mkdir()
        base_seconds, base_failed, base_cpu = run_in_process(files, base_out, args.to)
        base_rate = len(files) / base_seconds * 60
        # cores busy = CPU seconds / wall seconds: near 1 with 2 jobs means the other core was not free
        print(f"{'run':30} {'seconds':>8} {'files/min':>10} {'vs baseline':>12} {'cores busy':>11} {'failed':>7}")
        print(f"{'baseline: in-process loop':30} {base_seconds:8.2f} {base_rate:10.1f} {1.0:11.2f}x "
              f"{base_cpu / base_seconds:11.2f} {base_failed:7d}")
        rates = {}
        for jobs in (1, 2):
            seconds, summary, cpu = run_pool(inputs, tmp / f"out{jobs}", args.to, jobs)
            rates[jobs] = len(files) / seconds * 60
            print(f"{f'convert.py --jobs {jobs}':30} {seconds:8.2f} {rates[jobs]:10.1f} {rates[jobs] / base_rate:11.2f}x "
                  f"{cpu / seconds:11.2f} {summary['failed']:7d}")
        print(f"speed-up of 2 jobs over 1 job: {rates[2] / rates[1]:.2f}x; load average before the run: "
              f"{load[0]:.2f} on {os.cpu_count()} cores")
    return 0


if __name__ == "__main__":
    sys.exit(main())
