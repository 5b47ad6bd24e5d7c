"""Key-frame reduction: drop the keys interpolation reproduces, with the error bounded in model space.

The error is measured at virtual vertices (three points at ``distance`` along each bone's axes, in model space);
each channel gets a provable share of the tolerance and is decimated (Ramer-Douglas-Peucker for LINEAR keys),
folded or dropped within it. The compression encoder reuses this module's error measure and budgets.
The algorithm, its bounds and where they hold: ``docs/reduction.md``.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from ..animation import Channel, Interpolation, Take, Track
from ..errors import DragonflyValidationError
from ..pose import to_root
from ..sampling import compile_take, sample
from ..skeleton import Skeleton
from ..transforms import quat_conjugate, quat_multiply

#: default virtual-vertex distance as a fraction of :meth:`Skeleton.height` (the bounding-box diagonal of the rest
#: bone heads): on a human in T-pose (diagonal about 2.3 m for 1.75 m) 2 % is about 4.5 cm, the order of ACL's
#: default 3 cm shell distance. It sets how much a leaf bone's own rotation counts; inner bones are dominated by
#: the chains below them.
DEFAULT_DISTANCE_FRACTION = 0.02
#: share of a channel's budget reserved for folding near-constant channels to one key (0.1 beat 0.25 by 2-8 %)
FOLD_SHARE = 0.1
#: a channel within this share of the tolerance (as displacement) of the rest pose is "equal to the rest pose"
REST_SHARE = 1e-4
#: budgets are shared in proportion to sensitivity ** BUDGET_EXPONENT along the heaviest chain. 0 (equal shares)
#: is within 3 % of the best exponent tried on the CMU clips (-0.5 .. 0.5); a skeleton-only rule, stable on a rerun
BUDGET_EXPONENT = 0.0
#: LINEAR rotation keys further apart than this angle (radians) keep both ends, so no reduced segment spans them
WIDE_ROTATION = math.pi / 2.0
#: CUBICSPLINE channels are resampled to LINEAR on a grid of ``2**k`` points per original segment, at most this many
#: (the curve is also measured there for the reach bounds); a channel that needs a finer grid stays CUBICSPLINE
CUBIC_MAX_SUBSTEPS = 256
#: a grid of more points than this per original key is not tried (the channel stays CUBICSPLINE): an RDP segment
#: spans about sqrt(0.9 / CUBIC_GRID_SHARE), under ten, grid cells of a smooth curve, so it would keep more keys
CUBIC_GRID_PER_KEY = 16
#: share of the tolerance reserved for the gap between a CUBICSPLINE curve and the piecewise-linear curve through its
#: grid points. Reserved for every take (a skeleton-only figure), so a second pass, which sees the resampled channel
#: as an ordinary LINEAR one, shares the tolerance exactly as the first did
CUBIC_GRID_SHARE = 0.01
#: max over theta in (0, pi/2] and w in [0, 1] of |angle(nlerp(w)) - w theta| / theta**3 is 0.01835 (measured on a
#: fine grid); rounded up
NLERP_ANGLE_CUBE = 0.02
#: times evaluated per batch when measuring model-space error (bounds memory on long takes)
MEASURE_BATCH = 2048


@dataclass
class ReductionReport:
    """What :func:`reduce` did: key and byte counts before and after, and the model-space error it measured."""

    take: str
    tolerance: float
    distance: float
    keys_before: int
    keys_after: int
    bytes_before: int
    bytes_after: int
    max_error: float  #: largest virtual-vertex displacement at the input's key times (take's units)
    p99_error: float  #: 99th percentile of the per-(time, bone) largest virtual-vertex displacement
    channels_before: int = 0
    channels_after: int = 0
    folded: int = 0  #: channels reduced to a single key
    dropped: int = 0  #: channels removed because they equal the rest pose
    resampled: list[str] = field(default_factory=list)  #: "bone/channel" CUBICSPLINE channels resampled to LINEAR
    seconds: float = 0.0

    @property
    def ratio(self) -> float:
        """``bytes_before / bytes_after`` (infinite when nothing is left)."""
        return self.bytes_before / self.bytes_after if self.bytes_after else math.inf

    def as_dict(self) -> dict:
        out = asdict(self)
        out["ratio"] = self.ratio
        return out


def channel_bytes(channel: Channel) -> int:
    """Raw float32 storage of a channel's keys: times plus values (plus both tangents for CUBICSPLINE)."""
    width = channel.values.shape[1]
    per_key = 1 + width * (3 if channel.interpolation == Interpolation.CUBICSPLINE else 1)
    return 4 * per_key * channel.key_count


def take_bytes(take: Take) -> int:
    return sum(channel_bytes(c) for track in take.tracks for _, c in track.channels())


# --- per-kind error measures: norms, so the triangle inequality and convexity arguments above hold ----------

def _deviation(kind: str, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance between values ``a`` and ``b`` (..., C) in the units the sensitivity multiplies."""
    if kind == "rotation":
        # 2 sin(theta / 2) of the relative rotation: the chord a unit offset sweeps; sign-invariant.
        return 2.0 * np.linalg.norm(quat_multiply(quat_conjugate(b), a)[..., :3], axis=-1)
    if kind == "translation":
        return np.linalg.norm(a - b, axis=-1)
    return np.max(np.abs(a - b), axis=-1)


def _interpolate(kind: str, a: np.ndarray, b: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """What the sampler plays between keys ``a`` and ``b``: lerp, or shortest-path slerp (true slerp, normalised)."""
    alpha = alpha[:, None]
    if kind != "rotation":
        return a + (b - a) * alpha
    dot = np.einsum("ki,ki->k", a, b)[:, None]
    b = np.where(dot < 0, -b, b)
    theta = np.arccos(np.minimum(np.abs(dot), 1.0))
    theta = np.where(theta > 0, theta, 1e-150)  # sin(x * tiny) / sin(tiny) == x: lerp for equal keys
    inv_sin = 1.0 / np.sin(theta)
    q = a * (np.sin((1.0 - alpha) * theta) * inv_sin) + b * (np.sin(alpha * theta) * inv_sin)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


# --- the reducer ---------------------------------------------------------------------------------------------

@dataclass
class _Cubic:
    """A CUBICSPLINE channel, measured on its finest grid, that may be resampled to LINEAR."""

    channel: Channel
    curvature: np.ndarray  #: (S,) bound on |h''| (segment units) over each segment; max |component| for scale
    rest_bound: float  #: bound on the deviation of the whole curve from the rest value (Bezier control points)
    fine_peak: int  #: finest-grid point of the largest translation norm / scale component (kept when resampled)
    fine_farthest: int  #: finest-grid point farthest from the rest value
    peak: float = 0.0
    farthest_deviation: float = 0.0
    keep: bool = False  #: stays CUBICSPLINE: no grid close enough, or resampling would not shrink it


@dataclass
class _Entry:
    track: int
    bone: int
    kind: str
    times: np.ndarray
    values: np.ndarray
    mode: Interpolation
    forced: list[int] = field(default_factory=list)
    sensitivity: float = 1.0
    budget: float = 0.0  #: displacement budget (take units)
    active: bool = True
    farthest: int = 0  #: the key farthest from the rest pose
    kept: np.ndarray | None = None
    cubic: _Cubic | None = None  #: a CUBICSPLINE channel: keys are set by :func:`_resample` once budgets are known
    was_cubic: bool = False


def _round_up(x: np.ndarray) -> np.ndarray:
    """Round positive values up to a 2**(1/16) grid, so tiny changes of a reach do not change budgets."""
    x = np.asarray(x, dtype=np.float64)
    safe = np.where(x > 0, x, 1.0)
    return np.where(x > 0, np.exp2(np.ceil(np.log2(safe) * 16.0 - 1e-9) / 16.0), 0.0)


def _check_arguments(take, skeleton, tolerance, distance, caller: str = "reduce") -> tuple[float, float]:
    if not isinstance(take, Take):
        raise DragonflyValidationError(f"{caller}: take must be a Take, got {type(take).__name__}")
    if not isinstance(skeleton, Skeleton):
        raise DragonflyValidationError(f"{caller}: skeleton must be a Skeleton, got {type(skeleton).__name__}")
    try:
        tolerance = float(tolerance)
    except (TypeError, ValueError):
        raise DragonflyValidationError(f"{caller}: tolerance must be a number, got {tolerance!r}") from None
    if not math.isfinite(tolerance) or tolerance < 0:
        raise DragonflyValidationError(f"{caller}: tolerance must be finite and >= 0, got {tolerance}")
    if distance is None:
        distance = DEFAULT_DISTANCE_FRACTION * skeleton.height()
        if not distance > 0:
            distance = 1.0  # a single bone or all bones at one point: no length scale to take a fraction of
    else:
        try:
            distance = float(distance)
        except (TypeError, ValueError):
            raise DragonflyValidationError(f"{caller}: distance must be a number, got {distance!r}") from None
        if not math.isfinite(distance) or distance <= 0:
            raise DragonflyValidationError(f"{caller}: distance must be finite and > 0, got {distance}")
    return tolerance, distance


def _hermite(channel: Channel, segment: np.ndarray, s: np.ndarray) -> np.ndarray:
    """glTF's cubic Hermite value (P, C) at position ``s`` (P,) of ``segment`` (P,), before normalisation."""
    times, values = channel.times, channel.values
    span = (times[segment + 1] - times[segment])[:, None]
    s = s[:, None]
    s2, s3 = s * s, s * s * s
    return ((2 * s3 - 3 * s2 + 1) * values[segment] + (s3 - 2 * s2 + s) * span * channel.out_tangents[segment]
            + (-2 * s3 + 3 * s2) * values[segment + 1] + (s3 - s2) * span * channel.in_tangents[segment + 1])


def _grid_times(channel: Channel, segment: np.ndarray, s: np.ndarray) -> np.ndarray:
    times = channel.times
    out = times[segment] + (times[segment + 1] - times[segment]) * s
    out[s == 1.0] = times[segment[s == 1.0] + 1]  # the keys themselves, bit for bit
    return out


def _unit(kind: str, h: np.ndarray) -> np.ndarray:
    return h / np.linalg.norm(h, axis=-1, keepdims=True) if kind == "rotation" else h


def _measure_cubic(channel: Channel, kind: str, rest_value: np.ndarray) -> _Cubic:
    """Bound the curvature and the rest deviation of a CUBICSPLINE channel; scan its finest grid for peaks."""
    times, values = channel.times, channel.values
    span = np.diff(times)[:, None]
    p0, p1 = values[:-1], values[1:]
    m0, m1 = span * channel.out_tangents[:-1], span * channel.in_tangents[1:]
    second = np.stack([-6 * p0 - 4 * m0 + 6 * p1 - 2 * m1, 6 * p0 + 2 * m0 - 6 * p1 + 4 * m1])  # h'' at s = 0, 1
    if kind == "scale":
        curvature = np.abs(second).max(axis=(0, 2))
    else:
        curvature = np.linalg.norm(second, axis=-1).max(axis=0)
    # Bezier control points: the curve (before normalisation) lies in their convex hull, segment by segment
    control = np.stack([p0, p0 + m0 / 3.0, p1 - m1 / 3.0, p1], axis=1)  # (S, 4, C)
    if kind == "translation":
        rest_bound = float(np.linalg.norm(control - rest_value, axis=-1).max())
    elif kind == "scale":
        rest_bound = float(np.abs(control - rest_value).max())
    else:
        # q = h / |h|: 2 |im(r* h)| / |h| <= 2 max |im(r* c)| / min re(r* c) when re(r* c) keeps one sign
        relative = quat_multiply(quat_conjugate(rest_value), control)
        real = relative[..., 3]
        same_sign = (real > 0).all(axis=1) | (real < 0).all(axis=1)
        low = np.abs(real).min(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            per_segment = 2.0 * np.linalg.norm(relative[..., :3], axis=-1).max(axis=1) / low
        rest_bound = float(np.where(same_sign & (low > 0), per_segment, np.inf).max())
    cubic = _Cubic(channel, curvature, rest_bound, 0, 0, -np.inf, -np.inf)
    # the finest grid, a chunk of segments at a time (bounded memory): one basis for every segment
    u = np.arange(CUBIC_MAX_SUBSTEPS) / CUBIC_MAX_SUBSTEPS
    basis = np.stack([2 * u ** 3 - 3 * u ** 2 + 1, u ** 3 - 2 * u ** 2 + u, -2 * u ** 3 + 3 * u ** 2, u ** 3 - u ** 2],
                     axis=-1)  # (N, 4)
    coefficients = np.stack([p0, m0, p1, m1], axis=1)  # (S, 4, C)
    segments = len(times) - 1
    chunk = max(1, MEASURE_BATCH * 8 // CUBIC_MAX_SUBSTEPS)
    for first in range(0, segments, chunk):
        stop = min(segments, first + chunk)
        points = np.matmul(basis, coefficients[first:stop]).reshape(-1, values.shape[1])
        if stop == segments:
            points = np.concatenate([points, values[-1:]])
        points = _unit(kind, points)
        offset = first * CUBIC_MAX_SUBSTEPS
        if kind != "rotation":
            size = np.linalg.norm(points, axis=-1) if kind == "translation" else np.abs(points).max(axis=-1)
            top = int(np.argmax(size))
            if size[top] > cubic.peak:
                cubic.peak, cubic.fine_peak = float(size[top]), offset + top
        deviation = _deviation(kind, points, rest_value)
        top = int(np.argmax(deviation))
        if deviation[top] > cubic.farthest_deviation:
            cubic.farthest_deviation, cubic.fine_farthest = float(deviation[top]), offset + top
    if kind != "rotation":  # the peak as the resampled key will hold it, so a second pass sees the same figure
        point = _unit(kind, _hermite(channel, *_grid_points(channel, np.array([cubic.fine_peak]))))
        cubic.peak = float(np.linalg.norm(point) if kind == "translation" else np.abs(point).max())
    return cubic


def _cell_errors(kind: str, cubic: _Cubic, fine: np.ndarray) -> np.ndarray:
    """Bound (deviation units) on the gap between the curve and the linear curve through ``fine`` grid points."""
    channel = cubic.channel
    segment, s = _grid_points(channel, fine)
    h = _hermite(channel, segment, s)
    a, b = slice(None, -1), slice(1, None)
    cell = segment[a]
    s_end = np.where(segment[b] == cell, s[b], 1.0)  # a cell ending on the next key ends at s = 1 of its own segment
    width = s_end - s[a]
    gap = width * width * cubic.curvature[cell] / 8.0  # |h - lerp| <= u (1 - u) / 2 max |h''|
    if kind != "rotation":
        return gap
    with np.errstate(divide="ignore", invalid="ignore"):
        norm = np.linalg.norm(h, axis=-1)
        unit = h / norm[:, None]
        cosine = np.einsum("ki,ki->k", unit[a], unit[b])
        low = np.minimum(norm[a], norm[b])
        # |lerp(h)| >= min |h| / sqrt(2) while the ends are less than 90 degrees apart on the 4-sphere
        floor = low / math.sqrt(2.0) - gap
        angle = np.arccos(np.minimum(cosine, 1.0))
        to_nlerp = 2.0 * gap / floor  # |h/|h| - lerp/|lerp|| <= 2 |h - lerp| / |h|
        to_slerp = NLERP_ANGLE_CUBE * angle ** 3 + angle * 0.25 * np.abs(norm[b] - norm[a]) / low
        bound = 2.0 * (to_nlerp + to_slerp)  # chord of the relative rotation <= 2 |q - g|
    return np.where((cosine > 0) & (floor > 0) & np.isfinite(bound), bound, np.inf)


def _grid_points(channel: Channel, fine: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Segment and position of finest-grid points ``fine``."""
    segments = len(channel.times) - 1
    segment = np.minimum(fine // CUBIC_MAX_SUBSTEPS, segments - 1)
    s = np.where(fine >= segments * CUBIC_MAX_SUBSTEPS, 1.0, (fine % CUBIC_MAX_SUBSTEPS) / CUBIC_MAX_SUBSTEPS)
    return segment, s


def _resample(entry: _Entry) -> None:
    """Replace a CUBICSPLINE entry's keys by the coarsest grid whose linear curve is within its grid share.

    The grid's points become the entry's LINEAR keys (with the finest-grid peak and farthest points added); RDP then
    runs on them with the channel's usual limit. No grid fine enough: the channel stays CUBICSPLINE.
    """
    cubic = entry.cubic
    channel = cubic.channel
    segments = len(channel.times) - 1
    allowed = CUBIC_GRID_SHARE * entry.budget / entry.sensitivity
    extra = [cubic.fine_farthest] + ([cubic.fine_peak] if entry.kind != "rotation" else [])
    # points per segment, powers of two: the lerp gap is curvature / (8 n**2), the rotation bound adds to it
    with np.errstate(divide="ignore", invalid="ignore"):
        needed = np.nan_to_num(np.sqrt(cubic.curvature / (8.0 * allowed)), nan=1.0)
    substeps = np.exp2(np.ceil(np.log2(np.clip(needed, 1.0, 2.0 * CUBIC_MAX_SUBSTEPS)))).astype(np.int64)
    while True:
        if substeps.max() > CUBIC_MAX_SUBSTEPS or substeps.sum() > CUBIC_GRID_PER_KEY * len(channel.times):
            cubic.keep = True
            return
        stride = np.repeat(CUBIC_MAX_SUBSTEPS // substeps, substeps)
        first = np.repeat(np.cumsum(substeps) - substeps, substeps)
        fine = (np.repeat(np.arange(segments) * CUBIC_MAX_SUBSTEPS, substeps)
                + (np.arange(len(stride)) - first) * stride)
        fine = np.union1d(np.append(fine, segments * CUBIC_MAX_SUBSTEPS), extra)
        failing = _cell_errors(entry.kind, cubic, fine) > allowed
        if not failing.any():
            break
        substeps[np.unique(_grid_points(channel, fine[:-1][failing])[0])] *= 2
    segment, s = _grid_points(channel, fine)
    times = _grid_times(channel, segment, s)
    if not (np.diff(times) > 0).all():  # keys closer than the grid's rounding: no grid of distinct times
        cubic.keep = True
        return
    entry.times = times
    entry.values = _unit(entry.kind, _hermite(channel, segment, s))
    entry.forced = [int(np.searchsorted(fine, cubic.fine_peak))] if entry.kind != "rotation" else []
    entry.farthest = int(np.searchsorted(fine, cubic.fine_farthest))
    entry.mode = Interpolation.LINEAR


def _entries(take: Take, skeleton: Skeleton) -> tuple[list[_Entry], list[str]]:
    index = {name: i for i, name in enumerate(skeleton.names)}
    rest = {"translation": skeleton.rest_translations, "rotation": skeleton.rest_rotations,
            "scale": skeleton.rest_scales}
    entries, cubic_names = [], []
    for t, track in enumerate(take.tracks):
        bone = index[track.bone]
        for kind, channel in track.channels():
            mode = Interpolation(channel.interpolation)
            times, values, cubic = channel.times, channel.values, None
            if mode == Interpolation.CUBICSPLINE:
                cubic_names.append(f"{track.bone}/{kind}")
                if len(times) == 1:
                    mode, values = Interpolation.LINEAR, _unit(kind, values)  # one key: a constant
                else:
                    cubic = _measure_cubic(channel, kind, rest[kind][bone])
            entries.append(_Entry(t, bone, kind, times, values, mode, cubic=cubic,
                                  was_cubic=channel.interpolation == Interpolation.CUBICSPLINE))
    return entries, cubic_names


def _peak(entry: _Entry, sizes: np.ndarray) -> float:
    if entry.cubic is not None:
        return entry.cubic.peak
    top = int(np.argmax(sizes))
    entry.forced.append(top)
    return float(sizes[top])


def _sensitivities(entries: list[_Entry], skeleton: Skeleton, distance: float) -> None:
    """Set each entry's sensitivity: vertex displacement per unit of its deviation measure (an upper bound)."""
    count = skeleton.bone_count
    parents = skeleton.parents.astype(np.int64)
    lengths = np.linalg.norm(skeleton.rest_translations, axis=-1)
    max_scale = np.max(np.abs(skeleton.rest_scales), axis=-1)
    for entry in entries:
        # the largest offset / scale over the whole animation (a CUBICSPLINE curve: over its finest grid); that key
        # is always kept, so a second pass sees the same figure
        if entry.kind == "translation":
            lengths[entry.bone] = max(lengths[entry.bone], _peak(entry, np.linalg.norm(entry.values, axis=-1)))
        elif entry.kind == "scale":
            max_scale[entry.bone] = max(max_scale[entry.bone], _peak(entry, np.max(np.abs(entry.values), axis=-1)))
    lengths = _round_up(lengths)
    max_scale = _round_up(max_scale)
    world = max_scale.copy()  # bound on the norm of each bone's model-space linear part
    path = np.zeros(count)  # bound on the distance from the nearest root along the chain
    levels = skeleton.levels()
    for level in levels[1:]:
        path[level] = path[parents[level]] + lengths[level] * world[parents[level]]
        world[level] = world[parents[level]] * max_scale[level]
    reach = path + distance * world  # start with each bone's own virtual vertices; then every descendant's
    for level in reversed(levels[1:]):
        np.maximum.at(reach, parents[level], reach[level])
    reach = reach - path
    parent_world = np.where(parents >= 0, world[np.maximum(parents, 0)], 1.0)
    for entry in entries:
        if entry.kind == "translation":
            entry.sensitivity = float(parent_world[entry.bone])
        elif entry.kind == "rotation":
            entry.sensitivity = float(reach[entry.bone])
        else:
            entry.sensitivity = float(reach[entry.bone] / max_scale[entry.bone])


def _budgets(entries: list[_Entry], skeleton: Skeleton, tolerance: float) -> float:
    """Mark inactive (rest-pose) channels and share the tolerance among active ones; returns the rest threshold."""
    rest = {"translation": skeleton.rest_translations, "rotation": skeleton.rest_rotations,
            "scale": skeleton.rest_scales}
    threshold = REST_SHARE * tolerance
    count = skeleton.bone_count
    weight_per_bone = np.zeros(count)
    for entry in entries:
        if entry.cubic is not None:
            # the whole curve, not only its keys, must be near the rest value to drop it; if its finest grid is
            # that near, a resampled LINEAR channel would be dropped by a second pass: keep it CUBICSPLINE
            entry.active = bool(entry.cubic.rest_bound * entry.sensitivity > threshold)
            entry.cubic.keep = not entry.cubic.farthest_deviation * entry.sensitivity > threshold
        else:
            deviation = _deviation(entry.kind, entry.values, rest[entry.kind][entry.bone]) * entry.sensitivity
            top = int(np.argmax(deviation))
            entry.active = bool(deviation[top] > threshold)
            entry.farthest = top
        if entry.active:
            weight_per_bone[entry.bone] += entry.sensitivity ** BUDGET_EXPONENT
    parents = skeleton.parents.astype(np.int64)
    chain_weight = weight_per_bone.copy()
    levels = skeleton.levels()
    for level in levels[1:]:
        chain_weight[level] += chain_weight[parents[level]]
    # the heaviest chain through each bone: a channel's share is its weight over that chain's total weight
    heaviest = chain_weight.copy()
    for level in reversed(levels[1:]):
        np.maximum.at(heaviest, parents[level], heaviest[level])
    # reserve the dropped channels' error (up to three per bone on the longest chain; a skeleton-only figure, so
    # dropping them does not change the budgets of a second pass) and a hair for rounding in the sampler's slerp
    usable = max(0.0, tolerance * (1.0 - 1e-6) - threshold * 3.0 * (int(skeleton.depth.max(initial=0)) + 1))
    usable *= 1.0 - CUBIC_GRID_SHARE
    for entry in entries:
        if entry.active:
            entry.budget = usable * entry.sensitivity ** BUDGET_EXPONENT / heaviest[entry.bone]
        else:
            entry.budget = 0.0
    return threshold


def _rdp(kind: str, entries: list[_Entry]) -> None:
    """Ramer-Douglas-Peucker over all LINEAR channels of one kind at once; sets ``entry.kept``.

    A resampled CUBICSPLINE channel stops splitting once it keeps more keys than its original has (it will stay
    CUBICSPLINE, and RDP only ever adds keys): its ``kept`` is then that partial, too long, list.
    """
    if not entries:
        return
    counts = np.array([len(e.times) for e in entries], dtype=np.int64)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    last = first + counts - 1
    times = np.concatenate([e.times for e in entries])
    values = np.concatenate([e.values for e in entries])
    # limit on the deviation measure at each key: the split threshold (1 - FOLD_SHARE) * budget / sensitivity
    limits = np.array([(1.0 - FOLD_SHARE) * e.budget / e.sensitivity for e in entries])
    limit = np.repeat(limits, counts)
    total = len(times)
    kept = np.zeros(total, dtype=bool)
    kept[first] = True
    kept[last] = True
    for e, offset in zip(entries, first):
        kept[offset + np.asarray(e.forced, dtype=np.int64)] = True
    if kind == "rotation" and total > 1:
        # keys more than WIDE_ROTATION apart keep both ends: near half a turn the shortest path is ill-conditioned
        # (a reduced segment through keys within budget can swing the other way round between them)
        cosine = np.abs(np.einsum("ki,ki->k", values[:-1], values[1:]))
        wide = np.flatnonzero(cosine < math.cos(WIDE_ROTATION / 2.0))
        wide = wide[~np.isin(wide, last)]  # pairs inside one channel
        kept[wide] = True
        kept[wide + 1] = True
    open_keys = np.flatnonzero(~kept)  # keys in segments that may still need a split, ascending
    owner = np.repeat(np.arange(len(entries)), counts)
    cap = np.array([e.cubic.channel.key_count if e.cubic is not None else total for e in entries])
    kept_count = np.bincount(owner[kept], minlength=len(entries))
    while len(open_keys):
        kept_keys = np.flatnonzero(kept)
        slot = np.searchsorted(kept_keys, open_keys)
        prev, nxt = kept_keys[slot - 1], kept_keys[slot]  # the kept keys around each open key (same channel)
        t0 = times[prev]
        alpha = (times[open_keys] - t0) / (times[nxt] - t0)
        approx = _interpolate(kind, values[prev], values[nxt], alpha)
        excess = _deviation(kind, approx, values[open_keys]) - limit[open_keys]
        # open keys of one segment are contiguous: reduce per run, keep each run's worst key (lowest on ties)
        starts = np.flatnonzero(np.concatenate([[True], prev[1:] != prev[:-1]]))
        run = np.cumsum(np.isin(np.arange(len(prev)), starts)) - 1
        worst = np.maximum.reduceat(excess, starts)
        splitting = worst > 0
        if not splitting.any():
            break
        candidates = np.where(excess == worst[run], np.arange(len(prev)), len(prev))
        first_worst = np.minimum.reduceat(candidates, starts)[splitting]
        added = open_keys[first_worst]
        kept[added] = True
        still = splitting[run]
        still[first_worst] = False
        kept_count += np.bincount(owner[added], minlength=len(entries))
        still &= kept_count[owner[open_keys]] <= cap[owner[open_keys]]
        open_keys = open_keys[still]
    for e, offset, n in zip(entries, first, counts):
        e.kept = np.flatnonzero(kept[offset:offset + n])


def _step(entry: _Entry) -> None:
    """STEP channel: keep a key when it differs from the last kept key by more than the limit."""
    limit = (1.0 - FOLD_SHARE) * entry.budget / entry.sensitivity
    forced = sorted(set(entry.forced) | {0})
    bounds = forced[1:] + [len(entry.times)]
    kept = []
    for start, stop in zip(forced, bounds):
        reference = start
        kept.append(start)
        while reference + 1 < stop:
            far = _deviation(entry.kind, entry.values[reference + 1:stop], entry.values[reference]) > limit
            if not far.any():
                break
            reference = reference + 1 + int(np.argmax(far))
            kept.append(reference)
    entry.kept = np.asarray(kept, dtype=np.int64)


def _fold(entry: _Entry, rest_value: np.ndarray, threshold: float) -> None:
    """Fold to one key when the kept keys all lie within FOLD_SHARE of the budget of one of them.

    An active channel whose kept keys all sit at the rest pose also keeps its key farthest from it, so a second
    reduction still sees it as active (and shares the budgets the same way).
    """
    from_rest = _deviation(entry.kind, entry.values[entry.kept], rest_value)
    if from_rest.max() * entry.sensitivity <= threshold and entry.farthest not in entry.kept:
        entry.kept = np.union1d(entry.kept, [entry.farthest])
        from_rest = _deviation(entry.kind, entry.values[entry.kept], rest_value)
    values = entry.values[entry.kept]
    representative = int(np.argmax(from_rest))
    spread = _deviation(entry.kind, values, values[representative]).max() * entry.sensitivity
    if spread <= FOLD_SHARE * entry.budget:
        entry.kept = entry.kept[representative:representative + 1]


def reduce(take: Take, skeleton: Skeleton, tolerance: float, distance: float | None = None
           ) -> tuple[Take, ReductionReport]:
    """Remove the keys of ``take`` that interpolation reproduces within ``tolerance`` in model space.

    ``tolerance`` (take units, >= 0) bounds the displacement of every virtual vertex (three points at ``distance``
    along each bone's axes, in model space) at every key time of the input. ``distance`` defaults to
    ``DEFAULT_DISTANCE_FRACTION * skeleton.height()`` (1.0 for a skeleton without extent). Returns the reduced take
    (same name, start, duration, loop mode, metadata and interpolation modes; a CUBICSPLINE channel becomes LINEAR
    when that takes fewer keys, else stays as it is; never more keys than the input) and a :class:`ReductionReport`. Raises :class:`DragonflyValidationError` naming a bad argument or an unknown bone.
    """
    started = time.perf_counter()
    tolerance, distance = _check_arguments(take, skeleton, tolerance, distance)
    compile_take(take, skeleton)  # resolves bone names, raising on unknown ones
    entries, _ = _entries(take, skeleton)
    _sensitivities(entries, skeleton, distance)
    threshold = _budgets(entries, skeleton, tolerance)
    rest = {"translation": skeleton.rest_translations, "rotation": skeleton.rest_rotations,
            "scale": skeleton.rest_scales}
    active = [e for e in entries if e.active]
    for entry in active:
        if entry.cubic is not None and not entry.cubic.keep:
            _resample(entry)
    reducible = [e for e in active if e.cubic is None or not e.cubic.keep]
    for kind in ("translation", "rotation", "scale"):
        _rdp(kind, [e for e in reducible if e.kind == kind and e.mode == Interpolation.LINEAR])
    for entry in reducible:
        if entry.mode == Interpolation.STEP:
            _step(entry)
        elif entry.mode == Interpolation.NEAREST:
            entry.kept = np.arange(len(entry.times))
        if entry.cubic is not None and len(entry.kept) > entry.cubic.channel.key_count:
            entry.cubic.keep = True  # resampling cannot beat the original: never make a channel bigger
            continue
        _fold(entry, rest[entry.kind][entry.bone], threshold)

    times = key_times(take)
    reduced = _assemble(take, active)
    errors = virtual_vertex_error(take, reduced, skeleton, times, distance)
    resampled_entries = [e for e in active if e.cubic is not None and not e.cubic.keep]
    if errors.max(initial=0.0) > tolerance and resampled_entries:
        # safety net: the CUBICSPLINE grid bounds are the only ones computed from sampled curves (the reach uses
        # the curve's largest value on its finest grid); should they ever fall short, keep those channels exact
        for entry in resampled_entries:
            entry.cubic.keep = True
        reduced = _assemble(take, active)
        errors = virtual_vertex_error(take, reduced, skeleton, times, distance)
    folded = sum(len(e.kept) == 1 and len(e.times) > 1 for e in active if e.cubic is None or not e.cubic.keep)
    report = ReductionReport(
        take=take.name, tolerance=tolerance, distance=distance,
        keys_before=take.key_count, keys_after=reduced.key_count,
        bytes_before=take_bytes(take), bytes_after=take_bytes(reduced),
        max_error=float(errors.max(initial=0.0)),
        p99_error=float(np.percentile(errors, 99)) if errors.size else 0.0,
        channels_before=len(entries), channels_after=len(active), folded=int(folded),
        dropped=len(entries) - len(active),
        resampled=[f"{take.tracks[e.track].bone}/{e.kind}" for e in active if e.was_cubic and
                   (e.cubic is None or not e.cubic.keep)],
        seconds=time.perf_counter() - started)
    return reduced, report


def _assemble(take: Take, active: list[_Entry]) -> Take:
    """The reduced take: each active entry's kept keys (a CUBICSPLINE channel that stays so: its input, verbatim)."""
    tracks = []
    resampled = []
    by_track: dict[int, list[_Entry]] = {}
    for entry in active:
        by_track.setdefault(entry.track, []).append(entry)
    for t, track in enumerate(take.tracks):
        if t not in by_track:
            continue
        channels, exact = {}, {}
        for e in by_track[t]:
            if e.cubic is not None and e.cubic.keep:
                source = e.cubic.channel
                channels[e.kind] = Channel(source.times.copy(), source.values.copy(), Interpolation.CUBICSPLINE,
                                           source.in_tangents.copy(), source.out_tangents.copy())
                continue
            if e.was_cubic:
                resampled.append(f"{track.bone}/{e.kind}")
            exact[e.kind] = e.values[e.kept].copy()
            channels[e.kind] = Channel(e.times[e.kept].copy(), exact[e.kind], e.mode)
        reduced_track = Track(track.bone, **channels)
        for kind, values in exact.items():
            # Channel re-normalised the (already unit) quaternions, which can move the last bit; keep the input's
            # exact numbers so that reducing the result again sees the same values and keeps the same keys.
            getattr(reduced_track, kind).values = values
        tracks.append(reduced_track)
    metadata = copy.deepcopy(take.metadata)
    if resampled:
        metadata["resampled_cubic"] = sorted(set(metadata.get("resampled_cubic", [])) | set(resampled))
    return Take(take.name, tracks, start=take.start, duration=take.duration, loop=take.loop, metadata=metadata)


def key_times(take: Take) -> np.ndarray:
    """The clip's start and every distinct time at which the take plays one of its key times (sorted).

    A key time outside the clip plays through the loop mode (:meth:`Take.local_time`): clamped to the clip's ends,
    or wrapped into it (REPEAT, PING_PONG), where it lands between keys. Key times inside the clip are unchanged.
    """
    times = [np.array([take.start])] + [c.times for track in take.tracks for _, c in track.channels()]
    return np.unique(take.local_time(np.concatenate(times)))


def virtual_vertices(model_matrices: np.ndarray, distance: float) -> np.ndarray:
    """The three virtual vertices (..., J, 3, 3) of each bone: ``distance`` along its x, y, z axes, model space."""
    return model_matrices[..., None, :3, 3] + distance * np.swapaxes(model_matrices[..., :3, :3], -1, -2)


def virtual_vertex_error(reference: Take, candidate: Take, skeleton: Skeleton, times, distance: float
                         ) -> np.ndarray:
    """Largest virtual-vertex displacement (T, J) between two takes at ``times`` (T,), per time and bone."""
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    out = np.empty((len(times), skeleton.bone_count))
    for begin in range(0, len(times), MEASURE_BATCH):
        chunk = times[begin:begin + MEASURE_BATCH]
        a = virtual_vertices(to_root(sample(reference, skeleton, chunk), skeleton), distance)
        b = virtual_vertices(to_root(sample(candidate, skeleton, chunk), skeleton), distance)
        out[begin:begin + len(chunk)] = np.linalg.norm(a - b, axis=-1).max(axis=-1)
    return out


__all__ = ["DEFAULT_DISTANCE_FRACTION", "ReductionReport", "channel_bytes", "key_times", "reduce", "take_bytes",
           "virtual_vertex_error", "virtual_vertices"]
