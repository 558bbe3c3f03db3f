"""Tuned against default loop-detector thresholds, per scenario, on held-out missions; and the
searchers compared (best score, wall time, evaluations).

    python experiments/tuning_study.py                       # 16 train + 16 test missions each
    python experiments/tuning_study.py --missions 4 --scenarios one_loop three_loops

For every scenario: filter B training and B test missions once (tuning.problem.simulate, the
run config's defaults: ICNN, tentative landmarks, anchor ``nearest``), then run each searcher
on the training tables and score the default and the best setting on the test tables. Writes
experiments/results/tuning.json and prints two markdown tables.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import common
import jax.numpy as jnp
import numpy as np

from jaxslam import config as config_mod
from jaxslam import sim
from jaxslam.argtypes import count
from tuning import problem as problem_mod
from tuning import search as search_mod
from tuning.objectives import Objective
from tuning.space import SearchSpace

SEARCHERS = {
    "lhs": {"candidates": 512},
    "cem": {"candidates": 512, "population": 64},
    "grad": {"steps": 100, "starts": 8},
}


def run(scenarios, missions: int, seed: int, realistic: bool) -> dict:
    cfg = config_mod.merge({"sim": {"realistic": realistic}})
    base = config_mod.detector_params(cfg, jnp.float64)
    space = SearchSpace()
    objective = Objective("f1")
    rows = []
    for scenario in scenarios:
        t0 = time.perf_counter()
        train = problem_mod.simulate(scenario, cfg, missions=missions, seed=seed)
        test = problem_mod.simulate(scenario, cfg, missions=missions, seed=seed + 100000)
        filter_seconds = time.perf_counter() - t0
        tester = search_mod.Evaluator(test, space, objective, base)
        default_unit = space.unit_of(base)
        for name, kwargs in SEARCHERS.items():
            ev = search_mod.Evaluator(train, space, objective, base)
            res = search_mod.search(ev, name, search_mod.SearchSettings(seed=seed, **kwargs))
            tr, _ = ev.scores(np.stack([default_unit, res.best_unit]))
            te, te_counts = tester.scores(np.stack([default_unit, res.best_unit]))
            row = {
                "scenario": scenario,
                "realistic": realistic,
                "searcher": name,
                "missions": missions,
                "train_events": train.n_events,
                "test_events": test.n_events,
                "train_default": float(tr[0]),
                "train_tuned": float(tr[1]),
                "test_default": float(te[0]),
                "test_tuned": float(te[1]),
                "test_counts_tuned": te_counts[1].tolist(),
                "tuned": res.best,
                "evaluations": res.evaluations,
                "gradient_evaluations": res.gradient_evaluations,
                "search_seconds": res.seconds,
                "filter_seconds": filter_seconds,
            }
            rows.append(row)
            print(json.dumps(row), flush=True)
    return {"default": {k: float(getattr(cfg.detector, k)) for k in space.names}, "rows": rows}


def tables(results: dict) -> str:
    header = (
        "scenario | sensors | searcher | F1 train default | F1 train tuned | F1 test default "
        "| F1 test tuned | evaluations (hard + gradient) | search s"
    )
    rows = (
        f"{r['scenario']} | {'realistic' if r['realistic'] else 'nominal'} | "
        f"{r['searcher']} | {r['train_default']:.3f} | {r['train_tuned']:.3f} | "
        f"{r['test_default']:.3f} | {r['test_tuned']:.3f} | "
        f"{r['evaluations']} + {r['gradient_evaluations']} | {r['search_seconds']:.1f}"
        for r in results["rows"]
    )
    lines = common.md_table(header, rows)
    default = f"Default thresholds: {results['default']}; objective event F1 pooled over missions."
    return "\n".join([default, "", *lines])


def main(argv=None) -> None:
    ap = common.parser(__doc__)
    ap.add_argument("--missions", type=count(1), default=16, help="train and test missions each")
    ap.add_argument("--scenarios", nargs="+", default=list(sim.SCENARIOS), choices=sim.SCENARIOS)
    ap.add_argument("--realistic", action="store_true", help="compass bias and DVL scale error")
    common.add_seed(ap)
    common.add_out(ap)
    args = ap.parse_args(argv)
    common.enable_x64()
    results = run(args.scenarios, args.missions, args.seed, args.realistic)
    name = "tuning-realistic.json" if args.realistic else "tuning.json"
    path = common.write_json(Path(args.out) / name, results, indent=2)
    print(tables(results))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
