"""Filter consistency (Bar-Shalom): average pose NEES per time step over Monte-Carlo missions
against its 95 % chi-square bounds, and the average NIS of each sensor, per scenario; with and
without the compass, nominal and realistic sensors, standard EKF and first-estimates (FEJ).

    python experiments/consistency.py                     # 50 missions per setting
    python experiments/consistency.py --missions 8 --scenarios one_loop

Known association and no clutter, so that what is measured is the estimator, not the data
association (Bailey et al. 2006 set it up the same way). The filter's process noise is
matched to the simulator's IMU noise (``--noise matched``, the default: the NEES test is a
test of a filter whose model is right); ``--noise default`` keeps the library's defaults,
whose position random walk is ~60x the simulator's and makes the filter conservative. Each
filter starts from a draw of its prior N(true pose, P0), not from the true pose.
Each setting writes its row as soon as it is done (experiments/results/consistency.json,
merged with earlier rows); at the end a figure per scenario (consistency_<scenario>.png)
and a markdown table.

"Optimistic from" is the first time after which the 30-s mean of the average NEES stays above
the upper bound for the rest of the mission (none if it never settles there).
"""

from __future__ import annotations

import dataclasses
import json
import time
from functools import partial
from pathlib import Path

import common
import jax.numpy as jnp
import numpy as np
from common import RESULTS, ROOT

from jaxslam import montecarlo, sim
from jaxslam.argtypes import count, finite_float
from jaxslam.ekf import FilterOptions, default_params
from jaxslam.logs import replace_marked_block

# (sensors, compass, jacobians): the four sensor settings with the standard EKF first, for
# every scenario; then FEJ where the heading is unobservable (no compass), which is where the
# standard EKF's inconsistency comes from (with the compass the two agree to 2 decimals:
# measured on no_loop).
SETTINGS = (
    ("nominal", True, "standard"),
    ("nominal", False, "standard"),
    ("realistic", True, "standard"),
    ("realistic", False, "standard"),
)
FEJ_SETTINGS = (("nominal", False, "fej"),)
INITIAL_STD = (0.1, 0.1, np.deg2rad(1.0), 0.05, 0.05)


def key_of(row: dict) -> tuple:
    return (
        row["scenario"],
        row["sensors"],
        row["compass"],
        row["jacobians"],
        row["noise"],
        row.get("gyro_scale", 1.0),
    )


def optimistic_from(t: np.ndarray, anees: np.ndarray, hi: float, window_s: float = 30.0):
    """The first time after which the windowed mean ANEES stays above ``hi`` (or None)."""
    dt = float(np.median(np.diff(t)))
    w = max(1, int(round(window_s / dt)))
    smooth = np.convolve(anees, np.ones(w) / w, mode="same")
    above = smooth > hi
    if not above[-1]:
        return None
    k = len(above) - 1
    while k > 0 and above[k - 1]:
        k -= 1
    return float(t[k])


def matched_params(cfg: sim.SimConfig):
    """Process noise densities equal to what the simulator's IMU noise puts into eq. (2): a
    per-sample acceleration sigma s over dt moves the velocity by s dt (density s sqrt(dt)),
    the position by s dt^2 / 2; the gyro's moves the heading by s dt."""
    root = np.sqrt(cfg.dt)
    p = default_params(jnp.float64)._replace(tentative_window=jnp.asarray(0.0))  # the paper's
    f = partial(jnp.asarray, dtype=jnp.float64)
    noise = p.noise._replace(
        q_xy=f([0.5 * cfg.sigma_acc * cfg.dt * root] * 2),
        q_phi=f(cfg.sigma_gyro * root),
        q_v=f([cfg.sigma_acc * root] * 2),
    )
    return p._replace(noise=noise)


def run_setting(
    scenario, sensors, compass, jacobians, missions, seed, noise, gyro_scale=1.0
) -> dict:
    cfg = sim.SimConfig(clutter_rate=0.0, realistic=sensors == "realistic")
    cfg = dataclasses.replace(cfg, sigma_gyro=cfg.sigma_gyro * gyro_scale)
    if noise == "matched":
        params = matched_params(cfg)
    else:  # the paper's filter: every landmark kept (the library's default drops them at 15 s)
        params = default_params(jnp.float64)._replace(tentative_window=jnp.asarray(0.0))
    n_max = 8 * (-(-sim.n_landmarks(scenario, cfg) // 8))
    t0 = time.perf_counter()
    res = montecarlo.run_montecarlo(
        params,
        scenario,
        missions,
        seed=seed,
        sim_config=cfg,
        n_max=n_max,
        options=FilterOptions(association="known", jacobians=jacobians),
        initial_std=INITIAL_STD,
        compass=compass,
        initial_error=True,
    )
    seconds = time.perf_counter() - t0
    summary = montecarlo.summarize(res)
    anees, lo, hi = montecarlo.nees_bounds_series(res)
    s = res.series

    def anis(nis, dof):
        """Per-step average NIS per dof of the steps that had the sensor, and its bounds."""
        has = dof > 0
        total = float(np.sum(dof))
        if total == 0:
            return None
        per_step = np.where(has, nis / np.maximum(dof, 1), np.nan)
        # the bounds of one step's average: chi2 of that step's total dof (the typical one)
        d = float(np.median(dof[has]))
        lo_s, hi_s = montecarlo.chi2_ppf(0.025, d) / d, montecarlo.chi2_ppf(0.975, d) / d
        inside = (per_step[has] >= lo_s) & (per_step[has] <= hi_s)
        return {
            "per_dof": float(np.sum(nis) / total),
            "bounds_95_overall": [
                montecarlo.chi2_ppf(0.025, total) / total,
                montecarlo.chi2_ppf(0.975, total) / total,
            ],
            "fraction_of_steps_inside": float(np.mean(inside)),
        }

    return {
        "scenario": scenario,
        "sensors": sensors,
        "compass": compass,
        "jacobians": jacobians,
        "noise": noise,
        "gyro_scale": gyro_scale,
        "process_noise": {k: np.asarray(v).tolist() for k, v in params.noise._asdict().items()},
        "missions": missions,
        "seed": seed,
        "seconds": seconds,
        "ate_median": summary["metrics"]["ate"]["median"],
        "anees_mean": float(np.mean(anees)),
        "anees_bounds_95": [lo, hi],
        "nees_fraction_inside": float(np.mean((anees >= lo) & (anees <= hi))),
        "nees_fraction_above": float(np.mean(anees > hi)),
        "optimistic_from_s": optimistic_from(res.t, anees, hi),
        "duration_s": float(res.t[-1]),
        "nis": {
            "sonar": anis(s.nis_sonar, s.dof_sonar),
            "compass": anis(s.nis_compass, s.dof_compass),
            "dvl": anis(s.nis_dvl, s.dof_dvl),
        },
        "failed_updates": int(np.sum(res.missions["failed_updates"])),
        "nav_rejected": int(np.sum(res.missions["nav_rejected"])),
        "t": res.t[::10].tolist(),  # the figure's series, every 10th step
        "anees": anees[::10].tolist(),
    }


def table(rows: list[dict]) -> str:
    def nis(v):
        return "–" if v is None else f"{v['per_dof']:.2f}"

    def line(r: dict) -> str:
        lo, hi = r["anees_bounds_95"]
        opt = r["optimistic_from_s"]
        opt = "never" if opt is None else f"{opt:.0f} s of {r['duration_s']:.0f}"
        return (
            f"{r['scenario']} | {r['sensors']} | {'yes' if r['compass'] else 'no'} | "
            f"{r['jacobians']} | x{r.get('gyro_scale', 1.0):g} | "
            f"{r['anees_mean']:.2f} ({lo:.2f}–{hi:.2f}) | "
            f"{100 * r['nees_fraction_inside']:.0f}% | {opt} | {nis(r['nis']['sonar'])} | "
            f"{nis(r['nis']['compass'])} | {nis(r['nis']['dvl'])} | {r['ate_median']:.2f}"
        )

    header = (
        "scenario | sensors | compass | Jacobians | gyro noise | ANEES (95% bounds) | "
        "steps inside | optimistic from | NIS/dof sonar | compass | DVL | ATE median [m]"
    )
    return "\n".join(common.md_table(header, map(line, rows)))


def figure(rows: list[dict], scenario: str, path: Path) -> None:
    plt = common.pyplot()
    mine = [
        r
        for r in rows
        if r["scenario"] == scenario and r["noise"] == "matched" and r.get("gyro_scale", 1) == 1
    ]
    if not mine:
        return
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))  # realistic NEES is orders larger
    for ax, sensors in zip(axes, ("nominal", "realistic"), strict=True):
        for r in mine:
            if r["sensors"] != sensors:
                continue
            label = f"{'compass' if r['compass'] else 'no compass'}, {r['jacobians']}"
            ax.semilogy(r["t"], r["anees"], lw=1, label=label)
        lo, hi = next(r["anees_bounds_95"] for r in mine)
        ax.axhline(lo, color="k", ls=":", lw=0.8)
        ax.axhline(hi, color="k", ls=":", lw=0.8, label="95% bounds")
        ax.axhline(3.0, color="grey", lw=0.6)
        ax.set_title(f"{scenario}, {sensors} sensors ({mine[0]['missions']} missions)")
        ax.set_xlabel("time [s]")
        ax.legend(fontsize=8)
        ax.set_ylabel("average pose NEES (3 dof)")
    common.save_figure(fig, path, dpi=110)


def heading_figure(rows: list[dict], path: Path) -> None:
    """ANEES over time of the inflated-gyro, no-compass runs: standard EKF against FEJ."""
    plt = common.pyplot()
    mine = [r for r in rows if r.get("gyro_scale", 1.0) != 1.0]
    scenarios = sorted({r["scenario"] for r in mine}, key=sim.SCENARIOS.index)
    if not scenarios:
        return
    fig, axes = plt.subplots(1, len(scenarios), figsize=(5 * len(scenarios), 4), squeeze=False)
    for ax, sc in zip(axes[0], scenarios, strict=True):
        for r in (r for r in mine if r["scenario"] == sc):
            ax.semilogy(r["t"], r["anees"], lw=1, label=r["jacobians"])
        lo, hi = next(r["anees_bounds_95"] for r in mine if r["scenario"] == sc)
        ax.axhline(lo, color="k", ls=":", lw=0.8)
        ax.axhline(hi, color="k", ls=":", lw=0.8, label="95% bounds")
        g = next(r["gyro_scale"] for r in mine if r["scenario"] == sc)
        ax.set_title(f"{sc}, no compass, gyro noise x{g:g}")
        ax.set_xlabel("time [s]")
        ax.legend(fontsize=8)
    axes[0][0].set_ylabel("average pose NEES (3 dof)")
    common.save_figure(fig, path, dpi=110)


def all_rows(directory: Path = RESULTS) -> list[dict]:
    """Every row of every consistency*.json in ``directory`` (the figures and tables show the
    results of every file, whichever file a run wrote to)."""
    rows = []
    for path in sorted(directory.glob("consistency*.json")):
        rows += json.loads(path.read_text())["rows"]
    return rows


def write_tables() -> str:
    """The table of every row in experiments/results/consistency*.json, written between the
    ``<!-- consistency-table -->`` markers of docs/reliability.md."""
    rows = all_rows()
    rows.sort(
        key=lambda r: (
            sim.SCENARIOS.index(r["scenario"]),
            r.get("gyro_scale", 1.0),
            r["sensors"] != "nominal",
            not r["compass"],
            r["jacobians"] != "standard",
        )
    )
    text = table(rows)
    for doc in (ROOT / "docs" / "reliability.md",):
        replace_marked_block(doc, "consistency-table", text)
    return text


def main(argv=None) -> None:
    ap = common.parser(__doc__)
    ap.add_argument("--missions", type=count(1), default=50, help="per setting")
    common.add_seed(ap)
    ap.add_argument("--scenarios", nargs="+", default=list(sim.SCENARIOS), choices=sim.SCENARIOS)
    ap.add_argument(
        "--noise", default="matched", choices=("matched", "default"), help="the filter's noise"
    )
    ap.add_argument(
        "--gyro-scale",
        type=finite_float(0, lo_open=True),
        default=None,
        help="only the no-compass settings (standard and FEJ), with the simulator's gyro noise "
        "times this: heading uncertainty grows faster, where Bailey et al. found EKF-SLAM "
        "turns optimistic",
    )
    ap.add_argument(
        "--jacobians", nargs="+", default=None, choices=("standard", "fej"), help="only these"
    )
    ap.add_argument(
        "--sensors", nargs="+", default=None, choices=("nominal", "realistic"), help="only these"
    )
    ap.add_argument("--compass", default=None, choices=("yes", "no"), help="only these")
    common.add_out(ap, RESULTS / "consistency.json", "results file (merged with its rows)")
    ap.add_argument(
        "--missing", action="store_true", help="skip the settings --out already has a row for"
    )
    ap.add_argument("--replot", action="store_true", help="redraw the figures of --out, no runs")
    ap.add_argument(
        "--tables",
        action="store_true",
        help="only write the table of all results into docs/reliability.md",
    )
    args = ap.parse_args(argv)
    if args.tables:
        print(write_tables())
        return
    common.enable_x64()
    out = common.prepare(args.out, "consistency")  # before any work, or one line now
    rows = json.loads(out.read_text())["rows"] if out.exists() else []
    if args.replot:
        every = all_rows(out.parent)
        for scenario in args.scenarios:
            figure(every, scenario, out.with_name(f"consistency_{scenario}.png"))
        heading_figure(every, out.with_name("consistency_heading.png"))
        print(table(rows))
        return
    # every scenario's sensor settings first, FEJ after: an interrupted run has the most rows
    plan = [
        (sc, *st) for group in (SETTINGS, FEJ_SETTINGS) for sc in args.scenarios for st in group
    ]
    scale = 1.0 if args.gyro_scale is None else args.gyro_scale
    if args.gyro_scale is not None:
        plan = [(sc, "nominal", False, j) for sc in args.scenarios for j in ("standard", "fej")]
    if args.jacobians is not None:
        plan = [p for p in plan if p[3] in args.jacobians]
    if args.sensors is not None:
        plan = [p for p in plan if p[1] in args.sensors]
    if args.compass is not None:
        plan = [p for p in plan if p[2] == (args.compass == "yes")]
    if args.missing:
        done = {key_of(r) for r in rows}
        plan = [p for p in plan if (*p, args.noise, scale) not in done]
    print(f"{len(plan)} settings to run: " + "; ".join(" ".join(map(str, p)) for p in plan))
    for scenario, sensors, compass, jacobians in plan:
        row = run_setting(
            scenario, sensors, compass, jacobians, args.missions, args.seed, args.noise, scale
        )
        rows = [r for r in rows if key_of(r) != key_of(row)] + [row]
        rows.sort(key=lambda r: (sim.SCENARIOS.index(r["scenario"]), key_of(r)[1:]))
        common.write_json(out, {"rows": rows})
        print(table([row]).splitlines()[-1], f"({row['seconds']:.0f} s)", flush=True)
        if args.gyro_scale is None:
            figure(all_rows(out.parent), scenario, out.with_name(f"consistency_{scenario}.png"))
        else:
            heading_figure(all_rows(out.parent), out.with_name("consistency_heading.png"))
    print(table(rows))


if __name__ == "__main__":
    main()
