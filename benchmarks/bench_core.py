"""Core speed: linear blend skinning and pose evaluation, against baselines measured in the same run.

1. LBS of positions + normals, 4 influences per vertex, 64 bones, at 10k, 100k and 1M vertices: million vertices
   per second for ``skin`` (float32 and float64), and the ratio to a straightforward numpy version (gather the 4
   matrices of every vertex, weighted sum, apply) timed here. With ``bpy`` importable, also the ratio to Blender's
   Armature modifier on the same mesh, weights and skeleton: a pose change, depsgraph re-evaluation, then reading
   the evaluated positions with ``attributes['position'].data.foreach_get('vector', ...)``.
2. Pose evaluation (``sample`` + ``to_root`` + ``final_poses``) of a 64-bone humanoid-shaped skeleton with 100 keys
   per channel (translation, rotation, scale on every bone): microseconds per character for one character and
   for a crowd of 1000 (one batched call), forward playback (time advancing by 1/60 s per call) and random seek;
   "fused" is ``sample_palette``, the same three jobs run one cache-sized chunk of characters at a time (float64:
   the same bits as the separate jobs); "fused f32" is ``sample_palette(..., dtype=np.float32)``, the float32
   crowd path, with its largest palette error against the float64 jobs printed alongside.
   With ``bpy``, also Blender's ``scene.frame_set`` per character on the same skeleton and keys.

Targets (issue 2): LBS at 1M vertices at least as fast as Blender's Armature modifier; one character under 100 us;
the crowd under 10 us per character in forward playback. The machine is shared, so each figure is the best of
several repeats and every ratio compares timings taken in this run.

Run: ``python benchmarks/bench_core.py [--quick] [--no-blender] [--pose-only]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dragonfly_addon.core import (
    Channel,
    Geometry,
    LoopMode,
    Skeleton,
    Take,
    Track,
    final_poses,
    sample,
    sample_palette,
    skin,
    to_root,
)
from dragonfly_addon.core.transforms import quat_normalize

BONES = 64
KEYS = 100
FPS = 60.0
#: per-vertex weight patterns (the Blender side assigns vertex groups by weight value, so there are few values)
WEIGHT_PATTERNS = np.array([[0.4, 0.3, 0.2, 0.1], [0.7, 0.1, 0.1, 0.1], [0.25, 0.25, 0.25, 0.25],
                            [0.5, 0.25, 0.15, 0.1]])


def race_apart(groups: list[dict], rounds: int, min_seconds: float = 0.0, passes: int = 2) -> dict:
    """:func:`race` within each group, groups in turn (``passes`` times), best per function.

    Blender runs in separate groups: its worker threads keep spinning for a moment after an evaluation, which
    would slow whatever numpy call came right after it.
    """
    best: dict = {}
    for _ in range(passes):
        for group in groups:
            for name, seconds in race(group, rounds, min_seconds / passes).items():
                best[name] = min(best.get(name, float("inf")), seconds)
    return best


def race(functions: dict, rounds: int, min_seconds: float = 0.0) -> dict:
    """Best wall time of each function, calling them round-robin so that all see the same machine load."""
    for function in functions.values():
        function()  # warm-up: plans, caches, thread pool
    best = dict.fromkeys(functions, float("inf"))
    start = time.perf_counter()
    done = 0
    while done < rounds or time.perf_counter() - start < min_seconds:
        for name, function in functions.items():
            t0 = time.perf_counter()
            function()
            best[name] = min(best[name], time.perf_counter() - t0)
        done += 1
    return best


def humanoid_skeleton(seed: int = 1) -> Skeleton:
    """64 bones shaped like a character: spine, head, arms with five three-bone fingers, legs, twist bones."""
    names: list[str] = []
    parents: list[int] = []

    def add(name: str, parent: int) -> int:
        names.append(name)
        parents.append(parent)
        return len(names) - 1

    root = add("root", -1)
    hips = add("hips", root)
    bone = hips
    for i in range(5):
        bone = add(f"spine{i}", bone)
    chest = bone
    neck = add("neck", chest)
    add("head", neck)
    for side in "LR":
        clavicle = add(f"clavicle.{side}", chest)
        upper = add(f"upperarm.{side}", clavicle)
        fore = add(f"forearm.{side}", upper)
        hand = add(f"hand.{side}", fore)
        for finger in range(5):
            bone = hand
            for segment in range(3):
                bone = add(f"finger{finger}.{segment}.{side}", bone)
        add(f"twist.{side}", upper)
    for side in "LR":
        thigh = add(f"thigh.{side}", hips)
        shin = add(f"shin.{side}", thigh)
        foot = add(f"foot.{side}", shin)
        add(f"toe.{side}", foot)
    while len(names) < BONES:
        add(f"face{len(names)}", neck)
    rng = np.random.default_rng(seed)
    offsets = np.zeros((BONES, 3))
    offsets[:, 2] = 0.1 + 0.1 * rng.random(BONES)  # each bone above its parent along z (Blender's bones need length)
    offsets[:, :2] = 0.05 * rng.normal(size=(BONES, 2))
    offsets[0] = 0.0
    return Skeleton(names, np.array(parents), rest_translations=offsets)


def bench_take(skeleton: Skeleton, seed: int = 2) -> Take:
    """100 keys per channel on every bone: small random motion around the rest pose."""
    rng = np.random.default_rng(seed)
    times = np.arange(KEYS) / 30.0
    tracks = []
    for i, name in enumerate(skeleton.names):
        translation = skeleton.rest_translations[i] + 0.01 * rng.normal(size=(KEYS, 3))
        axis_angle = 0.3 * rng.normal(size=(KEYS, 3))
        rotation = quat_normalize(np.concatenate([np.sin(axis_angle / 2), np.ones((KEYS, 1))], axis=1))
        scale = 1.0 + 0.02 * rng.normal(size=(KEYS, 3))
        tracks.append(Track(name, translation=Channel(times, translation), rotation=Channel(times, rotation),
                            scale=Channel(times, scale)))
    return Take("bench", tracks, loop=LoopMode.REPEAT)


def bench_mesh(vertex_count: int, skeleton: Skeleton, seed: int = 3) -> Geometry:
    """Vertices around the bones, four distinct joints each, weights from :data:`WEIGHT_PATTERNS`."""
    rng = np.random.default_rng(seed)
    first = rng.integers(0, BONES, vertex_count)
    stride = rng.integers(1, 21, vertex_count)  # 4 distinct joints: first + k * stride (mod 64), stride < 64 / 3
    joints = (first[:, None] + np.arange(4)[None, :] * stride[:, None]) % BONES
    weights = WEIGHT_PATTERNS[rng.integers(0, len(WEIGHT_PATTERNS), vertex_count)]
    heads = np.linalg.inv(skeleton.inverse_bind)[:, :3, 3]
    positions = heads[first] + 0.05 * rng.normal(size=(vertex_count, 3))
    normals = rng.normal(size=(vertex_count, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return Geometry(positions, np.zeros((0, 3), dtype=np.int64), normals=normals, joints=joints, weights=weights)


def baseline_lbs(palette: np.ndarray, geometry: Geometry, dtype=np.float32):
    """The straightforward numpy LBS: gather four 3x4 matrices per vertex, weighted sum, apply, renormalise."""
    rows = palette[:, :3, :].astype(dtype)
    weights = geometry.weights.astype(dtype)
    blended = (rows[geometry.joints] * weights[:, :, None, None]).sum(axis=1)  # (V, 3, 4)
    positions = np.einsum("vij,vj->vi", blended[:, :, :3], geometry.positions.astype(dtype)) + blended[:, :, 3]
    normals = np.einsum("vij,vj->vi", blended[:, :, :3], geometry.normals.astype(dtype))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return positions, normals


def pose_palette_at(take: Take, skeleton: Skeleton, times) -> np.ndarray:
    """The measured pose evaluation: sample + to_root + final."""
    return final_poses(to_root(sample(take, skeleton, times), skeleton), skeleton.inverse_bind)


# --- Blender ------------------------------------------------------------------------------------------------------

def blender_available() -> bool:
    try:
        import bpy  # noqa: F401
    except ImportError:
        return False
    return True


def blender_armature(skeleton: Skeleton):
    """An armature object with the skeleton's bones (heads at the bind positions, each pointing up 0.05)."""
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    armature = bpy.data.armatures.new("bench")
    arm_object = bpy.data.objects.new("bench", armature)
    bpy.context.scene.collection.objects.link(arm_object)
    bpy.context.view_layer.objects.active = arm_object
    bpy.ops.object.mode_set(mode="EDIT")
    heads = np.linalg.inv(skeleton.inverse_bind)[:, :3, 3]
    for i, name in enumerate(skeleton.names):
        edit_bone = armature.edit_bones.new(name)
        edit_bone.head = heads[i].tolist()
        edit_bone.tail = (heads[i] + [0.0, 0.0, 0.05]).tolist()
        if skeleton.parents[i] >= 0:
            edit_bone.parent = armature.edit_bones[skeleton.names[skeleton.parents[i]]]
    bpy.ops.object.mode_set(mode="OBJECT")
    for pose_bone in arm_object.pose.bones:
        pose_bone.rotation_mode = "QUATERNION"
    return arm_object


def blender_skinning(skeleton: Skeleton, geometry: Geometry):
    """A function doing one Armature-modifier evaluation of ``geometry`` (after a pose change) plus reading the
    evaluated positions back."""
    import bpy

    arm_object = blender_armature(skeleton)
    mesh = bpy.data.meshes.new("bench")
    mesh.vertices.add(geometry.vertex_count)
    mesh.vertices.foreach_set("co", geometry.positions.astype(np.float32).ravel())
    mesh.update()
    mesh_object = bpy.data.objects.new("bench-mesh", mesh)
    bpy.context.scene.collection.objects.link(mesh_object)
    groups = [mesh_object.vertex_groups.new(name=name) for name in skeleton.names]
    for slot in range(4):
        joint = geometry.joints[:, slot]
        weight = geometry.weights[:, slot]
        for value in np.unique(weight):
            chosen = weight == value
            for bone in np.unique(joint[chosen]):
                indices = np.flatnonzero(chosen & (joint == bone))
                groups[bone].add(indices.tolist(), float(value), "REPLACE")
    modifier = mesh_object.modifiers.new("Armature", "ARMATURE")
    modifier.object = arm_object
    modifier.use_vertex_groups = True
    modifier.use_deform_preserve_volume = False
    rng = np.random.default_rng(5)
    for pose_bone in arm_object.pose.bones:
        pose_bone.rotation_quaternion = quat_normalize(np.r_[1.0, 0.2 * rng.normal(size=3)]).tolist()
    depsgraph = bpy.context.evaluated_depsgraph_get()
    buffer = np.empty(geometry.vertex_count * 3, dtype=np.float32)
    bone = arm_object.pose.bones[1]
    state = {"angle": 0.0}

    def evaluate():
        state["angle"] += 0.01
        bone.rotation_quaternion = (np.cos(state["angle"]), np.sin(state["angle"]), 0.0, 0.0)
        depsgraph.update()
        evaluated = mesh_object.evaluated_get(depsgraph).data
        evaluated.attributes["position"].data.foreach_get("vector", buffer)

    evaluate()
    moved = buffer.copy()
    evaluate()
    if np.array_equal(moved, buffer):
        raise RuntimeError("Blender did not re-evaluate the Armature modifier")
    return evaluate


def blender_frame_set(skeleton: Skeleton, take: Take):
    """A function doing one ``scene.frame_set`` (the next frame) of an armature playing ``take`` (same keys)."""
    import bpy

    arm_object = blender_armature(skeleton)
    action = bpy.data.actions.new("bench")
    slot = action.slots.new(id_type="OBJECT", name="bench")
    channelbag = action.layers.new("layer").strips.new(type="KEYFRAME").channelbag(slot, ensure=True)
    for track in take.tracks:
        for prop, channel, order in (("location", track.translation, (0, 1, 2)),
                                     ("rotation_quaternion", track.rotation, (3, 0, 1, 2)),
                                     ("scale", track.scale, (0, 1, 2))):
            for index, component in enumerate(order):
                fcurve = channelbag.fcurves.new(f'pose.bones["{track.bone}"].{prop}', index=index)
                fcurve.keyframe_points.add(len(channel.times))
                co = np.column_stack([channel.times * FPS, channel.values[:, component]]).astype(np.float32)
                fcurve.keyframe_points.foreach_set("co", co.ravel())
                fcurve.keyframe_points.foreach_set("interpolation", np.full(len(co), 1, dtype=np.int32))  # LINEAR
                fcurve.update()
    arm_object.animation_data_create()
    arm_object.animation_data.action = action
    arm_object.animation_data.action_slot = slot
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 0, KEYS
    state = {"frame": 0}

    def next_frame():
        state["frame"] = (state["frame"] + 1) % KEYS
        scene.frame_set(state["frame"])

    return next_frame


# --- the runs -----------------------------------------------------------------------------------------------------

def run_skinning(sizes: list[int], use_blender: bool) -> list[tuple]:
    skeleton = humanoid_skeleton()
    take = bench_take(skeleton)
    palette = pose_palette_at(take, skeleton, 0.5)
    rows = []
    for count in sizes:
        geometry = bench_mesh(count, skeleton)
        functions = {
            "f32": lambda g=geometry: skin(palette, g, dtype=np.float32),
            "f64": lambda g=geometry: skin(palette, g, dtype=np.float64),
            "f32 one thread": lambda g=geometry: skin(palette, g, dtype=np.float32, threads=1),
        }
        # the baseline in its own rounds too: freeing its large temporaries would bill page faults to the next call
        groups = [functions, {"base": lambda g=geometry: baseline_lbs(palette, g)}]
        if use_blender:
            groups.append({"blender": blender_skinning(skeleton, geometry)})
        best = race_apart(groups, rounds=3, min_seconds=3.0)
        expected = baseline_lbs(palette, geometry, np.float64)
        got = skin(palette, geometry)
        error = max(float(np.abs(expected[0] - got[0]).max()), float(np.abs(expected[1] - got[1]).max()))
        rows.append((count, best["base"], best["f32"], best["f64"], best["f32 one thread"], best.get("blender"),
                     error))
    return rows


def run_pose(crowd: int, use_blender: bool) -> dict:
    skeleton = humanoid_skeleton()
    take = bench_take(skeleton)
    rng = np.random.default_rng(7)
    frame = 1.0 / FPS
    state = {"one": 0, "seek": 0, "crowd": 0, "fused": 0, "fused32": 0}
    seeks = rng.random(10_000) * take.duration * 3
    offsets = rng.random(crowd) * take.duration

    def one_forward():
        state["one"] += 1
        pose_palette_at(take, skeleton, state["one"] * frame)

    def one_seek():
        state["seek"] += 1
        pose_palette_at(take, skeleton, seeks[state["seek"] % len(seeks)])

    def crowd_forward():
        state["crowd"] += 1
        pose_palette_at(take, skeleton, offsets + state["crowd"] * frame)

    def crowd_seek():
        pose_palette_at(take, skeleton, rng.random(crowd) * take.duration * 3)

    def fused_forward():
        state["fused"] += 1
        sample_palette(take, skeleton, offsets + state["fused"] * frame)

    def fused_seek():
        sample_palette(take, skeleton, rng.random(crowd) * take.duration * 3)

    def fused32_forward():
        state["fused32"] += 1
        sample_palette(take, skeleton, offsets + state["fused32"] * frame, dtype=np.float32)

    def fused32_seek():
        sample_palette(take, skeleton, rng.random(crowd) * take.duration * 3, dtype=np.float32)

    groups = [{"one forward": one_forward, "one seek": one_seek}]
    if use_blender:
        groups.append({"blender frame_set": blender_frame_set(skeleton, take)})
    results = {name: seconds * 1e6 for name, seconds in race_apart(groups, rounds=300, min_seconds=2.0).items()}
    crowds = {"crowd forward": crowd_forward, "crowd seek": crowd_seek, "crowd forward, fused": fused_forward,
              "crowd seek, fused": fused_seek, "crowd forward, fused f32": fused32_forward,
              "crowd seek, fused f32": fused32_seek}
    results.update({name: seconds * 1e6 / crowd
                    for name, seconds in race(crowds, rounds=20, min_seconds=3.0).items()})
    # accuracy of the fused paths against the separate jobs, over many times (model-space units; bones ~0.15 long)
    times = rng.random(crowd) * take.duration * 3
    reference = pose_palette_at(take, skeleton, times)
    results["fused f64 max |error|"] = float(np.abs(sample_palette(take, skeleton, times) - reference).max())
    results["fused f32 max |error|"] = float(np.abs(sample_palette(take, skeleton, times, dtype=np.float32)
                                                    - reference).max())
    results["model extent"] = float(np.abs(reference[..., :3, 3]).max())
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="10k and 100k vertices only, crowd of 100")
    parser.add_argument("--no-blender", action="store_true", help="skip the Blender comparisons")
    parser.add_argument("--pose-only", action="store_true", help="pose evaluation figures only (no LBS)")
    args = parser.parse_args(argv)
    use_blender = not args.no_blender and blender_available()
    sizes = [10_000, 100_000] if args.quick else [10_000, 100_000, 1_000_000]
    crowd = 100 if args.quick else 1000
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a"
    print(f"numpy {np.__version__}; {os.cpu_count()} CPUs, load average {load} (figures are best of repeats); "
          f"Blender comparison: {'yes' if use_blender else 'no (bpy not importable)'}")
    print()
    if args.pose_only:
        sizes = []
    print("LBS, positions + normals, 4 influences, 64 bones (M vertices/s; ratio = skin f32 / other)")
    header = (f"{'vertices':>9} | {'numpy base':>10} | {'skin f32':>8} | {'skin f64':>8} | {'f32 1 thr':>9} | "
              f"{'Blender':>8} | {'f32/base':>8} | {'f64/base':>8} | {'f32/Blend':>9} | {'f64/Blend':>9} | max err")
    print(header)
    print("-" * len(header))
    for count, base, f32, f64, f32_one, blender, error in run_skinning(sizes, use_blender):
        def rate(seconds, count=count):
            return f"{count / seconds / 1e6:8.1f}" if seconds else f"{'-':>8}"
        ratio_blender = f"{blender / f32:9.2f}" if blender else f"{'-':>9}"
        ratio_blender64 = f"{blender / f64:9.2f}" if blender else f"{'-':>9}"
        print(f"{count:>9} | {count / base / 1e6:10.1f} | {rate(f32)} | {rate(f64)} | {count / f32_one / 1e6:9.1f} | "
              f"{rate(blender)} | {base / f32:8.2f} | {base / f64:8.2f} | {ratio_blender} | {ratio_blender64} | "
              f"{error:.1e}")
    print()
    print(f"Pose evaluation (sample + to_root + final), {BONES} bones, {KEYS} keys per channel (us per character)")
    results = run_pose(crowd, use_blender)
    for name, value in results.items():
        label = name.replace("crowd", f"crowd of {crowd}")
        if "error" in name or "extent" in name:
            print(f"  {label:<36} {value:10.2e}")
        else:
            print(f"  {label:<36} {value:10.1f} us")
    print(f"  crowd forward / fused: {results['crowd forward'] / results['crowd forward, fused']:.2f}x; "
          f"/ fused f32: {results['crowd forward'] / results['crowd forward, fused f32']:.2f}x")
    blender = results.get("blender frame_set")
    if blender:
        print(f"  Blender frame_set / one forward: {blender / results['one forward']:.1f}x; "
              f"/ crowd forward: {blender / results['crowd forward']:.1f}x")
    print("Targets: one character < 100 us; crowd forward < 10 us per character; LBS 1M >= Blender")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
