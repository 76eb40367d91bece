"""Conditional probability tables from counts: maximum likelihood or BDeu, with support.

A CPT of node X with parents (P1, .., Pm) is an array of shape (r_X, r_P1, .., r_Pm),
summing to 1 over axis 0. Its support is the array of shape (r_P1, .., r_Pm) of training rows
with each parent configuration. A configuration with support 0 is *unsupported*: MLE has no
estimate there, so the table holds the uniform distribution (what a BIF file needs, and what
bnlearn and pgmpy also write) and the configuration is flagged in `unsupported` and in the
model's support.json, never passed off as knowledge.

BDeu (Heckerman et al.) adds ess / (q_X r_X) pseudo-counts to every cell, with q_X the number
of parent configurations (bnlearn's `method = "bayes"` with `iss = ess`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.causal.counts import Marginals


@dataclass(frozen=True)
class CPT:
    node: str
    parents: tuple[str, ...]
    # P(node | parents), shape (r_node, *r_parents).
    table: np.ndarray
    # Training rows per parent configuration, shape (*r_parents,) (a 0-d array without parents).
    support: np.ndarray

    @property
    def unsupported(self) -> np.ndarray:
        """Mask of parent configurations never seen in training."""
        return self.support == 0


def estimate_cpt(marginals: Marginals, node: str, parents: list[str], estimator: str = "mle", ess: float = 1.0) -> CPT:
    """CPT of `node` given `parents` from the counts in `marginals`."""
    n = marginals.of([node, *parents]).astype(np.float64)
    support = n.sum(axis=0)
    r = n.shape[0]
    if estimator == "bdeu":
        q = int(np.prod(n.shape[1:], dtype=np.int64))
        a = ess / (q * r)
        table = (n + a) / (support + r * a)
    elif estimator == "mle":
        with np.errstate(divide="ignore", invalid="ignore"):
            table = np.where(support > 0, n / np.where(support > 0, support, 1.0), 1.0 / r)
    else:
        raise ValueError(f"unknown estimator {estimator!r}")
    return CPT(node=node, parents=tuple(parents), table=table, support=support.astype(np.int64))


def estimate_cpts(marginals: Marginals, parents: dict[str, list[str]], estimator: str = "mle", ess: float = 1.0) -> dict[str, CPT]:
    """CPTs of every node of `parents` (node -> its parents)."""
    return {v: estimate_cpt(marginals, v, ps, estimator, ess) for v, ps in parents.items()}
