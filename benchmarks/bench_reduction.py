"""Key-frame reduction and compression on the shared CMU mocap clips (BVH, 120 fps, 31 joints), against raw keys.

For each clip in ``../shared/assets/bvh/``: keys and bytes (raw float32 times + values) before and after
``reduce`` at the issue's tolerance, 0.0003 of the skeleton's height; the ratio; the largest and 99th percentile
virtual-vertex error measured at every frame in the clip's units and relative to the height; the time taken; and a
second pass on the reduced take (it must change nothing). Then a tolerance sweep; the ceiling of key removal when
judged by measured error alone (the largest tolerance whose measured error still meets the target); and the
*noise floor*: the error of dropping just every second key of the root rotation, measured the same way, which
says how much of the data any key subset must keep at this tolerance.

Then the codec, ``core.compress`` at the same tolerance with effort ``"fast"`` and ``"best"``, beside ``reduce``'s
row (key removal only): bytes before (the same raw float32 baseline as reduce's report) and after (the take's
record in the ``.dfly`` file), ratio, max and p99 error relative to the height (re-measured here on the take read
back from the file, at every key time), bits per lattice value, error evaluations spent choosing steps, seconds,
and whether ``dfly.loads(dfly.dumps(model))`` gives back the compressed take bit for bit (keys and encoding). Last,
whole files: the ``.dfly`` bytes with the compressed (or reduced) take against the same model with the raw take
(which ``.dfly`` stores as float64, version 1), and the time ``core.load`` takes to read (decode) each file.

Target (issue 3): at least 10:1 fewer bytes than raw float32 keys with the max virtual-vertex error under
0.0003 of the skeleton's height, judged on the codec's result. Baseline: the raw keys, as read in this run.

Run: ``python benchmarks/bench_reduction.py [--tolerance 0.0003] [--sweep 0.0001,0.0003,...] [--repeat 5]``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dragonfly_addon.core import AnimatedModel, Channel, Take, Track, compress, dfly, encoding, load, reduce, save
from dragonfly_addon.core.formats.bvh import read_bvh
from dragonfly_addon.core.offline.reduction import DEFAULT_DISTANCE_FRACTION, key_times, virtual_vertex_error

ASSETS = Path(__file__).resolve().parents[1] / ".." / "shared" / "assets" / "bvh"
TARGET_RATIO = 10.0
TARGET_ERROR = 0.0003


def row(cells, widths):
    return "  ".join(str(c).rjust(w) for c, w in zip(cells, widths))


def noise_floor(take: Take, skeleton, distance: float) -> tuple[float, float]:
    """Median and max error (take units) at the dropped frames when only every second root-rotation key goes."""
    root = take.tracks[0]
    rotation = root.rotation
    thinned = Channel(rotation.times[::2], rotation.values[::2], rotation.interpolation)
    if thinned.times[-1] != rotation.times[-1]:
        thinned = Channel(np.append(thinned.times, rotation.times[-1]), np.vstack([thinned.values,
                                                                                   rotation.values[-1:]]))
    tracks = [Track(root.bone, translation=root.translation, rotation=thinned, scale=root.scale), *take.tracks[1:]]
    candidate = Take(take.name, tracks, start=take.start, duration=take.duration, loop=take.loop)
    dropped = rotation.times[1::2]
    errors = virtual_vertex_error(take, candidate, skeleton, dropped, distance).max(axis=1)
    return float(np.median(errors)), float(errors.max())


def same_bits(a: Take, b: Take) -> bool:
    """Whether two takes hold the very same tracks, key times, values and tangents, bit for bit."""
    if [t.bone for t in a.tracks] != [t.bone for t in b.tracks]:
        return False
    for ta, tb in zip(a.tracks, b.tracks):
        ca, cb = ta.channels(), tb.channels()
        if [(n, c.interpolation) for n, c in ca] != [(n, c.interpolation) for n, c in cb]:
            return False
        for (_, x), (_, y) in zip(ca, cb):
            for u, v in ((x.times, y.times), (x.values, y.values), (x.in_tangents, y.in_tangents),
                         (x.out_tangents, y.out_tangents)):
                if (u is None) != (v is None) or (u is not None and (u.dtype != v.dtype or u.tobytes() != v.tobytes())):
                    return False
    return True


def load_seconds(path: Path, repeat: int) -> float:
    """Median wall time of ``core.load(path)`` (checksums verified, every take decoded) over ``repeat`` runs."""
    timings = []
    for _ in range(repeat):
        started = time.perf_counter()
        load(path)
        timings.append(time.perf_counter() - started)
    return statistics.median(timings)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tolerance", type=float, default=TARGET_ERROR, help="tolerance as a fraction of height")
    parser.add_argument("--sweep", default="0.0001,0.0003,0.001,0.003,0.01,0.03",
                        help="comma-separated tolerances (fractions of height) for the sweep; empty to skip")
    parser.add_argument("--repeat", type=int, default=5, help="loads per file for the decode timing (median)")
    args = parser.parse_args()
    clips = sorted(ASSETS.glob("*.bvh"))
    if not clips:
        print(f"no BVH clips in {ASSETS}: nothing to measure")
        return 0

    print(f"Key-frame reduction, tolerance {args.tolerance} x skeleton height, virtual vertices at "
          f"{DEFAULT_DISTANCE_FRACTION} x height (3 per bone), errors measured at every frame")
    head = ["clip", "frames", "height", "keys before", "keys after", "bytes before", "bytes after", "ratio",
            "max err", "max/h", "p99/h", "seconds", "2nd pass"]
    widths = [8, 6, 7, 11, 10, 12, 11, 6, 8, 9, 9, 7, 9]
    print(row(head, widths))
    loaded = []
    reduced_takes = {}
    for path in clips:
        model = read_bvh(path)
        skeleton, take = model.skeleton, model.takes[0]
        height = skeleton.height()
        loaded.append((path.stem, skeleton, take, height))
        started = time.perf_counter()
        reduced, report = reduce(take, skeleton, args.tolerance * height)
        seconds = time.perf_counter() - started
        _, second = reduce(reduced, skeleton, args.tolerance * height)
        unchanged = second.keys_after == report.keys_after and second.max_error == 0.0
        print(row([path.stem, len(key_times(take)), f"{height:.2f}", report.keys_before, report.keys_after,
                   report.bytes_before, report.bytes_after, f"{report.ratio:.2f}", f"{report.max_error:.5f}",
                   f"{report.max_error / height:.6f}", f"{report.p99_error / height:.6f}", f"{seconds:.2f}",
                   "same" if unchanged else "CHANGED"], widths))
        reduced_takes[path.stem] = (reduced, report, seconds)

    if args.sweep:
        print()
        print("Tolerance sweep (ratio | max error / height)")
        levels = [float(x) for x in args.sweep.split(",")]
        print(row(["clip"] + [f"{t:g}" for t in levels], [8] + [18] * len(levels)))
        for name, skeleton, take, height in loaded:
            cells = []
            for level in levels:
                _, report = reduce(take, skeleton, level * height)
                cells.append(f"{report.ratio:6.2f} | {report.max_error / height:.6f}")
            print(row([name] + cells, [8] + [18] * len(levels)))

    print()
    print(f"Ceiling of key removal judged by measured error alone: the largest tolerance whose *measured* max error "
          f"stays under {args.tolerance} x height")
    print("(bisection over the tolerance; this gives up the provable bound, and a rerun would reduce further)")
    for name, skeleton, take, height in loaded:
        low, high = 1.0, 64.0
        best = reduce(take, skeleton, args.tolerance * height)[1]
        for _ in range(8):
            middle = (low * high) ** 0.5
            _, report = reduce(take, skeleton, middle * args.tolerance * height)
            if report.max_error <= args.tolerance * height:
                low, best = middle, report
            else:
                high = middle
        print(f"  {name}: tolerance {low * args.tolerance:.6f} x height -> ratio {best.ratio:.2f}, "
              f"measured max {best.max_error / height:.6f} x height")

    print()
    print("Noise floor: drop only every second root-rotation key (nothing else), error at the dropped frames")
    for name, skeleton, take, height in loaded:
        median, worst = noise_floor(take, skeleton, DEFAULT_DISTANCE_FRACTION * height)
        print(f"  {name}: median {median / height:.6f} x height, max {worst / height:.6f} x height "
              f"(tolerance {args.tolerance} x height)")

    print()
    print(f"Codec: core.compress at {args.tolerance} x height (every key kept, lattice-quantised, bit-packed residuals)"
          f" beside reduce (key removal only);")
    print("bytes before: raw float32 keys (reduce's baseline); after: the take's record in the .dfly file (reduce: "
          "its float32 keys); errors re-measured")
    print("on the take read back from the file at every key time; round trip: dfly.loads(dfly.dumps(model)) gives "
          "the same take bit for bit")
    head = ["clip", "method", "bytes before", "bytes after", "ratio", "max/h", "p99/h", "bits/value", "evals",
            "seconds", "round trip"]
    widths = [8, 24, 12, 11, 6, 9, 9, 10, 5, 7, 10]
    print(row(head, widths))
    results, files, acl = [], [], []
    with tempfile.TemporaryDirectory() as folder:
        for name, skeleton, take, height in loaded:
            tolerance = args.tolerance * height
            distance = DEFAULT_DISTANCE_FRACTION * height
            times = key_times(take)
            raw_path = Path(folder) / f"{name}_raw.dfly"
            save(AnimatedModel(skeleton, None, [], [take], name=name), raw_path)
            reduced, report, seconds = reduced_takes[name]
            methods = [("reduce (key removal only)", reduced, report, seconds, None)]
            for effort in ("fast", "best"):
                started = time.perf_counter()
                compressed, report = compress(take, skeleton, tolerance, effort=effort)
                methods.append((f"compress, effort {effort}", compressed, report, time.perf_counter() - started,
                                effort))
            for label, result, report, seconds, effort in methods:
                model = AnimatedModel(skeleton, None, [], [result], name=name)
                data = dfly.dumps(model)
                back = dfly.loads(data).takes[0]
                if effort is None:
                    after, bits, evaluations, trip = report.bytes_after, "-", "-", "-"
                else:
                    after, bits, evaluations = report.bytes_after, f"{report.bits_per_value:.2f}", report.evaluations
                    exact = (same_bits(back, result) and encoding(back) is not None
                             and dfly.take_record_size(back, skeleton) == report.bytes_after)
                    trip = "exact" if exact else "DIFFERS"
                errors = virtual_vertex_error(take, back, skeleton, times, distance)  # (T, J), as the reports
                worst, p99 = float(errors.max()), float(np.percentile(errors, 99))
                ratio = report.bytes_before / after
                print(row([name, label, report.bytes_before, after, f"{ratio:.2f}", f"{worst / height:.6f}",
                           f"{p99 / height:.6f}", bits, evaluations, f"{seconds:.2f}", trip], widths))
                path = Path(folder) / f"{name}_{'reduce' if effort is None else effort}.dfly"
                path.write_bytes(data)
                files.append((name, label, len(data), raw_path.stat().st_size, load_seconds(path, args.repeat),
                              load_seconds(raw_path, args.repeat)))
                results.append((name, label, effort, ratio, worst <= TARGET_ERROR * height, trip))
                if effort is not None:
                    acl.append((name, label, skeleton.bone_count * len(times) * 40, after, worst / height))

    print()
    print("Whole .dfly files (skeleton + this one take, no geometry) against the same model with the raw take "
          "(float64 keys, version 1);")
    print(f"load: median of {args.repeat} core.load calls (checksums verified, compressed takes decoded)")
    head = ["clip", "method", "file bytes", "raw file", "smaller", "load ms", "raw load ms", "load x raw"]
    widths = [8, 24, 10, 10, 7, 8, 11, 10]
    print(row(head, widths))
    for name, label, size, raw_size, seconds, raw_seconds in files:
        print(row([name, label, size, raw_size, f"{raw_size / size:.2f}", f"{1000 * seconds:.2f}",
                   f"{1000 * raw_seconds:.2f}", f"{seconds / raw_seconds:.2f}"], widths))

    print()
    print("Against ACL's way of counting raw size (every bone's rotation, translation and scale as 10 float32 at "
          "every frame, no key times), for comparison with its published ratios (21.8:1 on CMU at 0.05 cm max error, "
          "3 cm virtual vertices; here the error limit is 0.0003 x height, about 0.07 cm on a 1.75 m figure, with "
          f"vertices at {DEFAULT_DISTANCE_FRACTION} x height, about 5 cm)")
    for name, label, raw_size, after, relative in acl:
        print(f"  {name} {label}: {raw_size} -> {after} bytes, {raw_size / after:.1f}:1 at max error "
              f"{relative:.6f} x height")

    print()
    print(f"Target: bytes ratio >= {TARGET_RATIO:g} against raw float32 keys with max error <= {TARGET_ERROR} x "
          "height, judged on the codec (compress); reduce's row for reference")
    for name, label, effort, ratio, error_ok, trip in results:
        met = ratio >= TARGET_RATIO and error_ok and trip in ("exact", "-")
        if effort is None:
            judged, verdict = "reference (not judged)", "key removal alone " + ("reaches it" if met else "falls short")
        else:
            judged, verdict = "target", "MET" if met else "NOT met"
        print(f"{judged} {name} {label}: ratio {ratio:.2f} >= {TARGET_RATIO:g}: "
              f"{'yes' if ratio >= TARGET_RATIO else 'no'}; max error <= {TARGET_ERROR} x height: "
              f"{'yes' if error_ok else 'no'}"
              + (f"; round trip {trip}" if effort is not None else "") + f" -> {verdict}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
