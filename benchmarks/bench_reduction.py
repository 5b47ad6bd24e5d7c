"""Key-frame reduction on the shared CMU mocap clips (BVH, 120 fps, 31 joints), against their raw float32 keys.

For each clip in ``../shared/assets/bvh/``: keys and bytes (raw float32 times + values) before and after
``reduce`` at the issue's tolerance, 0.0003 of the skeleton's height; the ratio; the largest and 99th percentile
virtual-vertex error measured at every frame in the clip's units and relative to the height; the time taken; and a
second pass on the reduced take (it must change nothing). Then a tolerance sweep; the ceiling of key removal when
judged by measured error alone (the largest tolerance whose measured error still meets the target); and the
*noise floor*: the error of dropping just every second key of the root rotation, measured the same way, which
says how much of the data any key subset must keep at this tolerance. Last, an experiment outside ``reduce``: keep
every frame and quantise each channel to the fewest bits its budget allows (ACL's route, much simplified); its
bytes are those of the layout described in ``quantize_segments``, its error is measured on the dequantised take.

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

from dragonfly_addon.core import Channel, Take, Track, reduce, reduction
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


SEGMENT = 16  #: frames per segment in the quantisation experiment (ACL's default)


def quantize_segments(values: np.ndarray, step: float) -> tuple[np.ndarray, int]:
    """Dequantised ``values`` (K, C) and the bits an ACL-like layout needs to store them within ``step``.

    Layout: the channel's range (float32 minimum and extent per component); per segment of ``SEGMENT`` frames its
    own range as two 8-bit fractions of the channel range (rounded outwards) and a 5-bit depth; then every value
    at that depth, uniform over the segment range (error at most half a quantum, at most ``step / 2``).
    """
    count, width = values.shape
    segments = -(-count // SEGMENT)
    padded = np.concatenate([values, np.repeat(values[-1:], segments * SEGMENT - count, axis=0)])
    blocks = padded.reshape(segments, SEGMENT, width)
    low, extent = values.min(axis=0), np.ptp(values, axis=0)
    extent = np.where(extent > 0, extent, 1.0)
    seg_low = low + np.floor((blocks.min(axis=1) - low) / extent * 255) / 255 * extent  # (S, C)
    seg_high = low + np.ceil((blocks.max(axis=1) - low) / extent * 255) / 255 * extent
    seg_extent = seg_high - seg_low
    widest = seg_extent.max(axis=1)  # (S,)
    bits = np.where(widest <= step, 0, np.ceil(np.log2(np.maximum(widest / step, 1.0) + 1))).astype(int)
    bits = np.minimum(bits, 23)
    levels = (2.0 ** bits - 1)[:, None, None]
    safe = np.where(seg_extent > 0, seg_extent, 1.0)[:, None, :]
    quantized = np.where(levels > 0, seg_low[:, None, :] + np.round((blocks - seg_low[:, None, :]) / safe
                                                                      * np.maximum(levels, 1)) / np.maximum(levels, 1)
                         * safe, seg_low[:, None, :] + seg_extent[:, None, :] / 2)
    total = 64 * width + segments * (16 * width + 5) + int((bits * np.minimum(SEGMENT, count - np.arange(
        segments) * SEGMENT)).sum()) * width
    return quantized.reshape(-1, width)[:count], total


def quantization_experiment(take: Take, skeleton, tolerance: float, distance: float) -> tuple[float, int, float]:
    """Not part of ``reduce``: keep every frame, store each channel at the fewest bits its budget allows.

    ACL's route, much simplified: per channel and 16-frame segment, uniform quantisation over the segment's range
    (see :func:`quantize_segments`); rotations store x, y, z with w >= 0 rebuilt when w stays above 0.3, else all
    four components. The step of each channel is ``kappa`` times its budget from ``reduce`` (the same per-channel
    shares); ``kappa`` grows by 2**(1/4) while the *measured* virtual-vertex error stays within ``tolerance``.
    Bytes count that layout (no key times: the frames are uniform). Returns ``(kappa, bytes, max_error)``.
    """
    entries, _ = reduction._entries(take, skeleton)  # the reducer's own per-channel budgets and sensitivities
    reduction._sensitivities(entries, skeleton, distance)
    reduction._budgets(entries, skeleton, tolerance)
    times = key_times(take)

    def build(kappa: float) -> tuple[Take, int]:
        tracks: dict[int, dict[str, Channel]] = {}
        bits = 0
        for entry in (e for e in entries if e.active):
            limit = kappa * entry.budget / entry.sensitivity
            values = entry.values
            if entry.kind == "rotation":
                values = np.where(values[:, 3:4] < 0, -values, values)
                if values[:, 3].min() > 0.3:
                    xyz, used = quantize_segments(values[:, :3], limit / (2.0 * np.sqrt(3.0)))
                    values = np.concatenate([xyz, np.sqrt(np.maximum(0.0, 1.0 - np.sum(xyz ** 2, axis=1,
                                                                                      keepdims=True)))], axis=1)
                else:
                    values, used = quantize_segments(values, limit / 2.0)
            else:
                values, used = quantize_segments(values, 2.0 * limit / np.sqrt(3.0))
            bits += used
            tracks.setdefault(entry.track, {})[entry.kind] = Channel(entry.times, values)
        built = Take(take.name, [Track(take.tracks[t].bone, **c) for t, c in sorted(tracks.items())],
                     start=take.start, duration=take.duration)
        return built, -(-bits // 8)

    best = (0.0, 0, 0.0)
    kappa = 1.0
    while kappa < 1024:
        candidate, total = build(kappa)
        error = float(virtual_vertex_error(take, candidate, skeleton, times, distance).max())
        if error > tolerance:
            break
        best = (kappa, total, error)
        kappa *= 2 ** 0.25
    return best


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
    print("Experiment (not part of reduce, no codec exists): every frame kept, each channel quantised per 16-frame "
          "segment to the fewest bits its budget allows;")
    print("budgets scaled while the measured error stays within the tolerance; bytes of that layout")
    for name, skeleton, take, height in loaded:
        kappa, total, error = quantization_experiment(take, skeleton, args.tolerance * height,
                                                      DEFAULT_DISTANCE_FRACTION * height)
        raw = sum(4 * c.key_count * (1 + c.values.shape[1]) for t in take.tracks for _, c in t.channels())
        print(f"  {name}: {total} bytes, ratio {raw / total:.2f}, measured max {error / height:.6f} x height "
              f"(budgets x {kappa:.2f})")

    print()
    for name, ratio_ok, error_ok in verdicts:
        print(f"target {name}: ratio >= {TARGET_RATIO:g}: {'met' if ratio_ok else 'NOT met'}; "
              f"max error <= {TARGET_ERROR} x height: {'met' if error_ok else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
