"""Fuzzing the .dfly reader in `make test`: thousands of seeded mutations, each loads or raises DragonflyFormatError.

The mutations and the checks live in ``tools/fuzz_dfly.py`` (which runs far longer, optionally under atheris);
``Outcome.check`` fails on any other exception, on errors only the reader's safety net caught, on messages that do
not name section and offset, and on a load slower than a second.
"""

from __future__ import annotations

import importlib.util
import struct
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dragonfly_addon.core import dfly

TOOL = Path(__file__).resolve().parents[2] / "tools" / "fuzz_dfly.py"


@pytest.fixture(scope="module")
def fuzz():
    if not TOOL.exists():
        pytest.skip(f"{TOOL} is not in this checkout")
    spec = importlib.util.spec_from_file_location("fuzz_dfly", TOOL)
    module = importlib.util.module_from_spec(spec)
    sys.modules["fuzz_dfly"] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def seeds(fuzz):
    return fuzz.seed_files()


def test_seed_files_are_valid(fuzz, seeds):
    for data in seeds:
        dfly.loads(data)


def test_seeds_include_compressed_takes(fuzz, seeds):
    """Seeds with a compressed take in each compressed record (versions 2, 3 and 5), together using every time base
    kind, so every record is fuzzed too."""
    from dragonfly_addon.core import compressed as compression  # the compressed-take format

    versions = [struct.unpack_from("<I", data, 8)[0] for data in seeds]
    assert versions.count(1) >= 6, versions
    kinds, compressed = set(), set()
    for data, version in zip(seeds, versions):
        for take in dfly.loads(data).takes:
            encoded = compression.encoding(take)
            if encoded is not None:
                compressed.add(version)
                kinds |= {base.kind for base in encoded.time_bases}
    assert compressed >= {2, dfly.COMPACT_CODEC_VERSION, dfly.PACKED_CODEC_VERSION}, compressed
    assert kinds == {compression.EXPLICIT, *compression.GRID_KINDS}, kinds


def test_mutations_of_compressed_seeds(fuzz, seeds):
    """Every mutation kind over the version-2 seeds, resealed: the compressed record's checks are reached."""
    compressed = [data for data in seeds if struct.unpack_from("<I", data, 8)[0] >= 2]
    rng = np.random.default_rng(2)
    outcome = fuzz.Outcome()
    for i in range(600):
        name = list(fuzz.MUTATIONS)[i % len(fuzz.MUTATIONS)]
        data = fuzz.MUTATIONS[name](rng, compressed[i % len(compressed)], seeds)
        outcome.check(dfly.reseal(data), verify=True, label=f"{name} resealed")
        outcome.check(data, verify=False, label=f"{name} unchecked")
    assert outcome["refused in TAKE"] > 50 and outcome["loaded"] > 0, outcome


@pytest.mark.parametrize("mutation", ["truncate", "flip", "overwrite", "grow", "splice", "insert/delete"])
def test_each_mutation_kind(fuzz, seeds, mutation):
    rng = np.random.default_rng(sum(map(ord, mutation)))
    outcome = fuzz.Outcome()
    for i in range(400):
        data = fuzz.MUTATIONS[mutation](rng, seeds[i % len(seeds)], seeds)
        outcome.check(data, verify=True, label=mutation)
        outcome.check(dfly.reseal(data), verify=bool(i % 2), label=f"{mutation} resealed")
        outcome.check(data, verify=False, label=f"{mutation} unchecked")
    assert outcome["inputs"] == 1200
    assert outcome["refused"] > 0


def test_seeded_mixed_mutations(fuzz):
    outcome = fuzz.run_random(seconds=0, inputs=3000, seed=2026)
    assert outcome["inputs"] == 3000
    # the structural checks of every section are reached, not only the header's
    reached = {key.removeprefix("refused in ") for key in outcome if key.startswith("refused in ")}
    assert {"header", "section table", "MODL", "VERT", "MATL", "BONE", "TAKE"} <= reached, reached
    assert outcome["loaded"] > 0


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(edits=st.lists(st.tuples(st.integers(0, 10**6), st.binary(min_size=1, max_size=9)), min_size=1, max_size=4),
       reseal=st.booleans(), which=st.integers(0, 7))
def test_hypothesis_edits(fuzz, seeds, edits, reseal, which):
    data = bytearray(seeds[which % len(seeds)])
    for at, chunk in edits:
        at %= len(data)
        data[at:at + len(chunk)] = chunk
    data = bytes(data)
    outcome = fuzz.Outcome()
    outcome.check(dfly.reseal(data) if reseal else data, verify=reseal, label="hypothesis")


def test_counts_in_every_table_entry(fuzz, seeds):
    """Every count, offset and size field of the table set to extreme values, resealed."""
    outcome = fuzz.Outcome()
    for data in seeds:
        sections = struct.unpack_from("<I", data, 24)[0]
        for i in range(sections):
            for field in (8, 16, 24):
                for value in (0, 1, 2**31, 2**32 - 1, 2**63, 2**64 - 1):
                    out = bytearray(data)
                    struct.pack_into("<Q", out, 32 + 32 * i + field, value)
                    outcome.check(dfly.reseal(bytes(out)), verify=True, label=f"entry {i} field {field}={value}")
    assert outcome["refused"] > outcome["loaded"]
