"""PC-stable structure learning from counts (Spirtes & Glymour; Colombo & Maathuis' order-
independent variant), offered beside Grow-Shrink (`algorithm: pc`) for comparison.

Skeleton: start from the complete graph; at level l = 0, 1, ... remove x - y when some
subset S of size l of x's neighbours (as they were at the start of the level) separates
them, keeping S as their separating set (and its p-value). Then the same background
knowledge and Meek's rules as Grow-Shrink (`gs.orient`), v-structures from the separating
sets as bnlearn's `vstruct.detect` does for pc.stable (x -> z <- y when z is not in the
separating set of x and y; applied by increasing p-value), and the same deterministic-
children step.
"""

from __future__ import annotations

from itertools import combinations

from pipeline.causal.counts import Marginals
from pipeline.causal.gs import Knowledge, Structure, CITester, orient, sepset_test, with_deterministic_children


def pc_stable(marginals: Marginals, nodes: list[str], knowledge: Knowledge, alpha: float = 0.05) -> Structure:
    """Learn the structure over `nodes` with PC-stable (see module docstring)."""
    s = with_deterministic_children(pc_stable, marginals, nodes, knowledge, alpha)
    if s is not None:
        return s
    t = CITester(marginals, alpha)
    adj = {x: [y for y in nodes if y != x] for x in nodes}
    sepset: dict[frozenset, set[str]] = {}
    sep_p: dict[frozenset, float] = {}
    level = 0
    while any(len(adj[x]) - 1 >= level for x in nodes):
        frozen = {x: list(adj[x]) for x in nodes}
        for x in nodes:
            for y in frozen[x]:
                if y not in adj[x]:
                    continue
                cand = [z for z in frozen[x] if z != y]
                for sub in combinations(cand, level):
                    if t.independent(x, y, sub):
                        adj[x].remove(y)
                        adj[y].remove(x)
                        sepset[frozenset((x, y))] = set(sub)
                        sep_p[frozenset((x, y))] = t.p(x, y, sub)
                        break
        level += 1
    edges = {frozenset((x, y)) for x in nodes for y in adj[x]}
    s = orient(nodes, edges, sepset, knowledge, detect=sepset_test(sepset, sep_p))
    s.n_tests = len(t.cache)
    return s
