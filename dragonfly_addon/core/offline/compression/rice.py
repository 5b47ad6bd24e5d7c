"""Compression stage: prediction and Rice coding of one lattice component's integer indices.

Per component the order (0, 1 or 2: the value, its first or second difference, zigzag coded) that needs the
fewest bits wins; each block of ``BLOCK`` residuals gets its cheapest Rice parameter. The decoder is
:func:`~dragonfly_addon.core.compressed.rice_decode`.
"""

from __future__ import annotations

import numpy as np

from ...compressed import BLOCK, WIDTH_BITS, pack_bits


def widths_of(residuals: np.ndarray) -> np.ndarray:
    """Block widths (blocks,) of unsigned residuals (n,): bits of each block's largest value."""
    blocks = -(-len(residuals) // BLOCK)
    if blocks == 0:
        return np.zeros(0, dtype=np.int64)
    padded = np.zeros(blocks * BLOCK, dtype=np.uint64)
    padded[:len(residuals)] = residuals
    top = padded.reshape(blocks, BLOCK).max(axis=1)
    widths = np.zeros(blocks, dtype=np.int64)
    nonzero = top > 0
    widths[nonzero] = np.floor(np.log2(top[nonzero].astype(np.float64))).astype(np.int64) + 1
    # log2 of a float can round up at 2**k - 1 for large k: correct from the integers themselves
    too_small = nonzero & (top >> widths.astype(np.uint64) != 0)
    widths[too_small] += 1
    return widths


def rice_parameters(residuals: np.ndarray) -> tuple[np.ndarray, int]:
    """Each block's cheapest Rice parameter k (blocks,) and the total bits of the coded residuals (headers too).

    A value ``v`` costs ``(v >> k) + 1 + k`` bits; k runs up to the block's width (where the unary part is empty).
    """
    widths = widths_of(residuals)
    blocks = len(widths)
    if blocks == 0:
        return widths, 0
    padded = np.zeros(blocks * BLOCK, dtype=np.uint64)
    padded[:len(residuals)] = residuals
    padded = padded.reshape(blocks, BLOCK)
    sizes = block_sizes(len(residuals))
    top = int(widths.max(initial=0))
    shifts = np.arange(top + 1, dtype=np.uint64)
    ks = np.arange(top + 1, dtype=np.int64)[:, None]
    costs = (padded[None] >> shifts[:, None, None]).sum(axis=2).astype(np.int64) + sizes * (1 + ks)  # (k, blocks)
    costs = np.where(ks <= widths, costs, np.iinfo(np.int64).max)
    best = costs.min(axis=0)
    # the smallest k of the cheapest, except that k = width (every unary part empty) wins its ties
    at_width = costs[widths, np.arange(blocks)]
    best_k = np.where(at_width == best, widths, costs.argmin(axis=0))
    return best_k, int(best.sum()) + WIDTH_BITS * blocks


def zigzag(signed: np.ndarray) -> np.ndarray:
    return np.where(signed >= 0, 2 * signed, -2 * signed - 1).astype(np.uint64)



def best_order(q: np.ndarray) -> tuple[int, int, np.ndarray, np.ndarray, np.ndarray]:
    """The cheapest prediction for one component's indices: (bits, order, initial (2,), residuals, parameters)."""
    best = None
    first = np.diff(q)
    candidates = [(0, np.zeros(2, np.int64), q.astype(np.uint64)),
                  (1, np.array([q[0], 0], np.int64), zigzag(first))]
    if len(q) >= 2:
        candidates.append((2, np.array([q[0], first[0]], np.int64), zigzag(np.diff(first))))
    for order, initial, residuals in candidates:
        widths, bits = rice_parameters(residuals)
        if best is None or bits < best[0]:
            best = (bits, order, initial, residuals, widths)
    return best


def block_sizes(count: int) -> np.ndarray:
    sizes = np.full(-(-count // BLOCK), BLOCK, dtype=np.int64)
    if count % BLOCK:
        sizes[-1] = count % BLOCK
    return sizes



def rice_encode(values: np.ndarray, widths: np.ndarray, sizes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(low stream, unary stream)`` of ``values`` (uint64) with Rice parameters ``widths`` per block."""
    shift = np.repeat(widths.astype(np.uint64), sizes)
    low = values & ((np.uint64(1) << shift) - np.uint64(1))
    high = (values >> shift).astype(np.int64)
    if len(values) == 0:
        return pack_bits(low, widths, sizes), np.zeros(0, dtype=np.uint8)
    ends = np.cumsum(high + 1) - 1
    bits = np.zeros(int(ends[-1]) + 1, dtype=np.uint8)
    bits[ends] = 1
    return pack_bits(low, widths, sizes), np.packbits(bits, bitorder="little")
