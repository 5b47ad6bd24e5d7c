"""Compression stage: one channel on a lattice of a given step (one, or one per component, and for a rotation
relative to its reference a basis its x, y, z are measured along), quantised, predicted and Rice coded; or
verbatim."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ...animation import Channel, Interpolation
from ...compressed import (
    LATTICE,
    MAX_LEVEL,
    MAX_WIDTH,
    PLAIN,
    RAW,
    RELATIVE,
    ChannelCode,
    basis_matrix,
    dequantize,
    record_base,
    record_rotation,
    record_step,
)
from ...transforms import quat_conjugate, quat_multiply
from ..reduction import _Entry
from .rice import best_order

#: a rotation channel relative to its reference keeps ``w >= ROTATION_MIN_W`` to be stored as x, y, z only
ROTATION_MIN_W = 0.3
#: bits a lattice's header costs beyond the one-step record's, per extra step (one per component) and for a basis,
#: as the encoder counts them: the packed record's 16-bit steps and three int16 numbers for a rotation
EXTRA_STEP_BITS = 16
BASIS_BITS = 48
#: iterations of the minimax search for a reference rotation when the keys' mean is too far from some key
MINIMAX_ROUNDS = 200


@dataclass(eq=False)
class Lattice:
    """One channel at one step: its code, residual blocks, the channel it plays back and its size in bits."""

    code: ChannelCode
    residuals: list[np.ndarray] = field(default_factory=list)  #: per component, uint64
    widths: list[np.ndarray] = field(default_factory=list)  #: per component, block Rice parameters
    values: np.ndarray | None = None  #: decoded (K, width), before Channel validation
    bits: int = 0
    scale: float = 0.0  #: the step as a multiple of the channel's unit step (0: stored verbatim)
    q: np.ndarray | None = None  #: (K, C') the lattice points of a lattice channel
    #: per-component multipliers of the step on top of ``scale`` (None: all ones), see ``Encoder.candidate``
    shape: tuple | None = None
    frame: int = 0  #: which of the encoder's frames for the channel it is measured in (0: none)
    grid: Grid | None = None  #: the lattice before rounding that ``q`` lies on



def reference_rotation(values: np.ndarray) -> np.ndarray:
    """A unit rotation near every key of ``values`` (K, 4): their normalised mean, or, when some key is further
    than ``ROTATION_MIN_W`` allows from it (a hip turning round), the rotation whose furthest key is nearest."""
    aligned = np.where((values @ values[0] < 0)[:, None], -values, values)
    mean = aligned.mean(axis=0)
    norm = np.linalg.norm(mean)
    reference = mean / norm if norm > 1e-6 else values[0].copy()
    if np.abs(values @ reference).min(initial=1.0) >= ROTATION_MIN_W:
        return reference
    central = reference
    for k in range(MINIMAX_ROUNDS):  # Badoiu-Clarkson: step towards the furthest key (sign-free: q and -q)
        cosines = aligned @ central
        far = int(np.argmin(np.abs(cosines)))
        central = central + ((1.0 if cosines[far] >= 0 else -1.0) * aligned[far] - central) / (k + 2)
        central /= np.linalg.norm(central)
    better = np.abs(values @ central).min() > np.abs(values @ reference).min()
    return central if better else reference


def relative_rotation(values: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The reference rotation (as the record stores it) of rotation keys ``values`` (K, 4) and the keys relative to
    it (K, 4, ``w >= 0``), or None when some key is too far from it to be stored as x, y, z (``ROTATION_MIN_W``)."""
    reference = record_rotation(reference_rotation(values))
    relative = quat_multiply(np.broadcast_to(quat_conjugate(reference), values.shape), values)
    relative = np.where(relative[:, 3:4] < 0, -relative, relative)
    return (reference, relative) if relative[:, 3].min() >= ROTATION_MIN_W else None


def continuous_signs(values: np.ndarray) -> np.ndarray:
    flips = np.einsum("ki,ki->k", values[1:], values[:-1]) < 0
    sign = np.concatenate([[1.0], np.where(np.cumsum(flips) % 2 == 1, -1.0, 1.0)])
    return values * sign[:, None]


@dataclass(eq=False)
class Grid:
    """A channel's lattice before rounding: its stored numbers and each key's position on it (in steps)."""

    form: int
    reference: np.ndarray | None
    base: np.ndarray
    step: float | np.ndarray  #: one for every component, or (C',) one per component
    scaled: np.ndarray  #: (K, C') float64: ``(values - base) / step``; ``rint`` of it is the nearest lattice point
    basis: np.ndarray | None = None  #: RELATIVE: the unit quaternion whose axes x, y, z are measured along


def grid(entry: _Entry, step: float | np.ndarray, basis: np.ndarray | None = None) -> Grid | None:
    """``entry``'s channel on a lattice of spacing ``step`` (value units; a float, or one per component) before
    rounding, or None when no lattice fits.

    ``basis`` (a RELATIVE rotation's only, with a step per component of x, y, z) is a unit quaternion as the record
    stores it: the lattice's components are the relative rotation's x, y, z measured along its axes,
    ``R(basis)^T xyz``, which :func:`~dragonfly_addon.core.compressed.dequantize` turns back.
    The step, the base and the reference rotation are the numbers the compact record stores (float32; the
    reference normalised from its float32 numbers), so the lattice quantised against is the one played back.
    """
    values = entry.values
    form, reference = PLAIN, None
    step = record_step(step)
    if not (np.isfinite(step).all() and (np.asarray(step) > 0).all()):
        return None
    if entry.kind == "rotation":
        found = relative_rotation(values)
        if found is not None:
            reference, relative = found
            form, values = RELATIVE, relative[:, :3]
            if basis is not None:
                values = values @ basis_matrix(basis)  # row by row R^T xyz
        else:
            values = continuous_signs(values)
    if np.ndim(step) and np.shape(step) != values.shape[1:]:
        return None  # a step per component of x, y, z on a rotation that needs all four
    base = record_base(values.min(axis=0), step)
    scaled = (values - base) / step
    if not np.isfinite(scaled).all() or scaled.max() > MAX_LEVEL:
        return None
    return Grid(form, reference, base, step, scaled, basis if form == RELATIVE else None)


def quantise(entry: _Entry, time_base: int, step: float | np.ndarray,
             basis: np.ndarray | None = None) -> Lattice | None:
    """``entry``'s channel on a lattice of spacing ``step`` (and ``basis``: see :func:`grid`), each key on its
    nearest lattice point (or None when no lattice fits)."""
    found = grid(entry, step, basis)
    return None if found is None else on_lattice(entry, time_base, found, np.rint(found.scaled).astype(np.int64))


def on_lattice(entry: _Entry, time_base: int, found: Grid, q: np.ndarray) -> Lattice | None:
    """The channel whose keys are the lattice points ``q`` (K, C') of ``found``: predicted, Rice coded, decoded."""
    if q.min(initial=0) < 0 or q.max(initial=0) > MAX_LEVEL:
        return None
    orders, initial = np.zeros(q.shape[1], np.uint8), np.zeros((q.shape[1], 2), np.int64)
    out = Lattice(ChannelCode(entry.kind, entry.mode, time_base, LATTICE, form=found.form,
                              reference=found.reference, base=found.base, step=found.step, basis=found.basis,
                              orders=orders, initial=initial), grid=found)
    for c in range(q.shape[1]):
        bits, order, init, residuals, widths = best_order(q[:, c])
        if residuals.size and residuals.max() >> np.uint64(MAX_WIDTH):
            return None
        orders[c], initial[c] = order, init
        out.residuals.append(residuals)
        out.widths.append(widths)
        out.bits += bits + 56  # compact record: float32 base, varint initial values
    if np.ndim(found.step):
        out.bits += EXTRA_STEP_BITS * (q.shape[1] - 1)
    if found.basis is not None:
        out.bits += BASIS_BITS
    out.values = dequantize(out.code, q)
    out.q = q
    if (q == q[0]).all():  # one key plays the same everywhere
        out.code = ChannelCode(entry.kind, entry.mode, -1, RAW, values=out.values[:1].copy())
        out.residuals, out.widths, out.bits = [], [], 64 * out.values.shape[1] + 64
    return out


def verbatim(entry: _Entry, source: Channel, time_base: int) -> Lattice:
    code = ChannelCode(entry.kind, source.interpolation, time_base, RAW, values=np.array(source.values),
                       in_tangents=None if source.in_tangents is None else np.array(source.in_tangents),
                       out_tangents=None if source.out_tangents is None else np.array(source.out_tangents))
    arrays = 3 if source.interpolation == Interpolation.CUBICSPLINE else 1
    return Lattice(code, values=code.values, bits=64 * arrays * code.values.size)
