"""Every direction word of every variable of every task, read from sentences the explain
path writes (pipeline.explain.records: the model's own state order, the spec's words).

The expected words are written here from the tasks' frames, not read from the task specs:
+x is the robot's right, +y away from the robot (the front), +z up; a container's size and
height grow with its scale. A swapped pair of words in a task.yaml (yOff up read "too far to
the back") fails the test of that variable and direction. `benchmarks/mutation.py --module
words-tables` swaps each pair in turn and counts the swaps these tests catch.
"""

from __future__ import annotations

import pytest

from pipeline.causal.model import fit_model
from pipeline.causal.params import LearnParams
from pipeline.cli.explain import Params, search_settings
from pipeline.explain.records import _sentence
from pipeline.explain.search import Explainer, Solution
from pipeline.explain.words import contrast_sentence, no_solution_sentence, success_sentence
from pipeline.tasks import ACTION_FAILURE, ACTION_SUCCESS, NOT_ATTEMPTED, load_task
from tests.planted import cube_frame, sphere_frame
from tests.tower_planted import tower_frame

# (subject, up = the failed value above the working one, down, relation) per task and variable.
RIGHT, LEFT = "too far to the right", "too far to the left"
FRONT, BACK = "too far to the front", "too far to the back"
EXPECTED = {
    "cube_stacking": {
        "xOff": ("The upper cube was stacked", RIGHT, LEFT, " of the lower cube"),
        "yOff": ("The upper cube was stacked", FRONT, BACK, " of the lower cube"),
        "dropOff": ("The upper cube was stacked", "too high", "too low", ""),
    },
    "sphere_dropping": {
        "xOff": ("The sphere was dropped", RIGHT, LEFT, ""),
        "yOff": ("The sphere was dropped", FRONT, BACK, ""),
        "contSize": ("The container was", "too big", "too small", ""),
        "contHeight": ("The container was", "too high", "too low", ""),
    },
    "cube_tower": {
        **{f"xOff_{k}": (f"The {n} cube was stacked", RIGHT, LEFT, f" of the {below} cube")
           for k, n, below in ((1, "first", "base"), (2, "second", "first"), (3, "third", "second"))},
        **{f"yOff_{k}": (f"The {n} cube was stacked", FRONT, BACK, f" of the {below} cube")
           for k, n, below in ((1, "first", "base"), (2, "second", "first"), (3, "third", "second"))},
        **{f"dropOff_{k}": (f"The {n} cube was stacked", "too high", "too low", "")
           for k, n in ((1, "first"), (2, "second"), (3, "third"))},
        # The measured lean of the tower after actions 1 and 2 (not actionable: the search never
        # changes them, but a sentence about them must read right too).
        **{f"towerX_{k}": ("The tower was", "leaning to the right", "leaning to the left", "") for k in (1, 2)},
        **{f"towerY_{k}": ("The tower was", "leaning to the front", "leaning to the back", "") for k in (1, 2)},
    },
}
# Categorical variables: a state and how a sentence names it.
NAMES = {
    "cube_stacking": {"colorUp": ("The upper cube was", {"Red": "red", "Blue": "blue", "Green": "green", "Orange": "orange"}),
                      "colorDown": ("The lower cube was", {"Red": "red", "Blue": "blue", "Green": "green", "Orange": "orange"})},
    "sphere_dropping": {"contType": ("The container was", {"Glass": "a glass", "Plate": "a plate", "Bowl": "a bowl"}),
                        "contColor": ("The container was", {"Red": "red", "Blue": "blue", "Green": "green", "Orange": "orange"}),
                        "contCurvature": ("The container's curvature was", {"None": "none", "Low": "low", "High": "high"})},
    # What became of each action (the review names the outcome of every action so).
    "cube_tower": {f"onTop_{k}": (f"The {n} cube", {ACTION_SUCCESS: "stayed on top", ACTION_FAILURE: "fell",
                                                    NOT_ATTEMPTED: "was not stacked"})
                   for k, n in ((1, "first"), (2, "second"), (3, "third"))},
}
# The failed action of the tower's trials below, as its sentence names it.
TOWER_PREFIX = {1: "The first cube fell because ", 2: "The second cube fell because ", 3: "The third cube fell because "}


@pytest.fixture(scope="module")
def explainers():
    frames = {"cube_stacking": cube_frame(3000), "sphere_dropping": sphere_frame(3000), "cube_tower": tower_frame(6000)}
    out = {}
    for task, frame in frames.items():
        spec = load_task(task)
        model = fit_model(frame, spec, LearnParams(cv={"folds": 0}))
        out[task] = Explainer(model, search_settings(Params(), spec))
    return out


def _start(explainer, failed_action: int | None = None) -> dict[str, str]:
    """Every model variable at its middle state; in the tower, the actions up to
    `failed_action` attempted, that one failed, the later ones not attempted."""
    m = explainer.model
    start = {}
    for v in m.spec.model_variables:
        states = m.states(v.name)
        start[v.name] = states[len(states) // 2]
    for a in m.spec.actions:
        if failed_action is not None:
            state = ACTION_SUCCESS if a.index < failed_action else ACTION_FAILURE if a.index == failed_action else None
            if state is None:
                start.pop(a.outcome, None)
            else:
                start[a.outcome] = state
    return start


def _cases(table):
    return [(task, var, d) for task, vs in table.items() for var in vs for d in ("up", "down")]


@pytest.mark.parametrize("task, var, direction", _cases(EXPECTED))
def test_every_direction_word(explainers, task, var, direction):
    ex = explainers[task]
    spec = ex.model.spec
    action = spec.variable(var).action if spec.actions else None
    start = _start(ex, action)
    if var in ex.model.nodes:
        states = ex.model.states(var)
        sentence = lambda start, sol: _sentence(ex, start, sol)  # noqa: E731
    else:
        # Not a model variable of this task (the tower's y offsets, drop heights and y leans:
        # `model: false`): the explain path never writes its words; the spec's words are read
        # by the same function the path calls, on five ordered states.
        states = [f"q{i}" for i in range(1, 6)]
        sentence = lambda start, sol: contrast_sentence(spec, {var: states}, start, sol.states, sol.changed)  # noqa: E731
    assert len(states) >= 3, f"{task}.{var}: {states}"
    # Up: the failure one interval above the solution (the value was too high); down: below.
    i = len(states) // 2
    start[var] = states[i]
    fix = states[i - 1] if direction == "up" else states[i + 1]
    solution = Solution(states={**start, var: fix}, p=0.9, changed=(var,), depth=1, node_id=1)
    subject, up, down, relation = EXPECTED[task][var]
    expected = f"{subject} {up if direction == 'up' else down}{relation}."
    if action is not None:
        expected = TOWER_PREFIX[action] + expected[0].lower() + expected[1:]
    assert sentence(start, solution) == expected
    # The edge intervals read the same way: the lowest state fixed by the one above is "down".
    start[var] = states[0] if direction == "down" else states[-1]
    edge = Solution(states={**start, var: states[1] if direction == "down" else states[-2]}, p=0.9,
                    changed=(var,), depth=1, node_id=1)
    assert sentence(start, edge) == expected


@pytest.mark.parametrize("task, var", [(t, v) for t, vs in NAMES.items() for v in vs])
def test_every_category_name(explainers, task, var):
    ex = explainers[task]
    spec = ex.model.spec
    subject, names = NAMES[task][var]
    start = _start(ex)
    states = list(names)
    if var in ex.model.nodes:
        assert set(ex.model.states(var)) <= set(names)
    for was, fix in zip(states, states[1:] + states[:1]):
        start[var] = was
        sol = Solution(states={**start, var: fix}, p=0.9, changed=(var,), depth=1, node_id=1)
        # The tower's action outcomes are never changed by a search: the sentence function of
        # the explain path reads their names directly.
        got = (_sentence(ex, start, sol) if spec.variable(var).actionable
               else contrast_sentence(spec, {var: states}, start, sol.states, [var]))
        # (In the tower the sentence follows "The ... cube fell because ", lower-cased.)
        assert got.lower().endswith(f"{subject} {names[was]}; {names[fix]} would have worked.".lower()), got


@pytest.mark.parametrize("k, who", [(1, "first"), (2, "second"), (3, "third")])
def test_an_actions_own_outcome_reads_as_its_success(k, who):
    spec = load_task("cube_tower")
    assert success_sentence(spec, 0.91, 0.8, f"onTop_{k}") == f"Nothing to correct: P(the {who} cube stayed on top) = 0.910 > 0.8."
    assert success_sentence(spec, 0.91, 0.8) == "Nothing to correct: P(the tower of three cubes stood) = 0.910 > 0.8."


def test_two_variables_of_one_subject_share_a_sentence_in_the_tower(explainers):
    # The third cube's x up and y down: one sentence, the relation once, named by its action
    # (yOff_3 is not a model variable: its states are given).
    ex = explainers["cube_tower"]
    start = _start(ex, 3)
    xs, ys = ex.model.states("xOff_3"), [f"q{i}" for i in range(1, 6)]
    start.update({"xOff_3": xs[3], "yOff_3": ys[1]})
    sol = {**start, "xOff_3": xs[2], "yOff_3": ys[2]}
    assert contrast_sentence(ex.model.spec, {"xOff_3": xs, "yOff_3": ys}, start, sol, ["xOff_3", "yOff_3"]) == (
        "The third cube fell because the third cube was stacked too far to the right and too far to the back "
        "of the second cube."
    )


def test_the_not_attempted_actions_do_not_name_the_failed_one(explainers):
    # Action 2 failed; action 3 was not attempted (its outcome absent, its variables given
    # by the sampled plan): the sentence names the second cube, not the third.
    ex = explainers["cube_tower"]
    start = _start(ex, 2)
    assert "onTop_3" not in start and start["onTop_2"] == ACTION_FAILURE
    xs = ex.model.states("xOff_2")
    start["xOff_2"] = xs[0]
    sol = Solution(states={**start, "xOff_2": xs[1]}, p=0.9, changed=("xOff_2",), depth=1, node_id=1)
    assert _sentence(ex, start, sol) == (
        "The second cube fell because the second cube was stacked too far to the left of the first cube."
    )


# -- the sentence forms without words, and the result sentences ------------------------------


def _with_words(task: str, words: dict):
    import dataclasses

    from pipeline.tasks import Words

    spec = load_task(task)
    return dataclasses.replace(spec, variables=tuple(
        dataclasses.replace(v, words=Words(**words[v.name])) if v.name in words else v for v in spec.variables))


def test_a_variable_without_words_reads_by_its_name():
    z = [f"z{i}" for i in range(1, 8)]
    # Only an up word: the down direction falls back on the variable's name, as does the subject.
    spec = _with_words("cube_stacking", {"dropOff": {"up": "too high"}, "colorUp": {}})
    assert contrast_sentence(spec, {"dropOff": z}, {"dropOff": "z5"}, {"dropOff": "z4"}, ["dropOff"]) == (
        "The dropOff too high.")
    assert contrast_sentence(spec, {"dropOff": z}, {"dropOff": "z1"}, {"dropOff": "z2"}, ["dropOff"]) == (
        "The dropOff too low in dropOff.")
    spec = _with_words("cube_stacking", {"dropOff": {"down": "too low"}})
    assert contrast_sentence(spec, {"dropOff": z}, {"dropOff": "z3"}, {"dropOff": "z2"}, ["dropOff"]) == (
        "The dropOff too high in dropOff.")
    # No words at all: an ordered variable reads like a category; a category without names
    # reads as its state.
    spec = _with_words("cube_stacking", {"dropOff": {}, "colorUp": {}})
    assert contrast_sentence(spec, {"dropOff": z}, {"dropOff": "z5"}, {"dropOff": "z4"}, ["dropOff"]) == (
        "The dropOff z5; z4 would have worked.")
    assert contrast_sentence(spec, {}, {"colorUp": "Red"}, {"colorUp": "Blue"}, ["colorUp"]) == (
        "The colorUp Red; Blue would have worked.")


def test_a_tower_failure_without_a_failed_outcome_names_the_last_action_given():
    # No outcome says failure (the outcomes are not in the failure's states): the last action
    # with a given variable is the one that failed.
    spec = load_task("cube_tower")
    xs = [f"x{i}" for i in range(1, 8)]
    failure = {"xOff_1": "x4", "xOff_2": "x1"}
    assert contrast_sentence(spec, {"xOff_2": xs}, failure, {**failure, "xOff_2": "x2"}, ["xOff_2"]) == (
        "The second cube fell because the second cube was stacked too far to the left of the first cube.")
    failure = {"xOff_1": "x7"}
    assert contrast_sentence(spec, {"xOff_1": xs}, failure, {"xOff_1": "x6"}, ["xOff_1"]) == (
        "The first cube fell because the first cube was stacked too far to the right of the base cube.")
    # The failure's states of a search hold the task's outcome too, which is no action's.
    failure = {"xOff_1": "x4", "xOff_2": "x1", "towerStands": "False"}
    assert contrast_sentence(spec, {"xOff_2": xs}, failure, {**failure, "xOff_2": "x2"}, ["xOff_2"]).startswith(
        "The second cube fell because")
    # No text, no prefix (even with a failed action given).
    assert contrast_sentence(spec, {}, {"onTop_1": ACTION_FAILURE}, {}, []) == ""


def test_the_first_failed_action_is_named():
    # The docstring's rule: the first action whose outcome is a failure (later ones, given
    # here as failed too, never happen after it in a trial).
    spec = load_task("cube_tower")
    xs = [f"x{i}" for i in range(1, 8)]
    failure = {"onTop_1": ACTION_SUCCESS, "onTop_2": ACTION_FAILURE, "onTop_3": ACTION_FAILURE, "xOff_3": "x1"}
    assert contrast_sentence(spec, {"xOff_3": xs}, failure, {**failure, "xOff_3": "x2"}, ["xOff_3"]).startswith(
        "The second cube fell because the third cube was stacked too far to the left")


def test_the_no_solution_sentences():
    assert no_solution_sentence(0.8, 0.61249, 3, "max_nodes") == (
        "No parametrization within the search's node limit reaches P(success) > 0.8 on enough training data; "
        "the best found is 0.612.")
    assert no_solution_sentence(0.75, 0.4, 3, "unreachable") == (
        "No parametrization reaches P(success) > 0.75 on enough training data; the best possible is 0.400.")
    assert no_solution_sentence(0.8, 0.5, 3) == (
        "No parametrization reaches P(success) > 0.8 on enough training data; the best found is 0.500.")
