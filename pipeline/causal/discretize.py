"""Equal-frequency discretization of continuous variables (paper section III-A).

A continuous variable is cut into k intervals holding an equal number of training samples.
The breaks are R's `quantile(x, seq(0, 1, length.out = k + 1))` (type 7, linear
interpolation: numpy's default), and the intervals are R's `cut(..., include.lowest = TRUE)`:
the first is closed `[e0, e1]`, the others `(e_i, e_i+1]`, as bnlearn's
`discretize(method = "quantile")` makes them and as the paper prints them.

Edges are kept in metres (the spec's unit); `describe()` prints them in cm like the paper:
"z1: [0.4, 1.8], z2: (1.8, 3.2], ...". A value below the first edge or above the last maps
to the end interval and is flagged as outside the trained range.

The exact quantiles of a column too large for memory come from `StreamingQuantiles`: three
passes (count/min/max, a fine histogram, then only the values in the histogram bins that
hold the wanted order statistics), so memory does not grow with the row count.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.errors import ModelError

# Unit -> (factor to the printed unit, printed unit). Lengths print in cm like the paper.
_PRINT_UNIT = {"m": (100.0, "cm")}


@dataclass(frozen=True)
class Intervals:
    """The k ordered intervals of one continuous variable."""

    # Variable name.
    name: str
    # k + 1 increasing breaks in the variable's SI unit (metres for lengths).
    edges: tuple[float, ...]
    # k state names, e.g. ("z1", ..., "z7").
    labels: tuple[str, ...]
    # SI unit of the edges ("m"); decides the printed unit.
    unit: str = "m"

    def __post_init__(self) -> None:
        if len(self.edges) != len(self.labels) + 1:
            raise ModelError(f"intervals of {self.name!r}: {len(self.edges)} edges for {len(self.labels)} labels")
        if any(not b > a for a, b in zip(self.edges, self.edges[1:])):
            raise ModelError(f"intervals of {self.name!r}: edges are not increasing: {self.edges}")

    @property
    def k(self) -> int:
        return len(self.labels)

    def index(self, value: float) -> tuple[int, bool]:
        """Interval index of `value` and whether it lies outside the trained range."""
        v = float(value)
        if not np.isfinite(v):
            raise ModelError(f"{self.name}: value {value!r} is not a finite number")
        outside = v < self.edges[0] or v > self.edges[-1]
        return int(np.searchsorted(self.edges[1:-1], v, side="left")), bool(outside)

    def codes(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Interval indices (int) of an array of values, and the outside-range mask."""
        v = np.asarray(values, dtype=np.float64)
        idx = np.searchsorted(np.asarray(self.edges[1:-1]), v, side="left")
        outside = (v < self.edges[0]) | (v > self.edges[-1])
        return idx.astype(np.int64), outside

    def bounds(self, i: int) -> tuple[float, float]:
        """(lower, upper) edge of interval i, in the SI unit."""
        return float(self.edges[i]), float(self.edges[i + 1])

    def midpoint(self, i: int) -> float:
        """Centre of interval i, in the SI unit."""
        lo, hi = self.bounds(i)
        return (lo + hi) / 2.0

    def describe(self) -> str:
        """The intervals as the paper prints them, e.g. "z1: [0.4, 1.8], z2: (1.8, 3.2]" (cm)."""
        factor, _ = _PRINT_UNIT.get(self.unit, (1.0, self.unit))
        parts = []
        for i, label in enumerate(self.labels):
            lo, hi = self.bounds(i)
            opening = "[" if i == 0 else "("
            parts.append(f"{label}: {opening}{_fmt(lo * factor)}, {_fmt(hi * factor)}]")
        return ", ".join(parts)

    @property
    def printed_unit(self) -> str:
        return _PRINT_UNIT.get(self.unit, (1.0, self.unit))[1]

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "unit": self.unit,
            "edges": list(self.edges),
            "labels": list(self.labels),
            "printed_unit": self.printed_unit,
            "describe": self.describe(),
        }

    @classmethod
    def from_json(cls, raw: dict) -> "Intervals":
        return cls(
            name=raw["name"],
            edges=tuple(float(e) for e in raw["edges"]),
            labels=tuple(raw["labels"]),
            unit=raw.get("unit", "m"),
        )


def _fmt(x: float) -> str:
    r = round(x, 1) + 0.0  # + 0.0 turns -0.0 into 0.0
    return f"{r:g}"


def interval_labels(prefix: str, k: int) -> tuple[str, ...]:
    """State names prefix1 .. prefixk (the paper's x1.., z1..)."""
    return tuple(f"{prefix}{i + 1}" for i in range(k))


def make_intervals(name: str, breaks: np.ndarray, prefix: str, unit: str = "m") -> Intervals:
    """Intervals from k + 1 breaks; ModelError naming the column if breaks coincide."""
    breaks = np.asarray(breaks, dtype=np.float64)
    if np.any(np.diff(breaks) <= 0):
        raise ModelError(
            f"column {name!r}: equal-frequency breaks are not distinct ({np.round(breaks, 6).tolist()}): "
            f"too many equal values for {len(breaks) - 1} intervals; lower its bins in params "
            f"(learn.tasks.<task>.bins.{name})"
        )
    return Intervals(name=name, edges=tuple(float(b) for b in breaks), labels=interval_labels(prefix, len(breaks) - 1), unit=unit)


def equal_frequency_breaks(values: np.ndarray, k: int) -> np.ndarray:
    """k + 1 breaks putting an equal share of `values` in each interval (R quantile type 7)."""
    return np.quantile(np.asarray(values, dtype=np.float64), np.linspace(0.0, 1.0, k + 1))


def _type7_ranks(n: int, k: int) -> list[tuple[int, int, float]]:
    """Per break: (lower order statistic, upper order statistic, weight of the upper), 0-based."""
    out = []
    for p in np.linspace(0.0, 1.0, k + 1):
        h = (n - 1) * p
        lo = int(np.floor(h))
        hi = min(lo + 1, n - 1)
        out.append((lo, hi, h - lo))
    return out


class StreamingQuantiles:
    """Exact type-7 quantile breaks of one column seen in batches, in three passes.

    Pass 1 `observe_range`; then `start_histogram()`, pass 2 `observe_histogram`; then
    `start_refine()`, pass 3 `observe_refine`; then `breaks()`. Memory: the histogram plus the
    values inside the few bins that hold a wanted order statistic.
    """

    N_BINS = 1 << 14

    def __init__(self, name: str, k: int) -> None:
        self.name, self.k = name, k
        self.n = 0
        self.lo, self.hi = np.inf, -np.inf
        self._hist: np.ndarray | None = None
        self._wanted: dict[int, list[int]] = {}  # bin -> order statistics (0-based) it holds
        self._below: dict[int, int] = {}  # bin -> number of values in lower bins
        self._kept: dict[int, list[np.ndarray]] = {}

    def observe_range(self, v: np.ndarray) -> None:
        if len(v):
            self.n += len(v)
            self.lo = min(self.lo, float(v.min()))
            self.hi = max(self.hi, float(v.max()))

    def _bin(self, v: np.ndarray) -> np.ndarray:
        span = self.hi - self.lo
        if span <= 0:
            return np.zeros(len(v), dtype=np.int64)
        b = ((v - self.lo) / span * self.N_BINS).astype(np.int64)
        return np.clip(b, 0, self.N_BINS - 1)

    def start_histogram(self) -> None:
        self._hist = np.zeros(self.N_BINS, dtype=np.int64)

    def observe_histogram(self, v: np.ndarray) -> None:
        self._hist += np.bincount(self._bin(v), minlength=self.N_BINS)

    def start_refine(self) -> None:
        cum = np.cumsum(self._hist)
        for lo, hi, _ in _type7_ranks(self.n, self.k):
            for r in (lo, hi):
                b = int(np.searchsorted(cum, r, side="right"))
                self._wanted.setdefault(b, []).append(r)
                self._below[b] = int(cum[b - 1]) if b > 0 else 0
        self._kept = {b: [] for b in self._wanted}

    def observe_refine(self, v: np.ndarray) -> None:
        bins = self._bin(v)
        for b in self._kept:
            sel = v[bins == b]
            if len(sel):
                self._kept[b].append(sel)

    def breaks(self) -> np.ndarray:
        if self.n == 0:
            raise ModelError(f"column {self.name!r}: no values to discretize")
        order: dict[int, float] = {}
        for b, ranks in self._wanted.items():
            vals = np.sort(np.concatenate(self._kept[b])) if self._kept[b] else np.empty(0)
            for r in ranks:
                order[r] = float(vals[r - self._below[b]])
        return np.array([order[lo] + w * (order[hi] - order[lo]) for lo, hi, w in _type7_ranks(self.n, self.k)])
