"""The `whyfail` command: one subcommand per stage.

Each stage lives in `pipeline/cli/<stage>.py` and defines:
  HELP: str                               one line for `whyfail --help`
  Params: a StrictModel subclass          the stage's section of params.yaml, built on first
                                          use by `lazy_models` (pydantic is not imported for
                                          `whyfail STAGE --help`)
  add_arguments(parser) -> None           its command-line arguments
  run(args, params) -> int                the work; returns the exit code
`--params FILE` reads the stage's section of FILE (default: the Params model's defaults);
`stages/<stage>.py` is `stage_main("<stage>")`, i.e. the same command with `--params params.yaml`.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from typing import Any, Callable

from pipeline import __version__
from pipeline.errors import WhyfailError

# Order and one-line summary shown in `whyfail --help`; only the chosen command's module is
# imported (the stages import pybullet, pgmpy, rerun: loading them all costs seconds).
COMMANDS = {
    "simulate": "simulate trials in pybullet and record them to MCAP",
    "ingest": "validate operator sheets (and ROS 2 bags) of real trials into MCAP",
    "tabulate": "turn MCAP recordings into trials.parquet and trajectories.parquet",
    "learn": "learn the causal Bayesian network (discretize, Grow-Shrink, MLE, CV)",
    "explain": "explain failures: the closest successful parametrization, in words",
    "predict": "P(success) of a planned action, and the corrected plan below epsilon",
    "serve": "serve the advisor as JSON over HTTP (POST /advise) on 127.0.0.1",
    "prevent": "failures prevented by consulting the advisor (plans vs advised plans, same random numbers)",
    "heldout": "advice and model scored on physics left out of training (leave one variant out)",
    "sim2real": "sim2real accuracy of a model against real trials, and the paper's plots",
    "review": "review failures in the rerun viewer",
    "report": "the key results per task as one compact table, from the metrics files",
    "adapt": "adapt a simulation model to one robot with its real trials",
    "suggest": "the next real trials worth running, as a pre-filled operator sheet",
}
# The params section of a command is its name, except predict and serve, which read `advise`.
PARAMS_SECTION = {"predict": "advise", "serve": "advise"}


def lazy_models(module: str, build: Callable[[], dict[str, type]], *names: str) -> Callable[[str], Any]:
    """A module `__getattr__` (PEP 562) that builds the module's params models on first use.

    `build()` defines the models (importing pydantic there) and returns them by name; they are
    stored as the module's globals, so `from pipeline.cli.<stage> import Params`, `mod.Params`
    and pickling work as for a class defined at module level, while `whyfail STAGE --help`
    imports no pydantic. `names` are the attributes `build` defines (any other attribute is an
    AttributeError without building).
    """

    def __getattr__(name: str) -> Any:
        if name not in names:
            raise AttributeError(f"module {module!r} has no attribute {name!r}")
        namespace = sys.modules[module].__dict__
        for key, model in build().items():
            model.__qualname__ = key  # pickled instances find the class as module.<key>
            namespace[key] = model
        return namespace[name]

    return __getattr__


def _load(name: str):
    try:
        return importlib.import_module(f"pipeline.cli.{name}")
    except ModuleNotFoundError as e:
        if e.name == f"pipeline.cli.{name}":
            return None
        raise


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The argument parser; only `command`'s module is imported and given its arguments."""
    parser = argparse.ArgumentParser(
        prog="whyfail",
        description="Learn a causal model of a robot task from trials and explain its failures.",
    )
    parser.add_argument("--version", action="version", version=f"whyfail {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log more")
    sub = parser.add_subparsers(dest="command", metavar="STAGE", required=True)
    for name, summary in COMMANDS.items():
        if name != command:
            sub.add_parser(name, help=summary, add_help=False)
            continue
        mod = _load(name)
        if mod is None:
            continue
        p = sub.add_parser(name, help=summary, description=mod.HELP)
        p.add_argument(
            "--params",
            metavar="FILE",
            help=f"read parameters from section '{PARAMS_SECTION.get(name, name)}' of this YAML file",
        )
        mod.add_arguments(p)
        p.set_defaults(_module=mod, _section=PARAMS_SECTION.get(name, name))
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `whyfail` console script."""
    argv = sys.argv[1:] if argv is None else list(argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(command if command in COMMANDS else None)
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    mod = args._module
    from pipeline.params import load_section  # pydantic and yaml: not needed for --help
    from pipeline.workers import Terminated, sigterm_unwinds

    try:
        with sigterm_unwinds():
            if args.params:
                params = load_section(args.params, args._section, mod.Params)
            else:
                params = mod.Params()
            return int(mod.run(args, params) or 0)
    except WhyfailError as e:
        print(f"whyfail {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"whyfail {args.command}: interrupted", file=sys.stderr)
        return 130
    except Terminated:
        # like a shell's 128 + SIGTERM; every finally block and context manager has run
        print(f"whyfail {args.command}: terminated (SIGTERM)", file=sys.stderr)
        return 143


def stage_main(name: str, params_file: str = "params.yaml") -> int:
    """Entry point of `stages/<name>.py`: the CLI command with the project's params file."""
    return main([name, "--params", params_file, *sys.argv[1:]])


if __name__ == "__main__":
    sys.exit(main())
