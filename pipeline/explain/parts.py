"""The explain stage on several processes: a task's failures in contiguous parts of
`batch_rows` rows, each explained in a worker process and written there (records.write_part),
joined in order by the parent into the same files, byte for byte, that one process writes
(records.write_explanations): the JSON lines are concatenated, each part is one Parquet row
group, as in the one-process file.

A worker keeps its Explainer (and so its caches of P, support and searches) from part to part
of the same task; the records do not depend on what the caches hold (they are exact).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any, Callable

import pandas as pd

from pipeline.explain.batch import explain_failures
from pipeline.explain.records import SUMMARY_FIELDS, joined_explanations, write_part
from pipeline.explain.search import Explainer, SearchSettings
from pipeline.workers import Pool

# Per worker process: the Explainer of each (model folder, settings) it was given parts of.
_EXPLAINERS: dict[tuple[str, SearchSettings], Explainer] = {}


def _explainer(model_dir: str, settings: SearchSettings) -> Explainer:
    key = (model_dir, settings)
    ex = _EXPLAINERS.get(key)
    if ex is None:
        from pipeline.causal.model import CausalModel

        ex = Explainer(CausalModel.load(model_dir), settings)
        _EXPLAINERS[key] = ex
    return ex


def explain_part(model_dir: str, settings: SearchSettings, trees: str, rows: pd.DataFrame, folder: str,
                 index: int, batch_rows: int, summary_fields: tuple[str, ...], where: str) -> tuple[str, str, list]:
    """Explain `rows` (failed trials, in order) and write them as part `index` in `folder`
    (runs in a worker): the part's (jsonl path, arrow path, summaries)."""
    ex = _explainer(model_dir, settings)
    jsonl, arrow = Path(folder) / f"{index:06d}.jsonl", Path(folder) / f"{index:06d}.arrows"
    summary = write_part(ex.model.spec, explain_failures(ex, rows, trees), jsonl, arrow, batch_rows,
                         summary_fields, where)
    return str(jsonl), str(arrow), summary


def explain_in_parts(
    pool: Pool,
    model_dir: str,
    spec,
    settings: SearchSettings,
    trees: str,
    failed: pd.DataFrame,
    parquet_path,
    jsonl_path,
    batch_rows: int = 5000,
    summary_fields: tuple[str, ...] = SUMMARY_FIELDS,
    where: str = "",
    advance: Callable[[int], None] | None = None,
) -> list[dict[str, Any]]:
    """Explain `failed` on `pool` (pipeline.workers.Pool) in parts of `batch_rows` rows and
    write both outputs atomically (the parts are joined in order as they arrive; `advance(n)`
    as a part of n rows is done). A part whose worker died is run again (the pool's retries).
    A part's error is raised as soon as it arrives; the pool is then closed and nothing is
    left: no output, no part file. Returns the records' summaries."""
    parquet_path = Path(parquet_path)
    parquet_path.parent.mkdir(parents=True, exist_ok=True)
    starts = list(range(0, len(failed), batch_rows))
    with tempfile.TemporaryDirectory(prefix=f".{parquet_path.name}.parts.", dir=parquet_path.parent) as folder:
        try:
            with joined_explanations(spec, parquet_path, jsonl_path) as add:
                jobs = [(model_dir, settings, trees, failed.iloc[lo:lo + batch_rows], folder, i, batch_rows,
                         summary_fields, where) for i, lo in enumerate(starts)]
                summary: list[dict[str, Any]] = []
                finished: dict[int, tuple[str, str, list]] = {}
                joined = 0
                for i, part in pool.run(explain_part, jobs):  # a part's error: at once
                    if advance:
                        advance(min(batch_rows, len(failed) - starts[i]))
                    finished[i] = part
                    while joined in finished:
                        jsonl, arrow, part_summary = finished.pop(joined)
                        add(jsonl, arrow)
                        os.unlink(jsonl)
                        os.unlink(arrow)
                        summary.extend(part_summary)
                        joined += 1
                return summary
        except BaseException:
            # No worker may still be writing into the folder when it is removed.
            pool.close()
            raise
