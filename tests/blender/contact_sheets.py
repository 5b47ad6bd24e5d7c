"""Reading the contact sheets the scripts render (demo, retarget, editor pictures) back in tests: Blender's own
PNG reader (not the scripts' writer), and the sheet cut into its frames."""

from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np


def read_sheet(path: Path) -> np.ndarray:
    """(H, W, 4) float32 RGBA of the PNG at ``path``, top row first, read by Blender."""
    image = bpy.data.images.load(str(path))
    try:
        width, height = image.size
        pixels = np.empty(width * height * 4, np.float32)
        image.pixels.foreach_get(pixels)
    finally:
        bpy.data.images.remove(image)
    return pixels.reshape(height, width, 4)[::-1]


def frames(sheet: np.ndarray, rows: int, columns: int, size: tuple[int, int], gap: int) -> np.ndarray:
    """(rows, columns, h, w, channels): the frames of a sheet of ``size`` = (w, h) frames ``gap`` pixels apart,
    after checking the sheet has exactly that size."""
    w, h = size
    assert sheet.shape[:2] == (gap + rows * (h + gap), gap + columns * (w + gap)), sheet.shape
    return np.array([[sheet[gap + r * (h + gap):gap + r * (h + gap) + h, gap + c * (w + gap):gap + c * (w + gap) + w]
                      for c in range(columns)] for r in range(rows)])
