"""The numba kernels agree with the numpy path on the layouts real files have.

Each property draws a skeleton (several roots), a take (per-channel time bases, channels missing on most bones,
STEP / NEAREST / LINEAR / CUBICSPLINE) or a mesh (N influences, unweighted vertices), runs one job on both paths
in the same process (``kernels.numpy_only()`` forces the numpy one) and compares at the tolerances the numpy
path's own tests use. They run where numba is installed and skip, with the reason, where it is not.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dragonfly_addon.core import (
    Channel,
    Geometry,
    Interpolation,
    LoopMode,
    Skeleton,
    Take,
    Track,
    final_poses,
    kernels,
    pose_palette,
    sample,
    sample_palette,
    skin,
    to_root,
)
from dragonfly_addon.core import skinning as skinning_module
from dragonfly_addon.core.sampling import KEY_SNAP_ULPS
from dragonfly_addon.core.transforms import compose, quat_normalize

ROOT = Path(__file__).resolve().parents[2]
MODES = (Interpolation.STEP, Interpolation.NEAREST, Interpolation.LINEAR, Interpolation.CUBICSPLINE)
needs_numba = pytest.mark.skipif(not kernels.available(), reason=f"numba kernels not in use: {kernels.active()}")
SETTINGS = settings(max_examples=25, deadline=None)


def both(job):
    """``job()`` on the numba path and on the numpy path."""
    got = job()
    with kernels.numpy_only():
        expected = job()
    return got, expected


def forest(rng, bones: int) -> Skeleton:
    """Bones parents-first with a few roots."""
    parents = [-1] + [int(rng.integers(-1, i)) if rng.random() < 0.1 else int(rng.integers(0, i))
                      for i in range(1, bones)]
    return Skeleton([f"b{i}" for i in range(bones)], np.array(parents), rest_translations=rng.normal(size=(bones, 3)),
                    rest_scales=rng.uniform(0.5, 1.5, (bones, 3)))


def real_layout_take(rng, skeleton: Skeleton, mocap: bool) -> Take:
    """Mocap (rotation on every bone, translation on the root) or sparse: channels missing on most bones, each
    channel its own key times (or a shared base), any interpolation mode."""
    shared = np.sort(rng.uniform(0, 2, 7))
    tracks = []
    for i, name in enumerate(skeleton.names):
        channels = {}
        for kind, width in (("translation", 3), ("rotation", 4), ("scale", 3)):
            if mocap:
                keep = kind == "rotation" or (kind == "translation" and skeleton.parents[i] < 0)
            else:
                keep = rng.random() < 0.3
            if not keep:
                continue
            times = shared if mocap or rng.random() < 0.5 else np.unique(np.sort(rng.uniform(0, 2, rng.integers(1, 9))))
            mode = Interpolation.LINEAR if mocap else MODES[int(rng.integers(0, 4))]
            values = rng.normal(size=(len(times), width))
            if kind == "rotation" and len(times) > 2:
                values[1] = values[2]  # equal neighbouring keys: a zero slerp angle
            extra = {}
            if mode == Interpolation.CUBICSPLINE:
                extra = {"in_tangents": rng.normal(size=values.shape), "out_tangents": rng.normal(size=values.shape)}
            channels[kind] = Channel(times, values, mode, **extra)
        tracks.append(Track(name, **channels))
    loop = (LoopMode.CLAMP, LoopMode.REPEAT, LoopMode.PING_PONG)[int(rng.integers(0, 3))]
    return Take("t", tracks, loop=loop)


def probe_times(rng, take: Take, count: int) -> np.ndarray:
    """Random times, and times a rounding step around keys (the snapping rule's cases)."""
    keys = np.unique(np.concatenate([np.zeros(1)] + [c.times for t in take.tracks for _, c in t.channels()]))
    near = rng.choice(keys, count) + rng.integers(-KEY_SNAP_ULPS - 2, KEY_SNAP_ULPS + 3, count) * np.spacing(
        np.abs(rng.choice(keys, count)) + 1.0)
    return np.where(rng.random(count) < 0.5, near, rng.uniform(-1, 5, count))


def close_rotations(a, b, atol):
    sign = np.where(np.sum(a * b, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    np.testing.assert_allclose(a, b * sign, rtol=0, atol=atol)


@needs_numba
@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), mocap=st.booleans(), count=st.sampled_from([1, 3, 70]))
def test_sampling_agrees(seed, mocap, count):
    rng = np.random.default_rng(seed)
    skeleton = forest(rng, int(rng.integers(1, 25)))
    take = real_layout_take(rng, skeleton, mocap)
    times = probe_times(rng, take, count)
    for frame in range(3):  # forward playback through the cursors
        got, expected = both(lambda frame=frame: sample(take, skeleton, times + frame / 60.0))
        np.testing.assert_allclose(got.translations, expected.translations, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(got.scales, expected.scales, rtol=1e-12, atol=1e-12)
        close_rotations(got.rotations, expected.rotations, 1e-12)


@needs_numba
@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), mocap=st.booleans(), count=st.sampled_from([1, 5, 130]))
def test_palettes_and_to_root_agree(seed, mocap, count):
    rng = np.random.default_rng(seed)
    skeleton = forest(rng, int(rng.integers(1, 25)))
    take = real_layout_take(rng, skeleton, mocap)
    times = probe_times(rng, take, count)
    with kernels.numpy_only():
        reference = final_poses(to_root(sample(take, skeleton, times), skeleton), skeleton)
    scale = max(1.0, float(np.abs(reference).max()))
    for frame in range(3):
        t = times + frame / 60.0
        with kernels.numpy_only():
            reference = final_poses(to_root(sample(take, skeleton, t), skeleton), skeleton)
        np.testing.assert_allclose(sample_palette(take, skeleton, t), reference, rtol=0, atol=1e-12 * scale)
        got32 = sample_palette(take, skeleton, t, dtype=np.float32)
        assert got32.dtype == np.float32
        np.testing.assert_allclose(got32, reference, rtol=0, atol=2e-5 * scale)
    pose = sample(take, skeleton, times)
    got, expected = both(lambda: pose_palette(pose, skeleton))
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12 * scale)
    local = compose(pose.translations, pose.rotations, pose.scales)
    got, expected = both(lambda: to_root(local, skeleton))
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12 * scale)


@needs_numba
@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), mocap=st.booleans(), count=st.sampled_from([1, 7, 200]))
def test_float32_crowd_kernel_agrees_with_the_numpy_float32_path(seed, mocap, count):
    """The fused float32 kernel (sample, compose, to-root, palette in float32, a cursor per character) against the
    numpy float32 path, forward playback and seeks, at that path's tolerance (a few float32 steps of the extent)."""
    rng = np.random.default_rng(seed)
    skeleton = forest(rng, int(rng.integers(1, 70)))
    take = real_layout_take(rng, skeleton, mocap)
    times = probe_times(rng, take, count)
    for frame in (0, 1, 2, 40):  # forward playback through the cursors, then a jump
        t = times + frame / 60.0
        got, expected = both(lambda t=t: sample_palette(take, skeleton, t, dtype=np.float32))
        assert got.dtype == expected.dtype == np.float32
        scale = max(1.0, float(np.abs(expected).max()))
        np.testing.assert_allclose(got, expected, rtol=0, atol=2e-5 * scale)
        assert np.array_equal(np.isfinite(got), np.isfinite(expected))


@needs_numba
@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), mocap=st.booleans())
def test_one_character_fast_path_agrees(seed, mocap):
    """A scalar time takes the one-character fast path (arguments kept on the compiled take): the same palettes
    as the numpy path for every scalar type, through forward playback, seeks and a second skeleton."""
    rng = np.random.default_rng(seed)
    skeleton = forest(rng, int(rng.integers(1, 30)))
    take = real_layout_take(rng, skeleton, mocap)
    for t in [*(float(x) for x in probe_times(rng, take, 6)), *(i / 60.0 for i in range(5)), 2, np.float32(0.25),
              np.float64(1.5)]:
        got, expected = both(lambda t=t: sample_palette(take, skeleton, t))
        assert got.shape == expected.shape == (skeleton.bone_count, 4, 4)
        scale = max(1.0, float(np.abs(expected).max()))
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12 * scale)
    other = forest(rng, skeleton.bone_count)  # same names, other hierarchy: the kept arguments follow it
    got, expected = both(lambda: sample_palette(take, other, 0.5))
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12 * max(1.0, float(np.abs(expected).max())))


@needs_numba
@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), influences=st.sampled_from([1, 3, 4, 8, 12]), batch=st.sampled_from([(), (3,)]),
       dtype=st.sampled_from([np.float32, np.float64]), method=st.sampled_from(["linear", "dual_quaternion"]))
def test_skinning_agrees(seed, influences, batch, dtype, method):
    rng = np.random.default_rng(seed)
    bones, count = 7, int(rng.integers(1, 300))
    joints = rng.integers(0, bones, (count, influences))
    weights = rng.random((count, influences))
    weights[rng.random(count) < 0.2] = 0.0  # unweighted vertices keep their rest position
    extra = {}
    if influences > 4:
        extra = {"extra_joints": joints[:, 4:], "extra_weights": weights[:, 4:]}
    four_joints, four_weights = np.zeros((count, 4), dtype=np.int64), np.zeros((count, 4))  # Geometry keeps 4 + extra
    four_joints[:, :min(4, influences)] = joints[:, :4]
    four_weights[:, :min(4, influences)] = weights[:, :4]
    geometry = Geometry(rng.normal(size=(count, 3)), np.zeros((0, 3), dtype=np.int64),
                        normals=rng.normal(size=(count, 3)), joints=four_joints, weights=four_weights, **extra)
    rotations = quat_normalize(rng.normal(size=batch + (bones, 4)))
    palette = compose(rng.normal(size=batch + (bones, 3)), rotations, rng.uniform(0.5, 2, batch + (bones, 3)))
    (p, n), (p0, n0) = both(lambda: skin(palette, geometry, method=method, dtype=dtype))
    assert p.dtype == n.dtype == dtype and p.shape == p0.shape == batch + (count, 3)
    tolerance = 1e-10 if dtype == np.float64 else 2e-3
    np.testing.assert_allclose(p, p0, rtol=0, atol=tolerance)
    np.testing.assert_allclose(n, n0, rtol=0, atol=tolerance)
    bare, bare0 = both(lambda: skin(palette, positions=geometry.positions, joints=joints, weights=weights,
                                    method=method, dtype=dtype))
    assert bare[1] is None and bare0[1] is None
    np.testing.assert_allclose(bare[0], bare0[0], rtol=0, atol=tolerance)


@needs_numba
def test_threads_give_the_same_bits(rng, monkeypatch):
    count = 3 * skinning_module.BLOCK_VERTICES + 11
    geometry = Geometry(rng.normal(size=(count, 3)), np.zeros((0, 3), dtype=np.int64),
                        normals=rng.normal(size=(count, 3)), joints=rng.integers(0, 6, (count, 4)),
                        weights=rng.random((count, 4)))
    palette = compose(rng.normal(size=(6, 3)), quat_normalize(rng.normal(size=(6, 4))), np.ones((6, 3)))
    skeleton = forest(rng, 20)
    take = real_layout_take(rng, skeleton, mocap=True)
    times = rng.uniform(0, 2, 500)
    for dtype in (np.float32, np.float64):
        a = skin(palette, geometry, dtype=dtype, threads=1)
        b = skin(palette, geometry, dtype=dtype, threads=2)
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    threaded = sample_palette(take, skeleton, times)
    monkeypatch.setenv("DRAGONFLY_THREADS", "1")
    assert np.array_equal(sample_palette(take, skeleton, times), threaded)


@needs_numba
def test_active_path_is_named():
    assert kernels.active().startswith("numba 0.")
    with kernels.numpy_only():
        assert kernels.active() == "numpy (forced)"
        assert kernels.kernels() is None


def test_dragonfly_numba_0_forces_the_numpy_path():
    code = "from dragonfly_addon.core import kernels; print(kernels.active()); print(kernels.available())"
    env = dict(os.environ, DRAGONFLY_NUMBA="0", PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    assert out.split("\n")[:2] == ["numpy (disabled by DRAGONFLY_NUMBA=0)", "False"]


def test_dragonfly_version_names_the_active_path(capsys):
    from dragonfly_addon.core.cli import commands

    assert commands.main(["--version"]) == 0
    line = " ".join(capsys.readouterr().out.split())  # argparse wraps long lines
    assert line.startswith("dragonfly ") and line.endswith(f"; kernels: {kernels.active()}")
    if kernels.available():
        assert "kernels: numba 0." in line
