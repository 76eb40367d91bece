"""Shared test settings: no telemetry, headless plotting."""

import os

import pytest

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
LONGEST_FIRST = ("test_end_to_end.py", "test_new_task.py")

# Besides the tests marked in their files (the two fresh clones of test_end_to_end.py, the
# headless browser, the tower's long physics), the slowest ones: each starts a local Ray
# cluster or several worker processes over real data. `-m "not slow"` (a developer's quick
# run) leaves them out; the README's full command, the CI gate, runs every test.
SLOW = {
    "test_simulate.py::test_ray_retries_are_simulate_retries",
    "test_simulate.py::test_ray_executor_gives_the_same_trials",
    "test_tower.py::test_tower_stage_mcap_determinism_resume_and_ray",
    "test_sim2real.py::test_cli_the_same_whatever_the_workers",
    "test_explain_workers.py::test_outputs_are_the_same_bytes_whatever_the_number_of_workers",
    "test_adapt.py::test_sim2real_cli_writes_adapted_figures_curve_and_plot",
    "test_progress.py::test_long_stage_bars_count_their_units_and_change_no_output",
    "test_suggest.py::test_suggested_points_teach_the_model_more_than_random_points",
}


def pytest_configure(config):
    # pytest-xdist would order the files by their number of tests instead.
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(session, config, items):
    import pytest

    for item in items:
        if f"{item.path.name}::{item.originalname}" in SLOW:
            item.add_marker(pytest.mark.slow)
    first = [i for i in items if i.path.name in LONGEST_FIRST]
    if first:
        items[:] = first + [i for i in items if i.path.name not in LONGEST_FIRST]



@pytest.fixture(scope="session")
def cube_model_dir(tmp_path_factory):
    """A CausalModel fitted once per worker on tests/factories.py's planted cube trials (60,000),
    with 2000 of them beside it as trials.parquet. Read-only: tests write elsewhere."""
    from tests.factories import planted_cube_model_dir

    return planted_cube_model_dir(tmp_path_factory.mktemp("model"))
