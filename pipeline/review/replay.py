"""The reviewed trials re-simulated to rest in pybullet (and their fixes), and what the
replays tell: the body that moved, the actions' release and decision times."""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Sequence

import numpy as np

from pipeline.review.content import Replay, Review, TrialReview, _each, _present, action_bodies, release_index
from pipeline.tasks import ACTION_SUCCESS, TaskSpec
from pipeline.trajectory import Trajectory


def trial_number(trial_id: str) -> int | None:
    """k of a simulated trial id ``<task>-<profile>-s<seed>-<k:07d>`` (None if it has none)."""
    from pipeline.explain.closed_loop import trial_number as number

    try:
        return number(trial_id)
    except ValueError:
        return None


def with_replays(review: Review, rate_hz: float, physics_for=None, progress=None) -> Review:
    """The review with every simulated trial re-simulated in pybullet to rest, recording at
    `rate_hz`, from its row (sampled values, seed, physics of its recording or profile): the
    trial as run (its outcome checked against the recorded one) and, when the explanation has a
    solution, the corrected trial (the changed variables at their solution intervals' midpoints,
    measured ones through their knobs, as the closed loop does) with the same random stream.

    Deterministic: the same inputs give the same poses. Real trials and trials without a
    row, seed or trial number are left as they are. `physics_for(row, task)` defaults to the
    closed loop's (the run's physics from the recording, else the named profile).
    `progress(1)` is called as each trial is done (re-simulated or left as it is).
    """
    from pipeline.explain import closed_loop
    from pipeline.sim import Simulator
    from pipeline.sim.simulator import load_scene_module
    from pipeline.tasks import sample_values, trial_rng

    spec = review.spec
    physics_for = physics_for or closed_loop._physics_for
    scene_module = None
    sims: dict[str, Any] = {}
    out = []
    try:
        for t in _each(review.trials, progress):
            row, k = t.row, trial_number(t.trial_id)
            if t.source != "sim" or row is None or k is None or not _present(row.get("seed")):
                out.append(t)
                continue
            # The trial's own draws (the simulate stage's stream): they fill the values of
            # actions that were not attempted (null in the row), which a fix may reach.
            drawn = sample_values(spec, trial_rng(int(row["seed"]), k))
            if any(v.name not in drawn and (v.name not in row or not _present(row[v.name])) for v in spec.sampled_variables):
                out.append(t)
                continue
            physics = physics_for(row, spec.name)
            key = physics.model_dump_json()
            if key not in sims:
                sims[key] = Simulator(spec, physics, record_hz=rate_hz, early_exit=False)
            sim = sims[key]
            seed = int(row["seed"])

            def run(values: Mapping[str, Any]):
                rng = trial_rng(seed, k)
                sample_values(spec, rng)  # past the value draws, as the simulate stage
                return sim.run_trial(dict(values), rng, record=True)

            sampled = {v.name: row[v.name] if v.name in row and _present(row[v.name]) else drawn[v.name]
                       for v in spec.sampled_variables}
            res = run(sampled)
            recorded = row.get(spec.outcome.name)
            decided = float(row["sim_seconds"]) if _present(row.get("sim_seconds")) else None
            replay = Replay(
                res.trajectory, bool(res.outcome), sampled, decided,
                None if recorded is None else bool(res.outcome) == bool(recorded),
                tuple(res.action_end_seconds), tuple(res.values.get(a.outcome) for a in spec.actions),
            )
            fix = None
            e = t.explanation or {}
            if e.get("found") and e.get("changed") and e.get("solution_intervals"):
                if scene_module is None:
                    scene_module = load_scene_module(spec.scene)
                try:
                    new = closed_loop.realize(
                        spec, review.intervals, {**row, **sampled}, e["solution_intervals"], e["changed"], "midpoint",
                        np.random.default_rng(0), scene_module,
                    )
                except (KeyError, ValueError):  # an interval the model does not know
                    new = None
                if new is not None:
                    fr = run(new)
                    fix = Replay(fr.trajectory, bool(fr.outcome), new, action_ends=tuple(fr.action_end_seconds),
                                 action_outcomes=tuple(fr.values.get(a.outcome) for a in spec.actions))
            out.append(dataclasses.replace(t, replay=replay, fix=fix))
    finally:
        for s in sims.values():
            s.close()
    return dataclasses.replace(review, trials=tuple(out))


def moving_body(traj: Trajectory) -> int:
    """Index of the body that moves most (largest range of height) in a trajectory."""
    z = np.asarray(traj.positions)[:, :, 2]
    return int(np.argmax(z.max(axis=1) - z.min(axis=1))) if len(traj) else 0


# A body farther than this from the scene's origin (m, horizontally) is parked off the scene,
# waiting for its action (the tower's cubes before their release), not part of the failure.
PARKED_M = 1.0


def failed_action(spec: TaskSpec, outcomes: Sequence[Any]) -> int | None:
    """The index of the first action whose outcome state is not a success (None: no action
    failed, or the task has no actions)."""
    for a, state in zip(spec.actions, outcomes):
        if state is not None and str(state) != ACTION_SUCCESS:
            return a.index
    return None


def failing_body(spec: TaskSpec, traj: Trajectory, ends: Sequence[float] = (), outcomes: Sequence[Any] = ()) -> tuple[int, int]:
    """(body index, index of its first pose) of the body a failure is about: of a multi-action
    task, the body its first failed action released (the geometry's ACTION_BODIES), from that
    release on; else the body whose height ranges most while on the scene (a body parked off
    it, farther than PARKED_M, is left out), from the first pose."""
    bodies = action_bodies(spec)
    action = failed_action(spec, outcomes)
    name = bodies.get(action) if action is not None else None
    if name is not None and name in traj.bodies:
        return traj.bodies.index(name), release_index(traj, ends, action)
    if len(traj) == 0:
        return 0, 0
    pos = np.asarray(traj.positions, dtype=float)
    on_scene = np.hypot(pos[:, :, 0], pos[:, :, 1]) <= PARKED_M
    span = [float(np.ptp(pos[i, on_scene[i], 2])) if on_scene[i].any() else -1.0 for i in range(len(traj.bodies))]
    b = int(np.argmax(span))
    return b, int(np.argmax(on_scene[b])) if span[b] >= 0 else 0


def trial_failing_body(spec: TaskSpec, trial: TrialReview) -> tuple[Trajectory, int, int] | None:
    """(trajectory shown, body index, first pose) of `failing_body` for a reviewed trial: its
    re-simulation (the actions' end times and outcomes from it), else its recorded trajectory
    (the outcomes from its values); None without either."""
    r = trial.replay
    if r is not None:
        traj, ends, outcomes = r.trajectory, r.action_ends, r.action_outcomes
    elif trial.trajectory is not None:
        traj, ends = trial.trajectory, ()
        outcomes = tuple(trial.values.get(a.outcome) for a in spec.actions)
    else:
        return None
    if len(traj) == 0:
        return None
    b, k = failing_body(spec, traj, ends, outcomes)
    return traj, b, k


def action_events(spec: TaskSpec, replay: Replay) -> list[tuple[float, str, str, int, Any]]:
    """(time s, kind "released"/"decided", text, action index, outcome state) of every action of
    a multi-action trial's replay, in time order: action i is released when action i-1 ends
    (action 1 at 0 s), and its outcome is decided when it ends."""
    out = []
    start = 0.0
    for a, end, state in zip(spec.actions, replay.action_ends, replay.action_outcomes):
        what = a.words or f"action {a.index}"
        out.append((start, "released", f"action {a.index}: {what} released", a.index, None))
        try:
            said = spec.variable(a.outcome).words.names.get(str(state), str(state))
        except (KeyError, ValueError, AttributeError):
            said = str(state)
        out.append((float(end), "decided", f"action {a.index}: {what} {said} ({a.outcome} = {state}, {end:.2f} s)", a.index, state))
        start = float(end)
    return out

