"""Task specs and test doubles shared by several test files (a factory module, so that no
test file imports another)."""

from __future__ import annotations

import dataclasses

from pipeline.tasks import TaskSpec, load_task


def two_action_spec() -> TaskSpec:
    """A pretend two-action cube task: the x offset is decided (and executed) first."""
    cube = load_task("cube_stacking")
    acts = {"xOff": 0, "yOff": 1, "dropOff": 1, "colorUp": 1, "colorDown": 1}
    return dataclasses.replace(cube, variables=tuple(dataclasses.replace(v, action=acts[v.name]) for v in cube.variables))
