"""Key-frame reduction: drop the keys interpolation reproduces, with the error bounded in model space.

The error that matters is where it shows: at *virtual vertices*, three points at ``distance`` along the x, y and
z axes of every bone, in model space (ACL's error metric; ozz-animation's optimizer uses the same idea with a
per-joint "hierarchical" length). A shoulder error therefore counts at the fingertip.

Algorithm (per channel like ozz's optimizer, with budgets that provably keep the summed model-space error within
the tolerance, instead of checking each channel against the whole tolerance):

1. **Sensitivity.** From the skeleton and the take's keys, bound how far any virtual vertex can move when one
   channel is off by a unit: a rotation error of angle theta at bone ``j`` moves a vertex ``v`` of ``j``'s subtree
   by ``2 sin(theta/2) |v - p_j|`` and ``|v - p_j| <= reach[j]`` (the longest offset chain below ``j`` plus
   ``distance``, times the largest scales met on the way); a translation error moves the subtree by
   ``|dt| * world_scale[parent]``; a scale error by ``max|ds| * reach[j] / max_scale[j]``.
2. **Budget.** Replacing the original channels by reduced ones one bone at a time (a telescoping sum), the error
   at a vertex is at most the sum of the per-channel displacements along its chain. Each *active* channel gets
   ``tolerance / n``, where ``n`` is the largest number of active channels on any chain through its bone (see
   ``BUDGET_EXPONENT``), so every vertex's sum stays within ``tolerance``. A channel is active unless it is
   within ``REST_SHARE * tolerance`` (as displacement) of the rest pose; inactive channels are dropped and that
   tiny error is reserved out of the tolerance.
3. **Decimation.** LINEAR channels: Ramer-Douglas-Peucker with the sampler's interpolation (lerp; shortest-path
   slerp for rotations), vectorised over every open segment of every channel of a kind at once: each pass keeps
   the worst key of every segment whose worst key exceeds ``(1 - FOLD_SHARE)`` of the channel's budget.
   Segments within budget are settled and never evaluated again, so a pass costs O(open keys) and the whole
   run O(N log N) for balanced splits, O(N * kept) at worst (N keys, passes = depth of the RDP recursion).
   STEP channels: keep a key when it differs from the last kept key by more than that limit (one numpy scan
   per kept key: O(K * kept) per channel). NEAREST channels are only folded or dropped.
4. **Folding.** A channel whose kept keys all lie within ``FOLD_SHARE`` of its budget of one of them becomes
   that one key (a constant); an inactive channel (equal to the rest pose) disappears; a track with no channel
   left disappears. CUBICSPLINE channels are first resampled to LINEAR at their keys plus
   ``CUBIC_SUBSTEPS - 1`` points per segment (listed in the report and ``metadata["resampled_cubic"]``).

Where the bound holds: at every key of every channel, hence at every key time of the take when channels share
their key times (BVH, baked animation). Between a channel's keys the lerp bound still holds (the difference of
two piecewise-linear curves peaks at a breakpoint) and the slerp bound holds to first order; a resampled
CUBICSPLINE channel is bounded at its resampled points only. The report measures the error at every distinct
key time of the input, with the same virtual vertices.

Reducing a reduced take changes nothing. RDP run on any subset of the input that contains its output picks the
same keys; the budgets depend only on the skeleton and on quantities the reduction preserves (the key with each
channel's largest translation or scale is always kept, reaches are rounded up to a 2**(1/16) grid, an active
channel whose kept keys all sit at the rest pose also keeps its key farthest from it), folding looks at kept keys
only, and the output's quaternions are the input's numbers bit for bit. (The error of a second pass is measured
against the first pass's output: the tolerance is not spent twice because nothing moves.)

Bytes are raw float32 key storage: ``4 * K * (1 + width)`` per channel (``1 + 3 * width`` for CUBICSPLINE).
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from .animation import Channel, Interpolation, Take, Track
from .errors import DragonflyValidationError
from .pose import to_root
from .sampling import compile_take, sample
from .skeleton import Skeleton
from .transforms import quat_conjugate, quat_multiply, quat_normalize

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
#: CUBICSPLINE channels are resampled with this many LINEAR segments per original segment
CUBIC_SUBSTEPS = 4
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


def _round_up(x: np.ndarray) -> np.ndarray:
    """Round positive values up to a 2**(1/16) grid, so tiny changes of a reach do not change budgets."""
    x = np.asarray(x, dtype=np.float64)
    safe = np.where(x > 0, x, 1.0)
    return np.where(x > 0, np.exp2(np.ceil(np.log2(safe) * 16.0 - 1e-9) / 16.0), 0.0)


def _check_arguments(take, skeleton, tolerance, distance) -> tuple[float, float]:
    if not isinstance(take, Take):
        raise DragonflyValidationError(f"reduce: take must be a Take, got {type(take).__name__}")
    if not isinstance(skeleton, Skeleton):
        raise DragonflyValidationError(f"reduce: skeleton must be a Skeleton, got {type(skeleton).__name__}")
    try:
        tolerance = float(tolerance)
    except (TypeError, ValueError):
        raise DragonflyValidationError(f"reduce: tolerance must be a number, got {tolerance!r}") from None
    if not math.isfinite(tolerance) or tolerance < 0:
        raise DragonflyValidationError(f"reduce: tolerance must be finite and >= 0, got {tolerance}")
    if distance is None:
        distance = DEFAULT_DISTANCE_FRACTION * skeleton.height()
        if not distance > 0:
            distance = 1.0  # a single bone or all bones at one point: no length scale to take a fraction of
    else:
        try:
            distance = float(distance)
        except (TypeError, ValueError):
            raise DragonflyValidationError(f"reduce: distance must be a number, got {distance!r}") from None
        if not math.isfinite(distance) or distance <= 0:
            raise DragonflyValidationError(f"reduce: distance must be finite and > 0, got {distance}")
    return tolerance, distance


def _resample_cubic(channel: Channel, kind: str) -> tuple[np.ndarray, np.ndarray]:
    """LINEAR keys reproducing a CUBICSPLINE channel at its keys and ``CUBIC_SUBSTEPS - 1`` points between."""
    times = channel.times
    if len(times) < 2:
        return times.copy(), channel.values.copy()
    steps = np.arange(CUBIC_SUBSTEPS) / CUBIC_SUBSTEPS
    dense = (times[:-1, None] + np.diff(times)[:, None] * steps).reshape(-1)
    dense = np.append(dense, times[-1])
    probe = Take("resample", [Track("bone", **{kind: channel})])
    values = getattr(sample(probe, Skeleton(["bone"], [-1]), dense), {
        "translation": "translations", "rotation": "rotations", "scale": "scales"}[kind])[:, 0]
    if kind == "rotation":
        values = quat_normalize(values)
    return dense, values


def _entries(take: Take, skeleton: Skeleton) -> tuple[list[_Entry], list[str]]:
    index = {name: i for i, name in enumerate(skeleton.names)}
    entries, resampled = [], []
    for t, track in enumerate(take.tracks):
        for kind, channel in track.channels():
            if channel.interpolation == Interpolation.CUBICSPLINE:
                times, values = _resample_cubic(channel, kind)
                mode = Interpolation.LINEAR
                resampled.append(f"{track.bone}/{kind}")
            else:
                times, values, mode = channel.times, channel.values, Interpolation(channel.interpolation)
            entries.append(_Entry(t, index[track.bone], kind, times, values, mode))
    return entries, resampled


def _sensitivities(entries: list[_Entry], skeleton: Skeleton, distance: float) -> None:
    """Set each entry's sensitivity: vertex displacement per unit of its deviation measure (an upper bound)."""
    count = skeleton.bone_count
    parents = skeleton.parents.astype(np.int64)
    lengths = np.linalg.norm(skeleton.rest_translations, axis=-1)
    max_scale = np.max(np.abs(skeleton.rest_scales), axis=-1)
    for entry in entries:
        if entry.kind == "translation":
            norms = np.linalg.norm(entry.values, axis=-1)
            top = int(np.argmax(norms))
            entry.forced.append(top)
            lengths[entry.bone] = max(lengths[entry.bone], float(norms[top]))
        elif entry.kind == "scale":
            norms = np.max(np.abs(entry.values), axis=-1)
            top = int(np.argmax(norms))
            entry.forced.append(top)
            max_scale[entry.bone] = max(max_scale[entry.bone], float(norms[top]))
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
    for entry in entries:
        if entry.active:
            entry.budget = usable * entry.sensitivity ** BUDGET_EXPONENT / heaviest[entry.bone]
        else:
            entry.budget = 0.0
    return threshold


def _rdp(kind: str, entries: list[_Entry]) -> None:
    """Ramer-Douglas-Peucker over all LINEAR channels of one kind at once; sets ``entry.kept``."""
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
    open_keys = np.flatnonzero(~kept)  # keys in segments that may still need a split, ascending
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
        kept[open_keys[first_worst]] = True
        still = splitting[run]
        still[first_worst] = False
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
    (same name, start, duration, loop mode, metadata and interpolation modes; CUBICSPLINE becomes LINEAR) and a
    :class:`ReductionReport`. Raises :class:`DragonflyValidationError` naming a bad argument or an unknown bone.
    """
    started = time.perf_counter()
    tolerance, distance = _check_arguments(take, skeleton, tolerance, distance)
    compile_take(take, skeleton)  # resolves bone names, raising on unknown ones
    entries, resampled = _entries(take, skeleton)
    _sensitivities(entries, skeleton, distance)
    threshold = _budgets(entries, skeleton, tolerance)
    rest = {"translation": skeleton.rest_translations, "rotation": skeleton.rest_rotations,
            "scale": skeleton.rest_scales}
    active = [e for e in entries if e.active]
    for kind in ("translation", "rotation", "scale"):
        _rdp(kind, [e for e in active if e.kind == kind and e.mode == Interpolation.LINEAR])
    for entry in active:
        if entry.mode == Interpolation.STEP:
            _step(entry)
        elif entry.mode == Interpolation.NEAREST:
            entry.kept = np.arange(len(entry.times))
        _fold(entry, rest[entry.kind][entry.bone], threshold)

    tracks = []
    folded = 0
    by_track: dict[int, list[_Entry]] = {}
    for entry in active:
        folded += len(entry.kept) == 1 and len(entry.times) > 1
        by_track.setdefault(entry.track, []).append(entry)
    for t, track in enumerate(take.tracks):
        if t not in by_track:
            continue
        kept = {e.kind: (e.times[e.kept].copy(), e.values[e.kept].copy(), e.mode) for e in by_track[t]}
        reduced_track = Track(track.bone, **{kind: Channel(*keys) for kind, keys in kept.items()})
        for kind, (_, values, _) in kept.items():
            # Channel re-normalised the (already unit) quaternions, which can move the last bit; keep the input's
            # exact numbers so that reducing the result again sees the same values and keeps the same keys.
            getattr(reduced_track, kind).values = values
        tracks.append(reduced_track)
    metadata = copy.deepcopy(take.metadata)
    if resampled:
        metadata["resampled_cubic"] = sorted(set(metadata.get("resampled_cubic", [])) | set(resampled))
    reduced = Take(take.name, tracks, start=take.start, duration=take.duration, loop=take.loop, metadata=metadata)

    times = key_times(take)
    errors = virtual_vertex_error(take, reduced, skeleton, times, distance)
    report = ReductionReport(
        take=take.name, tolerance=tolerance, distance=distance,
        keys_before=take.key_count, keys_after=reduced.key_count,
        bytes_before=take_bytes(take), bytes_after=take_bytes(reduced),
        max_error=float(errors.max(initial=0.0)),
        p99_error=float(np.percentile(errors, 99)) if errors.size else 0.0,
        channels_before=len(entries), channels_after=len(active), folded=int(folded),
        dropped=len(entries) - len(active), resampled=resampled, seconds=time.perf_counter() - started)
    return reduced, report


def key_times(take: Take) -> np.ndarray:
    """Every distinct key time of ``take`` inside its clip (sorted), or the start time if it has none."""
    times = [c.times for track in take.tracks for _, c in track.channels()]
    if not times:
        return np.array([take.start])
    merged = np.unique(np.concatenate(times))
    inside = merged[(merged >= take.start) & (merged <= take.end)]
    return inside if len(inside) else np.array([take.start])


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
