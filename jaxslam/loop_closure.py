"""The five-rule loop-closure detector of the paper (section III), hard and smooth.

A loop is detected at time t when a sonar return of this step was fused with a landmark (rule
3: it associates with an existing map landmark) whose anchor ``(T_i, [x_i, y_i])`` satisfies

1. ``t - T0 >= dt1``: no loop within ``dt1`` of the start of the run (T0 = 0);
2. ``t - T_i >= dt2``: the landmark's anchor is at least ``dt2`` old;
4. ``|[x_t, y_t] - [x_i, y_i]| <= dist + dist_fraction * travelled`` (eq. 6), with
   ``travelled`` the estimated path length so far (the paper suggests 0.5 %);
5. ``t - t_last >= dt3``: no loop within ``dt3`` of the last detected one.

When several returns qualify, the one with the smallest deviation defines the loop. The anchor
is ``first`` (the paper: the time and estimated vehicle position when the landmark was first
observed) or ``nearest`` (the closest of the estimated positions from which the landmark was
observed at least ``dt2`` earlier, kept in a fixed-size per-landmark ring buffer, one entry per
``anchor_spacing`` seconds at most).

The detector is a pure kernel over the filter's per-step outputs (:class:`StepOutputs`), so
re-scoring many threshold settings never re-runs the filter: ``detect(params, outputs)`` is one
``lax.scan``; every threshold is a traced array (vmap over settings compiles once). Rules can be
switched off one by one (``rules`` mask) to build the baselines.

:func:`detect_smooth` replaces each rule's indicator by a sigmoid of its margin at a
temperature and the "any return" by a soft OR, giving a differentiable detection intensity per
step; rule 5 uses the soft time since the last detection. As the temperature goes to zero it
converges to :func:`detect`.

Scoring is event based (:func:`score_events`): a detection inside ``[start - tol, end + tol]``
of a true loop event is a true positive if it is the first for that event; any other detection
is a false positive; events without a detection are false negatives.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from jaxslam.contracts import ANCHORS, Assoc
from jaxslam.defaults import DETECTOR as _D

RULES = 5
TIME_SCALE = 10.0  # [s] per unit of temperature, for the smooth time margins
DIST_SCALE = 1.0  # [m] per unit of temperature, for the smooth distance margin


class DetectorParams(NamedTuple):
    """Thresholds (all traced: sweeps and gradients need no recompilation)."""

    dt1: Float[Array, ""]  # [s] no loop this soon after the start
    dt2: Float[Array, ""]  # [s] minimum age of the anchor
    dt3: Float[Array, ""]  # [s] no loop this soon after the last one
    dist: Float[Array, ""]  # [m] absolute part of the deviation threshold
    dist_fraction: Float[Array, ""]  # part proportional to the distance travelled
    anchor_spacing: Float[Array, ""] = _D[
        "anchor_spacing"
    ]  # [s] between entries of the "nearest" buffer
    rules: Bool[Array, " 5"] = (True, True, True, True, True)  # rule k+1 is used


def default_detector(dtype=None) -> DetectorParams:
    """The default thresholds (:data:`jaxslam.defaults.DETECTOR`), all rules on."""
    f = partial(jnp.asarray, dtype=dtype or jnp.asarray(1.0).dtype)
    # Chosen on simulated missions of all five scenarios (experiments/loops.py): dt3 must
    # outlast a loop's re-observation phase, or one loop is reported several times.
    # The values: jaxslam.defaults.DETECTOR (as in the run config).
    return DetectorParams(
        **{k: f(_D[k]) for k in ("dt1", "dt2", "dt3", "dist", "dist_fraction", "anchor_spacing")},
        rules=jnp.ones(RULES, bool),
    )


class DetectorInputs(NamedTuple):
    """What the detector reads of one filter step (a leading time axis in :func:`detect`)."""

    t: Float[Array, ""]
    xy: Float[Array, " 2"]  # estimated vehicle position the detector uses
    kind: Int[Array, " M"]  # Assoc code of each return
    slot: Int[Array, " M"]  # landmark slot fused with / started, else -1
    first_t: Float[Array, " M"]  # the slot's first-observation time
    first_xy: Float[Array, "M 2"]  # ... and the estimated vehicle position then


def inputs_from_outputs(out) -> DetectorInputs:
    """Detector inputs from :class:`jaxslam.ekf.StepOutputs` (any leading axes)."""
    return DetectorInputs(
        t=out.t,
        xy=out.detect_xy,
        kind=out.assoc_kind,
        slot=out.assoc_slot,
        first_t=out.assoc_first_t,
        first_xy=out.assoc_first_xy,
    )


class DetectorState(NamedTuple):
    """The detector's carry between steps (last loop, distance travelled, anchors)."""

    last_loop_t: Float[Array, ""]  # -inf before the first detection
    travelled: Float[Array, ""]
    prev_xy: Float[Array, " 2"]
    started: Bool[Array, ""]  # prev_xy is set
    anchor_xy: Float[Array, "N K 2"]  # "nearest" buffer (K = 0 for "first")
    anchor_t: Float[Array, "N K"]  # +inf = empty entry
    anchor_next: Int[Array, " N"]  # ring position of the next entry
    last_stored_t: Float[Array, " N"]


class Detection(NamedTuple):
    """What the detector found at one step (``detected`` False: the other fields unused)."""

    detected: Bool[Array, ""]
    t: Float[Array, ""]
    xy: Float[Array, " 2"]
    slot: Int[Array, ""]  # landmark slot that defines the loop (-1 if none)
    return_index: Int[Array, ""]  # which return of the step
    loop_start_t: Float[Array, ""]  # T_i
    loop_start_xy: Float[Array, " 2"]  # [x_i, y_i]
    deviation: Float[Array, ""]


def init_detector(n_max: int, buffer: int = _D["buffer"], dtype=None) -> DetectorState:
    """A fresh detector for ``n_max`` landmark slots; ``buffer`` entries per slot for the
    ``nearest`` anchor (pass 0 for ``first``)."""
    dtype = dtype or jnp.asarray(1.0).dtype
    return DetectorState(
        last_loop_t=jnp.asarray(-jnp.inf, dtype),
        travelled=jnp.zeros((), dtype),
        prev_xy=jnp.zeros(2, dtype),
        started=jnp.zeros((), bool),
        anchor_xy=jnp.zeros((n_max, buffer, 2), dtype),
        anchor_t=jnp.full((n_max, buffer), jnp.inf, dtype),
        anchor_next=jnp.zeros(n_max, jnp.int32),
        last_stored_t=jnp.full(n_max, -jnp.inf, dtype),
    )


def _anchors(params, state, inp, anchor):
    """Per return: (anchor time, anchor xy, deviation, rule-2 ok, has an anchor) of its best
    anchor."""
    m = inp.kind.shape[0]
    if anchor == "first":
        dev = _norm(inp.xy[None, :] - inp.first_xy)
        exists = jnp.ones(m, bool)
        return inp.first_t, inp.first_xy, dev, inp.t - inp.first_t >= params.dt2, exists
    s = jnp.clip(inp.slot, 0, state.anchor_t.shape[0] - 1)
    a_t, a_xy = state.anchor_t[s], state.anchor_xy[s]  # (M, K), (M, K, 2)
    rule2_on = jnp.asarray(params.rules, bool)[1]
    old = jnp.isfinite(a_t) & ((inp.t - a_t >= params.dt2) | ~rule2_on)
    dev = _norm(inp.xy[None, None, :] - a_xy)
    best = jnp.argmin(jnp.where(old, dev, jnp.inf), axis=1)
    idx = jnp.arange(m)
    # a return needs an anchor even with rule 2 off (then any stored entry will do)
    exists = jnp.any(old, axis=1)
    return a_t[idx, best], a_xy[idx, best], dev[idx, best], exists, exists


def _norm(v):
    # sqrt guarded at 0 so gradients stay finite
    sq = jnp.sum(v * v, axis=-1)
    safe = jnp.where(sq > 0, sq, 1.0)
    return jnp.where(sq > 0, jnp.sqrt(safe), 0.0)


def _advance(state: DetectorState, inp: DetectorInputs, params, anchor) -> DetectorState:
    """Path length and the ``nearest`` buffer after this step's returns."""
    step_len = jnp.where(state.started, _norm(inp.xy - state.prev_xy), 0.0)
    state = state._replace(
        travelled=state.travelled + step_len, prev_xy=inp.xy, started=jnp.ones((), bool)
    )
    if anchor == "first" or state.anchor_t.shape[1] == 0:
        return state
    n, k = state.anchor_t.shape
    new = inp.kind == Assoc.NEW
    fused = inp.kind == Assoc.FUSED
    s_new = jnp.where(new, inp.slot, n)  # n: dropped by the scatter
    # A (re)started slot forgets what it held.
    anchor_t = state.anchor_t.at[s_new].set(jnp.inf, mode="drop")
    anchor_next = state.anchor_next.at[s_new].set(0, mode="drop")
    last = state.last_stored_t.at[s_new].set(-jnp.inf, mode="drop")
    s = jnp.clip(inp.slot, 0, n - 1)
    store = (new | fused) & (inp.slot >= 0) & (inp.t - last[s] >= params.anchor_spacing)
    s_store = jnp.where(store, inp.slot, n)
    pos = anchor_next[s]
    anchor_t = anchor_t.at[s_store, pos].set(inp.t, mode="drop")
    anchor_xy = state.anchor_xy.at[s_store, pos].set(
        jnp.broadcast_to(inp.xy, (inp.kind.shape[0], 2)), mode="drop"
    )
    anchor_next = anchor_next.at[s_store].set((pos + 1) % k, mode="drop")
    last = last.at[s_store].set(inp.t, mode="drop")
    return state._replace(
        anchor_xy=anchor_xy, anchor_t=anchor_t, anchor_next=anchor_next, last_stored_t=last
    )


def detector_step(
    params: DetectorParams, state: DetectorState, inp: DetectorInputs, *, anchor: str = _D["anchor"]
) -> tuple[DetectorState, Detection]:
    """Apply the five rules to one step's returns; then update the path length and buffers."""
    if anchor not in ANCHORS:
        raise ValueError(f"unknown anchor {anchor!r}; expected one of {ANCHORS}")
    on = jnp.asarray(params.rules, bool)
    a_t, a_xy, dev, r2, exists = _anchors(params, state, inp, anchor)
    threshold = params.dist + params.dist_fraction * state.travelled
    r1 = inp.t >= params.dt1
    r3 = (inp.kind == Assoc.FUSED) & (inp.slot >= 0)
    r4 = dev <= threshold
    r5 = inp.t - state.last_loop_t >= params.dt3
    ok = (
        (r2 | ~on[1])
        & (r3 | ~on[2])
        & (r4 | ~on[3])
        & (inp.slot >= 0)
        & exists
        & ((r1 | ~on[0]) & (r5 | ~on[4]))
    )
    i = jnp.argmin(jnp.where(ok, dev, jnp.inf)).astype(jnp.int32)
    detected = jnp.any(ok)
    det = Detection(
        detected=detected,
        t=inp.t,
        xy=inp.xy,
        slot=jnp.where(detected, inp.slot[i], -1).astype(jnp.int32),
        return_index=jnp.where(detected, i, -1).astype(jnp.int32),
        loop_start_t=a_t[i],
        loop_start_xy=a_xy[i],
        deviation=dev[i],
    )
    state = state._replace(last_loop_t=jnp.where(detected, inp.t, state.last_loop_t))
    return _advance(state, inp, params, anchor), det


@partial(jax.jit, static_argnames=("n_max", "anchor", "buffer"))
def detect(
    params: DetectorParams,
    inputs: DetectorInputs,
    *,
    n_max: int,
    anchor: str = _D["anchor"],
    buffer: int = _D["buffer"],
) -> Detection:
    """Run the hard detector over a whole mission (inputs with a leading time axis)."""
    dtype = inputs.xy.dtype
    params = cast_params(params, dtype)
    state = init_detector(n_max, buffer if anchor == "nearest" else 0, dtype)
    _, det = jax.lax.scan(partial(detector_step, params, anchor=anchor), state, inputs)
    return det


def cast_params(params: DetectorParams, dtype) -> DetectorParams:
    """Thresholds as ``dtype`` arrays and ``rules`` as a bool array: one compile per dtype,
    whatever mix of Python numbers and arrays the caller passes."""
    return params._replace(
        **{k: jnp.asarray(v, dtype) for k, v in params._asdict().items() if k != "rules"},
        rules=jnp.asarray(params.rules, bool),
    )


# ---------------------------------------------------------------------------------------------
# Smooth detector


class _SmoothState(NamedTuple):
    since_loop: Float[Array, ""]  # soft time since the last detection
    prev_t: Float[Array, ""]
    hard: DetectorState  # path length and buffers (independent of the thresholds' smoothing)


def _sig(margin, scale, temperature):
    return jax.nn.sigmoid(margin / (scale * temperature))


def _soft(flag, value):
    """A rule's soft indicator; a switched-off rule is always satisfied."""
    return jnp.where(flag, value, 1.0)


def _soft_anchor(params, on, age, dev, threshold, temperature):
    """Soft rules 2 and 4 for anchors of the given ages and deviations."""
    return _soft(on[1], _sig(age - params.dt2, TIME_SCALE, temperature)) * _soft(
        on[3], _sig(threshold - dev, DIST_SCALE, temperature)
    )


def smooth_step(params, temperature, state: _SmoothState, inp: DetectorInputs, *, anchor):
    """One step of the smooth detector: each rule a sigmoid of its margin at ``temperature``
    (differentiable in the thresholds); returns the new state and the step's detection
    intensity in [0, 1]. The path length and anchors advance as in the hard detector."""
    on = jnp.asarray(params.rules, bool)
    hard = state.hard
    threshold = params.dist + params.dist_fraction * hard.travelled
    since = state.since_loop + (inp.t - state.prev_t)
    if anchor == "first":
        age = inp.t - inp.first_t
        dev = _norm(inp.xy[None, :] - inp.first_xy)
        per_return = _soft_anchor(params, on, age, dev, threshold, temperature)
    else:
        s = jnp.clip(inp.slot, 0, hard.anchor_t.shape[0] - 1)
        a_t, a_xy = hard.anchor_t[s], hard.anchor_xy[s]
        filled = jnp.isfinite(a_t)
        age = jnp.where(filled, inp.t - a_t, -1e6)
        dev = _norm(inp.xy[None, None, :] - a_xy)
        per_entry = _soft_anchor(params, on, age, dev, threshold, temperature)
        per_return = jnp.max(jnp.where(filled, per_entry, 0.0), axis=1)
    fused = (inp.kind == Assoc.FUSED) & (inp.slot >= 0)
    usable = jnp.where(on[2], fused, inp.slot >= 0)
    q = jnp.where(usable, per_return, 0.0)
    p_any = 1.0 - jnp.prod(1.0 - q)
    p = (
        p_any
        * _soft(on[0], _sig(inp.t - params.dt1, TIME_SCALE, temperature))
        * _soft(on[4], _sig(since - params.dt3, TIME_SCALE, temperature))
    )
    state = _SmoothState(
        since_loop=(1.0 - p) * since, prev_t=inp.t, hard=_advance(hard, inp, params, anchor)
    )
    return state, p


@partial(jax.jit, static_argnames=("anchor", "buffer", "n_max"))
def detect_smooth(
    params: DetectorParams,
    inputs: DetectorInputs,
    temperature: Float[ArrayLike, ""],
    *,
    n_max: int,
    anchor: str = _D["anchor"],
    buffer: int = _D["buffer"],
) -> Float[Array, " T"]:
    """Differentiable detection intensity in [0, 1] per step; -> :func:`detect` as
    ``temperature -> 0``. Time margins are scaled by 10 s and distances by 1 m per unit."""
    dtype = inputs.xy.dtype
    params = cast_params(params, dtype)
    hard = init_detector(n_max, buffer if anchor == "nearest" else 0, dtype)
    state = _SmoothState(jnp.asarray(1e6, dtype), jnp.asarray(inputs.t[0], dtype), hard)
    step = partial(smooth_step, params, jnp.asarray(temperature, dtype), anchor=anchor)
    _, p = jax.lax.scan(step, state, inputs)
    return p


# ---------------------------------------------------------------------------------------------
# Event-based scoring


class Score(NamedTuple):
    """Event-level scores of detected against true loops."""

    tp: Int[Array, ""]
    fp: Int[Array, ""]
    fn: Int[Array, ""]
    precision: Float[Array, ""]
    recall: Float[Array, ""]
    f1: Float[Array, ""]


def _padded(events, event_valid):
    events = jnp.asarray(events).reshape(-1, 2)
    if event_valid is None:
        event_valid = jnp.ones(events.shape[0], bool)
    if events.shape[0] == 0:  # no events: one masked-out placeholder keeps shapes non-empty
        return jnp.zeros((1, 2), events.dtype), jnp.zeros(1, bool)
    return events, jnp.asarray(event_valid, bool)


def _windows(events, event_valid, tol):
    lo = events[:, 0] - tol
    hi = events[:, 1] + tol
    return lo, hi, event_valid


def score_events(
    detected: Bool[ArrayLike, " T"],
    t: Float[ArrayLike, " T"],
    events: Float[ArrayLike, "E 2"],
    event_valid: Bool[ArrayLike, " E"] | None = None,
    tol: float | ArrayLike = _D["tol"],
) -> Score:
    """Event-based precision / recall / F1 (traced; events padded to a fixed E with a mask).

    A detection belongs to the earliest event whose window ``[start - tol, end + tol]`` holds
    it; an event with at least one detection is a true positive (its first detection), every
    other detection is a false positive, an event without one is a false negative. Precision
    with no detections and recall with no events are 1 (nothing claimed, nothing missed).
    """
    events, event_valid = _padded(events, event_valid)
    lo, hi, valid = _windows(events, event_valid, tol)
    inside = valid[None, :] & (t[:, None] >= lo[None, :]) & (t[:, None] <= hi[None, :])
    first = jnp.argmax(inside, axis=1)
    assigned = detected & jnp.any(inside, axis=1)
    hit = jnp.zeros(events.shape[0], bool).at[first].max(assigned)
    tp = jnp.sum(hit & valid).astype(jnp.int32)
    n_det = jnp.sum(detected).astype(jnp.int32)
    n_ev = jnp.sum(valid).astype(jnp.int32)
    fp, fn = n_det - tp, n_ev - tp
    precision = jnp.where(n_det > 0, tp / jnp.maximum(n_det, 1), 1.0)
    recall = jnp.where(n_ev > 0, tp / jnp.maximum(n_ev, 1), 1.0)
    f1 = jnp.where(n_det + n_ev > 0, 2 * tp / jnp.maximum(n_det + n_ev, 1), 1.0)
    return Score(tp, fp, fn, precision, recall, f1)


def smooth_counts(
    intensity: Float[ArrayLike, " T"],
    t: Float[ArrayLike, " T"],
    events: Float[ArrayLike, "E 2"],
    event_valid: Bool[ArrayLike, " E"] | None = None,
    tol: float | ArrayLike = _D["tol"],
) -> tuple[Float[Array, ""], Float[Array, ""], Float[Array, ""]]:
    """Soft (true positives, detections, events): ``sum_e 1 - prod_{t in W_e} (1 - p_t)``,
    ``sum_t p_t`` and the number of events; the hard counts when ``p`` is 0/1 and the windows
    do not overlap."""
    events, event_valid = _padded(events, event_valid)
    lo, hi, valid = _windows(events, event_valid, tol)
    inside = valid[None, :] & (t[:, None] >= lo[None, :]) & (t[:, None] <= hi[None, :])
    log_miss = jnp.sum(
        jnp.where(inside, jnp.log1p(-jnp.clip(intensity, 0.0, 1 - 1e-7))[:, None], 0), 0
    )
    tp = jnp.sum(jnp.where(valid, 1.0 - jnp.exp(log_miss), 0.0))
    return tp, jnp.sum(intensity), jnp.sum(valid).astype(intensity.dtype)


def smooth_f1(
    intensity: Float[ArrayLike, " T"],
    t: Float[ArrayLike, " T"],
    events: Float[ArrayLike, "E 2"],
    event_valid: Bool[ArrayLike, " E"] | None = None,
    tol: float | ArrayLike = _D["tol"],
) -> Float[Array, ""]:
    """Smooth counterpart of F1 from :func:`smooth_counts`: 2 TP / (detections + events)."""
    tp, n_det, n_ev = smooth_counts(intensity, t, events, event_valid, tol)
    return 2 * tp / jnp.maximum(n_det + n_ev, 1e-9)


def detections_table(det: Detection) -> dict[str, np.ndarray]:
    """The detected steps of a :class:`Detection` as columns for loops.csv (``landmark`` is the
    slot; ``step`` and ``return_index`` locate the detection in the filter's outputs)."""
    d = jax.tree.map(np.asarray, det)
    k = np.flatnonzero(d.detected)
    return {
        "step": k,
        "return_index": d.return_index[k],
        "t": d.t[k],
        "x": d.xy[k, 0],
        "y": d.xy[k, 1],
        "landmark": d.slot[k],
        "loop_start_t": d.loop_start_t[k],
        "loop_start_x": d.loop_start_xy[k, 0],
        "loop_start_y": d.loop_start_xy[k, 1],
        "deviation": d.deviation[k],
    }


# ---------------------------------------------------------------------------------------------
# Threshold-independent tables: re-scoring thousands of settings at the cost of a few


class DetectionTable(NamedTuple):
    """What the detector needs of one mission, whatever the thresholds (``dt1``-``dt3``,
    ``dist``, ``dist_fraction``, ``rules``): the steps with at least one return placed on a
    landmark (only they can detect), padded to a fixed capacity S. Built once per mission by
    :func:`build_table`; :func:`detect_table` and :func:`smooth_table` then cost O(S M E) per
    setting instead of a scan over every step with the anchor buffers.

    ``anchor_spacing`` decides what the ``nearest`` buffers hold, so it is fixed at build time.
    """

    t: Float[Array, " S"]  # time of the kept step (padding: the last kept time)
    valid: Bool[Array, " S"]  # a kept step, not padding
    step: Int[Array, " S"]  # its index in the mission's steps (padding: -1)
    travelled: Float[Array, " S"]  # estimated path length before the step
    placed: Bool[Array, "S M"]  # the return is on a landmark slot
    fused: Bool[Array, "S M"]  # ... and was fused with it (rule 3)
    age: Float[Array, "S M E"]  # t - anchor time, per anchor entry (E = 1 for "first")
    deviation: Float[Array, "S M E"]  # |xy - anchor xy|
    filled: Bool[Array, "S M E"]  # the entry holds an anchor
    t0: Float[Array, ""]  # time of the mission's first step (rule 5 of the smooth detector)
    overflow: Bool[Array, ""]  # more steps with returns than S: the table is truncated


def table_capacity(inputs: DetectorInputs) -> int:
    """The smallest capacity that keeps every step with a placed return (numpy, not traced);
    ``inputs`` may carry leading mission axes."""
    placed = np.asarray(inputs.slot) >= 0
    return max(1, int(np.max(np.sum(np.any(placed, axis=-1), axis=-1))))


@partial(jax.jit, static_argnames=("capacity", "n_max", "anchor", "buffer"))
def build_table(
    inputs: DetectorInputs,
    *,
    capacity: int,
    n_max: int,
    anchor: str = _D["anchor"],
    buffer: int = _D["buffer"],
    anchor_spacing: Float[ArrayLike, ""] | float = _D["anchor_spacing"],
) -> DetectionTable:
    """The :class:`DetectionTable` of one mission (``inputs`` with a leading time axis)."""
    if anchor not in ANCHORS:
        raise ValueError(f"unknown anchor {anchor!r}; expected one of {ANCHORS}")
    dtype = inputs.xy.dtype
    params = default_detector(dtype)._replace(anchor_spacing=jnp.asarray(anchor_spacing, dtype))
    state0 = init_detector(n_max, buffer if anchor == "nearest" else 0, dtype)

    def row(state, inp):
        placed = inp.slot >= 0
        if anchor == "first":
            age = (inp.t - inp.first_t)[:, None]
            dev = _norm(inp.xy[None, :] - inp.first_xy)[:, None]
            filled = placed[:, None]
        else:
            s = jnp.clip(inp.slot, 0, n_max - 1)
            a_t, a_xy = state.anchor_t[s], state.anchor_xy[s]
            filled = jnp.isfinite(a_t) & placed[:, None]
            age = jnp.where(filled, inp.t - a_t, -jnp.inf)
            dev = jnp.where(filled, _norm(inp.xy[None, None, :] - a_xy), jnp.inf)
        fused = placed & (inp.kind == Assoc.FUSED)
        out = (state.travelled, placed, fused, age, dev, filled)
        return _advance(state, inp, params, anchor), out

    _, (travelled, placed, fused, age, dev, filled) = jax.lax.scan(row, state0, inputs)
    keep = jnp.any(placed, axis=1)
    n_keep = jnp.sum(keep)
    steps = inputs.t.shape[0]
    idx = jnp.nonzero(keep, size=capacity, fill_value=steps)[0]
    valid = idx < steps
    last = jnp.where(n_keep > 0, inputs.t[idx[jnp.clip(n_keep - 1, 0, capacity - 1)]], inputs.t[0])
    safe = jnp.minimum(idx, steps - 1)

    def take(a, fill):
        got = a[safe]
        mask = valid.reshape(valid.shape + (1,) * (got.ndim - 1))
        return jnp.where(mask, got, fill)

    return DetectionTable(
        t=jnp.where(valid, inputs.t[safe], last),
        valid=valid,
        step=jnp.where(valid, idx, -1).astype(jnp.int32),
        travelled=take(travelled, 0.0),
        placed=take(placed, False),
        fused=take(fused, False),
        age=take(age, -jnp.inf),
        deviation=take(dev, jnp.inf),
        filled=take(filled, False),
        t0=inputs.t[0],
        overflow=n_keep > capacity,
    )


def _candidates(params: DetectorParams, table: DetectionTable):
    """Per kept step: rules 1-4 hold for some return (bool), before rule 5."""
    on = jnp.asarray(params.rules, bool)
    threshold = params.dist + params.dist_fraction * table.travelled
    entry = (
        table.filled
        & ((table.age >= params.dt2) | ~on[1])
        & ((table.deviation <= threshold[:, None, None]) | ~on[3])
    )
    ret = table.placed & (table.fused | ~on[2]) & jnp.any(entry, axis=2)
    return table.valid & jnp.any(ret, axis=1) & ((table.t >= params.dt1) | ~on[0])


def detect_table(params: DetectorParams, table: DetectionTable) -> Bool[Array, " S"]:
    """Hard detections at the table's kept steps; equal to ``detect(...).detected`` at
    ``table.step`` (and no detection elsewhere). Traced in every threshold; vmap over
    settings and missions."""
    params = cast_params(params, table.t.dtype)
    on5 = jnp.asarray(params.rules, bool)[4]
    q = _candidates(params, table)

    def rule5(last, x):
        q_k, t_k = x
        d = q_k & ((t_k - last >= params.dt3) | ~on5)
        return jnp.where(d, t_k, last), d

    _, detected = jax.lax.scan(rule5, jnp.asarray(-jnp.inf, table.t.dtype), (q, table.t))
    return detected


def smooth_table(
    params: DetectorParams, table: DetectionTable, temperature: Float[ArrayLike, ""]
) -> Float[Array, " S"]:
    """The smooth detector's intensity at the kept steps; equal to :func:`detect_smooth` there
    (it is exactly 0 at the other steps)."""
    dtype = table.t.dtype
    params = cast_params(params, dtype)
    temperature = jnp.asarray(temperature, dtype)
    on = jnp.asarray(params.rules, bool)
    threshold = params.dist + params.dist_fraction * table.travelled
    age = jnp.where(table.filled, table.age, 0.0)  # finite margins keep gradients finite
    dev = jnp.where(table.filled, table.deviation, 0.0)
    per_entry = _soft_anchor(params, on, age, dev, threshold[:, None, None], temperature)
    per_return = jnp.max(jnp.where(table.filled, per_entry, 0.0), axis=2)
    usable = jnp.where(on[2], table.fused, table.placed)
    q = jnp.where(usable & table.valid[:, None], per_return, 0.0)
    p_any = 1.0 - jnp.prod(1.0 - q, axis=1)
    p_rule1 = p_any * _soft(on[0], _sig(table.t - params.dt1, TIME_SCALE, temperature))

    def rule5(carry, x):
        since_loop, prev_t = carry
        p_k, t_k = x
        since = since_loop + (t_k - prev_t)
        p = p_k * _soft(on[4], _sig(since - params.dt3, TIME_SCALE, temperature))
        return ((1.0 - p) * since, t_k), p

    init = (jnp.asarray(1e6, dtype), table.t0.astype(dtype))
    _, p = jax.lax.scan(rule5, init, (p_rule1, table.t))
    return p
