"""`whyfail report [--metrics metrics/] [--markdown]`: the key results per task, one compact table."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from pipeline.cli import lazy_models
from pipeline.errors import MetricsError
from pipeline.report import beside, collect, format_markdown, format_text, tasks_in
from pipeline.tasks import list_tasks

HELP = ("print the key results per task (CV losses, sim2real accuracies, prevention rates) "
        "as one table read from the metrics files")


def _models() -> dict[str, type]:
    """The params models of `whyfail report`, built on first use: `whyfail report --help`
    imports no pydantic (the module `__getattr__` below)."""
    from pipeline.params import StrictModel

    class Params(StrictModel):
        """The report has no params: it reads what the metrics files hold."""

    return {"Params": Params}


__getattr__ = lazy_models(__name__, _models, "Params")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--metrics", type=Path, default=Path("metrics"), metavar="DIR",
                        help="folder of the metrics files (default: metrics)")
    parser.add_argument("--markdown", action="store_true", help="a markdown table (the README's Results block)")
    parser.add_argument("--task", action="append", metavar="TASK", help="only this task (repeatable)")
    parser.add_argument("--beside", nargs=2, metavar=("DIR", "NAME"),
                        help="another metrics folder's figures beside each task's, headed '<task> NAME' "
                             "(e.g. metrics/paper '(paper)')")


def read_metrics(folder: Path) -> dict[str, object]:
    """{file name: parsed JSON} of every *.json file in `folder` (none: an empty dict)."""
    files: dict[str, object] = {}
    for path in sorted(folder.glob("*.json")) if folder.is_dir() else []:
        try:
            files[path.name] = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError) as e:
            raise MetricsError(f"{path}: cannot read the metrics file: {e}") from None
        except json.JSONDecodeError as e:
            raise MetricsError(f"{path}: not JSON: {e.msg} at line {e.lineno}, column {e.colno}") from None
    return files


def run(args: argparse.Namespace, params: Params) -> int:
    if not args.metrics.is_dir():
        raise MetricsError(f"{args.metrics}: no such metrics folder (run the pipeline first: dvc repro)")
    files = read_metrics(args.metrics)
    tasks = args.task or tasks_in(files, list_tasks())
    lines = collect(files, tasks)
    if args.beside:
        folder, name = Path(args.beside[0]), args.beside[1]
        if not folder.is_dir():
            raise MetricsError(f"{folder}: no such metrics folder (--beside)")
        lines, tasks = beside(lines, collect(read_metrics(folder), tasks), tasks, name)
    print((format_markdown if args.markdown else format_text)(lines, tasks), end="")
    return 0
