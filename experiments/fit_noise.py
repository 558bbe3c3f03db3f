"""Noise fitting on simulated logs whose noise is known (nominal sensors).

    python experiments/fit_noise.py                       # 2 logs of 20 minutes
    python experiments/fit_noise.py --logs 1 --duration 100

Simulates ``--logs`` missions of ``--scenario`` cut to ``--duration`` seconds, starts every
standard deviation off by a factor of two, fits them (tuning.noise.fit_noise: BFGS on the
innovation likelihood, associations refreshed) and compares with the simulator's truth:
measurement sigmas are the simulator's; the process ones follow from its IMU white noise per
sample (velocity: sigma_acc * sqrt(dt); heading: sigma_gyro * sqrt(dt)); the simulator has no
position random walk, so the position one has no true value. Writes
experiments/results/NAME.json (``--name``, default fit_noise) and prints a markdown table.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import common
import jax

from jaxslam import config as config_mod
from jaxslam import pipeline, sim
from jaxslam.argtypes import count, finite_float
from jaxslam.progress import Progress
from tuning import noise as noise_mod
from tuning.problem import auto_n_max


def truth(sc: sim.SimConfig) -> dict[str, float | None]:
    return {
        "position_process_std": None,
        "heading_process_std": sc.sigma_gyro * math.sqrt(sc.dt),
        "velocity_process_std": sc.sigma_acc * math.sqrt(sc.dt),
        "range_std": sc.sigma_range,
        "bearing_std": math.radians(sc.sigma_bearing_deg),
        "compass_std": math.radians(sc.sigma_compass_deg),
        "dvl_std": sc.sigma_dvl,
    }


def main(argv=None) -> None:
    ap = common.parser(__doc__)
    ap.add_argument("--scenario", default="three_loops", choices=sim.SCENARIOS)
    ap.add_argument("--logs", type=count(1), default=2, help="simulated logs")
    ap.add_argument(
        "--duration", type=finite_float(0, lo_open=True), default=1200.0, help="seconds per log"
    )
    ap.add_argument("--n-max", type=count(1), default=None, help="default: the scenario's")
    common.add_seed(ap)
    ap.add_argument(
        "--landmark-spacing",
        type=finite_float(0, lo_open=True),
        default=sim.SimConfig.landmark_spacing,
        help="one landmark per this many metres of path (the fit's cost per step is quadratic "
        "in the number of landmarks)",
    )
    ap.add_argument("--verbose", action="store_true", help="print every BFGS step")
    common.add_out(ap)
    ap.add_argument("--name", default="fit_noise", help="results file stem")
    args = ap.parse_args(argv)
    common.enable_x64()
    sc = sim.SimConfig(max_duration=args.duration, landmark_spacing=args.landmark_spacing)
    logs = [
        pipeline.mission_to_log(
            sim.simulate_jit(jax.random.key(args.seed + i), args.scenario, sc),
            args.scenario,
            args.seed + i,
            sc,
        )
        for i in range(args.logs)
    ]
    true = truth(sc)
    start = {k: 2.0 * v if v is not None else 0.02 for k, v in true.items()}
    start["compass_std"] = 0.5 * true["compass_std"]
    n_max = args.n_max or auto_n_max(args.scenario, sc)
    cfg = config_mod.merge({"noise": start, "filter": {"n_max": n_max}})
    t0 = time.perf_counter()
    # a line every few seconds while a round (minutes) runs; the stages: at most four
    # association rounds, then the standard errors
    with Progress(5, label="fit-noise", unit="stages") as bar:
        bar.time_left = False
        fit = noise_mod.fit_noise(
            logs, cfg, max_rounds=4, progress=bar.note, verbose=args.verbose, phase=bar.stage
        )
        bar.update(5)
    seconds = time.perf_counter() - t0
    rows = []
    for name in noise_mod.NAMES:
        est, se, tv = fit.estimate[name], fit.std_error[name], true[name]
        rows.append(
            {
                "parameter": name,
                "truth": tv,
                "start": start[name],
                "estimate": est,
                "std_error": se,
                "at_floor": fit.at_floor[name],
                "relative_error": None if tv is None else (est - tv) / tv,
            }
        )
    result = {
        "scenario": args.scenario,
        "logs": args.logs,
        "duration": args.duration,
        "landmark_spacing": args.landmark_spacing,
        "rows": rows,
        "nis": fit.nis,
        "rounds": fit.rounds,
        "labels_converged": fit.labels_converged,
        "bfgs_steps": [b["steps"] for b in fit.bfgs],
        "gradients": fit.gradients,
        "negloglik": {"start": fit.start_negloglik, "fitted": fit.negloglik},
        "seconds": seconds,
    }
    common.write_json(Path(args.out) / f"{args.name}.json", result, indent=2)
    print(f"{args.logs} logs x {args.duration:.0f} s of {args.scenario}, {seconds:.0f} s\n")
    print("\n".join(table(rows)))
    print(f"\nNIS: {json.dumps(fit.nis)}")


def table(rows: list[dict]) -> list[str]:
    def line(r: dict) -> str:
        tv = "-" if r["truth"] is None else f"{r['truth']:.4g}"
        se = "-" if r["std_error"] is None else f"{r['std_error']:.2g}"
        rel = "-" if r["relative_error"] is None else f"{100 * r['relative_error']:+.1f}%"
        return f"{r['parameter']} | {tv} | {r['start']:.4g} | {r['estimate']:.4g} | {se} | {rel}"

    header = "parameter | truth | start | estimate | std. error | relative error"
    return common.md_table(header, map(line, rows))


if __name__ == "__main__":
    main()
