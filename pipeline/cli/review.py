"""`whyfail review models/<task>`: review failures in the rerun viewer (save, serve or stream)."""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
from pathlib import Path
from typing import Literal

from pydantic import Field, NonNegativeInt, PositiveFloat, PositiveInt

from pipeline.atomic import atomic_path
from pipeline.errors import ParamsError, TableError
from pipeline.params import StrictModel
from pipeline.schema import TRAJECTORIES_FILE, TRIALS_FILE

HELP = "review failures in the rerun viewer: trajectories, explanations, search trees (.rrd, web viewer)"
log = logging.getLogger("whyfail.review")


class Params(StrictModel):
    """The `review` section of params.yaml."""

    # Failures reviewed when neither --trial nor --failures is given (explanations' order).
    failures: NonNegativeInt = 20
    # Sources of the failures reviewed: sim and/or real.
    sources: list[Literal["sim", "real"]] = ["sim", "real"]
    # Trajectory rate shown in the viewer (Hz); null keeps every recorded pose.
    rate_hz: PositiveFloat | None = None
    # Ports of --serve: the web viewer (HTTP) and the gRPC server it reads from.
    web_port: int = Field(9090, ge=1, le=65535)
    grpc_port: int = Field(9876, ge=1, le=65535)
    # Most search-tree nodes drawn per trial (the first in breadth-first order, plus every
    # solution's path); null draws them all.
    max_tree_nodes: PositiveInt | None = 300
    # Seconds --serve waits for the viewer to listen.
    serve_timeout_s: PositiveFloat = 20.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("model", metavar="MODEL_DIR", help="the learned model, e.g. models/<task>")
    parser.add_argument("--data", metavar="DIR", help="folder of trials.parquet and trajectories.parquet (default: data/TASK)")
    parser.add_argument("--explanations", metavar="FILE", help="explanation records (default: explanations/TASK.jsonl)")
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--trial", action="append", metavar="ID", help="review this trial (repeatable)")
    which.add_argument("--failures", type=int, metavar="N", help="review the first N failures (default: params failures)")
    parser.add_argument("--save", metavar="FILE.rrd", help="write the review to this .rrd file (default: review/TASK.rrd)")
    out = parser.add_mutually_exclusive_group()
    out.add_argument("--serve", action="store_true", help="serve the web viewer (on --bind) until interrupted")
    out.add_argument("--connect", metavar="URL", help="stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    parser.add_argument("--bind", default="127.0.0.1", metavar="ADDR", help="address --serve listens on (default 127.0.0.1)")
    parser.add_argument("--web-port", type=int, metavar="PORT", help="web viewer port of --serve (default: params web_port)")
    parser.add_argument("--grpc-port", type=int, metavar="PORT", help="gRPC port of --serve (default: params grpc_port)")


def _read_trials(data: Path, ids: list[str]):
    path = data / TRIALS_FILE
    if not path.exists():
        raise TableError(f"{path}: trials table not found (run `whyfail tabulate` first, or pass --data)")
    import pyarrow.parquet as pq

    try:
        return pq.read_table(path, filters=[("trial_id", "in", ids)] if ids else None).to_pandas()
    except Exception as e:  # pyarrow raises several types for damaged or foreign files
        raise TableError(f"{path}: cannot read the trials table: {e}") from None


def _read_trajectories(data: Path, ids: list[str]):
    path = data / TRAJECTORIES_FILE
    if not path.exists():
        log.warning("%s not found: showing every trial's setup", path)
        return None
    import pyarrow.parquet as pq

    try:
        return pq.read_table(path, filters=[("trial_id", "in", ids)]).to_pandas()
    except Exception as e:
        raise TableError(f"{path}: cannot read the trajectories table: {e}") from None


def run(args: argparse.Namespace, params: Params) -> int:
    from pipeline import review as rv
    from pipeline.causal.model import CausalModel
    from pipeline.explain.records import read_explanations_jsonl

    if args.failures is not None and args.failures < 0:
        raise ParamsError(f"--failures must be 0 or more, got {args.failures}")
    for name in ("web_port", "grpc_port"):
        port = getattr(args, name)
        if port is not None and not 1 <= port <= 65535:
            raise ParamsError(f"--{name.replace('_', '-')} must be a port in 1..65535, got {port}")
    model = CausalModel.load(args.model)
    spec = model.spec
    data = Path(args.data or f"data/{spec.name}")
    expl_path = Path(args.explanations or f"explanations/{spec.name}.jsonl")
    explanations = read_explanations_jsonl(expl_path, spec.name)
    failures = params.failures if args.failures is None else args.failures
    ids = rv.select_trials(explanations, args.trial, failures, params.sources)
    if not ids:
        log.warning("no failures to review in %s", expl_path)
    trials = _read_trials(data, ids)
    frame = _read_trajectories(data, ids) if ids else None
    trajectories = rv.trajectories_from_frame(frame, spec.bodies) if frame is not None else {}
    review = rv.build_review(
        spec, ids, trials, trajectories, explanations,
        intervals=dict(model.intervals), cpt=rv.outcome_cpt(model), rate_hz=params.rate_hz,
        max_tree_nodes=params.max_tree_nodes,
    )
    with_traj = sum(t.trajectory is not None for t in review.trials)
    log.info("%d trial(s) under review, %d with a trajectory", len(review.trials), with_traj)

    if args.connect:
        rv.connect_review(args.connect, review)
        print(f"streamed {len(review.trials)} trial(s) to {args.connect}")
        if not args.save:
            return 0
    if args.serve:
        return _serve(rv, review, args, params)
    save = Path(args.save or f"review/{spec.name}.rrd")
    _save(rv, review, save)
    print(f"wrote {save} ({len(review.trials)} trial(s)); open it with: rerun {save}")
    return 0


def _save(rv, review, path: Path) -> None:
    with atomic_path(path, ".rrd") as tmp:
        rv.save_review(tmp, review)


def _serve(rv, review, args: argparse.Namespace, params: Params) -> int:
    web = args.web_port or params.web_port
    grpc = args.grpc_port or params.grpc_port
    with tempfile.TemporaryDirectory(prefix="whyfail-review-") as tmpdir:
        if args.save:
            rrd = Path(args.save)
            _save(rv, review, rrd)
        else:
            rrd = Path(tmpdir) / f"{review.spec.name}.rrd"
            rv.save_review(rrd, review)
        server = rv.serve_web(rrd, args.bind, web, grpc, Path(tmpdir) / "server")
        try:
            rv.wait_listening(server, args.bind, [grpc, web], params.serve_timeout_s)
            print(f"serving {len(review.trials)} trial(s) at {server.url}", flush=True)
            print("press Ctrl-C to stop", file=sys.stderr, flush=True)
            return server.proc.wait()
        except KeyboardInterrupt:
            return 0
        finally:
            rv.stop_server(server)
