"""Monte-Carlo: simulate -> filter -> score B missions in one jitted, vmapped program.

Scenario and sensor settings are shared; each mission has its own PRNG key. The scored scan
keeps only what the statistics need (per-step NEES, NIS and squared error, reduced over the
missions of a chunk inside the program), so memory grows with the chunk, not with B. Chunks
are sized to a memory budget and run one after the other, with progress reported in between;
within a chunk the mission axis can be sharded over a ``jax.sharding.Mesh`` of devices.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import threading
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxslam import batching, capacity, ekf, loop_closure, memory, models, outputs, sim
from jaxslam.contracts import BIAS_STATES, Assoc, refuse_unknown_keywords
from jaxslam.logs import read_npz_arrays
from jaxslam.stats import chi2_ppf

SCALARS = (
    "ate",
    "final_error",
    "max_error",
    "dr_ate",
    "dr_final_error",
    "nees_mean",
    "nis_sonar_per_dof",
    "nis_nav_per_dof",
    "nis_compass_per_dof",
    "nis_dvl_per_dof",
    "nav_rejected",
    "fused",
    "new",
    "rejected",
    "landmark_overflow",
    "return_overflow",
    "failed_updates",
    "landmarks",
    "status",
    "removed",
    "search_truncated",
    "jcbb_nodes_max",
    "pairings_correct",  # fused with the landmark the return's true identity started
    "pairings_wrong",  # fused with another landmark (or a clutter-made one), or clutter fused
    "pairings_possible",  # returns of true landmarks already in the map
    "duplicates",  # returns of a mapped landmark that started a new one
    "assoc_precision",
    "assoc_recall",
    "loops_detected",
    # the loop detector (five rules; monitor mode unless loop_gate) against the simulator's
    # true loop events (event scoring, jaxslam.loop_closure.score_events); NaN when not scored
    "loop_events",
    "loop_tp",
    "loop_fp",
    "loop_fn",
    "loop_precision",
    "loop_recall",
    "loop_f1",
    # each bias state's final estimate minus the simulator's truth, and the filter's predicted
    # std of it (FilterOptions.model); NaN for a bias state not enabled
    *(f"{name}_{k}" for name in BIAS_STATES for k in ("err", "std")),
)
LOOP_SCALARS = SCALARS[SCALARS.index("loop_events") : SCALARS.index("loop_f1") + 1]
BIAS_SCALARS = tuple(f"{name}_{k}" for name in BIAS_STATES for k in ("err", "std"))
# Progress callbacks per mission scan (one every T / this many steps).
PROGRESS_TICKS = 50
# A chunk of fewer mission-steps than this (chunk x steps) reports its progress when it ends,
# not from inside: a program with a host callback is never stored in JAX's persistent
# compilation cache, so every run would compile it again (measured: 50 s a run on 2 busy
# cores for 40 s missions); a chunk this small ends within seconds anyway.
PROGRESS_MIN_STEPS = 20_000


_INITIAL_STD = (0.1, 0.1, math.radians(1.0), 0.05, 0.05)


class Series(NamedTuple):
    """Per-step sums over the missions of a chunk (T,)."""

    nees: jax.Array
    nis_sonar: jax.Array
    dof_sonar: jax.Array
    nis_nav: jax.Array
    dof_nav: jax.Array
    sq_error: jax.Array
    nis_compass: jax.Array
    dof_compass: jax.Array
    nis_dvl: jax.Array
    dof_dvl: jax.Array
    count: jax.Array  # missions summed


class MonteCarloResult(NamedTuple):
    """Per-mission scalars and per-step sums over the missions, with the timings."""

    missions: dict[str, np.ndarray]  # per-mission scalars, (B,)
    series: Series  # numpy sums over all B missions
    t: np.ndarray  # (T,) step end times
    seconds: float
    compile_seconds: float


@dataclasses.dataclass(frozen=True)
class Scores(ekf.Observe):
    """Monte-Carlo's observe hook for :func:`jaxslam.ekf.run_filter`: per step only what the
    statistics need (NEES, NIS, squared error, pairings against the true identities, JCBB
    nodes, loop flags), scored against ``extra = (true pose (T, 5), step index (T,))``.
    Every ``progress_every`` steps (0: never) a host callback reports the step reached (see
    :func:`_progress_tick`)."""

    progress_every: int = 0

    def hook(self, acc, prior, inputs, belief, out, extra):
        """The step's statistics against the truth in ``extra``."""
        truth, k = extra
        if self.progress_every:
            jax.lax.cond(
                k % self.progress_every == 0,
                lambda: jax.debug.callback(_progress_tick, k, ordered=False),
                lambda: None,
            )
        ids = inputs.sonar_id
        real = inputs.sonar_valid & (ids >= 0)
        seen = prior.active[None, :] & (prior.label[None, :] == ids[:, None])
        mapped = real & jnp.any(seen, axis=1)
        e = out.pose[:3] - truth[:3]
        e = e.at[2].set(models.wrap_angle(e[2]))
        c = out.pose_cov[:3, :3]
        nees = e @ jnp.linalg.solve(c, e)
        fused = out.assoc_kind == Assoc.FUSED
        right = fused & real & (belief.label[jnp.maximum(out.assoc_slot, 0)] == ids)
        pairing = jnp.stack(
            [
                jnp.sum(right),
                jnp.sum(fused & ~right),
                jnp.sum(mapped),
                jnp.sum(mapped & (out.assoc_kind == Assoc.NEW)),
            ]
        ).astype(jnp.int32)
        ys = (
            nees,
            out.nis_sonar,
            out.dof_sonar,
            out.nis_nav,
            out.dof_nav,
            e[0] ** 2 + e[1] ** 2,
            pairing,
            out.assoc_nodes,
            out.loop_detected,
            jnp.stack([out.nis_compass, out.nis_dvl]),
            jnp.stack([out.dof_compass, out.dof_dvl]),
        )
        return acc, ys


def _scored_run(params, belief0, inputs, true_pose, options, detector=None, progress_every=0):
    """The filter (:func:`jaxslam.ekf.run_filter`) keeping only the :class:`Scores`.

    ``detector``: the thresholds of gate mode with ``options.loop_gate``, else of the detector
    run beside the filter on each step's outputs (monitor mode, as
    :func:`jaxslam.loop_closure.detect` does afterwards), so every mission's detections are
    scored; its flags come back in the loop column. None: no detector."""
    steps = jnp.arange(inputs.dt.shape[0])  # unbatched under vmap: the cond stays a branch
    return ekf.run_filter(
        params,
        belief0,
        inputs,
        options,
        detector=detector,
        observe=Scores(progress_every),
        extra=(true_pose, steps),
    )


def _one_mission(packed, key, program: ChunkProgram, start):
    # detector: thresholds of gate mode (options.loop_gate) or of the detector run beside the
    # filter in monitor mode (scored per mission), or None
    params, detector = packed
    # traced, so that one program serves with and without them
    initial_std, compass, initial_error, sim_levels = start
    options = program.options
    # the simulator's noise levels are traced too: a noise sweep compiles one program
    sim_config = sim.with_noise_levels(program.sim_config, sim_levels)
    mission = sim.simulate(key, program.scenario, sim_config)
    inputs = mission.inputs
    inputs = inputs._replace(compass_count=jnp.where(compass, inputs.compass_count, 0))
    dtype = mission.true_pose.dtype
    std = jnp.asarray(initial_std, dtype)
    # with initial_error the filter starts from a draw of N(truth, diag(std^2))
    noise = jax.random.normal(jax.random.fold_in(key, 0x1E), (5,), dtype)
    pose0 = jnp.where(initial_error, mission.initial_pose + std * noise, mission.initial_pose)
    model = dict(model=options.model, noise=params.noise)
    belief0 = ekf.init_belief(pose0, std, program.n_max, dtype, **model)
    final, ys = _scored_run(
        params, belief0, inputs, mission.true_pose, options, detector, program.progress_every
    )
    nees, nis_s, dof_s, nis_n, dof_n, sq, pairing, nodes, loops, nis_cv, dof_cv = ys
    # Dead reckoning: no sonar; one landmark slot and no sonar slots give exactly the same
    # pose track from a smaller program (about half the compile time of the filter's).
    dr0 = ekf.init_belief(pose0, std, 1, dtype, **model)
    dr_inputs = ekf.no_sonar(inputs, keep_slots=False)
    _, dr = _scored_run(params, dr0, dr_inputs, mission.true_pose, options.dead_reckoning())
    dr_sq = dr[5]
    c = final.counts
    scalars = {
        "ate": jnp.sqrt(jnp.mean(sq)),
        "final_error": jnp.sqrt(sq[-1]),
        "max_error": jnp.sqrt(jnp.max(sq)),
        "dr_ate": jnp.sqrt(jnp.mean(dr_sq)),
        "dr_final_error": jnp.sqrt(dr_sq[-1]),
        "nees_mean": jnp.mean(nees),
        "nis_sonar_per_dof": jnp.sum(nis_s) / jnp.maximum(jnp.sum(dof_s), 1),
        "nis_nav_per_dof": jnp.sum(nis_n) / jnp.maximum(jnp.sum(dof_n), 1),
        "nis_compass_per_dof": jnp.sum(nis_cv[:, 0]) / jnp.maximum(jnp.sum(dof_cv[:, 0]), 1),
        "nis_dvl_per_dof": jnp.sum(nis_cv[:, 1]) / jnp.maximum(jnp.sum(dof_cv[:, 1]), 1),
        "nav_rejected": c.nav_rejected,
        "fused": c.fused,
        "new": c.new,
        "rejected": c.rejected,
        "landmark_overflow": c.landmark_overflow,
        "return_overflow": c.return_overflow,
        "failed_updates": c.failed_updates,
        "landmarks": jnp.sum(final.active),
        "status": final.status,
        "removed": c.removed,
        "search_truncated": c.search_truncated,
        "jcbb_nodes_max": jnp.max(nodes),
        "loops_detected": jnp.sum(loops),
    }
    scalars.update(_bias_scores(final, mission, options.model))
    right, wrong, possible, dup = jnp.sum(pairing, axis=0)
    scalars.update(
        pairings_correct=right,
        pairings_wrong=wrong,
        pairings_possible=possible,
        duplicates=dup,
        assoc_precision=right / jnp.maximum(right + wrong, 1),
        assoc_recall=right / jnp.maximum(possible, 1),
    )
    dof_cv = dof_cv.astype(dtype)
    series = (
        nees,
        nis_s,
        dof_s.astype(dtype),
        nis_n,
        dof_n.astype(dtype),
        sq,
        nis_cv[:, 0],
        dof_cv[:, 0],
        nis_cv[:, 1],
        dof_cv[:, 1],
    )
    return scalars, series, loops


def _true_bias(mission, name: str):
    """The simulator's true value of bias state ``name`` during the mission's last step, in the
    filter's convention (the DVL scale state is ``dvl_scale - 1``; the sim has no
    misalignment)."""
    if name == "gyro_bias":
        return mission.gyro_bias[-1]
    if name == "compass_bias":
        return mission.compass_bias[-1]
    if name == "dvl_scale":
        return mission.dvl_scale - 1.0
    return jnp.zeros((), mission.true_pose.dtype)


def _bias_scores(final, mission, model) -> dict:
    """Per bias state, the final estimate's error against the truth and its predicted std
    (NaN for a state the model does not enable)."""
    nan = jnp.full((), jnp.nan, final.mean.dtype)
    out = {}
    for name in BIAS_STATES:
        err = std = nan
        if name in model.biases:
            i = model.index(name)
            err = final.mean[i] - _true_bias(mission, name)
            std = jnp.sqrt(jnp.maximum(final.cov[i, i], 0.0))
        out.update({f"{name}_err": err, f"{name}_std": std})
    return out


class ChunkProgram(NamedTuple):
    """The static settings of :func:`run_chunk`: one compiled program for each."""

    scenario: str
    sim_config: sim.SimConfig  # its noise levels at the defaults (theirs are in ``start``)
    n_max: int
    options: ekf.FilterOptions
    mode: str  # "vmap" or "map" within a device, see :mod:`jaxslam.batching`
    mesh: Mesh
    progress_every: int = 0  # a progress callback every this many steps (0: none)


@partial(jax.jit, static_argnames=("program",))
def run_chunk(params, indices, n_real, seed, start, program: ChunkProgram):
    """Score the missions ``indices`` (mission i uses ``fold_in(key(seed), i)``); returns
    (per-mission scalars, Series summed over the missions with index below ``n_real``; the
    others are padding; per-mission, per-step loop detections). ``params`` packs the
    :class:`jaxslam.ekf.FilterParams` and the detector thresholds (or None); ``start`` is
    ``(initial_std, compass, initial_error, sim_levels)`` (traced: one program serves either
    setting; ``sim_levels``: the simulator's noise levels, :func:`jaxslam.sim.split_noise_levels`);
    ``program.options``: the filter's :class:`jaxslam.ekf.FilterOptions`.

    The mission axis is split over ``program.mesh`` with ``shard_map``; each device maps its
    share (``program.mode``) and the sums are reduced across devices with ``psum``.
    """

    def local(params, indices, n_real, seed, start):
        keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(seed), i))(indices)
        weights = indices < n_real
        one = partial(_one_mission, params, program=program, start=start)
        scalars, series, detected = batching.over_missions(one, program.mode)(keys)
        w = weights.astype(series[0].dtype)
        sums = [jax.lax.psum(jnp.einsum("b,bt->t", w, s), "missions") for s in series]
        count = jnp.full_like(sums[0], jax.lax.psum(jnp.sum(w), "missions"))
        return scalars, Series(*sums, count), detected

    spec = PartitionSpec("missions")
    return jax.shard_map(
        local,
        mesh=program.mesh,
        in_specs=(PartitionSpec(), spec, PartitionSpec(), PartitionSpec(), PartitionSpec()),
        out_specs=(spec, PartitionSpec(), spec),
        check_vma=False,  # the filter's skip branches return unreplicated constants
    )(params, indices, n_real, seed, start)


def bytes_per_mission(scenario: str, config: sim.SimConfig, n_max: int, itemsize: int) -> int:
    """A conservative estimate of the working memory of one mission in a chunk."""
    steps = sim.path_of(scenario, config).control
    t = steps.shape[0]
    landmarks = sim.n_landmarks(scenario, config)
    filter_state = memory.filter_bytes(n_max, 1)  # covariance, its update, the select copies
    inputs = t * (3 * config.m_max + 12)  # simulated inputs of the whole mission
    sim_block = sim._STEP_BLOCK * (landmarks + config.clutter_slots) * 16
    outputs = t * 12
    return itemsize * (filter_state + inputs + sim_block + outputs)


def chunk_size(
    missions: int,
    scenario: str,
    config: sim.SimConfig,
    n_max: int,
    itemsize: int,
    memory_bytes: float,
    devices: int = 1,
) -> int:
    """Missions per chunk: as many as ``memory_bytes`` holds (at most ``missions``), a
    multiple of the device count."""
    per = bytes_per_mission(scenario, config, n_max, itemsize)
    size = max(1, int(memory_bytes // per))
    size = min(size, missions)
    # A multiple of the device count, so every device gets the same share.
    return max(devices, (size // devices) * devices)


def mission_mesh(devices: int | None = None) -> Mesh:
    """A 1-D mesh named ``missions`` over the first ``devices`` devices (all by default)."""
    all_devices = jax.devices()
    d = len(all_devices) if devices is None else devices
    if not 1 <= d <= len(all_devices):
        raise ValueError(f"asked for {d} devices, {len(all_devices)} available")
    return Mesh(np.asarray(all_devices[:d]), ("missions",))


MAP_MARGIN = 1.25  # the first chunk's capacity: this many times the scenario's landmarks


class Study(NamedTuple):
    """What a Monte-Carlo study simulates, filters and scores: with the params, the scenario
    and the number of missions, everything its results depend on (see
    :func:`run_montecarlo`)."""

    seed: int = 0
    sim_config: sim.SimConfig | None = None  # None: sim.SimConfig()
    n_max: int = 128  # the landmark capacity's ceiling
    options: ekf.FilterOptions | None = None  # None: ekf.FilterOptions()
    initial_std: tuple[float, ...] | jax.Array = _INITIAL_STD
    compass: bool = True
    initial_error: bool = False
    detector: loop_closure.DetectorParams | None = None  # None: the default detector
    score_loops: bool = True
    tol: float = 15.0  # [s] loop detection scoring tolerance


class Execution(NamedTuple):
    """How a Monte-Carlo study runs: none of it changes the results (see
    :func:`run_montecarlo`)."""

    memory_gb: float = 2.0
    chunk: int | None = None  # missions per chunk (None: as many as memory_gb holds)
    devices: int | None = 1  # None: all
    batch: str = "auto"  # "vmap", "map" or "auto", see jaxslam.batching
    grow: bool = True
    checkpoint: str | Path | None = None
    progress: Callable[[int, int, float], None] | None = None
    progress_seconds: float = 2.0


def _study_settings(study, execution, settings) -> tuple[Study, Execution]:
    """``study`` and ``execution`` (defaults for None) with the keyword ``settings`` (fields of
    either) put in; a keyword that is neither is a TypeError naming it."""
    study = Study() if study is None else study
    execution = Execution() if execution is None else execution
    refuse_unknown_keywords("run_montecarlo", settings, Study._fields + Execution._fields)
    study = study._replace(**{k: v for k, v in settings.items() if k in Study._fields})
    execution = execution._replace(**{k: v for k, v in settings.items() if k in Execution._fields})
    return study, execution


def run_montecarlo(
    params: ekf.FilterParams,
    scenario: str,
    missions: int,
    study: Study | None = None,
    execution: Execution | None = None,
    **settings,
) -> MonteCarloResult:
    """Simulate, filter and score ``missions`` missions of ``scenario``.

    The settings are the fields of ``study`` (:class:`Study`: what is simulated and scored)
    and of ``execution`` (:class:`Execution`: how it runs), or keywords of the same names
    that replace them (``run_montecarlo(params, "one_loop", 100, seed=3, chunk=20)``).

    ``options``: the filter's :class:`jaxslam.ekf.FilterOptions` (association, Jacobians,
    ``max_nodes``, ``nav_gate_streak``, loop gate, anchor, buffer; default
    ``FilterOptions()``). ``options.loop_gate`` runs the filter with the loop detector in gate
    mode (:func:`jaxslam.ekf.gated_step`) with thresholds ``detector`` (default
    :func:`jaxslam.loop_closure.default_detector`). ``compass=False`` drops every compass
    reading; ``initial_error=True`` starts each filter from a draw of
    ``N(true pose, initial_std^2)`` instead of the true pose (what a consistency test assumes
    of the prior).

    Loop detection is scored per mission (``loop_*`` columns) against the simulator's true
    loop events with tolerance ``tol`` [s]: the detector of gate mode, or else the five rules
    with thresholds ``detector`` run beside the filter in monitor mode with ``options.anchor``
    (``options.buffer`` entries per landmark for ``"nearest"``). ``score_loops=False`` skips
    it (NaN columns; monitor mode then runs no detector).

    ``progress(done, total, seconds)`` is called every ``progress_seconds`` while a chunk runs
    (``done`` then counts the missions of the chunk by the fraction of their steps done, a
    float) and after every chunk.

    ``checkpoint``: a file (``.npz``) where the results so far are saved after every chunk
    (atomically: written beside it, then renamed). If it exists when the run starts, the run
    continues after its last chunk, provided it was written by a run of the same settings
    (else :class:`CheckpointError`); the final result equals that of an uninterrupted run.
    It is left in place at the end (delete it to start afresh).

    ``n_max`` is a ceiling: with ``grow`` (the default) the first chunk runs at the rung of
    :func:`jaxslam.capacity.ladder` that holds :data:`MAP_MARGIN` times the scenario's
    landmarks, each chunk at the rung the chunks before it needed, and a chunk in which a
    mission filled its map below the ceiling runs again at the next rung, so the results equal those
    at full capacity (a padded belief filters exactly as the smaller one) at the cost of the
    map actually built.

    Mission ``i`` always uses key ``fold_in(key(seed), i)``, so results do not depend on the
    chunk size or the device count. ``devices`` shards each chunk's mission axis over a mesh
    of that many devices (``None``: all); ``batch`` chooses vmap or lax.map within a device.
    """
    study, execution = _study_settings(study, execution, settings)
    seed, sim_config, n_max, options, initial_std, compass, initial_error = study[:7]
    detector, score_loops, tol = study[7:]
    memory_gb, chunk, devices, batch, grow, checkpoint, progress, progress_seconds = execution
    sim_config = sim.SimConfig() if sim_config is None else sim_config
    mesh = mission_mesh(devices)
    d = mesh.devices.size
    dtype = jnp.asarray(params.gate_prob).dtype
    itemsize = jnp.dtype(dtype).itemsize
    if chunk is None:
        chunk = chunk_size(missions, scenario, sim_config, n_max, itemsize, memory_gb * 2**30, d)
    chunk = max(d, (chunk // d) * d)
    sharding = NamedSharding(mesh, PartitionSpec("missions"))
    options = ekf.FilterOptions() if options is None else options
    if not isinstance(options, ekf.FilterOptions):
        raise TypeError(f"options must be a jaxslam.FilterOptions, got {type(options).__name__}")
    steps = sim.path_of(scenario, sim_config).control.shape[0]
    inside = progress is not None and chunk * steps >= PROGRESS_MIN_STEPS
    every = max(1, -(-steps // PROGRESS_TICKS)) if inside else 0
    static_sim, sim_levels = sim.split_noise_levels(sim_config)
    program = ChunkProgram(
        scenario,
        static_sim,
        n_max,
        options,
        batching.resolve(batch, n_max),
        mesh,
        every,
    )
    std = jnp.asarray(initial_std, dtype)
    # traced: one program for all
    start_of = (std, np.bool_(compass), np.bool_(initial_error), sim_levels)
    thresholds = None
    if options.loop_gate or score_loops:
        thresholds = loop_closure.cast_params(
            loop_closure.default_detector(dtype) if detector is None else detector, dtype
        )
    gate, monitor = (thresholds, None) if options.loop_gate else (None, thresholds)
    scalars_all: list[dict] = []
    total: Series | None = None
    start = time.perf_counter()
    compile_s = 0.0
    done = 0
    static = _static_settings(program, sim_config, compass, initial_error, score_loops, tol)
    fingerprint = _fingerprint((params, gate, monitor), std, missions, seed, chunk, static)
    local = len(mesh.local_devices)
    if checkpoint is not None and Path(checkpoint).exists():
        done, scalars, total = _load_checkpoint(Path(checkpoint), fingerprint, missions, steps)
        scalars_all.append(scalars)
    first = True
    # the first chunk starts at the rung of the scenario's landmarks with a margin for
    # clutter and tentative landmarks (one_loop: 60 landmarks, maps of up to 70)
    expected = math.ceil(MAP_MARGIN * sim.n_landmarks(scenario, sim_config))
    cap = capacity.rung_for(expected, n_max) if grow else n_max

    def at(cap):  # the chunk's program at capacity cap
        return program._replace(n_max=cap, mode=batching.resolve(batch, cap))

    while done < missions:
        n = min(chunk, missions - done)
        padded = -(-n // d) * d  # pad the last chunk to a multiple of the device count
        host_idx = np.arange(done, done + padded, dtype=np.int32)
        # Each process fills only its own devices' shards (works across hosts too).
        idx = jax.make_array_from_callback((padded,), sharding, host_idx.__getitem__)
        args = ((params, thresholds), idx, np.int32(done + n), np.int32(seed), start_of)
        if first:
            t0 = time.perf_counter()
            run_chunk.lower(*args, program=at(cap)).compile()
            compile_s = time.perf_counter() - t0
            first = False
        scans = padded * local // d if at(cap).mode == "map" else local
        listener = None
        if every:
            expected = scans * -(-steps // every)
            listener = _chunk_listener(
                progress, done, n, missions, expected, start, progress_seconds
            )
        with _TICK_LOCK:
            _TICK.update(count=0, listener=listener)
        try:
            cap, (scalars, series, detected) = _chunk_at_rung(args, n, cap, n_max, at)
        finally:
            with _TICK_LOCK:
                _TICK["listener"] = None
        scalars = {k: v[:n] for k, v in _gather(scalars).items()}
        if score_loops:
            det = _gather(detected)[:n]
            scalars.update(_score_loops(seed, host_idx[:n], scenario, sim_config, det, tol))
        else:
            scalars.update({k: np.full(n, np.nan) for k in LOOP_SCALARS})
        series = Series(*(np.asarray(s.addressable_data(0), np.float64) for s in series))
        total = (
            series
            if total is None
            else Series(*(a + b for a, b in zip(total, series, strict=True)))
        )
        scalars_all.append(scalars)
        done += n
        if checkpoint is not None and jax.process_index() == 0:
            _save_checkpoint(Path(checkpoint), fingerprint, done, scalars_all, total)
        if progress is not None:
            progress(done, missions, time.perf_counter() - start)
    missions_out = {k: np.concatenate([s[k] for s in scalars_all]) for k in SCALARS}
    path = sim.path_of(scenario, sim_config)
    return MonteCarloResult(missions_out, total, path.t[1:], time.perf_counter() - start, compile_s)


_TICK_LOCK = threading.Lock()
_TICK: dict = {"count": 0, "listener": None}


def _chunk_at_rung(args, n, cap, ceiling, at):
    """One chunk at capacity ``cap``; while one of its ``n`` missions filled its map below the
    ``ceiling``, again at the next rung. Returns (the rung it ran at, its results); ``at(cap)``
    gives :func:`run_chunk`'s program at a capacity."""
    while True:
        result = run_chunk(*args, program=at(cap))
        jax.block_until_ready(result[1])
        if cap >= ceiling or not np.any(_gather(result[0])["landmark_overflow"][:n] > 0):
            return cap, result
        cap = capacity.next_rung(cap, ceiling)
        with _TICK_LOCK:
            _TICK.update(count=0)


def _progress_tick(k) -> None:
    """Host side of the scan's progress callback: count, and tell the run's listener."""
    del k
    with _TICK_LOCK:
        _TICK["count"] += 1
        count, listener = _TICK["count"], _TICK["listener"]
    if listener is not None:
        listener(count)


def _score_loops(seed, indices, scenario, sim_config, detected, tol) -> dict[str, np.ndarray]:
    """Per mission, the detections (T,) against the simulator's true loop events. The missions
    are simulated again on the host from their keys (the program does not keep their returns,
    which the loop truth needs): the same draws, so the same truth."""
    rows = []
    for i, det in zip(indices, detected, strict=True):
        key = jax.random.fold_in(jax.random.key(int(seed)), int(i))
        mission = sim.simulate_jit(key, scenario, sim_config)
        events = sim.mission_loop_truth(mission, sim_config).events
        sc = loop_closure.score_events(
            jnp.asarray(det), jnp.asarray(mission.t), jnp.asarray(events), tol=tol
        )
        rows.append((len(events), sc.tp, sc.fp, sc.fn, sc.precision, sc.recall, sc.f1))
    cols = np.asarray(rows, np.float64).reshape(-1, len(LOOP_SCALARS))
    return {k: cols[:, j] for j, k in enumerate(LOOP_SCALARS)}


class CheckpointError(ValueError):
    """A checkpoint that cannot be resumed (other settings, or not readable)."""


def _chunk_listener(progress, done, n, missions, expected, start, every_s=2.0):
    """Turn scan ticks into ``progress`` calls with the chunk's fractional missions, at most
    one every ``every_s`` seconds."""
    last = [time.perf_counter()]

    def listener(count):
        now = time.perf_counter()
        if now - last[0] >= every_s:
            last[0] = now
            progress(done + n * min(count / max(expected, 1), 1.0), missions, now - start)

    return listener


def _static_settings(
    program: ChunkProgram, sim_config, compass, initial_error, score_loops, tol
) -> dict:
    """The settings of a run, besides its arrays, that its checkpoint's fingerprint covers
    (``sim_config`` whole, its noise levels included)."""
    # the settings as named before FilterOptions, so that older checkpoints still resume
    options = program.options
    static = dict(
        scenario=program.scenario, sim_config=sim_config, n_max=program.n_max, mode=program.mode
    )
    static["compass"] = compass
    static.update({k: getattr(options, k) for k in ("association", "anchor", "jacobians")})
    static.update({k: getattr(options, k) for k in ("max_nodes", "nav_gate_streak", "buffer")})
    static.update(initial_error=initial_error, score_loops=score_loops, tol=float(tol))
    if options.loop_gate:  # (the thresholds alone do not tell gate from monitor mode)
        static["loop_gate"] = True
    if options.model.n_bias:  # (the paper model's fingerprint stays what it was)
        static["model"] = options.model
    return static


def _fingerprint(traced, std, missions, seed, chunk, static) -> str:
    """A digest of everything that determines the results, to refuse resuming a different run."""
    h = hashlib.sha256()
    for leaf in jax.tree.leaves((traced, std)):
        a = np.asarray(leaf)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    h.update(repr((missions, seed, chunk, sorted(static.items()))).encode())
    return h.hexdigest()


def _save_checkpoint(path: Path, fingerprint: str, done: int, scalars_all, total) -> None:
    scalars = {k: np.concatenate([s[k] for s in scalars_all]) for k in SCALARS}
    arrays = {f"scalar_{k}": v for k, v in scalars.items()}
    arrays.update({f"series_{k}": v for k, v in total._asdict().items()})
    # a temporary named after this process: one a kill leaves behind is removed by a later run
    with outputs.atomic_file(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, fingerprint=np.asarray(fingerprint), done=np.asarray(done), **arrays)
        fh.flush()
        os.fsync(fh.fileno())


def _load_checkpoint(
    path: Path, fingerprint: str, missions: int, steps: int
) -> tuple[int, dict, Series]:
    """Load a checkpoint written by :func:`_save_checkpoint` (never unpickling anything) and
    check its keys, shapes and dtypes; anything else is a one-line :class:`CheckpointError`."""

    def bad(problem: str) -> CheckpointError:
        problem = " ".join(str(problem).split())
        return CheckpointError(
            f"{path}: not a valid checkpoint ({problem}); delete it to start afresh"
        )

    try:
        arrays = read_npz_arrays(path)
    except (OSError, ValueError) as exc:
        raise bad(exc) from None
    need = ["fingerprint", "done", *(f"scalar_{k}" for k in SCALARS)]
    need += [f"series_{k}" for k in Series._fields]
    missing = [k for k in need if k not in arrays]
    if missing:
        raise bad(f"missing {', '.join(missing[:3])}{', ...' if len(missing) > 3 else ''}")
    fp = arrays["fingerprint"]
    if fp.shape != () or fp.dtype.kind != "U":
        raise bad(f"'fingerprint' must be a string, got {fp.dtype} of shape {fp.shape}")
    if str(fp) != fingerprint:
        raise CheckpointError(
            f"{path}: checkpoint of a run with other settings; delete it to start afresh"
        )
    done = arrays["done"]
    if done.shape != () or done.dtype.kind not in "iu" or not 1 <= int(done) <= missions:
        raise bad(f"'done' must be an integer in [1, {missions}], got {done!r}")
    done = int(done)
    for k in SCALARS:
        a = arrays[f"scalar_{k}"]
        if a.shape != (done,) or a.dtype.kind not in "biuf":
            raise bad(f"'scalar_{k}' must be {done} numbers, got {a.dtype} of shape {a.shape}")
    for k in Series._fields:
        a = arrays[f"series_{k}"]
        if a.shape != (steps,) or a.dtype.kind != "f":
            raise bad(f"'series_{k}' must be {steps} floats, got {a.dtype} of shape {a.shape}")
    scalars = {k: arrays[f"scalar_{k}"] for k in SCALARS}
    total = Series(*(arrays[f"series_{k}"] for k in Series._fields))
    return done, scalars, total


def _gather(tree):
    """Per-mission results sharded over devices (of one or several processes) -> numpy."""
    if jax.process_count() == 1:
        return jax.tree.map(np.asarray, tree)
    from jax.experimental import multihost_utils

    return jax.tree.map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))


def init_distributed(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
) -> None:
    """Join a multi-process run with ``jax.distributed``.

    With no arguments JAX detects the cluster (SLURM, Open MPI, ...); otherwise give the
    coordinator ``host:port``, the process count and this process's id. CPU-only processes
    use gloo collectives. Call before anything touches a JAX device.
    """
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    if coordinator is None and num_processes is None and process_id is None:
        jax.distributed.initialize()
    else:
        jax.distributed.initialize(
            coordinator_address=coordinator, num_processes=num_processes, process_id=process_id
        )


# ---------------------------------------------------------------------------------------------
# Statistics (chi-square quantiles: jaxslam.stats.chi2_ppf)


def summarize(result: MonteCarloResult, quantiles=(0.05, 0.25, 0.5, 0.75, 0.95)) -> dict:
    """Means, medians, quantiles of the per-mission metrics; average NEES/NIS with their 95%
    chi-square bounds (Bar-Shalom) and the fraction of steps inside them."""
    m = result.missions
    b = len(m["ate"])
    out: dict = {
        "missions": b,
        "seconds": result.seconds,
        "compile_seconds": result.compile_seconds,
    }
    metrics = {}
    for k in SCALARS:
        v = np.asarray(m[k], float)
        if k in LOOP_SCALARS + BIAS_SCALARS and np.all(np.isnan(v)):
            continue  # loops not scored, bias state not enabled
        metrics[k] = {
            "mean": float(np.mean(v)),
            "median": float(np.median(v)),
            **{f"q{round(q * 100):02d}": float(np.quantile(v, q)) for q in quantiles},
        }
    out["metrics"] = metrics
    tp, fp, fn = (float(np.sum(m[k])) for k in ("loop_tp", "loop_fp", "loop_fn"))
    if not np.isnan(tp + fp + fn):
        # pooled over the missions (each mission's own rates are in missions.csv)
        out["loops"] = {
            "events": int(np.sum(m["loop_events"])),
            "detections": int(np.sum(m["loops_detected"])),
            "tp": int(tp),
            "fp": int(fp),
            "fn": int(fn),
            "precision": tp / (tp + fp) if tp + fp else 1.0,
            "recall": tp / (tp + fn) if tp + fn else 1.0,
            "f1": 2 * tp / (2 * tp + fp + fn) if 2 * tp + fp + fn else 1.0,
        }
    biases = bias_summary(m)
    if biases:
        out["biases"] = biases
    s = result.series
    anees, lo, hi = nees_bounds_series(result)
    out["nees"] = {
        "dof": 3,
        "average_over_time": float(np.mean(anees)),
        "bounds_95": [lo, hi],
        "fraction_inside": float(np.mean((anees >= lo) & (anees <= hi))),
        "fraction_above": float(np.mean(anees > hi)),
    }
    for name, nis, dof in (
        ("nis_sonar", s.nis_sonar, s.dof_sonar),
        ("nis_nav", s.nis_nav, s.dof_nav),
        ("nis_compass", s.nis_compass, s.dof_compass),
        ("nis_dvl", s.nis_dvl, s.dof_dvl),
    ):
        per_dof, bounds = nis_per_dof(float(np.sum(nis)), float(np.sum(dof)))
        out[name] = {
            "per_dof_overall": per_dof,
            "bounds_95_overall": bounds,
            "steps_with_updates": int(np.sum(dof > 0)),
        }
    return out


def bias_summary(missions: dict) -> dict:
    """Per enabled bias state, pooled over the missions: the RMS of the final error against the
    truth, the mean predicted std, and the fraction of missions whose error is within 2 of its
    predicted sigmas (about 0.95 for a consistent filter)."""
    out = {}
    for name in BIAS_STATES:
        err = np.asarray(missions.get(f"{name}_err", []), float)
        std = np.asarray(missions.get(f"{name}_std", []), float)
        if not err.size or np.all(np.isnan(err)):
            continue
        out[name] = {
            "rms_error": float(np.sqrt(np.mean(err**2))),
            "mean_abs_error": float(np.mean(np.abs(err))),
            "mean_std": float(np.mean(std)),
            "fraction_within_2sigma": float(np.mean(np.abs(err) <= 2 * std)),
        }
    return out


def nis_per_dof(total_nis: float, total_dof: float) -> tuple[float, list]:
    """NIS summed over a run per degree of freedom, and the 95 % chi-square interval of that
    ratio for a consistent filter (``[None, None]`` without any dof)."""
    per_dof = total_nis / max(total_dof, 1.0)
    if not total_dof:
        return per_dof, [None, None]
    return per_dof, [chi2_ppf(0.025, total_dof) / total_dof, chi2_ppf(0.975, total_dof) / total_dof]


def nees_bounds_series(result: MonteCarloResult) -> tuple[np.ndarray, float, float]:
    """The ANEES per step and its two-sided 95 % chi-square bounds for the missions run."""
    b = len(result.missions["ate"])
    anees = result.series.nees / result.series.count
    return anees, chi2_ppf(0.025, 3 * b) / b, chi2_ppf(0.975, 3 * b) / b
