"""Run the filter on mission logs: grid, pad to a common shape, one vmapped call for all logs
(and their dead-reckoning baselines), then split the results per log."""

from __future__ import annotations

import time
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam import batching, grid
from jaxslam import config as config_mod
from jaxslam.filter import Belief, StepOutputs, init_belief, no_sonar, run_filter
from jaxslam.io import MissionLog


class LogResult(NamedTuple):
    log: MissionLog
    info: grid.GridInfo
    steps: int  # grid steps of this log (before padding)
    outputs: StepOutputs  # numpy, (steps, ...)
    final: Belief  # numpy, unbatched
    dead_reckoning: StepOutputs  # the same filter without sonar
    run_time: float  # seconds for the whole batch (shared)


def initial_state(log: MissionLog, cfg: dict) -> tuple[np.ndarray, np.ndarray]:
    pose = np.zeros(5)
    pose[:3] = log.initial_pose
    velocity = log.meta.get("initial_velocity")
    if velocity is not None:
        pose[3:5] = velocity
    std = np.asarray(cfg["filter"]["initial_std"], float)
    if "initial_pose_std" in log.meta:
        std[:3] = log.meta["initial_pose_std"]
    return pose, std


@partial(jax.jit, static_argnames=("association", "mode", "jacobians"))
def run_batch(params, belief0, inputs, association, mode, jacobians="standard"):
    """``run_filter`` over a leading mission axis (``mode``: see :mod:`jaxslam.batching`)."""

    def one(belief, inp):
        return run_filter(params, belief, inp, association=association, jacobians=jacobians)

    return batching.over_missions(one, mode)(belief0, inputs)


def run_logs(logs: list[MissionLog], cfg: dict, batch: str = "auto") -> list[LogResult]:
    """Filter every log in one batched, compiled call (``batch``: see :mod:`jaxslam.batching`),
    then its dead-reckoning twin (the same filter without sonar) in another."""
    f = cfg["filter"]
    dtype = jnp.float64 if f["dtype"] == "float64" else jnp.float32
    if dtype == jnp.float64 and not jax.config.read("jax_enable_x64"):
        raise RuntimeError(
            "float64 requested but JAX x64 is off: call jax.config.update('jax_enable_x64', True)"
        )
    gridded = [grid.grid_log(log, dt=f["dt"], m_max=f["m_max"]) for log in logs]
    steps = max(inp.dt.shape[0] for inp, _ in gridded)
    m = max(inp.sonar_valid.shape[1] for inp, _ in gridded)
    padded = [grid.pad_inputs(inp, steps, m) for inp, _ in gridded]
    inputs = jax.tree.map(lambda *a: jnp.asarray(np.stack(a)), *padded)
    inputs = jax.tree.map(
        lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, inputs
    )
    states = [initial_state(log, cfg) for log in logs]

    def beliefs(n_max):
        b = [init_belief(*s, n_max=n_max, dtype=dtype) for s in states]
        return jax.tree.map(lambda *a: jnp.stack(a), *b)

    params = config_mod.filter_params(cfg, dtype)
    start = time.perf_counter()
    mode = batching.resolve(batch, f["n_max"])
    method = cfg["association"]["method"]
    final, out = run_batch(params, beliefs(f["n_max"]), inputs, method, mode, f["jacobians"])
    jax.block_until_ready(out)
    elapsed = time.perf_counter() - start
    # Dead reckoning: the same filter without sonar. Landmark slots never open then, so one
    # slot gives exactly the same pose track at a fraction of the cost.
    _, dr = run_batch(
        params, beliefs(1), no_sonar(inputs), "nn", batching.resolve(batch, 1), f["jacobians"]
    )
    final = jax.tree.map(np.asarray, final)
    out = jax.tree.map(np.asarray, out)
    dr = jax.tree.map(np.asarray, dr)
    results = []
    for i, (log, (inp, info)) in enumerate(zip(logs, gridded, strict=True)):
        n = inp.dt.shape[0]
        results.append(
            LogResult(
                log=log,
                info=info,
                steps=n,
                outputs=jax.tree.map(lambda a, i=i, n=n: a[i, :n], out),
                final=jax.tree.map(lambda a, i=i: a[i], final),
                dead_reckoning=jax.tree.map(lambda a, i=i, n=n: a[i, :n], dr),
                run_time=elapsed,
            )
        )
    return results
