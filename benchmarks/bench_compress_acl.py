"""``core.compress`` measured on ACL's own CMU protocol, beside ACL's published figures.

ACL (nfrechette/acl, ``docs/cmu_performance.md`` and ``docs/error_metrics.md``) measures its CMU figures so:
clips at 24 fps (the BVH files are 120 fps: every 5th frame is kept), the raw size 10 float32 per bone per sample
(40 bytes: rotation, translation, scale) and no key times, the error the displacement of virtual vertices 3 cm from
each joint (the "shell"), in object space, at every bone and every sample. CMU BVH units: 1 unit = 1/0.45 inch =
5.644 cm, so 3 cm is 0.5315 units. ACL targets 0.01 cm and overshoots it (its max is 0.0495 cm); here the
tolerance is a hard bound of 0.01 cm (0.0017718 units), proven by the encoder's final independent measurement.

Per clip in ``../shared/assets/bvh/``: bones, samples, raw bytes, the take's stored bytes (its record in the
``.dfly`` file) and the ratio, the whole ``.dfly`` file (skeleton, names, header) and its ratio, max and 99th
percentile error in cm (re-measured here, independently, on the take read back from the file), encode seconds;
then the totals over every clip; where each take's bytes go (residual low bits, unary parts, block parameters,
channel headers, time bases) and its residual bits per rotation sample by bone depth; the playback timings
(``--no-playback`` skips them); and ACL 2.1's published figures.

Run: ``python benchmarks/bench_compress_acl.py [--effort fast|best] [--tolerance-cm 0.01] [--no-playback]``;
``--playback-only [--full-rate]`` prints only the load, memory and playback tables.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dragonfly_addon.core import AnimatedModel, Channel, Take, Track, compress, dfly, sample, sample_palette
from dragonfly_addon.core.compressed import (
    LATTICE,
    RAW,
    block_layout,
    decode,
    encoding,
    lattice_counts,
    packed_record,
    rice_decode,
    take_record_size,
)
from dragonfly_addon.core.formats.bvh import read_bvh
from dragonfly_addon.core.offline.reduction import key_times, virtual_vertex_error

ASSETS = Path(__file__).resolve().parents[1] / ".." / "shared" / "assets" / "bvh"
CM_PER_UNIT = 2.54 / 0.45  #: CMU BVH units: 1 unit = 1/0.45 inch
SHELL_CM = 3.0  #: ACL's virtual-vertex distance
RAW_BYTES_PER_BONE = 40  #: ACL's raw size: 10 float32 per bone per sample
KEEP_EVERY = 5  #: 120 fps -> 24 fps
ACL = [("ACL 2.1, CMU", "21.77:1", "0.0495", "0.0089"), ("ACL 2.1, Paragon", "23.59:1", "", ""),
       ("ACL 2.1, Matinee", "7.74:1", "", ""), ("ACL decompression", "about 1 us per pose (x64)", "", "")]


def at_24_fps(take: Take, keep: int = KEEP_EVERY) -> Take:
    """``take`` with every ``keep``-th key of each channel kept, on a uniform 24 fps clock (``start + i / 24``)."""
    tracks = []
    for track in take.tracks:
        channels = {}
        for kind, c in track.channels():
            count = len(c.times[::keep])
            step = float(c.times[keep] - c.times[0]) if len(c.times) > keep else 1.0
            times = float(c.times[0]) + step * np.arange(count, dtype=np.float64)
            channels[kind] = Channel(times, c.values[::keep].copy(), c.interpolation)
        tracks.append(Track(track.bone, **channels))
    last = max(float(c.times[-1]) for t in tracks for _, c in t.channels())
    return Take(take.name, tracks, start=take.start, duration=last - take.start, loop=take.loop,
                metadata=dict(take.metadata))


def where_the_bytes_go(take: Take, skeleton) -> str:
    """The take's stored bytes by part of its packed record (residual low bits, unary parts, block parameters,
    channel codes, tracks, time bases, the take's header) and the residual bits per rotation sample (three
    components) by bone depth."""
    encoded = encoding(take)
    record = take_record_size(take, skeleton)
    parts: dict = {}
    packed = packed_record(encoded, skeleton.names, parts)
    one_key = sum(code.codec == RAW for track in encoded.tracks for code in track.channels)
    lattice = [code for track in encoded.tracks for code in track.channels if code.codec == LATTICE]
    per_component = sum(np.ndim(code.step) > 0 for code in lattice)
    bases = sum(code.basis is not None for code in lattice)
    counts = lattice_counts(encoded.tracks, encoded.time_bases)
    blocks, sizes = block_layout(counts)
    residuals = rice_decode(encoded, sizes)
    shifts = np.repeat(encoded.widths.astype(np.uint64), sizes)
    value_bits = (shifts + np.uint64(1) + (residuals >> shifts)).astype(np.int64)
    value_ends, block_ends = np.cumsum(counts), np.cumsum(blocks)
    by_depth: dict[int, list[float]] = {}
    component = 0
    for track in encoded.tracks:
        depth = int(skeleton.depth[skeleton.names.index(track.bone)])
        for code in track.channels:
            if code.codec != LATTICE:
                continue
            first, last = component, component + code.components
            lo = value_ends[first - 1] if first else 0
            bits = value_bits[lo:value_ends[last - 1]].sum()
            bits += 5 * (block_ends[last - 1] - (block_ends[first - 1] if first else 0))
            component = last
            if code.kind == "rotation":
                by_depth.setdefault(depth, []).append(bits / counts[first])
    depths = ", ".join(f"{d}: {np.mean(v):.1f}" for d, v in sorted(by_depth.items()))
    return (f"  {take.name}: {record} bytes = residual low bits {parts['residuals']} + unary parts "
            f"{parts['unary parts']} + block parameters {parts['block parameters']} + channel codes "
            f"{parts['channels']} ({len(lattice)} lattices: {per_component} with per-component steps, {bases} with "
            f"a basis; {one_key} one-key channels) + tracks {parts['tracks']} + time bases {parts['time bases']} + "
            f"take header {record - len(packed) + parts['header']}\n"
            f"    residual bits per rotation sample (x, y, z) by bone depth (block parameters at 5 bits): {depths}")


def row(cells, widths):
    return "  ".join(str(c).rjust(w) for c, w in zip(cells, widths))


def seconds_of(job, *args) -> float:
    started = time.perf_counter()
    job(*args)
    return time.perf_counter() - started


def load_lazy(data: bytes) -> Take:
    """The take as ``core.load`` gives it: compressed, decoded segment by segment when sampled."""
    return dfly.loads(data).takes[0]


def load_decoded(data: bytes) -> Take:
    """The take loaded and decoded whole (what ``core.load`` did before)."""
    take = dfly.loads(data).takes[0]
    return decode(encoding(take), take.name, take.start, take.duration, take.loop, take.metadata)


def one_by_one(take: Take, skeleton, times) -> None:
    for t in times:
        sample(take, skeleton, t)


def held_bytes(job, *args) -> tuple[object, int]:
    """What ``job(*args)`` returns and the bytes it still holds (tracemalloc) once it has returned."""
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        result = job(*args)
        return result, tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()


def keys_file(data: bytes) -> bytes:
    """The same model with the take stored as its decoded keys (a raw ``.dfly``: float64 times and values)."""
    model = dfly.loads(data)
    take = load_decoded(data)
    plain = Take(take.name, [Track(t.bone, **{kind: Channel(np.array(c.times), np.array(c.values), c.interpolation)
                                              for kind, c in t.channels()}) for t in take.tracks],
                 start=take.start, duration=take.duration, loop=take.loop, metadata=dict(take.metadata))
    return dfly.dumps(AnimatedModel(model.skeleton, takes=[plain], name=model.name))


def playback(clips, repeat: int) -> None:
    """Compressed takes as ``core.load`` gives them (never decoded whole) against the same takes decoded:
    load time (against a raw ``.dfly`` of the decoded keys too), memory held, microseconds per pose (one character
    forward frame by frame, one character at random times, a crowd of 1000 at random times, palettes),
    round-robin medians."""
    from dragonfly_addon.core import compile_take
    from dragonfly_addon.core.compressed_sampling import CACHE_BYTES

    print("Loading: a compressed .dfly (structure checked, streams checked on first sampling) against the raw "
          ".dfly of the same keys, and against loading + decoding whole; median ms")
    head = ["clip", "file bytes", "raw bytes", "load ms", "raw load ms", "ratio", "load+decode ms", "bytes read ms"]
    widths = [8, 10, 10, 8, 11, 6, 14, 13]
    print(row(head, widths))
    for name, skeleton, data in clips:
        raw = keys_file(data)
        times = {key: [] for key in ("load", "raw", "decode", "read")}
        for _ in range(max(repeat, 5)):
            times["load"].append(seconds_of(load_lazy, data))
            times["raw"].append(seconds_of(dfly.loads, raw))
            times["decode"].append(seconds_of(load_decoded, data))
            times["read"].append(seconds_of(lambda d: bytes(bytearray(d)), data))
        m = {key: statistics.median(v) for key, v in times.items()}
        print(row([name, len(data), len(raw), f"{m['load'] * 1e3:.2f}", f"{m['raw'] * 1e3:.2f}",
                   f"{m['load'] / m['raw']:.2f}", f"{m['decode'] * 1e3:.2f}", f"{m['read'] * 1e3:.3f}"], widths))
    print()
    print("Memory: what a loaded take holds (tracemalloc, the take alone) against its record's stored bytes and "
          "the decoded take; after playing, the sampler's windows (bounded by CACHE_BYTES "
          f"= {CACHE_BYTES // 1024} KB)")
    head = ["clip", "record B", "file B", "held B", "/record", "/file", "tables B", "+index B", "decoded B",
            "windows B"]
    widths = [8, 9, 8, 8, 7, 6, 9, 9, 10, 10]
    print(row(head, widths))
    for name, skeleton, data in clips:
        lazy_take, lazy_bytes = held_bytes(load_lazy, data)
        _, decoded_bytes = held_bytes(load_decoded, data)
        tables = lazy_take.memory_bytes()
        record = take_record_size(lazy_take, skeleton)
        one_by_one(lazy_take, skeleton, lazy_take.start + np.arange(int(lazy_take.duration * 120)) / 120.0)
        sample_palette(lazy_take, skeleton, np.random.default_rng(1).uniform(lazy_take.start, lazy_take.end, 1000))
        print(row([name, record, len(data), lazy_bytes, f"{lazy_bytes / record:.2f}", f"{lazy_bytes / len(data):.2f}",
                   tables, lazy_take.memory_bytes() - tables, decoded_bytes,
                   compile_take(lazy_take, skeleton).memory_bytes()], widths))
    print()
    print("Playing compressed (as loaded, windows decoded on demand) against decoded (every key in memory), "
          "us per pose, medians:")
    head = ["clip", "fwd", "decoded", "ratio", "seek", "decoded", "ratio", "crowd", "decoded", "ratio",
            "first sample ms"]
    widths = [8, 8, 8, 6, 8, 8, 6, 8, 8, 6, 15]
    print(row(head, widths))
    for name, skeleton, data in clips:
        lazy_take = load_lazy(data)
        first = seconds_of(sample, lazy_take, skeleton, lazy_take.start)  # the streams' check and checkpoints
        decoded_take = load_decoded(data)
        frames = lazy_take.start + np.arange(int(lazy_take.duration * 120)) / 120.0
        seeks = np.random.default_rng(0).uniform(lazy_take.start, lazy_take.end, 200)
        crowd = np.random.default_rng(1).uniform(lazy_take.start, lazy_take.end, 1000)
        timings = {key: [] for key in ("fwd", "fwd decoded", "seek", "seek decoded", "crowd", "crowd decoded")}
        for _ in range(repeat):  # round-robin, like for like
            for suffix, take in (("", lazy_take), (" decoded", decoded_take)):
                timings["fwd" + suffix].append(seconds_of(one_by_one, take, skeleton, frames) / len(frames))
                timings["seek" + suffix].append(seconds_of(one_by_one, take, skeleton, seeks) / len(seeks))
                timings["crowd" + suffix].append(seconds_of(sample_palette, take, skeleton, crowd) / len(crowd))
        m = {key: statistics.median(v) * 1e6 for key, v in timings.items()}
        print(row([name, f"{m['fwd']:.1f}", f"{m['fwd decoded']:.1f}", f"{m['fwd'] / m['fwd decoded']:.2f}",
                   f"{m['seek']:.1f}", f"{m['seek decoded']:.1f}", f"{m['seek'] / m['seek decoded']:.2f}",
                   f"{m['crowd']:.2f}", f"{m['crowd decoded']:.2f}", f"{m['crowd'] / m['crowd decoded']:.2f}",
                   f"{first * 1e3:.2f}"], widths))
    print("(seek: 200 random times over the clip, one at a time, after a first pass; the windows of the segments "
          "visited stay cached while they fit CACHE_BYTES)")


def checkpoint_spacing(clips, repeat: int, spacings=(64, 128, 256)) -> None:
    """Checkpoint spacing against index bytes and the cost of a window that misses the cache: per clip and
    ``CHECKPOINT``, the index's bytes (over the file's), a loaded take's tables + index over the file, and
    microseconds per random seek with the window cache emptied before each one (every seek decodes its window
    from the checkpoint before it), round-robin medians."""
    from dragonfly_addon.core import compile_take
    from dragonfly_addon.core import compressed_sampling as lazy

    print("Checkpoint spacing: index bytes against a seek that misses the window cache (us, median)")
    head = ["clip", "spacing", "index B", "/file", "take+index /file", "miss us"]
    widths = [10, 7, 8, 6, 16, 8]
    print(row(head, widths))
    saved = lazy.CHECKPOINT
    try:
        for name, skeleton, data in clips:
            takes, timings = {}, {spacing: [] for spacing in spacings}
            for spacing in spacings:
                lazy.CHECKPOINT = spacing
                take = load_lazy(data)
                take.checkpoints()  # built with this spacing
                takes[spacing] = take
            seeks = np.random.default_rng(4).uniform(take.start, take.end, 40)

            def misses(take, skeleton=skeleton, seeks=seeks):
                sampler = compile_take(take, skeleton)
                for t in seeks:
                    sampler._windows.clear()
                    sampler._covering.clear()
                    sampler._cached_bytes, sampler._last = 0, None
                    sample(take, skeleton, t)
            for _ in range(repeat):
                for spacing in spacings:
                    timings[spacing].append(seconds_of(misses, takes[spacing]) / len(seeks))
            for spacing in spacings:
                take = takes[spacing]
                index = sum(a.nbytes for a in take.checkpoints().arrays())
                print(row([name, spacing, index, f"{index / len(data):.3f}",
                           f"{take.memory_bytes() / len(data):.2f}",
                           f"{statistics.median(timings[spacing]) * 1e6:.0f}"], widths))
    finally:
        lazy.CHECKPOINT = saved
    print()


def playback_only(args) -> int:
    """``--playback-only``: the playback tables on every clip compressed at ``--effort fast`` (no error table)."""
    tolerance, distance = args.tolerance_cm / CM_PER_UNIT, SHELL_CM / CM_PER_UNIT
    clips = []
    for path in sorted(ASSETS.glob("*.bvh")):
        model = read_bvh(path)
        compressed, _ = compress(at_24_fps(model.takes[0]), model.skeleton, tolerance, distance, effort="fast",
                                 resample=None)
        clips.append((path.stem, model.skeleton, dfly.dumps(AnimatedModel(model.skeleton, takes=[compressed],
                                                                          name=path.stem))))
        if args.full_rate:  # the 120 fps clip as BVH gives it (five times the keys)
            compressed, _ = compress(model.takes[0], model.skeleton, tolerance, distance, effort="fast",
                                     resample=None)
            clips.append((path.stem + "@120", model.skeleton,
                          dfly.dumps(AnimatedModel(model.skeleton, takes=[compressed], name=path.stem))))
    checkpoint_spacing(clips, args.repeat)
    playback(clips, args.repeat)
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--effort", choices=("fast", "best"), default="best")
    parser.add_argument("--repeat", type=int, default=5, help="rounds for the playback timings (median)")
    parser.add_argument("--no-playback", action="store_true", help="skip the playback timings")
    parser.add_argument("--tolerance-cm", type=float, default=0.01, help="hard max error in cm (ACL's target)")
    parser.add_argument("--playback-only", action="store_true", help="only the load / memory / playback tables")
    parser.add_argument("--full-rate", action="store_true", help="with --playback-only: the 120 fps clips too")
    args = parser.parse_args()
    if args.playback_only:
        return playback_only(args)
    clips = sorted(ASSETS.glob("*.bvh"))
    if not clips:
        print(f"no BVH clips in {ASSETS}: nothing to measure")
        return 0
    tolerance, distance = args.tolerance_cm / CM_PER_UNIT, SHELL_CM / CM_PER_UNIT
    print(f"ACL's CMU protocol: 24 fps, raw = {RAW_BYTES_PER_BONE} bytes per bone per sample, shell {SHELL_CM} cm "
          f"({distance:.4f} units), object space, every bone and sample; hard max {args.tolerance_cm} cm "
          f"({tolerance:.7f} units); effort {args.effort}")
    head = ["clip", "bones", "samples", "raw bytes", "take bytes", "ratio", "file bytes", "ratio", "max cm",
            "p99 cm", "seconds"]
    widths = [8, 5, 7, 10, 10, 7, 10, 7, 8, 8, 7]
    print(row(head, widths))
    totals = np.zeros(3)
    loaded, breakdown = [], []
    worst, p99s = 0.0, []
    for path in clips:
        model = read_bvh(path)
        skeleton = model.skeleton
        take = at_24_fps(model.takes[0])
        samples = len(key_times(take))
        raw = RAW_BYTES_PER_BONE * skeleton.bone_count * samples
        started = time.perf_counter()
        compressed, _ = compress(take, skeleton, tolerance, distance, effort=args.effort, resample=None)
        seconds = time.perf_counter() - started
        stored = take_record_size(compressed, skeleton)  # as the file stores it
        data = dfly.dumps(AnimatedModel(skeleton, takes=[compressed], name=path.stem))
        back = dfly.loads(data).takes[0]
        errors = virtual_vertex_error(take, back, skeleton, key_times(take), distance) * CM_PER_UNIT
        worst = max(worst, float(errors.max()))
        p99s.append(errors.reshape(-1))
        totals += (raw, stored, len(data))
        loaded.append((path.stem, skeleton, data))
        breakdown.append(where_the_bytes_go(compressed, skeleton))
        print(row([path.stem, skeleton.bone_count, samples, raw, stored, f"{raw / stored:.2f}", len(data),
                   f"{raw / len(data):.2f}", f"{errors.max():.5f}", f"{np.percentile(errors, 99):.5f}",
                   f"{seconds:.2f}"], widths))
    p99 = float(np.percentile(np.concatenate(p99s), 99))
    print(row(["all", "", "", int(totals[0]), int(totals[1]), f"{totals[0] / totals[1]:.2f}", int(totals[2]),
               f"{totals[0] / totals[2]:.2f}", f"{worst:.5f}", f"{p99:.5f}", ""], widths))
    print()
    print("Where the bytes go:")
    print("\n".join(breakdown))
    print()
    if not args.no_playback:
        playback(loaded, args.repeat)
        print()
    print("ACL's published figures (nfrechette/acl docs; its target 0.01 cm, its max over it):")
    for name, ratio, max_cm, p99_cm in ACL:
        print(f"  {name:18s} {ratio:26s} " + (f"max {max_cm} cm, p99 {p99_cm} cm" if max_cm else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
