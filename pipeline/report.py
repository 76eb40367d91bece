"""The key results of a run, per task, as one compact table read from the metrics files.

`ROWS` lists what the table shows, one `Row` a line: a label, the metrics file, a path of
keys into its JSON and a format. Paths may hold `{task}` (the column's task) and one `*`
(every key at that level: one table row per key, the key appended to the label, e.g. one
sim2real accuracy row per robot). A row whose value is absent for a task shows "—"; a row
absent for every task is left out, so files other stages have not written (or not yet
written) and keys they add later cost nothing. Adding a metric to the report is one `Row`.

Pure logic: `collect(files, tasks)` takes the parsed files ({file name: JSON}) and returns the
cells; `format_text` and `format_markdown` lay them out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

# Widest text table before the task columns are split into several tables.
MAX_WIDTH = 100
MISSING = "—"


def _number(v: Any) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None


def fmt_count(v: Any, _sd: Any = None) -> str:
    """An integer count with thousands separators."""
    x = _number(v)
    return f"{int(x):,}" if x is not None and x == int(x) else str(v)


def fmt_loss(v: Any, sd: Any = None) -> str:
    """A mean loss, three decimals, with its sd when there is one: 0.140 (sd 0.0037)."""
    x = _number(v)
    if x is None:
        return "infinite" if v is None else str(v)
    s = _number(sd)
    return f"{x:.3f}" + (f" (sd {s:.2g})" if s is not None else "")


def fmt_share(v: Any, _sd: Any = None) -> str:
    """A share in [0, 1] as a whole percentage: 85 %."""
    x = _number(v)
    return f"{100 * x:.0f} %" if x is not None else str(v)


def fmt_interval(v: Any, _sd: Any = None) -> str:
    """A figure with its interval, {value, ci_low, ci_high}: 0.84 [0.80, 0.87]."""
    if isinstance(v, dict):
        x, lo, hi = (_number(v.get(k)) for k in ("value", "ci_low", "ci_high"))
        if x is not None and lo is not None and hi is not None:
            return f"{x:.2f} [{lo:.2f}, {hi:.2f}]"
        if x is not None:
            return f"{x:.2f}"
        return MISSING
    x = _number(v)
    return f"{x:.2f}" if x is not None else str(v)


def fmt_reduction(v: Any, _sd: Any = None) -> str:
    """The prevent stage's error reduction with its interval: 99.5 % [98.9, 99.9]."""
    if not isinstance(v, dict):
        return MISSING
    x, ci = _number(v.get("error_reduction")), v.get("error_reduction_interval") or [None, None]
    lo, hi = (_number(c) for c in ci)
    if x is None:
        return MISSING
    return f"{100 * x:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]" if lo is not None and hi is not None else f"{100 * x:.1f} %"


@dataclass(frozen=True)
class Row:
    """One line of the report (or one per key where the path has a `*`)."""

    # Shown in the first column; the `*` key is appended ("sim2real accuracy, tiago").
    label: str
    # Metrics file name; "{task}" in it: one file per task (learn_{task}.json).
    file: str
    # Keys into the file's JSON, separated by "/"; "{task}" and one "*" allowed.
    path: str
    fmt: Callable[[Any, Any], str] = fmt_loss
    # Path of a standard deviation shown beside the value (same placeholders), if any.
    sd: str | None = None


# The table, top to bottom. One line a metric; the format decides how it reads.
ROWS: tuple[Row, ...] = (
    Row("sim trials learned", "learn_{task}.json", "n_rows", fmt_count),
    Row("arcs", "learn_{task}.json", "n_arcs", fmt_count),
    Row("CV pred loss", "learn_{task}.json", "cv_pred_mean", fmt_loss, sd="cv_pred_sd"),
    Row("CV log loss, BDeu (nats/row)", "learn_{task}.json", "cv_logl_bdeu_mean", fmt_loss),
    Row("sim2real accuracy", "sim2real_{task}.json", "tasks/{task}/accuracy/*", fmt_interval),
    Row("noise ceiling", "sim2real_{task}.json", "tasks/{task}/accuracy/*/noise_ceiling", fmt_interval),
    Row("correspondence", "sim2real_{task}.json", "tasks/{task}/correspondence/*", fmt_interval),
    Row("model vs fresh sim trials", "sim2real_{task}.json", "tasks/{task}/model_vs_sim", fmt_interval),
    Row("adapted, leave one point out", "sim2real_{task}.json", "tasks/{task}/adapted/*/leave_one_point_out", fmt_interval),
    Row("failed trials", "explain_{task}.json", "failures", fmt_count),
    Row("failures explained", "explain_{task}.json", "explained", fmt_count),
    # Explanation validity: the share of explained failures whose change, re-simulated with
    # the same random numbers, succeeds (per failed action of a sequence task).
    Row("explanations that fix the failure (default physics)", "explain_{task}.json", "validity/profiles/default/share", fmt_share),
    Row("  ... action", "explain_{task}.json", "validity/profiles/default/by_action/*/share", fmt_share),
    Row("explanations that fix the failure (reality-gap)", "explain_{task}.json", "validity/profiles/reality-gap/share", fmt_share),
    Row("  ... action", "explain_{task}.json", "validity/profiles/reality-gap/by_action/*/share", fmt_share),
    Row("blamed earlier cube stays (default physics)", "explain_{task}.json", "validity/profiles/default/earlier_stayed_share", fmt_share),
    Row("blamed earlier cube stays (reality-gap)", "explain_{task}.json", "validity/profiles/reality-gap/earlier_stayed_share", fmt_share),
    Row("error reduction, advised (default physics)", "prevention_{task}.json", "{task}/default", fmt_reduction),
    Row("error reduction, advised (reality-gap)", "prevention_{task}.json", "{task}/reality-gap", fmt_reduction),
)


def _key_words(key: str) -> str:
    """A JSON key as the label shows it ("epsilon_0.8" -> "ε 0.8")."""
    return key.replace("epsilon_", "ε ").replace("_", " ")


def _walk(node: Any, keys: list[str]) -> list[tuple[str | None, Any]]:
    """(the `*` key or None, value) for every match of `keys` under `node`."""
    out: list[tuple[str | None, Any]] = []
    for i, k in enumerate(keys):
        if not isinstance(node, dict):
            return []
        if k == "*":
            for star in node:
                out += [(star, v) for _, v in _walk(node[star], keys[i + 1:])]
            return out
        if k not in node:
            return []
        node = node[k]
    return [(None, node)]


def collect(files: dict[str, Any], tasks: list[str], rows: tuple[Row, ...] = ROWS) -> list[tuple[str, dict[str, str]]]:
    """The report's lines: (label, {task: cell}) in ROWS order; lines with no value are dropped.

    files: metrics file name -> parsed JSON (absent files simply have no entry).
    """
    lines: list[tuple[str, dict[str, str]]] = []
    for row in rows:
        cells: dict[str | None, dict[str, str]] = {}
        for task in tasks:
            data = files.get(row.file.format(task=task))
            if data is None:
                continue
            keys = row.path.format(task=task).split("/")
            sds = dict(_walk(data, row.sd.format(task=task).split("/"))) if row.sd else {}
            for star, value in _walk(data, keys):
                sd = sds.get(star, sds.get(None))
                cells.setdefault(star, {})[task] = row.fmt(value, sd)
        for star, by_task in cells.items():
            label = row.label if star is None else f"{row.label}, {_key_words(star)}"
            lines.append((label, by_task))
    return lines


def tasks_in(files: dict[str, Any], known: list[str]) -> list[str]:
    """Tasks to report: the registered ones, then any other a per-task file is named after."""
    extra = set()
    for row in ROWS:
        if "{task}" in row.file:
            prefix, suffix = row.file.split("{task}")
            extra |= {f[len(prefix): len(f) - len(suffix)] for f in files
                      if f.startswith(prefix) and f.endswith(suffix) and len(f) > len(prefix) + len(suffix)}
    return [*known, *sorted(extra - set(known))]


def beside(lines: list[tuple[str, dict[str, str]]], other: list[tuple[str, dict[str, str]]], tasks: list[str],
           name: str) -> tuple[list[tuple[str, dict[str, str]]], list[str]]:
    """Two reports side by side: per task its column, then the other report's column headed
    "<name>"; rows in `lines` order, rows only the other has after them."""
    columns = [c for t in tasks for c in (t, f"{t} {name}")]
    theirs = dict(other)
    merged = []
    for label, cells in lines:
        row = dict(cells)
        row.update({f"{t} {name}": v for t, v in theirs.pop(label, {}).items()})
        merged.append((label, row))
    for label, cells in other:
        if label in theirs:
            merged.append((label, {f"{t} {name}": v for t, v in cells.items()}))
    return merged, columns


def _present(lines, tasks: list[str]) -> list[str]:
    return [t for t in tasks if any(t in cells for _, cells in lines)]


def format_text(lines: list[tuple[str, dict[str, str]]], tasks: list[str], max_width: int = MAX_WIDTH) -> str:
    """Plain columns, two spaces apart; task columns split over several tables past max_width."""
    tasks = _present(lines, tasks)
    if not lines or not tasks:
        return "no metrics to report\n"
    label_w = max(len(label) for label, _ in lines)
    widths = {t: max(len(t), *(len(c.get(t, MISSING)) for _, c in lines)) for t in tasks}
    groups: list[list[str]] = [[]]
    for t in tasks:
        width = label_w + sum(2 + widths[x] for x in groups[-1]) + 2 + widths[t]
        if groups[-1] and width > max_width:
            groups.append([])
        groups[-1].append(t)
    blocks = []
    for group in groups:
        shown = [(label, c) for label, c in lines if any(t in c for t in group)]
        out = ["  ".join([" " * label_w, *(t.ljust(widths[t]) for t in group)]).rstrip()]
        for label, c in shown:
            out.append("  ".join([label.ljust(label_w), *(c.get(t, MISSING).ljust(widths[t]) for t in group)]).rstrip())
        blocks.append("\n".join(out))
    return "\n\n".join(blocks) + "\n"


def format_markdown(lines: list[tuple[str, dict[str, str]]], tasks: list[str]) -> str:
    """A GitHub markdown table: one column per task."""
    tasks = _present(lines, tasks)
    if not lines or not tasks:
        return "no metrics to report\n"
    esc = lambda s: s.replace("|", "\\|")  # noqa: E731
    out = ["| | " + " | ".join(tasks) + " |", "|---|" + "---|" * len(tasks)]
    for label, c in lines:
        out.append(f"| {esc(label)} | " + " | ".join(esc(c.get(t, MISSING)) for t in tasks) + " |")
    return "\n".join(out) + "\n"


__all__ = ["Row", "ROWS", "MAX_WIDTH", "collect", "beside", "tasks_in", "format_text", "format_markdown",
           "fmt_count", "fmt_loss", "fmt_share", "fmt_interval"]
