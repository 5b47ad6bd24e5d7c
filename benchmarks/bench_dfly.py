"""Speed of .dfly save and load on a 1M-vertex skinned model and on a mocap-sized animation.

Prints MB/s and, as baselines measured in the same run, reading the same file's bytes (the ceiling) and
``numpy.savez`` / ``numpy.load`` of the same arrays (uncompressed .npz).
"""

from __future__ import annotations

import importlib.util
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dragonfly_addon.core import dfly

spec = importlib.util.spec_from_file_location("fuzz_dfly", ROOT / "tools" / "fuzz_dfly.py")
fuzz_dfly = importlib.util.module_from_spec(spec)
spec.loader.exec_module(fuzz_dfly)


def best(function, repeats: int = 5) -> float:
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        function()
        times.append(time.perf_counter() - started)
    return min(times)


def arrays_of(model) -> dict[str, np.ndarray]:
    g, s = model.geometry, model.skeleton
    out = {name: getattr(g, name) for name in ("positions", "normals", "uv0", "joints", "weights", "indices",
                                               "material_indices") if g is not None and getattr(g, name) is not None}
    out.update(inverse_bind=s.inverse_bind, rest_translations=s.rest_translations)
    for t, take in enumerate(model.takes):
        for k, track in enumerate(take.tracks):
            for kind, channel in track.channels():
                out[f"t{t}k{k}{kind[0]}t"] = channel.times
                out[f"t{t}k{k}{kind[0]}v"] = channel.values
                if channel.in_tangents is not None:
                    out[f"t{t}k{k}{kind[0]}i"] = channel.in_tangents
                    out[f"t{t}k{k}{kind[0]}o"] = channel.out_tangents
    return out


def bench(label: str, model, folder: Path) -> None:
    path = folder / "model.dfly"
    npz = folder / "model.npz"
    t_save = best(lambda: dfly.save(model, path), 3)
    size = path.stat().st_size
    mb = size / 1e6
    t_read = best(path.read_bytes)
    data = path.read_bytes()
    t_load = best(lambda: dfly.load(path))
    t_mapped = best(lambda: dfly.load(path, memory_map=True))
    t_loads = best(lambda: dfly.loads(data))
    t_fast = best(lambda: dfly.loads(data, verify_checksums=False))
    arrays = arrays_of(model)
    t_npz_save = best(lambda: np.savez(npz, **arrays), 3)
    t_npz_load = best(lambda: {k: v for k, v in np.load(npz).items()})
    t_dumps = best(lambda: dfly.dumps(model), 3)
    print(f"\n{label}: {mb:.1f} MB .dfly ({npz.stat().st_size / 1e6:.1f} MB .npz of the same arrays)")
    rows = [("read_bytes (ceiling)", t_read), ("dfly.load(path)", t_load),
            ("dfly.load(path, memory_map=True)", t_mapped), ("dfly.loads(bytes)", t_loads),
            ("dfly.loads, no CRC check", t_fast), ("np.load(.npz), all arrays", t_npz_load),
            ("dfly.save(path) (fsync)", t_save), ("dfly.dumps", t_dumps), ("np.savez", t_npz_save)]
    print(f"  {'operation':34s} {'seconds':>9s} {'MB/s':>9s} {'vs npz':>8s}")
    for name, seconds in rows:
        baseline = t_npz_save if "save" in name or "dumps" in name else t_npz_load
        ratio = "" if name.startswith("read") else f"{baseline / seconds:7.2f}x"
        print(f"  {name:34s} {seconds:9.4f} {mb / seconds:9.0f} {ratio:>8s}")


def main() -> None:
    with tempfile.TemporaryDirectory() as folder:
        started = time.perf_counter()
        mesh = fuzz_dfly.build_model(vertices=1_000_000, bones=64, takes=2, keys=100, seed=1)
        print(f"built 1M-vertex model in {time.perf_counter() - started:.1f}s")
        bench("1M vertices, 64 bones, 2 takes", mesh, Path(folder))
        mocap = fuzz_dfly.build_model(vertices=1, bones=100, takes=5, keys=2000, seed=2, geometry=False)
        keys = sum(t.key_count for t in mocap.takes)
        bench(f"mocap-like: 100 bones, 5 takes, {keys} keys, no geometry", mocap, Path(folder))


if __name__ == "__main__":
    main()
