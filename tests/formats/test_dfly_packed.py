"""The packed compressed-take record (.dfly format version 5, take encoding 3): exact round trips of the encoder's
takes and of hand-built lattices with per-component steps and a basis, the numbers it stores, one refusal per kind
of damage (each at its byte offset), a mutation fuzz.

:func:`walk_packed` reads the layout ``docs/dfly-format.md`` documents independently of the reader and gives the
offset of every field; damage is resealed (checksums recomputed) so the structural check under test refuses it.
"""

from __future__ import annotations

import copy
import dataclasses
import struct

import numpy as np
import pytest
from test_dfly_compressed import (
    SURFACED,
    assert_takes_equal,
    build_skeleton,
    compressed_model,
    load_and_play,
    patched,
    refused,
    take_section,
)

from dragonfly_addon import core
from dragonfly_addon.core import AnimatedModel, DragonflyFormatError, Interpolation, Take, dfly
from dragonfly_addon.core import compressed as codec
from dragonfly_addon.core.transforms import quat_multiply, quat_normalize

PACKED = dfly.PACKED_CODEC_VERSION


# ----------------------------------------------------------------------------------------------------- the layout


class Reader:
    def __init__(self, data: bytes, pos: int):
        self.data, self.pos = data, pos

    def u8(self) -> int:
        self.pos += 1
        return self.data[self.pos - 1]

    def take(self, n: int) -> bytes:
        self.pos += n
        return self.data[self.pos - n:self.pos]

    def varint(self) -> int:
        value = shift = 0
        while True:
            byte = self.u8()
            value |= (byte & 0x7F) << shift
            shift += 7
            if not byte & 0x80:
                return value

    def zigzag(self) -> int:
        v = self.varint()
        return (v >> 1) ^ -(v & 1)

    def string(self) -> str:
        n = struct.unpack_from("<I", self.data, self.pos)[0]
        self.pos += 4
        return self.take(n).decode()


def walk_packed(data: bytes, bones: list[str]) -> list[dict]:
    """Every take of a version-5 file's TAKE section: the offset of each field of its packed record (``at``) and the
    numbers read, following ``docs/dfly-format.md`` only."""
    start, end = take_section(data)
    r, takes = Reader(data, start), []
    while r.pos < end:
        take = {"at": {}}
        take["name"] = r.string()
        r.take(17)
        r.string()
        encoding = r.u8()
        take["encoding"] = encoding
        if encoding != codec.PACKED_ENCODING:
            break  # the walker reads packed records only (the test models' compressed take comes first)
        at = take["at"]
        at["flags"] = r.pos
        flags = r.u8()
        at["tolerance"] = r.pos
        take["tolerance"], take["distance"] = struct.unpack("<dd", r.take(16))
        take["bases"] = []
        for _ in range(r.varint()):
            base = {"at": r.pos}
            byte = r.u8()
            base["kind"], count = byte & 7, r.varint()
            base["count"] = count
            if base["kind"] == codec.EXPLICIT:
                base["times"] = np.frombuffer(r.take(8 * count), "<f8")
            else:
                base["start_at"] = r.pos
                base["start"] = r.zigzag() if byte & 16 else struct.unpack("<d", r.take(8))[0]
                base["step_at"] = r.pos
                base["step"] = r.varint() if byte & 32 else struct.unpack("<d", r.take(8))[0]
                if base["kind"] in codec.INDEXED_KINDS:
                    gaps = [r.varint() for _ in range(count)]
                    base["indices"] = np.cumsum([gaps[0]] + [g + 1 for g in gaps[1:]])
            take["bases"].append(base)
        at["tracks"] = r.pos
        if flags & 1:
            bits = np.unpackbits(np.frombuffer(r.take(-(-len(bones) // 8)), np.uint8), bitorder="little")
            names = [bones[i] for i in np.flatnonzero(bits)]
        else:
            names = []
            for _ in range(r.varint()):
                index = r.varint()
                names.append(bones[index - 1] if index else r.take(r.varint()).decode())
        at["masks"] = r.pos
        raw = np.unpackbits(np.frombuffer(r.take(-(-3 * len(names) // 8)), np.uint8), bitorder="little")
        masks = [int(raw[3 * t] | raw[3 * t + 1] << 1 | raw[3 * t + 2] << 2) for t in range(len(names))]
        take["codes"], previous = {}, 0
        for bone, mask in zip(names, masks):
            for bit, kind in ((1, "translation"), (2, "rotation"), (4, "scale")):
                if not mask & bit:
                    continue
                code = {"at": r.pos}
                head = r.u8()
                code["mode"], code["lattice"] = head & 3, head >> 2 & 1
                mode = head >> 3 & 3
                code["base_mode"], code["base_at"] = mode, r.pos
                code["base"] = r.varint() if mode == 2 else previous + (mode == 1)
                previous = code["base"]
                keys, width = take["bases"][code["base"]]["count"], codec.CHANNEL_WIDTH[kind]
                if not code["lattice"]:
                    code["values_at"] = r.pos
                    r.take(8 * keys * width * (3 if code["mode"] == 3 else 1))
                    take["codes"][(bone, kind)] = code
                    continue
                relative, basis, per = head >> 5 & 1, head >> 6 & 1, head >> 7 & 1
                components = 3 if relative else width
                code.update(relative=relative, has_basis=basis, per_component=per, components=components)
                code["orders_at"] = r.pos
                orders = r.u8()
                code["orders"] = [orders >> 2 * c & 3 for c in range(components)]
                code["steps_at"] = r.pos
                code["steps"] = codec.steps_from_bits(np.frombuffer(r.take(2 * (components if per else 1)), "<u2"))
                code["multiples_at"] = r.pos
                code["multiples"] = [r.zigzag() for _ in range(components)]
                for part, present in (("reference", relative), ("basis", basis)):
                    if present:
                        code[f"{part}_at"] = r.pos
                        code[part] = np.frombuffer(r.take(6), "<i2")
                code["initial_at"], code["initial"] = r.pos, []
                for order in code["orders"]:
                    first = r.varint() if order >= 1 else 0
                    second = r.zigzag() if order == 2 else 0
                    code["initial"].append((first, second))
                take["codes"][(bone, kind)] = code
        blocks = sum(-(-(take["bases"][c["base"]]["count"] - o) // 32) for c in take["codes"].values()
                     if c["lattice"] for o in c["orders"])
        at["widths"] = r.pos
        bits = np.unpackbits(np.frombuffer(data, np.uint8, end - r.pos, r.pos), bitorder="little")
        ones = np.flatnonzero(bits)[:blocks]
        n = np.diff(ones, prepend=-1) - 1
        first = ones[-1] + 1 + np.cumsum(n) - n if blocks else []
        widths, k = [], 0
        for b in range(blocks):
            v = (1 << int(n[b])) | sum(int(bits[first[b] + j]) << j for j in range(int(n[b])))
            zz = v - 1
            k += (zz >> 1) ^ -(zz & 1)
            widths.append(k)
        length = (int(ones[-1]) + 1 + int(n.sum())) if blocks else 0
        r.pos += -(-length // 8)
        take["widths"] = widths
        at["stream"] = r.pos
        keys_per_block = []
        for c in take["codes"].values():
            if c["lattice"]:
                for o in c["orders"]:
                    left = take["bases"][c["base"]]["count"] - o
                    keys_per_block += [min(32, left - 32 * i) for i in range(-(-left // 32))]
        r.take(-(-sum(w * s for w, s in zip(widths, keys_per_block)) // 8))
        at["unary_length"] = r.pos
        at["unary"] = r.pos + 1 if r.data[r.pos] < 128 else None
        r.take(r.varint())
        take["names"], take["masks"] = names, masks
        takes.append(take)
    return takes


# ----------------------------------------------------------------------------------------------------- builders


def hand_encoding(channels: list[tuple[str, codec.ChannelCode, np.ndarray]], keys: int,
                  order: int = 1) -> codec.EncodedTake:
    """An encoding of lattice channels ``(bone, code, q (keys, C'))`` built by hand (no encoder): each component
    predicted with ``order``, every block's parameter the bit length of its largest residual (so every high part is
    0), one uniform time base."""
    tracks, residuals, widths, sizes = [], [], [], []
    for bone, code, q in channels:
        code.orders = np.full(q.shape[1], order, np.uint8)
        code.initial = np.zeros((q.shape[1], 2), np.int64)
        for c in range(q.shape[1]):
            d = np.diff(q[:, c], n=order)
            code.initial[c, 0] = q[0, c]
            if order == 2:
                code.initial[c, 1] = q[1, c] - q[0, c]
            r = np.where(d >= 0, 2 * d, -2 * d - 1).astype(np.uint64)
            for b in range(0, len(r), codec.BLOCK):
                block = r[b:b + codec.BLOCK]
                widths.append(int(block.max()).bit_length())
                sizes.append(len(block))
            residuals.append(r)
        if tracks and tracks[-1].bone == bone:
            tracks[-1].channels.append(code)
        else:
            tracks.append(codec.EncodedTrack(bone, [code]))
    widths = np.array(widths, np.uint8)
    values = np.concatenate(residuals)
    stream = codec.pack_bits(values, widths, np.array(sizes))
    unary = np.packbits(np.ones(len(values), np.uint8), bitorder="little")
    base = codec.TimeBase(codec.UNIFORM_RATE, keys, 0.0, 30.0)
    return codec.EncodedTake(tracks, [base], widths, stream, unary, 0.001, 0.1)


def lattice_code(kind: str, values: np.ndarray, steps, basis=None, reference=None) -> tuple[codec.ChannelCode,
                                                                                          np.ndarray]:
    """A LATTICE code of ``values`` (translations, or rotations with a reference and an optional basis) on the
    record's numbers (``record_step``, ``record_rotation``, ``record_base``) and its indices, rounded to nearest,
    as ``lattice.grid`` does."""
    steps = codec.record_step(np.asarray(steps, np.float64)) if np.ndim(steps) else codec.record_step(steps)
    form = codec.PLAIN
    if kind == "rotation":
        form = codec.RELATIVE
        reference = codec.record_rotation(reference)
        conj = reference * np.array([-1, -1, -1, 1])
        relative = quat_multiply(np.broadcast_to(conj, values.shape), values)
        relative = np.where(relative[:, 3:4] < 0, -relative, relative)
        values = relative[:, :3]
        if basis is not None:
            basis = codec.record_rotation(basis)
            values = codec.in_basis(values, codec.basis_matrix(basis).T)
    base = codec.record_base(values.min(axis=0), steps)
    q = np.rint((values - base) / steps).astype(np.int64)
    code = codec.ChannelCode(kind, Interpolation.LINEAR, 0, codec.LATTICE, form=form, reference=reference,
                             base=base, step=steps, basis=basis)
    return code, q


def hand_model(keys: int = 70, seed: int = 5) -> tuple[AnimatedModel, Take]:
    """A model whose take is a hand-built encoding: a rotation on a basis with one step per component, a rotation
    with one step, a translation with one step per component; decoded by the decoder."""
    rng = np.random.default_rng(seed)
    t = np.arange(keys) / 30.0
    axis = quat_normalize(np.stack([np.sin(t), np.cos(2 * t), 0.3 + 0 * t, 2 + np.sin(3 * t)], axis=1))
    spin = quat_normalize(np.stack([0.2 * np.sin(5 * t), 0.1 * np.cos(t), np.sin(t) * 0.4, 1 + 0 * t], axis=1))
    moves = np.stack([np.sin(t) * 3, np.cos(t) * 2 + 1, t], axis=1) + rng.normal(0, 0.01, (keys, 3))
    lever = quat_normalize(np.array([0.3, -0.2, 0.5, 0.8]))
    codes = [("root", *lattice_code("translation", moves, [1e-3, 2.5e-3, 4e-4])),
             ("root", *lattice_code("rotation", axis, [2e-4, 7e-4, 3e-5], basis=lever, reference=axis[keys // 2])),
             ("spine", *lattice_code("rotation", spin, 1e-4, reference=spin[0]))]
    encoded = hand_encoding(codes, keys)
    take = codec.decode(encoded, "hand", metadata={"built": "by hand"})
    return AnimatedModel(build_skeleton(), None, [], [take], "hand"), take


@pytest.fixture(scope="module")
def model_and_take():
    return compressed_model()


@pytest.fixture(scope="module")
def data(model_and_take):
    return dfly.dumps(model_and_take[0])


@pytest.fixture(scope="module")
def record(data, model_and_take):
    return walk_packed(data, model_and_take[0].skeleton.names)[0]


@pytest.fixture(scope="module")
def hand():
    return hand_model()


@pytest.fixture(scope="module")
def hand_data(hand):
    return dfly.dumps(hand[0])


@pytest.fixture(scope="module")
def hand_record(hand_data, hand):
    return walk_packed(hand_data, hand[0].skeleton.names)[0]


# ----------------------------------------------------------------------------------------------------- round trips


def test_new_files_hold_the_packed_record(model_and_take, data):
    """The encoder's take is written in version 5, take encoding 3, smaller than the compact record; it loads bit for
    bit (lazily) and saves back to the same bytes, and to the older records on request."""
    model, take = model_and_take
    assert struct.unpack_from("<I", data, 8)[0] == PACKED
    assert codec.packed_exact(core.encoding(take)) and codec.table_float32(core.encoding(take))
    compact = dfly.dumps(model, version=dfly.COMPACT_CODEC_VERSION)
    assert len(data) < len(compact)
    loaded = dfly.loads(data)
    assert isinstance(loaded.takes[0], core.compressed_sampling.CompressedTake)
    assert loaded.takes[0]._floats.dtype == np.float32  # the loaded take's lattice numbers stay float32
    assert_takes_equal(loaded.takes[0], take)
    assert_takes_equal(loaded.takes[1], model.takes[1])
    assert dfly.dumps(loaded) == data
    assert dfly.dumps(loaded, version=dfly.COMPACT_CODEC_VERSION) == compact
    times = np.linspace(take.start - 0.1, take.end + 0.1, 37)
    lazy, whole = core.sample(dfly.loads(data).takes[0], model.skeleton, times), core.sample(take, model.skeleton, times)
    for part in ("translations", "rotations", "scales"):
        assert getattr(lazy, part).tobytes() == getattr(whole, part).tobytes(), part


def test_walker_agrees_with_the_encoding(record, model_and_take):
    """The documented layout, read independently, gives back the encoder's numbers."""
    encoded = core.encoding(model_and_take[1])
    assert (record["tolerance"], record["distance"]) == (encoded.tolerance, encoded.distance)
    assert record["names"] == [t.bone for t in encoded.tracks]
    assert record["widths"] == encoded.widths.tolist()
    for a, b in zip(record["bases"], encoded.time_bases):
        assert (a["kind"], a["count"]) == (b.kind, b.count)
        if b.kind in codec.GRID_KINDS:
            assert (a["start"], a["step"]) == (b.start, b.step)
    for track in encoded.tracks:
        for code in track.channels:
            walked = record["codes"][(track.bone, code.kind)]
            assert walked["base"] == code.time_base and walked["mode"] == int(code.interpolation)
            if code.codec != codec.LATTICE:
                continue
            steps = np.broadcast_to(code.step, (code.components,))
            assert np.array_equal(np.broadcast_to(walked["steps"], (code.components,)), steps)
            assert np.array_equal(np.array(walked["multiples"]) * steps, code.base)
            assert walked["orders"] == code.orders.tolist()
            assert walked["initial"] == [tuple(int(v) for v in row) for row in code.initial]
            if code.form == codec.RELATIVE:
                assert np.array_equal(codec.rotation_from_int16(walked["reference"]), code.reference)


def test_hand_built_steps_per_component_and_a_basis_round_trip(hand, hand_data, hand_record):
    """Per-component steps and a basis (which no older record holds) are stored, loaded lazily and sampled bit for
    bit as the decoder decodes them; saving again writes the same bytes; older versions store the keys."""
    model, take = hand
    encoded = core.encoding(take)
    assert codec.packed_exact(encoded) and not codec.compact_exact(encoded)
    walked = hand_record["codes"]
    assert walked[("root", "rotation")]["has_basis"] and walked[("root", "rotation")]["per_component"]
    assert walked[("root", "translation")]["per_component"] and not walked[("spine", "rotation")]["per_component"]
    assert np.array_equal(codec.rotation_from_int16(walked[("root", "rotation")]["basis"]),
                          encoded.tracks[0].channels[1].basis)
    loaded = dfly.loads(hand_data)
    assert_takes_equal(loaded.takes[0], take)
    back = core.encoding(loaded.takes[0])
    for a, b in zip((c for t in back.tracks for c in t.channels), (c for t in encoded.tracks for c in t.channels)):
        assert np.asarray(a.step).tobytes() == np.asarray(b.step).tobytes()
        assert a.base.tobytes() == b.base.tobytes()
        assert (a.basis is None) == (b.basis is None) and (a.basis is None or a.basis.tobytes() == b.basis.tobytes())
    times = np.linspace(-0.05, take.end + 0.05, 29)
    lazy = core.sample(dfly.loads(hand_data).takes[0], model.skeleton, times)
    whole = core.sample(take, model.skeleton, times)
    for part in ("translations", "rotations", "scales"):
        assert getattr(lazy, part).tobytes() == getattr(whole, part).tobytes(), part
    assert dfly.dumps(loaded) == hand_data
    older = dfly.loads(dfly.dumps(loaded, version=dfly.COMPACT_CODEC_VERSION))
    assert core.encoding(older.takes[0]) is None  # no older record holds a basis: the keys
    assert_takes_equal(dataclasses.replace(older.takes[0]), dataclasses.replace(take))


def test_hand_built_values_follow_the_documented_dequantisation(hand):
    """A basis lattice plays back as reference * (M(basis) @ (B * step + q * step), w rebuilt), per component."""
    _model, take = hand
    code = core.encoding(take).tracks[0].channels[1]
    keys = np.array(next(t for t in take.tracks if t.bone == "root").rotation.values)
    conj = code.reference * np.array([-1, -1, -1, 1])
    relative = quat_multiply(np.broadcast_to(conj, keys.shape), keys)
    along = codec.in_basis(relative[:, :3], codec.basis_matrix(code.basis).T)
    q = np.rint((along - code.base) / code.step)
    assert np.abs((along - code.base) / code.step - q).max() < 1e-6  # every key on the lattice
    assert np.abs(q.max(axis=0) * code.step - 0).min() >= 0 and q.min() >= 0


def test_the_numbers_the_record_stores():
    """``record_step`` gives 16-bit floats (idempotent, within 2**-8 of the step); ``record_base`` an integer
    multiple of the step with at most BASE_BITS significant bits, at or below the minimum, a float32;
    ``record_rotation`` a unit quaternion that three int16 numbers rebuild exactly, near the rotation."""
    rng = np.random.default_rng(3)
    steps = 10.0 ** rng.uniform(-7, 1, 200)
    stored = codec.record_step(steps)
    assert np.array_equal(codec.record_step(stored), stored)
    assert (np.abs(stored / steps - 1) <= 2 ** -8).all()
    assert np.array_equal(codec.steps_from_bits(codec.step_bits(stored)), stored)
    assert isinstance(codec.record_step(0.001), float)
    minimum = rng.uniform(-100, 100, 200) * 10.0 ** rng.uniform(-3, 3, 200)
    base = codec.record_base(minimum, stored)
    multiples = base / stored
    assert (base <= minimum).all() and np.array_equal(multiples, np.rint(multiples))
    odd = [abs(int(m)) >> ((abs(int(m)) & -abs(int(m))).bit_length() - 1) for m in multiples if m]
    assert all(m.bit_length() <= codec.BASE_BITS for m in odd)
    assert np.array_equal(base.astype(np.float32).astype(np.float64), base)
    assert ((minimum - base) / stored < np.maximum(1.0, np.abs(multiples) * 2.0 ** (1 - codec.BASE_BITS)) + 1).all()
    for q in quat_normalize(rng.normal(size=(100, 4))):
        r = codec.record_rotation(q)
        # near: w is rebuilt, so a small w moves most (precision does not matter, only that both ends agree)
        assert abs(np.linalg.norm(r) - 1) < 1e-12 and abs(abs(r @ q) - 1) < 1e-5
        triple = codec.rotation_int16(r)
        assert triple is not None and codec.rotation_from_int16(triple).tobytes() == r.tobytes()
        assert np.array_equal(codec.reference_from_float32(r.astype(np.float32)), r)  # float32 tables hold it
    assert codec.rotation_int16(quat_normalize(np.array([0.1, 0.2, 0.3, 0.9]))) is None  # not int16-made


def tracks_reversed(take: Take) -> Take:
    """The hand-built ``take`` with its tracks in reverse skeleton order (the same codes and lattice indices)."""
    encoded = core.encoding(take)
    channels = [(t.bone, copy.deepcopy(c), _indices(encoded, t.bone, c.kind))
                for t in reversed(encoded.tracks) for c in t.channels]
    return codec.decode(hand_encoding(channels, encoded.time_bases[0].count), "reordered")


def test_tracks_out_of_skeleton_order_are_named_one_by_one(hand):
    """Tracks in skeleton order are a bitmap; out of order, each names its bone by index; the record size follows
    (``take_record_size(take, skeleton)`` is what the writer writes; without the skeleton, names are spelt out)."""
    model, take = hand
    reordered = tracks_reversed(take)
    data = dfly.dumps(dataclasses.replace(model, takes=[reordered]))
    walked = walk_packed(data, model.skeleton.names)[0]
    assert walked["names"] == ["spine", "root"] and not data[walked["at"]["flags"]] & 1
    start, end = take_section(data)
    assert end - start == codec.take_record_size(reordered, model.skeleton)
    # by index, a track costs one varint; by name, a 0, the name's length and the name
    assert codec.take_record_size(reordered) - codec.take_record_size(reordered, model.skeleton) == sum(
        1 + len(track.bone) for track in reordered.tracks)
    loaded = dfly.loads(data)
    assert_takes_equal(loaded.takes[0], reordered)
    by_bone = {t.bone: t for t in take.tracks}
    for track in loaded.takes[0].tracks:  # the same keys as the take in skeleton order
        for kind, channel in track.channels():
            assert channel.values.tobytes() == getattr(by_bone[track.bone], kind).values.tobytes()


def _indices(encoded: codec.EncodedTake, bone: str, kind: str) -> np.ndarray:
    """The lattice indices (K, C') of one channel of ``encoded``."""
    counts = codec.lattice_counts(encoded.tracks, encoded.time_bases)
    _, sizes = codec.block_layout(counts)
    residuals = codec.rice_decode(encoded, sizes)
    bounds, component = np.concatenate([[0], np.cumsum(counts)]), 0
    for track in encoded.tracks:
        for code in track.channels:
            if code.codec != codec.LATTICE:
                continue
            keys = encoded.time_bases[code.time_base].count
            q = np.stack([codec.reconstruct(residuals[bounds[component + c]:bounds[component + c + 1]],
                                            int(code.orders[c]), code.initial[c], keys)
                          for c in range(code.components)], axis=1)
            if (track.bone, code.kind) == (bone, kind):
                return q
            component += code.components
    raise AssertionError((bone, kind))


def test_a_layered_file_with_a_packed_take():
    """A packed take beside a layered one: version 5 with the LAYR section, read back with both."""
    from test_dfly import build_model
    from test_dfly_layers import _edited

    model = _edited(build_model(vertices=12, bones=5))[1]
    source = dataclasses.replace(model.takes[0], name="walk2", layers=None)
    take, _ = core.compress(source, model.skeleton, 1e-3 * model.skeleton.height(), resample=None)
    assert core.encoding(take) is not None
    both = dataclasses.replace(model, takes=[*model.takes, take])
    data = dfly.dumps(both)
    assert struct.unpack_from("<I", data, 8)[0] == PACKED
    loaded = dfly.loads(data)
    assert any(getattr(t, "layers", None) is not None for t in loaded.takes)
    assert core.encoding(loaded.takes[-1]) is not None and dfly.dumps(loaded) == data


# ----------------------------------------------------------------------------------------------------- corruption


def code_of(record: dict, kind: str | None = None, **wanted) -> tuple[tuple[str, str], dict]:
    for key, code in record["codes"].items():
        if (kind is None or key[1] == kind) and all(code.get(k) == v for k, v in wanted.items()):
            return key, code
    raise AssertionError(f"no such channel code {wanted}")


def test_unknown_record_flags(data, record):
    refused(patched(data, record["at"]["flags"], "B", 0x82), "unknown record flags 0x82", record["at"]["flags"])


def test_negative_tolerance(data, record):
    refused(patched(data, record["at"]["tolerance"], "d", -1.0), "codec tolerance -1.0", record["at"]["tolerance"])


def test_unknown_time_base_kind_byte(data, record):
    at = record["bases"][0]["at"]
    refused(patched(data, at, "B", 0x0F), "unknown kind byte 0xf", at)


def test_zero_integer_step(data, record):
    base = next(b for b in record["bases"] if b["kind"] == codec.UNIFORM_RATE)
    assert data[base["at"]] & 32  # the rate is an integer: a varint
    refused(patched(data, base["step_at"], "B", 0), "the step positive", base["at"])


def test_track_bitmap_past_the_skeleton(data, record, model_and_take):
    bones = len(model_and_take[0].skeleton.names)
    at = record["at"]["tracks"]
    refused(patched(data, at, "B", data[at] | 1 << bones), f"bit {bones} is set", at)


def test_empty_channel_mask(data, record):
    at = record["at"]["masks"]
    refused(patched(data, at, "B", data[at] & ~7), "channel mask 0", at)


def test_time_base_mode_3(data, record):
    (_bone, _kind), code = code_of(record, lattice=1)
    refused(patched(data, code["at"], "B", data[code["at"]] | 0x18), "time base mode 3", code["at"])


def test_time_base_without_keys(data, record):
    base = next(b for b in record["bases"] if b["kind"] == codec.EXPLICIT)
    refused(spliced(data, base["at"] + 1, varint(0)), "a time base needs at least one key", base["at"])


def test_lattice_channel_on_a_one_key_time_base(data, record):
    """A uniform time base used by one lattice channel only, its count made 1."""
    users = {}
    for key, code in record["codes"].items():
        users.setdefault(code["base"], []).append((key, code))
    b, ((_key, code),) = next((b, u) for b, u in users.items() if len(u) == 1 and u[0][1]["lattice"]
                              and record["bases"][b]["kind"] in (codec.UNIFORM, codec.UNIFORM_RATE))
    refused(spliced(data, record["bases"][b]["at"] + 1, varint(1)),
            f"a lattice channel needs at least 2 keys, time base #{b} has 1", code["at"])


def test_time_base_no_channel_uses(data, record):
    """The last channels name their time bases as "the next one": the first of them made "the previous one"
    leaves the last base unused."""
    (_bone, _kind), code = code_of(record, lattice=1, base=len(record["bases"]) - 2, base_mode=1)
    last = len(record["bases"]) - 1
    assert [c["base"] for c in record["codes"].values()].count(last) == 1
    refused(patched(data, code["at"], "B", data[code["at"]] & ~0x18), f"time base #{last}: not used by any channel",
            record["bases"][last]["at"])


def test_two_tracks_of_one_bone_by_index(hand):
    """Tracks out of skeleton order name their bones by index: the second made the first's bone."""
    model, take = hand
    data = dfly.dumps(dataclasses.replace(model, takes=[tracks_reversed(take)]))
    at = walk_packed(data, model.skeleton.names)[0]["at"]["tracks"]
    assert data[at] == 2 and data[at + 1] < 0x80 and data[at + 2] < 0x80  # two tracks, one-byte indices
    refused(patched(data, at + 2, "B", data[at + 1]), "bone 'spine' has two tracks", at + 2)


def test_time_base_out_of_range(data, record):
    (_bone, _kind), code = code_of(record, base_mode=2)
    assert data[code["base_at"]] < 0x80  # a one-byte varint
    refused(patched(data, code["base_at"], "B", 0x7F), "time base 127 out of range", code["at"])


def test_verbatim_channel_with_lattice_bits(data, record):
    (_bone, _kind), code = code_of(record, lattice=0)
    refused(patched(data, code["at"], "B", data[code["at"]] | 0x20), "verbatim channel with lattice bits",
            code["at"])


def test_relative_form_on_a_translation(data, record):
    _, code = code_of(record, "translation", lattice=1)
    refused(patched(data, code["at"], "B", data[code["at"]] | 0x20), "lattice form 1 is not valid for translation",
            code["at"])


def test_basis_without_the_relative_form(data, record):
    (_bone, _kind), code = code_of(record, lattice=1, relative=0)
    refused(patched(data, code["at"], "B", data[code["at"]] | 0x40), "a basis needs the relative form", code["at"])


def test_cubicspline_on_a_lattice(data, record):
    (_bone, _kind), code = code_of(record, lattice=1)
    refused(patched(data, code["at"], "B", data[code["at"]] | 3), "CUBICSPLINE channel cannot be on a lattice",
            code["at"])


def test_prediction_order_3(data, record):
    (_bone, _kind), code = code_of(record, lattice=1, relative=1)
    refused(patched(data, code["orders_at"], "B", 3), "component 0: prediction order 3", code["orders_at"])
    refused(patched(data, code["orders_at"], "B", 0x40), "component 3: prediction order 1", code["orders_at"])


@pytest.mark.parametrize("bits, message", [(0x7F80, "inf"), (0x0000, "0.0"), (0x8000, "-0.0"), (0xBF80, "-1.0")])
def test_bad_lattice_step(data, record, bits, message):
    (_bone, _kind), code = code_of(record, lattice=1)
    refused(patched(data, code["steps_at"], "H", bits), f"lattice step {message} must be finite and positive",
            code["steps_at"])


def spliced(data: bytes, at: int, new: bytes) -> bytes:
    """``data`` with the varint at ``at`` replaced by the bytes ``new`` (the TAKE section, the file's last, resized),
    resealed."""
    end = Reader(data, at)
    end.varint()
    return replaced(data, at, end.pos - at, new)


def replaced(data: bytes, at: int, length: int, new: bytes) -> bytes:
    """``data`` with its ``length`` bytes at ``at`` replaced by ``new`` (the TAKE section, the file's last, resized),
    resealed."""
    out = bytearray(data[:at] + new + data[at + length:])
    table_at = 32 + 32 * [data[32 + 32 * i:36 + 32 * i] for i in range(8)].index(b"TAKE")
    size = struct.unpack_from("<Q", data, table_at + 16)[0]
    struct.pack_into("<Q", out, table_at + 16, size + len(new) - length)
    return dfly.reseal(bytes(out))


def varint(value: int) -> bytes:
    return codec._varint(value)


def test_base_multiple_out_of_range(hand_data, hand_record):
    (_bone, _kind), code = code_of(hand_record, lattice=1, relative=0)
    refused(spliced(hand_data, code["multiples_at"], varint(2 ** 56)), "base multiple out of range",
            code["multiples_at"])


def test_initial_index_above_the_lattice(data, record):
    (_bone, _kind), code = code_of(record, lattice=1, relative=1)
    assert code["orders"][0] >= 1
    refused(spliced(data, code["initial_at"], varint(codec.MAX_LEVEL + 1)),
            rf"component 0 initial index: {codec.MAX_LEVEL + 1} is out of range", code["initial_at"])


def test_block_parameter_code_too_long(data, record):
    at = record["at"]["widths"]
    refused(patched(data, at, "B", 0), "block parameters: block 0: a difference code of", at)


@pytest.mark.parametrize("first, message", [((-16,), "block 0 is -16 bits wide"), ((31, 32), "block 1 is 32 bits wide"),
                                            ((32,), "block 0: a difference code of 6 prefix bits")])
def test_block_parameter_out_of_range(data, record, model_and_take, first, message):
    """Block parameters whose differences add up to a width outside 0 .. MAX_WIDTH."""
    at = record["at"]["widths"]
    widths = core.encoding(model_and_take[1]).widths.astype(np.int64)
    old = codec.pack_width_deltas(widths)
    assert data[at:at + len(old)] == old  # the documented code, as the walker read it
    bad = widths.copy()
    bad[:len(first)] = first
    refused(replaced(data, at, len(old), codec.pack_width_deltas(bad)), f"block parameters: {message}", at)


def test_truncated_record(data, record):
    """Cutting the record anywhere (the section and file shortened with it) is refused at load, never allocating."""
    start, end = take_section(data)
    for cut in sorted(set(np.linspace(record["at"]["flags"], end - 1, 40).astype(int))):
        cut_data = data[:cut] + bytes(-cut % 16)
        out = bytearray(cut_data)
        table_at = 32 + 32 * [data[32 + 32 * i:36 + 32 * i] for i in range(8)].index(b"TAKE")
        struct.pack_into("<Q", out, table_at + 16, cut - start)
        with pytest.raises(DragonflyFormatError):
            load_and_play(dfly.reseal(bytes(out)))


def test_huge_key_count_is_refused_without_allocating(data, record):
    """A uniform time base claiming 2**32 - 1 keys: its lattice blocks' parameters are not in the section, which is
    found before anything is allocated for them."""
    import tracemalloc

    base = record["bases"][0]
    assert base["kind"] in codec.GRID_KINDS and base["kind"] not in codec.INDEXED_KINDS
    huge = spliced(data, base["at"] + 1, varint(2 ** 32 - 1))
    tracemalloc.start()
    try:
        refused(huge, "block parameters: .* blocks need at least .* bytes", None)
        assert tracemalloc.get_traced_memory()[1] < 20e6
    finally:
        tracemalloc.stop()


def _mutate(rng: np.random.Generator, data: bytes, lo: int, hi: int) -> bytes:
    out = bytearray(data)
    for _ in range(int(rng.integers(1, 4))):
        at = int(rng.integers(lo, hi))
        out[at] = int(rng.integers(0, 256)) if rng.random() < 0.5 else out[at] ^ (1 << int(rng.integers(0, 8)))
    return dfly.reseal(bytes(out))


@pytest.mark.parametrize("which", ["encoder", "hand"])
def test_mutation_fuzz_of_the_packed_record(which, data, record, hand_data, hand_record):
    """Random damage inside the packed record: every file loads and plays, or raises DragonflyFormatError naming
    the TAKE section and a byte offset, nothing else."""
    source, walked = (data, record) if which == "encoder" else (hand_data, hand_record)
    _start, end = take_section(source)
    rng = np.random.default_rng(11)
    counts = {"refused": 0, "loaded": 0}
    for _ in range(300):
        mutated = _mutate(rng, source, walked["at"]["flags"], end)
        try:
            load_and_play(mutated)
        except DragonflyFormatError as error:
            assert error.section is not None and error.offset is not None, str(error)
            counts["refused"] += 1
        else:
            counts["loaded"] += 1
    assert counts["refused"] > 0, counts
    assert SURFACED == [] or SURFACED in (["load"], ["sampling"])


def test_padding_bits_that_are_not_zero(data, record):
    """The channel masks' and the block parameters' last byte: bits after the last field must be 0."""
    masks = len(record["names"]) * 3
    assert masks % 8, "the test model's masks end inside a byte"
    at = record["at"]["masks"] + masks // 8
    refused(patched(data, at, "B", data[at] | 0x80), "channel masks: padding bits after the last field", at)
    n, _ = codec.width_deltas(np.array(record["widths"]))
    bits = int((2 * n + 1).sum())
    assert bits % 8, "the test model's block parameters end inside a byte"
    last = record["at"]["widths"] + bits // 8
    refused(patched(data, last, "B", data[last] | 0x80), "block parameters: padding bits", last)
