"""Compiled kernels (numba) for the core's hot paths, and the switch that says whether they run.

numba is optional (``pip install dragonfly-animation[fast]``): without it, or with ``DRAGONFLY_NUMBA=0`` in the
environment, every job runs its numpy path unchanged. :func:`active` names the path in use; :func:`numpy_only`
forces the numpy path for a block (tests and benchmarks compare the two in one process). The kernels themselves
are in :mod:`._kernels_numba`, imported on first use (``import numba``, about 0.2 s, nothing compiled). Each
kernel compiles on its own first call (``cache=True``): a new install pays 1-7 s per job once, later processes
load it from numba's cache in 0.1-0.4 s (``benchmarks/bench_core.py --compile-only`` prints both per job).
Short-lived processes under a time budget (batch conversion workers with ``--timeout``) may set
``DRAGONFLY_NUMBA=0``; the test suite does so for the Pythons it starts (``tests/conftest.py``).
"""

from __future__ import annotations

import contextlib
import os
import threading

_state = threading.local()
_module = None
_import_error: str | None = None


def _load():
    """The numba kernels module, or None when numba is missing or disabled (the reason is kept)."""
    global _module, _import_error
    if _module is None and _import_error is None:
        if os.environ.get("DRAGONFLY_NUMBA", "").strip() == "0":
            _import_error = "disabled by DRAGONFLY_NUMBA=0"
        else:
            try:
                from . import _kernels_numba as _numba
            except ImportError as error:  # numba (or llvmlite) not installed, or a version without our features
                _import_error = f"numba not importable ({error})"
            else:
                _module = _numba
    return _module


def available() -> bool:
    """Whether the numba kernels can run in this process (numba importable and not disabled)."""
    return _load() is not None


def kernels():
    """The kernels module when the compiled path is in use here (not forced off by :func:`numpy_only`), else None."""
    if getattr(_state, "numpy_only", 0):
        return None
    return _load()


def active() -> str:
    """The path the core's hot jobs take: ``"numba 0.68.1"`` or ``"numpy"`` (with the reason when numba is off)."""
    module = kernels()
    if module is not None:
        return f"numba {module.numba.__version__}"
    if getattr(_state, "numpy_only", 0):
        return "numpy (forced)"
    return f"numpy ({_import_error})" if _import_error else "numpy"


@contextlib.contextmanager
def numpy_only():
    """Run the block on the numpy path (this thread only)."""
    _state.numpy_only = getattr(_state, "numpy_only", 0) + 1
    try:
        yield
    finally:
        _state.numpy_only -= 1
