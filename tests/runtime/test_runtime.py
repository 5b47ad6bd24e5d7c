"""The message-based runtime (core.runtime): delivery, worker order, thread operations, failures, shutdown."""

from __future__ import annotations

import logging
import os
import threading
import time
from dataclasses import dataclass

import numpy as np
import pytest

from dragonfly_addon.core import Channel, Skeleton, Take, Track, sample
from dragonfly_addon.core.runtime import (
    THREAD,
    FunctionReceiver,
    FunctionWorker,
    InitManager,
    Message,
    MessageData,
    PoseData,
    Receiver,
    State,
    TakePlayer,
    Thread,
    ThreadingError,
    Timer,
    Worker,
    wait_for,
)

STRESS_MESSAGES = int(os.environ.get("DRAGONFLY_STRESS_MESSAGES", "20000"))
BOUND = 10.0  # generous upper bound (s) for things that should take milliseconds; only hit on a bug


@dataclass(slots=True)
class SeqData(MessageData):
    sender: int
    seq: int


def wait_until(predicate, timeout: float = BOUND) -> bool:
    deadline = time.perf_counter() + timeout
    while time.perf_counter() < deadline:
        if predicate():
            return True
        time.sleep(0.001)
    return predicate()


@pytest.fixture
def threads():
    """Threads a test creates; all stopped (bounded) afterwards so a failing test leaks none."""
    made: list[Thread] = []
    yield made
    for t in made:
        t.stop(timeout=BOUND)
    assert wait_for(made, BOUND)


class Checker(Receiver):
    """Checks that each sender's sequence numbers arrive consecutively (exactly once, in order)."""

    def __init__(self, senders: int):
        self.next = [0] * senders
        self.errors: list[str] = []
        self.count = 0

    def receive(self, message: Message) -> None:
        data = message.data
        if data.seq != self.next[data.sender]:
            self.errors.append(f"sender {data.sender}: got #{data.seq}, expected #{self.next[data.sender]}")
        self.next[data.sender] = data.seq + 1
        self.count += 1


class Sender(Worker):
    """Sends ``total`` numbered messages round-robin to every target, ``chunk`` per update."""

    def __init__(self, index: int, targets, total: int, chunk: int = 500):
        self.index, self.targets, self.total, self.chunk = index, targets, total, chunk
        self.sent = 0
        self.seq = [0] * len(targets)

    def update(self) -> bool:
        end = min(self.total, self.sent + self.chunk)
        targets = self.targets
        n = len(targets)
        for i in range(self.sent, end):
            k = i % n
            thread, rid = targets[k]
            thread.send(Message(rid, SeqData(self.index, self.seq[k])))
            self.seq[k] += 1
        self.sent = end
        return True


def run_delivery_stress(total: int, count: int = 4) -> tuple[list[Checker], list[Sender]]:
    """``count`` threads each send total/count messages round-robin to all of them (itself included)."""
    runtime = [Thread(f"stress {i}", period=0.0) for i in range(count)]
    checkers = [Checker(count) for _ in runtime]
    targets = [(t, t.register_receiver(c)) for t, c in zip(runtime, checkers)]
    per_thread = total // count
    senders = [Sender(i, targets, per_thread) for i in range(count)]
    for t, s in zip(runtime, senders):
        t.register_worker(s)
    try:
        for t in runtime:
            t.start()
        assert wait_until(lambda: sum(c.count for c in checkers) == per_thread * count, timeout=120), \
            [c.count for c in checkers]
    finally:
        for t in runtime:
            t.remote_stop()
        assert wait_for(runtime, BOUND)
    return checkers, senders


def _check_stress(checkers, senders, total: int, count: int = 4) -> None:
    per_thread = total // count
    for receiver_index, checker in enumerate(checkers):
        assert checker.errors == []
        for sender in senders:
            assert checker.next[sender.index] == sender.seq[receiver_index]
    assert sum(c.count for c in checkers) == per_thread * count


def test_delivery_exactly_once_in_order_across_4_threads():
    checkers, senders = run_delivery_stress(STRESS_MESSAGES)
    _check_stress(checkers, senders, STRESS_MESSAGES)


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("DRAGONFLY_SLOW"), reason="1,000,000 messages: set DRAGONFLY_SLOW=1")
def test_delivery_one_million_messages():
    checkers, senders = run_delivery_stress(1_000_000)
    _check_stress(checkers, senders, 1_000_000)


def test_send_from_plain_os_threads(threads):
    """``send`` is thread-safe from threads the runtime does not own; per-sender order holds."""
    target = Thread("target")
    threads.append(target)
    checker = Checker(4)
    rid = target.register_receiver(checker)
    target.start()
    per_sender = max(1000, STRESS_MESSAGES // 4)
    barrier = threading.Barrier(4)

    def produce(index):
        barrier.wait()
        for seq in range(per_sender):
            target.send(Message(rid, SeqData(index, seq)))

    producers = [threading.Thread(target=produce, args=(i,)) for i in range(4)]
    for p in producers:
        p.start()
    for p in producers:
        p.join()
    assert wait_until(lambda: checker.count == 4 * per_sender)
    assert checker.errors == []
    assert checker.next == [per_sender] * 4


def test_workers_run_in_registration_order_and_last_stays_last():
    calls = []
    thread = Thread.capture_current("main")
    thread.register_worker(FunctionWorker(lambda: calls.append("presenter"), "presenter"), last=True)
    thread.register_worker(FunctionWorker(lambda: calls.append("a"), "a"))
    thread.register_worker(FunctionWorker(lambda: calls.append("b"), "b"))
    thread.run_once()
    assert calls == ["a", "b", "presenter"]
    calls.clear()
    thread.register_worker(FunctionWorker(lambda: calls.append("c"), "c"))  # registered later, still before last
    thread.run_once()
    assert calls == ["a", "b", "c", "presenter"]
    assert [w.name for w in thread.workers] == ["a", "b", "c", "presenter"]
    thread.stop()


def test_false_ends_the_iteration():
    calls = []
    ready = {"value": False}
    thread = Thread.capture_current("main")
    thread.register_worker(FunctionWorker(lambda: calls.append("producer") or ready["value"], "producer"))
    thread.register_worker(FunctionWorker(lambda: calls.append("consumer"), "consumer"))
    thread.run_once()
    assert calls == ["producer"]
    ready["value"] = True
    thread.run_once()
    assert calls == ["producer", "producer", "consumer"]
    thread.stop()


def test_messages_are_delivered_before_workers_run():
    events = []
    thread = Thread.capture_current("main")
    rid = thread.register_receiver(FunctionReceiver(lambda m: events.append(("message", m.data))))
    thread.register_worker(FunctionWorker(lambda: events.append(("worker", None))))
    thread.send(Message(rid, 1))
    thread.send(Message(rid, 2))
    thread.run_once()
    assert events == [("message", 1), ("message", 2), ("worker", None)]
    thread.stop()


def test_remote_stop_delivers_what_was_queued_first():
    got = []
    thread = Thread("t")
    rid = thread.register_receiver(FunctionReceiver(lambda m: got.append(m.data)))
    ran = []
    thread.register_worker(FunctionWorker(lambda: ran.append(1)))
    for i in range(100):
        thread.send(Message(rid, i))
    thread.remote_stop()
    for i in range(100, 110):
        thread.send(Message(rid, i))  # queued behind the stop: never delivered
    thread.start()
    assert thread.join(BOUND)
    assert got == list(range(100))
    assert ran == []  # the stop came in the first batch, before any worker pass
    assert thread.stats.dropped == 10
    assert thread.state is State.STOPPED
    assert thread.send(Message(rid, 999)) is False


def test_remote_stop_while_running_waits_for_slow_receivers():
    got = []

    def slow(message):
        time.sleep(0.002)
        got.append(message.data)

    thread = Thread("t")
    rid = thread.register_receiver(FunctionReceiver(slow))
    thread.start()
    for i in range(50):
        thread.send(Message(rid, i))
    thread.remote_stop()
    assert wait_for([thread], BOUND)
    assert got == list(range(50))


def test_direct_stop_drops_the_rest():
    entered, release = threading.Event(), threading.Event()
    got = []

    def receive(message):
        if message.data == 0:
            entered.set()
            release.wait(BOUND)
        got.append(message.data)

    thread = Thread("t")
    rid = thread.register_receiver(FunctionReceiver(receive))
    for i in range(11):
        thread.send(Message(rid, i))
    thread.start()
    assert entered.wait(BOUND)
    threading.Timer(0.05, release.set).start()
    assert thread.stop(timeout=BOUND)
    assert got == [0]
    assert thread.stats.dropped == 10


def test_pause_and_resume(threads):
    count = {"n": 0}
    got = []
    thread = Thread("t", period=0.0005)
    threads.append(thread)
    rid = thread.register_receiver(FunctionReceiver(lambda m: got.append(m.data)))
    thread.register_worker(FunctionWorker(lambda: count.__setitem__("n", count["n"] + 1)))
    thread.start()
    assert wait_until(lambda: count["n"] > 5)
    thread.pause()
    assert thread.paused
    assert wait_until(lambda: thread.resting)  # the loop reached a boundary and parked
    frozen = count["n"]
    for i in range(20):
        thread.send(Message(rid, i))
    time.sleep(0.1)
    assert count["n"] == frozen  # no worker pass while paused
    assert got == []  # and no delivery
    thread.resume()
    assert wait_until(lambda: len(got) == 20 and count["n"] > frozen)
    assert got == list(range(20))


def test_remote_pause_takes_effect_after_queued_messages(threads):
    got = []
    thread = Thread("t")
    threads.append(thread)
    rid = thread.register_receiver(FunctionReceiver(lambda m: got.append(m.data)))
    for i in range(5):
        thread.send(Message(rid, i))
    thread.remote_pause()
    for i in range(5, 8):
        thread.send(Message(rid, i))
    thread.start()
    assert wait_until(lambda: thread.paused and len(got) == 5)
    time.sleep(0.05)
    assert got == [0, 1, 2, 3, 4]
    thread.resume()
    assert wait_until(lambda: len(got) == 8)
    assert got == list(range(8))


def test_remote_sleep_delays_only_what_follows(threads):
    got = []
    thread = Thread("t")
    threads.append(thread)
    rid = thread.register_receiver(FunctionReceiver(lambda m: got.append((m.data, time.perf_counter()))))
    thread.send(Message(rid, "before"))
    thread.remote_sleep(0.2)
    thread.send(Message(rid, "after"))
    started = time.perf_counter()
    thread.start()
    assert wait_until(lambda: len(got) == 2)
    (first, t_first), (second, t_second) = got
    assert (first, second) == ("before", "after")
    assert t_second - started >= 0.2  # a semantic lower bound (the nap happened in between), not a speed check
    assert t_second - t_first >= 0.19


def test_sleep_skips_workers_and_stop_cuts_it_short():
    count = {"n": 0}
    thread = Thread("t", period=0.0005)

    def work():
        count["n"] += 1
        if count["n"] == 3:
            thread.sleep(60.0)  # asked from inside: takes effect after this worker
        return True

    after = []
    thread.register_worker(FunctionWorker(work, "sleeper"))
    thread.register_worker(FunctionWorker(lambda: after.append(1), "after"))
    thread.start()
    assert wait_until(lambda: count["n"] >= 3)
    time.sleep(0.05)
    assert count["n"] == 3 and len(after) == 2  # the third pass ended at the sleep
    assert thread.stop(timeout=BOUND)  # returns long before the 60 s nap would end
    assert not thread.is_alive


def test_captured_thread_never_blocks_while_sleeping_or_paused():
    got = []
    thread = Thread.capture_current("main")
    rid = thread.register_receiver(FunctionReceiver(lambda m: got.append(m.data)))
    thread.sleep(60.0)
    thread.send(Message(rid, 1))
    assert thread.run_once() is True  # returns at once, delivers nothing
    assert got == []
    thread.resume()
    thread.run_once()
    assert got == [1]
    thread.pause()
    thread.send(Message(rid, 2))
    thread.run_once()
    assert got == [1]
    thread.resume()
    thread.run_once()
    assert got == [1, 2]
    thread.remote_stop()
    assert thread.run_once() is False
    assert thread.run_once() is False
    assert thread.join(0)


def test_captured_thread_is_driven_only_from_its_own_os_thread():
    thread = Thread.capture_current("main")
    errors = []

    def other():
        try:
            thread.run_once()
        except ThreadingError as error:
            errors.append(str(error))

    helper = threading.Thread(target=other)
    helper.start()
    helper.join()
    assert errors and "main" in errors[0]
    with pytest.raises(ThreadingError, match="own loop"):
        Thread("os").run_once()
    thread.stop()


def test_raising_worker_is_reported_and_removed(caplog, threads):
    calls = []

    def broken():
        raise RuntimeError("boom")

    thread = Thread("compute", period=0.0005)
    threads.append(thread)
    thread.register_worker(FunctionWorker(lambda: calls.append("first"), "first"))
    thread.register_worker(FunctionWorker(broken, "skinner"))
    thread.register_worker(FunctionWorker(lambda: calls.append("after"), "after"))
    with caplog.at_level(logging.ERROR, logger="dragonfly.runtime"):
        thread.start()
        assert wait_until(lambda: calls.count("after") >= 3)
    records = [r for r in caplog.records if "raised" in r.getMessage()]
    assert len(records) == 1
    assert "'compute'" in records[0].getMessage() and "'skinner'" in records[0].getMessage()
    assert records[0].exc_info and "boom" in str(records[0].exc_info[1])
    assert [w.name for w in thread.workers] == ["first", "after"]
    assert thread.stats.removed == ["FunctionWorker 'skinner'"]
    assert thread.stop(timeout=BOUND)


def test_raising_receiver_is_reported_and_removed(caplog, threads):
    good = []

    class Picky(Receiver):
        name = "picky"

        def receive(self, message):
            raise KeyError(message.data)

    thread = Thread("ui")
    threads.append(thread)
    bad_rid = thread.register_receiver(Picky())
    good_rid = thread.register_receiver(FunctionReceiver(lambda m: good.append(m.data)))
    with caplog.at_level(logging.WARNING, logger="dragonfly.runtime"):
        thread.start()
        thread.send(Message(bad_rid, "x"))
        thread.send(Message(good_rid, 1))
        thread.send(Message(bad_rid, "y"))  # to a removed receiver: dropped, warned about
        thread.send(Message(good_rid, 2))
        assert wait_until(lambda: good == [1, 2])
    messages = [r.getMessage() for r in caplog.records]
    assert any("'ui'" in m and "'picky'" in m and "removed" in m for m in messages)
    assert any("unknown receiver" in m for m in messages)
    assert bad_rid not in thread.receivers
    assert thread.stats.dropped == 1
    assert thread.remote_stop() and thread.join(BOUND)


def test_stuck_worker_does_not_deadlock_shutdown(caplog):
    release = threading.Event()
    entered = threading.Event()

    def stuck():
        entered.set()
        release.wait(BOUND)
        return True

    manager = InitManager("test")
    graphics = manager.add(Thread("graphics"))
    stuck_thread = manager.add(Thread("stuck"))
    stuck_thread.register_worker(FunctionWorker(stuck, "stuck worker"))
    manager.start()
    assert entered.wait(BOUND)
    with caplog.at_level(logging.ERROR, logger="dragonfly.runtime"):
        started = time.perf_counter()
        failed = manager.stop(timeout=0.3)
        took = time.perf_counter() - started
    assert failed == ["stuck"]
    assert took < BOUND  # bounded (about the 0.3 s given), not hung on the stuck worker
    assert any("'stuck'" in r.getMessage() and "did not stop" in r.getMessage() for r in caplog.records)
    assert not graphics.is_alive  # the others still stopped
    release.set()
    assert stuck_thread.join(BOUND)  # and the stuck one ends as soon as its worker returns


def test_init_manager_starts_in_order_and_stops_in_reverse():
    log = []

    class Part:
        def __init__(self, name):
            self.name = name

        def start(self):
            log.append(("start", self.name))

        def stop(self):
            log.append(("stop", self.name))

    manager = InitManager()
    for name in ("graphics", "model", "editor"):
        manager.add(Part(name))
    manager.add(start=lambda: log.append(("start", "ui")), stop=lambda: log.append(("stop", "ui")), name="ui")
    with manager:
        assert log == [("start", "graphics"), ("start", "model"), ("start", "editor"), ("start", "ui")]
    assert log[4:] == [("stop", "ui"), ("stop", "editor"), ("stop", "model"), ("stop", "graphics")]


def test_init_manager_failed_start_rolls_back():
    log = []

    def fail():
        raise OSError("no device")

    manager = InitManager()
    manager.add(start=lambda: log.append("start a"), stop=lambda: log.append("stop a"), name="a")
    manager.add(start=fail, stop=lambda: log.append("stop b"), name="b")
    manager.add(start=lambda: log.append("start c"), stop=lambda: log.append("stop c"), name="c")
    with pytest.raises(OSError, match="no device"):
        manager.start()
    assert log == ["start a", "stop a"]


def test_init_manager_stop_survives_a_failing_part(caplog):
    log = []

    def fail():
        raise RuntimeError("stuck handle")

    manager = InitManager()
    manager.add(start=lambda: None, stop=lambda: log.append("first"), name="first")
    manager.add(start=lambda: None, stop=fail, name="second")
    manager.start()
    with caplog.at_level(logging.ERROR, logger="dragonfly.runtime"):
        assert manager.stop() == ["second"]
    assert log == ["first"]
    assert any("second" in r.getMessage() for r in caplog.records)


def test_registration_from_another_thread_is_a_message(threads):
    got = []
    thread = Thread("t")
    threads.append(thread)
    thread.start()
    # The loop owns its registers: from here registration is queued, and a message sent right after follows it.
    rid = thread.register_receiver(FunctionReceiver(lambda m: got.append(m.data)))
    thread.send(Message(rid, "hello"))
    assert wait_until(lambda: got == ["hello"])
    thread.unregister_receiver(rid)
    thread.send(Message(rid, "gone"))
    assert wait_until(lambda: thread.stats.dropped == 1)
    ran = threading.Event()
    worker = thread.register_worker(FunctionWorker(ran.set, "late"))
    assert ran.wait(BOUND)
    thread.unregister_worker(worker)
    assert wait_until(lambda: thread.workers == [])


def test_remote_wait_for_blocks_until_the_other_thread_ends(threads):
    got = []
    other = Thread("other")
    waiter = Thread("waiter")
    threads.extend([other, waiter])
    rid = waiter.register_receiver(FunctionReceiver(lambda m: got.append(m.data)))
    other.start()
    waiter.start()
    waiter.send(Message(rid, "before"))
    waiter.remote_wait_for([other])
    waiter.send(Message(rid, "after"))
    assert wait_until(lambda: got == ["before"])
    time.sleep(0.05)
    assert got == ["before"]
    assert wait_for([other], timeout=0.01) is False
    other.remote_stop()
    assert wait_until(lambda: got == ["before", "after"])
    assert wait_for([other], timeout=BOUND)


def test_call_runs_on_the_target_thread(threads):
    seen = []
    thread = Thread("t")
    threads.append(thread)
    thread.start()
    thread.call(lambda tag: seen.append((tag, threading.current_thread().name)), "job")
    assert wait_until(lambda: seen)
    assert seen == [("job", "dragonfly:t")]


def test_misuse_is_refused():
    thread = Thread("t")
    other = Thread("u")
    with pytest.raises(ThreadingError, match="'u'.*'t'"):
        thread.send(Message(1, None, other))
    with pytest.raises(ThreadingError, match="period"):
        Thread("bad", period=-1)
    thread.start()
    with pytest.raises(ThreadingError, match="starts once"):
        thread.start()
    assert thread.stop(timeout=BOUND)
    assert thread.send(Message(THREAD, None)) is False
    assert wait_for([other], 0)  # never started: nothing to wait for


def test_idle_thread_does_not_spin():
    thread = Thread("idle")
    thread.start()
    busy = Thread("paced", period=0.005)
    busy.register_worker(FunctionWorker(lambda: True, "noop"))
    busy.start()
    cpu = time.process_time()
    time.sleep(0.5)
    used = time.process_time() - cpu
    thread.stop(timeout=BOUND)
    busy.stop(timeout=BOUND)
    assert used < 0.25, f"{used:.3f} s of CPU in 0.5 s idle"
    assert thread.stats.idle_seconds > 0.3
    assert busy.stats.iterations <= 0.5 / 0.005 + 5  # paced: no more passes than the period allows


def test_timer():
    now = [10.0]
    timer = Timer(clock=lambda: now[0])
    assert timer.start_time == 10.0 and timer.since_start() == 0.0
    now[0] = 12.5
    stamp = timer.now()
    assert timer.since_start() == 2.5
    now[0] = 13.0
    assert timer.elapsed(stamp) == 0.5
    timer.restart()
    assert timer.since_start() == 0.0
    real = Timer()
    a = real.since_start()
    assert real.since_start() >= a >= 0.0


def _skeleton_and_take():
    skeleton = Skeleton(["root", "spine", "arm"], np.array([-1, 0, 1]),
                        rest_translations=np.array([[0, 0, 0], [0, 1, 0], [0, 1, 0]], dtype=float))
    angles = np.linspace(0.0, np.pi / 2, 5)
    times = np.linspace(0.0, 1.0, 5)
    rotation = np.stack([np.sin(angles / 2), np.zeros(5), np.zeros(5), np.cos(angles / 2)], axis=-1)
    take = Take("wave", [Track("spine", rotation=Channel(times, rotation)),
                         Track("root", translation=Channel(times, np.stack([times, 0 * times, 0 * times], -1)))])
    return skeleton, take


def test_take_player_sends_sampled_poses_to_the_main_thread(threads):
    skeleton, take = _skeleton_and_take()
    main = Thread.capture_current("main")
    poses: list[PoseData] = []
    rid = main.register_receiver(FunctionReceiver(lambda m: poses.append(m.data)))
    times = [0.0, 0.1, 0.37, 0.5, 0.99]
    worker_thread = Thread("playback")
    threads.append(worker_thread)
    worker_thread.register_worker(TakePlayer(take, skeleton, main, rid, times=times))
    worker_thread.start()
    assert wait_until(lambda: main.run_once() and len(poses) == len(times))
    expected = sample(take, skeleton, np.array(times))
    np.testing.assert_allclose([p.time for p in poses], times)
    np.testing.assert_allclose(np.stack([p.pose.rotations for p in poses]), expected.rotations)
    np.testing.assert_allclose(np.stack([p.pose.translations for p in poses]), expected.translations)
    assert poses[0].take == "wave"
    main.stop()


def test_init_manager_forgets_ended_threads():
    manager = InitManager()
    first = manager.add(Thread("first"))
    manager.start()
    assert first.stop(timeout=BOUND)  # its owner stopped it early
    second = manager.add(Thread("second"))
    manager.prune()
    assert manager.names == ["second"]
    manager.start()
    assert second.is_alive
    manager.remove(second)
    assert manager.stop() == [] and second.is_alive
    assert second.stop(timeout=BOUND)
