"""Does the loop detector's ``gate`` mode protect the map in clutter, or cost accuracy?

    python experiments/loop_gate.py                 # 50 missions per setting
    python experiments/loop_gate.py --missions 8

In ``monitor`` mode (the default) the filter fuses every association and loops are reported
from its outputs; in ``gate`` mode a re-observation of a landmark first seen more than dt2 ago
is fused only at a detected loop and for dt3 seconds after it (jaxslam.ekf.gated_step).
Monte-Carlo missions (jaxslam.montecarlo, ICNN, tentative landmarks) at two clutter rates:
ATE, final error, wrong pairings, association precision, loops detected, NEES.

Writes experiments/results/loop_gate.json and prints a markdown table.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import common
import jax.numpy as jnp
import numpy as np

from jaxslam import loop_closure, montecarlo, sim
from jaxslam.argtypes import count
from jaxslam.ekf import FilterOptions, default_params


def run(missions: int, seed: int, scenarios: tuple[str, ...]) -> list[dict]:
    params = default_params(jnp.float64)._replace(tentative_window=jnp.asarray(15.0))
    rows = []
    for scenario in scenarios:
        for clutter in (0.02, 0.1):
            cfg = sim.SimConfig(clutter_rate=clutter / 0.1)
            for mode in ("monitor", "gate"):
                t0 = time.perf_counter()
                options = FilterOptions(association="icnn", loop_gate=mode == "gate")
                res = montecarlo.run_montecarlo(
                    params,
                    scenario,
                    missions,
                    seed=seed,
                    sim_config=cfg,
                    n_max=128,
                    options=options,  # anchor "nearest" (the default)
                    detector=loop_closure.default_detector(),
                )
                m = res.missions
                row = {
                    "scenario": scenario,
                    "clutter_per_step": clutter,
                    "mode": mode,
                    "missions": missions,
                    "seconds": time.perf_counter() - t0,
                }
                for key in (
                    "ate",
                    "final_error",
                    "pairings_wrong",
                    "assoc_precision",
                    "loops_detected",
                    "nees_mean",
                    "landmarks",
                ):
                    row[key] = float(np.mean(m[key]))
                rows.append(row)
                print(json.dumps(row), flush=True)
    return rows


def table(rows: list[dict]) -> str:
    def line(r: dict) -> str:
        loops = f"{r['loops_detected']:.2f}" if r["mode"] == "gate" else "(after the run)"
        return (
            f"{r['scenario']} | {r['clutter_per_step']} | {r['mode']} | {r['ate']:.3f} | "
            f"{r['final_error']:.3f} | {r['pairings_wrong']:.1f} | {r['assoc_precision']:.4f} | "
            f"{loops} | {r['nees_mean']:.2f}"
        )

    header = (
        "scenario | clutter / step | mode | ATE [m] | final error [m] | wrong pairings | "
        "precision | loops detected | NEES"
    )
    return "\n".join(common.md_table(header, map(line, rows)))


def main(argv=None) -> None:
    ap = common.parser(__doc__)
    ap.add_argument("--missions", type=count(1), default=50, help="per setting")
    common.add_seed(ap)
    ap.add_argument("--scenarios", default="one_loop,three_loops", help="comma-separated")
    common.add_out(ap)
    args = ap.parse_args(argv)
    common.enable_x64()
    rows = run(args.missions, args.seed, tuple(args.scenarios.split(",")))
    path = common.write_json(Path(args.out) / "loop_gate.json", rows, indent=2)
    print(table(rows))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
