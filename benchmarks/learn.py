"""learn vs its limits and vs pgmpy, side by side, on an 800k-row, 8-variable sphere-shaped table.

    python -u benchmarks/learn.py [--rows 800000] [--repeat 3] [--predict-rows 1000] [--rss]

Every comparison starts both sides from the same point and times the same work:
1. End to end, from the Parquet file, each in a fresh process (process start to output):
   `whyfail learn` (read, discretize, count, Grow-Shrink, MLE, 10-fold CV, every model file,
   dag.png) against the one-pass limit: pyarrow reading the model columns, the type-7
   quantile cut of each continuous column and one np.bincount over the cells with the fold
   axis, nothing else (a script of a dozen lines, no pandas). Goal: <= 2x, in CPU time
   (the host is shared; the wall time is printed too).
2. Structure, from the Parquet file and, separately, from the rows in memory (a DataFrame
   of the raw values): whyfail's PC-stable (read, discretize and count, then PC from the
   counts) against pgmpy's PC (read, the same discretization, then PC with chi_square on the
   rows): the same algorithm on both sides. whyfail's Grow-Shrink from the same start is
   printed beside it; there is no other Grow-Shrink to run here (pgmpy has none, R's bnlearn
   is not installed), so GS has no like-for-like baseline.
3. Parameters from the same two starts: read (+ count) + MLE against read + discretize +
   pgmpy's DiscreteMLE, on the same DAG.
4. Kernels on a ready count table (the table is built once; pgmpy has no such table, so
   these are not like for like and have no ratio): GS, PC, MLE, 10-fold CV; and pgmpy's CV
   (10 DiscreteMLE fits + predict, its predict scaled from --predict-rows rows: a lower bound).
5. With --rss: peak RSS of `whyfail learn` at 800k and 8M rows.
The table is the planted sphere network of the tests (tests/planted.py). Ends with one JSON
line of the figures and goals.
"""

from __future__ import annotations

import argparse
import json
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
from pipeline.causal.data import encode_table, frame_source, parquet_source  # noqa: E402
from pipeline.causal.model import fit_encoded, learn_structure  # noqa: E402
from pipeline.causal.parameters import estimate_cpts  # noqa: E402
from pipeline.causal.params import LearnParams  # noqa: E402
from pipeline.tasks import load_task  # noqa: E402

SPEC = load_task("sphere_dropping")


def best_of(fn, repeat: int = 3):
    """Best CPU seconds of `repeat` calls (the host is shared: CPU time is the steadier figure)."""
    times, out = [], None
    for _ in range(repeat):
        t = time.process_time()
        out = fn()
        times.append(time.process_time() - t)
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


# The one-pass limit: read the model columns, cut each continuous one at its type-7
# quantiles, one bincount over the cells with the fold axis. Arrow buffers are viewed as
# numpy arrays directly (pyarrow's to_numpy would import pandas, a second of start-up).
LIMIT = r"""
import sys
import numpy as np
import pyarrow.parquet as pq
from pipeline.causal.counts import fold_of_rows
path, folds = sys.argv[1], 10
cont = ["xOff", "yOff", "contSize", "contHeight"]
cat = {"contType": ["Glass", "Plate", "Bowl"], "contCurvature": ["None", "Low", "High"], "contColor": ["Red", "Blue", "Green", "Orange"]}
t = pq.read_table(path, columns=["source", *cont, *cat, "inCont"], read_dictionary=["source"]).combine_chunks()
def ints(a):
    return np.frombuffer(a.buffers()[1], dtype=np.int32, count=a.offset + len(a))[a.offset:]
src = t["source"].chunk(0)
sim = np.array([d == "sim" for d in src.dictionary.to_pylist()])[ints(src.indices)]
n = int(sim.sum())
codes, shape = [fold_of_rows(1, folds, 0, n)], [folds]
for c in cont:
    a = t[c].chunk(0)
    v = np.frombuffer(a.buffers()[1], dtype=np.float64, count=a.offset + len(a))[a.offset:][sim]
    codes.append(np.searchsorted(np.quantile(v, np.linspace(0, 1, 6))[1:-1], v)); shape.append(5)
for c, states in cat.items():
    a = t[c].chunk(0)
    codes.append(np.array([states.index(s) for s in a.dictionary.to_pylist()])[ints(a.indices)][sim]); shape.append(len(states))
a = t["inCont"].chunk(0)
codes.append(np.unpackbits(np.frombuffer(a.buffers()[1], np.uint8), bitorder="little")[a.offset:a.offset + len(a)][sim]); shape.append(2)
counts = np.bincount(np.ravel_multi_index(codes, shape), minlength=int(np.prod(shape))).reshape(shape)
assert counts.sum() == n
"""


def run_process(cmd: list[str], repeat: int) -> tuple[float, float]:
    """Best wall and best CPU seconds (user + system of the child) of `repeat` runs."""
    walls, cpus = [], []
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg"}
    for _ in range(repeat):
        r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t = time.perf_counter()
        subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        walls.append(time.perf_counter() - t)
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpus.append(r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime)
    return min(walls), min(cpus)


def cpu_of(fn):
    """(CPU seconds, wall seconds, result) of one call in this process."""
    c, t = time.process_time(), time.perf_counter()
    out = fn()
    return time.process_time() - c, time.perf_counter() - t, out


def discretize_rows(df: pd.DataFrame, model) -> pd.DataFrame:
    """Raw rows as state names with the model's intervals (what pgmpy is given)."""
    out = {}
    for v in model.nodes:
        if v in model.intervals:
            out[v] = np.array(model.states(v))[model.intervals[v].codes(df[v].to_numpy())[0]]
        elif v == model.outcome:
            out[v] = np.where(df[v].to_numpy(), "True", "False")
        else:
            out[v] = df[v].astype(str).to_numpy()
    return pd.DataFrame(out)


def read_rows(path: Path) -> pd.DataFrame:
    """The sim rows' model columns of the Parquet file as a DataFrame."""
    df = pq.read_table(path, columns=["source", *SPEC.model_nodes]).to_pandas()
    return df[df["source"] == "sim"].drop(columns="source")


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
    ap.add_argument("--repeat", type=int, default=3, help="runs of each end-to-end process (best is kept)")
    ap.add_argument("--predict-rows", type=int, default=1000, help="held-out rows pgmpy predicts (time scaled to all)")
    ap.add_argument("--rss", action="store_true", help="also measure peak RSS at 800k and 8M rows")
    args = ap.parse_args()
    fig: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        path = tmp / "trials.parquet"
        t = time.perf_counter()
        write_table(path, args.rows)
        print(f"table: {args.rows} rows x {len(SPEC.model_nodes)} model variables, written in {time.perf_counter() - t:.1f} s")
        params = LearnParams(labels={"contSize": "s", "contHeight": "h"})

        # 1. End to end, from the Parquet file, fresh processes.
        w_lim, c_lim = run_process([sys.executable, "-c", LIMIT, str(path)], args.repeat)
        whyfail = [sys.executable, "-c", "import sys; from pipeline.cli import main; sys.exit(main())"]
        w_e2e, c_e2e = run_process([*whyfail, "learn", str(path), "--out", str(tmp / "model")], args.repeat)
        print(f"end to end  whyfail learn (10-fold CV, all files) {c_e2e:6.2f} CPU-s ({w_e2e:6.2f} s wall) | "
              f"one-pass limit {c_lim:5.2f} CPU-s ({w_lim:5.2f} s) | ratio {c_e2e / c_lim:4.2f} CPU, {w_e2e / w_lim:4.2f} wall (goal <= 2)")
        fig["end_to_end"] = {"whyfail_cpu_s": round(c_e2e, 3), "whyfail_wall_s": round(w_e2e, 3), "limit_cpu_s": round(c_lim, 3),
                             "limit_wall_s": round(w_lim, 3), "ratio_cpu": round(c_e2e / c_lim, 2), "ratio_wall": round(w_e2e / w_lim, 2)}

        # 2-3. Structure and parameters from the same starts.
        source, _ = parquet_source(path, ["source", *SPEC.model_nodes], params.batch_size)
        pc_params = params.model_copy(update={"algorithm": "pc"})
        c_enc, _, enc = cpu_of(lambda: encode_table(source, SPEC, params))
        model = fit_encoded(enc, SPEC, params)
        nodes = enc.nodes
        parents = {v: model.parents(v) for v in nodes}
        rows = read_rows(path)
        bnlib._pgmpy()  # import pgmpy (seconds) before timing it
        from pgmpy.causal_discovery import PC  # noqa: F401
        from pgmpy.parameter_estimator import DiscreteMLE  # noqa: F401

        starts = {"parquet": (lambda: encode_table(source, SPEC, params), lambda: discretize_rows(read_rows(path), model)),
                  "memory": (lambda: encode_table(frame_source(rows, params.batch_size), SPEC, params), lambda: discretize_rows(rows, model))}
        for start, (ours_counts, theirs_rows) in starts.items():
            c_pc, _, s_pc = cpu_of(lambda: learn_structure(Marginals(ours_counts().total, nodes), nodes, SPEC, pc_params))
            c_gs, _, s_gs = cpu_of(lambda: learn_structure(Marginals(ours_counts().total, nodes), nodes, SPEC, params))
            c_ppc, _, pc_edges = cpu_of(lambda: bnlib.pc_structure(theirs_rows(), params.alpha))
            c_mle, _, _ = cpu_of(lambda: estimate_cpts(Marginals(ours_counts().total, nodes), parents))
            c_pmle, _, _ = cpu_of(lambda: bnlib.mle_fit(theirs_rows(), model.edges, nodes, model.state_names))
            print(f"from {start:7}  PC: whyfail {c_pc:6.2f} CPU-s ({s_pc.n_tests} tests) | pgmpy PC chi_square {c_ppc:6.2f} | ratio {c_ppc / c_pc:5.1f}x"
                  f"   (whyfail GS {c_gs:.2f}, {s_gs.n_tests} tests)")
            print(f"              MLE: whyfail {c_mle:6.2f} CPU-s | pgmpy DiscreteMLE {c_pmle:6.2f} | ratio {c_pmle / c_mle:5.1f}x")
            fig[f"from_{start}"] = {"pc_cpu_s": round(c_pc, 3), "pgmpy_pc_cpu_s": round(c_ppc, 3), "pc_ratio": round(c_ppc / c_pc, 1),
                                    "gs_cpu_s": round(c_gs, 3), "mle_cpu_s": round(c_mle, 3), "pgmpy_mle_cpu_s": round(c_pmle, 3),
                                    "mle_ratio": round(c_pmle / c_mle, 1)}
        print(f"           GS arcs: {sorted(s_gs.arcs)}")
        print(f"           whyfail PC arcs: {sorted(s_pc.arcs)}, undirected {sorted(s_pc.undirected)}")
        print(f"           pgmpy PC edges: {sorted(pc_edges)}")

        # 4. Kernels on the ready count table.
        marg_total = enc.total
        t_gs, s = best_of(lambda: learn_structure(Marginals(marg_total, nodes), nodes, SPEC, params))
        t_ourpc, _ = best_of(lambda: learn_structure(Marginals(marg_total, nodes), nodes, SPEC, pc_params))
        t_mle, _ = best_of(lambda: estimate_cpts(Marginals(marg_total, nodes), parents))
        t_cv, report = best_of(lambda: cross_validate(enc, SPEC, params, model), 1)
        print(f"kernels (CPU) on a ready count table {enc.counts.shape}: read + discretize + count {c_enc:.2f} CPU-s; GS {t_gs * 1e3:.1f} ms "
              f"({s.n_tests} tests); PC {t_ourpc * 1e3:.1f} ms; MLE {t_mle * 1e3:.1f} ms; 10-fold CV {t_cv * 1e3:.1f} ms")
        df = discretize_rows(rows, model)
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
        print(f"           pgmpy CV on discretized rows in memory >= {t_pcv:.1f} s ({k} DiscreteMLE fits {t_fits:.1f} s + predict "
              f"{len(test)} rows {t_pred:.1f} s scaled to {len(df)} rows); pred loss fold 1: ours "
              f"{report['loss']['pred']['per_fold'][0]:.5f}, pgmpy on its {len(test)} rows {err:.5f}")
        fig["kernels_ms"] = {"encode_cpu_s": round(c_enc, 3), "gs": round(t_gs * 1e3, 1), "pc": round(t_ourpc * 1e3, 1),
                             "mle": round(t_mle * 1e3, 2), "cv": round(t_cv * 1e3, 1), "pgmpy_cv_lower_bound_s": round(t_pcv, 1)}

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
        fig["p_goal_us"] = {"median": round(float(np.median(lat)), 1), "p99": round(float(np.percentile(lat, 99)), 1)}

        if args.rss:
            big = tmp / "trials_8m.parquet"
            write_table(big, 10 * args.rows)
            for p, n in ((path, args.rows), (big, 10 * args.rows)):
                rss, secs = peak_rss_mb(p, tmp / f"model_{n}")
                print(f"peak RSS   whyfail learn at {n:>9} rows: {rss:7.1f} MB ({secs:.1f} s, incl. 10-fold CV)")
                fig[f"peak_rss_mb_{n}"] = round(rss, 1)
        del df
    goals = {"end_to_end_ratio_cpu_le_2": fig["end_to_end"]["ratio_cpu"] <= 2.0, "gs_lt_100ms": t_gs < 0.1,
             "mle_lt_30ms": t_mle < 0.03, "cv_lt_2s": t_cv < 2}
    print(f"goals: {goals}")
    print(f"benchmark process peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB; pid {os.getpid()}")
    print(json.dumps({"benchmark": "learn", "rows": args.rows, "figures": fig, "goals": goals}))


def fold_column(enc, params, n) -> np.ndarray:
    """The fold of every row, as encode_table assigned it."""
    from pipeline.causal.counts import fold_of_rows

    return fold_of_rows(params.cv.seed, params.cv.folds, 0, n)


if __name__ == "__main__":
    main()
