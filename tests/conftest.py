"""Shared pytest fixtures (keep small; append new fixtures at the end)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

#: the real third-party test models, outside the repository (tests skip when absent)
ASSETS = Path(__file__).resolve().parents[1] / ".." / "shared" / "assets"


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
