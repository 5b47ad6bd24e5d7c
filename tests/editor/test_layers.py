"""Delta layers: sparse range edits with falloff over dense mocap (a CMU BVH clip) and small takes; weight, mute,
solo; apply; storage round trip; refusals."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_adapter import make_skeleton, make_takes, quat_close, restore

from dragonfly_addon.core import DragonflyEditError, sample
from dragonfly_addon.core.editor import ModelAdapter, decode_layers, delta_to_text
from dragonfly_addon.core.transforms import euler_to_quat, quat_conjugate, quat_multiply

ASSETS = Path(__file__).resolve().parents[2] / ".." / "shared" / "assets"
CMU = ASSETS / "bvh" / "01_01.bvh"


@pytest.fixture(scope="module")
def mocap_model():
    if not CMU.exists():
        pytest.skip(f"shared asset {CMU} not found")
    from dragonfly_addon.core.formats import read_model
    return read_model(CMU)


@pytest.fixture
def mocap(mocap_model):
    return ModelAdapter(mocap_model.skeleton, mocap_model.takes)


def _angle(a, b):
    return 2 * np.arccos(np.clip(np.abs(np.einsum("...i,...i->...", a, b)), 0, 1))


def test_a_range_edit_offsets_every_key_in_the_range_and_eases_out(mocap):
    take = mocap.active_take
    times = mocap.key_times(take)
    assert len(times) > 240 and np.allclose(np.diff(times), 1 / 120, atol=1e-6)  # 120 fps mocap
    bone = "LeftHand" if "LeftHand" in mocap.skeleton.names else mocap.skeleton.names[-1]
    b = mocap.bone_index(bone)
    start, end, falloff = times[100], times[340], 0.25  # a 2-second range at 120 fps
    q = euler_to_quat(np.array([0.4, 0.0, 0.0]))
    before = sample(mocap.playing_take(take), mocap.skeleton, times)
    mocap.rotate(take, bone, times[200], q, range_start=start, range_end=end, falloff=falloff)
    assert [layer.name for layer in mocap.layers(take)] == ["Layer"]
    assert mocap.layers(take)[0].key_count == 1  # one sparse key edits 241 mocap keys
    after = sample(mocap.playing_take(take), mocap.skeleton, times)
    inside = (times >= start) & (times <= end)
    offset = quat_multiply(quat_conjugate(before.rotations[:, b]), after.rotations[:, b])
    assert all(quat_close(o, q, 1e-9) for o in offset[inside])
    far = (times < start - falloff) | (times > end + falloff)
    assert np.allclose(after.rotations[far], before.rotations[far], atol=1e-12)
    ease = (times > end) & (times < end + falloff)
    angles = _angle(offset[ease], np.array([0, 0, 0, 1.0]))
    assert np.all(np.diff(angles) <= 1e-12) and 0 <= angles.min() < angles.max() < 0.4  # smooth ease out
    others = [i for i in range(mocap.skeleton.bone_count) if i != b]
    assert np.allclose(after.rotations[:, others], before.rotations[:, others], atol=1e-12)
    assert np.array_equal(mocap.edit_take(take).delta.rotations[:, b], np.broadcast_to([0, 0, 0, 1.0], (len(times), 4)))


def test_layers_compose_weight_mute_solo(adapter_small):
    a = adapter_small
    times = a.key_times("walk")
    a.translate("walk", "root", 0.5, [0, 0, 1.0], range_start=0.0, range_end=2.0)
    a.add_layer("walk", "Lift")
    a.scale("walk", "spine", 0.5, [2.0, 2.0, 2.0], range_start=0.0, range_end=2.0)
    base = sample(a.base_take("walk"), a.skeleton, times)
    both = sample(a.playing_take("walk"), a.skeleton, times)
    assert np.allclose(both.translations[:, 0] - base.translations[:, 0], [0, 0, 1])
    assert np.allclose(both.scales[:, 1] / base.scales[:, 1], 2.0)
    a.set_layer("walk", "Layer", weight=0.5)
    half = sample(a.playing_take("walk"), a.skeleton, times)
    assert np.allclose(half.translations[:, 0] - base.translations[:, 0], [0, 0, 0.5])
    a.set_layer("walk", "Lift", solo=True)
    solo = sample(a.playing_take("walk"), a.skeleton, times)
    assert np.allclose(solo.translations, base.translations) and np.allclose(solo.scales[:, 1] / base.scales[:, 1], 2)
    a.set_layer("walk", "Lift", solo=False, mute=True)
    muted = sample(a.playing_take("walk"), a.skeleton, times)
    assert np.allclose(muted.scales, base.scales) and np.allclose(muted.translations, half.translations)


@pytest.fixture
def adapter_small():
    return ModelAdapter(make_skeleton(), make_takes())


def test_a_sparse_take_gets_the_range_corners_as_keys(adapter_small):
    a = adapter_small
    a.rotate("wave", "hand", 0.5, [0.3, 0, 0], range_start=0.4, range_end=0.6, falloff=0.1)
    take = a.playing_take("wave")
    track = next(t for t in take.tracks if t.bone == "hand")
    assert np.allclose(track.rotation.times, [0.0, 0.3, 0.4, 0.5, 0.6, 0.7, 1.0])
    # on the original's keys and outside the falloff the original plays
    original = sample(a.base_take("wave"), a.skeleton, np.array([0.0, 0.2, 0.8, 1.0]))
    assert np.allclose(sample(take, a.skeleton, np.array([0.0, 0.2, 0.8, 1.0])).rotations, original.rotations)


def test_apply_bakes_the_layer_into_the_delta(mocap):
    take = mocap.active_take
    times = mocap.key_times(take)
    mocap.translate(take, 0, times[50], [0.0, 3.0, 0.0], range_start=times[40], range_end=times[90], falloff=0.1)
    mocap.rotate(take, 3, times[60], [0.0, 0.2, 0.0], relative=True, range_start=times[40], range_end=times[90])
    playing = sample(mocap.playing_take(take), mocap.skeleton, times)
    mocap.apply_layer(take, "Layer")
    assert mocap.layers(take) == []
    baked = sample(mocap.playing_take(take), mocap.skeleton, times)
    assert np.allclose(baked.translations, playing.translations, atol=1e-9)
    assert np.all(_angle(baked.rotations, playing.rotations) < 1e-7)


def test_layers_survive_storage_and_old_deltas_have_none(adapter_small):
    a = adapter_small
    a.rotate("walk", "arm", 1.0, [0.1, 0.2, 0.3], range_start=0.5, range_end=1.5, falloff=0.25)
    a.add_layer("walk", "Second")
    a.translate("walk", "root", 0.0, [1.0, 0, 0], range_start=0.0)
    a.set_layer("walk", "Second", weight=0.25, mute=True)
    a.set_active_layer("walk", "Layer")
    back = restore(a)
    for x, y in zip(a.layers("walk"), back.layers("walk")):
        assert (x.name, x.weight, x.mute, x.solo, x.range_start, x.range_end, x.falloff) == \
               (y.name, y.weight, y.mute, y.solo, y.range_start, y.range_end, y.falloff)
        assert np.array_equal(x.times, y.times) and np.array_equal(x.values.rotations, y.values.rotations)
    assert back.active_layer("walk") == "Layer"
    times = np.linspace(0, 2, 17)
    assert np.allclose(back.sample("walk", times).rotations, a.sample("walk", times).rotations)
    assert back.layers("wave") == [] and decode_layers(b"", 4).layers == []


def test_refusals_name_the_problem(adapter_small):
    a = adapter_small
    with pytest.raises(DragonflyEditError, match="ends before it starts"):
        a.rotate("walk", "arm", 1.0, [0.1, 0, 0], range_start=1.5, range_end=0.5)
    with pytest.raises(DragonflyEditError, match="falloff"):
        a.rotate("walk", "arm", 1.0, [0.1, 0, 0], range_start=0.5, range_end=1.5, falloff=-1)
    with pytest.raises(DragonflyEditError, match="no layer called 'Nope'"):
        a.delete_layer("walk", "Nope")
    a.add_layer("walk", "A")
    with pytest.raises(DragonflyEditError, match="already has a layer called 'A'"):
        a.add_layer("walk", "A")
    with pytest.raises(DragonflyEditError, match="not finite"):
        a.set_layer("walk", "A", weight=float("nan"))
    assert delta_to_text(a.edit_take("walk"))  # still storable


def test_add_keyframe_keeps_what_plays_with_a_layer(adapter_small):
    a = adapter_small
    a.rotate("walk", "spine", 0.5, [0.5, 0, 0])
    a.rotate("walk", "spine", 1.0, [0.0, 0.3, 0], range_start=0.0, range_end=2.0)
    probe = np.linspace(0.5, 2.0, 13)
    before = a.sample("walk", probe)
    a.add_keyframe("walk", 1.2)
    after = a.sample("walk", probe)
    assert np.all(_angle(before.rotations, after.rotations) < 1e-7)  # arccos near 1: ~1e-8 noise


@pytest.mark.parametrize("falloff", [0.0, 0.3])
def test_add_keyframe_inside_a_layer_edge_keeps_what_plays_everywhere(adapter_small, falloff):
    """A key added between two key-frames where a layer's range starts (a hard edge, or a falloff) keeps what plays
    at the new key and between it and its neighbours; the layer still plays on top of the new key."""
    a = adapter_small
    times = a.key_times("walk")
    a.rotate("walk", "spine", float(times[1]), [0.6, 0.2, 0], range_start=float(times[1]) - 0.05,
             range_end=float(times[-1]), falloff=falloff)
    a.translate("walk", "root", float(times[1]), [0.0, 0.2, 0.1], relative=True, range_start=float(times[1]) - 0.05,
                range_end=float(times[-1]), falloff=falloff)
    probe = np.linspace(times[0], times[-1], 301)
    before = a.sample("walk", probe)
    new = float(times[0] + 0.7 * (times[1] - 0.05 - times[0]))  # inside the segment holding the edge
    a.add_keyframe("walk", new)
    after = a.sample("walk", probe)
    assert np.all(_angle(before.rotations, after.rotations) < 1e-7)
    assert np.allclose(before.translations, after.translations, atol=1e-12)
    assert a.find_key("walk", new) is not None and a.layers("walk")[0].key_count == 1
    # the layer still plays on top: muting it changes the pose at the new key by the layer's value there
    a.set_layer("walk", "Layer", mute=True)
    muted = a.sample("walk", np.array([new]))
    expected = a.layers("walk")[0].contribution(np.array([new]))
    b = a.bone_index("spine")
    a.set_layer("walk", "Layer", mute=False)
    layered = a.sample("walk", np.array([new]))
    offset = quat_multiply(quat_conjugate(muted.rotations[0, b]), layered.rotations[0, b])
    assert quat_close(offset, expected.rotations[0, b], 1e-9)


def _cubic_take(skeleton, rng, keys: int = 6):
    """Every bone keyed CUBICSPLINE on all three channels with random values and tangents (long segments)."""
    from dragonfly_addon.core import Channel, Interpolation, Take, Track
    times = np.cumsum(rng.uniform(0.3, 1.2, keys))
    tracks = []
    for name in skeleton.names:
        def channel(width, unit=False):
            values = rng.normal(size=(keys, width))
            if unit:
                values /= np.linalg.norm(values, axis=1, keepdims=True)
            return Channel(times, values, Interpolation.CUBICSPLINE, rng.normal(size=(keys, width)),
                           rng.normal(size=(keys, width)))
        tracks.append(Track(name, translation=channel(3), rotation=channel(4, True), scale=channel(3)))
    return Take("cubic", tracks)


@pytest.mark.parametrize("seed", range(4))
def test_a_key_added_in_a_cubicspline_channel_splits_the_segment_exactly(seed):
    """Adding a key never changes what plays: the new key takes the Hermite's value and derivative there (and the
    neighbours' per-second tangents stay), on a take edited elsewhere and with a 0-angle rotate (the random Blender
    test's smallest failing case)."""
    rng = np.random.default_rng(seed)
    skeleton = make_skeleton()
    a = ModelAdapter(skeleton, [_cubic_take(skeleton, rng)])
    times = a.key_times("cubic")
    a.rotate("cubic", 1, float(times[1]), [0.0, 0.0, 0.0])
    a.translate("cubic", 2, float(times[3]), [0.2, 0.0, -0.1], relative=True)
    probe = np.sort(np.concatenate([rng.uniform(times[0] - 0.2, times[-1] + 0.2, 400), times]))
    before = a.sample("cubic", probe)
    for _ in range(5):
        keys = a.key_times("cubic")
        k = int(rng.integers(0, len(keys) - 1))
        if times[3] in (keys[k], keys[k + 1]):  # the translate's delta differs on the two sides (interpolated there)
            continue
        a.add_keyframe("cubic", float(keys[k] + (keys[k + 1] - keys[k]) * rng.uniform(0.1, 0.9)))
        after = a.sample("cubic", probe)
        for field in ("translations", "rotations", "scales"):
            assert np.max(np.abs(getattr(after, field) - getattr(before, field))) <= 1e-12, field


def _kinked_cubic_take(skeleton, rng, keys: int = 8):
    """CUBICSPLINE channels whose in and out tangents differ at every key (a kink), as Blender's component-wise
    LINEAR quaternions and Bezier curves read back."""
    take = _cubic_take(skeleton, rng, keys)
    for track in take.tracks:
        for _, channel in track.channels():
            channel.out_tangents = channel.in_tangents + rng.normal(size=channel.in_tangents.shape) * 2.0
    return take


@pytest.mark.parametrize("seed", range(3))
def test_a_layer_keeps_cubicspline_kinks_and_a_key_added_under_it_moves_nothing(seed):
    """A playing layer (even one adding nothing) leaves kinked CUBICSPLINE channels playing the base exactly where
    its value is constant; a key added anywhere, falloff included, changes nothing that plays (the old layered
    take re-keyed such channels with central differences: 1.75e-3 of CesiumMan's diagonal)."""
    rng = np.random.default_rng(seed)
    skeleton = make_skeleton()
    a = ModelAdapter(skeleton, [_kinked_cubic_take(skeleton, rng)])
    times = a.key_times("cubic")
    probe = np.sort(np.concatenate([rng.uniform(times[0], times[-1], 300), times]))
    base = a.sample("cubic", probe)
    a.rotate("cubic", 0, float(times[2]), [0.0, 0.0, 0.0], range_start=float(times[1]), range_end=float(times[4]))
    layered = a.sample("cubic", probe)
    for field in ("translations", "rotations", "scales"):
        assert np.max(np.abs(getattr(layered, field) - getattr(base, field))) <= 1e-12, field
    a.rotate("cubic", 1, float(times[3]), [0.4, -0.2, 0.3], range_start=float(times[2]), range_end=float(times[4]),
             falloff=float(times[2] - times[0]))
    a.translate("cubic", 2, float(times[3]), [0.2, 0.0, -0.1], relative=True, range_start=float(times[2]),
                range_end=float(times[4]), falloff=float(times[2] - times[0]))
    before = a.sample("cubic", probe)
    for _ in range(6):
        keys = a.key_times("cubic")
        k = int(rng.integers(0, len(keys) - 1))
        a.add_keyframe("cubic", float(keys[k] + (keys[k + 1] - keys[k]) * rng.uniform(0.1, 0.9)))
        after = a.sample("cubic", probe)
        for field in ("translations", "rotations", "scales"):
            assert np.max(np.abs(getattr(after, field) - getattr(before, field))) <= 1e-9, field


@pytest.mark.parametrize("cubic", [False, True])
def test_a_few_bones_layered_take_is_the_full_ones_tracks(cubic, adapter_small):
    """``playing_take(bones=...)`` computed for those bones alone equals their tracks of the full layered take."""
    rng = np.random.default_rng(5)
    skeleton = make_skeleton()
    a = ModelAdapter(skeleton, [_kinked_cubic_take(skeleton, rng)]) if cubic else adapter_small
    take = a.active_take
    times = a.key_times(take)
    a.rotate(take, 1, float(times[2]), [0.3, 0.1, 0.0], range_start=float(times[1]), range_end=float(times[3]),
             falloff=0.2)
    a.scale(take, 2, float(times[2]), [1.1, 1.0, 0.9], range_start=float(times[1]), range_end=float(times[3]),
            falloff=0.2)
    names = skeleton.names
    for bones in ([1], [2, 0], list(range(skeleton.bone_count))):
        a._take_revision[take] += 1  # drop the cache: the few-bones path runs only when the full take is not cached
        part = a.playing_take(take, bones=bones)
        full = a.playing_take(take)
        tracks = {t.bone: t for t in full.tracks}
        assert sorted(t.bone for t in part.tracks) == sorted(names[b] for b in bones if names[b] in tracks)
        for track in part.tracks:
            for (kind, mine), (_, theirs) in zip(track.channels(), tracks[track.bone].channels()):
                np.testing.assert_allclose(mine.times, theirs.times, err_msg=kind)
                np.testing.assert_allclose(mine.values, theirs.values, atol=1e-12, err_msg=kind)
                if mine.in_tangents is not None:
                    np.testing.assert_allclose(mine.in_tangents, theirs.in_tangents, atol=1e-12, err_msg=kind)
                    np.testing.assert_allclose(mine.out_tangents, theirs.out_tangents, atol=1e-12, err_msg=kind)
