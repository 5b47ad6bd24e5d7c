"""ACL itself (nfrechette/acl) on the same CMU clips and protocol as ``bench_compress_acl.py``, beside ``compress``.

``bench_compress_acl.py`` compares ``core.compress`` with ACL's published CMU ratio, an average over the whole CMU
database; this runs the real ACL codec on the same two clips, the same way: 24 fps (every 5th BVH frame,
``at_24_fps``), raw = 40 bytes per bone per sample, a 3 cm shell and a 0.01 cm precision in the clip's units, the
error measured by us (``virtual_vertex_error``: virtual vertices 3 cm along each joint's axes, object space, every
bone and sample) on ACL's decompressed poses. Each clip's local poses (``sample`` at the 24 fps key times) go to a
small C++ driver of ours (``acl_driver/acl_driver.cpp``) built against ACL's headers, found through ``ACL_ROOT`` and
``RTM_ROOT`` (never copied into this repository; without them the script says so and exits 0); it compresses with
``get_default_compression_settings()`` and ``qvvf_transform_error_metric`` after ACL's recommended pre-processing,
as ACL's own ``acl_compressor`` does, and writes back the compressed size and every decompressed pose.

Per clip: ACL's compressed bytes (``compressed_tracks::get_size()``) and ratio, our max / p99 error of its poses
(and ACL's own max), compress seconds and decompress microseconds per pose; the same row for ``compress`` (effort
best, hard 0.01 cm, bytes by ``take_record_size``); and, when ACL's max is over 0.01 cm at precision 0.01 cm, ACL
again with its precision lowered until our measured max is within 0.01 cm (the like-for-like size at a hard bound).
The conversion is checked first: ACL with lossless formats (``--full`` in the driver) must give back our poses to
float32 precision in object space, so the error measured on the lossy runs is ACL's.

Run: ``ACL_ROOT=... RTM_ROOT=... python benchmarks/bench_acl_reference.py [--effort best|fast] [--repeat 3]``
(``ACL_DRIVER=path`` uses a driver already built with ``acl_driver/build.sh``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from bench_compress_acl import (
    ASSETS,
    CM_PER_UNIT,
    RAW_BYTES_PER_BONE,
    SHELL_CM,
    at_24_fps,
    row,
)

from dragonfly_addon.core import AnimatedModel, Channel, Take, Track, compress, dfly, sample
from dragonfly_addon.core.compressed import take_record_size
from dragonfly_addon.core.formats.bvh import read_bvh
from dragonfly_addon.core.offline.reduction import key_times, virtual_vertex_error

CLIPS = ("01_01", "131_01")
TARGET_CM = 0.01  #: ACL's default precision and our hard bound
LEVELS = (None, "highest")  #: ACL's default settings (level automatic), then its slowest, smallest level
FACTORS = (0.75, 0.5, 0.35, 0.25, 0.18, 0.125, 0.09, 0.0625, 0.045, 0.03125)  #: precision steps down from 0.01 cm


def build_driver(folder: Path) -> Path:
    """``ACL_DRIVER`` if set, else the driver built into ``folder`` by ``acl_driver/build.sh``."""
    if os.environ.get("ACL_DRIVER"):
        return Path(os.environ["ACL_DRIVER"])
    out = folder / "acl_driver"
    subprocess.run(["sh", str(HERE / "acl_driver" / "build.sh"), str(out)], check=True, stdout=subprocess.DEVNULL)
    return out


def write_input(path: Path, skeleton, poses, rate: float) -> None:
    """The driver's input: magic, bones, samples, rate, parents, then per sample per bone 10 float32."""
    samples, bones = poses.rotations.shape[:2]
    data = np.concatenate([poses.rotations, poses.translations, poses.scales], axis=-1).astype("<f4")
    with open(path, "wb") as f:
        f.write(b"DFACLIN1")
        f.write(np.array([bones, samples], "<u4").tobytes())
        f.write(np.array([rate], "<f4").tobytes())
        f.write(np.asarray(skeleton.parents, "<i4").tobytes())
        f.write(data.tobytes())


def read_output(path: Path, bones: int, samples: int) -> np.ndarray:
    """ACL's decompressed poses (samples, bones, 10) as float64."""
    data = path.read_bytes()
    if data[:8] != b"DFACLOUT":
        raise ValueError(f"{path}: does not start with DFACLOUT")
    head = np.frombuffer(data, "<u4", 2, 8)
    if tuple(head) != (bones, samples) or len(data) != 16 + 40 * bones * samples:
        raise ValueError(f"{path}: {tuple(head)} bones, samples and {len(data)} bytes; expected "
                         f"{(bones, samples)} and {16 + 40 * bones * samples}")
    return np.frombuffer(data, "<f4", offset=16).reshape(samples, bones, 10).astype(np.float64)


def as_take(name: str, skeleton, times, poses: np.ndarray) -> Take:
    """A take keying every bone's rotation, translation and scale at ``times`` with ``poses`` (T, J, 10)."""
    tracks = [Track(bone, rotation=Channel(times, poses[:, j, 0:4]), translation=Channel(times, poses[:, j, 4:7]),
                    scale=Channel(times, poses[:, j, 7:10])) for j, bone in enumerate(skeleton.names)]
    return Take(name, tracks, start=float(times[0]), duration=float(times[-1] - times[0]))


def run_acl(driver: Path, folder: Path, name: str, skeleton, times, precision_cm: float, repeat: int,
            full: bool = False, level: str | None = None) -> tuple[dict, np.ndarray]:
    """The driver's JSON report and ACL's decompressed poses for the clip written to ``folder / name.in``."""
    bones, samples = skeleton.bone_count, len(times)
    out = folder / f"{name}.out"
    command = [str(driver), str(folder / f"{name}.in"), str(out), "--precision", repr(precision_cm / CM_PER_UNIT),
               "--shell", repr(SHELL_CM / CM_PER_UNIT), "--repeat", str(repeat)]
    command += (["--full"] if full else []) + (["--level", level] if level else [])
    report = json.loads(subprocess.run(command, check=True, capture_output=True, text=True).stdout)
    return report, read_output(out, bones, samples)


def largest_difference(poses: np.ndarray, reference: np.ndarray) -> float:
    """Largest absolute difference of two pose arrays (T, J, 10), a quaternion and its negation being equal."""
    sign = np.where(np.sum(poses[..., 0:4] * reference[..., 0:4], axis=-1, keepdims=True) < 0.0, -1.0, 1.0)
    flipped = np.concatenate([poses[..., 0:4] * sign, poses[..., 4:]], axis=-1)
    return float(np.abs(flipped - reference).max())


def errors_cm(reference: Take, poses: np.ndarray, skeleton, times) -> np.ndarray:
    """Our metric (T, J) in cm between ``reference`` and the take of ``poses`` at ``times``."""
    distance = SHELL_CM / CM_PER_UNIT
    return virtual_vertex_error(reference, as_take("acl", skeleton, times, poses), skeleton, times,
                                distance) * CM_PER_UNIT


def clip_rows(driver: Path, folder: Path, clip, args, totals: dict, widths) -> None:
    """The table's rows for one clip: ACL at each level, at 0.01 cm and with its max within it, then compress."""
    name, skeleton, take, times = clip
    tolerance, distance = TARGET_CM / CM_PER_UNIT, SHELL_CM / CM_PER_UNIT
    raw = RAW_BYTES_PER_BONE * skeleton.bone_count * len(times)

    def show(codec, precision, size, e, acl_max="", seconds="", decompress=""):
        totals.setdefault(codec, [0, 0])
        totals[codec][0] += raw
        totals[codec][1] += size
        print(row([name, codec, precision, size, f"{raw / size:.2f}", f"{e.max():.5f}",
                   f"{np.percentile(e, 99):.5f}", acl_max, seconds, decompress], widths))

    for level in LEVELS:
        label = "ACL" if level is None else f"ACL {level}"

        def acl(precision_cm, level=level):
            report, poses = run_acl(driver, folder, name, skeleton, times, precision_cm, args.repeat,
                                    level=level)
            return report, errors_cm(take, poses, skeleton, times)

        def show_acl(codec, precision, report, e):
            show(codec, precision, report["compressed_bytes"], e,
                 f"{report['acl_max_error'] * CM_PER_UNIT:.5f}", f"{report['compress_seconds']:.3f}",
                 f"{report['decompress_us_per_pose']:.2f}")

        report, e = acl(TARGET_CM)
        show_acl(label, f"{TARGET_CM:g}", report, e)
        found = (TARGET_CM, report, e) if e.max() <= TARGET_CM else None
        failing = TARGET_CM
        for factor in FACTORS if found is None else ():  # lower the precision until within the bound
            report, e = acl(TARGET_CM * factor)
            if e.max() <= TARGET_CM:
                found = (TARGET_CM * factor, report, e)
                break
            failing = TARGET_CM * factor
        if found is None:
            print(f"{name}: {label}'s max stays over {TARGET_CM} cm down to precision "
                  f"{TARGET_CM * FACTORS[-1]:g} cm")
            continue
        for _ in range(4 if found[0] < TARGET_CM else 0):  # bisect: last precision over, first within
            middle = 0.5 * (failing + found[0])
            report, e = acl(middle)
            if e.max() <= TARGET_CM:
                found = (middle, report, e)
            else:
                failing = middle
        show_acl(f"{label}, max <= {TARGET_CM:g}", f"{found[0]:.5f}", found[1], found[2])
    started = time.perf_counter()
    compressed, _ = compress(take, skeleton, tolerance, distance, effort=args.effort, resample=None)
    seconds = time.perf_counter() - started
    back = dfly.loads(dfly.dumps(AnimatedModel(skeleton, takes=[compressed], name=name))).takes[0]
    e = virtual_vertex_error(take, back, skeleton, times, distance) * CM_PER_UNIT
    show(f"compress ({args.effort})", f"{TARGET_CM:g} hard", take_record_size(compressed, skeleton), e,
         "", f"{seconds:.2f}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--effort", choices=("fast", "best"), default="best", help="compress's effort")
    parser.add_argument("--repeat", type=int, default=3, help="ACL runs per setting (median times)")
    args = parser.parse_args()
    if not os.environ.get("ACL_DRIVER") and not (os.environ.get("ACL_ROOT") and os.environ.get("RTM_ROOT")):
        print("ACL_ROOT and RTM_ROOT are not set (ACL's and RTM's source trees, nfrechette/acl and nfrechette/rtm): "
              "skipping the ACL reference run")
        return 0
    paths = [ASSETS / f"{name}.bvh" for name in CLIPS if (ASSETS / f"{name}.bvh").exists()]
    if not paths:
        print(f"no CMU clips ({', '.join(CLIPS)}) in {ASSETS}: nothing to measure")
        return 0
    with tempfile.TemporaryDirectory() as temporary:
        folder = Path(temporary)
        driver = build_driver(folder)
        clips = []
        print("Conversion check: our 24 fps local poses -> float32 -> ACL with lossless formats (quatf_full, "
              "vector3f_full, no pre-processing, no stripping) -> decompressed; object-space error, our metric, cm; "
              "lossless - input: the largest difference of any value from the float32 input (clip units)")
        head = ["clip", "bones", "samples", "float32 input max", "ACL lossless max", "ACL's own max cm",
                "lossless - input"]
        widths = [8, 5, 7, 17, 16, 16, 16]
        print(row(head, widths))
        for path in paths:
            model = read_bvh(path)
            skeleton, take = model.skeleton, at_24_fps(model.takes[0])
            times = key_times(take)
            rate = float((len(times) - 1) / (times[-1] - times[0]))
            poses = sample(take, skeleton, times)
            write_input(folder / f"{path.stem}.in", skeleton, poses, rate)
            as_float32 = np.concatenate([poses.rotations, poses.translations, poses.scales], axis=-1)
            as_float32 = as_float32.astype(np.float32).astype(np.float64)
            report, lossless = run_acl(driver, folder, path.stem, skeleton, times, TARGET_CM, 1, full=True)
            print(row([path.stem, skeleton.bone_count, len(times),
                       f"{errors_cm(take, as_float32, skeleton, times).max():.2e}",
                       f"{errors_cm(take, lossless, skeleton, times).max():.2e}",
                       f"{report['acl_max_error'] * CM_PER_UNIT:.2e}",
                       f"{largest_difference(lossless, as_float32):.1e}"], widths))
            clips.append((path.stem, skeleton, take, times))
        print()
        print(f"ACL (its default settings, qvvf error metric, recommended pre-processing) against compress (effort "
              f"{args.effort}, hard max {TARGET_CM} cm): 24 fps, raw {RAW_BYTES_PER_BONE} B per bone per sample, "
              f"shell {SHELL_CM} cm; our metric on each codec's decoded poses")
        head = ["clip", "codec", "precision cm", "bytes", "ratio", "max cm", "p99 cm", "ACL's max", "compress s",
                "decomp us/pose"]
        widths = [8, 24, 12, 7, 6, 8, 8, 9, 10, 14]
        print(row(head, widths))
        totals: dict[str, list[int]] = {}
        for clip in clips:
            clip_rows(driver, folder, clip, args, totals, widths)
        print()
        print("Over both clips: " + "; ".join(f"{codec} {raw} / {size} = {raw / size:.2f}:1"
                                              for codec, (raw, size) in totals.items()))
        print("(ACL's bytes: its whole compressed_tracks buffer, no names or metadata; compress's: its take record as "
              "the .dfly file stores it, tracks by the skeleton's bones, its header and metadata included. ACL's max: "
              "its own qvvf error metric, in cm.)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
