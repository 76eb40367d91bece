"""Learn from counts vs pgmpy, side by side, on an 800k-row, 8-variable sphere-shaped table.

    .venv/bin/python -u benchmarks/learn.py [--rows 800000] [--predict-rows 1000] [--rss]

Prints, for the same data and the same folds:
- structure: Grow-Shrink from the joint count table vs pgmpy's PC (chi_square);
- parameters: MLE from counts vs pgmpy's DiscreteMLE (same DAG);
- 10-fold CV: ours (structure + parameters + pred/logl per fold, from counts) vs pgmpy
  (DiscreteMLE fit on each fold's training rows + predict of the outcome on the held-out
  rows; the structure is not re-learned there). pgmpy's predict grows faster than linearly
  with the rows, so it runs on `--predict-rows` held-out rows and is scaled linearly: the
  printed pgmpy time is a lower bound;
- p_goal latency (the explain workload); the one-pass read+discretize+count time;
- with --rss: peak RSS of `whyfail learn` in a subprocess at 800k and 8M rows.
The table is the planted sphere network of the tests (tests/planted.py), written to Parquet.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from planted import sphere_frame, to_arrow  # noqa: E402

from pipeline.causal import bn as bnlib  # noqa: E402
from pipeline.causal.counts import Marginals  # noqa: E402
from pipeline.causal.cv import cross_validate  # noqa: E402
from pipeline.causal.data import encode_table, parquet_source  # noqa: E402
from pipeline.causal.model import fit_encoded, learn_structure  # noqa: E402
from pipeline.causal.parameters import estimate_cpts  # noqa: E402
from pipeline.causal.params import LearnParams  # noqa: E402
from pipeline.tasks import load_task  # noqa: E402

SPEC = load_task("sphere_dropping")


def best_of(fn, repeat: int = 3):
    times, out = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def write_table(path: Path, rows: int, chunk: int = 800_000) -> None:
    writer = None
    for i, start in enumerate(range(0, rows, chunk)):
        df = sphere_frame(min(chunk, rows - start), seed=100 + i)
        df["trial_id"] = [f"t{start + j:08d}" for j in range(len(df))]
        t = to_arrow(df, SPEC)
        writer = writer or pq.ParquetWriter(path, t.schema)
        writer.write_table(t)
    writer.close()


def discrete_frame(path: Path, model) -> pd.DataFrame:
    """The table's model columns as state names (what pgmpy is given)."""
    df = pq.read_table(path, columns=model.nodes).to_pandas()
    out = {}
    for v in model.nodes:
        if v in model.intervals:
            out[v] = np.array(model.states(v))[model.intervals[v].codes(df[v].to_numpy())[0]]
        elif v == model.outcome:
            out[v] = np.where(df[v].to_numpy(), "True", "False")
        else:
            out[v] = df[v].astype(str).to_numpy()
    return pd.DataFrame(out)


def peak_rss_mb(path: Path, out: Path) -> tuple[float, float]:
    # VmHWM (peak RSS of this process image); ru_maxrss would carry the parent's peak over exec.
    code = (
        "import sys; from pipeline.cli import main; rc = main(['learn', sys.argv[1], '--out', sys.argv[2]]);"
        "print([l.split()[1] for l in open('/proc/self/status') if l.startswith('VmHWM')][0])"
    )
    t = time.perf_counter()
    res = subprocess.run([sys.executable, "-c", code, str(path), str(out)], capture_output=True, text=True, check=True)
    return int(res.stdout.strip().splitlines()[-1]) / 1024.0, time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=800_000)
    ap.add_argument("--predict-rows", type=int, default=1000, help="held-out rows pgmpy predicts (time scaled to all)")
    ap.add_argument("--rss", action="store_true", help="also measure peak RSS at 800k and 8M rows")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        path = tmp / "trials.parquet"
        t = time.perf_counter()
        write_table(path, args.rows)
        print(f"table: {args.rows} rows x {len(SPEC.model_nodes)} model variables, written in {time.perf_counter() - t:.1f} s")
        params = LearnParams(labels={"contSize": "s", "contHeight": "h"})
        source, _ = parquet_source(path, ["trial_id", "source", *SPEC.model_nodes], params.batch_size)
        t_enc, enc = best_of(lambda: encode_table(source, SPEC, params), 1)
        print(f"read + discretize + count (4 passes over Parquet batches): {t_enc:.2f} s; joint table {enc.counts.shape} cells")
        model = fit_encoded(enc, SPEC, params)
        nodes = enc.nodes
        marg_total = enc.total

        t_gs, s = best_of(lambda: learn_structure(Marginals(marg_total, nodes), nodes, SPEC, params))
        df = discrete_frame(path, model)
        t_pc, pc_edges = best_of(lambda: bnlib.pc_structure(df, params.alpha), 1)
        print(f"structure  GS from counts {t_gs * 1e3:8.1f} ms ({s.n_tests} tests) | pgmpy PC chi_square {t_pc * 1e3:8.1f} ms | ratio {t_pc / t_gs:6.1f}x")
        pc_params = params.model_copy(update={"algorithm": "pc"})
        t_ourpc, s_pc = best_of(lambda: learn_structure(Marginals(marg_total, nodes), nodes, SPEC, pc_params))
        print(f"           (PC-stable from counts, algorithm: pc: {t_ourpc * 1e3:.1f} ms, {s_pc.n_tests} tests, same arcs as GS: {s_pc.arcs.keys() == s.arcs.keys()})")
        print(f"           GS arcs: {sorted(s.arcs)}")
        print(f"           PC edges: {sorted(pc_edges)}")

        parents = {v: model.parents(v) for v in nodes}
        t_mle, _ = best_of(lambda: estimate_cpts(Marginals(marg_total, nodes), parents))
        t_pmle, _ = best_of(lambda: bnlib.mle_fit(df, model.edges, nodes, model.state_names), 1)
        print(f"MLE        from counts    {t_mle * 1e3:8.1f} ms | pgmpy DiscreteMLE  {t_pmle * 1e3:8.1f} ms | ratio {t_pmle / t_mle:6.1f}x")

        t_cv, report = best_of(lambda: cross_validate(enc, SPEC, params, model), 1)
        folds = fold_column(enc, params, len(df))
        k = enc.counts.shape[0]
        t0 = time.perf_counter()
        nets = [bnlib.mle_fit(df[folds != f], model.edges, nodes, model.state_names) for f in range(k)]
        t_fits = time.perf_counter() - t0
        # pgmpy's predict grows faster than linearly with the rows (500 rows 6.4 s, 2000 rows
        # 44 s here; an 80k-row fold did not finish in 15 min), so it runs on a sample of one
        # fold and is scaled linearly to every held-out row: a lower bound of its time.
        test = df[folds == 0].iloc[: args.predict_rows]
        t0 = time.perf_counter()
        pred = bnlib.predict(nets[0], test.drop(columns=[model.outcome]))
        t_pred = time.perf_counter() - t0
        err = float((pred[model.outcome].astype(str).to_numpy() != test[model.outcome].to_numpy()).mean())
        t_pcv = t_fits + t_pred * len(df) / len(test)
        print(
            f"{k}-fold CV  from counts    {t_cv * 1e3:8.1f} ms | pgmpy >= {t_pcv:9.1f} s ({k} DiscreteMLE fits {t_fits:.1f} s + predict "
            f"{len(test)} rows {t_pred:.1f} s scaled to {len(df)} rows) | ratio >= {t_pcv / t_cv:6.0f}x"
        )
        print(f"           pred loss fold 1: ours {report['loss']['pred']['per_fold'][0]:.5f}, pgmpy on its {len(test)} rows {err:.5f}")

        rng = np.random.default_rng(0)
        lat = []
        for _ in range(5_000):
            ev = {"xOff": f"x{rng.integers(1, 6)}", "yOff": f"y{rng.integers(1, 6)}"}
            do = {"contSize": f"s{rng.integers(1, 6)}", "contHeight": f"h{rng.integers(1, 6)}"}
            t = time.perf_counter()
            model.p_goal(ev, do)
            lat.append(time.perf_counter() - t)
        lat = np.array(lat) * 1e6
        print(f"p_goal     median {np.median(lat):.1f} us, p99 {np.percentile(lat, 99):.1f} us (2 evidence + 2 do, 5000 queries)")
        print(f"goals: GS < 100 ms: {t_gs < 0.1}; MLE < 30 ms: {t_mle < 0.03}; 10-fold CV < 2 s: {t_cv < 2}")

        if args.rss:
            big = tmp / "trials_8m.parquet"
            write_table(big, 10 * args.rows)
            for p, n in ((path, args.rows), (big, 10 * args.rows)):
                rss, secs = peak_rss_mb(p, tmp / f"model_{n}")
                print(f"peak RSS   whyfail learn at {n:>9} rows: {rss:7.1f} MB ({secs:.1f} s, incl. 10-fold CV)")
        del df
    print(f"benchmark process peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB; pid {os.getpid()}")


def fold_column(enc, params, n) -> np.ndarray:
    """The fold of every row, as encode_table assigned it."""
    from pipeline.causal.counts import fold_of_rows

    return fold_of_rows(params.cv.seed, params.cv.folds, 0, n)


if __name__ == "__main__":
    main()
