"""Mutation testing, one module at a time: how many one-token bugs do the tests catch?

    python benchmarks/mutation.py --module explain-words
    python benchmarks/mutation.py --module words-tables
    python benchmarks/mutation.py --all            # every module, one after the other
    python benchmarks/mutation.py --list

Python modules go through cosmic-ray (the `mutation` extra: `pip install -e '.[mutation]'`):
each mutant (one operator applied at one place: `<` for `<=`, `+` for `-`, a number
changed, `not` added or dropped, a loop run zero times, ...) is applied in a scratch copy of
the repository (the files git knows, committed or not; the working tree is never touched),
the module's own test files run (`-x`, the slow ones deselected), and the mutant is killed
if they fail or time out. Only the operators that model a realistic one-token bug are kept
(OPERATORS), and only the functions a module entry names when it names some (a scope).

The task specs' word tables are YAML, which no mutation tester touches: `words-tables`
swaps the up and down words of each ordered variable of each pipeline/tasks/*/task.yaml in
turn (and the names of two categories of each categorical variable), runs the word tests,
and restores the file.

Each module prints its score (killed / (mutants - equivalent)), its survivors with their
place and diff, and the run ends with one JSON line of every figure. Mutants listed in
EQUIVALENT (they change no behaviour: the reason is given there and in docs/testing.md)
are counted apart. CPU-heavy: run one module at a time on a shared machine; not part of
.ci/run.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
PYTEST = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", "-m", "not slow"]


@dataclass(frozen=True)
class Module:
    """A unit of mutation: a source file (or the word tables), the tests that cover it, and
    optionally the functions mutated (the rest of the file is left alone)."""

    path: str
    tests: tuple[str, ...]
    functions: tuple[str, ...] = ()
    # Per-mutant timeout (s): a mutant whose tests run longer is counted killed (timeout).
    timeout: float = 240.0
    # pytest -k expression narrowing the test files (faster runs of a big file).
    select: str = ""


# Ordered by value: the modules that decide what a user reads first.
MODULES: dict[str, Module] = {
    "words-tables": Module("pipeline/tasks/*/task.yaml", ("tests/explain/test_words_all.py", "tests/explain/test_words.py"), timeout=120),
    "explain-words": Module("pipeline/explain/words.py", ("tests/explain/test_words_all.py", "tests/explain/test_words.py"), timeout=120),
    "causal-citest": Module("pipeline/causal/citest.py", ("tests/causal/test_mutants_causal.py", "tests/causal/test_gs.py"), timeout=180),
    # The tests take seconds: a mutant that loops forever (a `break` made `continue` in a
    # `while True`) is a timeout after a minute, not four.
    "causal-gs": Module("pipeline/causal/gs.py", ("tests/causal/test_mutants_gs.py", "tests/causal/test_mutants_causal.py", "tests/causal/test_gs.py"),
                        timeout=60),
    "causal-discretize": Module("pipeline/causal/discretize.py",
                                ("tests/causal/test_mutants_causal.py", "tests/causal/test_discretize.py"), timeout=180),
    "causal-cv": Module("pipeline/causal/cv.py", ("tests/causal/test_mutants_cv.py", "tests/causal/test_mutants_causal.py", "tests/causal/test_learn.py"),
                        timeout=60),
    "sim2real-bootstrap": Module(
        "pipeline/sim2real.py", ("tests/test_mutants_sim2real.py", "tests/test_sim2real.py"),
        functions=("agreement", "_resample_rates", "bootstrap_agreement", "noise_ceiling", "wilson_interval"),
        timeout=240, select="mutants or bootstrap or wilson or hand or accuracy or noise or agreement",
    ),
    "prevent": Module("pipeline/prevent.py", ("tests/test_mutants_prevent.py", "tests/test_prevent.py",
                                              "tests/explain/test_inventory.py", "tests/sim/test_physics_family.py"),
                      timeout=300),
    "adapt": Module("pipeline/adapt.py", ("tests/test_mutants_adapt.py", "tests/test_adapt.py"),
                    functions=("fit_recalibration", "recalibrated", "dirichlet", "_theta", "select_settings", "_one_se",
                               "fit_adaptation", "predict_with"), timeout=90,
                    # The sim2real scoring of adapted models (5 s of fixture) is adapt-all's.
                    select="not no_scored_trial"),
    "adapt-all": Module("pipeline/adapt.py", ("tests/test_mutants_adapt.py", "tests/test_adapt.py"), timeout=600),
    # The Advisor's decisions (its settings' checks, the plan's action, the search, the
    # fallback, the values advised, the caches), through its own tests and those of its
    # inventory, its rating by the bound and the tower's per-action outcomes: 12 s a run.
    "advise": Module("pipeline/advise.py", ("tests/test_mutants_advise.py", "tests/test_advise.py", "tests/explain/test_inventory.py",
                                            "tests/explain/test_robust.py", "tests/tasks/test_tower_queries.py"),
                     functions=("AdviseSettings", "check_epsilon", "check_margin", "action_of", "results_of_actions",
                                "Advisor", "promise_of"), timeout=90),
    "advise-all": Module("pipeline/advise.py", ("tests/test_mutants_advise.py", "tests/test_advise.py", "tests/explain/test_inventory.py",
                                                "tests/explain/test_robust.py", "tests/tasks/test_tower_queries.py", "tests/test_prevent.py"),
                         timeout=90),
    "sim2real": Module("pipeline/sim2real.py", ("tests/test_mutants_sim2real.py", "tests/test_sim2real.py"), timeout=600),
    # The search itself (its steps, goal test, depth and node limits, solutions' order) and
    # the variables and neighbour states it tries; the caches and grids are explain-search-all's.
    "explain-search": Module("pipeline/explain/search.py", ("tests/explain/test_explain.py", "tests/explain/test_search_edges.py",
                                                            "tests/explain/test_inventory.py"),
                             functions=("searchable_variables", "Explainer._neighbour_indices", "Explainer.search"),
                             timeout=60),
    "explain-search-all": Module("pipeline/explain/search.py", ("tests/explain/test_explain.py", "tests/explain/test_search_edges.py",
                                                                "tests/explain/test_inventory.py"), timeout=120),
    "explain-closed-loop": Module("pipeline/explain/closed_loop.py", ("tests/explain/test_closed_loop.py", "tests/explain/test_inventory.py"),
                                  timeout=60),
    "causal-model": Module("pipeline/causal/model.py", ("tests/causal/test_learn.py", "tests/causal/test_model_files.py"), timeout=600),
    "ingest": Module("pipeline/ingest.py", ("tests/test_mutants_ingest.py", "tests/test_ingest.py", "tests/causal/test_mutants_causal.py"),
                     timeout=60),
    # The service and its HTTP limits; the server's timeouts (idle, slow heads: seconds of
    # waiting each) and the browser tests are left out: they test the HTTP server around it.
    "serve": Module("pipeline/serve.py", ("tests/test_mutants_serve.py", "tests/test_serve.py", "tests/test_serve_http.py"),
                    timeout=60,
                    select="not another_origin and not gets_cors and not rebinding_name and not idle and not slow_head and not never_asks"),
    "explain-robust": Module("pipeline/explain/robust.py", ("tests/explain/test_robust.py",), timeout=60),
    "heldout": Module("pipeline/heldout.py", ("tests/explain/test_robust.py",),
                      functions=("bin_of", "reliability", "heldout_metrics", "promise_of", "plan_promise_of",
                                 "episode_promise", "cell_accuracy"), timeout=60),
    "runs": Module("pipeline/runs.py", ("tests/test_runs.py",), timeout=240, select="not release_before"),
}

# cosmic-ray operators kept: the one-token bugs a person makes. Dropped: the exotic binary
# operators (`+` to `<<`, `|`, `**`...), decorator removal, exception replacement and the
# variable inserter/replacer, which mostly make code that cannot run.
OPERATORS = re.compile(
    r"core/("
    r"ReplaceComparisonOperator_(Lt_LtE|LtE_Lt|Gt_GtE|GtE_Gt|Lt_Gt|Gt_Lt|LtE_GtE|GtE_LtE|Eq_NotEq|NotEq_Eq"
    r"|In_NotIn|NotIn_In|Is_IsNot|IsNot_Is)"
    r"|ReplaceBinaryOperator_(Add_Sub|Sub_Add|Mul_Div|Div_Mul|FloorDiv_Div|Div_FloorDiv)"
    r"|NumberReplacer|AddNot|ReplaceTrueWithFalse|ReplaceFalseWithTrue|ReplaceAndWithOr|ReplaceOrWithAnd"
    r"|ReplaceBreakWithContinue|ReplaceContinueWithBreak|ZeroIterationForLoop"
    r"|ReplaceUnaryOperator_(Delete_Not|Delete_USub|USub_UAdd)"
    r")$"
)

# Mutants that change no behaviour, by module: (the source line, the mutated line, both
# stripped; the reason; optionally the line before, where the same text occurs twice). A survivor matching an entry counts as equivalent, not survived;
# docs/testing.md lists the same.
_CITEST_RATIO = "ratio = np.where(nz, t * n_z / np.where(expected > 0, expected, 1.0), 1.0)"
_CITEST_IGNORED = ("ratio and expected are read only where the cell count is positive (t[nz], ratio[nz]); "
                   "there n_xz, n_yz > 0, so expected >= 1: the guard and both fill values are never read")
EQUIVALENT: dict[str, list[tuple[str, ...]]] = {
    "serve": [
        ("@dataclass(frozen=True)", "@dataclass(frozen=False)", "no code assigns to, or hashes, a Limits or an AccessPolicy"),
        ('if body.count(b"[") + body.count(b"{") > max_depth:', 'if body.count(b"[") + body.count(b"{") >= max_depth:',
         "a body with exactly max_depth opening brackets nests at most max_depth deep: scanning it refuses nothing"),
        ('route = path.split("?", 1)[0].rstrip("/") or "/"', 'route = path.split("?", 2)[0].rstrip("/") or "/"',
         "the part before the first ? is the same whatever the number of splits"),
        ('return host.split("]", 1)[0] + "]"', 'return host.split("]", 2)[0] + "]"',
         "the part before the first ] is the same whatever the number of splits"),
        ('return host.rsplit(":", 1)[0] if host.count(":") == 1 else host',
         'return host.rsplit(":", 2)[0] if host.count(":") == 1 else host',
         "the host has exactly one colon there: at most one split either way"),
    ],
    "explain-search": [
        ("if self._ordered.get(var, False):", "if self._ordered.get(var, True):",
         "every searched variable is a model variable of the spec, which _ordered maps: the default is never read"),
        ("below = [j for j in range(i - 1, -1, -1) if j in allowed][:1]",
         "below = [j for j in range(i - 1, - 2, -1) if j in allowed][:1]",
         "the extra index -1 is never an allowed state index (those are >= 0)"),
        ("break", "continue",
         "at max_nodes: the rest of the children loop without effect (each meets the same full tree), then the "
         "level loop stops on stop == 'max_nodes' the same way", 'stop = "max_nodes"'),
        ("if ok and p > best_p:", "if ok and p >= best_p:", "a tie sets best_p to the value it holds"),
    ],
    "advise": [
        *[(f"{head}self.actions_.get(p, 0){tail}", f"{head}self.actions_.get(p, {m}){tail}",
           "every parent of a rated outcome is a model variable of the spec, and action_of maps every one: "
           "the default is never read")
          for head, tail in (("required = [p for p in parents if ", " <= action and p not in self.results_"),
                             ("or ", " < action]")) for m in ("1", "-1")],
        ("return acts[0]", "return acts[ -1]", "acts holds exactly one action (checked just above)"),
        ("late = [v for v in history if self.actions_[v] >= acts[0]]",
         "late = [v for v in history if self.actions_[v] >= acts[ -1]]", "acts holds exactly one action here"),
        ('f"values of earlier actions only (the plan is action {acts[0]})"',
         'f"values of earlier actions only (the plan is action {acts[ -1]})"', "acts holds exactly one action here"),
        ("f\"history: {', '.join(late)} belong(s) to action {acts[0]} or later; the history holds \"",
         "f\"history: {', '.join(late)} belong(s) to action {acts[ -1]} or later; the history holds \"",
         "acts holds exactly one action here"),
        ("fixed = tuple(sorted(v for v in states if v not in plan or self.actions_[v] != action))",
         "fixed = tuple(sorted(v for v in states if v not in plan and self.actions_[v] != action))",
         "the states are those of the plan (all of the current action, checked) and of the history (all of "
         "earlier actions, checked): not in the plan and of another action say the same"),
        ("if isinstance(advised[v], float) and isinstance(plan[v], float)}",
         "if isinstance(advised[v], float) or isinstance(plan[v], float)}",
         "a changed continuous variable's planned value is a float (parse_assignments) and so is its advised "
         "one (nearest_inside, the inventory's grid of a float step); a categorical's are both names"),
    ],
    "adapt": [
        ("p = prior.p_sim[g] if theta is None else float(_expit(matvec(design[g : g + 1], theta))[0])",
         "p = prior.p_sim[g] if theta is None else float(_expit(matvec(design[g : g + 2], theta))[0])",
         "[0] of the product reads row g whether one row or two are multiplied"),
        ("p = prior.p_sim[g] if theta is None else float(_expit(matvec(design[g : g + 1], theta))[0])",
         "p = prior.p_sim[g] if theta is None else float(_expit(matvec(design[g : g + 1], theta))[ -1])",
         "the product of one row has one element: [0] and [-1] are the same"),
        ("c = int(np.ravel_multi_index(idx, pr.shape)) if pr.parents else 0",
         "c = int(np.ravel_multi_index(idx, pr.shape)) if pr.parents else -1",
         "an outcome without parents has one configuration: index 0 and -1 are the same"),
        ("groups = np.nonzero(n > 0)[0]", "groups = np.nonzero(n > 0)[ -1]",
         "np.nonzero of a 1-D array is a tuple of one array: [0] and [-1] are the same"),
        *[("use = n > 0", f"use = n {m}", "rows with n = 0 add exact zeros to the objective, gradient and "
           "Hessian (0 times a finite number, and x + 0.0 is x)") for m in ("> -1", ">= 0")],
        ("kk[g] = nn[g] = 0.0", "kk[g] = nn[g] = -1.0",
         "the held-out configuration is left out of the fit by `use = n > 0` either way"),
        ("if fc <= f + 1e-12 or t < 1e-6:", "if fc <= f + 1e-12 or t <= 1e-6:",
         "t is a power of 2, never exactly 1e-6"),
        *[("done = abs(f - fc) < 1e-11 * max(1.0, abs(f)) or float(np.max(np.abs(t * step))) < 1e-9", m,
           "the stopping rule of a converged Newton iteration: it stops a step later or earlier, theta moving by "
           "less than 1e-10 (at most 1.4e-11 on 60 random fits); negligible rather than strictly equivalent")
          for m in ("done = abs(f - fc) <= 1e-11 * max(1.0, abs(f)) or float(np.max(np.abs(t * step))) < 1e-9",
                    "done = abs(f - fc) < 1e-11 * max(1.0, abs(f)) or float(np.max(np.abs(t * step))) <= 1e-9",
                    "done = abs(f + fc) < 1e-11 * max(1.0, abs(f)) or float(np.max(np.abs(t * step))) < 1e-9",
                    "done = abs(f - fc) < -0.99999999999 * max(1.0, abs(f)) or float(np.max(np.abs(t * step))) < 1e-9",
                    "done = abs(f - fc) < 1e-11 * max( 2.0, abs(f)) or float(np.max(np.abs(t * step))) < 1e-9",
                    "done = abs(f - fc) < 1e-11 / max(1.0, abs(f)) or float(np.max(np.abs(t * step))) < 1e-9",
                    "done = abs(f - fc) < 1e-11 * max(1.0, abs(f)) or float(np.max(np.abs(t / step))) < 1e-9",
                    "done = abs(f - fc) < 1e-11 * max(1.0, abs(f)) and float(np.max(np.abs(t * step))) < 1e-9",
                    "done = abs(f - fc) < 1e-11 * max(1.0, abs(f)) or float(np.max(np.abs(t * step))) < -0.999999999",
                    "done = abs(f - fc) < 1e-11 * max( 0.0, abs(f)) or float(np.max(np.abs(t * step))) < 1e-9")],
        ("break", "continue", "the stopping rule of a converged Newton iteration: it goes on to the cap, theta moving "
         "by less than 1e-10; negligible rather than strictly equivalent", "if done:"),
        ("if fc <= f + 1e-12 or t < 1e-6:", "if fc < f + 1e-12 or t < 1e-6:",
         "differs only when fc equals f + 1e-12 exactly"),
        ("return float(np.mean(d)) <= se + 1e-12", "return float(np.mean(d)) < se + 1e-12",
         "differs only when the mean difference equals se + 1e-12 exactly"),
        *[("def fit_recalibration(design: np.ndarray, k: np.ndarray, n: np.ndarray, l2: float, iterations: int = 50,",
           f"def fit_recalibration(design: np.ndarray, k: np.ndarray, n: np.ndarray, l2: float, iterations: int = {m},",
           "a cap: the fits stop by their own rule within 20 steps (the same bytes with a cap of 20 on 240 random and hard fits)")
          for m in (49, 51)],
    ],
    "ingest": [
        ("@dataclass(frozen=True)", "@dataclass(frozen=False)", "no code assigns to, or hashes, a RealTrial or a Sheet"),
        ("rec = read_recording(f, trajectories=False)", "rec = read_recording(f, trajectories=True)",
         "ingested_outcomes reads the trial records only: the trajectories read besides change no outcome"),
    ],
    "causal-cv": [
        *[('"sd": float(np.std(finite, ddof=1)) if len(finite) > 1 and len(finite) == len(values) else None,',
           f'"sd": float(np.std(finite, ddof=1)) if len(finite) {m} and len(finite) == len(values) else None,',
           "the spread is given only when every fold is finite (len(finite) == len(values)), and "
           "cross_validate refuses fewer than 2 folds: len(finite) >= 2 there") for m in ("> 0", ">= 1")],
    ],
    "causal-gs": [
        ("@dataclass(frozen=True)", "@dataclass(frozen=False)", "no code assigns to a Knowledge"),
        ("if x == y or x == knowledge.sink or x in out or (x, y) in forbidden:",
         "if x == y and x == knowledge.sink or x in out or (x, y) in forbidden:",
         "functional(y, y) is False: the marginal of one variable twice is 1-D, its sum a scalar, read as "
         "fewer than 2 states"),
        ("if functional(y, x) and x not in roots and nodes.index(x) > nodes.index(y):",
         "if functional(y, x) and x not in roots and nodes.index(x) >= nodes.index(y):",
         "x != y there, so the indices are never equal"),
        ("max_p = 0.0", "max_p = -1.0", "the empty subset is always tested first and every p is >= 0"),
        ("for size in range(len(cand) + 1):", "for size in range(len(cand) + 2):",
         "there is no subset of len(cand) + 1 of cand: the extra size tests nothing"),
        ("if e in und and (x, y) not in forbidden:", "if e in und or (x, y) not in forbidden:",
         "direct is called only on an edge in und (a rule's edge, a v-structure's arc not yet directed, an "
         "orient entry checked to be in und), never forbidden (forbidden arcs are directed before und is made)"),
        ("return False", "return True",
         "direct's last line: never reached (it is called only on undirected, unforbidden edges)",
         "return True"),
        ("if not (into(x, z) and into(y, z)):", "if not (into(x, z) or into(y, z)):",
         "an arc of a found v-structure stops pointing into z only by being directed z -> x: adding x -> z "
         "then closes a two-arc cycle, which the cycle check skips the same way"),
        *[("break", "continue",
           "after a Meek rule directs x -> y the edge has left und: the reverse direction's rules call direct "
           "on it, which does nothing", 'changed |= direct(x, y, "meek")')],
        ("state[n] = 2", "state[n] = 3", "check_acyclic reads only state == 1 (on the path) and membership"),
        ("(x, y) for i, x in enumerate(nodes) for y in nodes[i + 1 :]",
         "(x, y) for i, x in enumerate(nodes) for y in nodes[i + 0 :]",
         "the added pairs are (x, x), and no node is in its own blanket"),
    ],
    "runs": [
        *[('owner = json.loads(os.pread(fd, 4096, 0) or b"null")', f'owner = json.loads(os.pread(fd, {n}, 0) or b"null")',
           "the lock file holds one short JSON object ({\"pid\", \"host\"}, under 100 bytes): any read of a few KB reads it whole")
          for n in (4095, 4097)],
    ],
    "explain-robust": [
        ('p = params.model_copy(update={"cv": params.cv.model_copy(update={"folds": 0})})',
         'p = params.model_copy(update={"cv": params.cv.model_copy(update={"folds": 1})})',
         "encode_table counts `folds or 1` folds: 0 and 1 are the one fold"),
        *[("t[gi] = t[gi] * np.where(pg > 0, new_g / pg, 0.0)", f"t[gi] = t[gi] * np.where(pg > 0, new_g / pg, {v})",
           "where P(goal) is 0 the goal states hold 0, so any factor leaves them 0") for v in ("-1.0", "1.0")],
    ],
    "heldout": [
        ("acc = sim2real_accuracy([p[v[0]] for v in big], [float(y[v].mean()) for v in big]) if big else None",
         "acc = sim2real_accuracy([p[v[ -1]] for v in big], [float(y[v].mean()) for v in big]) if big else None",
         "every trial of a cell has the cell's P: its first and last trial give the same P"),
        ("codes = np.array(idx, dtype=np.int64).T if parents else np.zeros((len(trials), 0), dtype=np.int64)",
         "codes = np.array(idx, dtype=np.int64).T if parents else np.zeros((len(trials), 1), dtype=np.int64)",
         "without parents every trial is in the one cell either way (a column of zeros is one cell too), and P "
         "comes from the 0-d table, not from the codes"),
        ("idx.append([names.index(c[0]) if c is not None else -1 for c in col])",
         "idx.append([names.index(c[0]) if c is not None else - 2 for c in col])",
         "any negative code marks a missing value: -2 is left out as -1 is (`codes >= 0`)"),
    ],
    "explain-words": [
        ("return phrases[0]", "return phrases[ -1]", "the list has one phrase there: [0] and [-1] are the same"),
        ("up = order.index(was) > order.index(fix)", "up = order.index(was) >= order.index(fix)",
         "a changed variable's failed and solution states differ, so the indices are never equal"),
    ],
    "sim2real-bootstrap": [
        *[("boots = 1.0 - np.mean(np.abs(rates_a - rates_b), axis=1)", f"boots = {m}np.mean(np.abs(rates_a - rates_b), axis=1)",
           "the resampled figures enter only through their standard deviation, the same for c - x and c + x")
          for m in ("2.0 - ", "0.0 - ", "1.0 + ")],
        *[("resamples: int = 2000,", f"resamples: int = {r},", "every caller passes its resamples (params.yaml)")
          for r in (1999, 2001)],
        ("k = np.arange(ni + 1)", "k = np.arange(ni + 2)", "binom.pmf(n + 1, n, p) is 0: the added term is 0"),
        ("if p.size == 0:", "if p.size == -1:", "without the guard the mean of no losses is NaN, the same answer"),
        ("return np.clip(centre - half, 0.0, 1.0), np.clip(centre + half, 0.0, 1.0)",
         "return np.clip(centre - half, 0.0, 2.0), np.clip(centre + half, 0.0, 1.0)",
         "centre <= 1 and half >= 0: the lower end never exceeds 1"),
        *[("half = float(norm.ppf(0.5 + level / 2.0)) * float(np.std(boots, ddof=1))",
           f"half = float(norm.ppf(0.5 + level / 2.0)) * float(np.std(boots, ddof= {d}))",
           "not observable at the resample counts used: the sd changes by sqrt((R - 1) / (R - ddof)), "
           "0.025 % at R = 2000") for d in (0, 2)],
        ("if a.size == 0:", "if a.size == -1:", "without the guard the mean of no differences is NaN, the same answer"),
        ("return np.clip(centre - half, 0.0, 1.0), np.clip(centre + half, 0.0, 1.0)",
         "return np.clip(centre - half, 0.0, 1.0), np.clip(centre + half, -1.0, 1.0)",
         "centre >= 0 and half >= 0: the upper end is never below 0"),
    ],
    "prevent": [
        ("if n == 0 or resamples <= 0:", "if n == 0 or resamples <= -1:",
         "resamples = 0 draws nothing, so no resample has a planned failure: (None, None) either way"),
        ("@dataclass(frozen=True)", "@dataclass(frozen=False)", "no code assigns to an Episode"),
        *[("step = max(1, 2_000_000 // n)", f"step = max(1, {m} // n)",
           "the chunk size bounds memory only: Generator.integers drawn in chunks gives the same indices")
          for m in (1999999, 2000001)],
        ("step = max(1, 2_000_000 // n)", "step = max( 2, 2_000_000 // n)",
         "the chunk size bounds memory only (chunks of 2 resamples give the same indices)"),
        ("if n == 0 or resamples <= 0:", "if n == 0 or resamples < 0:",
         "resamples = 0 draws nothing, so no resample has a planned failure: (None, None) either way"),
        *[(f"{x} = sim.run_trial({v}, rng, record=False)", f"{x} = sim.run_trial({v}, rng, record=True)",
           "record keeps the trial's poses, which the experiment never reads: the same values and outcome")
          for x, v in (("res", "plan"), ("res", "new"))],
        ("continue", "break",
         "an action has no plan only when it was not attempted, and then no later action was: stopping "
         "and going on both end the loop with nothing more advised", "if not plan:"),
    ],
    "causal-discretize": [
        *[("return _PRINT_UNIT.get(self.unit, (1.0, self.unit))[1]", f"return _PRINT_UNIT.get(self.unit, ( {m}, self.unit))[1]",
           "printed_unit reads the unit of the pair, never its factor") for m in ("2.0", "0.0")],
        ("@dataclass(frozen=True)", "@dataclass(frozen=False)", "no code assigns to an Intervals"),
    ],
    "causal-citest": [
        ("g = max(g, 0.0)", "g = max(g, -1.0)",
         "G is >= 0 up to rounding (-1e-12): chdtrc(dof, x) is 1 for every x <= 0, so p is the same"),
        ("n_z = n_xz.sum(axis=0, keepdims=True)", "n_z = n_xz.sum(axis=0, keepdims=False)",
         "shape (1, qz) broadcasts against (rx, ry, qz) exactly as (1, 1, qz) does"),
        ("n_yz = t.sum(axis=0, keepdims=True)", "n_yz = t.sum(axis=0, keepdims=False)",
         "shape (ry, qz) broadcasts against (rx, ry, qz) exactly as (1, ry, qz) does"),
        ("@dataclass(frozen=True)", "@dataclass(frozen=False)", "no code assigns to a TestResult"),
        *[(_CITEST_RATIO, m, _CITEST_IGNORED) for m in (
            _CITEST_RATIO.replace("expected > 0", "expected > 1"),
            _CITEST_RATIO.replace("expected > 0", "expected > -1"),
            _CITEST_RATIO.replace("expected > 0", "expected >= 0"),
            _CITEST_RATIO.replace("expected, 1.0)", "expected, 2.0)"),
            _CITEST_RATIO.replace("expected, 1.0)", "expected, 0.0)"),
            _CITEST_RATIO.replace("1.0), 1.0)", "1.0), 2.0)"),
            _CITEST_RATIO.replace("1.0), 1.0)", "1.0), 0.0)"),
        )],
    ],
}


@dataclass
class Score:
    module: str
    mutants: int = 0
    killed: int = 0
    timeout: int = 0
    survived: int = 0
    equivalent: int = 0
    incompetent: int = 0
    seconds: float = 0.0
    survivors: list[str] = field(default_factory=list)

    @property
    def score(self) -> float | None:
        live = self.mutants - self.equivalent - self.incompetent
        return (self.killed + self.timeout) / live if live > 0 else None

    def line(self) -> str:
        s = "n/a" if self.score is None else f"{self.score:.3f}"
        return (f"{self.module}: {self.killed + self.timeout}/{self.mutants - self.equivalent - self.incompetent} killed "
                f"(score {s}; killed {self.killed}, timeout {self.timeout}, survived {self.survived}, "
                f"equivalent {self.equivalent}, incompetent {self.incompetent}) in {self.seconds:.0f} s")

    def as_dict(self) -> dict:
        return {"mutants": self.mutants, "killed": self.killed, "timeout": self.timeout, "survived": self.survived,
                "equivalent": self.equivalent, "incompetent": self.incompetent,
                "score": None if self.score is None else round(self.score, 4), "seconds": round(self.seconds, 1),
                "survivors": self.survivors}


def scratch_copy() -> Path:
    """The files git knows (tracked, or new and not ignored), copied to a temporary folder."""
    out = Path(tempfile.mkdtemp(prefix="whyfail-mutation-"))
    files = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                           check=True, capture_output=True).stdout.decode().split("\0")
    for f in files:
        src = ROOT / f
        if f and src.is_file():
            dst = out / f
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst)
    return out


def test_command(mod: Module) -> list[str]:
    cmd = [*PYTEST, *mod.tests]
    return cmd + (["-k", mod.select] if mod.select else [])


def run_tests(cmd: list[str], cwd: Path, timeout: float) -> tuple[str, str]:
    """('passed' | 'failed' | 'timeout', output tail)."""
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1", "DVC_NO_ANALYTICS": "1", "RERUN_ANALYTICS": "0",
           "MPLBACKEND": "Agg"}
    try:
        p = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout,
                           start_new_session=True)
    except subprocess.TimeoutExpired:
        return "timeout", ""
    return ("passed" if p.returncode == 0 else "failed"), (p.stdout + p.stderr)[-2000:]


def function_lines(path: Path, names: tuple[str, ...]) -> list[tuple[int, int]]:
    """Line spans (1-based, inclusive) of the top-level functions or classes `names` in
    `path`; `Class.method` names one method of a top-level class."""
    tree = ast.parse(path.read_text())
    found: dict[str, tuple[int, int]] = {}
    for n in tree.body:
        if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            found[n.name] = (n.lineno, n.end_lineno)
            if isinstance(n, ast.ClassDef):
                found.update({f"{n.name}.{m.name}": (m.lineno, m.end_lineno) for m in n.body
                              if isinstance(m, (ast.FunctionDef, ast.AsyncFunctionDef))})
    missing = set(names) - set(found)
    if missing:
        raise SystemExit(f"{path}: no top-level function, class or method {', '.join(sorted(missing))}")
    return [found[n] for n in names]


def run_python_module(name: str, mod: Module, work: Path) -> Score:
    """One module through cosmic-ray in the scratch copy `work`."""
    from cosmic_ray.work_db import WorkDB, use_db
    from cosmic_ray.work_item import WorkerOutcome, WorkResult

    score = Score(name)
    t0 = time.perf_counter()
    command = shlex.join(test_command(mod))
    # The baseline: the command exactly as cosmic-ray will run it (shlex-split) passes on the
    # unmutated code, or every mutant would count as killed.
    state, out = run_tests(shlex.split(command), work, mod.timeout * 3)
    if state != "passed":
        raise SystemExit(f"{name}: the tests fail before any mutation ({state}):\n{out}")
    cfg = work / f"mutation-{name}.toml"
    session = work / f"mutation-{name}.sqlite"
    cfg.write_text(
        "[cosmic-ray]\n"
        f"module-path = {json.dumps(mod.path)}\n"
        f"timeout = {mod.timeout}\n"
        "excluded-modules = []\n"
        f"test-command = {json.dumps(command)}\n"
        "\n[cosmic-ray.distributor]\nname = \"local\"\n"
    )
    subprocess.run([sys.executable, "-m", "cosmic_ray.cli", "init", str(cfg), str(session)], cwd=work, check=True)
    spans = function_lines(work / mod.path, mod.functions) if mod.functions else None
    # The entries of every module over the same file (sim2real-bootstrap's hold for sim2real).
    equivalent = {(e[0], e[1], e[3] if len(e) > 3 else None) for other, m in MODULES.items() if m.path == mod.path
                  for e in EQUIVALENT.get(other, [])}
    skip = []
    with use_db(str(session), WorkDB.Mode.open) as db:
        for item in db.work_items:
            m = item.mutations[0]
            line = m.start_pos[0]
            if not OPERATORS.match(m.operator_name) or (spans and not any(a <= line <= b for a, b in spans)):
                skip.append(item.job_id)
        db.set_multiple_results(skip, WorkResult(worker_outcome=WorkerOutcome.SKIPPED))
        score.mutants = db.num_work_items - len(skip)
    print(f"{name}: {score.mutants} mutants, tests: {' '.join(mod.tests)}", flush=True)
    subprocess.run([sys.executable, "-m", "cosmic_ray.cli", "exec", str(cfg), str(session)], cwd=work, check=True)
    skipped = set(skip)
    with use_db(str(session), WorkDB.Mode.open) as db:
        items = {i.job_id: i for i in db.work_items}
        for job_id, result in db.results:
            if job_id in skipped:
                continue
            m = items[job_id].mutations[0]
            where = f"{mod.path}:{m.start_pos[0]} {m.operator_name.removeprefix('core/')}#{m.occurrence}"
            if result.worker_outcome != WorkerOutcome.NORMAL:
                score.incompetent += 1
            elif result.test_outcome.value == "survived":
                lines = [l for l in (result.diff or "").splitlines() if l[:1] in "+-" and l[:3] not in ("+++", "---")]
                was = [l[1:].strip() for l in lines if l.startswith("-")]
                now = [l[1:].strip() for l in lines if l.startswith("+")]
                diff = (result.diff or "").splitlines()
                cut = next((i for i, l in enumerate(diff) if l.startswith("-") and not l.startswith("---")), 0)
                before = next((l[1:].strip() for l in reversed(diff[:cut]) if l.startswith(" ") and l.strip()), None)
                if len(was) == len(now) == 1 and ({(was[0], now[0], None), (was[0], now[0], before)} & equivalent):
                    score.equivalent += 1
                    continue
                score.survived += 1
                score.survivors.append(f"{where}: {' | '.join(lines)[:240]}")
            elif result.output == "timeout":
                score.timeout += 1
            else:
                score.killed += 1
    score.seconds = time.perf_counter() - t0
    return score


def word_mutants(spec_text: str) -> list[tuple[str, dict]]:
    """(label, mutated spec) for every up/down pair and every categorical name table."""
    spec = yaml.safe_load(spec_text)
    out = []
    for i, var in enumerate(spec["variables"]):
        words = var.get("words") or {}
        if words.get("up") and words.get("down"):
            m = yaml.safe_load(spec_text)
            w = m["variables"][i]["words"]
            w["up"], w["down"] = w["down"], w["up"]
            out.append((f"{var['name']} up<->down", m))
        names = words.get("names") or {}
        if len(names) >= 2:
            a, b = list(names)[:2]
            m = yaml.safe_load(spec_text)
            n = m["variables"][i]["words"]["names"]
            n[a], n[b] = n[b], n[a]
            out.append((f"{var['name']} names {a}<->{b}", m))
    return out


def run_word_tables(name: str, mod: Module, work: Path) -> Score:
    """Swap each pair of words in each task spec in turn, run the word tests, restore."""
    score = Score(name)
    t0 = time.perf_counter()
    cmd = test_command(mod)
    state, out = run_tests(cmd, work, mod.timeout)
    if state != "passed":
        raise SystemExit(f"{name}: the word tests fail before any mutation ({state}):\n{out}")
    for spec_path in sorted(work.glob(mod.path)):
        text = spec_path.read_text()
        for label, mutated in word_mutants(text):
            spec_path.write_text(yaml.safe_dump(mutated, sort_keys=False))
            try:
                state, _ = run_tests(cmd, work, mod.timeout)
            finally:
                spec_path.write_text(text)
            score.mutants += 1
            where = f"{spec_path.relative_to(work)} {label}"
            if state == "passed":
                score.survived += 1
                score.survivors.append(where)
            elif state == "timeout":
                score.timeout += 1
            else:
                score.killed += 1
            print(f"  {where}: {'survived' if state == 'passed' else 'killed' if state == 'failed' else state}", flush=True)
    score.seconds = time.perf_counter() - t0
    return score


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--module", action="append", choices=sorted(MODULES), help="a module to mutate (repeatable)")
    ap.add_argument("--all", action="store_true", help="every module, in MODULES order")
    ap.add_argument("--list", action="store_true", help="print the modules and their tests")
    ap.add_argument("--keep", action="store_true", help="keep the scratch copy (its cosmic-ray sessions)")
    args = ap.parse_args(argv)
    if args.list:
        for name, mod in MODULES.items():
            scope = f" [{', '.join(mod.functions)}]" if mod.functions else ""
            print(f"{name}: {mod.path}{scope} <- {' '.join(mod.tests)} (timeout {mod.timeout:.0f} s)")
        return 0
    names = list(MODULES) if args.all else (args.module or [])
    if not names:
        ap.error("give --module NAME, --all or --list")
    # A SIGTERM unwinds like Ctrl-C: the running test process is killed, the copy removed.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    work = scratch_copy()
    scores = []
    try:
        for name in names:
            mod = MODULES[name]
            run = run_word_tables if mod.path.endswith(".yaml") else run_python_module
            s = run(name, mod, work)
            scores.append(s)
            print(s.line(), flush=True)
            for line in s.survivors:
                print(f"  survived: {line}")
    finally:
        if args.keep:
            print(f"scratch copy: {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)
    print(json.dumps({"mutation": {s.module: s.as_dict() for s in scores}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
