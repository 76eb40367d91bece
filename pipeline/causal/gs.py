"""Grow-Shrink structure learning (Margaritis & Thrun) from counts, as bnlearn's `gs`.

Each step follows the named function of bnlearn 5.2 (R/grow-shrink.R, R/backend-indep.R,
R/utils-misc.R, src/learning/rinterface/bn.recovery.c, src/tests/rinterface/allsubs.test.c,
src/graphs/rinterface/cpdag.c). Background knowledge plays bnlearn's blacklist and
whitelist: the spec's randomized variables get no parents, the outcome no children, plus
params' `forbidden` (the blacklist) and `required` (the whitelist; as `build.blacklist`
does, the reverse of a required arc is forbidden).

1. Markov blanket of each node (`gs.markov.blanket`): whitelisted partners first; grow by
   scanning the other nodes in node order, adding the first one dependent on the target
   given the blanket so far and restarting the scan; then shrink likewise, removing the
   first member independent given the rest (whitelisted members stay).
   Blankets made symmetric (`bn.recovery(mb = TRUE)`, filter AND: a pair stays only if each
   is in the other's blanket).
2. Neighbours (`neighbour`): the candidates of x are MB(x), less the nodes with both arcs
   forbidden, plus the whitelisted ones; with at most one candidate, it is the
   neighbourhood. Otherwise each candidate y (not whitelisted) is dropped if some subset of
   `smaller(MB(x) - {y}, MB(y) - {x})` (sizes 0, 1, ...) separates them; `smaller` returns
   its second argument on a tie, so x's own pass tests MB(y) - {x} and y's pass MB(x) - {y}.
   Neighbourhoods made symmetric (`bn.recovery`, filter AND): an edge stays only if both
   passes keep it, so on a tie a separating subset of either blanket removes it.
3. Arcs (`learn.arc.directions`): every edge in both directions, less the forbidden ones;
   an edge left with one direction is directed by knowledge (origin `knowledge`, or
   `required`).
4. V-structures (`vstruct.detect`, the branch without stored separating sets, which is the
   one `gs` takes): for every node z in node order and every pair x, y (node order) of nodes
   with an arc into z (undirected or directed towards z), x and y not adjacent: x -> z <- y
   if x and y are dependent given {z} and given {z} plus every subset of
   `smaller(MB(x) - {z, y}, MB(y) - {z, x})` (`allsubs.test(fixed = z)`; on a tie MB(y)).
   Then (`vstruct.apply`) the v-structures are applied by increasing largest p-value of
   their tests (stable), each skipped if an arc of it is already directed the other way or
   if it would close a directed cycle.
5. Propagation (`cpdag.backend(fix = TRUE)`: the directed arcs are kept, then step 3 of
   cpdag.c, Meek's rules: prevent_additional_vstructures R1, prevent_cycles R2,
   prevent_conflicts R3, prevent_chains R4): here the textbook R1-R4 direct what they imply
   (cpdag.c adds guards that leave an arc undirected where a rule would close a cycle or
   both directions would make a new collider, which a PDAG from steps 1-4 should not
   reach; not ported). Then params' `orient` list directs what is left, and the rules
   run again.

0. Deterministic children first: a node that is a function of another in the training data
   (every state of X seen with a single state of Y, e.g. a curvature class of a container
   type in simulation) breaks faithfulness (Y is independent of everything given X, and X of
   everything given Y), and the blanket tests would drop it or its partner at random. Such a
   Y is left out of steps 1-5 and becomes a child of X (origin `deterministic`). Y must not be
   randomized or the outcome; of a one-to-one pair the randomized one, else the earlier in
   node order, stays the parent. (Not in bnlearn.)

Every test is `g_test` (bnlearn's `mi`) on a marginal of one joint count table (`Marginals`).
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
    forbidden = knowledge.forbidden_arcs(nodes)
    required = {frozenset(a) for a in knowledge.required}
    white = {x: [y for y in nodes if frozenset((x, y)) in required] for x in nodes}
    mbs = symmetric({x: markov_blanket(t, x, nodes, white[x]) for x in nodes}, nodes)
    nbrs = symmetric({x: neighbourhood(t, x, mbs, white[x], forbidden) for x in nodes}, nodes)
    adjacent = {frozenset((x, y)) for x in nodes for y in nbrs[x]}
    s = orient(nodes, adjacent, {}, knowledge, detect=vstructure_test(t, mbs))
    s.markov_blankets = mbs
    s.n_tests = len(t.cache)
    # Reported only (bnlearn never tests them): pairs with both arcs forbidden that the
    # neighbour test would have kept, i.e. edges the data shows and knowledge removed.
    s.removed = [
        (x, y) for i, x in enumerate(nodes) for y in nodes[i + 1 :]
        if y in mbs[x] and (x, y) in forbidden and (y, x) in forbidden
        and not any(all_subsets_test(t, a, b, smaller([z for z in mbs[a] if z != b], [z for z in mbs[b] if z != a]))[0]
                    for a, b in ((x, y), (y, x)))
    ]
    return s


def symmetric(sets: dict[str, list[str]], nodes: list[str]) -> dict[str, list[str]]:
    """bnlearn's `bn.recovery` with filter AND: y stays in x's set only if x is in y's."""
    return {x: [y for y in sets[x] if x in sets[y]] for x in nodes}


def smaller(a: list[str], b: list[str]) -> list[str]:
    """bnlearn's `smaller`: the shorter list, the second one on a tie."""
    return a if len(a) < len(b) else b


def all_subsets_test(t: CITester, x: str, y: str, cand: list[str], fixed: tuple[str, ...] = ()) -> tuple[bool, float]:
    """bnlearn's `allsubs.test`: x vs y given `fixed` plus each subset of `cand` (sizes 0, 1,
    ... in order), stopping at the first independence. (independent found, largest p seen)."""
    max_p = 0.0
    for size in range(len(cand) + 1):
        for sub in combinations(cand, size):
            p = t.p(x, y, (*fixed, *sub))
            max_p = max(max_p, p)
            if p > t.alpha:
                return True, max_p
    return False, max_p


def neighbourhood(t: CITester, x: str, mbs: dict[str, list[str]], whitelisted: list[str], forbidden: set[Arc]) -> list[str]:
    """bnlearn's `neighbour`: the nodes of MB(x) that no subset of the smaller blanket separates
    from x (both-ways forbidden ones dropped and whitelisted ones kept untested)."""
    cand = [y for y in mbs[x] if not ((x, y) in forbidden and (y, x) in forbidden)]
    cand += [y for y in whitelisted if y not in cand]
    if len(cand) <= 1:
        return cand
    out = list(cand)
    for y in [c for c in cand if c not in whitelisted]:
        dsep = smaller([z for z in mbs[x] if z != y], [z for z in mbs[y] if z != x])
        if all_subsets_test(t, x, y, dsep)[0]:
            out.remove(y)
    return out


def vstructure_test(t: CITester, mbs: dict[str, list[str]]):
    """bnlearn's `vstruct.detect` without separating sets: is x -> z <- y, and the largest
    p-value of its tests (x, y given z plus each subset of the smaller blanket)."""

    def detect(x: str, z: str, y: str) -> tuple[bool, float]:
        sx = smaller([n for n in mbs[x] if n not in (z, y)], [n for n in mbs[y] if n not in (z, x)])
        independent, max_p = all_subsets_test(t, x, y, sx, fixed=(z,))
        return not independent, max_p

    return detect


def sepset_test(sepset: dict[frozenset, set[str]], p_values: dict[frozenset, float] | None = None):
    """`vstruct.detect` from stored separating sets (PC): x -> z <- y if x and y have one and
    z is not in it; ordered by the p-value of the separating test (`p_values`, default 0)."""

    def detect(x: str, z: str, y: str) -> tuple[bool, float]:
        e = frozenset((x, y))
        return e in sepset and z not in sepset[e], (p_values or {}).get(e, 0.0)

    return detect


def orient(
    nodes: list[str],
    adjacent: set[frozenset],
    sepset: dict[frozenset, set[str]],
    knowledge: Knowledge,
    detect=None,
) -> Structure:
    """Steps 3-5 of the module docstring on a skeleton. `detect(x, z, y) -> (is a v-structure,
    p)` decides each unshielded triple; default: the separating sets `sepset` (`sepset_test`)."""
    detect = detect or sepset_test(sepset)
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

    def into(x: str, z: str) -> bool:  # an arc x -> z is listed (undirected or directed so)
        return (x, z) in s.arcs or frozenset((x, z)) in und

    # V-structures: detect on every unshielded triple, then apply by increasing p.
    found = []
    for z in nodes:
        tos = [n for n in nodes if n != z and into(n, z)]
        for x, y in combinations(tos, 2):
            if adj(x, y):
                continue
            is_v, p = detect(x, z, y)
            if is_v:
                found.append((p, x, z, y))
    found.sort(key=lambda v: v[0])  # stable, as R's order()
    for _, x, z, y in found:
        if not (into(x, z) and into(y, z)):
            continue  # an arc of it is already directed the other way
        new = [a for a in ((x, z), (y, z)) if a not in s.arcs]
        if _has_cycle(nodes, [*s.arcs, *new]):
            continue
        for a, b in new:
            direct(a, b, "v-structure")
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


def _has_cycle(nodes: list[str], arcs) -> bool:
    try:
        check_acyclic(nodes, arcs)
    except ModelError:
        return True
    return False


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
