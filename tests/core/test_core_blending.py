"""Blending: weights, per-bone masks, rest fallback, additive layers and per-bone overrides."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dragonfly_addon.core import AdditiveLayer, BoneOverride, LocalPose, Skeleton, blend, make_additive
from dragonfly_addon.core.transforms import quat_multiply, quat_normalize, slerp


def quat_z(degrees: float) -> np.ndarray:
    half = math.radians(degrees) / 2
    return np.array([0.0, 0.0, math.sin(half), math.cos(half)])


def skeleton() -> Skeleton:
    return Skeleton(["hips", "spine", "head", "leg"], np.array([-1, 0, 1, 0]),
                    rest_translations=np.array([[0.0, 0, 1], [0, 0, 0.5], [0, 0, 0.5], [0.2, 0, -0.1]]))


def random_pose(rng, batch=()) -> LocalPose:
    return LocalPose(rng.normal(size=batch + (4, 3)), quat_normalize(rng.normal(size=batch + (4, 4))),
                     rng.uniform(0.5, 2, size=batch + (4, 3)))


def same_rotation(a, b, atol=1e-12) -> bool:
    return bool(np.all(np.minimum(np.abs(a - b).max(-1), np.abs(a + b).max(-1)) < atol))


def assert_pose_equal(a: LocalPose, b: LocalPose, atol=1e-12):
    assert np.allclose(a.translations, b.translations, atol=atol)
    assert np.allclose(a.scales, b.scales, atol=atol)
    assert same_rotation(a.rotations, b.rotations, atol=atol)


def test_weights_one_and_zero_reproduce_the_input(rng):
    a, b = random_pose(rng), random_pose(rng)
    assert_pose_equal(blend(skeleton(), [a, b], [1.0, 0.0]), a)
    assert_pose_equal(blend(skeleton(), [a, b], [0.0, 1.0]), b)
    assert_pose_equal(blend(skeleton(), [a], [1.0]), a)


def test_weights_are_renormalised(rng):
    a, b = random_pose(rng), random_pose(rng)
    assert_pose_equal(blend(skeleton(), [a, b], [3.0, 1.0]), blend(skeleton(), [a, b], [0.75, 0.25]))
    half = blend(skeleton(), [a, b], [1.0, 1.0])
    assert np.allclose(half.translations, (a.translations + b.translations) / 2)


def test_two_rotations_blend_halfway_across_the_hemisphere():
    sk = skeleton()
    a = LocalPose.rest(sk)
    b = LocalPose.rest(sk)
    a.rotations[:] = quat_z(0)
    b.rotations[:] = -quat_z(90)  # the other hemisphere, same rotation
    mixed = blend(sk, [a, b], [0.5, 0.5])
    assert same_rotation(mixed.rotations, np.tile(quat_z(45), (4, 1)))


def test_masks_leave_other_bones_alone(rng):
    sk = skeleton()
    run, wave = random_pose(rng), random_pose(rng)
    upper = np.array([0.0, 1.0, 1.0, 0.0])  # spine and head from the wave
    masks = np.stack([np.ones(4), upper])
    mixed = blend(sk, [run, wave], [1.0, 1.0], masks=masks)
    for bone in (0, 3):  # only the run weighs on these
        assert np.allclose(mixed.translations[bone], run.translations[bone])
        assert same_rotation(mixed.rotations[bone], run.rotations[bone])
    masks_only_wave = np.stack([1.0 - upper, upper])
    full = blend(sk, [run, wave], [1.0, 1.0], masks=masks_only_wave)
    assert np.allclose(full.translations[1:3], wave.translations[1:3])
    assert np.allclose(full.translations[[0, 3]], run.translations[[0, 3]])


def test_below_threshold_falls_back_to_rest(rng):
    sk = skeleton()
    a, b = random_pose(rng), random_pose(rng)
    rest = LocalPose.rest(sk)
    assert_pose_equal(blend(sk, [a, b], [0.0, 0.0]), rest)
    assert_pose_equal(blend(sk, [a, b], [1e-6, 1e-6], threshold=1e-4), rest)
    masks = np.array([[1.0, 0, 1, 1], [1.0, 0, 1, 1]])  # spine gets no weight at all
    mixed = blend(sk, [a, b], [0.5, 0.5], masks=masks)
    assert np.allclose(mixed.translations[1], sk.rest_translations[1])
    assert not np.allclose(mixed.translations[0], sk.rest_translations[0])


def test_batched_weights_equal_single_blends(rng):
    sk = skeleton()
    a, b = random_pose(rng, (3,)), random_pose(rng, (3,))
    weights = rng.random((3, 2))
    mixed = blend(sk, [a, b], weights)
    for i in range(3):
        assert_pose_equal(mixed[i], blend(sk, [a[i], b[i]], weights[i]))


def test_additive_of_the_reference_pose_is_identity(rng):
    sk = skeleton()
    base, reference = random_pose(rng), random_pose(rng)
    delta = make_additive(reference, reference)
    assert np.allclose(delta.translations, 0) and np.allclose(delta.scales, 1)
    assert same_rotation(delta.rotations, np.tile([0, 0, 0, 1.0], (4, 1)))
    layered = blend(sk, [base], [1.0], additive=[AdditiveLayer(reference, reference)])
    assert_pose_equal(layered, base)


def test_additive_layer_applies_the_difference_scaled_by_weight_and_mask(rng):
    sk = skeleton()
    base = random_pose(rng)
    reference = LocalPose.rest(sk)
    lifted = LocalPose.rest(sk)
    lifted.translations[2] += [0, 0, 0.3]
    lifted.rotations[2] = quat_multiply(reference.rotations[2], quat_z(40))
    full = blend(sk, [base], [1.0], additive=[AdditiveLayer(lifted, reference)])
    assert np.allclose(full.translations[2], base.translations[2] + [0, 0, 0.3])
    assert same_rotation(full.rotations[2], quat_multiply(base.rotations[2], quat_z(40)))
    half = blend(sk, [base], [1.0], additive=[AdditiveLayer(lifted, reference, weight=0.5)])
    assert same_rotation(half.rotations[2], quat_multiply(base.rotations[2], quat_z(20)))
    masked = blend(sk, [base], [1.0], additive=[AdditiveLayer(lifted, reference, mask=np.array([1.0, 1, 0, 1]))])
    assert_pose_equal(masked, base)


def test_overrides_replace_components_on_top(rng):
    sk = skeleton()
    base = random_pose(rng)
    aim = quat_z(75)
    out = blend(sk, [base], [1.0], overrides=[BoneOverride("head", rotation=aim)])
    assert same_rotation(out.rotations[2], aim)
    assert np.allclose(out.translations, base.translations)  # components left None keep the blend
    assert same_rotation(np.delete(out.rotations, 2, 0), np.delete(base.rotations, 2, 0))
    partial = blend(sk, [base], [1.0], overrides=[BoneOverride(2, translation=[1.0, 2, 3], scale=[2.0, 2, 2],
                                                                rotation=aim, weight=0.25)])
    assert np.allclose(partial.translations[2], base.translations[2] + ([1, 2, 3] - base.translations[2]) * 0.25)
    assert np.allclose(partial.scales[2], base.scales[2] + (2 - base.scales[2]) * 0.25)
    assert same_rotation(partial.rotations[2], slerp(base.rotations[2], aim, 0.25))
    only = blend(sk, [], [], overrides=[BoneOverride("leg", translation=[0.0, 0, 0])])
    assert np.allclose(only.translations[3], 0) and np.allclose(only.translations[:3], sk.rest_translations[:3])


def test_blend_does_not_modify_its_inputs(rng):
    sk = skeleton()
    a = random_pose(rng)
    kept = a.copy()
    blend(sk, [a], [1.0], overrides=[BoneOverride("hips", translation=[9.0, 9, 9])])
    assert np.array_equal(a.translations, kept.translations)


@pytest.mark.parametrize("count", [1, 2, 5])
def test_blended_rotations_are_normalised(rng, count):
    poses = [random_pose(rng) for _ in range(count)]
    mixed = blend(skeleton(), poses, rng.random(count) + 0.1)
    assert np.allclose(np.linalg.norm(mixed.rotations, axis=-1), 1.0)
