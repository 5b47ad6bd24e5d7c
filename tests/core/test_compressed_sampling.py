"""Compressed takes sampled without being decoded (``core.compressed_sampling``): the same bits as the decoded
take at any time, in any loop mode and interpolation mode, with only the segments the times need in memory."""

from __future__ import annotations

import contextlib
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_reduction import animated_rigs, seven_bones, smooth_take

from dragonfly_addon.core import (
    AnimatedModel,
    LoopMode,
    Take,
    compile_take,
    compress,
    dfly,
    kernels,
    sample,
    sample_palette,
)
from dragonfly_addon.core import compressed as codec
from dragonfly_addon.core import compressed_sampling as lazy
from dragonfly_addon.core.compressed import decode, encoding, take_record_size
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
        take = dfly.loads(data).takes[0]  # the take alone (the skeleton is the caller's)
        held = tracemalloc.get_traced_memory()[0] - before
        tables = take.memory_bytes()
        frames = take.start + np.arange(0, 240) / 120.0
        for t in frames:  # two seconds of playback
            sample(take, skeleton, t)
        playing = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    # measured against the compact record's file (format version 3) when it holds the encoding: the packed record
    # (version 5, ``data``) is ~8 % smaller, and the tables' bytes have not shrunk with it yet (still the goal)
    version = dfly.COMPACT_CODEC_VERSION if codec.compact_exact(encoding(compressed)) else dfly.VERSION
    stored = len(dfly.dumps(AnimatedModel(skeleton, takes=[compressed]), version=version))
    record = take_record_size(compressed, skeleton, version=version)
    decoded_bytes = sum(c.times.nbytes + c.values.nbytes for t in compressed.tracks for _, c in t.channels())
    # loaded and not yet played: the streams as one buffer and small tables, about the stored bytes (Python
    # objects included); playing adds the checkpoints and at most CACHE_BYTES of decoded windows (plus the one in
    # use), below the decoded keys' own bytes and the compiled decoded take's
    assert held <= 1.2 * stored and held <= 1.5 * record, (held, stored, record)
    print(f"held {held} B, record {record} B, file {stored} B, decoded keys {decoded_bytes} B")
    # the buffer (numpy data), and the index first sampling adds (checkpoints, segment keys, per-base plans)
    print(f"tables {tables} B, index {take.memory_bytes() - tables} B")
    assert tables <= 1.15 * record and take.memory_bytes() - tables <= 0.5 * record, (tables, take.memory_bytes(),
                                                                                     record)
    assert playing - held <= lazy.CACHE_BYTES + 300_000, (playing, held)
    sampler = compile_take(take, skeleton)
    assert sampler.memory_bytes() <= lazy.CACHE_BYTES + max(lazy._nbytes(w) for w, _ in sampler._windows.values())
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


def long_take_loaded(loop=LoopMode.REPEAT, seconds=20.0):
    skeleton = seven_bones()
    base = smooth_take(skeleton, seconds=seconds, noise=0.002, seed=5)
    take = Take(base.name, base.tracks, start=base.start, duration=base.duration, loop=loop)
    compressed, _ = compress(take, skeleton, 1e-3, 0.1, effort="fast", resample=None)
    loaded, decoded = round_trip(compressed, skeleton)
    return skeleton, loaded, decoded


def test_random_seeks_decode_only_the_segments_they_need_and_match(segments):
    skeleton, loaded, decoded = long_take_loaded()
    rng = np.random.default_rng(7)
    seeks = rng.uniform(loaded.start - 3, loaded.end + 3, 60)
    for t in seeks:  # one character jumping around: a window of one segment each
        assert_same_pose(sample(loaded, skeleton, t), sample(decoded, skeleton, t))
        assert np.array_equal(sample_palette(loaded, skeleton, t), sample_palette(decoded, skeleton, t))
    sampler = compile_take(loaded, skeleton)
    index = loaded.checkpoints()
    assert index.segments > 8  # the take is many segments long ...
    # ... and every window decoded was one segment (a single time each; a few when a seek happened to land on the
    # segment after the last window's, as forward playback does), never the whole take
    assert all(s1 - s0 < lazy.FORWARD_SEGMENTS for s0, s1 in sampler._windows)
    assert sampler.memory_bytes() <= lazy.CACHE_BYTES + max(lazy._nbytes(w) for w, _ in sampler._windows.values())
    assert loaded._decoded is None


def test_forward_cursors_of_several_characters_match(segments):
    """Three characters playing forward at different offsets through the forward-playback cache slots (cache_key)
    of the window they share, a batch at a time, as the runtime's players do."""
    skeleton, loaded, decoded = long_take_loaded(LoopMode.PING_PONG)
    a, b = compile_take(loaded, skeleton), compile_take(decoded, skeleton)
    offsets = np.array([0.0, 0.37, 5.1])
    for frame in range(0, 600, 3):
        times = offsets + frame / 60.0
        local_a, local_b = a.local_times(times), b.local_times(times)
        assert np.array_equal(local_a, local_b)
        for k, t in enumerate(local_a):  # each character its own slot
            assert_same_pose(a.sample_local(np.array([t]), cache_key=("player", k)),
                             b.sample_local(np.array([t]), cache_key=("player", k)))
    assert loaded._decoded is None


def test_crowds_at_many_times_match_in_both_dtypes(segments):
    skeleton, loaded, decoded = long_take_loaded(LoopMode.CLAMP)
    rng = np.random.default_rng(3)
    for spread in (0.2, 3.0, loaded.duration + 4):  # a crowd within one segment, a few, the whole take
        crowd = loaded.start + rng.uniform(-1, spread, 700)
        assert np.array_equal(sample_palette(loaded, skeleton, crowd), sample_palette(decoded, skeleton, crowd))
        assert np.array_equal(sample_palette(loaded, skeleton, crowd, np.float32),
                              sample_palette(decoded, skeleton, crowd, np.float32))
        assert_same_pose(sample(loaded, skeleton, crowd.reshape(20, 35)), sample(decoded, skeleton,
                                                                                crowd.reshape(20, 35)))
        sampler = compile_take(loaded, skeleton)
        # a crowd over the whole take is sampled a run of CROWD_SEGMENTS segments at a time: no window is larger,
        # and the sampler holds at most CACHE_BYTES of them plus the one in use
        assert all(s1 - s0 < max(lazy.CROWD_SEGMENTS, lazy.FORWARD_SEGMENTS) for s0, s1 in sampler._windows)
        last = sampler._last
        assert last is None or last[0][1] - last[0][0] < max(lazy.CROWD_SEGMENTS, lazy.FORWARD_SEGMENTS)
        assert sampler._cached_bytes <= lazy.CACHE_BYTES
    assert loaded.checkpoints().segments > lazy.CROWD_SEGMENTS  # (so the widest crowd spans several runs)
    assert loaded._decoded is None


def test_forward_playback_decodes_a_few_segments_per_window(segments):
    skeleton, loaded, decoded = long_take_loaded(LoopMode.CLAMP)
    sampler = compile_take(loaded, skeleton)
    frames = loaded.start + np.arange(int(loaded.duration * 60)) / 60.0
    for t in frames:
        assert_same_pose(sample(loaded, skeleton, t), sample(decoded, skeleton, t))
    segments_count = loaded.checkpoints().segments
    # the first window is one segment, every later one FORWARD_SEGMENTS (the last ones fewer at the end)
    assert sampler.decoded_windows <= 2 + segments_count // lazy.FORWARD_SEGMENTS, (sampler.decoded_windows,
                                                                                   segments_count)


@pytest.mark.skipif(not kernels.available(), reason="numba not installed (or DRAGONFLY_NUMBA=0)")
def test_compiled_and_numpy_key_reading_agree(segments):
    """The numba kernel reading lattice keys from a checkpoint gives the numpy path's integers, at windows
    starting on, just after and between checkpoints."""
    _, loaded, _ = long_take_loaded(seconds=8.0)
    index = loaded.checkpoints()
    comps = np.arange(len(loaded._orders))
    count = max(b.count for b in loaded._bases)
    starts = sorted({0, 1, 2, 3, index.spacing - 1, index.spacing, index.spacing + 1, *range(0, count, 13)})
    for a in (a for a in starts if a < count):
        e = min(count, a + 37)
        with kernels.numpy_only():
            expected = lazy._component_keys(loaded, index, comps, a, e)
        assert np.array_equal(lazy._component_keys(loaded, index, comps, a, e), expected), a


def test_several_threads_sampling_one_compressed_take_match():
    import threading

    skeleton, loaded, decoded = long_take_loaded()
    rng = np.random.default_rng(11)
    jobs = [rng.uniform(loaded.start - 1, loaded.end + 1, 40) for _ in range(4)]
    expected = [[sample(decoded, skeleton, t) for t in times] for times in jobs]
    failures = []

    def play(k):
        try:
            for t, want in zip(jobs[k], expected[k]):
                assert_same_pose(sample(loaded, skeleton, t), want)
        except AssertionError as error:  # reported below
            failures.append(error)

    threads = [threading.Thread(target=play, args=(k,)) for k in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert not failures, failures[0]
    assert loaded._decoded is None


def test_loading_checks_the_structure_and_first_sampling_the_streams():
    """A damaged unary stream loads (load reads the structure only) and is refused on first sampling, naming the
    byte offset of the unary parts in the file; so is decoding it whole, and so is ``check``."""
    skeleton = seven_bones()
    compressed, _ = compress(smooth_take(skeleton, seconds=3.0, noise=0.002), skeleton, 1e-3, 0.1)
    data = bytearray(dfly.dumps(AnimatedModel(skeleton, takes=[compressed])))
    unary = encoding(compressed).unary.tobytes()
    at = bytes(data).rindex(unary)  # the compact record ends with the unary parts
    data[at:at + len(unary)] = bytes(len(unary))  # no residual ends
    damaged = dfly.reseal(bytes(data))
    for job in (lambda take: sample(take, skeleton, 0.5), lambda take: take.tracks, lambda take: take.check()):
        take = dfly.loads(damaged).takes[0]  # no error yet
        with pytest.raises(DragonflyFormatError, match="unary parts") as info:
            job(take)
        assert info.value.section == "TAKE" and info.value.offset == at, str(info.value)
        assert str(info.value).startswith(f"TAKE section, byte {at}: take "), str(info.value)


def test_a_compressed_take_pickles_and_plays_the_same():
    """Worker processes get a take by pickle: still compressed, the same bits, saved to the same bytes."""
    import copy
    import pickle

    skeleton, loaded, decoded = long_take_loaded(seconds=4.0)
    times = np.random.default_rng(2).uniform(loaded.start, loaded.end, 50)
    sample(loaded, skeleton, times[:3])  # with its index and a sampler: neither is needed by the copy
    for twin in (pickle.loads(pickle.dumps(loaded)), copy.deepcopy(loaded)):
        assert isinstance(twin, lazy.CompressedTake) and twin._decoded is None
        assert_same_pose(sample(twin, skeleton, times), sample(decoded, skeleton, times))
        assert dfly.dumps(AnimatedModel(skeleton, takes=[twin])) == dfly.dumps(AnimatedModel(skeleton,
                                                                                              takes=[loaded]))


def _table_arrays_of(table) -> dict:
    """Every array (and number) a compiled take's key table holds, the frame-major groups' too, by name."""
    table.groups  # noqa: B018 (built on first use)
    out = {}
    for name, value in vars(table).items():
        if name.startswith("_"):  # locks, caches, the kernels' copies
            continue
        if name in ("groups", "whole"):
            for g, group in enumerate(value if name == "groups" else [value] if value is not None else []):
                for key, item in group.items():
                    if key != "planes":
                        out[f"{name}[{g}].{key}"] = item
        else:
            out[name] = value
    return out


@pytest.mark.parametrize("clip", ["01_01", "131_01"])
def test_a_window_holds_the_tables_the_generic_compile_makes_of_its_keys(clip):
    """A window's tables, built straight from the decoded segment arrays (``CompiledTake.from_slots``), are
    array for array (values, dtypes, shapes) those ``CompiledTake`` makes of a take holding the decoded take's keys
    in the window's key ranges, on real CMU clips at 120 fps; on the numpy path, less the flat per-key arrays only
    the numba kernels read (a window then holds well under two thirds of the generic table's bytes)."""
    path = CMU.parent / f"{clip}.bvh"
    if not path.exists():
        pytest.skip(f"{path} absent")
    model = read_bvh(path)
    skeleton = model.skeleton
    compressed, _ = compress(model.takes[0], skeleton, 0.0003 * skeleton.height(), effort="fast", resample=None)
    take, decoded = round_trip(compressed, skeleton)
    sampler = compile_take(take, skeleton)
    index = take.checkpoints()
    bases = take._channels[:, lazy._BASE].tolist()
    spans = [(0, 0), (1, 1), (index.segments // 2, index.segments // 2 + 3), (index.segments - 1,) * 2]
    assert index.segments > 4
    for s0, s1 in spans:
        window = sampler._build(s0, s1)
        assert window.take.tracks == []  # the clock alone: no tracks kept
        ranges = sampler.key_ranges(s0, s1)
        tracks, i = [], 0
        for track in decoded.tracks:  # the decoded keys in the window's ranges, as the channels hold them
            part = object.__new__(type(track))
            part.bone = track.bone
            for kind in ("translation", "rotation", "scale"):
                channel = getattr(track, kind)
                if channel is not None:
                    lo, hi = ranges[bases[i]]
                    i += 1
                    cut = object.__new__(type(channel))
                    cut.times, cut.values = channel.times[lo:hi], channel.values[lo:hi]
                    cut.interpolation = channel.interpolation
                    cut.in_tangents = None if channel.in_tangents is None else channel.in_tangents[lo:hi]
                    cut.out_tangents = None if channel.out_tangents is None else channel.out_tangents[lo:hi]
                    channel = cut
                setattr(part, kind, channel)
            tracks.append(part)
        generic = lazy.CompiledTake(Take(take.name, tracks, start=take.start, duration=take.duration,
                                         loop=take.loop), skeleton)
        mine, theirs = _table_arrays_of(window.table), _table_arrays_of(generic.table)
        assert {"values", "delta", "rot_next", "base_key_times", "groups[0].rot_values"} <= set(theirs)
        if kernels.kernels() is None:  # a window for the numpy sampler alone: without the flat per-key arrays
            dropped = {"values", "delta", "next_key", "rot_next", "rot_theta", "rot_inv_sin"}
            assert mine.pop("numpy_only") is True and not dropped & set(mine)
            theirs = {name: value for name, value in theirs.items() if name not in dropped}
            assert lazy._window_bytes(window) < 0.65 * lazy._window_bytes(generic)
        assert sorted(mine) == sorted(theirs)
        for name, value in theirs.items():
            if isinstance(value, np.ndarray):
                assert value.dtype == mine[name].dtype and value.shape == mine[name].shape, name
                assert value.tobytes() == mine[name].tobytes(), (clip, (s0, s1), name)
            else:
                assert value == mine[name], (clip, (s0, s1), name)
        if kernels.kernels() is not None:  # the kernels' arrays too
            ours, generic_arrays = kernels.kernels().table_arrays(window.table), \
                kernels.kernels().table_arrays(generic.table)
            for a, b in zip(ours, generic_arrays):
                assert np.asarray(a).tobytes() == np.asarray(b).tobytes()


def _every_fifth_key(take: Take) -> Take:
    """``take`` at 24 fps from 120 (ACL's CMU protocol: every 5th key of each channel, on a uniform clock)."""
    from dragonfly_addon.core import Channel, Track

    tracks = []
    for track in take.tracks:
        channels = {}
        for kind, c in track.channels():
            count = len(c.times[::5])
            step = float(c.times[5] - c.times[0]) if len(c.times) > 5 else 1.0
            channels[kind] = Channel(float(c.times[0]) + step * np.arange(count), c.values[::5].copy(),
                                     c.interpolation)
        tracks.append(Track(track.bone, **channels))
    return Take(take.name, tracks, start=take.start, loop=take.loop)


def _held_per_take(data: bytes, copies: int = 10) -> tuple[Take, float]:
    """A take loaded from ``data`` and the bytes each loaded take holds (tracemalloc over ``copies`` loads kept
    alive, after a full collection: every Python object and array the takes keep, not the interpreter's free
    lists or numpy's small-buffer cache, which one load alone would count)."""
    import gc

    gc.collect()
    tracemalloc.start()
    try:
        gc.collect()
        before = tracemalloc.get_traced_memory()[0]
        takes = [dfly.loads(data).takes[0] for _ in range(copies)]
        gc.collect()
        return takes[0], (tracemalloc.get_traced_memory()[0] - before) / copies
    finally:
        tracemalloc.stop()


@pytest.mark.parametrize("clip", ["01_01", "131_01"])
@pytest.mark.parametrize("rate", [24, 120])
def test_a_loaded_cmu_take_holds_about_a_fifth_more_than_its_record(clip, rate):
    """ACL's CMU protocol (0.01 cm, 3 cm shell): a loaded take holds one buffer and no per-channel objects, about
    1.2x its take record's bytes (everything the take keeps: the Take's own fields, its metadata, the reader's error
    builder); its numpy data alone at most 1.15x the record's bytes; the index first sampling builds is a small
    part of it; and sampling still equals the decoded take."""
    path = CMU.parent / f"{clip}.bvh"
    if not path.exists():
        pytest.skip(f"{path} absent")
    model = read_bvh(path)
    skeleton = model.skeleton
    take = model.takes[0] if rate == 120 else _every_fifth_key(model.takes[0])
    unit = 2.54 / 0.45  # cm per CMU unit
    compressed, _ = compress(take, skeleton, 0.01 / unit, 3.0 / unit, effort="fast", resample=None)
    data = dfly.dumps(AnimatedModel(skeleton, takes=[compressed]))
    loaded, held = _held_per_take(data)
    record = take_record_size(loaded)
    print(f"{clip}@{rate}: held {held:.0f} B per take, record {record} B, {held / record:.3f}x")
    # about 1.2x: 1.05-1.14x on these clips but the shortest (131_01 at 24 fps, 199 frames: 1.24-1.26x from run to
    # run, its rotation lattices' numbers held as float32, 14 per aligned channel, where the packed record stores
    # bfloat16 steps and int16 rotations, and the Take's own objects weigh most); the bound leaves tracemalloc's noise
    assert held <= 1.3 * record, (held, record, held / record)
    assert loaded.memory_bytes() <= 1.15 * record, (loaded.memory_bytes(), record)
    assert [k for k, v in vars(loaded).items() if isinstance(v, np.ndarray)] == ["_buffer"]  # one array
    tables = loaded.memory_bytes()
    times = np.random.default_rng(0).uniform(loaded.start, loaded.end, 30)
    decoded = decode(encoding(loaded), loaded.name, loaded.start, loaded.duration, loaded.loop, loaded.metadata)
    assert_same_pose(sample(loaded, skeleton, times), sample(decoded, skeleton, times))
    index = sum(a.nbytes for a in loaded.checkpoints().arrays())
    # (the index with the per-base plans: 0.37x on the shortest clip, where the aligned frames' basis matrices weigh)
    assert index <= 0.25 * record and loaded.memory_bytes() - tables <= 0.4 * record, (index, record)
    assert loaded._decoded is None


def _with_steps_and_basis(encoded, single: bool):
    """``encoded`` with its first rotation lattice given one step per component and a basis (float32 numbers, as a
    record stores them, or float64 ones no float32 record holds), the lattice indices unchanged."""
    from dragonfly_addon.core.compressed import record_rotation

    for track in encoded.tracks:
        for code in track.channels:
            if code.codec == 1 and code.form == 1:  # LATTICE, RELATIVE
                scale = np.array([1.0, 0.75, 1.25]) if single else np.array([1.0, 0.7, 1.3])
                code.step = np.float64(code.step) * scale
                if single:
                    code.step = code.step.astype(np.float32).astype(np.float64)
                turn = np.array([0.1, -0.2, 0.05, 0.97])
                code.basis = turn / np.linalg.norm(turn)
                while single and not np.array_equal(record_rotation(code.basis), code.basis):
                    code.basis = record_rotation(code.basis)  # (a rotation its float32 numbers give back)
                return encoded
    raise AssertionError("no rotation lattice")


@pytest.mark.parametrize("single", [True, False], ids=["float32 numbers", "float64 numbers"])
def test_per_component_steps_and_a_basis_sample_as_decoded(single):
    """A lattice with one step per component and a basis (what the aligned-frame encoder writes) keeps its numbers
    in the take's flat number table (float32 when they are a record's, float64 otherwise): ``_lattice`` gives them
    back, the encoding comes back the same, and sampling equals the decoded take bit for bit."""
    from dragonfly_addon.core.compressed import decode_tracks

    skeleton = seven_bones()
    compressed, _ = compress(smooth_take(skeleton, seconds=6.0, noise=0.002, seed=2), skeleton, 1e-3, 0.1,
                             effort="fast", resample=None)
    encoded = _with_steps_and_basis(encoding(compressed), single)
    take = lazy.lazy_take(encoded, "turned", compressed.start, compressed.duration, compressed.loop)
    assert take._floats.dtype == (np.float32 if single else np.float64)
    again = take._encoding()
    for mine, theirs in zip((c for t in again.tracks for c in t.channels),
                            (c for t in encoded.tracks for c in t.channels)):
        if theirs.codec == 1:
            assert np.array_equal(np.asarray(mine.step), np.asarray(theirs.step)) and \
                np.ndim(mine.step) == np.ndim(theirs.step)
            assert np.array_equal(mine.base, theirs.base)
            assert (mine.basis is None) == (theirs.basis is None)
            if theirs.basis is not None:
                assert mine.basis.tobytes() == np.asarray(theirs.basis, np.float64).tobytes()
            if theirs.form == 1:
                assert mine.reference.tobytes() == theirs.reference.tobytes()
    decoded = Take("turned", decode_tracks(encoded), start=compressed.start, duration=compressed.duration,
                   loop=compressed.loop)
    times = np.concatenate([np.linspace(take.start - 0.5, take.end + 0.5, 97),
                            np.random.default_rng(5).uniform(take.start, take.end, 40)])
    assert_same_pose(sample(take, skeleton, times), sample(decoded, skeleton, times))
    for t in times[::9]:
        assert_same_pose(sample(take, skeleton, t), sample(decoded, skeleton, t))


@pytest.mark.skipif(not kernels.available(), reason="numba not installed (or DRAGONFLY_NUMBA=0)")
def test_windows_built_for_the_numpy_sampler_are_rebuilt_for_the_kernels():
    """A window built on the numpy path holds no flat per-key arrays (the kernels' tables); when the kernels come
    back (``numpy_only`` ends) such a window is decoded again rather than given to them, and every result stays the
    decoded take's."""
    skeleton, loaded, decoded = long_take_loaded(seconds=6.0)
    times = np.random.default_rng(9).uniform(loaded.start, loaded.end, 25)
    with kernels.numpy_only():
        for t in times:
            assert_same_pose(sample(loaded, skeleton, t), sample(decoded, skeleton, t))
        sampler = compile_take(loaded, skeleton)
        assert all(window.table.numpy_only for window, _ in sampler._windows.values())
        assert np.array_equal(sample_palette(loaded, skeleton, times), sample_palette(decoded, skeleton, times))
    for t in times:  # the kernels again: the same windows are decoded anew, with their flat arrays
        assert_same_pose(sample(loaded, skeleton, t), sample(decoded, skeleton, t))
        assert np.array_equal(sample_palette(loaded, skeleton, t), sample_palette(decoded, skeleton, t))
    assert np.array_equal(sample_palette(loaded, skeleton, times, np.float32),
                          sample_palette(decoded, skeleton, times, np.float32))
    assert not any(getattr(window.table, "numpy_only", False) for window, _ in sampler._windows.values())
    assert loaded._decoded is None


@pytest.mark.parametrize("numpy_path", [True, False], ids=["numpy", "kernels"])
def test_time_bases_equal_only_within_a_window_stay_apart(numpy_path, monkeypatch):
    """Two time bases whose keys agree over a window's key range but not over the take (found by hypothesis: a
    3-key window of two 17-key explicit bases) stay two bases in the window's table, as in the decoded take's: a
    window that merged them sampled the lone channel through the frame-major group, whose slerp rounds differently
    from the flat path's, and missed the decoded take's result by an ulp."""
    from dragonfly_addon.core import Channel, Track
    from dragonfly_addon.core.transforms import quat_normalize

    if not numpy_path and not kernels.available():
        pytest.skip("numba not installed (or DRAGONFLY_NUMBA=0)")
    monkeypatch.setattr(lazy, "SEGMENT", 4)
    monkeypatch.setattr(lazy, "CHECKPOINT", 8)
    skeleton = seven_bones()
    rng = np.random.default_rng(4)
    shared = np.cumsum(rng.uniform(0.02, 0.05, 40))
    apart = shared.copy()
    apart[20:] += 0.011  # the same first 20 key times, then others

    def rotations(times):
        angles = 0.6 * np.sin(np.outer(times, [1.3, 0.7, 2.1]) + rng.uniform(0, 3, 3))
        return quat_normalize(np.concatenate([np.sin(angles / 2), np.ones((len(times), 1))], axis=1))

    tracks = [Track(bone, rotation=Channel(shared, rotations(shared)))
              for bone in ("root", "spine", "chest", "head", "arm")]
    tracks.append(Track("forearm", rotation=Channel(apart, rotations(apart))))
    take = Take("apart", tracks, start=float(shared[0]))
    compressed, _ = compress(take, skeleton, 1e-4, effort="fast", resample=None)
    loaded, decoded = round_trip(compressed, skeleton)
    assert len(loaded._bases) == 2
    times = np.concatenate([shared[:24], shared[:23] + 0.5 * np.diff(shared[:24]), [shared[0] - 1.0]])
    with kernels.numpy_only() if numpy_path else contextlib.nullcontext():
        for t in times:
            assert_same_pose(sample(loaded, skeleton, t), sample(decoded, skeleton, t))
        window = compile_take(loaded, skeleton).window(np.array([shared[1]]))
        assert window.table.base_count == compile_take(decoded, skeleton).table.base_count
