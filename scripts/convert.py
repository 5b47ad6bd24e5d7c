"""Batch conversion of animated models through Dragonfly: many files, several worker processes, one report.

Run it with the ``bpy`` module or inside Blender (arguments after ``--`` in the second form)::

    python scripts/convert.py IN... --to dfly|glb|gltf|fbx|bvh --out DIR [--jobs N] [--reduce TOL]
                              [--overwrite] [--report report.json] [--scheduler tcp://HOST:PORT | local:N]
    blender --background --factory-startup --python scripts/convert.py -- IN... --to glb --out DIR

``IN`` are files or folders (searched recursively by extension). Inputs: whatever the core's format registry
(``dragonfly_addon.core.formats``: ``.dfly``, DirectX ``.x``, BVH) or Blender (``dragonfly_addon.io``: glTF/GLB,
FBX, ...) reads; outputs likewise. A file whose input and output formats the core both reads and writes (``.x`` or
``.dfly`` or ``.bvh`` to ``.dfly`` or ``.x``) is converted without Blender: in this process with ``--jobs 1``, in
plain-Python worker processes otherwise. Every other file is converted in a fresh Blender state (factory settings)
by one of ``--jobs`` Blender worker processes. A file that fails (or crashes or hangs its worker) is reported with a
one-line reason and the rest go on; the exit code is 1 when any file failed. Outputs are written to a temporary
folder inside ``--out`` and renamed into place, so a partial file never carries the final name; a re-run skips
outputs newer than their inputs unless ``--overwrite``.

Workers are separate processes that speak one JSON object per line over their stdin/stdout (their chatter goes to
a log), started with the same interpreter as the main process: the Blender binary (``--background
--factory-startup --python convert.py -- --worker``) or this Python with the ``bpy`` module; bpy-free workers are
this Python (``convert.py --worker --core``). Python's multiprocessing cannot start Blender-binary workers, and a
worker that segfaults on a bad file must cost that file only, not the pool. With ``--scheduler`` the same workers run
on a Dask cluster instead of the local pool (``scripts/convert_dask.py``; paths must be the same on every worker).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import selectors
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if importlib.util.find_spec("dragonfly_addon") is None:  # e.g. inside the Blender binary: use this checkout
    sys.path.insert(0, str(ROOT))

PROTOCOL_TAG = "@dragonfly-convert@ "



# --- formats: the core's registry and Blender's importers/exporters ----------------------------------------

def _core_formats(need: str) -> set[str]:
    from dragonfly_addon.core.formats import FORMATS

    return {extension for extension, entry in FORMATS.items() if getattr(entry, need) is not None}


def input_suffixes() -> tuple[str, ...]:
    """The input extensions: what the core's registry reads (``.dfly``, ``.x``, ``.bvh``, and formats registered
    by other modules) and what the bridge imports through Blender (``dragonfly_addon.io.IMPORTERS``)."""
    from dragonfly_addon.io import IMPORTERS

    return tuple(sorted(_core_formats("read") | set(IMPORTERS)))


def output_formats() -> tuple[str, ...]:
    """The ``--to`` choices (no dot): what the core's registry writes and what the bridge exports."""
    from dragonfly_addon.io import EXPORTERS

    return tuple(sorted(extension.lstrip(".") for extension in _core_formats("write") | set(EXPORTERS)))


def core_route(source: Path, target: Path) -> bool:
    """True when the core both reads ``source`` and writes ``target``: the file converts without Blender."""
    return source.suffix.lower() in _core_formats("read") and target.suffix.lower() in _core_formats("write")


# --- planning (main process, no bpy) -----------------------------------------------------------------------

@dataclass
class Job:
    source: str
    output: str
    to: str
    reduce: float | None = None
    compress: float | None = None
    route: str = "blender"  # blender | core (bpy-free)


@dataclass
class Result:
    source: str
    output: str
    status: str  # converted | skipped | failed
    seconds: float = 0.0
    output_bytes: int = 0
    reason: str = ""
    notes: list[str] = field(default_factory=list)


def find_inputs(paths: list[str], suffixes: tuple[str, ...]) -> list[tuple[Path, Path]]:
    """``(file, base)`` pairs: every file named, and every file under a folder with a known suffix, sorted."""
    found: dict[Path, Path] = {}
    for raw in paths:
        path = Path(raw)
        if path.is_dir():
            for file in sorted(path.rglob("*")):
                hidden = any(part.startswith(".") for part in file.relative_to(path).parts)  # incl. staging
                if file.is_file() and file.suffix.lower() in suffixes and not hidden:
                    found.setdefault(file.resolve(), path.resolve())
        elif path.is_file():
            found.setdefault(path.resolve(), path.resolve().parent)
        else:
            raise SystemExit(f"convert: no such file or folder: {raw}")
    return sorted(found.items())


def plan(inputs: list[tuple[Path, Path]], out: Path, to: str) -> list[tuple[Path, Path]]:
    """Map each input to ``out/<path relative to its folder argument>.<to>``; same-named inputs keep their suffix."""
    targets = [(source, out / source.relative_to(base).with_suffix("." + to)) for source, base in inputs]
    counts: dict[Path, int] = {}
    for _, target in targets:
        counts[target] = counts.get(target, 0) + 1
    resolved = []
    for source, target in targets:
        if counts[target] > 1 or target == source:  # a.glb and a.fbx, or converting a.glb to glb in place
            target = target.with_name(f"{source.stem}_{source.suffix.lstrip('.').lower()}.{to}")
        resolved.append((source, target))
    return resolved


def up_to_date(source: Path, target: Path) -> bool:
    return target.exists() and target.stat().st_mtime >= source.stat().st_mtime


# --- the conversion itself (worker process or, bpy-free, this one) -----------------------------------------

def _factory_reset():
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    return bpy.context


def import_model_file(context, source: Path):
    """Import ``source`` into the (fresh) scene and return its armature object (``io.import_file``)."""
    from dragonfly_addon.io import import_file

    return import_file(context, str(source))


def export_model_file(context, armature, target: Path) -> None:
    """Write ``armature`` (its meshes and actions) to ``target``, in the format its extension names."""
    from dragonfly_addon.io import export_file

    export_file(context, armature, str(target))


def transform_model(model, job: Job):
    """``--reduce`` then ``--compress`` on every take (``core.offline.models``); returns the model and one note per
    take and job."""
    from dragonfly_addon.core.offline.models import compress_model, reduce_model

    notes: list[str] = []
    if job.reduce is not None:
        model, reports = reduce_model(model, job.reduce)
        notes += [f"{r.take}: {r.keys_before} -> {r.keys_after} keys, max error {r.max_error:.3g}" for r in reports]
    if job.compress is not None:
        model, reports = compress_model(model, job.compress)
        notes += [f"{r.take}: compressed {r.ratio:.1f}:1 ({r.bytes_before} -> {r.bytes_after} bytes), max error "
                  f"{r.max_error:.3g}" for r in reports]
    return model, notes


def staging_dir(target: Path) -> Path:
    """Where jobs write before renaming into place: beside the target (same file system), hidden, per target. Each
    attempt writes in its own subfolder (:func:`attempt_dir`), so two attempts at one file (a cluster re-running a
    file whose worker was lost, while the lost worker's converter still runs) never write into each other's."""
    return target.parent / f".{target.name}.converting"


def attempt_dir(target: Path, pid: int | None = None) -> Path:
    """The staging subfolder of the converting process ``pid`` (default: this one) for ``target``."""
    return staging_dir(target) / str(os.getpid() if pid is None else pid)


def remove_attempt(target: Path, pid: int | None = None) -> None:
    """Remove one attempt's staging subfolder, and the per-target folder once no other attempt uses it."""
    shutil.rmtree(attempt_dir(target, pid), ignore_errors=True)
    try:
        staging_dir(target).rmdir()
    except OSError:  # another attempt is writing there (or it is gone already)
        pass


#: the staging folder this process is writing into (the parent watchdog removes it when the parent dies)
_current_attempt: list[Path] = []


def one_line_reason(error: BaseException) -> str:
    """The exception as one line. Blender's operator errors are multi-line: ``Error: <report>`` lines, or a Python
    traceback from the add-on, then ``Location: .../bpy/ops.py:NNN`` (where the operator was called, not the
    cause); the reason is the importer's own message (the traceback's last line and the add-on frame that raised
    it, or the report lines), never the ``Location`` line."""
    if isinstance(error, ImportFailed):
        return str(error)[:400]
    lines = [line.strip() for line in str(error).strip().splitlines() if line.strip()]
    lines = [line for line in lines if not line.startswith("Location: ")]
    name = type(error).__name__
    if any("Traceback (most recent call last)" in line for line in lines):
        frames = [line for line in lines if line.startswith('File "')]
        message = lines[-1]
        if frames:  # File "/.../io_anim_bvh/import_bvh.py", line 288, in read_bvh
            where = frames[-1][len('File "'):].split('", line ')
            place = "/".join(Path(where[0]).parts[-2:])
            line_and_function = where[1].replace(", in ", " in ") if len(where) > 1 else ""
            message += f" (at {place}:{line_and_function})"
        return f"{name}: {message}"[:400]
    reports = [line.removeprefix("Error: ") for line in lines]
    return f"{name}: {' '.join(reports)}"[:400]


class ImportFailed(Exception):
    """Blender's importer failed on a file the core also reads: the message is Blender's one-line reason and the
    core reader's diagnosis of the same file (which names the line or offset; Blender's add-ons often do not)."""


def _import_explained(context, source: Path):
    try:
        return import_model_file(context, source)
    except Exception as error:
        if source.suffix.lower() not in _core_formats("read"):
            raise
        from dragonfly_addon.core.formats import read_model

        try:
            read_model(source)
        except Exception as diagnosis:  # noqa: BLE001 (any reader error is the diagnosis)
            raise ImportFailed(f"{one_line_reason(error)}; Dragonfly's reader: {one_line_reason(diagnosis)}") \
                from error
        raise


def _staged(job: Job, write, log: bool = True) -> Result:
    """Run ``write(staged_path) -> notes`` in a fresh staging folder beside the target, then rename what it wrote
    into place (side files first, the target last); any failure becomes a failed Result with a one-line reason
    (and, with ``log``, its traceback on stderr: a worker's log)."""
    started = time.perf_counter()
    target = Path(job.output)
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = attempt_dir(target)
    shutil.rmtree(staging, ignore_errors=True)  # left by a killed worker that had this process id
    staging.mkdir(parents=True)
    _current_attempt[:] = [staging]
    try:
        staged = staging / target.name
        notes = write(staged)
        produced = sorted(staging.iterdir(), key=lambda p: p == staged)  # side files (.bin, textures) first
        if not staged.exists():
            raise ValueError(f"the {job.to} exporter wrote no {target.name}")
        size = 0
        for path in produced:
            size += path.stat().st_size
            os.replace(path, target.parent / path.name)
        return Result(job.source, job.output, "converted", time.perf_counter() - started, size, notes=notes)
    except Exception as error:  # noqa: BLE001 (one bad file must not stop the batch: report it in one line)
        reason = one_line_reason(error)
        if log:
            traceback.print_exc()  # into the worker log
        return Result(job.source, job.output, "failed", time.perf_counter() - started, reason=reason)
    finally:
        _current_attempt.clear()
        remove_attempt(target)


def _write_through_blender(job: Job, staged: Path) -> list[str]:
    context = _factory_reset()
    armature = _import_explained(context, Path(job.source))
    if job.reduce is None and job.compress is None:
        export_model_file(context, armature, staged)
        return []
    from dragonfly_addon.io.model import armature_to_model, model_to_scene

    model, _ = armature_to_model(armature, context=context)
    model, notes = transform_model(model, job)
    if job.to == "dfly":
        from dragonfly_addon.core import dfly

        dfly.save(model, staged)
    else:
        context = _factory_reset()
        armature = model_to_scene(context, model)
        export_model_file(context, armature, staged)
    return notes


def _write_with_core(job: Job, staged: Path) -> list[str]:
    import numpy as np

    from dragonfly_addon.core.formats import Y_UP_TO_Z_UP, format_of, read_model, write_model
    from dragonfly_addon.core.formats.directx_x import rotate_model

    # Blender's importers turn Y-up formats to its Z-up and its exporters turn back; the bpy-free route does the
    # same turn, so a file converts to the same model by either route
    model = read_model(job.source)
    if format_of(job.source, "read").up_axis == "Y":
        model = rotate_model(model, np.array(Y_UP_TO_Z_UP))
    model, notes = transform_model(model, job)
    if format_of(staged, "write").up_axis == "Y":
        model = rotate_model(model, np.array(Y_UP_TO_Z_UP).T)
    write_model(model, staged)
    return notes


def convert(job: Job) -> Result:
    """Convert one file in a fresh Blender state; writes through a temp folder then renames into place."""
    return _staged(job, lambda staged: _write_through_blender(job, staged))


def convert_core(job: Job, log: bool = True) -> Result:
    """Convert one file the core reads and writes, without Blender (same staging and rename as :func:`convert`)."""
    return _staged(job, lambda staged: _write_with_core(job, staged), log)


#: test hook: a worker given a file of this name exits at once (exit code 70), like a converter that segfaults
CRASH_HOOK = "DRAGONFLY_CONVERT_TEST_CRASH_ON"
#: test hook: a worker given a file of this name never answers, like a converter stuck in an importer
HANG_HOOK = "DRAGONFLY_CONVERT_TEST_HANG_ON"


def _watch_parent(parent: int) -> None:
    """End this worker (and its staging folder) when the process that started it is gone: a Dask worker killed
    mid-file must not leave its converter writing while the cluster converts the file again elsewhere."""
    while os.getppid() == parent:
        time.sleep(0.25)
    for staging in _current_attempt:
        shutil.rmtree(staging, ignore_errors=True)
    os._exit(75)


def _import_converters() -> None:
    """Import the readers, writers and offline jobs a conversion uses (seconds on a loaded machine)."""
    import importlib

    from dragonfly_addon.core import formats, offline  # noqa: F401

    for module in ("dfly", "bvh", "directx_x", "gltf"):
        importlib.import_module(f"dragonfly_addon.core.formats.{module}")


def worker_main(core: bool = False) -> int:
    """Serve jobs: one JSON job per stdin line, one JSON result per stdout line (tagged; Blender's prints go to
    stderr, which the main process sends to a log). A ``core`` worker never imports bpy; a worker whose parent
    dies exits."""
    threading.Thread(target=_watch_parent, args=(os.getppid(),), daemon=True).start()
    crash_on, hang_on = os.environ.get(CRASH_HOOK), os.environ.get(HANG_HOOK)
    protocol = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)  # everything else printed (Python or C) lands in the log
    sys.stdout = sys.stderr
    if core:
        sys.modules["bpy"] = None  # a Blender job sent here by mistake fails loudly instead of starting Blender
    else:
        import bpy  # noqa: F401  (fail here, loudly, if this Python has no Blender)
    _import_converters()  # before "ready": --timeout bounds a conversion, not this process's imports
    protocol.write(PROTOCOL_TAG + json.dumps({"ready": True}) + "\n")
    for line in sys.stdin:
        if not line.strip():
            continue
        job = Job(**json.loads(line))
        if crash_on and Path(job.source).name == crash_on:
            os._exit(70)
        if hang_on and Path(job.source).name == hang_on:
            threading.Event().wait()
        result = convert_core(job) if core else convert(job)
        protocol.write(PROTOCOL_TAG + json.dumps(asdict(result)) + "\n")
    return 0


# --- the pools (main process) ------------------------------------------------------------------------------

def worker_command() -> list[str]:
    """How to start a Blender worker."""
    script = str(Path(__file__).resolve())
    bpy = sys.modules.get("bpy")
    binary = getattr(getattr(bpy, "app", None), "binary_path", "") if bpy else ""
    if binary:  # inside the Blender binary: workers are Blender too
        return [binary, "--background", "--factory-startup", "--python", script, "--", "--worker"]
    return [sys.executable, script, "--worker"]


def core_worker_command() -> list[str]:
    """How to start a bpy-free worker: this Python, never Blender."""
    return [sys.executable, str(Path(__file__).resolve()), "--worker", "--core"]


class Worker:
    """One worker process; reads its tagged result lines without blocking (its stdout may carry other lines)."""

    def __init__(self, command: list[str], log, threads: int | None = None) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        if threads is not None:  # N workers on N cores: one compute thread each, unless the caller chose otherwise
            for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
                env.setdefault(name, str(threads))
            if threads == 1:
                env.setdefault("DRAGONFLY_THREADS", "1")
        self.process = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, env=env)
        os.set_blocking(self.process.stdout.fileno(), False)
        self.buffer = b""
        self.job: Job | None = None
        self.started = 0.0
        self.ready = False

    def send(self, job: Job) -> None:
        self.job, self.started = job, time.monotonic()
        self.process.stdin.write((json.dumps(asdict(job)) + "\n").encode())
        self.process.stdin.flush()

    def messages(self) -> list[dict] | None:
        """Protocol messages that arrived since the last call; None once the process has closed its stdout."""
        try:
            chunk = os.read(self.process.stdout.fileno(), 1 << 16)
        except BlockingIOError:
            return []
        if not chunk:
            return None
        self.buffer += chunk
        *lines, self.buffer = self.buffer.split(b"\n")
        tag = PROTOCOL_TAG.encode()
        return [json.loads(line[len(tag):]) for line in lines if line.startswith(tag)]

    def stop(self) -> None:
        if self.process.poll() is None:
            try:
                self.process.stdin.close()
                self.process.wait(timeout=10)
            except (OSError, subprocess.TimeoutExpired):
                self.process.kill()
                self.process.wait()


class Progress:
    """One status line on stderr: a bar, files done / total, failed, elapsed and ETA."""

    def __init__(self, total: int, stream=sys.stderr, enabled: bool = True) -> None:
        self.total, self.stream, self.enabled = total, stream, enabled
        self.done = self.failed = 0
        self.started = time.monotonic()
        self.tty = getattr(stream, "isatty", lambda: False)()
        self.last = 0.0
        self.last_done = -1

    def update(self, final: bool = False) -> None:
        if not self.enabled or (final and not self.tty and self.done == self.last_done):
            return
        now = time.monotonic()
        if not final and not self.tty and now - self.last < 5.0 and self.done == self.last_done:
            return  # a log gets a line per finished file and every few seconds; a terminal a redraw
        self.last, self.last_done = now, self.done
        elapsed = now - self.started
        width = 30
        filled = int(width * self.done / self.total) if self.total else width
        eta_text = f"{elapsed / self.done * (self.total - self.done):.0f}s" if self.done else "--"
        line = (f"[{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total} done, {self.failed} failed, "
                f"{elapsed:.0f}s elapsed, ETA {eta_text}")
        self.stream.write(("\r" + line + ("\n" if final else "")) if self.tty else line + "\n")
        self.stream.flush()

    def finish(self, results: list[Result], result: Result) -> None:
        """Record one file's result: count it, say FAILED on its own line, redraw."""
        results.append(result)
        self.done += 1
        self.failed += result.status == "failed"
        if result.status == "failed":
            message = f"FAILED {result.source}: {result.reason}"
            self.stream.write(("\r\x1b[K" if self.tty else "") + message + "\n")
        self.update()


def _timed_out(timeout: float) -> str:
    return f"timed out after {timeout:g} s"


class _TimedOut(BaseException):
    """Raised by SIGALRM in the in-process loop (a BaseException, so the conversion's own handler lets it by)."""


def _alarm(signum, frame) -> None:
    raise _TimedOut


def run_in_process(jobs: list[Job], timeout: float, progress: Progress) -> list[Result]:
    """The bpy-free jobs one after another in this process; ``timeout`` applies where Python has an interval timer
    (POSIX, on the main thread: a SIGALRM ends the file, its staging folder goes with it)."""
    results: list[Result] = []
    timed = hasattr(signal, "setitimer") and threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGALRM, _alarm) if timed else None
    try:
        for job in jobs:
            started = time.monotonic()
            try:
                if timed:
                    signal.setitimer(signal.ITIMER_REAL, timeout)
                result = convert_core(job, log=False)  # the one-line reason is the report; no traceback
            except _TimedOut:
                shutil.rmtree(staging_dir(Path(job.output)), ignore_errors=True)
                result = Result(job.source, job.output, "failed", time.monotonic() - started,
                                reason=_timed_out(timeout))
            finally:
                if timed:
                    signal.setitimer(signal.ITIMER_REAL, 0)
            progress.finish(results, result)
    finally:
        if timed:
            signal.signal(signal.SIGALRM, previous)
    return results


def run_pool(jobs: list[Job], workers: int, timeout: float, log_dir: Path, progress: Progress,
             command: list[str] | None = None) -> list[Result]:
    """Run ``jobs`` on ``workers`` processes started with ``command`` (default: Blender workers); a worker that
    dies or exceeds ``timeout`` fails its file only."""
    command = command or worker_command()
    pending = list(reversed(jobs))
    results: list[Result] = []
    selector = selectors.DefaultSelector()
    pool: list[Worker] = []
    logs = []
    kind = "core-worker" if command[-1] == "--core" else "worker"

    def start(index: int) -> Worker:
        log = open(log_dir / f"{kind}-{index}.log", "a", encoding="utf-8")  # noqa: SIM115 (closed below)
        logs.append(log)
        worker = Worker(command, log, threads=max(1, (os.cpu_count() or 1) // workers) if workers > 1 else None)
        selector.register(worker.process.stdout, selectors.EVENT_READ, (index, worker))
        return worker

    def replace(index: int, worker: Worker, reason: str) -> None:
        selector.unregister(worker.process.stdout)
        worker.process.kill()
        worker.process.wait()
        if worker.job is not None:
            shutil.rmtree(staging_dir(Path(worker.job.output)), ignore_errors=True)
            progress.finish(results, Result(worker.job.source, worker.job.output, "failed",
                                            time.monotonic() - worker.started, reason=reason))
        pool[index] = start(index) if pending else None

    try:
        for index in range(min(workers, len(jobs))):
            pool.append(start(index))
        while pending or any(w is not None and w.job is not None for w in pool):
            for worker in pool:
                if worker is not None and worker.ready and worker.job is None and pending:
                    worker.send(pending.pop())
            for key, _ in selector.select(timeout=0.5):
                index, worker = key.data
                messages = worker.messages()
                if messages is None:  # the worker died (a crash in Blender): fail its file, start a new worker
                    code = worker.process.wait()
                    if worker.job is None and not worker.ready:
                        raise SystemExit(f"convert: a worker could not start (exit code {code}); see "
                                         f"{log_dir / f'{kind}-{index}.log'}")
                    replace(index, worker, f"worker crashed (exit code {code})")
                    continue
                for message in messages:
                    if message.get("ready"):
                        worker.ready = True
                    else:
                        worker.job = None
                        progress.finish(results, Result(**message))
            now = time.monotonic()
            for index, worker in enumerate(pool):
                if worker is not None and worker.job is not None and now - worker.started > timeout:
                    replace(index, worker, _timed_out(timeout))
            progress.update()
    finally:
        for worker in pool:
            if worker is not None:
                worker.stop()
        for log in logs:
            log.close()
    return results


def run_on_cluster(jobs: list[Job], scheduler: str, timeout: float, progress: Progress) -> list[Result]:
    """Every job on a Dask cluster (``scripts/convert_dask.py``): each Dask worker keeps its own conversion
    processes, Blender-backed or bpy-free by the job's route."""
    here = str(Path(__file__).resolve().parent)
    if here not in sys.path:  # convert.py loaded by path (tests, benchmarks): its sibling module by its own name
        sys.path.insert(0, here)
    import convert_dask as cluster

    results: list[Result] = []
    try:
        cluster.run([asdict(job) for job in jobs], scheduler, timeout, str(Path(__file__).resolve()),
                    lambda answer: progress.finish(results, Result(**answer)), progress.update)
    finally:
        for job in jobs:  # an attempt whose Dask worker was lost may have left its subfolder (see _watch_parent)
            staging = staging_dir(Path(job.output))
            if staging.is_dir():
                shutil.rmtree(staging, ignore_errors=True)
    return results


def run_jobs(jobs: list[Job], workers: int, timeout: float, log_dir: Path, progress: Progress) -> list[Result]:
    """The bpy-free jobs first (in this process with one job, else on plain-Python workers), then the Blender
    ones on Blender workers; no Blender starts when every file converts without it."""
    core = [job for job in jobs if job.route == "core"]
    blender = [job for job in jobs if job.route != "core"]
    results: list[Result] = []
    if core:
        if workers == 1 or len(core) == 1:
            results += run_in_process(core, timeout, progress)
        else:
            results += run_pool(core, workers, timeout, log_dir, progress, core_worker_command())
    if blender:
        results += run_pool(blender, workers, timeout, log_dir, progress)
    return results


# --- command line ------------------------------------------------------------------------------------------

def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="convert.py", description=__doc__.split("\n\n")[0],
                                     epilog="Inside Blender, put these arguments after `--`.")
    parser.add_argument("inputs", nargs="+", metavar="IN", help="model files or folders (recursive)")
    parser.add_argument("--to", required=True, choices=output_formats(), help="output format")
    parser.add_argument("--out", required=True, type=Path, help="output folder")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                        help="worker processes (default: number of cores)")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="run on a Dask cluster: tcp://HOST:PORT of its scheduler, or local:N for a LocalCluster "
                             "of N worker processes (needs dask[distributed]; paths must be the same on every worker)")
    parser.add_argument("--reduce", type=float, default=None, metavar="TOL",
                        help="key-frame reduction tolerance (model units) applied to every take")
    parser.add_argument("--compress", type=float, default=None, metavar="TOL",
                        help="store every take compressed (core.compress) within this tolerance (model units); "
                             "--to dfly only")
    parser.add_argument("--overwrite", action="store_true", help="convert even when the output is newer")
    parser.add_argument("--report", type=Path, help="write the summary as JSON to this file")
    parser.add_argument("--timeout", type=float, default=600.0, help="seconds per file before it counts as failed")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--via-blender", action="store_true",
                        help="convert every file through Blender, also those the core reads and writes (to compare "
                             "the two routes)")
    args = parser.parse_args(argv)
    if args.jobs < 1:
        parser.error("--jobs must be at least 1")
    if args.scheduler is not None and not args.scheduler.startswith(("tcp://", "tls://", "inproc://", "local:")):
        parser.error(f"--scheduler takes tcp://HOST:PORT or local:N, not {args.scheduler!r}")
    if args.scheduler is not None and args.scheduler.startswith("local:") \
            and not (args.scheduler[6:].isdigit() and int(args.scheduler[6:]) >= 1):
        parser.error(f"--scheduler local:N needs a number of workers N >= 1, not {args.scheduler!r}")
    if args.reduce is not None and not args.reduce >= 0:
        parser.error("--reduce must be >= 0")
    if args.compress is not None and not args.compress >= 0:
        parser.error("--compress must be >= 0")
    if args.compress is not None and args.to != "dfly":
        parser.error(f"--compress stores compressed takes, which only .dfly files hold (not --to {args.to})")
    return args


def make_jobs(args, planned: list[tuple[Path, Path]]) -> tuple[list[Job], list[Result]]:
    """The jobs to run, each on its route, and the skipped files' results (outputs newer than their inputs)."""
    jobs: list[Job] = []
    skipped: list[Result] = []
    for source, target in planned:
        if not args.overwrite and up_to_date(source, target):
            skipped.append(Result(str(source), str(target), "skipped", output_bytes=target.stat().st_size,
                                  reason="output is newer than the input"))
        else:
            route = "blender" if args.via_blender or not core_route(source, target) else "core"
            jobs.append(Job(str(source), str(target), args.to, args.reduce, args.compress, route))
    return jobs, skipped


def report(args, out: Path, results: list[Result], elapsed: float) -> dict:
    """Print the table and the totals; write ``--report``; returns the counts."""
    counts = {status: sum(r.status == status for r in results) for status in ("converted", "skipped", "failed")}
    print(f"{'status':9} {'seconds':>8} {'bytes':>11}  file")
    for r in results:
        tail = f"  ({r.reason})" if r.status == "failed" else ""
        print(f"{r.status:9} {r.seconds:8.2f} {r.output_bytes:11,}  {r.source} -> {r.output}{tail}")
    where = f"on {args.scheduler}" if args.scheduler else f"with {args.jobs} job(s)"
    print(f"{counts['converted']} converted, {counts['skipped']} skipped, {counts['failed']} failed "
          f"in {elapsed:.1f} s {where}")
    if args.report:
        summary = {"to": args.to, "out": str(out), "jobs": args.jobs, "scheduler": args.scheduler,
                   "reduce": args.reduce,
                   "compress": args.compress,
                   "seconds": elapsed, **counts, "files": [asdict(r) for r in results]}
        args.report.parent.mkdir(parents=True, exist_ok=True)
        temporary = args.report.with_name(f".{args.report.name}.tmp")
        temporary.write_text(json.dumps(summary, indent=2) + "\n")
        os.replace(temporary, args.report)
    return counts


def main(argv: list[str] | None = None) -> int:
    if argv is None:
        argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    if argv[:1] == ["--worker"]:
        return worker_main(core=argv[1:2] == ["--core"])
    args = parse_args(argv)
    started = time.monotonic()
    out: Path = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    planned = plan(find_inputs(args.inputs, input_suffixes()), out, args.to)
    jobs, results = make_jobs(args, planned)
    progress = Progress(len(jobs), enabled=not args.quiet)
    if jobs:
        with tempfile.TemporaryDirectory(prefix="dragonfly-convert-logs-") as log_dir:
            if args.scheduler:
                results += run_on_cluster(jobs, args.scheduler, args.timeout, progress)
            else:
                results += run_jobs(jobs, args.jobs, args.timeout, Path(log_dir), progress)
            progress.update(final=True)
    order = {str(source): i for i, (source, _) in enumerate(planned)}
    results.sort(key=lambda r: order[r.source])
    counts = report(args, out, results, time.monotonic() - started)
    return 1 if counts["failed"] else 0


if __name__ == "__main__":
    code = main()
    if "bpy" in sys.modules and getattr(sys.modules["bpy"], "app", None) \
            and getattr(sys.modules["bpy"].app, "binary_path", ""):
        sys.stdout.flush()
        os._exit(code)  # inside Blender, sys.exit would only end the script, not Blender's exit code
    sys.exit(code)
