"""The bpy-free BVH reader: the shared CMU clips, hand-checked values, rotation order, errors, and assimp agreement."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dragonfly_addon.core import DragonflyFormatError, sample, to_root
from dragonfly_addon.core.formats.bvh import read_bvh, read_bvh_text
from dragonfly_addon.core.transforms import quat_to_matrix3

ASSETS = Path(__file__).resolve().parents[2] / ".." / "shared" / "assets" / "bvh"
CLIPS = {"01_01": 2752, "131_01": 994}


def clip(name: str) -> Path:
    path = ASSETS / f"{name}.bvh"
    if not path.exists():
        pytest.skip(f"shared BVH asset {path} is absent")
    return path


def rot(axis: str, degrees: float) -> np.ndarray:
    """Right-handed rotation matrix about one axis, written out by hand (independent of the core)."""
    c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    return {"X": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
            "Y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "Z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


def frame_values(path: Path, frame: int) -> np.ndarray:
    lines = path.read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.strip() == "MOTION") + 3
    return np.array(lines[start + frame].split(), dtype=float)


@pytest.mark.parametrize("name", sorted(CLIPS))
def test_cmu_clip_structure(name):
    model = read_bvh(clip(name))
    assert model.geometry is None
    assert model.skeleton.bone_count == 31
    assert model.skeleton.names[0] == "Hips" and model.skeleton.parents[0] == -1
    (take,) = model.takes
    assert take.name == name
    assert len(take.tracks) == 31
    hips = take.track("Hips")
    assert hips.translation is not None and hips.rotation is not None
    assert all(t.translation is None for t in take.tracks if t.bone != "Hips")
    frames = CLIPS[name]
    assert hips.rotation.key_count == frames
    np.testing.assert_allclose(hips.rotation.times[1], 0.0083333)
    np.testing.assert_allclose(take.duration, (frames - 1) * 0.0083333)
    assert take.metadata["frames"] == frames


@pytest.mark.parametrize("name", sorted(CLIPS))
def test_first_frame_root_position_and_rotation(name):
    path = clip(name)
    model = read_bvh(path)
    values = frame_values(path, 0)
    hips = model.takes[0].track("Hips")
    np.testing.assert_array_equal(hips.translation.values[0], values[:3])
    # CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation -> R = Rz @ Ry @ Rx
    expected = rot("Z", values[3]) @ rot("Y", values[4]) @ rot("X", values[5])
    np.testing.assert_allclose(quat_to_matrix3(hips.rotation.values[0]), expected, atol=1e-12)


def test_hand_checked_values_01_01():
    path = clip("01_01")
    model = read_bvh(path)
    take = model.takes[0]
    np.testing.assert_allclose(take.track("Hips").translation.values[0], [9.3722, 17.8693, -17.3198])
    # columns 9..11 are LeftUpLeg's "Zrotation Yrotation Xrotation": the first frame reads -17 0 0
    np.testing.assert_allclose(quat_to_matrix3(take.track("LeftUpLeg").rotation.values[0]), rot("Z", -17.0),
                               atol=1e-12)
    np.testing.assert_allclose(model.skeleton.rest_translations[model.skeleton.index("LeftLeg")],
                               [2.44811, -6.72613, 0.0])
    # a later frame: every joint's rotation equals the hand-built product of its three listed rotations
    values = frame_values(path, 1000)
    column = 6
    for track in take.tracks[1:]:
        z, y, x = values[column:column + 3]
        column += 3
        np.testing.assert_allclose(quat_to_matrix3(track.rotation.values[1000]),
                                   rot("Z", z) @ rot("Y", y) @ rot("X", x), atol=1e-12, err_msg=track.bone)


SMALL = """HIERARCHY
ROOT root
{
    OFFSET 1 2 3
    CHANNELS 4 Yposition Zrotation Xrotation Yrotation
    JOINT arm
    {
        OFFSET 0 5 0
        CHANNELS 3 Xrotation Yrotation Zrotation
        End Site
        {
            OFFSET 0 2 0
        }
    }
}
MOTION
Frames: 3
Frame Time: 0.5
10 30 40 50 1 2 3
11 0 0 0 0 0 0
12 -30 20 10 4 5 6
"""


def test_rotation_order_is_file_order_intrinsic():
    model = read_bvh_text(SMALL, "small")
    take = model.takes[0]
    root, arm = take.track("root"), take.track("arm")
    # "Zrotation Xrotation Yrotation" -> R = Rz @ Rx @ Ry (column vectors), as Blender's importer composes it
    np.testing.assert_allclose(quat_to_matrix3(root.rotation.values[0]), rot("Z", 30) @ rot("X", 40) @ rot("Y", 50),
                               atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix3(arm.rotation.values[2]), rot("X", 4) @ rot("Y", 5) @ rot("Z", 6),
                               atol=1e-12)
    np.testing.assert_allclose(root.rotation.times, [0.0, 0.5, 1.0])


def test_position_channels_replace_the_offset_as_in_blender():
    # Blender's importer: location = channels - offset with absent axes read as 0, so the head sits at (0, y, 0)
    take = read_bvh_text(SMALL, "small").takes[0]
    np.testing.assert_allclose(take.track("root").translation.values, [[0, 10, 0], [0, 11, 0], [0, 12, 0]])
    assert take.track("arm").translation is None


def test_end_sites_skipped_or_kept():
    assert read_bvh_text(SMALL, "small").skeleton.names == ["root", "arm"]
    model = read_bvh_text(SMALL, "small", end_sites=True)
    skeleton = model.skeleton
    assert skeleton.names == ["root", "arm", "arm_end"]
    assert model.takes[0].track("arm_end") is None
    # at frame 1 every rotation is zero: the end site sits at root (0, 11, 0) + (0, 5, 0) + (0, 2, 0)
    heads = to_root(sample(model.takes[0], skeleton, 0.5), skeleton)[:, :3, 3]
    np.testing.assert_allclose(heads[2], [0, 18, 0], atol=1e-12)


def test_names_with_spaces_duplicates_case_and_several_roots():
    text = """hierarchy
root Left Hip
{
  offset 0 0 0
  channels 3 zrotation XROTATION Yrotation
  End Site
  {
    OFFSET 0 1 0
  }
}
ROOT arm
{
  OFFSET 1 0 0
  CHANNELS 1 Zrotation
  JOINT arm
  {
    OFFSET 0 1 0
    CHANNELS 1 Zrotation
  }
  JOINT Left_Hip_end
  {
    OFFSET 0 1 0
  }
}
motion
Frames: 1
Frame Time: 0.1
10 20 30 40 50
"""
    model = read_bvh_text(text, "odd")
    assert model.skeleton.names == ["Left_Hip", "arm", "arm.001", "Left_Hip_end"]
    assert model.skeleton.parents.tolist() == [-1, -1, 1, 1]
    take = model.takes[0]
    np.testing.assert_allclose(quat_to_matrix3(take.track("Left_Hip").rotation.values[0]),
                               rot("Z", 10) @ rot("X", 20) @ rot("Y", 30), atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix3(take.track("arm.001").rotation.values[0]), rot("Z", 50), atol=1e-12)
    with_ends = read_bvh_text(text, "odd", end_sites=True).skeleton.names
    assert with_ends == ["Left_Hip", "Left_Hip_end.001", "arm", "arm.001", "Left_Hip_end"]


def test_zero_frames():
    text = SMALL[:SMALL.index("Frames:")] + "Frames: 0\nFrame Time: 0.5\n"
    model = read_bvh_text(text, "empty")
    assert model.takes[0].tracks == [] and model.takes[0].duration == 0.0


def test_crlf_and_trailing_blank_lines():
    model = read_bvh_text(SMALL.replace("\n", "\r\n") + "\r\n\r\n", "crlf")
    assert model.takes[0].track("root").rotation.key_count == 3


def test_hierarchy_joint_positions_match_the_offsets():
    model = read_bvh(clip("131_01"))
    skeleton = model.skeleton
    # with every channel at zero the heads are the accumulated offsets; the rest pose is that
    rest_heads = to_root(skeleton.rest_local(), skeleton)[:, :3, 3]
    offsets = skeleton.rest_translations
    for i, p in enumerate(skeleton.parents):
        if p >= 0:
            np.testing.assert_allclose(rest_heads[i] - rest_heads[p], offsets[i], atol=1e-12)


def broken(old: str, new: str) -> str:
    assert old in SMALL
    return SMALL.replace(old, new, 1)


@pytest.mark.parametrize("text, line, words", [
    (broken("        }\n    }\n}", "        }\n    }"), 14, "missing '}' to close joint 'root'"),
    (broken("{\n    OFFSET 1 2 3", "    OFFSET 1 2 3"), 3, "expected '{', got 'OFFSET'"),
    (broken("11 0 0 0 0 0 0", "11 0 0 0 0 0"), 20, "6 values, but the hierarchy declares 7"),
    (broken("12 -30 20 10 4 5 6", "12 -30 20 10 4 5 6 7"), 21, "8 values"),
    (broken("11 0 0 0 0 0 0", "11 0 0 zero 0 0 0"), 20, "value #4 'zero' is not a number"),
    (broken("Frames: 3", "Frames: 4"), 22, "'Frames: 4' but the file has 3 frame lines"),
    (broken("Frames: 3", "Frames: three"), 17, "frame count"),
    (broken("Frame Time: 0.5", "Frame Time: 0"), 18, "must be positive"),
    (broken("Xrotation Yrotation Zrotation", "Xrotation Yrotation Wrotation"), 9, "unknown channel 'Wrotation'"),
    (broken("OFFSET 0 5 0", "OFFSET 0 five 0"), 8, "'five' is not a number"),
    (broken("MOTION", "MOTON"), 21, "no MOTION"),
    (broken("11 0 0 0 0 0 0", "11 0 0 nan 0 0 0"), 20, "value #4 is not finite"),
    (broken("CHANNELS 4 Yposition", "CHANNELS 4 Yposition Yposition"), 5, "listed twice"),
    (broken("End Site", "End Sight"), 10, "expected 'Site'"),
    (broken("    JOINT arm", "    CHANNELS 1 Xrotation\n    JOINT arm"), 6, "two CHANNELS lines"),
])
def test_bad_input_names_the_line(text, line, words):
    with pytest.raises(DragonflyFormatError) as info:
        read_bvh_text(text, "bad")
    message = str(info.value)
    assert f"line {line}:" in message, message
    assert words in message, message


def test_missing_file_and_non_utf8(tmp_path):
    with pytest.raises(DragonflyFormatError, match="cannot read"):
        read_bvh(tmp_path / "absent.bvh")
    path = tmp_path / "latin.bvh"
    path.write_bytes(SMALL.encode().replace(b"arm", b"\xe4rm", 1))
    with pytest.raises(DragonflyFormatError, match="line 6: not UTF-8"):
        read_bvh(path)


def test_deep_hierarchy_does_not_recurse():
    depth = 3000
    opening = "".join(f"JOINT j{i}\n{{\nOFFSET 0 1 0\nCHANNELS 1 Zrotation\n" for i in range(depth))
    text = ("HIERARCHY\nROOT r\n{\nOFFSET 0 0 0\nCHANNELS 1 Zrotation\n" + opening + "}\n" * depth + "}\n"
            + "MOTION\nFrames: 1\nFrame Time: 0.1\n" + " ".join(["0"] * (depth + 1)) + "\n")
    assert read_bvh_text(text, "deep").skeleton.bone_count == depth + 1


# --- an independent reader: assimp ---------------------------------------------------------------------------

def assimp_heads(path: Path, tmp_path: Path, frames: list[int]) -> dict[str, np.ndarray]:
    """Model-space joint positions (F, 3) per node name, from assimp's JSON export and our own forward pass."""
    out = tmp_path / "assimp.json"
    subprocess.run(["assimp", "export", str(path), str(out), "-fassjson"], check=True, capture_output=True,
                   timeout=120)
    data = json.loads(out.read_text())
    (animation,) = data["animations"]
    channels = {c["name"]: c for c in animation["channels"]}
    assert [key[0] for key in channels["Hips"]["rotationkeys"][:3]] == [0, 1, 2]  # one key per frame, by tick
    heads: dict[str, np.ndarray] = {}

    def local(node, frame):
        matrix = np.array(node["transformation"], dtype=float).reshape(4, 4)  # row-major, column vectors
        channel = channels.get(node["name"])
        if channel is None:
            return matrix
        def at(keys):  # assimp writes one key for a constant channel; otherwise one key per tick
            return keys[frame][1] if len(keys) > 1 else keys[0][1]
        if channel.get("positionkeys"):
            matrix[:3, 3] = at(channel["positionkeys"])
        if channel.get("rotationkeys"):
            w, x, y, z = at(channel["rotationkeys"])
            matrix[:3, :3] = quat_to_matrix3(np.array([x, y, z, w]) / np.linalg.norm([x, y, z, w]))
        return matrix

    def walk(node, parents):
        heads[node["name"]] = np.array([(parent @ local(node, f))[:3, 3] for parent, f in zip(parents, frames)])
        worlds = [parent @ local(node, f) for parent, f in zip(parents, frames)]
        for child in node.get("children", []):
            walk(child, worlds)

    walk(data["rootnode"], [np.eye(4)] * len(frames))
    return heads


@pytest.mark.parametrize("name", sorted(CLIPS))
def test_joint_positions_agree_with_assimp(name, tmp_path):
    if shutil.which("assimp") is None:
        pytest.skip("assimp command line tool is not installed")
    path = clip(name)
    frames = [0, 1, CLIPS[name] // 2, CLIPS[name] - 1]
    theirs = assimp_heads(path, tmp_path, frames)
    model = read_bvh(path)
    skeleton, take = model.skeleton, model.takes[0]
    frame_time = take.metadata["frame_time"]
    ours = to_root(sample(take, skeleton, np.array(frames) * frame_time), skeleton)[..., :3, 3]  # (F, J, 3)
    for j, bone in enumerate(skeleton.names):
        # assimp prints 6 significant digits in its JSON; positions reach ~40 units
        np.testing.assert_allclose(ours[:, j], theirs[bone], atol=2e-3, err_msg=bone)
    assert np.ptp(ours[:, 0], axis=0).max() > 0.01  # the frames differ, so the comparison tests the motion


@settings(max_examples=400, deadline=None)
@given(st.lists(st.tuples(st.integers(0, len(SMALL) - 1), st.integers(0, 6),
                          st.sampled_from(["", "{", "}", " ", "\n", "x", "1e999", "-", "JOINT", "End Site",
                                           "CHANNELS 2", "nan", "0", "MOTION"])), min_size=1, max_size=4))
def test_mutated_files_parse_or_raise_format_errors(edits):
    text = SMALL
    for position, length, insert in edits:
        position = min(position, len(text))
        text = text[:position] + insert + text[position + length:]
    try:
        model = read_bvh_text(text, "fuzz")
    except DragonflyFormatError:
        return
    assert model.skeleton.bone_count >= 1


# ------------------------------------------------------------------- frame counts as real files come (issue 14)


def _recounted(name: str, tmp_path: Path, keep: int, announce: int) -> Path:
    """A real clip cut to its first ``keep`` frame lines with ``Frames: announce``."""
    lines = clip(name).read_text().splitlines()
    motion = next(i for i, line in enumerate(lines) if line.strip() == "MOTION")
    body = [line for line in lines[motion + 3:] if line.strip()]
    out = lines[:motion + 1] + [f"Frames: {announce}", lines[motion + 2]] + body[:keep]
    path = tmp_path / f"{Path(name).stem}_{keep}_of_{announce}.bvh"
    path.write_text("\n".join(out) + "\n")
    return path


@pytest.mark.parametrize("name", ["01_01", "131_01"])
def test_more_frame_lines_than_announced_reads_them_all_with_a_warning(name, tmp_path):
    full = read_bvh(clip(name))
    frames = full.takes[0].metadata["frames"]
    path = _recounted(name, tmp_path, frames, frames - 7)
    with pytest.warns(UserWarning, match=f"'Frames: {frames - 7}' but the file has {frames} frame lines"):
        model = read_bvh(path)
    take = model.takes[0]
    assert take.metadata["frames"] == frames and take.duration == full.takes[0].duration
    for track, expected in zip(take.tracks, full.takes[0].tracks):
        assert np.array_equal(track.rotation.values, expected.rotation.values)


@pytest.mark.parametrize("name", ["01_01", "131_01"])
def test_fewer_frame_lines_than_announced_names_the_line(name, tmp_path):
    frames = read_bvh(clip(name)).takes[0].metadata["frames"]
    path = _recounted(name, tmp_path, frames - 5, frames)
    lines = path.read_text().splitlines()
    with pytest.raises(DragonflyFormatError, match=f"line {len(lines) + 1}: 'Frames: {frames}' but the file has "
                                                   f"{frames - 5} frame lines"):
        read_bvh(path)


def test_extra_lines_that_do_not_parse_are_an_error_naming_the_line(tmp_path):
    name = "01_01"
    frames = read_bvh(clip(name)).takes[0].metadata["frames"]
    path = _recounted(name, tmp_path, frames, frames - 2)
    text = path.read_text().splitlines()
    path.write_text("\n".join(text[:-1] + ["1 2 three"]) + "\n")
    with pytest.raises(DragonflyFormatError, match=f"line {len(text)}: not a frame"):
        read_bvh(path)
