"""Precision-recall of the five-rule detector over a threshold sweep, from one filter run per
mission: every setting is scored on the same per-step filter outputs, all settings of a
mission in one vmapped, jitted call (thresholds are traced, so it compiles once).

    python experiments/loop_sweep.py                # 20 missions per looping scenario
    python experiments/loop_sweep.py --missions 4

Sweeps the deviation threshold (dist_fraction, and absolute dist for comparison) for both
anchors at the default time limits; writes experiments/results/loop_sweep.json and
loop_sweep.png (precision against recall, one curve per anchor and threshold kind).
"""

from __future__ import annotations

import time
from functools import partial
from pathlib import Path

import common
import jax
import jax.numpy as jnp
import numpy as np

from jaxslam import batching, sim
from jaxslam import loop_closure as lc
from jaxslam.argtypes import count
from jaxslam.ekf import default_params, init_belief, run_filter

SCENARIOS = ("one_loop", "three_loops", "lawnmower", "figure_eight")
FRACTIONS = np.array([0.0005, 0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.03, 0.05])
DISTS = np.array([1.0, 2.0, 3.0, 5.0, 7.5, 10.0, 15.0, 20.0, 30.0, 40.0])
LABELS = {"fraction": "Dist = f * travelled", "absolute": "Dist [m]"}
INITIAL_STD = (0.1, 0.1, np.deg2rad(1.0), 0.05, 0.05)


def sweep_settings() -> dict[str, lc.DetectorParams]:
    base = lc.default_detector(jnp.float64)

    def batch(dist, frac):
        k = len(dist)
        return base._replace(
            dt1=jnp.full(k, base.dt1),
            dt2=jnp.full(k, base.dt2),
            dt3=jnp.full(k, base.dt3),
            dist=jnp.asarray(dist),
            dist_fraction=jnp.asarray(frac),
            anchor_spacing=jnp.full(k, base.anchor_spacing),
            rules=jnp.ones((k, 5), bool),
        )

    return {
        "fraction": batch(np.zeros_like(FRACTIONS), FRACTIONS),
        "absolute": batch(DISTS, np.zeros_like(DISTS)),
    }


@partial(jax.jit, static_argnames=("n_max", "anchor"))
def score_settings(settings, inputs, t, events, valid, n_max, anchor):
    """(K,) settings x one mission: tp, fp, fn per setting."""

    def one(p):
        det = lc.detect(p, inputs, n_max=n_max, anchor=anchor)
        s = lc.score_events(det.detected, t, events, valid)
        return jnp.stack([s.tp, s.fp, s.fn])

    return jax.vmap(one)(settings)


def run(missions: int, n_max: int, seed: int) -> dict:
    params = default_params(jnp.float64)._replace(tentative_window=jnp.asarray(15.0))
    cfg = sim.SimConfig()
    settings = sweep_settings()
    totals = {
        (a, k): np.zeros((len(v.dist), 3), int) for a in lc.ANCHORS for k, v in settings.items()
    }
    run_batch = jax.jit(
        lambda b0, inp: batching.over_missions(
            partial(run_filter, params, association="icnn"), batching.resolve("auto", n_max)
        )(b0, inp)[1]
    )
    t0 = time.perf_counter()
    for scenario in SCENARIOS:
        keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(seed), i))(jnp.arange(missions))
        batch = sim.simulate_batch(keys, scenario, cfg)
        b0 = jax.vmap(lambda p: init_belief(p, jnp.asarray(INITIAL_STD), n_max))(batch.initial_pose)
        out = run_batch(b0, batch.inputs)
        for b in range(missions):
            mission = jax.tree.map(lambda a, b=b: a[b], batch)
            truth = sim.mission_loop_truth(mission, cfg)
            events = np.zeros((8, 2))
            valid = np.zeros(8, bool)
            events[: len(truth.events)] = truth.events[:8]
            valid[: len(truth.events)] = True
            inputs = jax.tree.map(lambda a, b=b: a[b], lc.inputs_from_outputs(out))
            for anchor in lc.ANCHORS:
                for kind, s in settings.items():
                    counts = score_settings(
                        s, inputs, out.t[b], jnp.asarray(events), jnp.asarray(valid), n_max, anchor
                    )
                    totals[anchor, kind] += np.asarray(counts)
        print(f"{scenario}: {time.perf_counter() - t0:.0f} s", flush=True)
    curves = []
    for (anchor, kind), c in totals.items():
        tp, fp, fn = c.T
        values = FRACTIONS if kind == "fraction" else DISTS
        for v, a, b, d in zip(values, tp, fp, fn, strict=True):
            curves.append(
                {
                    "anchor": anchor,
                    "threshold": kind,
                    "value": float(v),
                    "tp": int(a),
                    "fp": int(b),
                    "fn": int(d),
                    "precision": float(a / max(a + b, 1)),
                    "recall": float(a / max(a + d, 1)),
                    "f1": float(2 * a / max(2 * a + b + d, 1)),
                }
            )
    return {"missions_per_scenario": missions, "scenarios": SCENARIOS, "curves": curves}


def figure(results: dict, path: Path) -> None:
    plt = common.pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 5))
    for anchor, color in zip(lc.ANCHORS, ("tab:blue", "tab:red"), strict=True):
        for kind, style in (("fraction", "-o"), ("absolute", "--s")):
            rows = [
                r for r in results["curves"] if r["anchor"] == anchor and r["threshold"] == kind
            ]
            ax.plot(
                [r["recall"] for r in rows],
                [r["precision"] for r in rows],
                style,
                color=color,
                ms=4,
                label=f"anchor {anchor}, {LABELS[kind]}",
            )
    ax.set_xlabel("recall (true loop events)")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("five-rule detector, threshold sweep")
    common.save_figure(fig, path, dpi=120)


def main(argv=None) -> None:
    ap = common.parser(__doc__)
    ap.add_argument("--missions", type=count(1), default=20, help="per looping scenario")
    ap.add_argument("--n-max", type=count(1), default=128, help="landmark slots")
    common.add_seed(ap, 1000)
    common.add_out(ap)
    args = ap.parse_args(argv)
    common.enable_x64()
    results = run(args.missions, args.n_max, args.seed)
    out = Path(args.out)
    path = common.write_json(out / "loop_sweep.json", results, indent=2)
    figure(results, out / "loop_sweep.png")
    best = max(results["curves"], key=lambda r: r["f1"])
    print(f"best F1 {best['f1']:.3f}: {best}")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
