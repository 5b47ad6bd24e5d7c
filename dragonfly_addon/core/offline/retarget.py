"""Retargeting: a take made for one skeleton played by another (bpy-free, vectorised over frames).

The method (Unreal's IK Retargeter in outline):

1. *Frame*: a rotation ``G`` from the source's model space to the target's (the best fit of the mapped rest joints
   around the hips), so a Y-up BVH drives a Z-up armature.
2. *Retarget pose*: per mapped target bone, the rotation ``A`` turning its rest directions (to its nearest mapped
   children) onto its source bone's (one child: the shortest arc; several: their best-fit rotation).
3. *Motion*, in model space: the source bone's turn from its rest, ``D(f) = Q_s(f) Q_s0^-1``, carried into the
   target's frame, gives the target bone's model rotation ``G D(f) G^-1 A Q_t0``; so target bone directions follow
   the source's at every frame, whatever the bone axes or rest poses (T-pose onto A-pose). Local rotations come
   from the model ones; unmapped bones keep their rest local transform.
4. *Root*: the topmost mapped bones go where the source's are, scaled about the model origin (the ground) by the
   ratio of hip heights (the hips' height above the lowest mapped joint, the source's measured in the retarget
   pose, so a rest with splayed legs counts its legs' full length) or by ``scale``.
5. Optional *IK*: feet (and hands) go where the scaled source puts them (two-bone IK from :mod:`..ik`).

Key times are the source take's (all of its key times, merged); every channel written is LINEAR.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..animation import Channel, Interpolation, Take, Track
from ..errors import DragonflyValidationError
from ..ik import TwoBoneIKJob, arc_quat
from ..pose import to_root
from ..sampling import LocalPose, sample
from ..skeleton import Skeleton
from ..transforms import matrix3_to_quat, quat_conjugate, quat_multiply, quat_normalize, quat_rotate
from .bone_map import BoneMap, bone_map, skeleton_axes, skeleton_roles

_EPS = 1e-12


@dataclass
class RetargetReport:
    """What :func:`retarget_report` found: the frame, the scale, the mapping used and the IK chains solved."""

    frame: np.ndarray
    scale: float
    mapping: dict[str, str]
    ik_chains: list[tuple[str, str, str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def key_times(take: Take) -> np.ndarray:
    """All key times of ``take``'s channels, merged and sorted (the take's start when it has no keys)."""
    times = [c.times for t in take.tracks for _, c in t.channels()]
    return np.unique(np.concatenate(times)) if times else np.array([take.start])


def model_rotations(local_rotations: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """Model-space rotations (..., J, 4) from local ones, one vectorised step per depth level (scales ignored)."""
    out = np.array(local_rotations, dtype=np.float64, copy=True)
    for level in skeleton.levels()[1:]:
        out[..., level, :] = quat_multiply(out[..., skeleton.parents[level], :], out[..., level, :])
    return out


def local_rotations(model: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """Local rotations (..., J, 4) from model-space ones (the inverse of :func:`model_rotations`)."""
    out = np.array(model, dtype=np.float64, copy=True)
    child = np.flatnonzero(skeleton.parents >= 0)
    out[..., child, :] = quat_multiply(quat_conjugate(model[..., skeleton.parents[child], :]), model[..., child, :])
    return quat_normalize(out)


def _rest_rotations(skeleton: Skeleton) -> np.ndarray:
    return model_rotations(skeleton.rest_rotations, skeleton)


def best_rotation(source_vectors: np.ndarray, target_vectors: np.ndarray, weights=None) -> np.ndarray:
    """The rotation matrix (3, 3) best turning ``source_vectors`` (N, 3) onto ``target_vectors`` (Kabsch)."""
    w = np.ones(len(source_vectors)) if weights is None else np.asarray(weights, dtype=np.float64)
    h = (source_vectors * w[:, None]).T @ target_vectors
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    return vt.T @ np.diag([1.0, 1.0, d]) @ u.T


def _as_mapping(mapping, source: Skeleton, target: Skeleton) -> tuple[dict[str, str], dict[str, str]]:
    if mapping is None:
        mapping = bone_map(source, target)
    if isinstance(mapping, BoneMap):
        pairs, roles = dict(mapping.mapping), dict(mapping.roles)
    else:
        pairs = {str(k): str(v) for k, v in dict(mapping).items() if v is not None}
        roles = {b: role for role, bones in skeleton_roles(target).items() for b in bones}
    for t, s in pairs.items():
        if t not in target.names:
            raise DragonflyValidationError(f"retarget: mapping names target bone {t!r}, which the target lacks")
        if s not in source.names:
            raise DragonflyValidationError(f"retarget: mapping maps {t!r} to source bone {s!r}, which the source lacks")
    if not pairs:
        raise DragonflyValidationError("retarget: the mapping pairs no bones")
    return pairs, roles


class _Plan:
    """Everything about the two rest skeletons the per-frame transfer needs (computed once per retarget)."""

    def __init__(self, source: Skeleton, target: Skeleton, pairs: dict[str, str], roles: dict[str, str],
                 frame, scale):
        self.source, self.target = source, target
        self.t_index = np.array([target.index(t) for t in pairs], dtype=np.intp)
        self.s_index = np.array([source.index(s) for s in pairs.values()], dtype=np.intp)
        self.source_of = dict(zip(self.t_index.tolist(), self.s_index.tolist(), strict=True))
        self.ps0 = source.rest_to_root()[:, :3, 3]
        self.target_rest = target.rest_to_root()
        self.pt0 = self.target_rest[:, :3, 3]
        self.qs0 = _rest_rotations(source)
        self.qt0 = _rest_rotations(target)
        self.tops = [t for t in self.t_index.tolist() if not self._mapped_ancestor(t)]
        if frame is None:
            self.frame = self._fit_frame(roles)
        else:
            self.frame = np.asarray(frame, dtype=np.float64)
            if self.frame.shape == (4, 4):
                self.frame = self.frame[:3, :3]
            if self.frame.shape != (3, 3):
                raise DragonflyValidationError(f"retarget: frame expected (3, 3), got {self.frame.shape}")
        self.frame_q = matrix3_to_quat(self.frame)
        self.align = self._alignments()
        self.aligned = self._aligned_source()
        self.scale = self._hip_scale() if scale is None else float(scale)
        if not np.isfinite(self.scale) or self.scale <= 0:
            raise DragonflyValidationError(f"retarget: scale must be finite and > 0, got {self.scale}")

    def _mapped_ancestor(self, bone: int) -> bool:
        p = self.target.parents[bone]
        while p >= 0:
            if p in self.source_of:
                return True
            p = self.target.parents[p]
        return False

    def _fit_frame(self, roles: dict[str, str]) -> np.ndarray:
        """The rotation taking the source's (up, left, forward) onto the target's, each axis snapped onto a model
        axis when within 30 degrees of one (a stance leaning on its rest must not tilt the motion); the best fit
        of the mapped rest joints when the skeletons have no legs to tell."""
        axes = []
        for skeleton in (self.source, self.target):
            if "hips" not in {r for r in skeleton_roles(skeleton)}:
                axes = None
                break
            up, left = skeleton_axes(skeleton)
            basis = np.stack([_snap(up), _snap(left)])
            basis[1] -= basis[0] * (basis[1] @ basis[0])
            basis[1] /= np.linalg.norm(basis[1])
            axes.append(np.vstack([basis, np.cross(basis[0], basis[1])]))
        if axes is not None:
            return axes[1].T @ axes[0]
        top_t = self.tops[0]
        top_s = self.source_of[top_t]
        source_vectors = self.ps0[self.s_index] - self.ps0[top_s]
        target_vectors = self.pt0[self.t_index] - self.pt0[top_t]
        scale_s = np.linalg.norm(source_vectors, axis=-1)
        scale_t = np.linalg.norm(target_vectors, axis=-1)
        keep = (scale_s > _EPS) & (scale_t > _EPS)
        if keep.sum() < 2:
            return np.eye(3)
        return best_rotation(source_vectors[keep] / scale_s[keep, None], target_vectors[keep] / scale_t[keep, None])

    def _direction_pairs(self, bone: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Rest vectors from ``bone`` to its nearest mapped descendants (one per child subtree), target and source."""
        target = self.target
        s = self.source_of[bone]
        targets, sources = [], []
        children = [[] for _ in target.names]
        for i, p in enumerate(target.parents.tolist()):
            if p >= 0:
                children[p].append(i)
        for child in children[bone]:
            queue = [child]
            while queue:
                c = queue.pop(0)
                sc = self.source_of.get(c)
                if sc is not None and sc != s and self._descends(sc, s):
                    v = self.pt0[c] - self.pt0[bone]
                    u = self.frame @ (self.ps0[sc] - self.ps0[s])
                    if np.linalg.norm(v) > _EPS and np.linalg.norm(u) > _EPS:
                        targets.append(v / np.linalg.norm(v))
                        sources.append(u / np.linalg.norm(u))
                        break
                queue.extend(children[c])
        return targets, sources

    def _descends(self, bone: int, ancestor: int) -> bool:
        p = self.source.parents[bone]
        while p >= 0:
            if p == ancestor:
                return True
            p = self.source.parents[p]
        return False

    def _alignments(self) -> dict[int, np.ndarray]:
        align: dict[int, np.ndarray] = {}
        for bone in (b for level in self.target.levels() for b in level.tolist()):
            if bone not in self.source_of:
                continue
            targets, sources = self._direction_pairs(bone)
            if len(targets) >= 2:
                t, s = np.array(targets), np.array(sources)
                singular = np.linalg.svd(t, compute_uv=False)
                if singular[1] > 1e-6 * singular[0]:
                    align[bone] = matrix3_to_quat(best_rotation(t, s))
                    continue
            if targets:
                align[bone] = arc_quat(targets[0], sources[0])
                continue
            p = self.target.parents[bone]
            while p >= 0 and p not in align:
                p = self.target.parents[p]
            align[bone] = align[p] if p >= 0 else np.array([0.0, 0.0, 0.0, 1.0])
        return align

    def _aligned_source(self) -> dict[int, np.ndarray]:
        """The source's mapped joints in the retarget pose, relative to the top bone, in target model space: each
        source segment (between bones mapped from consecutive mapped target bones) keeps its length and takes the
        direction of its target segment. A CMU rest with splayed legs then stands as straight as the target's."""
        up_to: dict[int, np.ndarray] = {}
        for bone in (b for level in self.target.levels() for b in level.tolist()):
            if bone not in self.source_of:
                continue
            p = self.target.parents[bone]
            while p >= 0 and p not in self.source_of:
                p = self.target.parents[p]
            if p < 0:
                up_to[bone] = np.zeros(3)
                continue
            direction = self.pt0[bone] - self.pt0[p]
            length = np.linalg.norm(self.ps0[self.source_of[bone]] - self.ps0[self.source_of[p]])
            norm = np.linalg.norm(direction)
            up_to[bone] = up_to[p] + (direction * (length / norm) if norm > _EPS else 0.0)
        return up_to

    def _hip_scale(self) -> float:
        """Target hip height over the source's, both above their lowest mapped joint in the retarget pose."""
        up_t, _ = skeleton_axes(self.target)
        top_t = self.tops[0]
        bones = [b for b in self.aligned if b not in self.tops or b == top_t]
        height_t = float(self.pt0[top_t] @ up_t - (self.pt0[bones] @ up_t).min())
        height_s = float(self.aligned[top_t] @ up_t - min(self.aligned[b] @ up_t for b in bones))
        if height_s <= _EPS or height_t <= _EPS:
            return 1.0
        return height_t / height_s


def _snap(axis: np.ndarray) -> np.ndarray:
    """``axis`` (unit) snapped onto the nearest signed model axis when within 30 degrees of it."""
    nearest = int(np.argmax(np.abs(axis)))
    if abs(axis[nearest]) >= np.cos(np.radians(30)):
        out = np.zeros(3)
        out[nearest] = np.sign(axis[nearest])
        return out
    return axis


def _sign_continuous(q: np.ndarray) -> np.ndarray:
    """Flip quaternions along the first axis (time) so consecutive keys are in one hemisphere."""
    if len(q) < 2:
        return q
    flips = np.sum(q[1:] * q[:-1], axis=-1) < 0
    sign = np.concatenate([np.ones((1,) + flips.shape[1:]), np.cumprod(np.where(flips, -1.0, 1.0), axis=0)])
    return q * sign[..., None]


def retarget(take: Take, source: Skeleton, target: Skeleton, mapping=None, *, scale: float | None = None,
             frame=None, times=None, foot_ik: bool = False, hand_ik: bool = False, name: str | None = None,
             report: RetargetReport | None = None) -> Take:
    """``take`` (for ``source``) re-made for ``target`` (see the module docstring); the source take is unchanged.

    ``mapping``: a :class:`BoneMap`, a dict ``target bone -> source bone``, or None to run :func:`bone_map`.
    ``scale``: the root translation's scale (default: the ratio of hip heights). ``frame``: the rotation (3, 3)
    from source model space to target model space (default: fitted on the rest poses). ``times``: the key times
    of the new take (default: the source's). ``foot_ik`` / ``hand_ik``: two-bone IK on the legs / arms so the feet
    / hands follow the scaled source's. ``report``: a :class:`RetargetReport` filled with what was used.
    """
    pairs, roles = _as_mapping(mapping, source, target)
    plan = _Plan(source, target, pairs, roles, frame, scale)
    times = key_times(take) if times is None else np.asarray(times, dtype=np.float64).reshape(-1)
    if len(times) == 0 or not np.all(np.isfinite(times)):
        raise DragonflyValidationError("retarget: times must be a non-empty list of finite seconds")
    pose = sample(take, source, times)
    source_model = model_rotations(pose.rotations, source)  # (F, Js, 4)
    source_positions = to_root(pose, source)[..., :3, 3]
    frames = len(times)
    g, g_inv = plan.frame_q, quat_conjugate(plan.frame_q)
    target_model = np.empty((frames, target.bone_count, 4))
    for level in target.levels():
        for bone in level.tolist():
            s = plan.source_of.get(bone)
            if s is None:
                parent = target.parents[bone]
                rest = target.rest_rotations[bone]
                target_model[:, bone] = rest if parent < 0 else quat_multiply(target_model[:, parent], rest)
                continue
            turn = quat_multiply(source_model[:, s], quat_conjugate(plan.qs0[s]))  # source's turn from rest
            turn = quat_multiply(g, quat_multiply(turn, g_inv))
            target_model[:, bone] = quat_multiply(turn, quat_multiply(plan.align[bone], plan.qt0[bone]))
    target_model = quat_normalize(target_model)
    translations = np.broadcast_to(target.rest_translations, (frames,) + target.rest_translations.shape).copy()
    for top in plan.tops:
        s = plan.source_of[top]
        # absolute, scaled about the model origin (the ground): a BVH's rest has its hips at the origin, its
        # motion puts them at their height above the floor, so a displacement from the rest would float the target
        moved = plan.scale * (source_positions[:, s] @ plan.frame.T)
        parent = target.parents[top]
        if parent >= 0:
            inverse = np.linalg.inv(plan.target_rest[parent])
            moved = moved @ inverse[:3, :3].T + inverse[:3, 3]
        translations[:, top] = moved
    notes: list[str] = []
    chains = []
    if foot_ik or hand_ik:
        by_role = {}
        for bone_name, role in roles.items():
            if bone_name in pairs:
                by_role.setdefault(role, target.index(bone_name))
        limbs = ([("upper_leg", "lower_leg", "foot", 1.0)] if foot_ik else []) + \
                ([("upper_arm", "lower_arm", "hand", -1.0)] if hand_ik else [])
        up, left = skeleton_axes(target)
        forward = np.cross(left, up)
        for side in ("left_", "right_"):
            for upper, lower, end, bend in limbs:
                chain = [by_role.get(side + upper), by_role.get(side + lower), by_role.get(side + end)]
                if None in chain:
                    notes.append(f"{side}{end}: IK skipped, the chain is not mapped")
                    continue
                a, b, c = chain
                if target.parents[b] != a or target.parents[c] != b:
                    notes.append(f"{side}{end}: IK skipped, {target.names[a]!r} -> {target.names[b]!r} -> "
                                 f"{target.names[c]!r} is not a parent chain")
                    continue
                chains.append((a, b, c, bend * forward))
        if chains:
            target_model = _solve_limbs(plan, target, target_model, translations, source_positions, chains, up)
    rotations = _sign_continuous(local_rotations(target_model, target))
    tracks = []
    tops = set(plan.tops)
    for bone in plan.t_index.tolist():
        track = Track(target.names[bone], rotation=Channel(times, rotations[:, bone], Interpolation.LINEAR))
        if bone in tops:
            track.translation = Channel(times, translations[:, bone], Interpolation.LINEAR)
            track.translation.validate(3, f"bone {target.names[bone]!r} translation")
        tracks.append(track)
    if report is not None:
        report.frame, report.scale, report.mapping = plan.frame, plan.scale, pairs
        report.ik_chains = [tuple(target.names[i] for i in chain[:3]) for chain in chains]
        report.notes = notes
    return Take(name or f"{take.name}_retarget", tracks, start=take.start, duration=take.duration, loop=take.loop,
                metadata={**take.metadata, "retargeted_from": take.name})


def _solve_limbs(plan: _Plan, target: Skeleton, target_model: np.ndarray, translations: np.ndarray,
                 source_positions: np.ndarray, chains, up: np.ndarray) -> np.ndarray:
    """Two-bone IK per chain, all frames at once: each end effector goes where the scaled source's is (shifted by
    the difference of the rests' end-to-root offsets, turned with the hips' heading); the end keeps its model
    rotation."""
    local = local_rotations(target_model, target)
    frames = len(local)
    pose = LocalPose(translations, local, np.broadcast_to(target.rest_scales, translations.shape).copy())
    matrices = to_root(pose, target)
    target_model = target_model.copy()
    top = plan.tops[0]
    heading = _twist(quat_multiply(target_model[:, top], quat_conjugate(plan.qt0[top])), up)
    for a, b, c, bend in chains:
        s = plan.source_of[c]
        # the scaled source end, shifted by the difference of the end-to-root offsets in the retarget pose (wider or
        # narrower hips, longer feet), turned with the hips' heading: the aligned rest pose puts the end where the
        # target's own leg does whichever way the character faces, and a planted foot stays planted while the
        # heading holds
        offset = (plan.pt0[c] - plan.pt0[top]) - plan.scale * (plan.aligned[c] - plan.aligned[top])
        goal = plan.scale * (source_positions[:, s] @ plan.frame.T) + quat_rotate(heading, offset)
        start, mid, end = matrices[:, a], matrices[:, b], matrices[:, c]
        thigh_turn = quat_multiply(target_model[:, a], quat_conjugate(plan.qt0[a]))
        knee = mid[:, :3, 3] - 0.5 * (start[:, :3, 3] + end[:, :3, 3])
        reach = np.linalg.norm(plan.pt0[b] - plan.pt0[a]) + np.linalg.norm(plan.pt0[c] - plan.pt0[b])
        # the FK knee's side, nudged by the rest's forward (knees bend forwards, elbows backwards) for straight legs
        pole = knee + 1e-3 * reach * quat_rotate(thigh_turn, np.broadcast_to(bend, (frames, 3)))
        fix_a, fix_b, _ = TwoBoneIKJob(start, mid, end, goal, pole).run()
        new_a = quat_multiply(target_model[:, a], fix_a)
        local_b = quat_multiply(quat_conjugate(target_model[:, a]), target_model[:, b])
        new_b = quat_multiply(new_a, quat_multiply(local_b, fix_b))
        target_model[:, a], target_model[:, b] = new_a, new_b  # the end keeps its model rotation
    return quat_normalize(target_model)


def _twist(q: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """The twist of rotations ``q`` (..., 4) about the unit ``axis`` (swing-twist split); identity where the
    rotation is a half turn about an axis perpendicular to ``axis`` (no twist defined)."""
    along = (q[..., :3] @ axis)[..., None] * axis
    twist = np.concatenate([along, q[..., 3:]], axis=-1)
    norm = np.linalg.norm(twist, axis=-1, keepdims=True)
    identity = np.array([0.0, 0.0, 0.0, 1.0])
    return np.where(norm > 1e-9, twist / np.maximum(norm, 1e-300), identity)


def foot_sliding(source_take: Take, source: Skeleton, target_take: Take, target: Skeleton,
                 feet: dict[str, str], times=None, contact_height: float = 0.05,
                 contact_speed: float = 0.15) -> dict[str, float]:
    """How much the target's feet slide while the source's are planted: per target foot, its mean horizontal speed
    (target units per second) over the frames where its source foot is in contact.

    ``feet``: target foot -> source foot. A source foot is in contact where it is within ``contact_height`` (of the
    leg's length) of its lowest point and moves slower than ``contact_speed`` leg lengths per second.
    """
    times = key_times(source_take) if times is None else np.asarray(times, dtype=np.float64)
    up_s, _ = skeleton_axes(source)
    up_t, _ = skeleton_axes(target)
    source_m = to_root(sample(source_take, source, times), source)[..., :3, 3]
    target_m = to_root(sample(target_take, target, times), target)[..., :3, 3]
    dt = np.gradient(times)
    out = {}
    for t_name, s_name in feet.items():
        s, t = source.index(s_name), target.index(t_name)
        leg_s = float(np.linalg.norm(source.rest_to_root()[s, :3, 3] - source.rest_to_root()[0, :3, 3]))
        foot = source_m[:, s]
        height = foot @ up_s
        speed = np.linalg.norm(np.gradient(foot, axis=0), axis=-1) / dt
        contact = (height - height.min() < contact_height * leg_s) & (speed < contact_speed * leg_s)
        moved = target_m[:, t] - np.outer(target_m[:, t] @ up_t, up_t)
        target_speed = np.linalg.norm(np.gradient(moved, axis=0), axis=-1) / dt
        out[t_name] = float(target_speed[contact].mean()) if contact.any() else float("nan")
    return out
