"""`whyfail predict models/<task> NAME=VALUE ...`: P(success) before acting, and if it is
not above epsilon, the suggested correction (the explain search). Reads the `explain` params."""

from __future__ import annotations

import argparse

from pipeline.cli.explain import Params, add_query_arguments, format_record, print_json, query_record, split_targets
from pipeline.errors import QueryError

HELP = "predict P(success) of a parametrization and, below epsilon, suggest the closest correction"

__all__ = ["HELP", "Params", "add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "targets",
        nargs="+",
        metavar="MODEL|TASK NAME=VALUE",
        help="a model folder (or task name, meaning models/TASK) and the planned values (metres, categories)",
    )
    add_query_arguments(parser)


def run(args: argparse.Namespace, params: Params) -> int:
    places, items = split_targets(args.targets)
    if len(places) != 1 or not items:
        raise QueryError("predict takes one model folder (or task) and NAME=VALUE items, e.g. "
                         "whyfail predict models/<task> NAME=VALUE ...")
    m, rec = query_record(places[0], items, params)
    ok = rec["p_now"] > params.epsilon
    if args.json:
        print_json({"p_success": rec["p_now"], "epsilon": params.epsilon, "above_epsilon": ok,
                    "intervals": rec["intervals"], "outside_range": rec["outside_range"],
                    "correction": None if ok else rec})
        return 0
    if ok:
        print(f"P(success) = {rec['p_now']:.3f} > {params.epsilon:g}: go ahead")
        flags = ", ".join(rec["outside_range"])
        if flags:
            print(f"(outside the trained range: {flags})")
        return 0
    print(f"P(success) = {rec['p_now']:.3f}, not above {params.epsilon:g}: suggested correction")
    print(format_record(m, rec, params.epsilon))
    return 0
