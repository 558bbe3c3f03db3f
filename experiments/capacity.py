"""Does the filter's cost follow the map or the capacity? (issue 21)

    python experiments/capacity.py            # measure (about 10 minutes on 2 cores), write
    python experiments/capacity.py --quick    # smaller: no n_max = 1024 without growth
    python experiments/capacity.py --only montecarlo   # one workload again, the rest kept

Three workloads, each timed after its compile (the first call of every capacity rung is a
warm-up, not timed), medians of ``--repeats`` repeats, nothing else running:

1. one simulated ~11-minute log (no_loop, about 50 landmarks) filtered by
   :func:`jaxslam.runner.run_segments` at ``n_max`` 64, 256 and 1024, with the capacity
   ladder (``grow``, the default) and without it: the cost of the capacity itself;
2. ``jaxslam run``'s pipeline (:func:`jaxslam.pipeline.run_logs`: filter and dead-reckoning
   twin) on a simulated lawnmower log (about 100 landmarks, ``n_max`` 256): the filtering time
   a user waits for after the compile;
3. Monte-Carlo, 8 one_loop missions at the default ``n_max`` (128), with and without growth.

Writes experiments/results/capacity.json and capacity.md (the table of docs/speed.md).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import common

SCRIPT = "capacity"


def log_inputs(scenario: str, seed: int, cfg):
    """A simulated log of ``scenario``, gridded as ``jaxslam run`` grids it, batched (1)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxslam import grid, pipeline, sim

    key = pipeline.mission_keys(seed, [0])[0]
    mission = sim.simulate_jit(key, scenario, cfg.sim)
    log = pipeline.mission_to_log(mission, scenario, seed, cfg.sim)
    inp, _ = grid.grid_log(log, dt=cfg.filter.dt, m_max=cfg.filter.m_max)
    inputs = jax.tree.map(lambda a: jnp.asarray(np.asarray(a)[None]), inp)
    return log, inputs, pipeline.initial_state(log, cfg)


def capacity_runs(cfg, repeats: int, quick: bool, report) -> list[dict]:
    """Workload 1: one log, n_max 64 / 256 / 1024, with and without the ladder."""
    import jax
    import jax.numpy as jnp

    from jaxslam import capacity, runner
    from jaxslam.ekf import init_belief

    log, inputs, state = log_inputs("no_loop", 0, cfg)
    steps = int(inputs.dt.shape[1])
    duration = float(log.imu["t"][-1] - log.imu["t"][0]) / 60
    params, options = cfg.filter_params(jnp.float64), cfg.options()
    segment = runner.segment_length(steps)
    rows = []
    for grow in (True, False):
        for n_max in (64, 256, 1024):
            if not grow and n_max == 1024 and quick:
                continue
            b0 = jax.tree.map(
                lambda a: a[None],
                init_belief(*state, n_max=n_max, model=options.model, noise=params.noise),
            )

            def run(inputs=inputs, b0=b0, grow=grow):
                final, _ = runner.run_segments(
                    params, b0, inputs, options, "auto", segment, grow=grow
                )
                jax.block_until_ready(final)
                return final

            report(f"n_max {n_max}, grow {grow}: warm-up (compiles every rung)")
            # the warm-up compiles every rung it visits; at the full 1024 slots without
            # growth one segment is enough to compile (the whole run takes a minute)
            full = grow or n_max < 1024
            run() if full else run(jax.tree.map(lambda a: a[:, :segment], inputs))
            med, times, final = common.timed(run, repeats if full else 1)
            landmarks = int(final.active.sum())
            rungs = [r for r in capacity.ladder(n_max) if r < capacity.slots_in_use(final)]
            rows.append(
                dict(
                    n_max=n_max,
                    grow=grow,
                    steps=steps,
                    landmarks=landmarks,
                    slots_used=capacity.slots_in_use(final),
                    rungs_below=rungs,
                    seconds=med,
                    times=times,
                    steps_per_s=steps / med,
                )
            )
            report(f"n_max {n_max}, grow {grow}: {med:.2f} s ({steps / med:.0f} steps/s)")
    return rows, duration


def run_logs_workload(cfg, repeats: int, report) -> dict:
    """Workload 2: the pipeline of ``jaxslam run`` on one lawnmower log."""
    from jaxslam import pipeline, sim

    key = pipeline.mission_keys(0, [0])[0]
    mission = sim.simulate_jit(key, "lawnmower", cfg.sim)
    log = pipeline.mission_to_log(mission, "lawnmower", 0, cfg.sim)
    report("lawnmower run_logs: warm-up (compiles)")
    t0 = time.perf_counter()
    first = pipeline.run_logs([log], cfg)[0]
    cold = time.perf_counter() - t0
    med, times, _ = common.timed(lambda: pipeline.run_logs([log], cfg), repeats)
    report(f"lawnmower run_logs: {med:.2f} s after compile")
    duration = float(log.imu["t"][-1] - log.imu["t"][0])
    return dict(
        steps=first.steps,
        duration_min=duration / 60,
        landmarks=int(first.final.active.sum()),
        n_max=cfg.filter.n_max,
        first_call_s=cold,
        seconds=med,
        times=times,
    )


def montecarlo_workload(repeats: int, report) -> list[dict]:
    """Workload 3: 8 one_loop missions, n_max 128, with and without growth."""
    from jaxslam import montecarlo
    from jaxslam.ekf import default_params

    rows = []
    for grow in (True, False):

        def run(grow=grow):
            return montecarlo.run_montecarlo(
                default_params(), "one_loop", 8, n_max=128, devices=1, grow=grow
            )

        report(f"montecarlo grow {grow}: warm-up (compiles)")
        first = run()
        med, times, _ = common.timed(run, repeats)
        rows.append(
            dict(
                grow=grow,
                missions=8,
                n_max=128,
                landmarks_max=int(first.missions["landmarks"].max()),
                overflow=int(first.missions["landmark_overflow"].sum()),
                ate_mean=float(first.missions["ate"].mean()),
                seconds=med,
                times=times,
            )
        )
        report(f"montecarlo grow {grow}: {med:.2f} s")
    return rows


def table(result: dict) -> str:
    """The markdown of docs/speed.md's capacity section."""
    rows = result["capacity"]
    base = {r["grow"]: r for r in rows if r["n_max"] == 64}
    lines = [
        f"One {result['duration_min']:.0f}-minute no_loop log, "
        f"{rows[0]['steps']} steps, {rows[0]['landmarks']} landmarks mapped, "
        "`runner.run_segments` (the filter of `jaxslam run`), seconds after compile, median of "
        f"{result['repeats']}:",
        "",
        *common.md_table(
            "n_max | capacity ladder | seconds | steps/s | against n_max 64",
            [
                (
                    r["n_max"],
                    "on" if r["grow"] else "off",
                    f"{r['seconds']:.2f}",
                    f"{r['steps_per_s']:.0f}",
                    f"{r['seconds'] / base[r['grow']]['seconds']:.2f}x",
                )
                for r in rows
            ],
        ),
        "",
    ]
    lw = result["run_logs"]
    lines += [
        f"`jaxslam run`'s pipeline (filter and dead-reckoning twin) on a {lw['duration_min']:.0f}-"
        f"minute lawnmower log ({lw['steps']} steps, {lw['landmarks']} landmarks, n_max "
        f"{lw['n_max']}): {lw['seconds']:.1f} s after compile (first call, compiles included: "
        f"{lw['first_call_s']:.1f} s).",
        "",
    ]
    mc = {r["grow"]: r for r in result["montecarlo"]}
    lines += [
        f"Monte-Carlo, 8 one_loop missions, n_max 128 (maps up to {mc[True]['landmarks_max']} "
        f"landmarks): {mc[True]['seconds']:.1f} s with the ladder, {mc[False]['seconds']:.1f} s "
        "without (after compile).",
    ]
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    ap = common.parser(__doc__)
    ap.add_argument("--repeats", type=int, default=5, help="timed repeats of each workload")
    ap.add_argument("--quick", action="store_true", help="skip n_max 1024 without growth")
    ap.add_argument(
        "--only",
        nargs="+",
        choices=("capacity", "run_logs", "montecarlo"),
        help="run these workloads only (the others' results are kept from the last run)",
    )
    common.add_out(ap)
    args = ap.parse_args(argv)
    out = common.prepare(Path(args.out) / "capacity.json", SCRIPT)
    common.enable_x64()
    from jaxslam import config, provenance

    cfg = config.merge({})

    def report(line: str) -> None:
        print(f"[{SCRIPT}] {line}", flush=True)

    result = {}
    if args.only and out.exists():  # the other workloads' results are kept
        result = json.loads(out.read_text())
    result.update(provenance=provenance.provenance(), repeats=args.repeats)
    workloads = {
        "capacity": lambda: capacity_runs(cfg, args.repeats, args.quick, report),
        "run_logs": lambda: run_logs_workload(cfg, args.repeats, report),
        "montecarlo": lambda: montecarlo_workload(args.repeats, report),
    }
    for name, work in workloads.items():
        if args.only and name not in args.only:
            continue
        value = work()
        if name == "capacity":
            value, result["duration_min"] = value
        result[name] = value
        common.write_json(out, result, indent=1)  # progress kept: each workload as it ends
    md = table(result)
    common.write_text(out.with_suffix(".md"), md)
    print(md)


if __name__ == "__main__":
    main()
