"""Compressed takes (``core.compress``): the measured bound, the issue's ratio on the CMU clips, the bit packing,
time bases, folding, lossless zero tolerance, read-only decoded arrays and what happens when a take is edited."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_reduction import animated_rigs, model_error, rigs, seven_bones, smooth_take
from test_reduction import same_keys as arrays_equal

from dragonfly_addon.core import (
    AnimatedModel,
    Channel,
    DragonflyValidationError,
    Interpolation,
    Skeleton,
    Take,
    Track,
    compress,
    dfly,
    encoding,
    sample,
)
from dragonfly_addon.core import compressed as fmt  # the compressed-take format
from dragonfly_addon.core.errors import DragonflyFormatError
from dragonfly_addon.core.offline.compression import rice
from dragonfly_addon.core.offline.compression import times as time_bases
from dragonfly_addon.core.offline.reduction import key_times, take_bytes, virtual_vertex_error
from dragonfly_addon.core.transforms import euler_to_quat

ASSETS = Path(__file__).resolve().parents[2] / ".." / "shared" / "assets" / "bvh"


@pytest.fixture
def skeleton() -> Skeleton:
    return seven_bones()


def reloaded(take: Take, skeleton: Skeleton) -> Take:
    return dfly.loads(dfly.dumps(AnimatedModel(skeleton, takes=[take]))).takes[0]


# --- the target on the shared mocap clips -------------------------------------------------------------

@pytest.mark.parametrize("clip", ["01_01", "131_01"])
def test_cmu_clips_compress_ten_to_one_within_the_tolerance(clip):
    path = ASSETS / f"{clip}.bvh"
    if not path.exists():
        pytest.skip(f"shared BVH asset {path} is absent")
    from dragonfly_addon.core.formats.bvh import read_bvh

    model = read_bvh(path)
    skeleton, take = model.skeleton, model.takes[0]
    height = skeleton.height()
    compressed, report = compress(take, skeleton, 3e-4 * height, effort="fast")
    # measured here, independently of the report, at every frame of the clip
    assert model_error(take, compressed, skeleton, report.distance) <= 3e-4 * height
    assert report.bytes_before == take_bytes(take)  # raw float32 keys: the baseline
    assert report.bytes_after == dfly.take_record_size(compressed, skeleton)  # as the file stores it
    assert report.ratio >= 10.0
    assert compressed.track("LHipJoint") is None  # all zero in the file: the rest pose, dropped
    again = reloaded(compressed, skeleton)
    assert arrays_equal(compressed, again) and encoding(again) is not None


CM_PER_UNIT = 2.54 / 0.45  # CMU BVH units: 1 unit = 1/0.45 inch


def every_fifth_frame(take: Take) -> Take:
    """ACL's CMU protocol: the 120 fps clip at 24 fps, on a uniform clock."""
    tracks = []
    for track in take.tracks:
        channels = {}
        for kind, c in track.channels():
            kept = c.values[::5]
            times = float(c.times[0]) + float(c.times[5] - c.times[0]) * np.arange(len(kept))
            channels[kind] = Channel(times, kept.copy(), c.interpolation)
        tracks.append(Track(track.bone, **channels))
    last = max(float(c.times[-1]) for t in tracks for _, c in t.channels())
    return Take(take.name, tracks, start=take.start, duration=last - take.start)


def acl_protocol_clip(name: str):
    """A shared CMU clip on ACL's protocol: (skeleton, its take at 24 fps, hard 0.01 cm, 3 cm shell in its units);
    skips when the asset is absent."""
    path = ASSETS / f"{name}.bvh"
    if not path.exists():
        pytest.skip(f"shared BVH asset {path} is absent")
    from dragonfly_addon.core.formats.bvh import read_bvh

    model = read_bvh(path)
    return model.skeleton, every_fifth_frame(model.takes[0]), 0.01 / CM_PER_UNIT, 3.0 / CM_PER_UNIT


def test_acl_protocol_on_a_cmu_clip_holds_the_hard_bound_and_joint_rounding_lowers_the_error():
    """131_01 at 24 fps, shell 3 cm, hard max 0.01 cm: the encoder's own measurement and an independent one of the
    take read back from its file are within the bound; the same steps rounded jointly err less than rounded to the
    nearest lattice point, for about the same bits."""
    from dragonfly_addon.core.offline.compression.search import Encoder

    skeleton, take, tolerance, distance = acl_protocol_clip("131_01")
    compressed, report = compress(take, skeleton, tolerance, distance, resample=None)
    assert report.encoded and 0 < report.max_error <= tolerance
    back = reloaded(compressed, skeleton)
    measured = virtual_vertex_error(take, back, skeleton, key_times(take), distance)
    assert measured.max() <= tolerance
    assert measured.max() == pytest.approx(report.max_error, rel=1e-6)
    acl_raw = 40 * skeleton.bone_count * len(key_times(take))  # ACL's raw size: 10 float32 per bone per sample
    assert acl_raw / report.bytes_after >= 16.0  # 15.34:1 before joint rounding

    encoder = Encoder(take, skeleton, tolerance, distance)
    nearest = [encoder.candidate(i, 16.0) for i in range(len(encoder.active))]
    joint, _, _ = encoder.round_jointly(nearest)
    assert all(np.array_equal(a.code.step, b.code.step) for a, b in zip(joint, nearest))
    moved = sum(int((a.q != b.q).sum()) for a, b in zip(joint, nearest) if a.q is not None)
    assert moved > 0
    errors = [virtual_vertex_error(take, encoder.take_of(choice), skeleton, encoder.times, distance).max()
              for choice in (nearest, joint)]
    assert errors[1] < 0.8 * errors[0]
    bits = [sum(lattice.bits for lattice in choice) for choice in (nearest, joint)]
    assert bits[1] <= 1.01 * bits[0]


def test_a_rotation_far_from_its_mean_but_within_reach_of_a_centre_stays_relative():
    """Most keys near rest, a short turn to 250 degrees: the mean is too far from the last keys for x, y, z only;
    the minimax reference is not (01_01's hips)."""
    chain = Skeleton(["root", "tip"], [-1, 0], rest_translations=[[0, 0, 0], [1, 0, 0]])
    times = np.arange(241) / 60.0
    turn = np.concatenate([0.05 * np.sin(times[:200] * 7.0), np.linspace(0.0, np.radians(250.0), 41)])
    angles = np.stack([np.zeros_like(times), np.zeros_like(times), turn], -1)
    quats = euler_to_quat(angles, "XYZ")
    from dragonfly_addon.core.offline.compression.lattice import ROTATION_MIN_W, reference_rotation

    aligned = np.where((quats @ quats[0] < 0)[:, None], -quats, quats)
    mean = aligned.mean(axis=0) / np.linalg.norm(aligned.mean(axis=0))
    assert np.abs(quats @ mean).min() < ROTATION_MIN_W  # the mean would not do
    assert np.abs(quats @ reference_rotation(quats)).min() >= ROTATION_MIN_W
    take = Take("turn", [Track("root", rotation=Channel(times, quats))])
    compressed, _ = compress(take, chain, 1e-3, 0.1)
    code = encoding(compressed).tracks[0].channels[0]
    assert code.codec == fmt.LATTICE and code.form == fmt.RELATIVE and code.components == 3
    assert model_error(take, compressed, chain, 0.1) <= 1e-3


# --- the bound on synthetic rigs ----------------------------------------------------------------------------

@pytest.mark.parametrize("tolerance", [1e-5, 1e-4, 1e-3, 1e-2, 5e-2])
@pytest.mark.parametrize("effort", ["fast", "best"])
def test_compressed_take_stays_within_tolerance_at_every_key_time(skeleton, tolerance, effort):
    take = smooth_take(skeleton, noise=0.002)
    compressed, report = compress(take, skeleton, tolerance, 0.1, effort=effort)
    error = model_error(take, compressed, skeleton, 0.1)
    assert error <= tolerance
    assert report.max_error == pytest.approx(error, rel=1e-9, abs=1e-15)
    assert (compressed.name, compressed.start, compressed.duration, compressed.loop, compressed.metadata) == (
        take.name, take.start, take.duration, take.loop, take.metadata)
    assert report.quantized > 0 and report.bytes_after < report.bytes_before


def test_coarser_tolerance_costs_fewer_bytes_and_best_beats_fast(skeleton):
    take = smooth_take(skeleton, seconds=4.0, noise=0.002)
    sizes = [compress(take, skeleton, t, 0.1, effort="fast")[1].bytes_after for t in (1e-4, 1e-3, 1e-2)]
    assert sizes[0] > sizes[1] > sizes[2]
    fast = compress(take, skeleton, 1e-3, 0.1, effort="fast")[1]
    best = compress(take, skeleton, 1e-3, 0.1, effort="best")[1]
    assert best.bytes_after <= fast.bytes_after and best.max_error <= 1e-3
    assert best.evaluations > fast.evaluations


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(rigs(), st.sampled_from([0.0, 1e-4, 1e-3, 1e-2, 1e-1]), st.sampled_from([None, 0.05, 0.5]))
def test_random_rigs_stay_within_tolerance_and_round_trip(rig, tolerance, distance):
    skeleton, take = rig
    compressed, report = compress(take, skeleton, tolerance, distance, effort="fast")
    # the slack is the sampler's own rounding (a rest-pose channel that is dropped played an ulp off the rest)
    assert model_error(take, compressed, skeleton, report.distance) <= tolerance * (1 + 1e-9) + 1e-12
    again = reloaded(compressed, skeleton)
    assert arrays_equal(compressed, again)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(animated_rigs(), st.sampled_from([0.0, 1e-4, 1e-2, 1e-1]))
def test_animated_rigs_with_every_mode_stay_within_tolerance(rig, tolerance):
    skeleton, take = rig
    compressed, report = compress(take, skeleton, tolerance, effort="fast")
    times = key_times(take)
    error = virtual_vertex_error(take, compressed, skeleton, times, report.distance).max(initial=0.0)
    assert error <= tolerance * (1 + 1e-9) + 1e-12
    for track in take.tracks:  # modes are kept, CUBICSPLINE stored verbatim, unless resampled as LINEAR keys
        out = compressed.track(track.bone)
        for kind, channel in track.channels():
            mine = None if out is None else getattr(out, kind)
            if mine is None:
                continue
            if f"{track.bone}/{kind}" in report.resampled:
                assert mine.interpolation == Interpolation.LINEAR and report.sample_rate > 0
                assert channel.interpolation in (Interpolation.LINEAR, Interpolation.CUBICSPLINE)
                continue
            assert mine.interpolation == channel.interpolation
            if channel.interpolation == Interpolation.CUBICSPLINE and report.encoded:
                assert np.array_equal(mine.values, channel.values)
                assert np.array_equal(mine.out_tangents, channel.out_tangents)
    assert arrays_equal(compressed, reloaded(compressed, skeleton))


def test_zero_tolerance_is_lossless(skeleton):
    take = smooth_take(skeleton, noise=0.01)
    compressed, report = compress(take, skeleton, 0.0, 0.1)
    assert report.max_error <= 1e-12 and report.quantized == 0  # the sampler's rounding only
    for track in take.tracks:
        out = compressed.track(track.bone)
        for kind, channel in track.channels():
            mine = None if out is None else getattr(out, kind)
            if mine is None:  # only channels equal to the rest pose may go, and only when exactly so
                assert model_error(take, compressed, skeleton, 0.1) <= 1e-12
                continue
            if len(mine.times) == 1:  # a constant channel, folded
                assert (channel.values == channel.values[0]).all()
                continue
            assert np.array_equal(mine.times, channel.times) and np.array_equal(mine.values, channel.values)


# --- folding, dropping, prediction ---------------------------------------------------------------------------

def test_constant_channel_becomes_one_key_and_rest_channel_disappears(skeleton):
    take = smooth_take(skeleton)
    compressed, report = compress(take, skeleton, 1e-3, 0.1)
    chest = compressed.track("chest").rotation  # a constant 10 degree rotation in smooth_take
    assert chest.key_count == 1
    np.testing.assert_allclose(chest.values[0], take.track("chest").rotation.values[0], atol=1e-4)
    assert compressed.track("head") is None  # the rest rotation all along
    assert compressed.track("hand").translation is None and compressed.track("hand").scale is not None
    assert report.folded >= 1 and report.dropped >= 2


def test_smooth_motion_costs_few_bits_per_value():
    """Second-order prediction makes a smooth curve cheap: far fewer bits than its range needs."""
    chain = Skeleton(["root", "tip"], [-1, 0], rest_translations=[[0, 0, 0], [1, 0, 0]])
    times = np.arange(2001) / 120.0
    path = np.stack([np.sin(times), 0.5 * np.cos(0.7 * times), 0.1 * times], -1) * 10.0
    take = Take("slide", [Track("root", translation=Channel(times, path))])
    compressed, report = compress(take, chain, 1e-4, 0.1, effort="fast")
    step = encoding(compressed).tracks[0].channels[0].step
    range_bits = np.log2(np.ptp(path, axis=0).max() / step)
    assert report.bits_per_value < range_bits / 2
    assert list(encoding(compressed).tracks[0].channels[0].orders) == [2, 2, 2]
    assert model_error(take, compressed, chain, 0.1) <= 1e-4


def test_rotation_that_turns_far_from_its_mean_keeps_four_components():
    chain = Skeleton(["root", "tip"], [-1, 0], rest_translations=[[0, 0, 0], [1, 0, 0]])
    times = np.arange(241) / 60.0
    angles = np.stack([np.zeros_like(times), np.zeros_like(times), np.linspace(0, 2 * np.pi * 1.5, len(times))], -1)
    take = Take("spin", [Track("root", rotation=Channel(times, euler_to_quat(angles, "XYZ")))])
    compressed, _ = compress(take, chain, 1e-3, 0.1)
    code = encoding(compressed).tracks[0].channels[0]
    assert code.codec == fmt.LATTICE and code.form == fmt.PLAIN and code.components == 4
    assert model_error(take, compressed, chain, 0.1) <= 1e-3
    gentle = Take("nod", [Track("root", rotation=Channel(times, euler_to_quat(angles * 0.2, "XYZ")))])
    nod = encoding(compress(gentle, chain, 1e-3, 0.1)[0]).tracks[0].channels[0]
    assert nod.form == fmt.RELATIVE and nod.components == 3


# --- time bases ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("times, kind", [
    (np.arange(50) * (1 / 120), fmt.UNIFORM),  # the BVH reader's frame times
    (0.25 + np.arange(50) * 0.1, fmt.UNIFORM),
    (np.arange(50) / 30.0, fmt.UNIFORM_RATE),  # Blender's: frame / fps
    (np.arange(1, 51) / 24.0, fmt.UNIFORM_RATE),
    (np.arange(50) / 29.97, fmt.UNIFORM_RATE),
    (np.array([0, 1, 3, 4, 9, 10, 11, 30]) * 0.125, fmt.GRID),
    (np.array([0, 1, 3, 4, 9, 10, 11, 30]) / 24.0, fmt.GRID_RATE),
    (np.array([5, 6, 8, 9, 14]) / 60.0, fmt.GRID_RATE),
    (np.array([0.0, 0.013, 0.4, 0.41, 1.7]), fmt.EXPLICIT),
    (np.array([2.5]), fmt.EXPLICIT),
])
def test_time_bases_reproduce_every_time_bit_for_bit(times, kind):
    base = time_bases.time_base(times)
    assert base.kind == kind
    assert np.array_equal(base.materialise(), times)


def test_channels_sharing_key_times_share_one_time_base(skeleton):
    take = smooth_take(skeleton)
    encoded = encoding(compress(take, skeleton, 1e-3, 0.1, effort="fast")[0])
    multi = {e.count for e in encoded.time_bases if e.count > 1}
    assert multi == {take.tracks[0].rotation.key_count}
    assert sum(b.count > 1 for b in encoded.time_bases) == 1


# --- bit packing ----------------------------------------------------------------------------------------------

@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(0, fmt.MAX_WIDTH), st.integers(1, fmt.BLOCK)), min_size=0, max_size=40),
       st.integers(0, 2 ** 32))
def test_pack_and_unpack_are_inverse(blocks, seed):
    rng = np.random.default_rng(seed)
    widths = np.array([w for w, _ in blocks], dtype=np.uint8)
    sizes = np.array([n for _, n in blocks], dtype=np.int64)
    per_value = np.repeat(widths.astype(np.int64), sizes)
    values = np.array([int(rng.integers(0, 2 ** w)) if w else 0 for w in per_value], dtype=np.uint64)
    packed = fmt.pack_bits(values, widths, sizes)
    assert len(packed) == -(-int(per_value.sum()) // 8)
    assert np.array_equal(fmt.unpack_bits(packed, widths, sizes), values)
    assert np.array_equal(fmt.unpack_widths(fmt.pack_widths(widths), len(widths)), widths)


@settings(max_examples=150, deadline=None)
@given(st.lists(st.integers(0, 2 ** 31 - 1) | st.integers(0, 40), min_size=0, max_size=200), st.booleans())
def test_rice_coding_round_trips_and_picks_the_cheapest_parameter(values, spiky):
    residuals = np.array(values, dtype=np.uint64)
    if spiky and len(residuals):
        residuals[::7] = 0
    widths, bits = rice.rice_parameters(residuals)
    _, sizes = fmt.block_layout(np.array([len(residuals)]))
    low, unary = rice.rice_encode(residuals, widths.astype(np.uint8), sizes)
    encoded = fmt.EncodedTake([], [], widths.astype(np.uint8), low, unary)
    assert np.array_equal(fmt.rice_decode(encoded, sizes), residuals)
    # the chosen parameter is the cheapest of all, block by block; the count matches the streams' real size
    padded = np.zeros(len(sizes) * fmt.BLOCK, dtype=np.int64)
    padded[:len(residuals)] = residuals.astype(np.int64)
    blocks = padded.reshape(len(sizes), fmt.BLOCK)
    brute = [min(int((b >> k).sum()) + n * (1 + k) for k in range(32)) for b, n in zip(blocks, sizes)]
    assert bits == sum(brute) + fmt.WIDTH_BITS * len(sizes)
    assert len(low) + len(unary) == pytest.approx((bits - fmt.WIDTH_BITS * len(sizes)) / 8, abs=2)


@pytest.mark.parametrize("unary, count, words", [
    (bytes([0b00000001]), 2, "end after 1 of 2"),
    (bytes([0b00000111]), 2, "residuals need"),  # a third 1 bit: more parts than residuals
    (bytes([0b00000011, 0]), 2, "residuals need 1"),  # a whole byte of padding too many
    (bytes([1]), 0, "no residual"),
    (bytes(600) + bytes([1]), 1, "one of 4800 bits"),
])
def test_bad_unary_streams_are_refused(unary, count, words, monkeypatch):
    monkeypatch.setattr(fmt, "MAX_QUOTIENT", 4096)
    with pytest.raises(DragonflyFormatError, match=words):
        fmt.quotients(np.frombuffer(unary, dtype=np.uint8), count)


def test_block_widths_are_exact_at_powers_of_two():
    values = np.array([0, 1, 2, 3, 4, 2 ** 20 - 1, 2 ** 20, 2 ** 31 - 1], dtype=np.uint64)
    widths = np.concatenate([rice.widths_of(np.array([v], dtype=np.uint64)) for v in values])
    assert list(widths) == [0, 1, 2, 2, 3, 20, 21, 31]


@pytest.mark.parametrize("order", [0, 1, 2])
def test_prediction_reconstructs_the_lattice_exactly(order):
    rng = np.random.default_rng(order)
    q = np.cumsum(np.cumsum(rng.integers(-3, 4, 100))) + 5000
    if order == 0:
        q = q - q.min()
    first = np.diff(q)
    def zigzag(signed):  # 0, -1, 1, -2, 2, ... -> 0, 1, 2, 3, 4, ...
        return np.where(signed >= 0, 2 * signed, -2 * signed - 1).astype(np.uint64)

    residuals = {0: q.astype(np.uint64), 1: zigzag(first), 2: zigzag(np.diff(first))}[order]
    initial = np.array([q[0], first[0] if order == 2 else 0])
    assert np.array_equal(fmt.reconstruct(residuals, order, initial, len(q)), q)


# --- the compressed take as a Take ---------------------------------------------------------------------------

def test_compressed_take_is_read_only_and_samples_like_any_take(skeleton):
    take = smooth_take(skeleton)
    compressed, _ = compress(take, skeleton, 1e-3, 0.1)
    channel = compressed.track("root").rotation
    with pytest.raises(ValueError):
        channel.values[0, 0] = 1.0
    times = np.linspace(-0.5, 3.0, 37)
    pose = sample(compressed, skeleton, times)
    plain = Take(compressed.name, [Track(t.bone, **{k: Channel(c.times.copy(), c.values.copy(), c.interpolation)
                                                    for k, c in t.channels()}) for t in compressed.tracks],
                 start=compressed.start, duration=compressed.duration, loop=compressed.loop)
    expected = sample(plain, skeleton, times)
    np.testing.assert_allclose(pose.rotations, expected.rotations, rtol=0, atol=1e-15)  # renormalised copies
    np.testing.assert_array_equal(pose.translations, expected.translations)


def test_an_edited_compressed_take_is_an_ordinary_take_again(skeleton):
    take = smooth_take(skeleton)
    compressed, _ = compress(take, skeleton, 1e-3, 0.1)
    assert encoding(compressed) is not None
    edited = dataclasses.replace(compressed, tracks=compressed.tracks[1:])
    assert encoding(edited) is None
    swapped = dataclasses.replace(compressed)
    assert encoding(swapped) is None  # a new Take object: it did not come from a decoder
    renamed = Take("other", compressed.tracks, compressed.start, compressed.duration, compressed.loop)
    assert encoding(renamed) is None
    # a channel replaced in place on the very take object is noticed too
    compressed.tracks[0].rotation = Channel(take.tracks[0].rotation.times, take.tracks[0].rotation.values)
    assert encoding(compressed) is None
    loaded = reloaded(edited, skeleton)
    assert encoding(loaded) is None and arrays_equal(loaded, edited)


def test_the_editor_adapter_accepts_a_compressed_take(skeleton):
    from dragonfly_addon.core.editor.adapter import ModelAdapter

    compressed, _ = compress(smooth_take(skeleton), skeleton, 1e-3, 0.1)
    adapter = ModelAdapter(skeleton, [compressed])
    time = float(adapter.key_times("wave")[10])
    adapter.rotate("wave", "spine", time, euler_to_quat(np.radians([0, 0, 15]), "XYZ"))
    playing = adapter.playing_take("wave")
    assert encoding(playing) is None
    playing = dataclasses.replace(playing, name="edited")
    model = dfly.loads(dfly.dumps(AnimatedModel(skeleton, takes=[playing, compressed])))
    assert encoding(model.takes[0]) is None and encoding(model.takes[1]) is not None


def test_report_describes_the_encoding(skeleton):
    take = smooth_take(skeleton, noise=0.002)
    compressed, report = compress(take, skeleton, 1e-3, 0.1, effort="fast")
    encoded = encoding(compressed)
    codes = [c for t in encoded.tracks for c in t.channels]
    assert report.quantized == sum(c.codec == fmt.LATTICE for c in codes)
    assert report.verbatim == sum(c.codec == fmt.RAW for c in codes)
    assert report.stream_bytes == len(encoded.stream) + len(encoded.unary)
    assert report.keys_after == compressed.key_count and report.keys_before == take.key_count
    assert report.as_dict()["ratio"] == pytest.approx(report.bytes_before / report.bytes_after)
    assert report.effort == "fast" and report.seconds > 0


@pytest.mark.parametrize("kwargs, words", [
    ({"tolerance": -1.0}, "tolerance"),
    ({"tolerance": float("nan")}, "tolerance"),
    ({"tolerance": 1e-3, "distance": -1.0}, "distance"),
    ({"tolerance": 1e-3, "effort": "extreme"}, "effort"),
    ({"tolerance": 1e-3, "resample": -5.0}, "resample"),
    ({"tolerance": 1e-3, "resample": "always"}, "resample"),
])
def test_bad_arguments_raise_naming_them(skeleton, kwargs, words):
    with pytest.raises(DragonflyValidationError, match=words):
        compress(smooth_take(skeleton), skeleton, **kwargs)


def test_unknown_bone_is_named(skeleton):
    take = Take("t", [Track("nobody", rotation=Channel([0.0, 1.0], [[0, 0, 0, 1], [0, 0, 0, 1]]))])
    with pytest.raises(DragonflyValidationError, match="nobody"):
        compress(take, skeleton, 1e-3)


def test_take_without_tracks_comes_back_as_it_was(skeleton):
    take = Take("empty", [], duration=1.0)
    compressed, report = compress(take, skeleton, 1e-3)
    assert compressed is take and not report.encoded and report.max_error == 0.0
    assert report.bytes_after == dfly.take_record_size(take, skeleton)


def test_two_hand_set_keys_still_shrink_with_the_compact_record():
    """Two hand-set keys: with the first record (float64 headers) the lattice cost more than the keys themselves
    and the take came back unchanged; the compact record's headers are smaller than the keys' array records."""
    chain = Skeleton(["root", "tip"], [-1, 0], rest_translations=[[0, 0, 0], [1, 0, 0]])
    take = Take("pose", [Track("root", rotation=Channel([0.0, 1.0], euler_to_quat(np.radians([[0, 0, 0], [0, 0, 40]]),
                                                                                       "XYZ")))])
    compressed, report = compress(take, chain, 1e-3, 0.1)
    assert report.encoded and encoding(compressed) is not None
    assert report.bytes_after == dfly.take_record_size(compressed, chain) < dfly.take_record_size(take, chain)
    assert report.keys_after == report.keys_before == 2 and report.max_error <= 1e-3


def test_a_take_whose_poses_overflow_comes_back_unchanged_with_a_note():
    """Scales of 1e160 down a chain overflow float64 in model space: no error can be measured there."""
    chain = Skeleton(["a", "b", "c"], [-1, 0, 1], rest_translations=[[0, 0, 0], [1, 0, 0], [1, 0, 0]])
    times = np.arange(20) / 10.0
    huge = np.tile([1e160, 1e160, 1e160], (20, 1)) * (1 + 0.1 * np.sin(times))[:, None]
    take = Take("wild", [Track("a", scale=Channel(times, huge)), Track("b", scale=Channel(times, huge))])
    compressed, report = compress(take, chain, 1e-3, 0.1)
    assert compressed is take and not report.encoded
    assert "not finite" in report.note and ("'b'" in report.note or "'c'" in report.note)
    assert report.max_error == 0.0


# --- resampling: CUBICSPLINE channels and irregular key times ---------------------------------------------------

def _cubic_take(keys: int = 31, seconds: float = 3.0) -> tuple[Skeleton, Take]:
    """A two-bone arm whose elbow swings on a CUBICSPLINE curve with glTF-style tangents, and a shoulder on LINEAR
    keys at irregular times (as baked or hand-set keys are)."""
    arm = Skeleton(["shoulder", "elbow", "hand"], [-1, 0, 1],
                   rest_translations=[[0, 0, 0], [0.3, 0, 0], [0.25, 0, 0]])
    times = np.linspace(0.0, seconds, keys)
    angle = 0.8 * np.sin(2.0 * times)
    slope = 1.6 * np.cos(2.0 * times)
    half = angle / 2
    values = np.stack([0 * half, 0 * half, np.sin(half), np.cos(half)], -1)
    tangents = np.stack([0 * half, 0 * half, np.cos(half) * slope / 2, -np.sin(half) * slope / 2], -1)
    elbow = Channel(times, values, Interpolation.CUBICSPLINE, tangents, tangents)
    rng = np.random.default_rng(5)
    irregular = np.concatenate([[0.0], np.sort(rng.uniform(0.0, seconds, 60)), [seconds]])
    irregular = np.unique(irregular)
    lift = euler_to_quat(np.stack([0.3 * np.sin(irregular), 0 * irregular, 0.2 * np.cos(3 * irregular)], -1), "XYZ")
    shoulder = Channel(irregular, lift)
    return arm, Take("swing", [Track("shoulder", rotation=shoulder), Track("elbow", rotation=elbow)],
                     metadata={"fps": 30})


def test_cubic_and_irregular_channels_are_resampled_when_that_is_smaller():
    arm, take = _cubic_take()
    tolerance = 1e-3 * arm.height()  # at 3e-4 the irregular keys' kinks would need a grid finer than the cap
    _, kept = compress(take, arm, tolerance, 0.05, resample=None)
    resampled, report = compress(take, arm, tolerance, 0.05)
    assert kept.resampled == [] and kept.sample_rate == 0.0
    assert sorted(report.resampled) == ["elbow/rotation", "shoulder/rotation"] and report.sample_rate > 0
    assert report.bytes_after < kept.bytes_after / 3
    elbow = resampled.track("elbow").rotation
    assert elbow.interpolation == Interpolation.LINEAR
    stored = encoding(resampled)
    code = next(c for t in stored.tracks if t.bone == "elbow" for c in t.channels if c.kind == "rotation")
    base = stored.time_bases[code.time_base]
    assert np.array_equal(base.materialise(), elbow.times)
    assert base.kind == fmt.UNIFORM and base.step == pytest.approx(1.0 / report.sample_rate)
    # the error is measured at the original's key times and between the grid's points, where a LINEAR resampling
    # of a curve is farthest off: both within the tolerance, here independently
    step = 1.0 / report.sample_rate
    between = elbow.times[:-1] + 0.5 * step
    times = np.unique(np.concatenate([key_times(take), elbow.times, between, np.linspace(0, 3, 997)]))
    errors = virtual_vertex_error(take, resampled, arm, times, 0.05)
    assert errors[np.isin(times, np.concatenate([key_times(take), between]))].max() <= tolerance
    assert errors.max() <= 1.5 * tolerance  # anywhere else too, to the resolution of the grid
    assert arrays_equal(resampled, reloaded(resampled, arm))


def test_step_channels_are_never_resampled():
    arm, take = _cubic_take()
    steps = dataclasses.replace(take.tracks[0], rotation=Channel(take.tracks[0].rotation.times,
                                                                 take.tracks[0].rotation.values, Interpolation.STEP))
    take = dataclasses.replace(take, tracks=[steps, take.tracks[1]])
    compressed, report = compress(take, arm, 3e-4 * arm.height(), 0.05)
    assert "shoulder/rotation" not in report.resampled
    assert compressed.track("shoulder").rotation.interpolation == Interpolation.STEP
    np.testing.assert_array_equal(compressed.track("shoulder").rotation.times, take.tracks[0].rotation.times)


def test_a_resampling_rate_can_be_asked_for():
    arm, take = _cubic_take()
    _, report = compress(take, arm, 3e-4 * arm.height(), 0.05, resample=240.0)
    assert report.sample_rate in (0.0, 240.0)  # used only when smaller than the take without resampling
    assert report.max_error <= 3e-4 * arm.height()


# --- aligned frames: a basis and a step per component for a rotation's x, y, z --------------------------------

def _aligned_codes(take: Take) -> dict[str, fmt.ChannelCode]:
    return {t.bone: c for t in encoding(take).tracks for c in t.channels
            if c.codec == fmt.LATTICE and c.basis is not None}


def _residual_bytes(take: Take) -> int:
    encoded = encoding(take)
    return len(encoded.stream) + len(encoded.unary) + -(-fmt.WIDTH_BITS * len(encoded.widths) // 8)


def test_hinges_of_a_cmu_clip_get_an_aligned_frame_that_saves_bits_within_the_bound(monkeypatch):
    """131_01 on ACL's protocol: the knees and elbows (hinges) get a basis and three different steps, the take
    stays within the hard bound (the encoder's measurement and an independent one of the decoded take), decoding
    gives the encoder's values bit for bit, and the residuals are smaller than with no frames at all."""
    from dragonfly_addon.core.offline.compression import search

    skeleton, take, tolerance, distance = acl_protocol_clip("131_01")
    assert search.ALIGNED_FRAMES
    compressed, report = compress(take, skeleton, tolerance, distance, effort="fast", resample=None)
    aligned = _aligned_codes(compressed)
    assert {"LeftKnee", "RightKnee", "LeftElbow", "RightElbow"} <= set(aligned)
    assert "LFingers" not in aligned and "Hips" not in aligned  # no lever or motion difference: one float step
    for bone, code in aligned.items():
        assert code.form == fmt.RELATIVE and np.shape(code.step) == (3,) and (np.asarray(code.step) > 0).all()
        assert np.linalg.norm(code.basis) == pytest.approx(1.0, abs=1e-12)
        if bone.endswith(("Knee", "Elbow")):  # the lever along the hinge differs from the lever across it
            assert len(set(code.step)) >= 2
    plain = [c for t in encoding(compressed).tracks for c in t.channels
             if c.codec == fmt.LATTICE and c.basis is None]
    assert plain and all(np.ndim(c.step) == 0 for c in plain)

    encoded = encoding(compressed)
    decoded = fmt.decode(encoded, take.name, take.start, take.duration, take.loop, take.metadata)
    assert arrays_equal(decoded, compressed)
    measured = virtual_vertex_error(take, decoded, skeleton, key_times(take), distance)
    assert 0 < measured.max() <= tolerance
    assert measured.max() == pytest.approx(report.max_error, rel=1e-9)
    back = reloaded(compressed, skeleton)  # the packed record holds the frames
    assert arrays_equal(back, compressed) and _aligned_codes(back).keys() == aligned.keys()
    old = dfly.loads(dfly.dumps(AnimatedModel(skeleton, takes=[compressed]), version=dfly.COMPACT_CODEC_VERSION))
    assert encoding(old.takes[0]) is None and arrays_equal(old.takes[0], compressed)  # v3: the keys, nothing lost

    monkeypatch.setattr(search, "ALIGNED_FRAMES", False)
    without, _ = compress(take, skeleton, tolerance, distance, effort="fast", resample=None)
    assert not _aligned_codes(without)
    assert _residual_bytes(compressed) <= 0.95 * _residual_bytes(without)  # measured: 12,198 vs 13,384
    # the take's record, frames' headers included: measured 12,970 vs 13,866 bytes
    assert fmt.take_record_size(compressed, skeleton) <= 0.96 * fmt.take_record_size(without, skeleton)


def test_an_aligned_lattice_is_the_relative_rotation_measured_along_its_basis():
    """The encoder's lattice components are ``R(basis)^T xyz`` of the relative rotation; ``dequantize`` turns the
    lattice points back into the rotations the encoder measured, and a per-component step coarsens one axis."""
    path = ASSETS / "131_01.bvh"
    if not path.exists():
        pytest.skip(f"shared BVH asset {path} is absent")
    from dragonfly_addon.core.formats.bvh import read_bvh
    from dragonfly_addon.core.offline.compression.lattice import relative_rotation
    from dragonfly_addon.core.offline.compression.search import Encoder

    model = read_bvh(path)
    skeleton, take = model.skeleton, every_fifth_frame(model.takes[0])
    encoder = Encoder(take, skeleton, 0.01 / CM_PER_UNIT, 3.0 / CM_PER_UNIT)
    knee = next(i for i, e in enumerate(encoder.active) if skeleton.names[e.bone] == "LeftKnee"
                and e.kind == "rotation")
    assert len(encoder.frames[knee]) == 1
    lattice = encoder.candidate(knee, 16.0, frame=1)
    plain = encoder.candidate(knee, 16.0, frame=0)
    assert lattice.code.basis is not None and plain.code.basis is None and np.ndim(plain.code.step) == 0
    assert encoder.candidate(knee, 16.0).bits == min(lattice.bits, plain.bits)
    assert lattice.bits < plain.bits
    found = lattice.grid
    _, relative = relative_rotation(encoder.active[knee].values)
    along = found.base + found.scaled * found.step
    assert np.allclose(fmt.in_basis(along, fmt.basis_matrix(found.basis)), relative[:, :3], atol=1e-12)
    played = fmt.dequantize(lattice.code, lattice.q)
    assert np.array_equal(played, lattice.values)
    assert np.abs(np.abs(np.einsum("ki,ki->k", played, encoder.active[knee].values)) - 1.0).max() < 1e-4
    coarser = encoder.candidate(knee, 16.0, (1.0, 1.0, 2.0), frame=1)  # the hinge's own axis, the most motion
    assert np.array_equal(coarser.code.step, lattice.code.step * [1.0, 1.0, 2.0])
    assert coarser.bits < lattice.bits


@st.composite
def hinge_chains(draw):
    """Chains of 2-5 bones, each turning about its own random hinge axis (and a little off it) over 80-240 keys,
    some with scales: the rotations a frame aligned with the motion codes cheaply."""
    count = draw(st.integers(2, 5))
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 31)))
    skeleton = Skeleton([f"b{i}" for i in range(count)], list(range(-1, count - 1)),
                        rest_translations=rng.normal(0, 1, (count, 3)),
                        rest_scales=rng.uniform(0.5, 2.0, (count, 3)) if draw(st.booleans()) else None)
    keys = draw(st.integers(80, 240))
    times = np.arange(keys) / 30.0
    tracks = []
    for i in range(count):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = rng.uniform(0.2, 2.0) * np.sin(rng.uniform(0.5, 4.0) * times + rng.uniform(0, 6)) + rng.uniform(-1, 1)
        wobble = rng.uniform(0, 0.05) * rng.standard_normal((keys, 3)).cumsum(axis=0) / np.sqrt(keys)
        half = (angle[:, None] * axis + wobble) / 2.0
        norm = np.linalg.norm(half, axis=1, keepdims=True)
        quats = np.concatenate([np.sin(norm) * half / np.maximum(norm, 1e-12), np.cos(norm)], axis=1)
        tracks.append(Track(f"b{i}", rotation=Channel(times, quats)))
    tracks[0] = Track("b0", translation=Channel(times, rng.normal(0, 0.1, (keys, 3)).cumsum(axis=0)),
                      rotation=tracks[0].rotation)
    return skeleton, Take("hinges", tracks, duration=float(times[-1]))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(hinge_chains(), st.sampled_from([1e-4, 1e-3, 1e-2]), st.sampled_from(["fast", "best"]))
def test_random_hinge_chains_with_aligned_frames_stay_within_tolerance(rig, tolerance, effort):
    skeleton, take = rig
    compressed, report = compress(take, skeleton, tolerance, 0.1, effort=effort, resample=None)
    assert model_error(take, compressed, skeleton, 0.1) <= tolerance * (1 + 1e-9) + 1e-12
    assert report.encoded and report.max_error <= tolerance
    encoded = encoding(compressed)
    decoded = fmt.decode(encoded, take.name, take.start, take.duration, take.loop, take.metadata)
    assert arrays_equal(decoded, compressed)
    for code in _aligned_codes(compressed).values():
        assert np.shape(code.step) == (3,) and (np.asarray(code.step) > 0).all()
    back = reloaded(compressed, skeleton)
    assert arrays_equal(back, compressed) and _aligned_codes(back).keys() == _aligned_codes(compressed).keys()
