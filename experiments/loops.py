"""Loop-closure detection over Monte-Carlo missions: the five rules against baselines and an
oracle, per scenario, nominal and realistic sensors.

    python experiments/loops.py                    # 100 missions per scenario and sensor set
    python experiments/loops.py --missions 10      # a quick look

For every mission: simulate (jaxslam.sim), filter once (jaxslam.ekf, ICNN association,
tentative landmarks), then score every detector variant on the filter's per-step outputs
(the filter is not re-run per variant) against the simulator's true loop events
(event-based, tol 15 s):
- five rules, anchor ``first`` (the paper, exactly) and ``nearest``;
- baseline "re-observation": any return fused with a landmark first seen >= dt2 ago (rule 3
  with the age of rule 2), rule 5 kept so that one loop is not reported every step;
- baseline "deviation": the estimated position within the rule-4 distance of the estimated
  track >= dt2 ago (no sonar at all), rule 5 kept likewise;
- oracle: the five rules (anchor ``nearest``) on the true poses and true associations, which
  shows how much of the gap is the rules and how much the estimate.

Writes experiments/results/loops.json, loops.png and prints a markdown table.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import common
import jax
import jax.numpy as jnp
import numpy as np

from jaxslam import batching, runner, sim
from jaxslam import loop_closure as lc
from jaxslam.argtypes import count
from jaxslam.contracts import Assoc
from jaxslam.ekf import FilterOptions, default_params, init_belief
from tuning.problem import auto_n_max

INITIAL_STD = (0.1, 0.1, np.deg2rad(1.0), 0.05, 0.05)
VARIANTS = ("five_rules_first", "five_rules_nearest", "reobservation", "deviation", "oracle")


def oracle_inputs(mission: sim.SimMission) -> lc.DetectorInputs:
    """Detector inputs from the truth: true positions and true landmark identities (a return
    of an id seen before is FUSED with it, the first one is NEW)."""
    inp = jax.tree.map(np.asarray, mission.inputs)
    t = np.asarray(mission.t)
    xy = np.asarray(mission.true_pose)[:, :2]
    ids = np.where(inp.sonar_valid, inp.sonar_id, -1)
    kind = np.zeros(ids.shape, np.int32)
    first_t = np.zeros(ids.shape)
    first_xy = np.zeros(ids.shape + (2,))
    seen: dict[int, int] = {}
    for k, j in zip(*np.nonzero(ids >= 0), strict=True):
        lid = int(ids[k, j])
        if lid not in seen:
            seen[lid] = k
            kind[k, j] = Assoc.NEW
        else:
            kind[k, j] = Assoc.FUSED
        first_t[k, j] = t[seen[lid]]
        first_xy[k, j] = xy[seen[lid]]
    return lc.DetectorInputs(
        jnp.asarray(t),
        jnp.asarray(xy),
        jnp.asarray(kind),
        jnp.asarray(ids),
        jnp.asarray(first_t),
        jnp.asarray(first_xy),
    )


def deviation_baseline(t, xy, params: dict) -> np.ndarray:
    """Detections (bool per step) of "the track comes back within the rule-4 distance of where
    it was >= dt2 ago", with rules 1 and 5; the track is subsampled to 1 s for the search."""
    t, xy = np.asarray(t), np.asarray(xy)
    stride = max(1, int(round(1.0 / max(np.median(np.diff(t)), 1e-9))))
    ts, xys = t[::stride], xy[::stride]
    travelled = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    out = np.zeros(t.shape, bool)
    last = -np.inf
    for k in range(t.size):
        if t[k] < params["dt1"] or t[k] - last < params["dt3"]:
            continue
        old = ts <= t[k] - params["dt2"]
        if not old.any():
            continue
        threshold = params["dist"] + params["dist_fraction"] * travelled[max(k - 1, 0)]
        if np.min(np.hypot(*(xys[old] - xy[k]).T)) <= threshold:
            out[k] = True
            last = t[k]
    return out


RULE_VARIANTS = (  # name, anchor, rules 1-5 (the detector variants run on the filter's outputs)
    ("five_rules_first", "first", (True,) * 5),
    ("five_rules_nearest", "nearest", (True,) * 5),
    ("reobservation", "first", (False, True, True, False, True)),
)
THRESHOLDS = ("dt1", "dt2", "dt3", "dist", "dist_fraction")


def score_variants(
    batch: sim.SimMission,
    out,
    sim_config: sim.SimConfig,
    n_max: int,
    settings: lc.DetectorParams | None = None,
    tol: float = 15.0,
):
    """Every variant of :data:`VARIANTS` on a batch of filtered missions, against the
    simulator's true loop events: per variant the summed ``[tp, fp, fn]`` and the detections
    of each mission, and the true events of each mission."""
    settings = settings if settings is not None else lc.default_detector(jnp.float64)
    thresholds = {k: float(getattr(settings, k)) for k in THRESHOLDS}
    inputs = lc.inputs_from_outputs(out)
    det = {}
    for name, anchor, rules in RULE_VARIANTS:
        s = settings._replace(rules=jnp.asarray(rules))
        fn = jax.vmap(lambda i, s=s, a=anchor: lc.detect(s, i, n_max=n_max, anchor=a).detected)
        det[name] = np.asarray(fn(inputs))
    all_rules = settings._replace(rules=jnp.asarray((True,) * 5))
    counts = {v: np.zeros(3, int) for v in VARIANTS}
    detections: dict[str, list[int]] = {v: [] for v in VARIANTS}
    n_events = []
    for b in range(np.asarray(batch.t).shape[0]):
        mission = jax.tree.map(lambda a, b=b: a[b], batch)
        truth = sim.mission_loop_truth(mission, sim_config)
        t = np.asarray(mission.t)
        oracle = lc.detect(all_rules, oracle_inputs(mission), n_max=512, anchor="nearest")
        per = {
            **{k: v[b] for k, v in det.items()},
            "deviation": deviation_baseline(t, np.asarray(out.detect_xy[b]), thresholds),
            "oracle": np.asarray(oracle.detected),
        }
        n_events.append(len(truth.events))
        for name, d in per.items():
            sc = lc.score_events(jnp.asarray(d), jnp.asarray(t), jnp.asarray(truth.events), tol=tol)
            counts[name] += [int(sc.tp), int(sc.fp), int(sc.fn)]
            detections[name].append(int(np.sum(d)))
    return counts, detections, n_events


def rates(tp: int, fp: int, fn: int) -> dict[str, float]:
    """Precision, recall and F1 of event counts (1 where nothing was there to get wrong)."""
    return {
        "precision": tp / (tp + fp) if tp + fp else 1.0,
        "recall": tp / (tp + fn) if tp + fn else 1.0,
        "f1": 2 * tp / (2 * tp + fp + fn) if 2 * tp + fp + fn else 1.0,
    }


def run(
    missions: int,
    chunk: int,
    n_max_arg: int | None,
    seed: int,
    scenarios=sim.SCENARIOS,
    sensors=("nominal", "realistic"),
    on_row=None,
    progress_dir: Path | None = None,
) -> dict:
    params = default_params(jnp.float64)._replace(tentative_window=jnp.asarray(15.0))
    settings = {k: float(v) for k, v in lc.default_detector()._asdict().items() if k != "rules"}
    rows = []
    for realistic in [s == "realistic" for s in sensors]:
        cfg = sim.SimConfig(realistic=realistic)
        for scenario in scenarios:
            # room for the true landmarks plus tentative clutter ones, per scenario
            n_max = n_max_arg or auto_n_max(scenario, cfg)
            t0 = time.perf_counter()
            counts = {v: np.zeros(3, int) for v in VARIANTS}  # tp, fp, fn
            detections = {v: [] for v in VARIANTS}
            n_events = []
            # progress after every chunk, so that an interrupted run continues where it was
            job = {"scenario": scenario, "realistic": realistic, "missions": missions}
            job.update(chunk=chunk, seed=seed, n_max=n_max)
            saved = None
            if progress_dir is not None:
                saved = progress_dir / f".loops_progress_{scenario}_{int(realistic)}.json"
            first = 0
            if saved is not None and saved.is_file():
                state = json.loads(saved.read_text())
                if state["job"] == job:
                    first = state["next"]
                    counts = {v: np.asarray(c, int) for v, c in state["counts"].items()}
                    detections, n_events = state["detections"], state["n_events"]
                    t0 -= state["seconds"]
                    print(f"  {scenario}: resuming at mission {first}", flush=True)
            for start in range(first, missions, chunk):
                idx = np.arange(start, min(missions, start + chunk))
                keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(seed), i))(idx)
                batch = sim.simulate_batch(keys, scenario, cfg)
                b0 = jax.vmap(lambda p, n=n_max: init_belief(p, jnp.asarray(INITIAL_STD), n))(
                    batch.initial_pose
                )
                icnn = FilterOptions(association="icnn")
                _, out = runner.run_batch(
                    params, b0, batch.inputs, icnn, batching.resolve("auto", n_max)
                )
                c, d, e = score_variants(batch, out, cfg, n_max)
                for name in VARIANTS:
                    counts[name] += c[name]
                    detections[name] += d[name]
                n_events += e
                print(f"  {scenario}: {idx[-1] + 1}/{missions} missions", flush=True)
                if saved is not None:
                    state = {
                        "job": job,
                        "next": int(idx[-1] + 1),
                        "counts": {v: c.tolist() for v, c in counts.items()},
                        "detections": {v: [int(x) for x in d] for v, d in detections.items()},
                        "n_events": [int(x) for x in n_events],
                        "seconds": time.perf_counter() - t0,
                    }
                    common.write_json(saved, state)
            for name in VARIANTS:
                tp, fp, fn = counts[name]
                row = {
                    "scenario": scenario,
                    "realistic": realistic,
                    "n_max": n_max,
                    "variant": name,
                    "missions": missions,
                    "events_per_mission": float(np.mean(n_events)),
                    "detections_per_mission": float(np.mean(detections[name])),
                    "tp": int(tp),
                    "fp": int(fp),
                    "fn": int(fn),
                    **rates(tp, fp, fn),
                    "seconds": time.perf_counter() - t0,
                }
                rows.append(row)
                print(json.dumps(row), flush=True)
            if on_row is not None:  # after every scenario: an interruption loses nothing
                on_row({"settings": settings, "association": "icnn", "rows": rows})
            if saved is not None:
                saved.unlink(missing_ok=True)
    return {"settings": settings, "association": "icnn", "rows": rows}


def table(results: dict) -> str:
    header = (
        "scenario | sensors | variant | events / mission | detections / mission | precision "
        "| recall | F1"
    )
    rows = (
        f"{r['scenario']} | {'realistic' if r['realistic'] else 'nominal'} | "
        f"{r['variant']} | {r['events_per_mission']:.2f} | {r['detections_per_mission']:.2f} | "
        f"{r['precision']:.3f} | {r['recall']:.3f} | {r['f1']:.3f}"
        for r in results["rows"]
    )
    settings = f"Settings: {results['settings']}; ICNN association, tentative landmarks (15 s)."
    return "\n".join([settings, "", *common.md_table(header, rows)])


def figure(results: dict, path: Path) -> None:
    plt = common.pyplot()
    sensors = [r for r in (False, True) if any(x["realistic"] == r for x in results["rows"])]
    fig, axes = plt.subplots(1, len(sensors), figsize=(6 * len(sensors), 4.5), sharey=True)
    axes = np.atleast_1d(axes)
    width = 0.16
    for ax, realistic in zip(axes, sensors, strict=True):
        rows = [r for r in results["rows"] if r["realistic"] == realistic]
        scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
        for i, v in enumerate(VARIANTS):
            f1 = [
                next(r["f1"] for r in rows if r["scenario"] == s and r["variant"] == v)
                for s in scenarios
            ]
            ax.bar(np.arange(len(scenarios)) + (i - 2) * width, f1, width, label=v)
        ax.set_xticks(np.arange(len(scenarios)), scenarios, rotation=20)
        ax.set_title(f"{'realistic' if realistic else 'nominal'} sensors")
        ax.grid(alpha=0.3, axis="y")
    axes[0].set_ylabel("event F1")
    axes[-1].legend(fontsize=8, loc="lower left")
    common.save_figure(fig, path, dpi=120)


def main(argv=None) -> None:
    ap = common.parser(__doc__)
    ap.add_argument("--missions", type=count(1), default=100, help="per scenario and sensor set")
    ap.add_argument("--chunk", type=count(1), default=20, help="missions filtered at a time")
    ap.add_argument("--n-max", type=count(1), default=None, help="default: per scenario")
    common.add_seed(ap)
    ap.add_argument("--scenarios", nargs="+", default=list(sim.SCENARIOS), choices=sim.SCENARIOS)
    ap.add_argument(
        "--sensors", nargs="+", default=["nominal", "realistic"], choices=["nominal", "realistic"]
    )
    ap.add_argument(
        "--merge",
        action="store_true",
        help="keep the rows of loops.json for other scenarios / sensors",
    )
    common.add_out(ap)
    args = ap.parse_args(argv)
    common.enable_x64()
    out = Path(args.out)
    path = common.prepare(out / "loops.json", "loops")  # before any work, or one line now
    kept = []
    if args.merge and path.is_file():
        mine = {(sc, se == "realistic") for sc in args.scenarios for se in args.sensors}
        kept = [
            r
            for r in json.loads(path.read_text())["rows"]
            if (r["scenario"], r["realistic"]) not in mine
        ]

    def save(partial):
        merged = {**partial, "rows": kept + partial["rows"]}
        common.write_json(path, merged, indent=2)

    results = run(
        args.missions,
        args.chunk,
        args.n_max,
        args.seed,
        args.scenarios,
        args.sensors,
        on_row=save,
        progress_dir=out,
    )
    results = {**results, "rows": kept + results["rows"]}
    figure(results, out / "loops.png")
    print(table(results))
    print(f"wrote {out / 'loops.json'}")


if __name__ == "__main__":
    main()
