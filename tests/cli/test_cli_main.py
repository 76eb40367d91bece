"""`python -m pipeline.cli` is the `whyfail` command: the same output and exit codes."""

import subprocess
import sys
from pathlib import Path

from pipeline import __version__

REPO = Path(__file__).resolve().parents[2]


def _module(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *args], cwd=cwd, capture_output=True, text=True, timeout=120)


def test_python_m_prints_the_version():
    r = _module("--version")
    assert r.returncode == 0, r.stderr
    assert r.stdout == f"whyfail {__version__}\n"


def test_python_m_runs_a_command_like_the_console_script():
    script = Path(sys.executable).with_name("whyfail")
    args = ["report", "--metrics", str(REPO / "metrics")]
    r = _module(*args)
    s = subprocess.run([str(script), *args], capture_output=True, text=True, timeout=120)
    assert r.returncode == s.returncode == 0, r.stderr
    assert r.stdout == s.stdout and "cube_stacking" in r.stdout


def test_python_m_passes_on_the_exit_code_of_an_error(tmp_path):
    bad = tmp_path / "metrics"
    bad.mkdir()
    (bad / "learn_cube_stacking.json").write_text("{not json")
    r = _module("report", "--metrics", str(bad))
    assert r.returncode == 2
    assert "whyfail report: error" in r.stderr and "learn_cube_stacking.json" in r.stderr


def test_importing_the_main_module_runs_nothing():
    # A package walk (pkgutil.walk_packages) imports pipeline.cli.__main__: it must not run
    # the command (which would exit with argparse's usage error).
    r = subprocess.run([sys.executable, "-c", "import pipeline.cli.__main__; print('imported')"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout == "imported\n" and r.stderr == ""
