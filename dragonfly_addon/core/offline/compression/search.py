"""Compression stage: the step search (one common factor, then channel by channel) and the final encoding."""

from __future__ import annotations

import math

import numpy as np

from ...animation import Interpolation, Take
from ...compressed import (
    EXPLICIT,
    LATTICE,
    ChannelCode,
    EncodedTake,
    EncodedTrack,
    TimeBase,
    block_layout,
    build_track,
)
from ...pose import to_root
from ...sampling import sample
from ...skeleton import Skeleton
from ...transforms import compose
from ..reduction import _budgets, _entries, _Entry, _sensitivities, key_times
from .lattice import Lattice, quantise, verbatim
from .rice import rice_encode
from .times import time_base


class Encoder:
    """State of one :func:`compress` run: the take's active channels and the measured error of candidates."""

    def __init__(self, take: Take, skeleton: Skeleton, tolerance: float, distance: float,
                 original: Take | None = None, times: np.ndarray | None = None):
        """Channels come from ``take``; the error is measured against ``original`` (default ``take``) at
        ``times`` (default: the original's key times)."""
        self.take, self.skeleton, self.tolerance, self.distance = take, skeleton, tolerance, distance
        original = take if original is None else original
        entries, _ = _entries(take, skeleton)
        _sensitivities(entries, skeleton, distance)
        _budgets(entries, skeleton, tolerance)
        self.entries = entries
        self.active = [e for e in entries if e.active]
        self.sources = [getattr(take.tracks[e.track], e.kind) for e in self.active]
        self.times = key_times(original) if times is None else times
        self.reference = to_root(sample(original, skeleton, self.times), skeleton)[..., :3, :]  # (T, J, 3, 4)
        self.bases: list[TimeBase] = []
        self._base_index: dict[bytes, int] = {}
        self.base_of = [self._intern(s.times) for s in self.sources]
        self.unit = [self._unit_step(e) for e in self.active]
        self.evaluations = 0
        self._cache: dict[tuple[int, float], Lattice | None] = {}
        order = np.concatenate(skeleton.levels()) if skeleton.bone_count else np.zeros(0, np.int64)
        depth_first = {int(b): k for k, b in enumerate(order)}
        self.subtrees = {}
        for b in range(skeleton.bone_count):  # each bone with its descendants, parents before children
            members = [b]
            for d in order:
                if int(skeleton.parents[d]) in members and int(d) not in members:
                    members.append(int(d))
            self.subtrees[b] = np.array(sorted(members, key=depth_first.get), dtype=np.int64)

    def _intern(self, times: np.ndarray) -> int:
        key = np.ascontiguousarray(times, dtype=np.float64).tobytes()
        if key not in self._base_index:
            self._base_index[key] = len(self.bases)
            self.bases.append(time_base(np.asarray(times, dtype=np.float64)))
        return self._base_index[key]

    def _unit_step(self, entry: _Entry) -> float:
        """A lattice step whose half-step error stays, to first order, within the channel's provable budget."""
        limit = entry.budget / entry.sensitivity if entry.sensitivity > 0 else 0.0
        if entry.kind == "translation":
            return 2.0 * limit / math.sqrt(3.0)
        if entry.kind == "scale":
            return 2.0 * limit
        return limit / (2.0 * math.sqrt(3.0))  # rotation: x, y, z and the rebuilt w (w >= 0.3), doubled to angle

    def candidate(self, i: int, scale: float) -> Lattice:
        entry, source = self.active[i], self.sources[i]
        if source.interpolation == Interpolation.CUBICSPLINE or self.unit[i] <= 0 or scale <= 0:
            return verbatim(entry, source, self.base_of[i])
        key = (i, scale)
        if key not in self._cache:
            self._cache[key] = quantise(entry, self.base_of[i], self.unit[i] * scale)
            if self._cache[key] is not None:
                self._cache[key].scale = scale
        found = self._cache[key]
        return verbatim(entry, source, self.base_of[i]) if found is None else found

    def _track_args(self, i: int, lattice: Lattice) -> tuple:
        code, source = lattice.code, self.sources[i]
        times = source.times[:1] if code.time_base < 0 else source.times
        values = lattice.values if code.codec == LATTICE else code.values
        return times, values, code.interpolation, code.in_tangents, code.out_tangents

    def take_of(self, chosen: list[Lattice]) -> Take:
        tracks: dict[int, dict[str, tuple]] = {}
        for i, lattice in enumerate(chosen):
            tracks.setdefault(self.active[i].track, {})[self.active[i].kind] = self._track_args(i, lattice)
        built = [build_track(self.take.tracks[t].bone, channels) for t, channels in sorted(tracks.items())]
        return Take(self.take.name, built, start=self.take.start, duration=self.take.duration, loop=self.take.loop)

    # Measuring. The state of the current choice is kept: its local pose and model matrices at every key time,
    # and each bone's largest virtual-vertex error. Changing one channel only moves its bone's subtree,
    # so a trial re-evaluates that channel and the subtree's model matrices, not the whole take.

    def _bone_errors(self, model: np.ndarray, bones) -> np.ndarray:
        """Each bone's largest virtual-vertex displacement (B,) over all key times; ``model`` is (T, B, 4, 4).

        Vertex ``a`` of a bone is ``head + distance * axis_a`` (the model matrix's column ``a``), so its
        displacement is ``d_head + distance * d_axis_a``: computed from the matrices' difference directly.
        """
        delta = model[..., :3, :] - self.reference[:, bones]
        head = delta[..., 3]
        worst = np.zeros(delta.shape[1])
        for axis in range(3):
            moved = delta[..., axis] * self.distance + head  # (T, B, 3)
            worst = np.maximum(worst, np.einsum("tbi,tbi->tb", moved, moved).max(axis=0, initial=0.0))
        return np.sqrt(worst)

    def measure(self, chosen: list[Lattice]) -> tuple[float, dict]:
        """The largest error of a whole choice, and the state that :meth:`adopt` makes current."""
        self.evaluations += 1
        pose = sample(self.take_of(chosen), self.skeleton, self.times)
        model = to_root(pose, self.skeleton)
        errors = self._bone_errors(model, slice(None))
        state = {"pose": pose.copy(), "model": model, "errors": errors, "chosen": list(chosen)}
        return float(errors.max(initial=0.0)), state

    def adopt(self, state: dict) -> None:
        self.state = state

    def measure_one(self, i: int, lattice: Lattice) -> tuple[float, dict]:
        """The largest error when channel ``i`` of the current choice becomes ``lattice``."""
        self.evaluations += 1
        entry, state = self.active[i], self.state
        bone = entry.bone
        one = Take(self.take.name, [build_track(self.take.tracks[entry.track].bone,
                                                 {entry.kind: self._track_args(i, lattice)})],
                   start=self.take.start, duration=self.take.duration, loop=self.take.loop)
        component = getattr(sample(one, self.skeleton, self.times), entry.kind + "s")[:, bone]
        pose = state["pose"]
        parts = {kind: getattr(pose, kind + "s")[:, bone] for kind in ("translation", "rotation", "scale")}
        parts[entry.kind] = component
        local = compose(parts["translation"], parts["rotation"], parts["scale"])
        subtree = self.subtrees[bone]
        model = np.empty((len(self.times), len(subtree), 4, 4))
        where = {b: k for k, b in enumerate(subtree)}
        parents = self.skeleton.parents
        for k, b in enumerate(subtree):
            own = local if b == bone else compose(pose.translations[:, b], pose.rotations[:, b], pose.scales[:, b])
            p = int(parents[b])
            if p < 0:
                model[:, k] = own
            else:
                model[:, k] = np.matmul(model[:, where[p]] if p in where else state["model"][:, p], own)
        sub_errors = self._bone_errors(model, subtree)
        errors = state["errors"].copy()
        errors[subtree] = sub_errors
        change = {"i": i, "lattice": lattice, "kind": entry.kind, "bone": bone, "component": component,
                  "subtree": subtree, "model": model, "errors": errors}
        return float(errors.max(initial=0.0)), change

    def adopt_one(self, change: dict) -> None:
        state, bone = self.state, change["bone"]
        getattr(state["pose"], change["kind"] + "s")[:, bone] = change["component"]
        state["model"][:, change["subtree"]] = change["model"]
        state["errors"] = change["errors"]
        state["chosen"][change["i"]] = change["lattice"]

    def search(self, effort: str) -> list[Lattice]:
        """Steps for every active channel: a common factor, then (``best``) channel by channel (docs/compression.md)."""
        n = len(self.active)
        exact = [verbatim(e, s, self.base_of[i]) for i, (e, s) in enumerate(zip(self.active, self.sources))]
        if n == 0 or self.tolerance <= 0:
            return exact
        # the search keeps a hair of the tolerance for rounding between its incremental products and the final,
        # independent measurement (which decides)
        limit = self.tolerance * (1.0 - 1e-9)

        def common(scale: float):
            return self.measure([self.candidate(i, scale) for i in range(n)])

        scale = 1.0
        error, state = common(scale)
        shrinks = 0
        while error > limit:
            shrinks += 1
            if shrinks > 24:
                return exact
            scale /= 2.0
            error, state = common(scale)
        if shrinks == 0:  # grow: double while it fits, then refine by 2**(1/2) and 2**(1/4)
            for factor in (2.0, 2 ** 0.5, 2 ** 0.25):
                for _ in range(40 if factor == 2.0 else 1):
                    trial_error, trial = common(scale * factor)
                    if trial_error > limit:
                        break
                    scale, state = scale * factor, trial
        self.adopt(state)
        if effort == "best":
            scales = [scale] * n
            for factor in (2.0, 2 ** 0.5, 2 ** 0.25):
                for i in sorted(range(n), key=lambda k: -self.state["chosen"][k].bits):
                    trial = self.candidate(i, scales[i] * factor)
                    if trial.bits >= self.state["chosen"][i].bits:
                        continue
                    error, change = self.measure_one(i, trial)
                    if error <= limit:
                        self.adopt_one(change)
                        scales[i] *= factor
        return list(self.state["chosen"])

    def encode(self, chosen: list[Lattice]) -> EncodedTake:
        tracks: dict[int, list[ChannelCode]] = {}
        residuals, widths = [], []
        used: dict[int, int] = {}
        bases: list[TimeBase] = []

        singles: dict[float, int] = {}

        def base_index(original: int, single: float | None) -> int:
            if single is not None:  # a folded constant: one key at the channel's first time, shared
                if single not in singles:
                    singles[single] = len(bases)
                    bases.append(TimeBase(EXPLICIT, 1, times=np.array([single], dtype=np.float64)))
                return singles[single]
            if original not in used:
                used[original] = len(bases)
                bases.append(self.bases[original])
            return used[original]

        for i, lattice in enumerate(chosen):
            entry, source = self.active[i], self.sources[i]
            code = lattice.code
            single = float(source.times[0]) if code.time_base < 0 else None
            stored = ChannelCode(**{**code.__dict__, "time_base": base_index(self.base_of[i], single)})
            tracks.setdefault(entry.track, []).append(stored)
            residuals.extend(lattice.residuals)
            widths.extend(lattice.widths)
        block_widths = np.concatenate(widths).astype(np.uint8) if widths else np.zeros(0, np.uint8)
        values = np.concatenate(residuals) if residuals else np.zeros(0, np.uint64)
        counts = np.array([len(r) for r in residuals], dtype=np.int64)
        _, sizes = block_layout(counts)
        stream, unary = rice_encode(values, block_widths, sizes)
        order = {"translation": 0, "rotation": 1, "scale": 2}
        encoded_tracks = [EncodedTrack(self.take.tracks[t].bone, sorted(codes, key=lambda c: order[c.kind]))
                          for t, codes in sorted(tracks.items())]
        return EncodedTake(encoded_tracks, bases, block_widths, stream, unary, self.tolerance, self.distance)
