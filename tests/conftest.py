"""Shared pytest fixtures and the layout of the tests (keep small; append new fixtures at the end).

The tests sit in folders by layer: ``core``, ``formats``, ``offline``, ``editor``, ``runtime``, ``cli`` (bpy-free)
and ``blender`` (everything that needs the bpy module). Every test under ``blender/`` gets the ``blender`` marker
from its folder, so none is missed; without bpy they skip, saying so. Test modules import each other's builders by
module name (``from test_dfly import build_model``), so every folder is on ``sys.path``.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

TESTS = Path(__file__).resolve().parent
LAYERS = ("core", "formats", "offline", "editor", "runtime", "cli", "blender")
for _layer in LAYERS:
    if str(TESTS / _layer) not in sys.path:
        sys.path.insert(0, str(TESTS / _layer))

#: the real third-party test models, outside the repository (tests skip when absent)
ASSETS = Path(__file__).resolve().parents[1] / ".." / "shared" / "assets"
BLENDER_TESTS = TESTS / "blender"
HAVE_BPY = importlib.util.find_spec("bpy") is not None


def pytest_collection_modifyitems(config, items) -> None:
    """The ``blender`` marker by folder: every test under ``tests/blender`` has it (and skips without bpy)."""
    no_bpy = pytest.mark.skip(reason="needs the bpy module (tests/blender); run `make test-blender`")
    for item in items:
        if Path(str(item.fspath)).resolve().is_relative_to(BLENDER_TESTS):
            item.add_marker(pytest.mark.blender)
            if not HAVE_BPY:
                item.add_marker(no_bpy)


@pytest.fixture
def rng() -> np.random.Generator:
    """A seeded generator, so a failing case reproduces."""
    return np.random.default_rng(20110)


@pytest.fixture
def assets_dir() -> Path:
    """The shared assets folder, or a skip when it is not there."""
    if not ASSETS.is_dir():
        pytest.skip(f"shared assets not found at {ASSETS}")
    return ASSETS


def _numpy_path_in_started_pythons() -> None:
    """The numba kernels (``dragonfly-animation[fast]``) run in this process when numba is installed, but the Pythons
    the tests start (convert workers, the ``dragonfly`` command, Blender) take the numpy path unless the caller set
    ``DRAGONFLY_NUMBA``: with a cold numba cache each such process would compile the kernels it touches (1-7 s per
    job, ``benchmarks/bench_core.py``) inside budgets and ``--timeout`` limits meant for the conversion itself."""
    import os

    from dragonfly_addon.core import kernels

    kernels.available()  # this process's path is decided (numba imported, nothing compiled) before the default
    os.environ.setdefault("DRAGONFLY_NUMBA", "0")


_numpy_path_in_started_pythons()


def _reproducible_property_tests_in_ci() -> None:
    """With ``CI`` set (``.ci/run`` sets it), hypothesis draws the same examples on every run, so a CI verdict is
    reproducible; local runs keep exploring new examples."""
    import os

    from hypothesis import settings

    settings.register_profile("ci", derandomize=True, print_blob=True)
    if os.environ.get("CI"):
        settings.load_profile("ci")


_reproducible_property_tests_in_ci()
