"""Core speed against Blender, measured in one process: LBS and pose evaluation, numpy path and numba path.

Trustworthy figures (``docs`` and ``/work/shared/STYLE.md`` "Benchmarks that can be trusted"):

- every figure is the **median** of many calls; the variants of a table are called **round-robin** so they see
  the same machine load (Blender's calls go in their own rounds, alternated with ours many times: its worker
  threads spin for a moment after an evaluation and would slow the call right after it);
- **like for like**: Dragonfly positions vs Blender positions, Dragonfly positions + normals vs Blender reading
  the evaluated normals too, and the strict ratio (Dragonfly positions + normals vs Blender positions only);
- **data shaped like users' data**: besides a take keyed on every channel of every bone, a mocap-layout take
  (rotation on every bone, translation on the root only, no scale) built from the real CMU file
  ``01_01.bvh`` (its rotation curves spread over the 64 bones), and that real file's own 31-bone take;
- **the baseline at its best**: Blender's mesh is saved to a .blend and read back, so its vertex weights are in
  vertex order as in any mesh a user opens.

LBS: 4 influences, 64 bones, at 10k, 100k and 1M vertices. Pose: ``sample_palette`` (sample + to-root +
palette in one call) for one character and a crowd of 1000 characters (one batched call), forward playback
(time advancing 1/60 s per call) and random seek; Blender's ``scene.frame_set`` on the same skeleton and keys.

Each Dragonfly figure is given for the numpy path and, when numba is importable, the numba path
(:mod:`dragonfly_addon.core.kernels`); the first-call compile time and the cached start of the kernels are
printed too (``--no-blender``, ``--quick`` for a short run).

Run: ``python benchmarks/bench_core.py [--quick] [--no-blender] [--pose-only] [--lbs-only]``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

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
from dragonfly_addon.core.formats.bvh import read_bvh
from dragonfly_addon.core.transforms import quat_normalize

try:
    from dragonfly_addon.core import kernels
except ImportError:  # before the kernels existed: numpy figures only
    kernels = None

BONES = 64
KEYS = 100
FPS = 60.0
BVH = Path(os.environ.get("DRAGONFLY_ASSETS", "/work/shared/assets")) / "bvh" / "01_01.bvh"
#: per-vertex weight patterns (the Blender side assigns vertex groups by weight value, so there are few values)
WEIGHT_PATTERNS = np.array([[0.4, 0.3, 0.2, 0.1], [0.7, 0.1, 0.1, 0.1], [0.25, 0.25, 0.25, 0.25],
                            [0.5, 0.25, 0.15, 0.1]])


def paths() -> dict:
    """The code paths to measure: name -> context manager factory."""
    result = {"numpy": (lambda: kernels.numpy_only()) if kernels else contextlib.nullcontext}
    if kernels is not None and kernels.available():
        result["numba"] = contextlib.nullcontext
    return result


def with_path(path_context, function):
    def call():
        with path_context():
            function()
    return call


def race(groups: list[dict], rounds: int, min_seconds: float = 0.0, passes: int = 4) -> dict:
    """Median wall time of each function. Within a group functions are called round-robin; groups take turns
    (``passes`` times), so a group on its own (Blender) still sees the same load as the others."""
    samples: dict = {}
    for group in groups:
        for function in group.values():
            function()  # warm-up: plans, caches, thread pool, compiled kernels
    for _ in range(passes):
        for group in groups:
            start = time.perf_counter()
            done = 0
            while done < max(1, rounds // passes) or time.perf_counter() - start < min_seconds / passes:
                for name, function in group.items():
                    t0 = time.perf_counter()
                    function()
                    samples.setdefault(name, []).append(time.perf_counter() - t0)
                done += 1
    return {name: statistics.median(values) for name, values in samples.items()}


# --- data ---------------------------------------------------------------------------------------------------------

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


def keyed_take(skeleton: Skeleton, seed: int = 2) -> Take:
    """100 keys on every channel of every bone (translation, rotation, scale): small random motion."""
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
    return Take("keyed", tracks, loop=LoopMode.REPEAT)


def mocap_take(skeleton: Skeleton) -> Take:
    """The mocap layout with real motion: 100 keys at 30 fps of ``01_01.bvh`` (every 4th of its 120 fps frames),
    bone i playing that file's bone i mod 31 rotation curve, the root its root translation; no scale keys."""
    source = read_bvh(BVH).takes[0]
    times = np.arange(KEYS) / 30.0
    frames = slice(0, 4 * KEYS, 4)
    tracks = []
    for i, name in enumerate(skeleton.names):
        real = source.tracks[i % len(source.tracks)]
        translation = None
        if i == 0:
            moved = source.tracks[0].translation.values[frames]
            translation = Channel(times, 0.01 * (moved - moved[0]))
        tracks.append(Track(name, rotation=Channel(times, real.rotation.values[frames]), translation=translation))
    return Take("mocap", tracks, loop=LoopMode.REPEAT)


def bench_mesh(vertex_count: int, skeleton: Skeleton, normals: bool = True, seed: int = 3) -> Geometry:
    """Vertices around the bones, four distinct joints each, weights from :data:`WEIGHT_PATTERNS`."""
    rng = np.random.default_rng(seed)
    first = rng.integers(0, BONES, vertex_count)
    stride = rng.integers(1, 21, vertex_count)  # 4 distinct joints: first + k * stride (mod 64), stride < 64 / 3
    joints = (first[:, None] + np.arange(4)[None, :] * stride[:, None]) % BONES
    weights = WEIGHT_PATTERNS[rng.integers(0, len(WEIGHT_PATTERNS), vertex_count)]
    heads = np.linalg.inv(skeleton.inverse_bind)[:, :3, 3]
    positions = heads[first] + 0.05 * rng.normal(size=(vertex_count, 3))
    vertex_normals = rng.normal(size=(vertex_count, 3))
    vertex_normals /= np.linalg.norm(vertex_normals, axis=1, keepdims=True)
    return Geometry(positions, np.zeros((0, 3), dtype=np.int64), normals=vertex_normals if normals else None,
                    joints=joints, weights=weights)


def palette_jobs(take: Take, skeleton: Skeleton, times) -> np.ndarray:
    """The separate jobs sample + to_root + final (the reference of the fused ``sample_palette``)."""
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


def blender_skinning(skeleton: Skeleton, geometry: Geometry) -> dict:
    """Two functions, each one Armature-modifier evaluation of ``geometry`` after a pose change: "positions" reads
    the evaluated positions back, "positions + normals" the evaluated vertex normals too.

    The mesh is written to a .blend and read back first, so its vertex weights sit in vertex order as in any
    mesh a user opens (weights added group by group are scattered in memory: about 1.3x slower to deform).
    """
    import bpy

    arm_object = blender_armature(skeleton)
    mesh = bpy.data.meshes.new("bench")
    mesh.vertices.add(geometry.vertex_count)
    mesh.vertices.foreach_set("co", geometry.positions.astype(np.float32).ravel())
    # faces, so that the evaluated normals are face-based like a real mesh's: a strip of quads over the vertices
    # (v, v + 1, v + 3, v + 2): about one quad per vertex, as a quad-dominant character mesh has
    quads = np.arange(geometry.vertex_count - 3)[:, None] + np.array([0, 1, 3, 2])
    mesh.loops.add(quads.size)
    mesh.polygons.add(len(quads))
    mesh.loops.foreach_set("vertex_index", quads.ravel().astype(np.int32))
    mesh.polygons.foreach_set("loop_start", np.arange(0, quads.size, 4, dtype=np.int32))
    mesh.update(calc_edges=True)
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
    with tempfile.TemporaryDirectory() as folder:
        path = str(Path(folder) / "bench.blend")
        bpy.ops.wm.save_as_mainfile(filepath=path)
        bpy.ops.wm.open_mainfile(filepath=path)
    arm_object = bpy.data.objects["bench"]
    mesh_object = bpy.data.objects["bench-mesh"]
    depsgraph = bpy.context.evaluated_depsgraph_get()
    positions = np.empty(geometry.vertex_count * 3, dtype=np.float32)
    normals = np.empty(geometry.vertex_count * 3, dtype=np.float32)
    bone = arm_object.pose.bones[1]
    state = {"angle": 0.0}

    def evaluate(with_normals: bool) -> None:
        state["angle"] += 0.01
        bone.rotation_quaternion = (np.cos(state["angle"]), np.sin(state["angle"]), 0.0, 0.0)
        depsgraph.update()
        evaluated = mesh_object.evaluated_get(depsgraph).data
        evaluated.attributes["position"].data.foreach_get("vector", positions)
        if with_normals:
            evaluated.vertex_normals.foreach_get("vector", normals)

    evaluate(True)
    moved = positions.copy()
    evaluate(True)
    if np.array_equal(moved, positions) or not np.isfinite(normals).all():
        raise RuntimeError("Blender did not re-evaluate the Armature modifier")
    return {"Blender P": lambda: evaluate(False), "Blender P+N": lambda: evaluate(True)}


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
            if channel is None:
                continue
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
    frames = round(take.duration * FPS)
    scene.frame_start, scene.frame_end = 0, frames
    state = {"frame": 0}

    def next_frame():
        state["frame"] = (state["frame"] + 1) % frames
        scene.frame_set(state["frame"])

    return next_frame


# --- the runs -----------------------------------------------------------------------------------------------------

def run_skinning(sizes: list[int], use_blender: bool, seconds: float) -> list[dict]:
    skeleton = humanoid_skeleton()
    palette = palette_jobs(keyed_take(skeleton), skeleton, 0.5)
    rows = []
    for count in sizes:
        geometry = bench_mesh(count, skeleton)
        bare = bench_mesh(count, skeleton, normals=False)
        ours = {}
        for path, context in paths().items():
            ours[f"{path} f32 P+N"] = with_path(context, lambda g=geometry: skin(palette, g, dtype=np.float32))
            ours[f"{path} f32 P"] = with_path(context, lambda g=bare: skin(palette, g, dtype=np.float32))
            ours[f"{path} f64 P+N"] = with_path(context, lambda g=geometry: skin(palette, g, dtype=np.float64))
        # the memory-bandwidth limit: a numpy copy moving as many bytes as float32 P+N does (read + write)
        source = np.ones(count * LBS_BYTES_PER_VERTEX // 8, dtype=np.float32)
        target = np.empty_like(source)
        ours["copy, same bytes"] = lambda t=target, s=source: np.copyto(t, s)
        groups = [ours]
        if use_blender:
            groups.append(blender_skinning(skeleton, geometry))
        row = {"vertices": count, **race(groups, rounds=12, min_seconds=seconds)}
        if "numba f32 P+N" in ours:
            with kernels.numpy_only():
                reference = skin(palette, geometry, dtype=np.float64)
            got = skin(palette, geometry, dtype=np.float64)
            row["numba err"] = max(float(np.abs(reference[i] - got[i]).max()) for i in (0, 1))
        rows.append(row)
    return rows


#: bytes float32 LBS with normals moves per vertex at the least: positions, normals, four uint16 joints, four
#: float32 weights, the unweighted flag in; positions and normals out
LBS_BYTES_PER_VERTEX = 12 + 12 + 8 + 16 + 1 + 24


def pose_functions(take: Take, skeleton: Skeleton, crowd: int) -> tuple[dict, dict]:
    """One-character and crowd functions of every path for ``take``."""
    rng = np.random.default_rng(7)
    frame = 1.0 / FPS
    seeks = rng.random(10_000) * take.duration * 3
    offsets = rng.random(crowd) * take.duration
    ones, crowds = {}, {}
    for path, context in paths().items():
        state = {"one": 0, "seek": 0, "crowd": 0, "crowd32": 0}

        def one_forward(state=state):
            state["one"] += 1
            sample_palette(take, skeleton, state["one"] * frame)

        def one_seek(state=state):
            state["seek"] += 1
            sample_palette(take, skeleton, seeks[state["seek"] % len(seeks)])

        def one_jobs(state=state):
            state["one"] += 1
            palette_jobs(take, skeleton, state["one"] * frame)

        def crowd_forward(state=state, dtype=np.float64, key="crowd"):
            state[key] += 1
            sample_palette(take, skeleton, offsets + state[key] * frame, dtype=dtype)

        def crowd_seek(dtype=np.float64):
            sample_palette(take, skeleton, rng.random(crowd) * take.duration * 3, dtype=dtype)

        ones.update({f"{path} one forward": with_path(context, one_forward),
                     f"{path} one seek": with_path(context, one_seek),
                     f"{path} one, separate jobs": with_path(context, one_jobs)})
        crowds.update({f"{path} crowd forward f64": with_path(context, crowd_forward),
                       f"{path} crowd seek f64": with_path(context, crowd_seek),
                       f"{path} crowd forward f32": with_path(
                           context, lambda f=crowd_forward: f(dtype=np.float32, key="crowd32")),
                       f"{path} crowd seek f32": with_path(context, lambda f=crowd_seek: f(dtype=np.float32))})
    return ones, crowds


def run_pose(takes: dict, crowd: int, use_blender: bool, seconds: float) -> dict:
    results = {}
    for label, (take, skeleton) in takes.items():
        ones, crowds = pose_functions(take, skeleton, crowd)
        groups = [ones]
        if use_blender:
            groups.append({"Blender frame_set": blender_frame_set(skeleton, take)})
        figures = {name: value * 1e6 for name, value in race(groups, rounds=400, min_seconds=seconds).items()}
        figures.update({name: value * 1e6 / crowd
                        for name, value in race([crowds], rounds=16, min_seconds=seconds).items()})
        # accuracy of each path against the numpy path's separate float64 jobs (model-space units)
        times = np.random.default_rng(8).random(crowd) * take.duration * 3
        with (kernels.numpy_only() if kernels else contextlib.nullcontext()):
            reference = palette_jobs(take, skeleton, times)
        for path, context in paths().items():
            with context():
                for dtype in (np.float64, np.float32):
                    error = np.abs(sample_palette(take, skeleton, times, dtype=dtype) - reference).max()
                    figures[f"{path} crowd {np.dtype(dtype).name} max |error|"] = float(error)
        figures["model extent"] = float(np.abs(reference[..., :3, 3]).max())
        results[label] = figures
    return results


#: one public call per compiled job, each run in a fresh Python: (label, setup, the timed call). Small inputs take
#: the serial drivers, the large ones the parallel drivers, as in use.
START_JOBS = [
    ("LBS f32 P+N, 20k vertices (threads)", "g = bench_mesh(20_000, sk); pal = palette_jobs(tk, sk, 0.5)",
     "skin(pal, g, dtype=np.float32)"),
    ("LBS f64 P+N, 1k vertices (serial)", "g = bench_mesh(1000, sk); pal = palette_jobs(tk, sk, 0.5)",
     "skin(pal, g, dtype=np.float64)"),
    ("dual quaternions, 1k vertices (serial)", "g = bench_mesh(1000, sk); pal = palette_jobs(tk, sk, 0.5)",
     "skin(pal, g, method='dual_quaternion')"),
    ("sample, one character (serial)", "", "sample(tk, sk, 0.5)"),
    ("to_root of a local pose (serial)", "pose = sample(tk, sk, 0.5)", "to_root(pose, sk)"),
    ("sample_palette, one character (serial)", "", "sample_palette(tk, sk, 0.5)"),
    ("sample_palette, 1000 characters (threads)", "t = np.linspace(0, 3, 1000)",
     "sample_palette(tk, sk, t, dtype=np.float32)"),
]


def kernel_start_times(quick: bool = False) -> list[tuple[str, float, float]]:
    """Per job: the first call's time with an empty numba cache (compile) and in a later Python with that cache
    (load), each in a fresh Python; ``import numba`` itself is timed on its own (it is paid once per process)."""
    if kernels is None or not kernels.available():
        return []
    prelude = (f"import sys, time\nsys.path[:0] = [{str(ROOT)!r}, {str(Path(__file__).parent)!r}]\n"
               "from bench_core import *\nsk = humanoid_skeleton()\ntk = mocap_take(sk)\n")
    jobs = [("import numba (once per process)", "", "kernels.available()")] + START_JOBS
    rows = []
    for index, (label, setup, call) in enumerate(jobs[:3] if quick else jobs):
        # the numpy path builds the inputs (no kernel compiled before the timed call); numba is imported first
        script = (prelude + f"with kernels.numpy_only():\n    {setup or 'pass'}\n" + ("kernels.available()\n" if index else "")
                  + f"t0 = time.perf_counter()\n{call}\nprint(time.perf_counter() - t0)\n")
        with tempfile.TemporaryDirectory() as cache:
            env = dict(os.environ, NUMBA_CACHE_DIR=cache, PYTHONPATH=str(ROOT))
            env.pop("DRAGONFLY_NUMBA", None)
            times = []
            for _ in range(2):
                out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True,
                                     check=True)
                times.append(float(out.stdout.split()[-1]))
        rows.append((label, *times))
    return rows


def print_start_times(rows: list) -> None:
    if not rows:
        return
    print("numba kernels: first call with an empty cache (compile) and in a later process (load from the cache), s")
    print(f"| {'job':<46} | {'compile':>8} | {'cached':>8} |")
    print(f"|{'-' * 48}|{'-' * 10}|{'-' * 10}|")
    for label, first, cached in rows:
        print(f"| {label:<46} | {first:8.2f} | {cached:8.2f} |")
    print()


def print_skinning(rows: list[dict]) -> None:
    names = [name for name in rows[0] if name not in ("vertices", "numba err", "copy, same bytes")]
    print("LBS, 4 influences, 64 bones: median ms per call (P = positions, P+N = positions + normals)")
    header = f"| {'vertices':>9} | " + " | ".join(f"{name:>13}" for name in names) + " |"
    print(header)
    print("|" + "|".join("-" * len(cell) for cell in header.split("|")[1:-1]) + "|")
    for row in rows:
        print(f"| {row['vertices']:>9} | " + " | ".join(f"{row[name] * 1e3:13.2f}" for name in names) + " |")
    print()
    print("LBS speed-ups over Blender (Blender time / ours; >1 is faster) and throughput")
    for row in rows:
        blender_p, blender_pn = row.get("Blender P"), row.get("Blender P+N")
        for path in paths():
            pn, p = row[f"{path} f32 P+N"], row[f"{path} f32 P"]
            text = f"  {row['vertices']:>9} {path:<6} f32: {row['vertices'] / pn / 1e6:7.1f} M vertices/s P+N"
            if blender_p:
                text += (f"; P vs Blender P {blender_p / p:5.2f}x; P+N vs Blender P+N {blender_pn / pn:5.2f}x; "
                         f"strict P+N vs Blender P {blender_p / pn:5.2f}x")
            print(text)
        copy = row["copy, same bytes"]
        best = min(row[f"{path} f32 P+N"] for path in paths())
        print(f"  {row['vertices']:>9} memory: f32 P+N moves at least {LBS_BYTES_PER_VERTEX} B/vertex, "
              f"{row['vertices'] * LBS_BYTES_PER_VERTEX / best / 1e9:5.1f} GB/s at the fastest path; a numpy copy "
              f"of as many bytes {row['vertices'] * LBS_BYTES_PER_VERTEX / copy / 1e9:5.1f} GB/s "
              f"({row['vertices'] / copy / 1e6:6.1f} M vertices/s if skinning were only that traffic)")
        if "numba err" in row:
            print(f"  {row['vertices']:>9} numba vs numpy float64 max |difference| {row['numba err']:.1e}")
    print()


def print_pose(results: dict, crowd: int) -> None:
    for label, figures in results.items():
        print(f"Pose: sample_palette, {label} (us per character; crowd of {crowd} in one call)")
        rows = ["one forward", "one seek", "one, separate jobs", "crowd forward f64", "crowd seek f64",
                "crowd forward f32", "crowd seek f32"]
        header = f"| {'job':<20} | " + " | ".join(f"{path:>8}" for path in paths()) + " | Blender frame_set |"
        print(header)
        print("|" + "|".join("-" * len(cell) for cell in header.split("|")[1:-1]) + "|")
        blender = figures.get("Blender frame_set")
        for row in rows:
            cells = " | ".join(f"{figures[f'{path} {row}']:8.2f}" for path in paths())
            side = f"{blender:17.1f}" if blender and row in ("one forward", "crowd forward f64") else f"{'-':>17}"
            print(f"| {row:<20} | {cells} | {side} |")
        errors = ", ".join(f"{name} {value:.1e}" for name, value in figures.items() if "error" in name)
        print(f"  accuracy against the numpy float64 jobs: {errors} (model extent {figures['model extent']:.2f})")
        print()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="10k and 100k vertices only, crowd of 100, short runs")
    parser.add_argument("--no-blender", action="store_true", help="skip the Blender comparisons")
    parser.add_argument("--pose-only", action="store_true", help="pose evaluation figures only (no LBS)")
    parser.add_argument("--lbs-only", action="store_true", help="LBS figures only (no pose)")
    parser.add_argument("--no-compile", action="store_true", help="skip the kernels' compile / cached-load times")
    parser.add_argument("--compile-only", action="store_true", help="only the kernels' compile / cached-load times")
    args = parser.parse_args(argv)
    use_blender = not args.no_blender and blender_available()
    sizes = [10_000, 100_000] if args.quick else [10_000, 100_000, 1_000_000]
    crowd = 100 if args.quick else 1000
    seconds = 1.0 if args.quick else 4.0
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a"
    active = kernels.active() if kernels else "numpy (no kernels module)"
    print(f"numpy {np.__version__}; kernels: {active}; {os.cpu_count()} CPUs, load average {load}; medians of "
          f"round-robin calls; Blender: {'yes' if use_blender else 'no (bpy not importable or --no-blender)'}")
    if not args.no_compile:
        print_start_times(kernel_start_times(args.quick))
    if args.compile_only:
        return 0
    if not args.pose_only:
        print_skinning(run_skinning(sizes, use_blender, seconds))
    if not args.lbs_only:
        skeleton = humanoid_skeleton()
        real = read_bvh(BVH)
        takes = {f"{BONES} bones, {KEYS} keys, every channel keyed": (keyed_take(skeleton), skeleton),
                 f"{BONES} bones, {KEYS} keys, mocap layout (01_01.bvh curves)": (mocap_take(skeleton), skeleton),
                 f"01_01.bvh itself ({real.skeleton.bone_count} bones, {len(real.takes[0].tracks[0].rotation.times)} "
                 f"keys)": (real.takes[0], real.skeleton)}
        print_pose(run_pose(takes, crowd, use_blender, seconds), crowd)
    print("Goals (issue 13): LBS 1M P+N >= 3x Blender P and >= 150 M vertices/s; one character <= 20 us; crowd "
          "forward <= 3 us/character; crowd seek <= 5 us/character (mocap layout)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
