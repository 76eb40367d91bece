"""Explanation validity, measured: does the change an explanation names fix its failure?

For a seeded sample of explained failures, the explanation's change is applied to the trial
(each changed variable moved to the midpoint of the solution's interval, measured ones through
their knob: `closed_loop.realize`) and the trial is simulated again with the same random
numbers (its own stream `trial_rng(seed, k)`, advanced past the value draws exactly as the
simulate stage draws them; a value the trial did not record, an action not attempted, is its
own draw). Figures:

  share      the share of the re-simulated failures in which the failed action succeeds
             (a sequence task: that action's own outcome; else the task's outcome);
  per action the same per failed action (a sequence task);
  blamed     explanations that change an earlier action than the one that failed, and the
             share of them in which every such earlier action still succeeded (its cube stayed
             on top) in the same re-simulation.

Physics: `default` re-runs failed trials of the table that ran in the default profile (the
trials the model was learned from: the figure is measured on the cases it was learned on);
another profile (`reality-gap`) draws fresh plans from the task's sampling (seeded), runs
them in that profile, explains their failures with the same model and re-runs them there
with the change: physics the model never saw.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from pipeline.tasks import ACTION_SUCCESS, TaskSpec, sample_values, trial_rng

log = logging.getLogger(__name__)

DEFINITION = ("share of explained failures whose change, applied to the trial and re-simulated with the same "
              "random numbers, succeeds (the failed action's own outcome)")
# Spawn-key tail of a profile's fresh plans (so they never repeat a training trial's stream).
_FRESH_STREAM = 11


@dataclass(frozen=True)
class Case:
    """One explained failure to re-simulate."""

    trial_id: str
    # The failed action (0 for a task without actions).
    action: int
    # The trial's run seed and number: its stream is trial_rng(seed, k).
    seed: int
    k: int
    # The trial's sampled values (None where not recorded) and the explanation's change.
    values: dict[str, Any]
    solution: dict[str, str]
    changed: tuple[str, ...]


@dataclass(frozen=True)
class Rerun:
    """A case re-simulated with its change."""

    case: Case
    # The failed action succeeded; None: the change cannot be realized in the scene.
    success: bool | None
    # Every earlier action the explanation blames succeeded (None: it blames none).
    earlier_stayed: bool | None


def action_succeeded(spec: TaskSpec, values: Mapping[str, Any], outcome: Any, action: int) -> bool:
    """Whether action `action` succeeded in a run (its outcome variable), or the task did
    (action 0, or an action whose outcome is the task's)."""
    if action and spec.actions:
        name = spec.action(action).outcome
        if values.get(name) is not None:
            return values[name] == ACTION_SUCCESS
    return bool(outcome) in set(spec.outcome.goal)


def blamed_actions(spec: TaskSpec, case: Case) -> list[int]:
    """The earlier actions whose variables the explanation changes."""
    acts = {spec.variable(v).action for v in case.changed}
    return sorted(a for a in acts if a and case.action and a < case.action)


def failed_action_of(spec: TaskSpec, record: Mapping[str, Any]) -> int:
    """The action an explanation record is about (0 for a task without actions)."""
    if not spec.actions:
        return 0
    from pipeline.explain.actions import action_of_record

    return int(action_of_record(spec, record.get("intervals")) or 0)


def sample_cases(spec: TaskSpec, rows: Mapping[str, Mapping[str, Any]], records: Iterable[Mapping[str, Any]],
                 per_action: int, seed: int) -> list[Case]:
    """A seeded sample of up to `per_action` explained failures per failed action (records
    with a solution whose trial is in `rows`: trial_id -> row of the trials table), in
    trial order."""
    from pipeline.explain.closed_loop import trial_number

    by_action: dict[int, list[tuple[str, Mapping[str, Any]]]] = {}
    for r in records:
        tid = str(r.get("trial_id"))
        if r.get("found") and tid in rows and _rerunnable(rows[tid], tid):
            by_action.setdefault(failed_action_of(spec, r), []).append((tid, r))
    rng = np.random.default_rng(seed)
    out = []
    for action in sorted(by_action):
        pool = sorted(by_action[action], key=lambda x: x[0])
        n = min(per_action, len(pool))
        for i in sorted(rng.choice(len(pool), size=n, replace=False).tolist()) if n else []:
            tid, r = pool[i]
            row = rows[tid]
            out.append(Case(tid, action, int(row["seed"]), trial_number(tid),
                            {v.name: _clean(row.get(v.name)) for v in spec.sampled_variables},
                            dict(r["solution_intervals"]), tuple(r["changed"])))
    return out


def _rerunnable(row: Mapping[str, Any], trial_id: str) -> bool:
    """Whether a table row says how to run its trial again: its run seed and a trial id
    ending in its number (a simulated trial of the simulate stage)."""
    from pipeline.explain.closed_loop import trial_number

    if _clean(row.get("seed")) is None:
        return False
    try:
        trial_number(trial_id)
    except ValueError:
        return False
    return True


def _clean(x: Any) -> Any:
    if x is None or (isinstance(x, float) and x != x):
        return None
    return x.item() if hasattr(x, "item") else x


def rerun(sim, spec: TaskSpec, intervals, case: Case, scene_module) -> Rerun:
    """Re-simulate `case` with its change (midpoints of the solution's intervals) and the
    trial's own random numbers."""
    from pipeline.explain.closed_loop import realize

    drawn = sample_values(spec, trial_rng(case.seed, case.k))
    base = {n: drawn[n] if x is None else x for n, x in case.values.items()}
    new = realize(spec, intervals, base, case.solution, case.changed, "midpoint", None, scene_module)
    if new is None:
        return Rerun(case, None, None)
    rng = trial_rng(case.seed, case.k)
    sample_values(spec, rng)  # advance past the value draws, as the simulate stage
    res = sim.run_trial(new, rng, record=False)
    ok = action_succeeded(spec, res.values, res.outcome, case.action)
    blamed = blamed_actions(spec, case)
    stayed = all(action_succeeded(spec, res.values, res.outcome, a) for a in blamed) if blamed else None
    return Rerun(case, ok, stayed)


def fresh_failures(sim, spec: TaskSpec, plans: int, seed: int) -> tuple[list[dict[str, Any]], int]:
    """`plans` fresh plans drawn from the task's sampling (stream (seed, k, _FRESH_STREAM)),
    run on `sim`: the failed ones as trials-table rows (trial ids `<task>-fresh-s<seed>-<k>`),
    and how many were run."""
    goal = set(spec.outcome.goal)
    rows = []
    for k in range(plans):
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(k, _FRESH_STREAM)))
        values = sample_values(spec, rng)
        res = sim.run_trial(values, rng, record=False)
        if bool(res.outcome) not in goal:
            rows.append({**res.values, spec.outcome.name: bool(res.outcome), "trial_id": f"{spec.name}-fresh-s{seed}-{k:07d}",
                         "source": "sim", "robot": None, "seed": seed, "_k": k})
    return rows, plans


def rerun_fresh(sim, spec: TaskSpec, intervals, row: Mapping[str, Any], record: Mapping[str, Any], scene_module) -> Rerun:
    """Re-simulate a fresh plan's failure (`fresh_failures`) with its explanation's change."""
    from pipeline.explain.closed_loop import realize

    k, seed = int(row["_k"]), int(row["seed"])
    case = Case(str(row["trial_id"]), failed_action_of(spec, record), seed, k,
                {v.name: _clean(row.get(v.name)) for v in spec.sampled_variables},
                dict(record["solution_intervals"]), tuple(record["changed"]))
    stream = lambda: np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(k, _FRESH_STREAM)))  # noqa: E731
    drawn = sample_values(spec, stream())
    base = {n: drawn[n] if x is None else x for n, x in case.values.items()}
    new = realize(spec, intervals, base, case.solution, case.changed, "midpoint", None, scene_module)
    if new is None:
        return Rerun(case, None, None)
    rng = stream()
    sample_values(spec, rng)
    res = sim.run_trial(new, rng, record=False)
    blamed = blamed_actions(spec, case)
    return Rerun(case, action_succeeded(spec, res.values, res.outcome, case.action),
                 all(action_succeeded(spec, res.values, res.outcome, a) for a in blamed) if blamed else None)


def validity_figures(spec: TaskSpec, reruns: Sequence[Rerun], explained: Mapping[int, int]) -> dict[str, Any]:
    """The figures of one physics profile (module docstring); `explained`: explained
    failures per action in the population the sample was drawn from."""

    def block(rs: Sequence[Rerun]) -> dict[str, Any]:
        done = [r for r in rs if r.success is not None]
        ok = sum(bool(r.success) for r in done)
        out = {"sampled": len(rs), "unrealizable": len(rs) - len(done), "succeed": ok,
               "share": round(ok / len(done), 6) if done else None}
        if spec.actions:  # only a sequence task can blame an earlier action
            blamed = [r for r in done if r.earlier_stayed is not None]
            stayed = sum(bool(r.earlier_stayed) for r in blamed)
            out.update(blame_earlier=len(blamed), earlier_stayed=stayed,
                       earlier_stayed_share=round(stayed / len(blamed), 6) if blamed else None)
        return out

    out = {"explained": int(sum(explained.values())), **block(reruns)}
    if spec.actions:
        out["by_action"] = {str(a.index): {"explained": int(explained.get(a.index, 0)),
                                           **block([r for r in reruns if r.case.action == a.index])}
                            for a in spec.actions}
    return out


def measure_validity(model, settings, failed, records: Sequence[Mapping[str, Any]], per_action: int, plans: int,
                     seed: int, profiles: Sequence[str]) -> dict[str, Any]:
    """The validity figures of one task per physics profile (module docstring): `failed` is
    the failed trials of the table, `records` their explanations (trial_id, found,
    intervals, solution_intervals, changed)."""
    import pandas as pd

    from pipeline import schema
    from pipeline.explain.batch import explain_failures
    from pipeline.explain.closed_loop import _physics_for
    from pipeline.explain.search import Explainer
    from pipeline.sim import Simulator, resolve_profile
    from pipeline.sim.simulator import load_scene_module

    spec = model.spec
    scene_module = load_scene_module(spec.scene)
    out: dict[str, Any] = {"definition": DEFINITION, "placement": "midpoint", "per_action": per_action,
                           "seed": seed, "profiles": {}}
    for profile in profiles:
        with Simulator(spec, resolve_profile(profile, spec.name)) as sim:
            if profile == "default":
                sim_rows = failed[(failed["source"] == "sim")]
                family = schema.PHYSICS_VARIANT in sim_rows and sim_rows[schema.PHYSICS_VARIANT].notna().any()
                if "profile" in sim_rows and not family:
                    sim_rows = sim_rows[sim_rows["profile"].fillna("default") == "default"]
                rows = {str(r["trial_id"]): r for r in sim_rows.to_dict("records")}
                recs = [r for r in records if str(r.get("trial_id")) in rows]
                cases = sample_cases(spec, rows, recs, per_action, seed)
                reruns = []
                for c in cases:
                    if family:  # a family run's trial reruns in its own recorded physics
                        sim.set_physics(_physics_for(rows[c.trial_id], spec.name))
                    reruns.append(rerun(sim, spec, model.intervals, c, scene_module))
                entry = {"cases": "failed trials of the table (the model was learned on them)"
                         + (", each in its own recorded physics" if family else "")}
            else:
                fresh, n = fresh_failures(sim, spec, plans, seed)
                frame = pd.DataFrame(fresh)
                ex = Explainer(model, settings)
                recs = list(explain_failures(ex, frame, trees="none")) if len(frame) else []
                by_id = {str(r["trial_id"]): r for r in fresh}
                rng = np.random.default_rng(seed)
                chosen = []
                for action in sorted({failed_action_of(spec, r) for r in recs if r["found"]}):
                    pool = [r for r in recs if r["found"] and failed_action_of(spec, r) == action]
                    m = min(per_action, len(pool))
                    chosen += [pool[i] for i in sorted(rng.choice(len(pool), size=m, replace=False).tolist())]
                reruns = [rerun_fresh(sim, spec, model.intervals, by_id[str(r["trial_id"])], r, scene_module) for r in chosen]
                entry = {"cases": f"{n} fresh plans run in {profile} physics (the model never saw it)",
                         "failures": len(fresh)}
        explained: dict[int, int] = {}
        for r in recs:
            if r.get("found"):
                a = failed_action_of(spec, r)
                explained[a] = explained.get(a, 0) + 1
        entry.update(validity_figures(spec, reruns, explained))
        out["profiles"][profile] = entry
        log.info("%s: explanation validity in %s physics: %s of %s re-simulated failures succeed", spec.name, profile,
                 entry["succeed"], entry["sampled"] - entry["unrealizable"])
    return out
