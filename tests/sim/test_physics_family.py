"""Physics families: per-trial draws from their own stream, recorded with the trial, the same
whatever the chunking; the variants change the physics they claim to; bad ranges refused.
Real pybullet, real MCAP and Parquet, small counts."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml

from pipeline import schema
from pipeline.cli import main
from pipeline.cli.simulate import provenance
from pipeline.errors import ParamsError
from pipeline.recording.reader import read_recording
from pipeline.seeding import PHYSICS_STREAM, physics_rng, trial_rng
from pipeline.sim import Family, PhysicsProfile, Simulator, Variant, resolve_family
from pipeline.sim.physics import catalogue, check_spread, make_variant
from pipeline.simulate import close_simulator, make_plan, run_simulation
from pipeline.tables import ParquetSink, find_recordings, tabulate
from pipeline.tasks import load_task, sample_values
from pipeline.tasks.cube_stacking.physics import DEFAULT as CUBE_DEFAULT
from pipeline.tasks.cube_stacking.physics import PROFILES as CUBE_PROFILES

CUBE = load_task("cube_stacking")


def _trials(folder: Path) -> list[dict]:
    out = []
    for f in sorted(folder.glob(schema.CHUNK_GLOB)):
        out += read_recording(f, trajectories=False).trials
    return sorted(out, key=lambda t: t["trial_id"])


def _strip(t: dict) -> dict:
    return {k: v for k, v in t.items() if k not in ("t_start_ns", "t_end_ns")}


def _simulate(folder: Path, task: str, profile: str, trials: int, chunk: int, workers: int = 1, **kw) -> Path:
    plan = make_plan(task, trials, seed=3, profile=profile, chunk_size=chunk, trajectories="none", **kw)
    run_simulation(plan, folder, provenance(), workers=workers)
    close_simulator()
    return folder


# --- draws ------------------------------------------------------------------------------


def test_physics_stream_is_its_own_and_draws_are_deterministic():
    fam = resolve_family("family", "cube_stacking")
    a = np.random.default_rng(np.random.SeedSequence(7, spawn_key=(4, PHYSICS_STREAM))).random(3)
    assert np.array_equal(physics_rng(7, 4).random(3), a)
    # not the trial's stream nor the trajectory-keep stream (spawn word 1)
    assert not np.array_equal(trial_rng(7, 4).random(3), a)
    keep = np.random.default_rng(np.random.SeedSequence(7, spawn_key=(4, 1))).random(3)
    assert not np.array_equal(keep, a)
    d1, d2 = fam.draw(7, 4), fam.draw(7, 4)
    assert d1 == d2 and d1.values
    # the variant is the first uniform of the physics stream, by equal weights
    names = list(fam.variants)
    assert d1.variant == names[int(physics_rng(7, 4).random() * len(names))]
    assert fam.draw(7, 5) != d1 and fam.draw(8, 4) != d1
    # the drawn values are the physics simulated, inside the variant's ranges
    variant = fam.variants[d1.variant]
    for f, x in d1.values.items():
        assert getattr(d1.physics, f) == x
        kind, (lo, hi) = variant.spread[f]
        if kind == "uniform":
            assert lo <= x <= hi
    # the mixture reaches every variant with about equal weight
    sizes = [fam.draw(0, k).physics.body_scale for k in range(300)]
    assert len(set(sizes)) > 10 and all(abs(x * 1000 - round(x * 1000)) < 1e-9 for x in sizes)
    seen = [fam.draw(0, k).variant for k in range(600)]
    counts = {v: seen.count(v) for v in fam.variants}
    assert min(counts.values()) > 60, counts


def test_a_plain_profile_draws_nothing():
    fam = resolve_family("default", "cube_stacking")
    assert fam.plain and fam.fields == ()
    d = fam.draw(0, 11)
    assert d.physics is CUBE_PROFILES["default"] and d.values == {} and d.variant == "default"
    assert resolve_family("reality-gap", "cube_stacking").base is CUBE_PROFILES["reality-gap"]


def test_distributions_by_hand():
    base = PhysicsProfile()
    v = Variant(base, {"friction": {"uniform": [0.2, 0.6]}, "restitution": {"loguniform": [0.1, 1.0]},
                       "spin_std": {"normal": [0.0, 0.01]}, "solver_iterations": {"uniform": [10, 20]}})

    class Fixed:
        def __init__(self, us):
            self.us = list(us)

        def random(self):
            return self.us.pop(0)

    out = v.draw(Fixed([0.25, 0.5, 0.5, 0.96]))
    assert out["friction"] == pytest.approx(0.3)
    assert out["restitution"] == pytest.approx(10 ** -0.5)
    # N(0, 0.01) truncated at 0 (spin_std >= 0): its median is the 0.75-quantile, 0.6745 std
    assert out["spin_std"] == pytest.approx(0.006745, abs=1e-5)
    assert out["solver_iterations"] == 20.0  # 19.6 rounded


def test_family_without_and_variant_profiles():
    fam = resolve_family("family", "sphere_dropping")
    assert {"grippy", "slippery", "parallel", "suction", "coarse", "imperfect"} <= set(fam.variants)
    less = fam.without("suction")
    assert "suction" not in less.variants and len(less.variants) == len(fam.variants) - 1
    assert less.name == "family-without-suction"
    again = resolve_family("family-without-suction", "sphere_dropping")
    assert list(again.variants) == list(less.variants)
    two = resolve_family("family-without-suction+coarse", "sphere_dropping")
    assert set(two.variants) == set(fam.variants) - {"suction", "coarse"}
    one = resolve_family("suction", "cube_stacking")
    assert list(one.variants) == ["suction"] and not one.plain
    assert all(one.draw(0, k).variant == "suction" for k in range(20))
    with pytest.raises(ParamsError, match="no variant 'lunar'"):
        fam.without("lunar")


# --- the simulate stage -------------------------------------------------------------------


@pytest.mark.parametrize("task", ["cube_stacking", "sphere_dropping"])
def test_family_runs_are_the_same_whatever_the_chunking_and_workers(tmp_path, task):
    a = _trials(_simulate(tmp_path / "a", task, "family", 36, 36))
    b = _trials(_simulate(tmp_path / "b", task, "family", 36, 5, workers=2))
    assert [_strip(t) for t in a] == [_strip(t) for t in b]
    assert len({t["physics_variant"] for t in a}) >= 4


def test_drawing_physics_leaves_the_plans_alone(tmp_path):
    default = _trials(_simulate(tmp_path / "d", "cube_stacking", "default", 30, 30))
    family = _trials(_simulate(tmp_path / "f", "cube_stacking", "family", 30, 30))
    for d, f in zip(default, family):
        assert [d[v.name] for v in CUBE.sampled_variables] == [f[v.name] for v in CUBE.sampled_variables]
    assert not any(k.startswith(schema.PHYSICS_PREFIX) for k in default[0])
    # outcomes differ on some plans: the physics did change
    assert sum(d["onTop"] != f["onTop"] for d, f in zip(default, family)) >= 1


def test_recorded_draw_is_the_physics_simulated(tmp_path):
    """Re-simulate trials from their recorded values and physics alone: the same outcome
    and steps (the recorded draw is what ran)."""
    trials = _trials(_simulate(tmp_path / "f", "cube_stacking", "family", 24, 7))
    fam = resolve_family("family", "cube_stacking")
    for t in trials[:12]:
        k = int(t["trial_id"].rsplit("-", 1)[1])
        physics = fam.physics_of(t)
        assert physics == fam.draw(3, k).physics
        rng = trial_rng(3, k)
        values = sample_values(CUBE, rng)
        with Simulator(CUBE, physics) as sim:
            res = sim.run_trial(values, rng, record=False)
        assert (res.outcome, res.steps) == (t["onTop"], t["steps"]), t["trial_id"]


def test_set_physics_between_trials_equals_a_fresh_simulator():
    fam = resolve_family("family", "cube_tower")
    spec = load_task("cube_tower")
    order = [5, 0, 9, 2, 7, 3]
    with Simulator(spec, fam.base) as reused:
        got = []
        for k in order:
            reused.set_physics(fam.draw(1, k).physics)
            rng = trial_rng(1, k)
            r = reused.run_trial(sample_values(spec, rng), rng, record=False)
            got.append((r.outcome, r.steps, tuple(sorted((n, v) for n, v in r.values.items() if v is not None))))
    for k, g in zip(order, got):
        rng = trial_rng(1, k)
        with Simulator(spec, fam.draw(1, k).physics) as fresh:
            r = fresh.run_trial(sample_values(spec, rng), rng, record=False)
        assert (r.outcome, r.steps, tuple(sorted((n, v) for n, v in r.values.items() if v is not None))) == g


def test_tabulate_writes_physics_columns_and_mixes_with_a_plain_run(tmp_path):
    fam_dir = _simulate(tmp_path / "f", "cube_stacking", "family", 20, 10)
    def_dir = _simulate(tmp_path / "d", "cube_stacking", "default", 10, 10)
    out = tmp_path / "t"
    out.mkdir()
    sink = ParquetSink(out / "trials.parquet", out / "traj.parquet")
    tabulate(find_recordings([fam_dir, def_dir]), sink, mix=["family/s3", "default/s3"])
    sink.close()
    table = pq.read_table(out / "trials.parquet")
    fam = resolve_family("family", "cube_stacking")
    physics = [c for c in table.column_names if schema.is_physics_column(c)]
    assert physics == schema.physics_columns(fam.fields)
    assert table.schema.field("physics_friction").type == "double"
    rows = table.to_pylist()
    for r in rows:
        if r["profile"] == "family":
            assert r["physics_variant"] in fam.variants
            drawn = fam.draw(3, int(r["trial_id"].rsplit("-", 1)[1]))
            assert r["physics_variant"] == drawn.variant
            assert r["physics_friction"] == drawn.physics.friction
            assert r["physics_solver_iterations"] == drawn.physics.solver_iterations
        else:  # the plain run's rows: no draw
            assert r["physics_variant"] is None and r["physics_friction"] is None
    # the physics columns are no model variables
    assert not {v.name for v in CUBE.model_variables} & set(physics)
    # a plain run's table: exactly the task's columns
    out2 = tmp_path / "t2"
    out2.mkdir()
    sink = ParquetSink(out2 / "trials.parquet", out2 / "traj.parquet")
    tabulate(find_recordings([def_dir]), sink)
    sink.close()
    assert pq.read_schema(out2 / "trials.parquet").names == schema.trials_schema(CUBE).names


def test_plain_run_params_are_as_before_and_a_family_run_names_its_family(tmp_path):
    plan = make_plan("cube_stacking", 5, profile="default")
    params = plan.content_params()
    assert "family" not in params and plan.family is None
    # the new knobs are left out when off: the default profile describes itself as before
    assert not {"drop_speed", "drop_speed_std", "body_scale", "support_scale"} & set(params["physics"])
    fplan = make_plan("cube_stacking", 5, profile="family")
    assert set(fplan.content_params()["family"]["variants"]) == set(resolve_family("family", "cube_stacking").variants)
    assert fplan.fingerprint() != make_plan("cube_stacking", 5, profile="family-without-coarse").fingerprint()


# --- the variants and the knobs ------------------------------------------------------------


def _success(profile, task="cube_stacking", n=200, seed=0):
    fam = resolve_family(profile, task)
    spec = load_task(task)
    goal = set(spec.outcome.goal)
    ok = []
    with Simulator(spec, fam.base) as sim:
        for k in range(n):
            if not fam.plain:
                sim.set_physics(fam.draw(seed, k).physics)
            rng = trial_rng(seed, k)
            r = sim.run_trial(sample_values(spec, rng), rng, record=False)
            ok.append(bool(r.outcome) in goal)
    return np.array(ok)


def test_variants_move_the_cube_success_the_way_they_claim():
    """Same plans, same release draws: slippery, bouncy cubes fall off more often than the
    default's, grippy, dead ones less; the coarse engine changes outcomes of many plans."""
    default, slippery, grippy, coarse = (_success(p) for p in ("default", "slippery", "grippy", "coarse"))
    assert slippery.mean() < default.mean() - 0.08
    assert grippy.mean() > default.mean() + 0.03
    assert grippy.mean() > slippery.mean() + 0.15
    assert (coarse != default).sum() >= 15


def _flat_release(**update):
    """A centred, untilted cube released 5 cm above the lower one, recorded: (trajectory, result)."""
    ph = CUBE_DEFAULT.model_copy(update={"tilt_std_deg": 0.0, "yaw_std_deg": 0.0, "lateral_speed_std": 0.0,
                                         "spin_std": 0.0, **update})
    values = {"xOff": 0.0, "yOff": 0.0, "dropOff": 0.05, "colorUp": "Red", "colorDown": "Red"}
    with Simulator(CUBE, ph, record_hz=240.0) as sim:
        res = sim.run_trial(values, np.random.default_rng(0))
    return res.trajectory, res


def test_downward_release_speed_and_size_tolerance_reach_the_scene():
    still, r0 = _flat_release()
    pushed, r1 = _flat_release(drop_speed=0.3)
    up = still.bodies.index("cube_up")
    z0, z1 = still.positions[up][:, 2], pushed.positions[up][:, 2]
    dt = 1.0 / 240.0
    # one step later the pushed cube has fallen 0.3 m/s * dt more (semi-implicit Euler)
    assert z0[0] - z1[0] == pytest.approx(0.0, abs=1e-12)
    assert (z0[1] - z1[1]) == pytest.approx(0.3 * dt, rel=1e-3)  # less a step of damping
    # it lands sooner: fewer steps to rest
    assert r1.steps < r0.steps or r1.sim_seconds <= r0.sim_seconds
    big, _ = _flat_release(body_scale=1.03, support_scale=0.97)
    down = big.bodies.index("cube_down")
    # at rest: the lower cube's centre at its half edge, the upper's on top of it
    assert big.positions[down][-1, 2] == pytest.approx(0.025 * 0.97, abs=3e-4)
    assert big.positions[up][-1, 2] == pytest.approx(0.05 * 0.97 + 0.025 * 1.03, abs=3e-4)
    # released from the nominal dropOff above the smaller support's top
    assert big.positions[up][0, 2] == pytest.approx(0.05 * 0.97 + 0.05 + 0.025 * 1.03, abs=1e-9)


def test_sphere_imperfect_ball_is_another_size():
    from pipeline.tasks.sphere_dropping.scene import DROP_HEIGHT, RADIUS

    spec = load_task("sphere_dropping")
    ph = resolve_family("default", "sphere_dropping").base.model_copy(update={"body_scale": 1.03,
                                                                              "lateral_speed_std": 0.0})
    values = {"xOff": 0.0, "yOff": 0.0, "contType": "Plate", "scalingFactor": 1.0, "contColor": "Red"}
    with Simulator(spec, ph, record_hz=240.0) as sim:
        res = sim.run_trial(values, np.random.default_rng(0))
    s = res.trajectory.bodies.index("sphere")
    assert res.trajectory.positions[s][0, 2] == pytest.approx(DROP_HEIGHT + RADIUS * 1.03, abs=1e-12)
    # a suction release pushes the ball down: one step later it has fallen 0.2 m/s * dt more
    z = []
    for update in ({}, {"drop_speed": 0.2}):
        with Simulator(spec, ph.model_copy(update=update), record_hz=240.0) as sim:
            z.append(sim.run_trial(values, np.random.default_rng(0)).trajectory.positions[s][:, 2])
    assert z[0][1] - z[1][1] == pytest.approx(0.2 / 240.0, rel=1e-3)


# --- bad input ----------------------------------------------------------------------------


@pytest.mark.parametrize("spread, message", [
    ({"friction": {"uniform": [-0.1, 0.3]}}, "friction.uniform: min -0.1 is outside the field's bounds"),
    ({"friction": {"uniform": [0.5, 0.2]}}, "friction.uniform: min 0.5 is above max 0.2"),
    ({"friction": {"gamma": [1, 2]}}, "friction: unknown distribution 'gamma'"),
    ({"stickiness": {"uniform": [0, 1]}}, "unknown physics field 'stickiness'"),
    ({"restitution": {"normal": [0.5, -0.1]}}, "restitution.normal: std -0.1 is negative"),
    ({"body_mass": {"loguniform": [0.0, 0.1]}}, "body_mass.loguniform: min 0.0 is outside"),
    ({"friction": {"uniform": [0.1]}}, "friction.uniform: expected two numbers"),
])
def test_bad_ranges_are_refused_naming_the_file_key_and_value(spread, message):
    where = "pipeline/tasks/cube_stacking/physics.py: VARIANTS['odd']"
    with pytest.raises(ParamsError) as e:
        make_variant(CUBE_DEFAULT, spread, where)
    assert str(e.value).startswith(where + ".spread.")
    assert message in str(e.value)
    with pytest.raises(ParamsError, match="params.yaml simulate.physics.suction.cube_stacking.spread"):
        catalogue("cube_stacking", {"suction": {"cube_stacking": {"spread": spread}}})


def test_the_cli_refuses_a_bad_range_in_params_and_writes_nothing(tmp_path, capsys):
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({"simulate": {"workers": 1, "physics": {
        "suction": {"cube_stacking": {"spread": {"drop_speed": {"uniform": [0.3, 0.05]}}}}}}}))
    out = tmp_path / "rec"
    code = main(["simulate", "--params", str(params), "cube_stacking", "--trials", "3", "--profile", "family",
                 "--out", str(out)])
    err = capsys.readouterr().err
    assert code != 0
    assert "simulate.physics.suction.cube_stacking.spread.drop_speed.uniform: min 0.3 is above max 0.05" in err
    assert not out.exists() or not list(out.glob("*.mcap"))


def test_params_override_and_extend_the_variants(tmp_path):
    overrides = {
        "suction": {"cube_stacking": {"spread": {"drop_speed": {"uniform": [0.5, 0.6]}}}},
        "magnetic": {"cube_stacking": {"extends": "default", "friction": 0.9, "weight": 2.0,
                                       "spread": {"restitution": {"uniform": [0.0, 0.1]}}}},
        "default": {"cube_stacking": {"friction": 0.45}},
    }
    fam = resolve_family("family", "cube_stacking", overrides)
    assert "magnetic" in fam.variants and fam.variants["magnetic"].base.friction == 0.9
    draws = [fam.draw(0, k) for k in range(400)]
    suction = [d for d in draws if d.variant == "suction"]
    assert suction and all(0.5 <= d.physics.drop_speed <= 0.6 for d in suction)
    # weight 2 of 8: about a quarter of the trials
    share = sum(d.variant == "magnetic" for d in draws) / len(draws)
    assert 0.17 < share < 0.33
    assert resolve_family("default", "cube_stacking", overrides).base.friction == 0.45
    plan = make_plan("cube_stacking", 4, profile="magnetic", physics_overrides=overrides)
    assert plan.family is not None and list(plan.family.variants) == ["magnetic"]
    with pytest.raises(ParamsError, match="extends: unknown profile or variant 'moon'"):
        catalogue("cube_stacking", {"new": {"cube_stacking": {"extends": "moon"}}})
    with pytest.raises(ParamsError, match="unknown physics profile 'lunar'"):
        resolve_family("lunar", "cube_stacking")


def test_check_spread_accepts_what_the_variants_use():
    assert check_spread({"friction": {"normal": [0.4, 0.05]}}, "x") == {"friction": ("normal", (0.4, 0.05))}
    # min == max is a point, not an error
    assert check_spread({"friction": {"uniform": [0.4, 0.4]}}, "x")["friction"] == ("uniform", (0.4, 0.4))
    # a non-negative field may start at 0, a positive one may not
    assert check_spread({"friction": {"uniform": [0.0, 0.3]}}, "x")["friction"] == ("uniform", (0.0, 0.3))
    with pytest.raises(ParamsError, match=r"x.body_mass.uniform: min 0.0 is outside the field's bounds \(body_mass > 0\)"):
        check_spread({"body_mass": {"uniform": [0.0, 0.1]}}, "x")
    with pytest.raises(ParamsError, match="x.weight: must be a positive number"):
        Variant(PhysicsProfile(), {}, weight=0.0, where="x")


# --- prevent ------------------------------------------------------------------------------


def test_prevent_episodes_run_in_the_family_draw_of_the_simulate_trial(tmp_path):
    """Episode k as planned in a family is trial k of a family simulate run: the same physics
    draw and the same trial stream."""
    from pipeline.prevent import as_family, run_planned

    trials = _trials(_simulate(tmp_path / "f", "cube_stacking", "family", 12, 12))
    fam = as_family("family", "cube_stacking")
    with Simulator(CUBE, fam.base) as sim:
        for k, t in enumerate(trials):
            res, ok = run_planned(sim, k, 3, fam)
            assert (res.outcome, res.steps) == (t["onTop"], t["steps"])
            assert sim.physics == fam.draw(3, k).physics
    assert as_family(CUBE_DEFAULT, "cube_stacking").plain
    assert isinstance(as_family(fam, "cube_stacking"), Family)


def test_prevent_in_a_variant_runs_planned_and_advised_in_the_episode_draw(tmp_path, monkeypatch):
    """Episode k of prevent in a physics variant: every run of it (as planned, as advised) is
    in `Family.draw(seed, k).physics`; as planned it is the simulate stage's trial k."""
    from itertools import groupby

    from planted import cube_frame

    from pipeline.advise import Advisor
    from pipeline.causal.model import fit_model
    from pipeline.prevent import run_episodes

    advisor = Advisor(fit_model(cube_frame(3000, seed=8), CUBE), min_support=5)
    trials = _trials(_simulate(tmp_path / "s", "cube_stacking", "suction", 16, 16))
    calls = []
    original = Simulator.run_trial

    def recording(self, values, rng, record=True, check=True):
        calls.append(self.physics)
        return original(self, values, rng, record, check)

    monkeypatch.setattr(Simulator, "run_trial", recording)
    eps = run_episodes(CUBE, advisor, "suction", range(16), 3)
    fam = resolve_family("suction", "cube_stacking")
    assert [p for p, _ in groupby(calls)] == [fam.draw(3, k).physics for k in range(16)]
    assert len(calls) > 16  # some episodes were advised and run again
    assert [e.success_planned for e in eps] == [t["onTop"] for t in trials]
    for e in eps:
        if not (e.changed and e.realizable):
            assert e.success_advised == e.success_planned
