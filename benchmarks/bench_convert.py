"""Batch conversion throughput: files per minute with 1 and 2 worker processes (scripts/convert.py).

Blender pool: the shared assets that Blender's importers and the bridge read (glTF/GLB, one BVH clip) are copied
until the batch holds a few dozen files, then converted to ``--to`` (default dfly) with ``--jobs 1`` and ``--jobs
2``. The baseline, measured in the same run, is the same files converted one after another in this process (one
Blender, factory settings per file, no workers): the pool's cost and its gain show as ratios against it.

Routes: a batch of files the core reads and writes (.x, two BVH clips, a .dfly) converted to .dfly by the
bpy-free route and, with ``--via-blender``, by Blender workers, with 1 and 2 jobs; the runs go round-robin for
``--rounds`` rounds and each figure is the median.

Cluster: the Blender pool's files (``--cluster-files`` of them) with ``--jobs 2``, with ``--scheduler local:2`` (a
Dask LocalCluster of 2 workers, each keeping one Blender conversion worker; its start-up is inside the figure), and
naively with one Blender process per file (convert.py run once per file, ``--jobs 1``), round-robin, medians.

Run: ``python benchmarks/bench_convert.py [--files 36] [--to dfly] [--route-files 12] [--cluster-files 12]
[--rounds 3] [--only routes|pool|cluster] [--no-naive] [--cluster-via-blender]``.
"""

from __future__ import annotations

import argparse
import importlib.util
import itertools
import json
import os
import resource
import shutil
import statistics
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
#: files both routes convert (the .dfly is written from the .x by make_route_batch)
ROUTE_SOURCES = ["x/anim_test.x", "bvh/131_01.bvh", "bvh/01_01.bvh", "anim_test.dfly"]


def _convert_module():
    spec = importlib.util.spec_from_file_location("dragonfly_convert_script", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def make_batch(folder: Path, count: int, sources: list[str] = SOURCES, assets: Path = ASSETS) -> list[Path]:
    files = []
    for i in range(count):
        source = assets / sources[i % len(sources)]
        target = folder / f"{i:03d}_{source.name}"
        shutil.copy(source, target)
        files.append(target)
    return files


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def make_route_batch(folder: Path, count: int) -> list[Path]:
    from dragonfly_addon.core import read_model, save

    assets = folder / "assets"
    (assets / "x").mkdir(parents=True)
    (assets / "bvh").mkdir()
    for name in ROUTE_SOURCES[:3]:
        shutil.copy(ASSETS / name, assets / name)
    save(read_model(ASSETS / "x" / "anim_test.x"), assets / "anim_test.dfly")
    inputs = folder / "in"
    inputs.mkdir()
    return make_batch(inputs, count, ROUTE_SOURCES, assets)


def _kind(process) -> str:
    """Which part of a convert.py run a process of its tree is (for :func:`_sampled_run`)."""
    command = " ".join(process.cmdline())
    if "--worker" in command:
        return "converters"
    if "multiprocessing" in command:
        return "dask workers"
    return "main process"


def _sampled_run(command: list[str], env: dict | None, cpu: dict[str, float]) -> subprocess.CompletedProcess:
    """Run ``command``, polling its process tree every 0.1 s; adds each process's last seen CPU seconds (user +
    system) to ``cpu`` by :func:`_kind` (a process's last 0.1 s before it exits is missed)."""
    import psutil

    seen: dict[int, tuple[str, float]] = {}
    with subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env) as process:
        root = psutil.Process(process.pid)
        while process.poll() is None:
            try:
                tree = [root, *root.children(recursive=True)]
            except psutil.NoSuchProcess:
                break
            for member in tree:
                try:
                    with member.oneshot():
                        times = member.cpu_times()
                        kind = seen[member.pid][0] if member.pid in seen else _kind(member)
                        seen[member.pid] = (kind, times.user + times.system)
                except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
                    pass
            time.sleep(0.1)
        stdout, stderr = process.communicate()
    for kind, seconds in seen.values():
        cpu[kind] = cpu.get(kind, 0.0) + seconds
    return subprocess.CompletedProcess(command, process.returncode, stdout, stderr)


def run_pool(inputs: Path, out: Path, to: str, jobs: int, *extra: str, env: dict | None = None,
             cpu_by_kind: dict[str, float] | None = None) -> tuple[float, dict, float]:
    """Wall seconds, the JSON report, and the CPU seconds the main process and its workers used (with
    ``cpu_by_kind``, also by part of the process tree, sampled: :func:`_sampled_run`)."""
    report = out.with_suffix(".json")
    cpu = _children_cpu()
    started = time.perf_counter()
    command = [sys.executable, str(SCRIPT), str(inputs), "--to", to, "--out", str(out), "--jobs", str(jobs),
               "--overwrite", "--quiet", "--report", str(report), *extra]
    if cpu_by_kind is not None:
        result = _sampled_run(command, env, cpu_by_kind)
    else:
        result = subprocess.run(command, capture_output=True, text=True, check=False, env=env)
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


def bench_pool(tmp: Path, count: int, to: str) -> None:
    inputs = tmp / "in"
    inputs.mkdir()
    files = make_batch(inputs, count)
    print(f"Blender pool: {len(files)} files ({', '.join(Path(s).name for s in SOURCES)} repeated) -> .{to}, "
          f"{os.cpu_count()} cores")
    base_out = tmp / "baseline"
    base_out.mkdir()
    base_seconds, base_failed, base_cpu = run_in_process(files, base_out, to)
    base_rate = len(files) / base_seconds * 60
    # cores busy = CPU seconds / wall seconds: near 1 with 2 jobs means the other core was not free
    print(f"{'run':30} {'seconds':>8} {'files/min':>10} {'vs baseline':>12} {'cores busy':>11} {'failed':>7}")
    print(f"{'baseline: in-process loop':30} {base_seconds:8.2f} {base_rate:10.1f} {1.0:11.2f}x "
          f"{base_cpu / base_seconds:11.2f} {base_failed:7d}")
    rates = {}
    for jobs in (1, 2):
        seconds, summary, cpu = run_pool(inputs, tmp / f"out{jobs}", to, jobs)
        rates[jobs] = len(files) / seconds * 60
        print(f"{f'convert.py --jobs {jobs}':30} {seconds:8.2f} {rates[jobs]:10.1f} {rates[jobs] / base_rate:11.2f}x "
              f"{cpu / seconds:11.2f} {summary['failed']:7d}")
    print(f"speed-up of 2 jobs over 1 job: {rates[2] / rates[1]:.2f}x")


def bench_routes(tmp: Path, count: int, rounds: int) -> None:
    """The same bpy-free-convertible files by both routes, round-robin, medians."""
    files = make_route_batch(tmp / "routes", count)
    runs = {(route, jobs): [] for route in ("Blender", "bpy-free") for jobs in (1, 2)}
    for _ in range(rounds):
        for (route, jobs), seconds_list in runs.items():
            extra = ("--via-blender",) if route == "Blender" else ()
            seconds, summary, _ = run_pool(files[0].parent, tmp / "routes" / f"out-{route}-{jobs}", "dfly", jobs,
                                           *extra)
            if summary["failed"]:
                raise SystemExit(f"bench_convert: {summary['failed']} file(s) failed by the {route} route")
            seconds_list.append(seconds)
    print(f"routes: {len(files)} files ({', '.join(Path(s).name for s in ROUTE_SOURCES)} repeated) -> .dfly, "
          f"median of {rounds} round-robin rounds")
    print(f"{'route':10} {'jobs':>4} {'median s':>9} {'min s':>7} {'max s':>7} {'files/min':>10} {'vs Blender':>11}")
    for (route, jobs), seconds in runs.items():
        median = statistics.median(seconds)
        blender = statistics.median(runs["Blender", jobs])
        print(f"{route:10} {jobs:4d} {median:9.2f} {min(seconds):7.2f} {max(seconds):7.2f} "
              f"{len(files) / median * 60:10.1f} {blender / median:10.1f}x")


def blender_start_seconds(workers: int = 2) -> float:
    """Wall seconds until ``workers`` Blender conversion workers started together all say they are ready (what the
    local pool pays before its first file, and each Dask worker's plugin before its first)."""
    started = time.perf_counter()
    processes = [subprocess.Popen([sys.executable, str(SCRIPT), "--worker"], stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, stderr=subprocess.DEVNULL) for _ in range(workers)]
    for process in processes:
        while not process.stdout.readline().startswith(b"@dragonfly-convert@ "):
            pass
    seconds = time.perf_counter() - started
    for process in processes:
        process.stdin.close()
        process.wait()
    return seconds


def cluster_breakdown(wall: float, timings: dict, files: int) -> dict[str, float]:
    """Where a ``--scheduler`` run's wall time went (seconds), from convert_dask's timings file."""
    marks, rows = timings["marks"], [row for row in timings["files"] if row["task"]]
    by_worker: dict[str, list] = {}
    for row in sorted(rows, key=lambda r: r["task"][0]):
        by_worker.setdefault(row["worker"], []).append(row)
    first_task = [tasks[0]["task"][0] - marks["plugin"] for tasks in by_worker.values()]
    gaps = [b["task"][0] - a["task"][1] for tasks in by_worker.values() for a, b in itertools.pairwise(tasks)]
    return {
        "outside run(): interpreter, planning, report": wall - (marks["closed"] - marks["run"]),
        "cluster start (LocalCluster + Client)": marks["connected"] - marks["run"],
        "upload_file": marks["uploaded"] - marks["connected"],
        "register_plugin": marks["plugin"] - marks["uploaded"],
        "submit": marks["submitted"] - marks["plugin"],
        "plugin -> first task start (median of workers)": statistics.median(first_task),
        "first converter start on a worker (median)": statistics.median(
            tasks[0]["task"][2] for tasks in by_worker.values()),
        "converting (sum of file seconds / workers)": sum(r["seconds"] or 0 for r in rows) / max(1, len(by_worker)),
        "task overhead outside the converter (per file, median)": statistics.median(
            r["task"][1] - r["task"][0] - r["task"][2] - (r["seconds"] or 0) for r in rows),
        "gap between a worker's tasks (per file, median)": statistics.median(gaps) if gaps else 0.0,
        "gaps between tasks (sum / workers)": sum(gaps) / max(1, len(by_worker)),
        "task end -> client has result (per file, median)": statistics.median(
            r["received"] - r["task"][1] for r in rows),
        "last result -> plugin removed": marks["unregistered"] - marks["gathered"],
        "client + cluster close": marks["closed"] - marks["unregistered"],
    }


def bench_cluster(tmp: Path, count: int, rounds: int, to: str, naive: bool = True,
                  via_blender: bool = False) -> None:
    """``--jobs 2`` against ``--scheduler local:2`` and one Blender process per file, same files, round-robin; then
    where the cluster's time went (medians of the rounds) beside the pool's Blender start."""
    inputs = tmp / "cluster-in"
    inputs.mkdir()
    files = make_batch(inputs, count)
    runs: dict[str, list[float]] = {"convert.py --jobs 2": [], "convert.py --scheduler local:2": []}
    if naive:
        runs["one Blender process per file"] = []
    breakdowns: list[dict[str, float]] = []
    pool_converting: list[float] = []
    starts: list[float] = []
    loads: list[float] = []
    cpus: dict[str, list[dict[str, float]]] = {name: [] for name in runs if not name.startswith("one")}
    timings_path = tmp / "cluster-timings.json"
    for round_index in range(rounds):
        starts.append(blender_start_seconds(2))
        # every other round in the reverse order: a load that rises or falls during a round favours neither
        for name, seconds_list in (list(runs.items()) if round_index % 2 == 0 else list(runs.items())[::-1]):
            loads.append(os.getloadavg()[0])
            out = tmp / f"cluster-out-{round_index}-{len(seconds_list)}-{name.split()[-1]}"
            if name.startswith("one"):
                started = time.perf_counter()
                for file in files:
                    _, summary, _ = run_pool(file, out, to, 1, *(("--via-blender",) if via_blender else ()))
                    if summary["failed"]:
                        raise SystemExit(f"bench_convert: {file.name} failed: {summary['files'][0]['reason']}")
                seconds_list.append(time.perf_counter() - started)
                continue
            cluster = "scheduler" in name
            extra = (("--scheduler", "local:2") if cluster else ()) + (("--via-blender",) if via_blender else ())
            env = dict(os.environ, DRAGONFLY_CONVERT_TIMINGS=str(timings_path)) if cluster else None
            cpus[name].append({})
            seconds, summary, _ = run_pool(inputs, out, to, 2, *extra, env=env, cpu_by_kind=cpus[name][-1])
            if summary["failed"]:
                raise SystemExit(f"bench_convert: {summary['failed']} file(s) failed with {name}")
            seconds_list.append(seconds)
            if cluster:
                breakdowns.append(cluster_breakdown(seconds, json.loads(timings_path.read_text()), len(files)))
            else:
                pool_converting.append(sum(f["seconds"] for f in summary["files"]) / 2)
    route = "through Blender (--via-blender)" if via_blender else "each by its route"
    print(f"cluster: {len(files)} files ({', '.join(Path(s).name for s in SOURCES)} repeated) -> .{to} {route}, median of "
          f"{rounds} round-robin rounds (wall time includes starting the pool or the cluster)")
    pool = statistics.median(runs["convert.py --jobs 2"])
    print(f"{'run':32} {'median s':>9} {'min s':>7} {'max s':>7} {'files/min':>10} {'vs --jobs 2':>12}")
    for name, seconds in runs.items():
        median = statistics.median(seconds)
        print(f"{name:32} {median:9.2f} {min(seconds):7.2f} {max(seconds):7.2f} {len(files) / median * 60:10.1f} "
              f"{pool / median:11.2f}x")
    overhead = statistics.median(runs["convert.py --scheduler local:2"]) / pool - 1
    print(f"cluster overhead over the local pool: {overhead * 100:+.1f}% (goal: within 10%)")
    print("where the time went (seconds, medians of the rounds):")
    print(f"  --jobs 2: wall {pool:.2f}; 2 Blender workers started together {statistics.median(starts):.2f}; "
          f"converting (sum of file seconds / 2) {statistics.median(pool_converting):.2f}")
    print("  --scheduler local:2:")
    for key in breakdowns[0]:
        print(f"    {key:56} {statistics.median(b[key] for b in breakdowns):7.3f}")
    # CPU seconds are less sensitive than wall seconds to the other processes sharing the cores
    print("CPU seconds by part of the process tree (sampled every 0.1 s, medians of the rounds):")
    kinds = ("main process", "dask workers", "converters")
    print(f"  {'run':32} " + " ".join(f"{kind:>13}" for kind in kinds) + f" {'total':>8}")
    for name, samples in cpus.items():
        print(f"  {name:32} " + " ".join(f"{statistics.median(c.get(kind, 0.0) for c in samples):13.2f}"
                                         for kind in kinds)
              + f" {statistics.median(sum(c.values()) for c in samples):8.2f}")
    print(f"load average (1 min) before each run: median {statistics.median(loads):.2f}, "
          f"min {min(loads):.2f}, max {max(loads):.2f}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--files", type=int, default=36, help="Blender pool batch size (shared assets repeated)")
    parser.add_argument("--to", default="dfly", help="Blender pool output format (dfly, glb, ...)")
    parser.add_argument("--route-files", type=int, default=12, help="routes batch size (.x, .bvh, .dfly repeated)")
    parser.add_argument("--cluster-files", type=int, default=12, help="cluster comparison batch size")
    parser.add_argument("--rounds", type=int, default=3, help="round-robin rounds of the routes and cluster runs")
    parser.add_argument("--only", choices=("pool", "routes", "cluster"), help="run one part only")
    parser.add_argument("--no-naive", action="store_true",
                        help="cluster comparison without the (slow) one-Blender-process-per-file runs")
    parser.add_argument("--cluster-via-blender", action="store_true",
                        help="cluster comparison with --via-blender (every file through Blender workers)")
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
        if args.only in (None, "pool"):
            bench_pool(tmp, args.files, args.to)
        if args.only in (None, "routes"):
            bench_routes(tmp, args.route_files, args.rounds)
        if args.only in (None, "cluster"):
            try:
                import distributed  # noqa: F401
            except ImportError:
                print("bench_convert: cluster comparison needs dask[distributed]; skipped")
            else:
                bench_cluster(tmp, args.cluster_files, args.rounds, args.to, not args.no_naive,
                              args.cluster_via_blender)
    print(f"load average before the run: {load[0]:.2f} on {os.cpu_count()} cores")
    return 0


if __name__ == "__main__":
    sys.exit(main())
