"""Regressions found by the format and fuzz work: each once escaped as the wrong error or a false refusal."""

import numpy as np
import pytest

from dragonfly_addon.core import DragonflyValidationError, Geometry, Skeleton


def test_geometry_with_no_vertices_builds():
    geometry = Geometry(positions=np.zeros((0, 3)), indices=np.zeros((0, 3), int), normals=np.zeros((0, 3)))
    assert geometry.vertex_count == 0 and geometry.triangle_count == 0


def test_non_finite_position_in_geometry_names_the_vertex():
    positions = np.zeros((3, 3))
    positions[2, 1] = np.nan
    with pytest.raises(DragonflyValidationError, match="vertex 2"):
        Geometry(positions=positions, indices=np.zeros((0, 3), int))


def test_long_scaled_chain_survives_its_own_inverse_bind():
    # 300 bones with scales in [0.5, 2]: the computed inverse binds are tiny-determinant but well conditioned,
    # so rebuilding the skeleton from them (as a file load does) must not call them singular.
    count = 300
    rng = np.random.default_rng(1)
    skeleton = Skeleton([f"b{i}" for i in range(count)], np.arange(-1, count - 1),
                        rest_translations=np.tile([0.0, 1.0, 0.0], (count, 1)),
                        rest_scales=rng.uniform(0.5, 2.0, (count, 3)))
    assert np.abs(np.linalg.det(skeleton.inverse_bind[:, :3, :3])).min() < 1e-12
    again = Skeleton(skeleton.names, skeleton.parents, skeleton.rest_translations, skeleton.rest_rotations,
                     skeleton.rest_scales, skeleton.inverse_bind)
    np.testing.assert_array_equal(again.inverse_bind, skeleton.inverse_bind)


def test_really_singular_inverse_bind_is_still_refused():
    with pytest.raises(DragonflyValidationError, match="'flat'.*singular"):
        Skeleton(["flat"], [-1], inverse_bind=np.diag([1.0, 1.0, 0.0, 1.0])[None])
