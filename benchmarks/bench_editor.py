"""Editor speed: one edit operator (rotate one bone at one key-frame, written into the take's action) in Blender.

Scene: a 64-bone armature (a branching tree) with 10 takes (actions) of 250 frames, every bone keyed at every frame
(translation, rotation, scale: 160 000 keys per take), built with the bridge (``io.model.model_to_scene``).
Measured in the same run:

- ``dragonfly.rotate_bone`` called as a script does (``bpy.ops``, with its undo push, the adapter edit, the action
  write and the .blend state write), ms per call, at random bones and key-frames of the active take;
- the same edit without the undo push (what a redo-panel tweak or a panel field costs before Blender's undo step);
- the baseline: re-importing and re-writing the edited action (``io.animation_reader.action_to_take`` +
  ``io.animation.take_to_action`` of the whole take), what an editor without an adapter would do per edit;
- Blender's undo push alone on the same .blend, for reference;
- structural edits (add / delete a key-frame, copy a take: the whole take's action is rewritten) once each;
- ``dragonfly.edit_begin`` (snapshot of the 10 actions) and ``dragonfly.apply`` (all 10 takes) once each.

A ``bpy.ops`` call also updates the view layer after the operator: Blender re-evaluates the edited action (its
copy-on-evaluation copies all its keys), which is the cost of the edit showing in the viewport.

Target (issue 5): an edit under 16 ms (one frame at 60 fps). The machine is shared: each figure is the median of
the repeats, with the best also printed.

Range edits on mocap (issue 15), when the shared CMU clip is there (``../shared/assets/bvh/01_01.bvh``, 120 fps, 31
bones, rotations on every bone and translation on the root), read with the core's BVH reader: one
``dragonfly.rotate_bone`` over a 2-second range (240 keys) with a 0.25 s falloff into a layer, with and without the
undo push, the core's share (``ModelAdapter.rotate`` + the edited bone's layered take, which is all an edit writes
while the layer's range and keys stay put), against re-importing the action.

Run: ``python benchmarks/bench_editor.py [--repeats N] [--bones 64] [--takes 10] [--frames 250]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # small matrices only: BLAS threads just contend

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dragonfly_addon.core import AnimatedModel, Channel, Skeleton, Take, Track
from dragonfly_addon.core.transforms import euler_to_quat


def make_model(bones: int, takes: int, frames: int, fps: float, seed: int = 0) -> AnimatedModel:
    """A branching tree of ``bones`` bones, ``takes`` takes keyed at every one of ``frames`` frames."""
    rng = np.random.default_rng(seed)
    parents = np.array([-1] + [int(rng.integers(max(0, i - 4), i)) for i in range(1, bones)])
    rest_t = np.zeros((bones, 3))
    rest_t[1:, 2] = rng.uniform(0.2, 0.5, bones - 1)
    rest_t[1:, 0] = rng.uniform(-0.1, 0.1, bones - 1)
    skeleton = Skeleton([f"bone{i:02d}" for i in range(bones)], parents, rest_translations=rest_t)
    times = np.arange(frames) / fps
    out = []
    for t in range(takes):
        phase = rng.uniform(0, 2 * np.pi, (bones, 3))
        angles = 0.3 * np.sin(2 * np.pi * times[:, None, None] / times[-1] + phase[None])  # (K, J, 3)
        rotations = euler_to_quat(angles)
        tracks = []
        for j in range(bones):
            translation = rest_t[j] + 0.01 * np.sin(times[:, None] * (1 + j % 3) + np.arange(3))
            scale = 1.0 + 0.05 * np.sin(times[:, None] * 2 + j + np.arange(3))
            tracks.append(Track(skeleton.names[j], translation=Channel(times, translation),
                                rotation=Channel(times, rotations[:, j]), scale=Channel(times, scale)))
        out.append(Take(f"take{t}", tracks))
    return AnimatedModel(skeleton=skeleton, takes=out, name="Bench")


def timed(function, repeats: int) -> list[float]:
    result = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        result.append(time.perf_counter() - start)
    return result


def describe(label: str, seconds: list[float]) -> float:
    median = statistics.median(seconds)
    print(f"  {label:<58} {median * 1e3:9.2f} ms  (best {min(seconds) * 1e3:.2f} ms, n={len(seconds)})")
    return median


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--bones", type=int, default=64)
    parser.add_argument("--takes", type=int, default=10)
    parser.add_argument("--frames", type=int, default=250)
    args = parser.parse_args()
    try:
        import bpy
    except ImportError:
        print("bench_editor: needs the bpy module (Blender as a Python module); skipped")
        return

    import dragonfly_addon
    from dragonfly_addon.io import editor_store
    from dragonfly_addon.io.animation import take_to_action
    from dragonfly_addon.io.animation_reader import action_to_take
    from dragonfly_addon.io.model import model_to_scene

    bpy.ops.wm.read_factory_settings(use_empty=True)
    dragonfly_addon.register()
    context = bpy.context
    fps = context.scene.render.fps / context.scene.render.fps_base
    model = make_model(args.bones, args.takes, args.frames, fps)
    started = time.perf_counter()
    armature = model_to_scene(context, model, slerp_tolerance=None)
    build = time.perf_counter() - started
    context.view_layer.objects.active = armature
    keys = args.bones * 10 * args.frames
    print(f"bench_editor: {args.bones} bones, {args.takes} takes x {args.frames} frames "
          f"({keys} keys per take), scene built in {build:.2f}s")
    bpy.ops.ed.undo_push(message="built")

    begin = timed(lambda: bpy.ops.dragonfly.edit_begin("EXEC_DEFAULT", True), 1)
    adapter = editor_store.load_adapter(armature)
    take = adapter.active_take
    key_times = adapter.key_times(take)
    rng = np.random.default_rng(1)
    names = adapter.skeleton.names

    def edit_args():
        return {"bone": names[int(rng.integers(len(names)))], "time": float(key_times[rng.integers(len(key_times))]),
                "rotation": tuple(rng.uniform(-0.5, 0.5, 3))}

    with_undo = timed(lambda: bpy.ops.dragonfly.rotate_bone("EXEC_DEFAULT", True, **edit_args()), args.repeats)
    without_undo = timed(lambda: bpy.ops.dragonfly.rotate_bone("EXEC_DEFAULT", False, **edit_args()), args.repeats)

    def direct():
        editor_store.transform_bone(bpy.data.objects[armature.name], "rotate", edit_args()["rotation"], take="",
                                    bone=edit_args()["bone"], time=float(key_times[3]))
    plain = timed(direct, args.repeats)

    obj = bpy.data.objects[armature.name]
    action = bpy.data.actions[take]
    skeleton = adapter.skeleton

    def reimport():
        core_take = action_to_take(obj, action, skeleton, fps)
        take_to_action(obj, core_take, skeleton, fps, action=action, slerp_tolerance=None)
    baseline = timed(reimport, max(3, args.repeats // 5))
    undo_alone = timed(lambda: bpy.ops.ed.undo_push(message="bench"), max(3, args.repeats // 2))
    middle = float(0.5 * (key_times[10] + key_times[11]))
    add_key = timed(lambda: editor_store.add_keyframe(bpy.data.objects[armature.name], take="", time=middle), 1)
    delete_key = timed(lambda: editor_store.delete_keyframe(bpy.data.objects[armature.name], take="", time=middle),
                       1)
    copy_take = timed(lambda: editor_store.create_take(bpy.data.objects[armature.name]), 1)
    apply_all = timed(lambda: bpy.ops.dragonfly.apply("EXEC_DEFAULT", False), 1)

    print("per edit (rotate one bone at one key-frame and write the take's action):")
    edit = describe("dragonfly.rotate_bone via bpy.ops, undo step pushed", with_undo)
    describe("dragonfly.rotate_bone via bpy.ops, no undo push", without_undo)
    describe("editor_store.transform_bone (the operator's work)", plain)
    work = statistics.median(plain)
    base = describe("baseline: action_to_take + take_to_action of the take", baseline)
    undo = describe("Blender's undo push alone (ed.undo_push, memfile of this .blend)", undo_alone)
    print(f"  speed-up over the baseline: {base / work:.0f}x (operator's work), {base / edit:.1f}x (bpy.ops call "
          "with undo)")
    print(f"  target < 16 ms: the operator's work {'meets' if work < 0.016 else 'misses'} it ({work * 1e3:.1f} ms); "
          f"a bpy.ops call adds Blender's view-layer update (re-evaluating the edited action) and, with undo, "
          f"its memfile push ({undo * 1e3:.0f} ms "
          "here, the same for any undoable operator on this .blend)")
    print("structural edits (the whole take is rewritten; the operator's work):")
    describe("add a key-frame", add_key)
    describe("delete a key-frame", delete_key)
    describe("copy a take (action copied, then written)", copy_take)
    print("once:")
    describe(f"dragonfly.edit_begin ({args.takes} actions)", begin)
    describe(f"dragonfly.apply ({args.takes} takes)", apply_all)
    dragonfly_addon.unregister()
    mocap_range_edit(args.repeats)


def _mocap_only() -> None:
    mocap_range_edit(int(sys.argv[sys.argv.index("--mocap-only") + 1]))


def mocap_range_edit(repeats: int) -> None:
    """A range edit over 2 seconds of a 120 fps, 31-bone CMU take (see the module docstring)."""
    import bpy

    import dragonfly_addon
    from dragonfly_addon.io import editor_store
    from dragonfly_addon.io.animation import SLERP_TOLERANCE, take_to_action
    from dragonfly_addon.io.animation_reader import action_to_take

    clip = Path(__file__).resolve().parents[1] / ".." / "shared" / "assets" / "bvh" / "01_01.bvh"
    if not clip.exists():
        print(f"range edit on mocap: {clip} not found; skipped")
        return
    bpy.ops.wm.read_factory_settings(use_empty=True)
    dragonfly_addon.register()
    context = bpy.context
    context.scene.render.fps, context.scene.render.fps_base = 120, 1.0  # the clip's rate: a key on every frame
    # The core's BVH reader, not Blender's add-on: the add-on keys Euler curves, which edit_begin bakes and reduces
    # per channel, so channels come back keyed at slightly different times (their union was 55 729 key-frames, 241
    # of them within 0.12 s). The core reader gives the clip as users' mocap is: 120 fps, a quaternion key per
    # frame on every bone, translation on the root.
    from dragonfly_addon.core.formats import read_model
    from dragonfly_addon.io.model import model_to_scene
    armature = model_to_scene(context, read_model(clip))
    context.view_layer.objects.active = armature
    bpy.ops.ed.undo_push(message="imported")
    bpy.ops.dragonfly.edit_begin("EXEC_DEFAULT", True)
    adapter = editor_store.load_adapter(armature)
    take = adapter.active_take
    times = adapter.key_times(take)
    fps = armature.dragonfly.fps
    names = adapter.skeleton.names
    rng = np.random.default_rng(2)
    first = int(len(times) * 0.2)
    last = first + round(2.0 * fps)
    print(f"range edit on mocap: {clip.name}, {len(names)} bones, {len(times)} keys at {fps:g} fps; "
          f"range [{times[first]:.3f}s, {times[last]:.3f}s] ({last - first + 1} keys), falloff 0.25 s")

    def edit_args():
        return {"bone": names[int(rng.integers(1, len(names)))], "time": float(times[(first + last) // 2]),
                "rotation": tuple(rng.uniform(-0.3, 0.3, 3)), "range_start": float(times[first]),
                "range_end": float(times[last]), "falloff": 0.25}

    with_undo = timed(lambda: bpy.ops.dragonfly.rotate_bone("EXEC_DEFAULT", True, **edit_args()), repeats)
    without_undo = timed(lambda: bpy.ops.dragonfly.rotate_bone("EXEC_DEFAULT", False, **edit_args()), repeats)
    adapter = editor_store.load_adapter(bpy.data.objects[armature.name])

    def core():
        a = edit_args()
        adapter.rotate(take, a["bone"], a["time"], a["rotation"], range_start=a["range_start"],
                       range_end=a["range_end"], falloff=a["falloff"])
        adapter.playing_take(take, bones=[a["bone"]])  # what the edit writes: the edited bone's layered curves
    core_only = timed(core, repeats)
    obj = bpy.data.objects[armature.name]
    action = bpy.data.actions[take]

    def reimport():
        core_take = action_to_take(obj, action, adapter.skeleton, fps)
        take_to_action(obj, core_take, adapter.skeleton, fps, action=action, slerp_tolerance=SLERP_TOLERANCE)
    baseline = timed(reimport, max(3, repeats // 5))
    edit = describe("range edit via bpy.ops, undo step pushed", with_undo)
    quiet = describe("range edit via bpy.ops, no undo push", without_undo)
    work = describe("core: ModelAdapter.rotate (range) + the bone's layered take", core_only)
    base = describe("baseline: action_to_take + take_to_action of the take", baseline)
    print(f"  undo push share {edit - quiet:.4f} s; speed-up over re-importing: {base / quiet:.1f}x (no undo), "
          f"{base / edit:.1f}x (with undo); core share {work / quiet:.0%} of an edit")
    dragonfly_addon.unregister()


if __name__ == "__main__":
    _mocap_only() if "--mocap-only" in sys.argv else main()
