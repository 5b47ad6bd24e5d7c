"""`make pictures-retarget`: scripts/retarget_sheet.py run at a tiny size into a temporary folder, so the README's
picture cannot rot: the sheet is real (two rows of rendered frames, source and target both drawn, moving)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import ASSETS

bpy = pytest.importorskip("bpy")

from contact_sheets import frames, read_sheet

ROOT = Path(__file__).resolve().parents[2]
COLUMNS, SIZE, GAP = 4, (64, 80), 4


def test_retarget_sheet_draws_source_and_target(tmp_path):
    for relative in ("bvh/01_01.bvh", "gltf/CesiumMan/CesiumMan.glb"):
        if not (ASSETS / relative).exists():
            pytest.skip(f"{ASSETS / relative} is absent")
    png = tmp_path / "retarget.png"
    result = subprocess.run([sys.executable, str(ROOT / "scripts" / "retarget_sheet.py"), "--png", str(png),
                             "--work", str(tmp_path / "work"), "--columns", str(COLUMNS), "--size", *map(str, SIZE),
                             "--source", str(ASSETS / "bvh/01_01.bvh"),
                             "--target", str(ASSETS / "gltf/CesiumMan/CesiumMan.glb")],
                            capture_output=True, text=True, timeout=900, check=False, cwd=ROOT)
    assert result.returncode == 0, f"{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    assert "dragonfly.retarget_take()" in result.stdout
    sheet = read_sheet(png)[..., :3]
    tiles = frames(sheet, 2, COLUMNS, SIZE, GAP)
    h = SIZE[1]
    figure = tiles[:, :, : h * 3 // 4]  # above the label printed at the bottom of each frame
    background = np.median(figure[:, :, :3, :3].reshape(2, -1, 3), axis=1)  # top-left corners: the world
    drawn = np.abs(figure - background[:, None, None, None]).max(axis=-1) > 0.1
    assert (drawn.mean(axis=(2, 3)) > 0.01).all(), drawn.mean(axis=(2, 3))  # a figure in every frame
    # the source's sticks are orange, the character light blue: each row is its own figure
    orange = [np.mean((row[..., 0] > row[..., 1] + 0.1) & (row[..., 1] > row[..., 2] + 0.1)) for row in figure]
    blue = [np.mean(row[..., 2] > row[..., 0] + 0.1) for row in figure]
    assert orange[0] > 0.005 and orange[0] > 5 * orange[1], orange
    assert blue[1] > 0.005 and blue[1] > 5 * blue[0], blue
    assert np.abs(tiles[0] - tiles[1]).mean() > 0.01  # the rows differ
    for row in tiles:  # and each moves
        assert min(np.abs(row[c] - row[c + 1]).mean() for c in range(COLUMNS - 1)) > 1e-3
