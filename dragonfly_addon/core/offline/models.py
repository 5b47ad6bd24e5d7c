"""Whole-model offline jobs: every (or every chosen) take of a model through reduction or compression, in one place
for the ``dragonfly`` command, batch conversion and Blender's File > Export."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

from ..errors import DragonflyValidationError
from ..model import AnimatedModel
from .compression import CompressionReport, compress
from .reduction import ReductionReport, reduce


def _chosen(model: AnimatedModel, takes: Iterable[str] | None) -> set[str]:
    names = [t.name for t in model.takes]
    if takes is None:
        return set(names)
    chosen = set(takes)
    unknown = sorted(chosen - set(names))
    if unknown:
        raise DragonflyValidationError(f"no take named {', '.join(map(repr, unknown))} "
                                       f"(the model has {', '.join(map(repr, names)) or 'none'})")
    return chosen


def _absolute(model: AnimatedModel, tolerance: float, relative: bool) -> float:
    tolerance = float(tolerance)
    if not tolerance >= 0.0:
        raise DragonflyValidationError(f"tolerance must be a number >= 0, got {tolerance}")
    return tolerance * model.skeleton.height() if relative else tolerance


def reduce_model(model: AnimatedModel, tolerance: float, *, relative: bool = False, distance: float | None = None,
                 takes: Iterable[str] | None = None) -> tuple[AnimatedModel, list[ReductionReport]]:
    """``model`` with its takes (all, or those named in ``takes``) through :func:`.reduction.reduce`.

    ``tolerance`` is in model units, or a fraction of the skeleton's height with ``relative=True``. Returns a new
    model (the input is not changed; takes not chosen are the same objects) and one report per reduced take, in
    the model's take order.
    """
    chosen = _chosen(model, takes)
    absolute = _absolute(model, tolerance, relative)
    out, reports = [], []
    for take in model.takes:
        if take.name in chosen:
            reduced, report = reduce(take, model.skeleton, absolute, distance)
            out.append(reduced)
            reports.append(report)
        else:
            out.append(take)
    return dataclasses.replace(model, takes=out), reports


def compress_model(model: AnimatedModel, tolerance: float, *, relative: bool = False, distance: float | None = None,
                   effort: str = "best", resample="auto", takes: Iterable[str] | None = None
                   ) -> tuple[AnimatedModel, list[CompressionReport]]:
    """``model`` with its takes (all, or those named in ``takes``) through :func:`.compression.compress`.

    ``tolerance`` as for :func:`reduce_model`; ``distance``, ``effort`` and ``resample`` go to ``compress``. A take
    not chosen stays as it is (a take compressed in the input stays compressed). Returns a new model and one report
    per compressed take, in the model's take order.
    """
    chosen = _chosen(model, takes)
    absolute = _absolute(model, tolerance, relative)
    out, reports = [], []
    for take in model.takes:
        if take.name in chosen:
            compressed, report = compress(take, model.skeleton, absolute, distance, effort=effort, resample=resample)
            out.append(compressed)
            reports.append(report)
        else:
            out.append(take)
    return dataclasses.replace(model, takes=out), reports
