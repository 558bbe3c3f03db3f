"""Reproduce the paper's figures and claims, and write a report with them embedded (the main job
of ``make demo``).

    python experiments/paper.py --size demo --out demo          # a few minutes on a laptop CPU
    python experiments/paper.py --size full                     # experiments/results/paper/

Progress is saved after every step and every Monte-Carlo chunk of 20 missions
(``OUT/.paper_progress.json``): after an interruption the same command carries on.

- Fig. 2 analogue: a simulated no_loop mission (``jaxslam simulate`` + ``jaxslam run``): true
  path green, estimate black, true landmarks blue *, estimated landmarks red + with 95 %
  ellipses; no detection expected.
- Fig. 3 analogue: the same with one loop, the green pentagram at the landmark of each
  detection, and the paper's claim made quantitative: the pose covariance trace and the mean
  covariance trace of the landmarks mapped before the loop, over time, detection marked.
- Fig. 5 analogue: the three-loop mission with realistic sensors; and the same pipeline on
  the MRCLAM robot (real data, when ../shared/data is there) with its detections.
- "Each loop improves the estimate": ATE, final error and pose covariance of EKF-SLAM against
  dead reckoning (the same filter without sonar) and against a run where re-observations of
  landmarks first seen more than dt2 ago are ignored (gate mode with a detector that never
  fires), over ``--missions`` missions per scenario (at full size with nominal and with
  realistic sensors: compass bias and DVL scale error).
- The detector's value: precision / recall / F1 of the five rules (anchors ``first`` and
  ``nearest``) against the two baselines and the oracle on the same missions, at the paper's
  settings; the tuned ones from experiments/results/tuning.json when present.

Every number in the report is computed here (or read from the named results file).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import sys
import threading
import time
import warnings
from functools import partial
from pathlib import Path

import common
import jax
import jax.numpy as jnp
import numpy as np
from common import CONFIGS, RESULTS, ROOT, SHARED
from loops import THRESHOLDS, rates, score_variants
from real_data import jaxslam

from jaxslam import batching, ekf, runner, sim
from jaxslam import config as config_mod
from jaxslam import loop_closure as lc
from jaxslam.argtypes import count
from jaxslam.logs import replace_marked_block
from tuning.problem import auto_n_max

SIZES = {
    "demo": {"missions": 6, "scenarios": ("one_loop", "three_loops"), "realistic": ()},
    # realistic sensors (compass bias, DVL scale error) too, where loop closures matter most;
    # run in this order (the paper's Figs. 5 and 3 first), reported in the scenarios' order
    "full": {
        "missions": 100,
        "scenarios": sim.SCENARIOS,
        "realistic": ("three_loops", "one_loop", "no_loop", "figure_eight", "lawnmower"),
    },
}
INITIAL_STD = (0.1, 0.1, math.radians(1.0), 0.05, 0.05)
DEFAULT_OUT = RESULTS / "paper"


def params_of(cfg: config_mod.Config):
    return config_mod.filter_params(cfg, jnp.float64)


def detector_settings(cfg: config_mod.Config) -> lc.DetectorParams:
    """The config's detector thresholds (the defaults: the paper's settings)."""
    det = cfg.detector
    return lc.default_detector(jnp.float64)._replace(
        **{k: jnp.asarray(getattr(det, k)) for k in THRESHOLDS}
    )


# ---------------------------------------------------------------------------------------------
# single missions through the command line (Figs. 2, 3, 5)


def single(scenario: str, seed: int, realistic: bool, out: Path, name: str) -> dict:
    log = out / "work" / f"{name}_log"
    run = out / "work" / f"{name}_run"
    jaxslam(
        "simulate", "--scenario", scenario, "--seed", seed, "--out", log,
        *(["--realistic"] if realistic else []),
    )  # fmt: skip
    summary = run_log(log, run, out, f"{name}.png")
    return {"scenario": scenario, "seed": seed, "realistic": realistic, **summary}


def bias_figure(seed: int, out: Path, name: str = "fig_bias_three_loops") -> dict:
    """The realistic three_loops mission of Fig. 5 filtered with and without the bias states
    (``experiments/bias_states.py``'s bias model): the tracks against the truth, and each
    bias estimate against the simulator's truth over time with its 2-sigma band."""
    from bias_states import bias_config

    from jaxslam import logs

    log = out / "work" / "fig5_three_loops_log"  # the same mission as Fig. 5
    if not (log / "mission.json").is_file():
        jaxslam(
            "simulate", "--scenario", "three_loops", "--seed", seed, "--out", log, "--realistic"
        )
    cfg = out / "work" / f"{name}.json"
    common.write_json(cfg, bias_config(sim.SimConfig(realistic=True)), indent=2)
    runs = {}
    for model, options in (("paper", ()), ("bias", ("--config", cfg))):
        run = out / "work" / f"{name}_{model}_run"
        fig5_run = out / "work" / "fig5_three_loops_run"
        if model == "paper" and _finished_run(fig5_run):
            run = fig5_run  # Fig. 5 filtered this log with the defaults already
        else:
            if run.exists():
                shutil.rmtree(run)
            jaxslam("run", log, "--out", run, *options)
        (folder,) = [p for p in run.iterdir() if p.is_dir()]
        runs[model] = {
            "tum": np.loadtxt(folder / "trajectory.tum", ndmin=2),
            "report": json.loads((folder / "report.json").read_text()),
            "biases": np.genfromtxt(folder / "biases.csv", delimiter=",", names=True)
            if model == "bias"
            else None,
        }
    truth = logs.read_log(log).groundtruth
    _bias_figure(runs, truth, out / f"{name}.png")
    return {
        "figure": f"{name}.png",
        "seed": seed,
        "ate_paper": runs["paper"]["report"]["slam"]["ate_rmse"],
        "ate_bias": runs["bias"]["report"]["slam"]["ate_rmse"],
        "dr_ate": runs["paper"]["report"]["dead_reckoning"]["ate_rmse"],
        "biases": runs["bias"]["report"].get("biases"),
    }


def _finished_run(run: Path) -> bool:
    """Whether ``run`` holds one finished ``jaxslam run`` (its report written)."""
    folders = [p for p in run.iterdir() if p.is_dir()] if run.is_dir() else []
    return len(folders) == 1 and (folders[0] / "report.json").is_file()


def _bias_figure(runs: dict, truth: dict, path: Path) -> None:
    plt = common.pyplot()
    fig = plt.figure(figsize=(12, 7))
    ax = fig.add_subplot(1, 2, 1)
    ax.plot(truth["x"], truth["y"], "-", color="green", lw=1.5, label="true path")
    ax.plot(*runs["paper"]["tum"][:, 1:3].T, "-", color="0.55", lw=1, label="paper model")
    ax.plot(*runs["bias"]["tum"][:, 1:3].T, "-", color="black", lw=1, label="bias states")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(fontsize=8, loc="best")
    a, b = runs["paper"]["report"]["slam"]["ate_rmse"], runs["bias"]["report"]["slam"]["ate_rmse"]
    ax.set_title(f"realistic sensors: ATE {a:.2f} m (paper), {b:.2f} m (bias)", fontsize=10)
    est = runs["bias"]["biases"]
    units = {
        "compass_bias": (180 / math.pi, "compass bias [deg]"),
        "dvl_scale": (100.0, "DVL scale error [%]"),
        "gyro_bias": (180 / math.pi, "gyro bias [deg/s]"),
    }
    names = [n for n in units if n in est.dtype.names]
    for i, n in enumerate(names):
        scale, label = units[n]
        axb = fig.add_subplot(len(names), 2, 2 * i + 2)
        mean, std = est[n] * scale, est[f"{n}_std"] * scale
        axb.fill_between(est["t"], mean - 2 * std, mean + 2 * std, color="red", alpha=0.2, lw=0)
        axb.plot(est["t"], mean, "-", color="black", lw=1, label="estimate ± 2σ")
        if n in truth:
            axb.plot(truth["t"], np.asarray(truth[n]) * scale, "-", color="green", label="truth")
        axb.set_ylabel(label, fontsize=8)
        if i == 0:
            axb.legend(fontsize=8, loc="best")
        if i == len(names) - 1:
            axb.set_xlabel("t [s]")
    common.save_figure(fig, path, dpi=110)


def run_log(log: Path, run: Path, out: Path, figure: str, *options) -> dict:
    """``jaxslam run`` on one log; its figure copied to ``out / figure``; the headline numbers
    of its report."""
    if run.exists():
        shutil.rmtree(run)
    jaxslam("run", log, "--out", run, *options)
    (folder,) = [p for p in run.iterdir() if p.is_dir()]
    shutil.copy(folder / "figure.png", out / figure)
    report = json.loads((folder / "report.json").read_text())
    return {
        "figure": figure,
        "detections": report["loops"]["detections"],
        "true_events": report["loops"].get("true_events"),
        "loop_score": report["loops"].get("score"),
        "ate": report["slam"]["ate_rmse"],
        "dr_ate": report["dead_reckoning"]["ate_rmse"],
        "landmarks": report["landmarks"],
    }


def mrclam(out: Path) -> dict | None:
    data = SHARED / "mrclam7"
    if not data.is_dir():
        print(f"[paper] mrclam: skipped, {data} not found (the shared MRCLAM data)", flush=True)
        return None
    log = out / "work" / "mrclam_log"
    run = out / "work" / "mrclam_run"
    jaxslam("convert", "mrclam", data, "--robot", 3, "--out", log)
    # the hand-set camera noise (the first setting tried, before any fit): the best of the
    # settings experiments/real_data.py compares (the fitted Gaussian gates too tightly for
    # the camera's heavy-tailed errors)
    cfg = CONFIGS / "mrclam_wide.json"
    summary = run_log(log, run, out, "fig5_mrclam.png", "--config", cfg)
    return {"config": str(cfg.relative_to(ROOT)), **summary}


# ---------------------------------------------------------------------------------------------
# uncertainty before and after the loop (Fig. 3's claim)


@dataclasses.dataclass(frozen=True)
class _LandmarkTrace(ekf.Observe):
    """Each step's outputs and the trace of each mapped landmark's covariance (NaN: none)."""

    def hook(self, acc, prior, inputs, belief, out, extra):
        d = jnp.diagonal(belief.cov)[belief.nav_dim :].reshape(-1, 2).sum(-1)
        return acc, (out, jnp.where(belief.active, d, jnp.nan))


def uncertainty(scenario: str, seed: int, out: Path) -> dict:
    cfg = config_mod.load(None)
    params = params_of(cfg)
    sc = sim.SimConfig()
    mission = sim.simulate_jit(jax.random.key(seed), scenario, sc)
    n_max = auto_n_max(scenario, sc)
    b0 = ekf.init_belief(mission.initial_pose, jnp.asarray(INITIAL_STD), n_max)

    trace = _LandmarkTrace()
    _, (o, lm_trace) = ekf.run_filter(params, b0, mission.inputs, cfg.options(), observe=trace)
    det = cfg.detector
    settings = detector_settings(cfg)
    detected = np.asarray(
        lc.detect(settings, lc.inputs_from_outputs(o), n_max=n_max, anchor=det.anchor).detected
    )
    t = np.asarray(mission.t)
    pose_trace = np.asarray(o.pose_cov[:, 0, 0] + o.pose_cov[:, 1, 1])
    lm = np.asarray(lm_trace)
    dt = float(np.median(np.diff(t)))
    rows = []
    for k in np.flatnonzero(detected):
        # the EKF starts correcting at the first re-observations, before the rules fire:
        # compare 60 s before the detection with 60 s after it
        before = max(k - int(round(60.0 / dt)), 0)
        after = min(k + int(round(60.0 / dt)), len(t) - 1)
        mapped = np.isfinite(lm[before])  # the landmarks mapped by then
        rows.append(
            {
                "t": float(t[k]),
                "pose_trace_60s_before": float(pose_trace[before]),
                "pose_trace_after_60s": float(pose_trace[after]),
                "landmark_trace_60s_before": float(np.nanmean(lm[before][mapped])),
                "landmark_trace_after_60s": float(np.nanmean(lm[after][mapped])),
                "landmarks_mapped_before": int(mapped.sum()),
            }
        )
    _uncertainty_figure(t, pose_trace, lm, detected, out / "fig3_uncertainty.png")
    return {"scenario": scenario, "seed": seed, "figure": "fig3_uncertainty.png", "loops": rows}


def _uncertainty_figure(t, pose_trace, lm, detected, path: Path) -> None:
    plt = common.pyplot()
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    a1.semilogy(t, pose_trace, "k-", lw=1)
    a1.set_ylabel("pose cov trace (xx + yy) [m²]")
    first = np.flatnonzero(detected)
    if first.size:
        # the landmarks mapped just before the first loop, each one's trace over time
        dt = float(np.median(np.diff(t)))
        mapped = np.isfinite(lm[max(first[0] - int(round(60.0 / dt)), 0)])
        with warnings.catch_warnings():  # steps before the first landmark: all-NaN rows
            warnings.simplefilter("ignore", RuntimeWarning)
            mean = np.nanmean(np.where(mapped[None, :], lm, np.nan), axis=1)
        a2.semilogy(t, mean, "r-", lw=1, label="landmarks mapped 60 s before the first detection")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        a2.semilogy(t, np.nanmean(lm, axis=1), "0.6", lw=1, label="all mapped landmarks")
    a2.set_ylabel("mean landmark cov trace [m²]")
    a2.set_xlabel("time [s]")
    for ax in (a1, a2):
        for k in first:
            ax.axvline(t[k], color="limegreen", lw=2, alpha=0.7)
        ax.grid(alpha=0.3)
    a2.legend(fontsize=8, loc="upper left")
    a1.set_title("one_loop: uncertainty before and after the loop (green: detection)")
    common.save_figure(fig, path, dpi=110)


# ---------------------------------------------------------------------------------------------
# Monte-Carlo: loops improve the estimate; the detector against baselines


def never_detect() -> lc.DetectorParams:
    return lc.default_detector(jnp.float64)._replace(dt1=jnp.asarray(jnp.inf))


ERROR_KEYS = ("ate", "final_error", "pose_trace_final", "pose_trace_mean")
RUNS = ("slam", "dead_reckoning", "ignore_old_reobservations")


def monte_carlo(
    scenario: str,
    missions: int,
    realistic: bool,
    seed: int,
    chunk: int = 20,
    state: dict | None = None,
    save=None,
    max_duration: float | None = None,
) -> dict:
    """SLAM, dead reckoning and ignore-old-landmarks runs on ``missions`` missions, ``chunk``
    at a time (memory stays bounded whatever the count). After every chunk ``save(state)`` is
    called with the sums so far; passing that ``state`` back resumes after its last chunk.
    Mission i is drawn from ``fold_in(key(seed), i)`` whatever the chunking; ``max_duration``
    cuts the scenario (tests)."""
    cfg = config_mod.load(None)
    params = params_of(cfg)
    sc = sim.SimConfig(realistic=realistic, max_duration=max_duration)
    n_max = auto_n_max(scenario, sc)
    mode = batching.resolve("auto", n_max)
    std = jnp.asarray(INITIAL_STD)
    gate = never_detect()
    det = cfg.detector
    settings = detector_settings(cfg)

    icnn = cfg.options(association="icnn")

    def ignore_old(b, inp):
        return ekf.run_filter(params, b, inp, icnn.replace(loop_gate=True), detector=gate)

    ignore_old_batch = batching.over_missions(ignore_old, mode)
    if state is None:
        state = {
            "next": 0,
            "seconds": 0.0,
            "sums": {r: [0.0] * len(ERROR_KEYS) for r in RUNS},
            "counts": None,
            "detections": None,
        }
    for first in range(state["next"], missions, chunk):
        idx = np.arange(first, min(missions, first + chunk))
        keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(seed), i))(idx)
        batch = sim.simulate_batch(keys, scenario, sc)
        b0 = jax.vmap(lambda p: ekf.init_belief(p, std, n_max))(batch.initial_pose)
        t0 = time.perf_counter()
        _, out = runner.run_batch(params, b0, batch.inputs, icnn, mode)
        dr0 = jax.vmap(lambda p: ekf.init_belief(p, std, 1))(batch.initial_pose)
        dr_inputs = ekf.no_sonar(batch.inputs, keep_slots=False)
        _, dr = runner.run_batch(params, dr0, dr_inputs, icnn.dead_reckoning(), "vmap")
        _, ign = ignore_old_batch(b0, batch.inputs)
        state["seconds"] += time.perf_counter() - t0
        truth = np.asarray(batch.true_pose)[..., :2]
        for name, o in zip(RUNS, (out, dr, ign), strict=True):
            e = np.hypot(*(np.asarray(o.pose)[..., :2] - truth).transpose(2, 0, 1))
            trace = np.asarray(o.pose_cov[..., 0, 0] + o.pose_cov[..., 1, 1])
            per_mission = (
                np.sqrt(np.mean(e**2, axis=1)),
                e[:, -1],
                trace[:, -1],
                np.mean(trace, axis=1),
            )
            state["sums"][name] = [
                float(a + np.sum(b)) for a, b in zip(state["sums"][name], per_mission, strict=True)
            ]
        # the detector on the SLAM run's outputs (no re-run), against the same truth
        counts, detections, _ = score_variants(batch, out, sc, n_max, settings, tol=det.tol)
        if state["counts"] is None:
            state["counts"] = {v: [0, 0, 0] for v in counts}
            state["detections"] = {v: 0 for v in counts}
        for v in counts:
            total = zip(state["counts"][v], counts[v], strict=True)
            state["counts"][v] = [int(a + b) for a, b in total]
            state["detections"][v] += int(sum(detections[v]))
        state["next"] = int(idx[-1] + 1)
        if save is not None:
            save(state)
    return {
        "scenario": scenario,
        "realistic": realistic,
        "missions": missions,
        "seconds_filtering": state["seconds"],
        **{
            name: {k: v / missions for k, v in zip(ERROR_KEYS, state["sums"][name], strict=True)}
            for name in RUNS
        },
        "detectors": {
            name: {
                "detections_per_mission": state["detections"][name] / missions,
                **rates(*c),
            }
            for name, c in state["counts"].items()
        },
    }


# ---------------------------------------------------------------------------------------------
# report


def _sensors(mc: dict) -> str:
    return "realistic" if mc.get("realistic") else "nominal"


def _f(v, digits=3) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def headline(res: dict) -> list[str]:
    """The table of the paper's claims and what was measured, one row per claim."""
    f2, f3, f5 = res["fig2"], res["fig3"], res["fig5"]
    lines = [
        "| claim | measured |",
        "|---|---|",
        f"| no loop, no detection (Fig. 2) | {f2['detections']} detections |",
        f"| one loop detected (Fig. 3) | {f3['detections']} detection(s), "
        f"{f3['true_events']} true event(s) |",
        f"| three loops, realistic sensors (Fig. 5) | {f5['detections']} detections, "
        f"{f5['true_events']} true events |",
    ]
    for row in res["uncertainty"]["loops"][:1]:
        lines.append(
            f"| landmark uncertainty shrinks after the loop | mean cov trace of the "
            f"{row['landmarks_mapped_before']} landmarks mapped 60 s before the detection: "
            f"{row['landmark_trace_60s_before']:.3f} → {row['landmark_trace_after_60s']:.3f} m² "
            f"60 s after; pose {row['pose_trace_60s_before']:.3f} → "
            f"{row['pose_trace_after_60s']:.3f} m² |"
        )
    for mc in res["monte_carlo"]:
        s, d, i = mc["slam"], mc["dead_reckoning"], mc["ignore_old_reobservations"]
        lines.append(
            f"| loops improve the estimate, {mc['scenario']} ({mc['missions']} missions"
            f"{', realistic sensors' if mc.get('realistic') else ''}) | ATE "
            f"{s['ate']:.3f} m with loops, {i['ate']:.3f} m ignoring old landmarks, "
            f"{d['ate']:.3f} m dead reckoning |"
        )
    if res.get("mrclam"):
        m = res["mrclam"]
        lines.append(
            f"| real data, MRCLAM 7 robot 3 | ATE {m['ate']:.3f} m (dead reckoning "
            f"{m['dr_ate']:.3f} m), {m['landmarks']} landmarks (15 true), "
            f"{m['detections']} loop detections |"
        )
    return lines


def body(res: dict, figures: str = "", level: int = 2) -> list[str]:
    """Every figure and table of the report: figure paths prefixed with ``figures``, section
    headings at ``level``."""
    f2, f3, f5 = res["fig2"], res["fig3"], res["fig5"]
    h = "#" * level
    lines = [
        f"{h} Fig. 2 analogue: no loop",
        "",
        f"![no_loop]({figures}{f2['figure']})",
        "",
        f"no_loop, seed {f2['seed']}: ATE {f2['ate']:.3f} m (dead reckoning "
        f"{f2['dr_ate']:.3f} m), {f2['landmarks']} landmarks, {f2['detections']} detections.",
        "",
        f"{h} Fig. 3 analogue: one loop",
        "",
        f"![one_loop]({figures}{f3['figure']})",
        "",
        f"![uncertainty]({figures}{res['uncertainty']['figure']})",
        "",
        "| detection at [s] | pose trace 60 s before → 60 s after [m²] | mean trace of the "
        "landmarks mapped 60 s before, then → 60 s after [m²] |",
        "|---|---|---|",
    ]
    for row in res["uncertainty"]["loops"]:
        lines.append(
            f"| {row['t']:.1f} | {row['pose_trace_60s_before']:.4f} → "
            f"{row['pose_trace_after_60s']:.4f} | {row['landmark_trace_60s_before']:.4f} → "
            f"{row['landmark_trace_after_60s']:.4f} |"
        )
    lines += [
        "",
        f"{h} Fig. 5 analogue: three loops, realistic sensors",
        "",
        f"![three_loops]({figures}{f5['figure']})",
        "",
        f"three_loops (realistic: compass bias, DVL scale error), seed {f5['seed']}: "
        f"{f5['detections']} detections against {f5['true_events']} true events "
        f"(score {json.dumps(f5['loop_score'])}); ATE {f5['ate']:.3f} m, dead reckoning "
        f"{f5['dr_ate']:.3f} m.",
    ]
    if res.get("fig_bias"):
        b = res["fig_bias"]
        lines += [
            "",
            f"{h} The same mission with the bias states (issue 20)",
            "",
            f"![bias states]({figures}{b['figure']})",
            "",
            f"three_loops (realistic), seed {b['seed']}, filtered with the paper's model and "
            "with the compass-bias, DVL-scale and gyro-bias states (their noise at the "
            f"simulator's spec, `experiments/bias_states.py`): ATE {b['ate_paper']:.3f} m "
            f"against {b['ate_bias']:.3f} m (dead reckoning {b['dr_ate']:.3f} m); right: "
            "each bias estimate with its 2-sigma band against the truth.",
        ]
    if res.get("mrclam"):
        m = res["mrclam"]
        lines += [
            "",
            f"![mrclam]({figures}{m['figure']})",
            "",
            f"MRCLAM dataset 7, robot 3 (Leung et al., IJRR 2011; noise from `{m['config']}`): "
            f"{m['detections']} detections against {m['true_events']} revisit events "
            f"(score {json.dumps(m['loop_score'])}).",
        ]
    lines += [
        "",
        f"{h} Each loop improves the estimate",
        "",
        'Mean over missions; "ignoring old landmarks" rejects re-observations of landmarks '
        "first seen more than dt2 ago (gate mode with a detector that never fires).",
        "",
        "| scenario | sensors | missions | variant | ATE [m] | final error [m] | final pose "
        "trace [m²] |",
        "|---|---|---|---|---|---|---|",
    ]
    for mc in res["monte_carlo"]:
        for key, label in (
            ("slam", "EKF-SLAM with loop closures"),
            ("ignore_old_reobservations", "ignoring old landmarks"),
            ("dead_reckoning", "dead reckoning"),
        ):
            e = mc[key]
            lines.append(
                f"| {mc['scenario']} | {_sensors(mc)} | {mc['missions']} | {label} | "
                f"{e['ate']:.3f} | "
                f"{e['final_error']:.3f} | {e['pose_trace_final']:.4f} |"
            )
    lines += [
        "",
        f"{h} The detector's value (paper's settings: dt1 60 s, dt2 120 s, dt3 300 s, Dist 0.5 % "
        "of the distance travelled)",
        "",
        "| scenario | sensors | variant | detections / mission | precision | recall | F1 |",
        "|---|---|---|---|---|---|---|",
    ]
    for mc in res["monte_carlo"]:
        for name, d in mc["detectors"].items():
            lines.append(
                f"| {mc['scenario']} | {_sensors(mc)} | {name} | "
                f"{d['detections_per_mission']:.2f} | "
                f"{d['precision']:.3f} | {d['recall']:.3f} | {d['f1']:.3f} |"
            )
    if res.get("tuned"):
        lines += [
            "",
            "Tuned thresholds (from `experiments/results/tuning.json`, `jaxslam tune`; F1 on "
            "held-out missions):",
            "",
            "| scenario | default F1 | tuned F1 (lhs) |",
            "|---|---|---|",
        ]
        for row in res["tuned"]:
            lines.append(f"| {row['scenario']} | {_f(row['default'])} | {_f(row['tuned'])} |")
    return lines


def made_by(res: dict) -> str:
    return (
        f"Size `{res['size']}` ({res['missions']} missions per scenario); made by "
        f"`python experiments/paper.py --size {res['size']}` in {res['seconds']:.0f} s."
    )


def report(res: dict, out: Path) -> str:
    """``out/report.md``: the headline table, then every figure and table."""
    lines = [
        "# jaxslam: the paper reproduced",
        "",
        '"SLAM and a Novel Loop Closure Detection for Autonomous Underwater Vehicles" '
        "(../shared/paper.txt): EKF-SLAM with the AUV model of eqs. 2-4, ICNN association, "
        "and the five-rule loop-closure detector, on simulated missions and on real data. "
        + made_by(res),
        "",
        "## Headline numbers",
        "",
        *headline(res),
        "",
        *body(res),
    ]
    text = "\n".join(lines) + "\n"
    common.write_text(out / "report.md", text)
    return text


def write_readmes(res: dict, out: Path, root: Path = ROOT) -> list[Path]:
    """The results of ``res`` (figures in ``out``) into the ``<!-- paper -->`` blocks of
    experiments/README.md (every figure and table) and docs/paper.md (the headline table), so that
    the numbers there are the script's. Returns the files changed."""
    readme = root / "experiments" / "README.md"
    figures = Path(out).resolve().relative_to(readme.parent.resolve()).as_posix() + "/"
    full = [made_by(res), "", *headline(res), "", *body(res, figures, level=3)]
    short = [made_by(res) + " Every figure and table: "
             "[experiments/README.md](../experiments/README.md#the-paper-reproduced).", "",
             *headline(res)]  # fmt: skip
    changed = []
    for doc, lines in ((readme, full), (root / "docs" / "paper.md", short)):
        if doc.is_file() and replace_marked_block(doc, "paper", "\n".join(lines)):
            changed.append(doc)
    return changed


def _tuned_rows() -> list[dict]:
    path = RESULTS / "tuning.json"
    if not path.is_file():
        return []
    rows = json.loads(path.read_text()).get("rows", [])
    return [
        {"scenario": r["scenario"], "default": r["test_default"], "tuned": r["test_tuned"]}
        for r in rows
        if r.get("searcher") == "lhs"
    ]


SINGLE_STEPS = ("fig2", "fig3", "uncertainty", "fig5", "fig_bias", "mrclam")


def with_progress(label: str, fn):
    """``fn()`` under a progress line (a bar on a terminal; plain lines every few seconds
    otherwise, also while a compile or a long filter call blocks)."""
    with common.progress("paper", label, 1, unit="mission") as bar:
        bar.phase("simulating and filtering")
        result = fn()
        bar.update(1)
    return result


def single_steps(out: Path, seed: int) -> dict:
    """The steps of one mission each, by their key in paper.json."""
    return {
        "fig2": lambda: single("no_loop", seed, False, out, "fig2_no_loop"),
        "fig3": lambda: single("one_loop", seed, False, out, "fig3_one_loop"),
        "uncertainty": lambda: with_progress(
            "uncertainty", lambda: uncertainty("one_loop", seed, out)
        ),
        "fig5": lambda: single("three_loops", seed, True, out, "fig5_three_loops"),
        "fig_bias": lambda: with_progress("fig_bias", lambda: bias_figure(seed, out)),
        "mrclam": lambda: mrclam(out),
    }


def _parser():
    ap = common.parser(__doc__)
    ap.add_argument("--size", choices=tuple(SIZES), default="demo", help="how many missions")
    ap.add_argument("--missions", type=count(1), default=None, help="override the size's count")
    ap.add_argument("--out", default=None, help="default: experiments/results/paper")
    ap.add_argument(
        "--jobs",
        type=count(1),
        default=min(2, os.cpu_count() or 1),
        help="steps run side by side: the single missions beside the Monte-Carlo runs "
        "(default: 2 where there are two cores; JAX compiles and runs release the GIL)",
    )
    common.add_seed(ap)
    ap.add_argument(
        "--readme",
        action="store_true",
        help="no runs: write OUT/paper.json's results into docs/paper.md and experiments/README.md "
        "(a full-size run into the default OUT does this when it finishes)",
    )
    ap.add_argument(
        "--redo",
        nargs="+",
        choices=SINGLE_STEPS,
        default=None,
        help="recompute only these single-mission steps of OUT/paper.json (e.g. after a "
        "default changed), keep its other results, and write the READMEs as --readme does",
    )
    return ap


def _write_readmes(res: dict, out: Path) -> None:
    for doc in write_readmes(res, out):
        print(f"[paper] wrote {doc}")


def _redo(args, out: Path) -> None:
    """Recompute the single-mission steps ``args.redo`` of OUT/paper.json."""
    results = out / "paper.json"
    if not results.is_file():
        sys.exit(f"paper: {results}: no results to redo steps of (run without --redo)")
    common.enable_x64()
    res = json.loads(results.read_text())
    for key in args.redo:
        t = time.perf_counter()
        res[key] = single_steps(out, args.seed)[key]()
        print(f"[paper] {key}: {time.perf_counter() - t:.0f} s", flush=True)
    common.write_json(results, res, indent=1)
    report(res, out)
    if out.resolve() == DEFAULT_OUT.resolve() and res.get("size") == "full":
        _write_readmes(res, out)


def _readme_only(out: Path) -> None:
    results = out / "paper.json"
    if not results.is_file():
        sys.exit(f"paper: {results}: no results to write (run the same without --readme)")
    _write_readmes(json.loads(results.read_text()), out)


def _load_progress(saved: Path, job: dict) -> dict | None:
    """The saved progress of this job, None if there is none; exits if it is another job's."""
    if not saved.is_file():
        return None
    try:
        earlier = json.loads(saved.read_text())
    except ValueError:
        earlier = None
    if not isinstance(earlier, dict) or earlier.get("job") != job:
        # never discard saved work silently: it may be hours of Monte-Carlo missions
        was = earlier.get("job") if isinstance(earlier, dict) else "unreadable"
        sys.exit(
            f"paper: {saved}: progress of another job ({was}), not {job}; rerun with "
            "those settings to finish it, or remove the file (or choose another --out) to "
            "start afresh"
        )
    return earlier


def side_by_side(background, foreground) -> None:
    """``background()`` in a thread beside ``foreground()`` here. An error of either is raised
    once both have finished (the steps each finished are saved), the foreground's first. The
    thread is a daemon: an interrupt here ends the process without waiting for it."""
    errors: list[BaseException] = []

    def guarded():
        try:
            background()
        except BaseException as e:  # raised again below, in the main thread
            errors.append(e)

    thread = threading.Thread(target=guarded, name="paper-lane", daemon=True)
    thread.start()
    try:
        foreground()
    except KeyboardInterrupt:
        raise
    except BaseException:
        thread.join()
        raise
    thread.join()
    if errors:
        raise errors[0]


def _mc_key(scenario: str, realistic: bool) -> str:
    return f"monte_carlo{'_realistic' if realistic else ''}/{scenario}"


def main(argv=None) -> None:
    """Run the paper's steps at ``--size`` (resuming saved progress) and write the report."""
    args = _parser().parse_args(argv)
    out = Path(args.out or DEFAULT_OUT)
    if args.redo:
        return _redo(args, out)
    if args.readme:
        return _readme_only(out)
    size = SIZES[args.size]
    missions = args.missions or size["missions"]
    common.prepare(out / "work", "paper")  # before any work: OUT can be written, or one line
    (out / "work").mkdir(exist_ok=True)
    t0 = time.perf_counter()
    # progress after every step (and every Monte-Carlo chunk): the same command resumes
    job = {"size": args.size, "missions": missions, "seed": args.seed}
    saved = out / ".paper_progress.json"
    progress = _load_progress(saved, job)
    if progress is None:
        progress = {"job": job, "done": {}, "partial": {}, "seconds": 0.0}
    else:
        t0 -= progress["seconds"]
        print(f"[paper] resuming: {', '.join(progress['done']) or 'nothing'} done", flush=True)
    common.enable_x64()

    def save() -> None:
        progress["seconds"] = time.perf_counter() - t0
        common.write_json(saved, progress)

    def mc(scenario: str, realistic: bool = False) -> dict:
        key = _mc_key(scenario, realistic)

        bar = common.progress("paper", key, missions)

        def keep(state):
            with lock:
                progress["partial"][key] = state
                save()
            bar.update(state["next"])

        state = progress["partial"].get(key)
        with bar:
            bar.phase("simulating and filtering")
            # the same missions' draws with either sensors (seed + 1000)
            seed = args.seed + 1000
            return monte_carlo(scenario, missions, realistic, seed, state=state, save=keep)

    lock = threading.Lock()

    def run_lane(lane) -> None:
        for key, fn in lane:
            if key in progress["done"]:
                continue
            t = time.perf_counter()
            result = fn()
            with lock:
                progress["done"][key] = result
                progress["partial"].pop(key, None)
                save()
            print(f"[paper] {key}: {time.perf_counter() - t:.0f} s", flush=True)

    singles = list(single_steps(out, args.seed).items())
    mcs = [(_mc_key(sc, False), partial(mc, sc)) for sc in size["scenarios"]]
    mcs += [(_mc_key(sc, True), partial(mc, sc, True)) for sc in size["realistic"]]
    if args.jobs > 1:
        # two lanes: the single missions in a thread, the Monte-Carlo runs here (where a
        # Ctrl-C lands); each step's result is saved when it ends
        side_by_side(partial(run_lane, singles), partial(run_lane, mcs))
    else:
        run_lane(singles + mcs)
    done = progress["done"]
    res: dict = {"size": args.size, "missions": missions}
    res.update({k: v for k, v in done.items() if not k.startswith("monte_carlo")})
    res["monte_carlo"] = [done[_mc_key(sc, False)] for sc in size["scenarios"]] + [
        done[_mc_key(sc, True)] for sc in sim.SCENARIOS if sc in size["realistic"]
    ]
    res["tuned"] = _tuned_rows()
    res["seconds"] = time.perf_counter() - t0
    common.write_json(out / "paper.json", res, indent=1)
    report(res, out)
    shutil.rmtree(out / "work", ignore_errors=True)
    saved.unlink(missing_ok=True)
    print(f"[paper] wrote {out / 'report.md'} in {res['seconds']:.0f} s")
    if args.size == "full" and out.resolve() == DEFAULT_OUT.resolve():
        _write_readmes(res, out)


if __name__ == "__main__":
    main()
