"""``.dfly`` layers (format version 4, the LAYR section): round trips through the file and the editor, files without
layers unchanged, and one test per field of the section refused at its byte offset with a message naming it."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from test_dfly import build_model
from test_dfly_corruption import entries, patched, refused

from dragonfly_addon import core
from dragonfly_addon.core import dfly, sample
from dragonfly_addon.core.editor import ModelAdapter
from dragonfly_addon.core.model import AnimatedModel


def _edited(model: AnimatedModel) -> tuple[ModelAdapter, AnimatedModel]:
    """An adapter with two layers on the first take ("Fix": a range edit with falloff on two bones and channels,
    "Fiy": muted, weighted) and the model it exports."""
    a = ModelAdapter(model.skeleton, model.takes)
    take = model.takes[0].name
    names = model.skeleton.names
    a.add_layer(take, "Fix")
    a.rotate(take, names[2], 0.5, [0.3, -0.1, 0.2], range_start=0.25, range_end=0.75, falloff=0.125)
    a.translate(take, names[0], 0.6, [0.0, 0.5, 0.0], range_start=0.25, range_end=0.75, falloff=0.125)
    a.add_layer(take, "Fiy")
    a.scale(take, names[3], 0.3, [1.5, 1.0, 1.0], range_start=0.1, range_end=0.4)
    a.set_layer(take, "Fiy", weight=0.5, mute=True)
    a.set_active_layer(take, "Fix")
    takes = [a.export_take(name) for name in a.take_names]
    return a, AnimatedModel(model.skeleton, model.geometry, model.materials, takes, model.name)


@pytest.fixture(scope="module")
def edited():
    return _edited(build_model(vertices=12, bones=5))


@pytest.fixture(scope="module")
def data(edited):
    return dfly.dumps(edited[1])


def test_layers_round_trip_bit_exactly_and_reopen_in_the_editor(edited, data, tmp_path):
    adapter, model = edited
    assert struct.unpack_from("<I", data, 8)[0] == dfly.LAYERS_VERSION
    assert entries(data)[b"LAYR"][3] == 1  # one take has layers
    core.save(model, tmp_path / "layered.dfly")
    for back in (dfly.loads(data), core.load(tmp_path / "layered.dfly")):
        take, stored = back.takes[0], model.takes[0].layers
        assert take.layers is not None and all(t.layers is None for t in back.takes[1:])
        assert take.layers.active == stored.active == 0
        for x, y in zip(stored.layers, take.layers.layers, strict=True):
            assert (x.name, x.weight, x.mute, x.solo, x.range_start, x.range_end, x.falloff) == \
                   (y.name, y.weight, y.mute, y.solo, y.range_start, y.range_end, y.falloff)
            assert x.times.tobytes() == y.times.tobytes() and list(x.tracks) == list(y.tracks)
            for bone in x.tracks:
                assert list(x.tracks[bone]) == list(y.tracks[bone])
                for kind in x.tracks[bone]:
                    assert x.tracks[bone][kind].tobytes() == y.tracks[bone][kind].tobytes()
        for xt, yt in zip(stored.base.tracks, take.layers.base.tracks, strict=True):
            for (kx, cx), (ky, cy) in zip(xt.channels(), yt.channels(), strict=True):
                assert kx == ky and cx.values.tobytes() == cy.values.tobytes()
        # the editor reopens the file's take with its layers, playing what it played
        reopened = ModelAdapter(back.skeleton, back.takes)
        name = take.name
        assert [layer.name for layer in reopened.layers(name)] == ["Fix", "Fiy"]
        assert reopened.active_layer(name) == "Fix" and reopened.layers(name)[1].mute
        times = np.linspace(take.start - 0.1, take.end + 0.1, 97)
        for field in ("translations", "rotations", "scales"):
            want = getattr(adapter.sample(name, times), field)
            assert np.allclose(getattr(reopened.sample(name, times), field), want, atol=1e-12)
            # and a player that knows nothing of layers plays the same motion from the take's tracks
            assert np.allclose(getattr(sample(take, back.skeleton, times), field), want, atol=1e-12)


def test_a_model_without_layers_writes_the_old_versions(edited):
    model = build_model(vertices=12, bones=5)
    data = dfly.dumps(model)
    assert struct.unpack_from("<I", data, 8)[0] == dfly.BASE_VERSION and b"LAYR" not in entries(data)
    # an adapter's export of a take without layers carries none
    adapter = ModelAdapter(model.skeleton, model.takes)
    assert adapter.export_take(model.takes[1].name).layers is None


# ----------------------------------------------------------------------------------------------------- offsets


def _string_end(data: bytes, at: int) -> int:
    return at + 4 + struct.unpack_from("<I", data, at)[0]


def _array_data(data: bytes, at: int) -> tuple[int, int]:
    """(data offset, end offset) of the array record at ``at``."""
    _code, ndim, _flags = struct.unpack_from("<BBH", data, at)
    shape = struct.unpack_from(f"<{ndim}Q", data, at + 4)
    start = at + 4 + 8 * ndim
    start += -start % 16
    return start, start + 8 * int(np.prod(shape))


def _keyed_tracks_end(data: bytes, at: int) -> int:
    count = struct.unpack_from("<I", data, at)[0]
    pos = at + 4
    for _ in range(count):
        pos = _string_end(data, pos)
        mask = data[pos]
        pos += 1
        for bit in (1, 2, 4):
            if mask & bit:
                mode = data[pos]
                pos += 1
                for _ in range(4 if mode == 3 else 2):
                    pos = _array_data(data, pos)[1]
    return pos


@pytest.fixture(scope="module")
def at(data):
    """Byte offsets of the LAYR section's fields (by the layout in docs/dfly-format.md)."""
    section = entries(data)[b"LAYR"][1]
    out = {"take name": section}
    out["counts"] = _string_end(data, section)
    out["base"] = out["counts"] + 8
    out["layer name"] = _keyed_tracks_end(data, out["base"])
    out["values"] = _string_end(data, out["layer name"])
    out["times"] = out["values"] + 34
    out["times data"], out["track count"] = _array_data(data, out["times"])
    out["bone"] = out["track count"] + 4
    out["mask"] = _string_end(data, out["bone"])
    out["keys"] = out["mask"] + 1
    return out


def test_the_offsets_follow_the_documented_layout(data, at):
    assert data[at["take name"] + 4:at["counts"]] == b"take_clamp"
    assert data[at["layer name"] + 4:at["values"]] == b"Fix"
    assert struct.unpack_from("<dddd", data, at["values"]) == (1.0, 0.25, 0.75, 0.125)


def test_layers_of_an_unknown_take(data, at):
    e = refused(dfly.reseal(data.replace(b"take_clamp", b"take_clamq", 2).replace(b"take_clamq", b"take_clamp", 1)),
                "LAYR",
                "which the TAKE section does not have")
    assert e.offset == at["take name"]


def test_active_layer_and_counts(data, at):
    assert refused(patched(data, at["counts"], "I", 2), "LAYR", "active layer 2 out of range").offset == \
        at["counts"]
    refused(patched(data, at["counts"] + 4, "I", 1 << 30), "LAYR", "layers of take 'take_clamp' need at least")


def test_base_tracks_are_checked_like_a_take(data, at):
    count = struct.unpack_from("<I", data, at["base"])[0]
    refused(patched(data, at["base"], "I", count + 10 ** 6), "LAYR", "tracks of take .*base.* need at least")


@pytest.mark.parametrize("field, offset, value, match", [
    ("weight", 0, float("nan"), "layer 'Fix': weight nan is not finite"),
    ("range start", 8, float("nan"), "layer 'Fix': range start nan is not valid"),
    ("range end", 16, 0.0, "layer 'Fix': range end 0.0 is not valid"),
    ("falloff", 24, -1.0, "layer 'Fix': falloff -1.0 must be finite and >= 0"),
])
def test_layer_numbers(data, at, field, offset, value, match):
    assert refused(patched(data, at["values"] + offset, "d", value), "LAYR", match).offset == at["values"] + offset


@pytest.mark.parametrize("flag, offset", [("mute", 32), ("solo", 33)])
def test_layer_flags(data, at, flag, offset):
    e = refused(patched(data, at["values"] + offset, "B", 2), "LAYR", f"layer 'Fix': {flag} flag 2")
    assert e.offset == at["values"] + offset


def test_layer_key_times_must_increase(data, at):
    second = struct.unpack_from("<d", data, at["times data"] + 8)[0]
    e = refused(patched(data, at["times data"], "d", second + 1.0), "LAYR", "key times must be strictly increasing")
    assert e.offset == at["times data"] + 8


def test_layer_names(data, at):
    e = refused(dfly.reseal(data.replace(b"\x03\x00\x00\x00Fiy", b"\x03\x00\x00\x00Fix")), "LAYR",
                "two layers have the same name")
    assert e.offset == at["counts"]


def test_layer_tracks(data, at):
    refused(patched(data, at["track count"], "I", 1 << 30), "LAYR", "tracks of take 'take_clamp' layer 'Fix'")
    bone = data[at["bone"] + 4:at["mask"]]
    e = refused(dfly.reseal(data[:at["bone"] + 4] + b"?" * len(bone) + data[at["mask"]:]), "LAYR",
                "track for unknown bone")
    assert e.offset == at["bone"]
    for mask in (0, 8):
        e = refused(patched(data, at["mask"], "B", mask), "LAYR", f"channel mask {mask:#x}")
        assert e.offset == at["mask"]


def test_layer_key_count_must_match_its_times(data, at):
    rows = struct.unpack_from("<Q", data, at["keys"] + 4)[0]
    refused(patched(data, at["keys"] + 4, "Q", rows - 1), "LAYR", "keys for .* key times|unexpected bytes")


def test_a_layers_section_needs_version_4(data):
    refused(patched(data, 8, "I", dfly.COMPRESSED_VERSION), "section table", "LAYR section in a version 2 file")
    refused(patched(data, 8, "I", dfly.COMPACT_CODEC_VERSION), "section table", "LAYR section in a version 3 file")


def test_layers_cannot_be_written_for_an_older_reader(edited):
    for version in (dfly.BASE_VERSION, dfly.COMPRESSED_VERSION, dfly.COMPACT_CODEC_VERSION):
        with pytest.raises(core.DragonflyFormatError, match=r"has editor layers, which need format version 4 "
                                                            rf"\(asked for {version}\)"):
            dfly.dumps(edited[1], version=version)
    assert struct.unpack_from("<I", dfly.dumps(edited[1], version=dfly.LAYERS_VERSION), 8)[0] == dfly.LAYERS_VERSION


def test_every_truncation_of_the_section_is_refused(data, at):
    section, size = entries(data)[b"LAYR"][1:3]
    cuts = set(range(section, section + size, max(1, size // 40))) | set(range(at["layer name"], at["keys"] + 24, 3))
    for cut in sorted(cuts):
        damaged = bytearray(data[:cut])
        struct.pack_into("<Q", damaged, 32 + 32 * 7 + 16, cut - section)  # the LAYR entry's size
        with pytest.raises(core.DragonflyFormatError) as info:
            dfly.loads(dfly.reseal(bytes(damaged)))
        assert not getattr(info.value, "unexpected", False), str(info.value)
