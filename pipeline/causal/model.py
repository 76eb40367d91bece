"""The causal Bayesian network of a task: learning it, saving it, loading it, querying it.

Load API (what explain, sim2real and review use)::

    from pipeline.causal.model import CausalModel, fit_model
    m = fit_model(df, spec, params)         # df: trials (schema.trials_schema(spec) columns;
                                            # `source` optional), params: LearnParams or None
    m.save(dir); m = CausalModel.load(dir)  # load gives exactly the same probabilities
    m.spec: TaskSpec; m.outcome: str; m.nodes: list[str] (outcome last)
    m.edges: list[(parent, child)]; m.parents(node) -> list[str]
    m.hand_oriented: list[(a, b)]           # arcs directed by the `orient` param
    m.arc_origin: {(a, b): how}             # v-structure | meek | knowledge | required | orient | deterministic | gate
    m.states(var) -> list[str]              # interval labels ("x1".."x5"), categories, or
                                            # "False"/"True" for the outcome, in order
    m.intervals: {var: Intervals}           # continuous vars: .edges (metres, k+1), .labels,
                                            # .describe() (cm), .index(v) -> (i, outside),
                                            # .midpoint(i), .bounds(i) -> (lo, hi) metres
    m.to_states({var: value}) -> ({var: state}, [vars outside the trained range])
    m.p_goal(evidence={var: state}, do={var: state}) -> float
                                            # P(outcome in X_goal | evidence, do(do)); other
                                            # variables are marginalized through the graph
    m.outcome_cpt() -> (parents, table)     # P(goal | parents), shape [len(states(p)) ...]
    m.for_outcome(node, goal_states)        # a view rating another node (an action's own
                                            # outcome): outcome, p_goal, support refer to it
    m.support(var=None, config={}) -> int   # training rows with that parent configuration
                                            # of var (default: the outcome)
    m.supported(var=None, config={}) -> bool
    m.cpt(var) -> CPT                       # .parents, .table (r_var, *r_parents), .support
    m.bn                                    # pgmpy DiscreteBayesianNetwork

`p_goal` works on the exact joint distribution, precomputed with numpy (for `do`, the
product of the CPTs of the non-intervened nodes, cached per set of intervened variables), so
a query is an index and a sum (tens of microseconds); for joints above `MAX_JOINT_CELLS` it
falls back to pgmpy's variable elimination on the mutilated network.

Files of a saved model (`save`): network.bifxml (XMLBIF) and network.bif (BIF), the same
network (the CPTs; unsupported parent configurations hold the uniform distribution; `load`
reads the XMLBIF, pgmpy parses it ~1000x faster than BIF), model.json (task, nodes, states, arcs and
how each was oriented, training summary), intervals.json, support.json (rows per parent
configuration, and the unsupported ones), params.json, dag.txt, p_by_category.json.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

from typing import TYPE_CHECKING

import numpy as np

from pipeline import schema
from pipeline.atomic import atomic_dir
from pipeline.causal import bn as bnlib
from pipeline.causal.counts import Marginals
from pipeline.causal.data import Encoded, encode_table, frame_source
from pipeline.causal.discretize import Intervals
from pipeline.causal.gs import Knowledge, Structure, check_acyclic, grow_shrink
from pipeline.causal.parameters import CPT, estimate_cpts
from pipeline.causal.params import LearnParams
from pipeline.causal.xmlbif import write_xmlbif
from pipeline.errors import ModelError, QueryError, TableError
from pipeline.tasks import TaskSpec, load_task

if TYPE_CHECKING:  # annotations only: pandas costs a second to import
    import pandas as pd

FORMAT_VERSION = schema.MODEL_FORMAT_VERSION
MAX_JOINT_CELLS = 4_000_000
NETWORK_FILE = schema.NETWORK_FILE
BIF_FILE = schema.BIF_FILE
MODEL_FILE = "model.json"
INTERVALS_FILE = "intervals.json"
SUPPORT_FILE = "support.json"
PARAMS_FILE = "params.json"
DAG_TEXT_FILE = "dag.txt"
DAG_PNG_FILE = "dag.png"
CV_FILE = "cv.json"
VARIANTS_FILE = "variants.json"
P_BY_CATEGORY_FILE = "p_by_category.json"
# model.json keys of an adapted model (pipeline/adapt.py).
ADAPTATION_KEYS = ("adapted_from", "robot", "trial_ids", "adaptation")


def outcome_state(value: bool) -> str:
    """State name of an outcome value."""
    return "True" if bool(value) else "False"


@dataclass
class CausalModel:
    """A learned causal Bayesian network of one task (see the module docstring)."""

    spec: TaskSpec
    nodes: list[str]
    state_names: dict[str, list[str]]
    intervals: dict[str, Intervals]
    cpts: dict[str, CPT]
    arc_origin: dict[tuple[str, str], str]
    # Training summary: rows, dropped rows, learning diagnostics.
    training: dict = field(default_factory=dict)
    # The LearnParams used, as a dict.
    params: dict = field(default_factory=dict)
    # Set on a model adapted to one robot (pipeline/adapt.py): adapted_from, robot,
    # trial_ids, adaptation; written into model.json as top-level keys.
    adaptation: dict = field(default_factory=dict)
    # A view whose outcome is another node (an action's own outcome): (node, goal states);
    # None: the task's outcome. Made by `for_outcome`; never saved.
    target: tuple[str, tuple[str, ...]] | None = None
    # Per rated node, per physics variant of the training trials: successes and trials per
    # parent cell (pipeline/explain/robust.py); saved as variants.json; None: one physics.
    variant_counts: dict | None = None

    def __post_init__(self) -> None:
        self._axis = {n: i for i, n in enumerate(self.nodes)}
        self._kernels: dict[frozenset, np.ndarray] = {}

    def for_outcome(self, node: str, goal_states: tuple[str, ...] | list[str]) -> "CausalModel":
        """The same network read with `node` as the outcome and `goal_states` as X_goal (an
        action's own outcome: P, the CPT fast path and support then refer to that node). The
        view shares the CPTs and the cached joint kernels."""
        self._check_node(node)
        bad = [g for g in goal_states if g not in self.state_names[node]]
        if bad:
            raise QueryError(f"{node}: goal state(s) {bad} are not among {self.state_names[node]}")
        if node == self.spec.outcome.name and list(goal_states) == [outcome_state(g) for g in self.spec.outcome.goal]:
            return self
        from dataclasses import replace

        view = replace(self, target=(node, tuple(goal_states)))
        view._kernels = self._kernels
        return view

    # --- graph --------------------------------------------------------------------------
    @property
    def outcome(self) -> str:
        return self.target[0] if self.target else self.spec.outcome.name

    @property
    def edges(self) -> list[tuple[str, str]]:
        return [(p, v) for v in self.nodes for p in self.cpts[v].parents]

    def parents(self, node: str) -> list[str]:
        self._check_node(node)
        return list(self.cpts[node].parents)

    @property
    def hand_oriented(self) -> list[tuple[str, str]]:
        return [a for a in self.edges if self.arc_origin.get(a) == "orient"]

    def states(self, var: str) -> list[str]:
        self._check_node(var)
        return list(self.state_names[var])

    def cpt(self, var: str) -> CPT:
        self._check_node(var)
        return self.cpts[var]

    @property
    def goal_states(self) -> list[str]:
        if self.target:
            return list(self.target[1])
        return [outcome_state(g) for g in self.spec.outcome.goal]

    # --- values -> states ---------------------------------------------------------------
    def to_states(self, values: dict) -> tuple[dict[str, str], list[str]]:
        """Raw values (metres, categories, outcome bools) -> state names, and the variables
        whose value lies outside the trained range (mapped to the end interval). Variables of
        the spec that are not model nodes (experiment-only knobs) are ignored."""
        out: dict[str, str] = {}
        outside: list[str] = []
        spec_vars = set(self.spec.variable_names)
        for var, value in values.items():
            if var not in self._axis:
                if var in spec_vars:
                    continue
                raise QueryError(f"{var!r} is not a variable of task {self.spec.name}; nodes: {', '.join(self.nodes)}")
            if value is None or (isinstance(value, float) and np.isnan(value)):
                raise QueryError(f"{var}: missing value")
            if var == self.outcome:
                out[var] = outcome_state(value)
            elif var in self.intervals:
                try:
                    i, off = self.intervals[var].index(float(value))
                except (TypeError, ValueError, ModelError):
                    raise QueryError(f"{var}: {value!r} is not a number") from None
                out[var] = self.state_names[var][i]
                if off:
                    outside.append(var)
            else:
                s = str(value)
                if s not in self.state_names[var]:
                    raise QueryError(f"{var}: {value!r} is not one of {self.state_names[var]}")
                out[var] = s
        return out, outside

    def column_states(self, var: str, values: list) -> list[tuple[str, bool] | None]:
        """`to_states` of one model variable over many values at once: (state, outside the
        trained range) per value, the same as `to_states({var: value})` gives; None where
        that raises (a missing, non-finite or unknown value). Interval variables are binned
        in one vectorized step (`Intervals.codes`, the bins of `Intervals.index`)."""
        self._check_node(var)
        iv = self.intervals.get(var) if var != self.outcome else None
        if iv is not None and all(type(x) in (float, int) for x in values):
            arr = np.asarray(values, dtype=np.float64)
            idx, off = iv.codes(arr)
            names = self.state_names[var]
            finite = np.isfinite(arr)
            return [
                (names[i], o) if ok else None
                for i, o, ok in zip(idx.tolist(), off.tolist(), finite.tolist())
            ]
        seen: dict = {}
        out: list[tuple[str, bool] | None] = []
        for x in values:
            key = (type(x), x)
            if key not in seen:
                try:
                    st, outside = self.to_states({var: x})
                    seen[key] = (st[var], var in outside)
                except (QueryError, TypeError):
                    seen[key] = None
            out.append(seen[key])
        return out

    # --- probabilities ------------------------------------------------------------------
    def p_goal(self, evidence: dict[str, str] | None = None, do: dict[str, str] | None = None) -> float:
        """P(outcome in X_goal | evidence, do(do)); states as in `states(var)`.

        A parent configuration of the outcome never seen in training contributes its uniform
        CPT column (0.5): check `supported(config=...)` before trusting such a value."""
        evidence, do = dict(evidence or {}), dict(do or {})
        both = set(evidence) & set(do)
        if both:
            raise QueryError(f"variables both observed and set by do(): {sorted(both)}")
        idx = self._index({**evidence, **do}, allow_outcome=False)
        if self._joint_cells > MAX_JOINT_CELLS:
            dist = bnlib.mutilated_query(self.bn, self.outcome, evidence, do)
            den = sum(dist.values())
            return float(sum(dist[g] for g in self.goal_states) / den)
        k = self._kernel(frozenset(do))
        sel = tuple(idx.get(n, slice(None)) for n in self.nodes)
        sub = k[sel]
        # Remaining axes keep node order; the outcome (never indexed) moves last (the task's
        # outcome is the last node already).
        ax = [n for n in self.nodes if n not in idx].index(self.outcome)
        if ax != sub.ndim - 1:
            sub = np.moveaxis(sub, ax, -1)
        dist = sub.reshape(-1, sub.shape[-1]).sum(axis=0)
        den = float(dist.sum())
        if den <= 0.0:
            raise QueryError(
                f"evidence {evidence} has probability 0 under the model (do: {do}); "
                f"use do() for settings the robot chooses"
            )
        goal = [self.state_names[self.outcome].index(g) for g in self.goal_states]
        return float(dist[goal].sum() / den)

    def outcome_cpt(self) -> tuple[list[str], np.ndarray]:
        """(parents of the outcome, P(goal | parents) with one axis per parent)."""
        c = self.cpts[self.outcome]
        goal = [self.state_names[self.outcome].index(g) for g in self.goal_states]
        return list(c.parents), c.table[goal].sum(axis=0)

    def support(self, var: str | None = None, config: dict[str, str] | None = None) -> int:
        """Training rows with parent configuration `config` of `var` (default: the outcome).
        Parents left out of `config` are summed over."""
        c = self.cpts[var or self.outcome]
        config = dict(config or {})
        extra = set(config) - set(c.parents)
        if extra:
            raise QueryError(f"{sorted(extra)} are not parents of {c.node} (parents: {list(c.parents)})")
        idx = self._index(config, allow_outcome=True)
        sel = tuple(idx.get(p, slice(None)) for p in c.parents)
        return int(np.sum(c.support[sel]))

    def supported(self, var: str | None = None, config: dict[str, str] | None = None) -> bool:
        """Whether training saw that parent configuration of `var` at least once."""
        return self.support(var, config) > 0

    def joint(self) -> np.ndarray:
        """The joint distribution, one axis per node (in `nodes` order)."""
        return self._kernel(frozenset())

    @property
    def _joint_cells(self) -> int:
        return int(np.prod([len(self.state_names[n]) for n in self.nodes], dtype=np.float64))

    def _kernel(self, do_vars: frozenset) -> np.ndarray:
        k = self._kernels.get(do_vars)
        if k is None:
            shape = [len(self.state_names[n]) for n in self.nodes]
            k = np.ones(shape)
            for v in self.nodes:
                if v in do_vars:
                    continue
                c = self.cpts[v]
                axes = [self._axis[v], *(self._axis[p] for p in c.parents)]
                order = np.argsort(axes)
                t = np.transpose(c.table, order)
                bshape = [1] * len(self.nodes)
                for a in axes:
                    bshape[a] = shape[a]
                k = k * t.reshape(bshape)
            self._kernels[do_vars] = k
        return k

    def _index(self, assignment: dict[str, str], allow_outcome: bool) -> dict[str, int]:
        idx = {}
        for var, state in assignment.items():
            if var not in self._axis:
                raise QueryError(f"{var!r} is not a node of the {self.spec.name} model; nodes: {', '.join(self.nodes)}")
            if var == self.outcome and not allow_outcome:
                raise QueryError(f"the outcome {var!r} cannot be evidence or do() of p_goal")
            names = self.state_names[var]
            if state not in names:
                raise QueryError(f"{var}: state {state!r} is not one of {names}")
            idx[var] = names.index(state)
        return idx

    def _check_node(self, node: str) -> None:
        if node not in self._axis:
            raise QueryError(f"{node!r} is not a node of the {self.spec.name} model; nodes: {', '.join(self.nodes)}")

    @cached_property
    def bn(self):
        """The network as a pgmpy DiscreteBayesianNetwork."""
        return bnlib.to_pgmpy(self.nodes, self.state_names, self.cpts)

    # --- reports ------------------------------------------------------------------------
    def p_by_category(self) -> dict[str, dict[str, float | None]]:
        """P(goal | var = category) for each categorical/ordinal node (None: probability 0)."""
        out: dict[str, dict[str, float | None]] = {}
        for v in self.nodes:
            if v == self.outcome or v in self.intervals:
                continue
            row: dict[str, float | None] = {}
            for s in self.state_names[v]:
                try:
                    row[s] = self.p_goal({v: s})
                except QueryError:
                    row[s] = None
            out[v] = row
        return out

    def dag_text(self) -> str:
        """The DAG as text: one line per arc with how it was oriented, then isolated nodes."""
        lines = [f"# {self.spec.name}: {len(self.nodes)} nodes, {len(self.edges)} arcs"]
        for a, b in self.edges:
            lines.append(f"{a} -> {b}    [{self.arc_origin.get((a, b), '?')}]")
        linked = {n for e in self.edges for n in e}
        for n in self.nodes:
            if n not in linked:
                lines.append(f"{n}    [isolated]")
        lines.append("")
        lines.append("bnlearn model string: " + self.model_string())
        return "\n".join(lines) + "\n"

    def model_string(self) -> str:
        """bnlearn's modelstring: [a][b|a:c]..."""
        parts = []
        for v in self.nodes:
            ps = self.cpts[v].parents
            parts.append(f"[{v}|{':'.join(ps)}]" if ps else f"[{v}]")
        return "".join(parts)

    def support_json(self) -> dict:
        out = {}
        for v in self.nodes:
            c = self.cpts[v]
            unsupported = []
            for cfg in zip(*np.nonzero(c.unsupported)) if c.parents else []:
                unsupported.append({p: self.state_names[p][int(i)] for p, i in zip(c.parents, cfg)})
            out[v] = {
                "parents": list(c.parents),
                "shape": list(c.support.shape),
                "support": c.support.reshape(-1).tolist(),  # C order: the last parent varies fastest
                "n_configurations": int(c.support.size),
                "n_unsupported": len(unsupported),
                "unsupported": unsupported,
                "cpt_in_unsupported": "uniform",
            }
        return out

    # --- persistence --------------------------------------------------------------------
    def save(self, directory: str | Path) -> None:
        """Write the model files into `directory` (replaced atomically)."""
        if self.target:
            raise ModelError(f"a view of the model with outcome {self.target[0]!r} is not saved; save the model itself")
        with atomic_dir(directory) as tmp:
            # Written without pgmpy (its import costs seconds); the same bytes as its writer.
            write_xmlbif(tmp / NETWORK_FILE, self.nodes, self.state_names, self.cpts)
            bnlib.save_bif(self.nodes, self.state_names, self.cpts, tmp / BIF_FILE, self.spec.name)
            meta = {
                "format_version": FORMAT_VERSION,
                "task": self.spec.name,
                "outcome": self.outcome,
                "goal_states": self.goal_states,
                "nodes": self.nodes,
                "states": self.state_names,
                "arcs": [{"from": a, "to": b, "origin": self.arc_origin.get((a, b), "?")} for a, b in self.edges],
                "hand_oriented": [list(a) for a in self.hand_oriented],
                "training": self.training,
            }
            meta.update(self.adaptation)
            _dump(tmp / MODEL_FILE, meta)
            _dump(tmp / INTERVALS_FILE, {v: iv.to_json() for v, iv in self.intervals.items()})
            _dump(tmp / SUPPORT_FILE, self.support_json())
            _dump(tmp / PARAMS_FILE, self.params)
            (tmp / DAG_TEXT_FILE).write_text(self.dag_text())
            _dump(tmp / P_BY_CATEGORY_FILE, self.p_by_category())
            if self.variant_counts is not None:
                (tmp / VARIANTS_FILE).write_text(json.dumps(self.variant_counts, indent=1, sort_keys=True) + "\n")

    @classmethod
    def load(cls, directory: str | Path, spec: TaskSpec | None = None) -> "CausalModel":
        """Read a model saved by `save`. `spec` defaults to the shipped task named in model.json."""
        d = Path(directory)
        meta = schema.read_model_json(d / MODEL_FILE)
        if meta.get("format_version") != FORMAT_VERSION:
            raise ModelError(f"{d / MODEL_FILE}: format_version {meta.get('format_version')!r}, expected {FORMAT_VERSION}")
        spec = spec or load_task(meta["task"])
        if spec.name != meta["task"]:
            raise ModelError(f"{d}: model of task {meta['task']!r}, spec given is {spec.name!r}")
        states, tables, bn = bnlib.load_xmlbif(d / NETWORK_FILE)
        nodes = list(meta["nodes"])
        if set(states) != set(nodes):
            raise ModelError(f"{d / NETWORK_FILE}: nodes {sorted(states)} differ from model.json {sorted(nodes)}")
        support = schema.read_model_json(d / SUPPORT_FILE)
        cpts = {}
        for v in nodes:
            parents, table = tables[v]
            s = support.get(v)
            if s is None or s["parents"] != parents:
                raise ModelError(f"{d / SUPPORT_FILE}: entry of {v!r} missing or parents differ from the network")
            if states[v] != meta["states"][v]:
                raise ModelError(f"{d}: states of {v!r} differ between network and model.json")
            cpts[v] = CPT(
                node=v,
                parents=tuple(parents),
                table=table,
                support=np.asarray(s["support"], dtype=np.int64).reshape(s["shape"]),
            )
        intervals = {v: Intervals.from_json(raw) for v, raw in schema.read_model_json(d / INTERVALS_FILE).items()}
        arc_origin = {(a["from"], a["to"]): a["origin"] for a in meta["arcs"]}
        m = cls(
            spec=spec,
            nodes=nodes,
            state_names={v: list(meta["states"][v]) for v in nodes},
            intervals=intervals,
            cpts=cpts,
            arc_origin=arc_origin,
            training=meta.get("training", {}),
            params=schema.read_model_json(d / PARAMS_FILE),
            adaptation={k: meta[k] for k in ADAPTATION_KEYS if k in meta},
            variant_counts=schema.read_model_json(d / VARIANTS_FILE) if (d / VARIANTS_FILE).exists() else None,
        )
        if bn is not None:
            m.__dict__["bn"] = bn
        return m


def _dump(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=2, allow_nan=False) + "\n")


# --- learning -----------------------------------------------------------------------------
def knowledge_of(spec: TaskSpec, params: LearnParams) -> Knowledge:
    """Background knowledge: the spec's outcome is a sink and its randomized variables roots,
    plus, for a multi-action task, its temporal tiers (`temporal_arcs`), unless
    `params.knowledge` is false; plus the params' required, forbidden and orient arcs."""
    required, forbidden = temporal_arcs(spec) if params.knowledge else ((), ())
    return Knowledge(
        sink=spec.outcome.name if params.knowledge else None,
        roots=tuple(v.name for v in spec.model_variables if v.randomized and spec.gate_of(v.name) is None)
        if params.knowledge else (),
        required=tuple(required) + tuple(tuple(a) for a in params.required),
        forbidden=tuple(forbidden) + tuple(tuple(a) for a in params.forbidden),
        orient=tuple(tuple(a) for a in params.orient),
    )


def temporal_arcs(spec: TaskSpec) -> tuple[list[tuple[str, str]], list[tuple[str, str]]]:
    """(required, forbidden) arcs of a multi-action task's temporal tiers, over model nodes:
    nothing of a later action causes anything of an earlier one; an action's outcome causes
    no setting of its own action (the next action may depend on it), and a state measured
    after an action (where its cube came to rest, also when it fell) does not cause that
    action's outcome: both are results of the action, and the outcome decides the state
    (a cube that fell rests on the table), so the arc may only run outcome -> state. The
    outcome's candidates are then the action's own settings (its offset relative to the cube
    below) and the states the earlier actions left (where the cube below rests); a randomized variable of
    action i > 1 is drawn at random when the action is attempted, so its only parents are
    what decides whether it is (its `na` state): the previous action's outcome if that is a
    model node (required), else variables of the previous action. Empty for a single-action
    task."""
    if not spec.actions:
        return [], []
    nodes = spec.model_nodes
    outcomes = {a.outcome for a in spec.actions}
    required, forbidden = [], []
    for b in nodes:
        gate = spec.gate_of(b) if b != spec.outcome.name else None
        gated = gate is not None and spec.variable(b).randomized
        if gated and gate in nodes:
            required.append((gate, b))
        for a in nodes:
            if a == b:
                continue
            if spec.tier(a) > spec.tier(b):
                forbidden.append((a, b))
            elif a in outcomes and spec.tier(a) == spec.tier(b) and not _measured(spec, b):
                forbidden.append((a, b))
            elif b in outcomes and spec.tier(a) == spec.tier(b) and _measured(spec, a):
                forbidden.append((a, b))
            elif gated and (a != gate if gate in nodes else spec.tier(a) != spec.tier(b) - 1):
                forbidden.append((a, b))
    return required, forbidden


def _measured(spec: TaskSpec, name: str) -> bool:
    """A measured state variable (not an action's outcome, not the task's outcome)."""
    if name == spec.outcome.name or name in {a.outcome for a in spec.actions}:
        return False
    return spec.variable(name).is_measured


def learn_structure(marginals: Marginals, nodes: list[str], spec: TaskSpec, params: LearnParams) -> Structure:
    """Grow-Shrink (or PC-stable, `algorithm: pc`) with the task's background knowledge
    (undirected arcs are left in `Structure.undirected` for the caller to judge). A
    multi-action task whose action outcomes are model nodes is learned per action context
    (`learn_by_context`)."""
    if params.knowledge and action_outcome_nodes(spec, nodes):
        return learn_by_context(marginals, nodes, spec, params)
    return _learner(params)(marginals, nodes, knowledge_of(spec, params), params.alpha)


def _learner(params: LearnParams):
    if params.algorithm == "pc":
        from pipeline.causal.pc import pc_stable

        return pc_stable
    return grow_shrink


def action_outcome_nodes(spec: TaskSpec, nodes: list[str]) -> list[str]:
    """The outcomes of a multi-action task's actions that are model nodes, in time order."""
    return [a.outcome for a in spec.actions if a.outcome in nodes]


def context_gate(spec: TaskSpec, nodes: list[str], node: str) -> str | None:
    """The gate of a node: the latest action-outcome node of an earlier tier (the node exists,
    i.e. is not `na` / not attempted / a failure of the task, only where it is a success);
    None for the first action's nodes."""
    gates = [g for g in action_outcome_nodes(spec, nodes) if spec.tier(g) < spec.tier(node)]
    return gates[-1] if gates else None


def context_table(marginals: Marginals, nodes: list[str], gate: str | None, code: int = 0) -> tuple[np.ndarray, list[str]]:
    """Counts over `nodes` on the rows where `gate` is in state `code` (all rows without a
    gate), each axis cut to the states seen there; nodes with fewer than two such states
    dropped. (table, the nodes kept)."""
    if gate is None:
        t = marginals.of(list(nodes))
    else:
        t = marginals.of([*nodes, gate])[..., code]
    keep = []
    for ax, n in enumerate(nodes):
        seen = np.flatnonzero(t.sum(axis=tuple(a for a in range(t.ndim) if a != ax)))
        t = np.take(t, seen, axis=ax)
        keep.append(len(seen) >= 2)
    if not all(keep):
        drop = tuple(a for a, k in enumerate(keep) if not k)
        t = t.sum(axis=drop)
    return t, [n for n, k in zip(nodes, keep) if k]


def learn_by_context(marginals: Marginals, nodes: list[str], spec: TaskSpec, params: LearnParams) -> Structure:
    """Context-specific learning of a multi-action task whose action outcomes are nodes.

    Action i happens only where the previous action succeeded: there (and only there) its
    variables have values; elsewhere they are `na` / not attempted, a function of the gate.
    Those functional rows break the CI tests, so the parents of the nodes of each context (the
    nodes with the same gate, `context_gate`) are learned from the rows where the gate is a
    success: Grow-Shrink (or PC) over those nodes and every earlier node that varies there
    (earlier action outcomes are all successes there), with the temporal tiers, every
    randomized variable a root, the task outcome a sink. The settings of an earlier action
    that left a measured state node are not candidates in a later context: they act on later
    actions through that state (what the next action inherits). Each node of the context
    keeps the parents learned in its context, plus its gate (origin `gate`: known from the
    spec). Arcs among the earlier nodes come from their own contexts."""
    from pipeline.tasks import ACTION_SUCCESS

    know = knowledge_of(spec, params)
    outcomes = action_outcome_nodes(spec, nodes)
    # The settings of earlier actions that left a measured state: they act on later actions
    # through it (the state the next action inherits), so they are not candidates there.
    measured_tiers = {spec.tier(n) for n in nodes if n not in outcomes and n != spec.outcome.name
                      and spec.variable(n).is_measured}
    settings = {v.name for v in spec.model_variables if v.name in nodes and not v.is_measured
                and spec.tier(v.name) in measured_tiers}
    out = Structure(nodes=list(nodes))
    groups: dict[str | None, list[str]] = {}
    for n in nodes:
        groups.setdefault(context_gate(spec, nodes, n), []).append(n)
    for gate, members in groups.items():
        last = max(spec.tier(n) for n in members)
        first = min(spec.tier(n) for n in members)
        ctx = [n for n in nodes if spec.tier(n) <= last
               and not (n in outcomes and gate is not None and spec.tier(n) <= spec.tier(gate))
               and not (spec.tier(n) < first and n in settings)]
        code = spec.variable(gate).categories.index(ACTION_SUCCESS) if gate is not None else 0
        # The action's outcome is learned without the states measured after its own action:
        # where its cube came to rest follows from whether it fell (a near-copy of the outcome
        # that would stand in for its causes, the offset over the cube below and where that
        # cube rests). Those states get their parents (the outcome among them) from the whole
        # context.
        ending = [n for n in members if n in outcomes or n == spec.outcome.name]
        results = {n for n in ctx if spec.tier(n) == last and _measured(spec, n)}
        runs = [(ctx, [m_ for m_ in members if m_ not in ending or not results])]
        if ending and results:
            runs.append(([n for n in ctx if n not in results], ending))
        for nodes_, targets in runs:
            s = _context_run(marginals, nodes_, gate, code, know, spec, params)
            out.n_tests += s.n_tests
            for (a, b), how in s.arcs.items():
                if b in targets:
                    out.arcs[(a, b)] = how
            out.undirected += [e for e in s.undirected if set(e) & set(targets)]
            out.removed += [e for e in s.removed if set(e) & set(targets)]
            out.orient_unused += s.orient_unused
            for m_ in targets:
                if m_ in s.markov_blankets:
                    out.markov_blankets[m_] = s.markov_blankets[m_]
                if m_ in s.deterministic:
                    out.deterministic[m_] = s.deterministic[m_]
        for m_ in members:
            if gate is not None:
                out.arcs[(gate, m_)] = "gate"
    check_acyclic(out.nodes, list(out.arcs))
    return out


def _context_run(marginals: Marginals, ctx: list[str], gate: str | None, code: int, know: Knowledge, spec: TaskSpec,
                 params: LearnParams) -> Structure:
    """The learner on the rows where `gate` is in state `code`, over `ctx` (the knowledge
    restricted to it, every randomized variable a root)."""
    table, ctx = context_table(marginals, ctx, gate, code)
    inner = Knowledge(
        sink=know.sink if know.sink in ctx else None,
        roots=tuple(v.name for v in spec.model_variables if v.randomized and v.name in ctx),
        required=tuple(a for a in know.required if a[0] in ctx and a[1] in ctx),
        forbidden=tuple(a for a in know.forbidden if a[0] in ctx and a[1] in ctx),
        orient=tuple(a for a in know.orient if a[0] in ctx and a[1] in ctx),
    )
    return _learner(params)(Marginals(table, ctx), ctx, inner, params.alpha)


def require_dag(s: Structure, spec: TaskSpec) -> None:
    """ModelError naming each undirected arc and the param that fixes it; or a cycle."""
    if s.undirected:
        arcs = ", ".join(f"{a} - {b}" for a, b in s.undirected)
        fixes = ", ".join(f"[{a}, {b}] or [{b}, {a}]" for a, b in s.undirected)
        raise ModelError(
            f"the data cannot orient {len(s.undirected)} arc(s): {arcs}. Direct each by domain "
            f"knowledge in params.yaml, learn.tasks.{spec.name}.orient: add {fixes}"
        )
    check_acyclic(s.nodes, list(s.arcs))


def fit_encoded(enc: Encoded, spec: TaskSpec, params: LearnParams) -> CausalModel:
    """Learn structure and parameters from encoded training counts."""
    marg = Marginals(enc.total, enc.nodes)
    s = learn_structure(marg, enc.nodes, spec, params)
    require_dag(s, spec)
    parents = {v: s.parents(v) for v in enc.nodes}
    cpts = estimate_cpts(marg, parents, params.estimator, params.ess)
    training = {
        "n_rows": enc.n_rows,
        "n_sim_rows": enc.n_sim_rows,
        "n_dropped": enc.n_dropped,
        "dropped_by_column": enc.dropped,
        "n_ci_tests": s.n_tests,
        "markov_blankets": s.markov_blankets,
        "removed_by_knowledge": [list(e) for e in s.removed],
        "orient_unused": s.orient_unused,
        "deterministic_children": s.deterministic,
    }
    return CausalModel(
        spec=spec,
        nodes=list(enc.nodes),
        state_names={k: list(v) for k, v in enc.states.items()},
        intervals=dict(enc.intervals),
        cpts=cpts,
        arc_origin=dict(s.arcs),
        training=training,
        params=params.model_dump(mode="json"),
    )


def fit_model(df: pd.DataFrame, spec: TaskSpec, params: LearnParams | None = None) -> CausalModel:
    """Learn the causal model of `spec` from the sim rows of a trials DataFrame."""
    params = params or LearnParams()
    missing = [n for n in spec.model_nodes if n not in df.columns]
    if missing:
        raise TableError(f"trials frame lacks model column(s) of task {spec.name!r}: {', '.join(missing)}")
    cols = [c for c in ["trial_id", "source", *spec.model_nodes] if c in df.columns]
    enc = encode_table(frame_source(df[cols], params.batch_size), spec, params.model_copy(update={"cv": params.cv.model_copy(update={"folds": 0})}), "trials frame")
    return fit_encoded(enc, spec, params)
