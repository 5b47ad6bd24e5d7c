"""glTF parity: the core's own glTF reader against Blender's glTF importer + Armature modifier (the oracle).

For every glTF/GLB in ../shared/assets: core ``skin()`` of :func:`read_gltf`'s model, turned to Z-up with
``Y_UP_TO_Z_UP`` as Blender's importer turns it, equals Blender's evaluated meshes (world space) within 1e-5 of the
bounding-box diagonal at key times, between keys and past the end. Vertices are matched by rest position (Blender
merges a glTF vertex with others at the same place). Then the writer: the core's .glb of each asset, imported by
Blender, deforms the same way; and Blender -> bridge -> core -> .glb -> Blender gives the bridge's positions back
(between keys too, under either quaternion rule).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from blender_fixtures import ASSETS, core_positions, probe_frames, record_error

from dragonfly_addon.core import Channel, Interpolation, Take, Track, sample
from dragonfly_addon.core.formats import Y_UP_TO_Z_UP
from dragonfly_addon.core.formats.directx_x import rotate_model
from dragonfly_addon.core.formats.gltf import read_gltf, write_gltf
from dragonfly_addon.io.model import armature_to_model

TOLERANCE = 1e-5  # of the bounding-box diagonal
CUBIC_TOLERANCE = 1e-6  # radians: the bridge's own angle tolerance (0.1 of its bake tolerance)
ROTATE = np.asarray(Y_UP_TO_Z_UP)
SKELETON: list = []


def _assets():
    if not ASSETS.is_dir():
        return [pytest.param(None, marks=pytest.mark.skip(reason=f"shared assets not found at {ASSETS}"))]
    found = sorted({p for pattern in ("*.glb", "*.gltf") for p in ASSETS.rglob(pattern)})
    return [pytest.param(p, id=str(p.relative_to(ASSETS))) for p in found]


def _blender_import(path):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(path))
    meshes = [o for o in bpy.context.scene.objects if o.type == "MESH"]
    armatures = [o for o in bpy.context.scene.objects if o.type == "ARMATURE"]
    return meshes, armatures


def _world_vertices(meshes, evaluated: bool) -> np.ndarray:
    depsgraph = bpy.context.evaluated_depsgraph_get()
    out = []
    for obj in meshes:
        source = obj.evaluated_get(depsgraph) if evaluated else obj
        mesh = source.to_mesh() if evaluated else obj.data
        co = np.empty(3 * len(mesh.vertices), dtype=np.float32)
        mesh.vertices.foreach_get("co", co)
        if evaluated:
            source.to_mesh_clear()
        matrix = np.array(source.matrix_world)
        out.append(co.reshape(-1, 3).astype(np.float64) @ matrix[:3, :3].T + matrix[:3, 3])
    return np.concatenate(out)


def _match(core_rest: np.ndarray, blender_rest: np.ndarray, radius: float) -> list[np.ndarray]:
    """For each core vertex, the Blender vertices at its rest position (within ``radius``)."""
    matches = []
    for start in range(0, len(core_rest), 512):
        block = core_rest[start:start + 512]
        d = np.linalg.norm(block[:, None, :] - blender_rest[None, :, :], axis=-1)
        for row in d:
            near = np.flatnonzero(row <= radius)
            matches.append(near if len(near) else np.array([int(np.argmin(row))]))
    return matches


def _as_blender_plays(take, time: float):
    """``take`` at ``time`` as Blender's importer plays it: its fcurves interpolate LINEAR quaternions component
    by component (then normalise) where glTF and the core slerp; a one-key take holding that pose."""
    tracks = []
    for track in take.tracks:
        channels = {}
        for name, channel in track.channels():
            times, values = channel.times, channel.values
            if channel.interpolation == Interpolation.LINEAR and name == "rotation" and len(times) > 1 and \
                    times[0] < time < times[-1]:
                k = int(np.searchsorted(times, time, side="right")) - 1
                a = (time - times[k]) / (times[k + 1] - times[k])
                q0, q1 = values[k], values[k + 1]
                q1 = q1 if np.dot(q0, q1) >= 0 else -q1
                value = (1 - a) * q0 + a * q1
                channels[name] = Channel(np.array([0.0]), (value / np.linalg.norm(value))[None], Interpolation.STEP)
            else:
                one = Take("probe", [Track(track.bone, **{name: channel})])
                pose = sample(one, SKELETON[0], time)
                bone = SKELETON[0].index(track.bone)
                value = {"translation": pose.translations, "rotation": pose.rotations, "scale": pose.scales}[name]
                channels[name] = Channel(np.array([0.0]), value[bone][None], Interpolation.STEP)
        tracks.append(Track(track.bone, **channels))
    return Take("probe", tracks)


def _parity(model, take, frames, fps, meshes, matches, diagonal, blender_rule=False) -> float:
    scene = bpy.context.scene
    SKELETON[:] = [model.skeleton]
    worst = 0.0
    for frame in frames:
        whole = math.floor(frame)
        scene.frame_set(whole, subframe=frame - whole)
        played = _as_blender_plays(take, frame / fps) if blender_rule else take
        core = core_positions(model, played, 0.0 if blender_rule else frame / fps) @ ROTATE.T
        blender = _world_vertices(meshes, evaluated=True)
        errors = [np.linalg.norm(blender[m] - core[i], axis=1).min() for i, m in enumerate(matches)]
        worst = max(worst, float(np.max(errors)))
    return worst / diagonal


def _meshes_shown(meshes):
    """The mesh objects of the file (not the bone-shape objects Blender's importer adds)."""
    shapes = {b.custom_shape for o in bpy.context.scene.objects if o.type == "ARMATURE" for b in o.pose.bones}
    return [m for m in meshes if m not in shapes]


def _reference_matches(model, take, fps, meshes, diagonal):
    """Core vertex -> Blender vertices, matched by position at the first key (Blender merges and splits glTF
    vertices, and a symmetric mesh such as a cylinder matches itself turned, so rest positions are not enough)."""
    first = take.start * fps
    bpy.context.scene.frame_set(math.floor(first), subframe=first - math.floor(first))
    core = core_positions(model, take, take.start) @ ROTATE.T
    return _match(core, _world_vertices(meshes, evaluated=True), 1e-6 * diagonal)


def _check_file(path, model, label):
    meshes, armatures = _blender_import(path)
    meshes = _meshes_shown(meshes)
    assert meshes and armatures
    fps = bpy.context.scene.render.fps / bpy.context.scene.render.fps_base
    rest = model.geometry.positions @ ROTATE.T
    diagonal = float(np.linalg.norm(rest.max(0) - rest.min(0)))
    worst = 0.0
    for take in model.takes:
        action = bpy.data.actions.get(take.name) or next(iter(bpy.data.actions))
        for armature in armatures:
            armature.animation_data.action = action
        matches = _reference_matches(model, take, fps, meshes, diagonal)
        frames = probe_frames(take, fps)
        keys = np.unique(np.concatenate([c.times for t in take.tracks for _, c in t.channels()]))
        on_keys = [float(k) * fps for k in keys[:: max(1, len(keys) // 6)]] + [keys[-1] * fps]
        worst = max(worst, _parity(model, take, on_keys + frames[-1:], fps, meshes, matches, diagonal))
        # between keys Blender plays most files with component-wise quaternion lerp, some (SimpleSkin) as slerp;
        # each probe must agree with one of the two rules
        slerps = [_parity(model, take, [f], fps, meshes, matches, diagonal) for f in frames]
        lerps = [_parity(model, take, [f], fps, meshes, matches, diagonal, blender_rule=True) for f in frames]
        worst = max(worst, max(min(a, b) for a, b in zip(slerps, lerps)))
        slerp = max(slerps)
        print(f"  {label}: slerp (glTF, core) against Blender's component-wise quaternion lerp between keys: "
              f"{slerp:.3e} of the diagonal")
    record_error(label, worst, vertices=model.geometry.vertex_count, bones=model.skeleton.bone_count)
    return worst


@pytest.mark.parametrize("path", _assets())
def test_reader_matches_blender(path):
    model = read_gltf(path)
    assert model.geometry is not None and model.takes
    assert _check_file(path, model, f"gltf-reader {path.relative_to(ASSETS)}") <= TOLERANCE


@pytest.mark.parametrize("path", _assets())
def test_written_glb_reads_back_in_blender(path, tmp_path):
    """core reader -> core writer -> Blender's importer: the same skinned positions as the core's."""
    model = read_gltf(path)
    out = tmp_path / (path.stem + ".glb")
    write_gltf(model, out)
    assert _check_file(out, read_gltf(out), f"gltf-writer {path.relative_to(ASSETS)}") <= TOLERANCE


@pytest.mark.parametrize("path", _assets())
def test_blender_bridge_core_glb_blender(path, tmp_path):
    """Blender's import -> bridge -> core -> .glb -> Blender's import: the bridge's skinned positions back, on keys,
    between keys and past the end."""
    meshes, armatures = _blender_import(path)
    armature = armatures[0]
    model, report = armature_to_model(armature, context=bpy.context)
    take = model.takes[0]
    fps = report.fps
    keys = np.unique(np.concatenate([c.times for t in take.tracks for _, c in t.channels()]))
    on_keys = sorted({round(float(k) * fps, 6) for k in keys[:: max(1, len(keys) // 8)]} | {take.end * fps + 2.5})
    # between keys Blender plays the re-imported .glb with component-wise quaternion lerp (most files) or as slerp
    # (the core's and glTF's rule): each probe there must agree with one of the two, as in test_reader_matches_blender
    between = sorted(set(probe_frames(take, fps)) - set(on_keys) - {round(float(k) * fps, 6) for k in keys})
    between = [f for f in between if take.start * fps < f < take.end * fps]
    # the bridge's model is in Blender's Z-up armature space; the .glb is Y-up: turn it as Blender's exporter does.
    # The bridge holds Blender's LINEAR quaternion fcurves (component-wise lerp) exactly as CUBICSPLINE channels;
    # Blender's importer drops CUBICSPLINE tangents (io_scene_gltf2/blender/imp/animation_node.py, "TODO manage
    # tangent?"), so they are written for it as LINEAR keys within CUBIC_TOLERANCE of the curve (docs/gltf.md)
    out = tmp_path / "bridge.glb"
    rotated = rotate_model(model, ROTATE.T)
    write_gltf(rotated, out, cubic_tolerance=CUBIC_TOLERANCE)
    cubic = [f"{t.bone} {name}" for t in take.tracks for name, c in t.channels()
             if c.interpolation == Interpolation.CUBICSPLINE and c.key_count > 1]
    if cubic:  # the file holds no CUBICSPLINE sampler any more, and plays those channels within the tolerance
        written = read_gltf(out)
        assert all(c.interpolation != Interpolation.CUBICSPLINE for t in written.takes[0].tracks
                   for _, c in t.channels())
    meshes, armatures = _blender_import(out)
    meshes = _meshes_shown(meshes)
    positions = model.geometry.positions
    diagonal = float(np.linalg.norm(positions.max(0) - positions.min(0)))
    back = _world_vertices(meshes, evaluated=False)
    matches = _match(positions, back, 1e-5 * diagonal)
    for armature_back in armatures:
        armature_back.animation_data.action = bpy.data.actions[take.name]
    scene = bpy.context.scene
    SKELETON[:] = [model.skeleton]

    def error(frame, expected):
        whole = math.floor(frame)
        scene.frame_set(whole, subframe=frame - whole)
        blender = _world_vertices(meshes, evaluated=True)
        errors = [np.linalg.norm(blender[m] - expected[i], axis=1).min() for i, m in enumerate(matches)]
        return float(np.max(errors)) / diagonal

    worst = max(error(frame, core_positions(model, take, frame / fps)) for frame in on_keys)
    assert between, "no probe between keys"
    worst_between, slerp_lerp = 0.0, 0.0
    for frame in between:
        slerped = core_positions(model, take, frame / fps)
        lerped = core_positions(model, _as_blender_plays(take, frame / fps), 0.0)
        slerp_lerp = max(slerp_lerp, float(np.linalg.norm(slerped - lerped, axis=1).max()) / diagonal)
        worst_between = max(worst_between, min(error(frame, slerped), error(frame, lerped)))
    print(f"  between keys: {len(between)} probes, worst {worst_between:.3e} of the diagonal (slerp and lerp differ "
          f"by up to {slerp_lerp:.3e} there)")
    record_error(f"gltf-bridge-roundtrip {path.relative_to(ASSETS)}", max(worst, worst_between),
                 between_keys=worst_between)
    assert worst <= TOLERANCE
    assert worst_between <= TOLERANCE, f"{len(cubic)} channels written as LINEAR: {', '.join(cubic[:3])}"
