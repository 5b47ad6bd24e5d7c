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

from dragonfly_addon.core import Channel, Take, Track, reduce, reduction, sample, to_root
from dragonfly_addon.core.reduction import DEFAULT_DISTANCE_FRACTION, key_times, virtual_vertex_error, virtual_vertices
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


def quantization_experiment(take: Take, skeleton, tolerance: float, distance: float, greedy: bool = True
                            ) -> tuple[float, int, float, int]:
    """Not part of ``reduce``: keep every frame, store each channel at the fewest bits its budget allows.

    ACL's route, much simplified: per channel and 16-frame segment, uniform quantisation over the segment's range
    (see :func:`quantize_segments`); rotations store x, y, z with w >= 0 rebuilt when w stays above 0.3, else all
    four components. The step of each channel is ``scale`` times its budget from ``reduce`` (the same per-channel
    shares). First one ``scale`` for all channels grows by 2**(1/4) while the *measured* virtual-vertex error stays
    within ``tolerance``; then (``greedy``) each channel, largest first, doubles its own step as long as the
    measured error allows (two sweeps). Bytes count that layout (no key times: the frames are uniform).
    Returns ``(common scale, bytes, max_error, channels coarsened by the greedy sweeps)``.
    """
    entries, _ = reduction._entries(take, skeleton)  # the reducer's own per-channel budgets and sensitivities
    reduction._sensitivities(entries, skeleton, distance)
    reduction._budgets(entries, skeleton, tolerance)
    active = [e for e in entries if e.active]
    times = key_times(take)
    reference = virtual_vertices(to_root(sample(take, skeleton, times), skeleton), distance)

    def encode(entry, scale: float) -> tuple[np.ndarray, int]:
        limit = scale * entry.budget / entry.sensitivity
        values = entry.values
        if entry.kind != "rotation":
            return quantize_segments(values, 2.0 * limit / np.sqrt(3.0))
        values = np.where(values[:, 3:4] < 0, -values, values)
        if values[:, 3].min() <= 0.3:
            return quantize_segments(values, limit / 2.0)
        xyz, used = quantize_segments(values[:, :3], limit / (2.0 * np.sqrt(3.0)))
        w = np.sqrt(np.maximum(0.0, 1.0 - np.sum(xyz ** 2, axis=1, keepdims=True)))
        return np.concatenate([xyz, w], axis=1), used

    def error(encoded) -> float:
        tracks: dict[int, dict[str, Channel]] = {}
        for entry, (values, _) in zip(active, encoded):
            tracks.setdefault(entry.track, {})[entry.kind] = Channel(entry.times, values)
        built = Take(take.name, [Track(take.tracks[t].bone, **c) for t, c in sorted(tracks.items())],
                     start=take.start, duration=take.duration)
        moved = virtual_vertices(to_root(sample(built, skeleton, times), skeleton), distance)
        return float(np.linalg.norm(moved - reference, axis=-1).max())

    common, best, best_error = 0.0, None, 0.0
    scale = 1.0
    while scale < 1024:
        encoded = [encode(e, scale) for e in active]
        measured = error(encoded)
        if measured > tolerance:
            break
        common, best, best_error = scale, encoded, measured
        scale *= 2 ** 0.25
    if best is None:
        return 0.0, 0, 0.0, 0
    scales = [common] * len(active)
    coarsened = 0
    for _ in range(2 if greedy else 0):
        for i in np.argsort([-used for _, used in best]):
            trial = encode(active[i], scales[i] * 2.0)
            if trial[1] >= best[i][1]:
                continue
            candidate = list(best)
            candidate[i] = trial
            measured = error(candidate)
            if measured <= tolerance:
                best, best_error = candidate, measured
                scales[i] *= 2.0
                coarsened += 1
    return common, -(-sum(used for _, used in best) // 8), best_error, coarsened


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
    print("budgets scaled while the measured error stays within the tolerance (then per channel); bytes of that "
          "layout")
    for name, skeleton, take, height in loaded:
        raw = sum(4 * c.key_count * (1 + c.values.shape[1]) for t in take.tracks for _, c in t.channels())
        for greedy in (False, True):
            started = time.perf_counter()
            scale, total, error, coarsened = quantization_experiment(take, skeleton, args.tolerance * height,
                                                                     DEFAULT_DISTANCE_FRACTION * height, greedy)
            how = f"then {coarsened} channel steps doubled" if greedy else "one scale for all channels"
            print(f"  {name}: {total} bytes, ratio {raw / total:.2f}, measured max {error / height:.6f} x height "
                  f"(budgets x {scale:.2f}, {how}; {time.perf_counter() - started:.1f} s)")

    print()
    for name, ratio_ok, error_ok in verdicts:
        print(f"target {name}: ratio >= {TARGET_RATIO:g}: {'met' if ratio_ok else 'NOT met'}; "
              f"max error <= {TARGET_ERROR} x height: {'met' if error_ok else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
