"""k-fold cross-validation from counts, as bnlearn's `bn.cv` (structure and parameters are
learned again in each fold).

The fold of every training row is an axis of the joint count table (`data.encode_table`),
so fold f's training counts are the total minus fold f, and every loss is a sum over cells:
- `pred`: share of held-out rows whose outcome differs from the MAP outcome given its parents
  (bnlearn `loss = "pred"`, `method = "parents"`); ties, e.g. in a parent configuration the
  training folds never saw (uniform CPT), go to the first state in `states(outcome)` order.
- `logl`: mean negative log-likelihood of a held-out row under the fold's network, in nats
  (bnlearn `loss = "logl"`). It is infinite when a held-out row has probability 0 under the
  maximum-likelihood estimate; such a fold's value is reported as null and listed, and
  `logl_bdeu` (the same folds and structures with BDeu parameters, ess from params) is
  always finite.
Edges a fold cannot orient take the full model's direction where it has the arc (else the
order of the spec) and are counted in `fold_arbitrary_orientations`.
"""

from __future__ import annotations

import numpy as np

from pipeline.causal.counts import Marginals
from pipeline.causal.data import Encoded
from pipeline.causal.gs import check_acyclic
from pipeline.causal.model import CausalModel, learn_structure
from pipeline.causal.parameters import estimate_cpts
from pipeline.causal.params import LearnParams
from pipeline.errors import ModelError
from pipeline.tasks import TaskSpec


def _stats(values: list[float | None]) -> dict:
    finite = [v for v in values if v is not None]
    return {
        "mean": float(np.mean(finite)) if finite and len(finite) == len(values) else None,
        "sd": float(np.std(finite, ddof=1)) if len(finite) > 1 and len(finite) == len(values) else None,
        "per_fold": values,
    }


def fold_losses(train: np.ndarray, test: np.ndarray, nodes: list[str], parents: dict[str, list[str]], outcome: str, estimator: str, ess: float) -> tuple[float, float | None]:
    """(pred, logl) of one fold from its training and held-out joint counts."""
    cpts = estimate_cpts(Marginals(train, nodes), parents, estimator, ess)
    held = Marginals(test, nodes)
    n = held.n
    c = cpts[outcome]
    n_out = held.of([outcome, *c.parents])
    pred = np.argmax(c.table, axis=0)  # first maximum on ties
    hit = np.take_along_axis(n_out, pred[None, ...], axis=0).sum()
    pred_loss = float(1.0 - hit / n)
    ll = 0.0
    for v, cp in cpts.items():
        nv = held.of([v, *cp.parents]).astype(np.float64)
        pos = nv > 0
        if np.any(cp.table[pos] <= 0.0):
            return pred_loss, None
        ll += float(np.sum(nv[pos] * np.log(cp.table[pos])))
    return pred_loss, float(-ll / n)


def cross_validate(enc: Encoded, spec: TaskSpec, params: LearnParams, model: CausalModel, progress=None) -> dict:
    """The CV report of `params.cv.folds` folds (the fold axis of `enc.counts`); `progress(1)`
    is called after each fold."""
    k = enc.counts.shape[0]
    if k < 2:
        raise ModelError("cross-validation needs counts with at least 2 folds")
    total = enc.total
    nodes, outcome = enc.nodes, spec.outcome.name
    preds: list[float] = []
    logls: list[float | None] = []
    logls_bdeu: list[float | None] = []
    arc_count: dict[tuple[str, str], int] = {}
    arbitrary = 0
    sizes = []
    for f in range(k):
        test = enc.counts[f]
        train = total - test
        sizes.append(int(test.sum()))
        if sizes[-1] == 0:
            raise ModelError(f"fold {f + 1} of {k} holds no rows: use fewer folds for {enc.n_rows} rows")
        s = learn_structure(Marginals(train, nodes), nodes, spec, params)
        arcs = list(s.arcs)
        for a, b in s.undirected:
            arbitrary += 1
            arcs.append((b, a) if (b, a) in model.arc_origin else (a, b))
        check_acyclic(nodes, arcs)
        for arc in arcs:
            arc_count[arc] = arc_count.get(arc, 0) + 1
        parents = {v: [a for a, b in arcs if b == v] for v in nodes}
        parents = {v: sorted(ps, key=nodes.index) for v, ps in parents.items()}
        p, ll = fold_losses(train, test, nodes, parents, outcome, params.estimator, params.ess)
        preds.append(p)
        logls.append(ll)
        logls_bdeu.append(ll if params.estimator == "bdeu" else fold_losses(train, test, nodes, parents, outcome, "bdeu", params.ess)[1])
        if progress:
            progress(1)
    order = {n: i for i, n in enumerate(nodes)}
    return {
        "folds": k,
        "seed": params.cv.seed,
        "n_rows": enc.n_rows,
        "fold_sizes": sizes,
        "target": outcome,
        "estimator": params.estimator,
        "loss": {"pred": _stats(preds), "logl": _stats(logls), "logl_bdeu": _stats(logls_bdeu)},
        "logl_infinite_folds": [i + 1 for i, v in enumerate(logls) if v is None],
        "arc_frequency": [
            {"from": a, "to": b, "frequency": c / k, "in_model": (a, b) in model.arc_origin}
            for (a, b), c in sorted(arc_count.items(), key=lambda kv: (-kv[1], order[kv[0][0]], order[kv[0][1]]))
        ],
        "fold_arbitrary_orientations": arbitrary,
    }


def cv_metrics(report: dict, model: CausalModel) -> dict:
    """The few numbers DVC tracks (metrics/learn_<task>.json)."""
    return {
        "n_rows": report["n_rows"],
        "n_arcs": len(model.edges),
        "cv_folds": report["folds"],
        "cv_pred_mean": report["loss"]["pred"]["mean"],
        "cv_pred_sd": report["loss"]["pred"]["sd"],
        "cv_logl_mean": report["loss"]["logl"]["mean"],
        "cv_logl_sd": report["loss"]["logl"]["sd"],
        "cv_logl_bdeu_mean": report["loss"]["logl_bdeu"]["mean"],
    }
