"""Bone picking: ray against posed capsules, nearest hit, misses, hidden bones, posed skeletons."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dragonfly_addon.core import DragonflyValidationError, Skeleton, to_root
from dragonfly_addon.core.picking import bone_segments, pick, ray_capsule_distance
from dragonfly_addon.core.pose import rest_to_root
from dragonfly_addon.core.sampling import LocalPose
from dragonfly_addon.core.transforms import euler_to_quat


def chain() -> Skeleton:
    # root at origin, spine up 1, arm up 1 more, hand 0.5 more (all along +Y)
    return Skeleton(["root", "spine", "arm", "hand"], np.array([-1, 0, 1, 2]),
                    rest_translations=np.array([[0, 0, 0], [0, 1, 0], [0, 1, 0], [0, 0.5, 0.0]]))


def test_segments_follow_children_and_leaves_continue():
    skeleton = chain()
    heads, tails, radii = bone_segments(rest_to_root(skeleton), skeleton)
    assert np.allclose(heads[:, 1], [0, 1, 2, 2.5])
    assert np.allclose(tails[:, 1], [1, 2, 2.5, 2.75])
    assert np.allclose(radii[:3], [0.1, 0.1, 0.05])


def test_pick_hits_the_bone_the_ray_crosses():
    skeleton = chain()
    pose = rest_to_root(skeleton)
    bone, distance = pick([-5, 1.5, 0], [1, 0, 0], pose, skeleton)
    assert skeleton.names[bone] == "spine"
    assert distance == pytest.approx(5 - 0.1)
    bone, _ = pick([0, 2.2, -3], [0, 0, 2], pose, skeleton)
    assert skeleton.names[bone] == "arm"


def test_pick_misses_return_minus_one():
    skeleton = chain()
    assert pick([-5, 1.5, 0], [-1, 0, 0], rest_to_root(skeleton), skeleton) == (-1, float("inf"))
    assert pick([-5, 10, 0], [1, 0, 0], rest_to_root(skeleton), skeleton)[0] == -1


def test_nearest_of_several_hits():
    # two parallel bones, the ray passes through both: the nearer one wins
    skeleton = Skeleton(["a", "b"], np.array([-1, -1]), rest_translations=np.array([[0, 0, 0], [0, 0, 2.0]]))
    tails = np.array([[1.0, 0, 0], [1.0, 0, 0]])
    pose = rest_to_root(skeleton)
    assert pick([0.5, 0, -5], [0, 0, 1], pose, skeleton, tails=tails)[0] == 0
    assert pick([0.5, 0, 5], [0, 0, -1], pose, skeleton, tails=tails)[0] == 1
    visible = np.array([False, True])
    assert pick([0.5, 0, -5], [0, 0, 1], pose, skeleton, tails=tails, visible=visible)[0] == 1


def test_pick_uses_the_posed_skeleton():
    skeleton = chain()
    local = LocalPose.rest(skeleton)
    local.rotations[1] = euler_to_quat(np.array([0, 0, np.pi / 2]))  # spine turns to point along -X
    posed = to_root(local, skeleton)
    bone, _ = pick([-0.5, 1.0, -3], [0, 0, 1], posed, skeleton)
    assert skeleton.names[bone] == "spine"
    assert pick([0, 1.5, -3], [0, 0, 1], posed, skeleton)[0] != 1  # nothing of the spine there any more


def test_origin_inside_a_capsule_is_distance_zero():
    skeleton = chain()
    bone, distance = pick([0, 0.5, 0], [1, 0, 0], rest_to_root(skeleton), skeleton)
    assert (bone, distance) == (0, 0.0)


def test_caps_are_hit_end_on():
    d = ray_capsule_distance(np.array([0, -5.0, 0]), np.array([0, 1.0, 0]), np.array([[0, 0, 0.0]]),
                             np.array([[0, 1.0, 0]]), np.array([0.25]))
    assert d[0] == pytest.approx(4.75)


@settings(max_examples=50, deadline=None)
@given(st.floats(-0.5, 0.5), st.floats(0.05, 0.95), st.floats(0.2, 2.0))
def test_capsule_distance_matches_sampling(offset, along, radius):
    # a ray perpendicular to a unit segment along X: exact entry distance sqrt(r^2 - offset^2) from the axis
    heads, tails = np.array([[0, 0, 0.0]]), np.array([[1.0, 0, 0]])
    distance = ray_capsule_distance(np.array([along, offset, -10.0]), np.array([0, 0, 1.0]), heads, tails,
                                    np.array([radius]))[0]
    if abs(offset) > radius:
        assert distance == np.inf
    else:
        assert distance == pytest.approx(10.0 - np.sqrt(radius ** 2 - offset ** 2))


def test_bad_input_is_refused():
    skeleton = chain()
    pose = rest_to_root(skeleton)
    with pytest.raises(DragonflyValidationError, match="direction is zero"):
        pick([0, 0, 0], [0, 0, 0], pose, skeleton)
    with pytest.raises(DragonflyValidationError, match="not finite"):
        pick([np.nan, 0, 0], [0, 0, 1], pose, skeleton)
    with pytest.raises(DragonflyValidationError, match="to_root expected"):
        pick([0, 0, 0], [0, 0, 1], pose[:2], skeleton)
    with pytest.raises(DragonflyValidationError, match="tails expected"):
        pick([0, 0, 0], [0, 0, 1], pose, skeleton, tails=np.zeros((2, 3)))


def test_many_bones_vectorised():
    rng = np.random.default_rng(3)
    count = 200
    skeleton = Skeleton([f"b{i}" for i in range(count)], np.full(count, -1),
                        rest_translations=rng.uniform(-10, 10, (count, 3)))
    pose = rest_to_root(skeleton)
    tails = np.tile([0, 1.0, 0], (count, 1))
    target = 17
    head = pose[target, :3, 3]
    origin = head + np.array([0, 0.5, -50])
    bone, distance = pick(origin, [0, 0, 1], pose, skeleton, tails=tails)
    # the hit may be another bone in front, but never farther than the target's surface
    assert bone >= 0 and distance <= 50
