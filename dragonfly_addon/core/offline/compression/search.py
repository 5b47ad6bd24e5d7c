"""Compression stage: the step search (one common factor per allocation, then channel by channel, then component by
component), each rotation's aligned frame (a basis along its motion and a step per component from its bone's
lever), the joint rounding of every key to the lower or upper lattice point (parents first, so a bone makes up for
its ancestors' error) that each of the search's measurements uses, and the final encoding."""

from __future__ import annotations

import math

import numpy as np

from ...animation import Interpolation, Take
from ...compressed import (
    BLOCK,
    EXPLICIT,
    LATTICE,
    MAX_LEVEL,
    ChannelCode,
    EncodedTake,
    EncodedTrack,
    TimeBase,
    basis_matrix,
    block_layout,
    build_track,
    dequantize,
    record_rotation,
)
from ...pose import to_root
from ...sampling import sample
from ...skeleton import Skeleton
from ...transforms import compose, matrix3_to_quat, quat_conjugate, quat_multiply, quat_normalize
from ..reduction import _budgets, _entries, _Entry, _sensitivities, key_times
from .lattice import Lattice, on_lattice, quantise, relative_rotation, verbatim
from .rice import rice_encode
from .times import time_base

#: the search starts from each of these allocations, ``effort="fast"`` from the first only (1: steps as the provable
#: budgets give them; lower: flatter, since joint rounding lets a child make up for its ancestors' error) and keeps
#: the smallest
FLATTEN = (0.7, 1.0)
#: refinements of the common factor, after doubling
COMMON_FACTORS = (2 ** 0.5, 2 ** 0.25, 2 ** 0.125, 2 ** 0.0625)
#: the factors by which ``effort="best"`` tries each channel's step coarser, one pass over the channels each
CHANNEL_FACTORS = (2.0, 2 ** 0.5, 2 ** 0.25)
#: RELATIVE rotations may get a lattice frame aligned with their motion (a basis) and a step per component of x, y,
#: z from their bone's lever along each axis, where that saves bits (docs/compression.md, "Frames")
ALIGNED_FRAMES = True
#: the factors by which ``effort="best"`` then tries each component of an aligned channel's step coarser on its own
COMPONENT_FACTORS = (2 ** 0.5, 2 ** 0.25)
#: which components of an aligned frame that pass tries: the two that move least (the frame's axes are in order of
#: motion; the hinge's own axis, 2, never took a coarser step on the CMU clips)
COARSENED_COMPONENTS = (0, 1)
#: the smallest ``w`` of a relative rotation the frame's first-order lever model divides by
FRAME_MIN_W = 0.3
#: after joint rounding, the key times whose largest error is above this share of the largest are repaired
REPAIR_SHARE = 0.8
#: moves (one lattice step of one component of one key) per repaired time, at most
REPAIR_MOVES = 2
#: passes of the rate pass over the channels once the steps are chosen (0: none)
RATE_PASSES = 1


def _rice_costs(q: np.ndarray, order: int, ks: np.ndarray) -> np.ndarray:
    """Bits of each residual of one component's indices ``q`` at prediction ``order``, Rice parameters ``ks``."""
    r = np.diff(q, n=order) if order else q
    v = (np.where(r >= 0, 2 * r, -2 * r - 1) if order else r).astype(np.int64)
    return ks + 1 + (v >> ks)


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
        self.channels_of: dict[int, list[int]] = {b: [] for b in range(skeleton.bone_count)}
        for i, e in enumerate(self.active):
            self.channels_of[e.bone].append(i)
        #: channels whose keys are the measured times (joint rounding sees every key's error there)
        self.keyed_at_times = [s.interpolation != Interpolation.CUBICSPLINE and np.array_equal(s.times, self.times)
                               for s in self.sources]
        self.evaluations = 0
        self._relatives: dict[int, np.ndarray] = {}
        self._cache: dict[tuple, Lattice | None] = {}
        order = np.concatenate(skeleton.levels()) if skeleton.bone_count else np.zeros(0, np.int64)
        depth_first = {int(b): k for k, b in enumerate(order)}
        self.subtrees = {}
        for b in range(skeleton.bone_count):  # each bone with its descendants, parents before children
            members = [b]
            for d in order:
                if int(skeleton.parents[d]) in members and int(d) not in members:
                    members.append(int(d))
            self.subtrees[b] = np.array(sorted(members, key=depth_first.get), dtype=np.int64)
        #: per channel: None, or (basis, ratios): the unit quaternion the lattice's x, y, z are measured along and
        #: each component's step over the channel's unit step
        self.frames: list[list[tuple[np.ndarray, np.ndarray]]] = [
            self._frames(i) if ALIGNED_FRAMES else [] for i in range(len(self.active))]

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

    def _frames(self, i: int) -> list[tuple[np.ndarray, np.ndarray]]:
        """Channel ``i``'s aligned lattice frames (a RELATIVE rotation's; none for others): each a basis (a unit
        quaternion as the record stores it) and each component's step over the channel's unit step.

        The basis is the principal axes of the keys' motion (the eigenvectors of ``sum dx dx^T`` over the key to
        key changes of the lattice's x, y, z, the vector part of ``d = conj(reference) * v``): a hinge (knee,
        elbow, toe) then moves along one component, the other two nearly constant and cheap to code. (The
        eigenbasis of the bone's lever, ``sum N^T (|p|^2 I - p p^T) N`` with ``N`` and ``p`` as below, gave no
        fewer bits on the CMU clips, alone or as a second choice: docs/compression.md, "Frames".)

        The steps follow the bone's lever along each axis. A small change ``e`` of x, y, z (``w`` rebuilt) turns
        the bone, in its own frame, by ``2 N e`` with ``N = w I + x x^T / w - [x]_x`` (``x, w`` of ``d``), and so
        moves a point ``p`` of its subtree (its joints and shell vertices at each measured time, in the bone's
        frame) by ``|2 N e x p|``; along a lattice axis ``u`` the lever is ``max |N u x p|`` over times and points.
        To first order a lattice of steps ``h_c`` moves the shell at most ``sum h_c lever_c`` (half a step per
        component, doubled to an angle): each component gets an equal share of what the unit step ``h`` gives in
        the reference's own axes (``h sum lever_axis``), so the provable budget of :meth:`_unit_step` holds
        whichever frame is chosen, and its step is that share over its own lever.
        """
        entry = self.active[i]
        if entry.kind != "rotation" or self.unit[i] <= 0 or self.sources[i].interpolation == Interpolation.CUBICSPLINE:
            return []
        found = relative_rotation(entry.values)
        if found is None:
            return []
        reference, keys = found
        pose, _, _ = self._original_pose()
        b = entry.bone
        d = quat_multiply(np.broadcast_to(quat_conjugate(reference), (len(self.times), 4)), pose.rotations[:, b])
        d = np.where(d[:, 3:4] < 0, -d, d)
        x, w = d[:, :3], np.maximum(d[:, 3], FRAME_MIN_W)[:, None, None]
        skew = np.zeros((len(d), 3, 3))
        skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -x[:, 2], x[:, 1], -x[:, 0]
        skew -= skew.transpose(0, 2, 1)
        turn = w * np.eye(3) + x[:, :, None] * x[:, None, :] / w - skew  # (T, 3, 3): N
        relative = self._relative(b)  # (T, S, 4, 4): the subtree in the bone's frame
        heads = relative[:, :, :3, 3]
        columns = relative[:, :, :3, :3].transpose(0, 1, 3, 2)  # (T, S, 3 axes, 3)
        points = np.concatenate([heads[:, :, None], heads[:, :, None] + self.distance * columns], axis=2)
        points = points.reshape(len(self.times), -1, 3) * pose.scales[:, b, None, :]  # (T, P, 3)
        squared = np.einsum("tpi,tpi->tp", points, points)

        def levers(axes: np.ndarray) -> np.ndarray:  # (3,): max |N a_c x p| for each column a_c of ``axes``
            turned = np.einsum("tij,jc->tci", turn, axes)  # (T, 3 axes, 3)
            along = np.einsum("tci,tpi->tcp", turned, points)
            size = np.einsum("tci,tci->tc", turned, turned)
            return np.sqrt(np.maximum(size[:, :, None] * squared[:, None, :] - along * along, 0.0).max(axis=(0, 2)))

        own = levers(np.eye(3))
        if not (np.isfinite(own).all() and own.sum() > 0):
            return []
        options = []
        motion = np.diff(keys[:, :3], axis=0)
        for matrix in (motion.T @ motion,):
            _, vectors = np.linalg.eigh(matrix)
            if not np.isfinite(vectors).all():
                continue
            if np.linalg.det(vectors) < 0:
                vectors[:, 0] = -vectors[:, 0]
            basis = record_rotation(matrix3_to_quat(vectors))
            aligned = levers(basis_matrix(basis))
            if np.isfinite(aligned).all():
                options.append((basis, own.sum() / (3.0 * np.maximum(aligned, own.sum() * 2.0 ** -10))))
        return options

    def candidate(self, i: int, scale: float, shape: tuple | None = None, frame: int | None = None) -> Lattice:
        """Channel ``i`` on its lattice at ``scale`` times its unit step (0: verbatim). A RELATIVE rotation may be
        measured in one of its aligned frames (``frame``: 0 none, ``k`` the ``k``-th of ``frames[i]``; None: the
        one of fewest bits, the first-order error being the same), each component's step then also times the
        frame's ratio and ``shape`` (per-component multipliers, None: ones)."""
        entry, source = self.active[i], self.sources[i]
        if source.interpolation == Interpolation.CUBICSPLINE or self.unit[i] <= 0 or scale <= 0:
            return verbatim(entry, source, self.base_of[i])
        options = range(len(self.frames[i]) + 1) if frame is None else [frame]
        found = None
        for k in options:
            lattice = self._on_frame(i, scale, shape if k else None, k)
            if lattice is not None and (found is None or lattice.bits < found.bits):
                found = lattice
        return verbatim(entry, source, self.base_of[i]) if found is None else found

    def _on_frame(self, i: int, scale: float, shape: tuple | None, frame: int) -> Lattice | None:
        key = (i, scale, shape, frame)
        if key not in self._cache:
            entry = self.active[i]
            if frame == 0:
                found = quantise(entry, self.base_of[i], self.unit[i] * scale)
            else:
                basis, ratios = self.frames[i][frame - 1]
                steps = self.unit[i] * scale * ratios * (1.0 if shape is None else np.array(shape))
                found = quantise(entry, self.base_of[i], steps, basis)
            if found is not None:
                found.scale, found.shape, found.frame = scale, shape, frame
            self._cache[key] = found
        return self._cache[key]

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
        """The largest error of a whole choice, jointly rounded (:meth:`round_jointly`), and the state that
        :meth:`adopt` makes current."""
        self.evaluations += 1
        chosen, _, _ = self.round_jointly(chosen)
        pose = sample(self.take_of(chosen), self.skeleton, self.times)
        model = to_root(pose, self.skeleton)
        errors = self._bone_errors(model, slice(None))
        parts = {kind: np.array(getattr(pose, kind + "s")) for kind in ("translation", "rotation", "scale")}
        state = {"parts": parts, "model": model, "errors": errors, "chosen": list(chosen)}
        return float(errors.max(initial=0.0)), state

    def adopt(self, state: dict) -> None:
        self.state = state

    def measure_one(self, i: int, lattice: Lattice) -> tuple[float, dict]:
        """The largest error when channel ``i`` of the current choice becomes ``lattice``, its bone's subtree
        rounded again."""
        self.evaluations += 1
        entry, state = self.active[i], self.state
        bone = entry.bone
        one = Take(self.take.name, [build_track(self.take.tracks[entry.track].bone,
                                                 {entry.kind: self._track_args(i, lattice)})],
                   start=self.take.start, duration=self.take.duration, loop=self.take.loop)
        parts = {kind: array.copy() for kind, array in state["parts"].items()}
        parts[entry.kind][:, bone] = getattr(sample(one, self.skeleton, self.times), entry.kind + "s")[:, bone]
        chosen = list(state["chosen"])
        chosen[i] = lattice
        chosen, parts, model = self.round_jointly(chosen, bone, parts, state["model"])
        subtree = self.subtrees[bone]
        errors = state["errors"].copy()
        errors[subtree] = self._bone_errors(model[:, subtree], subtree)
        return float(errors.max(initial=0.0)), {"parts": parts, "model": model, "errors": errors, "chosen": chosen}

    def adopt_one(self, change: dict) -> None:
        self.state = change

    def search(self, effort: str) -> list[Lattice]:
        """Steps for every active channel: a common factor, then (``best``) channel by channel and component by
        component (docs/compression.md)."""
        n = len(self.active)
        exact = [verbatim(e, s, self.base_of[i]) for i, (e, s) in enumerate(zip(self.active, self.sources))]
        if n == 0 or self.tolerance <= 0:
            return exact
        # the search keeps a hair of the tolerance for rounding between its incremental products and the final,
        # independent measurement (which decides)
        limit = self.tolerance * (1.0 - 1e-9)

        def common(scale: float, weights: np.ndarray):
            return self.measure([self.candidate(i, scale * weights[i]) for i in range(n)])

        units = np.array(self.unit)
        middle = math.exp(np.log(units[units > 0]).mean()) if (units > 0).any() else 1.0
        best = None
        for flatten in FLATTEN if effort == "best" else FLATTEN[:1]:
            # each channel's unit step ** flatten (steps of channels with long lever arms grow towards the others')
            weights = np.where(units > 0, (np.where(units > 0, units, 1.0) / middle) ** (flatten - 1.0), 1.0)
            scale = 1.0
            error, state = common(scale, weights)
            shrinks = 0
            while error > limit and shrinks <= 24:
                shrinks += 1
                scale /= 2.0
                error, state = common(scale, weights)
            if error > limit:
                continue
            if shrinks == 0:  # grow: double while it fits
                for _ in range(40):
                    trial_error, trial = common(scale * 2.0, weights)
                    if trial_error > limit:
                        break
                    scale, state = scale * 2.0, trial
            for factor in COMMON_FACTORS:  # then refine
                trial_error, trial = common(scale * factor, weights)
                if trial_error <= limit:
                    scale, state = scale * factor, trial
            bits = sum(lattice.bits for lattice in state["chosen"])
            if best is None or bits < best[0]:
                best = (bits, state, scale * weights)
        if best is None:
            return exact
        _, state, scales = best
        self.adopt(state)
        if effort == "best":
            scales, depth = list(scales), self.skeleton.depth
            for factor in CHANNEL_FACTORS:
                # parents first (their steps free the most), the most expensive first among equals
                for i in sorted(range(n), key=lambda k: (depth[self.active[k].bone], -self.state["chosen"][k].bits)):
                    trial = self.candidate(i, scales[i] * factor)
                    if trial.bits >= self.state["chosen"][i].bits:
                        continue
                    error, change = self.measure_one(i, trial)
                    if error <= limit:
                        self.adopt_one(change)
                        scales[i] *= factor
            self._coarsen_components(scales, limit)
        if RATE_PASSES:
            self.state["chosen"] = self.rate_pass(list(self.state["chosen"]), limit)
        return list(self.state["chosen"])

    def rate_pass(self, chosen: list[Lattice], limit: float) -> list[Lattice]:
        """Once the steps are chosen, move single keys one lattice step where that makes their Rice codes shorter
        (a residual crossing below a multiple of its block's ``2 ** k``) and every shell of the bone's subtree at
        that time stays within ``limit``. Per component and direction, the keys whose residuals do not overlap
        (every ``order + 1``-th) are moved at once; a channel is kept as it was unless its bits fell."""
        state = self.state
        parts = {k: v.copy() for k, v in state["parts"].items()}
        model = state["model"].copy()
        T = len(self.times)
        parents = self.skeleton.parents
        out = list(chosen)
        for _ in range(RATE_PASSES):
            for i in range(len(out)):
                lat = out[i]
                if lat.code.codec != LATTICE or lat.q is None or not self.keyed_at_times[i]:
                    continue
                entry = self.active[i]
                b, kind = entry.bone, entry.kind
                subtree = self.subtrees[b]
                p = int(parents[b])
                q = lat.q.copy()
                changed = False
                for c in range(q.shape[1]):
                    order = int(lat.code.orders[c])
                    ks = np.repeat(lat.widths[c].astype(np.int64), BLOCK)[:T - order]
                    for delta in (1, -1):
                        for phase in range(order + 1):
                            t = np.arange(order + phase, T, order + 1)
                            if not len(t):
                                continue
                            col = q[:, c]
                            before = _rice_costs(col, order, ks)
                            moved = col.copy(); moved[t] += delta
                            if moved.min() < 0 or moved.max() > MAX_LEVEL:
                                continue
                            after = _rice_costs(moved, order, ks)
                            diff = after - before  # per residual
                            gain = np.zeros(T)
                            for m in range(order + 1):  # residual j = t - order + m
                                j = t - order + m
                                ok = (j >= 0) & (j < len(diff))
                                gain[t[ok]] += diff[j[ok]]
                            cand = t[gain[t] < 0]
                            if not len(cand):
                                continue
                            rows = q[cand].copy()
                            rows[:, c] += delta
                            values, moved_m = self._moved_subtree(
                                lat.code, kind, rows, {k: parts[k][cand, b] for k in parts},
                                None if p < 0 else model[cand, p], np.linalg.inv(model[cand, b]),
                                model[cand][:, subtree])
                            err = self._time_errors(moved_m, cand, subtree).max(axis=1)
                            okk = err <= limit
                            acc = cand[okk]
                            if not len(acc):
                                continue
                            q[acc, c] += delta
                            parts[kind][acc, b] = values[okk]
                            model[acc[:, None], subtree[None, :]] = moved_m[okk]
                            changed = True
                if changed:
                    lattice = on_lattice(entry, self.base_of[i], lat.grid, q)
                    if lattice is not None and lattice.bits <= lat.bits:
                        lattice.scale, lattice.shape, lattice.frame = lat.scale, lat.shape, lat.frame
                        out[i] = lattice
                    else:
                        parts[kind][:, b] = self._played_q(lat.code, lat.q)
                        model = to_root(compose(parts["translation"], parts["rotation"], parts["scale"]), self.skeleton)
        self.state = {**state, "parts": parts, "model": model, "chosen": out}
        return out

    def _coarsen_components(self, scales: list[float], limit: float) -> None:
        """``best``'s last pass: each component of each aligned channel tried coarser on its own (parents first)."""
        depth = self.skeleton.depth
        aligned = [i for i in range(len(self.active)) if self.frames[i]]
        for factor in COMPONENT_FACTORS:
            for i in sorted(aligned, key=lambda k: (depth[self.active[k].bone], -self.state["chosen"][k].bits)):
                for c in COARSENED_COMPONENTS:
                    current = self.state["chosen"][i]
                    if current.code.codec != LATTICE or current.scale != scales[i] or not current.frame:
                        break
                    shape = list(current.shape or (1.0, 1.0, 1.0))
                    shape[c] *= factor
                    trial = self.candidate(i, scales[i], tuple(shape), current.frame)
                    if trial.bits >= current.bits:
                        continue
                    error, change = self.measure_one(i, trial)
                    if error <= limit:
                        self.adopt_one(change)

    # Rounding. Nearest rounding makes each component's own error smallest, but a bone's error is the sum of its
    # ancestors' and its own: choosing, key by key, the lower or the upper lattice point of each component so that
    # the shells of the bone and of its descendants (their keys still exact) move least, parents first, feeds each
    # bone's rounding with the error its ancestors left. The residuals change by a step or two, which Rice codes
    # of residuals many steps wide mostly absorb.

    def _original_pose(self):
        if getattr(self, "_pose", None) is None:
            pose = sample(self.take, self.skeleton, self.times)
            local = compose(pose.translations, pose.rotations, pose.scales)
            self._pose = (pose, local, to_root(local, self.skeleton))
        return self._pose

    def _relative(self, bone: int) -> np.ndarray:
        """The original model matrices of ``bone``'s subtree relative to ``bone``'s own (T, S, 4, 4): products of
        the local matrices down the subtree, kept."""
        if bone not in self._relatives:
            _, local, _ = self._original_pose()
            subtree = self.subtrees[bone]
            where = {int(b): k for k, b in enumerate(subtree)}
            relative = np.empty((len(self.times), len(subtree), 4, 4))
            relative[:, 0] = np.eye(4)
            for k, b in enumerate(subtree[1:], start=1):  # parents before children
                relative[:, k] = relative[:, where[int(self.skeleton.parents[b])]] @ local[:, b]
            self._relatives[bone] = relative
        return self._relatives[bone]

    def _shell(self, model: np.ndarray, relative: np.ndarray, bones: np.ndarray) -> np.ndarray:
        """Each time's largest squared virtual-vertex displacement (T,) over ``bones`` placed at ``model[:, None] @
        relative`` (``model`` (T, 4, 4), ``relative`` (T, S, 4, 4))."""
        delta = np.matmul(model[:, None, :3, :], relative)
        delta -= self.reference[:, bones]  # (T, S, 3 coordinates, 4 columns)
        moved = delta[..., :3] * self.distance
        moved += delta[..., 3:]
        moved = moved.transpose(0, 1, 3, 2).reshape(len(moved), -1, 3)  # (T, S * 3 vertices, 3)
        return np.einsum("tvi,tvi->tv", moved, moved).max(axis=1)

    def round_jointly(self, chosen: list[Lattice], root: int | None = None, parts: dict | None = None,
                      model: np.ndarray | None = None) -> tuple[list[Lattice], dict, np.ndarray]:
        """``chosen`` with each lattice channel's keys moved to the lower or upper lattice point that leaves the
        smallest error on its bone's subtree, given its ancestors' rounding (channels keyed at the measured times
        only; the steps are unchanged). Returns the channels, the local pose they play (``{kind: (T, J, C)}``) and
        its model matrices (T, J, 4, 4).

        With ``root``, only the channels of ``root``'s subtree are rounded again, the rest of the pose being
        ``parts`` (``root``'s own channels already as ``chosen`` plays them) and ``model``.
        """
        _, _, model_orig = self._original_pose()
        times = self.times
        if root is None:
            played = sample(self.take_of(chosen), self.skeleton, times)
            parts = {kind: np.array(getattr(played, kind + "s")) for kind in ("translation", "rotation", "scale")}
            model_q = np.empty_like(model_orig)
            bones = np.concatenate(self.skeleton.levels()) if self.skeleton.bone_count else []
        else:
            parts = {kind: array.copy() for kind, array in parts.items()}
            model_q = model.copy()
            bones = self.subtrees[root]
        by_bone: dict[int, list[int]] = {}
        for i in (self.channels_of[int(b)] for b in bones):
            for k in i:
                lattice = chosen[k]
                if lattice.code.codec == LATTICE and lattice.q is not None and self.keyed_at_times[k]:
                    by_bone.setdefault(self.active[k].bone, []).append(k)
        out = list(chosen)
        parents = self.skeleton.parents
        for b in bones:
            b = int(b)
            p = int(parents[b])
            parent = model_q[:, p] if p >= 0 else None
            if b in by_bone:
                subtree = self.subtrees[b]
                relative = self._relative(b)
                for i in by_bone[b]:
                    entry = self.active[i]
                    found = chosen[i].grid
                    q = chosen[i].q.copy()
                    lower = np.floor(found.scaled).astype(np.int64)
                    for c in range(q.shape[1]):  # each component in turn, the others as chosen so far
                        errors = []
                        for option in (lower[:, c], lower[:, c] + 1):
                            q[:, c] = option
                            parts[entry.kind][:, b] = self._played_q(chosen[i].code, q)
                            own = compose(parts["translation"][:, b], parts["rotation"][:, b],
                                          parts["scale"][:, b])
                            errors.append(self._shell(own if parent is None else parent @ own, relative, subtree))
                        q[:, c] = np.where(errors[1] < errors[0], lower[:, c] + 1, lower[:, c])
                    lattice = None if np.array_equal(q, chosen[i].q) else on_lattice(entry, self.base_of[i], found, q)
                    if lattice is not None:
                        lattice.scale, lattice.shape, lattice.frame = chosen[i].scale, chosen[i].shape, chosen[i].frame
                        out[i] = lattice
                    parts[entry.kind][:, b] = self._played_q(chosen[i].code, out[i].q)
            own = compose(parts["translation"][:, b], parts["rotation"][:, b], parts["scale"][:, b])
            model_q[:, b] = own if parent is None else parent @ own
        return self.repair(out, parts, model_q, bones)

    def _moved_subtree(self, code: ChannelCode, kind: str, q: np.ndarray, own: dict, parent, inverse: np.ndarray,
                       subtree: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A bone's channel ``kind`` (lattice ``code``) moved to the lattice points ``q`` (n, C') at n times: the values
        it then plays (n, C) and the model matrices (n, S, 4, 4) of the bone's subtree, from the bone's local parts
        there (``own``: {kind: (n, C)}), its parent's model matrices (n, 4, 4; None at a root), the inverse of its
        own (n, 4, 4) and the subtree's (n, S, 4, 4): the subtree turns with the bone, ``new @ inv(old)``."""
        values = self._played_q(code, q)
        parts = {**own, kind: values}
        local = compose(parts["translation"], parts["rotation"], parts["scale"])
        placed = local if parent is None else parent @ local
        return values, (placed @ inverse)[:, None] @ subtree

    def _time_errors(self, model: np.ndarray, times, bones) -> np.ndarray:
        """Largest virtual-vertex displacement (n, B) of ``bones`` at ``times`` (indices of the measured times),
        ``model`` (n, B, 4, 4) their model matrices."""
        delta = model[..., :3, :] - self.reference[times][:, bones]
        worst = np.zeros(delta.shape[:2])
        for axis in range(3):
            moved = delta[..., axis] * self.distance + delta[..., 3]
            worst = np.maximum(worst, np.einsum("tbi,tbi->tb", moved, moved))
        return np.sqrt(worst)

    def repair(self, chosen: list[Lattice], parts: dict, model: np.ndarray, bones) -> tuple:
        """Joint rounding leaves a few key times with most of the largest error; at each time whose largest error
        (over ``bones``) is above ``REPAIR_SHARE`` of the largest, move single components of single keys one
        lattice step at a time (up to ``REPAIR_MOVES``), each time the move that lowers that time's largest error
        most. A key's value only changes the pose at its own time, so the times are repaired all at once, each with
        its own moves; the steps are unchanged, the residuals move by a step or two."""
        bones = np.asarray(bones, dtype=np.int64)
        errors = self._time_errors(model[:, bones], slice(None), bones)  # (T, B)
        worst = errors.max(axis=1, initial=0.0)
        top = float(worst.max(initial=0.0))
        chosen_times = np.flatnonzero(worst > REPAIR_SHARE * top) if top > 0 else np.zeros(0, np.int64)
        where = {int(b): k for k, b in enumerate(bones)}
        movable = [i for b in bones for i in self.channels_of[int(b)]
                   if chosen[i].code.codec == LATTICE and chosen[i].q is not None and self.keyed_at_times[i]]
        if not len(chosen_times) or not movable:
            return chosen, parts, model
        sel = chosen_times
        local = {kind: parts[kind][sel].copy() for kind in parts}  # (n, J, C)
        placed = model[sel].copy()  # (n, J, 4, 4)
        err = errors[sel].copy()  # (n, B)
        qs: dict[int, np.ndarray] = {}
        parents = self.skeleton.parents

        def trial(i: int, c: int, step: int, rows_at=slice(None)):
            """Channel i's component c moved by ``step`` at the selected times ``rows_at``: (valid, values, the
            subtree's new model matrices, its errors)."""
            entry = self.active[i]
            b, kind = entry.bone, entry.kind
            q = (qs[i] if i in qs else chosen[i].q)[sel[rows_at]].copy()
            q[:, c] += step
            valid = (q[:, c] >= 0) & (q[:, c] <= MAX_LEVEL)
            p, subtree = int(parents[b]), self.subtrees[b]
            values, moved = self._moved_subtree(chosen[i].code, kind, q, {k: local[k][rows_at, b] for k in local},
                                                None if p < 0 else placed[rows_at, p], inverse[rows_at, b],
                                                placed[rows_at][:, subtree])
            return valid, values, moved, self._time_errors(moved, sel[rows_at], subtree)

        inside = {b: np.isin(bones, self.subtrees[b]) for b in {self.active[i].bone for i in movable}}
        for _ in range(REPAIR_MOVES):
            inverse = np.linalg.inv(placed)  # (n, J, 4, 4), once per round
            best = err.max(axis=1)
            worst_bone = err.argmax(axis=1)  # only a move of one of its ancestors' (or its own) keys can lower it
            pick = np.full(len(sel), -1)
            moves = []
            for i in movable:
                b = self.active[i].bone
                rows = np.flatnonzero(inside[b][worst_bone])
                if not len(rows):
                    continue
                others = np.where(inside[b][None, :], 0.0, err[rows]).max(axis=1)
                for c in range(chosen[i].q.shape[1]):
                    for step in (-1, 1):
                        valid, _, _, sub = trial(i, c, step, rows)
                        after = np.maximum(others, sub.max(axis=1))
                        better = valid & (after < best[rows] * (1.0 - 1e-12))
                        best[rows[better]] = after[better]
                        pick[rows[better]] = len(moves)
                        moves.append((i, c, step))
            if (pick < 0).all():
                break
            for m in np.unique(pick[pick >= 0]).tolist():
                i, c, step = moves[m]
                rows = np.flatnonzero(pick == m)
                _, values, moved, sub = trial(i, c, step, rows)
                entry = self.active[i]
                if i not in qs:
                    qs[i] = chosen[i].q.copy()
                qs[i][sel[rows], c] += step
                local[entry.kind][rows, entry.bone] = values
                subtree = self.subtrees[entry.bone]
                placed[rows[:, None], subtree[None, :]] = moved
                err[rows[:, None], np.array([where[int(x)] for x in subtree])[None, :]] = sub
        out = list(chosen)
        parts = {kind: array.copy() for kind, array in parts.items()}
        model = model.copy()
        for kind in parts:
            parts[kind][sel] = local[kind]
        model[sel] = placed
        for i, q in qs.items():
            lattice = on_lattice(self.active[i], self.base_of[i], chosen[i].grid, q)
            if lattice is not None:
                lattice.scale, lattice.shape, lattice.frame = chosen[i].scale, chosen[i].shape, chosen[i].frame
                out[i] = lattice
            else:  # a residual too wide for the codec: keep the keys as they were, and the poses they make
                entry = self.active[i]
                parts[entry.kind][sel, entry.bone] = self._played_q(chosen[i].code, chosen[i].q[sel])
                model = to_root(compose(parts["translation"], parts["rotation"], parts["scale"]), self.skeleton)
        return out, parts, model

    @staticmethod
    def _played_q(code: ChannelCode, q: np.ndarray) -> np.ndarray:
        values = dequantize(code, q)
        return quat_normalize(values) if code.kind == "rotation" else values  # as Channel plays the keys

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
