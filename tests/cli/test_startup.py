"""Start-up: each command imports only what it uses (checked in a fresh interpreter)."""

import argparse
import json
import pkgutil
import subprocess
import sys

import pytest

import pipeline
import pipeline.cli
from pipeline import schema
from pipeline.cli import COMMANDS

# Every module under pipeline/cli, whoever added it, and every command `whyfail --help` lists.
CLI_MODULES = sorted(m.name for m in pkgutil.iter_modules(pipeline.cli.__path__) if m.name != "__main__")
STAGES = sorted(set(COMMANDS) | set(CLI_MODULES))

# Seconds of import each; none is needed to print a help text.
HEAVY = ("numpy", "pyarrow", "pandas", "scipy", "matplotlib", "pgmpy", "pybullet", "rerun", "mcap", "foxglove")


def _modules_after(code: str) -> set[str]:
    """sys.modules (top-level names and full names) after running `code` in a new interpreter."""
    probe = (
        "import json, sys\n"
        "try:\n" + "".join(f"    {line}\n" for line in code.splitlines()) + "except SystemExit:\n    pass\n"
        "sys.stdout = sys.__stdout__\n"
        "print('\\n' + json.dumps(sorted(sys.modules)))\n"
    )
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    names = set(json.loads(r.stdout.strip().splitlines()[-1]))
    return names | {n.split(".")[0] for n in names}


def test_whyfail_help_imports_no_stage_library():
    loaded = _modules_after("import io, contextlib\nfrom pipeline.cli import main\n"
                            "with contextlib.redirect_stdout(io.StringIO()):\n    main(['--help'])")
    assert "pipeline.cli" in loaded  # the probe really ran the command
    assert not loaded & {*HEAVY, "pydantic", "yaml"}, loaded & {*HEAVY, "pydantic", "yaml"}


def _help_in_fresh_process(stage: str) -> tuple[str, set[str]]:
    """`whyfail STAGE --help`'s text and sys.modules, in a new interpreter (80 columns)."""
    probe = (
        "import io, contextlib, json, sys\nfrom pipeline.cli import main\nbuf = io.StringIO()\n"
        f"try:\n    with contextlib.redirect_stdout(buf):\n        main([{stage!r}, '--help'])\n"
        "except SystemExit:\n    pass\nprint(json.dumps([buf.getvalue(), sorted(sys.modules)]))\n"
    )
    env = {**__import__("os").environ, "COLUMNS": "80"}
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 0, r.stderr
    text, modules = json.loads(r.stdout.strip().splitlines()[-1])
    return text, set(modules)


@pytest.mark.parametrize("stage", STAGES)
def test_stage_help_imports_nothing_heavy_and_is_the_full_help(stage, monkeypatch):
    text, modules = _help_in_fresh_process(stage)
    loaded = modules | {n.split(".")[0] for n in modules}
    assert f"pipeline.cli.{stage}" in loaded
    assert not loaded & set(HEAVY), f"whyfail {stage} --help imports {sorted(loaded & set(HEAVY))}"
    # The params models are built when the command runs, not for its help (pydantic's import
    # alone is ~0.25 CPU-s, most of a help's start-up).
    assert "pydantic" not in loaded, f"whyfail {stage} --help imports pydantic"
    # The same parser built here, after the stage's params model was built (pydantic loaded):
    # the help text is the same, and it lists every option and positional of the command.
    import importlib

    from pipeline.cli import build_parser

    mod = importlib.import_module(f"pipeline.cli.{stage}")
    assert mod.Params().model_config["extra"] == "forbid"
    monkeypatch.setenv("COLUMNS", "80")
    parser = build_parser(stage)
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[stage]
    assert sub.format_help() == text
    shown = [a for a in sub._actions if a.help != argparse.SUPPRESS]
    assert len(shown) >= 3  # -h, --params and the stage's own
    for action in shown:
        for name in action.option_strings or [action.metavar or action.dest]:
            assert name in text, f"whyfail {stage} --help does not show {name}"


def test_lazy_params_models_behave_like_module_classes():
    import pickle

    import pipeline.cli.simulate as sim
    from pipeline.cli.simulate import Params

    assert sim.Params is Params and Params.__qualname__ == "Params" and Params.__module__ == sim.__name__
    p = Params(seed=3, trajectories="all")
    assert pickle.loads(pickle.dumps(p)) == p  # found again as pipeline.cli.simulate.Params
    with pytest.raises(AttributeError, match="no attribute 'NoSuchModel'"):
        sim.NoSuchModel  # noqa: B018
    # The choices of --trajectories and --executor are the model's Literal values.
    from typing import get_args

    assert get_args(Params.model_fields["trajectories"].annotation) == schema.TRAJECTORY_MODES
    assert get_args(Params.model_fields["executor"].annotation) == schema.EXECUTORS
    from pipeline.errors import ParamsError
    from pipeline.params import parse_params

    with pytest.raises(ParamsError, match="trajectories"):
        parse_params(Params, {"trajectories": "some"}, "simulate")


@pytest.mark.parametrize("module", CLI_MODULES)
def test_cli_module_import_does_not_import_pyplot_pgmpy_or_pybullet(module):
    loaded = _modules_after(f"import pipeline.cli.{module}")
    assert f"pipeline.cli.{module}" in loaded
    for heavy in ("matplotlib.pyplot", "pgmpy", "pybullet"):
        assert heavy not in loaded, f"import pipeline.cli.{module} imports {heavy}"


def test_no_module_of_the_package_imports_pyplot():
    # Import every module of the package (plots, review, simulation, ...): figures are drawn
    # on matplotlib.figure.Figure with the Agg canvas, never through pyplot.
    names = [m.name for m in pkgutil.walk_packages(pipeline.__path__, "pipeline.")]
    assert "pipeline.causal.plot" in names and "pipeline.plots" in names
    loaded = _modules_after("import importlib\n" + "".join(f"importlib.import_module({n!r})\n" for n in names))
    assert "matplotlib.figure" in loaded  # the plotting modules were imported
    assert "matplotlib.pyplot" not in loaded


@pytest.mark.parametrize("module", CLI_MODULES)
def test_names_imported_for_the_params_models_are_not_used_outside_them(module):
    # `_models()` imports pydantic and the models' types on first use; a command that used one
    # of those names elsewhere in the module would fail with a NameError when it runs.
    import ast
    import importlib.util

    path = importlib.util.find_spec(f"pipeline.cli.{module}").origin
    tree = ast.parse(open(path).read())
    build = [n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "_models"]
    assert build, f"pipeline/cli/{module}.py defines no _models()"
    local = {a.asname or a.name for n in ast.walk(build[0]) if isinstance(n, ast.ImportFrom) for a in n.names}
    assert local  # pydantic or a params base class
    used = set()
    for node in tree.body:
        if node is build[0]:
            continue
        # a function that imports the name itself is fine
        own = {a.asname or a.name for n in ast.walk(node) if isinstance(n, (ast.Import, ast.ImportFrom)) for a in n.names}
        used |= {(n.id, n.lineno) for n in ast.walk(node) if isinstance(n, ast.Name) and n.id in local - own}
    assert not used, f"pipeline/cli/{module}.py uses names imported only inside _models(): {sorted(used)}"
