"""Compressed takes sampled without being decoded (``core.compressed_sampling``): the same bits as the decoded
take at any time, in any loop mode and interpolation mode, with only the segments the times need in memory."""

from __future__ import annotations

import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_reduction import animated_rigs, seven_bones, smooth_take

from dragonfly_addon.core import AnimatedModel, LoopMode, Take, compress, dfly, sample, sample_palette
from dragonfly_addon.core import compressed_sampling as lazy
from dragonfly_addon.core.compressed import decode, encoding
from dragonfly_addon.core.errors import DragonflyFormatError
from dragonfly_addon.core.formats.bvh import read_bvh

CMU = Path(__file__).resolve().parents[2] / ".." / "shared" / "assets" / "bvh" / "131_01.bvh"


def round_trip(take: Take, skeleton) -> tuple[Take, Take]:
    """(the take as ``core.load`` gives it: compressed, never decoded; the same take decoded eagerly)."""
    data = dfly.dumps(AnimatedModel(skeleton, takes=[take]))
    loaded = dfly.loads(data).takes[0]
    encoded = encoding(loaded)
    assert encoded is not None
    return loaded, decode(encoded, loaded.name, loaded.start, loaded.duration, loaded.loop, loaded.metadata)


def assert_same_pose(a, b):
    for x, y in zip((a.translations, a.rotations, a.scales), (b.translations, b.rotations, b.scales)):
        assert x.shape == y.shape and x.tobytes() == y.tobytes()


def probe_times(take: Take, rng) -> np.ndarray:
    """Key times, midpoints between keys, times before, after and far past the clip (loops)."""
    keys = np.unique(np.concatenate([c.times for t in take.tracks for _, c in t.channels()] + [[take.start]]))
    middles = keys[:-1] + 0.5 * np.diff(keys) if len(keys) > 1 else keys
    span = max(take.duration, 1e-3)
    outside = take.start + span * np.array([-2.5, -0.25, 1.0, 1.5, 3.7])
    return np.concatenate([keys, middles, outside, rng.uniform(take.start - span, take.end + 2 * span, 40)])


@pytest.fixture(params=[(4, 8), (32, 256)], ids=["tiny segments", "default segments"])
def segments(request, monkeypatch):
    monkeypatch.setattr(lazy, "SEGMENT", request.param[0])
    monkeypatch.setattr(lazy, "CHECKPOINT", request.param[1])
    return request.param


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                 HealthCheck.function_scoped_fixture])
@given(animated_rigs(), st.sampled_from([1e-4, 1e-2]), st.sampled_from(list(LoopMode)), st.integers(0, 2 ** 31))
def test_sampling_a_compressed_take_equals_sampling_it_decoded(segments, rig, tolerance, loop, seed):
    skeleton, take = rig
    take = Take(take.name, take.tracks, start=take.start, duration=take.duration, loop=loop, metadata=take.metadata)
    compressed, report = compress(take, skeleton, tolerance, effort="fast")
    if not report.encoded:
        return
    loaded, decoded = round_trip(compressed, skeleton)
    times = probe_times(decoded, np.random.default_rng(seed))
    assert_same_pose(sample(loaded, skeleton, times), sample(decoded, skeleton, times))
    for t in times[:: max(1, len(times) // 12)]:  # one character at a time: the scalar clock path
        assert_same_pose(sample(loaded, skeleton, t), sample(decoded, skeleton, t))
    assert np.array_equal(sample_palette(loaded, skeleton, times), sample_palette(decoded, skeleton, times))
    assert loaded._decoded is None  # sampling never decoded the take whole


@pytest.mark.parametrize("loop", list(LoopMode))
def test_long_takes_forward_playback_and_crowds_match_bit_for_bit(segments, loop):
    skeleton = seven_bones()
    base = smooth_take(skeleton, seconds=12.0, noise=0.002, seed=3)
    take = Take(base.name, base.tracks, start=base.start, duration=base.duration, loop=loop)
    compressed, _ = compress(take, skeleton, 1e-3, 0.1, effort="fast", resample=None)
    loaded, decoded = round_trip(compressed, skeleton)
    frames = np.arange(-30, int(take.duration * 60) + 90) / 60.0 + 0.003  # forward playback, past both ends
    for t in frames:
        assert_same_pose(sample(loaded, skeleton, t), sample(decoded, skeleton, t))
    crowd = np.random.default_rng(1).uniform(-5, take.end + 5, 1500)
    assert np.array_equal(sample_palette(loaded, skeleton, crowd), sample_palette(decoded, skeleton, crowd))
    assert np.array_equal(sample_palette(loaded, skeleton, crowd, np.float32),
                          sample_palette(decoded, skeleton, crowd, np.float32))
    assert loaded._decoded is None


def test_cmu_clip_plays_compressed_and_stays_near_its_stored_bytes():
    if not CMU.exists():
        pytest.skip(f"{CMU} absent")
    model = read_bvh(CMU)
    skeleton = model.skeleton
    compressed, _ = compress(model.takes[0], skeleton, 0.0003 * skeleton.height(), effort="fast", resample=None)
    data = dfly.dumps(AnimatedModel(skeleton, takes=[compressed]))
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        loaded = dfly.loads(data)
        take = loaded.takes[0]
        held = tracemalloc.get_traced_memory()[0] - before
        frames = take.start + np.arange(0, 240) / 120.0
        for t in frames:  # two seconds of playback
            sample(take, skeleton, t)
        playing = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    stored = len(data)
    decoded_bytes = sum(c.times.nbytes + c.values.nbytes for t in compressed.tracks for _, c in t.channels())
    # loaded (streams checked, checkpoints kept) and not yet played: a few times the stored bytes (the skeleton,
    # the checkpoints' arrays and their Python objects); playing adds a few decoded segments and the window's
    # tables, still below the decoded keys
    assert held <= 3 * stored + 64_000 and held < decoded_bytes / 3, (held, stored, decoded_bytes)
    assert playing <= 1.5 * stored + 1_000_000 and playing < decoded_bytes, (playing, stored, decoded_bytes)
    assert take._decoded is None
    decoded = decode(encoding(take), take.name, take.start, take.duration, take.loop, take.metadata)
    assert_same_pose(sample(take, skeleton, frames), sample(decoded, skeleton, frames))


def test_lazy_take_saves_its_encoding_unchanged_and_decodes_when_asked():
    skeleton = seven_bones()
    compressed, _ = compress(smooth_take(skeleton, seconds=3.0, noise=0.002), skeleton, 1e-3, 0.1)
    data = dfly.dumps(AnimatedModel(skeleton, takes=[compressed]))
    loaded = dfly.loads(data).takes[0]
    assert dfly.dumps(AnimatedModel(skeleton, takes=[loaded])) == data
    assert loaded._decoded is None and loaded.key_count == compressed.key_count
    assert loaded.duration == compressed.duration
    for mine, theirs in zip(loaded.tracks, compressed.tracks):  # asked for its keys: decoded, the same numbers
        for (_, a), (_, b) in zip(mine.channels(), theirs.channels()):
            assert a.times.tobytes() == b.times.tobytes() and a.values.tobytes() == b.values.tobytes()
    assert encoding(loaded) is not None


def test_corrupt_stream_is_reported_naming_the_channel_on_first_sampling():
    skeleton = seven_bones()
    compressed, _ = compress(smooth_take(skeleton, seconds=3.0, noise=0.002), skeleton, 1e-3, 0.1)
    encoded = encoding(compressed)
    encoded.unary = np.zeros_like(encoded.unary)  # no residual ends: the streams cannot be read
    take = lazy.lazy_take(encoded, "broken")
    with pytest.raises(DragonflyFormatError, match="unary parts"):
        sample(take, skeleton, 0.5)
