"""Data association in clutter: nn, icnn and jcbb against the simulator's true identities.

    python experiments/association.py                 # 50 missions per setting
    python experiments/association.py --missions 8    # a quick look

Part 1, quality: for each clutter rate (returns per step) and method, a Monte-Carlo batch of
missions (jaxslam.montecarlo) gives association precision (fused pairings that hit the
landmark the return's true identity started), recall (of returns of landmarks already in the
map), wrong pairings, duplicates, map size and ATE. Two sonars: the paper's mechanically
scanning sonar (few returns a step) and a fast-scanning one with many returns a step, where
joint compatibility has something to work with. Tentative landmarks on and off.

Part 2, cost: the association of one step (gating, NN, ICNN, JCBB) timed alone at N = 16, 64,
256 active landmarks and m = 4 returns, per problem: 64 problems one after the other in one
jitted lax.map (what one mission or a CPU batch does; dispatch amortized) and vmapped (what a
GPU batch does: JCBB's while_loop runs until the slowest member is done and lax.cond runs both
branches), median of repeats. Two regimes: "typical" (landmark std ~0.5 m, one or two
candidates a return) and "ambiguous" (std ~2 m, many candidates a return).

Writes experiments/results/association.json, association.png and prints markdown tables.
"""

from __future__ import annotations

import json
import statistics
import time
from functools import partial
from pathlib import Path

import common
import jax
import jax.numpy as jnp
import numpy as np

from jaxslam import montecarlo, sim
from jaxslam.argtypes import count, finite_float
from jaxslam.association import JointModel, Returns, associate, gate
from jaxslam.ekf import FilterOptions, default_params

METHODS = ("nn", "icnn", "jcbb")
CLUTTER_PER_STEP = (0.0, 0.03, 0.1)
SONARS = {
    # the paper's MSIS: a beam sweeping +-60 deg at 60 deg/s, at most 4 returns a step
    "scanning": {},
    # a fast sector scan: the whole sector ten times a second, up to 8 returns a step
    "fast": {"sonar_scan_rate_deg": 1200.0, "m_max": 8, "clutter_slots": 4},
}
KEYS = (
    "assoc_precision",
    "assoc_recall",
    "pairings_wrong",
    "duplicates",
    "landmarks",
    "ate",
    "removed",
    "jcbb_nodes_max",
    "search_truncated",
)


def quality(
    missions: int,
    fast_missions: int,
    duration: float,
    n_max: int,
    seed: int,
    done: list[dict] | None = None,
    fast_clutter: tuple[float, ...] = CLUTTER_PER_STEP,
) -> list[dict]:
    """``done``: rows of an earlier (interrupted) run; settings found there are not re-run."""

    def key(r):
        return (r["sonar"], r["clutter_per_step"], r["tentative_window_s"], r["method"])

    previous = {key(r): r for r in done or []}
    rows = []
    for sonar, extra in SONARS.items():
        for clutter in CLUTTER_PER_STEP if sonar == "scanning" else fast_clutter:
            cfg = sim.SimConfig(max_duration=duration, **extra)
            cfg = cfg.replace(clutter_rate=clutter / cfg.dt)
            # tentative landmarks off and on for the paper's sonar; on for the fast one
            for window in (0.0, 15.0) if sonar == "scanning" else (15.0,):
                for method in METHODS:
                    n = missions if sonar == "scanning" else fast_missions
                    k = (sonar, clutter, window, method)
                    if k in previous and previous[k]["missions"] == n:
                        rows.append(previous[k])
                        continue
                    params = default_params()._replace(tentative_window=jnp.asarray(window))
                    t0 = time.perf_counter()
                    res = montecarlo.run_montecarlo(
                        params,
                        "one_loop",
                        n,
                        seed=seed,
                        sim_config=cfg,
                        n_max=n_max,
                        options=FilterOptions(association=method),
                    )
                    m = res.missions
                    row = {
                        "sonar": sonar,
                        "clutter_per_step": clutter,
                        "tentative_window_s": window,
                        "method": method,
                        "missions": n,
                        "seconds": time.perf_counter() - t0,
                        "fused_per_mission": float(np.mean(m["fused"])),
                    }
                    row.update({k: float(np.mean(m[k])) for k in KEYS})
                    row["jcbb_nodes_max"] = float(np.max(m["jcbb_nodes_max"]))
                    row["search_truncated"] = float(np.sum(m["search_truncated"]))
                    row["landmark_overflow"] = float(np.mean(m["landmark_overflow"]))
                    rows.append(row)
                    print(json.dumps(row), flush=True)
    return rows


def _problem(rng, n_active, n_max, m, dtype, scale=0.3):
    """A belief with ``n_active`` landmarks around the vehicle and ``m`` returns of them."""
    n = 5 + 2 * n_max
    lm = rng.uniform(-40, 40, (n_max, 2))
    mean = np.concatenate([[0.0, 0.0, 0.3, 1.0, 0.0], lm.reshape(-1)])
    a = rng.standard_normal((n, 6)) * scale
    cov = a @ a.T + np.diag(np.full(n, 2 * scale**2))
    active = np.arange(n_max) < n_active
    cov[:, 5:][:, ~np.repeat(active, 2)] = 0.0
    cov[5:, :][~np.repeat(active, 2), :] = 0.0
    pick = rng.choice(n_active, m, replace=False)
    d = lm[pick]
    z = np.stack([np.hypot(d[:, 0], d[:, 1]), np.arctan2(d[:, 1], d[:, 0]) - 0.3], 1)
    z += rng.standard_normal(z.shape) * [0.5, 0.02]
    return tuple(jnp.asarray(v, dtype) for v in (mean, cov)) + (
        jnp.asarray(active),
        jnp.asarray(z, dtype),
    )


def cost(repeats: int) -> list[dict]:
    params = default_params()._replace(tentative_window=jnp.asarray(0.0))  # as when measured
    noise = params.noise
    m, batch_size = 4, 64
    rows = []

    def one(method, mean, cov, active, z):
        g = gate(mean, cov, active, z, noise.r_range, noise.r_bearing)
        if method == "gate":
            return g.d2, jnp.zeros((), jnp.int32)
        a = associate(
            method,
            g,
            Returns(z, jnp.ones(m, bool), jnp.full(m, -1)),
            active,
            jnp.full(active.shape[0], -1),
            params.gate_prob,
            params.new_landmark_prob,
            joint=JointModel(cov, noise.r_range, noise.r_bearing),
        )
        return a.slot, a.nodes

    rng = np.random.default_rng(0)
    for regime, scale in (("typical", 0.05), ("ambiguous", 0.3)):
        for n_max in (16, 64, 256):
            probs = [_problem(rng, n_max, n_max, m, jnp.float64, scale) for _ in range(batch_size)]
            batch = jax.tree.map(lambda *xs: jnp.stack(xs), *probs)
            for method in ("gate", "nn", "icnn", "jcbb"):
                fn = partial(one, method)
                sequential = jax.jit(lambda b, fn=fn: jax.lax.map(lambda a: fn(*a), b))
                vectorized = jax.jit(jax.vmap(fn))
                row = {"regime": regime, "N": n_max, "method": method}
                for name, f in (("sequential", sequential), ("vmap", vectorized)):
                    _, nodes = jax.block_until_ready(
                        f(batch) if name == "sequential" else f(*batch)
                    )
                    times = []
                    for _ in range(repeats):
                        t0 = time.perf_counter()
                        jax.block_until_ready(f(batch) if name == "sequential" else f(*batch))
                        times.append(time.perf_counter() - t0)
                    row[f"{name}_us_per_problem"] = 1e6 * statistics.median(times) / batch_size
                row["nodes_mean"] = float(np.mean(nodes))
                row["nodes_max"] = int(np.max(nodes))
                rows.append(row)
                print(json.dumps(row), flush=True)
    return rows


def tables(results: dict) -> str:
    quality = (
        f"{r['sonar']} | {r['clutter_per_step']} | {r['tentative_window_s']:.0f} | "
        f"{r['method']} | {r['assoc_precision']:.4f} | {r['assoc_recall']:.4f} | "
        f"{r['pairings_wrong']:.1f} | {r['duplicates']:.1f} | {r['landmarks']:.1f} | "
        f"{r['ate']:.3f} | {r['jcbb_nodes_max']:.0f}"
        for r in results["quality"]
    )

    def cost(r: dict) -> str:
        nodes = f"{r['nodes_mean']:.1f} / {r['nodes_max']}" if r["method"] == "jcbb" else "-"
        return (
            f"{r['regime']} | {r['N']} | {r['method']} | {r['sequential_us_per_problem']:.1f} | "
            f"{r['vmap_us_per_problem']:.1f} | {nodes}"
        )

    quality_header = (
        "sonar | clutter / step | tentative [s] | method | precision | recall | wrong / mission "
        "| duplicates | landmarks | ATE [m] | JCBB nodes (max)"
    )
    cost_header = (
        "regime | N | step | sequential [us / problem] | vmap [us / problem] | "
        "JCBB nodes mean / max"
    )
    return "\n".join(
        [
            *common.md_table(quality_header, quality),
            "",
            *common.md_table(cost_header, map(cost, results["cost"])),
        ]
    )


def figure(results: dict, path: Path) -> None:
    plt = common.pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, sonar in zip(axes, SONARS, strict=True):
        for method, marker, color in zip(METHODS, "os^", ("C0", "C1", "C2"), strict=True):
            for window, style in ((0.0, "--"), (15.0, "-")):
                rows = [
                    r
                    for r in results["quality"]
                    if r["sonar"] == sonar
                    and r["method"] == method
                    and r["tentative_window_s"] == window
                ]
                if not rows:
                    continue
                ax.plot(
                    [r["clutter_per_step"] for r in rows],
                    [r["assoc_precision"] for r in rows],
                    style,
                    marker=marker,
                    color=color,
                    label=f"{method}, tentative {'on' if window else 'off'}",
                )
        ax.set_title(f"{sonar} sonar")
        ax.set_xlabel("clutter returns per step")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("association precision")
    axes[0].legend(fontsize=8)
    common.save_figure(fig, path, dpi=120)


def main(argv=None) -> None:
    ap = common.parser(__doc__)
    ap.add_argument("--missions", type=count(1), default=50, help="per setting, scanning sonar")
    ap.add_argument("--fast-missions", type=count(1), default=20, help="per setting, fast sonar")
    ap.add_argument(
        "--fast-clutter", default="0.0,0.03,0.1", help="clutter rates (per step), fast sonar"
    )
    ap.add_argument(
        "--resume", help="JSON list of rows of an interrupted run (its JSON lines): kept as is"
    )
    ap.add_argument(
        "--duration",
        type=finite_float(0, lo_open=True),
        default=300.0,
        help="seconds of each mission",
    )
    ap.add_argument("--n-max", type=count(1), default=96, help="landmark slots")
    ap.add_argument("--repeats", type=count(1), default=20, help="timed repeats (median)")
    common.add_seed(ap)
    ap.add_argument("--skip-quality", action="store_true", help="only part 2, the cost")
    common.add_out(ap)
    args = ap.parse_args(argv)
    common.enable_x64()
    results = {
        "scenario": "one_loop",
        "duration_s": args.duration,
        "n_max": args.n_max,
        "quality": []
        if args.skip_quality
        else quality(
            args.missions,
            args.fast_missions,
            args.duration,
            args.n_max,
            args.seed,
            json.loads(Path(args.resume).read_text()) if args.resume else None,
            tuple(float(c) for c in args.fast_clutter.split(",")),
        ),
        "cost": cost(args.repeats),
    }
    out = Path(args.out)
    path = common.write_json(out / "association.json", results, indent=2)
    if results["quality"]:
        figure(results, out / "association.png")
    print(tables(results))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
