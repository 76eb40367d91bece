"""Joint count tables: every CI test, every CPT and every CV loss is a marginal of one table.

The table has one axis per model node (state codes in `states` order) and, for k-fold CV, a
leading fold axis. It is built by `np.bincount` over the mixed-radix cell index of each batch,
so one pass over the data builds it and memory depends only on the number of cells.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.errors import ModelError

# Refuse a joint table above this many cells (int64: 8 bytes each).
MAX_CELLS = 50_000_000


def check_size(shape: tuple[int, ...]) -> None:
    cells = int(np.prod(shape, dtype=np.float64))
    if cells > MAX_CELLS:
        raise ModelError(
            f"the joint count table would have {cells} cells (shape {shape}), above {MAX_CELLS}: "
            f"use fewer bins or fewer model variables"
        )


def bincount_cells(codes: list[np.ndarray], shape: tuple[int, ...]) -> np.ndarray:
    """Counts of each cell of `shape` among rows whose per-axis codes are `codes`."""
    flat = np.ravel_multi_index(tuple(codes), shape)
    return np.bincount(flat, minlength=int(np.prod(shape))).reshape(shape)


@dataclass
class Marginals:
    """Cached marginals of one joint count table over named axes."""

    # Joint counts, one axis per name.
    table: np.ndarray
    names: list[str]
    _cache: dict[tuple[int, ...], np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.axis = {n: i for i, n in enumerate(self.names)}
        self.n = int(self.table.sum())

    def of(self, names: list[str] | tuple[str, ...]) -> np.ndarray:
        """Counts over `names`, axes in the order given (summed from the smallest cached
        marginal that holds them, not from the whole table)."""
        axes = [self.axis[n] for n in names]
        key = tuple(sorted(axes))
        m = self._cache.get(key)
        if m is None:
            src_key, src = tuple(range(self.table.ndim)), self.table
            for k, v in self._cache.items():
                if v.size < src.size and set(key) <= set(k):
                    src_key, src = k, v
            drop = tuple(i for i, a in enumerate(src_key) if a not in key)
            m = src.sum(axis=drop) if drop else src
            self._cache[key] = m
        order = [key.index(a) for a in axes]
        return np.transpose(m, order) if order != sorted(order) else m


def fold_of_rows(seed: int, folds: int, first_row: int, n: int) -> np.ndarray:
    """Fold (0..folds-1) of rows first_row .. first_row + n - 1 of the training rows.

    Rows are grouped in consecutive blocks of `folds` rows; within a block the rows are dealt
    to the folds in the order of a seeded hash of their index. The folds are therefore as equal
    as possible (sizes differ by at most one) and a row's fold depends only on the seed and its
    index, not on how the table is split into batches.
    """
    if n == 0:
        return np.empty(0, dtype=np.int64)
    b0 = first_row // folds
    b1 = (first_row + n - 1) // folds + 1
    idx = np.arange(b0 * folds, b1 * folds, dtype=np.uint64)
    keys = _splitmix64(idx ^ np.uint64(_splitmix64(np.array([seed], dtype=np.uint64))[0]))
    ranks = np.argsort(np.argsort(keys.reshape(-1, folds), axis=1, kind="stable"), axis=1, kind="stable")
    ranks = ranks.reshape(-1)
    start = first_row - b0 * folds
    return ranks[start : start + n].astype(np.int64)


def _splitmix64(x: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):
        z = x + np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return z ^ (z >> np.uint64(31))
