"""glTF load speed: the core's reader against Blender's glTF importer, in the same run, and file sizes against
Blender's exporter.

For each shared glTF/GLB and for a generated 1M-vertex skinned .glb (4 influences, 64 bones, a 2 s take of
mocap shape: rotations on every bone, translation on the root), reads are timed round-robin (core, Blender, core,
...) and the medians printed with their ratio; the core reads in a worker process without bpy, Blender imports in
this one. Two ways, each the same on both sides: "batch", blocks of back-to-back reads (as a conversion batch
or a game's loader reads files), blocks alternating between the two; and "after idle", every read after
IDLE seconds of sleep (a single file opened by a user: the processor wakes up first, which costs this VM about
3 ms, a large share of a small file's read). Blender's time is an empty factory scene and its importer (read_factory_settings(use_empty=True), then
bpy.ops.import_scene.gltf). Wall and CPU medians are both printed: on
a machine shared with other work wall times carry the scheduler's noise, CPU times much less. Sizes: the core
writer's .glb of the core's model against Blender's .glb export of its own import of the same file. Run with
/work/main/.venv/bin/python (needs bpy for the Blender columns).
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dragonfly_addon.core import AnimatedModel, Channel, Geometry, Skeleton, Take, Track
from dragonfly_addon.core.formats.gltf import read_gltf, write_gltf
from dragonfly_addon.core.transforms import quat_normalize

ASSETS = ROOT / ".." / "shared" / "assets" / "gltf"
bpy = None  # imported by main(), never by the core's worker process


def generated(vertices: int = 1_000_000, bones: int = 64, seed: int = 0) -> AnimatedModel:
    rng = np.random.default_rng(seed)
    parents = np.arange(-1, bones - 1)
    skeleton = Skeleton([f"bone_{i}" for i in range(bones)], parents,
                        rest_translations=np.tile([0.0, 0.05, 0.0], (bones, 1)))
    positions = rng.normal(size=(vertices, 3))
    normals = positions / np.linalg.norm(positions, axis=1, keepdims=True)
    grid = int(np.sqrt(vertices))
    quads = np.arange(grid * (grid - 1)).reshape(grid - 1, grid)[:, :-1].ravel()
    indices = np.concatenate([np.stack([quads, quads + 1, quads + grid], 1),
                              np.stack([quads + 1, quads + grid + 1, quads + grid], 1)])
    joints = rng.integers(0, bones, size=(vertices, 4))
    weights = rng.random((vertices, 4))
    geometry = Geometry(positions, indices, normals, rng.random((vertices, 2)), None, joints, weights)
    times = np.arange(61) / 30.0
    tracks = [Track(f"bone_{i}", rotation=Channel(times, quat_normalize(rng.normal(size=(61, 4)) * [0.1, 0.1, 0.1, 0]
                                                                        + [0, 0, 0, 1])))
              for i in range(bones)]
    tracks[0].translation = Channel(times, rng.normal(size=(61, 3)))
    tracks[0] = Track("bone_0", translation=tracks[0].translation, rotation=tracks[0].rotation)
    return AnimatedModel(skeleton, geometry, takes=[Take("walk", tracks)], name="million")


def blender_import(path: Path) -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(path))


def blender_export_size(path: Path, folder: Path) -> int:
    blender_import(path)
    out = folder / f"blender_{path.stem}.glb"
    bpy.ops.export_scene.gltf(filepath=str(out), export_format="GLB")
    return out.stat().st_size


def _timed(call) -> tuple[float, float]:
    """(wall, CPU) seconds of one call; CPU time counts every thread of the process and is what a loaded machine
    (other processes taking turns on the cores) disturbs least."""
    wall, cpu = time.perf_counter(), time.process_time()
    call()
    return time.perf_counter() - wall, time.process_time() - cpu


class CoreWorker:
    """A process of its own (no bpy in it) that times the core's reads on request: Blender's worker threads, still
    busy after an import, would otherwise share the cores with the core's read and its CPU clock."""

    def __init__(self):
        self.process = subprocess.Popen([sys.executable, __file__, "--worker"], stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE, text=True)

    def read(self, path: Path, count: int = 1, idle: float = 0.0) -> list[tuple[float, float]]:
        """``count`` reads of ``path``, each after ``idle`` seconds of sleep: their (wall, CPU) seconds."""
        self.process.stdin.write(f"{count} {idle} {path}\n")
        self.process.stdin.flush()
        values = [float(v) for v in self.process.stdout.readline().split()]
        return list(zip(values[::2], values[1::2]))

    def close(self) -> None:
        self.process.stdin.close()
        self.process.wait()


def worker() -> None:
    import warnings
    warnings.simplefilter("ignore")  # the skipped-channel warnings of some files
    for line in sys.stdin:
        count, idle, path = line.strip().split(" ", 2)
        times = []
        for _ in range(int(count)):
            time.sleep(float(idle))
            times.extend(_timed(lambda path=path: read_gltf(Path(path))))
        print(*times, flush=True)


BLOCK = 5  #: back-to-back reads per block in the "batch" way
IDLE = 0.25  #: seconds of sleep before each read in the "after idle" way


def round_robin(core_worker: CoreWorker, path: Path, rounds: int, idle: bool = False
                ) -> tuple[tuple[float, float], tuple[float, float] | None]:
    """Medians of (wall, CPU) seconds of the core's read and of Blender's import: blocks of BLOCK back-to-back
    reads alternating between the two (``idle``: single reads, each after IDLE seconds of sleep, alternating)."""
    core_worker.read(path)  # warm: the core's modules and the file in the page cache, as Blender's first import
    count, pause = (1, IDLE) if idle else (BLOCK, 0.0)
    core, blender = [], []
    for _ in range(rounds):
        core.extend(core_worker.read(path, count, pause))
        if bpy is not None:
            for _ in range(count):
                time.sleep(pause)
                blender.append(_timed(lambda: blender_import(path)))

    def medians(samples):
        return statistics.median(s[0] for s in samples), statistics.median(s[1] for s in samples)
    return medians(core), (medians(blender) if blender else None)


def main() -> None:
    global bpy
    try:
        import bpy
    except ImportError:
        bpy = None
    core_worker = CoreWorker()
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        million = folder / "million.glb"
        write_gltf(generated(), million)
        files = sorted(ASSETS.rglob("*.gl*")) if ASSETS.is_dir() else []
        print(f"{'file':40s} {'way':>6s} {'core ms':>8s} {'Blender ms':>10s} {'ratio':>7s} {'core CPU':>8s} "
              f"{'Bl. CPU':>8s} {'ratio':>7s} {'core bytes':>10s} {'Bl. bytes':>10s}")
        for path in files + [million]:
            ours = folder / f"core_{path.stem}.glb"
            write_gltf(read_gltf(path), ours)
            theirs = blender_export_size(path, folder) if bpy is not None else None
            label = str(path.relative_to(ASSETS)) if path != million else "generated 1M vertices, 64 bones"
            for way in ("batch", "idle"):
                if path == million and way == "idle":
                    continue  # a 1M-vertex read takes far longer than the wake-up
                rounds = (2 if path == million else 4) if way == "batch" else 15
                (core, core_cpu), theirs_time = round_robin(core_worker, path, rounds, idle=way == "idle")
                if theirs_time is None:
                    timing = f"{core * 1e3:8.1f} {'-':>10s} {'-':>7s} {core_cpu * 1e3:8.1f} {'-':>8s} {'-':>7s}"
                else:
                    blender, blender_cpu = theirs_time
                    timing = (f"{core * 1e3:8.1f} {blender * 1e3:10.1f} {blender / core:6.1f}x "
                              f"{core_cpu * 1e3:8.1f} {blender_cpu * 1e3:8.1f} {blender_cpu / core_cpu:6.1f}x")
                print(f"{label:40s} {way:>6s} {timing} {ours.stat().st_size:10d} "
                      f"{'-' if theirs is None else theirs:>10}", flush=True)

    core_worker.close()


if __name__ == "__main__":
    worker() if sys.argv[1:] == ["--worker"] else main()
