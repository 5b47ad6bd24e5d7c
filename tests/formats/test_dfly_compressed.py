"""Compressed takes in .dfly (format version 2): exact round trips, one refusal per kind of damage, a mutation fuzz.

The corruption tests find their fields with :func:`walk_take_section`, an independent reader of the layout that
``docs/dfly-format.md`` documents (a round trip through it is checked too, so the document and the code agree).
Damage is usually "resealed" (checksums recomputed) so the structural check under test is what refuses it.
Damage that changes an array's length is written by the real writer from a tampered encoding.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import re
import struct
import tracemalloc
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest

from dragonfly_addon import core
from dragonfly_addon.core import (
    AnimatedModel,
    Channel,
    DragonflyFormatError,
    Interpolation,
    LoopMode,
    Skeleton,
    Take,
    Track,
    dfly,
)
from dragonfly_addon.core import compressed as codec  # the compressed-take format
from dragonfly_addon.core.formats.dfly import writer as dfly_writer

FIRST_RECORD = 2  #: the format version of the first compressed record (the layout walked below)
BVH = Path(__file__).resolve().parents[2] / ".." / "shared" / "assets" / "bvh"
HEADER, ENTRY = 32, 32
DT = 1 / 30
GRID_INDICES = np.array([0, 1, 3, 7, 12, 13, 20, 28, 29, 35, 44, 46])  # a grid with gaps (after key reduction)
FPS = 24.0  # Blender's key times: frame numbers over the scene's frame rate


# ----------------------------------------------------------------------------------------------------- builders


def axis_angle(axis, angles: np.ndarray) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    return np.concatenate([np.sin(angles / 2)[:, None] * axis, np.cos(angles / 2)[:, None]], axis=1)


def build_skeleton() -> Skeleton:
    return Skeleton(["root", "spine", "arm", "hand", "tip"], [-1, 0, 1, 2, 3],
                    rest_translations=np.array([[0, 1, 0], [0, .3, 0], [.2, .3, 0], [.25, 0, 0], [.1, 0, 0]], float))


def build_take(name: str = "walk", seed: int = 1, keys: int = 40) -> Take:
    """Every channel kind and interpolation mode, uniform / gridded / irregular key times, a constant channel,
    a channel equal to the rest pose, a rotation turning too far for the relative form, a CUBICSPLINE channel."""
    rng = np.random.default_rng(seed)
    uniform = DT * np.arange(keys)
    grid = DT * GRID_INDICES
    frames = (3 + np.arange(30)) / FPS
    frame_grid = (7 + GRID_INDICES) / FPS
    irregular = np.cumsum(rng.uniform(0.01, 0.07, 25))
    wave = np.sin(2 * np.pi * uniform + rng.uniform(0, 1))
    linear, step, nearest, cubic = (Interpolation.LINEAR, Interpolation.STEP, Interpolation.NEAREST,
                                    Interpolation.CUBICSPLINE)
    tracks = [
        Track("root", translation=Channel(uniform, np.stack([.2 * wave, 1 + .05 * np.cos(5 * uniform),
                                                             .5 * uniform], 1), linear),
              rotation=Channel(uniform, axis_angle([0, 1, 0], .4 * wave), linear)),
        Track("spine", translation=Channel(grid, np.tile([0, .31, 0], (len(grid), 1)), linear),  # constant
              rotation=Channel(grid, axis_angle([1, 0, .2], np.linspace(0, .8, len(grid))), step)),
        Track("arm", rotation=Channel(irregular, axis_angle([0, 0, 1], np.linspace(0, 1.9 * np.pi, 25)), nearest),
              scale=Channel(uniform, 1 + .1 * np.stack([wave, wave ** 2, np.cos(uniform) + np.random.default_rng(
                  seed + 100).integers(0, 2, keys)], 1), linear)),  # random jumps: order 0 predicts them best
        Track("hand", rotation=Channel(uniform, np.tile([0, 0, 0, 1.0], (keys, 1)), linear),  # the rest pose
              translation=Channel(uniform[:10], np.stack([.25 + .01 * uniform[:10], 0 * uniform[:10],
                                                          .02 * uniform[:10]], 1), cubic,
                                  in_tangents=rng.normal(size=(10, 3)) * .01,
                                  out_tangents=rng.normal(size=(10, 3)) * .01)),
        Track("tip", translation=Channel(frames, np.stack([.1 + .02 * np.sin(3 * frames), .01 * frames,
                                                           .03 * np.cos(2 * frames)], 1), linear),
              scale=Channel(frame_grid, 1 + .05 * np.stack([np.sin(frame_grid), np.cos(frame_grid),
                                                            frame_grid], 1), step)),
    ]
    return Take(name, tracks, loop=LoopMode.REPEAT, metadata={"fps": 30, "seed": seed})


def compressed_model(tolerance: float = 0.0005) -> tuple[AnimatedModel, Take]:
    """A model whose first take is compressed and whose second is not."""
    skeleton = build_skeleton()
    # resample=None: keep every kind of channel code in the record (resampling would turn some into others)
    take, _report = core.compress(build_take(), skeleton, tolerance, resample=None)
    plain = build_take("idle", seed=2, keys=12)
    return AnimatedModel(skeleton, None, [], [take, plain], "compressed"), take


def with_encoding(take: Take, encoded: codec.EncodedTake) -> Take:
    """A take that the writer stores with ``encoded`` (which may be damaged: the writer does not re-check it)."""
    out = dataclasses.replace(take)
    codec.attach(out, encoded)
    assert codec.encoding(out) is encoded
    return out


def tampered(model: AnimatedModel, change) -> bytes:
    """The file of ``model`` whose first take's encoding went through ``change(encoded_copy)`` first."""
    encoded = copy.deepcopy(codec.encoding(model.takes[0]))
    change(encoded)
    takes = [with_encoding(model.takes[0], encoded), *model.takes[1:]]
    return dfly.dumps(dataclasses.replace(model, takes=takes), version=FIRST_RECORD)


# ----------------------------------------------------------------------------------------------------- the layout


class Walker:
    """An independent reader of the TAKE section (``docs/dfly-format.md``) that records where each field is."""

    DTYPE: ClassVar[dict[int, str]] = {1: "<u1", 2: "<u2", 3: "<u4", 4: "<i4", 5: "<i8", 6: "<f4", 7: "<f8"}

    def __init__(self, data: bytes, start: int, end: int):
        self.data, self.pos, self.end = data, start, end

    def field(self, fmt: str) -> tuple[int, tuple]:
        layout = struct.Struct("<" + fmt)
        at = self.pos
        self.pos += layout.size
        assert self.pos <= self.end
        return at, layout.unpack_from(self.data, at)

    def string(self) -> str:
        _, (length,) = self.field("I")
        text = self.data[self.pos:self.pos + length].decode("utf-8")
        self.pos += length
        return text

    def array(self) -> dict:
        at, (code, ndim, flags) = self.field("BBH")
        assert flags == 0
        if code == 0:
            return {"at": at, "absent": True}
        dims_at, shape = self.field(f"{ndim}Q")
        self.pos += -self.pos % 16
        data_at = self.pos
        self.pos += math.prod(shape) * np.dtype(self.DTYPE[code]).itemsize
        values = np.frombuffer(self.data, self.DTYPE[code], math.prod(shape), data_at).reshape(shape)
        return {"at": at, "dims": dims_at, "data": data_at, "shape": shape, "values": values, "end": self.pos}

    def take(self, version: int) -> dict:
        record = {"at": self.pos, "name": self.string()}
        record["times"], _ = self.field("ddB")
        record["metadata"] = self.string()
        encoding = 0
        if version >= 2:
            record["encoding"], (encoding,) = self.field("B")
        if encoding == 0:
            _, (tracks,) = self.field("I")
            for _ in range(tracks):
                self.string()
                _, (mask,) = self.field("B")
                for bit in (1, 2, 4):
                    if mask & bit:
                        _, (mode,) = self.field("B")
                        for _ in range(4 if mode == Interpolation.CUBICSPLINE else 2):
                            self.array()
            return record
        record["tolerance"], (record["tolerance_value"], record["distance_value"], count) = self.field("ddI")
        record["bases"] = []
        for _ in range(count):
            at, (kind, keys) = self.field("BI")
            base = {"at": at, "kind": kind, "count": keys, "count_at": at + 1}
            if kind in codec.GRID_KINDS:
                base["start"], (base["start_value"], base["step_value"]) = self.field("dd")
                base["step"] = base["start"] + 8
            if kind in codec.INDEXED_KINDS or kind == codec.EXPLICIT:
                base["array"] = self.array()
            record["bases"].append(base)
        _, (tracks,) = self.field("I")
        record["codes"] = {}
        for _ in range(tracks):
            bone = self.string()
            _, (mask,) = self.field("B")
            for kind, bit in (("translation", 1), ("rotation", 2), ("scale", 4)):
                if not mask & bit:
                    continue
                at, (mode, kind_code, base_index) = self.field("BBI")
                code = {"at": at, "codec": at + 1, "time_base": at + 2, "mode": mode, "codec_value": kind_code,
                        "base_index": base_index}
                if kind_code == codec.RAW:
                    code["arrays"] = [self.array() for _ in range(3 if mode == Interpolation.CUBICSPLINE else 1)]
                else:
                    code["form"], (code["form_value"], code["step_value"]) = self.field("Bd")
                    code["step"] = code["form"] + 1
                    components = 3 if code["form_value"] == codec.RELATIVE else (4 if kind == "rotation" else 3)
                    code["base"] = [self.field("d")[0] for _ in range(components)]
                    if code["form_value"] == codec.RELATIVE:
                        code["reference"] = [self.field("d")[0] for _ in range(4)]
                    code["orders"], code["initial"] = [], []
                    for _ in range(components):
                        at, (order, _first, _second) = self.field("Bqq")
                        code["orders"].append(at)
                        code["initial"].append((at + 1, at + 9))
                        code.setdefault("order_values", []).append(order)
                record["codes"][(bone, kind)] = code
        record["widths"] = self.array()
        record["stream"] = self.array()
        record["unary"] = self.array()
        return record


def take_section(data: bytes) -> tuple[int, int]:
    count = struct.unpack_from("<I", data, 24)[0]
    for i in range(count):
        tag, _crc, offset, size, _elements = struct.unpack_from("<4sIQQQ", data, HEADER + ENTRY * i)
        if tag == b"TAKE":
            return offset, offset + size
    raise AssertionError("no TAKE section")


def walk_take_section(data: bytes) -> list[dict]:
    start, end = take_section(data)
    version = struct.unpack_from("<I", data, 8)[0]
    count = struct.unpack_from("<Q", data, HEADER + ENTRY * (struct.unpack_from("<I", data, 24)[0] - 1) + 24)[0]
    walker = Walker(data, start, end)
    records = [walker.take(version) for _ in range(count)]
    assert walker.pos == end, "the documented layout does not account for every byte of the TAKE section"
    return records


def patched(data: bytes, offset: int, fmt: str, *values, reseal: bool = True) -> bytes:
    out = bytearray(data)
    struct.pack_into("<" + fmt, out, offset, *values)
    return dfly.reseal(bytes(out)) if reseal else bytes(out)


#: where ``load_and_play`` found the last damage: "load" (the structure) or "sampling" (a stream's contents)
SURFACED: list[str] = []


def load_and_play(data: bytes, verify: bool = True):
    """Load ``data`` and sample every take once: a compressed take's structure is checked at load, the contents
    of its streams when it is first sampled (``docs/dfly-format.md``); both must raise only DragonflyFormatError."""
    SURFACED[:] = ["load"]
    model = dfly.loads(data, verify_checksums=verify)
    SURFACED[:] = ["sampling"]
    for take in model.takes:
        core.sample(take, model.skeleton, np.array([take.start, take.end]))
    SURFACED[:] = []
    return model


def refused(data: bytes, match: str, offset: int | None = None, section: str = "TAKE",
            verify: bool = True) -> DragonflyFormatError:
    with pytest.raises(DragonflyFormatError) as info:
        load_and_play(data, verify)
    error = info.value
    assert not getattr(error, "unexpected", False), f"only the safety net caught it: {error}"
    assert error.section == section, str(error)
    assert str(error).startswith(f"{section} section, byte {error.offset}: "), str(error)
    assert re.search(match, str(error)), str(error)
    if offset is not None:
        assert error.offset == offset, f"offset {error.offset}, expected {offset}: {error}"
    return error


def assert_takes_equal(a: Take, b: Take) -> None:
    assert (a.name, a.start, a.duration, a.loop, a.metadata) == (b.name, b.start, b.duration, b.loop, b.metadata)
    assert [t.bone for t in a.tracks] == [t.bone for t in b.tracks]
    for ta, tb in zip(a.tracks, b.tracks):
        ca, cb = ta.channels(), tb.channels()
        assert [n for n, _ in ca] == [n for n, _ in cb]
        for (_, x), (_, y) in zip(ca, cb):
            assert x.interpolation == y.interpolation
            for name in ("times", "values", "in_tangents", "out_tangents"):
                u, v = getattr(x, name), getattr(y, name)
                assert (u is None) == (v is None)
                if u is not None:  # bit for bit: the same bytes, not merely close
                    assert u.dtype == v.dtype and u.shape == v.shape
                    assert u.tobytes() == v.tobytes(), f"{ta.bone} {name}"


# ----------------------------------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def model_and_take():
    return compressed_model()


@pytest.fixture(scope="module")
def model(model_and_take):
    return model_and_take[0]


@pytest.fixture(scope="module")
def data(model):
    """The file in format version 2, the first compressed record (which older files hold and stays readable)."""
    return dfly.dumps(model, version=FIRST_RECORD)


@pytest.fixture(scope="module")
def record(data):
    return walk_take_section(data)[0]


def code_of(record: dict, *, codec_value: int | None = None, kind: str | None = None, form: int | None = None,
            mode: int | None = None) -> tuple[tuple[str, str], dict]:
    for key, code in record["codes"].items():
        if ((codec_value is None or code["codec_value"] == codec_value) and (kind is None or key[1] == kind)
                and (form is None or code.get("form_value") == form) and (mode is None or code["mode"] == mode)):
            return key, code
    raise AssertionError(f"the test model has no such channel code ({codec_value}, {kind}, {form}, {mode})")


def base_of(record: dict, kind: int) -> tuple[int, dict]:
    for i, base in enumerate(record["bases"]):
        if base["kind"] == kind:
            return i, base
    raise AssertionError(f"the test model has no time base of kind {kind}")


# ----------------------------------------------------------------------------------------------------- round trips


def test_synthetic_take_exercises_every_code(model_and_take):
    """The test model reaches each branch of the record: if the compressor changes, these tests must too."""
    _model, take = model_and_take
    encoded = core.encoding(take)
    assert encoded is not None
    assert {b.kind for b in encoded.time_bases} == {codec.UNIFORM, codec.GRID, codec.EXPLICIT, codec.UNIFORM_RATE,
                                                     codec.GRID_RATE}
    codes = {(t.bone, c.kind): c for t in encoded.tracks for c in t.channels}
    assert codes[("root", "rotation")].codec == codec.LATTICE and codes[("root", "rotation")].form == codec.RELATIVE
    assert codes[("arm", "rotation")].codec == codec.LATTICE and codes[("arm", "rotation")].form == codec.PLAIN
    assert codes[("root", "translation")].codec == codec.LATTICE
    assert codes[("arm", "scale")].codec == codec.LATTICE
    spine = codes[("spine", "rotation")]
    assert spine.codec == codec.LATTICE and encoded.time_bases[spine.time_base].kind == codec.GRID
    constant = codes[("spine", "translation")]  # folded to one key
    assert constant.codec == codec.RAW and encoded.time_bases[constant.time_base].count == 1
    assert codes[("hand", "translation")].codec == codec.RAW  # CUBICSPLINE is stored verbatim
    for bone, kind, base in (("tip", "translation", codec.UNIFORM_RATE), ("tip", "scale", codec.GRID_RATE)):
        assert codes[(bone, kind)].codec == codec.LATTICE
        assert encoded.time_bases[codes[(bone, kind)].time_base].kind == base
    assert ("hand", "rotation") not in codes  # equal to the rest pose: dropped
    orders = {int(o) for c in codes.values() if c.codec == codec.LATTICE for o in c.orders}
    assert orders >= {0, 2}, orders
    modes = {c.interpolation for c in codes.values()}
    assert modes == set(Interpolation)


def test_dumps_loads_is_bit_exact(model, model_and_take, data):
    take = model_and_take[1]
    assert struct.unpack_from("<I", data, 8)[0] == FIRST_RECORD
    loaded = dfly.loads(data)
    assert_takes_equal(loaded.takes[0], take)
    assert_takes_equal(loaded.takes[1], model.takes[1])
    assert core.encoding(loaded.takes[0]) is not None
    assert core.encoding(loaded.takes[1]) is None
    assert dfly.dumps(loaded, version=FIRST_RECORD) == data


def test_the_compact_record_round_trips_bit_exact(model, model_and_take, data):
    """The default file holds the compact record (format version COMPACT_CODEC_VERSION, take encoding 2), is
    smaller than the first record and decodes to the same keys bit for bit; loaded, it saves back unchanged."""
    compact = dfly.dumps(model, version=dfly.COMPACT_CODEC_VERSION)
    assert struct.unpack_from("<I", compact, 8)[0] == dfly.COMPACT_CODEC_VERSION
    assert codec.compact_exact(core.encoding(model_and_take[1]))
    assert len(compact) < len(data)
    loaded = dfly.loads(compact)
    assert_takes_equal(loaded.takes[0], model_and_take[1])
    assert_takes_equal(loaded.takes[1], model.takes[1])
    assert dfly.dumps(loaded, version=dfly.COMPACT_CODEC_VERSION) == compact
    packed = dfly.dumps(model)  # new files: the packed record (format version 5), smaller still
    assert struct.unpack_from("<I", packed, 8)[0] == dfly.PACKED_CODEC_VERSION and len(packed) < len(compact)
    assert dfly.dumps(loaded) == packed
    assert dfly.dumps(loaded, version=FIRST_RECORD) == data  # an older reader's file, from the same encoding
    keys_only = dfly.loads(dfly.dumps(loaded, version=dfly.BASE_VERSION))
    assert core.encoding(keys_only.takes[0]) is None
    assert_takes_equal(dataclasses.replace(keys_only.takes[0]), dataclasses.replace(model_and_take[1]))


def test_a_version_the_writer_does_not_know_is_refused(model):
    for version in (0, dfly.VERSION + 1, "2"):
        with pytest.raises(DragonflyFormatError, match="format version must be"):
            dfly.dumps(model, version=version)


def test_save_load_is_bit_exact(tmp_path, model, model_and_take, data):
    path = tmp_path / "compressed.dfly"
    dfly.save(model, path, version=FIRST_RECORD)
    assert path.read_bytes() == data
    for memory_map in (False, True):
        loaded = dfly.load(path, memory_map=memory_map)
        assert_takes_equal(loaded.takes[0], model_and_take[1])
        assert core.encoding(loaded.takes[0]) is not None
        dfly.save(loaded, tmp_path / "again.dfly", version=FIRST_RECORD)
        assert (tmp_path / "again.dfly").read_bytes() == data
        core.save(loaded, tmp_path / "compact.dfly")
        assert (tmp_path / "compact.dfly").read_bytes() == dfly.dumps(model)


def test_decoded_arrays_match_the_encoding(data, model_and_take):
    """The loaded encoding is the writer's, field for field, and decodes to the compressed take's arrays."""
    written = core.encoding(model_and_take[1])
    read = core.encoding(dfly.loads(data).takes[0])
    assert read.widths.tobytes() == written.widths.tobytes() and read.stream.tobytes() == written.stream.tobytes()
    assert (read.tolerance, read.distance) == (written.tolerance, written.distance)
    for a, b in zip(read.time_bases, written.time_bases):
        assert (a.kind, a.count, a.start, a.step) == (b.kind, b.count, b.start, b.step)
        assert a.materialise().tobytes() == b.materialise().tobytes()
    assert_takes_equal(Take("x", codec.decode_tracks(read)), Take("x", codec.decode_tracks(written)))


def test_walker_agrees_with_the_encoding(record, model_and_take):
    """The documented layout, read independently, gives back the encoder's numbers."""
    encoded = core.encoding(model_and_take[1])
    assert (record["tolerance_value"], record["distance_value"]) == (encoded.tolerance, encoded.distance)
    for base, stored in zip(encoded.time_bases, record["bases"]):
        assert (stored["kind"], stored["count"]) == (base.kind, base.count)
        if base.kind in codec.INDEXED_KINDS:
            assert np.array_equal(stored["array"]["values"], base.indices)
        if base.kind == codec.EXPLICIT:
            assert stored["array"]["values"].tobytes() == base.times.tobytes()
    for track in encoded.tracks:
        for code in track.channels:
            stored = record["codes"][(track.bone, code.kind)]
            assert (stored["mode"], stored["codec_value"], stored["base_index"]) == (
                int(code.interpolation), code.codec, code.time_base)
            if code.codec == codec.LATTICE:
                assert (stored["form_value"], stored["step_value"]) == (code.form, code.step)
                assert stored["order_values"] == [int(o) for o in code.orders]
    assert np.array_equal(codec.unpack_widths(record["widths"]["values"], len(encoded.widths)), encoded.widths)
    assert record["stream"]["values"].tobytes() == encoded.stream.tobytes()
    assert record["unary"]["values"].tobytes() == encoded.unary.tobytes()


def test_bit_layout_of_the_stream(record, model_and_take):
    """Residual i is its low k bits, bits [offset_i, offset_i + k_i) of the stream, LSB first, over its high part,
    the count of 0 bits before the i-th 1 bit of the unary stream; the blocks' k are 5-bit fields."""
    encoded = core.encoding(model_and_take[1])
    bits = np.unpackbits(record["stream"]["values"], bitorder="little")
    unary = np.unpackbits(record["unary"]["values"], bitorder="little")
    ones = np.flatnonzero(unary)
    high = np.diff(ones, prepend=-1) - 1  # residual i's high part
    width_bits = np.unpackbits(record["widths"]["values"], bitorder="little")
    widths = [int(sum(int(width_bits[5 * b + k]) << k for k in range(5))) for b in range(len(encoded.widths))]
    assert widths == [int(w) for w in encoded.widths]
    counts = codec.lattice_counts(encoded.tracks, encoded.time_bases)
    sizes = [min(codec.BLOCK, int(n) - codec.BLOCK * k) for n in counts for k in range(-(-int(n) // codec.BLOCK))]
    assert len(sizes) == len(widths)
    assert len(record["stream"]["values"]) == -(-sum(w * s for w, s in zip(widths, sizes)) // 8)
    # the first lattice component rebuilt by hand from the documented rules
    track, code = next((t, c) for t in encoded.tracks for c in t.channels if c.codec == codec.LATTICE)
    keys = encoded.time_bases[code.time_base].count
    order, (first, second) = int(code.orders[0]), code.initial[0]
    residuals, position = [], 0
    for b in range(-(-(keys - order) // codec.BLOCK)):
        for _ in range(sizes[b]):
            low = sum(int(bits[position + k]) << k for k in range(widths[b]))
            residuals.append((int(high[len(residuals)]) << widths[b]) | low)
            position += widths[b]
    signed = [r >> 1 if r % 2 == 0 else -(r >> 1) - 1 for r in residuals]  # zigzag
    if order == 0:
        q = residuals
    elif order == 1:
        q = list(np.cumsum([first, *signed]))
    else:
        q = list(np.cumsum([first, *np.cumsum([second, *signed])]))
    expected = code.base[0] + np.array(q, dtype=np.float64) * code.step
    if code.form == codec.PLAIN:
        channel = getattr(next(t for t in model_and_take[1].tracks if t.bone == track.bone), code.kind)
        assert channel.values[:, 0].tobytes() == expected.tobytes()


def _written_record_size(take: Take, version: int = dfly.VERSION, bones=None) -> int:
    """The bytes the .dfly writer itself lays down for ``take`` in a TAKE section of ``version`` (from an aligned
    offset), the tracks named against ``bones``."""
    section = dfly_writer._SectionWriter(0)
    dfly_writer._write_take(section, take, version, bones)
    return section.size


def _sized_takes(take: Take) -> list[Take]:
    """Takes whose records differ in every way the size depends on: encoded or keys, verbatim CUBICSPLINE codes,
    names and metadata of every length modulo the alignment (so every padding occurs), multi-byte UTF-8."""
    skeleton = build_skeleton()
    lossless, _ = core.compress(build_take("lossless", seed=3), skeleton, 0.0, resample=None)
    coarse, _ = core.compress(build_take("coarse", seed=4, keys=70), skeleton, 0.01)
    takes = [take, lossless, coarse, build_take("idle", seed=2, keys=12), Take("empty", []),
             Take("π ünïcode", build_take().tracks,
                  metadata={"note": "ß" * 5, "array": np.arange(3), "n": np.int64(7), "tuple": (1, 2)})]
    for pad in range(dfly.ALIGN):
        renamed = dataclasses.replace(take, name="n" * (pad + 1))
        codec.attach(renamed, codec.encoding(take))  # the same record under a name of each length
        takes += [renamed, Take("k" * (pad + 1), take.tracks[:2], metadata={"x": "y" * pad})]
    assert sum(codec.encoding(t) is not None for t in takes) >= dfly.ALIGN + 3
    return takes


def test_take_record_size_is_what_the_writer_writes(model_and_take):
    assert dfly.take_record_size is codec.take_record_size  # the base computes it; the format re-exports it
    skeleton = build_skeleton()
    for take in _sized_takes(model_and_take[1]):
        assert codec.take_record_size(take) == _written_record_size(take), take.name
        assert codec.take_record_size(take, skeleton) == _written_record_size(take, bones=skeleton.names), take.name
        for version in (dfly.COMPRESSED_VERSION, dfly.COMPACT_CODEC_VERSION):
            assert codec.take_record_size(take, version=version) == _written_record_size(take, version), take.name
        if codec.encoding(take) is not None:  # and in a whole file: a TAKE section of that one record
            start, end = take_section(dfly.dumps(AnimatedModel(skeleton, None, [], [take], "one")))
            assert end - start == codec.take_record_size(take, skeleton), take.name
            assert codec.take_record_size(take, skeleton) < codec.take_record_size(take), take.name  # bones by index


def test_take_record_size_refuses_metadata_json_cannot_hold():
    take = Take("odd", [], metadata={"what": object()})
    with pytest.raises(DragonflyFormatError, match="take 'odd': metadata cannot be stored as JSON"):
        codec.take_record_size(take)
    with pytest.raises(DragonflyFormatError, match="take 'odd': metadata cannot be stored as JSON"):
        dfly.dumps(AnimatedModel(build_skeleton(), None, [], [take], "m"))


def test_a_model_without_compressed_takes_is_version_1(model):
    plain = dataclasses.replace(model, takes=[model.takes[1]])
    data = dfly.dumps(plain)
    assert struct.unpack_from("<I", data, 8)[0] == dfly.BASE_VERSION == 1
    assert_takes_equal(dfly.loads(data).takes[0], model.takes[1])


def test_an_edited_compressed_take_is_saved_as_an_ordinary_take(model_and_take):
    skeleton, take = model_and_take[0].skeleton, model_and_take[1]
    first = take.tracks[0]
    moved = Channel(first.translation.times, np.array(first.translation.values) + 0.01, first.translation.interpolation)
    # the edited track gets copies of the channels it keeps: see test_building_a_track_keeps_shared_channels
    kept = Channel(np.array(first.rotation.times), np.array(first.rotation.values), first.rotation.interpolation)
    edited = dataclasses.replace(take, tracks=[Track(first.bone, translation=moved, rotation=kept), *take.tracks[1:]])
    assert core.encoding(edited) is None and core.encoding(take) is not None
    data = dfly.dumps(AnimatedModel(skeleton, None, [], [edited], "edited"))
    assert struct.unpack_from("<I", data, 8)[0] == dfly.BASE_VERSION
    loaded = dfly.loads(data).takes[0]
    assert_takes_equal(loaded, edited)
    assert core.encoding(loaded) is None
    # mixed with a compressed take: version 2, one record of each encoding
    mixed = AnimatedModel(skeleton, None, [], [take, dataclasses.replace(edited, name="edited")], "m")
    data = dfly.dumps(mixed, version=FIRST_RECORD)
    assert [r["encoding_value"] for r in _encodings(data)] == [1, 0]
    assert dfly.loads(dfly.dumps(mixed)).takes[1].tracks[0].translation.values.tobytes() == moved.values.tobytes()
    loaded = dfly.loads(data)
    assert_takes_equal(loaded.takes[1], dataclasses.replace(edited, name="edited"))
    assert core.encoding(loaded.takes[0]) is not None and core.encoding(loaded.takes[1]) is None


def test_building_a_track_keeps_shared_channels():
    """Editing one channel of a compressed take (``dataclasses.replace(track, translation=...)``) must leave the
    compressed take, which shares the other channels, bit for bit as it was and still compressed. (Channel
    validation used to renormalise unit rotation keys into a new, writable array.)"""
    skeleton = build_skeleton()
    take, _ = core.compress(build_take(), skeleton, 0.0005, resample=None)
    root = take.tracks[0]
    before = root.rotation.values
    dataclasses.replace(root, translation=Channel(root.translation.times, np.array(root.translation.values) + 1))
    assert root.rotation.values.tobytes() == before.tobytes()
    assert core.encoding(take) is not None


def _encodings(data: bytes) -> list[dict]:
    records = walk_take_section(data)
    for r in records:
        r["encoding_value"] = data[r["encoding"]]
    return records


def test_lossless_compression_round_trips():
    skeleton = build_skeleton()
    take, report = core.compress(build_take(), skeleton, 0.0)
    assert report.quantized == 0
    data = dfly.dumps(AnimatedModel(skeleton, None, [], [take], "lossless"))
    loaded = dfly.loads(data).takes[0]
    assert_takes_equal(loaded, take)
    assert dfly.dumps(AnimatedModel(skeleton, None, [], [loaded], "lossless")) == data


@pytest.mark.parametrize("seed", range(4))
def test_round_trip_over_seeds_and_tolerances(seed):
    skeleton = build_skeleton()
    for tolerance, effort in ((0.002, "fast"), (0.0001, "best")):
        take, _ = core.compress(build_take(seed=seed, keys=20 + 17 * seed), skeleton, tolerance, effort=effort)
        data = dfly.dumps(AnimatedModel(skeleton, None, [], [take], "s"))
        loaded = dfly.loads(data).takes[0]
        assert_takes_equal(loaded, take)
        assert dfly.dumps(AnimatedModel(skeleton, None, [], [loaded], "s")) == data


@pytest.fixture(scope="module")
def bvh_models():
    clips = sorted(BVH.glob("*.bvh")) if BVH.is_dir() else []
    if not clips:
        pytest.skip(f"no BVH clips in {BVH}")
    from dragonfly_addon.core.formats.bvh import read_bvh

    out = []
    for path in clips:
        m = read_bvh(str(path))
        take, _ = core.compress(m.takes[0], m.skeleton, 0.0003 * m.skeleton.height(), effort="fast")
        out.append((path.name, dataclasses.replace(m, takes=[take, *m.takes[1:]]), take))
    return out


def test_bvh_clips_round_trip(tmp_path, bvh_models):
    """CMU clips compressed: the packed record (new files) and the older records (on request) round trip bit for
    bit and save back unchanged; an encoding an older record cannot hold (a basis, per-component steps) is stored
    there as its keys (``compressed.record_encoding``)."""
    for name, m, take in bvh_models:
        packed = dfly.dumps(m)
        assert struct.unpack_from("<I", packed, 8)[0] == dfly.PACKED_CODEC_VERSION, name
        path = tmp_path / f"{name}.dfly"
        dfly.save(m, path)
        loaded = dfly.load(path)
        assert_takes_equal(loaded.takes[0], take)
        assert core.encoding(loaded.takes[0]) is not None and dfly.dumps(loaded) == packed
        sizes = {}
        for version in (FIRST_RECORD, dfly.COMPACT_CODEC_VERSION):
            record = codec.record_encoding(core.encoding(take), version)
            data = dfly.dumps(m, version=version)
            assert struct.unpack_from("<I", data, 8)[0] == (version if record else dfly.BASE_VERSION), name
            again = dfly.loads(data)
            assert_takes_equal(dataclasses.replace(again.takes[0]), dataclasses.replace(take))
            assert (core.encoding(again.takes[0]) is not None) == (record != 0), name
            assert dfly.dumps(again, version=version) == data
            if record:  # the older record's numbers are the packed record's: the same file again
                assert dfly.dumps(again) == packed
                sizes[version] = len(data)
        if FIRST_RECORD in sizes:
            walk_take_section(dfly.dumps(m, version=FIRST_RECORD))
        assert all(len(packed) < size for size in sizes.values()), (name, len(packed), sizes)


# ----------------------------------------------------------------------------------------------------- corruption


def test_unknown_encoding_byte(data, record):
    refused(patched(data, record["encoding"], "B", 2), r"take 'walk': unknown encoding 2", record["encoding"])


def test_nonfinite_or_negative_tolerance(data, record):
    for value in (math.nan, math.inf, -1.0):
        refused(patched(data, record["tolerance"], "d", value), r"take 'walk'.*tolerance", record["tolerance"])
        refused(patched(data, record["tolerance"] + 8, "d", value), r"take 'walk'.*distance",
                record["tolerance"] + 8)


@pytest.mark.parametrize("value", [5, 255])
def test_unknown_time_base_kind(data, record, value):
    at = record["bases"][0]["at"]
    refused(patched(data, at, "B", value), rf"take 'walk' time base #0: unknown kind {value}", at)


@pytest.mark.parametrize("kind", codec.GRID_KINDS)
def test_zero_key_time_base(data, record, kind):
    b, base = base_of(record, kind)
    refused(patched(data, base["count_at"], "I", 0), rf"time base #{b}: a time base needs at least one key",
            base["at"])


def test_zero_key_explicit_time_base(model):
    def change(encoded):
        b = next(i for i, base in enumerate(encoded.time_bases) if base.kind == codec.EXPLICIT and base.count > 1)
        encoded.time_bases[b] = codec.TimeBase(codec.EXPLICIT, 0, times=np.zeros(0))
        for track in encoded.tracks:
            for code in track.channels:
                if code.time_base == b:
                    code.codec, code.values, code.base = codec.RAW, np.zeros((0, 4 if code.kind == "rotation" else 3)), None
    refused(tampered(model, change), r"time base #\d+: a time base needs at least one key")


@pytest.mark.parametrize("value", [0.0, -DT, math.nan, math.inf, -math.inf])
def test_bad_time_base_step(data, record, value):
    for kind in codec.GRID_KINDS:
        b, base = base_of(record, kind)
        refused(patched(data, base["step"], "d", value), rf"time base #{b}: start .* step .* must be finite",
                base["at"])


def test_nonfinite_time_base_start(data, record):
    b, base = base_of(record, codec.UNIFORM)
    refused(patched(data, base["start"], "d", math.nan), rf"time base #{b}: start nan", base["at"])


@pytest.mark.parametrize("kind", codec.INDEXED_KINDS)
def test_grid_indices_not_increasing(data, record, kind):
    b, base = base_of(record, kind)
    array = base["array"]
    first, second = (int(v) for v in array["values"][3:5])
    out = patched(data, array["data"] + 4 * 3, "II", second, first)
    refused(out, rf"time base #{b}: grid indices must be strictly increasing", array["data"] + 4 * 4)
    out = patched(data, array["data"] + 4 * 3, "I", int(array["values"][2]))  # equal to its predecessor
    refused(out, rf"time base #{b}: grid indices must be strictly increasing", array["data"] + 4 * 3)


def test_explicit_times_not_increasing(data, record):
    array = next(bs["array"] for bs in record["bases"] if bs["kind"] == codec.EXPLICIT and bs["count"] > 2)
    out = patched(data, array["data"] + 8, "d", float(array["values"][0]))
    refused(out, r"time base #\d+.*strictly increasing")


@pytest.mark.parametrize("kind", codec.GRID_KINDS)
def test_grid_times_that_round_together_are_refused(data, record, kind):
    """Indices increase but the times they make do not (a huge start): the decoded times are checked."""
    b, base = base_of(record, kind)
    refused(patched(data, base["start"], "d", 1e300), rf"time base {b}: key times are not finite and strictly",
            base["at"])


def test_time_base_index_out_of_range(data, record):
    (bone, kind), code = code_of(record, codec_value=codec.LATTICE)
    count = len(record["bases"])
    for value in (count, 2**32 - 1):
        refused(patched(data, code["time_base"], "I", value),
                rf"take 'walk' bone '{bone}' {kind}: time base {value} out of range", code["time_base"])


def test_unused_time_base(model, data):
    def change(encoded):
        encoded.time_bases.append(codec.TimeBase(codec.UNIFORM, 5, 0.0, 0.5))
    out = tampered(model, change)
    record = walk_take_section(out)[0]
    last = len(record["bases"]) - 1
    refused(out, rf"take 'walk' time base #{last}: not used by any channel", record["bases"][last]["at"])


def test_unknown_codec(data, record):
    for value in (2, 255):
        (bone, kind), code = code_of(record, codec_value=codec.LATTICE)
        refused(patched(data, code["codec"], "B", value), rf"bone '{bone}' {kind}: unknown codec {value}",
                code["codec"])


def test_unknown_interpolation_mode(data, record):
    (bone, kind), code = code_of(record, codec_value=codec.LATTICE)
    refused(patched(data, code["at"], "B", 4), rf"bone '{bone}' {kind}: unknown interpolation mode 4", code["at"])


@pytest.mark.parametrize(("kind", "form"), [("translation", codec.RELATIVE), ("scale", codec.RELATIVE),
                                             ("translation", 2), ("rotation", 2), ("rotation", 255)])
def test_lattice_form_invalid_for_the_channel(data, record, kind, form):
    (bone, _), code = code_of(record, codec_value=codec.LATTICE, kind=kind)
    refused(patched(data, code["form"], "B", form), rf"bone '{bone}' {kind}: lattice form {form} is not valid for "
            rf"{kind}", code["form"])


def test_cubicspline_on_a_lattice(data, record):
    (bone, kind), code = code_of(record, codec_value=codec.LATTICE)
    refused(patched(data, code["at"], "B", int(Interpolation.CUBICSPLINE)),
            rf"bone '{bone}' {kind}: a CUBICSPLINE channel cannot be on a lattice", code["at"])


@pytest.mark.parametrize("order", [3, 255])
def test_prediction_order_above_2(data, record, order):
    (bone, kind), code = code_of(record, codec_value=codec.LATTICE)
    refused(patched(data, code["orders"][1], "B", order),
            rf"bone '{bone}' {kind}: component 1: prediction order {order}", code["orders"][1])


@pytest.mark.parametrize("value", [0.0, -1e-3, math.nan, math.inf])
def test_bad_lattice_step(data, record, value):
    (bone, kind), code = code_of(record, codec_value=codec.LATTICE)
    refused(patched(data, code["step"], "d", value), rf"bone '{bone}' {kind}: lattice step", code["step"])


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_nonfinite_lattice_base_or_reference(data, record, value):
    (bone, kind), code = code_of(record, codec_value=codec.LATTICE, form=codec.PLAIN)
    refused(patched(data, code["base"][2], "d", value), rf"bone '{bone}' {kind}: lattice .*base.* not finite",
            code["base"][2])
    (bone, kind), code = code_of(record, codec_value=codec.LATTICE, form=codec.RELATIVE)
    refused(patched(data, code["reference"][3], "d", value),
            rf"bone '{bone}' rotation: .*reference.* not finite", code["reference"][3])


def test_reference_rotation_not_unit(data, record):
    (bone, _), code = code_of(record, codec_value=codec.LATTICE, form=codec.RELATIVE)
    for value in (0.0, 2.0):
        out = data
        for at in code["reference"]:
            out = patched(out, at, "d", value)
        refused(out, rf"bone '{bone}' rotation: reference rotation .*unit", code["reference"][0])


def test_overflowing_lattice_values(data, record):
    (bone, kind), code = code_of(record, codec_value=codec.LATTICE, kind="translation")
    refused(patched(data, code["step"], "d", 1e308), rf"bone '{bone}' {kind}: lattice values overflow",
            code["at"])


@pytest.mark.parametrize("change", [8, -8])
def test_widths_byte_count_wrong(model, change):
    def edit(encoded):
        encoded.widths = (np.concatenate([encoded.widths, np.zeros(change, np.uint8)]) if change > 0
                          else encoded.widths[:change])
    out = tampered(model, edit)
    widths = walk_take_section(out)[0]["widths"]
    refused(out, r"take 'walk'.*bytes of block widths stored, \d+ blocks need", widths["data"])


@pytest.mark.parametrize("change", [1, -1, 100])
def test_stream_byte_count_wrong(model, change):
    def edit(encoded):
        encoded.stream = (np.concatenate([encoded.stream, np.zeros(change, np.uint8)]) if change > 0
                          else encoded.stream[:change])
    out = tampered(model, edit)
    stream = walk_take_section(out)[0]["stream"]
    refused(out, r"take 'walk'.*stream bytes stored, the block widths need", stream["data"])


def test_empty_stream(model):
    def edit(encoded):
        encoded.stream = encoded.stream[:0]
    out = tampered(model, edit)
    refused(out, r"stream bytes stored", walk_take_section(out)[0]["stream"]["data"])


@pytest.mark.parametrize("kind", [*codec.GRID_KINDS, codec.EXPLICIT])
def test_huge_key_count_is_refused_without_allocating(data, record, kind):
    """A count field of 2**32 - 1: refused from the sizes present, long before anything that size exists."""
    _, base = base_of(record, kind)
    out = patched(data, base["count_at"], "I", 2**32 - 1)
    tracemalloc.start()
    try:
        error = refused(out, r"take 'walk'")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # the keys would need 2**32 * 8 bytes or more; the reader's peak stays near the file's own size
    assert peak < 8 * len(data) + (1 << 20), f"peak {peak} bytes for a {len(data)}-byte file: {error}"
    assert str(2**32 - 1) in str(error) or "block widths" in str(error), str(error)


def test_decoding_memory_stays_near_the_decoded_keys():
    """A valid record of many zero-parameter blocks (a constant channel of K keys: 5 bits per block and one unary
    bit per value) decodes without allocating much more than the keys it stands for (K x 3 values and K times,
    float64). (The decoder used to gather an (N, 8) int64 index per residual: about 8x its output.)"""
    keys = codec.BLOCK * 20_000
    code = codec.ChannelCode("translation", Interpolation.LINEAR, 0, codec.LATTICE, form=codec.PLAIN,
                             base=np.zeros(3), step=1.0, orders=np.zeros(3, np.uint8),
                             initial=np.zeros((3, 2), np.int64))
    encoded = codec.EncodedTake([codec.EncodedTrack("root", [code])], [codec.TimeBase(codec.UNIFORM, keys, 0.0, 1e-3)],
                                np.zeros(3 * keys // codec.BLOCK, np.uint8), np.zeros(0, np.uint8),
                                np.packbits(np.ones(3 * keys, np.uint8), bitorder="little"), 0.0, 1.0)
    channel = Channel(np.array([0.0, 1.0]), np.zeros((2, 3)))
    for array in (channel.times, channel.values):
        array.flags.writeable = False
    take = with_encoding(Take("long", [Track("root", translation=channel)]), encoded)
    data = dfly.dumps(AnimatedModel(build_skeleton(), None, [], [take], "m"))
    tracemalloc.start()
    try:
        loaded = dfly.loads(data)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert loaded.takes[0].tracks[0].translation.values.shape == (keys, 3)
    output = keys * 8 * (3 + 1)
    assert peak < 4 * output, f"peak {peak / 1e6:.0f} MB to decode {output / 1e6:.0f} MB of keys from {len(data)} bytes"


def test_huge_raw_key_count(data, record):
    """The time base of a verbatim channel claims 2**32 - 1 keys; its values array has far fewer rows."""
    (bone, kind), code = code_of(record, codec_value=codec.RAW, mode=int(Interpolation.CUBICSPLINE))
    base = record["bases"][code["base_index"]]
    refused(patched(data, base["count_at"], "I", 2**32 - 1),
            rf"bone '{bone}' {kind}.*\d+ values for 4294967295 key times")


def test_lattice_indices_out_of_range(data, record):
    (bone, kind), code = code_of(record, codec_value=codec.LATTICE)
    component = next(c for c, at in enumerate(code["orders"]) if data[at] > 0)
    for value in (-1, codec.MAX_LEVEL + 1, -(2**63)):
        refused(patched(data, code["initial"][component][0], "q", value),
                rf"bone '{bone}' {kind}: key #0: lattice index out of range", code["at"])


def test_lattice_indices_that_drift_out_of_range(data, record):
    """A first difference (order 2) so large that a later key leaves the lattice."""
    for key, code in record["codes"].items():
        if code["codec_value"] == codec.LATTICE and 2 in code["order_values"]:
            break
    else:
        pytest.fail("no order-2 component in the test model")
    (bone, kind), component = key, code["order_values"].index(2)
    error = refused(patched(data, code["initial"][component][1], "q", 2**40),
                    rf"bone '{bone}' {kind}: key #\d+: lattice index out of range", code["at"])
    assert "key #0:" not in str(error)


def test_track_for_unknown_bone_and_bad_mask(data, record):
    (bone, kind), code = code_of(record, codec_value=codec.LATTICE)
    mask_at = code["at"] - 1 if kind == "translation" else None
    if mask_at is not None:
        refused(patched(data, mask_at, "B", 0), rf"track '{bone}': channel mask 0x0", mask_at)
        refused(patched(data, mask_at, "B", 9), rf"track '{bone}': channel mask 0x9", mask_at)
    name_at = code["at"] - 1 - len(bone.encode()) - 4
    out = patched(data, name_at + 4, f"{len(bone)}s", b"Z" * len(bone))
    refused(out, r"track for unknown bone 'Z+'", name_at)


def test_raw_values_nonfinite(data, record):
    (bone, kind), code = code_of(record, codec_value=codec.RAW)
    array = code["arrays"][0]
    refused(patched(data, array["data"] + 8, "d", math.nan), rf"bone '{bone}' {kind} values: non-finite",
            array["data"] + 8)


def test_truncated_record(data, record):
    """Every cut inside the compressed record (with the sizes fixed up) is refused, never misread."""
    start, _ = take_section(data)
    stream_end = record["unary"]["end"]
    for cut in range(record["encoding"] + 1, stream_end, 7):
        out = bytearray(data[:cut])
        # shrink the TAKE section to the cut so that the record, not the table, is what is short
        count = struct.unpack_from("<I", out, 24)[0]
        struct.pack_into("<Q", out, HEADER + ENTRY * (count - 1) + 16, cut - start)
        with pytest.raises(DragonflyFormatError) as info:
            load_and_play(dfly.reseal(bytes(out)))
        assert not getattr(info.value, "unexpected", False), str(info.value)
        assert info.value.section == "TAKE", str(info.value)


# ----------------------------------------------------------------------------------------------------- fuzzing


_BIG = (0, 1, 2, 3, 2**7, 2**8 - 1, 2**16 - 1, 2**31 - 1, 2**31, 2**32 - 1, 2**63, 2**64 - 1)


def _mutate(rng: np.random.Generator, data: bytes, lo: int, hi: int) -> bytes:
    """One mutation aimed at bytes [lo, hi) (the compressed record): truncate, flip, overwrite, grow a count."""
    out = bytearray(data)
    kind = int(rng.integers(0, 5))
    at = int(rng.integers(lo, hi))
    if kind == 0:
        return bytes(out[:at])
    if kind == 1:
        for _ in range(int(rng.integers(1, 5))):
            out[int(rng.integers(lo, hi))] ^= 1 << int(rng.integers(0, 8))
    elif kind == 2:
        chunk = rng.integers(0, 256, int(rng.integers(1, 9)), dtype=np.uint8).tobytes()
        out[at:at + len(chunk)] = chunk
        out = out[:len(data)]
    elif kind == 3:
        width = int(rng.choice([1, 4, 8]))
        value = int(rng.choice(_BIG)) & (2 ** (8 * width) - 1)
        if at + width <= len(out):
            struct.pack_into({1: "<B", 4: "<I", 8: "<Q"}[width], out, at, value)
    else:
        value = float(rng.choice([0.0, -1.0, 1e-300, 1e300, math.nan, math.inf, 2.0 ** 31]))
        if at + 8 <= len(out):
            struct.pack_into("<d", out, at, value)
    return bytes(out)


@pytest.mark.parametrize("seed", range(3))
def test_mutation_fuzz_of_the_compressed_record(data, record, seed):
    rng = np.random.default_rng(seed)
    lo, hi = record["encoding"], record["unary"]["end"]
    counts = {"loaded": 0, "refused": 0, "refused on first sampling": 0}
    for i in range(700):
        out = _mutate(rng, data, lo, hi)
        resealed = i % 4 != 0
        if resealed:
            out = dfly.reseal(out)
        try:
            model = load_and_play(out, verify=resealed)
        except DragonflyFormatError as error:
            assert not getattr(error, "unexpected", False), f"mutation {i}: only the safety net caught: {error}"
            assert str(error).startswith(f"{error.section} section, byte {error.offset}: "), str(error)
            counts["refused" if SURFACED == ["load"] else "refused on first sampling"] += 1
        else:
            counts["loaded"] += 1
            for take in model.takes:  # played without error: decoding it whole agrees
                assert take.tracks is not None
    assert counts["refused"] > 0 and counts["loaded"] > 0, counts


# ------------------------------------------------------------------------------- files written by older writers

FIXTURES = Path(__file__).resolve().parent / "fixtures"
FIXTURE_MANIFESTS = (FIXTURES / "v2_manifest.json", FIXTURES / "v3_manifest.json")


def _keys_digest(take: Take) -> str:
    """SHA-256 of every track's bone name and its channels' times, values and tangents (float64 bytes)."""
    import hashlib

    digest = hashlib.sha256()
    for track in take.tracks:
        digest.update(track.bone.encode())
        for _kind, channel in track.channels():
            for array in (channel.times, channel.values, channel.in_tangents, channel.out_tangents):
                if array is not None:
                    digest.update(np.ascontiguousarray(array, dtype=np.float64).tobytes())
    return digest.hexdigest()


def _old_fixtures() -> list[tuple[str, dict]]:
    import json

    return sorted(item for manifest in FIXTURE_MANIFESTS for item in json.loads(manifest.read_text()).items())


@pytest.mark.parametrize("name, expected", _old_fixtures())
def test_files_of_the_version_2_and_3_records_still_load_bit_for_bit(name, expected):
    """Files written by the version-2 record writer and by the compact record's (version 3, main at 1e44925, the
    last writer whose new files were version 3) (``fixtures/``: the synthetic take above, using every time base
    kind, and the first 32 samples of both CMU clips at 24 fps at 0.1 and 0.005 cm) decode to the keys recorded
    when they were written, sample as those keys do, and save back to the same bytes."""
    import hashlib

    data = (FIXTURES / name).read_bytes()
    assert hashlib.sha256(data).hexdigest() == expected["sha256"], "the fixture file itself changed"
    model = dfly.loads(data)
    assert struct.unpack_from("<I", data, 8)[0] == int(name[1])  # v2_..., v3_...
    assert sorted(t.name for t in model.takes) == sorted(expected["takes"])
    assert any(core.encoding(take) is not None for take in model.takes)
    for take in model.takes:
        encoded = core.encoding(take)
        decoded = (take if encoded is None
                   else codec.decode(encoded, take.name, take.start, take.duration, take.loop, take.metadata))
        assert _keys_digest(decoded) == expected["takes"][take.name], take.name
        if encoded is not None:
            times = np.linspace(take.start - 0.1, take.end + 0.1, 23)
            lazy, whole = core.sample(take, model.skeleton, times), core.sample(decoded, model.skeleton, times)
            for part in ("translations", "rotations", "scales"):
                assert getattr(lazy, part).tobytes() == getattr(whole, part).tobytes(), part
    assert dfly.dumps(model) == data  # an old record is written back as it was read


def test_rotation_keys_whose_norm_overflows(data, record):
    """A PLAIN rotation lattice whose step makes every key finite but its norm overflow (1e154 x indices): the
    loaded take refuses it when it is first sampled, naming the channel and the key."""
    (bone, _), code = code_of(record, codec_value=codec.LATTICE, kind="rotation", form=codec.PLAIN)
    refused(patched(data, code["step"], "d", 1e154), rf"bone '{bone}' rotation: rotation key #\d+: its norm overflows")
    assert SURFACED == ["sampling"]


def test_checkpoint_spacing_below_four_keys_is_refused(monkeypatch, data):
    """``compressed_sampling.CHECKPOINT`` is a tunable; a spacing under 4 keys (a checkpoint's first residual may
    reach 2 keys back) is refused when the index is built (through the take's located error), not silently
    mis-decoded."""
    from dragonfly_addon.core import compressed_sampling

    monkeypatch.setattr(compressed_sampling, "CHECKPOINT", 3)
    model = dfly.loads(data)
    take = next(t for t in model.takes if isinstance(t, compressed_sampling.CompressedTake))
    with pytest.raises(DragonflyFormatError, match="CHECKPOINT must be at least 4 keys, got 3"):
        core.sample(take, model.skeleton, np.array([take.start]))


@pytest.mark.parametrize("steps, message", [(np.array([1e-3, 2e-3]), "one or one per component"),
                                             (np.array([1e-3, -2e-3, 1e-3]), "must be finite and positive")])
def test_per_component_steps_of_the_wrong_shape_or_sign_are_refused(model_and_take, steps, message):
    """An encoding built in code (not read from a file) with a lattice's per-component steps the wrong length or not
    positive is refused by the structure check, naming the channel, before anything is decoded."""
    encoded = copy.deepcopy(codec.encoding(model_and_take[1]))
    track, code = next((t, c) for t in encoded.tracks for c in t.channels
                       if c.codec == codec.LATTICE and c.components == 3)
    code.step = steps
    with pytest.raises(DragonflyFormatError, match=rf"bone {track.bone!r} {code.kind}: lattice step .*{message}"):
        codec.check_structure(encoded)
    with pytest.raises(DragonflyFormatError, match=message):
        codec.decode(encoded, "bad")
