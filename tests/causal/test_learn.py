"""The model artifact and its load API, cross-validation from counts, and the learn command
on real Parquet files (good and bad input)."""

import json

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline import schema
from pipeline.causal import bn as bnlib
from pipeline.causal.counts import Marginals
from pipeline.causal.cv import cross_validate, fold_losses
from pipeline.causal.data import encode_table, frame_source
from pipeline.causal.model import CausalModel, fit_encoded, fit_model
from pipeline.causal.parameters import estimate_cpt
from pipeline.causal.params import CVParams, LearnParams
from pipeline.cli import main
from pipeline.errors import QueryError
from pipeline.tasks import load_task
from planted import SPHERE_TRUTH, cube_frame, sphere_frame, to_arrow

SPHERE = load_task("sphere_dropping")
CUBE = load_task("cube_stacking")


@pytest.fixture(scope="module")
def sphere_df():
    return sphere_frame(60_000, seed=2)


@pytest.fixture(scope="module")
def sphere(sphere_df):
    return fit_model(sphere_df, SPHERE, LearnParams(labels={"contSize": "s", "contHeight": "h"}))


@pytest.fixture(scope="module")
def saved(sphere, tmp_path_factory):
    d = tmp_path_factory.mktemp("model") / "sphere_dropping"
    sphere.save(d)
    return d


def test_round_trip_identical_cpds_states_and_probabilities(sphere, saved):
    m = CausalModel.load(saved)
    assert m.nodes == sphere.nodes and m.edges == sphere.edges
    for v in sphere.nodes:
        assert m.states(v) == sphere.states(v)
        assert m.parents(v) == sphere.parents(v)
        assert np.array_equal(m.cpt(v).table, sphere.cpt(v).table)
        assert np.array_equal(m.cpt(v).support, sphere.cpt(v).support)
    for ev, do in [({}, {}), ({"contType": "Glass"}, {}), ({"xOff": "x1"}, {"contSize": "s5"}), ({"contHeight": "h2"}, {})]:
        assert m.p_goal(ev, do) == sphere.p_goal(ev, do)
    assert m.intervals == sphere.intervals


def test_pgmpy_reads_the_network_file_with_the_same_cpds(sphere, saved):
    from pgmpy.models import DiscreteBayesianNetwork

    net = DiscreteBayesianNetwork.load(str(saved / "network.bifxml"), filetype="xmlbif")
    assert set(net.edges()) == set(sphere.edges)
    for v in sphere.nodes:
        cpd = net.get_cpds(v)
        assert [str(s) for s in cpd.state_names[v]] == sphere.states(v)
        assert list(cpd.variables[1:]) == sphere.parents(v)
        assert np.array_equal(np.asarray(cpd.values), sphere.cpt(v).table)


def test_p_goal_matches_variable_elimination(sphere):
    for ev in [{}, {"contType": "Plate"}, {"contHeight": "h1", "xOff": "x3"}, {"contCurvature": "High"}]:
        ve = bnlib.mutilated_query(sphere.bn, "inCont", ev, {})
        assert sphere.p_goal(ev) == pytest.approx(ve["True"], abs=1e-12)
    ve = bnlib.mutilated_query(sphere.bn, "inCont", {"yOff": "y2"}, {"contSize": "s1"})
    assert sphere.p_goal({"yOff": "y2"}, {"contSize": "s1"}) == pytest.approx(ve["True"], abs=1e-12)


def test_do_cuts_the_parents_by_hand(sphere):
    # P(goal | do(contSize = s1)) = sum_{x,y,h} P(x) P(y) P(h) P(goal | x, y, s1, h), P(h) = sum_t P(t) P(h | t)
    parents, table = sphere.outcome_cpt()
    assert parents == ["xOff", "yOff", "contSize", "contHeight"]
    px, py = sphere.cpt("xOff").table, sphere.cpt("yOff").table
    ph = sphere.cpt("contHeight").table @ sphere.cpt("contType").table
    want = np.einsum("x,y,h,xyh->", px, py, ph, table[:, :, 0, :])
    assert sphere.p_goal(do={"contSize": "s1"}) == pytest.approx(want, abs=1e-12)
    # Observing contSize = s1 also says something about contType (and so contHeight): differs.
    assert abs(sphere.p_goal({"contSize": "s1"}) - want) > 1e-4


def test_p_by_category_is_close_to_the_empirical_rates(sphere, sphere_df):
    p = sphere.p_by_category()
    emp = sphere_df.groupby("contType")["inCont"].mean()
    for t in ["Glass", "Plate", "Bowl"]:
        assert p["contType"][t] == pytest.approx(emp[t], abs=0.01)


def test_to_states_flags_outside_values_and_rejects_unknowns(sphere):
    lo = sphere.intervals["xOff"].edges[0]
    states, outside = sphere.to_states({"xOff": lo - 0.01, "contType": "Bowl", "scalingFactor": 0.7, "inCont": True})
    assert states == {"xOff": "x1", "contType": "Bowl", "inCont": "True"}
    assert outside == ["xOff"]
    with pytest.raises(QueryError, match="bogus"):
        sphere.to_states({"bogus": 1.0})
    with pytest.raises(QueryError, match="Cup"):
        sphere.to_states({"contType": "Cup"})
    with pytest.raises(QueryError, match="x9"):
        sphere.p_goal({"xOff": "x9"})
    with pytest.raises(QueryError, match="outcome"):
        sphere.p_goal({"inCont": "True"})


def test_support_counts_and_unsupported_configurations():
    df = cube_frame(400, seed=4)  # 175 parent configurations of onTop: many never seen
    m = fit_model(df, CUBE, LearnParams(required=[("yOff", "onTop"), ("dropOff", "onTop")]))  # 400 rows: too few to detect
    assert m.parents("onTop") == ["xOff", "yOff", "dropOff"]
    assert m.arc_origin[("dropOff", "onTop")] == "required"
    codes = [m.intervals[v].codes(df[v].to_numpy())[0] for v in ["xOff", "yOff", "dropOff"]]
    want = np.zeros((5, 5, 7), dtype=int)
    np.add.at(want, tuple(codes), 1)
    assert m.cpt("onTop").support.tolist() == want.tolist()
    assert m.support() == 400
    assert m.support(config={"xOff": "x1"}) == int(want[0].sum())
    i, j, k = map(int, np.argwhere(want == 0)[0])
    cfg = {"xOff": f"x{i + 1}", "yOff": f"y{j + 1}", "dropOff": f"d{k + 1}"}
    assert m.support(config=cfg) == 0 and not m.supported(config=cfg)
    _, table = m.outcome_cpt()
    assert table[i, j, k] == 0.5  # uniform there, and flagged:
    unsupported = m.support_json()["onTop"]["unsupported"]
    assert cfg in unsupported and len(unsupported) == int((want == 0).sum())
    assert m.support("xOff") == 400


def test_bdeu_by_hand():
    counts = np.array([[3, 0], [1, 0]])  # axes (o, a): a = 1 never seen
    m = Marginals(counts, ["o", "a"])
    c = estimate_cpt(m, "o", ["a"], "bdeu", ess=2.0)
    a = 2.0 / (2 * 2)
    assert c.table[:, 0].tolist() == pytest.approx([(3 + a) / (4 + 2 * a), (1 + a) / (4 + 2 * a)])
    assert c.table[:, 1].tolist() == [0.5, 0.5] and c.unsupported.tolist() == [False, True]
    mle = estimate_cpt(m, "o", ["a"], "mle")
    assert mle.table[:, 0].tolist() == [0.75, 0.25] and mle.table[:, 1].tolist() == [0.5, 0.5]


def test_fold_losses_by_hand():
    # Nodes (a, o), o's parent a. Train: a0: o0 3, o1 1; a1: o0 1, o1 3. Test: a0: 2, 1; a1: 1, 1.
    train = np.array([[3, 1], [1, 3]])
    test = np.array([[2, 1], [1, 1]])
    pred, logl = fold_losses(train, test, ["a", "o"], {"a": [], "o": ["a"]}, "o", "mle", 1.0)
    assert pred == pytest.approx(2 / 5)  # a0 predicts o0 (1 wrong), a1 predicts o1 (1 wrong)
    ll = 5 * np.log(0.5) + 2 * np.log(0.75) + 1 * np.log(0.25) + 1 * np.log(0.25) + 1 * np.log(0.75)
    assert logl == pytest.approx(-ll / 5)
    _, inf = fold_losses(np.array([[3, 0], [1, 3]]), test, ["a", "o"], {"a": [], "o": ["a"]}, "o", "mle", 1.0)
    assert inf is None  # a held-out row of probability 0


def test_cross_validation_is_seeded_and_finds_the_planted_arcs(sphere_df):
    p = LearnParams(cv=CVParams(folds=5, seed=3))
    enc = encode_table(frame_source(sphere_df), SPHERE, p)
    model = fit_encoded(enc, SPHERE, p)
    r1 = cross_validate(enc, SPHERE, p, model)
    r2 = cross_validate(encode_table(frame_source(sphere_df, batch_size=7_000), SPHERE, p), SPHERE, p, model)
    assert r1 == r2
    assert r1["fold_sizes"] == [12_000] * 5
    assert {(a["from"], a["to"]) for a in r1["arc_frequency"] if a["frequency"] == 1.0} == SPHERE_TRUTH
    pred = r1["loss"]["pred"]
    assert len(pred["per_fold"]) == 5 and 0.2 < pred["mean"] < 0.4
    assert pred["sd"] == pytest.approx(np.std(pred["per_fold"], ddof=1))


def test_batches_do_not_change_the_model(sphere_df, sphere):
    m = fit_model(sphere_df, SPHERE, LearnParams(labels={"contSize": "s", "contHeight": "h"}, batch_size=5_000))
    assert m.intervals == sphere.intervals
    for v in m.nodes:
        assert np.array_equal(m.cpt(v).table, sphere.cpt(v).table)


# --- the learn command on Parquet --------------------------------------------------------
def _write(tmp_path, df, spec, name="trials.parquet"):
    path = tmp_path / name
    pq.write_table(to_arrow(df, spec), path)
    return path


def _params(tmp_path, **task):
    p = tmp_path / "params.yaml"
    import yaml

    p.write_text(yaml.safe_dump({"learn": {"tasks": {"cube_stacking": {"cv": {"folds": 3, "seed": 1}, **task}}}}))
    return p


def test_learn_command_writes_the_artifact_deterministically(tmp_path):
    df = cube_frame(20_000, seed=9)
    df.loc[:99, "source"] = "real"  # real trials are not learned from
    path = _write(tmp_path, df, CUBE)
    params = _params(tmp_path, labels={"dropOff": "z"})
    outs = []
    for run in ("a", "b"):
        out = tmp_path / run
        rc = main(["learn", str(path), "--params", str(params), "--out", str(out), "--metrics", str(tmp_path / f"m{run}.json")])
        assert rc == 0
        outs.append(out)
    names = {"network.bifxml", "network.bif", "model.json", "intervals.json", "support.json", "params.json", "dag.txt", "dag.png", "cv.json", "p_by_category.json"}
    assert {p.name for p in outs[0].iterdir()} == names
    for n in names:
        assert (outs[0] / n).read_bytes() == (outs[1] / n).read_bytes(), n
    assert (outs[0] / "dag.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    m = CausalModel.load(outs[0])
    assert m.training["n_rows"] == 19_900
    assert m.intervals["dropOff"].labels[0] == "z1"
    cv = json.loads((outs[0] / "cv.json").read_text())
    metrics = json.loads((tmp_path / "ma.json").read_text())
    assert metrics["cv_pred_mean"] == cv["loss"]["pred"]["mean"] and cv["folds"] == 3
    assert json.loads((outs[0] / "params.json").read_text())["cv"]["folds"] == 3


def _fails(tmp_path, capsys, df, *match, spec=CUBE, table=None, **task):
    path = tmp_path / "bad.parquet"
    if table is not None:
        pq.write_table(table, path)
    else:
        path = _write(tmp_path, df, spec, "bad.parquet")
    out = tmp_path / "out"
    rc = main(["learn", str(path), "--params", str(_params(tmp_path, **task)), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2
    for m in match:
        assert m in err, err
    assert not out.exists()  # nothing half-written
    return err


def test_empty_table(tmp_path, capsys):
    _fails(tmp_path, capsys, cube_frame(10).iloc[:0], "no rows with source == 'sim'")


def test_single_class_outcome(tmp_path, capsys):
    df = cube_frame(500)
    df["onTop"] = True
    _fails(tmp_path, capsys, df, "'onTop'", "single class")


def test_constant_column(tmp_path, capsys):
    df = cube_frame(500)
    df["colorUp"] = "Red"
    _fails(tmp_path, capsys, df, "'colorUp'", "constant")
    df = cube_frame(500)
    df["dropOff"] = 0.05
    _fails(tmp_path, capsys, df, "'dropOff'", "constant")


def test_missing_values_fail_or_drop_with_a_count(tmp_path, capsys):
    df = cube_frame(3_000)
    df.loc[[5, 17, 40], "xOff"] = np.nan
    df.loc[[17, 99], "colorDown"] = None
    _fails(tmp_path, capsys, df, "'xOff'", "missing", "t0000005", "missing: drop")
    path = _write(tmp_path, df, CUBE)
    out = tmp_path / "dropped"
    assert main(["learn", str(path), "--params", str(_params(tmp_path, missing="drop")), "--out", str(out)]) == 0
    t = json.loads((out / "model.json").read_text())["training"]
    assert t["n_dropped"] == 4 and t["dropped_by_column"] == {"xOff": 3, "colorDown": 2}
    assert t["n_rows"] == 2_996


def test_unknown_category(tmp_path, capsys):
    df = cube_frame(500)
    df.loc[3, "colorUp"] = "Purple"
    _fails(tmp_path, capsys, df, "'colorUp'", "Purple")


def test_spec_and_table_disagree_on_columns(tmp_path, capsys):
    t = to_arrow(cube_frame(500), CUBE).drop_columns(["yOff"]).append_column("wind", pa.array(np.zeros(500)))
    _fails(tmp_path, capsys, None, "missing columns", "yOff", "columns not in task", "wind", table=t)


def test_table_of_another_task(tmp_path, capsys):
    path = _write(tmp_path, sphere_frame(500), SPHERE)
    rc = main(["learn", str(path), "--task", "cube_stacking", "--out", str(tmp_path / "o")])
    assert rc == 2 and "contType" in capsys.readouterr().err


def test_trained_range_of_a_sampled_variable_is_its_sampling_range(sphere):
    # xOff ~ U[-0.06, 0.06]: the end edges are the range's, so its edge values are inside
    assert sphere.intervals["xOff"].edges[0] == -0.06 and sphere.intervals["xOff"].edges[-1] == 0.06
    states, outside = sphere.to_states({"xOff": 0.06, "yOff": -0.06})
    assert states == {"xOff": "x5", "yOff": "y1"} and outside == []
    # a measured variable keeps the span observed
    size = sphere.intervals["contSize"]
    _, out = size.index(size.edges[-1] + 1e-4)
    assert out
