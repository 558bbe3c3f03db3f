"""The filter over a leading mission axis (:func:`run_batch`) and over the time axis in
segments with progress between them (:func:`run_segments`); :func:`jaxslam.pipeline.run_logs`
uses both on mission logs."""

from __future__ import annotations

from functools import partial

import jax
import numpy as np

from jaxslam import batching
from jaxslam.ekf import MAX_NODES, NAV_GATE_STREAK, run_filter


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
