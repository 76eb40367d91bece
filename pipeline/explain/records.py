"""The explanation record (DESIGN.md), how one is made from a search, and how a set of them
is written: `explanations/<task>.parquet` (typed columns, nested structs) and `.jsonl`
(one JSON object a line, the same fields) for the review stage.

Fields, in order:
  trial_id, task, source, robot       where the failure comes from (None for a CLI query)
  values                              variable -> value given (metres / category)
  intervals                           variable -> its state (interval label or category)
  outside_range                       variables whose value lies outside the trained range
  p_now                               P(outcome in X_goal | the failure's states)
  found                               whether a solution reaching epsilon was found
  solution_intervals, p_solution      the closest solution (None when not found)
  changed                             variables the closest solution changes
  sentence                            the explanation in words (or why there is none)
  other_solutions                     [{intervals, p, changed, sentence}]: the other
                                      solutions at the same minimal depth, most probable first
  best_p                              highest P among supported nodes visited
  nodes_expanded                      search statistics (in memory also search_ms, the wall
                                      time: not written to the files, which are the same
                                      bytes in every run; the stage logs the times in
                                      `<out>.provenance.json`)
  tree                                [{id, parent, intervals, changed_var, p, supported,
                                      solution}]: every node generated; id 0 is the failure;
                                      its intervals hold the variables connected to the
                                      outcome in the graph (the others cannot change P)
"""

from __future__ import annotations

import contextlib
import json
import math
import shutil
import time
from typing import Any, Callable, Iterable, Iterator, Mapping

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.atomic import atomic_path
from pipeline.errors import TableError
from pipeline.explain.search import Explainer, SearchResult, Solution
from pipeline.explain.words import contrast_sentence, no_solution_sentence, success_sentence
from pipeline.tasks import TaskSpec

EXPLANATIONS_DIR = "explanations"

FIELDS = (
    "trial_id", "task", "source", "robot", "values", "intervals", "outside_range", "p_now",
    "found", "solution_intervals", "p_solution", "changed", "sentence", "other_solutions",
    "best_p", "nodes_expanded", "search_ms", "tree",
)
# Fields written to the files: all but the wall time, so a re-run writes the same bytes.
WRITTEN_FIELDS = tuple(f for f in FIELDS if f != "search_ms")


def explanation_paths(task: str, root: str = EXPLANATIONS_DIR) -> tuple[str, str]:
    """(parquet, jsonl) paths of a task's explanations."""
    return f"{root}/{task}.parquet", f"{root}/{task}.jsonl"


def _sentence(explainer: Explainer, start: Mapping[str, str], sol: Solution) -> str:
    key = (tuple(start.items()), tuple(sol.states.items()), sol.changed) if explainer.remember else None
    text = explainer.sentences.get(key) if key else None
    if text is None:
        m = explainer.model
        states = {v: m.states(v) for v in sol.changed}
        text = contrast_sentence(m.spec, states, start, sol.states, sol.changed)
        if key:
            explainer.sentences[key] = text
    return text


def explain_states(explainer: Explainer, start: Mapping[str, str]) -> tuple[SearchResult, str]:
    """Search from `start` (only the failure is evaluated when it already reaches epsilon):
    the result and its sentence. Searches are remembered by the explainer, and so are these
    answers (Explainer.sentences, keyed by the states)."""
    key = ("explained", tuple(start.items())) if explainer.remember else None
    hit = explainer.sentences.get(key) if key else None
    if hit is None:
        hit = _explain_states(explainer, start)
        if key:
            explainer.sentences[key] = hit
    return hit


def _explain_states(explainer: Explainer, start: Mapping[str, str]) -> tuple[SearchResult, str]:
    s = explainer.settings
    p_now, _ = explainer.query(start, start)
    if p_now > s.epsilon:
        result = explainer.search(start, expand=False)
        return result, success_sentence(explainer.model.spec, result.p_now, s.epsilon, explainer.model.outcome)
    result = explainer.search_cached(start)
    if result.found:
        return result, _sentence(explainer, start, result.solution)
    return result, no_solution_sentence(s.epsilon, result.best_p, s.max_changes, result.stop_reason)


def tree_records(result: SearchResult) -> list[dict[str, Any]]:
    """The search tree as plain dicts (the `tree` field): id, parent, intervals, changed_var,
    p, supported, solution."""
    return result.tree_dicts()


class Record(dict):
    """An explanation record: a dict of FIELDS. `shared`, when set, holds the fields it has in
    common with every record of the same failure states (the same objects: intervals, P,
    solutions, sentences, tree), and their JSON once encoded, so that the writer encodes them
    once; a record whose shared fields are replaced is written in full (dict(rec) is a
    plain copy)."""

    __slots__ = ("shared",)


class _Shared:
    """The fields of a record that depend only on the failure's states (and the tree mode)."""

    __slots__ = ("fields", "json")

    def __init__(self, fields: dict[str, Any]):
        self.fields = fields
        self.json: tuple[str, str] | None = None


# The fields a _Shared holds, besides intervals (in FIELDS order, search_ms between the last two).
_SHARED_TAIL = ("p_now", "found", "solution_intervals", "p_solution", "changed", "sentence", "other_solutions",
                "best_p", "nodes_expanded", "tree")


def explanation_record(
    explainer: Explainer,
    values: Mapping[str, Any],
    *,
    trial_id: str | None = None,
    source: str | None = None,
    robot: str | None = None,
    with_tree: bool = True,
    states: tuple[Mapping[str, str], list[str]] | None = None,
) -> dict[str, Any]:
    """The explanation record of one failure given by its variable values.

    `states`, when given, is what `model.to_states(values)` returns, computed beforehand
    (the batch bins every failure's values at once, CausalModel.column_states).

    `intervals` holds every given model variable; the search (and the tree's intervals) only
    the variables connected to the outcome in the graph; solution intervals are the failure's
    with the solution's changes applied. When the explainer remembers its searches, records
    of failures with the same states share the objects of those fields (Record.shared):
    treat a record as read-only.
    """
    t0 = time.perf_counter()
    m = explainer.model
    states, outside = states if states is not None else m.to_states(dict(values))
    given = {v: states[v] for v in m.nodes if v in states and v != m.outcome}
    key = ("record", tuple(given.items()), with_tree) if explainer.remember else None
    shared = explainer.sentences.get(key) if key else None
    if shared is None:
        shared = _Shared(_shared_fields(explainer, given, with_tree))
        if key:
            explainer.sentences[key] = shared
    f = shared.fields
    rec = Record(
        trial_id=trial_id, task=m.spec.name, source=source, robot=robot,
        values={v: values[v] for v in given}, intervals=f["intervals"],
        outside_range=[v for v in given if v in outside] if outside else [],
    )
    for k in _SHARED_TAIL[:-1]:
        rec[k] = f[k]
    rec["search_ms"] = 0.0
    rec["tree"] = f["tree"]
    rec.shared = shared
    rec["search_ms"] = (time.perf_counter() - t0) * 1000.0
    return rec


def _shared_fields(explainer: Explainer, given: dict[str, str], with_tree: bool) -> dict[str, Any]:
    start = {v: s for v, s in given.items() if v in explainer.relevant}
    result, sentence = explain_states(explainer, start)
    sol = result.solution
    return {
        "intervals": given,
        "p_now": result.p_now,
        "found": result.found,
        "solution_intervals": {**given, **sol.states} if sol else None,
        "p_solution": sol.p if sol else None,
        "changed": list(sol.changed) if sol else [],
        "sentence": sentence,
        "other_solutions": [
            {"intervals": {**given, **o.states}, "p": o.p, "changed": list(o.changed), "sentence": _sentence(explainer, start, o)}
            for o in result.others
        ],
        "best_p": result.best_p,
        "nodes_expanded": result.nodes_expanded,
        "tree": tree_records(result) if with_tree else [],
    }


# -- writing ---------------------------------------------------------------------------
def explanations_schema(spec: TaskSpec) -> pa.Schema:
    """Arrow schema of explanations/<task>.parquet: nested structs keyed by variable name."""
    mv = spec.model_variables
    values_t = pa.struct([pa.field(v.name, pa.float64() if v.is_continuous else pa.string()) for v in mv])
    states_t = pa.struct([pa.field(v.name, pa.string()) for v in mv])
    strings = pa.list_(pa.string())
    other_t = pa.struct([("intervals", states_t), ("p", pa.float64()), ("changed", strings), ("sentence", pa.string())])
    node_t = pa.struct(
        [
            ("id", pa.int64()),
            ("parent", pa.int64()),
            ("intervals", states_t),
            ("changed_var", pa.string()),
            ("p", pa.float64()),
            ("supported", pa.bool_()),
            ("solution", pa.bool_()),
        ]
    )
    return pa.schema(
        [
            ("trial_id", pa.string()),
            ("task", pa.string()),
            ("source", pa.string()),
            ("robot", pa.string()),
            ("values", values_t),
            ("intervals", states_t),
            ("outside_range", strings),
            ("p_now", pa.float64()),
            ("found", pa.bool_()),
            ("solution_intervals", states_t),
            ("p_solution", pa.float64()),
            ("changed", strings),
            ("sentence", pa.string()),
            ("other_solutions", pa.list_(other_t)),
            ("best_p", pa.float64()),
            ("nodes_expanded", pa.int64()),
            ("tree", pa.list_(node_t)),
        ],
        metadata={"task": spec.name},
    )


def _json_default(x: Any) -> Any:
    if hasattr(x, "item"):  # numpy scalars
        return x.item()
    raise TypeError(f"not JSON serializable: {type(x).__name__}")


# The encoder json.dumps would build per call, built once. (orjson is not used here: it
# prints some floats differently, 9.036240915170218e-05 as 0.00009036240915170218 and
# -6.946841897767508e-06 as -6.946841897767508e-6, which would change the files' bytes.)
_ENCODER = json.JSONEncoder(default=_json_default, separators=(",", ":"))


def record_json(record: Mapping[str, Any]) -> str:
    """One record as a JSON line (NaN written as null)."""
    clean = {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in record.items()}
    return _ENCODER.encode(clean)


def _clean(v: Any) -> Any:
    return None if isinstance(v, float) and math.isnan(v) else v


_KEY = {k: _ENCODER.encode(k) + ":" for k in FIELDS}
_HEAD = ("trial_id", "task", "source", "robot", "values")


def _written_line(record: Mapping[str, Any]) -> str:
    """record_json of the record's WRITTEN_FIELDS, the same text; a Record's shared fields
    encoded once (the JSON encoder writes an object as its members' encodings joined by
    ',' and ':', so the line is assembled from the encodings of its parts)."""
    shared = getattr(record, "shared", None)
    if shared is None or any(record[k] is not shared.fields[k] for k in ("intervals", *_SHARED_TAIL)):
        return record_json({k: record[k] for k in WRITTEN_FIELDS})
    if shared.json is None:
        f = shared.fields
        shared.json = (
            "," + _KEY["intervals"] + _ENCODER.encode(f["intervals"]) + "," + _KEY["outside_range"],
            "".join("," + _KEY[k] + _ENCODER.encode(_clean(f[k])) for k in _SHARED_TAIL) + "}",
        )
    middle, tail = shared.json
    head = _ENCODER.encode({k: _clean(record[k]) for k in _HEAD})
    outside = record["outside_range"]
    return head[:-1] + middle + (_ENCODER.encode(outside) if outside else "[]") + tail


# Fields of a record kept in memory after it is written (for counts and the closed loop).
SUMMARY_FIELDS = ("trial_id", "source", "found", "intervals", "solution_intervals", "changed", "search_ms")


def _table(rows: list[dict[str, Any]], schema: pa.Schema, where: str) -> pa.Table:
    """The Arrow table of a batch of written rows; TableError naming the first trial whose
    record does not fit the schema (e.g. a trials column of the wrong type)."""
    try:
        return pa.Table.from_pylist(rows, schema=schema)
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        for row in rows:
            try:
                pa.Table.from_pylist([row], schema=schema)
            except (pa.ArrowInvalid, pa.ArrowTypeError) as e:
                raise TableError(
                    f"{where}trial {row.get('trial_id')!r}: its explanation does not fit the explanations schema ({e})"
                ) from None
        raise


def _write_rows(spec: TaskSpec, records: Iterable[Mapping[str, Any]], write_table, f, batch_rows: int,
                summary_fields: tuple[str, ...], where: str) -> list[dict[str, Any]]:
    """Write `records` as JSON lines to `f` and as Arrow tables of `batch_rows` rows to
    `write_table` (an empty table if there are none); returns each record's summary_fields."""
    schema = explanations_schema(spec)
    summary: list[dict[str, Any]] = []
    batch: list[dict[str, Any]] = []

    def flush() -> None:
        write_table(_table(batch, schema, where))
        batch.clear()

    for r in records:
        f.write(_written_line(r) + "\n")
        batch.append(r)  # (the Arrow conversion reads the schema's fields only: no search_ms)
        summary.append({k: r[k] for k in summary_fields})
        if len(batch) >= batch_rows:
            flush()
    if batch or not summary:
        flush()
    return summary


def write_explanations(
    spec: TaskSpec,
    records: Iterable[Mapping[str, Any]],
    parquet_path,
    jsonl_path,
    batch_rows: int = 5000,
    summary_fields: tuple[str, ...] = SUMMARY_FIELDS,
    where: str = "",
) -> list[dict[str, Any]]:
    """Stream `records` to both files atomically (neither is left half-written), in batches
    of `batch_rows` (one Parquet row group each); returns each record's `summary_fields`.
    `where` prefixes the message of a record that cannot be written (the trials file)."""
    schema = explanations_schema(spec)
    with atomic_path(parquet_path, ".parquet") as tp, atomic_path(jsonl_path, ".jsonl") as tj:
        with pq.ParquetWriter(tp, schema) as writer, open(tj, "w") as f:
            return _write_rows(spec, records, writer.write_table, f, batch_rows, summary_fields, where)


# -- parts: the same files written by several processes ---------------------------------
# A part is a contiguous run of records written to its own .jsonl and an Arrow IPC stream
# (one record batch per `batch_rows` records); joined in order, parts whose sizes are
# multiples of batch_rows give the files write_explanations writes, byte for byte: the JSON
# lines are concatenated, each batch becomes the same Parquet row group.
def write_part(
    spec: TaskSpec,
    records: Iterable[Mapping[str, Any]],
    jsonl_path,
    arrow_path,
    batch_rows: int = 5000,
    summary_fields: tuple[str, ...] = SUMMARY_FIELDS,
    where: str = "",
) -> list[dict[str, Any]]:
    """Write one part of an explanations file: `records` to `jsonl_path` (JSON lines) and
    `arrow_path` (Arrow IPC stream, a batch per `batch_rows` records); returns each
    record's `summary_fields`."""
    import pyarrow.ipc as ipc

    schema = explanations_schema(spec)
    with pa.OSFile(str(arrow_path), "wb") as sink, ipc.new_stream(sink, schema) as stream, open(jsonl_path, "w") as f:
        return _write_rows(spec, records, stream.write_table, f, batch_rows, summary_fields, where)


@contextlib.contextmanager
def joined_explanations(spec: TaskSpec, parquet_path, jsonl_path) -> Iterator[Callable[[Any, Any], None]]:
    """A context giving `add(jsonl_part, arrow_part)`, which appends a part (write_part) to
    both outputs; the outputs are written atomically when the block ends without error,
    and nothing is left when it fails."""
    import pyarrow.ipc as ipc

    schema = explanations_schema(spec)
    with atomic_path(parquet_path, ".parquet") as tp, atomic_path(jsonl_path, ".jsonl") as tj:
        with pq.ParquetWriter(tp, schema) as writer, open(tj, "wb") as f:
            def add(jsonl_part, arrow_part) -> None:
                with open(jsonl_part, "rb") as src:
                    shutil.copyfileobj(src, f, 1 << 20)
                with pa.memory_map(str(arrow_part)) as source:
                    for batch in ipc.open_stream(source):
                        writer.write_table(pa.Table.from_batches([batch], schema=schema))

            yield add


def read_explanations_jsonl(path, task: str | None = None) -> list[dict[str, Any]]:
    """The records of an explanations .jsonl file, checked: TableError naming the file and
    line of a line that is not a JSON object with a trial_id, or of another task's record."""
    records = []
    try:
        f = open(path, encoding="utf-8")
    except FileNotFoundError:
        raise TableError(f"{path}: explanations file not found (run `whyfail explain` first)") from None
    with f:
        for n, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as e:
                raise TableError(f"{path}, line {n}: not valid JSON ({e.msg})") from None
            if not isinstance(rec, dict) or "trial_id" not in rec:
                raise TableError(f"{path}, line {n}: an explanation record must be an object with a trial_id")
            if task and rec.get("task") not in (None, task):
                raise TableError(f"{path}, line {n}: record of task {rec.get('task')!r}, expected {task!r}")
            for key in ("tree", "other_solutions", "changed"):
                if rec.get(key) is not None and not isinstance(rec[key], list):
                    raise TableError(f"{path}, line {n}: {key!r} must be a list")
            records.append(rec)
    return records
