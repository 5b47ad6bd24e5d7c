"""Messages vs locks for an editor-like workload, and the runtime's raw delivery rate. Prints one table per run.

The workload (the thesis's editor): a UI thread issues edits (a new rotation for one key of one bone of the take)
and shows the latest result; a compute thread rebuilds the take when it changed, samples it (``sample``),
computes the palette (``pose_palette``) and skins a ~20k-vertex mesh (``skin``). Built three ways:

- **messages**: two runtime Threads; edits and frames travel as messages; nothing is shared.
- **msg+batch**: the same, but the UI holds edits back until the frame with its previous batch came back, then
  sends them as one message (coalescing, with the frame as the acknowledgement).
- **fine locks**: ordinary ``threading.Lock`` around the shared state, held as briefly as possible (the edit
  state is copied out under the lock, the frame copied in and out under it; the heavy work runs outside).
- **coarse lock**: the same shared state with the straightforward critical section: the compute thread holds
  the lock for the whole frame (rebuild, sample, skin, write).

Paces: ``paced`` (the user's edits arrive one per millisecond, a fast drag, whatever the UI is doing; the UI reads
them at each of its ticks), ``flood`` (one new edit each time the UI reads its input, ``sleep(0)`` between) and
``hot`` (``--hot``: flood without ever handing the GIL over).
Figures: edits/s, frames computed and shown per second, latency from the edit's arrival to showing the first frame
that includes it (median, p99), time blocked on locks (lock variants: ``acquire``; messages: ``send`` plus the
queue swap), the longest gap between two UI iterations (a freeze), and process CPU per wall second. Rates are
over the measured window. Then 1,000,000 messages across 4 threads (exactly-once and order checked): messages/s.

Run: ``python benchmarks/bench_runtime.py [--duration 2] [--rounds 3] [--hot] [--messages 1000000]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dragonfly_addon.core import Channel, Geometry, LoopMode, Skeleton, Take, Track, pose_palette, sample, skin
from dragonfly_addon.core.runtime import Message, MessageData, Receiver, Thread, Worker, wait_for

# --- the workload ---------------------------------------------------------------------------------------------


class Workload:
    """A 40-bone skeleton, a looping take of 30 rotation keys per bone, a skinned mesh, and a stream of edits."""

    def __init__(self, bones: int = 40, keys: int = 30, vertices: int = 20000, seed: int = 6):
        rng = np.random.default_rng(seed)
        parents = np.array([-1] + [(i - 1) // 2 for i in range(1, bones)])
        self.skeleton = Skeleton([f"bone{i}" for i in range(bones)], parents,
                                 rest_translations=np.tile([0.0, 0.1, 0.0], (bones, 1)))
        self.names = self.skeleton.names
        self.key_times = np.linspace(0.0, 2.0, keys)
        values = rng.normal(size=(bones, keys, 4))
        self.values = values / np.linalg.norm(values, axis=-1, keepdims=True)
        positions = rng.normal(size=(vertices, 3))
        self.geometry = Geometry(positions, np.zeros((0, 3), dtype=np.int64),
                                 normals=positions / np.linalg.norm(positions, axis=1, keepdims=True),
                                 joints=rng.integers(0, bones, (vertices, 4)), weights=rng.random((vertices, 4)))
        edits = rng.normal(size=(4096, 4))
        self.edit_rotations = edits / np.linalg.norm(edits, axis=-1, keepdims=True)
        self.bones, self.keys = bones, keys

    def edit(self, seq: int) -> tuple[int, int, np.ndarray]:
        """The seq-th edit: (bone, key, new rotation)."""
        return seq % self.bones, (seq // self.bones) % self.keys, self.edit_rotations[seq % len(self.edit_rotations)]

    def build_take(self, values: np.ndarray) -> Take:
        """A new take from the edited key values (takes are immutable; an edit makes a new one)."""
        return Take("edited", [Track(name, rotation=Channel(self.key_times, values[i].copy()))
                               for i, name in enumerate(self.names)], loop=LoopMode.REPEAT)

    def frame(self, take: Take, t: float):
        """Sample, palette, skin: the compute thread's job per frame."""
        palette = pose_palette(sample(take, self.skeleton, t), self.skeleton)
        return skin(palette, self.geometry, dtype=np.float32)


@dataclass
class Result:
    name: str
    wall: float = 0.0
    edits: int = 0
    frames_computed: int = 0
    frames_shown: int = 0
    latencies: list = field(default_factory=list)
    wait_ui: float = 0.0
    wait_compute: float = 0.0
    cpu: float = 0.0
    ui_gaps: list = field(default_factory=list)  # seconds between the starts of consecutive UI iterations

    def tick(self) -> None:
        """Called at the start of every UI iteration."""
        self.ui_gaps.append(time.perf_counter())

    def max_gap(self) -> float:
        stamps = np.asarray(self.ui_gaps)
        return float(np.max(np.diff(stamps))) * 1e3 if len(stamps) > 1 else 0.0

    def latency(self, q: float) -> float:
        values = np.concatenate(self.latencies) if self.latencies else np.zeros(1)
        return float(np.quantile(values, q)) * 1e3


class Shower:
    """The UI's display: copies a frame into the display buffers and books the latency of every edit it shows."""

    def __init__(self, work: Workload, result: Result):
        self.display_positions = np.zeros((work.geometry.vertex_count, 3), dtype=np.float32)
        self.display_normals = np.zeros_like(self.display_positions)
        self.edit_times: list[float] = []
        self.shown_upto = 0  # edits [0, shown_upto) have been shown
        self.result = result

    def show(self, positions, normals, edit_seq: int) -> None:
        np.copyto(self.display_positions, positions)
        np.copyto(self.display_normals, normals)
        self.result.frames_shown += 1
        if edit_seq >= self.shown_upto:
            now = time.perf_counter()
            issued = np.asarray(self.edit_times[self.shown_upto:edit_seq + 1])
            self.result.latencies.append(now - issued)
            self.shown_upto = edit_seq + 1


class Inputs:
    """The user's edits as the UI reads them.

    Paced (``interval > 0``): edit k arrives at ``start + k * interval`` whatever the UI is doing (an OS queues
    mouse events while the UI is busy), so time the UI spends blocked shows up as latency. Flood: one new edit
    each time the UI reads its input, stamped with that moment.
    """

    def __init__(self, start: float, end: float, interval: float):
        self.start, self.end, self.interval = start, end, interval
        self.next = 0

    def read(self, shower: Shower) -> range:
        """The edits that arrived since the last read; their arrival times go into ``shower.edit_times``."""
        now = time.perf_counter()
        if self.interval > 0:
            upto = int((min(now, self.end) - self.start) / self.interval) + 1
            shower.edit_times.extend(self.start + k * self.interval for k in range(self.next, upto))
        else:
            upto = self.next + 1 if now < self.end else self.next
            shower.edit_times.extend([now] * (upto - self.next))
        arrived = range(self.next, max(upto, self.next))
        self.next = arrived.stop
        return arrived


def pace(next_tick: float, interval: float) -> float:
    """Sleep until the next UI tick; returns the one after. ``HOT`` (negative): do not sleep at all."""
    if interval < 0:
        return next_tick
    delay = next_tick - time.perf_counter()
    time.sleep(max(delay, 0.0))  # sleep(0) still hands the GIL over, as a UI toolkit's event wait would
    return max(next_tick + interval, time.perf_counter()) if interval else next_tick


# --- with messages --------------------------------------------------------------------------------------------


@dataclass(slots=True)
class EditData(MessageData):
    seq: int
    bone: int
    key: int
    rotation: np.ndarray


@dataclass(slots=True)
class FrameData(MessageData):
    edit_seq: int
    positions: np.ndarray
    normals: np.ndarray


@dataclass(slots=True)
class EditBatchData(MessageData):
    """Several edits in one message: the last seq, and (bone, key, rotation) rows."""

    seq: int
    bones: np.ndarray
    keys: np.ndarray
    rotations: np.ndarray


class ComputeSide(Receiver, Worker):
    """Owns the edit state: edits arrive as messages; each update computes one frame and sends it to the UI."""

    name = "compute"

    def __init__(self, work: Workload, result: Result, clock):
        self.work, self.result, self.clock = work, result, clock
        self.values = work.values.copy()
        self.take = work.build_take(self.values)
        self.dirty = False
        self.edit_seq = -1
        self.ui: tuple[Thread, int] | None = None

    def receive(self, message: Message) -> None:
        edit = message.data
        if isinstance(edit, EditBatchData):
            self.values[edit.bones, edit.keys] = edit.rotations
        else:
            self.values[edit.bone, edit.key] = edit.rotation
        self.edit_seq = edit.seq
        self.dirty = True

    def update(self) -> bool:
        if self.dirty:
            self.take = self.work.build_take(self.values)
            self.dirty = False
        positions, normals = self.work.frame(self.take, self.clock())
        ui_thread, rid = self.ui
        asked = time.perf_counter()
        ui_thread.send(Message(rid, FrameData(self.edit_seq, positions, normals), ui_thread))
        self.result.wait_compute += time.perf_counter() - asked
        self.result.frames_computed += 1
        return True


class UISide(Receiver, Worker):
    """Keeps the latest frame that arrived; each update shows it, then sends every edit that came in since."""

    name = "ui"

    def __init__(self, work: Workload, result: Result, shower: Shower, compute: tuple[Thread, int], inputs: Inputs):
        self.work, self.result, self.shower, self.compute, self.inputs = work, result, shower, compute, inputs
        self.latest: FrameData | None = None
        self.yield_gil = False  # flood pace: sleep(0) after each update, like the lock variant's loop

    def receive(self, message: Message) -> None:
        self.latest = message.data

    def show(self) -> None:
        frame, self.latest = self.latest, None
        if frame is not None:
            self.shower.show(frame.positions, frame.normals, frame.edit_seq)

    def update(self) -> bool:
        self.result.tick()
        self.show()
        thread, rid = self.compute
        for seq in self.inputs.read(self.shower):
            bone, key, rotation = self.work.edit(seq)
            asked = time.perf_counter()
            thread.send(Message(rid, EditData(seq, bone, key, rotation), thread))
            self.result.wait_ui += time.perf_counter() - asked
            self.result.edits += 1
        if self.yield_gil:
            time.sleep(0)
        return True


class BatchingUISide(UISide):
    """Like :class:`UISide`, but edits wait on the UI side until the compute thread has shown the previous batch.

    The message form of coalescing (what a lock gives for free by overwriting shared state): at most one edit
    message per computed frame, however fast edits come.
    """

    def __init__(self, *args):
        super().__init__(*args)
        self.pending: dict[tuple[int, int], np.ndarray] = {}
        self.last_seq = -1
        self.in_flight = -1  # seq of the last batch sent
        self.acked = -1  # highest edit seq included in a frame that arrived

    def receive(self, message: Message) -> None:
        self.latest = message.data
        self.acked = max(self.acked, message.data.edit_seq)

    def update(self) -> bool:
        self.result.tick()
        self.show()
        for seq in self.inputs.read(self.shower):
            bone, key, rotation = self.work.edit(seq)
            self.pending[bone, key] = rotation
            self.last_seq = seq
            self.result.edits += 1
        if self.pending and self.acked >= self.in_flight:
            bones, keys = (np.array(axis) for axis in zip(*self.pending))
            batch = EditBatchData(self.last_seq, bones, keys, np.stack(list(self.pending.values())))
            self.pending = {}
            self.in_flight = batch.seq
            thread, rid = self.compute
            asked = time.perf_counter()
            thread.send(Message(rid, batch, thread))
            self.result.wait_ui += time.perf_counter() - asked
        if self.yield_gil:
            time.sleep(0)
        return True


def run_messages(work: Workload, duration: float, interval: float, batch: bool = False) -> Result:
    result = Result("msg+batch" if batch else "messages")
    started = time.perf_counter()
    clock = lambda: time.perf_counter() - started
    compute_thread = Thread("compute", period=0.0)
    ui_thread = Thread("ui", period=max(interval, 0.0))
    compute = ComputeSide(work, result, clock)
    compute_rid = compute_thread.register_receiver(compute)
    compute_thread.register_worker(compute)
    shower = Shower(work, result)
    inputs = Inputs(started, started + duration, max(interval, 0.0))
    ui = (BatchingUISide if batch else UISide)(work, result, shower, (compute_thread, compute_rid), inputs)
    compute.ui = (ui_thread, ui_thread.register_receiver(ui))
    ui.yield_gil = interval == 0
    ui_thread.register_worker(ui)
    cpu = time.process_time()
    compute_thread.start()
    ui_thread.start()
    time.sleep(duration)
    ui_thread.stop()
    compute_thread.stop()
    assert wait_for([ui_thread, compute_thread], 10.0)
    result.cpu = (time.process_time() - cpu) / (time.perf_counter() - started)
    result.wall = duration  # rates over the measured window
    result.wait_ui += ui_thread.stats.lock_seconds
    result.wait_compute += compute_thread.stats.lock_seconds
    return result


# --- with locks -----------------------------------------------------------------------------------------------


class Shared:
    """The state both threads touch, behind one lock."""

    def __init__(self, work: Workload):
        self.lock = threading.Lock()
        self.values = work.values.copy()
        self.dirty = True
        self.edit_seq = -1
        self.positions = np.zeros((work.geometry.vertex_count, 3), dtype=np.float32)
        self.normals = np.zeros_like(self.positions)
        self.frame_edit_seq = -1
        self.frame_id = 0
        self.take = None


class TimedLock:
    """``with TimedLock(lock, add)``: acquire, adding the time blocked to a counter."""

    __slots__ = ("add", "lock")

    def __init__(self, lock, add):
        self.lock, self.add = lock, add

    def __enter__(self):
        asked = time.perf_counter()
        self.lock.acquire()
        self.add(time.perf_counter() - asked)

    def __exit__(self, *exc):
        self.lock.release()


def run_locks(work: Workload, duration: float, interval: float, coarse: bool) -> Result:
    result = Result("coarse lock" if coarse else "fine locks")
    shared = Shared(work)
    shower = Shower(work, result)
    started = time.perf_counter()
    end = started + duration
    stop = threading.Event()

    def add_ui(seconds):
        result.wait_ui += seconds

    def add_compute(seconds):
        result.wait_compute += seconds

    ui_lock = TimedLock(shared.lock, add_ui)
    compute_lock = TimedLock(shared.lock, add_compute)

    inputs = Inputs(started, end, max(interval, 0.0))

    def ui_loop():
        last_frame, next_tick = 0, time.perf_counter()
        while time.perf_counter() < end:
            result.tick()
            with ui_lock:
                if shared.frame_id != last_frame:
                    last_frame = shared.frame_id
                    shower.show(shared.positions, shared.normals, shared.frame_edit_seq)  # copy out, under the lock
            arrived = inputs.read(shower)
            if len(arrived):
                edits = [work.edit(seq) for seq in arrived]
                with ui_lock:
                    for bone, key, rotation in edits:
                        shared.values[bone, key] = rotation
                    shared.edit_seq = arrived[-1]
                    shared.dirty = True
                result.edits += len(arrived)
            next_tick = pace(next_tick, interval)

    def compute_loop():
        take = None
        while not stop.is_set():
            t = time.perf_counter() - started
            if coarse:
                with compute_lock:  # the whole frame in the critical section
                    if shared.dirty or take is None:
                        take = work.build_take(shared.values)
                        shared.dirty = False
                    positions, normals = work.frame(take, t)
                    shared.positions[...] = positions
                    shared.normals[...] = normals
                    shared.frame_edit_seq = shared.edit_seq
                    shared.frame_id += 1
            else:
                values = None
                with compute_lock:  # copy the edit state out
                    if shared.dirty or take is None:
                        values = shared.values.copy()
                        shared.dirty = False
                    seq = shared.edit_seq
                if values is not None:
                    take = work.build_take(values)
                positions, normals = work.frame(take, t)
                with compute_lock:  # and the frame in
                    np.copyto(shared.positions, positions)
                    np.copyto(shared.normals, normals)
                    shared.frame_edit_seq = seq
                    shared.frame_id += 1
            result.frames_computed += 1

    cpu = time.process_time()
    threads = [threading.Thread(target=ui_loop, name="ui"), threading.Thread(target=compute_loop, name="compute")]
    for t in threads:
        t.start()
    threads[0].join()
    stop.set()
    threads[1].join()
    result.cpu = (time.process_time() - cpu) / (time.perf_counter() - started)
    result.wall = duration  # rates over the measured window (a UI stuck past its end shows in the max gap)
    return result


# --- raw delivery ---------------------------------------------------------------------------------------------


@dataclass(slots=True)
class SeqData(MessageData):
    sender: int
    seq: int


class Checker(Receiver):
    def __init__(self, senders: int):
        self.next = [0] * senders
        self.errors = 0
        self.count = 0

    def receive(self, message: Message) -> None:
        data = message.data
        if data.seq != self.next[data.sender]:
            self.errors += 1
        self.next[data.sender] = data.seq + 1
        self.count += 1


class Sender(Worker):
    def __init__(self, index: int, targets, total: int, chunk: int = 1000):
        self.index, self.targets, self.total, self.chunk = index, targets, total, chunk
        self.sent = 0
        self.seq = [0] * len(targets)

    def update(self) -> bool:
        end = min(self.total, self.sent + self.chunk)
        n = len(self.targets)
        for i in range(self.sent, end):
            k = i % n
            thread, rid = self.targets[k]
            thread.send(Message(rid, SeqData(self.index, self.seq[k]), thread))
            self.seq[k] += 1
        self.sent = end
        return True


def delivery_stress(total: int, count: int = 4) -> tuple[float, int, int]:
    """Seconds to deliver ``total`` messages among ``count`` threads; (seconds, delivered, order errors)."""
    runtime = [Thread(f"stress {i}", period=0.0) for i in range(count)]
    checkers = [Checker(count) for _ in runtime]
    targets = [(t, t.register_receiver(c)) for t, c in zip(runtime, checkers)]
    per_thread = total // count
    senders = [Sender(i, targets, per_thread) for i in range(count)]
    for t, s in zip(runtime, senders):
        t.register_worker(s)
    started = time.perf_counter()
    for t in runtime:
        t.start()
    while sum(c.count for c in checkers) < per_thread * count:
        time.sleep(0.0005)
        if time.perf_counter() - started > 300:
            break
    seconds = time.perf_counter() - started
    for t in runtime:
        t.remote_stop()
    wait_for(runtime, 10.0)
    errors = sum(c.errors for c in checkers)
    for r, checker in enumerate(checkers):  # every sender's count to this receiver arrived
        errors += sum(checker.next[s.index] != s.seq[r] for s in senders)
    return seconds, sum(c.count for c in checkers), errors


# --- main -----------------------------------------------------------------------------------------------------


def figures(r: Result) -> dict[str, float]:
    return {"edits/s": r.edits / r.wall, "frames/s": r.frames_computed / r.wall, "shown/s": r.frames_shown / r.wall,
            "lat p50": r.latency(0.5), "lat p99": r.latency(0.99), "UI wait": 100 * r.wait_ui / r.wall,
            "comp wait": 100 * r.wait_compute / r.wall, "UI gap": r.max_gap(), "CPU": 100 * r.cpu}


def print_table(rows: list[tuple[str, str, dict[str, float]]]) -> None:
    header = (f"{'pace':<7} {'variant':<12} {'edits/s':>9} {'frames/s':>9} {'shown/s':>8} {'lat p50':>8} "
              f"{'lat p99':>8} {'UI wait':>8} {'comp wait':>9} {'UI gap':>8} {'CPU':>5}")
    print(header)
    print("-" * len(header))
    for pace_name, name, f in rows:
        print(f"{pace_name:<7} {name:<12} {f['edits/s']:>9.0f} {f['frames/s']:>9.1f} {f['shown/s']:>8.1f} "
              f"{f['lat p50']:>6.1f}ms {f['lat p99']:>6.1f}ms {f['UI wait']:>7.1f}% {f['comp wait']:>8.1f}% "
              f"{f['UI gap']:>6.0f}ms {f['CPU']:>4.0f}%")


VARIANTS = {
    "messages": lambda work, d, i: run_messages(work, d, i),
    "msg+batch": lambda work, d, i: run_messages(work, d, i, batch=True),
    "fine locks": lambda work, d, i: run_locks(work, d, i, coarse=False),
    "coarse lock": lambda work, d, i: run_locks(work, d, i, coarse=True),
}
PACES = {"paced": 0.001, "flood": 0.0}
HOT = -1.0  # flood without handing the GIL over between edits (``--hot``)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=2.0, help="seconds per variant, pace and round")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds; the table shows medians")
    parser.add_argument("--messages", type=int, default=1_000_000, help="messages in the delivery stress")
    parser.add_argument("--vertices", type=int, default=20_000)
    parser.add_argument("--hot", action="store_true",
                        help="also run 'hot': a flood whose UI never sleeps, not even sleep(0)")
    args = parser.parse_args(argv)
    paces = dict(PACES, hot=HOT) if args.hot else PACES

    work = Workload(vertices=args.vertices)
    take = work.build_take(work.values)
    work.frame(take, 0.0)  # warm up
    timings = {}
    for label, fn in (("rebuild take", lambda: work.build_take(work.values)), ("frame", lambda: work.frame(take, 0.3))):
        t0 = time.perf_counter()
        for _ in range(20):
            fn()
        timings[label] = (time.perf_counter() - t0) / 20 * 1e3
    print(f"workload: {work.bones} bones x {work.keys} keys, {args.vertices} vertices; per call: "
          f"rebuild take {timings['rebuild take']:.2f} ms, sample+palette+skin {timings['frame']:.2f} ms; "
          f"Python {sys.version.split()[0]}, GIL switch interval {sys.getswitchinterval() * 1e3:g} ms, "
          f"{os.cpu_count()} CPUs")
    print(f"medians of {args.rounds} interleaved rounds of {args.duration:g} s; paced = edits arrive one per ms "
          "whatever the UI does, flood = a new edit whenever the UI reads input (sleep(0) between), hot = flood "
          "without sleep(0); latency = edit arrival -> first frame including it shown on the UI thread; wait = time "
          "blocked in lock acquire (locks) or send + queue swap (messages), GIL hand-over included, % of wall; UI gap = "
          "longest time between two UI iterations (a freeze)\n")
    runs: dict[tuple[str, str], list[dict[str, float]]] = {}
    for _ in range(args.rounds):
        for pace_name, interval in paces.items():
            for name, run in VARIANTS.items():
                runs.setdefault((pace_name, name), []).append(figures(run(work, args.duration, interval)))
    rows = [(pace_name, name, {k: float(np.median([f[k] for f in found])) for k in found[0]})
            for (pace_name, name), found in runs.items()]
    print_table(rows)

    seconds, delivered, errors = delivery_stress(args.messages)
    print(f"\ndelivery: {delivered:,} of {args.messages:,} messages among 4 threads (each sends to all, itself "
          f"included) in {seconds:.2f} s = {delivered / seconds:,.0f} messages/s; order/duplicate/loss errors: "
          f"{errors}")


if __name__ == "__main__":
    main()
