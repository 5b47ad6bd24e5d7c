"""One test per kind of damage to a .dfly file: each is refused with DragonflyFormatError naming section and offset.

Damage inside the file is usually "resealed" (checksums recomputed) so the structural check under test, not the
CRC-32, is what refuses it. Models with broken rules are written by breaking valid objects after construction,
which the writer does not re-validate.
"""

from __future__ import annotations

import math
import re
import struct

import numpy as np
import pytest
from test_dfly import build_model

from dragonfly_addon.core import DragonflyError, DragonflyFormatError, dfly

HEADER, ENTRY = 32, 32


@pytest.fixture
def model():
    return build_model(vertices=12, bones=4, extra=True)


@pytest.fixture
def data(model):
    return dfly.dumps(model)


def refused(data: bytes, section: str, match: str, verify: bool = True) -> DragonflyFormatError:
    with pytest.raises(DragonflyFormatError) as info:
        dfly.loads(data, verify_checksums=verify)
    error = info.value
    assert isinstance(error, DragonflyError) and isinstance(error, ValueError)
    assert not getattr(error, "unexpected", False), f"only the safety net caught it: {error}"
    assert error.section == section, str(error)
    assert re.search(match, str(error)), str(error)
    assert str(error).startswith(f"{section} section, byte {error.offset}: ")
    assert 0 <= error.offset <= len(data)
    return error


def entries(data: bytes) -> dict[bytes, tuple[int, int, int, int]]:
    """tag -> (table entry offset, section offset, size, count)."""
    count = struct.unpack_from("<I", data, 24)[0]
    out = {}
    for i in range(count):
        at = HEADER + ENTRY * i
        tag, _crc, offset, size, elements = struct.unpack_from("<4sIQQQ", data, at)
        out[tag] = (at, offset, size, elements)
    return out


def patched(data: bytes, offset: int, fmt: str, *values, reseal: bool = True) -> bytes:
    out = bytearray(data)
    struct.pack_into("<" + fmt, out, offset, *values)
    return dfly.reseal(bytes(out)) if reseal else bytes(out)


def replaced(data: bytes, old: bytes, new: bytes) -> bytes:
    assert len(old) == len(new) and data.count(old) >= 1
    return dfly.reseal(data.replace(old, new, 1))


# ----------------------------------------------------------------------------------------------------- header


def test_wrong_magic(data):
    refused(b"glTF" + data[4:], "header", "not a .dfly file")
    refused(b"", "header", "truncated file: 0 bytes")
    refused(b"PK\x03\x04", "header", "not a .dfly file")


def test_line_ending_conversion_is_recognised(data):
    refused(data.replace(b"\r\n", b"\n", 1), "header", "text-mode transfer")


def test_newer_version(data):
    error = refused(patched(data, 8, "I", dfly.VERSION + 1), "header", "newer than this reader")
    assert error.offset == 8


def test_version_zero(data):
    refused(patched(data, 8, "I", 0), "header", "version 0")


def test_unknown_header_flags(data):
    refused(patched(data, 12, "I", 4), "header", "unknown header flags")


def test_every_truncation(data):
    for length in range(len(data)):
        error = refused(data[:length], "header", "truncated|not a .dfly file")
        if length >= 8:
            assert "truncated" in str(error)


def test_trailing_data(data):
    refused(data + b"\0" * 5, "header", "5 bytes of unexpected data")


def test_header_checksum(data):
    at, *_ = entries(data)[b"VERT"]
    damaged = patched(data, at + 24, "Q", 13, reseal=False)
    refused(damaged, "header", "checksum mismatch")
    refused(damaged, "VERT", "rows where the section table says 13", verify=False)


def test_section_checksum(data):
    _at, offset, size, _ = entries(data)[b"VERT"]
    damaged = bytearray(data)
    damaged[offset + size // 2] ^= 0x10
    error = refused(bytes(damaged), "VERT", "checksum mismatch")
    assert error.offset == offset
    dfly.loads(bytes(damaged), verify_checksums=False)  # a flipped bit in a float: still a valid model


def test_section_count_out_of_range(data):
    refused(patched(data, 24, "I", 99), "header", "section count 99")
    refused(patched(data, 24, "I", 2), "header", "section count 2")


# ----------------------------------------------------------------------------------------------------- section table


def test_unknown_section_tag(data):
    at, *_ = entries(data)[b"INDX"]
    refused(patched(data, at, "4s", b"JUNK"), "section table", "unknown section tag b'JUNK'")


def test_sections_out_of_order(data):
    table = entries(data)
    a, b = table[b"MATL"][0], table[b"BONE"][0]
    out = bytearray(data)
    out[a:a + ENTRY], out[b:b + ENTRY] = data[b:b + ENTRY], data[a:a + ENTRY]
    refused(dfly.reseal(bytes(out)), "section table", "duplicated or out of order")


def drop_entry(data: bytes, tag: bytes) -> bytes:
    at = entries(data)[tag][0]
    count = struct.unpack_from("<I", data, 24)[0]
    end = HEADER + ENTRY * count
    out = bytearray(data)
    out[at:end] = data[at + ENTRY:end] + bytes(ENTRY)
    struct.pack_into("<I", out, 24, count - 1)
    return dfly.reseal(bytes(out))


def test_missing_required_section(data):
    refused(drop_entry(data, b"BONE"), "section table", "missing section.*BONE")


def test_geometry_sections_all_or_none(data):
    refused(drop_entry(data, b"ATTR"), "section table", "VERT, INDX and ATTR must be present together")


def test_section_past_the_end(data):
    at, *_ = entries(data)[b"TAKE"]
    refused(patched(data, at + 16, "Q", 2**63), "section table", "TAKE .* does not fit")


def test_overlapping_sections(data):
    table = entries(data)
    refused(patched(data, table[b"INDX"][0] + 8, "Q", table[b"VERT"][1]), "section table", "INDX .* does not fit")


def test_misaligned_section(data):
    at, offset, *_ = entries(data)[b"MATL"]
    refused(patched(data, at + 8, "Q", offset + 4), "section table", f"{dfly.ALIGN}-aligned")


# ----------------------------------------------------------------------------------------------------- counts


@pytest.mark.parametrize("tag", [b"VERT", b"INDX", b"MATL", b"BONE", b"TAKE"])
@pytest.mark.parametrize("count", [2**31, 2**62, 2**64 - 1])
def test_counts_that_do_not_fit_are_refused_before_allocating(data, tag, count):
    at, offset, _size, _ = entries(data)[tag]
    error = refused(patched(data, at + 24, "Q", count), tag.decode(), f"{count} .* need at least")
    assert error.offset == offset


def test_count_disagreeing_with_the_array(data):
    at, _offset, _size, count = entries(data)[b"VERT"]
    refused(patched(data, at + 24, "Q", count - 1), "VERT", f"{count} rows where the section table says {count - 1}")


def test_attribute_count_disagreeing_with_vertices(data):
    at, _offset, _size, count = entries(data)[b"ATTR"]
    refused(patched(data, at + 24, "Q", count + 1), "ATTR", f"{count + 1} material indices for {count} vertices")


def test_model_section_count(data):
    at, *_ = entries(data)[b"MODL"]
    refused(patched(data, at + 24, "Q", 2), "MODL", "element count 2, expected 1")


def test_grown_array_dimension(data):
    _at, offset, *_ = entries(data)[b"VERT"]
    grown = patched(data, offset + 4, "Q", 2**40)  # positions rows
    refused(grown, "VERT", "rows where the section table says")
    grown = patched(data, offset + 12, "Q", 2**60)  # positions width
    refused(grown, "VERT", r"shape \(12, 1152921504606846976\), expected \(N, 3\)")


def test_grown_key_count(model, data):
    times = model.takes[0].tracks[0].translation.times
    needle = struct.pack("<BBHQ", 7, 1, 0, len(times))  # the first channel's times array record
    at = data.index(needle, entries(data)[b"TAKE"][1])
    refused(patched(data, at + 4, "Q", 2**61), "TAKE", "needs .* bytes but the section has only")


def test_grown_string_length(data):
    _at, offset, *_ = entries(data)[b"MODL"]
    refused(patched(data, offset, "I", 2**32 - 1), "MODL", "model name .* needs 4294967295 bytes")


def test_trailing_bytes_inside_a_section(data):
    at, _offset, size, _ = entries(data)[b"TAKE"]
    grown = bytearray(data + bytes(8))
    struct.pack_into("<Q", grown, 16, len(grown))
    struct.pack_into("<Q", grown, at + 16, size + 8)
    refused(dfly.reseal(bytes(grown)), "TAKE", "8 unexpected bytes at the end of the section")


# ----------------------------------------------------------------------------------------------------- array records


def test_dtype_not_allowed(data):
    _at, offset, *_ = entries(data)[b"VERT"]
    refused(patched(data, offset, "B", 1), "VERT", r"positions: dtype code 1 \(uint8\) not allowed")
    refused(patched(data, offset, "B", 99), "VERT", r"dtype code 99 \(unknown\)")


def test_required_array_marked_absent(data):
    _at, offset, *_ = entries(data)[b"VERT"]
    refused(patched(data, offset, "B", 0), "VERT", "positions is required but marked absent")


def test_wrong_number_of_dimensions(data):
    _at, offset, *_ = entries(data)[b"VERT"]
    refused(patched(data, offset + 1, "B", 3), "VERT", "positions: 3 dimensions, expected 2")


def test_unknown_array_flags(data):
    _at, offset, *_ = entries(data)[b"VERT"]
    refused(patched(data, offset + 2, "H", 1), "VERT", "unknown array flags")


def test_extra_weights_must_match_extra_joints(model):
    model.geometry.extra_weights = None
    refused(dfly.dumps(model), "VERT", "extra_weights must match extra_joints")


# ----------------------------------------------------------------------------------------------------- indices


@pytest.mark.parametrize("bad", [-2, 2, 3, 100])
def test_parent_out_of_range(model, bad):
    model.skeleton.parents[2] = bad  # -2: below -1; 2: itself; 3 and 100: not listed before it
    data = dfly.dumps(model)
    error = refused(data, "BONE", rf"bone 'bone_2' \(#2\): parent index {bad} out of range")
    assert struct.unpack_from("<i", data, error.offset)[0] == bad


def test_joint_index_out_of_range(model):
    model.geometry.joints[5, 2] = 4  # the skeleton has 4 bones
    data = dfly.dumps(model)
    error = refused(data, "VERT", r"joints: bone index \(of 4 bones\) 4 at element 22 is out of range")
    assert data[error.offset] == 4  # stored as uint8


def test_extra_joint_index_out_of_range(model):
    model.geometry.extra_joints[0, 0] = 9
    refused(dfly.dumps(model), "VERT", r"extra_joints: bone index \(of 4 bones\) 9 at element 0")


def test_triangle_index_out_of_range(model):
    model.geometry.indices[1, 1] = 12
    data = dfly.dumps(model)
    error = refused(data, "INDX", r"vertex index \(of 12 vertices\) 12 at element 4 is out of range")
    assert data[error.offset] == 12


def test_material_index_out_of_range(model):
    model.geometry.material_indices[3] = 3
    data = dfly.dumps(model)
    error = refused(data, "ATTR", r"material index \(of 3 materials\) 3 at element 3")
    assert data[error.offset] == 3


# ----------------------------------------------------------------------------------------------------- values


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_inverse_bind(model, value):
    model.skeleton.inverse_bind[1, 0, 2] = value
    data = dfly.dumps(model)
    error = refused(data, "BONE", "inverse_bind: non-finite value")
    stored = struct.unpack_from("<d", data, error.offset)[0]
    assert stored == value or (math.isnan(value) and math.isnan(stored))


def test_nan_in_rest_pose(model):
    model.skeleton.rest_translations[3, 1] = math.nan
    refused(dfly.dumps(model), "BONE", "rest_translations: non-finite value nan at element 10")


def test_nan_in_positions(model):
    model.geometry.positions[7, 2] = math.nan
    data = dfly.dumps(model)
    error = refused(data, "VERT", "positions: non-finite value nan at element 23")
    assert math.isnan(struct.unpack_from("<d", data, error.offset)[0])


def test_nan_in_key_values(model):
    model.takes[1].tracks[2].rotation.values[0, 3] = math.nan
    refused(dfly.dumps(model), "TAKE", "take 'take_repeat' bone 'bone_2' rotation values: non-finite")


def test_nan_in_material(model):
    model.materials[0].diffuse = (0.1, math.nan, 0.3, 1.0)
    data = dfly.dumps(model)
    error = refused(data, "MATL", "material 'skin': non-finite colour value nan")
    assert math.isnan(struct.unpack_from("<d", data, error.offset)[0])


def test_key_times_not_increasing(model):
    channel = model.takes[0].tracks[2].translation
    channel.times[2] = channel.times[1]
    refused(dfly.dumps(model), "TAKE", "key times must be strictly increasing; key #2")


def test_channel_without_keys(model):
    channel = model.takes[0].tracks[0].translation
    channel.times, channel.values = np.zeros(0), np.zeros((0, 3))
    if channel.interpolation == 3:
        channel.in_tangents = channel.out_tangents = np.zeros((0, 3))
    refused(dfly.dumps(model), "TAKE", "a channel needs at least one key")


def test_non_unit_rest_rotation_is_a_core_rule_converted(model):
    model.skeleton.rest_rotations[0] = [0.0, 0.0, 0.0, 2.0]
    error = refused(dfly.dumps(model), "BONE", "skeleton: bone 'bone_0': rest rotation is not a unit quaternion")
    assert error.__cause__ is not None and not isinstance(error.__cause__, DragonflyFormatError)


def test_singular_inverse_bind_is_a_core_rule_converted(model):
    model.skeleton.inverse_bind[2, :3, :3] = 0.0
    refused(dfly.dumps(model), "BONE", "skeleton: bone 'bone_2': inverse bind matrix is singular")


def test_duplicate_bone_names(model):
    model.skeleton.names[3] = "bone_0"
    refused(dfly.dumps(model), "BONE", "duplicate bone name 'bone_0'")


# ----------------------------------------------------------------------------------------------------- strings, enums


def test_invalid_utf8_name(data):
    error = refused(replaced(data, b"bone_1", b"bone\xff1"), "BONE", "bone #1 name is not valid UTF-8")
    assert struct.unpack_from("<I", dfly.reseal(data.replace(b"bone_1", b"bone\xff1", 1)), error.offset)[0] == 6


def test_metadata_not_json(data):
    refused(replaced(data, b'{"index": 0', b'["index": 0'), "TAKE", "metadata is not valid JSON")


def test_deeply_nested_metadata_does_not_escape(model):
    model.takes[0].metadata = {}
    data = dfly.dumps(model)
    deep = b"[" * 100_000 + b"]" * 100_000
    old = struct.pack("<I", 2) + b"{}"
    at = data.index(old)
    body = data[:at] + struct.pack("<I", len(deep)) + deep + data[at + len(old):]
    # rebuild sizes: the TAKE section and the file grew
    grown = bytearray(body)
    tag_at, _offset, size, _ = entries(data)[b"TAKE"]
    struct.pack_into("<Q", grown, 16, len(grown))
    struct.pack_into("<Q", grown, tag_at + 16, size + len(deep) - 2)
    refused(dfly.reseal(bytes(grown)), "TAKE", "metadata is not valid JSON")


def test_metadata_not_an_object(model):
    model.takes[2].metadata = [1, 2]
    refused(dfly.dumps(model), "TAKE", "metadata must be a JSON object, got list")


def test_unknown_interpolation(model):
    model.takes[0].tracks[0].translation.interpolation = 9
    refused(dfly.dumps(model), "TAKE", "unknown interpolation mode 9")


def test_unknown_loop_mode(model):
    model.takes[1].loop = 7
    data = dfly.dumps(model)
    error = refused(data, "TAKE", "take 'take_repeat': unknown loop mode 7")
    assert data[error.offset] == 7


def test_unknown_channel_bits(data):
    needle = struct.pack("<I", 6) + b"bone_3"
    at = data.index(needle, entries(data)[b"TAKE"][1]) + len(needle)  # the first track of bone_3: its channel mask
    error = refused(patched(data, at, "B", data[at] | 0x40), "TAKE", "unknown channel bits")
    assert error.offset == at


def test_track_for_unknown_bone(model):
    model.takes[0].tracks[3].bone = "ghost"
    refused(dfly.dumps(model), "TAKE", "take 'take_clamp': track for unknown bone 'ghost'")


def test_two_tracks_for_one_bone(model):
    model.takes[0].tracks[3].bone = "bone_2"
    refused(dfly.dumps(model), "TAKE", "bone 'bone_2' has two tracks")


def test_duplicate_take_names(model):
    model.takes[2].name = model.takes[0].name
    refused(dfly.dumps(model), "TAKE", "duplicate take name 'take_clamp'")


def test_bad_input_type():
    with pytest.raises(DragonflyFormatError, match="expected bytes, got int"):
        dfly.loads(12)
