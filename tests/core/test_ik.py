"""IK jobs (core.ik): two-bone IK reaches reachable targets, extends toward unreachable ones, keeps the pole side;
aim points exactly; the corrections work as blend overrides; bad input is refused."""

from __future__ import annotations

import numpy as np
import pytest

from dragonfly_addon.core import LocalPose, Skeleton, blend, to_root
from dragonfly_addon.core.errors import DragonflyValidationError
from dragonfly_addon.core.ik import AimIKJob, TwoBoneIKJob, corrected_overrides
from dragonfly_addon.core.transforms import quat_multiply

BATCH = 500


def random_chain(seed: int = 1):
    rng = np.random.default_rng(seed)
    skeleton = Skeleton(["root", "thigh", "shin", "foot"], [-1, 0, 1, 2],
                        rest_translations=[[0, 0, 0], [0.1, 0.2, 0], [0, -1.0, 0.05], [0, -1.5, 0]])
    q = rng.normal(size=(BATCH, 4, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    pose = LocalPose(np.broadcast_to(skeleton.rest_translations, (BATCH, 4, 3)).copy(), q, np.ones((BATCH, 4, 3)))
    return rng, skeleton, pose, to_root(pose, skeleton)


def corrected(pose, skeleton, fixes):
    out = pose.copy()
    for bone, fix in fixes.items():
        out.rotations[:, bone] = quat_multiply(pose.rotations[:, bone], fix)
    return to_root(out, skeleton)


def test_two_bone_reaches_reachable_targets_on_the_pole_side():
    rng, skeleton, pose, m = random_chain()
    l1 = np.linalg.norm(skeleton.rest_translations[2])
    l2 = np.linalg.norm(skeleton.rest_translations[3])
    direction = rng.normal(size=(BATCH, 3))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    distance = rng.uniform(abs(l1 - l2) + 1e-3, l1 + l2 - 1e-3, BATCH)
    target = m[:, 1, :3, 3] + direction * distance[:, None]
    pole = rng.normal(size=(BATCH, 3))
    fix_start, fix_mid, reached = TwoBoneIKJob(m[:, 1], m[:, 2], m[:, 3], target, pole).run()
    assert reached.all()
    after = corrected(pose, skeleton, {1: fix_start, 2: fix_mid})
    assert np.abs(after[:, 3, :3, 3] - target).max() < 1e-6
    line = direction
    knee = after[:, 2, :3, 3] - after[:, 1, :3, 3]
    knee -= line * np.sum(knee * line, -1, keepdims=True)
    side = pole - line * np.sum(pole * line, -1, keepdims=True)
    assert np.all(np.sum(knee * side, -1) > 0)


def test_two_bone_extends_fully_toward_an_unreachable_target():
    rng, skeleton, pose, m = random_chain(2)
    direction = rng.normal(size=(BATCH, 3))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    target = m[:, 1, :3, 3] + direction * 9.0
    fix_start, fix_mid, reached = TwoBoneIKJob(m[:, 1], m[:, 2], m[:, 3], target, rng.normal(size=(BATCH, 3))).run()
    assert not reached.any()
    after = corrected(pose, skeleton, {1: fix_start, 2: fix_mid})
    reach = after[:, 3, :3, 3] - after[:, 1, :3, 3]
    full = np.linalg.norm(skeleton.rest_translations[2]) + np.linalg.norm(skeleton.rest_translations[3])
    np.testing.assert_allclose(np.linalg.norm(reach, axis=-1), full, atol=1e-9)
    np.testing.assert_allclose(reach / full, direction, atol=1e-9)


def test_weight_zero_changes_nothing_and_soften_stops_short():
    _, skeleton, pose, m = random_chain(3)
    target = m[:, 1, :3, 3] + np.array([0.0, -2.4, 0.0])
    fix_start, fix_mid, _ = TwoBoneIKJob(m[:, 1], m[:, 2], m[:, 3], target, [0, 0, 1], weight=0.0).run()
    np.testing.assert_allclose(np.abs(fix_start[:, 3]), 1.0, atol=1e-12)
    fix_start, fix_mid, reached = TwoBoneIKJob(m[:, 1], m[:, 2], m[:, 3], target, [0, 0, 1], soften=0.8).run()
    after = corrected(pose, skeleton, {1: fix_start, 2: fix_mid})
    gap = np.linalg.norm(after[:, 3, :3, 3] - target, axis=-1)
    assert not reached.any() and np.all(gap > 1e-4) and np.all(gap < 0.2)


def test_aim_points_exactly_and_up_follows_the_pole():
    rng, skeleton, pose, m = random_chain(4)
    target = rng.normal(size=(BATCH, 3)) * 3
    pole = rng.normal(size=(BATCH, 3))
    forward, up = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])
    fix = AimIKJob(m[:, 2], target, forward=forward, up=up, pole_vector=pole).run()
    after = corrected(pose, skeleton, {2: fix})
    aim = target - after[:, 2, :3, 3]
    aim /= np.linalg.norm(aim, axis=-1, keepdims=True)
    np.testing.assert_allclose(after[:, 2, :3, :3] @ forward, aim, atol=1e-12)
    up_world = after[:, 2, :3, :3] @ up
    side = pole - aim * np.sum(pole * aim, -1, keepdims=True)
    assert np.all(np.sum(up_world * side, -1) > 0)


def test_corrections_as_blend_overrides():
    _, skeleton, pose, m = random_chain(5)
    target = m[:, 1, :3, 3] + np.array([0.3, -1.9, 0.4])
    fix_start, fix_mid, _ = TwoBoneIKJob(m[:, 1], m[:, 2], m[:, 3], target, [0, 0, 1]).run()
    overrides = corrected_overrides(pose.rotations, [1, 2], [fix_start, fix_mid])
    blended = blend(skeleton, [pose], np.ones((BATCH, 1)), overrides=overrides)
    assert np.abs(to_root(blended, skeleton)[:, 3, :3, 3] - target).max() < 1e-6


def test_bad_input_is_refused():
    m = np.tile(np.eye(4), (2, 1, 1))
    with pytest.raises(DragonflyValidationError, match=r"target: expected \(\.\.\., 3\)"):
        TwoBoneIKJob(m, m, m, np.zeros((2, 4)), np.zeros((2, 3))).run()
    with pytest.raises(DragonflyValidationError, match="weight must be in"):
        TwoBoneIKJob(m, m, m, np.zeros(3), np.zeros(3), weight=2.0).run()
    with pytest.raises(DragonflyValidationError, match="soften must be in"):
        TwoBoneIKJob(m, m, m, np.zeros(3), np.zeros(3), soften=0.0).run()
    with pytest.raises(DragonflyValidationError, match="not finite"):
        TwoBoneIKJob(m, m, m, [np.nan, 0, 0], np.zeros(3)).run()
    with pytest.raises(DragonflyValidationError, match="do not broadcast"):
        TwoBoneIKJob(m, m, m, np.zeros((3, 3)), np.zeros(3)).run()
    with pytest.raises(DragonflyValidationError, match="forward must not be a zero"):
        AimIKJob(m, np.ones(3), forward=np.zeros(3)).run()
