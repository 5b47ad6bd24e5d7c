"""`make demo`: a dragonfly built in code, edited through Dragonfly's operators, saved, exported and rendered.

Runs as ``python scripts/demo.py [--out out/demo]`` with the ``bpy`` module, or inside Blender as
``blender --background --factory-startup --python scripts/demo.py -- [--out DIR]``. Steps:

1. build a rigged, skinned dragonfly (body chain, head, four wings; an ellipsoid per part, skinned to its bone)
   with two takes, ``hover`` and ``turn``, as a core :class:`AnimatedModel` (no Blender needed for this part);
2. bring it into Blender (``io.model.model_to_scene``);
3. edit it as a user would, through the operators: begin editing, pick a front wing by a ray, copy the ``hover``
   take to ``hover_edited``, rotate the wing at one key of the copy, add a key, apply;
4. write ``dragonfly.blend``, ``dragonfly.dfly`` (the edited scene through the bridge), ``dragonfly.glb``
   (Blender's glTF exporter), print ``dragonfly info`` of the ``.dfly``;
5. render ``preview.png``: a contact sheet, one row per take, frames across the take (Workbench).
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import struct
import subprocess
import sys
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if importlib.util.find_spec("dragonfly_addon") is None:  # e.g. inside the Blender binary: use this checkout
    sys.path.insert(0, str(ROOT))

from dragonfly_addon import core
from dragonfly_addon.core.transforms import quat_multiply

FPS = 24
EDITED_TAKE = "hover_edited"
EDITED_BONE = "wing_front_L"
EDIT_TIME = 0.25  # a key of the hover take (keys every 1/8 s)
EDIT_ROTATION = (0.0, 0.0, math.radians(35.0))  # sweep the wing forward in its plane, clearly visible from above
ADDED_KEY_TIME = 0.3125  # add a key half-way between the two keys around this time


# --- the model (bpy-free) -----------------------------------------------------------------------------------

def _axis_angle(axis, angle) -> np.ndarray:
    """Quaternions (x, y, z, w) for rotations of ``angle`` (...,) radians about a unit ``axis``."""
    angle = np.asarray(angle, dtype=np.float64)
    half = angle[..., None] / 2.0
    return np.concatenate([np.sin(half) * np.asarray(axis, dtype=np.float64), np.cos(half)], axis=-1)


X_AXIS, Z_AXIS = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])

# name, parent, rest translation (parent space), rest rotation (parent space). Every bone points along its local
# +Y, as Blender bones do: the body runs along +Y (head at -Y), wings point out along +X (left) and -X (right).
_WING_L = _axis_angle(Z_AXIS, -np.pi / 2)
_WING_R = _axis_angle(Z_AXIS, np.pi / 2)
BONES = [
    ("root", -1, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0, 1.0)),
    ("thorax", 0, (0.0, -0.2, 0.0), (0.0, 0.0, 0.0, 1.0)),
    ("head", 1, (0.0, 0.0, 0.0), tuple(_axis_angle(Z_AXIS, np.pi))),
    ("abdomen_1", 1, (0.0, 0.4, 0.0), (0.0, 0.0, 0.0, 1.0)),
    ("abdomen_2", 3, (0.0, 0.3, 0.0), (0.0, 0.0, 0.0, 1.0)),
    ("abdomen_3", 4, (0.0, 0.3, 0.0), (0.0, 0.0, 0.0, 1.0)),
    ("abdomen_4", 5, (0.0, 0.3, 0.0), (0.0, 0.0, 0.0, 1.0)),
    ("abdomen_5", 6, (0.0, 0.3, 0.0), (0.0, 0.0, 0.0, 1.0)),
    ("wing_front_L", 1, (0.08, 0.08, 0.08), tuple(_WING_L)),
    ("wing_front_R", 1, (-0.08, 0.08, 0.08), tuple(_WING_R)),
    ("wing_back_L", 1, (0.08, 0.32, 0.08), tuple(_WING_L)),
    ("wing_back_R", 1, (-0.08, 0.32, 0.08), tuple(_WING_R)),
]
WINGS = ("wing_front_L", "wing_front_R", "wing_back_L", "wing_back_R")
ABDOMEN = tuple(f"abdomen_{i}" for i in range(1, 6))
MATERIALS = [
    core.Material("body", ambient=(0.02, 0.08, 0.08), diffuse=(0.05, 0.45, 0.42, 1.0), specular=(0.5, 0.5, 0.5),
                  specular_power=40.0),
    core.Material("eyes", diffuse=(0.35, 0.05, 0.05, 1.0), specular=(0.9, 0.9, 0.9), specular_power=80.0),
    core.Material("wing", diffuse=(0.78, 0.88, 0.98, 1.0), specular=(0.3, 0.3, 0.3), specular_power=20.0),
]
# part: bone, centre and radii in the bone's local frame (Y along the bone), material index
PARTS = [
    ("thorax", (0.0, 0.2, 0.0), (0.13, 0.24, 0.13), 0),
    ("head", (0.0, 0.12, 0.0), (0.15, 0.12, 0.13), 0),
    ("head", (0.09, 0.17, 0.05), (0.075, 0.075, 0.075), 1),
    ("head", (-0.09, 0.17, 0.05), (0.075, 0.075, 0.075), 1),
    *[(name, (0.0, 0.15, 0.0), (0.075 - 0.008 * i, 0.17, 0.075 - 0.008 * i), 0) for i, name in enumerate(ABDOMEN)],
    *[(name, (0.0, 0.55, 0.0), (0.13 if "front" in name else 0.15, 0.55, 0.012), 2) for name in WINGS],
]


def _ellipsoid(rings: int = 8, segments: int = 14) -> tuple[np.ndarray, np.ndarray]:
    """A unit UV sphere with its poles on local +-Y: positions (V,3) and outward-wound triangles (T,3)."""
    theta = np.linspace(0.0, np.pi, rings + 1)[1:-1]
    phi = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    ring = np.stack([np.sin(t) * np.cos(p), np.cos(t), np.sin(t) * np.sin(p)], axis=-1).reshape(-1, 3)
    positions = np.concatenate([[[0.0, 1.0, 0.0]], ring, [[0.0, -1.0, 0.0]]])
    grid = 1 + np.arange(len(theta) * segments).reshape(len(theta), segments)
    nxt = np.roll(grid, -1, axis=1)
    south = len(positions) - 1
    triangles = np.concatenate([
        np.stack([np.zeros(segments, int), nxt[0], grid[0]], axis=1),
        np.stack([grid[:-1], nxt[:-1], nxt[1:]], axis=-1).reshape(-1, 3),
        np.stack([grid[:-1], nxt[1:], grid[1:]], axis=-1).reshape(-1, 3),
        np.stack([np.full(segments, south), grid[-1], nxt[-1]], axis=1),
    ])
    # Wind every triangle outward (its normal along the centroid direction), whatever the orientation above.
    a, b, c = (positions[triangles[:, k]] for k in range(3))
    inward = np.einsum("ij,ij->i", np.cross(b - a, c - a), a + b + c) < 0
    triangles[inward] = triangles[inward][:, ::-1]
    return positions, triangles


def build_dragonfly() -> core.AnimatedModel:
    """The demo's dragonfly: 12 bones, an ellipsoid per body part skinned to its bone, takes ``hover`` and ``turn``."""
    names = [b[0] for b in BONES]
    skeleton = core.Skeleton(names=names, parents=[b[1] for b in BONES],
                             rest_translations=[b[2] for b in BONES], rest_rotations=[b[3] for b in BONES])
    rest = core.rest_to_root(skeleton)
    unit_positions, unit_triangles = _ellipsoid()
    positions, normals, triangles, joints, weights, materials = [], [], [], [], [], []
    for bone_name, centre, radii, material in PARTS:
        bone = names.index(bone_name)
        local = unit_positions * radii + centre
        local_normals = unit_positions / np.asarray(radii)
        matrix = rest[bone]
        triangles.append(unit_triangles + sum(len(p) for p in positions))
        positions.append(local @ matrix[:3, :3].T + matrix[:3, 3])
        world_normals = local_normals @ matrix[:3, :3].T
        normals.append(world_normals / np.linalg.norm(world_normals, axis=1, keepdims=True))
        part_joints = np.zeros((len(local), 4), dtype=np.int32)
        part_weights = np.zeros((len(local), 4))
        part_joints[:, 0] = bone
        part_weights[:, 0] = 1.0
        parent = skeleton.parents[bone]
        if bone_name in ABDOMEN[1:]:
            # Blend the front of each abdomen segment with the one before it, so a curl bends the body smoothly.
            along = (local[:, 1] - (centre[1] - radii[1])) / (2 * radii[1])
            share = np.clip(0.5 - along, 0.0, 0.5)
            part_joints[:, 1] = parent
            part_weights[:, 0] = 1.0 - share
            part_weights[:, 1] = share
        joints.append(part_joints)
        weights.append(part_weights)
        materials.append(np.full(len(local), material, dtype=np.int32))
    geometry = core.Geometry(positions=np.concatenate(positions), normals=np.concatenate(normals),
                             indices=np.concatenate(triangles), joints=np.concatenate(joints),
                             weights=np.concatenate(weights), material_indices=np.concatenate(materials))
    return core.AnimatedModel(skeleton=skeleton, geometry=geometry, materials=list(MATERIALS),
                              takes=[_hover_take(skeleton), _turn_take(skeleton)], name="dragonfly")


def _channel(times, values) -> core.Channel:
    return core.Channel(np.asarray(times, dtype=np.float64), np.asarray(values, dtype=np.float64),
                        core.Interpolation.LINEAR)


def _wing_tracks(skeleton: core.Skeleton, times: np.ndarray, flaps_per_second: float,
                 amplitude: dict[str, float]) -> list[core.Track]:
    """Wings flap about their local X (up and down); back wings lag the front ones by a quarter beat."""
    tracks = []
    for name in WINGS:
        bone = skeleton.names.index(name)
        phase = 0.0 if "front" in name else np.pi / 2
        angle = amplitude[name] * np.sin(2 * np.pi * flaps_per_second * times + phase)
        rotation = quat_multiply(skeleton.rest_rotations[bone], _axis_angle(X_AXIS, angle))
        tracks.append(core.Track(name, rotation=_channel(times, rotation)))
    return tracks


def _hover_take(skeleton: core.Skeleton) -> core.Take:
    times = np.linspace(0.0, 1.0, 9)
    root = skeleton.names.index("root")
    bob = skeleton.rest_translations[root] + np.outer(np.sin(2 * np.pi * times), [0.0, 0.0, 0.06])
    tracks = [core.Track("root", translation=_channel(times, bob))]
    tracks += _wing_tracks(skeleton, times, 2.0, dict.fromkeys(WINGS, 0.6))
    for i, name in enumerate(ABDOMEN):
        sway = 0.05 * np.sin(2 * np.pi * times - 0.5 * i)
        tracks.append(core.Track(name, rotation=_channel(times, _axis_angle(X_AXIS, sway))))
    return core.Take("hover", tracks, start=0.0, duration=1.0, loop=core.LoopMode.REPEAT)


def _turn_take(skeleton: core.Skeleton) -> core.Take:
    times = np.linspace(0.0, 2.0, 17)
    root = skeleton.names.index("root")
    head = skeleton.names.index("head")
    progress = times / 2.0
    heading = (np.pi / 2) * progress * progress * (3 - 2 * progress)  # smoothstep to a quarter turn left
    lift = skeleton.rest_translations[root] + np.outer(np.sin(np.pi * progress), [0.0, 0.0, 0.15])
    tracks = [core.Track("root", translation=_channel(times, lift), rotation=_channel(times, _axis_angle(Z_AXIS, heading)))]
    # The outer (right) wings beat harder in a left turn.
    tracks += _wing_tracks(skeleton, times, 3.0, {"wing_front_L": 0.35, "wing_back_L": 0.35,
                                                   "wing_front_R": 0.75, "wing_back_R": 0.75})
    curl = 0.18 * np.sin(np.pi * progress)
    for name in ABDOMEN:
        tracks.append(core.Track(name, rotation=_channel(times, _axis_angle(Z_AXIS, -curl))))
    look = quat_multiply(skeleton.rest_rotations[head], _axis_angle(Z_AXIS, 0.35 * np.sin(np.pi * progress)))
    tracks.append(core.Track("head", rotation=_channel(times, look)))
    return core.Take("turn", tracks, start=0.0, duration=2.0, loop=core.LoopMode.CLAMP)


def wing_ray(armature, bone: str = EDITED_BONE):
    """A world-space ray straight down onto the middle of ``bone`` as the viewport shows it (where a user clicks)."""
    pose_bone = armature.pose.bones[bone]
    middle = armature.matrix_world @ ((pose_bone.head + pose_bone.tail) / 2)
    return (middle.x, middle.y, middle.z + 5.0), (0.0, 0.0, -1.0)


# --- PNG (no Blender needed to write the sheet) --------------------------------------------------------------

def write_png(path: Path, rgba: np.ndarray) -> None:
    """Write an (H, W, 4) uint8 image, top row first, as a PNG."""
    height, width, _ = rgba.shape
    raw = np.concatenate([np.zeros((height, 1), np.uint8), rgba.reshape(height, -1)], axis=1).tobytes()

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", width, height, 8, 6, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw, 6))
                     + chunk(b"IEND", b""))


def tile(frames: list[list[np.ndarray]], gap: int = 4, background=(24, 24, 24, 255),
         highlight: set[tuple[int, int]] = frozenset(), highlight_color=(255, 200, 0, 255)) -> np.ndarray:
    """A contact sheet: one row per list of (H, W, 4) uint8 frames, separated by ``gap`` pixels; the frames at
    ``highlight`` (row, column) get a coloured border drawn in the gap around them."""
    height, width = frames[0][0].shape[:2]
    columns = max(len(row) for row in frames)
    sheet = np.empty((gap + len(frames) * (height + gap), gap + columns * (width + gap), 4), np.uint8)
    sheet[:] = background
    for r, c in highlight:
        y, x = gap + r * (height + gap), gap + c * (width + gap)
        sheet[y - gap:y + height + gap, x - gap:x + width + gap] = highlight_color
    for r, row in enumerate(frames):
        for c, frame in enumerate(row):
            y, x = gap + r * (height + gap), gap + c * (width + gap)
            sheet[y:y + height, x:x + width] = frame
    return sheet


# --- Blender -----------------------------------------------------------------------------------------------

def _operator(idname: str):
    import bpy

    module, name = idname.split(".")
    op = getattr(getattr(bpy.ops, module), name)
    try:
        op.get_rna_type()
    except (AttributeError, KeyError):
        raise SystemExit(f"demo: operator {idname} is not registered: is the Dragonfly editor built?") from None
    return op


def run(idname: str, **properties) -> None:
    """Run an operator as a script would, failing loudly when it refuses."""
    result = _operator(idname)(**properties)
    if result != {"FINISHED"}:
        raise SystemExit(f"demo: {idname}({properties}) returned {result}")
    print(f"  {idname}({', '.join(f'{k}={v!r}' for k, v in properties.items())})")


def edit_in_blender(model: core.AnimatedModel):
    """Bring the model into a fresh scene and edit it through the operators; returns the armature object."""
    import bpy

    from dragonfly_addon.io.model import model_to_scene

    bpy.ops.wm.read_factory_settings(use_empty=True)
    import dragonfly_addon

    dragonfly_addon.register()
    scene = bpy.context.scene
    scene.render.fps = FPS
    armature = model_to_scene(bpy.context, model)
    if isinstance(armature, (list, tuple)):
        armature = armature[0]
    bpy.context.view_layer.objects.active = armature
    armature.select_set(True)
    _show_take(armature, "hover")
    scene.frame_set(0)

    print("editing through the operators:")
    run("dragonfly.edit_begin")
    origin, direction = wing_ray(armature)
    run("dragonfly.pick_bone", ray_origin=origin, ray_direction=direction)
    picked = armature.data.bones.active.name if armature.data.bones.active else None
    if picked != EDITED_BONE:
        raise SystemExit(f"demo: the ray at {EDITED_BONE} picked {picked!r}")
    run("dragonfly.create_take", take="hover", name=EDITED_TAKE)
    run("dragonfly.rotate_bone", take=EDITED_TAKE, time=EDIT_TIME, bone="", rotation=EDIT_ROTATION, relative=False)
    run("dragonfly.add_keyframe", take=EDITED_TAKE, time=time_between_keys(armature, EDITED_TAKE, ADDED_KEY_TIME))
    run("dragonfly.apply")
    return armature


def time_between_keys(armature, take: str, near: float) -> float:
    """The middle of the two key-frames of ``take`` around ``near`` (what the panel's key list shows)."""
    from dragonfly_addon.io import editor_store

    times = np.asarray(editor_store.load_adapter(armature).key_times(take), dtype=np.float64)
    after = int(np.searchsorted(times, near, side="right"))
    if not 0 < after < len(times):
        raise SystemExit(f"demo: take {take!r} has no keys on both sides of t={near}s")
    return float((times[after - 1] + times[after]) / 2)


def _show_take(armature, take: str) -> None:
    import bpy

    action = bpy.data.actions.get(take)
    if action is None:
        raise SystemExit(f"demo: no action {take!r} in the scene (actions: {[a.name for a in bpy.data.actions]})")
    data = armature.animation_data or armature.animation_data_create()
    data.action = action
    if getattr(data, "action_slot", None) is None and len(action.slots):
        data.action_slot = action.slots[0]


def aim_camera(camera, location, target) -> None:
    """Put ``camera`` at ``location`` looking at ``target`` (world points), its up towards +Z."""
    camera.location = tuple(location)
    forward = np.asarray(target, dtype=np.float64) - np.asarray(location, dtype=np.float64)
    camera.rotation_euler = (math.atan2(math.hypot(forward[0], forward[1]), -forward[2]), 0.0,
                             math.atan2(forward[1], forward[0]) - math.pi / 2)


def _setup_render(scene, size: tuple[int, int], camera_location=(2.3, -3.0, 2.9),
                  camera_target=(0.0, 0.45, 1.05)) -> object:
    import bpy

    scene.render.engine = "BLENDER_WORKBENCH"
    scene.render.resolution_x, scene.render.resolution_y = size
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
    scene.render.film_transparent = False
    shading = scene.display.shading
    shading.light = "STUDIO"
    shading.color_type = "MATERIAL"
    shading.show_shadows = True
    shading.show_cavity = True
    scene.world = scene.world or bpy.data.worlds.new("World")
    camera_data = bpy.data.cameras.new("PreviewCamera")
    camera_data.lens = 50
    camera = bpy.data.objects.new("PreviewCamera", camera_data)
    scene.collection.objects.link(camera)
    aim_camera(camera, camera_location, camera_target)
    scene.camera = camera
    label_data = bpy.data.curves.new("PreviewLabel", "FONT")
    label_data.size = 0.05
    label = bpy.data.objects.new("PreviewLabel", label_data)
    scene.collection.objects.link(label)
    label.parent = camera
    half = 0.36  # half the larger side of the view at 1 unit (36 mm sensor, 50 mm lens): bottom left, camera space
    label.location = (0.02 - half * min(1.0, size[0] / size[1]), 0.025 - half * min(1.0, size[1] / size[0]), -1.0)
    label.color = (1.0, 1.0, 1.0, 1.0)
    label_material = bpy.data.materials.new("PreviewLabel")
    label_material.diffuse_color = (1.0, 1.0, 1.0, 1.0)
    label_data.materials.append(label_material)
    return label


def _render_frame(scene, path: Path) -> np.ndarray:
    import bpy

    scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True)
    image = bpy.data.images.load(str(path), check_existing=False)
    try:
        pixels = np.empty(image.size[0] * image.size[1] * 4, np.float32)
        image.pixels.foreach_get(pixels)
        rgba = pixels.reshape(image.size[1], image.size[0], 4)[::-1]  # Blender stores the bottom row first
        return (np.clip(rgba, 0.0, 1.0) * 255 + 0.5).astype(np.uint8)
    finally:
        bpy.data.images.remove(image)


@dataclass
class SheetRow:
    """One row of a contact sheet: the scene frames to render (fractional frames are sub-frames), a label per
    frame, ``show()`` run once before the row (e.g. assign its take, hide other figures) and ``posed(scene)`` run
    after each ``frame_set`` (e.g. aim the camera at the posed figure)."""

    name: str
    frames: list[float]
    labels: list[str]
    show: Callable[[], None] | None = None
    posed: Callable[[object], None] | None = None


def render_sheet(rows: list[SheetRow], out: Path, size: tuple[int, int], *, sheet_name: str = "preview.png",
                 highlight: set[tuple[int, int]] = frozenset(), camera_location=(2.3, -3.0, 2.9),
                 camera_target=(0.0, 0.45, 1.05)) -> Path:
    """Render every row's frames with Workbench (frames kept in ``out/frames``) and tile them into
    ``out/sheet_name``; ``highlight`` (row, column) cells get a coloured border."""
    import bpy

    scene = bpy.context.scene
    label = _setup_render(scene, size, camera_location, camera_target)
    frames_dir = out / "frames"
    frames_dir.mkdir(parents=True, exist_ok=True)
    tiles = []
    for row in rows:
        if row.show is not None:
            row.show()
        cells = []
        for column, (frame, text) in enumerate(zip(row.frames, row.labels, strict=True)):
            scene.frame_set(math.floor(frame), subframe=float(frame - math.floor(frame)))
            if row.posed is not None:
                row.posed(scene)
            label.data.body = text
            cells.append(_render_frame(scene, frames_dir / f"{row.name}_{column:02d}.png"))
        tiles.append(cells)
    sheet_path = out / sheet_name
    write_png(sheet_path, tile(tiles, highlight=highlight))
    return sheet_path


def render_contact_sheet(armature, takes: list[tuple[str, float]], out: Path, columns: int,
                         size: tuple[int, int]) -> Path:
    """Render ``columns`` frames evenly over each take (one row per take) and tile them into ``preview.png``."""
    import bpy

    fps = bpy.context.scene.render.fps
    rows, highlight = [], set()
    for r, (take, duration) in enumerate(takes):
        times = np.linspace(0.0, duration, columns)
        if take == EDITED_TAKE:
            highlight.update((r, c) for c, t in enumerate(times) if abs(t - EDIT_TIME) < 1e-9)  # the edited key
        rows.append(SheetRow(take, [t * fps for t in times], [f"{take}  t={t:.2f}s" for t in times],
                             show=lambda take=take: _show_take(armature, take)))
    return render_sheet(rows, out, size, highlight=highlight)


def main(argv: list[str] | None = None) -> int:
    if argv is None:
        argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    parser = argparse.ArgumentParser(prog="demo.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "demo", help="output folder (default out/demo)")
    parser.add_argument("--columns", type=int, default=9, help="frames per take in the contact sheet")
    parser.add_argument("--size", type=int, nargs=2, default=(256, 192), metavar=("W", "H"), help="frame size")
    args = parser.parse_args(argv)
    started = time.perf_counter()
    import bpy

    from dragonfly_addon.io.model import armature_to_model

    out: Path = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    model = build_dragonfly()
    print(f"built {model.name}: {model.skeleton.bone_count} bones, {model.geometry.vertex_count} vertices, "
          f"{model.geometry.triangle_count} triangles, takes {[t.name for t in model.takes]}")
    armature = edit_in_blender(model)

    edited, _report = armature_to_model(armature)
    names = [t.name for t in edited.takes]
    if EDITED_TAKE not in names:
        raise SystemExit(f"demo: the edited scene has no take {EDITED_TAKE!r} (takes: {names})")
    core.save(edited, out / "dragonfly.dfly")
    bpy.ops.export_scene.gltf(filepath=str(out / "dragonfly.glb"), export_format="GLB", export_animations=True,
                              export_animation_mode="ACTIONS", use_selection=False)
    takes = sorted((t.name, t.duration) for t in edited.takes)  # hover next to hover_edited
    sheet = render_contact_sheet(armature, takes, out, args.columns, tuple(args.size))
    bpy.ops.wm.save_as_mainfile(filepath=str(out / "dragonfly.blend"))
    for name in ("dragonfly.blend", "dragonfly.dfly", "dragonfly.glb", sheet.name):
        path = out / name
        print(f"wrote {path} ({path.stat().st_size:,} bytes)")
    print("dragonfly info dragonfly.dfly:", flush=True)
    info = subprocess.run([sys.executable, "-m", "dragonfly_addon.core", "info", str(out / "dragonfly.dfly")],
                          cwd=ROOT, check=False)
    if info.returncode:
        raise SystemExit(f"demo: `dragonfly info` failed (exit code {info.returncode})")
    print(f"contact sheet rows: {', '.join(name for name, _ in takes)}; {args.columns} frames each "
          f"({time.perf_counter() - started:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
