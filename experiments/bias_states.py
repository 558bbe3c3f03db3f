"""The bias states (issue 20) measured: Monte-Carlo missions of every scenario filtered three
ways on the same missions: the paper's model, the bias model, and dead reckoning.

    python experiments/bias_states.py                      # 100 missions a scenario
    python experiments/bias_states.py --missions 4 --scenarios one_loop no_loop   # a quick look
    python experiments/bias_states.py --sensors ablation --scenarios one_loop --missions 10

- realistic sensors (compass bias with a random walk, DVL scale error, gyro bias), every
  scenario of ``jaxslam.sim.SCENARIOS``: per scenario the ATE (median, mean) of the paper
  model, of the bias model and of dead reckoning (Monte-Carlo's ``dr_ate``, the same missions
  without sonar, filtered with the paper model), the ratios bias/DR and bias/paper, the
  fraction of the steps whose ANEES is inside its two-sided 95 % bounds (summary.json's
  ``nees.fraction_inside``), and the final error of each bias estimate against the simulator's
  truth with the filter's predicted std (RMS, mean std, fraction within 2 sigma);
- nominal sensors: bias-model ATE against paper-model ATE (the bias states must not cost where
  there is no bias: ratio <= 1.05);
- loop detection with realistic sensors at the default thresholds on one_loop: the pooled event
  F1 of the five rules (Monte-Carlo's monitor-mode detector: anchor ``nearest``, as
  ``experiments/loops.py``'s ``five_rules_nearest``), with either model, against the oracle
  (the five rules on the true poses and associations, ``loops.oracle_inputs``), same missions.

- ablation (``--sensors ablation``, not in the default run): nominal sensors, each bias state
  on its own and all three, every filter started at the true pose: what each state costs where
  there is no bias (a state that no sensor observes well costs its prior: the paper model
  knows the bias is zero, the bias model only knows it to its posterior std).

Both filters run with the process noise matched to the simulator's IMU noise (``--noise
matched``, the default, as ``experiments/consistency.py``: the NEES test is a test of a filter
whose model is right; ``--noise default`` keeps the library's defaults, whose position random
walk makes the filter conservative) and start from a draw of their prior N(true pose, P0), not
from the true pose (Monte-Carlo's ``initial_error``); the bias states start at zero, so their
initial error is the simulator's draw.

The bias model: ``compass_bias``, ``dvl_scale`` and ``gyro_bias`` on, their noise at the
simulator's realistic spec (``jaxslam.sim.SimConfig``): ``compass_bias_std`` =
``compass_bias_deg`` (2 deg), ``compass_bias_walk`` = ``compass_bias_walk_deg`` (0.05 deg /
sqrt(s)), ``dvl_scale_std`` = ``dvl_scale_std`` (0.02) with no walk (the simulated scale is
constant), ``gyro_bias_std`` = ``gyro_bias_deg_s`` (0.05 deg/s), ``gyro_bias_walk`` =
``gyro_bias_walk_deg_s`` (0.002 deg/s / sqrt(s)). Everything else is the filter's
defaults (ICNN, 15 s tentative window, the sensors' noise), ``n_max`` per scenario as
``experiments/loops.py``.

Results go to experiments/results/bias_states.json after every job (atomically), each job
(sensors and scenario) with its settings: a run skips the jobs already there with the same
settings, replaces a job only when it reruns it with others and keeps every other job (so
realistic and nominal may be run at different sizes); a job cut off mid-way resumes from its
Monte-Carlo checkpoint (experiments/results/.bias_states_*.npz). The table goes to
experiments/results/bias_states.md and between the ``<!-- bias_states -->`` markers of
docs/bias-states.md; the issue's targets are printed as met / not met.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import common
import consistency
import jax
import jax.numpy as jnp
import numpy as np
from loops import oracle_inputs, rates

from jaxslam import logs, montecarlo, sim
from jaxslam import loop_closure as lc
from jaxslam.argtypes import count
from jaxslam.contracts import NavModel
from jaxslam.ekf import FilterOptions, default_params
from tuning.problem import auto_n_max

BIAS_MODEL = NavModel(compass_bias=True, dvl_scale=True, gyro_bias=True)
BIASES = BIAS_MODEL.biases
LOOP_SCENARIO = "one_loop"
SCRIPT = "bias_states"


def bias_noise(config: sim.SimConfig) -> dict[str, float]:
    """The bias states' noise (the config's ``noise`` keys) at ``config``'s realistic spec."""
    deg = math.pi / 180
    return {
        "compass_bias_std": config.compass_bias_deg * deg,
        "compass_bias_walk": config.compass_bias_walk_deg * deg,
        "dvl_scale_std": config.dvl_scale_std,
        "dvl_scale_walk": 0.0,  # the simulated scale error is constant
        "gyro_bias_std": config.gyro_bias_deg_s * deg,
        "gyro_bias_walk": config.gyro_bias_walk_deg_s * deg,
    }


def bias_config(config: sim.SimConfig) -> dict:
    """The run config's ``model`` and ``noise`` sections of the bias model."""
    model = {name: name in BIASES for name in ("compass_bias", "dvl_scale", "gyro_bias")}
    return {"model": {**model, "dvl_misalignment": False}, "noise": bias_noise(config)}


def bias_params(config: sim.SimConfig, noise: str = "matched"):
    """The default filter parameters with the bias noise at ``config``'s realistic spec and,
    with ``noise="matched"``, the process noise matched to the simulator's IMU."""
    p = default_params(jnp.float64)
    if noise == "matched":
        q = consistency.matched_params(config).noise
        p = p._replace(noise=p.noise._replace(q_xy=q.q_xy, q_phi=q.q_phi, q_v=q.q_v))
    biases = {k: jnp.asarray(v, jnp.float64) for k, v in bias_noise(config).items()}
    return p._replace(noise=p.noise._replace(**biases))


LOST_NEES = 30.0  # a mission whose time-averaged NEES exceeds ten times its 3 dof


def _mc(scenario, cfg, model, args, n_max, tag, bar, initial_error=None):
    """One Monte-Carlo run (its checkpoint beside the results) -> a compact summary.
    ``initial_error``: start from a draw of the prior (default: with matched noise)."""
    if initial_error is None:
        initial_error = args.noise == "matched"
    options = FilterOptions() if model is None else FilterOptions(model=model)
    params = bias_params(cfg, args.noise)
    ckpt = Path(args.out) / f".{SCRIPT}_{tag}.npz"
    bar.phase(f"{tag}: compiling and filtering")
    res = montecarlo.run_montecarlo(
        params,
        scenario,
        args.missions,
        seed=args.seed,
        sim_config=cfg,
        n_max=n_max,
        options=options,
        chunk=args.chunk,
        memory_gb=args.memory_gb,
        checkpoint=ckpt,
        score_loops=scenario == LOOP_SCENARIO and cfg.realistic,
        initial_error=initial_error,
        progress=lambda done, total, s: bar.update(done),
        progress_seconds=5.0,
    )
    s = montecarlo.summarize(res)
    ckpt.unlink(missing_ok=True)
    m = res.missions
    out = {
        "ate_median": float(np.median(m["ate"])),
        "ate_mean": float(np.mean(m["ate"])),
        "dr_ate_median": float(np.median(m["dr_ate"])),
        "dr_ate_mean": float(np.mean(m["dr_ate"])),
        "anees_fraction_inside": s["nees"]["fraction_inside"],
        "anees_average": s["nees"]["average_over_time"],
        "anees_bounds_95": s["nees"]["bounds_95"],
        # per mission: the time-averaged NEES (3 for a consistent filter) and whether the
        # mission was lost (a mean NEES above LOST_NEES: a wrong pairing broke its map)
        "nees_mission_median": float(np.median(m["nees_mean"])),
        "missions_lost": int(np.sum(m["nees_mean"] > LOST_NEES)),
        "duplicates_median": float(np.median(m["duplicates"])),
        "failed_updates": int(np.sum(m["failed_updates"])),
        "seconds": res.seconds,
        "compile_seconds": res.compile_seconds,
    }
    if "biases" in s:
        out["biases"] = s["biases"]
    if "loops" in s:
        out["loops"] = s["loops"]
    return out


def _mission_nees(r: dict) -> str:
    if "nees_mission_median" not in r:
        return "-"
    return f"{r['nees_mission_median']:.2f} ({r['missions_lost']})"


def oracle_f1(scenario: str, cfg: sim.SimConfig, missions: int, seed: int, tol: float) -> dict:
    """The five rules on the true poses and associations of Monte-Carlo's missions (mission i:
    key ``fold_in(key(seed), i)``), pooled event counts and rates (as experiments/loops.py)."""
    rules = lc.default_detector(jnp.float64)._replace(rules=jnp.asarray((True,) * 5))
    tp = fp = fn = 0
    for i in range(missions):
        mission = sim.simulate_jit(jax.random.fold_in(jax.random.key(seed), i), scenario, cfg)
        truth = sim.mission_loop_truth(mission, cfg)
        det = lc.detect(rules, oracle_inputs(mission), n_max=512, anchor="nearest").detected
        sc = lc.score_events(det, jnp.asarray(mission.t), jnp.asarray(truth.events), tol=tol)
        tp, fp, fn = tp + int(sc.tp), fp + int(sc.fp), fn + int(sc.fn)
    return {"tp": tp, "fp": fp, "fn": fn, **rates(tp, fp, fn)}


def run_job(sensors: str, scenario: str, args) -> dict:
    """Paper model and bias model (and, from the paper run, dead reckoning) on one scenario's
    missions; the oracle loop F1 where the loops are scored."""
    cfg = sim.SimConfig(realistic=sensors == "realistic")
    n_max = args.n_max or auto_n_max(scenario, cfg)
    t0 = time.perf_counter()
    row: dict = {"sensors": sensors, "scenario": scenario, "n_max": n_max}
    with common.progress(SCRIPT, f"{sensors} {scenario}", 2 * args.missions) as bar:
        paper = _mc(scenario, cfg, None, args, n_max, f"{sensors}_{scenario}_paper", bar)
        bar.update(args.missions)
        bar2 = _Offset(bar, args.missions)
        bias = _mc(scenario, cfg, BIAS_MODEL, args, n_max, f"{sensors}_{scenario}_bias", bar2)
        bar.update(2 * args.missions)
    row["paper"], row["bias"] = paper, bias
    row["dr"] = {"ate_median": paper["dr_ate_median"], "ate_mean": paper["dr_ate_mean"]}
    row["ratio_bias_dr"] = bias["ate_median"] / paper["dr_ate_median"]
    row["ratio_bias_paper"] = bias["ate_median"] / paper["ate_median"]
    row["ratio_bias_dr_mean"] = bias["ate_mean"] / paper["dr_ate_mean"]
    row["ratio_bias_paper_mean"] = bias["ate_mean"] / paper["ate_mean"]
    if "loops" in paper:
        print(f"[{SCRIPT}] {sensors} {scenario}: the oracle's loop detections", flush=True)
        row["oracle"] = oracle_f1(scenario, cfg, args.missions, args.seed, 15.0)
    row["seconds"] = time.perf_counter() - t0
    return row


ABLATION = {  # name -> bias states on (None: the paper model); from the true pose
    "paper model": None,
    "gyro_bias": NavModel(gyro_bias=True),
    "dvl_scale": NavModel(dvl_scale=True),
    "compass_bias": NavModel(compass_bias=True),
    "all three": BIAS_MODEL,
}


def run_ablation(scenario: str, args) -> dict:
    """Nominal sensors, one bias state at a time (their noise at the realistic spec), every
    filter started at the true pose: what each state costs where there is no bias."""
    cfg = sim.SimConfig(realistic=False)
    n_max = args.n_max or auto_n_max(scenario, cfg)
    t0 = time.perf_counter()
    row: dict = {"sensors": "nominal", "scenario": scenario, "n_max": n_max, "runs": {}}
    with common.progress(SCRIPT, f"ablation {scenario}", len(ABLATION) * args.missions) as bar:
        for i, (name, model) in enumerate(ABLATION.items()):
            tag = f"ablation_{scenario}_{name.replace(' ', '_')}"
            sub = _Offset(bar, i * args.missions)
            row["runs"][name] = _mc(scenario, cfg, model, args, n_max, tag, sub, False)
            bar.update((i + 1) * args.missions)
    row["seconds"] = time.perf_counter() - t0
    return row


class _Offset:
    """A progress bar whose updates start at ``offset`` (the second run of a job)."""

    def __init__(self, bar, offset):
        self.bar, self.offset = bar, offset

    def update(self, done):
        self.bar.update(self.offset + done)

    def phase(self, text):
        self.bar.phase(text)


# ---------------------------------------------------------------------------------------------
# Report


def _f(v, nd=2):
    return "n/a" if v is None else f"{v:.{nd}f}"


def _bias_cell(b: dict | None, name: str) -> str:
    if not b or name not in b:
        return "n/a"
    e = b[name]
    scale, unit = (180 / math.pi, "deg") if name == "compass_bias" else (1.0, "")
    if name == "gyro_bias":
        scale, unit = 180 / math.pi, "deg/s"
    nd = 4 if name != "compass_bias" else 2
    return (
        f"{e['rms_error'] * scale:.{nd}f} / {e['mean_std'] * scale:.{nd}f} {unit} "
        f"({e['fraction_within_2sigma']:.0%})"
    ).replace("  ", " ")


def table(results: dict) -> str:
    """The markdown report of every finished job."""
    jobs = results["jobs"]
    done = [jobs[k]["settings"] for k in jobs]
    sizes = ", ".join(
        f"{sensors} {missions}"
        for sensors in ("realistic", "nominal", "ablation")
        for missions in sorted(
            {jobs[k]["settings"]["missions"] for k in jobs if k.startswith(sensors)}
        )
    )
    seeds = sorted({d["seed"] for d in done})
    noises = sorted({d.get("noise", "default") for d in done})
    lines = [
        f"Missions a scenario: {sizes} (seed {', '.join(map(str, seeds))}), the same missions "
        f"for every filter; process noise {', '.join(noises)}; ATE in m (median / mean); "
        "ANEES: fraction of the steps inside its 95 % bounds; mission NEES: the median over "
        "the missions of each one's time-averaged NEES (3 when consistent), and the missions "
        f"lost (time-averaged NEES above {LOST_NEES:g}: a wrong pairing broke the map).",
        "",
        "Realistic sensors:",
        "",
    ]
    rows = []
    for key in (f"realistic/{s}" for s in sim.SCENARIOS):
        if key not in jobs:
            continue
        r = jobs[key]
        p, b, d = r["paper"], r["bias"], r["dr"]
        rows.append(
            [
                r["scenario"],
                f"{_f(d['ate_median'])} / {_f(d['ate_mean'])}",
                f"{_f(p['ate_median'])} / {_f(p['ate_mean'])}",
                f"{_f(b['ate_median'])} / {_f(b['ate_mean'])}",
                _f(r["ratio_bias_dr"]),
                _f(r["ratio_bias_paper"]),
                f"{p['anees_fraction_inside']:.0%}",
                f"{b['anees_fraction_inside']:.0%}",
                _mission_nees(b),
            ]
        )
    header = "scenario | DR ATE | paper ATE | bias ATE | bias / DR | bias / paper"
    header += " | ANEES inside (paper) | ANEES inside (bias)"
    header += " | bias: mission NEES median (missions lost)"
    lines += common.md_table(header, rows)
    lines += [
        "",
        "Final bias errors against the truth, realistic sensors: RMS error / mean predicted std "
        "(fraction of missions within 2 sigma):",
        "",
    ]
    rows = []
    for key in (f"realistic/{s}" for s in sim.SCENARIOS):
        if key in jobs:
            b = jobs[key]["bias"].get("biases")
            rows.append([jobs[key]["scenario"], *(_bias_cell(b, n) for n in BIASES)])
    lines += common.md_table(["scenario", *BIASES], rows)
    rows = []
    for key in (f"nominal/{s}" for s in sim.SCENARIOS):
        if key in jobs:
            r = jobs[key]
            p, b = r["paper"], r["bias"]
            rows.append(
                [
                    r["scenario"],
                    f"{_f(p['ate_median'])} / {_f(p['ate_mean'])}",
                    f"{_f(b['ate_median'])} / {_f(b['ate_mean'])}",
                    _f(r["ratio_bias_paper"], 3),
                    _f(r["ratio_bias_paper_mean"], 3),
                ]
            )
    if rows:
        lines += ["", "Nominal sensors (no bias to estimate):", ""]
        header = "scenario | paper ATE | bias ATE | bias / paper (median) | bias / paper (mean)"
        lines += common.md_table(header, rows)
    for key in (f"ablation/{s}" for s in sim.SCENARIOS):
        if key not in jobs:
            continue
        runs = jobs[key]["runs"]
        base = runs["paper model"]["ate_median"]
        lines += [
            "",
            f"Nominal sensors, {jobs[key]['scenario']}, one bias state at a time (noise at the "
            "realistic spec), every filter started at the true pose "
            f"({jobs[key]['settings']['missions']} missions):",
            "",
        ]
        rows = [
            [
                name,
                f"{_f(r['ate_median'])} / {_f(r['ate_mean'])}",
                _f(r["ate_median"] / base, 2),
                _mission_nees(r),
            ]
            for name, r in runs.items()
        ]
        header = "bias states | ATE | / paper model (median) | mission NEES median (lost)"
        lines += common.md_table(header, rows)
    loop = jobs.get(f"realistic/{LOOP_SCENARIO}")
    if loop and "oracle" in loop:
        lines += [
            "",
            f"Loop detection, realistic sensors, {LOOP_SCENARIO}, default thresholds:",
            "",
        ]
        rows = [
            ["five rules, paper model", _f(loop["paper"]["loops"]["f1"], 3)],
            ["five rules, bias model", _f(loop["bias"]["loops"]["f1"], 3)],
            ["oracle", _f(loop["oracle"]["f1"], 3)],
        ]
        lines += common.md_table("detector | F1", rows)
    return "\n".join(lines)


def targets(results: dict) -> list[tuple[str, bool | None]]:
    """The issue's targets: (what, met) for each measured one (None: not measured yet)."""
    jobs = results["jobs"]
    out = []
    for s in sim.SCENARIOS:
        r = jobs.get(f"realistic/{s}")
        if r is None or s == "no_loop":
            continue
        out.append(
            (f"{s}: bias ATE <= 0.5 x DR ({r['ratio_bias_dr']:.2f})", r["ratio_bias_dr"] <= 0.5)
        )
        out.append(
            (
                f"{s}: bias ATE <= 0.6 x paper ({r['ratio_bias_paper']:.2f})",
                r["ratio_bias_paper"] <= 0.6,
            )
        )
    for s in sim.SCENARIOS:
        r = jobs.get(f"realistic/{s}")
        if r is not None:
            f = r["bias"]["anees_fraction_inside"]
            out.append((f"{s}: ANEES inside its 95 % bounds >= 80 % of steps ({f:.0%})", f >= 0.8))
    for s in sim.SCENARIOS:
        r = jobs.get(f"nominal/{s}")
        if r is not None:
            q = r["ratio_bias_paper"]
            out.append((f"nominal {s}: bias ATE <= 1.05 x paper ({q:.3f})", q <= 1.05))
    loop = jobs.get(f"realistic/{LOOP_SCENARIO}")
    if loop and "oracle" in loop:
        f1, oracle = loop["bias"]["loops"]["f1"], loop["oracle"]["f1"]
        what = (
            f"{LOOP_SCENARIO}: five-rules F1 within 0.03 of the oracle ({f1:.3f} vs {oracle:.3f})"
        )
        out.append((what, f1 >= oracle - 0.03))
    return out


def write_report(results: dict, out: Path) -> str:
    md = table(results)
    common.write_text(out / f"{SCRIPT}.md", md + "\n")
    doc = common.ROOT / "docs" / "bias-states.md"
    if out.resolve() == common.RESULTS.resolve() and logs.replace_marked_block(doc, SCRIPT, md):
        print(f"[{SCRIPT}] wrote {doc}", flush=True)
    return md


def main(argv=None) -> None:
    ap = common.parser(__doc__)
    ap.add_argument("--missions", type=count(1), default=100, help="per scenario and sensor set")
    ap.add_argument("--scenarios", nargs="+", default=list(sim.SCENARIOS), choices=sim.SCENARIOS)
    ap.add_argument(
        "--sensors",
        nargs="+",
        default=["realistic", "nominal"],
        choices=["realistic", "nominal", "ablation"],
        help="ablation: nominal sensors, one bias state at a time, from the true pose",
    )
    ap.add_argument("--n-max", type=count(1), default=None, help="default: per scenario")
    ap.add_argument(
        "--chunk", type=count(1), default=None, help="missions a program (default: memory)"
    )
    ap.add_argument("--memory-gb", type=float, default=2.0, help="memory budget of a chunk")
    ap.add_argument(
        "--noise", default="matched", choices=("matched", "default"), help="process noise"
    )
    common.add_seed(ap)
    common.add_out(ap)
    args = ap.parse_args(argv)
    common.enable_x64()
    out = Path(args.out)
    path = common.prepare(out / f"{SCRIPT}.json", SCRIPT)
    settings = {"missions": args.missions, "seed": args.seed, "n_max": args.n_max}
    settings.update(chunk=args.chunk, memory_gb=args.memory_gb, noise=args.noise)
    results = {"jobs": {}}
    if path.is_file():  # every job keeps its own settings: a run with others adds, never drops
        old = json.loads(path.read_text())
        if "settings" in old:  # the first layout: one settings block for every job
            for row in old["jobs"].values():
                row.setdefault("settings", old["settings"])
        results["jobs"] = old["jobs"]
    for sensors in args.sensors:
        for scenario in args.scenarios:
            key = f"{sensors}/{scenario}"
            if results["jobs"].get(key, {}).get("settings") == settings:
                print(f"[{SCRIPT}] {key}: already in {path}, skipped", flush=True)
                continue
            if sensors == "ablation":
                row = run_ablation(scenario, args)
                ates = (f"{n} {r['ate_median']:.2f}" for n, r in row["runs"].items())
                summary = f"ATE median {', '.join(ates)} m"
            else:
                row = run_job(sensors, scenario, args)
                summary = (
                    f"ATE median DR {row['dr']['ate_median']:.2f} paper "
                    f"{row['paper']['ate_median']:.2f} bias {row['bias']['ate_median']:.2f} m"
                )
            row["settings"] = settings
            results["jobs"][key] = row
            common.write_json(path, results, indent=2)
            print(f"[{SCRIPT}] {key}: {summary} ({row['seconds']:.0f} s)", flush=True)
    print(write_report(results, out))
    print(f"wrote {path}")
    print("\nIssue 20's targets:")
    for what, met in targets(results):
        print(f"  {'met    ' if met else 'NOT MET'}  {what}")


if __name__ == "__main__":
    main()
