"""From a trials table to the joint count table of the model nodes, in batches.

The table is the one tabulate writes (`pipeline.schema.trials_schema(spec)`); only rows with
`source == "sim"` are learned from. A `BatchSource` is a function returning a fresh iterator
of Arrow record batches, so the table can be read several times without being held in
memory: pass 1 validates and finds each continuous column's range, passes 2 and 3 find the
exact equal-frequency breaks, pass 4 discretizes and counts (with the CV fold as an axis).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from pipeline import schema
from pipeline.causal.counts import bincount_cells, check_size, fold_of_rows
from pipeline.causal.discretize import Intervals, StreamingQuantiles, make_intervals
from pipeline.causal.params import LearnParams
from pipeline.errors import TableError
from pipeline.tasks import ABSENT, TaskSpec, Variable

BatchSource = Callable[[], Iterator[pa.RecordBatch]]

SIM = "sim"


def frame_source(df: pd.DataFrame, batch_size: int = 262_144) -> BatchSource:
    """Batches of an in-memory trials DataFrame."""
    table = pa.Table.from_pandas(df, preserve_index=False)
    return lambda: iter(table.to_batches(max_chunksize=batch_size))


def parquet_source(path: str | Path, columns: list[str], batch_size: int = 262_144) -> tuple[BatchSource, list[str]]:
    """Batches of `columns` of the Parquet file `path`, and the file's column names."""
    path = Path(path)
    try:
        pf = pq.ParquetFile(path)
    except FileNotFoundError:
        raise TableError(f"{path}: trials table not found") from None
    except (pa.ArrowInvalid, OSError) as e:
        raise TableError(f"{path}: not a readable Parquet file: {e}") from None
    names = pf.schema_arrow.names
    cols = [c for c in columns if c in names]

    def batches() -> Iterator[pa.RecordBatch]:
        # Streamed reads, one thread: without pre-buffering whole row groups the peak RSS at
        # 8M rows fell from 537 to 205 MB here, and the pass got faster (1.05 s vs 2.4 s).
        pf = pq.ParquetFile(path, pre_buffer=False, buffer_size=1 << 20)
        return pf.iter_batches(batch_size=batch_size, columns=cols, use_threads=False)

    return batches, names


def check_columns(spec: TaskSpec, names: list[str], where: str) -> None:
    """TableError naming every column the spec expects but the table lacks, and the reverse."""
    expected = schema.trials_schema(spec).names
    missing = [c for c in expected if c not in names]
    extra = [c for c in names if c not in expected]
    if missing or extra:
        parts = []
        if missing:
            parts.append(f"missing columns of task {spec.name!r}: {', '.join(missing)}")
        if extra:
            parts.append(f"columns not in task {spec.name!r}: {', '.join(extra)}")
        raise TableError(f"{where}: table and task spec disagree: " + "; ".join(parts))


@dataclass
class Encoded:
    """The training rows of one task as counts over the model nodes."""

    # Model nodes, the outcome last.
    nodes: list[str]
    # Ordered state names per node.
    states: dict[str, list[str]]
    # Intervals of the continuous nodes.
    intervals: dict[str, Intervals]
    # Joint counts, shape (folds or 1, *cards): axis 0 is the CV fold.
    counts: np.ndarray
    # Training rows used.
    n_rows: int
    # Rows with source == "sim" seen (before dropping rows with missing values).
    n_sim_rows: int
    # Rows dropped per column for a missing value (missing: drop).
    dropped: dict[str, int] = field(default_factory=dict)
    # Rows dropped in all (a row missing several values counts once).
    n_dropped: int = 0

    @property
    def total(self) -> np.ndarray:
        """Joint counts over the nodes, all folds together."""
        return self.counts.sum(axis=0)


@dataclass
class _Column:
    name: str
    kind: str  # continuous | categorical | outcome
    states: list[str]
    # (action outcome column, its states) under which a null is the state ABSENT, not missing
    # (a multi-action task's variable of an action that was not attempted).
    absent_when: tuple[str, tuple[str, ...]] | None = None


def _columns(spec: TaskSpec) -> list[_Column]:
    cols = []
    for v in spec.model_variables:
        if v.is_continuous:
            cols.append(_Column(v.name, "continuous", [], spec.absent_when(v.name)))
        else:
            cols.append(_Column(v.name, "categorical", list(v.categories)))
    cols.append(_Column(spec.outcome.name, "outcome", ["False", "True"]))
    return cols


def _mark_absent(decoded: dict, cols: list[_Column]) -> None:
    """A null of a column with `absent_when` is not missing: the value stays NaN and counts as
    the state ABSENT (the action was not attempted; the sim rows learned from come from the
    scene, which leaves exactly those values null)."""
    for c in cols:
        if c.absent_when is not None:
            v, missing = decoded[c.name]
            decoded[c.name] = (v, np.zeros_like(missing))


def _sim_rows(batch: pa.RecordBatch) -> pa.RecordBatch:
    if "source" not in batch.schema.names:  # an in-memory frame of sim rows only
        return batch
    mask = pc.equal(batch.column("source"), SIM)
    return batch.filter(pc.fill_null(mask, False))


def _category_codes(arr: pa.Array, states: list[str]) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Codes in `states` (-1 unknown), the null mask, and the unknown values seen."""
    if not pa.types.is_dictionary(arr.type):
        arr = pc.dictionary_encode(arr.cast(pa.string()))
    dictionary = arr.dictionary.to_pylist()
    lookup = np.array([states.index(str(d)) if str(d) in states else -1 for d in dictionary] + [-1], dtype=np.int64)
    idx = arr.indices
    null = idx.is_null().to_numpy(zero_copy_only=False)
    raw = idx.fill_null(len(dictionary)).to_numpy(zero_copy_only=False).astype(np.int64)
    codes = lookup[raw]
    unknown = sorted({str(dictionary[i]) for i in np.unique(raw[(codes < 0) & ~null])})
    return codes, null, unknown


def _decode(batch: pa.RecordBatch, col: _Column, where: str) -> tuple[np.ndarray, np.ndarray]:
    """(values or codes, missing mask) of one column of a sim batch."""
    arr = batch.column(col.name)
    if col.kind == "continuous":
        if not (pa.types.is_floating(arr.type) or pa.types.is_integer(arr.type)):
            raise TableError(f"{where}: column {col.name!r} should be float64 (metres), is {arr.type}")
        v = arr.cast(pa.float64()).to_numpy(zero_copy_only=False)
        missing = np.isnan(v)
        bad = np.isinf(v)
        if bad.any():
            tid = batch.column("trial_id")[int(np.flatnonzero(bad)[0])].as_py() if "trial_id" in batch.schema.names else "?"
            raise TableError(f"{where}: column {col.name!r}: {int(bad.sum())} infinite value(s), first in trial {tid}")
        return v, missing
    if col.kind == "outcome":
        if not pa.types.is_boolean(arr.type):
            raise TableError(f"{where}: outcome column {col.name!r} should be bool, is {arr.type}")
        missing = arr.is_null().to_numpy(zero_copy_only=False)
        v = arr.fill_null(False).to_numpy(zero_copy_only=False).astype(np.int64)
        return v, missing
    codes, missing, unknown = _category_codes(arr, col.states)
    if unknown:
        raise TableError(
            f"{where}: column {col.name!r} has value(s) {unknown} not among its categories {col.states}"
        )
    return codes, missing


def _read(source: BatchSource, cols: list[_Column], missing_policy: str, where: str):
    """Yield (decoded values per column, kept mask) for every sim batch."""
    for batch in source():
        batch = _sim_rows(batch)
        if batch.num_rows == 0:
            continue
        decoded = {c.name: _decode(batch, c, where) for c in cols}
        _mark_absent(decoded, cols)
        any_missing = np.zeros(batch.num_rows, dtype=bool)
        for c in cols:
            any_missing |= decoded[c.name][1]
        if any_missing.any() and missing_policy == "fail":
            c = next(c for c in cols if decoded[c.name][1].any())
            n = int(decoded[c.name][1].sum())
            tid = batch.column("trial_id")[int(np.flatnonzero(decoded[c.name][1])[0])].as_py() if "trial_id" in batch.schema.names else "?"
            raise TableError(
                f"{where}: column {c.name!r} has {n} missing value(s) in a batch (first: trial {tid}); "
                f"set learn.tasks.<task>.missing: drop to drop such rows (they are counted in the report)"
            )
        yield decoded, ~any_missing


def _present(v: np.ndarray, keep: np.ndarray, c: _Column) -> np.ndarray:
    """The kept values of a continuous column, without its ABSENT (NaN) ones."""
    v = v[keep]
    return v if c.absent_when is None else v[~np.isnan(v)]


def _trained_range(breaks: np.ndarray, var: Variable) -> np.ndarray:
    """Breaks whose end edges cover the variable's sampling range, if it is drawn uniformly.

    The trained range of a variable the experiment draws from U[lo, hi] is [lo, hi], not the
    span of the values drawn: a value at the range's edge (the paper's 6 cm sphere offsets)
    is not outside it. A measured variable's trained range is the span observed.
    """
    rng = var.sample_range
    if rng is None:
        return breaks
    out = np.array(breaks, dtype=float)
    out[0] = min(out[0], rng[0])
    out[-1] = max(out[-1], rng[1])
    return out


def encode_table(source: BatchSource, spec: TaskSpec, params: LearnParams, where: str = "trials table") -> Encoded:
    """Validate the sim rows of `source`, discretize, and count them (see module docstring)."""
    params.check_against(spec)
    cols = _columns(spec)
    cont = [c for c in cols if c.kind == "continuous"]
    sketches = {c.name: StreamingQuantiles(c.name, params.bins_of(spec, c.name)) for c in cont}
    # Pass 1: validate, count, ranges, observed states.
    n_sim = n_rows = n_dropped = 0
    dropped = {c.name: 0 for c in cols}
    seen = {c.name: np.zeros(len(c.states), dtype=np.int64) for c in cols if c.kind != "continuous"}
    for decoded, keep in _read(source, cols, params.missing, where):
        n_sim += len(keep)
        n_rows += int(keep.sum())
        n_dropped += int((~keep).sum())
        for c in cols:
            v, miss = decoded[c.name]
            dropped[c.name] += int(miss.sum())
            if c.kind == "continuous":
                sketches[c.name].observe_range(_present(v, keep, c))
            else:
                seen[c.name] += np.bincount(v[keep], minlength=len(c.states))
    if n_sim == 0:
        raise TableError(f"{where}: no rows with source == {SIM!r}: nothing to learn from")
    if n_rows == 0:
        raise TableError(f"{where}: every one of the {n_sim} sim rows has a missing value: nothing to learn from")
    outcome = spec.outcome.name
    if np.count_nonzero(seen[outcome]) < 2:
        only = cols[-1].states[int(np.argmax(seen[outcome]))]
        raise TableError(f"{where}: outcome column {outcome!r} has a single class ({only}) in all {n_rows} rows: nothing to learn")
    for c in cols:
        if c.kind == "continuous":
            s = sketches[c.name]
            if s.lo == s.hi:
                raise TableError(f"{where}: column {c.name!r} is constant ({s.lo}) in all {n_rows} rows: it cannot be discretized or learned")
        elif c.kind == "categorical" and np.count_nonzero(seen[c.name]) < 2:
            only = c.states[int(np.argmax(seen[c.name]))]
            raise TableError(f"{where}: column {c.name!r} is constant ({only}) in all {n_rows} rows: it carries no information")
    # Passes 2 and 3: exact equal-frequency breaks.
    if cont:
        for s in sketches.values():
            s.start_histogram()
        for decoded, keep in _read(source, cols, params.missing, where):
            for c in cont:
                sketches[c.name].observe_histogram(_present(decoded[c.name][0], keep, c))
        for s in sketches.values():
            s.start_refine()
        for decoded, keep in _read(source, cols, params.missing, where):
            for c in cont:
                sketches[c.name].observe_refine(_present(decoded[c.name][0], keep, c))
    intervals = {
        c.name: make_intervals(
            c.name, _trained_range(sketches[c.name].breaks(), spec.variable(c.name)), params.label_of(c.name),
            spec.variable(c.name).unit or "m",
        )
        for c in cont
    }
    states = {c.name: list(intervals[c.name].labels) if c.kind == "continuous" else c.states for c in cols}
    for c in cont:
        if c.absent_when is not None:
            states[c.name].append(ABSENT)
    folds = params.cv.folds or 1
    shape = (folds, *(len(states[c.name]) for c in cols))
    check_size(shape)
    counts = np.zeros(shape, dtype=np.int64)
    # Pass 4: discretize and count.
    row = 0
    for decoded, keep in _read(source, cols, params.missing, where):
        n = int(keep.sum())
        fold = fold_of_rows(params.cv.seed, folds, row, n) if folds > 1 else np.zeros(n, dtype=np.int64)
        row += n
        codes = [fold]
        for c in cols:
            v = decoded[c.name][0][keep]
            if c.kind == "continuous" and c.absent_when is not None:
                absent = np.isnan(v)
                code = intervals[c.name].codes(np.where(absent, intervals[c.name].edges[0], v))[0]
                codes.append(np.where(absent, len(intervals[c.name].labels), code))
            else:
                codes.append(intervals[c.name].codes(v)[0] if c.kind == "continuous" else v)
        counts += bincount_cells(codes, shape)
    return Encoded(
        nodes=[c.name for c in cols],
        states=states,
        intervals=intervals,
        counts=counts,
        n_rows=n_rows,
        n_sim_rows=n_sim,
        dropped={k: v for k, v in dropped.items() if v},
        n_dropped=n_dropped,
    )
