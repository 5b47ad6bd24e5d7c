"""`make pictures-editor`: the README's picture of a range edit on mocap, before and after, as a contact sheet.

Runs as ``python scripts/editor_sheet.py [--out docs/images/editor_range_edit.png]`` with the ``bpy`` module. It
reads the CMU clip ``131_01.bvh`` (120 fps, 31 bones) with the core's BVH reader, gives the skeleton a body (an
ellipsoid along every bone, rigidly skinned to it), brings it into Blender, renders one row of frames, then edits
it as a user would, through the operators: begin editing and rotate the left forearm by ``EDIT_ANGLE`` over
``RANGE`` with a ``FALLOFF`` ease in and out (a layer over the mocap, not 200 key edits), and renders the same
frames again. The sheet is tiled and written by ``scripts/demo.py``'s renderer (Workbench, the demo's look); frames
whose time is touched by the edit are framed in yellow. The result depends only on the clip and the arguments.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "scripts")]

import demo  # the demo's renderer: _setup_render, _render_frame, _show_take, tile, write_png

from dragonfly_addon import core

CLIP = ROOT / ".." / "shared" / "assets" / "bvh" / "131_01.bvh"
OUT = ROOT / "docs" / "images" / "editor_range_edit.png"
EDITED_BONE = "LeftElbow"  # the forearm (the segment from the elbow to the wrist)
EDIT_TIME = 2.0  # the layer's key, seconds
EDIT_ANGLE = math.radians(-75.0)  # about the bone's local Z: the forearm swings up and across the body
RANGE = (1.25, 2.75)  # seconds the edit holds in full
FALLOFF = 0.5  # seconds of ease in before the range and ease out after it
TIMES = np.linspace(0.5, 3.5, 9)  # the frames on both rows: the first and last lie outside the edit


def affected(t: float) -> bool:
    """Whether the edit changes the pose at ``t`` seconds (inside the range or its falloff, ends excluded)."""
    return RANGE[0] - FALLOFF < t < RANGE[1] + FALLOFF


def _basis(direction: np.ndarray) -> np.ndarray:
    """A rotation (3, 3) whose Y column is ``direction`` (unit)."""
    y = direction / np.linalg.norm(direction)
    helper = np.array([1.0, 0.0, 0.0]) if abs(y[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    x = np.cross(y, helper)
    x /= np.linalg.norm(x)
    return np.stack([x, y, np.cross(x, y)], axis=1)


def with_body(model: core.AnimatedModel) -> core.AnimatedModel:
    """``model`` (a skeleton-only clip) with an ellipsoid from every bone's head to each child's head (a small
    sphere at a leaf), each rigidly skinned to its bone."""
    skeleton = model.skeleton
    heads = core.rest_to_root(skeleton)[:, :3, 3]
    parents = np.asarray(skeleton.parents)
    size = float(np.linalg.norm(heads.max(0) - heads.min(0)))
    unit, unit_triangles = demo._ellipsoid()
    positions, normals, triangles, joints = [], [], [], []
    for bone in range(skeleton.bone_count):
        children = np.flatnonzero(parents == bone)
        ends = [heads[c] for c in children if np.linalg.norm(heads[c] - heads[bone]) > 1e-3 * size]
        pieces = [(heads[bone] + end) / 2 for end in ends] if ends else [heads[bone]]
        for i, centre in enumerate(pieces):
            if ends:
                span = ends[i] - heads[bone]
                radii = np.array([0.022 * size, np.linalg.norm(span) / 2, 0.022 * size])
                rotation = _basis(span)
            else:  # a leaf: the head is bigger than a finger tip
                radii = np.full(3, (0.06 if skeleton.names[bone] == "Head" else 0.018) * size)
                rotation = np.eye(3)
            triangles.append(unit_triangles + sum(len(p) for p in positions))
            positions.append((unit * radii) @ rotation.T + centre)
            n = (unit / radii) @ rotation.T
            normals.append(n / np.linalg.norm(n, axis=1, keepdims=True))
            joints.append(np.full(len(unit), bone))
    count = sum(len(p) for p in positions)
    bone_of = np.concatenate(joints)
    joint_rows = np.zeros((count, 4), np.int32)
    joint_rows[:, 0] = bone_of
    weights = np.zeros((count, 4))
    weights[:, 0] = 1.0
    material_of = np.where(bone_of == skeleton.names.index(EDITED_BONE), 1, 0).astype(np.int32)
    geometry = core.Geometry(positions=np.concatenate(positions), normals=np.concatenate(normals),
                             indices=np.concatenate(triangles), joints=joint_rows, weights=weights,
                             material_indices=material_of)
    materials = [core.Material("body", diffuse=(0.55, 0.6, 0.66, 1.0), specular=(0.3, 0.3, 0.3), specular_power=30.0),
                 core.Material("edited", diffuse=(0.85, 0.35, 0.2, 1.0), specular=(0.3, 0.3, 0.3),
                               specular_power=30.0)]
    return core.AnimatedModel(skeleton=skeleton, geometry=geometry, materials=materials, takes=model.takes,
                              name="mocap")


def _follow(camera, armature, height: float) -> None:
    """Aim the camera at the hips from the front-left, at a distance that fits the figure's ``height``."""
    hips = armature.matrix_world @ armature.pose.bones[0].head
    target = np.array([hips.x, hips.y, hips.z - 0.12 * height])
    offset = np.array([-0.55, -1.0, 0.18]) * 1.7 * height
    camera.location = tuple(target + offset)
    forward = -offset
    camera.rotation_euler = (math.atan2(math.hypot(forward[0], forward[1]), -forward[2]), 0.0,
                             math.atan2(forward[1], forward[0]) - math.pi / 2)


def render_row(armature, take: str, row: str, frames_dir: Path, label, height: float) -> list[np.ndarray]:
    """The frames at ``TIMES`` of ``take`` as Blender plays it, labelled ``row``."""
    import bpy

    scene = bpy.context.scene
    demo._show_take(armature, take)
    images = []
    for column, t in enumerate(TIMES):
        frame = t * scene.render.fps
        scene.frame_set(math.floor(frame), subframe=float(frame - math.floor(frame)))
        _follow(scene.camera, armature, height)
        label.data.body = f"{row}  t={t:.2f}s"
        images.append(demo._render_frame(scene, frames_dir / f"{row}_{column:02d}.png"))
    return images


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="editor_sheet.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--clip", type=Path, default=CLIP, help="the BVH clip (default the shared 131_01.bvh)")
    parser.add_argument("--out", type=Path, default=OUT, help=f"the PNG to write (default {OUT.relative_to(ROOT)})")
    parser.add_argument("--size", type=int, nargs=2, default=(180, 220), metavar=("W", "H"), help="frame size")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    if not args.clip.exists():
        raise SystemExit(f"editor_sheet: clip {args.clip} not found")
    import bpy

    import dragonfly_addon
    from dragonfly_addon.core.formats import read_model
    from dragonfly_addon.io.model import model_to_scene

    model = with_body(read_model(args.clip))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    dragonfly_addon.register()
    scene = bpy.context.scene
    scene.render.fps = demo.FPS
    armature = model_to_scene(bpy.context, model)
    armature.rotation_euler = (math.pi / 2, 0.0, 0.0)  # BVH is Y-up (the core keeps the file's axes); stand it up
    bpy.context.view_layer.update()
    bpy.context.view_layer.objects.active = armature
    armature.select_set(True)
    take = model.takes[0].name
    heads = np.array([armature.matrix_world @ b.head for b in armature.pose.bones])
    height = float(np.ptp(heads[:, 2]))
    label = demo._setup_render(scene, tuple(args.size))
    label.data.size = 0.06
    label.location = (-0.3, -0.26, -1.0)  # bottom left of the view, in camera space (the demo's, for a taller frame)
    with tempfile.TemporaryDirectory() as frames:
        before = render_row(armature, take, "before", Path(frames), label, height)
        demo.run("dragonfly.edit_begin")
        demo.run("dragonfly.rotate_bone", take=take, time=EDIT_TIME, bone=EDITED_BONE,
                 rotation=(0.0, 0.0, EDIT_ANGLE), relative=True, range_start=RANGE[0], range_end=RANGE[1],
                 falloff=FALLOFF)
        after = render_row(armature, take, "after", Path(frames), label, height)
    highlight = {(1, c) for c, t in enumerate(TIMES) if affected(t)}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    demo.write_png(args.out, demo.tile([before, after], highlight=highlight))
    print(f"wrote {args.out} ({args.out.stat().st_size:,} bytes): {len(TIMES)} frames, before and after rotating "
          f"{EDITED_BONE} by {math.degrees(EDIT_ANGLE):.0f} degrees over {RANGE[0]}-{RANGE[1]} s, falloff {FALLOFF} s")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
