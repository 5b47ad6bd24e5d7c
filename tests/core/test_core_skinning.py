"""Skinning by hand-computed cases, against a straightforward reference, and by invariants (hypothesis)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dragonfly_addon.core import (
    Geometry,
    LocalPose,
    Skeleton,
    final_poses,
    skin,
    to_root,
)
from dragonfly_addon.core import skinning as skinning_module
from dragonfly_addon.core.model import ZERO_WEIGHT_SUM
from dragonfly_addon.core.transforms import compose, quat_normalize

NO_TRIANGLES = np.zeros((0, 3), dtype=np.int64)
S = math.sqrt(0.5)


def quat_z(degrees: float) -> np.ndarray:
    half = math.radians(degrees) / 2
    return np.array([0.0, 0.0, math.sin(half), math.cos(half)])


def arm() -> Skeleton:
    """Upper arm at the origin, forearm (elbow) 1 along +x."""
    return Skeleton(["upper", "fore"], np.array([-1, 0]), rest_translations=np.array([[0.0, 0, 0], [1.0, 0, 0]]))


def arm_palette(elbow_degrees: float) -> np.ndarray:
    skeleton = arm()
    pose = LocalPose.rest(skeleton)
    pose.rotations[1] = quat_z(elbow_degrees)
    return final_poses(to_root(pose, skeleton), skeleton)


def arm_geometry() -> Geometry:
    positions = np.array([[0.5, 0, 0], [2.0, 0, 0], [1.0, 0, 0], [1.5, 0, 0], [1.5, 0.2, 0.3]])
    normals = np.tile([0.0, 1.0, 0.0], (5, 1))
    joints = np.array([[0, 0, 0, 0], [1, 0, 0, 0], [0, 1, 0, 0], [0, 1, 0, 0], [1, 0, 0, 0]])
    weights = np.array([[1.0, 0, 0, 0], [1, 0, 0, 0], [0.5, 0.5, 0, 0], [0.5, 0.5, 0, 0], [1, 0, 0, 0]])
    return Geometry(positions, NO_TRIANGLES, normals=normals, joints=joints, weights=weights)


def reference_lbs(palette, positions, normals, joints, weights):
    """Per-vertex, per-influence reference (explicit weighted sum of the transformed points)."""
    total = weights.sum(axis=-1, keepdims=True)
    unweighted = total[:, 0] <= ZERO_WEIGHT_SUM
    w = np.where(total > ZERO_WEIGHT_SUM, weights / np.where(total > 0, total, 1), 0)
    mats = palette[..., joints, :, :]  # (..., V, K, 4, 4)
    hom = np.concatenate([positions, np.ones((len(positions), 1))], axis=1)
    moved = np.einsum("...vkij,vj->...vki", mats, hom)[..., :3]
    out_p = np.einsum("...vki,vk->...vi", moved, w)
    out_p[..., unweighted, :] = positions[unweighted]
    out_n = np.einsum("...vkij,vj,vk->...vi", mats[..., :3, :3], normals, w)
    out_n[..., unweighted, :] = normals[unweighted]
    out_n /= np.linalg.norm(out_n, axis=-1, keepdims=True)
    return out_p, out_n


def random_palette(rng, shape=(), bones=6, scale=False):
    q = quat_normalize(rng.normal(size=shape + (bones, 4)))
    s = rng.uniform(0.5, 2.0, size=shape + (bones, 3)) if scale else np.ones(shape + (bones, 3))
    return compose(rng.normal(size=shape + (bones, 3)), q, s)


def random_geometry(rng, count, bones=6, influences=4):
    joints = rng.integers(0, bones, size=(count, influences))
    weights = rng.random((count, influences))
    extra = {}
    if influences > 4:
        extra = {"extra_joints": joints[:, 4:], "extra_weights": weights[:, 4:]}
    return Geometry(rng.normal(size=(count, 3)), NO_TRIANGLES, normals=rng.normal(size=(count, 3)),
                    joints=joints[:, :4], weights=weights[:, :4], **extra)


# --- hand-computed ------------------------------------------------------------------------------------------------

def test_two_bone_arm_elbow_at_90_degrees_exact_positions_and_normals():
    positions, normals = skin(arm_palette(90.0), arm_geometry())
    expected = np.array([
        [0.5, 0, 0],        # upper arm only: unmoved
        [1.0, 1.0, 0],      # forearm tip: 1 past the elbow, now pointing +y
        [1.0, 0, 0],        # the elbow itself, half and half: both bones agree
        [1.25, 0.25, 0],    # halfway along: the average of (1.5, 0, 0) and (1, 0.5, 0)
        [0.8, 0.5, 0.3],    # forearm only, off axis: (0.5, 0.2) about the elbow turned 90 degrees
    ])
    assert np.allclose(positions, expected, atol=1e-12)
    assert np.allclose(normals[0], [0, 1, 0], atol=1e-12)
    assert np.allclose(normals[1], [-1, 0, 0], atol=1e-12)
    assert np.allclose(normals[2], [-S, S, 0], atol=1e-12)  # (I + Rz90) / 2 applied to +y, renormalised


def test_two_bone_arm_dual_quaternion_rotates_the_blend_about_the_elbow():
    positions, normals = skin(arm_palette(90.0), arm_geometry(), method="dual_quaternion")
    # the 50/50 vertex at (1.5, 0, 0) turns 45 degrees about the elbow instead of cutting the corner
    assert np.allclose(positions[3], [1 + 0.5 * S, 0.5 * S, 0], atol=1e-12)
    assert np.allclose(positions[[0, 1, 2, 4]], [[0.5, 0, 0], [1, 1, 0], [1, 0, 0], [0.8, 0.5, 0.3]], atol=1e-12)
    assert np.allclose(normals[3], [-S, S, 0], atol=1e-12)


def test_identity_pose_leaves_the_rest_mesh_untouched(rng):
    skeleton = Skeleton(["a", "b", "c"], np.array([-1, 0, 1]), rest_translations=rng.normal(size=(3, 3)),
                        rest_rotations=quat_normalize(rng.normal(size=(3, 4))))
    palette = final_poses(to_root(LocalPose.rest(skeleton), skeleton), skeleton)
    geometry = random_geometry(rng, 50, bones=3)
    for method in ("linear", "dual_quaternion"):
        positions, normals = skin(palette, geometry, method=method)
        assert np.allclose(positions, geometry.positions, atol=1e-12)
        assert np.allclose(normals, geometry.normals / np.linalg.norm(geometry.normals, axis=1, keepdims=True),
                           atol=1e-12)


def test_three_level_chain_each_bone_turned_90_degrees():
    skeleton = Skeleton(["a", "b", "c"], np.array([-1, 0, 1]),
                        rest_translations=np.array([[0.0, 0, 0], [1, 0, 0], [1, 0, 0]]))
    pose = LocalPose.rest(skeleton)
    pose.rotations[:] = quat_z(90.0)
    model = to_root(pose, skeleton)
    assert np.allclose(model[:, :3, 3], [[0, 0, 0], [0, 1, 0], [-1, 1, 0]], atol=1e-12)
    assert np.allclose(model[2, :3, :3], [[0, 1, 0], [-1, 0, 0], [0, 0, 1]], atol=1e-12)  # 270 degrees
    geometry = Geometry(np.array([[3.0, 0, 0], [1.5, 0, 0], [0.5, 0.5, 0]]), NO_TRIANGLES,
                        joints=np.array([[2, 0, 0, 0], [1, 0, 0, 0], [0, 0, 0, 0]]),
                        weights=np.array([[1.0, 0, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0]]))
    positions, normals = skin(final_poses(model, skeleton), geometry)
    assert normals is None
    assert np.allclose(positions, [[-1, 0, 0], [-0.5, 1, 0], [-0.5, 0.5, 0]], atol=1e-12)


# --- weights rule -----------------------------------------------------------------------------------------------

def test_weights_not_summing_to_one_deform_as_if_normalised(rng):
    geometry = random_geometry(rng, 40)
    given_weights = geometry.weights * rng.uniform(0.185, 3.0, size=(40, 1))  # CesiumMan has sums down to 0.185
    scaled = Geometry(geometry.positions, NO_TRIANGLES, normals=geometry.normals, joints=geometry.joints,
                      weights=given_weights)
    palette = random_palette(rng)
    a = skin(palette, geometry)
    b = skin(palette, scaled)
    assert np.allclose(a[0], b[0], atol=1e-12) and np.allclose(a[1], b[1], atol=1e-12)
    assert np.array_equal(scaled.weights, given_weights)  # stored exactly as given
    sums = scaled.normalized_weights().sum(axis=1)
    assert np.allclose(sums, 1.0)


def test_zero_weight_vertices_keep_their_rest_position(rng):
    geometry = random_geometry(rng, 30)
    weights = geometry.weights.copy()
    weights[::3] = 0.0
    weights[1] = ZERO_WEIGHT_SUM / 8  # below the threshold: also unweighted
    zero = Geometry(geometry.positions, NO_TRIANGLES, normals=geometry.normals, joints=geometry.joints,
                    weights=weights)
    palette = random_palette(rng, scale=True)
    for dtype in (np.float64, np.float32):
        positions, normals = skin(palette, zero, dtype=dtype)
        fixed = np.zeros(30, dtype=bool)
        fixed[::3] = True
        fixed[1] = True
        assert np.allclose(positions[fixed], geometry.positions[fixed], atol=1e-6)
        rest_normals = geometry.normals[fixed] / np.linalg.norm(geometry.normals[fixed], axis=1, keepdims=True)
        assert np.allclose(normals[fixed], rest_normals, atol=1e-6)
        assert not np.allclose(positions[~fixed], geometry.positions[~fixed], atol=1e-3)
        assert (zero.normalized_weights()[fixed] == 0).all()


def test_extra_influences_beyond_four_are_used(rng):
    geometry = random_geometry(rng, 25, influences=8)
    palette = random_palette(rng, scale=True)
    joints, weights = geometry.all_influences()
    expected = reference_lbs(palette, geometry.positions, geometry.normals, joints, weights)
    got = skin(palette, geometry)
    assert np.allclose(got[0], expected[0], atol=1e-12) and np.allclose(got[1], expected[1], atol=1e-12)


# --- against the reference, every code path ------------------------------------------------------------------------

@pytest.mark.parametrize("count", [1, 7, 1000, skinning_module.BLOCK_VERTICES + 3, 3 * skinning_module.BLOCK_VERTICES])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_linear_matches_the_reference(rng, count, dtype):
    geometry = random_geometry(rng, count)
    palette = random_palette(rng, scale=True)
    expected = reference_lbs(palette, geometry.positions, geometry.normals, geometry.joints, geometry.weights)
    positions, normals = skin(palette, geometry, dtype=dtype)
    assert positions.dtype == dtype and normals.dtype == dtype and positions.shape == (count, 3)
    tolerance = 1e-11 if dtype == np.float64 else 2e-4
    assert np.allclose(positions, expected[0], atol=tolerance * 10)
    assert np.allclose(normals, expected[1], atol=tolerance * 10)


def test_threaded_and_single_thread_results_are_identical(rng):
    geometry = random_geometry(rng, 3 * skinning_module.BLOCK_VERTICES + 11)
    palette = random_palette(rng, scale=True)
    for dtype in (np.float64, np.float32):
        a = skin(palette, geometry, dtype=dtype, threads=1)
        b = skin(palette, geometry, dtype=dtype, threads=4)
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_arrays_instead_of_geometry_and_plan_follows_replaced_arrays(rng):
    geometry = random_geometry(rng, 20)
    palette = random_palette(rng)
    a = skin(palette, geometry)
    b = skin(palette, positions=geometry.positions, normals=geometry.normals, joints=geometry.joints,
             weights=geometry.weights)
    assert np.allclose(a[0], b[0]) and np.allclose(a[1], b[1])
    no_normals = skin(palette, positions=geometry.positions, joints=geometry.joints, weights=geometry.weights)
    assert no_normals[1] is None and np.allclose(no_normals[0], a[0])
    geometry.positions = geometry.positions + 1.0  # replacing an array invalidates the cached plan
    c = skin(palette, geometry)
    moved = reference_lbs(palette, geometry.positions, geometry.normals, geometry.joints, geometry.weights)
    assert np.allclose(c[0], moved[0], atol=1e-12)


@pytest.mark.parametrize("method", ["linear", "dual_quaternion"])
def test_batched_palettes_equal_a_loop_of_single_calls(rng, method):
    geometry = random_geometry(rng, 300)
    palettes = random_palette(rng, shape=(2, 3))
    positions, normals = skin(palettes, geometry, method=method)
    assert positions.shape == (2, 3, 300, 3)
    for index in np.ndindex(2, 3):
        single = skin(palettes[index], geometry, method=method)
        assert np.allclose(positions[index], single[0], atol=1e-12)
        assert np.allclose(normals[index], single[1], atol=1e-12)


def test_many_small_batches_and_many_large_batches_match_the_reference(rng):
    for count, batch in ((5, 5000), (skinning_module.BLOCK_VERTICES + 1, 3)):
        geometry = random_geometry(rng, count)
        palettes = random_palette(rng, shape=(batch,), scale=True)
        expected = reference_lbs(palettes, geometry.positions, geometry.normals, geometry.joints, geometry.weights)
        got = skin(palettes, geometry)
        assert np.allclose(got[0], expected[0], atol=1e-10) and np.allclose(got[1], expected[1], atol=1e-10)


def test_blend_matrices_is_the_weighted_sum(rng):
    palette = random_palette(rng, scale=True)
    geometry = random_geometry(rng, 10)
    w = geometry.normalized_weights()
    unweighted = np.zeros(10, dtype=bool)
    unweighted[4] = True
    blended = skinning_module.blend_matrices(palette, geometry.joints, w, unweighted)
    expected = np.einsum("vk,vkij->vij", w, palette[geometry.joints][:, :, :3, :])
    expected[4] = np.eye(3, 4)
    assert np.allclose(blended, expected, atol=1e-13)


# --- invariants ---------------------------------------------------------------------------------------------------

finite = st.floats(-10, 10, allow_nan=False, allow_infinity=False)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(finite, finite, finite), min_size=1, max_size=30), st.integers(0, 2**32 - 1))
def test_rigid_single_bone_mesh_equals_applying_the_matrix(points, seed):
    rng = np.random.default_rng(seed)
    palette = random_palette(rng, bones=3)
    positions = np.array(points)
    count = len(positions)
    bone = int(rng.integers(0, 3))
    normals = rng.normal(size=(count, 3))
    joints = np.zeros((count, 4), dtype=int)
    joints[:, 0] = bone
    joints[:, 1:] = rng.integers(0, 3, size=(count, 3))  # other slots carry zero weight
    weights = np.zeros((count, 4))
    weights[:, 0] = rng.uniform(0.01, 5.0, size=count)
    geometry = Geometry(positions, NO_TRIANGLES, normals=normals, joints=joints, weights=weights)
    matrix = palette[bone]
    expected = positions @ matrix[:3, :3].T + matrix[:3, 3]
    expected_n = normals @ matrix[:3, :3].T
    expected_n /= np.linalg.norm(expected_n, axis=1, keepdims=True)
    for method in ("linear", "dual_quaternion"):
        got, got_n = skin(palette, geometry, method=method)
        assert np.allclose(got, expected, atol=1e-9)
        assert np.allclose(got_n, expected_n, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 60), st.integers(0, 2**32 - 1))
def test_dual_quaternion_equals_linear_for_a_single_influence(count, seed):
    rng = np.random.default_rng(seed)
    palette = random_palette(rng, bones=5)  # rigid palettes: DQS and LBS then agree exactly
    joints = rng.integers(0, 5, size=(count, 4))
    weights = np.zeros((count, 4))
    weights[np.arange(count), rng.integers(0, 4, size=count)] = rng.uniform(0.1, 2.0, size=count)
    geometry = Geometry(rng.normal(size=(count, 3)), NO_TRIANGLES, normals=rng.normal(size=(count, 3)),
                        joints=joints, weights=weights)
    linear = skin(palette, geometry)
    dual = skin(palette, geometry, method="dual_quaternion")
    assert np.allclose(linear[0], dual[0], atol=1e-9) and np.allclose(linear[1], dual[1], atol=1e-9)


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 40), st.integers(1, 4), st.integers(0, 2**32 - 1))
def test_batched_call_equals_loop_of_single_calls(count, batch, seed):
    rng = np.random.default_rng(seed)
    geometry = random_geometry(rng, count)
    palettes = random_palette(rng, shape=(batch,), scale=True)
    positions, normals = skin(palettes, geometry)
    for b in range(batch):
        single = skin(palettes[b], geometry)
        assert np.allclose(positions[b], single[0], atol=1e-12)
        assert np.allclose(normals[b], single[1], atol=1e-12)
