"""Model adapter: every edit, every refusal, storage, and property tests over random edit sequences."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dragonfly_addon.core import Channel, DragonflyEditError, Interpolation, Skeleton, Take, Track, sample
from dragonfly_addon.core.editor import (
    KEY_TOLERANCE,
    ModelAdapter,
    combine,
    decode_delta,
    decode_skeleton,
    decode_take,
    delta_to_text,
    encode_delta,
    encode_skeleton,
    encode_take,
    skeleton_from_text,
    skeleton_to_text,
    take_from_text,
    take_to_text,
)
from dragonfly_addon.core.transforms import euler_to_quat, quat_multiply


def quat_close(a, b, tol=1e-9):
    a, b = np.asarray(a), np.asarray(b)
    return np.allclose(a, b, atol=tol) or np.allclose(a, -b, atol=tol)


def make_skeleton() -> Skeleton:
    return Skeleton(["root", "spine", "arm", "hand"], np.array([-1, 0, 1, 2]),
                    rest_translations=np.array([[0, 0, 0], [0, 1, 0], [0, 1, 0], [0, 0.5, 0.0]]))


def make_takes() -> list[Take]:
    walk = Take("walk", [
        Track("root", translation=Channel(np.array([0.0, 1.0, 2.0]), np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]]))),
        Track("spine", rotation=Channel(np.array([0.0, 0.5, 2.0]),
                                        euler_to_quat(np.array([[0, 0, 0], [0.3, 0, 0], [0, 0.4, 0.0]])))),
        Track("arm", scale=Channel(np.array([0.0, 2.0]), np.array([[1, 1, 1], [2, 2, 2.0]]),
                                   Interpolation.STEP)),
    ])
    wave = Take("wave", [Track("hand", rotation=Channel(np.array([0.0, 1.0]),
                                                        euler_to_quat(np.array([[0, 0, 0.5], [0, 0, -0.5]]))))])
    return [walk, wave]


def stored(adapter: ModelAdapter) -> bytes:
    """Everything the .blend stores of ``adapter`` (skeleton, each take with its delta, the active take), as bytes."""
    parts = [skeleton_to_text(adapter.skeleton).encode(), adapter.active_take.encode()]
    parts += [encode_take(adapter.edit_take(name)) for name in adapter.take_names]
    return b"\0".join(parts)


def restore(adapter: ModelAdapter) -> ModelAdapter:
    """A new adapter from the strings the .blend stores of ``adapter`` (what a reload reads)."""
    skeleton = skeleton_from_text(skeleton_to_text(adapter.skeleton))
    takes = [take_from_text(take_to_text(adapter.edit_take(n)), delta_to_text(adapter.edit_take(n)),
                            skeleton.bone_count) for n in adapter.take_names]
    return ModelAdapter.from_parts(skeleton, takes, adapter.active_take)


@pytest.fixture
def adapter() -> ModelAdapter:
    return ModelAdapter(make_skeleton(), make_takes())


def poses_equal(a, b, tol=1e-9) -> bool:
    dots = np.abs(np.sum(a.rotations * b.rotations, axis=-1))
    return (np.allclose(a.translations, b.translations, atol=tol) and np.allclose(a.scales, b.scales, atol=tol)
            and np.allclose(dots, 1.0, atol=tol))


def test_key_frames_are_the_union_of_channel_times(adapter):
    assert adapter.key_times("walk").tolist() == [0.0, 0.5, 1.0, 2.0]
    assert adapter.key_times("wave").tolist() == [0.0, 1.0]
    assert adapter.take_names == ["walk", "wave"]
    assert adapter.active_take == "walk"


def test_identity_delta_plays_the_original(adapter):
    times = np.linspace(-0.5, 2.5, 61)
    for take in make_takes():
        assert poses_equal(adapter.sample(take.name, times), sample(take, adapter.skeleton, times))


def test_rotate_sets_the_delta_and_plays_original_at_delta(adapter):
    q = adapter.rotate("walk", "spine", 0.5, np.radians([30.0, 0, 0]))
    assert quat_close(q, euler_to_quat(np.radians([30.0, 0, 0])))
    values = adapter.bone_values("walk", "spine", 0.5)
    assert quat_close(values["original"][1], euler_to_quat(np.array([0.3, 0, 0])))
    assert quat_close(values["playing"][1], quat_multiply(values["original"][1], q))
    played = adapter.sample("walk", 0.5)
    assert quat_close(played.rotations[1], euler_to_quat(np.array([0.3 + np.radians(30), 0, 0])))
    # the other keys are untouched
    assert poses_equal(adapter.sample("walk", 2.0), sample(make_takes()[0], adapter.skeleton, 2.0))


def test_rotate_relative_composes_and_accepts_quaternions(adapter):
    adapter.rotate("walk", "spine", 0.0, [0.1, 0, 0])
    adapter.rotate("walk", "spine", 0.0, [0.2, 0, 0], relative=True)
    assert quat_close(adapter.bone_values("walk", "spine", 0.0)["delta"][1], euler_to_quat(np.array([0.3, 0, 0])))
    adapter.rotate("walk", "spine", 0.0, [0, 0, 0, 2.0])
    assert quat_close(adapter.bone_values("walk", "spine", 0.0)["delta"][1], [0, 0, 0, 1])


def test_translate_and_scale_exact_and_relative(adapter):
    adapter.translate("walk", "root", 1.0, [0, 1, 0])
    adapter.translate("walk", "root", 1.0, [0, 0, 2], relative=True)
    values = adapter.bone_values("walk", "root", 1.0)
    assert np.allclose(values["delta"][0], [0, 1, 2])
    assert np.allclose(values["playing"][0], [1, 1, 2])
    adapter.scale("walk", "arm", 2.0, [2, 2, 2])
    adapter.scale("walk", "arm", 2.0, [0.5, 1, 1], relative=True)
    values = adapter.bone_values("walk", "arm", 2.0)
    assert np.allclose(values["delta"][2], [1, 2, 2])
    assert np.allclose(values["playing"][2], [2, 4, 4])
    assert np.allclose(adapter.sample("walk", 2.0).scales[2], [2, 4, 4])


def test_editing_an_unanimated_channel_animates_it_from_rest(adapter):
    assert not adapter.is_animated("walk", "hand")[1]
    adapter.rotate("walk", "hand", 1.0, [0, 0, 0.25])
    assert adapter.is_animated("walk", "hand")[1]
    take = adapter.playing_take("walk")
    assert take.track("hand").rotation.key_count == 4
    assert quat_close(adapter.sample("walk", 1.0).rotations[3], euler_to_quat(np.array([0, 0, 0.25])))
    assert quat_close(adapter.sample("walk", 0.0).rotations[3], [0, 0, 0, 1])


def test_edit_within_tolerance_of_a_key(adapter):
    adapter.translate("walk", "root", 1.0 + KEY_TOLERANCE / 2, [0, 1, 0])
    assert np.allclose(adapter.bone_values("walk", "root", 1.0)["delta"][0], [0, 1, 0])


def test_reset_one_key_and_all_keys(adapter):
    adapter.rotate("walk", "spine", 0.5, [1, 0, 0])
    adapter.rotate("walk", "spine", 2.0, [1, 0, 0])
    adapter.reset("walk", "spine", 0.5)
    assert quat_close(adapter.bone_values("walk", "spine", 0.5)["delta"][1], [0, 0, 0, 1])
    assert not quat_close(adapter.bone_values("walk", "spine", 2.0)["delta"][1], [0, 0, 0, 1])
    adapter.reset("walk", "spine")
    assert poses_equal(adapter.sample("walk", np.linspace(0, 2, 9)),
                       sample(make_takes()[0], adapter.skeleton, np.linspace(0, 2, 9)))


def test_add_keyframe_copies_the_pose_at_that_time(adapter):
    before = adapter.sample("walk", np.linspace(0, 2, 41))
    k = adapter.add_keyframe("walk", 1.5)
    assert k == 3
    assert adapter.key_times("walk").tolist() == [0.0, 0.5, 1.0, 1.5, 2.0]
    # linear / step curves are unchanged by the new key
    assert poses_equal(adapter.sample("walk", np.linspace(0, 2, 41)), before)
    values = adapter.bone_values("walk", "root", 1.5)
    assert np.allclose(values["original"][0], [1.5, 0, 0])
    assert np.allclose(values["delta"][0], 0)
    # step channel: the copy is the preceding key
    assert np.allclose(adapter.bone_values("walk", "arm", 1.5)["original"][2], [1, 1, 1])


def test_add_keyframe_copies_the_delta_too(adapter):
    adapter.translate("walk", "root", 1.0, [0, 2, 0])
    adapter.add_keyframe("walk", 1.5)
    assert np.allclose(adapter.bone_values("walk", "root", 1.5)["delta"][0], [0, 1, 0])


def test_delete_keyframe(adapter):
    adapter.rotate("walk", "spine", 0.5, [1, 0, 0])
    adapter.delete_keyframe("walk", 0.5)
    assert adapter.key_times("walk").tolist() == [0.0, 1.0, 2.0]
    assert adapter.playing_take("walk").track("spine").rotation.key_count == 3
    adapter.check_invariants()


def test_create_take_copies_original_and_delta(adapter):
    adapter.rotate("walk", "spine", 0.5, [1, 0, 0])
    name = adapter.create_take("walk")
    assert name == "walk.001"
    assert adapter.create_take("walk") == "walk.002"
    assert adapter.create_take("walk.001") == "walk.003"
    assert adapter.create_take("walk", "run") == "run"
    times = np.linspace(0, 2, 17)
    assert poses_equal(adapter.sample("run", times), adapter.sample("walk", times))
    adapter.rotate("run", "spine", 0.5, [0, 0, 0])  # independent copies
    assert not poses_equal(adapter.sample("run", 0.5), adapter.sample("walk", 0.5))


def test_delete_take_moves_the_active_take(adapter):
    adapter.set_active_take("wave")
    adapter.delete_take("wave")
    assert adapter.take_names == ["walk"]
    assert adapter.active_take == "walk"


def test_rename_take_keeps_order_and_active(adapter):
    adapter.rename_take("walk", "stroll")
    assert adapter.take_names == ["stroll", "wave"]
    assert adapter.active_take == "stroll"
    assert adapter.playing_take("stroll").name == "stroll"
    adapter.rename_take("stroll", "stroll")


def test_skeleton_without_takes_needs_a_take():
    with pytest.raises(DragonflyEditError, match="at least one take"):
        ModelAdapter(make_skeleton(), [])


def test_take_with_no_tracks_gets_one_key():
    adapter = ModelAdapter(make_skeleton(), [Take("still", [], start=0.0, duration=1.0)])
    assert adapter.key_times("still").tolist() == [0.0]
    adapter.rotate("still", "arm", 0.0, [0.5, 0, 0])
    adapter.add_keyframe("still", 1.0)
    assert adapter.key_times("still").tolist() == [0.0, 1.0]


@pytest.mark.parametrize("edit, message", [
    (lambda a: a.rotate("nope", "spine", 0.0, [0, 0, 0]), "no take called 'nope'"),
    (lambda a: a.rotate("walk", "tail", 0.0, [0, 0, 0]), "no bone called 'tail'"),
    (lambda a: a.rotate("walk", 99, 0.0, [0, 0, 0]), "out of range"),
    (lambda a: a.rotate("walk", "spine", 0.25, [0, 0, 0]), "no key-frame at t=0.25s"),
    (lambda a: a.rotate("walk", "spine", float("nan"), [0, 0, 0]), "not finite"),
    (lambda a: a.rotate("walk", "spine", 0.0, [float("nan"), 0, 0]), "not finite"),
    (lambda a: a.rotate("walk", "spine", 0.0, [0, 0]), "expected 3 or 4 numbers"),
    (lambda a: a.rotate("walk", "spine", 0.0, [0, 0, 0, 0]), "zero quaternion"),
    (lambda a: a.rotate("walk", "spine", 0.0, "abc"), "not a vector"),
    (lambda a: a.translate("walk", "spine", 0.0, [0, float("inf"), 0]), "not finite"),
    (lambda a: a.translate("walk", "spine", "x", [0, 0, 0]), "not a number"),
    (lambda a: a.scale("walk", "spine", 0.0, [1, 0, 1]), "zero on an axis"),
    (lambda a: a.scale("walk", "spine", 0.0, [1, 1, 1, 1]), "expected 3 numbers"),
    (lambda a: a.reset("walk", "nobody", 0.0), "no bone"),
    (lambda a: a.reset("walk", "spine", 0.3), "no key-frame"),
    (lambda a: a.add_keyframe("walk", 1.0), "already has a key-frame at t=1s"),
    (lambda a: a.add_keyframe("walk", 1.0 + KEY_TOLERANCE / 3), "already has a key-frame"),
    (lambda a: a.add_keyframe("walk", 2.5), "outside take 'walk'"),
    (lambda a: a.add_keyframe("walk", -0.1), "outside take"),
    (lambda a: a.add_keyframe("walk", float("nan")), "not finite"),
    (lambda a: a.add_keyframe("ghost", 1.0), "no take"),
    (lambda a: a.delete_keyframe("walk", 0.7), "no key-frame"),
    (lambda a: a.delete_keyframe("ghost", 0.0), "no take"),
    (lambda a: a.create_take("ghost"), "no take"),
    (lambda a: a.create_take("walk", "wave"), "already exists"),
    (lambda a: a.create_take("walk", "   "), "non-empty name"),
    (lambda a: a.rename_take("walk", "  "), "non-empty name"),
    (lambda a: a.rename_take("walk", "wave"), "already exists"),
    (lambda a: a.rename_take("ghost", "x"), "no take"),
    (lambda a: a.rename_take("walk", "x" * 64), "longer than 63"),
    (lambda a: a.delete_take("ghost"), "no take"),
    (lambda a: a.set_active_take("ghost"), "no take"),
])
def test_refusals_change_nothing(adapter, edit, message):
    before = stored(adapter)
    revision = adapter.revision
    with pytest.raises(DragonflyEditError, match=message):
        edit(adapter)
    assert stored(adapter) == before
    assert adapter.revision == revision


def test_refuse_deleting_the_last_key_and_the_last_take():
    adapter = ModelAdapter(make_skeleton(), [make_takes()[1]])
    adapter.delete_keyframe("wave", 0.0)
    before = stored(adapter)
    with pytest.raises(DragonflyEditError, match="at least one key-frame"):
        adapter.delete_keyframe("wave", 1.0)
    with pytest.raises(DragonflyEditError, match="at least one take"):
        adapter.delete_take("wave")
    assert stored(adapter) == before


def test_storage_round_trip(adapter):
    adapter.rotate("walk", "spine", 0.5, [1, 0, 0])
    adapter.translate("wave", "hand", 1.0, [0, 0, 1])
    adapter.add_keyframe("walk", 1.25)
    adapter.set_active_take("wave")
    restored = restore(adapter)
    assert restored.take_names == adapter.take_names
    assert restored.active_take == "wave"
    assert stored(restored) == stored(adapter)
    times = np.linspace(0, 2, 21)
    for name in adapter.take_names:
        assert poses_equal(restored.sample(name, times), adapter.sample(name, times), tol=0)
    edit = adapter.edit_take("walk")
    copy = decode_take(encode_take(edit), 4)
    assert np.array_equal(copy.delta.rotations, edit.delta.rotations)
    assert not np.array_equal(decode_take(encode_take(edit, with_delta=False), 4).delta.rotations,
                              edit.delta.rotations)
    assert np.array_equal(decode_delta(encode_delta(edit), edit.key_count, 4).rotations, edit.delta.rotations)


def _npz(**arrays) -> bytes:
    import io

    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def _take_bytes(edit, **changes) -> bytes:
    """``encode_take`` of ``edit`` with some of its npz members replaced (None: left out)."""
    import io
    import json

    with np.load(io.BytesIO(encode_take(edit, with_delta=False)[8:]), allow_pickle=False) as npz:
        arrays = {key: npz[key] for key in npz.files}
    for key, value in changes.items():
        if value is None:
            del arrays[key]
        elif key == "meta":
            arrays[key] = np.frombuffer(json.dumps(value).encode(), dtype=np.uint8)
        else:
            arrays[key] = value
    body = _npz(**arrays)
    return len(body).to_bytes(8, "little") + body


def _meta(edit) -> dict:
    return {"name": edit.name, "start": 0.0, "duration": 2.0, "loop": 0, "metadata": {}, "cubic": False}


def _unreadable_cases():
    edit = ModelAdapter(make_skeleton(), make_takes()).edit_take("walk")
    meta = _meta(edit)
    skeleton = encode_skeleton(make_skeleton())
    moved = ModelAdapter(make_skeleton(), make_takes())
    moved.rotate("walk", "spine", 0.5, [1, 0, 0])
    delta = encode_delta(moved.edit_take("walk"))
    return [
        # (what used to escape as TypeError / KeyError / IndexError / EOFError ...), the decoder, the message
        ("skeleton missing a key", lambda: decode_skeleton({k: v for k, v in skeleton.items() if k != "parents"}),
         "skeleton is not readable: missing 'parents'"),
        ("skeleton not a dict", lambda: decode_skeleton(["names"]), "skeleton is not readable"),
        ("skeleton names not strings", lambda: decode_skeleton({**skeleton, "names": [1, 2, 3, 4]}),
         "names must be a list of strings"),
        ("skeleton array too short", lambda: decode_skeleton({**skeleton, "rest_scales": "AAAA"}),
         "skeleton is not readable"),
        ("skeleton text not JSON", lambda: skeleton_from_text("{not json"), "skeleton is not readable"),
        ("take empty", lambda: decode_take(b"", 4), "stored take is not readable"),
        ("take truncated", lambda: decode_take(encode_take(edit)[:40], 4), "stored take is not readable"),
        ("take without times", lambda: decode_take(_take_bytes(edit, times=None), 4), "missing"),
        ("take without a name", lambda: decode_take(_take_bytes(edit, meta={**meta, "name": None}), 4),
         "is not a string"),
        ("take header without start", lambda: decode_take(
            _take_bytes(edit, meta={k: v for k, v in meta.items() if k != "start"}), 4), "missing 'start'"),
        ("take header a list", lambda: decode_take(_take_bytes(edit, meta=[1, 2]), 4), "not a JSON object"),
        ("take unknown loop mode", lambda: decode_take(_take_bytes(edit, meta={**meta, "loop": 99}), 4),
         "stored take 'walk' is not readable"),
        ("take of another skeleton", lambda: decode_take(encode_take(edit), 3), "bones of the skeleton: 3"),
        ("take masks of the wrong shape", lambda: decode_take(
            _take_bytes(edit, animated=np.zeros((4, 2), bool)), 4), "channel masks"),
        ("take unknown interpolation", lambda: decode_take(
            _take_bytes(edit, interpolation=np.full((4, 3), 77, np.int8)), 4), "unknown interpolation"),
        ("take text not base64", lambda: take_from_text("@@@", "", 4), "stored take is not readable"),
        ("delta garbage", lambda: decode_delta(b"\xff\x00garbage", 4, 4), "stored delta is not readable"),
        ("delta of another take", lambda: decode_delta(delta, 5, 4), "stored delta has shape"),
        ("delta key out of range", lambda: decode_delta(_npz(
            shape=np.array([4, 4]), keys=np.array([9], np.int32), bones=np.array([0], np.int32),
            translations=np.zeros((1, 3)), rotations=np.array([[0, 0, 0, 1.0]]), scales=np.ones((1, 3))), 4, 4),
         "outside the take"),
        ("delta values of the wrong shape", lambda: decode_delta(_npz(
            shape=np.array([4, 4]), keys=np.array([1], np.int32), bones=np.array([0], np.int32),
            translations=np.zeros((2, 3)), rotations=np.array([[0, 0, 0, 1.0]]), scales=np.ones((1, 3))), 4, 4),
         "translations has shape"),
        ("delta without scales", lambda: decode_delta(_npz(
            shape=np.array([4, 4]), keys=np.array([1], np.int32), bones=np.array([0], np.int32),
            translations=np.zeros((1, 3)), rotations=np.array([[0, 0, 0, 1.0]])), 4, 4), "missing"),
        ("no stored takes", lambda: ModelAdapter.from_parts(make_skeleton(), []), "at least one take"),
        ("two stored takes of one name", lambda: ModelAdapter.from_parts(make_skeleton(), [edit, edit.copy()]),
         "two takes are called 'walk'"),
    ]


@pytest.mark.parametrize("label, decode, message", _unreadable_cases(), ids=lambda v: v if isinstance(v, str) else "")
def test_unreadable_state_is_refused(label, decode, message):
    with pytest.raises(DragonflyEditError, match=message):
        decode()


def test_stored_strings_keep_their_layout():
    """The strings a .blend saved before this layout holds still decode (base64 of the same npz bytes)."""
    import base64

    adapter = ModelAdapter(make_skeleton(), make_takes())
    adapter.rotate("walk", "spine", 0.5, [1, 0, 0])
    edit = adapter.edit_take("walk")
    assert take_to_text(edit) == base64.b64encode(encode_take(edit, with_delta=False)).decode("ascii")
    assert delta_to_text(edit) == base64.b64encode(encode_delta(edit)).decode("ascii")
    import json
    assert json.loads(skeleton_to_text(adapter.skeleton)) == encode_skeleton(adapter.skeleton)


def test_cubic_spline_channels_survive_normalisation():
    times = np.array([0.0, 1.0, 2.0])
    values = np.array([[0, 0, 0], [1, 2, 0], [0, 1, 0.0]])
    tangents = np.array([[1, 0, 0], [0, 1, 0], [-1, 0, 0.0]])
    cubic = Track("root", translation=Channel(times, values, Interpolation.CUBICSPLINE, tangents, tangents))
    other = Track("spine", rotation=Channel(np.array([0.0, 0.5, 2.0]), euler_to_quat(np.zeros((3, 3)))))
    take = Take("cubic", [cubic, other])
    adapter = ModelAdapter(make_skeleton(), [take])
    grid = np.linspace(0, 2, 81)
    assert np.allclose(adapter.sample("cubic", grid).translations, sample(take, adapter.skeleton, grid).translations,
                       atol=1e-6)


def test_combine_formula():
    rng = np.random.default_rng(1)
    from dragonfly_addon.core import LocalPose
    from dragonfly_addon.core.transforms import quat_normalize
    a = LocalPose(rng.normal(size=(2, 3)), quat_normalize(rng.normal(size=(2, 4))), rng.uniform(0.5, 2, (2, 3)))
    d = LocalPose(rng.normal(size=(2, 3)), quat_normalize(rng.normal(size=(2, 4))), rng.uniform(0.5, 2, (2, 3)))
    c = combine(a, d)
    assert np.allclose(c.translations, a.translations + d.translations)
    assert np.allclose(c.rotations, quat_multiply(a.rotations, d.rotations))
    assert np.allclose(c.scales, a.scales * d.scales)


edit_step = st.one_of(
    st.tuples(st.just("rotate"), st.integers(0, 3), st.integers(0, 6),
              st.lists(st.floats(-3, 3), min_size=3, max_size=3), st.booleans()),
    st.tuples(st.just("translate"), st.integers(0, 3), st.integers(0, 6),
              st.lists(st.floats(-3, 3), min_size=3, max_size=3), st.booleans()),
    st.tuples(st.just("scale"), st.integers(0, 3), st.integers(0, 6),
              st.lists(st.floats(-3, 3), min_size=3, max_size=3), st.booleans()),
    st.tuples(st.just("add"), st.floats(-0.5, 2.5)),
    st.tuples(st.just("delete_key"), st.integers(0, 6)),
    st.tuples(st.just("create"), st.integers(0, 5)),
    st.tuples(st.just("delete_take"), st.integers(0, 5)),
    st.tuples(st.just("reset"), st.integers(0, 3), st.integers(0, 6)),
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.integers(0, 5), edit_step), max_size=25))
def test_random_edit_sequences_keep_the_invariants(steps):
    adapter = ModelAdapter(make_skeleton(), make_takes())
    for take_pick, step in steps:
        names = adapter.take_names
        take = names[take_pick % len(names)]
        times = adapter.key_times(take)
        before = stored(adapter)
        try:
            kind = step[0]
            if kind in ("rotate", "translate", "scale"):
                _, bone, key, vector, relative = step
                getattr(adapter, kind)(take, bone, times[key % len(times)], vector, relative=relative)
            elif kind == "add":
                adapter.add_keyframe(take, step[1])
            elif kind == "delete_key":
                adapter.delete_keyframe(take, times[step[1] % len(times)])
            elif kind == "create":
                adapter.create_take(names[step[1] % len(names)])
            elif kind == "delete_take":
                adapter.delete_take(names[step[1] % len(names)])
            else:
                adapter.reset(take, step[1], times[step[2] % len(times)])
        except DragonflyEditError:
            assert stored(adapter) == before  # a refused edit changes nothing
        adapter.check_invariants()
        assert len(adapter.take_names) >= 1
        assert all(len(adapter.key_times(n)) >= 1 for n in adapter.take_names)
        # the stored form is a faithful copy
        assert stored(restore(adapter)) == stored(adapter)
    # resetting every delta gives back the original (which structural edits only re-sampled)
    for name in adapter.take_names:
        for bone in range(4):
            adapter.reset(name, bone)
        edit = adapter.edit_take(name)
        assert poses_equal(adapter.playing_keys(name), edit.original)


@st.composite
def random_take(draw):
    """A take on the 4-bone skeleton: random channels, key times and LINEAR / STEP modes."""
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 31)))
    tracks = []
    for bone in ("root", "spine", "arm", "hand"):
        channels = {}
        for kind, width in (("translation", 3), ("rotation", 4), ("scale", 3)):
            if not draw(st.booleans()):
                continue
            count = draw(st.integers(1, 6))
            times = np.sort(rng.choice(np.arange(0, 48), count, replace=False)) / 24.0
            values = rng.normal(size=(count, width))
            if kind == "scale":
                values = np.abs(values) + 0.5
            mode = draw(st.sampled_from([Interpolation.LINEAR, Interpolation.STEP]))
            channels[kind] = Channel(times, values, mode)
        if channels:
            tracks.append(Track(bone, **channels))
    return Take("random", tracks)


@settings(max_examples=60, deadline=None)
@given(random_take(), st.lists(st.floats(0, 2.5), min_size=1, max_size=4))
def test_identity_delta_gives_back_the_original_take(take, inserted):
    """Normalising to the union of key times and adding key-frames keeps a LINEAR/STEP take's animation."""
    skeleton = make_skeleton()
    adapter = ModelAdapter(skeleton, [take])
    for time in inserted:
        try:
            adapter.add_keyframe("random", time)
        except DragonflyEditError:
            pass  # an existing key or outside the take
    grid = np.linspace(-0.2, 2.2, 97)
    assert poses_equal(adapter.sample("random", grid), sample(take, skeleton, grid), tol=1e-7)


def test_metadata_that_is_not_json_is_kept_as_text():
    take = make_takes()[1]
    take.metadata = {"baked": True, "source": np.float32(2.5), "path": object}
    adapter = ModelAdapter(make_skeleton(), [take])
    restored = restore(adapter)
    assert restored.edit_take("wave").metadata["baked"] is True
    assert restored.edit_take("wave").metadata["source"] == "2.5"
