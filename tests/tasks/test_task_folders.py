"""A task is one folder: the generic code names no task and no variable of any task."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from pipeline.errors import SpecError
from pipeline.tasks import get_task, list_tasks, load_task, register, registry

PIPELINE = Path(__file__).resolve().parents[2] / "pipeline"
TASKS_DIR = PIPELINE / "tasks"


def _generic_files() -> list[Path]:
    """Every text file of pipeline/ outside the task folders (pipeline/tasks/<task>/)."""
    folders = [TASKS_DIR / name for name in list_tasks() if (TASKS_DIR / name).is_dir()]
    out = []
    for f in sorted(PIPELINE.rglob("*")):
        if f.is_dir() or "__pycache__" in f.parts or f.suffix not in (".py", ".yaml", ".yml", ".json", ".md", ".txt"):
            continue
        if any(folder in f.parents for folder in folders):
            continue
        out.append(f)
    return out


def _names() -> set[str]:
    names = set()
    for task in list_tasks():
        spec = load_task(task)
        names |= {task, spec.outcome.name, *spec.variable_names}
    return names


def test_generic_code_names_no_task_and_no_variable():
    files = _generic_files()
    assert PIPELINE / "review" / "log.py" in files and PIPELINE / "tasks" / "views.py" in files and PIPELINE / "tasks" / "__init__.py" in files
    names = _names()
    assert {"cube_stacking", "sphere_dropping"} <= names and len(names) >= 15
    pattern = re.compile(r"(?<![A-Za-z0-9_])(" + "|".join(sorted(map(re.escape, names), key=len, reverse=True)) + r")(?![A-Za-z0-9_])")
    hits = []
    for f in files:
        for n, line in enumerate(f.read_text().splitlines(), 1):
            for m in pattern.finditer(line):
                hits.append(f"{f.relative_to(PIPELINE.parent)}:{n}: {m.group(1)}")
    assert hits == []


def test_the_grep_finds_a_planted_name(tmp_path):
    # The same pattern on a line that names a variable finds it (the test above can fail).
    names = _names()
    pattern = re.compile(r"(?<![A-Za-z0-9_])(" + "|".join(map(re.escape, names)) + r")(?![A-Za-z0-9_])")
    assert pattern.search('x = values["xOff"]') and not pattern.search("xOffset = 1")


def test_registry_finds_each_folder_and_its_parts():
    tasks = registry()
    for name in ("cube_stacking", "sphere_dropping"):
        task = tasks[name]
        assert task.package == f"pipeline.tasks.{name}"
        spec = task.spec()
        assert spec.scene == f"pipeline.tasks.{name}.scene"
        assert set(task.profiles()) == {"default", "reality-gap"}
        assert callable(task.geometry().bodies)
        assert task.defaults("simulate")["trials"] > 0
    with pytest.raises(SpecError, match="unknown task 'juggling'.*cube_stacking"):
        get_task("juggling")


def test_a_task_from_another_package_registers(tmp_path, monkeypatch):
    # A lab's task in its own package: the same folder layout, registered by name.
    pkg = tmp_path / "mylab_pkg" / "stacking_copy"
    pkg.mkdir(parents=True)
    (tmp_path / "mylab_pkg" / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text("")
    text = (TASKS_DIR / "cube_stacking" / "task.yaml").read_text().replace("name: cube_stacking", "name: stacking_copy")
    (pkg / "task.yaml").write_text(text)
    (pkg / "scene.py").write_text("from pipeline.tasks.cube_stacking.scene import *  # noqa\n")
    (pkg / "physics.py").write_text("from pipeline.tasks.cube_stacking.physics import PROFILES  # noqa\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    register("stacking_copy", "mylab_pkg.stacking_copy")
    try:
        assert "stacking_copy" in list_tasks()
        spec = load_task("stacking_copy")
        assert spec.scene == "mylab_pkg.stacking_copy.scene"
        from pipeline.sim.physics import resolve_profile

        assert resolve_profile("default", "stacking_copy") == resolve_profile("default", "cube_stacking")
        with pytest.raises(SpecError, match="no module geometry"):
            get_task("stacking_copy").geometry()
    finally:
        from pipeline import tasks

        tasks._REGISTERED.pop("stacking_copy")
        registry.cache_clear()
    assert "stacking_copy" not in list_tasks()
