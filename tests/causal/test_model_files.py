"""The saved network files read by other tools: pgmpy and pyAgrum load network.bif (BIF) and
network.bifxml (XMLBIF) with the model's graph, state names and CPDs, number for number."""

from itertools import product

import numpy as np
import pytest

from pipeline.causal.model import BIF_FILE, NETWORK_FILE, CausalModel, fit_model
from pipeline.causal.params import LearnParams
from pipeline.errors import ModelError
from pipeline.tasks import load_task
from planted import cube_frame, sphere_frame

FILES = [BIF_FILE, NETWORK_FILE]


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    # Small CPTs: pgmpy's BIF parser takes seconds for the sphere's 625-row outcome table.
    cube = fit_model(cube_frame(20_000, seed=4), load_task("cube_stacking"), LearnParams(bins={"xOff": 3, "yOff": 3, "dropOff": 4}))
    sphere = fit_model(sphere_frame(20_000, seed=4), load_task("sphere_dropping"),
                       LearnParams(bins={"xOff": 2, "yOff": 2, "contSize": 3, "contHeight": 2}))
    out = {}
    for m in (cube, sphere):
        d = tmp_path_factory.mktemp("model") / m.spec.name
        m.save(d)
        out[m.spec.name] = (m, d)
    return out


def _expected(m: CausalModel, v: str) -> dict[tuple[str, ...], float]:
    """(state of v, states of its parents...) -> probability, from the model."""
    c = m.cpt(v)
    axes = [m.states(n) for n in (v, *c.parents)]
    return {tuple(axes[k][i] for k, i in enumerate(idx)): float(c.table[idx]) for idx in np.ndindex(c.table.shape)}


def test_file_names_are_the_ones_pyagrum_knows():
    import pyagrum as gum

    exts = gum.availableBNExts().split("|")
    assert "bif" in exts and "bifxml" in exts and "xmlbif" not in exts
    assert BIF_FILE.endswith(".bif") and NETWORK_FILE.endswith(".bifxml")


@pytest.mark.parametrize("name", FILES)
@pytest.mark.parametrize("task", ["cube_stacking", "sphere_dropping"])
def test_pgmpy_reads_the_same_cpds_and_state_names(models, task, name):
    from pgmpy.models import DiscreteBayesianNetwork

    m, d = models[task]
    net = DiscreteBayesianNetwork.load(str(d / name), filetype="bif" if name.endswith(".bif") else "xmlbif")
    assert set(net.nodes()) == set(m.nodes) and set(net.edges()) == set(m.edges)
    for v in m.nodes:
        cpd = net.get_cpds(v)
        assert [str(s) for s in cpd.state_names[v]] == m.states(v)
        assert [str(p) for p in cpd.variables[1:]] == m.parents(v)
        for p in m.parents(v):
            assert [str(s) for s in cpd.state_names[p]] == m.states(p)
        got = np.asarray(cpd.values, dtype=np.float64)
        assert np.array_equal(got, m.cpt(v).table), f"{name}: CPD of {v}"


@pytest.mark.parametrize("name", FILES)
@pytest.mark.parametrize("task", ["cube_stacking", "sphere_dropping"])
def test_pyagrum_reads_the_same_cpds_and_state_names(models, task, name):
    import pyagrum as gum

    m, d = models[task]
    bn = gum.loadBN(str(d / name))  # picks the parser by the suffix
    assert set(bn.names()) == set(m.nodes)
    arcs = {(bn.variable(a).name(), bn.variable(b).name()) for a, b in bn.arcs()}
    assert arcs == set(m.edges)
    for v in m.nodes:
        assert list(bn.variable(v).labels()) == m.states(v)
        assert sorted(bn.variable(i).name() for i in bn.parents(v)) == sorted(m.parents(v))
        cpt = bn.cpt(v)
        names = (v, *m.parents(v))
        for key, p in _expected(m, v).items():
            # Both files carry every float's repr; pyAgrum's XMLBIF reader keeps it exactly,
            # its BIF reader parses numbers in single precision (the nearest float32, exactly).
            want = p if name == NETWORK_FILE else float(np.float32(p))
            assert cpt[dict(zip(names, key))] == want, f"{name}: P({v}={key[0]} | {key[1:]})"
        # and each parent configuration sums to one in pyAgrum's table too
        for cfg in product(*(m.states(q) for q in m.parents(v))):
            total = sum(cpt[{v: s, **dict(zip(m.parents(v), cfg))}] for s in m.states(v))
            assert total == pytest.approx(1.0, abs=1e-12 if name == NETWORK_FILE else 1e-6)


def test_pyagrum_reads_xmlbif_under_any_name_with_load_bifxml(models, tmp_path):
    import shutil

    import pyagrum as gum

    m, d = models["cube_stacking"]
    other = tmp_path / "network.xmlbif"
    shutil.copy(d / NETWORK_FILE, other)
    with pytest.raises(Exception, match="xmlbif unknown"):
        gum.loadBN(str(other))
    bn = gum.BayesNet()
    bn.loadBIFXML(str(other))
    assert bn.cpt("onTop")[{"onTop": "True", **{p: m.states(p)[0] for p in m.parents("onTop")}}] == float(m.cpt("onTop").table[(1,) + (0,) * len(m.parents("onTop"))])


def test_both_files_hold_the_same_network_as_the_model_loads(models):
    m, d = models["sphere_dropping"]
    back = CausalModel.load(d)
    for v in m.nodes:
        assert np.array_equal(back.cpt(v).table, m.cpt(v).table)
    assert (d / BIF_FILE).read_text().startswith("network sphere_dropping {\n")


def test_an_old_model_folder_is_refused_by_format_version(models, tmp_path):
    import json
    import shutil

    _, d = models["cube_stacking"]
    old = tmp_path / "old"
    shutil.copytree(d, old)
    meta = json.loads((old / "model.json").read_text())
    meta["format_version"] = 1
    (old / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ModelError, match="format_version 1, expected 2"):
        CausalModel.load(old)


@pytest.mark.parametrize("task", ["cube_stacking", "sphere_dropping"])
def test_the_pgmpy_free_xmlbif_reader_reads_what_pgmpy_reads(models, task):
    import subprocess
    import sys

    from pipeline.causal import bn as bnlib

    m, d = models[task]
    states, tables, net = bnlib.load_xmlbif(d / NETWORK_FILE)
    ref_states, ref_tables, _ = bnlib.load_xmlbif_pgmpy(d / NETWORK_FILE)
    assert net is None and states == ref_states and set(tables) == set(ref_tables) == set(m.nodes)
    for v, (parents, table) in tables.items():
        assert parents == ref_tables[v][0] == list(m.cpt(v).parents)
        np.testing.assert_array_equal(table, ref_tables[v][1])  # bit for bit
        np.testing.assert_array_equal(table, m.cpt(v).table)
    # A loaded model answers queries as before (its pgmpy network is built on first use), and
    # loading it imports no pgmpy.
    loaded = CausalModel.load(d)
    assert "bn" not in loaded.__dict__
    assert loaded.bn.get_cpds(m.outcome).get_values().shape[0] == len(m.states(m.outcome))
    probe = f"import sys\nfrom pipeline.causal.model import CausalModel\nCausalModel.load({str(d)!r})\nprint('pgmpy' in sys.modules)"
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "False", r.stderr


def test_the_xmlbif_reader_names_the_file_and_variable_of_a_bad_table(models, tmp_path):
    from pipeline.causal import bn as bnlib

    _, d = models["cube_stacking"]
    text = (d / NETWORK_FILE).read_text()
    bad = tmp_path / NETWORK_FILE
    first_table = text.index("<TABLE>") + len("<TABLE>")
    bad.write_text(text[:first_table] + "0.5 " + text[first_table:])  # one number too many
    with pytest.raises(ModelError, match=r"network\.bifxml: the table of '\w+' does not fit"):
        bnlib.load_xmlbif(bad)
    bad.write_text(text.replace("<DEFINITION>", "<DEFINITIO>", 1).replace("</DEFINITION>", "</DEFINITIO>", 1))
    with pytest.raises(ModelError, match="no DEFINITION"):
        bnlib.load_xmlbif(bad)
    with pytest.raises(ModelError, match="not found"):
        bnlib.load_xmlbif(tmp_path / "none.bifxml")
