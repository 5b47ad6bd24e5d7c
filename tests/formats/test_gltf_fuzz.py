"""Mutation fuzz of .glb loading: truncations, byte flips and huge counts of real and generated files only ever
raise DragonflyFormatError (a seeded loop with a fixed budget, so a failure replays)."""

from __future__ import annotations

import json
import struct
import warnings
from pathlib import Path

import numpy as np
import pytest
from test_dfly import build_model

from dragonfly_addon.core import DragonflyFormatError
from dragonfly_addon.core.formats.gltf import load_gltf_bytes
from dragonfly_addon.core.formats.gltf.writer import build, glb_bytes

ASSETS = Path(__file__).resolve().parents[2] / ".." / "shared" / "assets" / "gltf"
BUDGET = 300  # mutations per source file


def sources():
    model = build_model(vertices=40, bones=5)
    out = [pytest.param(glb_bytes(*build(model)), id="generated")]
    for name in ("RiggedSimple/RiggedSimple.glb", "RiggedFigure/RiggedFigure.glb"):
        path = ASSETS / name
        out.append(pytest.param(path.read_bytes() if path.exists() else None, id=name))
    return out


def load(data: bytes) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            load_gltf_bytes(data)
        except DragonflyFormatError:
            pass


def _json_mutations(data: bytes, rng) -> list[bytes]:
    """Numbers in the JSON chunk replaced by huge, negative or fractional ones, keys dropped, types swapped."""
    length = struct.unpack_from("<I", data, 12)[0]
    text = json.loads(data[20:20 + length])
    blob_at = 20 + length
    blob = data[blob_at + 8:] if len(data) > blob_at + 8 else b""
    out = []
    paths = []

    def walk(node, trail):
        if isinstance(node, dict):
            for key, value in node.items():
                paths.append(trail + [key])
                walk(value, trail + [key])
        elif isinstance(node, list):
            for index, value in enumerate(node[:6]):
                paths.append(trail + [index])
                walk(value, trail + [index])
    walk(text, [])
    for _ in range(BUDGET // 2):
        document = json.loads(json.dumps(text))
        trail = paths[rng.integers(len(paths))]
        parent = document
        for step in trail[:-1]:
            parent = parent[step]
        choice = rng.integers(6)
        replacement = [2 ** 40, -1, 0.5, "x", None, [1, 2]][choice]
        if choice == 4 and isinstance(parent, dict):
            del parent[trail[-1]]
        else:
            parent[trail[-1]] = replacement
        out.append(glb_bytes(document, blob))
    return out


@pytest.mark.parametrize("data", sources())
def test_mutations_only_raise_format_errors(data):
    if data is None:
        pytest.skip("shared asset absent")
    rng = np.random.default_rng(14)
    load(data)  # the unmutated file reads
    for cut in rng.integers(0, len(data), BUDGET // 4):
        load(data[:cut])
    for _ in range(BUDGET // 4):
        mutated = bytearray(data)
        for position in rng.integers(0, len(data), rng.integers(1, 9)):
            mutated[position] ^= 1 << int(rng.integers(8))
        load(bytes(mutated))
    for mutated in _json_mutations(data, rng):
        load(mutated)
