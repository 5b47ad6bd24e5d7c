"""The whole demo (`make demo`): scripts/demo.py run with Blender's bpy module in a subprocess, and what it wrote."""

from __future__ import annotations

import importlib.util
import json
import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from contact_sheets import frames, read_sheet

from dragonfly_addon import core
from dragonfly_addon.core.transforms import euler_to_quat, quat_multiply

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "demo.py"


def _load_demo():
    spec = importlib.util.spec_from_file_location("dragonfly_demo_script", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


demo = _load_demo()

COLUMNS, SIZE = 9, (128, 96)


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    result = subprocess.run([sys.executable, str(SCRIPT), "--out", str(out), "--columns", str(COLUMNS),
                             "--size", *map(str, SIZE)], capture_output=True, text=True, timeout=600, check=False,
                            cwd=ROOT)
    assert result.returncode == 0, f"demo failed:\n{result.stdout[-4000:]}\n{result.stderr[-4000:]}"
    return out, result.stdout


def test_demo_writes_every_file(demo_run):
    out, stdout = demo_run
    for name in ("dragonfly.blend", "dragonfly.dfly", "dragonfly.glb", "preview.png"):
        assert (out / name).stat().st_size > 1000, name
    for operator in ("edit_begin", "pick_bone", "rotate_bone", "add_keyframe", "create_take", "apply"):
        assert f"dragonfly.{operator}(" in stdout
    assert "dragonfly info" in stdout and "hover_edited" in stdout.split("dragonfly info", 1)[1]


def test_demo_dfly_holds_the_edit(demo_run):
    from dragonfly_addon.core import dfly

    out, _ = demo_run
    edited = dfly.load(out / "dragonfly.dfly")
    assert sorted(t.name for t in edited.takes) == ["hover", "hover_edited", "turn"]
    names = edited.skeleton.names
    wing = names.index(demo.EDITED_BONE)
    before = core.sample(edited.take("hover"), edited.skeleton, demo.EDIT_TIME)
    after = core.sample(edited.take(demo.EDITED_TAKE), edited.skeleton, demo.EDIT_TIME)
    expected = quat_multiply(before.rotations[wing], euler_to_quat(np.array(demo.EDIT_ROTATION), "XYZ"))
    assert abs(abs(float(np.dot(after.rotations[wing], expected))) - 1.0) < 1e-5
    others = [j for j in range(len(names)) if j != wing]
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", after.rotations[others], before.rotations[others])), 1.0,
                               atol=1e-6)
    # the copied take keeps the original elsewhere in time, and gained the added key
    far = core.sample(edited.take("hover"), edited.skeleton, 0.75), core.sample(
        edited.take(demo.EDITED_TAKE), edited.skeleton, 0.75)
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", far[0].rotations, far[1].rotations)), 1.0, atol=1e-6)
    assert edited.take(demo.EDITED_TAKE).key_count > edited.take("hover").key_count


def test_demo_glb_is_valid_gltf(demo_run):
    out, _ = demo_run
    data = (out / "dragonfly.glb").read_bytes()
    assert data[:4] == b"glTF"
    length = struct.unpack("<I", data[12:16])[0]
    document = json.loads(data[20:20 + length])
    assert sorted(a["name"] for a in document["animations"]) == ["hover", "hover_edited", "turn"]
    assert len(document["skins"][0]["joints"]) == 12
    validator = os.environ.get("DRAGONFLY_GLTF_VALIDATOR") or str(ROOT / ".tools" / "bin" / "gltf_validator")
    if not Path(validator).exists():
        pytest.skip("Khronos glTF-Validator not installed (make tools)")
    checked = subprocess.run([validator, str(out / "dragonfly.glb")], capture_output=True, text=True, check=False)
    issues = json.loads(checked.stdout)["issues"]
    assert checked.returncode == 0 and issues["numErrors"] == 0, issues["messages"][:5]


def test_demo_preview_shows_each_take_moving_and_the_edit(demo_run):
    out, _ = demo_run
    sheet = read_sheet(out / "preview.png")  # Blender's own PNG reader, not ours
    gap, h = 4, SIZE[1]
    tiles = frames(sheet, 3, COLUMNS, SIZE, gap)
    rows = dict(zip(("hover", "hover_edited", "turn"), tiles, strict=True))  # sorted take names
    for name, row in rows.items():
        changes = [np.abs(row[c] - row[c + 1]).mean() for c in range(COLUMNS - 1)]
        assert min(changes) > 1e-3, f"{name}: consecutive frames look the same: {changes}"
        background = np.median(row[:, :4, :4, :3])
        assert (np.abs(row[..., :3] - background).max(axis=-1) > 0.1).mean() > 0.02, f"{name}: no dragonfly seen"
    edit_column = round(demo.EDIT_TIME / 1.0 * (COLUMNS - 1))  # the frame at the edited key
    above_labels = slice(0, h * 3 // 4)  # the take name is printed at the bottom of each frame
    edited_difference = np.abs(rows["hover"][edit_column] - rows["hover_edited"][edit_column])[above_labels].mean()
    start_difference = np.abs(rows["hover"][0] - rows["hover_edited"][0])[above_labels].mean()
    assert edited_difference > 5 * max(start_difference, 1e-4), (edited_difference, start_difference)
