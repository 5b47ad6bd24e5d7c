"""Compression of real takes: every shared asset as Blender's importers (and the bridge) read it, through
``core.compress`` at 0.0003 of the skeleton's height, with and without resampling.

Motion-capture files read by Dragonfly's own BVH reader have uniform frames; takes read back from Blender do not:
glTF and FBX curves become CUBICSPLINE channels, Blender's BVH importer and the bridge's baking leave key times
on sub-frames. This prints, per take: keys, distinct key times, the interpolation modes, bytes before (raw float32
keys, the issue's baseline) and after (the take's record in the ``.dfly`` file) with ``resample=None`` and with
``resample="auto"``, the rate chosen, the max error / height (measured by ``compress`` at the original's key
times, and with resampling also between the grid's points), and seconds. The baseline is the take's own keys.

Run: ``python benchmarks/bench_compress_assets.py [--tolerance 0.0003] [--effort fast|best]`` (needs ``bpy``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
ASSETS = ROOT.parent / "shared" / "assets"
SOURCES = ["gltf/CesiumMan/CesiumMan.glb", "gltf/RiggedFigure/RiggedFigure.glb", "gltf/RiggedSimple/RiggedSimple.glb",
           "fbx/huesitos.fbx", "x/anim_test.x", "bvh/131_01.bvh"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tolerance", type=float, default=0.0003, help="fraction of the skeleton's height")
    parser.add_argument("--effort", choices=("fast", "best"), default="fast")
    args = parser.parse_args()
    try:
        import bpy
    except ImportError:
        print("needs the bpy module (Blender's importers read the assets): nothing to measure")
        return 0
    from dragonfly_addon.core import compress
    from dragonfly_addon.io import import_file
    from dragonfly_addon.io.model import armature_to_model

    print(f"core.compress at {args.tolerance} x height, effort {args.effort}; takes as read back from Blender")
    head = ["file", "take", "keys", "times", "modes", "bytes before", "no resample", "ratio", "auto", "ratio",
            "rate Hz", "max/h", "seconds"]
    widths = [18, 14, 6, 6, 18, 12, 11, 6, 8, 6, 7, 9, 7]
    print("  ".join(h.rjust(w) for h, w in zip(head, widths)))
    for relative in SOURCES:
        path = ASSETS / relative
        if not path.exists():
            print(f"{relative}: absent, skipped")
            continue
        bpy.ops.wm.read_factory_settings(use_empty=True)
        armature = import_file(bpy.context, str(path))
        model, _ = armature_to_model(armature, context=bpy.context)
        skeleton = model.skeleton
        tolerance = args.tolerance * skeleton.height()
        for take in model.takes:
            _, plain = compress(take, skeleton, tolerance, effort=args.effort, resample=None)
            started = time.perf_counter()
            _, auto = compress(take, skeleton, tolerance, effort=args.effort)
            seconds = time.perf_counter() - started
            channels = [c for t in take.tracks for _, c in t.channels()]
            times = len(np.unique(np.concatenate([c.times for c in channels]))) if channels else 0
            modes = "/".join(sorted({c.interpolation.name.lower() for c in channels}))
            cells = [path.name, take.name[:14], take.key_count, times, modes, auto.bytes_before, plain.bytes_after,
                     f"{plain.ratio:.2f}", auto.bytes_after, f"{auto.ratio:.2f}",
                     f"{auto.sample_rate:g}" if auto.sample_rate else "-", f"{auto.max_error / skeleton.height():.6f}",
                     f"{seconds:.1f}"]
            print("  ".join(str(c).rjust(w) for c, w in zip(cells, widths)))
    print("bytes before: raw float32 keys; after: the take's record in the .dfly file (float64 for channels stored "
          "verbatim); a ratio below 1 is a take whose own keys are few (its record is what the file would hold)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
