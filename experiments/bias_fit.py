"""Bias states with their noise fitted to a log (issue 20's nominal-sensor gap): does
``jaxslam fit-noise`` make the bias model free where a vehicle has no bias, and keep it where
it has one?

    python experiments/bias_fit.py                     # 2 training logs, 10 test missions
                                                       # (about 20 min a sensor set)
    python experiments/bias_fit.py --missions 4        # a quicker look
    python experiments/bias_fit.py --sensors nominal   # one sensor set (the others kept)

For each sensor set (nominal: no bias; realistic: compass bias with a random walk, DVL scale
error, gyro bias) one one_loop training log is simulated (seed ``--seed + 500``, not a test
mission) and the bias model (``bias_states.BIAS_MODEL``, its noise started at the simulator's
realistic spec, the process noise matched to the IMU as in ``experiments/bias_states.py``) is
fitted to it with :func:`tuning.noise.fit_noise` (what ``jaxslam fit-noise`` runs). Only the
fitted bias noise (the bias states' initial std and random walk) is kept; every other noise
stays as in ``bias_states.py``, so that the three filters differ in their bias noise alone.
Then ``--missions`` fresh test missions of the same sensors (seeds ``--seed``..., the missions
of ``bias_states.py``) are filtered three ways, every filter started from a draw of its prior:

- the paper's model (no bias state);
- the bias model at the realistic spec (``bias_states.py``'s bias model);
- the bias model with the fitted bias noise.

Reported: the fitted values against the spec; each filter's ATE (median, mean), the ratio to
the paper model, the fraction of steps with the ANEES inside its 95 % bounds. Results go to
experiments/results/bias_fit.json after each step (a rerun with the same settings skips the
finished ones), and the table between the ``<!-- bias_fit -->`` markers of docs/bias-states.md.
"""

from __future__ import annotations

import json
import time

import bias_states
import common
import jax
import jax.numpy as jnp
import numpy as np

from jaxslam import config as config_mod
from jaxslam import montecarlo, pipeline, sim
from jaxslam.argtypes import count
from jaxslam.ekf import FilterOptions
from jaxslam.logs import replace_marked_block
from tuning.noise import fit_noise
from tuning.problem import auto_n_max

SCRIPT = "bias_fit"
SCENARIO = "one_loop"
SENSORS = ("nominal", "realistic")
# the bias states' noise fields (the config's noise keys and NoiseParams fields)
BIAS_NOISE = tuple(bias_states.bias_noise(sim.SimConfig()))
FILTERS = ("paper", "bias_spec", "bias_fitted")


def _sim_config(sensors: str) -> sim.SimConfig:
    return sim.SimConfig(realistic=sensors == "realistic")


def fit_bias_noise(sensors: str, seed: int, max_steps: int, max_rounds: int, say) -> dict:
    """The bias model fitted to one training log of ``sensors``: the fitted bias noise (the
    config's keys) and the fit's report."""
    sc = _sim_config(sensors)
    mission = sim.simulate_jit(jax.random.key(seed), SCENARIO, sc)
    log = pipeline.mission_to_log(mission, SCENARIO, seed, sc)
    spec = bias_states.bias_noise(sc)
    cfg = config_mod.merge(bias_states.bias_config(sc), "bias_fit start")  # starts at the spec
    t0 = time.perf_counter()
    fit = fit_noise([log], cfg, max_rounds=max_rounds, max_steps=max_steps, progress=say)
    fitted = {k: float(getattr(fit.noise, k)) for k in BIAS_NOISE}
    return {
        "training_seed": seed,
        "fitted": fitted,
        "spec": spec,
        "at_floor": {k: bool(fit.at_floor.get(k, False)) for k in BIAS_NOISE},
        "labels_converged": bool(fit.labels_converged),
        "seconds": time.perf_counter() - t0,
    }


def evaluate(sensors: str, fitted: dict, missions: int, seed: int, bar) -> dict:
    """The three filters on the same ``missions`` test missions of ``sensors``."""
    sc = _sim_config(sensors)
    n_max = auto_n_max(SCENARIO, sc)
    spec = bias_states.bias_params(sc)
    fitted_params = spec._replace(
        noise=spec.noise._replace(**{k: jnp.asarray(v, jnp.float64) for k, v in fitted.items()})
    )
    runs = {
        "paper": (spec, FilterOptions()),
        "bias_spec": (spec, FilterOptions(model=bias_states.BIAS_MODEL)),
        "bias_fitted": (fitted_params, FilterOptions(model=bias_states.BIAS_MODEL)),
    }
    out = {}
    for name, (params, options) in runs.items():
        bar.phase(f"{sensors}: {name}")
        res = montecarlo.run_montecarlo(
            params,
            SCENARIO,
            missions,
            seed=seed,
            sim_config=sc,
            n_max=n_max,
            options=options,
            initial_error=True,
        )
        ate = np.asarray(res.missions["ate"])
        nees = montecarlo.summarize(res)["nees"]
        out[name] = {
            "ate_median": float(np.median(ate)),
            "ate_mean": float(np.mean(ate)),
            "anees_inside": float(nees["fraction_inside"]),
            "anees_average": float(nees["average_over_time"]),
            "anees_bounds_95": [float(b) for b in nees["bounds_95"]],
        }
    for name in FILTERS:
        out[name]["ratio_to_paper"] = out[name]["ate_median"] / out["paper"]["ate_median"]
    return out


def table(res: dict) -> str:
    lines = [
        f"One one_loop training log per sensor set (fit-noise, bias model), "
        f"{res['settings']['missions']} test missions (seed {res['settings']['seed']}); "
        "only the bias noise differs between the filters; ATE in m (median / mean), ratio of "
        "medians to the paper model, ANEES: fraction of the steps inside its 95 % bounds.",
        "",
        "| sensors | filter | ATE | / paper | ANEES inside |",
        "|---|---|---|---|---|",
    ]
    for sensors in SENSORS:
        job = res.get(sensors)
        if not job or "eval" not in job:
            continue
        for name in FILTERS:
            e = job["eval"][name]
            lines.append(
                f"| {sensors} | {name.replace('_', ' ')} | {e['ate_median']:.2f} / "
                f"{e['ate_mean']:.2f} | {e['ratio_to_paper']:.2f} | "
                f"{100 * e['anees_inside']:.0f}% |"
            )
    lines += ["", "Fitted bias noise against the spec it started from:", ""]
    lines += ["| sensors | " + " | ".join(BIAS_NOISE) + " |", "|---|" + "---|" * len(BIAS_NOISE)]
    for sensors in SENSORS:
        job = res.get(sensors)
        if not job or "fit" not in job:
            continue
        f, s = job["fit"]["fitted"], job["fit"]["spec"]
        cells = [f"{f[k]:.3g} ({s[k]:.3g})" for k in BIAS_NOISE]
        lines.append(f"| {sensors} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = common.parser(__doc__)
    ap.add_argument("--missions", type=count(1), default=10, help="test missions a sensor set")
    ap.add_argument("--max-steps", type=count(1), default=30, help="BFGS steps per round")
    ap.add_argument("--max-rounds", type=count(1), default=2, help="association rounds")
    ap.add_argument(
        "--sensors", nargs="+", choices=SENSORS, default=list(SENSORS), help="sensor sets to run"
    )
    ap.add_argument("--out", default=str(common.RESULTS), help="results folder")
    common.add_seed(ap)
    args = ap.parse_args(argv)
    common.prepare(args.out, SCRIPT)
    common.enable_x64()
    path = common.Path(args.out) / f"{SCRIPT}.json"
    settings = {"missions": args.missions, "seed": args.seed, "max_steps": args.max_steps}
    settings["max_rounds"] = args.max_rounds
    res = json.loads(path.read_text()) if path.is_file() else {}
    if res.get("settings") != settings:
        res = {"settings": settings}
    with common.progress(SCRIPT, "bias fit", 2 * len(args.sensors), unit="step") as bar:
        done = 0
        for sensors in args.sensors:
            job = res.setdefault(sensors, {})
            if "fit" not in job:
                bar.phase(f"{sensors}: fit-noise on the training log")
                job["fit"] = fit_bias_noise(
                    sensors, args.seed + 500, args.max_steps, args.max_rounds, bar.phase
                )
                common.write_json(path, res, indent=1)
            done += 1
            bar.update(done)
            if "eval" not in job:
                job["eval"] = evaluate(sensors, job["fit"]["fitted"], args.missions, args.seed, bar)
                common.write_json(path, res, indent=1)
            done += 1
            bar.update(done)
    text = table(res)
    (common.Path(args.out) / f"{SCRIPT}.md").write_text(text + "\n")
    if common.Path(args.out).resolve() == common.RESULTS.resolve():
        doc = common.ROOT / "docs" / "bias-states.md"
        replace_marked_block(doc, SCRIPT, text)
    print(text)


if __name__ == "__main__":
    main()
