"""Grow-Shrink structure learning (Margaritis & Thrun) from counts, as bnlearn's `gs`.

1. Markov blanket of each node: grow (add every node dependent on it given the blanket so
   far, until nothing changes), then shrink (remove every member independent of it given the
   rest), scanning in the order of the nodes as bnlearn's `gs.markov.blanket` does. Blankets
   are made symmetric (a pair stays only if each is in the other's blanket).
2. Neighbours: y in MB(x) is a neighbour of x unless some subset S of the smaller of
   MB(x) - {y}, MB(y) - {x} separates them (the subset is kept as their separating set).
3. Background knowledge (`Knowledge`): forbidden arcs (the spec's randomized variables get
   no parents, the outcome no children, plus params' `forbidden`) orient or remove edges;
   required arcs are added.
4. V-structures: x - z - y with x, y not adjacent, x and y in each other's blanket and z not
   in their separating set becomes x -> z <- y (skipped where it contradicts knowledge or an
   earlier orientation).
5. Meek's rules R1-R4 propagate orientations; then params' `orient` list directs what is
   left, and the rules run again.

0. Deterministic children first: a node that is a function of another in the training data
   (every state of X seen with a single state of Y, e.g. a curvature class of a container
   type in simulation) breaks faithfulness (Y is independent of everything given X, and X of
   everything given Y), and the blanket tests would drop it or its partner at random. Such a
   Y is left out of steps 1-5 and becomes a child of X (origin `deterministic`). Y must not be
   randomized or the outcome; of a one-to-one pair the randomized one, else the earlier in
   node order, stays the parent.

Every test is `g_test` on a marginal of one joint count table (`Marginals`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import combinations

import numpy as np

from pipeline.causal.citest import g_test
from pipeline.causal.counts import Marginals
from pipeline.errors import ModelError, ParamsError

Arc = tuple[str, str]


@dataclass(frozen=True)
class Knowledge:
    """What is known before looking at the data."""

    # The outcome: nothing points out of it.
    sink: str | None = None
    # Variables drawn independently at random: nothing points into them.
    roots: tuple[str, ...] = ()
    required: tuple[Arc, ...] = ()
    forbidden: tuple[Arc, ...] = ()
    # Arcs to direct by hand where the data leaves an edge undirected.
    orient: tuple[Arc, ...] = ()

    def forbidden_arcs(self, nodes: list[str]) -> set[Arc]:
        arcs = set(self.forbidden)
        for r in self.roots:
            arcs |= {(x, r) for x in nodes if x != r}
        if self.sink is not None:
            arcs |= {(self.sink, x) for x in nodes if x != self.sink}
        for a in self.required:
            if a in arcs:
                raise ParamsError(f"required arc {a[0]} -> {a[1]} is forbidden (by params or the task spec)")
        return arcs


@dataclass
class Structure:
    """A learned graph: directed arcs with how each was oriented, and what is left undirected."""

    nodes: list[str]
    # Arc -> how it was oriented: v-structure, meek, knowledge, required, orient.
    arcs: dict[Arc, str] = field(default_factory=dict)
    undirected: list[tuple[str, str]] = field(default_factory=list)
    # Edges the data showed but background knowledge removed (both directions forbidden).
    removed: list[tuple[str, str]] = field(default_factory=list)
    markov_blankets: dict[str, list[str]] = field(default_factory=dict)
    # Child -> parent of the nodes that are functions of another (step 0).
    deterministic: dict[str, str] = field(default_factory=dict)
    # `orient` entries that did nothing, with the reason.
    orient_unused: list[str] = field(default_factory=list)
    n_tests: int = 0

    @property
    def edges(self) -> list[Arc]:
        return sorted(self.arcs, key=lambda a: (self.nodes.index(a[0]), self.nodes.index(a[1])))

    def parents(self, node: str) -> list[str]:
        return [a for a, b in self.edges if b == node]


class CITester:
    """G tests on marginals of one count table, cached by (pair, conditioning set)."""

    def __init__(self, marginals: Marginals, alpha: float) -> None:
        self.m, self.alpha = marginals, alpha
        self.cache: dict[tuple, float] = {}

    def p(self, x: str, y: str, z) -> float:
        key = (frozenset((x, y)), frozenset(z))
        p = self.cache.get(key)
        if p is None:
            p = g_test(self.m.of([x, y, *sorted(z)])).p_value
            self.cache[key] = p
        return p

    def independent(self, x: str, y: str, z) -> bool:
        return self.p(x, y, z) > self.alpha


def markov_blanket(t: CITester, x: str, nodes: list[str], whitelisted: list[str] = ()) -> list[str]:
    """Grow-Shrink Markov blanket of x, in bnlearn's order: grow by scanning the candidates
    and restarting the scan after each addition; shrink likewise after each removal.
    Whitelisted nodes (ends of required arcs) are in the blanket from the start and stay."""
    mb = [y for y in whitelisted if y != x]
    candidates = [y for y in nodes if y != x and y not in mb]
    while True:
        for y in candidates:
            if not t.independent(x, y, mb):
                mb.append(y)
                candidates.remove(y)
                break
        else:
            break
    removable = [y for y in mb if y not in whitelisted]
    while True:
        for y in removable:
            rest = [z for z in mb if z != y]
            if t.independent(x, y, rest):
                mb = rest
                removable.remove(y)
                break
        else:
            break
    return mb


# A functional relation counts only with at least this many rows per cell of the pair's table.
MIN_ROWS_PER_CELL = 10


def deterministic_children(marginals: Marginals, nodes: list[str], knowledge: Knowledge) -> dict[str, str]:
    """Child -> parent for every node that is a function of another (step 0)."""
    out: dict[str, str] = {}
    roots = set(knowledge.roots)
    forbidden = knowledge.forbidden_arcs(nodes)

    def functional(x: str, y: str) -> bool:
        t = marginals.of([x, y])
        if marginals.n < MIN_ROWS_PER_CELL * t.size or np.count_nonzero(t.sum(axis=0)) < 2:
            return False
        return bool(np.all(np.count_nonzero(t, axis=1) <= 1))

    for y in nodes:
        if y in roots or y == knowledge.sink:
            continue
        for x in nodes:
            if x == y or x == knowledge.sink or x in out or (x, y) in forbidden:
                continue
            if functional(x, y):
                if functional(y, x) and x not in roots and nodes.index(x) > nodes.index(y):
                    continue  # one-to-one: the earlier node is the parent
                out[y] = x
                break
    return out


def with_deterministic_children(learner, marginals: Marginals, nodes: list[str], knowledge: Knowledge, alpha: float) -> Structure | None:
    """Run `learner` without the deterministic children among `nodes` and attach each to the
    node it is a function of; None if there are none (then the caller learns as usual)."""
    det = deterministic_children(marginals, nodes, knowledge)
    if not det:
        return None
    s = learner(marginals, [n for n in nodes if n not in det], knowledge, alpha)
    s.nodes = list(nodes)
    for y, x in det.items():
        s.arcs[(x, y)] = "deterministic"
        s.markov_blankets[y] = [x]
    s.deterministic = dict(det)
    return s


def grow_shrink(marginals: Marginals, nodes: list[str], knowledge: Knowledge, alpha: float = 0.05) -> Structure:
    """Learn the structure over `nodes` from the counts in `marginals` (see module docstring)."""
    s = with_deterministic_children(grow_shrink, marginals, nodes, knowledge, alpha)
    if s is not None:
        return s
    t = CITester(marginals, alpha)
    required = {frozenset(a) for a in knowledge.required}
    white = {x: [y for y in nodes if frozenset((x, y)) in required] for x in nodes}
    mbs = {x: markov_blanket(t, x, nodes, white[x]) for x in nodes}
    for x in nodes:  # symmetry
        mbs[x] = [y for y in mbs[x] if x in mbs[y]]
    adjacent: set[frozenset] = set()
    sepset: dict[frozenset, set[str]] = {}
    for i, x in enumerate(nodes):
        for y in nodes[i + 1 :]:
            if y not in mbs[x]:
                continue
            a = [z for z in mbs[x] if z != y]
            b = [z for z in mbs[y] if z != x]
            cand = a if len(a) <= len(b) else b
            sep = _separating_set(t, x, y, cand)
            if sep is None:
                adjacent.add(frozenset((x, y)))
            else:
                sepset[frozenset((x, y))] = set(sep)
    s = orient(nodes, adjacent, sepset, knowledge)
    s.markov_blankets = mbs
    s.n_tests = len(t.cache)
    return s


def _separating_set(t: CITester, x: str, y: str, cand: list[str]) -> list[str] | None:
    for size in range(len(cand) + 1):
        for sub in combinations(cand, size):
            if t.independent(x, y, sub):
                return list(sub)
    return None


def orient(nodes: list[str], adjacent: set[frozenset], sepset: dict[frozenset, set[str]], knowledge: Knowledge) -> Structure:
    """Steps 3-5 of the module docstring on a skeleton with separating sets."""
    forbidden = knowledge.forbidden_arcs(nodes)
    order = {n: i for i, n in enumerate(nodes)}
    s = Structure(nodes=list(nodes))
    und: set[frozenset] = set()
    for e in sorted(adjacent, key=lambda e: sorted(order[n] for n in e)):
        a, b = sorted(e, key=order.get)
        fab, fba = (a, b) in forbidden, (b, a) in forbidden
        if fab and fba:
            s.removed.append((a, b))
        elif fab:
            s.arcs[(b, a)] = "knowledge"
        elif fba:
            s.arcs[(a, b)] = "knowledge"
        else:
            und.add(e)
    for a, b in knowledge.required:
        und.discard(frozenset((a, b)))
        s.arcs.pop((b, a), None)
        s.arcs[(a, b)] = "required"

    def adj(x: str, y: str) -> bool:
        return frozenset((x, y)) in und or (x, y) in s.arcs or (y, x) in s.arcs

    def direct(x: str, y: str, how: str) -> bool:
        e = frozenset((x, y))
        if e in und and (x, y) not in forbidden:
            und.discard(e)
            s.arcs[(x, y)] = how
            return True
        return False

    # V-structures.
    for z in nodes:
        nbrs = [n for n in nodes if n != z and adj(n, z)]
        for x, y in combinations(nbrs, 2):
            e = frozenset((x, y))
            if adj(x, y) or e not in sepset or z in sepset[e]:
                continue
            ok_x = (x, z) in s.arcs or (frozenset((x, z)) in und and (x, z) not in forbidden)
            ok_y = (y, z) in s.arcs or (frozenset((y, z)) in und and (y, z) not in forbidden)
            if ok_x and ok_y:
                direct(x, z, "v-structure")
                direct(y, z, "v-structure")
    _meek(nodes, und, s, direct, adj)
    for a, b in knowledge.orient:
        if (a, b) in s.arcs:
            s.orient_unused.append(f"{a} -> {b}: already directed ({s.arcs[(a, b)]})")
        elif (b, a) in s.arcs:
            raise ModelError(
                f"orient asks for {a} -> {b} but the arc is {b} -> {a} ({s.arcs[(b, a)]}); remove it from orient"
            )
        elif frozenset((a, b)) not in und:
            s.orient_unused.append(f"{a} -> {b}: no edge between them was learned")
        elif (a, b) in forbidden:
            raise ModelError(f"orient asks for {a} -> {b}, which is forbidden (by params or the task spec)")
        else:
            direct(a, b, "orient")
            _meek(nodes, und, s, direct, adj)
    s.undirected = [tuple(sorted(e, key=order.get)) for e in sorted(und, key=lambda e: sorted(order[n] for n in e))]
    return s


def _meek(nodes, und, s: Structure, direct, adj) -> None:
    def pa(x):
        return [a for (a, b) in s.arcs if b == x]

    changed = True
    while changed:
        changed = False
        for e in sorted(und, key=lambda e: sorted(e)):
            if e not in und:
                continue
            for x, y in (tuple(sorted(e)), tuple(sorted(e))[::-1]):
                # R1: a -> x - y, a not adjacent to y  =>  x -> y
                if any(not adj(a, y) for a in pa(x) if a != y):
                    changed |= direct(x, y, "meek")
                    break
                # R2: x -> c -> y and x - y  =>  x -> y
                if any((x, c) in s.arcs for c in pa(y)):
                    changed |= direct(x, y, "meek")
                    break
                # R3: x - c, x - d, c -> y <- d, c and d not adjacent  =>  x -> y
                cs = [c for c in pa(y) if frozenset((x, c)) in und]
                if any(not adj(c, d) for c, d in combinations(cs, 2)):
                    changed |= direct(x, y, "meek")
                    break
                # R4: x - d (or adjacent), d -> c -> y, x adjacent c, d not adjacent y  =>  x -> y
                hit = False
                for c in pa(y):
                    if not adj(x, c) or c == x:
                        continue
                    for d in pa(c):
                        if d not in (x, y) and frozenset((x, d)) in und and not adj(d, y):
                            hit = True
                if hit:
                    changed |= direct(x, y, "meek")
                    break


def check_acyclic(nodes: list[str], arcs) -> None:
    """ModelError naming a cycle if the arcs have one."""
    children = {n: [b for a, b in arcs if a == n] for n in nodes}
    state: dict[str, int] = {}
    path: list[str] = []

    def visit(n: str) -> None:
        state[n] = 1
        path.append(n)
        for c in children[n]:
            if state.get(c) == 1:
                cyc = path[path.index(c) :] + [c]
                raise ModelError(f"the arcs form a cycle: {' -> '.join(cyc)}; change orient/required in params")
            if c not in state:
                visit(c)
        path.pop()
        state[n] = 2

    for n in nodes:
        if n not in state:
            visit(n)
