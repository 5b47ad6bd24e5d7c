"""Sampling: every interpolation mode against hand values, loop modes, and the packed sampler's code paths."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dragonfly_addon.core import Channel, Interpolation, LoopMode, Skeleton, Take, Track, compile_take, sample
from dragonfly_addon.core.transforms import quat_multiply, quat_normalize, slerp

STEP, NEAREST, LINEAR, CUBIC = (Interpolation.STEP, Interpolation.NEAREST, Interpolation.LINEAR,
                                Interpolation.CUBICSPLINE)


def quat_z(degrees: float) -> np.ndarray:
    half = math.radians(degrees) / 2
    return np.array([0.0, 0.0, math.sin(half), math.cos(half)])


def one_bone() -> Skeleton:
    return Skeleton(["bone"], np.array([-1]), rest_translations=np.array([[7.0, 8.0, 9.0]]))


def translation_take(mode, times=(0.0, 1.0, 2.0), xs=(0.0, 10.0, 20.0), loop=LoopMode.CLAMP, **tangents) -> Take:
    values = np.zeros((len(times), 3))
    values[:, 0] = xs
    return Take("t", [Track("bone", translation=Channel(np.array(times), values, mode, **tangents))], loop=loop)


def x_at(take: Take, times) -> np.ndarray:
    return sample(take, one_bone(), np.asarray(times, dtype=float)).translations[..., 0, 0]


def same_rotation(a, b, atol=1e-12) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return bool(np.all(np.minimum(np.abs(a - b).max(-1), np.abs(a + b).max(-1)) < atol))


# --- modes ----------------------------------------------------------------------------------------------------------

def test_step_holds_the_preceding_key():
    take = translation_take(STEP)
    assert np.allclose(x_at(take, [0.0, 0.5, 0.999, 1.0, 1.5, 2.0]), [0, 0, 0, 10, 10, 20])


def test_nearest_takes_the_closest_key_ties_go_later():
    take = translation_take(NEAREST)
    assert np.allclose(x_at(take, [0.0, 0.49, 0.5, 0.51, 1.2, 1.5, 2.0]), [0, 0, 10, 10, 10, 20, 20])


def test_linear_interpolates():
    take = translation_take(LINEAR, times=(0.0, 1.0, 3.0), xs=(0.0, 10.0, 30.0))
    assert np.allclose(x_at(take, [0.25, 1.0, 2.0, 2.5]), [2.5, 10.0, 20.0, 25.0])


def test_cubic_spline_follows_gltf_hermite_formula_by_hand():
    # keys at 0 and 2 (td = 2), values 0 and 1, out-tangent b0 = 1, in-tangent a1 = 0; at t = 1 (s = 0.5):
    # (2s^3-3s^2+1) 0 + (s^3-2s^2+s) td b0 + (-2s^3+3s^2) 1 + (s^3-s^2) td a1 = 0.125 * 2 + 0.5 = 0.75
    tangent_in = np.zeros((2, 3))
    tangent_out = np.zeros((2, 3))
    tangent_out[0, 0] = 1.0
    take = translation_take(CUBIC, times=(0.0, 2.0), xs=(0.0, 1.0), in_tangents=tangent_in, out_tangents=tangent_out)
    assert np.allclose(x_at(take, [0.0, 1.0, 2.0]), [0.0, 0.75, 1.0])


def gltf_cubic(times, values, a, b, t):
    """glTF 2.0 spec, Appendix C: p(t) = (2s^3-3s^2+1)v_k + td(s^3-2s^2+s)b_k + (-2s^3+3s^2)v_k+1 + td(s^3-s^2)a_k+1."""
    k = int(np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2))
    td = times[k + 1] - times[k]
    s = (t - times[k]) / td
    return ((2 * s**3 - 3 * s**2 + 1) * values[k] + td * (s**3 - 2 * s**2 + s) * b[k]
            + (-2 * s**3 + 3 * s**2) * values[k + 1] + td * (s**3 - s**2) * a[k + 1])


def test_cubic_spline_matches_the_gltf_formula_everywhere(rng):
    times = np.cumsum(rng.uniform(0.1, 1.0, 6))
    values, a, b = rng.normal(size=(3, 6, 3))
    take = Take("t", [Track("bone", translation=Channel(times, values, CUBIC, in_tangents=a, out_tangents=b))])
    ts = np.linspace(times[0], times[-1], 97)
    got = sample(take, one_bone(), ts).translations[:, 0]
    expected = np.array([gltf_cubic(times, values, a, b, t) for t in ts])
    assert np.allclose(got, expected, atol=1e-12)


def test_cubic_spline_rotation_is_normalised(rng):
    times = np.array([0.0, 1.0, 2.0])
    values = quat_normalize(rng.normal(size=(3, 4)))
    a, b = rng.normal(size=(2, 3, 4))
    take = Take("t", [Track("bone", rotation=Channel(times, values, CUBIC, in_tangents=a, out_tangents=b))])
    ts = np.linspace(0, 2, 11)
    got = sample(take, one_bone(), ts).rotations[:, 0]
    expected = np.array([gltf_cubic(times, values, a, b, t) for t in ts])
    expected /= np.linalg.norm(expected, axis=1, keepdims=True)
    assert np.allclose(got, expected, atol=1e-12)


def test_slerp_is_spherical_and_normalised():
    take = Take("t", [Track("bone", rotation=Channel(np.array([0.0, 1.0]), np.array([quat_z(0), quat_z(90)])))])
    got = sample(take, one_bone(), np.array([0.25, 0.5, 0.75])).rotations[:, 0]
    assert same_rotation(got, [quat_z(22.5), quat_z(45.0), quat_z(67.5)])
    assert np.allclose(np.linalg.norm(got, axis=1), 1.0)


def test_slerp_takes_the_short_path_across_the_q_minus_q_boundary():
    # -q(90) is the same rotation as q(90): the result is 45 degrees, not the long way round
    take = Take("t", [Track("bone", rotation=Channel(np.array([0.0, 1.0]), np.array([quat_z(0), -quat_z(90)])))])
    assert same_rotation(sample(take, one_bone(), 0.5).rotations[0], quat_z(45))
    # 170 to -170 degrees crosses 180 (20 degrees of travel), not back through 0 (340 degrees)
    take = Take("t", [Track("bone", rotation=Channel(np.array([0.0, 1.0]), np.array([quat_z(170), quat_z(-170)])))])
    assert same_rotation(sample(take, one_bone(), 0.5).rotations[0], quat_z(180))
    assert same_rotation(sample(take, one_bone(), 0.25).rotations[0], quat_z(175))


def test_step_and_nearest_rotations():
    keys = np.array([quat_z(0), quat_z(90), quat_z(180)])
    for mode, expected in ((STEP, [0, 0, 90, 90]), (NEAREST, [0, 90, 90, 180])):
        take = Take("t", [Track("bone", rotation=Channel(np.array([0.0, 1.0, 2.0]), keys, mode))])
        got = sample(take, one_bone(), np.array([0.2, 0.6, 1.2, 1.8])).rotations[:, 0]
        assert same_rotation(got, [quat_z(d) for d in expected])


def test_bones_without_tracks_hold_rest_and_missing_channels_too():
    skeleton = Skeleton(["a", "b"], np.array([-1, 0]), rest_translations=np.array([[1.0, 2, 3], [4, 5, 6]]),
                        rest_rotations=np.array([quat_z(30), quat_z(60)]), rest_scales=np.array([[2.0, 2, 2],
                                                                                                  [3, 3, 3]]))
    take = Take("t", [Track("b", rotation=Channel(np.array([0.0, 1.0]), np.array([quat_z(0), quat_z(90)])))])
    pose = sample(take, skeleton, np.array([0.0, 0.5, 1.0]))
    assert np.allclose(pose.translations, [[1, 2, 3], [4, 5, 6]])
    assert np.allclose(pose.scales, [[2, 2, 2], [3, 3, 3]])
    assert same_rotation(pose.rotations[:, 0], [quat_z(30)] * 3)
    assert same_rotation(pose.rotations[:, 1], [quat_z(0), quat_z(45), quat_z(90)])
    empty = sample(Take("empty", []), skeleton, 0.3)
    assert np.allclose(empty.translations, skeleton.rest_translations)


def test_shapes_scalar_and_batched():
    take = translation_take(LINEAR)
    assert sample(take, one_bone(), 0.5).translations.shape == (1, 3)
    pose = sample(take, one_bone(), np.zeros((2, 5)))
    assert pose.translations.shape == (2, 5, 1, 3) and pose.rotations.shape == (2, 5, 1, 4)


# --- loop modes -----------------------------------------------------------------------------------------------------

def test_clamp_holds_first_and_last_keys():
    take = translation_take(LINEAR)  # keys 0, 1, 2 -> x 0, 10, 20
    assert np.allclose(x_at(take, [-5.0, 0.0, 2.0, 2.5, 100.0]), [0, 0, 20, 20, 20])


def test_repeat_wraps_at_and_past_the_end():
    take = translation_take(LINEAR, loop=LoopMode.REPEAT)
    assert np.allclose(x_at(take, [0.0, 2.0, 2.5, 3.0, 4.0, 4.5, -0.5, -2.0]), [0, 20, 5, 10, 0, 5, 15, 0])


def test_ping_pong_reflects_at_the_ends():
    take = translation_take(LINEAR, loop=LoopMode.PING_PONG)
    assert np.allclose(x_at(take, [0.0, 2.0, 2.5, 3.5, 4.0, 4.5, -0.5, 6.0]), [0, 20, 15, 5, 0, 5, 5, 20])


def test_take_start_and_duration_frame_the_clip():
    values = np.zeros((3, 3))
    values[:, 0] = [0.0, 10.0, 20.0]
    channel = Channel(np.array([1.0, 2.0, 3.0]), values)
    take = Take("t", [Track("bone", translation=channel)], start=1.0, duration=2.0, loop=LoopMode.REPEAT)
    assert take.end == 3.0
    assert np.allclose(x_at(take, [1.0, 1.5, 3.0, 3.5, 0.5]), [0, 5, 20, 5, 15])
    assert Take("d", [Track("bone", translation=channel)], start=1.0).duration == 2.0


def test_key_times_inside_the_clip_hit_their_key_exactly():
    times = np.arange(7) / 3.0  # not representable exactly; sampled at the stored float times
    values = np.zeros((7, 3))
    values[:, 0] = np.arange(7) * 10.0
    for start in (0.0, 0.1234):
        take = Take("t", [Track("bone", translation=Channel(times + start, values, STEP))], start=start,
                    loop=LoopMode.REPEAT)
        assert np.array_equal(x_at(take, times + start), values[:, 0])
        assert np.array_equal(take.local_time(times + start), times + start)


# --- the packed sampler: forward cache, shared and separate time bases ----------------------------------------------

def random_take(rng, skeleton: Skeleton, shared_times: bool, modes=(STEP, NEAREST, LINEAR, CUBIC)) -> Take:
    tracks = []
    base_times = np.sort(rng.uniform(0, 3, 9))
    for name in skeleton.names:
        channels = {}
        for kind, width in (("translation", 3), ("rotation", 4), ("scale", 3)):
            if rng.random() < 0.2:
                continue
            times = base_times if shared_times else np.sort(rng.uniform(0, 3, int(rng.integers(1, 9))))
            times = np.unique(times)
            mode = modes[int(rng.integers(0, len(modes)))]
            values = rng.normal(size=(len(times), width))
            extra = {}
            if mode == CUBIC:
                extra = {"in_tangents": rng.normal(size=values.shape), "out_tangents": rng.normal(size=values.shape)}
            channels[kind] = Channel(times, values, mode, **extra)
        tracks.append(Track(name, **channels))
    return Take("random", tracks, loop=LoopMode.REPEAT)


def reference_sample(take: Take, skeleton: Skeleton, t: float):
    """Per-bone, per-channel scalar evaluation straight from the mode definitions."""
    u = float(take.local_time(t))
    out = {"translation": skeleton.rest_translations.copy(), "rotation": skeleton.rest_rotations.copy(),
           "scale": skeleton.rest_scales.copy()}
    for track in take.tracks:
        bone = skeleton.index(track.bone)
        for kind, channel in track.channels():
            times, values = channel.times, channel.values
            x = min(max(u, times[0]), times[-1])
            k = int(np.clip(np.searchsorted(times, x, side="right") - 1, 0, len(times) - 1))
            n = min(k + 1, len(times) - 1)
            s = 0.0 if n == k else (x - times[k]) / (times[n] - times[k])
            mode = channel.interpolation
            if mode == CUBIC:
                if n == k:
                    value = values[k]
                else:
                    value = gltf_cubic(times, values, channel.in_tangents, channel.out_tangents, x)
                if kind == "rotation":
                    value = value / np.linalg.norm(value)
            else:
                if mode == STEP:
                    s = 0.0
                elif mode == NEAREST:
                    s = 1.0 if s >= 0.5 else 0.0
                if kind == "rotation":
                    value = slerp(values[k], values[n], s)
                else:
                    value = values[k] + (values[n] - values[k]) * s
            out[kind][bone] = value
    return out


@pytest.mark.parametrize("shared_times", [True, False])
def test_packed_sampler_matches_scalar_reference_in_every_order(rng, shared_times):
    skeleton = Skeleton([f"b{i}" for i in range(40)], np.array([-1] + list(range(39))))
    take = random_take(rng, skeleton, shared_times)
    compiled = compile_take(take, skeleton)
    frames = np.arange(0, 7, 1 / 60.0)  # forward playback past several loops (uses the key cache)
    sequences = [frames, frames[::-1], rng.uniform(-3, 9, 50), frames[::7]]
    for sequence in sequences:
        for t in sequence[:60]:
            got = compiled.sample(t)
            expected = reference_sample(take, skeleton, t)
            assert np.allclose(got.translations, expected["translation"], atol=1e-9), t
            assert np.allclose(got.scales, expected["scale"], atol=1e-9), t
            assert same_rotation(got.rotations, expected["rotation"], atol=1e-9), t


def test_crowd_forward_playback_equals_single_calls(rng):
    skeleton = Skeleton([f"b{i}" for i in range(20)], np.array([-1] + [i // 2 for i in range(19)]))
    take = random_take(rng, skeleton, shared_times=True, modes=(LINEAR,))
    offsets = rng.uniform(0, 3, 30)
    for step in range(40):
        times = offsets + step / 30.0
        crowd = sample(take, skeleton, times)
        for i in (0, 7, 29):
            single = sample(take, skeleton, times[i])
            assert np.allclose(crowd.translations[i], single.translations, atol=1e-12)
            assert same_rotation(crowd.rotations[i], single.rotations)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-20, 20, allow_nan=False), min_size=1, max_size=20), st.integers(0, 2**32 - 1))
def test_sampled_rotations_are_normalised(times, seed):
    rng = np.random.default_rng(seed)
    skeleton = Skeleton(["a", "b", "c"], np.array([-1, 0, 0]))
    take = random_take(rng, skeleton, shared_times=bool(seed % 2))
    rotations = sample(take, skeleton, np.array(times)).rotations
    assert np.allclose(np.linalg.norm(rotations, axis=-1), 1.0, atol=1e-12)


def test_linear_slerp_agrees_with_transforms_slerp(rng):
    q = quat_normalize(rng.normal(size=(5, 4)))
    take = Take("t", [Track("bone", rotation=Channel(np.arange(5.0), q))])
    ts = rng.uniform(0, 4, 30)
    got = sample(take, one_bone(), ts).rotations[:, 0]
    k = np.minimum(ts.astype(int), 3)
    expected = slerp(q[k], q[k + 1], (ts - k)[:, None])
    assert same_rotation(got, expected, atol=1e-12)
    assert np.allclose(quat_multiply(q[0], [0, 0, 0, 1]), q[0])


def test_compiled_sample_fills_an_output_pose(rng):
    from dragonfly_addon.core import LocalPose

    skeleton = Skeleton([f"b{i}" for i in range(5)], np.array([-1, 0, 1, 1, 0]))
    take = random_take(rng, skeleton, shared_times=True)
    compiled = compile_take(take, skeleton)
    assert compile_take(take, skeleton) is compiled  # cached on the take
    times = np.array([0.1, 1.7, 2.9])
    out = LocalPose.rest(skeleton, (3,))
    assert compiled.sample(times, out=out) is out
    expected = sample(take, skeleton, times)
    assert np.array_equal(out.translations, expected.translations)
    assert np.array_equal(out.rotations, expected.rotations)
    assert np.array_equal(out.scales, expected.scales)


# --- key choice by exact key times: a clip end one rounding step off its last key ----------------------------------

def end_missing_last_key(rng) -> tuple[float, np.ndarray]:
    """A start and key times whose last key is not ``start + (last - start)`` in float (the default duration)."""
    for _ in range(10_000):
        times = np.unique(rng.uniform(-1, 5, 6))
        start = float(rng.uniform(-2, times[0]))
        if start + (times[-1] - start) != times[-1]:
            return start, times
    raise AssertionError("no start/key pair found whose end misses the last key")


def stepped_take(times, start, modes, others: int, seed: int, loop=LoopMode.CLAMP) -> tuple[Skeleton, Take]:
    """Bone 0 carries the checked STEP/NEAREST channels (x = key index); ``others`` bones get their own key times,
    in front of or behind it, so the checked channel's time base lands anywhere in the sampler's layout."""
    rng = np.random.default_rng(seed)
    names = [f"o{i}" for i in range(others)]
    at = int(rng.integers(0, others + 1))
    names.insert(at, "checked")
    skeleton = Skeleton(names, np.array([-1] * len(names)))
    values = np.zeros((len(times), 3))
    values[:, 0] = np.arange(len(times))
    rotations = np.array([quat_z(10.0 * k) for k in range(len(times))])
    checked = Track("checked", translation=Channel(times, values, modes[0]),
                    rotation=Channel(times, rotations, modes[1]), scale=Channel(times, values + 1.0, modes[0]))
    tracks = []
    for name in names:
        if name == "checked":
            tracks.append(checked)
            continue
        own = np.unique(np.sort(rng.uniform(times[0], times[-1], int(rng.integers(1, 9)))))
        if rng.random() < 0.3:
            own = times  # share the checked channel's time base
        tracks.append(Track(name, translation=Channel(own, rng.normal(size=(len(own), 3)),
                                                      [STEP, NEAREST, LINEAR][int(rng.integers(0, 3))])))
    order = rng.permutation(len(tracks))
    take = Take("end", [tracks[i] for i in order], start=start, loop=loop)
    return skeleton, take


@pytest.mark.parametrize("modes", [(STEP, STEP), (NEAREST, NEAREST), (STEP, NEAREST), (NEAREST, STEP)])
def test_clip_end_a_rounding_step_before_the_last_key_plays_the_last_key(rng, modes):
    start, times = end_missing_last_key(rng)
    last = len(times) - 1
    for seed in range(25):
        skeleton, take = stepped_take(times, start, modes, others=int(seed % 7) * 3, seed=seed)
        assert take.start + take.duration != times[-1]  # the clamped end misses the last key by a rounding step
        bone = skeleton.index("checked")
        ends = np.array([take.start + take.duration, times[-1] + 1.0, np.nextafter(times[-1], -np.inf)])
        for t in list(ends) + [ends]:  # one character, and a batch
            pose = sample(take, skeleton, t)
            assert np.all(pose.translations[..., bone, 0] == last), (seed, t)
            assert np.all(pose.scales[..., bone, 0] == last + 1.0), (seed, t)
            assert same_rotation(pose.rotations[..., bone, :], quat_z(10.0 * last), atol=1e-15), (seed, t)
        palette_bone = compile_take(take, skeleton).sample(ends).translations[:, bone, 0]
        assert np.array_equal(palette_bone, [last] * 3)


@pytest.mark.parametrize("mode", [STEP, NEAREST])
def test_times_within_rounding_of_a_key_are_that_key_whatever_shares_the_take(rng, mode):
    start, times = end_missing_last_key(rng)
    below = np.nextafter(times, -np.inf)  # a rounding step before each key: that key
    above = np.nextafter(times[:-1], np.inf)  # (past the last key the REPEAT clip wraps to its start)
    clearly_before = times[1:] - 1e-6  # well before a key: STEP holds the previous one
    results = []
    for seed in range(30):
        skeleton, take = stepped_take(times, start, (mode, mode), others=seed % 10, seed=100 + seed,
                                      loop=LoopMode.REPEAT)
        bone = skeleton.index("checked")
        compiled = compile_take(take, skeleton)
        got = []
        for probe in (below, above, clearly_before):
            batch = compiled.sample(probe).translations[:, bone, 0]
            singles = [compiled.sample(t).translations[bone, 0] for t in probe]
            # forward playback through the key cache: each key's neighbourhood, in time order
            order = np.argsort(probe)
            forward = np.array([compiled.sample(t).translations[bone, 0] for t in probe[order]])
            assert np.array_equal(batch, singles)
            assert np.array_equal(batch[order], forward)
            got.append(batch)
        np.testing.assert_array_equal(got[0], np.arange(len(times)))
        np.testing.assert_array_equal(got[1], np.arange(len(times) - 1))
        if mode == STEP:
            np.testing.assert_array_equal(got[2], np.arange(len(times) - 1))
        results.append(np.concatenate(got))
    for result in results[1:]:  # independent of which other channels share the take, and how they are grouped
        np.testing.assert_array_equal(result, results[0])


def test_linear_at_a_snapped_key_is_the_key_value(rng):
    start, times = end_missing_last_key(rng)
    values = np.zeros((len(times), 3))
    values[:, 0] = rng.normal(size=len(times))
    take = Take("t", [Track("bone", translation=Channel(times, values, LINEAR))], start=start)
    got = x_at(take, np.concatenate([np.nextafter(times, -np.inf), [start + take.duration]]))
    np.testing.assert_array_equal(got, np.concatenate([values[:, 0], values[-1:, 0]]))


# --- the float32 crowd palette path --------------------------------------------------------------------------------

def baked_take(rng, skeleton: Skeleton, modes=(LINEAR,), keys: int = 12, hold: bool = False) -> Take:
    """Every channel of every bone on one time base (the whole-take float32 sampler's case)."""
    times = np.sort(rng.uniform(0, 2, keys))
    tracks = []
    for i, name in enumerate(skeleton.names):
        rotation = quat_normalize(np.concatenate([0.4 * rng.normal(size=(keys, 3)), np.ones((keys, 1))], axis=1))
        if hold:
            rotation[1:4] = rotation[1]  # equal neighbouring keys: a zero slerp angle
        tracks.append(Track(name, translation=Channel(times, rng.normal(size=(keys, 3)), modes[i % len(modes)]),
                            rotation=Channel(times, rotation, modes[(i + 1) % len(modes)]),
                            scale=Channel(times, 1.0 + 0.2 * rng.normal(size=(keys, 3)), modes[(i + 2) % len(modes)])))
    return Take("baked", tracks, loop=LoopMode.REPEAT)


def chain_skeleton(rng, count: int = 30) -> Skeleton:
    parents = [-1] + [int(rng.integers(0, i)) for i in range(1, count)]
    return Skeleton([f"b{i}" for i in range(count)], np.array(parents), rest_translations=rng.normal(size=(count, 3)))


@pytest.mark.parametrize("kind", ["linear", "step and nearest", "held keys", "separate bases", "cubic"])
def test_float32_crowd_palette_matches_float64(rng, kind):
    from dragonfly_addon.core import sample_palette

    skeleton = chain_skeleton(rng)
    if kind == "separate bases":
        take = random_take(rng, skeleton, shared_times=False, modes=(STEP, NEAREST, LINEAR))
    elif kind == "cubic":
        take = random_take(rng, skeleton, shared_times=True)
    else:
        modes = (STEP, NEAREST, LINEAR) if kind == "step and nearest" else (LINEAR,)
        take = baked_take(rng, skeleton, modes, hold=kind == "held keys")
    offsets = rng.uniform(-1, 4, 700)  # several float32 chunks
    for frame in range(6):  # forward playback through the key cache
        times = offsets + frame / 60.0
        expected = sample_palette(take, skeleton, times)
        got = sample_palette(take, skeleton, times, dtype=np.float32)
        assert got.dtype == np.float32 and got.shape == expected.shape
        scale = max(1.0, float(np.abs(expected).max()))
        assert np.all(np.isfinite(got))
        np.testing.assert_allclose(got, expected, rtol=0, atol=2e-5 * scale)


def test_float32_crowd_palette_shapes_and_refusals(rng):
    from dragonfly_addon.core import DragonflyError, sample_palette

    skeleton = chain_skeleton(rng, 5)
    take = baked_take(rng, skeleton)
    times = rng.uniform(0, 2, (2, 3))
    got = sample_palette(take, skeleton, times, dtype=np.float32)
    assert got.shape == (2, 3, 5, 4, 4)
    np.testing.assert_allclose(got, sample_palette(take, skeleton, times), atol=1e-5)
    assert sample_palette(take, skeleton, 0.5, dtype=np.float32).shape == (5, 4, 4)
    assert sample_palette(take, skeleton, np.zeros(0), dtype=np.float32).shape == (0, 5, 4, 4)
    with pytest.raises(DragonflyError, match="int32"):
        sample_palette(take, skeleton, times, dtype=np.int32)


@pytest.mark.parametrize("modes", [(LINEAR,), (STEP, NEAREST, LINEAR)])
def test_fused_float64_crowd_palette_is_the_separate_jobs_bit_for_bit(rng, modes):
    """On the numpy path (the numba path's agreement is tested in test_kernels.py, at a tolerance)."""
    from dragonfly_addon.core import kernels

    with kernels.numpy_only():
        fused_float64_crowd_palette_is_the_separate_jobs_bit_for_bit(rng, modes)


def fused_float64_crowd_palette_is_the_separate_jobs_bit_for_bit(rng, modes):
    from dragonfly_addon.core import final_poses, sample_palette, to_root
    from dragonfly_addon.core import pose as pose_module

    skeleton = chain_skeleton(rng, 40)
    take = baked_take(rng, skeleton, modes)
    compiled = compile_take(take, skeleton)
    offsets = rng.uniform(-1, 4, 2 * pose_module.CHUNK_BONES // 40 + 7)  # several chunks, a ragged last one
    order = np.arange(40)
    for frame in range(4):  # forward playback through the key cache
        times = offsets + frame / 60.0
        expected = final_poses(to_root(sample(take, skeleton, times), skeleton), skeleton)
        np.testing.assert_array_equal(sample_palette(take, skeleton, times), expected)
        flat = compiled.local_times(times)
        planes = compiled.table.component_planes(flat, order, np.float64, cache_key="planes")
        for got, want in zip(planes, compiled.sample_components(flat, cache_key="components")):
            np.testing.assert_array_equal(got, want)
