"""Fuzz the .dfly reader: every mutated file must load or raise DragonflyFormatError, nothing else.

    python tools/fuzz_dfly.py --seconds 60                 # seeded structure-aware mutations (no extra packages)
    python tools/fuzz_dfly.py --seconds 60 --only-compressed  # the same, over the compressed-take seeds only
    python tools/fuzz_dfly.py --engine atheris --seconds 60  # coverage-guided libFuzzer via atheris (pip install)

The seed corpus holds version-1 files (no compressed take) and version-2 files whose first take is compressed
(``core.compress``: every time base kind, lattice channels of both forms, verbatim and folded channels), so the
compressed take record is fuzzed too. The random engine mutates valid files five ways (truncate, flip bits, overwrite bytes, grow counts and lengths,
splice pieces of other files, insert/delete bytes), half of the time recomputing the CRC-32s ("resealing") so the
structural checks are reached rather than the checksums. It fails (exit 1) on any other exception, on a load that
takes over a second, and on errors only the reader's safety net caught (``error.unexpected``). It prints how many
inputs it tried. ``tests/formats/test_dfly_fuzz.py`` runs a few thousand of the same mutations in ``make test``.
"""

from __future__ import annotations

import argparse
import struct
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dragonfly_addon.core import (
    AnimatedModel,
    Channel,
    DragonflyFormatError,
    Geometry,
    Interpolation,
    LoopMode,
    Material,
    Skeleton,
    Take,
    Track,
    dfly,
)
from dragonfly_addon.core.transforms import quat_normalize

# ----------------------------------------------------------------------------------------------------- seed models


def build_model(vertices: int, bones: int, seed: int = 0, takes: int = 2, keys: int = 4, geometry: bool = True,
                uvs: bool = True) -> AnimatedModel:
    """A random valid model: a chain-and-branch skeleton, skinned geometry, materials, takes of every mode."""
    rng = np.random.default_rng(seed)
    parents = [-1] + [int(rng.integers(-1, i)) if i > 1 else 0 for i in range(1, bones)]
    skeleton = Skeleton([f"b{i}" for i in range(bones)], parents,
                        rest_translations=rng.normal(size=(bones, 3)),
                        rest_rotations=quat_normalize(rng.normal(size=(bones, 4))),
                        rest_scales=rng.uniform(0.9, 1.1, size=(bones, 3)))
    materials = [Material("m0", texture="a.png", image=bytes(rng.integers(0, 256, 24, dtype=np.uint8))),
                 Material("m1", diffuse=(1.0, 0.5, 0.25, 1.0))]
    mesh = None
    if geometry:
        normals = rng.normal(size=(vertices, 3))
        mesh = Geometry(positions=rng.normal(size=(vertices, 3)),
                        indices=rng.integers(0, vertices, size=(max(1, vertices // 2), 3)),
                        normals=normals / np.linalg.norm(normals, axis=1, keepdims=True),
                        uv0=rng.uniform(size=(vertices, 2)) if uvs else None,
                        joints=rng.integers(0, bones, size=(vertices, 4)), weights=rng.uniform(size=(vertices, 4)),
                        material_indices=rng.integers(0, 2, vertices))
    clips = []
    for t in range(takes):
        tracks = []
        for b in range(bones):
            channels = {}
            for kind, width in (("translation", 3), ("rotation", 4), ("scale", 3)):
                if rng.uniform() < 0.3:
                    continue
                mode = Interpolation(int(rng.integers(0, 4)))
                count = int(rng.integers(1, keys + 1))
                values = rng.normal(size=(count, width))
                extra = {}
                if mode == Interpolation.CUBICSPLINE:
                    extra = {"in_tangents": rng.normal(size=(count, width)),
                             "out_tangents": rng.normal(size=(count, width))}
                channels[kind] = Channel(np.cumsum(rng.uniform(0.01, 0.5, count)), values, mode, **extra)
            tracks.append(Track(f"b{b}", **channels))
        clips.append(Take(f"take{t}", tracks, loop=LoopMode(t % 3), metadata={"seed": seed, "t": t}))
    return AnimatedModel(skeleton, mesh, materials, clips, name=f"fuzz{seed}")


def _axis_angle(axes: np.ndarray, angles: np.ndarray) -> np.ndarray:
    axes = axes / np.linalg.norm(axes)
    return np.concatenate([np.sin(angles / 2)[:, None] * axes, np.cos(angles / 2)[:, None]], axis=1)


def build_compressed_model(seed: int = 0, bones: int = 5, keys: int = 24, geometry: bool = True,
                           frames: bool = True) -> AnimatedModel:
    """A valid version-2 model: :func:`build_model` plus a first take compressed by ``core.compress`` (``frames``:
    with its rotations' aligned frames, which only the packed record holds).

    Its smooth channels use every time base kind (uniform, a grid with gaps, frames over a rate with and without
    gaps, irregular), every interpolation mode, a constant channel (folded to one key), a CUBICSPLINE channel
    (stored verbatim) and a half-turn rotation (stored with all four components on the lattice).
    """
    from dragonfly_addon.core import compress
    from dragonfly_addon.core.offline.compression import search

    model = build_model(vertices=6, bones=bones, seed=seed, takes=1, keys=4, geometry=geometry)
    rng = np.random.default_rng(1000 + seed)
    gaps = np.cumsum(rng.integers(1, 4, keys)) - 1
    bases = [0.04 * np.arange(keys), gaps / 32.0, (3 + np.arange(keys)) / 24.0, (5 + gaps) / 24.0,
             np.cumsum(rng.uniform(0.01, 0.06, keys))]
    tracks = []
    for b in range(bones):
        channels = {}
        for k, (kind, width) in enumerate((("translation", 3), ("rotation", 4), ("scale", 3))):
            times = bases[(b + k) % len(bases)]
            phase = rng.uniform(0, 2 * np.pi, width)
            wave = np.sin(3 * times[:, None] + phase)
            mode = Interpolation((b + k) % 3)
            extra = {}
            if kind == "rotation":
                angles = np.linspace(0, 1.9 * np.pi, keys) if b == 1 else 0.5 * np.sin(2 * times + phase[0])
                values = _axis_angle(rng.normal(size=3), angles)
            elif kind == "scale":
                values = 1 + 0.1 * wave
            else:
                values = model.skeleton.rest_translations[b] + 0.2 * wave
                if b == 2:
                    values = np.tile(values[0], (keys, 1))  # constant: folded to one key
                if b == bones - 1:
                    mode = Interpolation.CUBICSPLINE
                    extra = {"in_tangents": 0.1 * wave, "out_tangents": -0.1 * wave}
            channels[kind] = Channel(times, values, mode, **extra)
        tracks.append(Track(f"b{b}", **channels))
    take = Take("compressed", tracks, loop=LoopMode.REPEAT, metadata={"seed": seed})
    aligned, search.ALIGNED_FRAMES = search.ALIGNED_FRAMES, frames and search.ALIGNED_FRAMES
    try:
        compressed, _report = compress(take, model.skeleton, 1e-3 * max(model.skeleton.height(), 1e-3),
                                       effort="fast", resample=None)  # keep every kind of time base and channel code
    finally:
        search.ALIGNED_FRAMES = aligned
    model.takes.insert(0, compressed)
    return model


#: files written by older writers (the first and compact compressed records), used as seeds when present
FIXTURES = Path(__file__).resolve().parents[1] / "tests" / "formats" / "fixtures"


def seed_files(count: int = 6, compressed: int = 2) -> list[bytes]:
    """Small valid files of different shapes (with and without geometry, UVs, several takes): ``count`` of format
    version 1, then ``compressed`` of version 2 (a compressed take, see :func:`build_compressed_model`), then the same
    compressed models with the compact record."""
    shapes = [{"vertices": 6, "bones": 3}, {"vertices": 10, "bones": 5, "uvs": False},
              {"vertices": 1, "bones": 1, "takes": 1}, {"vertices": 4, "bones": 4, "geometry": False, "takes": 3},
              {"vertices": 20, "bones": 2, "takes": 0}, {"vertices": 8, "bones": 6, "keys": 7}]
    files = [dfly.dumps(build_model(seed=i, **shapes[i % len(shapes)])) for i in range(count)]
    models = [build_compressed_model(seed=i, bones=4 + i, geometry=i % 2 == 1, frames=False) for i in range(compressed)]
    framed = [build_compressed_model(seed=i, bones=4 + i, geometry=i % 2 == 1) for i in range(compressed)]
    # each compressed model three times: the first record (version 2), the compact one (dfly.COMPACT_CODEC_VERSION),
    # both without aligned frames (per-component steps, a basis: they would store such an encoding as keys), and the
    # packed one (dfly.PACKED_CODEC_VERSION), with them; the files older writers wrote (tests/formats/fixtures) too
    old = sorted(FIXTURES.glob("v[23]_*.dfly")) if FIXTURES.is_dir() else []
    return files + [dfly.dumps(m, version=v) for v in (2, dfly.COMPACT_CODEC_VERSION) for m in models] + [
        dfly.dumps(m) for m in framed] + [path.read_bytes() for path in old]


# ----------------------------------------------------------------------------------------------------- mutations

_BIG = (0, 1, 2**7, 2**8 - 1, 2**15, 2**16 - 1, 2**31 - 1, 2**31, 2**32 - 1, 2**32, 2**40, 2**62, 2**63, 2**64 - 1)


def _truncate(rng, data, seeds):
    return data[:int(rng.integers(0, len(data)))]


def _flip(rng, data, seeds):
    out = bytearray(data)
    for _ in range(int(rng.integers(1, 9))):
        out[int(rng.integers(0, len(out)))] ^= 1 << int(rng.integers(0, 8))
    return bytes(out)


def _overwrite(rng, data, seeds):
    out = bytearray(data)
    at = int(rng.integers(0, len(out)))
    chunk = rng.integers(0, 256, int(rng.integers(1, 17)), dtype=np.uint8).tobytes()
    out[at:at + len(chunk)] = chunk
    return bytes(out[:len(data)])


def _grow(rng, data, seeds):
    """Write a large count or length into a field: the table's counts and sizes, or any aligned u32/u64."""
    out = bytearray(data)
    sections = struct.unpack_from("<I", data, 24)[0] if len(data) >= 32 else 0
    value = int(rng.choice(_BIG)) + int(rng.integers(-1, 2))
    value = min(max(value, 0), 2**64 - 1)
    if sections and sections <= 8 and rng.uniform() < 0.4:
        at = 32 + 32 * int(rng.integers(0, sections)) + int(rng.choice([8, 16, 24]))
        width = 8
    else:
        width = int(rng.choice([4, 8]))
        at = int(rng.integers(0, max(1, len(out) - width))) & ~3
    if at + width > len(out):
        return bytes(out)
    struct.pack_into("<Q" if width == 8 else "<I", out, at, value & (2**(8 * width) - 1))
    return bytes(out)


def _splice(rng, data, seeds):
    other = seeds[int(rng.integers(0, len(seeds)))]
    a, b = sorted(int(x) for x in rng.integers(0, len(other), 2))
    at = int(rng.integers(0, len(data)))
    if rng.uniform() < 0.5:
        return data[:at] + other[a:b] + data[at + (b - a):]  # overwrite
    return data[:at] + other[a:]  # graft another file's tail


def _insert_delete(rng, data, seeds):
    at = int(rng.integers(0, len(data)))
    n = int(rng.integers(1, 33))
    if rng.uniform() < 0.5:
        return data[:at] + bytes(rng.integers(0, 256, n, dtype=np.uint8)) + data[at:]
    return data[:at] + data[at + n:]


MUTATIONS = {"truncate": _truncate, "flip": _flip, "overwrite": _overwrite, "grow": _grow, "splice": _splice,
             "insert/delete": _insert_delete}


def mutate(rng: np.random.Generator, seeds: list[bytes]) -> tuple[str, bytes, bool]:
    """One mutated file: (mutation name, bytes, resealed?)."""
    return mutate_seed(rng, seeds)[1:]


def mutate_seed(rng: np.random.Generator, seeds: list[bytes]) -> tuple[int, str, bytes, bool]:
    """One mutated file: (index of the seed it came from, mutation name, bytes, resealed?)."""
    index = int(rng.integers(0, len(seeds)))
    data = seeds[index]
    names = list(MUTATIONS)
    applied = []
    for _ in range(int(rng.integers(1, 4))):
        name = names[int(rng.integers(0, len(names)))]
        data = MUTATIONS[name](rng, data, seeds)
        applied.append(name)
        if not data:
            break
    resealed = bool(rng.uniform() < 0.5)
    if resealed:
        data = dfly.reseal(data)
    return index, "+".join(applied), data, resealed


class Outcome(Counter):
    """Counts of loaded / refused inputs, refusals by section; raises on anything else."""

    def check(self, data: bytes, verify: bool, label: str = "") -> None:
        started = time.perf_counter()
        try:
            model = dfly.loads(data, verify_checksums=verify)
        except DragonflyFormatError as error:
            if getattr(error, "unexpected", False):
                raise AssertionError(f"{label}: only the safety net caught this: {error}") from error
            if not str(error).startswith(f"{error.section} section, byte {error.offset}: "):
                raise AssertionError(f"{label}: message does not name section and offset: {error}") from None
            self["refused"] += 1
            self[f"refused in {error.section}"] += 1
        else:
            if not isinstance(model, AnimatedModel):
                raise TypeError(f"{label}: loads returned {type(model).__name__}")
            self["loaded"] += 1
        elapsed = time.perf_counter() - started
        if elapsed > 1.0:
            raise AssertionError(f"{label}: a {len(data)}-byte input took {elapsed:.2f}s (a hang?)")
        self["inputs"] += 1


def _version(data: bytes) -> int:
    return struct.unpack_from("<I", data, 8)[0]


def run_random(seconds: float, inputs: int | None, seed: int, only_compressed: bool = False) -> Outcome:
    """Mutations of the seed corpus (``only_compressed``: of its version-2 files alone) for ``seconds`` or
    ``inputs``; counts inputs per mutation kind and per seed version (``from version 2 seeds``)."""
    rng = np.random.default_rng(seed)
    seeds = seed_files()
    if only_compressed:
        seeds = [data for data in seeds if _version(data) >= 2]
    versions = [_version(data) for data in seeds]
    outcome = Outcome()
    deadline = time.perf_counter() + seconds
    while (inputs is None or outcome["inputs"] < inputs) and (inputs is not None or time.perf_counter() < deadline):
        index, name, data, resealed = mutate_seed(rng, seeds)
        outcome.check(data, verify=bool(rng.uniform() < 0.2), label=f"{name} (resealed={resealed})")
        outcome[f"mutation {name.split('+')[0]}"] += 1
        outcome[f"from version {versions[index]} seeds"] += 1
    return outcome


def run_atheris(seconds: float, inputs: int | None) -> None:
    import os
    import tempfile

    import atheris

    corpus = Path(tempfile.mkdtemp(prefix="dfly-corpus-"))
    for i, data in enumerate(seed_files()):
        (corpus / f"seed{i}.dfly").write_bytes(data)
    outcome = Outcome()
    deadline = time.perf_counter() + seconds

    def one_input(data: bytes) -> None:
        outcome.check(data, verify=False, label="atheris")  # no CRC check: libFuzzer's mutations reach the parser
        outcome.check(dfly.reseal(data), verify=True, label="atheris resealed")
        if outcome["inputs"] % 100_000 < 2:
            print(f"  ... {outcome['inputs']} inputs", flush=True)
        if time.perf_counter() > deadline or (inputs is not None and outcome["inputs"] >= inputs):
            report(outcome, f"atheris, corpus {corpus}")
            sys.stdout.flush()
            os._exit(0)  # libFuzzer exits without running atexit handlers; stop here, with the counts printed

    atheris.Setup([sys.argv[0], f"-max_total_time={int(seconds) + 60}", str(corpus)], one_input)
    atheris.Fuzz()


def report(outcome: Outcome, engine: str) -> None:
    print(f"fuzz_dfly ({engine}): tried {outcome['inputs']} inputs: {outcome['loaded']} loaded, "
          f"{outcome['refused']} refused with DragonflyFormatError, 0 other exceptions")
    for key in sorted(k for k in outcome if k.startswith(("refused in", "mutation", "from version"))):
        print(f"  {key:28s} {outcome[key]}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--engine", choices=("random", "atheris"), default="random")
    parser.add_argument("--seconds", type=float, default=30.0, help="how long to run (default 30)")
    parser.add_argument("--inputs", type=int, default=None, help="stop after this many inputs instead")
    parser.add_argument("--seed", type=int, default=0, help="random engine seed (runs are reproducible)")
    parser.add_argument("--only-compressed", action="store_true",
                        help="random engine: mutate only the seeds with a compressed take (format version 2)")
    args = parser.parse_args(argv)
    if args.engine == "atheris":
        with _instrumented():
            run_atheris(args.seconds, args.inputs)
        return 0
    started = time.perf_counter()
    outcome = run_random(args.seconds, args.inputs, args.seed, args.only_compressed)
    report(outcome, f"random, seed {args.seed}{', compressed seeds only' if args.only_compressed else ''}")
    elapsed = time.perf_counter() - started
    print(f"  {outcome['inputs'] / elapsed:.0f} inputs/s over {elapsed:.1f}s")
    return 0


class _instrumented:
    """Let atheris see the reader's branches (coverage guidance)."""

    def __enter__(self):
        try:
            import atheris
        except ImportError:
            raise SystemExit("atheris is not installed: pip install atheris (or use --engine random)") from None
        atheris.instrument_all()

    def __exit__(self, *exc):
        return False


if __name__ == "__main__":
    raise SystemExit(main())
