"""Key-frame reduction on the shared CMU mocap clips (BVH, 120 fps, 31 joints), against their raw float32 keys.

For each clip in ``../shared/assets/bvh/``: keys and bytes (raw float32 times + values) before and after
``reduce`` at the issue's tolerance, 0.0003 of the skeleton's height; the ratio; the largest and 99th percentile
virtual-vertex error measured at every frame in the clip's units and relative to the height; the time taken; and a
second pass on the reduced take (it must change nothing). Then a tolerance sweep; the ceiling of key removal when
judged by measured error alone (the largest tolerance whose measured error still meets the target); and the
*noise floor*: the error of dropping just every second key of the root rotation, measured the same way, which
says how much of the data any key subset must keep at this tolerance.

Target (issue 3): at least 10:1 fewer bytes than raw float32 keys with the max virtual-vertex error under
0.0003 of the skeleton's height. Baseline: the raw keys, as read from the file in this run.

Run: ``python benchmarks/bench_reduction.py [--tolerance 0.0003] [--sweep 0.0001,0.0003,...]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dragonfly_addon.core import Channel, Take, Track, reduce
from dragonfly_addon.core.reduction import DEFAULT_DISTANCE_FRACTION, key_times, virtual_vertex_error
from dragonfly_addon.io.formats.bvh import read_bvh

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


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tolerance", type=float, default=TARGET_ERROR, help="tolerance as a fraction of height")
    parser.add_argument("--sweep", default="0.0001,0.0003,0.001,0.003,0.01,0.03",
                        help="comma-separated tolerances (fractions of height) for the sweep; empty to skip")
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
    verdicts = []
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
        verdicts.append((path.stem, report.ratio >= TARGET_RATIO, report.max_error <= TARGET_ERROR * height))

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
    for name, ratio_ok, error_ok in verdicts:
        print(f"target {name}: ratio >= {TARGET_RATIO:g}: {'met' if ratio_ok else 'NOT met'}; "
              f"max error <= {TARGET_ERROR} x height: {'met' if error_ok else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
