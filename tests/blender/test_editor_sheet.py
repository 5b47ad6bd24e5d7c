"""The README's editor picture (``scripts/editor_sheet.py``): run at a tiny size, the sheet is real: two non-blank
rows that differ exactly in the frames the range edit touches."""

from __future__ import annotations

import importlib.util
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("bpy")

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "editor_sheet.py"


def _script():
    spec = importlib.util.spec_from_file_location("editor_sheet", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)  # constants and helpers only: main() runs under __main__
    return module


def read_png(path: Path) -> np.ndarray:
    """(H, W, 4) uint8 of an 8-bit RGBA PNG written with filter 0 on every row (``demo.write_png``)."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    offset, idat, size = 8, b"", None
    while offset < len(data):
        length, kind = struct.unpack(">I4s", data[offset:offset + 8])
        body = data[offset + 8:offset + 8 + length]
        if kind == b"IHDR":
            size = struct.unpack(">II", body[:8])
            assert body[8:10] == b"\x08\x06", "expected 8-bit RGBA"
        elif kind == b"IDAT":
            idat += body
        offset += 12 + length
    width, height = size
    rows = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(height, 1 + 4 * width)
    assert not rows[:, 0].any(), "expected filter 0 rows"
    return rows[:, 1:].reshape(height, width, 4)


def test_the_editor_sheet_shows_the_range_edit(tmp_path):
    sheet = _script()
    if not sheet.CLIP.exists():
        pytest.skip(f"shared asset {sheet.CLIP} not found")
    out = tmp_path / "sheet.png"
    width, height, gap = 48, 40, 4
    done = subprocess.run([sys.executable, str(SCRIPT), "--out", str(out), "--size", str(width), str(height)],
                          check=False, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    image = read_png(out)
    columns = len(sheet.TIMES)
    assert image.shape == (gap + 2 * (height + gap), gap + columns * (width + gap), 4)

    def frame(row: int, column: int) -> np.ndarray:
        y, x = gap + row * (height + gap), gap + column * (width + gap)
        return image[y:y + height, x:x + width, :3].astype(np.int16)

    touched = [sheet.affected(t) for t in sheet.TIMES]
    assert any(touched) and not all(touched), "the sheet must show frames inside and outside the edit"
    for c, inside in enumerate(touched):
        before, after = frame(0, c), frame(1, c)
        for f in (before, after):  # a figure on the background, not a blank frame
            assert (np.abs(f - f[0, 0]).sum(axis=-1) > 30).mean() > 0.02
        changed = np.abs(before - after).sum(axis=-1) > 30
        # the labels differ ("before" / "after"): compare above the label's band at the bottom of the frame
        changed = changed[: int(height * 0.75)]
        if inside:
            assert changed.sum() >= 3, f"frame {c} (t={sheet.TIMES[c]:.2f}s) is inside the edit but did not change"
        else:
            assert changed.sum() == 0, f"frame {c} (t={sheet.TIMES[c]:.2f}s) is outside the edit but changed"
