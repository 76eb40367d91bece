"""From a trials table to the joint count table of the model nodes, in one pass.

The table is the one tabulate writes (`pipeline.schema.trials_schema(spec)`); only rows with
`source == "sim"` are learned from. A `BatchSource` is a function returning a fresh iterator
of Arrow record batches of the model columns. They are read once: each batch is validated
and decoded (continuous values as float64, categories and the outcome as small state codes)
and kept; then the exact equal-frequency breaks come from the values (`np.partition`), and
one `np.bincount` over the cells, with the CV fold as the first axis, makes the joint count
table. Memory: 8 bytes per continuous value and 1 per category of the training rows (about
45 MB at 800,000 sphere rows), plus the count table.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterator

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from pipeline import schema
from pipeline.causal.counts import bincount_cells, check_size, fold_of_rows
from pipeline.causal.discretize import Intervals, exact_breaks, make_intervals
from pipeline.causal.params import LearnParams
from pipeline.errors import TableError
from pipeline.tasks import ABSENT, TaskSpec, Variable

if TYPE_CHECKING:  # annotations only: pandas costs a second to import
    import pandas as pd

BatchSource = Callable[[], Iterator[pa.RecordBatch]]

SIM = "sim"


def frame_source(df: pd.DataFrame, batch_size: int = 262_144) -> BatchSource:
    """Batches of an in-memory trials DataFrame."""
    table = pa.Table.from_pandas(df, preserve_index=False)
    return lambda: iter(table.to_batches(max_chunksize=batch_size))


def parquet_source(path: str | Path, columns: list[str], batch_size: int = 262_144) -> tuple[BatchSource, list[str]]:
    """Batches of `columns` of the Parquet file `path`, and the file's column names.

    The `source` column is read dictionary-encoded (comparing it to "sim" is then one compare
    per distinct value); read no `trial_id` column for speed and pass `trial_id_reader(path)`
    to `encode_table`, which reads it only to name a bad row."""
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
        pf = pq.ParquetFile(path, pre_buffer=False, buffer_size=1 << 20, read_dictionary=["source"])
        return pf.iter_batches(batch_size=batch_size, columns=cols, use_threads=False)

    return batches, names


def trial_id_reader(path: str | Path) -> Callable[[int], str]:
    """`row -> trial_id` of the Parquet file `path` (reads the column when first asked)."""

    def trial_at(row: int) -> str:
        if "trial_id" not in pq.read_schema(path).names:
            return f"at row {row}"
        return str(pq.read_table(path, columns=["trial_id"]).column("trial_id")[row].as_py())

    return trial_at


def check_columns(spec: TaskSpec, names: list[str], where: str) -> None:
    """TableError naming every column the spec expects but the table lacks, and the reverse.
    A family run's physics columns (physics_variant, physics_<field>) are records of the
    trial, not model variables: allowed, and not read."""
    expected = schema.trials_schema(spec).names
    missing = [c for c in expected if c not in names]
    extra = [c for c in names if c not in expected and not schema.is_physics_column(c)]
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


def _present(v: np.ndarray, c: _Column) -> np.ndarray:
    """The values of a continuous column without its ABSENT (NaN) ones."""
    return v if c.absent_when is None else v[~np.isnan(v)]


# Arrow arrays become numpy arrays through their buffers: pyarrow's own conversions
# (Array.to_numpy, a Python scalar in a compute call such as pc.equal(col, "sim")) import
# pandas, a second of start-up that `whyfail learn` does not otherwise need.
_NUMPY_TYPES = {
    pa.int8(): np.int8, pa.int16(): np.int16, pa.int32(): np.int32, pa.int64(): np.int64,
    pa.uint8(): np.uint8, pa.uint16(): np.uint16, pa.uint32(): np.uint32, pa.uint64(): np.uint64,
    pa.float32(): np.float32, pa.float64(): np.float64,
}


def _bits(buf: pa.Buffer, offset: int, n: int) -> np.ndarray:
    return np.unpackbits(np.frombuffer(buf, dtype=np.uint8), bitorder="little")[offset : offset + n].astype(bool)


def _to_numpy(arr: pa.Array) -> tuple[np.ndarray, np.ndarray]:
    """(values, null mask) of a boolean or fixed-width numeric array (values at nulls: 0)."""
    n, off = len(arr), arr.offset
    validity, data = arr.buffers()[:2]
    null = ~_bits(validity, off, n) if arr.null_count and validity is not None else np.zeros(n, dtype=bool)
    if pa.types.is_boolean(arr.type):
        values = _bits(data, off, n)
    else:
        values = np.frombuffer(data, dtype=_NUMPY_TYPES[arr.type], count=off + n)[off:]
    if null.any():
        values = np.where(null, values.dtype.type(0), values)
    return values, null


def _sim_mask(batch: pa.RecordBatch) -> np.ndarray | None:
    """Which rows of `batch` are simulated (None: every row, the frame has no source column)."""
    if "source" not in batch.schema.names:  # an in-memory frame of sim rows only
        return None
    col = batch.column("source")
    if not pa.types.is_dictionary(col.type):
        col = pc.dictionary_encode(col)
    # Compared once per distinct value, then looked up by the dictionary indices.
    is_sim = np.array([d == SIM for d in col.dictionary.to_pylist()] + [False], dtype=bool)
    return is_sim[_indices(col.indices, len(col.dictionary))]


def _indices(idx: pa.Array, null_code: int) -> np.ndarray:
    """Dictionary indices as int64, nulls as `null_code`."""
    raw, null = _to_numpy(idx)
    raw = raw.astype(np.int64)
    raw[null] = null_code
    return raw


def _category_codes(arr: pa.Array, states: list[str], rows: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Codes in `states` (-1 unknown), the null mask, and the unknown values seen, of `rows`."""
    if not pa.types.is_dictionary(arr.type):
        arr = pc.dictionary_encode(arr.cast(pa.string()))
    dictionary = arr.dictionary.to_pylist()
    lookup = np.array([states.index(str(d)) if str(d) in states else -1 for d in dictionary] + [-1], dtype=np.int64)
    raw = _indices(arr.indices, len(dictionary))
    if rows is not None:
        raw = raw[rows]
    null = raw == len(dictionary)
    codes = lookup[raw]
    unknown = sorted({str(dictionary[i]) for i in np.unique(raw[(codes < 0) & ~null])})
    return codes, null, unknown


def _decode(arr: pa.Array, col: _Column, where: str, trial_at: Callable[[int], str], rows: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(values or codes, missing mask) of one column at the sim rows `rows` of its batch (None:
    all); `trial_at(i)` names the i-th of those rows."""
    if col.kind == "continuous":
        if not (pa.types.is_floating(arr.type) or pa.types.is_integer(arr.type)):
            raise TableError(f"{where}: column {col.name!r} should be float64 (metres), is {arr.type}")
        v, null = _to_numpy(arr)
        v = v.astype(np.float64)
        v[null] = np.nan
        if rows is not None:
            v = v[rows]
        missing = np.isnan(v)
        bad = np.isinf(v)
        if bad.any():
            raise TableError(f"{where}: column {col.name!r}: {int(bad.sum())} infinite value(s), first in trial {trial_at(int(np.flatnonzero(bad)[0]))}")
        return v, missing
    if col.kind == "outcome":
        if not pa.types.is_boolean(arr.type):
            raise TableError(f"{where}: outcome column {col.name!r} should be bool, is {arr.type}")
        v, missing = _to_numpy(arr)
        if rows is not None:
            v, missing = v[rows], missing[rows]
        return v.astype(np.int8), missing
    codes, missing, unknown = _category_codes(arr, col.states, rows)
    if unknown:
        raise TableError(
            f"{where}: column {col.name!r} has value(s) {unknown} not among its categories {col.states}"
        )
    return codes.astype(np.int8 if len(col.states) < 128 else np.int64), missing


def _read(source: BatchSource, cols: list[_Column], missing_policy: str, where: str, trial_id_at: Callable[[int], str] | None):
    """Yield (decoded values per column, kept mask) of the sim rows of every batch."""
    offset = 0
    for batch in source():
        sim = _sim_mask(batch)
        rows = np.flatnonzero(sim) if sim is not None else None
        first, offset = offset, offset + batch.num_rows
        if rows is not None and len(rows) == 0:
            continue
        if batch.num_rows == 0:
            continue

        def trial_at(i: int, batch=batch, rows=rows, first=first) -> str:
            j = int(rows[i]) if rows is not None else i  # row of the batch
            if "trial_id" in batch.schema.names:
                return str(batch.column("trial_id")[j].as_py())
            return trial_id_at(first + j) if trial_id_at is not None else f"at row {first + j}"

        select = None if rows is None or len(rows) == batch.num_rows else rows
        decoded = {c.name: _decode(batch.column(c.name), c, where, trial_at, select) for c in cols}
        _mark_absent(decoded, cols)
        n = len(next(iter(decoded.values()))[0])
        any_missing = np.zeros(n, dtype=bool)
        for c in cols:
            any_missing |= decoded[c.name][1]
        if any_missing.any() and missing_policy == "fail":
            c = next(c for c in cols if decoded[c.name][1].any())
            n_miss = int(decoded[c.name][1].sum())
            tid = trial_at(int(np.flatnonzero(decoded[c.name][1])[0]))
            raise TableError(
                f"{where}: column {c.name!r} has {n_miss} missing value(s) in a batch (first: trial {tid}); "
                f"set learn.tasks.<task>.missing: drop to drop such rows (they are counted in the report)"
            )
        yield decoded, ~any_missing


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


def encode_table(
    source: BatchSource, spec: TaskSpec, params: LearnParams, where: str = "trials table",
    trial_id_at: Callable[[int], str] | None = None, intervals: dict[str, Intervals] | None = None,
    states: dict[str, list[str]] | None = None,
) -> Encoded:
    """Validate the sim rows of `source`, discretize, and count them (see module docstring).

    `intervals` and `states` (a learned model's) count the rows in that model's cells instead
    of discretizing them anew; the checks that a column varies are then skipped (a subset of
    the training rows, such as one physics variant's, may succeed every time).

    `trial_id_at(row)` names the trial at a row of the source in error messages, when the
    batches do not carry a trial_id column (`parquet_source` reads it only then)."""
    params.check_against(spec)
    cols = _columns(spec)
    cont = [c for c in cols if c.kind == "continuous"]
    # The one pass: validate and decode every sim batch; keep the values (continuous) and the
    # state codes (the others) of the complete rows.
    n_sim = n_rows = n_dropped = 0
    dropped = {c.name: 0 for c in cols}
    parts: dict[str, list[np.ndarray]] = {c.name: [] for c in cols}
    for decoded, keep in _read(source, cols, params.missing, where, trial_id_at):
        n_sim += len(keep)
        k = int(keep.sum())
        n_rows += k
        n_dropped += len(keep) - k
        for c in cols:
            v, miss = decoded[c.name]
            dropped[c.name] += int(miss.sum())
            parts[c.name].append(v if k == len(keep) else v[keep])
    if n_sim == 0:
        raise TableError(f"{where}: no rows with source == {SIM!r}: nothing to learn from")
    if n_rows == 0:
        raise TableError(f"{where}: every one of the {n_sim} sim rows has a missing value: nothing to learn from")
    values = {c.name: np.concatenate(parts.pop(c.name)) for c in cols}
    seen = {c.name: np.bincount(values[c.name], minlength=len(c.states)) for c in cols if c.kind != "continuous"}
    outcome = spec.outcome.name
    if intervals is not None:
        return _count_in(values, cols, intervals, states, params, n_rows, n_sim, dropped, n_dropped)
    if np.count_nonzero(seen[outcome]) < 2:
        only = cols[-1].states[int(np.argmax(seen[outcome]))]
        raise TableError(f"{where}: outcome column {outcome!r} has a single class ({only}) in all {n_rows} rows: nothing to learn")
    for c in cols:
        if c.kind == "continuous":
            v = _present(values[c.name], c)
            lo, hi = (float(v.min()), float(v.max())) if len(v) else (0.0, 0.0)
            if lo == hi:
                raise TableError(f"{where}: column {c.name!r} is constant ({lo}) in all {n_rows} rows: it cannot be discretized or learned")
        elif c.kind == "categorical" and np.count_nonzero(seen[c.name]) < 2:
            only = c.states[int(np.argmax(seen[c.name]))]
            raise TableError(f"{where}: column {c.name!r} is constant ({only}) in all {n_rows} rows: it carries no information")
    # Exact equal-frequency breaks from the values in memory.
    intervals = {
        c.name: make_intervals(
            c.name, _trained_range(exact_breaks(_present(values[c.name], c), params.bins_of(spec, c.name)), spec.variable(c.name)),
            params.label_of(c.name), spec.variable(c.name).unit or "m",
        )
        for c in cont
    }
    states = {c.name: list(intervals[c.name].labels) if c.kind == "continuous" else c.states for c in cols}
    for c in cont:
        if c.absent_when is not None:
            states[c.name].append(ABSENT)
    return _count_in(values, cols, intervals, states, params, n_rows, n_sim, dropped, n_dropped)


def _count_in(values, cols, intervals, states, params, n_rows, n_sim, dropped, n_dropped) -> Encoded:
    """Count the decoded `values` in the cells of `intervals` and `states`."""
    folds = params.cv.folds or 1
    shape = (folds, *(len(states[c.name]) for c in cols))
    check_size(shape)
    # Discretize and count: one bincount over the cells, the CV fold as the first axis.
    fold = fold_of_rows(params.cv.seed, folds, 0, n_rows) if folds > 1 else np.zeros(n_rows, dtype=np.int8)
    codes = [fold]
    for c in cols:
        v = values.pop(c.name)
        if c.kind == "continuous" and c.absent_when is not None:
            absent = np.isnan(v)
            code = intervals[c.name].codes(np.where(absent, intervals[c.name].edges[0], v))[0]
            codes.append(np.where(absent, len(intervals[c.name].labels), code))
        else:
            codes.append(intervals[c.name].codes(v)[0] if c.kind == "continuous" else v)
    counts = bincount_cells(codes, shape)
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
