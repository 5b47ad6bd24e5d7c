"""The shared pool of worker threads for large jobs (skinning blocks, crowd pose chunks): numpy releases the GIL
in the calls these jobs make, so a few threads use a few cores."""

from __future__ import annotations

import os
import queue
import threading
from concurrent.futures import Future

_pool: _DaemonPool | None = None
_pool_lock = threading.Lock()


class _DaemonPool:
    """A fixed set of daemon worker threads taking ``(function, args, future)`` from one queue. Daemon threads, all
    started when the pool is made: a signal that interrupts a call here (``scripts/convert.py`` ends a job by
    SIGALRM in its own process) cannot leave a half-registered worker that the interpreter then waits for at exit
    (``ThreadPoolExecutor`` starts its non-daemon threads inside ``submit``: measured, a convert run that had
    timed out hung at exit)."""

    def __init__(self, workers: int):
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        for index in range(workers):
            threading.Thread(target=self._work, name=f"dragonfly-core-{index}", daemon=True).start()

    def _work(self) -> None:
        while True:
            function, args, future = self._queue.get()
            if future.set_running_or_notify_cancel():
                try:
                    future.set_result(function(*args))
                except BaseException as error:  # noqa: BLE001 - handed to the caller by future.result()
                    future.set_exception(error)

    def submit(self, function, *args) -> Future:
        future: Future = Future()
        self._queue.put((function, args, future))
        return future


def thread_count() -> int:
    """Worker threads large jobs may use: the CPU count (at most 8), or ``DRAGONFLY_THREADS=N`` when set (the
    numba kernels take the same count, at most numba's own thread count)."""
    value = os.environ.get("DRAGONFLY_THREADS", "").strip()
    cpus = max(1, min(os.cpu_count() or 1, 8))
    if value.isdigit() and int(value) >= 1:
        return min(int(value), cpus)
    return cpus


def thread_pool() -> _DaemonPool:
    """The shared pool of worker threads (created on first use)."""
    global _pool
    with _pool_lock:
        if _pool is None:
            _pool = _DaemonPool(max(1, min(os.cpu_count() or 1, 8)))
        return _pool


def run_shared(run, items: list, workers: int) -> None:
    """``run(share)`` for ``workers`` contiguous shares of ``items``: one on the calling thread, the rest on the pool.

    One task per worker (not per item) keeps hand-offs between threads few, which matters on a busy machine.
    """
    workers = min(workers, len(items))
    bounds = [len(items) * k // workers for k in range(workers + 1)]
    shares = [items[bounds[k]:bounds[k + 1]] for k in range(workers)]
    futures = [thread_pool().submit(run, share) for share in shares[1:]]
    run(shares[0])
    for future in futures:
        future.result()


def pull_chunks(run, starts, workers: int | None = None) -> None:
    """``run(c0)`` for every chunk start, on the calling thread and the pool's workers, each pulling the next chunk
    when done: on a busy machine a worker that gets no CPU takes fewer chunks, instead of the call waiting for a
    fixed share. Every chunk's arithmetic is the same whichever thread runs it. ``workers`` threads in all
    (default :func:`thread_count`)."""
    pending = iter(starts)
    lock = threading.Lock()

    def pull() -> None:
        while True:
            with lock:
                c0 = next(pending, None)
            if c0 is None:
                return
            run(c0)

    workers = thread_count() if workers is None else workers
    futures = [thread_pool().submit(pull) for _ in range(min(workers, len(starts)) - 1)]
    pull()
    for future in futures:
        future.result()
