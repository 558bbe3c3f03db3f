"""The filter over a leading mission axis (:func:`run_batch`) and over the time axis in
segments with progress between them (:func:`run_segments`); :func:`jaxslam.pipeline.run_logs`
uses both on mission logs."""

from __future__ import annotations

from functools import partial

import jax
import numpy as np

from jaxslam import batching
from jaxslam.ekf import FilterOptions, run_filter


@partial(jax.jit, static_argnames=("options", "mode"))
def run_batch(params, belief0, inputs, options: FilterOptions, mode: str):
    """``run_filter(params, belief, inputs, options)`` over a leading mission axis (``mode``:
    see :mod:`jaxslam.batching`)."""

    def one(belief, inp):
        return run_filter(params, belief, inp, options)

    return batching.over_missions(one, mode)(belief0, inputs)


# Steps per segment of the time axis: the filter runs segment by segment (one compiled
# function, the belief carried across) so that progress can be reported between segments.
# About SEGMENTS segments per run, at least MIN_SEGMENT steps each.
SEGMENTS = 100
MIN_SEGMENT = 64


def segment_length(steps: int) -> int:
    """Steps per segment of :func:`run_segments` (a progress report per segment)."""
    return max(MIN_SEGMENT, -(-steps // SEGMENTS))


def run_segments(params, belief0, inputs, options, mode, segment, progress=None):
    """:func:`run_batch` over the time axis (axis 1 of ``inputs``) in segments of ``segment``
    steps, the belief carried from one to the next; the outputs concatenated. The number of
    steps must be a multiple of ``segment`` (pad with no-op steps, :func:`grid.pad_inputs`).
    Equal to one :func:`run_batch` over the whole axis (padding steps leave the belief
    unchanged). ``progress``: a :class:`jaxslam.progress.Progress` (units: steps)."""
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
        belief, out = run_batch(params, belief, piece(k), options=options, mode=mode)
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
