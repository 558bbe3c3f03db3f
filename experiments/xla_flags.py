"""What jaxslam.xla_setup's XLA flags buy: the filter's compile and run times with XLA's
elemental CPU emitters (the setting of the jaxslam command, the experiments and the tests)
against XLA's default fusion emitters.

    python experiments/xla_flags.py            # about 3 minutes on 2 cores, nothing else running
    python experiments/xla_flags.py --repeats 3

Each setting runs in a process of its own (XLA reads its flags once, when its backend starts),
with XLA's default threads; the settings alternate ``--rounds`` times and the medians are
kept. Per process: the compile of ``run_filter`` (known association and JCBB) and of the
gradient of its log-likelihood (known association) on a 23-step mission of 10 slots, then the
time a step of a 3000-step mission with 24 slots (the tests' random mission generator, 20
landmarks), forward (known, JCBB) and the gradient of the log-likelihood (the pass fit-noise
repeats), medians of ``--repeats`` runs after a warm-up. Writes
experiments/results/xla_flags.json.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

import common

SCRIPT = "xla_flags"
STEPS = 3000  # of the mission the run times are measured on
SETTINGS = {"elemental emitters (jaxslam)": "on", "fusion emitters (XLA default)": "off"}


def worker(repeats: int) -> dict:
    """One process's measurements (its flags are set by the caller's environment)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxslam import ekf
    from jaxslam.contracts import FilterOptions
    from tests import missions

    jax.config.update("jax_enable_x64", True)
    params = ekf.default_params()._replace(tentative_window=jnp.asarray(0.0))

    def case(steps, slots, landmarks):
        ms = missions.random_mission(seed=2, steps=steps, n_landmarks=landmarks)
        b0 = ekf.init_belief(ms["x0"], np.sqrt(np.diag(ms["P0"])), slots)
        return b0, missions.to_inputs(ms)

    small = case(23, 10, 8)
    out = {"xla_flags": os.environ.get("XLA_FLAGS", "")}
    for name, assoc, grad in (
        ("compile_known_s", "known", False),
        ("compile_jcbb_s", "jcbb", False),
        ("compile_grad_known_s", "known", True),
    ):
        opt = FilterOptions(association=assoc)

        def fwd(p, b, i, opt=opt):
            return ekf.run_filter(p, b, i, opt)

        def loglik(p, b, i, opt=opt):
            return ekf.run_filter(p, b, i, opt)[1].loglik.sum()

        lowered = jax.jit(jax.grad(loglik) if grad else fwd).lower(params, *small)
        t0 = time.perf_counter()
        lowered.compile()
        out[name] = time.perf_counter() - t0
    b0, inputs = case(STEPS, 24, 20)
    known, jcbb = FilterOptions(association="known"), FilterOptions(association="jcbb")
    runs = {
        "run_known_us_per_step": lambda p, b, i: ekf.run_filter(p, b, i, known),
        "run_jcbb_us_per_step": lambda p, b, i: ekf.run_filter(p, b, i, jcbb),
        # the reverse-mode pass of fit-noise: the gradient of the log-likelihood
        "run_grad_known_us_per_step": jax.grad(
            lambda p, b, i: ekf.run_filter(p, b, i, known)[1].loglik.sum()
        ),
    }
    for name, fn in runs.items():
        run = jax.jit(fn)
        jax.block_until_ready(run(params, b0, inputs))  # the warm-up compiles
        median, _, _ = common.timed(
            lambda run=run: jax.block_until_ready(run(params, b0, inputs)), repeats
        )
        out[name] = 1e6 * median / STEPS
    return out


def main(argv=None) -> int:
    ap = common.parser(__doc__)
    ap.add_argument("--repeats", type=int, default=5, help="timed runs per process")
    ap.add_argument("--rounds", type=int, default=2, help="processes per setting")
    ap.add_argument("--worker", choices=["on", "off"], help=argparse.SUPPRESS)
    common.add_out(ap)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args.repeats)))
        return 0
    out = common.prepare(os.path.join(args.out, "xla_flags.json"), SCRIPT)
    rows, done_runs = {label: [] for label in SETTINGS}, 0
    with common.progress(SCRIPT, "processes", args.rounds * len(SETTINGS), "runs") as bar:
        for _ in range(args.rounds):
            for label, mode in SETTINGS.items():
                env = dict(os.environ)
                env.pop("XLA_FLAGS", None)
                if mode == "off":
                    env["JAXSLAM_XLA_FLAGS"] = "off"
                else:
                    env.pop("JAXSLAM_XLA_FLAGS", None)
                done = subprocess.run(
                    [sys.executable, __file__, "--worker", mode, "--repeats", str(args.repeats)],
                    env=env,
                    capture_output=True,
                    text=True,
                )
                if done.returncode:
                    sys.exit(f"{SCRIPT}: the {label} process failed: {done.stderr[-500:]}")
                rows[label].append(json.loads(done.stdout.strip().splitlines()[-1]))
                done_runs += 1
                bar.update(done_runs)
    result = {"repeats": args.repeats, "rounds": args.rounds, "settings": {}}
    for label, runs in rows.items():
        keys = [k for k in runs[0] if k != "xla_flags"]
        result["settings"][label] = {
            "xla_flags": runs[0]["xla_flags"],
            **{k: statistics.median(r[k] for r in runs) for k in keys},
        }
    common.write_json(out, result, indent=1)
    for label, r in result["settings"].items():
        print(
            f"{label:32s} compile known {r['compile_known_s']:.2f} s, jcbb "
            f"{r['compile_jcbb_s']:.2f} s, grad {r['compile_grad_known_s']:.2f} s; run known "
            f"{r['run_known_us_per_step']:.1f} us/step, jcbb {r['run_jcbb_us_per_step']:.1f}, "
            f"gradient (known) {r['run_grad_known_us_per_step']:.1f}"
        )
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
