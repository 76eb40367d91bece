"""Equal-frequency discretization of continuous variables (paper section III-A).

A continuous variable is cut into k intervals holding an equal number of training samples.
The breaks are R's `quantile(x, seq(0, 1, length.out = k + 1))` (type 7, linear
interpolation: numpy's default), and the intervals are R's `cut(..., include.lowest = TRUE)`:
the first is closed `[e0, e1]`, the others `(e_i, e_i+1]`, as bnlearn's
`discretize(method = "quantile")` makes them and as the paper prints them.

Edges are kept in metres (the spec's unit); `describe()` prints them in cm like the paper:
"z1: [0.4, 1.8], z2: (1.8, 3.2], ...". A value below the first edge or above the last maps
to the end interval and is flagged as outside the trained range.

`exact_breaks` computes the type-7 breaks from the few order statistics they need
(`np.partition` of the column's values, read once), with R's interpolation formula.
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


def exact_breaks(values: np.ndarray, k: int) -> np.ndarray:
    """k + 1 equal-frequency breaks of `values` (R quantile type 7), from the order statistics
    they need (`np.partition`, no full sort): bnlearn's `discretize(method = "quantile")`."""
    v = np.asarray(values, dtype=np.float64)
    if len(v) == 0:
        raise ModelError("no values to discretize")
    ranks = _type7_ranks(len(v), k)
    part = np.partition(v, sorted({r for lo, hi, _ in ranks for r in (lo, hi)}))
    order = {r: float(part[r]) for lo, hi, _ in ranks for r in (lo, hi)}
    return np.array([order[lo] + w * (order[hi] - order[lo]) for lo, hi, w in ranks])
