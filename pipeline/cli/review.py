"""`whyfail review models/<task>`: review failures in the rerun viewer (save, serve or stream).

Imports only what a review needs (rerun, pyarrow, pybullet for the replay; not pgmpy, SciPy
or pandas) and reads only the reviewed records: the explanations' Parquet file with a
`trial_id` filter (or the .jsonl), the trials and trajectories with the same filter, and
the model's files directly (model.json, intervals.json, support.json and the outcome's table
of network.bifxml).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import tempfile
from pathlib import Path
from typing import Any, Literal

from pipeline.atomic import atomic_path
from pipeline.cli import lazy_models
from pipeline.errors import ModelError, ParamsError, TableError
from pipeline.schema import MODEL_FORMAT_VERSION, NETWORK_FILE, TRAJECTORIES_FILE, TRIALS_FILE, read_model_json

HELP = "review failures in the rerun viewer: trajectories, explanations, search trees (.rrd, web viewer)"
log = logging.getLogger("whyfail.review")


def _models() -> dict[str, type]:
    """The params models of `whyfail review`, built on first use: `whyfail review --help`
    imports no pydantic (the module `__getattr__` below)."""
    from pydantic import Field, NonNegativeInt, PositiveFloat, PositiveInt
    from pipeline.params import StrictModel

    class Params(StrictModel):
        """The `review` section of params.yaml."""

        # Failures reviewed when neither --trial nor --failures is given (explanations' order).
        failures: NonNegativeInt = 20
        # Sources of the failures reviewed: sim and/or real.
        sources: list[Literal["sim", "real"]] = ["sim", "real"]
        # Trajectory rate shown in the viewer (Hz); null keeps every recorded pose.
        rate_hz: PositiveFloat | None = None
        # Reviewed simulated trials are re-simulated to rest at this rate (Hz), with the fix as a
        # ghost trajectory; null shows the recorded trajectory (cut where the outcome was decided).
        replay_hz: PositiveFloat | None = 240.0
        # Port of --serve: the web viewer and the recording (HTTP).
        web_port: int = Field(9090, ge=1, le=65535)
        # Most search-tree nodes drawn per trial (the first in breadth-first order, plus every
        # solution's path); null draws them all.
        max_tree_nodes: PositiveInt | None = 60
        # Seconds --serve waits for the viewer to listen.
        serve_timeout_s: PositiveFloat = 20.0

    return {"Params": Params}


__getattr__ = lazy_models(__name__, _models, "Params")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("model", metavar="MODEL_DIR", help="the learned model, e.g. models/<task>")
    parser.add_argument("--data", metavar="DIR", help="folder of trials.parquet and trajectories.parquet (default: data/TASK)")
    parser.add_argument(
        "--explanations", metavar="FILE",
        help="explanation records, .parquet or .jsonl (default: explanations/TASK.parquet, else .jsonl)",
    )
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--trial", action="append", metavar="ID", help="review this trial (repeatable)")
    which.add_argument("--failures", type=int, metavar="N", help="review the first N failures (default: params failures)")
    parser.add_argument("--save", metavar="FILE.rrd", help="write the review to this .rrd file (default: review/TASK.rrd)")
    out = parser.add_mutually_exclusive_group()
    out.add_argument("--serve", action="store_true", help="serve the web viewer (on --bind) until interrupted")
    out.add_argument("--connect", metavar="URL", help="stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    parser.add_argument("--bind", default="127.0.0.1", metavar="ADDR", help="address --serve listens on (default 127.0.0.1)")
    parser.add_argument("--web-port", type=int, metavar="PORT", help="web viewer port of --serve (default: params web_port)")


# --- reading ------------------------------------------------------------------------------
def _read_parquet(path: Path, what: str, ids: list[str] | None, columns: list[str] | None = None):
    """The rows of `ids` (all when None) of a Parquet file, read row group by row group: only
    the groups holding a wanted trial_id are decoded (pyarrow.dataset, which pulls in pandas,
    is not imported)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        pf = pq.ParquetFile(path)
        if ids is None:
            return pf.read(columns=columns)
        wanted = set(ids)
        parts = []
        for rg in range(pf.num_row_groups):
            keys = pf.read_row_group(rg, columns=["trial_id"]).column(0).to_pylist()
            runs: list[list[int]] = []  # [start, stop) of consecutive wanted rows
            for i, k in enumerate(keys):
                if k in wanted:
                    if runs and runs[-1][1] == i:
                        runs[-1][1] = i + 1
                    else:
                        runs.append([i, i + 1])
            if runs:
                group = pf.read_row_group(rg, columns=columns)
                # Slices, not take/filter: building an index array would import pandas.
                parts += [group.slice(a, b - a) for a, b in runs]
        return pa.concat_tables(parts) if parts else pf.schema_arrow.empty_table()
    except Exception as e:  # pyarrow raises several types for damaged or foreign files
        raise TableError(f"{path}: cannot read the {what}: {e}") from None


def _read_trials(data: Path, ids: list[str]):
    path = data / TRIALS_FILE
    if not path.exists():
        raise TableError(f"{path}: trials table not found (run `whyfail tabulate` first, or pass --data)")
    return _read_parquet(path, "trials table", ids) if ids else []


def _read_trajectories(data: Path, ids: list[str]):
    path = data / TRAJECTORIES_FILE
    if not path.exists():
        log.warning("%s not found: showing every trial's setup", path)
        return None
    return _read_parquet(path, "trajectories table", ids)


def _explanations_path(arg: str | None, task: str) -> Path:
    if arg:
        return Path(arg)
    parquet = Path(f"explanations/{task}.parquet")
    return parquet if parquet.exists() else parquet.with_suffix(".jsonl")


def read_selection(path: Path, task: str) -> list[dict[str, Any]]:
    """What selecting the reviewed failures needs of every record (trial_id, source, the
    tree's node count), from the explanations' Parquet file without reading the trees."""
    import pyarrow.parquet as pq

    if not path.exists():
        raise TableError(f"{path}: explanations file not found (run `whyfail explain` first)")
    try:
        pf = pq.ParquetFile(path)
        meta_task = (pf.schema_arrow.metadata or {}).get(b"task")
        if meta_task is not None and meta_task.decode() != task:
            raise TableError(f"{path}: explanations of task {meta_task.decode()!r}, expected {task!r}")
        try:  # a nested column alone: the node ids, not the trees' intervals
            t = pf.read(columns=["trial_id", "source", "tree.list.element.id"])
        except Exception:
            t = pf.read(columns=["trial_id", "source", "tree"])
    except TableError:
        raise
    except Exception as e:
        raise TableError(f"{path}: cannot read the explanations: {e}") from None
    # Node counts from the lists themselves (pyarrow.compute's list_value_length costs ~0.1 s to import).
    n = [len(k) if k else 0 for k in t.column("tree").to_pylist()]
    return [{"trial_id": i, "source": s, "tree": k} for i, s, k in zip(t.column("trial_id").to_pylist(), t.column("source").to_pylist(), n)]


def read_records(path: Path, task: str, ids: list[str] | None = None, select_only: bool = False) -> list[dict[str, Any]]:
    """Explanation records of `ids` (all when None) from a .parquet or .jsonl file;
    `select_only` reads just what `select_trials` needs."""
    from pipeline.review.content import clean_record

    if path.suffix == ".parquet":
        if select_only:
            return read_selection(path, task)
        if ids is not None and not ids:
            return []
        if not path.exists():
            raise TableError(f"{path}: explanations file not found (run `whyfail explain` first)")
        return [clean_record(r) for r in _read_parquet(path, "explanations", ids).to_pylist()]
    from pipeline.explain.records import read_explanations_jsonl

    records = read_explanations_jsonl(path, task)
    return records if ids is None or select_only else [r for r in records if str(r["trial_id"]) in set(ids)]


def outcome_table_xmlbif(path: Path, outcome: str):
    """(parents, table of shape (states of the outcome, *states of the parents)) of `outcome`'s
    CPT in an XMLBIF file (the XMLBIF order: one distribution of the outcome per parent
    configuration, the last parent fastest)."""
    import xml.etree.ElementTree as ET

    import numpy as np

    try:
        root = ET.parse(path).getroot()
    except FileNotFoundError:
        raise ModelError(f"{path}: network file not found") from None
    except ET.ParseError as e:
        raise ModelError(f"{path}: not a readable XMLBIF network: {e}") from None
    states = {v.findtext("NAME", "").strip(): [o.text.strip() for o in v.findall("OUTCOME")] for v in root.iter("VARIABLE")}
    for d in root.iter("DEFINITION"):
        if d.findtext("FOR", "").strip() != outcome:
            continue
        parents = [g.text.strip() for g in d.findall("GIVEN")]
        try:
            values = np.array([float(x) for x in d.findtext("TABLE", "").split()])
            shape = [len(states[p]) for p in parents] + [len(states[outcome])]
            table = values.reshape(shape)
        except (KeyError, ValueError) as e:
            raise ModelError(f"{path}: the table of {outcome!r} does not fit its variables: {e}") from None
        return parents, np.moveaxis(table, -1, 0), states
    raise ModelError(f"{path}: no CPT for {outcome!r}")


def read_review_model(directory) -> tuple[Any, dict[str, Any], Any]:
    """(task spec, intervals, outcome CPT) of a saved model, read from its files without
    building the network (the same numbers `CausalModel.load` gives)."""
    import numpy as np

    from pipeline.causal.discretize import Intervals
    from pipeline.review.cpt import OutcomeCPT
    from pipeline.tasks import load_task

    d = Path(directory)
    meta = read_model_json(d / "model.json")
    if meta.get("format_version") != MODEL_FORMAT_VERSION:
        raise ModelError(f"{d / 'model.json'}: format_version {meta.get('format_version')!r}, expected {MODEL_FORMAT_VERSION}")
    spec = load_task(meta["task"])
    intervals = {v: Intervals.from_json(raw) for v, raw in read_model_json(d / "intervals.json").items()}
    outcome = spec.outcome.name
    parents, table, states = outcome_table_xmlbif(d / NETWORK_FILE, outcome)
    names = [str(s) for s in meta["states"][outcome]]
    if [str(s) for s in states[outcome]] != names:
        raise ModelError(f"{d}: states of {outcome!r} differ between network and model.json")
    goal = [names.index(str(g)) for g in spec.outcome.goal if str(g) in names]
    p_goal = table[goal].sum(axis=0)
    pstates = tuple(tuple(str(s) for s in meta["states"][p]) for p in parents)
    sup = read_model_json(d / "support.json").get(outcome) or {}
    support = None
    if sup.get("parents") == parents:
        support = np.asarray(sup["support"], dtype=np.int64).reshape(sup["shape"])
    return spec, intervals, OutcomeCPT(outcome, tuple(parents), pstates, p_goal, support)


# --- the command ----------------------------------------------------------------------------
class _NoPandas:
    """An import finder that reports pandas as absent."""

    def find_spec(self, name, path=None, target=None):  # noqa: ARG002 (the finder protocol)
        if name == "pandas" or name.startswith("pandas."):
            raise ModuleNotFoundError("pandas is not needed by the review", name=name)
        return None


def pyarrow_without_pandas() -> None:
    """Keep pyarrow from importing pandas (~0.7 s) in this process: pyarrow looks for pandas
    once, at its first conversion, to tell pandas objects from others, and rerun converts
    everything through pyarrow. A review passes no pandas object, so that first look is made
    here with pandas reported absent; pyarrow keeps the answer, and a later `import pandas`
    still works. Nothing is done if pandas is already imported."""
    if "pandas" in sys.modules:
        return
    import pyarrow as pa

    finder = _NoPandas()
    sys.meta_path.insert(0, finder)
    try:
        pa.array([0])  # an untyped list: the conversion that asks whether it is a pandas object
    finally:
        sys.meta_path.remove(finder)


def run(args: argparse.Namespace, params: Params) -> int:
    pyarrow_without_pandas()
    from pipeline.review.content import _records, build_review, select_trials, trajectories_from_frame
    from pipeline.review.log import connect_review
    from pipeline.review.replay import trial_number, with_replays

    if args.failures is not None and args.failures < 0:
        raise ParamsError(f"--failures must be 0 or more, got {args.failures}")
    if args.web_port is not None and not 1 <= args.web_port <= 65535:
        raise ParamsError(f"--web-port must be a port in 1..65535, got {args.web_port}")
    spec, intervals, cpt = read_review_model(args.model)
    data = Path(args.data or f"data/{spec.name}")
    expl_path = _explanations_path(args.explanations, spec.name)
    failures = params.failures if args.failures is None else args.failures
    if args.trial:
        ids = select_trials([], args.trial)
    else:
        ids = select_trials(read_records(expl_path, spec.name, select_only=True), None, failures, params.sources)
    if not ids:
        log.warning("no failures to review in %s", expl_path)
    explanations = read_records(expl_path, spec.name, ids) if expl_path.exists() or not args.trial else []
    trials = _read_trials(data, ids)
    replayable = set()
    if params.replay_hz and ids:
        replayable = {str(r["trial_id"]) for r in _records(trials) if r.get("source") == "sim" and trial_number(r["trial_id"]) is not None}
    need_traj = [i for i in ids if i not in replayable]
    frame = _read_trajectories(data, need_traj) if need_traj else None
    trajectories = trajectories_from_frame(frame, spec.bodies) if frame is not None else {}
    review = build_review(
        spec, ids, trials, trajectories, explanations,
        intervals=intervals, cpt=cpt, rate_hz=params.rate_hz, max_tree_nodes=params.max_tree_nodes,
    )
    if params.replay_hz:
        from pipeline.progress import progress

        with progress(len(review.trials), f"{spec.name}: replay", "trial") as advance:
            review = with_replays(review, params.replay_hz, progress=advance)
        for t in review.trials:
            if t.replay is not None and t.replay.matches is False:
                log.warning("trial %s: the re-simulation gives outcome %s, not the recorded one", t.trial_id, t.replay.outcome)
    shown = sum(t.trajectory is not None or t.replay is not None for t in review.trials)
    log.info("%d trial(s) under review, %d with a trajectory", len(review.trials), shown)

    if args.connect:
        connect_review(args.connect, review)
        print(f"streamed {len(review.trials)} trial(s) to {args.connect}")
        if not args.save:
            return 0
    if args.serve:
        return _serve(review, args, params)
    save = Path(args.save or f"review/{spec.name}.rrd")
    _save(review, save)
    print(f"wrote {save} ({len(review.trials)} trial(s)); open it with: rerun {save}")
    return 0


def _save(review, path: Path) -> None:
    from pipeline.progress import progress
    from pipeline.review.log import save_review

    with progress(len(review.trials), f"{review.spec.name}: write {path.name}", "trial") as advance:
        with atomic_path(path, ".rrd") as tmp:
            save_review(tmp, review, progress=advance)


class _Stop(BaseException):
    """Raised by the signal handlers of --serve, so that its clean-up runs."""


def _stop_on(signum, frame):  # noqa: ARG001 (signal handler)
    # Once: a second signal during the clean-up must not interrupt it.
    for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(s, signal.SIG_IGN)
    raise _Stop(signum)


def _serve(review, args: argparse.Namespace, params: Params) -> int:
    import threading

    from pipeline.review.log import save_review
    from pipeline.review.viewer import serve_web, stop_server, wait_listening

    web = args.web_port or params.web_port
    # Ctrl-C (SIGINT), SIGTERM and SIGHUP stop the review the same way: the server stopped, the
    # folder removed. The server's threads block these signals (pipeline.review.viewer.STOP_SIGNALS), so the kernel
    # delivers them to this thread, and this thread never blocks in a call that a signal
    # delivered elsewhere would not interrupt: it waits in short steps.
    previous = {s: signal.signal(s, _stop_on) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    server = None
    try:
        with tempfile.TemporaryDirectory(prefix="whyfail-review-") as tmpdir:
            try:
                if args.save:
                    rrd = Path(args.save)
                    _save(review, rrd)
                else:
                    rrd = Path(tmpdir) / f"{review.spec.name}.rrd"
                    save_review(rrd, review)
                server = serve_web(rrd, args.bind, web, Path(tmpdir) / "server")
                wait_listening(server, args.bind, params.serve_timeout_s)
                print(f"serving {len(review.trials)} trial(s) at {server.url}", flush=True)
                print("press Ctrl-C to stop", file=sys.stderr, flush=True)
                idle = threading.Event()
                while server.thread.is_alive():
                    idle.wait(0.25)
                log.error("the review's web server stopped by itself")
                return 1
            except _Stop:
                return 0
            finally:
                if server is not None:
                    stop_server(server)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
