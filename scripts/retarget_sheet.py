"""`make pictures-retarget`: the README's retarget picture, a BVH clip retargeted onto a glTF character in Blender.

Runs as ``python scripts/retarget_sheet.py [--png docs/images/retarget.png]`` with the ``bpy`` module. Steps, as a
Blender user would take them:

1. import the source clip (default CMU ``01_01.bvh``) and the target character (default ``CesiumMan.glb``) from the
   shared assets through Dragonfly's importers (Blender's BVH and glTF add-ons);
2. on the character, choose the clip's armature as the source and run *Map Bones* and *Retarget Take From...*
   with foot IK (``dragonfly.retarget_map``, ``dragonfly.retarget_take``): a new action on the character;
3. render a contact sheet with Workbench (``scripts/demo.py``'s ``render_sheet``): the source on the top row (a
   mesh of one ellipsoid per bone, skinned to it, since a bare armature does not render), the character below,
   the same scene frames in each column, the camera following each figure's hips.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

import numpy as np

# this checkout's package (the picture is of this checkout), and demo.py beside this script
sys.path[:0] = [str(Path(__file__).resolve().parents[1]), str(Path(__file__).resolve().parent)]

import demo  # scripts/ is not a package; demo.py puts this checkout on sys.path when needed

ROOT = demo.ROOT
ASSETS = ROOT.parent / "shared" / "assets"
SOURCE_COLOUR = (0.9, 0.45, 0.12, 1.0)
TARGET_COLOUR = (0.55, 0.7, 0.9, 1.0)
FOOT_IK = True


def stick_figure(context, rig, colour=SOURCE_COLOUR):
    """A mesh for an armature that has none: one ellipsoid along each bone (skinned to it), so it renders."""
    import bpy

    unit, triangles = demo._ellipsoid(rings=6, segments=10)
    bones = list(rig.data.bones)
    heads = np.array([b.head_local for b in bones])
    height = float(np.ptp(heads[:, 2])) or 1.0
    positions, faces, groups = [], [], []
    for bone in bones:
        length = bone.length
        if length < 1e-3 * height:
            continue
        radius = float(np.clip(0.16 * length, 0.012 * height, 0.03 * height))
        local = unit * (radius, length / 2, radius) + (0.0, length / 2, 0.0)
        matrix = np.array(bone.matrix_local)
        faces.append(triangles + sum(len(p) for p in positions))
        positions.append(local @ matrix[:3, :3].T + matrix[:3, 3])
        groups.append(bone.name)
    mesh = bpy.data.meshes.new(f"{rig.name}_sticks")
    mesh.from_pydata(np.concatenate(positions).tolist(), [], np.concatenate(faces).tolist())
    mesh.update()
    material = bpy.data.materials.new(f"{rig.name}_sticks")
    material.diffuse_color = colour
    mesh.materials.append(material)
    obj = bpy.data.objects.new(mesh.name, mesh)
    context.scene.collection.objects.link(obj)
    obj.parent = rig
    start = 0
    for name, part in zip(groups, positions, strict=True):
        obj.vertex_groups.new(name=name).add(list(range(start, start + len(part))), 1.0, "REPLACE")
        start += len(part)
    obj.modifiers.new("Armature", "ARMATURE").object = rig
    return obj


def figure_objects(rig) -> list:
    return [rig, *[child for child in rig.children_recursive if child.type == "MESH"]]


def follow(rig, hips: str, distance: float):
    """A ``posed`` hook: the camera ``distance`` from the rig's hips, in front of the character (its own forward,
    from the rest skeleton) and a little to its left and above, aimed at the middle of the figure."""
    from dragonfly_addon.core.offline.bone_map import skeleton_axes
    from dragonfly_addon.io.model import armature_to_model

    rest = np.array([b.head_local for b in rig.data.bones])
    middle = 0.5 * (rest[:, 2].min() + rest[:, 2].max()) - rig.data.bones[hips].head_local[2]
    up, left = skeleton_axes(armature_to_model(rig, actions=[], include_geometry=False)[0].skeleton)
    turn = np.array(rig.matrix_world.to_3x3())
    up, left = turn @ up, turn @ left
    direction = np.cross(left, up) + 0.55 * left + 0.25 * up
    direction /= np.linalg.norm(direction)

    def posed(scene) -> None:
        aim = np.array(rig.matrix_world @ rig.pose.bones[hips].head) + (0.0, 0.0, middle)
        demo.aim_camera(scene.camera, aim + distance * direction, aim)
        scene.camera.data.clip_end = 10.0 * distance

    return posed


def show_only(objects, everything):
    def show() -> None:
        for obj in everything:
            obj.hide_render = obj not in objects

    return show


def retarget_in_blender(context, source_path: Path, target_path: Path):
    """Import both files, retarget through the operators; ``(source rig, target rig, hips pair)``."""
    from dragonfly_addon.io.files import import_file

    source = import_file(context, str(source_path))
    target = import_file(context, str(target_path))
    context.view_layer.objects.active = target
    settings = target.dragonfly_retarget
    settings.source_object = source
    settings.foot_ik = FOOT_IK
    for idname in ("retarget_map", "retarget_take"):
        demo.run(f"dragonfly.{idname}")
    hips = next((p.target, p.source) for p in settings.pairs if p.role == "hips" and p.source)
    print(f"  mapped {sum(1 for p in settings.pairs if p.source)} of {len(settings.pairs)} target bones; "
          f"action {target.animation_data.action.name!r}")
    return source, target, hips


def rest_height(rig) -> float:
    heads = np.array([b.head_local for b in rig.data.bones] + [b.tail_local for b in rig.data.bones])
    return float(np.ptp(heads[:, 2]))


def main(argv: list[str] | None = None) -> int:
    if argv is None:
        argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    parser = argparse.ArgumentParser(prog="retarget_sheet.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--source", type=Path, default=ASSETS / "bvh" / "01_01.bvh", help="motion clip (BVH...)")
    parser.add_argument("--target", type=Path, default=ASSETS / "gltf" / "CesiumMan" / "CesiumMan.glb",
                        help="character (glTF...)")
    parser.add_argument("--png", type=Path, default=ROOT / "docs" / "images" / "retarget.png", help="the sheet")
    parser.add_argument("--work", type=Path, default=ROOT / "out" / "retarget_sheet", help="single frames folder")
    parser.add_argument("--columns", type=int, default=7, help="frames across")
    parser.add_argument("--size", type=int, nargs=2, default=(200, 240), metavar=("W", "H"), help="frame size")
    parser.add_argument("--frames", type=float, nargs=2, metavar=("FIRST", "LAST"),
                        help="scene frames to spread the columns over (default: the source action's range)")
    args = parser.parse_args(argv)
    started = time.perf_counter()
    for path in (args.source, args.target):
        if not path.is_file():
            raise SystemExit(f"retarget_sheet: {path} is absent")
    import bpy

    import dragonfly_addon

    bpy.ops.wm.read_factory_settings(use_empty=True)
    dragonfly_addon.register()
    context = bpy.context
    print(f"retargeting {args.source.name} onto {args.target.name}:")
    source, target, (target_hips, source_hips) = retarget_in_blender(context, args.source, args.target)
    figures = [figure_objects(source) + [stick_figure(context, source)], figure_objects(target)]
    for obj in figures[1][1:]:
        for slot in obj.material_slots:
            if slot.material is not None:
                slot.material.diffuse_color = TARGET_COLOUR
    everything = [obj for objects in figures for obj in objects]
    first, last = args.frames or source.animation_data.action.frame_range
    frames = np.linspace(first, last, args.columns).round().tolist()
    rows = []
    for (name, rig, hips), objects in zip(((args.source.stem, source, source_hips),
                                           (args.target.stem, target, target_hips)), figures, strict=True):
        labels = [f"{name}  {frame:.0f}" for frame in frames]
        rows.append(demo.SheetRow(name, frames, labels, show=show_only(objects, everything),
                                  posed=follow(rig, hips, 2.4 * rest_height(rig))))
    work = args.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    sheet = demo.render_sheet(rows, work, tuple(args.size), sheet_name="retarget.png")
    png = args.png.resolve()
    png.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(sheet, png)
    print(f"wrote {png} ({png.stat().st_size:,} bytes): rows {args.source.name}, {args.target.name}; "
          f"{args.columns} frames each ({time.perf_counter() - started:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
