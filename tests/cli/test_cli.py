import subprocess
import sys

import pytest

from pipeline.cli import COMMANDS, main


def test_help_lists_every_stage(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for name in COMMANDS:
        assert name in out


@pytest.mark.parametrize("name", list(COMMANDS))
def test_each_stage_has_help(name, capsys):
    with pytest.raises(SystemExit) as e:
        main([name, "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert f"whyfail {name}" in out and "--params" in out


def test_console_script_runs():
    r = subprocess.run([str(__import__("pathlib").Path(sys.executable).with_name("whyfail")), "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.startswith("whyfail ")


def test_unknown_params_key_is_a_clear_error(tmp_path, capsys):
    params = tmp_path / "params.yaml"
    params.write_text("tabulate:\n  no_such_key: 1\n")
    rc = main(["tabulate", "--params", str(params), "--out", str(tmp_path / "out"), str(tmp_path)])
    assert rc == 2
    err = capsys.readouterr().err
    assert "no_such_key" in err and str(params) in err
    assert not (tmp_path / "out").exists()
