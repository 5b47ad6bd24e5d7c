"""Compression stage: the resampling plan for CUBICSPLINE channels and LINEAR channels on irregular key times."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...animation import Channel, Interpolation, Take, Track
from ...compressed import UNIFORM, UNIFORM_RATE
from ...sampling import sample
from ...skeleton import Skeleton
from ..reduction import key_times, virtual_vertex_error
from .times import time_base

#: share of the tolerance the resampling of irregular or CUBICSPLINE channels may take (the codec gets the rest;
#: 0.5 halved the grid of a Blender-baked BVH clip against 0.25, 14.3:1 against 7.7:1, same elsewhere)
RESAMPLE_SHARE = 0.5
#: a resampling grid may hold at most this many keys per distinct key time of the resampled channels (or
#: ``RESAMPLE_MIN_KEYS``), so a sparse take of hand-set keys is not blown up
RESAMPLE_KEYS_PER_TIME = 8
RESAMPLE_MIN_KEYS = 64
#: no resampling grid, even at a rate asked for, has more keys than this
RESAMPLE_MAX_GRID = 10_000_000


@dataclass
class ResamplePlan:
    take: Take  #: the take with its irregular or CUBICSPLINE channels resampled
    times: np.ndarray  #: where the error is measured: the original's key times, the grid and its midpoints
    rate: float
    names: list[str]  #: "bone/kind" of the resampled channels


def resample_plan(take: Take, skeleton: Skeleton, tolerance: float, distance: float, rate: float | None
                   ) -> ResamplePlan | None:
    """The take with its CUBICSPLINE channels and LINEAR channels on irregular times resampled as LINEAR keys on
    one uniform grid: the lowest rate tried whose resampling error alone, measured at the original's key times and
    at the grid's points and midpoints, is within ``RESAMPLE_SHARE`` of the tolerance; None when none is, or when
    every channel is uniform already. STEP and NEAREST channels keep their keys."""
    picked = []
    for t, track in enumerate(take.tracks):
        for kind, channel in track.channels():
            if channel.key_count < 2:
                continue
            if channel.interpolation == Interpolation.CUBICSPLINE or (
                    channel.interpolation == Interpolation.LINEAR
                    and time_base(channel.times).kind not in (UNIFORM, UNIFORM_RATE)):
                picked.append((t, kind))
    if not picked:
        return None
    channels = [getattr(take.tracks[t], kind) for t, kind in picked]
    first = min(float(c.times[0]) for c in channels)
    last = max(float(c.times[-1]) for c in channels)
    distinct = np.unique(np.concatenate([c.times for c in channels]))
    if last <= first:
        return None
    if rate is not None:
        rates = [rate]
    else:
        natural = 1.0 / float(np.median(np.diff(distinct)))
        fps = take.metadata.get("fps") if isinstance(take.metadata, dict) else None
        rates = [natural * 2.0 ** m for m in (-2, -1, 0, 1, 2)]
        if isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0:
            rates += [float(fps) * 2.0 ** m for m in range(5)]
        rates = sorted(set(rates))
    limit = max(RESAMPLE_MIN_KEYS, RESAMPLE_KEYS_PER_TIME * len(distinct))
    index = {name: i for i, name in enumerate(skeleton.names)}
    originals = key_times(take)
    for r in rates:
        count = math.ceil((last - first) * r - 1e-9) + 1
        if count > limit and rate is None or count > RESAMPLE_MAX_GRID:
            break
        step = 1.0 / r
        grid = first + step * np.arange(count, dtype=np.float64)
        clock = Take(take.name, take.tracks, start=first, duration=float(grid[-1] - first))  # no loop mapping
        pose = sample(clock, skeleton, grid)
        tracks = []
        for t, track in enumerate(take.tracks):
            replaced = {kind: Channel(grid, getattr(pose, kind + "s")[:, index[track.bone]].copy())
                        for (tt, kind) in picked if tt == t}
            kept = {kind: c for kind, c in track.channels() if kind not in replaced}
            tracks.append(Track(track.bone, **kept, **replaced) if replaced else track)
        resampled = Take(take.name, tracks, start=take.start, duration=take.duration, loop=take.loop,
                         metadata=take.metadata)
        middle = grid[:-1] + 0.5 * step
        times = np.unique(np.concatenate([originals, take.local_time(np.concatenate([grid, middle]))]))
        error = virtual_vertex_error(take, resampled, skeleton, times, distance).max(initial=0.0)
        if error <= RESAMPLE_SHARE * tolerance:
            names = [f"{take.tracks[t].bone}/{kind}" for t, kind in picked]
            return ResamplePlan(resampled, times, r, names)
    return None
