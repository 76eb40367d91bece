"""The closest successful parametrization: breadth-first search over interval changes
(the paper's Algorithm 1), on any model that offers the small `ExplainModel` protocol.

A search state ("node") gives every variable of the failure a state (an interval label such
as "x4", or a category). A child differs from its parent in one variable: an ordered
variable (continuous, discretized; or ordinal) moves to an adjacent interval, lower first,
then higher; a categorical one to any other category, in spec order. Variables are tried in
the order of `priority`, then in spec order for those it does not list.

Probability of a node: P(outcome in X_goal | do(set), evidence). The changed variables
(those whose state differs from the failure's) are intervened on; so are the given
variables that the robot can act on and that a changed variable causes: "everything else
unchanged" means the robot holds them (a change of the container's size keeps the height it
was given, so a fix needing both reads "too small and too high", as in Table I). Given
variables that a changed variable causes and the robot cannot set (a curvature class under a
change of the container type) are released and marginalized. Every other given state is
evidence. Consequence for derived variables: with the measured sizes given, the type is
d-separated from the outcome, so a type change alone cannot fix a failure; when the sizes are
not given, do(type) acts through them (marginalized), and a type change can be the fix ("a
bowl would have worked"). docs/explain.md works these cases through for the shipped tasks.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from functools import cached_property
from typing import Mapping, NamedTuple, Protocol, Sequence

from pipeline.errors import QueryError
from pipeline.tasks import ABSENT, ACTION_SUCCESS, TaskSpec

# Largest grid of searched-variable states precomputed for the fast path (above: nodes are
# tuples, as in the general path).
MAX_GRID = 20_000


class ExplainModel(Protocol):
    """What the search needs from a causal model (pipeline.causal.model.CausalModel has it)."""

    spec: TaskSpec
    outcome: str
    nodes: list[str]

    def parents(self, node: str) -> list[str]: ...

    def states(self, var: str) -> list[str]: ...

    def p_goal(self, evidence: dict[str, str], do: dict[str, str] = ...) -> float: ...

    def support(self, var: str, config: dict[str, str]) -> int: ...

    # Optional: outcome_cpt() -> (parents, P(goal | parents) array), a fast path for P.


@dataclass(frozen=True)
class SearchSettings:
    """Parameters of one search."""

    # Success threshold: a solution has P(outcome in X_goal | ...) > epsilon.
    epsilon: float = 0.8
    # A solution's outcome-parent configuration must have at least this many training rows.
    min_support: int = 20
    # Deepest level searched (number of single-interval steps from the failure).
    max_changes: int = 8
    # Most nodes generated before giving up.
    max_nodes: int = 20000
    # Variables tried first, in this order; the others follow in spec order.
    priority: tuple[str, ...] = ()
    # Variables never changed, whatever the spec says (held as evidence): e.g. the history
    # of earlier actions when advising the next one.
    fixed: tuple[str, ...] = ()
    # Among the solutions at the minimal depth, the first is one changing the fewest
    # variables (then breadth-first order): a sequence task's explanation blames an earlier
    # action only when the failed action's own change does not suffice as well.
    fewest_variables: bool = False
    # What the lab can do (pipeline/explain/inventory.py): per variable, the states a change
    # may take, as (variable, states) pairs; a variable not listed may take any state. A
    # step of an ordered variable goes to the nearest allowed state below or above.
    allowed: tuple[tuple[str, tuple[str, ...]], ...] = ()
    # Groups of variables set together by one object the lab has (a container's type, size
    # and height), as (variables, allowed state tuples) pairs: a node that changes any of a
    # group's variables is a solution only if the group's states are one of the tuples.
    joint: tuple[tuple[tuple[str, ...], frozenset[tuple[str, ...]]], ...] = ()


@dataclass(frozen=True)
class Solution:
    """One parametrization that reaches epsilon."""

    states: dict[str, str]
    p: float
    # Variables whose state differs from the failure's, in search priority order.
    changed: tuple[str, ...]
    depth: int
    node_id: int


@dataclass(frozen=True)
class _Frame:
    """What the nodes of one search share: the failure's states and the searched variables."""

    start: dict[str, str]
    order: tuple[str, ...]
    labels: tuple[tuple[str, ...], ...]

    def states(self, values: tuple[int, ...]) -> dict[str, str]:
        out = dict(self.start)
        out.update(zip(self.order, map(tuple.__getitem__, self.labels, values)))
        return out


class TreeNode(NamedTuple):
    """A node of the search tree (for review): `parent` is None at the root (the failure).

    A named tuple: a search makes one per node, and it is the cheapest record to build."""

    id: int
    parent: int | None
    changed_var: str | None
    p: float
    supported: bool
    solution: bool
    # State indices of the searched variables (frame.order); `states` spells them out.
    values: tuple[int, ...]
    frame: _Frame

    @property
    def states(self) -> dict[str, str]:
        return self.frame.states(self.values)

    def __repr__(self) -> str:
        return (
            f"TreeNode(id={self.id}, parent={self.parent}, changed_var={self.changed_var!r}, p={self.p}, "
            f"supported={self.supported}, solution={self.solution})"
        )


@dataclass(frozen=True)
class SearchResult:
    """Outcome of one search."""

    start: dict[str, str]
    p_now: float
    found: bool
    # The first solution in breadth-first order (None if nothing reached epsilon).
    solution: Solution | None
    # The other solutions at the same depth, most probable first.
    others: tuple[Solution, ...]
    # Highest P among supported nodes visited (the failure included).
    best_p: float
    nodes_expanded: int
    # Variables the search could change (actionable ancestors of the outcome that were given).
    searchable: tuple[str, ...]
    # Why the search stopped without a solution: "", "exhausted", "max_changes", "max_nodes",
    # "unreachable" (no supported configuration of the outcome's parents reaches epsilon at
    # all: nothing is searched), "not_searched".
    stop_reason: str = ""
    # The tree's nodes as (id, parent, changed_var, p, supported, solution, values) rows, and
    # what they share; `tree` builds the TreeNodes when first asked for.
    tree_rows: tuple[tuple, ...] = field(default=(), repr=False)
    frame: _Frame | None = field(default=None, repr=False, compare=False)
    # Per tree row, its searched (variable, state) pairs when the search ran on a grid (shared
    # tuples of the grid: `tree_dicts` then skips spelling out the states).
    tree_pairs: tuple = field(default=(), repr=False, compare=False)

    def tree_dicts(self) -> list[dict]:
        """The tree as plain dicts: id, parent, intervals (the node's states), changed_var, p,
        supported, solution (what `tree` holds, without building the TreeNodes)."""
        f = self.frame
        if f is None:
            return []
        start, order, labels, get = f.start, f.order, f.labels, tuple.__getitem__
        out = []
        if self.tree_pairs:
            for (cid, par, var, p, ok, sol, _), pairs in zip(self.tree_rows, self.tree_pairs):
                states = start.copy()
                states.update(pairs)
                out.append({"id": cid, "parent": par, "intervals": states, "changed_var": var, "p": p, "supported": ok, "solution": sol})
            return out
        for cid, par, var, p, ok, sol, values in self.tree_rows:
            states = dict(start)
            states.update(zip(order, map(get, labels, values)))
            out.append({"id": cid, "parent": par, "intervals": states, "changed_var": var, "p": p, "supported": ok, "solution": sol})
        return out

    @cached_property
    def tree(self) -> tuple[TreeNode, ...]:
        """The search tree in generation order (breadth first), the failure first."""
        frame = self.frame
        return tuple([TreeNode(*row, frame) for row in self.tree_rows])


def ancestors(model: ExplainModel, node: str) -> set[str]:
    """Every ancestor of `node` in the model's graph."""
    seen: set[str] = set()
    stack = list(model.parents(node))
    while stack:
        n = stack.pop()
        if n not in seen:
            seen.add(n)
            stack.extend(model.parents(n))
    return seen


def descendants(model: ExplainModel) -> dict[str, set[str]]:
    """node -> every descendant of it, for all nodes of the model."""
    children: dict[str, list[str]] = {n: [] for n in model.nodes}
    for n in model.nodes:
        for p in model.parents(n):
            children[p].append(n)
    out: dict[str, set[str]] = {}
    for n in model.nodes:
        seen: set[str] = set()
        stack = list(children[n])
        while stack:
            c = stack.pop()
            if c not in seen:
                seen.add(c)
                stack.extend(children[c])
        out[n] = seen
    return out


def connected(model: ExplainModel, node: str) -> set[str]:
    """Nodes joined to `node` by a path of the graph's skeleton (`node` included)."""
    nbrs: dict[str, set[str]] = {n: set() for n in model.nodes}
    for n in model.nodes:
        for p in model.parents(n):
            nbrs[n].add(p)
            nbrs[p].add(n)
    seen = {node}
    stack = [node]
    while stack:
        for m in nbrs[stack.pop()]:
            if m not in seen:
                seen.add(m)
                stack.append(m)
    return seen


def searchable_variables(model: ExplainModel, given: Sequence[str], priority: Sequence[str]) -> list[str]:
    """Given variables the robot can act on and that can change the outcome, in search order."""
    anc = ancestors(model, model.outcome)
    spec_order = [v.name for v in model.spec.model_variables]
    order = [v for v in priority if v in spec_order] + [v for v in spec_order if v not in priority]
    return [
        v for v in order if v in given and v in anc and model.spec.variable(v).actionable
    ]


class Explainer:
    """Runs searches on one model with one set of settings, caching P across searches.

    The cache is exact: P depends only on (evidence, do); and when every parent of the outcome
    is either given or intervened on, P is the outcome's CPT entry for that configuration
    (the parents block every other path), so those queries share one key per configuration.
    """

    def __init__(self, model: ExplainModel, settings: SearchSettings, cache: bool = True, remember: bool = True):
        self.model = model
        self.settings = settings
        # cache=False: ask the model at every node (a baseline); remember=False: search every
        # failure afresh even when an earlier one had the same states.
        self.cache = cache
        self.remember = remember and cache
        self.outcome_parents = tuple(model.parents(model.outcome))
        self._desc = descendants(model)
        self._actionable = {v.name for v in model.spec.model_variables if v.actionable}
        self._ordered = {
            v.name: v.kind in ("continuous", "ordinal") for v in model.spec.model_variables
        }
        self._states = {v: list(model.states(v)) for v in model.nodes if v != model.outcome}
        self._index = {v: {s: i for i, s in enumerate(st)} for v, st in self._states.items()}
        self._allowed = {v: {self._index[v][x] for x in states if x in self._index.get(v, {})}
                         for v, states in settings.allowed if v in self._index}
        self._p_cache: dict[tuple, float] = {}
        self._results: dict[tuple, SearchResult] = {}
        # Nodes linked to the outcome by some path of the graph; the others (e.g. colours the
        # outcome does not depend on) cannot change P and are left out of the search state.
        self.relevant = connected(model, model.outcome) - {model.outcome}
        # P(goal | outcome parents) as an array with one axis per parent, if the model has it.
        self._cpt = None
        if hasattr(model, "outcome_cpt"):
            cpt_parents, table = model.outcome_cpt()
            if tuple(cpt_parents) == self.outcome_parents:
                self._cpt = table
        self._support_cache: dict[tuple, int] = {}
        # The model's action-outcome nodes before its outcome, in time order, and the views
        # rating them (a sequence task; see _p_sequence).
        spec = model.spec
        last = spec.tier(model.outcome) if getattr(spec, "actions", ()) else 0
        self._action_outcomes = tuple(a.outcome for a in getattr(spec, "actions", ())
                                      if a.outcome in model.nodes and spec.tier(a.outcome) < last)
        self._views: dict[str, object] = {}
        # Outcome-parent configuration (state indices) -> (P, support), and the best supported
        # P over the configurations reachable with some parents held (see _reachable_best).
        self._cfg_cache: dict[tuple, tuple[float, int]] = {}
        self._best_cache: dict[tuple, float] = {}
        self._nbrs = {v: [self._neighbour_indices(v, i) for i in range(len(st))] for v, st in self._states.items()}
        # Search grids per searched-variable order, and (P, support) per grid code.
        self._grids: dict[tuple[str, ...], tuple | None] = {}
        self._grid_cache: dict[tuple, list[tuple[float, int]]] = {}
        self.queries = 0  # model.p_goal calls (cache misses)
        # A solution's sentence per (failure states, solution), and a failure's (search, sentence)
        # per states: filled by pipeline/explain/records.py when searches are remembered
        # (failures with the same states share their words too).
        self.sentences: dict[tuple, object] = {}

    # -- probabilities -------------------------------------------------------------------
    def query(self, start: Mapping[str, str], states: Mapping[str, str]) -> tuple[float, dict[str, str]]:
        """P(goal) of node `states` searched from failure `start`, and the outcome-parent
        configuration it determines (parents that are given or intervened on)."""
        changed = [v for v in states if states[v] != start[v]]
        below: set[str] = set()
        for v in changed:
            below |= self._desc[v]
        # Changed variables, and the actionable ones they cause (held by the robot), are set;
        # non-actionable consequences of a change are released; the rest is evidence.
        do = {v: s for v, s in states.items() if v in changed or (v in below and v in self._actionable)}
        evidence = {v: s for v, s in states.items() if v not in do and v not in below}
        # An earlier action's outcome that the change releases (it succeeded in the failure):
        # the fix counts on it succeeding again (see _p_sequence).
        held = tuple(o for o in self._action_outcomes if o in below and states.get(o) == ACTION_SUCCESS)
        fixed = {**evidence, **do}
        config = {p: fixed[p] for p in self.outcome_parents if p in fixed}
        if len(config) == len(self.outcome_parents):
            key: tuple = ("cpt", tuple(config[p] for p in self.outcome_parents))
        else:
            key = ("q", tuple(sorted(evidence.items())), tuple(sorted(do.items())), held)
        p = self._p_cache.get(key) if self.cache else None
        if p is None:
            self.queries += 1
            if key[0] == "cpt" and self._cpt is not None and self.cache:
                p = float(self._cpt[tuple(self._index[v][config[v]] for v in self.outcome_parents)])
            elif held:
                try:
                    p = self._p_sequence(evidence, do, held)
                except QueryError:  # evidence of probability 0: the given settings as interventions
                    p = self._p_sequence({}, {**evidence, **do}, held)
            else:
                try:
                    p = float(self.model.p_goal(evidence, do))
                except QueryError:
                    # The evidence has probability 0 under the model (e.g. a real trial's
                    # container combination never simulated): read every given setting as
                    # an intervention instead, which is always defined.
                    p = float(self.model.p_goal({}, {**evidence, **do}))
            if self.cache:
                self._p_cache[key] = p
        return p, config

    def _p_sequence(self, evidence: dict[str, str], do: dict[str, str], held: tuple[str, ...]) -> float:
        """P(every earlier action in `held` succeeds, then the outcome | do, evidence): the
        product P(o_1 | do, ev) P(o_2 | do, ev, o_1) ... P(goal | do, ev, o_1, ...), in time
        order. Marginalizing a released earlier outcome instead would weigh in its failure,
        after which the later actions never happen (`na`): a configuration never seen, whose
        CPT is the uniform placeholder."""
        p, cond = 1.0, dict(evidence)
        for o in held:
            view = self._views.get(o)
            if view is None:
                view = self._views[o] = self.model.for_outcome(o, (ACTION_SUCCESS,))
            p *= float(view.p_goal(dict(cond), dict(do)))
            if p == 0.0:  # the earlier action never succeeds there: nor does the rest
                return 0.0
            cond[o] = ACTION_SUCCESS
        return p * float(self.model.p_goal(cond, dict(do)))

    def support(self, config: Mapping[str, str]) -> int:
        """Training rows with this outcome-parent configuration (cached)."""
        key = tuple(sorted(config.items()))
        n = self._support_cache.get(key) if self.cache else None
        if n is None:
            n = int(self.model.support(self.model.outcome, dict(config)))
            if self.cache:
                self._support_cache[key] = n
        return n

    # -- the search ----------------------------------------------------------------------
    def search_cached(self, start: Mapping[str, str]) -> SearchResult:
        """`search(start)`, remembered: failures with the same states share one search."""
        if not self.remember:
            return self.search(start)
        key = tuple(sorted(start.items()))
        r = self._results.get(key)
        if r is None:
            r = self.search(start)
            self._results[key] = r
        return r

    def _neighbour_indices(self, var: str, i: int) -> list[int]:
        n = len(self._states[var])
        # ABSENT (an action not attempted) is a state of the data, never a correction.
        if ABSENT in self._states[var]:
            n = self._states[var].index(ABSENT)
        allowed = self._allowed.get(var)
        if allowed is None:
            if self._ordered.get(var, False):
                return [j for j in (i - 1, i + 1) if 0 <= j < n]
            return [j for j in range(n) if j != i]
        if self._ordered.get(var, False):
            below = [j for j in range(i - 1, -1, -1) if j in allowed][:1]
            above = [j for j in range(i + 1, n) if j in allowed][:1]
            return below + above
        return [j for j in range(n) if j != i and j in allowed]

    def neighbours(self, var: str, state: str) -> list[str]:
        """States one step from `state`: adjacent intervals (lower first) or other categories."""
        st = self._states[var]
        return [st[j] for j in self._nbrs[var][self._index[var][state]]]

    def _parent_determined(self, start: Mapping[str, str], order: Sequence[str]) -> bool:
        """Whether P of every node is the outcome CPT entry of its parents' states: every
        parent is given, and no change releases one (see the module docstring)."""
        if not self.cache or any(p not in start for p in self.outcome_parents):
            return False
        for v in order:
            if any(p in self._desc[v] and p not in self._actionable for p in self.outcome_parents):
                return False
        return True

    def _config_value(self, key: tuple[int, ...]) -> tuple[float, int]:
        """(P, support) of an outcome-parent configuration given as state indices."""
        r = self._cfg_cache.get(key)
        if r is None:
            config = {p: self._states[p][i] for p, i in zip(self.outcome_parents, key)}
            self.queries += 1
            if self._cpt is not None:
                p = float(self._cpt[key])
            else:
                p = float(self.model.p_goal({}, config))
            r = (p, int(self.model.support(self.model.outcome, config)))
            self._cfg_cache[key] = r
        return r

    def _reachable_best(self, slots: list[tuple[int | None, int]], order: Sequence[str]) -> float:
        """Highest supported P over every configuration of the searched parents (the others
        held at the failure's states); -inf if none is supported."""
        held = tuple(c if i is None else None for i, c in slots)
        best = self._best_cache.get(held)
        if best is None:
            best = float("-inf")
            ranges = [range(len(self._states[p])) if i is not None else (c,) for p, (i, c) in zip(self.outcome_parents, slots)]
            for key in itertools.product(*ranges):
                p, n = self._config_value(key)
                if n >= self.settings.min_support and p > best:
                    best = p
            self._best_cache[held] = best
        return best

    def _grid(self, order: tuple[str, ...]):
        """(digits, moves, strides, pairs) of the searched variables' state grid, or None if it
        is larger than MAX_GRID: code = sum of state index * stride; digits[code] the state
        indices; moves[code] the (variable, child code) pairs in the search's order;
        pairs[code] the (variable, state name) pairs of the code."""
        if order in self._grids:
            return self._grids[order]
        cards = [len(self._states[v]) for v in order]
        size = 1
        for c in cards:
            size *= c
        grid = None
        if size <= MAX_GRID:
            strides = [1] * len(order)
            for i in range(len(order) - 2, -1, -1):
                strides[i] = strides[i + 1] * cards[i + 1]
            digits = list(itertools.product(*(range(c) for c in cards)))
            nbrs = [self._nbrs[v] for v in order]
            moves = [
                [(var, code + (j - x[i]) * strides[i]) for i, var in enumerate(order) for j in nbrs[i][x[i]]]
                for code, x in enumerate(digits)
            ]
            names = [self._states[v] for v in order]
            pairs = [tuple(zip(order, [names[i][j] for i, j in enumerate(x)])) for x in digits]
            grid = (digits, moves, strides, pairs)
        self._grids[order] = grid
        return grid

    def _grid_values(self, order, held, slots, digits) -> list[tuple[float, int]]:
        """(P, support) of every code of the grid of `order`, the unsearched parents held."""
        key = (order, held)
        values = self._grid_cache.get(key)
        if values is None:
            values = [self._config_value(tuple(c if i is None else x[i] for i, c in slots)) for x in digits]
            self._grid_cache[key] = values
        return values

    def _joint_check(self, start: Mapping[str, str], order: Sequence[str], x0: tuple[int, ...], digits):
        """The goal test's object rule (SearchSettings.joint) for one search: a function of a
        node (a grid code when `digits` is given, else state indices) that is False when the
        node changes a group's variables to a tuple no object has; None without groups."""
        pos = {v: i for i, v in enumerate(order)}
        checks = []
        for names, combos in self.settings.joint:
            moving = [v for v in names if v in pos]
            if not moving:
                continue
            # Group variables the search holds must keep their given states.
            held = [(k, v) for k, v in enumerate(names) if v not in pos and v in start]
            ok = {tuple(self._index[v][c[names.index(v)]] for v in moving)
                  for c in combos if all(c[k] == start[v] for k, v in held)}
            idx = tuple(pos[v] for v in moving)
            checks.append((idx, tuple(x0[i] for i in idx), frozenset(ok)))
        if not checks:
            return None

        def joint_ok(y) -> bool:
            x = digits[y] if digits is not None else y
            for idx, x0g, ok in checks:
                g = tuple(x[i] for i in idx)
                if g != x0g and g not in ok:
                    return False
            return True

        return joint_ok

    def search(self, start: Mapping[str, str], expand: bool = True) -> SearchResult:
        """Breadth-first search from the failure's states `start` (model variable -> state).

        Goal test on generation, as in Algorithm 1; once a level holds a solution the level is
        completed so that every solution at the minimal depth is returned. `expand=False`
        evaluates the failure alone (a tree of one node).
        """
        s = self.settings
        start = dict(start)
        for v, st in start.items():
            if v not in self._index or st not in self._index[v]:
                raise KeyError(f"{v}={st!r} is not a state of the model")
        order = tuple(v for v in searchable_variables(self.model, list(start), s.priority) if v not in s.fixed)
        frame = _Frame(start, order, tuple(tuple(self._states[v]) for v in order))
        pos = {v: i for i, v in enumerate(order)}
        x0 = tuple(self._index[v][start[v]] for v in order)
        nbrs = [self._nbrs[v] for v in order]

        fast = self._parent_determined(start, order)
        if fast:
            # Per outcome parent: (its position among the searched variables, or None and
            # the failure's state index).
            slots = [(pos.get(p), self._index[p][start[p]]) for p in self.outcome_parents]

            def evaluate(x: tuple[int, ...]) -> tuple[float, int]:
                return self._config_value(tuple(c if i is None else x[i] for i, c in slots))

        else:

            def evaluate(x: tuple[int, ...]) -> tuple[float, int]:
                p, config = self.query(start, frame.states(x))
                return p, self.support(config)

        p0, n0 = evaluate(x0)
        supported0 = n0 >= s.min_support
        raw: list[tuple] = [(0, None, None, p0, supported0, False, x0)]
        best_p = p0 if supported0 else float("-inf")
        solutions: list[tuple[int, tuple[int, ...], float, int]] = []
        expanded = 0
        stop = "exhausted" if expand else "not_searched"
        if expand and fast:
            reachable = self._reachable_best(slots, order)
            if reachable <= s.epsilon:
                expand, stop = False, "unreachable"
                best_p = max(best_p, reachable)
        grid = self._grid(order) if expand and fast else None
        if grid is not None:
            # Nodes as integer codes on the precomputed grid of the searched variables: the
            # children of a code and (P, support) of every code are list lookups.
            digits, moves, strides, pairs = grid
            held = tuple(c if i is None else None for i, c in slots)
            values = self._grid_values(order, held, slots, digits)
            children = moves.__getitem__
            evaluate = values.__getitem__  # noqa: F811
            root = sum(a * b for a, b in zip(x0, strides))
        else:
            digits = None
            root = x0

            def children(x: tuple[int, ...]) -> list[tuple[str, tuple[int, ...]]]:
                return [(var, x[:i] + (j,) + x[i + 1 :]) for i, var in enumerate(order) for j in nbrs[i][x[i]]]

        joint_ok = self._joint_check(start, order, x0, digits)
        seen = {root}
        level = [(0, root)] if expand else []
        depth = 0
        eps, min_support, max_nodes = s.epsilon, s.min_support, s.max_nodes
        while level and not solutions:
            if depth >= s.max_changes:
                stop = "max_changes"
                break
            depth += 1
            nxt: list[tuple[int, tuple[int, ...]]] = []
            for node_id, x in level:
                expanded += 1
                for var, y in children(x):
                    if y in seen:
                        continue
                    if len(raw) >= max_nodes:
                        stop = "max_nodes"
                        break
                    seen.add(y)
                    p, n = evaluate(y)
                    ok = n >= min_support
                    is_sol = ok and p > eps and (joint_ok is None or joint_ok(y))
                    cid = len(raw)
                    raw.append((cid, node_id, var, p, ok, is_sol, y))
                    if ok and p > best_p:
                        best_p = p
                    if is_sol:
                        solutions.append((cid, y, p, depth))
                    nxt.append((cid, y))
                if stop == "max_nodes":
                    break
            if stop == "max_nodes":
                break
            level = nxt
        tree_pairs: tuple = ()
        if digits is not None:
            tree_pairs = (pairs[root], *[pairs[r[6]] for r in raw[1:]])
            raw = [r if r[0] == 0 else r[:6] + (digits[r[6]],) for r in raw]
            solutions = [(cid, digits[y], p, d) for cid, y, p, d in solutions]
        sols = [
            Solution(frame.states(y), p, tuple(v for v, a, b in zip(order, x0, y) if a != b), d, cid)
            for cid, y, p, d in solutions
        ]
        if s.fewest_variables:
            sols.sort(key=lambda x: len(x.changed))  # stable: breadth-first order within
        first = sols[0] if sols else None
        others = tuple(sorted(sols[1:], key=lambda x: -x.p))
        return SearchResult(
            start=start,
            p_now=p0,
            found=first is not None,
            solution=first,
            others=others,
            best_p=best_p if best_p != float("-inf") else p0,
            nodes_expanded=expanded,
            searchable=order,
            stop_reason="" if first else stop,
            tree_rows=tuple(raw),
            frame=frame,
            tree_pairs=tree_pairs,
        )
