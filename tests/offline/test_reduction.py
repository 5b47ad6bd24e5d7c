"""Key-frame reduction: the model-space bound, folding, rest-pose removal, idempotence, STEP, bad arguments."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dragonfly_addon.core import (
    Channel,
    DragonflyValidationError,
    Interpolation,
    LoopMode,
    ReductionReport,
    Skeleton,
    Take,
    Track,
    reduce,
    sample,
    to_root,
)
from dragonfly_addon.core.offline.reduction import DEFAULT_DISTANCE_FRACTION, key_times
from dragonfly_addon.core.transforms import euler_to_quat, quat_multiply

ASSETS = Path(__file__).resolve().parents[2] / ".." / "shared" / "assets" / "bvh"
FPS = 60


def vertices(take: Take, skeleton: Skeleton, times: np.ndarray, distance: float) -> np.ndarray:
    """Virtual vertices (T, J, 3, 3) computed here from sample + to_root: head + distance * each bone axis."""
    model = to_root(sample(take, skeleton, times), skeleton)
    heads = model[..., :3, 3]
    axes = np.swapaxes(model[..., :3, :3], -1, -2)  # row a = model-space image of local axis a
    return heads[..., None, :] + distance * axes


def model_error(original: Take, reduced: Take, skeleton: Skeleton, distance: float) -> float:
    times = np.unique(np.concatenate([[original.start]] + [c.times for t in original.tracks for _, c in t.channels()]))
    a = vertices(original, skeleton, times, distance)
    b = vertices(reduced, skeleton, times, distance)
    return float(np.linalg.norm(a - b, axis=-1).max())


def same_keys(a: Take, b: Take) -> bool:
    """The same tracks, channels, modes, times, values and tangents, bit for bit."""
    if [t.bone for t in a.tracks] != [t.bone for t in b.tracks]:
        return False
    for ta, tb in zip(a.tracks, b.tracks):
        if [k for k, _ in ta.channels()] != [k for k, _ in tb.channels()]:
            return False
        for kind, ca in ta.channels():
            cb = getattr(tb, kind)
            pairs = [(ca.times, cb.times), (ca.values, cb.values), (ca.in_tangents, cb.in_tangents),
                     (ca.out_tangents, cb.out_tangents)]
            if ca.interpolation != cb.interpolation or not all(
                    (x is None and y is None) or (x is not None and y is not None and np.array_equal(x, y))
                    for x, y in pairs):
                return False
    return True


def same_take(a: Take, b: Take) -> bool:
    return same_keys(a, b) and (a.name, a.start, a.duration, a.loop) == (b.name, b.start, b.duration, b.loop)


def seven_bones() -> Skeleton:
    """A spine with a head and an arm, rest rotations on some bones."""
    names = ["root", "spine", "chest", "head", "arm", "forearm", "hand"]
    parents = [-1, 0, 1, 2, 2, 4, 5]
    offsets = [[0, 0, 0], [0, 1, 0], [0, 1, 0], [0, 0.5, 0], [0.3, 0.8, 0], [1, 0, 0], [0.8, 0, 0]]
    rest = euler_to_quat(np.radians([[0, 0, 0], [5, 0, 0], [0, 0, 0], [0, 20, 0], [0, 0, -30], [0, 0, 0],
                                     [10, 0, 0]]), "XYZ")
    return Skeleton(names, parents, rest_translations=offsets, rest_rotations=rest)


@pytest.fixture
def skeleton() -> Skeleton:
    return seven_bones()


def smooth_take(skeleton: Skeleton, seconds: float = 2.0, noise: float = 0.0, seed: int = 0) -> Take:
    rng = np.random.default_rng(seed)
    times = np.arange(int(seconds * FPS) + 1) / FPS
    k = len(times)

    def wave(*amplitudes):
        return np.stack([a * np.sin(2 * np.pi * (0.3 + 0.2 * i) * times + i) for i, a in enumerate(amplitudes)], -1)

    def rotation(bone, *degrees):
        angles = np.radians(wave(*degrees)) + noise * rng.standard_normal((k, 3))
        return quat_multiply(skeleton.rest_rotations[skeleton.index(bone)], euler_to_quat(angles, "XYZ"))

    step_values = euler_to_quat(np.radians(np.repeat([[0, 0, 0], [0, 0, 30], [20, 0, 30], [20, 0, 30.001]],
                                                     math.ceil(k / 4), axis=0)[:k]), "XYZ")
    tracks = [
        Track("root", translation=Channel(times, wave(0.2, 0.05, 0.3) + [0, 1, 0]),
              rotation=Channel(times, rotation("root", 10, 30, 5))),
        Track("spine", rotation=Channel(times, rotation("spine", 8, 4, 2))),
        Track("chest", rotation=Channel(times, np.tile(euler_to_quat(np.radians([10, 0, 0])), (k, 1)))),
        Track("head", rotation=Channel(times, np.tile(skeleton.rest_rotations[3], (k, 1)))),
        Track("arm", rotation=Channel(times, step_values, Interpolation.STEP)),
        Track("forearm", rotation=Channel(times, rotation("forearm", 0, 60, 0))),
        Track("hand", translation=Channel(times, np.tile(skeleton.rest_translations[6], (k, 1))),
              scale=Channel(times, 1.0 + wave(0.1, 0.1, 0.1))),
    ]
    return Take("wave", tracks, loop=LoopMode.REPEAT, metadata={"note": "synthetic"})


@pytest.mark.parametrize("tolerance", [0.0, 1e-4, 1e-3, 1e-2, 5e-2])
def test_reduced_take_stays_within_tolerance_at_every_key_time(skeleton, tolerance):
    take = smooth_take(skeleton, noise=0.002)
    distance = 0.1
    reduced, report = reduce(take, skeleton, tolerance, distance)
    error = model_error(take, reduced, skeleton, distance)
    assert error <= tolerance + 1e-12
    np.testing.assert_allclose(report.max_error, error, rtol=1e-9, atol=1e-15)
    assert report.p99_error <= report.max_error
    assert report.keys_after <= report.keys_before
    assert (reduced.name, reduced.start, reduced.duration, reduced.loop) == (take.name, take.start, take.duration,
                                                                            take.loop)
    assert reduced.metadata["note"] == "synthetic"


def test_reduction_removes_keys_of_smooth_motion(skeleton):
    take = smooth_take(skeleton)
    reduced, report = reduce(take, skeleton, 1e-2, 0.1)
    assert report.ratio > 3
    forearm = reduced.track("forearm").rotation
    assert 2 < forearm.key_count < take.track("forearm").rotation.key_count * 0.6


def test_error_is_measured_at_virtual_vertices_down_the_hierarchy():
    """Only the root rotates, yet the budget is set by the chain's far end: a root error counts at the tip."""
    chain = Skeleton([f"b{i}" for i in range(5)], [-1, 0, 1, 2, 3], rest_translations=[[0, 0, 0]] + [[1, 0, 0]] * 4)
    rng = np.random.default_rng(7)
    times = np.arange(240) / 120.0
    angles = np.stack([np.zeros(240), np.zeros(240), 0.3 * np.sin(3 * times) + 0.002 * rng.standard_normal(240)], -1)
    take = Take("swing", [Track("b0", rotation=Channel(times, euler_to_quat(angles, "XYZ")))])
    tolerance, distance = 2e-3, 0.05
    reduced, _ = reduce(take, chain, tolerance, distance)
    a, b = vertices(take, chain, times, distance), vertices(reduced, chain, times, distance)
    per_bone = np.linalg.norm(a - b, axis=-1).max(axis=(0, 2))
    assert per_bone.max() <= tolerance
    assert np.argmax(per_bone) == 4  # the tip moves most
    # the root's own vertices sit `distance` from the pivot, the tip's 4 + distance: the root's error is tiny
    assert per_bone[0] <= tolerance * distance / 4.0
    assert per_bone[4] > tolerance / 10  # and the budget is used, not wasted
    assert reduced.key_count < take.key_count


def test_constant_track_becomes_one_key(skeleton):
    take = smooth_take(skeleton)
    reduced, report = reduce(take, skeleton, 1e-4, 0.1)
    chest = reduced.track("chest").rotation
    assert chest.key_count == 1
    np.testing.assert_allclose(chest.values[0], take.track("chest").rotation.values[0])
    assert report.folded >= 1


def test_rest_pose_track_disappears(skeleton):
    take = smooth_take(skeleton)
    reduced, report = reduce(take, skeleton, 1e-4, 0.1)
    assert reduced.track("head") is None
    hand = reduced.track("hand")
    assert hand.translation is None and hand.scale is not None  # translation equals the rest offset
    assert report.dropped == 2
    assert report.channels_after == report.channels_before - 2


def test_reducing_a_reduced_take_changes_nothing(skeleton):
    take = smooth_take(skeleton, noise=0.003)
    for tolerance in (0.0, 1e-4, 1e-3, 1e-2):
        once, first = reduce(take, skeleton, tolerance, 0.1)
        twice, second = reduce(once, skeleton, tolerance, 0.1)
        assert same_take(once, twice), tolerance
        assert second.keys_after == second.keys_before == first.keys_after
        assert second.max_error == 0.0


def test_step_tracks_stay_step_and_keep_only_changes(skeleton):
    take = smooth_take(skeleton)
    reduced, _ = reduce(take, skeleton, 1e-3, 0.1)
    arm = reduced.track("arm").rotation
    assert arm.interpolation == Interpolation.STEP
    source = take.track("arm").rotation
    # four plateaus; the last differs from the third by 0.001 degrees, far below the budget
    changes = [0, *np.flatnonzero(np.any(np.diff(source.values, axis=0) != 0, axis=1))[:2] + 1]
    np.testing.assert_array_equal(arm.times, source.times[changes])
    assert model_error(take, reduced, skeleton, 0.1) <= 1e-3


def test_zero_tolerance_is_exact_and_drops_collinear_keys(skeleton):
    times = np.arange(11) / 10.0
    translation = np.stack([times, 2 * times, np.where(times <= 0.5, times, 1.0 - times)], axis=-1)
    take = Take("line", [Track("root", translation=Channel(times, translation))])
    reduced, report = reduce(take, skeleton, 0.0)
    np.testing.assert_allclose(reduced.track("root").translation.times, [0.0, 0.5, 1.0])
    assert report.max_error <= 1e-12


def test_cubicspline_is_resampled_to_linear_and_recorded(skeleton):
    times = np.linspace(0, 1, 41)
    values = np.stack([0.2 * np.sin(times * 3), 0.1 * np.cos(times * 2), 0.1 * times ** 2], -1)
    tangents = np.stack([0.6 * np.cos(times * 3), -0.2 * np.sin(times * 2), 0.2 * times], -1)
    take = Take("cubic", [Track("root", translation=Channel(times, values, Interpolation.CUBICSPLINE,
                                                             tangents, tangents))])
    reduced, report = reduce(take, skeleton, 1e-3, 0.1)
    channel = reduced.track("root").translation
    assert channel.interpolation == Interpolation.LINEAR
    assert 2 <= channel.key_count < 41
    assert report.resampled == ["root/translation"]
    assert reduced.metadata["resampled_cubic"] == ["root/translation"]
    assert model_error(take, reduced, skeleton, 0.1) <= 1e-3
    # between the cubic's keys too: the bound covers the curve, not only the points it was resampled at
    dense = np.linspace(0, 1, 2001)
    a, b = vertices(take, skeleton, dense, 0.1), vertices(reduced, skeleton, dense, 0.1)
    assert np.linalg.norm(a - b, axis=-1).max() <= 1e-3
    assert report.bytes_before == 4 * 41 * (1 + 3 * 3)
    again, second = reduce(reduced, skeleton, 1e-3, 0.1)
    assert same_take(reduced, again) and second.resampled == []


def test_cubicspline_that_resampling_cannot_beat_stays_cubic(skeleton):
    """Six keys of a fast curve need more than six LINEAR keys at this tolerance: the channel is kept as it is."""
    times = np.linspace(0, 1, 6)
    values = np.stack([np.sin(times * 3), np.cos(times * 2), times ** 2], -1)
    tangents = np.stack([3 * np.cos(times * 3), -2 * np.sin(times * 2), 2 * times], -1)
    source = Channel(times, values, Interpolation.CUBICSPLINE, tangents, tangents)
    take = Take("cubic", [Track("root", translation=source)])
    reduced, report = reduce(take, skeleton, 1e-3, 0.1)
    channel = reduced.track("root").translation
    assert channel.interpolation == Interpolation.CUBICSPLINE
    for field in ("times", "values", "in_tangents", "out_tangents"):
        np.testing.assert_array_equal(getattr(channel, field), getattr(source, field))
    assert report.resampled == [] and "resampled_cubic" not in reduced.metadata
    assert report.keys_after == report.keys_before and report.max_error == 0.0


def test_model_with_every_mode_stays_within_tolerance():
    """The .dfly test model: every interpolation mode, CUBICSPLINE with wild tangents, animated translations and
    scales, every loop mode, keys outside the clip. It used to overshoot 0.01 by up to 50 times and to grow."""
    from test_dfly import build_model

    model = build_model(vertices=30, bones=5)
    for tolerance in (1e-3, 1e-2, 1e-1, 1.0):
        for take in model.takes:
            reduced, report = reduce(take, model.skeleton, tolerance)
            error = model_error(take, reduced, model.skeleton, report.distance)
            assert error <= tolerance, (take.name, tolerance, error)
            assert report.max_error <= tolerance
            np.testing.assert_allclose(report.max_error, error, rtol=1e-9, atol=1e-15)
            assert report.keys_after <= report.keys_before and report.bytes_after <= report.bytes_before
            again, _ = reduce(reduced, model.skeleton, tolerance)
            assert same_take(reduced, again), (take.name, tolerance)


def test_key_times_outside_a_looping_clip_are_measured_where_they_play(skeleton):
    """A REPEAT clip whose keys start before it: those key times play wrapped into the clip, between keys."""
    times = np.linspace(0, 1, 11)
    rotation = euler_to_quat(np.stack([np.zeros(11), np.zeros(11), np.sin(4 * times)], -1), "XYZ")
    take = Take("loop", [Track("arm", rotation=Channel(times, rotation))], start=0.33, duration=0.47,
                loop=LoopMode.REPEAT)
    measured = key_times(take)
    wrapped = take.local_time(times[times < 0.33])
    assert not np.isin(wrapped, times).any() and np.isin(wrapped, measured).all()
    assert np.isin(times[(times >= 0.33) & (times <= 0.8)], measured).all() and 0.33 in measured
    reduced, report = reduce(take, skeleton, 1e-2, 0.1)
    np.testing.assert_allclose(report.max_error, model_error(take, reduced, skeleton, 0.1), rtol=1e-9, atol=1e-15)
    assert report.max_error <= 1e-2


def test_report_counts_bytes_of_float32_keys(skeleton):
    take = smooth_take(skeleton)
    reduced, report = reduce(take, skeleton, 1e-3, 0.1)
    expected = sum(4 * c.key_count * (1 + c.values.shape[1]) for t in take.tracks for _, c in t.channels())
    assert report.bytes_before == expected
    assert report.bytes_after == sum(4 * c.key_count * (1 + c.values.shape[1])
                                     for t in reduced.tracks for _, c in t.channels())
    assert report.keys_before == take.key_count and report.keys_after == reduced.key_count
    assert report.ratio == pytest.approx(report.bytes_before / report.bytes_after)
    info = report.as_dict()
    assert isinstance(report, ReductionReport)
    assert {"keys_before", "keys_after", "bytes_before", "bytes_after", "max_error", "p99_error",
            "ratio"} <= set(info)
    assert report.distance == 0.1 and report.tolerance == 1e-3


def test_default_distance_is_a_fraction_of_the_skeleton_height(skeleton):
    _, report = reduce(smooth_take(skeleton), skeleton, 1e-3)
    assert report.distance == pytest.approx(DEFAULT_DISTANCE_FRACTION * skeleton.height())


def test_take_without_tracks(skeleton):
    reduced, report = reduce(Take("empty", [], duration=1.0), skeleton, 1e-3)
    assert reduced.tracks == [] and reduced.duration == 1.0
    assert report.ratio == math.inf and report.max_error == 0.0


@pytest.mark.parametrize("tolerance, distance, words", [
    (-1e-3, None, "tolerance must be finite and >= 0, got -0.001"),
    (float("nan"), None, "tolerance must be finite and >= 0, got nan"),
    (float("inf"), None, "tolerance must be finite"),
    ("small", None, "tolerance must be a number, got 'small'"),
    (1e-3, float("nan"), "distance must be finite and > 0, got nan"),
    (1e-3, 0.0, "distance must be finite and > 0, got 0.0"),
    (1e-3, -2.0, "distance must be finite and > 0"),
    (1e-3, "far", "distance must be a number"),
])
def test_bad_arguments_raise_naming_them(skeleton, tolerance, distance, words):
    with pytest.raises(DragonflyValidationError, match="reduce: ") as info:
        reduce(smooth_take(skeleton), skeleton, tolerance, distance)
    assert words in str(info.value)


def test_bad_take_or_skeleton(skeleton):
    with pytest.raises(DragonflyValidationError, match="take must be a Take"):
        reduce("take", skeleton, 1e-3)
    with pytest.raises(DragonflyValidationError, match="skeleton must be a Skeleton"):
        reduce(smooth_take(skeleton), None, 1e-3)
    stray = Take("stray", [Track("tail", rotation=Channel([0.0, 1.0], [[0, 0, 0, 1], [0, 0, 1, 0]]))])
    with pytest.raises(DragonflyValidationError, match="tail"):
        reduce(stray, skeleton, 1e-3)


# --- random skeletons and takes ------------------------------------------------------------------------------

@st.composite
def rigs(draw):
    count = draw(st.integers(1, 7))
    parents = [-1] + [draw(st.integers(-1, i - 1)) for i in range(1, count)]
    seed = draw(st.integers(0, 2 ** 31))
    rng = np.random.default_rng(seed)
    offsets = rng.normal(0, 1, (count, 3))
    scales = rng.uniform(0.5, 2.0, (count, 3)) if draw(st.booleans()) else None
    skeleton = Skeleton([f"b{i}" for i in range(count)], parents, rest_translations=offsets, rest_scales=scales)
    keys = draw(st.integers(1, 40))
    times = np.sort(rng.uniform(0, 2, keys))
    times = np.unique(np.round(times, 6))
    tracks = []
    for i in range(count):
        channels = {}
        for kind, width in (("translation", 3), ("rotation", 3), ("scale", 3)):
            pick = draw(st.sampled_from(["none", "smooth", "noisy", "constant", "rest"]))
            if pick == "none":
                continue
            if pick == "rest":
                base = {"translation": skeleton.rest_translations[i], "scale": skeleton.rest_scales[i]}.get(
                    kind, np.zeros(3))
                values = np.tile(base, (len(times), 1))
            elif pick == "constant":
                values = np.tile(rng.normal(0, 0.5, width), (len(times), 1))
            else:
                phase = rng.uniform(0, 6, width)
                values = 0.5 * np.sin(times[:, None] * 2 + phase)
                if pick == "noisy":
                    values = values + rng.normal(0, 0.02, values.shape)
            if kind == "rotation":
                values = euler_to_quat(values, "XYZ")
            elif kind == "scale" and pick != "rest":
                values = 1.0 + 0.3 * values
            mode = draw(st.sampled_from([Interpolation.LINEAR, Interpolation.LINEAR, Interpolation.STEP,
                                         Interpolation.NEAREST]))
            own = np.ones(len(times), dtype=bool)
            if draw(st.booleans()):  # channels with their own key times: the bound must hold between their keys
                own = rng.random(len(times)) < 0.6
                own[0] = True
            channels[kind] = Channel(times[own], values[own], mode)
        if channels:
            tracks.append(Track(f"b{i}", **channels))
    return skeleton, Take("random", tracks)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(rigs(), st.sampled_from([0.0, 1e-4, 1e-3, 1e-2, 1e-1]), st.sampled_from([None, 0.05, 0.5]))
def test_random_rigs_stay_within_tolerance_and_reduce_idempotently(rig, tolerance, distance):
    skeleton, take = rig
    reduced, report = reduce(take, skeleton, tolerance, distance)
    assert model_error(take, reduced, skeleton, report.distance) <= tolerance * (1 + 1e-9) + 1e-12
    again, _ = reduce(reduced, skeleton, tolerance, distance)
    assert same_take(reduced, again)


# --- the shared mocap clip ------------------------------------------------------------------------------------

def test_cmu_clip_within_tolerance_and_idempotent():
    path = ASSETS / "131_01.bvh"
    if not path.exists():
        pytest.skip(f"shared BVH asset {path} is absent")
    from dragonfly_addon.core.formats.bvh import read_bvh

    model = read_bvh(path)
    skeleton, take = model.skeleton, model.takes[0]
    tolerance = 3e-4 * skeleton.height()
    reduced, report = reduce(take, skeleton, tolerance)
    assert model_error(take, reduced, skeleton, report.distance) <= tolerance
    assert report.keys_after < report.keys_before
    assert reduced.track("LHipJoint") is None  # all zero in the file: the rest pose
    again, _ = reduce(reduced, skeleton, tolerance)
    assert same_take(reduced, again)


def test_a_reduced_take_saved_and_loaded_reduces_to_itself(skeleton, tmp_path):
    from dragonfly_addon.core import AnimatedModel, load, save

    take = smooth_take(skeleton, noise=0.003)
    reduced, _ = reduce(take, skeleton, 1e-3, 0.1)
    path = tmp_path / "reduced.dfly"
    save(AnimatedModel(skeleton, takes=[reduced]), path)
    model = load(path)
    again, report = reduce(model.takes[0], model.skeleton, 1e-3, 0.1)
    assert same_take(reduced, again)
    assert report.keys_after == report.keys_before


def test_rotation_keys_near_half_a_turn_apart_are_both_kept():
    """Near half a turn apart, another short path is within reach of two keys: no reduced segment may span them.

    (A random rig had a 151 degree step that a reduced segment spanned: within budget at the keys, it turned the
    other way in between, where a wrapped key time of another channel measured 1.6 times the tolerance.)"""
    chain = Skeleton(["root", "tip"], [-1, 0], rest_translations=[[0, 0, 0], [1, 0, 0]])
    degrees = np.array([0.0, 20.0, 120.0, 130.0])  # constant speed: RDP alone keeps only the ends
    rotation = euler_to_quat(np.radians(np.stack([np.zeros(4), np.zeros(4), degrees], -1)), "XYZ")
    take = Take("swing", [Track("root", rotation=Channel([0.0, 0.2, 1.2, 1.3], rotation))])
    reduced, _ = reduce(take, chain, 0.05, 0.1)
    np.testing.assert_array_equal(reduced.track("root").rotation.times, [0.0, 0.2, 1.2, 1.3])
    quarter = euler_to_quat(np.radians([[0, 0, 0], [0, 0, 20], [0, 0, 40], [0, 0, 50]]), "XYZ")
    gentle = Take("gentle", [Track("root", rotation=Channel([0.0, 0.2, 0.4, 0.5], quarter))])
    np.testing.assert_array_equal(reduce(gentle, chain, 0.05, 0.1)[0].track("root").rotation.times, [0.0, 0.5])


# --- random rigs with animated offsets and scales, every interpolation and loop mode --------------------------

@st.composite
def animated_rigs(draw):
    """Rigs whose bone lengths and scales move (so the reach must use the animation, not the rest pose), with
    STEP, NEAREST, LINEAR and CUBICSPLINE channels (smooth or wild tangents), own key times and any loop mode."""
    count = draw(st.integers(1, 6))
    parents = [-1] + [draw(st.integers(-1, i - 1)) for i in range(1, count)]
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 31)))
    scales = rng.uniform(0.5, 2.0, (count, 3)) if draw(st.booleans()) else None
    skeleton = Skeleton([f"b{i}" for i in range(count)], parents, rest_translations=rng.normal(0, 1, (count, 3)),
                        rest_scales=scales)
    # any float key times: a clip end ``start + (last - start)`` one rounding step off the last key plays that key
    # whatever the sampler's time-base layout (which reduction changes), see sampling's key snapping
    times = np.unique(rng.uniform(0, 2, draw(st.integers(2, 30))))
    tracks = []
    for i in range(count):
        channels = {}
        for kind in ("translation", "rotation", "scale"):
            if draw(st.booleans()) and draw(st.booleans()):
                continue
            frequency, phase = rng.uniform(0.5, 6, 3), rng.uniform(0, 6, 3)
            amplitude = draw(st.sampled_from([0.01, 0.5, 2.0]))
            wave = amplitude * np.sin(times[:, None] * frequency + phase)
            slope = amplitude * frequency * np.cos(times[:, None] * frequency + phase)
            values = wave + rng.normal(0, draw(st.sampled_from([0.0, 0.02, 0.3])), wave.shape)
            if kind == "translation":
                values = values + rng.normal(0, 1, 3)  # bone lengths change with the animation
            elif kind == "scale":  # wild scales, negative ones too
                factor = rng.uniform(0.3, 3.0) * draw(st.sampled_from([1.0, -1.0]))
                values, slope = factor * (1.0 + 0.5 * np.tanh(values)), 0.5 * factor * slope
            else:
                values = euler_to_quat(values, "XYZ")
                slope = np.zeros((len(times), 4))
            mode = draw(st.sampled_from(list(Interpolation)))
            own = np.ones(len(times), dtype=bool)
            if draw(st.booleans()):
                own = rng.random(len(times)) < 0.6
                own[0] = True
            tangents = {}
            if mode == Interpolation.CUBICSPLINE:
                if draw(st.booleans()):  # wild tangents: a curve far from its keys
                    slope = rng.normal(0, 3, values.shape)
                tangents = {"in_tangents": slope[own], "out_tangents": slope[own]}
            channels[kind] = Channel(times[own], values[own], mode, **tangents)
        if channels:
            tracks.append(Track(f"b{i}", **channels))
    loop = draw(st.sampled_from(list(LoopMode)))
    start, duration = draw(st.sampled_from([0.0, -0.25, 0.375])), draw(st.sampled_from([None, 0.75, 1.5]))
    return skeleton, Take("animated", tracks, start=start, duration=duration, loop=loop)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(animated_rigs(), st.sampled_from([0.0, 1e-4, 1e-3, 1e-2, 1e-1]), st.sampled_from([None, 0.05, 0.5]))
def test_animated_rigs_with_every_mode_stay_within_tolerance(rig, tolerance, distance):
    skeleton, take = rig
    reduced, report = reduce(take, skeleton, tolerance, distance)
    assert model_error(take, reduced, skeleton, report.distance) <= tolerance * (1 + 1e-9) + 1e-12
    assert report.keys_after <= report.keys_before and report.bytes_after <= report.bytes_before
    for track in reduced.tracks:
        for kind, channel in track.channels():
            assert channel.key_count <= getattr(take.track(track.bone), kind).key_count
    again, second = reduce(reduced, skeleton, tolerance, distance)
    assert same_take(reduced, again)
    assert second.keys_after == second.keys_before
