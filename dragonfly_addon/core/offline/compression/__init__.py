"""Offline compression: ``compress`` a take to the compressed-take format, within a model-space tolerance.

Every key is kept; each channel is quantised on its own lattice, its integer indices predicted and Rice coded, the
steps searched so that the measured virtual-vertex error stays within the tolerance. The stages: ``times`` (time
bases), ``rice`` (prediction and Rice coding), ``lattice`` (one channel at one step), ``search`` (the step search,
the joint rounding and the encoding), ``resample`` (CUBICSPLINE and irregular channels on a uniform grid). The format and its decoder
are in :mod:`dragonfly_addon.core.compressed`, which never imports this package. Design: ``docs/compression.md``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from ...animation import Take
from ...compressed import (
    BLOCK,
    EXPLICIT,
    GRID,
    GRID_KINDS,
    GRID_RATE,
    INDEXED_KINDS,
    LATTICE,
    MAX_LEVEL,
    MAX_QUOTIENT,
    MAX_WIDTH,
    PLAIN,
    RAW,
    RELATIVE,
    UNIFORM,
    UNIFORM_RATE,
    WIDTH_BITS,
    ChannelCode,
    EncodedTake,
    EncodedTrack,
    TimeBase,
    block_count,
    check_structure,
    decode,
    decode_tracks,
    encoding,
    lattice_counts,
    pack_widths,
    take_record_size,
    unpack_widths,
)
from ...errors import DragonflyValidationError
from ...sampling import compile_take
from ...skeleton import Skeleton
from ..reduction import ReductionReport, _check_arguments, take_bytes, virtual_vertex_error
from .lattice import ROTATION_MIN_W, Lattice
from .resample import RESAMPLE_SHARE, resample_plan
from .search import Encoder

#: times every step shrinks by 2**(-1/4) should the final measurement exceed the tolerance (then: verbatim)
FINAL_RETRIES = 8
#: ``effort`` values: "fast" scales all steps together; "best" then coarsens channel by channel
EFFORTS = ("fast", "best")


@dataclass
class CompressionReport(ReductionReport):
    """What :func:`compress` did. ``bytes_after`` is the take's record in a ``.dfly`` file (names included)."""

    quantized: int = 0  #: channels stored on a lattice
    verbatim: int = 0  #: channels stored as float64 (CUBICSPLINE, folded constants, no lattice fine enough)
    stream_bytes: int = 0  #: packed residual bytes
    bits_per_value: float = 0.0  #: residual bits (block widths included) per lattice component value
    evaluations: int = 0  #: measured-error evaluations spent choosing steps
    effort: str = "best"
    encoded: bool = True  #: False when the take's own keys were smaller: it came back unchanged
    sample_rate: float = 0.0  #: the uniform rate (Hz) the ``resampled`` channels were resampled at, or 0
    note: str = ""  #: why the take came back as it was, when it did



def compress(take: Take, skeleton: Skeleton, tolerance: float, distance: float | None = None, *,
             effort: str = "best", resample: str | float | None = "auto") -> tuple[Take, CompressionReport]:
    """``take`` compressed so that no virtual vertex moves more than ``tolerance`` at any of its key times.

    ``tolerance`` and ``distance`` are as for :func:`~dragonfly_addon.core.offline.reduction.reduce` (take units;
    distance defaults to ``DEFAULT_DISTANCE_FRACTION`` of the skeleton's height). ``effort`` is ``"best"`` (the
    default; per-channel steps, a few dozen error evaluations per channel) or ``"fast"`` (one step factor for all).
    ``resample`` (``"auto"``, a rate in Hz, or None) also tries the take with its CUBICSPLINE channels and its
    LINEAR channels on irregular key times resampled as LINEAR keys on a uniform grid (see
    :func:`resample_plan`); the smaller result is kept, its error measured at the original's key times and at the
    grid's points and midpoints. If the codec cannot beat the take's own keys (a handful of keys), the take comes
    back as it was, with ``report.encoded`` False.
    Returns the compressed take (same name, start, duration, loop mode, metadata and interpolation modes; its keys
    are the decoded values, see :func:`encoding`) and a :class:`CompressionReport`. Raises
    :class:`~dragonfly_addon.core.errors.DragonflyValidationError` naming a bad argument or an unknown bone.
    """
    started = time.perf_counter()
    tolerance, distance = _check_arguments(take, skeleton, tolerance, distance, "compress")
    if effort not in EFFORTS:
        raise DragonflyValidationError(f"compress: effort must be one of {', '.join(EFFORTS)}, got {effort!r}")
    if resample not in (None, "auto") and not (isinstance(resample, (int, float)) and math.isfinite(resample)
                                               and resample > 0):
        raise DragonflyValidationError(f"compress: resample must be None, 'auto' or a rate in Hz > 0, got "
                                       f"{resample!r}")
    compile_take(take, skeleton)  # resolves bone names, raising on unknown ones
    with np.errstate(over="ignore", invalid="ignore"):  # overflowing poses are reported in the note instead
        return _compress(take, skeleton, tolerance, distance, effort, resample, started)


def _compress(take: Take, skeleton: Skeleton, tolerance: float, distance: float, effort: str, resample,
              started: float) -> tuple[Take, CompressionReport]:
    outcomes = []
    plans = [None]
    if resample is not None and tolerance > 0:
        plan = resample_plan(take, skeleton, tolerance, distance, None if resample == "auto" else float(resample))
        if plan is not None:
            plans.append(plan)
    note = ""
    for plan in plans:
        if plan is None:
            encoder = Encoder(take, skeleton, tolerance, distance)
        else:
            encoder = Encoder(plan.take, skeleton, tolerance, distance, original=take, times=plan.times)
        if not np.isfinite(encoder.reference).all():  # no error can be measured: keep the keys as they are
            where = np.argwhere(~np.isfinite(encoder.reference))[0]
            note = (f"the take's model-space pose of bone {skeleton.names[where[1]]!r} is not finite at "
                    f"t={encoder.times[where[0]]:.6g}s (overflowing scales?): stored as it was")
            outcomes = [{"encoder": encoder, "chosen": [], "encoded": None, "take": take, "plan": None,
                         "errors": np.zeros((len(encoder.times), skeleton.bone_count)), "size": math.inf}]
            break
        # with a choice to make, each candidate is first encoded fast; only the smaller gets the best effort
        outcome = _finish(encoder, encoder.search("fast" if len(plans) > 1 else effort), take, plan)
        outcome["size"] = take_record_size(outcome["take"], skeleton)
        outcomes.append(outcome)
    best = min(outcomes, key=lambda o: o["size"])
    if len(outcomes) > 1 and effort == "best" and best["chosen"]:
        encoder = best["encoder"]
        refined = _finish(encoder, encoder.search("best"), take, best["plan"])
        refined["size"] = take_record_size(refined["take"], skeleton)
        best = min(best, refined, key=lambda o: o["size"])
    evaluations = sum(o["encoder"].evaluations for o in outcomes)
    encoder, chosen, encoded, compressed, errors = (best[k] for k in ("encoder", "chosen", "encoded", "take",
                                                                        "errors"))
    raw_size = take_record_size(_plain(take), skeleton)
    stored = best["size"] < raw_size
    if not stored:  # the codec cannot beat the keys as they are (a handful of keys, say): keep them
        compressed, errors = take, np.zeros((len(encoder.times), skeleton.bone_count))
    lattice_values = sum(len(r) for lat in chosen for r in lat.residuals) if stored else 0
    lattice_bits = 8 * (len(encoded.stream) + len(encoded.unary)) + WIDTH_BITS * len(encoded.widths) if stored else 0
    codes = [c for t in encoded.tracks for c in t.channels] if stored else []
    plan = best["plan"] if stored else None
    report = CompressionReport(
        take=take.name, tolerance=tolerance, distance=distance,
        keys_before=take.key_count, keys_after=compressed.key_count,
        bytes_before=take_bytes(take), bytes_after=best["size"] if stored else raw_size,
        max_error=float(errors.max(initial=0.0)),
        p99_error=float(np.percentile(errors, 99)) if errors.size else 0.0,
        channels_before=len(encoder.entries), channels_after=len(encoder.active) if stored else len(encoder.entries),
        folded=sum(lat.code.time_base < 0 for lat in chosen) if stored else 0,
        dropped=len(encoder.entries) - len(encoder.active) if stored else 0,
        resampled=[] if plan is None else plan.names,
        seconds=time.perf_counter() - started,
        quantized=sum(c.codec == LATTICE for c in codes), verbatim=sum(c.codec == RAW for c in codes),
        stream_bytes=len(encoded.stream) + len(encoded.unary) if stored else 0,
        bits_per_value=lattice_bits / lattice_values if lattice_values else 0.0,
        evaluations=evaluations, effort=effort, encoded=stored, sample_rate=0.0 if plan is None else plan.rate,
        note=note or ("" if stored else "stored as it was: its own keys are smaller than any encoding"))
    return compressed, report


def _plain(take: Take) -> Take:
    """``take`` as an ordinary take (what the file stores when it has no encoding)."""
    return Take(take.name, take.tracks, start=take.start, duration=take.duration, loop=take.loop,
                metadata=take.metadata)


def _finish(encoder: Encoder, chosen: list[Lattice], original: Take, plan) -> dict:
    """Encode, decode and measure against ``original``; should the measurement exceed the tolerance (rounding),
    shrink every step a notch and try again (at last, channels verbatim)."""
    for attempt in range(FINAL_RETRIES + 1):
        encoded = encoder.encode(chosen)
        compressed = decode(encoded, original.name, original.start, original.duration, original.loop,
                            original.metadata)
        errors = virtual_vertex_error(original, compressed, encoder.skeleton, encoder.times, encoder.distance)
        if errors.max(initial=0.0) <= encoder.tolerance:
            break
        chosen, _, _ = encoder.round_jointly([encoder.candidate(i, lat.scale * 2 ** -0.25, lat.shape, lat.frame)
                                              if lat.scale > 0 and attempt < FINAL_RETRIES
                                              else encoder.candidate(i, 0.0) for i, lat in enumerate(chosen)])
    return {"encoder": encoder, "chosen": chosen, "encoded": encoded, "take": compressed, "errors": errors,
            "plan": plan}


__all__ = ["BLOCK", "EFFORTS", "EXPLICIT", "GRID", "GRID_KINDS", "GRID_RATE", "INDEXED_KINDS", "LATTICE",
           "MAX_LEVEL", "MAX_QUOTIENT", "MAX_WIDTH", "PLAIN", "RAW", "RELATIVE", "RESAMPLE_SHARE", "ROTATION_MIN_W",
           "UNIFORM", "UNIFORM_RATE", "WIDTH_BITS", "ChannelCode", "CompressionReport", "EncodedTake", "EncodedTrack",
           "TimeBase", "block_count", "check_structure", "compress", "decode", "decode_tracks", "encoding",
           "lattice_counts", "pack_widths", "take_record_size", "unpack_widths"]
