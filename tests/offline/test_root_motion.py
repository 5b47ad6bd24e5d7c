"""Root motion (core.offline.root_motion): extract + apply gives the take back; the in-place root stays put."""

from __future__ import annotations

import numpy as np
import pytest
from test_retarget import cmu, humanoid, wobble_take

from dragonfly_addon.core import sample, to_root
from dragonfly_addon.core.errors import DragonflyValidationError
from dragonfly_addon.core.offline import apply_root_motion, extract_root_motion
from dragonfly_addon.core.offline.retarget import key_times


def test_cmu_extract_then_apply_reproduces_the_take():
    model = cmu("01_01.bvh")
    skeleton, take = model.skeleton, model.takes[0]
    in_place, motion = extract_root_motion(take, skeleton, "Hips", up="y")
    assert take.track("Hips") is not in_place.track("Hips")  # the source take is untouched
    times = key_times(take)
    back = apply_root_motion(in_place, skeleton, motion)
    np.testing.assert_allclose(to_root(sample(back, skeleton, times), skeleton),
                               to_root(sample(take, skeleton, times), skeleton), atol=1e-9)
    hips = to_root(sample(in_place, skeleton, times), skeleton)[:, skeleton.index("Hips")]
    rest = skeleton.rest_to_root()[skeleton.index("Hips"), :3, 3]
    np.testing.assert_allclose(hips[:, [0, 2], 3], np.broadcast_to(rest[[0, 2]], (len(times), 2)), atol=1e-9)
    travelled = motion.track.translation.values
    assert np.ptp(travelled[:, 0]) + np.ptp(travelled[:, 2]) > 10.0  # the walk really went somewhere
    np.testing.assert_allclose(travelled[:, 1], 0.0, atol=1e-12)


def test_translation_only_and_a_root_below_a_parent():
    skeleton = humanoid()
    take = wobble_take(skeleton)
    times = key_times(take)
    for root, kwargs in (("hip", {"rotation": "none", "translation_axes": "xz", "up": "y"}),
                         ("abdomen", {"up": "y"})):
        in_place, motion = extract_root_motion(take, skeleton, root, **kwargs)
        back = apply_root_motion(in_place, skeleton, motion)
        np.testing.assert_allclose(to_root(sample(back, skeleton, times), skeleton),
                                   to_root(sample(take, skeleton, times), skeleton), atol=1e-9)
    np.testing.assert_allclose(motion.track.rotation.values[:, [0, 2]], 0.0, atol=1e-12)  # yaw only


def test_bad_arguments_are_refused():
    skeleton = humanoid()
    take = wobble_take(skeleton)
    with pytest.raises(DragonflyValidationError, match="unknown bone 'nope'"):
        extract_root_motion(take, skeleton, "nope")
    with pytest.raises(DragonflyValidationError, match="rotation must be"):
        extract_root_motion(take, skeleton, "hip", rotation="roll")
    with pytest.raises(DragonflyValidationError, match="unknown axes"):
        extract_root_motion(take, skeleton, "hip", translation_axes="xw")
