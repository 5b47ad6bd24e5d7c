"""Message-based threads (the thesis's Threading): a :class:`Thread` delivers queued :class:`Message` s to its
:class:`Receiver` s, then calls its :class:`Worker` s in order. Concurrency rules, idle policy and error handling:
``docs/runtime.md``. Times are seconds from :func:`time.perf_counter`.
"""

from __future__ import annotations

import enum
import itertools
import logging
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from ..errors import DragonflyError

logger = logging.getLogger("dragonfly.runtime")

THREAD = 0  #: receiver id of the thread itself: messages to it are thread operations
IDLE_TIMEOUT = 0.25  #: upper bound (s) of any single condition wait; waits are normally ended by a notify
DEFAULT_PERIOD = 0.001  #: default minimum time (s) between two worker passes of a thread
DEFAULT_STOP_TIMEOUT = 5.0  #: default bound (s) on how long :meth:`Thread.stop` waits for the OS thread


class ThreadingError(DragonflyError):
    """Misuse of the runtime: starting a thread twice, driving a captured thread from the wrong OS thread."""


# --- messages -------------------------------------------------------------------------------------------------


@dataclass(slots=True)
class MessageData:
    """Base of every message payload: one small dataclass per kind of message."""


@dataclass(slots=True)
class Message:
    """A message: ``receiver`` id on the target ``thread`` (set by :meth:`Thread.send` when omitted) and ``data``.

    ``data`` is a :class:`MessageData` subclass instance (or None); only the receiver interprets it.
    """

    receiver: int
    data: Any = None
    thread: Thread | None = None


@dataclass(slots=True)
class StopData(MessageData):
    """Stop the thread (what ``remote_stop`` sends); messages queued after it are not delivered."""


@dataclass(slots=True)
class SleepData(MessageData):
    """Sleep ``seconds`` (what ``remote_sleep`` sends); the messages queued after it are delivered after the nap."""

    seconds: float


@dataclass(slots=True)
class PauseData(MessageData):
    """Pause until :meth:`Thread.resume` (what ``remote_pause`` sends)."""


@dataclass(slots=True)
class WaitForData(MessageData):
    """Block until ``threads`` have ended (or ``timeout`` s passed); what ``remote_wait_for`` sends."""

    threads: tuple
    timeout: float | None = None


@dataclass(slots=True)
class RegisterWorkerData(MessageData):
    worker: Any
    last: bool = False


@dataclass(slots=True)
class UnregisterWorkerData(MessageData):
    worker: Any


@dataclass(slots=True)
class RegisterReceiverData(MessageData):
    rid: int
    receiver: Any


@dataclass(slots=True)
class UnregisterReceiverData(MessageData):
    rid: int


@dataclass(slots=True)
class CallData(MessageData):
    """Call ``function(*args)`` on the target thread (for one-off jobs such as "write this into Blender")."""

    function: Callable
    args: tuple = ()


# --- interfaces -------------------------------------------------------------------------------------------------


class Receiver:
    """An object that messages can be addressed to, registered in one thread; ``receive`` should be quick."""

    def receive(self, message: Message) -> None:
        raise NotImplementedError


class Worker:
    """A task the thread gives time to once per iteration; returning False skips the workers after it."""

    def update(self) -> bool:
        raise NotImplementedError


class FunctionWorker(Worker):
    """A :class:`Worker` from a callable returning bool (None counts as True)."""

    def __init__(self, function: Callable[[], bool | None], name: str | None = None):
        self.function = function
        self.name = name or getattr(function, "__name__", "worker")

    def update(self) -> bool:
        return self.function() is not False

    def __repr__(self) -> str:
        return f"FunctionWorker({self.name!r})"


class FunctionReceiver(Receiver):
    """A :class:`Receiver` from a callable taking the message."""

    def __init__(self, function: Callable[[Message], Any], name: str | None = None):
        self.function = function
        self.name = name or getattr(function, "__name__", "receiver")

    def receive(self, message: Message) -> None:
        self.function(message)

    def __repr__(self) -> str:
        return f"FunctionReceiver({self.name!r})"


def _label(obj) -> str:
    name = getattr(obj, "name", None)
    return f"{type(obj).__name__} {name!r}" if isinstance(name, str) else repr(obj)


# --- timer ------------------------------------------------------------------------------------------------------


class Timer:
    """A monotonic clock for playback: time since the timer started and time elapsed since a caller's stamp.

    The timer stores no stamps of its callers (as in the thesis), so any number of objects can share one.
    """

    def __init__(self, clock: Callable[[], float] = time.perf_counter):
        self._clock = clock
        self.start_time = clock()

    def now(self) -> float:
        """The current stamp (s, monotonic; only differences are meaningful)."""
        return self._clock()

    def since_start(self) -> float:
        """Seconds since the timer was created (or last :meth:`restart`)."""
        return self._clock() - self.start_time

    def elapsed(self, stamp: float) -> float:
        """Seconds since ``stamp`` (a value :meth:`now` returned)."""
        return self._clock() - stamp

    def restart(self) -> None:
        self.start_time = self._clock()


# --- thread -----------------------------------------------------------------------------------------------------


class State(enum.Enum):
    NEW = "new"
    RUNNING = "running"
    STOPPED = "stopped"


@dataclass
class ThreadStats:
    """Counters of one thread (read them after it stopped, or accept slightly stale values)."""

    iterations: int = 0  #: worker passes
    delivered: int = 0  #: messages handed to receivers or resolved by the thread
    dropped: int = 0  #: messages to unknown receivers, or left in the queue at stop
    idle_seconds: float = 0.0  #: time spent in condition waits (idle, sleeping, paused)
    max_batch: int = 0  #: the largest number of messages swapped out at once
    lock_seconds: float = 0.0  #: time spent waiting to take the queue lock for the swap (contention with senders)
    removed: list[str] = field(default_factory=list)  #: labels of workers/receivers removed because they raised


class Thread:
    """One loop that delivers messages to receivers and then runs workers; see the module docstring."""

    def __init__(self, name: str, period: float = DEFAULT_PERIOD, daemon: bool = True):
        if period < 0:
            raise ThreadingError(f"thread {name!r}: period must be >= 0, got {period}")
        self.name = name
        self.period = float(period)
        self.daemon = daemon
        self.stats = ThreadStats()
        self._cond = threading.Condition(threading.Lock())
        self._queue: list[Message] = []
        self._wake_on_send = False  # the loop is waiting and wants to be woken by a message
        self._state = State.NEW
        self._stop_requested = False
        self._paused = False
        self._sleep_until = 0.0
        self._receivers: dict[int, Receiver] = {}
        self._workers: list[Worker] = []
        self._last_workers: list[Worker] = []
        self._pass: list[Worker] = []  # workers in calling order, rebuilt on (un)registration
        self._rids = itertools.count(1)
        self._ident: int | None = None
        self._os_thread: threading.Thread | None = None
        self._captured = False
        self._finished = threading.Event()
        self._next_pass = 0.0
        self._warned_rids: set[int] = set()
        self._in_rest = False

    def __repr__(self) -> str:
        return f"Thread({self.name!r}, {self._state.value})"

    # -- construction ----------------------------------------------------------------------------------------

    @classmethod
    def capture_current(cls, name: str) -> Thread:
        """A Thread for the calling OS thread (no new thread); drive its loop with :meth:`run_once`."""
        thread = cls(name, period=0.0)
        thread._captured = True
        thread._ident = threading.get_ident()
        thread._state = State.RUNNING
        return thread

    def start(self) -> Thread:
        """Start the OS thread running the loop."""
        with self._cond:
            if self._state is not State.NEW:
                raise ThreadingError(f"thread {self.name!r} is {self._state.value}; a thread starts once")
            self._state = State.RUNNING
            self._os_thread = threading.Thread(target=self._run, name=f"dragonfly:{self.name}", daemon=self.daemon)
        self._os_thread.start()
        return self

    # -- properties ------------------------------------------------------------------------------------------

    @property
    def state(self) -> State:
        return self._state

    @property
    def is_alive(self) -> bool:
        """True from start (or capture) until the loop has finished."""
        return self._state is State.RUNNING and not self._finished.is_set()

    @property
    def paused(self) -> bool:
        return self._paused

    @property
    def resting(self) -> bool:
        """True while the loop is parked in a sleep or pause (not merely asked to be)."""
        return self._in_rest

    @property
    def workers(self) -> list[Worker]:
        """The workers in calling order (a copy)."""
        return list(self._pass)

    @property
    def receivers(self) -> dict[int, Receiver]:
        return dict(self._receivers)

    @property
    def pending(self) -> int:
        """Messages queued and not yet swapped out."""
        return len(self._queue)

    def _on_own_thread(self) -> bool:
        return self._ident == threading.get_ident()

    # -- messages ----------------------------------------------------------------------------------------------

    def send(self, message: Message) -> bool:
        """Queue ``message`` for this thread (from any thread); False if the thread has already stopped."""
        target = message.thread
        if target is None:
            message.thread = self
        elif target is not self:
            raise ThreadingError(f"message for thread {target.name!r} sent to thread {self.name!r}")
        with self._cond:
            if self._state is State.STOPPED:
                return False
            self._queue.append(message)
            if self._wake_on_send:
                self._wake_on_send = False
                self._cond.notify()
        return True

    def post(self, data: MessageData) -> bool:
        """Send a thread operation (``data``) to the thread itself."""
        return self.send(Message(THREAD, data, self))

    def call(self, function: Callable, *args) -> bool:
        """Run ``function(*args)`` on this thread, after the messages queued before."""
        return self.post(CallData(function, args))

    # -- registration ------------------------------------------------------------------------------------------

    def _direct_or_post(self, data: MessageData) -> bool:
        """Apply a registration now when safe (not started, or on the own thread), else send it; True if applied."""
        with self._cond:
            if self._state is State.NEW:
                self._resolve_registration(data)
                return True
            if not self._on_own_thread():
                if self._state is State.RUNNING:
                    self._queue.append(Message(THREAD, data, self))
                    if self._wake_on_send:
                        self._wake_on_send = False
                        self._cond.notify()
                return False
        self._resolve_registration(data)
        return True

    def register_receiver(self, receiver: Receiver) -> int:
        """Register ``receiver``; returns its id for :class:`Message`. Messages sent after this call reach it."""
        with self._cond:
            rid = next(self._rids)
        self._direct_or_post(RegisterReceiverData(rid, receiver))
        return rid

    def unregister_receiver(self, rid: int) -> None:
        self._direct_or_post(UnregisterReceiverData(rid))

    def register_worker(self, worker: Worker, last: bool = False) -> Worker:
        """Register ``worker`` after the others; ``last=True`` keeps it after every worker without the flag."""
        self._direct_or_post(RegisterWorkerData(worker, last))
        return worker

    def unregister_worker(self, worker: Worker) -> None:
        self._direct_or_post(UnregisterWorkerData(worker))

    def _resolve_registration(self, data: MessageData) -> None:
        if isinstance(data, RegisterReceiverData):
            self._receivers[data.rid] = data.receiver
        elif isinstance(data, UnregisterReceiverData):
            self._receivers.pop(data.rid, None)
        elif isinstance(data, RegisterWorkerData):
            (self._last_workers if data.last else self._workers).append(data.worker)
        elif isinstance(data, UnregisterWorkerData):
            for group in (self._workers, self._last_workers):
                if data.worker in group:
                    group.remove(data.worker)
        self._pass = self._workers + self._last_workers

    # -- thread operations -------------------------------------------------------------------------------------

    def stop(self, timeout: float | None = DEFAULT_STOP_TIMEOUT) -> bool:
        """Stop at the next boundary, dropping what is still queued; from another thread, wait up to ``timeout`` s.

        Returns True when the loop has ended (or will end as soon as control returns to it, when called from
        inside the thread). A thread stuck in a worker past the bound is logged and False is returned.
        """
        with self._cond:
            self._stop_requested = True
            self._cond.notify_all()
            state = self._state
        if state is State.NEW:
            self._finish()
            return True
        if self._on_own_thread():
            if self._captured:
                self._finish()
            return True
        if self._captured:  # ends at the owner's next run_once
            return self._finished.wait(timeout)
        assert self._os_thread is not None
        self._os_thread.join(timeout)
        if self._os_thread.is_alive():
            logger.error("thread %r did not stop within %.3g s (a worker or receiver is still running)",
                         self.name, timeout)
            return False
        return True

    def remote_stop(self) -> bool:
        """Stop after delivering every message queued before this call."""
        return self.post(StopData())

    def sleep(self, seconds: float) -> None:
        """Sleep ``seconds`` from the next boundary (no delivery, no workers); :meth:`stop` cuts it short."""
        with self._cond:
            self._sleep_until = max(self._sleep_until, time.perf_counter() + max(0.0, float(seconds)))

    def remote_sleep(self, seconds: float) -> bool:
        """Sleep ``seconds`` once everything queued before this call is delivered."""
        return self.post(SleepData(float(seconds)))

    def pause(self) -> None:
        """Pause from the next boundary until :meth:`resume`: nothing is delivered, no worker runs.

        There is no message form of resume: a paused thread does not read its queue (that is what paused means),
        so the resume must come from outside it.
        """
        with self._cond:
            self._paused = True

    def remote_pause(self) -> bool:
        """Pause once everything queued before this call is delivered."""
        return self.post(PauseData())

    def resume(self) -> None:
        """End a pause (and a sleep) now."""
        with self._cond:
            self._paused = False
            self._sleep_until = 0.0
            self._cond.notify_all()

    def remote_wait_for(self, threads: Iterable[Thread], timeout: float | None = None) -> bool:
        """Block this thread, after what is queued before, until ``threads`` have ended."""
        return self.post(WaitForData(tuple(threads), timeout))

    def join(self, timeout: float | None = None) -> bool:
        """Wait until the loop has finished; True if it did within ``timeout``."""
        if self._state is State.NEW:
            return True
        return self._finished.wait(timeout)

    # -- the loop ----------------------------------------------------------------------------------------------

    def run_once(self) -> bool:
        """One iteration of a captured thread's loop, on its own OS thread; never blocks. False once stopped.

        Delivers what is queued, then runs every worker (the caller's own timer sets the pace, so ``period``
        does not apply). While sleeping or paused it returns at once.
        """
        if not self._captured:
            raise ThreadingError(f"thread {self.name!r} runs its own loop; run_once is for captured threads")
        if not self._on_own_thread():
            raise ThreadingError(f"thread {self.name!r} was captured on another OS thread")
        if self._finished.is_set():
            return False
        if self._stop_requested:
            self._finish()
            return False
        if self._resting():
            return True
        if self._dispatch() and not self._resting():
            self._run_workers()
        if self._stop_requested:
            self._finish()
            return False
        return True

    def _resting(self) -> bool:
        """True while paused or sleeping; clears a nap that has ended."""
        if self._paused:
            return True
        if self._sleep_until:
            if time.perf_counter() < self._sleep_until:
                return True
            with self._cond:
                if time.perf_counter() >= self._sleep_until:
                    self._sleep_until = 0.0
        return False

    def _run(self) -> None:
        self._ident = threading.get_ident()
        self._next_pass = time.perf_counter()
        try:
            while not self._stop_requested:
                if self._resting():
                    self._rest()
                    continue
                if not self._dispatch():
                    break
                if self._resting() or self._stop_requested:
                    continue
                if self._pass:
                    now = time.perf_counter()
                    if now >= self._next_pass:
                        self._next_pass = max(self._next_pass + self.period, now) if self.period else now
                        self._run_workers()
                        continue
                self._idle()
        except BaseException:  # a bug in the loop itself; never let it hang the waiters
            logger.exception("thread %r: runtime loop failed", self.name)
        finally:
            self._finish()

    def _idle(self) -> None:
        """Wait for a message, or until the next worker pass is due."""
        with self._cond:
            if self._queue or self._stop_requested:
                return
            timeout = IDLE_TIMEOUT
            if self._pass:
                timeout = min(timeout, self._next_pass - time.perf_counter())
                if timeout <= 0:
                    return
            self._wake_on_send = True
            started = time.perf_counter()
            self._cond.wait(timeout)
            self._wake_on_send = False
            self.stats.idle_seconds += time.perf_counter() - started

    def _rest(self) -> None:
        """Sleep or stay paused; only stop, resume and the end of the nap wake it (not messages)."""
        with self._cond:
            started = time.perf_counter()
            if self._paused:
                timeout = IDLE_TIMEOUT
            else:
                timeout = min(IDLE_TIMEOUT, self._sleep_until - started)
            if timeout > 0 and not self._stop_requested:
                self._in_rest = True
                self._cond.wait(timeout)
                self._in_rest = False
            if self._sleep_until and time.perf_counter() >= self._sleep_until:
                self._sleep_until = 0.0
            self.stats.idle_seconds += time.perf_counter() - started

    def _dispatch(self) -> bool:
        """Deliver every queued message in order; False if a stop message ended the loop."""
        asked = time.perf_counter()
        with self._cond:
            self.stats.lock_seconds += time.perf_counter() - asked
            batch = self._queue
            if not batch:
                return True
            self._queue = []
        stats = self.stats
        stats.max_batch = max(stats.max_batch, len(batch))
        receivers = self._receivers
        for index, message in enumerate(batch):
            if self._stop_requested or self._paused or self._sleep_until:
                if self._stop_requested:  # a direct stop: the rest is dropped
                    stats.dropped += len(batch) - index
                    return False
                if self._resting():  # a direct sleep or pause: the rest waits for the end of it
                    with self._cond:
                        self._queue[:0] = batch[index:]
                    return True
            rid = message.receiver
            if rid == THREAD:
                stats.delivered += 1
                outcome = self._resolve(message.data)
                if outcome == "stop":
                    stats.dropped += len(batch) - index - 1
                    with self._cond:
                        self._stop_requested = True
                    return False
                if outcome == "rest":  # the rest of the batch is delivered after the nap, before anything newer
                    with self._cond:
                        self._queue[:0] = batch[index + 1:]
                    return True
                continue
            receiver = receivers.get(rid)
            if receiver is None:
                stats.dropped += 1
                if rid not in self._warned_rids:
                    self._warned_rids.add(rid)
                    logger.warning("thread %r: message to unknown receiver id %d dropped (%s)",
                                   self.name, rid, type(message.data).__name__)
                continue
            try:
                receiver.receive(message)
            except Exception:
                label = _label(receiver)
                logger.exception("thread %r: receiver %s (id %d) raised; removed", self.name, label, rid)
                receivers.pop(rid, None)
                stats.removed.append(label)
            stats.delivered += 1
        return True

    def _resolve(self, data) -> str:
        if isinstance(data, StopData):
            return "stop"
        if isinstance(data, SleepData):
            self.sleep(data.seconds)
            return "rest"
        if isinstance(data, PauseData):
            self.pause()
            return "rest"
        if isinstance(data, WaitForData):
            deadline = None if data.timeout is None else time.perf_counter() + data.timeout
            while not self._stop_requested:
                left = IDLE_TIMEOUT if deadline is None else min(IDLE_TIMEOUT, deadline - time.perf_counter())
                if left <= 0 or wait_for(data.threads, left):
                    break
            return ""
        if isinstance(data, CallData):
            try:
                data.function(*data.args)
            except Exception:
                logger.exception("thread %r: call %s raised", self.name, _label(data.function))
            return ""
        if isinstance(data, MessageData):
            self._resolve_registration(data)
            return ""
        logger.warning("thread %r: thread message with unknown data %r ignored", self.name, data)
        return ""

    def _run_workers(self) -> None:
        self.stats.iterations += 1
        for worker in self._pass:
            try:
                if not worker.update():
                    break
            except Exception:
                label = _label(worker)
                logger.exception("thread %r: worker %s raised; removed", self.name, label)
                self._resolve_registration(UnregisterWorkerData(worker))
                self.stats.removed.append(label)
                break  # the workers after it depend on it
            if self._stop_requested or self._paused or self._sleep_until:
                break  # stop, sleep or pause asked for by this worker (or another thread) takes effect now

    def _finish(self) -> None:
        with self._cond:
            if self._finished.is_set():
                return
            self.stats.dropped += len(self._queue)
            self._queue = []
            self._stop_requested = True
            self._state = State.STOPPED
            self._cond.notify_all()
        self._receivers.clear()
        self._workers.clear()
        self._last_workers.clear()
        self._pass = []
        self._finished.set()


def send(message: Message) -> bool:
    """Send ``message`` to ``message.thread``."""
    if message.thread is None:
        raise ThreadingError(f"message to receiver {message.receiver} names no thread")
    return message.thread.send(message)


def wait_for(threads: Iterable[Thread] | Thread, timeout: float | None = None) -> bool:
    """Block until every thread in ``threads`` has ended (not-started threads count as ended); False on timeout."""
    if isinstance(threads, Thread):
        threads = (threads,)
    deadline = None if timeout is None else time.perf_counter() + timeout
    for thread in threads:
        left = None if deadline is None else max(0.0, deadline - time.perf_counter())
        if not thread.join(left):
            return False
    return True
