"""Closed loop (beyond the paper): would the explanation have prevented the failure?

For a seeded sample of failed simulated trials that have a solution, the trial is simulated
again with the changed variables moved into the solution's intervals and everything else
unchanged: the same sampled values, and the same trial random stream for the release
perturbation (`trial_rng(seed, k)`, advanced past the value draws exactly as the simulate
stage does). Two placements of a changed continuous variable are tried: the interval's
midpoint, and a value drawn uniformly inside it (per-trial stream of the closed loop's seed).
A replay of the unchanged trial checks that the re-simulation reproduces the failure.

Measured variables are set through the sampled knob the scene derives them from (the spec's
`knob` of each measured variable, `TaskSpec.measured_knobs`): the scene's inverse maps a
target interval of a measured variable to an interval of the knob, and several measured
variables of one knob to the intersection. When that is empty for the selector's category
and the selector is actionable, its other categories are tried in spec order (the paper's
reading of "too small and too high" as "take a bowl instead").
"""

from __future__ import annotations

import json
import logging
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from pipeline import schema
from pipeline.tasks import TaskSpec, sample_values, trial_rng

log = logging.getLogger(__name__)

PLACEMENTS = ("midpoint", "draw")
# realize() also takes "nearest": the point nearest to the trial's value, `margin` inside
# (the Advisor's rule, pipeline.explain.query.nearest_inside); not one of the closed loop's PLACEMENTS.
_ALL_PLACEMENTS = (*PLACEMENTS, "nearest")
# Second spawn-key element of the closed loop's per-trial stream (value draws inside intervals).
_DRAW_STREAM = 5

_TRIAL_NUMBER = re.compile(r"-(\d+)$")


def _unrecorded(x: Any) -> bool:
    return x is None or (isinstance(x, float) and x != x)


def trial_number(trial_id: str) -> int:
    """k of a simulated trial id ``<task>-<profile>-s<seed>-<k:07d>``."""
    m = _TRIAL_NUMBER.search(str(trial_id))
    if not m:
        raise ValueError(f"trial id {trial_id!r} does not end in a trial number")
    return int(m.group(1))


def _interval_index(intervals, label: str) -> int:
    return list(intervals.labels).index(label)


def realize(
    spec: TaskSpec,
    intervals: Mapping[str, Any],
    values: Mapping[str, Any],
    solution: Mapping[str, str],
    changed: Sequence[str],
    placement: str,
    rng: np.random.Generator | None,
    scene_module: Any = None,
    margin: float = 0.1,
    exact: Mapping[str, float] | None = None,
) -> dict[str, Any] | None:
    """The sampled values of the trial with `changed` moved into the solution's states.

    `exact`: measured variables to realize at these values rather than placed in their
    intervals (a lab's object: its exact size); the knob is set from the first of them in
    the spec's order (within the knob's physical range), and the others follow the scene's
    shape (a lab's object of other proportions keeps the first variable's value, not the others').
    Returns None when the solution cannot be realized in the scene (no knob value puts every
    changed measured variable in its interval for any allowed type).
    """
    if placement not in _ALL_PLACEMENTS:
        raise ValueError(f"placement {placement!r} not in {_ALL_PLACEMENTS}")

    def place(lo: float, hi: float, x: float) -> float:
        if placement == "nearest":
            from pipeline.explain.query import nearest_inside

            return nearest_inside(x, lo, hi, margin)
        return (lo + hi) / 2 if placement == "midpoint" else float(rng.uniform(lo, hi))

    out = {v.name: values[v.name] for v in spec.sampled_variables}
    measured: dict[str, tuple[float, float]] = {}
    for name in changed:
        var = spec.variable(name)
        target = solution[name]
        if not var.is_continuous:
            if var.is_measured:
                log.debug("%s is measured and categorical: not settable, left to follow its causes", name)
                continue
            out[name] = target
            continue
        lo, hi = intervals[name].bounds(_interval_index(intervals[name], target))
        if var.is_measured:
            measured[name] = (lo, hi)
        else:
            out[name] = place(lo, hi, float(values[name]))
    if not measured:
        return out
    # Measured variable -> (sampled knob, variable selecting the inverse, inverse function of
    # the scene module: (selector value, target) -> knob value, increasing in the target).
    table = spec.measured_knobs
    knobs = {table[n][0] for n in measured if n in table}
    if len(knobs) != 1 or any(n not in table for n in measured):
        return None
    knob = knobs.pop()
    selector = table[next(iter(measured))][1]
    sel_var = spec.variable(selector)
    first = out[selector]
    choices = [first]
    if selector not in changed and sel_var.actionable:
        choices += [c for c in sel_var.categories if c != first]
    knob_range = spec.variable(knob).physical_range or (-np.inf, np.inf)
    for sel in choices:
        lo, hi = knob_range
        for name, (a, b) in measured.items():
            inverse = getattr(scene_module, table[name][2])
            lo = max(lo, inverse(sel, a))
            hi = min(hi, inverse(sel, b))
        if lo < hi:
            out[selector] = sel
            pinned = [v.name for v in spec.variables if v.name in measured and exact and v.name in exact]
            if pinned:
                # The scene's objects of one type are scaled copies of one shape: the knob
                # gives the first variable its exact value, the others follow the shape.
                at = getattr(scene_module, table[pinned[0]][2])(sel, float(exact[pinned[0]]))
                out[knob] = float(min(max(at, knob_range[0]), knob_range[1]))
            else:
                out[knob] = place(lo, hi, float(values[knob]))
            return out
    return None


@dataclass(frozen=True)
class LoopTrial:
    """One re-simulated failure."""

    trial_id: str
    # Outcome of the unchanged trial replayed (should be a failure again).
    replay_success: bool
    # placement -> success after the change (None: the solution could not be realized).
    success: dict[str, bool | None]


def _physics_for(row: Mapping[str, Any], task: str):
    """The physics the trial ran with: a family run's trial its own recorded draw
    (physics_variant and physics_<field> columns), else its recording's run params, else its
    named profile."""
    from pipeline.errors import RecordingError
    from pipeline.recording.reader import read_metadata
    from pipeline.sim import PhysicsProfile, resolve_family, resolve_profile

    variant = row.get(schema.PHYSICS_VARIANT)
    if isinstance(variant, str) and variant:
        return resolve_family(str(row.get("profile") or "family"), task).physics_of(dict(row))

    rec = row.get(schema.RECORDING_COLUMN[0])
    if rec and Path(rec).exists():
        try:
            meta = read_metadata(rec).get(schema.RUN_METADATA, {})
            params = meta.get("params")
            params = json.loads(params) if isinstance(params, str) else params
            if params and "physics" in params:
                return PhysicsProfile(**params["physics"])
        except (RecordingError, ValueError, TypeError) as e:  # fall back to the named profile, said in the log
            log.warning("%s: cannot read its physics (%s); using profile %r", rec, e, row.get("profile"))
    return resolve_profile(str(row.get("profile") or "default"), task)


def run_closed_loop(
    spec: TaskSpec,
    intervals: Mapping[str, Any],
    trials: Sequence[Mapping[str, Any]],
    records: Sequence[Mapping[str, Any]],
    sample_size: int,
    seed: int,
) -> tuple[dict[str, Any], list[LoopTrial]]:
    """Re-simulate a seeded sample of the explained simulated failures.

    `trials` are rows of the trials table (every variable, trial_id, seed, profile,
    recording) and `records` their explanation records, matched by trial_id. Returns the
    task's metrics (shares of the sample that now succeed, per placement) and the trials.
    """
    from pipeline.sim import Simulator
    from pipeline.sim.simulator import load_scene_module

    by_id = {str(t["trial_id"]): t for t in trials}
    candidates = sorted(
        str(r["trial_id"]) for r in records if r["found"] and r.get("source") == "sim" and str(r["trial_id"]) in by_id
    )
    rec_by_id = {str(r["trial_id"]): r for r in records}
    rng = np.random.default_rng(seed)
    n = min(sample_size, len(candidates))
    picked = sorted(rng.choice(len(candidates), size=n, replace=False).tolist()) if n else []
    scene_module = load_scene_module(spec.scene)
    done: list[LoopTrial] = []
    sims: dict[Any, Any] = {}
    try:
        for i in picked:
            tid = candidates[i]
            row, rec = by_id[tid], rec_by_id[tid]
            physics = _physics_for(row, spec.name)
            key = physics.model_dump_json()
            if key not in sims:
                sims[key] = Simulator(spec, physics)
            sim = sims[key]
            k, run_seed = trial_number(tid), int(row["seed"])

            def simulate(values: Mapping[str, Any]) -> bool:
                trng = trial_rng(run_seed, k)
                plan = sample_values(spec, trng)  # advance past the value draws, as the simulate stage
                # A value not recorded (an action that was not attempted) is the trial's own draw.
                res = sim.run_trial({n: plan[n] if _unrecorded(x) else x for n, x in values.items()}, trng, record=False)
                return bool(res.outcome) in set(spec.outcome.goal)

            sampled = {v.name: row[v.name] for v in spec.sampled_variables}
            replay = simulate(sampled)
            draw_rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(k, _DRAW_STREAM)))
            success: dict[str, bool | None] = {}
            for placement in PLACEMENTS:
                new = realize(
                    spec, intervals, row, rec["solution_intervals"], rec["changed"], placement, draw_rng, scene_module
                )
                success[placement] = None if new is None else simulate(new)
            done.append(LoopTrial(tid, replay, success))
    finally:
        for s in sims.values():
            s.close()
    return prevention_metrics(len(candidates), done), done


def prevention_metrics(explained: int, done: Sequence[LoopTrial]) -> dict[str, Any]:
    """Shares of the re-simulated failures that succeed after the change, per placement."""
    n = len(done)
    out: dict[str, Any] = {
        "explained_sim_failures": explained,
        "sampled": n,
        "replay_reproduces_failure": (sum(not t.replay_success for t in done) / n) if n else None,
    }
    for placement in PLACEMENTS:
        ok = sum(bool(t.success[placement]) for t in done)
        out[f"prevented_{placement}"] = ok / n if n else None
        out[f"unrealizable_{placement}"] = sum(t.success[placement] is None for t in done)
    return out
