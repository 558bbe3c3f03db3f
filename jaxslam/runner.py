"""The filter over a leading mission axis (:func:`run_batch`) and over the time axis in
segments with progress between them (:func:`run_segments`); :func:`jaxslam.pipeline.run_logs`
uses both on mission logs."""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam import batching, capacity, grid
from jaxslam.ekf import FilterOptions, run_filter


@partial(jax.jit, static_argnames=("options", "mode", "per_mission_params"))
def run_batch(
    params, belief0, inputs, options: FilterOptions, mode: str, per_mission_params: bool = False
):
    """``run_filter(params, belief, inputs, options)`` over a leading mission axis (``mode``:
    see :mod:`jaxslam.batching`). With ``per_mission_params`` every leaf of ``params`` has the
    leading mission axis too: mission ``i`` runs with ``params[i]`` (K settings x B missions
    in one call, the tuner's joint search)."""
    if per_mission_params:
        return batching.over_missions(lambda p, b, i: run_filter(p, b, i, options), mode)(
            params, belief0, inputs
        )

    def one(belief, inp):
        return run_filter(params, belief, inp, options)

    return batching.over_missions(one, mode)(belief0, inputs)


# Steps per segment of the time axis: the filter runs segment by segment (one compiled
# function, the belief carried across) so that progress can be reported between segments.
# One length for every log of up to SEGMENT * MAX_SEGMENTS steps (a 109-minute log at the
# default 0.1 s), so that logs of different lengths share one compiled segment (and the
# programs in JAX's persistent cache: a second log, or the next command, compiles nothing);
# a longer log takes the smallest power of two that cuts it into at most MAX_SEGMENTS.
SEGMENT = 256
MAX_SEGMENTS = 256


def segment_length(steps: int) -> int:
    """Steps per segment of :func:`run_segments` (a progress report per segment):
    :data:`SEGMENT`, or for a log of more than ``SEGMENT * MAX_SEGMENTS`` steps the smallest
    power of two that cuts it into at most :data:`MAX_SEGMENTS` segments."""
    need = max(SEGMENT, -(-steps // MAX_SEGMENTS))
    return 1 << (need - 1).bit_length()


def run_segments(
    params,
    belief0,
    inputs,
    options,
    mode,
    segment,
    progress=None,
    grow: bool = True,
    first_rung: int | None = None,
    per_mission_params: bool = False,
):
    """:func:`run_batch` over the time axis (axis 1 of ``inputs``) in segments of ``segment``
    steps, the belief carried from one to the next; the outputs concatenated (a last, partial
    segment is padded with no-op steps, :func:`pad_steps`, and cut off). Equal to one
    :func:`run_batch` over the whole axis (padding steps leave the belief unchanged).
    ``progress``: a :class:`jaxslam.progress.Progress` (units: steps).

    With ``grow`` (the default) the landmark capacity follows the map: the batch runs at the
    smallest rung of :func:`jaxslam.capacity.ladder` (up to ``belief0.n_max``, the ceiling)
    that holds it; a segment in which a map filled its rung is run again from its start at
    the next rung (a segment is a small part of a run, so a rerun costs less than
    growing early would). The result equals the run at full capacity (a padded belief filters
    exactly as the smaller one), the final belief is returned at ``belief0.n_max`` slots, and
    each rung compiles once.
    ``mode`` (``"auto"``, ``"vmap"`` or ``"map"``, see :mod:`jaxslam.batching`) is resolved
    per rung; ``first_rung`` is the ladder's smallest capacity (default
    :data:`jaxslam.capacity.FIRST_RUNG`); ``per_mission_params``: see :func:`run_batch`."""
    steps = inputs.dt.shape[1]
    if segment < 1:
        raise ValueError(f"segment must be at least 1 step, got {segment}")
    if steps % segment:  # no-op steps up to whole segments, cut off the outputs at the end
        inputs = pad_steps(inputs, segment * -(-steps // segment))
    ceiling = belief0.n_max

    def piece(k):
        return jax.tree.map(lambda a: a[:, k * segment : (k + 1) * segment], inputs)

    def run(belief, k):
        batch_mode = batching.resolve(mode, belief.n_max)
        if per_mission_params:
            return run_batch(params, belief, piece(k), options, batch_mode, True)
        return run_batch(params, belief, piece(k), options=options, mode=batch_mode)

    if progress is not None:
        progress.open()
        progress.phase("compiling")
    cap = (
        capacity.rung_for(capacity.slots_in_use(belief0), ceiling, first_rung) if grow else ceiling
    )
    belief, outs = capacity.resize(belief0, cap), []
    for k in range(-(-steps // segment)):
        # the first call at a rung compiles (or finds the compiled function in JAX's cache)
        start = belief
        belief, out = run(start, k)
        while cap < ceiling and _overflowed(start, belief):  # the rung filled: a bigger one
            cap = capacity.next_rung(cap, ceiling, first_rung)
            start = capacity.resize(start, cap)
            belief, out = run(start, k)
        outs.append(_on_host(out))  # waits for the segment
        if progress is not None:
            if k == 0:  # the time left from the segments after the compile
                progress.phase("filtering")
                progress.update(segment)
                progress.start()
            else:
                progress.update((k + 1) * segment)
    out = jax.tree.map(lambda a: a[:, :steps], _concatenate(outs))
    return capacity.resize(belief, ceiling), out


def pad_steps(inputs, steps: int):
    """Batched ``inputs`` (a leading mission axis, then time) padded with no-op steps to
    ``steps`` (:func:`jaxslam.grid.pad_inputs` for each mission)."""
    one = [
        grid.pad_inputs(jax.tree.map(lambda a, i=i: np.asarray(a[i]), inputs), steps)
        for i in range(inputs.dt.shape[0])
    ]
    return jax.tree.map(lambda *a: jnp.asarray(np.stack(a)), *one)


def _traced(tree) -> bool:
    return any(isinstance(a, jax.core.Tracer) for a in jax.tree.leaves(tree))


def _overflowed(before, after) -> bool:
    """Whether any mission lost a return to a full map between two beliefs."""
    lost = after.counts.landmark_overflow > before.counts.landmark_overflow
    return bool(jnp.any(lost))


def _on_host(tree):
    """``tree`` as numpy arrays (which waits for them), or as it is while it is being
    differentiated (``jax.grad`` through the run)."""
    if _traced(tree):
        return tree
    return jax.tree.map(np.asarray, tree)


def _concatenate(outs):
    """The segments' outputs joined along the time axis."""
    xp = jnp if _traced(outs) else np
    return jax.tree.map(lambda *a: xp.concatenate(a, axis=1), *outs)
