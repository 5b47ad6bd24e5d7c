"""Benchmark the DirectX .x reader and writer on a 100k-vertex, 64-bone model with three 250-key takes.

Baselines measured in the same run on the same text: a per-number Python tokenizer (``float()`` of every
``re.findall`` match, what the reader avoids: it does strictly less than a real parse) and assimp's X importer
(the ``assimp`` CLI converting to its binary dump, process start included), when installed.

Run: ``.venv/bin/python benchmarks/bench_directx_x.py``
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dragonfly_addon.core import AnimatedModel, Channel, Geometry, Material, Skeleton, Take, Track
from dragonfly_addon.core.transforms import euler_to_quat
from dragonfly_addon.core.formats import directx_x as dx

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


def best_of(fn, repeat: int = 3) -> float:
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def main() -> None:
    model = build_model()
    text = dx.write_x_text(model)
    numbers = len(re.findall(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?", text))
    print(f"model: {VERTICES} vertices, {2 * VERTICES} triangles, {BONES} bones, {TAKES} takes x {KEYS} keys; "
          f".x text {len(text) / 1e6:.1f} MB, {numbers / 1e6:.2f} M numbers")
    write = best_of(lambda: dx.write_x_text(model))
    read = best_of(lambda: dx.read_x_text(text))
    number_re = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")
    naive = best_of(lambda: [float(t) for t in number_re.findall(text)], repeat=2)
    print(f"write_x_text: {write:.3f} s ({len(text) / write / 1e6:.0f} MB/s)")
    print(f"read_x_text:  {read:.3f} s ({len(text) / read / 1e6:.0f} MB/s)")
    binary = dx.write_x_bytes(model, format="binary")
    read_binary = best_of(lambda: dx.read_x_text(binary))
    packed = dx.compress_mszip(binary)
    read_packed = best_of(lambda: dx.read_x_text(packed))
    print(f"read binary .x ({len(binary) / 1e6:.1f} MB, doubles): {read_binary:.3f} s "
          f"({read / read_binary:.1f}x faster than text); MSZIP-compressed ({len(packed) / 1e6:.1f} MB): "
          f"{read_packed:.3f} s")
    print(f"baseline per-number Python tokenizer (no parsing at all): {naive:.3f} s -> reader is "
          f"{naive / read:.1f}x faster")
    if shutil.which("assimp"):
        with tempfile.TemporaryDirectory() as folder:
            path = Path(folder) / "bench.x"
            path.write_text(text)
            out = Path(folder) / "bench.assbin"
            assimp = best_of(lambda: subprocess.run(["assimp", "export", str(path), str(out), "-fassbin"],
                                                    check=True, capture_output=True), repeat=2)
            print(f"assimp export .x -> assbin (process start, parse, convert, write): {assimp:.3f} s -> "
                  f"read_x_text takes {read / assimp:.2f}x assimp's time")
    else:
        print("assimp not installed: assimp baseline skipped")


if __name__ == "__main__":
    main()
