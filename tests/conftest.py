"""Shared test settings: no telemetry, headless plotting."""

import os

os.environ.setdefault("DVC_NO_ANALYTICS", "1")
os.environ.setdefault("RERUN_ANALYTICS", "0")
os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("CI", "true")
# A local Ray's raylet waits 15 s for its dashboard agent by default: too short on a loaded
# 2-core machine (it then aborts); the tests give it more.
os.environ.setdefault("RAY_agent_register_timeout_ms", "120000")

# The longest file first. With `-n 2 --dist loadfile` (the README's test command) each file
# runs whole in one worker, in this order: the end-to-end file starts at once on one worker
# while the other runs the rest, rather than last on a worker that has already done half.
LONGEST_FIRST = ("test_end_to_end.py",)


def pytest_configure(config):
    # pytest-xdist would order the files by their number of tests instead.
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(session, config, items):
    first = [i for i in items if i.path.name in LONGEST_FIRST]
    if first:
        items[:] = first + [i for i in items if i.path.name not in LONGEST_FIRST]
