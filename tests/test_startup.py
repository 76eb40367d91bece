"""Start-up: each command imports only what it uses (checked in a fresh interpreter)."""

import json
import pkgutil
import subprocess
import sys

import pytest

import pipeline
import pipeline.cli
from pipeline.cli import COMMANDS

# Every module under pipeline/cli, whoever added it, and every command `whyfail --help` lists.
CLI_MODULES = sorted(m.name for m in pkgutil.iter_modules(pipeline.cli.__path__))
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


@pytest.mark.parametrize("stage", STAGES)
def test_stage_help_imports_no_heavy_library(stage):
    loaded = _modules_after("import io, contextlib\nfrom pipeline.cli import main\n"
                            f"with contextlib.redirect_stdout(io.StringIO()):\n    main([{stage!r}, '--help'])")
    assert f"pipeline.cli.{stage}" in loaded or stage not in CLI_MODULES
    assert not loaded & set(HEAVY), f"whyfail {stage} --help imports {sorted(loaded & set(HEAVY))}"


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
