"""Benchmark the DirectX .x reader and writer on a 100k-vertex, 64-bone model with three 250-key takes.

Baselines measured in the same run on the same text: a per-number Python tokenizer (``float()`` of every
``re.findall`` match, what the reader avoids: it does strictly less than a real parse) and assimp's X importer
(the ``assimp`` CLI converting to its binary dump, process start included), when installed. Each figure is the
median of five calls, the variants called round-robin so they see the same load.

Run: ``.venv/bin/python benchmarks/bench_directx_x.py``
"""

from __future__ import annotations

import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dragonfly_addon.core import AnimatedModel, Channel, Geometry, Material, Skeleton, Take, Track
from dragonfly_addon.core.formats import directx_x as dx
from dragonfly_addon.core.transforms import euler_to_quat

BONES, VERTICES, KEYS, TAKES = 64, 100_000, 250, 3


def build_model(seed: int = 0) -> AnimatedModel:
    rng = np.random.default_rng(seed)
    parents = [-1] + [int(rng.integers(0, i)) for i in range(1, BONES)]
    skeleton = Skeleton([f"bone{i}" for i in range(BONES)], parents, rng.normal(size=(BONES, 3)),
                        euler_to_quat(rng.uniform(-1, 1, (BONES, 3))))
    joints = np.stack([rng.permutation(BONES)[:4] for _ in range(VERTICES)]).astype(np.int32)
    weights = -np.sort(-rng.uniform(0.01, 1, (VERTICES, 4)), axis=1)
    normals = rng.normal(size=(VERTICES, 3))
    geometry = Geometry(rng.normal(size=(VERTICES, 3)), rng.integers(0, VERTICES, (2 * VERTICES, 3)),
                        normals / np.linalg.norm(normals, axis=1, keepdims=True), rng.uniform(0, 1, (VERTICES, 2)),
                        joints=joints, weights=weights)
    times = np.arange(KEYS) / 30.0
    takes = []
    for t in range(TAKES):
        tracks = [Track(f"bone{i}", translation=Channel(times, rng.normal(size=(KEYS, 3))),
                        rotation=Channel(times, euler_to_quat(rng.uniform(-2, 2, (KEYS, 3)))))
                  for i in range(BONES)]
        takes.append(Take(f"take{t}", tracks))
    return AnimatedModel(skeleton, geometry, [Material("m")], takes, name="bench")


def medians(variants: dict, repeat: int = 5) -> dict[str, float]:
    """Median seconds per variant, the variants called round-robin so a change in the machine's load hits all."""
    seconds: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(repeat):
        for name, fn in variants.items():
            start = time.perf_counter()
            fn()
            seconds[name].append(time.perf_counter() - start)
    return {name: statistics.median(values) for name, values in seconds.items()}


def main() -> None:
    model = build_model()
    text = dx.write_x_text(model)
    number_re = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")
    numbers = len(number_re.findall(text))
    print(f"model: {VERTICES} vertices, {2 * VERTICES} triangles, {BONES} bones, {TAKES} takes x {KEYS} keys; "
          f".x text {len(text) / 1e6:.1f} MB, {numbers / 1e6:.2f} M numbers")
    binary = dx.write_x_bytes(model, format="binary")
    packed = dx.compress_mszip(binary)
    variants = {
        "write": lambda: dx.write_x_text(model),
        "read": lambda: dx.read_x_text(text),
        "naive": lambda: [float(t) for t in number_re.findall(text)],
        "binary": lambda: dx.read_x_text(binary),
        "packed": lambda: dx.read_x_text(packed),
    }
    with tempfile.TemporaryDirectory() as folder:
        if shutil.which("assimp"):
            path = Path(folder) / "bench.x"
            path.write_text(text)
            out = Path(folder) / "bench.assbin"
            variants["assimp"] = lambda: subprocess.run(["assimp", "export", str(path), str(out), "-fassbin"],
                                                        check=True, capture_output=True)
        t = medians(variants)
    print("median of 5 calls each, variants round-robin:")
    print(f"write_x_text: {t['write']:.3f} s ({len(text) / t['write'] / 1e6:.0f} MB/s)")
    print(f"read_x_text:  {t['read']:.3f} s ({len(text) / t['read'] / 1e6:.0f} MB/s)")
    print(f"read binary .x ({len(binary) / 1e6:.1f} MB, doubles): {t['binary']:.3f} s "
          f"({t['read'] / t['binary']:.1f}x faster than text); MSZIP-compressed ({len(packed) / 1e6:.1f} MB): "
          f"{t['packed']:.3f} s")
    print(f"baseline per-number Python tokenizer (no parsing at all): {t['naive']:.3f} s -> reader is "
          f"{t['naive'] / t['read']:.1f}x faster")
    if "assimp" in t:
        print(f"assimp export .x -> assbin (process start, parse, convert, write): {t['assimp']:.3f} s -> "
              f"read_x_text takes {t['read'] / t['assimp']:.2f}x assimp's time")
    else:
        print("assimp not installed: assimp baseline skipped")


if __name__ == "__main__":
    main()
