"""Compression stage: the most compact time base that reproduces a channel's key times bit for bit."""

from __future__ import annotations

import math

import numpy as np

from ...compressed import EXPLICIT, GRID, GRID_RATE, UNIFORM, UNIFORM_RATE, TimeBase


def time_base(times: np.ndarray) -> TimeBase:
    """The most compact time base that reproduces ``times`` bit for bit.

    Tried in turn: a uniform grid ``start + step * i`` (how a BVH reader makes frame times), frames over a rate
    ``(first frame + i) / fps`` (how Blender's frames become seconds), then the same two with an index per key
    (a grid with gaps, say after key-frame reduction), then explicit times.
    """
    count = len(times)
    if count < 2:
        return TimeBase(EXPLICIT, count, times=np.array(times, dtype=np.float64))
    first, spacing = float(times[0]), float(np.min(np.diff(times)))
    if not spacing > 0:
        return TimeBase(EXPLICIT, count, times=np.array(times, dtype=np.float64))
    steps = [float(times[1] - times[0]), float((times[-1] - times[0]) / (count - 1)), spacing]
    rates = []
    for rate in (1.0 / spacing, 1.0 / float(times[1] - times[0])):
        rates += [rate, *(round(rate, digits) for digits in (0, 1, 2, 3))]
    limit = float(np.iinfo(np.uint32).max)
    for indexed in (False, True):
        for step in dict.fromkeys(steps):
            n = np.rint((times - first) / step) if indexed else np.arange(count, dtype=np.float64)
            if step > 0 and n[-1] <= limit and np.array_equal(first + step * n, times):
                if not indexed:
                    return TimeBase(UNIFORM, count, first, step)
                return TimeBase(GRID, count, first, step, indices=n.astype(np.uint32))
        for rate in dict.fromkeys(r for r in rates if math.isfinite(r) and r > 0):
            origin = float(np.rint(first * rate))
            for start in dict.fromkeys((origin, first * rate)):
                n = np.rint(times * rate - start) if indexed else np.arange(count, dtype=np.float64)
                if n[-1] <= limit and np.array_equal((start + n) / rate, times):
                    if not indexed:
                        return TimeBase(UNIFORM_RATE, count, start, rate)
                    return TimeBase(GRID_RATE, count, start, rate, indices=n.astype(np.uint32))
    return TimeBase(EXPLICIT, count, times=np.array(times, dtype=np.float64))
