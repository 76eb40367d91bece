"""MCAP recordings -> the `trials` and `trajectories` Parquet tables, streamed in batches.

Messages are taken one chunk at a time from `pipeline.recording.reader` (CRCs checked) and
decoded in bulk by Arrow's JSON reader; rows are buffered up to `batch_rows` and handed to a
sink, so memory is bounded by the batch size and the largest chunk, not the number of trials.
The per-file map from a trial's MCAP sequence to its id is the only state that grows with a
file (one entry per trial of that file), plus 8 bytes a trial for the duplicate check.
With `workers` > 1, whole files are decoded on worker processes (`tabulate_file`) and their
per-chunk tables written here in the files' order, so the bytes do not depend on the count.
"""

from __future__ import annotations

import dataclasses
import io
import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Protocol

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.json as pj
import pyarrow.parquet as pq

from pipeline import schema
from pipeline.errors import RecordingError, TableError
from pipeline import runs
from pipeline.recording.reader import TopicMessages, interval_lost, iter_chunks, read_metadata, scan_recording
from pipeline.tasks import TaskSpec, load_task

log = logging.getLogger(__name__)

# Salvage report written beside the tables by `tabulate --salvage`.
SALVAGE_REPORT_FILE = schema.SALVAGE_REPORT_FILE

_TOPICS = [schema.TRIAL_TOPIC, schema.TRAJECTORY_TOPIC]
_VEC = pa.struct([(k, pa.float64()) for k in "xyz"])
_QUAT = pa.struct([(k, pa.float64()) for k in "xyzw"])
# Arrow form of schema.FRAME_TRANSFORMS_JSON_SCHEMA, for decoding trajectory messages.
_TF_ARROW = pa.schema(
    [
        (
            "transforms",
            pa.list_(
                pa.struct(
                    [
                        ("timestamp", pa.struct([("sec", pa.int64()), ("nsec", pa.int64())])),
                        ("parent_frame_id", pa.string()),
                        ("child_frame_id", pa.string()),
                        ("translation", _VEC),
                        ("rotation", _QUAT),
                    ]
                )
            ),
        )
    ]
)


@dataclass(frozen=True)
class Source:
    """One MCAP file to tabulate and the text its rows carry in the `recording` column."""

    path: Path
    label: str
    # The run the file belongs to, for the `run` column: a simulate run's fingerprint, a
    # sheet's SHA-256 (first 16 hex digits) for a real recording (set by `tabulate`).
    run: str | None = None
    # The physics fields the file's run draws per trial (a physics family; set by `tabulate`
    # from the run's params): the table's physics columns are those of every source's.
    physics: tuple[str, ...] = ()


class Sink(Protocol):
    """Receives the tables batch by batch (see ParquetSink)."""

    def start(self, spec: TaskSpec, metadata: dict[str, str] | None = None, physics: tuple[str, ...] = ()) -> None: ...
    def write_trials(self, table: pa.Table) -> None: ...
    def write_trajectories(self, table: pa.Table) -> None: ...


class ParquetSink:
    """Writes trials and trajectories to two Parquet files, one row group a batch."""

    def __init__(self, trials_path: str | Path, trajectories_path: str | Path):
        self._paths = (Path(trials_path), Path(trajectories_path))
        self._writers: tuple[pq.ParquetWriter, pq.ParquetWriter] | None = None

    def start(self, spec: TaskSpec, metadata: dict[str, str] | None = None, physics: tuple[str, ...] = ()) -> None:
        """Open both files; `metadata` is added to the trials table's schema metadata;
        `physics`: the fields of the table's physics columns (schema.physics_columns)."""
        trials = schema.trials_schema(spec, physics)
        if metadata:
            trials = trials.with_metadata({**trials.metadata, **{k.encode(): v.encode() for k, v in metadata.items()}})
        self._writers = (
            pq.ParquetWriter(self._paths[0], trials, compression="zstd"),
            pq.ParquetWriter(self._paths[1], schema.TRAJECTORIES_SCHEMA, compression="zstd"),
        )

    def write_trials(self, table: pa.Table) -> None:
        self._writers[0].write_table(table)

    def write_trajectories(self, table: pa.Table) -> None:
        self._writers[1].write_table(table)

    def close(self) -> None:
        if self._writers:
            for w in self._writers:
                w.close()


@dataclass
class FileReport:
    """What tabulating one file gave, and (with salvage) what was lost."""

    file: str
    trials: int = 0
    trajectory_rows: int = 0
    damage: list[str] = field(default_factory=list)
    lost_seconds: list[tuple[float, float | None]] = field(default_factory=list)
    intact_chunks: int | None = None
    # Trials whose message survived but whose trajectory touches a lost interval.
    dropped_incomplete: list[str] = field(default_factory=list)
    # Trial indexes in the file (MCAP sequence) never seen, as [first, last] ranges; a cut
    # file may also have lost trials after the last one seen.
    missing_trial_indexes: list[list[int]] = field(default_factory=list)
    truncated_tail: bool = False
    # Trials the file should hold, from its chunk metadata (simulate writes it), if readable.
    trials_expected: int | None = None


@dataclass
class TabulateResult:
    task: str
    trials: int
    trajectory_rows: int
    files: list[FileReport]

    def salvage_report(self) -> dict[str, Any]:
        """The JSON-ready salvage report: every damaged file and what was lost."""
        damaged = [f for f in self.files if f.damage]
        return {
            "task": self.task,
            "files": len(self.files),
            "damaged_files": len(damaged),
            "trials_written": self.trials,
            "trajectory_rows_written": self.trajectory_rows,
            "damaged": [
                {
                    "file": f.file,
                    "damage": f.damage,
                    "intact_chunks": f.intact_chunks,
                    "lost_log_time_s": f.lost_seconds,
                    "trials_expected": f.trials_expected,
                    "trials_kept": f.trials,
                    "trials_dropped_incomplete": f.dropped_incomplete,
                    "missing_trial_indexes": f.missing_trial_indexes,
                    "trials_after_the_cut_unknown": f.truncated_tail,
                }
                for f in damaged
            ],
        }


# --- inputs -----------------------------------------------------------------------------


def find_recordings(paths: list[str | Path], cwd: str | Path | None = None) -> list[Source]:
    """Expand files and folders (their `*.mcap`, sorted) into Sources, in the order given.

    The label is the path relative to `cwd` when the file lies under it, else as given.
    """
    cwd = Path(cwd or os.getcwd()).resolve()
    out: list[Source] = []
    seen: set[Path] = set()
    for given in paths:
        p = Path(given)
        if p.is_dir():
            files = sorted(p.glob("*.mcap"))
            if not files:
                raise RecordingError(f"{p}: folder holds no .mcap files")
        elif p.is_file():
            files = [p]
        else:
            raise RecordingError(f"{p}: no such file or folder")
        for f in files:
            r = f.resolve()
            if r in seen:
                continue
            seen.add(r)
            try:
                label = r.relative_to(cwd).as_posix()
            except ValueError:
                label = f.as_posix()
            out.append(Source(path=f, label=label))
    if not out:
        raise RecordingError("no recordings given")
    return out


# --- decoding ---------------------------------------------------------------------------


def _trial_arrow_schema(spec: TaskSpec, physics: tuple[str, ...] = ()) -> pa.Schema:
    """Arrow schema to decode trial messages (categories as plain strings; no recording and
    no run: they come from the file; `physics`: the physics columns' fields)."""
    fields = []
    for f in schema.trials_schema(spec, physics):
        if f.name in (schema.RECORDING_COLUMN[0], schema.RUN_COLUMN):
            continue
        fields.append(pa.field(f.name, pa.string() if pa.types.is_dictionary(f.type) else f.type))
    fields += [pa.field("t_start_ns", pa.int64()), pa.field("t_end_ns", pa.int64())]
    return pa.schema(fields)


def _read_json(datas: list[bytes], arrow_schema: pa.Schema, threads: bool = True) -> pa.Table:
    """One table of the JSON messages `datas`; `threads` False keeps Arrow's reader on this
    thread (worker processes: the cores are already busy), with the same result."""
    read = pj.ReadOptions(use_threads=threads)
    opts = pj.ParseOptions(explicit_schema=arrow_schema, unexpected_field_behavior="ignore")
    table = pj.read_json(io.BytesIO(b"\n".join(datas)), read_options=read, parse_options=opts)
    if table.num_rows != len(datas):  # a message with raw newlines: parse it the slow way
        opts = pj.ParseOptions(
            explicit_schema=arrow_schema, unexpected_field_behavior="ignore", newlines_in_values=True
        )
        table = pa.concat_tables([pj.read_json(io.BytesIO(d), read_options=read, parse_options=opts) for d in datas])
    return table


def decode_trials(
    spec: TaskSpec, msgs: TopicMessages, where: str, threads: bool = True, arrow_schema: pa.Schema | None = None
) -> pa.Table:
    """Decode and check trial messages: task, source, required fields, categories
    (`arrow_schema`: `_trial_arrow_schema(spec)`, when the caller has it already)."""
    try:
        t = _read_json(msgs.data, arrow_schema or _trial_arrow_schema(spec), threads)
    except pa.ArrowInvalid as e:
        raise RecordingError(f"{where}: a trial message does not match the {spec.name} trial schema: {e}") from None
    ids = t.column("trial_id")

    def bad(mask: pa.ChunkedArray, what: str):
        if pc.any(mask).as_py():
            i = pc.index(mask, True).as_py()
            raise RecordingError(f"{where}: trial {ids[i].as_py()!r} (trial index {msgs.sequence[i]}): {what}")

    bad(pc.is_null(ids), "trial_id is missing")
    task = t.column("task")
    bad(pc.invert(pc.fill_null(pc.equal(task, spec.name), False)),
        f"task is not {spec.name!r}: every recording of one tabulate run must be the same task")
    bad(pc.invert(pc.fill_null(pc.is_in(t.column("source"), value_set=pa.array(["sim", "real"])), False)),
        "source must be 'sim' or 'real'")
    bad(pc.is_null(t.column(spec.outcome.name)), f"outcome {spec.outcome.name!r} is missing")
    for name in ("t_start_ns", "t_end_ns", "has_trajectory"):
        bad(pc.is_null(t.column(name)), f"{name} is missing (not written by TrialWriter?)")
    for v in spec.variables:
        if not v.is_continuous:
            col = t.column(v.name)
            ok = pc.or_kleene(pc.is_null(col), pc.is_in(col, value_set=pa.array(list(v.categories))))
            bad(pc.invert(ok), f"{v.name} is not one of {list(v.categories)}")
    return t


def trials_table(
    spec: TaskSpec, decoded: pa.Table, label: str, target: pa.Schema | None = None, run: str | None = None
) -> pa.Table:
    """Decoded trial messages -> rows of trials.parquet (`target`: schema.trials_schema(spec));
    `label` fills the recording column, `run` the run column."""
    target = target or schema.trials_schema(spec)
    cols = []
    for f in target:
        if f.name == schema.RECORDING_COLUMN[0]:
            cols.append(pa.array([label] * decoded.num_rows, pa.string()))
        elif f.name == schema.RUN_COLUMN:
            cols.append(pa.array([run] * decoded.num_rows, pa.string()))
        elif pa.types.is_dictionary(f.type):
            cols.append(decoded.column(f.name).combine_chunks().dictionary_encode())
        else:
            cols.append(decoded.column(f.name))
    return pa.Table.from_arrays(cols, schema=target)


def trajectory_table(
    msgs: TopicMessages, trial_ids: list, t0_ns: list, where: str, strict: bool, threads: bool = True
) -> pa.Table:
    """Trajectory messages -> rows of trajectories.parquet.

    trial_ids/t0_ns are indexed by the trial's MCAP sequence (None / -1 when unknown or
    dropped); rows of unknown trials raise when `strict`, else are dropped.
    """
    try:
        t = _read_json(msgs.data, _TF_ARROW, threads)
    except pa.ArrowInvalid as e:
        raise RecordingError(f"{where}: a trajectory message is not a FrameTransforms message: {e}") from None
    lists = t.column("transforms").combine_chunks()
    parents = pc.list_parent_indices(lists).to_numpy()
    flat = pc.list_flatten(lists)
    seq = np.asarray(msgs.sequence, dtype=np.int64)
    lo, hi = int(seq.min()), int(seq.max())
    known_t0 = np.full(hi - lo + 1, -1, dtype=np.int64)
    upto = min(hi + 1, len(t0_ns))
    if upto > lo:
        known_t0[: upto - lo] = np.asarray(t0_ns[lo:upto], dtype=np.int64)
    msg_t0 = known_t0[seq - lo]
    if strict and (msg_t0 < 0).any():
        i = int(np.argmax(msg_t0 < 0))
        raise RecordingError(f"{where}: trajectory message of trial index {int(seq[i])} has no trial message before it")
    row_seq = seq[parents]
    row_t0 = msg_t0[parents]
    keep = row_t0 >= 0
    ids = pa.array((trial_ids + [None] * (hi + 1 - len(trial_ids)))[lo : hi + 1], pa.string())
    # Each pose's time is its transform's timestamp: one message per trial holds every sample
    # (this version); earlier files hold one message per sample, stamped with its log time.
    stamp = flat.field("timestamp")
    sec, nsec = stamp.field("sec"), stamp.field("nsec")
    missing = pc.or_(pc.or_(pc.is_null(stamp), pc.is_null(sec)), pc.is_null(nsec))
    if pc.any(missing).as_py():
        i = int(np.argmax(missing.to_numpy(zero_copy_only=False)))
        raise RecordingError(f"{where}: a transform of trial index {int(seq[parents[i]])} has no timestamp (sec, nsec)")
    lt = sec.to_numpy() * 1_000_000_000 + nsec.to_numpy()
    trans, rot = flat.field("translation"), flat.field("rotation")
    table = pa.Table.from_arrays(
        [
            ids.take(pa.array(row_seq - lo)),
            pa.array((lt - row_t0) / 1e9),  # seconds since the trial's start (release)
            flat.field("child_frame_id").dictionary_encode(),
            trans.field("x"), trans.field("y"), trans.field("z"),
            rot.field("x"), rot.field("y"), rot.field("z"), rot.field("w"),
        ],
        schema=schema.TRAJECTORIES_SCHEMA,
    )
    return table if keep.all() else table.filter(pa.array(keep))


# --- the stage --------------------------------------------------------------------------


class _Buffer:
    """Concatenates small tables and flushes them `rows` at a time."""

    def __init__(self, write, rows: int):
        self._write, self._rows = write, rows
        self._tables: list[pa.Table] = []
        self._n = 0

    def add(self, table: pa.Table) -> None:
        if table.num_rows:
            self._tables.append(table)
            self._n += table.num_rows
            if self._n >= self._rows:
                self.flush()

    def flush(self) -> None:
        if self._tables:
            self._write(pa.concat_tables(self._tables).unify_dictionaries())
            self._tables, self._n = [], 0


def _ranges(missing: np.ndarray) -> list[list[int]]:
    if not len(missing):
        return []
    breaks = np.flatnonzero(np.diff(missing) != 1)
    starts = np.r_[missing[0], missing[breaks + 1]]
    ends = np.r_[missing[breaks], missing[-1]]
    return [[int(a), int(b)] for a, b in zip(starts, ends)]


def _first_task(sources: list[Source], salvage: bool) -> str:
    for src in sources:
        scan = scan_recording(src.path) if salvage else None
        for chunk in iter_chunks(src.path, [schema.TRIAL_TOPIC], salvage=scan):
            tm = chunk.topics.get(schema.TRIAL_TOPIC)
            if tm:
                try:
                    return str(json.loads(tm.data[0])["task"])
                except (ValueError, KeyError, TypeError):
                    raise RecordingError(f"{src.label}, chunk {chunk.index}: first trial message has no task") from None
    raise RecordingError("no trial messages in any of the recordings: nothing to tabulate")


@dataclass
class FileTables:
    """What one file gave: its report and its rows, one table per MCAP chunk that had rows (the
    parent writes them in this order, so row groups fall where one process puts them)."""

    report: FileReport
    trials: list[pa.Table]
    trajectories: list[pa.Table]


def tabulate_file(spec: TaskSpec, src: Source, salvage: bool = False, threads: bool = True,
                  physics: tuple[str, ...] = ()) -> FileTables:
    """Decode and check one file's trial and trajectory messages (see `tabulate`); `threads`
    lets Arrow's JSON reader use a thread pool; `physics`: the fields of the table's physics
    columns (a trial of a run without them has nulls there)."""
    rep = FileReport(file=src.label)
    out = FileTables(rep, [], [])
    scan = scan_recording(src.path) if salvage else None
    lost: list[tuple[int, int]] = []
    if scan is not None and scan.damaged:
        rep.damage = [d.describe() for d in scan.damage]
        rep.intact_chunks = len(scan.good)
        lost = scan.lost_intervals
        rep.lost_seconds = [(lo / 1e9, None if hi >= 2**63 else hi / 1e9) for lo, hi in lost]
        rep.truncated_tail = any(hi >= 2**63 for _, hi in lost)
        expected = scan.metadata.get(schema.CHUNK_METADATA, {}).get("trials")
        rep.trials_expected = int(expected) if expected and expected.isdigit() else None
    arrow_schema, target = _trial_arrow_schema(spec, physics), schema.trials_schema(spec, physics)
    trial_ids: list[str | None] = []
    t0_ns: list[int] = []
    dropped_seqs: set[int] = set()
    for chunk in iter_chunks(src.path, _TOPICS, salvage=scan):
        where = f"{src.label}, chunk {chunk.index} (byte offset {chunk.offset})"
        tm = chunk.topics.get(schema.TRIAL_TOPIC)
        if tm:
            decoded = decode_trials(spec, tm, where, threads, arrow_schema)
            ids = decoded.column("trial_id").to_pylist()
            starts = decoded.column("t_start_ns").to_numpy(zero_copy_only=False)
            ends = decoded.column("t_end_ns").to_numpy(zero_copy_only=False)
            if lost:
                drop = np.array([interval_lost(int(a), int(b), lost) for a, b in zip(starts, ends)])
                drop &= decoded.column("has_trajectory").to_numpy(zero_copy_only=False).astype(bool)
                for i in np.flatnonzero(drop):
                    rep.dropped_incomplete.append(ids[i])
            else:
                drop = np.zeros(len(ids), dtype=bool)
            for seq, tid, start, dropped in zip(tm.sequence, ids, starts.tolist(), drop.tolist()):
                if seq >= len(trial_ids):
                    grow = seq + 1 - len(trial_ids)
                    trial_ids.extend([None] * grow)
                    t0_ns.extend([-1] * grow)
                if dropped:
                    dropped_seqs.add(seq)
                else:
                    trial_ids[seq], t0_ns[seq] = tid, start
            if drop.any():
                decoded = decoded.filter(pa.array(~drop))
            rows = trials_table(spec, decoded, src.label, target, src.run)
            if rows.num_rows:
                out.trials.append(rows)
            rep.trials += rows.num_rows
        tf = chunk.topics.get(schema.TRAJECTORY_TOPIC)
        if tf:
            rows = trajectory_table(tf, trial_ids, t0_ns, where, strict=scan is None, threads=threads)
            if rows.num_rows:
                out.trajectories.append(rows)
            rep.trajectory_rows += rows.num_rows
    if not trial_ids and not (scan is not None and scan.damaged):
        raise RecordingError(
            f"{src.label}: holds no trial messages (topic {schema.TRIAL_TOPIC}); a robot's ROS 2 bag "
            "goes through `whyfail ingest` first"
        )
    if scan is not None and scan.damaged:
        # Trial indexes never seen (the dropped-incomplete ones are listed by id instead).
        missing = [i for i, tid in enumerate(trial_ids) if tid is None and i not in dropped_seqs]
        rep.missing_trial_indexes = _ranges(np.array(missing, dtype=np.int64))
    return out


def _file_job(task: str, src: Source, salvage: bool, threads: bool, physics: tuple[str, ...] = ()) -> FileTables:
    """`tabulate_file` by task name, its tables packed to go back to this process (a job for
    a worker process)."""
    done = tabulate_file(load_task(task), src, salvage, threads, physics)
    done.trials = [_pack(t) for t in done.trials]
    done.trajectories = [_pack(t) for t in done.trajectories]
    return done


def _pack(table: pa.Table) -> bytes | pa.Table:
    """A table as Arrow IPC stream bytes (a few times cheaper to send than a pickled table);
    a table whose columns are cut into several chunks goes as it is, so that it arrives with
    the same chunks (they place the Parquet pages)."""
    if any(c.num_chunks != 1 for c in table.columns):
        return table
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, table.schema) as w:
        w.write_table(table)
    return sink.getvalue().to_pybytes()


def _unpack(packed: bytes | pa.Table) -> pa.Table:
    return packed if isinstance(packed, pa.Table) else pa.ipc.open_stream(packed).read_all()


def survey_sources(
    sources: list[Source], salvage: bool = False, partial: bool = False, mix: list[str] | None = None
) -> tuple[list[Source], runs.Survey | None]:
    """The sources with their `run` set, and the simulate runs among them, checked
    (`runs.check_runs`: complete unless `partial`, not being written, one run unless `mix`
    declares them). A file whose metadata cannot be read is left to the decoding, which
    names its damage (with `salvage`, the metadata of its intact part is used); then the runs
    are not checked (None)."""
    metadata: dict[Path, dict[str, dict[str, str]]] = {}
    unreadable = False
    for src in sources:
        try:
            metadata[src.path] = read_metadata(src.path)
        except RecordingError:
            if not salvage:
                unreadable = True
                continue
            metadata[src.path] = scan_recording(src.path).metadata
    if unreadable:
        return sources, None
    found = runs.survey([(s.path, s.label) for s in sources], metadata)
    folders = sorted({s.path.parent for s in sources if (s.path.parent / runs.LOCK_FILE).exists()})
    runs.check_runs(found, folders, mix, partial)
    labelled = []
    for src in sources:
        meta = metadata[src.path].get(schema.RUN_METADATA, {})
        sha = meta.get("sheet_sha256")
        run = meta.get("fingerprint") or (sha[:16] if sha else None)
        labelled.append(dataclasses.replace(src, run=run, physics=_physics_fields(meta, src.label)))
    return labelled, found


def _physics_fields(meta: dict[str, str], where: str) -> tuple[str, ...]:
    """The fields a simulate run's trials record their physics draw of: every field its
    family's variants spread (the run's params, `family`); none for a plain profile."""
    raw = meta.get("params")
    if not raw:
        return ()
    try:
        family = json.loads(raw).get("family") or {}
        return tuple(sorted({f for v in family.get("variants", {}).values() for f in v.get("spread", {})}))
    except (ValueError, AttributeError, TypeError):
        raise RecordingError(f"{where}: the run's params metadata is not the JSON simulate writes") from None


def tabulate(
    sources: list[Source], sink: Sink, batch_rows: int = 65536, salvage: bool = False, task: str | None = None,
    progress: Callable[[int], None] | None = None, workers: int = 1, partial: bool = False,
    mix: list[str] | dict[str, list[str]] | None = None,
) -> TabulateResult:
    """Stream every trial and trajectory sample of `sources` into `sink`.

    The simulate runs among the sources are checked first (`survey_sources`): a run that is
    incomplete (unless `partial`: the table's metadata then names what is missing), still
    being written, or mixed with another that `mix` does not declare (names PROFILE/sSEED, or
    task -> names) is a TableError and nothing is written.

    Raises RecordingError on damage (unless `salvage`), on a trial of another task and on a
    trial_id that appears twice (naming both files). With `salvage`, intact chunks are kept and
    trials that touch a lost interval are dropped; the result records what was lost.
    `progress(1)` is called as each source is done. With `workers` > 1 the files are decoded
    on that many processes and written here in the sources' order: the same bytes and the
    same first error as with one.
    """
    from pipeline.progress import imap_in_order

    spec = load_task(task or _first_task(sources, salvage))
    declared = mix.get(spec.name) if isinstance(mix, dict) else mix
    sources, found = survey_sources(sources, salvage, partial, declared)
    incomplete = found.partial() if found is not None else {}
    # the physics columns: those of every family run among the sources (none: no columns)
    physics = tuple(sorted({f for src in sources for f in src.physics}))
    if physics:
        sink.start(spec, {schema.PARTIAL_METADATA: json.dumps(incomplete, sort_keys=True)} if incomplete else None,
                   physics)
    else:
        sink.start(spec, {schema.PARTIAL_METADATA: json.dumps(incomplete, sort_keys=True)} if incomplete else None)
    if incomplete:
        log.warning("partial table: %s", "; ".join(
            f"run {name}: {len(r['missing_chunks'])} of {r['chunks_planned']} chunks missing"
            for name, r in incomplete.items()))
    trials_buf = _Buffer(sink.write_trials, batch_rows)
    traj_buf = _Buffer(sink.write_trajectories, batch_rows)
    hashes: list[np.ndarray] = []
    owners: list[np.ndarray] = []
    reports: list[FileReport] = []
    total_trials = total_rows = 0
    workers = min(workers, len(sources))
    if workers > 1:
        files = imap_in_order(_file_job, [(spec.name, src, salvage, False, physics) for src in sources], workers)
    else:
        files = (tabulate_file(spec, src, salvage, physics=physics) for src in sources)
    try:  # on an error here, the workers stop now (not when the traceback is freed)
        for file_no, done in enumerate(files):
            for rows in map(_unpack, done.trials):
                trials_buf.add(rows)
                ids = rows.column("trial_id").to_pylist()
                hashes.append(_hashes(ids))
                owners.append(np.full(len(ids), file_no, dtype=np.int32))
            for rows in map(_unpack, done.trajectories):
                traj_buf.add(rows)
            if done.report.damage:  # logged here: a worker process has no log handler
                log.warning("%s: damaged, salvaged %d intact chunk(s): %s", done.report.file, done.report.intact_chunks,
                            "; ".join(done.report.damage))
            total_trials += done.report.trials
            total_rows += done.report.trajectory_rows
            reports.append(done.report)
            if progress:
                progress(1)
    finally:
        files.close()
    trials_buf.flush()
    traj_buf.flush()
    _check_duplicates(sources, hashes, owners, salvage)
    return TabulateResult(task=spec.name, trials=total_trials, trajectory_rows=total_rows, files=reports)


def _hashes(ids: list[str]) -> np.ndarray:
    """64-bit hashes of trial ids (Python's string hash: stable within one process)."""
    return np.fromiter(map(hash, ids), dtype=np.int64, count=len(ids))


def _check_duplicates(sources: list[Source], hashes: list[np.ndarray], owners: list[np.ndarray], salvage: bool) -> None:
    """TableError naming the trial_id and both files when a trial_id appears twice."""
    if not hashes:
        return
    h = np.concatenate(hashes)
    o = np.concatenate(owners)
    order = np.argsort(h, kind="stable")
    hs = h[order]
    dup = np.flatnonzero(hs[1:] == hs[:-1])
    if not len(dup):
        return
    first, second = order[dup[0]], order[dup[0] + 1]
    fa, fb = sources[o[first]], sources[o[second]]
    target = hs[dup[0]]
    name = "?"
    for chunk in iter_chunks(fb.path, [schema.TRIAL_TOPIC], salvage=scan_recording(fb.path) if salvage else None):
        tm = chunk.topics.get(schema.TRIAL_TOPIC)
        if tm:
            ids = [json.loads(d).get("trial_id") for d in tm.data]
            match = [x for hv, x in zip(_hashes(ids), ids) if hv == target]
            if match:
                name = match[0]
                break
    n = len(dup)
    where = f"in {fa.label} and in {fb.label}" if fa.label != fb.label else f"twice in {fa.label}"
    raise TableError(f"duplicate trial_id {name!r} {where} ({n} duplicate(s) in all); nothing was written")
