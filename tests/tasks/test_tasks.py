import numpy as np
import pytest
import yaml

from pipeline.errors import SpecError
from pipeline.tasks import list_tasks, load_task, parse_task, sample_values, trial_rng


def test_both_tasks_ship():
    assert {"cube_stacking", "sphere_dropping"} <= set(list_tasks())


def test_cube_spec_matches_paper():
    spec = load_task("cube_stacking")
    assert spec.model_nodes == ["xOff", "yOff", "dropOff", "colorUp", "colorDown", "onTop"]
    assert spec.variable("dropOff").sample_range == (0.004, 0.10)
    assert spec.variable("xOff").sample_range == (-0.03, 0.03)
    assert spec.variable("colorUp").categories == ("Red", "Blue", "Green", "Orange")
    assert spec.outcome.goal == (True,)


def test_sphere_spec_excludes_scaling_factor_from_model():
    spec = load_task("sphere_dropping")
    assert "scalingFactor" not in spec.model_nodes
    assert spec.model_nodes[-1] == "inCont"
    assert spec.variable("contSize").is_measured and not spec.variable("contSize").randomized
    assert spec.variable("contType").randomized


def test_unknown_task_lists_valid_names():
    with pytest.raises(SpecError, match="cube_stacking"):
        load_task("juggling")


def test_unknown_variable_lists_valid_names():
    with pytest.raises(SpecError, match="dropOff"):
        load_task("cube_stacking").variable("zOff")


def _raw(name="cube_stacking"):
    from importlib import resources

    return yaml.safe_load(resources.files(f"pipeline.tasks.{name}").joinpath("task.yaml").read_text())


def test_range_with_min_above_max_is_rejected():
    raw = _raw()
    raw["variables"][0]["sample"] = {"uniform": [0.03, -0.03]}
    with pytest.raises(SpecError, match="xOff.*min"):
        parse_task(raw)


def test_unknown_variable_key_is_rejected():
    raw = _raw()
    raw["variables"][0]["colour"] = "red"
    with pytest.raises(SpecError, match="unknown keys"):
        parse_task(raw)


def test_trial_randomness_depends_on_seed_and_trial_alone():
    spec = load_task("sphere_dropping")
    a = sample_values(spec, trial_rng(7, 123))
    # drawing other trials first changes nothing
    for k in range(5):
        sample_values(spec, trial_rng(7, k))
    b = sample_values(spec, trial_rng(7, 123))
    c = sample_values(spec, trial_rng(7, 124))
    assert a == b and a != c
    lo, hi = spec.variable("scalingFactor").sample_range
    assert lo <= a["scalingFactor"] <= hi
    assert a["contType"] in ("Glass", "Plate", "Bowl")


def test_samples_cover_the_range_uniformly():
    spec = load_task("cube_stacking")
    xs = np.array([sample_values(spec, trial_rng(0, k))["xOff"] for k in range(2000)])
    assert xs.min() >= -0.03 and xs.max() <= 0.03
    # a uniform on [-3, 3] cm has mean 0 and sd 6/sqrt(12) = 1.73 cm
    assert abs(xs.mean()) < 0.002 and abs(xs.std() - 0.0173) < 0.001
