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
of ``bias_states.py``) are filtered four ways, every filter started from a draw of its prior:

- the paper's model (no bias state);
- the bias model at the realistic spec (``bias_states.py``'s bias model);
- the bias model with the fitted bias noise;
- the bias states the training log supports, with the fitted noise: ``jaxslam fit-noise``'s
  likelihood-ratio test of each state (:func:`tuning.noise.bias_state_tests`) on the training
  log keeps a state or switches it off (none kept: the paper's model).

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
from jaxslam.ekf import FilterOptions, NavModel
from jaxslam.logs import replace_marked_block
from tuning.noise import bias_state_tests, fit_noise
from tuning.problem import auto_n_max

SCRIPT = "bias_fit"
SCENARIO = "one_loop"
SENSORS = ("nominal", "realistic")
# the bias states' noise fields (the config's noise keys and NoiseParams fields)
BIAS_NOISE = tuple(bias_states.bias_noise(sim.SimConfig()))
FILTERS = ("paper", "bias_spec", "bias_fitted", "bias_selected")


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


def _fitted_params(sc: sim.SimConfig, fitted: dict):
    """The test filters' parameters (``bias_states.bias_params``) with the fitted bias noise."""
    spec = bias_states.bias_params(sc)
    return spec._replace(
        noise=spec.noise._replace(**{k: jnp.asarray(v, jnp.float64) for k, v in fitted.items()})
    )


def select_states(sensors: str, seed: int, fitted: dict) -> dict:
    """Which bias states the training log supports (:func:`tuning.noise.bias_state_tests`,
    what ``jaxslam fit-noise`` reports: the likelihood ratio against the model without each,
    95 %), at the noise of the ``bias_fitted`` filter; ``model``: the states kept."""
    sc = _sim_config(sensors)
    mission = sim.simulate_jit(jax.random.key(seed), SCENARIO, sc)
    log = pipeline.mission_to_log(mission, SCENARIO, seed, sc)
    cfg = config_mod.merge(bias_states.bias_config(sc), "bias_fit start")
    tests = bias_state_tests([log], cfg, _fitted_params(sc, fitted).noise)
    return {"tests": tests, "model": {s: t["supported"] for s, t in tests.items()}}


def evaluate(
    sensors: str,
    fitted: dict,
    missions: int,
    seed: int,
    bar,
    selected: dict | None = None,
    only: tuple[str, ...] = FILTERS,
) -> dict:
    """The filters ``only`` (default all of :data:`FILTERS`; ``bias_selected`` needs the
    ``selected`` states) on the same ``missions`` test missions of ``sensors``."""
    sc = _sim_config(sensors)
    n_max = auto_n_max(SCENARIO, sc)
    spec = bias_states.bias_params(sc)
    fitted_params = _fitted_params(sc, fitted)
    runs = {
        "paper": (spec, FilterOptions()),
        "bias_spec": (spec, FilterOptions(model=bias_states.BIAS_MODEL)),
        "bias_fitted": (fitted_params, FilterOptions(model=bias_states.BIAS_MODEL)),
    }
    if selected is not None:
        runs["bias_selected"] = (fitted_params, FilterOptions(model=NavModel(**selected)))
    out = {}
    for name, (params, options) in runs.items():
        if name not in only:
            continue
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
    return out


def with_ratios(evals: dict) -> dict:
    """Each filter's median ATE over the paper model's (``ratio_to_paper``)."""
    for e in evals.values():
        e["ratio_to_paper"] = e["ate_median"] / evals["paper"]["ate_median"]
    return evals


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
            e = job["eval"].get(name)
            if e is None:
                continue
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
    states = ("gyro_bias", "compass_bias", "dvl_scale")
    lines += [
        "",
        "The states the training log supports (`jaxslam fit-noise`'s likelihood-ratio test at "
        "the fitted noise: LR against the 95 % chi-square threshold; the `bias selected` "
        "filter keeps the supported ones):",
        "",
        "| sensors | " + " | ".join(states) + " |",
        "|---|" + "---|" * len(states),
    ]
    for sensors in SENSORS:
        tests = res.get(sensors, {}).get("select", {}).get("tests")
        if tests is None:
            continue
        cells = []
        for st in states:
            t = tests.get(st)
            word = "kept" if t and t["supported"] else "off"
            cells.append(f"{t['lr']:.1f} / {t['threshold']:.1f}: {word}" if t else "-")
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
    with common.progress(SCRIPT, "bias fit", 3 * len(args.sensors), unit="step") as bar:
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
            fitted = job["fit"]["fitted"]
            if "eval" not in job:
                job["eval"] = evaluate(
                    sensors, fitted, args.missions, args.seed, bar, only=FILTERS[:3]
                )
                common.write_json(path, res, indent=1)
            done += 1
            bar.update(done)
            if "select" not in job:
                bar.phase(f"{sensors}: likelihood-ratio tests of the bias states")
                job["select"] = select_states(sensors, args.seed + 500, fitted)
                common.write_json(path, res, indent=1)
            if "bias_selected" not in job["eval"]:
                selected = job["select"]["model"]
                job["eval"].update(
                    evaluate(
                        sensors, fitted, args.missions, args.seed, bar, selected, ("bias_selected",)
                    )
                )
                common.write_json(path, res, indent=1)
            with_ratios(job["eval"])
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
