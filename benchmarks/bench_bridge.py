"""Benchmark the Blender bridge: scene -> core and core -> scene for a 100k-vertex mesh, 64 bones and a 250-frame
action, against Blender's own glTF export + import round trip of the same scene, measured in the same run.

Run: ``.venv/bin/python benchmarks/bench_bridge.py`` (needs the bpy module).
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

try:
    import bpy
except ImportError:
    print("bench_bridge: bpy not available, skipped")
    raise SystemExit(0) from None

from dragonfly_addon.core import AnimatedModel, Channel, Geometry, Material, Skeleton, Take, Track
from dragonfly_addon.core.transforms import euler_to_quat
from dragonfly_addon.io.model import armature_to_model, model_to_scene

CHAINS, LINKS, GRID, FRAMES, FPS = 8, 8, 317, 250, 24.0


def build_model(seed: int = 0) -> AnimatedModel:
    rng = np.random.default_rng(seed)
    names, parents, rest_t = [], [], []
    for chain in range(CHAINS):
        angle = 2 * np.pi * chain / CHAINS
        for link in range(LINKS):
            names.append(f"c{chain}_{link}")
            parents.append(-1 if link == 0 else len(names) - 2)
            rest_t.append([np.cos(angle), np.sin(angle), 0.0] if link == 0 else [0.0, 0.0, 1.0])
    skeleton = Skeleton(names, np.array(parents), np.array(rest_t, dtype=float))
    bones = len(names)
    # a 317 x 317 grid (100,489 vertices) wrapped into a cylinder around the chains
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, GRID), np.linspace(0, LINKS, GRID))
    positions = np.stack([1.2 * np.cos(u), 1.2 * np.sin(u), v], axis=-1).reshape(-1, 3)
    normals = np.stack([np.cos(u), np.sin(u), np.zeros_like(u)], axis=-1).reshape(-1, 3)
    idx = np.arange(GRID * GRID).reshape(GRID, GRID)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    indices = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    chain = np.clip((u.reshape(-1) / (2 * np.pi) * CHAINS).astype(int), 0, CHAINS - 1)
    link = np.clip(v.reshape(-1).astype(int), 0, LINKS - 1)
    nxt = np.clip(link + 1, 0, LINKS - 1)
    joints = np.zeros((len(positions), 4), dtype=np.int32)
    weights = np.zeros((len(positions), 4))
    joints[:, 0], joints[:, 1] = chain * LINKS + link, chain * LINKS + nxt
    frac = np.round(v.reshape(-1) - link, 2)
    weights[:, 0], weights[:, 1] = 1.0 - frac, frac
    geometry = Geometry(positions, indices, normals=normals, uv0=np.stack([u, v], -1).reshape(-1, 2) / 8,
                        joints=joints, weights=weights)
    times = np.arange(FRAMES) / FPS
    tracks = []
    for bone in range(bones):
        angles = 0.3 * np.sin(times[:, None] * rng.uniform(1, 3, 3) + rng.uniform(0, 6, 3))
        tracks.append(Track(names[bone], translation=Channel(times, skeleton.rest_translations[bone]
                                                             + 0.02 * np.sin(times[:, None] * 2)),
                            rotation=Channel(times, euler_to_quat(angles))))
    return AnimatedModel(skeleton, geometry, [Material("skin")], [Take("wave", tracks)], name="Bench")


def best_of(function, repeats=3):
    best, result = float("inf"), None
    for _ in range(repeats):
        started = time.perf_counter()
        result = function()
        best = min(best, time.perf_counter() - started)
    return best, result


def main() -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    model = build_model()
    print(f"scene: {model.geometry.vertex_count} vertices, {model.geometry.triangle_count} triangles, "
          f"{model.skeleton.bone_count} bones, {FRAMES}-frame action ({model.takes[0].key_count} keys)")

    def to_scene():
        bpy.ops.wm.read_factory_settings(use_empty=True)
        return model_to_scene(bpy.context, model)

    def to_core_only():
        return armature_to_model(bpy.data.objects["Bench"], context=bpy.context)

    t_to_scene, _ = best_of(to_scene)
    armature = bpy.data.objects["Bench"]
    t_to_core, (back, report) = best_of(to_core_only)
    print(f"core -> scene (model_to_scene):      {t_to_scene:8.3f} s")
    print(f"scene -> core (armature_to_model):   {t_to_core:8.3f} s   ({back.takes[0].key_count} keys, "
          f"{len(report.warnings)} warnings)")

    with tempfile.TemporaryDirectory() as folder:
        path = str(Path(folder) / "bench.glb")

        def gltf_export():
            for obj in bpy.context.scene.objects:
                obj.select_set(True)
            bpy.context.view_layer.objects.active = armature
            bpy.ops.export_scene.gltf(filepath=path, export_format="GLB", use_selection=True)

        t_export, _ = best_of(gltf_export, repeats=1)

        def gltf_import():
            bpy.ops.wm.read_factory_settings(use_empty=True)
            bpy.ops.import_scene.gltf(filepath=path)

        t_import, _ = best_of(gltf_import, repeats=1)
    t_gltf = t_export + t_import
    print(f"Blender glTF export:                 {t_export:8.3f} s")
    print(f"Blender glTF import:                 {t_import:8.3f} s")
    print(f"bridge round trip (to scene + to core) {t_to_scene + t_to_core:6.3f} s = "
          f"{(t_to_scene + t_to_core) / t_gltf:.3f} x Blender's glTF export+import ({t_gltf:.3f} s)")
    print(f"scene -> core = {t_to_core / t_export:.3f} x glTF export; core -> scene = {t_to_scene / t_import:.3f} x "
          "glTF import")


if __name__ == "__main__":
    main()
