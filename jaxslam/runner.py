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
from jaxslam.ekf import (
    MAX_NODES,
    NAV_GATE_STREAK,
    Belief,
    StepOutputs,
    init_belief,
    no_sonar,
    run_filter,
)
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


@partial(
    jax.jit, static_argnames=("association", "mode", "jacobians", "max_nodes", "nav_gate_streak")
)
def run_batch(
    params,
    belief0,
    inputs,
    association,
    mode,
    jacobians="standard",
    max_nodes=MAX_NODES,
    nav_gate_streak=NAV_GATE_STREAK,
):
    """``run_filter`` over a leading mission axis (``mode``: see :mod:`jaxslam.batching`);
    ``max_nodes`` and ``nav_gate_streak``: the static settings of ``run_filter``."""
    static = dict(jacobians=jacobians, max_nodes=max_nodes, nav_gate_streak=nav_gate_streak)

    def one(belief, inp):
        return run_filter(params, belief, inp, association=association, **static)

    return batching.over_missions(one, mode)(belief0, inputs)


# Steps per segment of the time axis: the filter runs segment by segment (one compiled
# function, the belief carried across) so that progress can be reported between segments.
# About SEGMENTS segments per run, at least MIN_SEGMENT steps each.
SEGMENTS = 100
MIN_SEGMENT = 64


def segment_length(steps: int) -> int:
    return max(MIN_SEGMENT, -(-steps // SEGMENTS))


def run_segments(
    params, belief0, inputs, association, mode, jacobians, segment, progress=None, **static
):
    """:func:`run_batch` over the time axis (axis 1 of ``inputs``) in segments of ``segment``
    steps, the belief carried from one to the next; the outputs concatenated. The number of
    steps must be a multiple of ``segment`` (pad with no-op steps, :func:`grid.pad_inputs`).
    Equal to one :func:`run_batch` over the whole axis (padding steps leave the belief
    unchanged). ``progress``: a :class:`jaxslam.progress.Progress` (units: steps);
    ``static``: ``max_nodes`` and ``nav_gate_streak`` of :func:`run_batch`."""
    steps = inputs.dt.shape[1]
    if steps % segment:
        raise ValueError(f"{steps} steps are not a multiple of the segment length {segment}")

    def piece(k):
        return jax.tree.map(lambda a: a[:, k * segment : (k + 1) * segment], inputs)

    if progress is not None:
        progress.open()
        progress.phase("compiling")
    belief, outs = belief0, []
    for k in range(steps // segment):
        # the first call compiles (or finds the compiled function in JAX's cache)
        belief, out = run_batch(params, belief, piece(k), association, mode, jacobians, **static)
        outs.append(jax.tree.map(np.asarray, out))  # waits for the segment
        if progress is not None:
            if k == 0:  # the time left from the segments after the compile
                progress.phase("filtering")
                progress.update(segment)
                progress.start()
            else:
                progress.update((k + 1) * segment)
    out = jax.tree.map(lambda *a: np.concatenate(a, axis=1), *outs)
    return belief, out


def run_logs(
    logs: list[MissionLog],
    cfg: dict,
    batch: str = "auto",
    progress=None,
    segment: int | None = None,
) -> list[LogResult]:
    """Filter every log in one batched, compiled call (``batch``: see :mod:`jaxslam.batching`),
    then its dead-reckoning twin (the same filter without sonar) in another.

    The time axis runs in segments of ``segment`` steps (default :func:`segment_length`; the
    results are the same for any length); ``progress`` (a
    :class:`jaxslam.progress.Progress`, or None) is told the steps done after each."""
    f = cfg["filter"]
    dtype = jnp.float64 if f["dtype"] == "float64" else jnp.float32
    if dtype == jnp.float64 and not jax.config.read("jax_enable_x64"):
        raise RuntimeError(
            "float64 requested but JAX x64 is off: call jax.config.update('jax_enable_x64', True)"
        )
    gridded = [grid.grid_log(log, dt=f["dt"], m_max=f["m_max"]) for log in logs]
    steps = max(inp.dt.shape[0] for inp, _ in gridded)
    segment = segment_length(steps) if segment is None else int(segment)
    if segment < 1:
        raise ValueError(f"segment must be at least 1 step, got {segment}")
    steps = segment * -(-steps // segment)  # no-op padding steps up to whole segments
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
    if progress is not None:
        progress.total = float(steps)
    start = time.perf_counter()
    mode = batching.resolve(batch, f["n_max"])
    method = cfg["association"]["method"]
    static = config_mod.static_settings(cfg)
    final, out = run_segments(
        params,
        beliefs(f["n_max"]),
        inputs,
        method,
        mode,
        f["jacobians"],
        segment,
        progress,
        **static,
    )
    jax.block_until_ready(final)
    elapsed = time.perf_counter() - start
    if progress is not None:
        progress.phase("dead reckoning")
    # Dead reckoning: the same filter without sonar. Landmark slots never open then, so one
    # slot gives exactly the same pose track at a fraction of the cost.
    _, dr = run_batch(
        params,
        beliefs(1),
        no_sonar(inputs),
        "nn",
        batching.resolve(batch, 1),
        f["jacobians"],
        **static,
    )
    final = jax.tree.map(np.asarray, final)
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
