"""The one module that imports pgmpy: networks to and from pgmpy, XMLBIF and BIF, and pgmpy
baselines for the benchmark (PC structure, DiscreteMLE, predict).

XMLBIF is pgmpy's writer, BIF `bif_text` (pgmpy's layout): floats as Python's repr (up to
17 significant digits, so read back bit for bit), state names as given. Which tool reads which (tested with pgmpy and
pyAgrum): XMLBIF under the suffix `.bifxml`, the one pyAgrum's `loadBN` knows for it
(`.xmlbif` is not in `pyagrum.availableBNExts()`); BIF as `.bif` (pgmpy, pyAgrum, bnlearn's
`read.bif`)."""

from __future__ import annotations

import logging
from pathlib import Path

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # annotations only: pandas costs a second to import
    import pandas as pd

from pipeline.errors import ModelError

logging.getLogger("pgmpy").setLevel(logging.WARNING)


def _pgmpy():
    import pgmpy
    from pgmpy.factors.discrete import TabularCPD
    from pgmpy.models import DiscreteBayesianNetwork

    pgmpy.config.set_show_progress(False)
    return DiscreteBayesianNetwork, TabularCPD


def to_pgmpy(nodes: list[str], states: dict[str, list[str]], cpts: dict) -> "object":
    """A pgmpy DiscreteBayesianNetwork of `cpts` (node -> CPT with .parents, .table)."""
    DiscreteBayesianNetwork, TabularCPD = _pgmpy()
    bn = DiscreteBayesianNetwork()
    bn.add_nodes_from(nodes)
    bn.add_edges_from([(p, v) for v in nodes for p in cpts[v].parents])
    for v in nodes:
        c = cpts[v]
        r = len(states[v])
        bn.add_cpds(
            TabularCPD(
                v,
                r,
                c.table.reshape(r, -1),
                evidence=list(c.parents) or None,
                evidence_card=[len(states[p]) for p in c.parents] or None,
                state_names={n: list(states[n]) for n in (v, *c.parents)},
            )
        )
    bn.check_model()
    return bn


def save_xmlbif(bn, path: str | Path) -> None:
    """Write `bn` as XMLBIF to `path`."""
    bn.save(str(path), filetype="xmlbif")


def bif_text(nodes: list[str], states: dict[str, list[str]], cpts: dict, name: str = "unknown") -> str:
    """The network as BIF text, laid out as pgmpy's writer does (nodes sorted by name,
    parent configurations in C order, the last parent fastest; floats as repr), written
    here because pgmpy's writer takes ~0.7 CPU-s for a six-node network."""
    out = [f"network {name} {{", "}"]
    for v in sorted(nodes):
        out += [f"variable {v} {{", f"    type discrete [ {len(states[v])} ] {{ {', '.join(states[v])} }};", "}"]
    for v in sorted(nodes):
        c = cpts[v]
        r = len(states[v])
        if not c.parents:
            out += [f"probability ( {v} ) {{", f"    table {', '.join(map(repr, map(float, c.table.reshape(-1))))} ;", "}"]
            continue
        out.append(f"probability ( {v} | {', '.join(c.parents)} ) {{")
        cols = c.table.reshape(r, -1)
        for j, cfg in enumerate(np.ndindex(*c.table.shape[1:])):
            labels = ", ".join(states[p][i] for p, i in zip(c.parents, cfg))
            out.append(f"    ( {labels} ) {', '.join(repr(float(x)) for x in cols[:, j])};")
        out += ["", "}"]
    return "\n".join(out) + "\n"


def save_bif(nodes: list[str], states: dict[str, list[str]], cpts: dict, path: str | Path, name: str = "unknown") -> None:
    """Write the network (node -> CPT with .parents, .table (r, *r_parents)) as BIF to `path`."""
    Path(path).write_text(bif_text(nodes, states, cpts, name))


def load_xmlbif(path: str | Path) -> tuple[dict[str, list[str]], dict[str, tuple[list[str], np.ndarray]], object]:
    """Read an XMLBIF network: (states per node, node -> (parents, table (r, *r_parents)), None).

    Parsed with the standard library, as pgmpy's reader reads it (states in OUTCOME order,
    parents in GIVEN order, TABLE as one distribution of the node per parent configuration,
    the last parent fastest; floats by `float`): the same states and tables (tested). The
    third item is None: the model builds its pgmpy network from the tables when asked, so
    loading a model imports no pgmpy (seconds of a stage's start-up)."""
    import xml.etree.ElementTree as ET

    try:
        root = ET.parse(str(path)).getroot()
    except FileNotFoundError:
        raise ModelError(f"{path}: network file not found") from None
    except (ET.ParseError, OSError) as e:
        raise ModelError(f"{path}: not a readable XMLBIF network: {e}") from None
    states: dict[str, list[str]] = {}
    for var in root.iter("VARIABLE"):
        name = (var.findtext("NAME") or "").strip()
        outcomes = [(o.text or "").strip() for o in var.findall("OUTCOME")]
        if not name or not outcomes or name in states:
            raise ModelError(f"{path}: a VARIABLE without a name or states, or named twice ({name!r})")
        states[name] = outcomes
    tables: dict[str, tuple[list[str], np.ndarray]] = {}
    for d in root.iter("DEFINITION"):
        v = (d.findtext("FOR") or "").strip()
        parents = [(g.text or "").strip() for g in d.findall("GIVEN")]
        if v not in states or v in tables or any(q not in states for q in parents):
            raise ModelError(f"{path}: DEFINITION of {v!r}: unknown or repeated variable (given {parents})")
        try:
            values = np.array([float(x) for x in (d.findtext("TABLE") or "").split()], dtype=np.float64)
            table = values.reshape([len(states[q]) for q in parents] + [len(states[v])])
        except ValueError as e:
            raise ModelError(f"{path}: the table of {v!r} does not fit its variables: {e}") from None
        tables[v] = (parents, np.ascontiguousarray(np.moveaxis(table, -1, 0)))
    missing = sorted(set(states) - set(tables))
    if missing:
        raise ModelError(f"{path}: no DEFINITION (CPT) for {', '.join(missing)}")
    return states, tables, None


def load_xmlbif_pgmpy(path: str | Path) -> tuple[dict[str, list[str]], dict[str, tuple[list[str], np.ndarray]], object]:
    """`load_xmlbif` through pgmpy's reader (the reference the tests compare against), with
    pgmpy's network as the third item."""
    DiscreteBayesianNetwork, _ = _pgmpy()
    try:
        bn = DiscreteBayesianNetwork.load(str(path), filetype="xmlbif")
    except FileNotFoundError:
        raise ModelError(f"{path}: network file not found") from None
    except Exception as e:  # pgmpy raises assorted parser errors
        raise ModelError(f"{path}: not a readable XMLBIF network: {e}") from None
    states: dict[str, list[str]] = {}
    tables: dict[str, tuple[list[str], np.ndarray]] = {}
    for cpd in bn.get_cpds():
        v = cpd.variable
        states[v] = [str(s) for s in cpd.state_names[v]]
        parents = [str(p) for p in cpd.variables[1:]]
        card = [len(cpd.state_names[n]) for n in cpd.variables]
        tables[v] = (parents, np.asarray(cpd.values, dtype=np.float64).reshape(card))
    return states, tables, bn


def pc_structure(df: pd.DataFrame, alpha: float = 0.05) -> list[tuple[str, str]]:
    """pgmpy's PC (chi-square test) on discrete data: the learned edges (benchmark baseline)."""
    _pgmpy()
    from pgmpy.causal_discovery import PC

    est = PC(ci_test="chi_square", significance_level=alpha)
    est.fit(df)
    return [tuple(e) for e in est.causal_graph_.edges()]


def mle_fit(df: pd.DataFrame, edges: list[tuple[str, str]], nodes: list[str], states: dict[str, list[str]]):
    """pgmpy DiscreteMLE fit of the DAG `edges` on `df` (benchmark baseline)."""
    DiscreteBayesianNetwork, _ = _pgmpy()
    from pgmpy.parameter_estimator import DiscreteMLE

    bn = DiscreteBayesianNetwork()
    bn.add_nodes_from(nodes)
    bn.add_edges_from(edges)
    bn.fit(df, estimator=DiscreteMLE(state_names=states, n_jobs=1))
    return bn


def predict(bn, df: pd.DataFrame) -> pd.DataFrame:
    """pgmpy's MAP prediction of the variables of `bn` missing from `df`, one process (benchmark baseline)."""
    import contextlib
    import io

    with contextlib.redirect_stderr(io.StringIO()):  # pgmpy's predict always draws a progress bar
        return bn.predict(df, n_jobs=1)


def mutilated_query(bn, target: str, evidence: dict[str, str], do: dict[str, str]) -> dict[str, float]:
    """P(target | evidence, do(do)) by variable elimination on the mutilated network."""
    _, TabularCPD = _pgmpy()
    from pgmpy.inference import VariableElimination

    m = bn.copy()
    for v, val in do.items():
        for p in list(m.get_parents(v)):
            m.remove_edge(p, v)
        names = m.get_cpds(v).state_names[v]
        m.remove_cpds(m.get_cpds(v))
        m.add_cpds(TabularCPD(v, len(names), [[1.0 if s == val else 0.0] for s in names], state_names={v: names}))
    q = VariableElimination(m).query([target], evidence={**evidence, **do}, show_progress=False)
    names = q.state_names[target]
    return {str(s): float(p) for s, p in zip(names, q.values)}
