"""Skeleton ordering, to-root / final / bind poses (every code path), transforms and bounding spheres."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dragonfly_addon.core import (
    Geometry,
    LocalPose,
    Skeleton,
    animated_bounding_sphere,
    bind_pose,
    bone_spheres,
    bounding_sphere,
    final_poses,
    local_matrices,
    pose_palette,
    reorder_parent_first,
    rest_to_root,
    skin,
    to_root,
)
from dragonfly_addon.core import pose as pose_module
from dragonfly_addon.core.transforms import (
    compose,
    decompose,
    euler_to_quat,
    invert_affine,
    matrix3_to_quat,
    quat_conjugate,
    quat_multiply,
    quat_normalize,
    quat_rotate,
    quat_to_euler,
    quat_to_matrix3,
    slerp,
)

NO_TRIANGLES = np.zeros((0, 3), dtype=np.int64)


def random_skeleton(rng, count: int) -> Skeleton:
    parents = [-1] + [int(rng.integers(-1, i)) for i in range(1, count)]  # a forest, parents first
    return Skeleton([f"b{i}" for i in range(count)], np.array(parents), rest_translations=rng.normal(size=(count, 3)),
                    rest_rotations=quat_normalize(rng.normal(size=(count, 4))),
                    rest_scales=rng.uniform(0.5, 2, size=(count, 3)))


def random_pose(rng, count: int, batch=()) -> LocalPose:
    return LocalPose(rng.normal(size=batch + (count, 3)), quat_normalize(rng.normal(size=batch + (count, 4))),
                     rng.uniform(0.5, 2, size=batch + (count, 3)))


def naive_to_root(local: np.ndarray, parents) -> np.ndarray:
    out = np.empty_like(local)
    for i, p in enumerate(parents):
        out[..., i, :, :] = local[..., i, :, :] if p < 0 else out[..., p, :, :] @ local[..., i, :, :]
    return out


# --- skeleton ordering ----------------------------------------------------------------------------------------------

def test_reorder_parent_first_returns_a_valid_permutation(rng):
    parents = np.array([3, -1, 1, 1, 2, -1, 5])  # bone 0's parent (3) comes after it
    order = reorder_parent_first(parents)
    assert sorted(order.tolist()) == list(range(7))
    position = np.argsort(order)
    for old, parent in enumerate(parents):
        if parent >= 0:
            assert position[parent] < position[old]


def test_from_unordered_remaps_parents_and_arrays(rng):
    names = ["hand", "root", "arm", "spine"]
    parents = np.array([2, -1, 3, 1])
    translations = rng.normal(size=(4, 3))
    skeleton, order = Skeleton.from_unordered(names, parents, rest_translations=translations)
    assert skeleton.names == ["root", "spine", "arm", "hand"]
    assert skeleton.parents.tolist() == [-1, 0, 1, 2]
    assert np.array_equal(skeleton.rest_translations, translations[order])


def test_levels_and_depth():
    skeleton = Skeleton(["a", "b", "c", "d", "e"], np.array([-1, 0, 1, -1, 3]))
    assert skeleton.depth.tolist() == [0, 1, 2, 0, 1]
    assert [level.tolist() for level in skeleton.levels()] == [[0, 3], [1, 4], [2]]
    assert skeleton.index("d") == 3 and skeleton.children(0).tolist() == [1]


# --- to_root and friends --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("batch", [(), (1,), (3,), (pose_module.JUMP_MAX_BATCH + 1,), (2, 6)])
def test_to_root_matches_the_naive_loop_on_every_path(rng, batch):
    skeleton = random_skeleton(rng, 23)
    pose = random_pose(rng, 23, batch)
    local = local_matrices(pose)
    expected = naive_to_root(local, skeleton.parents)
    for got in (to_root(pose, skeleton), to_root(local, skeleton)):
        assert got.shape == batch + (23, 4, 4)
        assert np.allclose(got, expected, atol=1e-10)


def test_to_root_of_a_deep_chain(rng):
    skeleton = Skeleton([f"b{i}" for i in range(70)], np.arange(-1, 69), rest_translations=np.tile([0, 0, 1.0],
                                                                                                     (70, 1)))
    pose = random_pose(rng, 70, (2,))
    expected = naive_to_root(local_matrices(pose), skeleton.parents)
    assert np.allclose(to_root(pose, skeleton), expected, atol=1e-9)
    assert np.allclose(to_root(pose[0], skeleton), expected[0], atol=1e-9)


def test_rest_final_pose_is_identity_and_bind_pose_is_rest(rng):
    skeleton = random_skeleton(rng, 9)
    rest = rest_to_root(skeleton)
    assert np.allclose(final_poses(rest, skeleton), np.eye(4), atol=1e-12)
    assert np.allclose(bind_pose(skeleton), rest, atol=1e-12)
    assert np.allclose(pose_palette(LocalPose.rest(skeleton), skeleton), np.eye(4), atol=1e-12)
    explicit = Skeleton(skeleton.names, skeleton.parents, inverse_bind=np.linalg.inv(rest))
    assert np.allclose(final_poses(rest, explicit.inverse_bind), np.eye(4), atol=1e-12)


def test_final_poses_is_to_root_times_inverse_bind(rng):
    skeleton = random_skeleton(rng, 5)
    model = to_root(random_pose(rng, 5, (3,)), skeleton)
    assert np.allclose(final_poses(model, skeleton), model @ skeleton.inverse_bind)


def test_empty_skeleton():
    skeleton = Skeleton([], np.zeros(0, dtype=int))
    assert to_root(LocalPose.rest(skeleton), skeleton).shape == (0, 4, 4)


# --- transforms -----------------------------------------------------------------------------------------------------

quaternions = st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(
    lambda q: np.linalg.norm(q) > 1e-3)


@settings(max_examples=60, deadline=None)
@given(quaternions, quaternions, st.floats(0, 1))
def test_rotation_helpers_keep_quaternions_normalised(a, b, t):
    a, b = quat_normalize(np.array(a)), quat_normalize(np.array(b))
    for q in (quat_multiply(a, b), slerp(a, b, t), matrix3_to_quat(quat_to_matrix3(a))):
        assert abs(np.linalg.norm(q) - 1) < 1e-12
    back = matrix3_to_quat(quat_to_matrix3(a))
    assert min(np.abs(back - a).max(), np.abs(back + a).max()) < 1e-9
    v = np.array([0.3, -1.2, 2.0])
    assert np.allclose(quat_rotate(a, v), quat_to_matrix3(a) @ v)
    assert np.allclose(quat_multiply(a, quat_conjugate(a)), [0, 0, 0, 1])


def test_compose_decompose_and_invert(rng):
    t, r, s = rng.normal(size=(10, 3)), quat_normalize(rng.normal(size=(10, 4))), rng.uniform(0.2, 3, (10, 3))
    m = compose(t, r, s)
    assert np.allclose(m[:, :3, :3], quat_to_matrix3(r) * s[:, None, :])
    t2, r2, s2 = decompose(m)
    assert np.allclose(t2, t) and np.allclose(s2, s) and np.allclose(compose(t2, r2, s2), m)
    assert np.allclose(invert_affine(m) @ m, np.eye(4), atol=1e-12)
    assert compose(t[0], r, s[0]).shape == (10, 4, 4)  # broadcasting


@pytest.mark.parametrize("order", ["XYZ", "ZXY", "YZX", "XZY", "ZYX", "YXZ"])
def test_euler_round_trip(rng, order):
    angles = rng.uniform(-1.2, 1.2, size=(20, 3))
    q = euler_to_quat(angles, order)
    assert np.allclose(quat_to_euler(q, order), angles, atol=1e-9)


# --- bounding spheres -----------------------------------------------------------------------------------------------

def test_bounding_sphere_contains_every_point(rng):
    points = rng.normal(size=(4, 500, 3)) * [1, 3, 0.5]
    center, radius = bounding_sphere(points)
    assert center.shape == (4, 3) and radius.shape == (4,)
    distance = np.linalg.norm(points - center[:, None], axis=-1)
    assert (distance <= radius[:, None] + 1e-12).all()
    single = bounding_sphere(np.array([[1.0, 2, 3]]))
    assert np.allclose(single[0], [1, 2, 3]) and single[1] == 0


def test_rest_and_animated_spheres_contain_the_skinned_mesh(rng):
    skeleton = random_skeleton(rng, 8)
    count = 400
    joints = rng.integers(0, 8, size=(count, 4))
    weights = rng.random((count, 4))
    weights[:20] = 0  # unweighted vertices stay at rest
    geometry = Geometry(rng.normal(size=(count, 3)), NO_TRIANGLES, joints=joints, weights=weights)
    center, radius = bounding_sphere(geometry.positions)
    assert (np.linalg.norm(geometry.positions - center, axis=1) <= radius + 1e-12).all()
    centers, radii = bone_spheres(geometry.positions, joints, geometry.normalized_weights(), 8,
                                  skeleton.inverse_bind)
    palettes = pose_palette(random_pose(rng, 8, (5,)), skeleton)
    skinned, _ = skin(palettes, geometry)
    for b in range(5):
        c, r = animated_bounding_sphere(palettes[b], centers, radii, rest_points=geometry.positions[:20])
        assert (np.linalg.norm(skinned[b] - c, axis=1) <= r + 1e-9).all()
        c2, r2 = bounding_sphere(skinned[b])
        assert (np.linalg.norm(skinned[b] - c2, axis=1) <= r2 + 1e-12).all()
    c, r = animated_bounding_sphere(palettes, centers, radii, rest_points=geometry.positions[:20])
    assert c.shape == (5, 3)
    assert (np.linalg.norm(skinned - c[:, None], axis=-1) <= r[:, None] + 1e-9).all()


def test_bone_sphere_of_an_unused_bone_is_marked(rng):
    skeleton = random_skeleton(rng, 3)
    geometry = Geometry(rng.normal(size=(10, 3)), NO_TRIANGLES, joints=np.zeros((10, 4), dtype=int),
                        weights=np.tile([1.0, 0, 0, 0], (10, 1)))
    _, radii = bone_spheres(geometry.positions, geometry.joints, geometry.weights, 3, skeleton.inverse_bind)
    assert radii[0] >= 0 and (radii[1:] == -1).all()


def test_fused_palettes_equal_the_separate_jobs(rng):
    from dragonfly_addon.core import Channel, Take, Track, sample, sample_palette

    skeleton = random_skeleton(rng, 30)
    times = np.linspace(0, 2, 12)
    take = Take("t", [Track(name, translation=Channel(times, rng.normal(size=(12, 3))),
                            rotation=Channel(times, quat_normalize(rng.normal(size=(12, 4)))))
                      for name in skeleton.names[::2]])
    chunk = pose_module.CHUNK_BONES // 30
    offsets = rng.uniform(0, 2, 3 * chunk + 5)  # several chunks, the last one partial
    for step in range(4):  # forward playback: each chunk keeps its own key cache
        t = offsets + step * 0.01
        expected = final_poses(to_root(sample(take, skeleton, t), skeleton), skeleton)
        assert np.allclose(sample_palette(take, skeleton, t), expected, atol=1e-12)
        pose = sample(take, skeleton, t)
        assert np.allclose(pose_palette(pose, skeleton), expected, atol=1e-12)
    for t in (0.7, np.array([0.1, 0.2]), rng.uniform(0, 2, (2, 3))):
        expected = final_poses(to_root(sample(take, skeleton, t), skeleton), skeleton)
        got = sample_palette(take, skeleton, t)
        assert got.shape == np.shape(t) + (30, 4, 4) and np.allclose(got, expected, atol=1e-12)


def test_crowd_chunks_on_worker_threads_equal_one_thread(rng, monkeypatch):
    skeleton = random_skeleton(rng, 40)
    count = (pose_module.THREAD_MIN_CHUNKS + 1) * (pose_module.CHUNK_BONES // 40)
    pose = random_pose(rng, 40, (count,))
    threaded = pose_palette(pose, skeleton)
    monkeypatch.setenv("DRAGONFLY_THREADS", "1")
    assert np.array_equal(pose_palette(pose, skeleton), threaded)
    assert np.allclose(threaded, naive_to_root(local_matrices(pose), skeleton.parents) @ skeleton.inverse_bind,
                       atol=1e-10)


def test_to_root_broadcasts_pose_components(rng):
    skeleton = random_skeleton(rng, 6)
    pose = random_pose(rng, 6, (3,))
    mixed = LocalPose(pose.translations, pose.rotations[0], pose.scales[0])  # rotations/scales shared
    expected = naive_to_root(local_matrices(mixed), skeleton.parents)
    assert expected.shape == (3, 6, 4, 4)
    assert np.allclose(to_root(mixed, skeleton), expected, atol=1e-10)


def test_fused_palettes_of_a_fully_keyed_take(rng):
    """Every channel of every bone on one time base: the crowd path reads key rows component-major."""
    from dragonfly_addon.core import Channel, Take, Track, compile_take, sample, sample_palette

    skeleton = random_skeleton(rng, 20)
    times = np.linspace(0, 1, 7)
    take = Take("baked", [Track(name, translation=Channel(times, rng.normal(size=(7, 3))),
                                rotation=Channel(times, quat_normalize(rng.normal(size=(7, 4)))),
                                scale=Channel(times, rng.uniform(0.5, 2, size=(7, 3))))
                          for name in skeleton.names])
    assert compile_take(take, skeleton).sample_components(np.array([0.5])) is not None
    offsets = rng.uniform(0, 1, 2 * pose_module.CHUNK_BONES // 20 + 3)
    for step in range(3):
        t = offsets + step * 0.02
        expected = final_poses(to_root(sample(take, skeleton, t), skeleton), skeleton)
        assert np.allclose(sample_palette(take, skeleton, t), expected, atol=1e-12)
