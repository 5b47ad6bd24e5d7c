"""Retargeting a minute of 120 fps mocap (7200 frames, rotations on every bone, translation on the root): seconds
per take, and the parts (bone mapping, retarget, retarget with foot IK, root-motion extraction).

Source: CMU 01_01 (31 joints, T-pose rest) looped to 60 s; target: CMU 131_01's skeleton (A-pose arms, other names
and proportions). Medians of ``--repeat`` calls, the variants called round-robin. Also prints the foot-sliding
figure (target foot speed while the source foot is planted) without and with foot IK.

Run: ``python benchmarks/bench_retarget.py [--repeat 5] [--seconds 60]``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dragonfly_addon.core import Channel, Interpolation, LoopMode, Take, Track, sample
from dragonfly_addon.core.formats.bvh import read_bvh
from dragonfly_addon.core.offline import bone_map, extract_root_motion, retarget
from dragonfly_addon.core.offline.retarget import foot_sliding

ASSETS = ROOT / ".." / "shared" / "assets" / "bvh"


def minute_of_mocap(model, seconds: float) -> Take:
    skeleton, take = model.skeleton, model.takes[0]
    looped = Take(take.name, take.tracks, loop=LoopMode.REPEAT)
    times = np.arange(round(seconds * 120)) / 120.0
    pose = sample(looped, skeleton, times)
    tracks = [Track(name, rotation=Channel(times, pose.rotations[:, i], Interpolation.LINEAR)) for i, name in
              enumerate(skeleton.names)]
    tracks[0].translation = Channel(times, pose.translations[:, 0], Interpolation.LINEAR)
    return Take("minute", tracks)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--seconds", type=float, default=60.0)
    args = parser.parse_args()
    if not (ASSETS / "01_01.bvh").exists():
        sys.exit(f"{ASSETS} is absent")
    source_model, target_model = read_bvh(ASSETS / "01_01.bvh"), read_bvh(ASSETS / "131_01.bvh")
    source, target = source_model.skeleton, target_model.skeleton
    take = minute_of_mocap(source_model, args.seconds)
    found = bone_map(source, target)
    variants = {
        "bone_map": lambda: bone_map(source, target),
        "retarget": lambda: retarget(take, source, target, found),
        "retarget + foot IK": lambda: retarget(take, source, target, found, foot_ik=True),
        "extract_root_motion": lambda: extract_root_motion(take, source, "Hips", up="y"),
    }
    timings = {name: [] for name in variants}
    for _ in range(args.repeat):
        for name, run in variants.items():
            start = time.perf_counter()
            run()
            timings[name].append(time.perf_counter() - start)
    frames = len(take.tracks[0].rotation.times)
    print(f"{frames} frames ({args.seconds:g} s at 120 fps), {source.bone_count} -> {target.bone_count} bones, "
          f"{len(found.mapping)} mapped; median of {args.repeat}, round-robin")
    for name, values in timings.items():
        print(f"  {name:22s} {statistics.median(values):8.4f} s")
    feet = {"LeftAnkle": "LeftFoot", "RightAnkle": "RightFoot"}
    clip = source_model.takes[0]
    for label, ik in (("without foot IK", False), ("with foot IK", True)):
        out = retarget(clip, source, target, found, foot_ik=ik)
        slide = foot_sliding(clip, source, out, target, feet, contact_speed=0.02)
        print(f"  foot sliding {label:16s} " + ", ".join(f"{k} {v:.3f} u/s" for k, v in slide.items()))
    own = foot_sliding(clip, source, clip, source, {v: v for v in feet.values()}, contact_speed=0.02)
    print("  source's own slide            " + ", ".join(f"{k} {v:.3f} u/s" for k, v in own.items()))


if __name__ == "__main__":
    main()
