"""scripts/convert.py's conversions on a Dask cluster (``--scheduler tcp://HOST:PORT`` or ``--scheduler local:N``).

Each Dask worker owns, through the :class:`ConversionWorkers` worker plugin, long-lived conversion processes (the
same ``convert.py --worker`` JSON-line processes as the local pool: Blender-backed, or ``--worker --core`` for the
bpy-free route) and feeds them one file at a time, so Blender starts once per Dask worker thread, not per file. The
plugin restarts a process that died. A file whose conversion crashes or hangs its process (past ``--timeout``) is
submitted once more, preferring another worker, then reported failed; a Dask worker lost mid-file is Dask's to
recover (the scheduler runs its tasks again elsewhere; ``KilledWorker`` after its ``allowed-failures``), and its
converters exit with it (convert.py's parent watchdog), so each file ends converted once or failed. Inputs and
outputs are paths: every worker must see the same file system at the same paths, and run an environment with
Dragonfly's dependencies (bpy for the Blender route) and Dask. Nothing here imports Dragonfly: the client sends this
module to a running cluster's workers (``Client.upload_file``); they need ``dask[distributed]`` and the shared
``convert.py``. ``local:N`` starts a ``LocalCluster`` of N single-threaded worker processes (each with its nanny)
whose plugin is given at their start, so Blender starts while they register; it sets the Dask options a cluster of
Blender feeders wants (:data:`LOCAL_CONFIG`: no profiler, no work stealing, one file in flight per worker).
"""

from __future__ import annotations

import json
import os
import selectors
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

from distributed import WorkerPlugin

PLUGIN_NAME = "dragonfly-convert"
PROTOCOL_TAG = "@dragonfly-convert@ "  # convert.PROTOCOL_TAG


class ConverterLost(Exception):
    """The conversion process died or hung on a file (the file may be retried on another worker)."""


class Converter:
    """One long-lived ``convert.py --worker`` process: one JSON job line in, one tagged JSON result line out."""

    def __init__(self, command: list[str], log_path: Path, startup_timeout: float = 300.0, wait: bool = True) -> None:
        """Start the process; with ``wait``, also wait until it says it is ready (else :meth:`wait_ready` does, so
        its start-up overlaps whatever the caller does meanwhile)."""
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "DRAGONFLY_THREADS"):
            env.setdefault(name, "1")  # one file per Dask worker thread: one compute thread each
        if env.get("MALLOC_TRIM_THRESHOLD_") == "65536":  # a Dask nanny's setting for its worker, not for Blender
            del env["MALLOC_TRIM_THRESHOLD_"]
        self.log_path = log_path
        with open(log_path, "ab") as log:
            self.process = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log,
                                            env=env)
        os.set_blocking(self.process.stdout.fileno(), False)
        self.buffer = b""
        self.deadline = time.monotonic() + startup_timeout
        self.ready = False
        if wait:
            self.wait_ready()

    def wait_ready(self) -> None:
        """Block until the process has said it is ready (``RuntimeError`` if it says something else or dies)."""
        if self.ready:
            return
        try:
            message = self._receive(self.deadline)
        except (ConverterLost, TimeoutError) as error:
            self.kill()
            raise RuntimeError(f"conversion worker did not start ({error or 'timed out'}); see {self.log_path}") \
                from None
        if not message.get("ready"):
            raise RuntimeError("conversion worker did not say it was ready")
        self.ready = True

    def _receive(self, deadline: float) -> dict:
        tag = PROTOCOL_TAG.encode()
        with selectors.DefaultSelector() as selector:
            selector.register(self.process.stdout, selectors.EVENT_READ)
            while True:
                while b"\n" in self.buffer:
                    line, self.buffer = self.buffer.split(b"\n", 1)
                    if line.startswith(tag):
                        return json.loads(line[len(tag):])
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError
                if selector.select(timeout=min(left, 1.0)):
                    chunk = os.read(self.process.stdout.fileno(), 1 << 16)
                    if not chunk:
                        code = self.process.wait()
                        raise ConverterLost(f"worker crashed (exit code {code})")
                    self.buffer += chunk

    def convert(self, job: dict, timeout: float) -> dict:
        """The job's result message; :class:`ConverterLost` when the process dies or exceeds ``timeout``."""
        try:
            self.process.stdin.write((json.dumps(job) + "\n").encode())
            self.process.stdin.flush()
        except OSError:
            raise ConverterLost(f"worker crashed (exit code {self.process.wait()})") from None
        try:
            return self._receive(time.monotonic() + timeout)
        except TimeoutError:
            raise ConverterLost(f"timed out after {timeout:g} s") from None  # convert._timed_out

    def kill(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
        self.process.wait()

    def stop(self, wait: bool = True) -> None:
        """Close its stdin (it exits after the current file); with ``wait``, wait for it (kill it after 10 s)."""
        if self.process.poll() is None:
            try:
                self.process.stdin.close()
                if wait:
                    self.process.wait(timeout=10)
            except (OSError, subprocess.TimeoutExpired):
                self.kill()


def converter_command(script: str, route: str) -> list[str]:
    """This Python (on a worker: the cluster's environment) running the shared convert.py as a converter."""
    return [sys.executable, script, "--worker", *(["--core"] if route == "core" else [])]


class ConversionWorkers(WorkerPlugin):
    """A Dask worker plugin that owns the worker's conversion processes: one per route and busy thread, kept between
    files, replaced when one dies or hangs, stopped when the plugin is removed. At setup it starts (not waiting for
    it) one converter per route of the batch, so the first file does not wait for Blender to start. ``routes`` maps
    a route to its number of files: a worker of a ``LocalCluster`` (named 0, 1, ...) skips a route with fewer files
    than its index, so a batch with one Blender file starts one Blender."""

    name = PLUGIN_NAME

    def __init__(self, script: str, routes: dict[str, int] | None = None, wait: bool = True) -> None:
        self.script = script
        self.routes = dict(routes or {})
        self.wait = wait  # at teardown, wait for the converters to exit (local:N: they exit on their own)

    def setup(self, worker) -> None:
        self.address = worker.address
        self.idle: dict[str, list[Converter]] = {"blender": [], "core": []}
        self.lock = threading.Lock()
        self.starts = 0
        self.start_seconds: list[float] = []  # how long each task waited for a converter to be ready
        self.log_dir = Path(tempfile.mkdtemp(prefix="dragonfly-convert-dask-"))
        index = worker.name if isinstance(worker.name, int) else 0
        for route, files in self.routes.items():
            if files > index:
                self.idle[route].append(self._start(route))

    def teardown(self, worker) -> None:
        with self.lock:
            converters = [c for idle in self.idle.values() for c in idle]
            for idle in self.idle.values():
                idle.clear()
        for converter in converters:  # all at once: each exits while the others do
            converter.stop(wait=False)
        for converter in converters if self.wait else ():
            converter.stop()
        shutil.rmtree(self.log_dir, ignore_errors=True)

    def _start(self, route: str) -> Converter:
        with self.lock:
            self.starts += 1
            index = self.starts
        return Converter(converter_command(self.script, route), self.log_dir / f"{route}-{index}.log", wait=False)

    def _take(self, route: str) -> Converter:
        with self.lock:
            converter = self.idle[route].pop() if self.idle[route] else None
        started = time.monotonic()
        converter = converter or self._start(route)
        converter.wait_ready()
        self.start_seconds.append(time.monotonic() - started)
        return converter

    def convert(self, job: dict, timeout: float) -> dict:
        """``{"result": Result dict}``, or ``{"lost": reason, "seconds": s}`` when the converter died or hung on
        the file (it is killed, its staging subfolder removed; the next file gets a new one)."""
        converter = self._take(job["route"])
        started = time.monotonic()
        try:
            result = converter.convert(job, timeout)
        except ConverterLost as lost:
            converter.kill()
            target = Path(job["output"])
            staging = target.parent / f".{target.name}.converting"  # convert.staging_dir / attempt_dir
            shutil.rmtree(staging / str(converter.process.pid), ignore_errors=True)
            try:
                staging.rmdir()
            except OSError:
                pass
            return {"lost": str(lost), "seconds": time.monotonic() - started}
        with self.lock:
            self.idle[job["route"]].append(converter)
        return {"result": result}


def convert_on_worker(job: dict, timeout: float) -> dict:
    """The Dask task: one file on this worker's plugin; says which worker ran it (for the retry elsewhere)."""
    from distributed import get_worker

    worker = get_worker()
    began = time.time()
    plugin = worker.plugins[PLUGIN_NAME]
    waits = len(plugin.start_seconds)
    answer = plugin.convert(job, timeout)
    answer["worker"] = worker.address
    # for TIMINGS_ENV: when the task ran, and how long it waited for a converter to be ready
    answer["task"] = [began, time.time(), sum(plugin.start_seconds[waits:])]
    return answer


#: Dask settings for ``local:N`` (its workers only feed converters, which do the work on the same cores): no
#: statistical profiler (a thread sampling every 10 ms in each worker), no work stealing (a file runs where it was
#: given to an idle converter), one file in flight per single-threaded worker (the next goes to whichever converter
#: is free first, as with ``--jobs``), and slower health checks and system monitors. The workers get no memory
#: limit (``memory_limit=0``: no nanny or worker memory monitor; the memory is the converters').
LOCAL_CONFIG = {
    "distributed.worker.profile.enabled": False,
    "distributed.scheduler.work-stealing": False,
    "distributed.scheduler.worker-saturation": 1.0,
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "5s",
    "distributed.admin.system-monitor.disk": False,
}


def connect(scheduler: str, plugin: WorkerPlugin | None = None):
    """A ``Client`` for ``tcp://HOST:PORT`` (a running cluster), or for a new ``LocalCluster`` of N single-threaded
    worker processes with ``local:N``, each started with ``plugin``; returns ``(client, cluster or None)``. Call it
    inside ``dask.config.set(LOCAL_CONFIG)`` for ``local:N`` (the nannies pass the settings to their workers)."""
    import logging

    from distributed import Client, LocalCluster

    if scheduler.startswith("local:"):
        workers = int(scheduler.split(":", 1)[1])
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                               memory_limit=0, silence_logs=logging.ERROR, plugins=(plugin,) if plugin else ())
        return Client(cluster), cluster
    return Client(scheduler), None


TIMINGS_ENV = "DRAGONFLY_CONVERT_TIMINGS"  # a path: run() writes where its time went there, as JSON


def run(jobs: list[dict], scheduler: str, timeout: float, script: str,
        finish: Callable[[dict], None], tick: Callable[[], None] = lambda: None) -> None:
    """Convert ``jobs`` (``convert.Job`` as dicts) on the cluster; call ``finish`` with each file's result dict
    (``convert.Result`` fields) once, as files finish. All files are submitted at once, in order; the results come
    back with their futures (no request per file)."""
    import dask

    local = scheduler.startswith("local:")
    with dask.config.set(LOCAL_CONFIG if local else {}):
        _run(jobs, scheduler, timeout, script, finish, tick, local)


def _run(jobs: list[dict], scheduler: str, timeout: float, script: str, finish: Callable[[dict], None],
         tick: Callable[[], None], local: bool) -> None:
    from distributed import as_completed

    marks: dict[str, float] = {"run": time.time()}
    files: list[dict] = []
    routes = {route: sum(job["route"] == route for job in jobs) for route in dict.fromkeys(j["route"] for j in jobs)}
    client = cluster = None
    try:
        if local:
            # its worker processes import this module (spawned with this sys.path) and start their converters
            # before they register; every file is done when they close, so their idle converters are told to exit
            # (stdin closed) and left to it while the report is printed
            client, cluster = connect(scheduler, ConversionWorkers(script, routes, wait=False))
            marks["connected"] = marks["uploaded"] = marks["plugin"] = time.time()
        else:
            client, cluster = connect(scheduler)
            marks["connected"] = time.time()
            client.upload_file(__file__)  # the workers import this module (also workers that join later)
            marks["uploaded"] = time.time()
            client.register_plugin(ConversionWorkers(script, routes), name=PLUGIN_NAME)
            marks["plugin"] = time.time()
        futures = client.map(convert_on_worker, jobs, timeout=timeout, pure=False)
        pending = {future: (job, None, time.monotonic()) for future, job in zip(futures, jobs, strict=True)}
        marks["submitted"] = time.time()
        finished = as_completed(futures, with_results=True, raise_errors=False)
        for future, answer in finished:
            job, first, started = pending.pop(future)
            if future.status == "error":  # KilledWorker, a worker that could not start a converter
                error = answer[1]
                answer = {"lost": f"{type(error).__name__}: {error}".splitlines()[0][:300], "worker": None,
                          "final": True}
            files.append({"source": job["source"], "received": time.time(), "worker": answer.get("worker"),
                          "task": answer.get("task"), "seconds": answer.get("result", {}).get("seconds")})
            if "result" in answer:
                finish(answer["result"])
            elif first is None and not answer.get("final"):
                # once more, on another worker if there is one (a crash may be that machine's, not the file's)
                others = [w for w in client.scheduler_info()["workers"] if w != answer["worker"]]
                retry = client.submit(convert_on_worker, job, timeout, pure=False, workers=others or None,
                                      allow_other_workers=True, priority=1)
                pending[retry] = (job, answer["lost"], started)
                finished.add(retry)
            else:
                reason = answer["lost"] if first in (None, answer["lost"]) else f"{first}, then {answer['lost']}"
                if first is not None:
                    reason += " (tried twice)"
                finish({"source": job["source"], "output": job["output"], "status": "failed",
                        "seconds": time.monotonic() - started, "reason": reason})
            tick()
        marks["gathered"] = time.time()
    finally:
        marks.setdefault("connected", time.time())
        if client is not None and not local:
            try:
                client.unregister_worker_plugin(PLUGIN_NAME)  # stops the converters (a shared cluster keeps running)
            except Exception:  # noqa: BLE001,S110 (the cluster may be gone; its workers' converters exit with them)
                pass
        marks["unregistered"] = time.time()
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()  # its workers' plugins stop their converters
        marks["closed"] = time.time()
        if os.environ.get(TIMINGS_ENV):
            Path(os.environ[TIMINGS_ENV]).write_text(json.dumps({"marks": marks, "files": files}))
