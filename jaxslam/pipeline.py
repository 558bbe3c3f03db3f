"""The pipeline: simulate, grid, filter and detect, the steps every front end calls.

- :func:`simulate_and_filter`: missions ``fold_in(key(seed), i)`` simulated and filtered in
  one batched call (the tuner, the experiments);
- :func:`run_logs`: mission logs gridded, padded and filtered in one batched call, with their
  dead-reckoning twins (``jaxslam run``);
- :func:`detect_loops`: the five-rule loop detector over one log's filter outputs;
- :func:`analyse`: everything ``jaxslam run`` writes about one log (trajectory with the
  initial state used, map, associations, loops, consistency, scores) as a :class:`RunResult`,
  which the writers (:mod:`jaxslam.writers`) only write.

The command line, the Monte-Carlo driver, the tuner and the experiments compose these; the
layers below (simulator, gridder, filter, detector) do not import this module. The library
functions take the typed :class:`jaxslam.config.Config`, never a raw dict.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam import grid, runner, sim, smoother
from jaxslam.config import Config
from jaxslam.contracts import Assoc, StepOutputs
from jaxslam.ekf import Belief, init_belief, is_tentative, no_sonar
from jaxslam.logs import MissionLog
from jaxslam.smoother import Smoothed


def mission_to_log(
    mission: sim.SimMission, scenario: str, seed: int, config: sim.SimConfig | None = None
) -> MissionLog:
    """A simulated mission as a mission log (sensor files plus truth), on the same grid: its
    position fixes (if any) as ``fixes``; in realistic mode the true sensor errors as
    ``groundtruth`` columns (:data:`jaxslam.logs.BIAS_TRUTH`, each row the error in effect
    during the step that ends there; row 0 that of the first step; ``dvl_scale`` is the
    filter's ``s``: the DVL reads ``(1 + s) v``)."""
    config = sim.SimConfig() if config is None else config
    inp = jax.tree.map(np.asarray, mission.inputs)
    t = np.asarray(mission.t, np.float64)
    t_imu = t - config.dt
    pose0 = np.asarray(mission.initial_pose, np.float64)
    truth = np.concatenate([pose0[None], np.asarray(mission.true_pose, np.float64)])
    t_truth = np.concatenate([[0.0], t])
    c = inp.compass_count > 0
    d = inp.dvl_count > 0
    k, j = np.nonzero(inp.sonar_valid)
    lt = sim.mission_loop_truth(mission, config)
    lms = np.asarray(mission.landmarks, np.float64)
    meta = {
        "name": f"{scenario}_seed{seed}" + ("_realistic" if config.realistic else ""),
        "initial_pose": pose0[:3].tolist(),
        "initial_velocity": pose0[3:5].tolist(),
        "initial_pose_std": [0.1, 0.1, math.radians(1.0)],
        "source": "jaxslam simulate",
        "scenario": scenario,
        "seed": seed,
        "sensors": {
            "sonar_fov_deg": config.sonar_fov_deg,
            "sonar_min_range": config.sonar_min_range,
            "sonar_max_range": config.sonar_max_range,
            "compass_rate": config.compass_rate,
            "dvl_rate": config.dvl_rate,
            "imu_rate": 1.0 / config.dt,
        },
        "simulator": dataclasses.asdict(config),
    }
    return MissionLog(
        name=meta["name"],
        meta=meta,
        initial_pose=pose0[:3],
        imu={
            "t": t_imu,
            "ax": inp.control[:, 0].astype(np.float64),
            "ay": inp.control[:, 1].astype(np.float64),
            "wz": inp.control[:, 2].astype(np.float64),
        },
        compass={"t": t[c], "heading": inp.compass[c].astype(np.float64)},
        dvl={"t": t[d], "vx": inp.dvl[d, 0].astype(np.float64), "vy": inp.dvl[d, 1]},
        sonar={
            "t": t[k],
            "range": inp.sonar[k, j, 0].astype(np.float64),
            "bearing": inp.sonar[k, j, 1].astype(np.float64),
            "landmark_id": inp.sonar_id[k, j].astype(np.int64),
        },
        groundtruth={
            "t": t_truth,
            "x": truth[:, 0],
            "y": truth[:, 1],
            "heading": truth[:, 2],
            "vx": truth[:, 3],
            "vy": truth[:, 4],
            **(_bias_truth(mission) if config.realistic else {}),
        },
        landmarks={"id": np.arange(lms.shape[0], dtype=np.int64), "x": lms[:, 0], "y": lms[:, 1]},
        loops_gt={"start": lt.events[:, 0], "end": lt.events[:, 1]},
        fixes=_fixes_table(t, inp),
    )


def _bias_truth(mission: sim.SimMission) -> dict:
    """The true sensor errors per row of groundtruth.csv (the initial row: step 1's)."""
    n = np.asarray(mission.t).shape[0]

    def rows(a):
        a = np.asarray(a, np.float64)
        return np.concatenate([a[:1], a])

    return {
        "gyro_bias": rows(mission.gyro_bias),
        "compass_bias": rows(mission.compass_bias),
        "dvl_scale": np.full(n + 1, float(mission.dvl_scale) - 1.0),
    }


def _fixes_table(t: np.ndarray, inp) -> dict | None:
    """fixes.csv of a simulated mission (None when it has no fix)."""
    f = inp.fix_count > 0
    if not f.any():
        return None
    # the simulator's fixes are single (fix_interval >= dt): one row per step with a fix
    return {
        "t": t[f],
        "x": inp.fix[f, 0].astype(np.float64),
        "y": inp.fix[f, 1].astype(np.float64),
        "std": inp.fix_std[f].astype(np.float64),
    }


# ---------------------------------------------------------------------------------------------
# simulated missions


def mission_keys(seed: int, indices) -> jax.Array:
    """The PRNG keys of missions ``indices``: mission ``i`` uses ``fold_in(key(seed), i)``,
    whatever the batching."""
    return jax.vmap(lambda i: jax.random.fold_in(jax.random.key(seed), i))(jnp.asarray(indices))


def simulate_and_filter(
    cfg: Config,
    scenario: str,
    indices,
    seed: int,
    *,
    n_max: int,
    sim_config: sim.SimConfig | None = None,
    batch: str = "auto",
):
    """Missions ``indices`` of ``scenario`` (keys :func:`mission_keys`) simulated with
    ``sim_config`` (default ``cfg.sim``) and filtered in one batched run (its capacity
    following the maps, ``n_max`` the ceiling: :func:`jaxslam.runner.run_segments`), each
    from its true initial pose with ``cfg.filter.initial_std``; returns ``(missions, final beliefs,
    outputs)``, each with a leading mission axis."""
    dtype = cfg.dtype
    sim_config = cfg.sim if sim_config is None else sim_config
    missions = sim.simulate_batch(mission_keys(seed, indices), scenario, sim_config)
    std = jnp.asarray(cfg.filter.initial_std, dtype)
    params, options = cfg.filter_params(dtype), cfg.options()
    model = dict(model=options.model, noise=params.noise)
    b0 = jax.vmap(lambda p: init_belief(p, std, n_max, dtype=dtype, **model))(missions.initial_pose)
    steps = missions.inputs.dt.shape[1]
    final, out = runner.run_segments(
        params, b0, missions.inputs, options, batch, runner.segment_length(steps)
    )
    return missions, final, out


# ---------------------------------------------------------------------------------------------
# mission logs


class LogResult(NamedTuple):
    """One log's run: the log, its grid, the filter's outputs and the initial state used."""

    log: MissionLog
    info: grid.GridInfo
    steps: int  # grid steps of this log (before padding)
    outputs: StepOutputs  # numpy, (steps, ...)
    final: Belief  # numpy, unbatched
    dead_reckoning: StepOutputs  # the same filter without sonar
    run_time: float  # seconds for the whole batch (shared)
    initial_pose: np.ndarray  # (5,) the state the filter started from
    initial_std: np.ndarray  # (5,) ... and its standard deviations
    smoothed: Smoothed | None = None  # numpy (steps, ...): run_logs(..., smooth=True)


def initial_state(log: MissionLog, cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """The filter's initial state of ``log`` and its standard deviations: the log's initial
    pose (and velocity, if given), ``cfg.filter.initial_std`` unless the log gives its own
    pose sigmas."""
    pose = np.zeros(5)
    pose[:3] = log.initial_pose
    velocity = log.meta.get("initial_velocity")
    if velocity is not None:
        pose[3:5] = velocity
    std = np.asarray(cfg.filter.initial_std, float)
    if "initial_pose_std" in log.meta:
        std[:3] = log.meta["initial_pose_std"]
    return pose, std


def run_logs(
    logs: list[MissionLog],
    cfg: Config,
    batch: str = "auto",
    progress=None,
    segment: int | None = None,
    smooth: bool = False,
) -> list[LogResult]:
    """Filter every log in one batched, compiled call (``batch``: see :mod:`jaxslam.batching`),
    then its dead-reckoning twin (the same filter without sonar) in another; with ``smooth``,
    each log's smoothed track too (:func:`jaxslam.smoother.smooth`, all logs in one call).

    The time axis runs in segments of ``segment`` steps (default
    :func:`jaxslam.runner.segment_length`; the results are the same for any length);
    ``progress`` (a :class:`jaxslam.progress.Progress`, or None) is told the steps done after
    each."""
    f = cfg.filter
    dtype = cfg.dtype
    if dtype == jnp.float64 and not jax.config.read("jax_enable_x64"):
        raise RuntimeError(
            "float64 requested but JAX x64 is off: call jax.config.update('jax_enable_x64', True)"
        )
    gridded = [grid.grid_log(log, dt=f.dt, m_max=f.m_max) for log in logs]
    steps = max(inp.dt.shape[0] for inp, _ in gridded)
    segment = runner.segment_length(steps) if segment is None else int(segment)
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

    params, options = cfg.filter_params(dtype), cfg.options()
    model = dict(model=options.model, noise=params.noise)

    def beliefs(n_max):
        b = [init_belief(*s, n_max=n_max, dtype=dtype, **model) for s in states]
        return jax.tree.map(lambda *a: jnp.stack(a), *b)

    if progress is not None:
        progress.total = float(steps)
    start = time.perf_counter()
    final, out = runner.run_segments(
        params, beliefs(f.n_max), inputs, options, batch, segment, progress
    )
    jax.block_until_ready(final)
    elapsed = time.perf_counter() - start
    if progress is not None:
        progress.phase("dead reckoning")
    # Dead reckoning: the same filter without sonar. Landmark slots never open then, so one
    # slot and no sonar slots give exactly the same pose track at a fraction of the cost; in
    # the same segments as the SLAM run, so that logs of any length and any number of sonar
    # slots share one compiled program.
    _, dr = runner.run_segments(
        params,
        beliefs(1),
        no_sonar(inputs, keep_slots=False),
        options.dead_reckoning(),
        batch,
        segment,
        grow=False,
    )
    smoothed = None
    if smooth:
        if progress is not None:
            progress.phase("smoothing")
        smoothed = _smooth_batch(params, inputs, out, options)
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
                initial_pose=states[i][0],
                initial_std=states[i][1],
                smoothed=None
                if smoothed is None
                else jax.tree.map(lambda a, i=i, n=n: a[i, :n], smoothed),
            )
        )
    return results


def _smooth_batch(params, inputs, out, options) -> Smoothed:
    """The smoothed tracks of a batch of logs (numpy, leading log axis)."""
    run = jax.vmap(smoother.smooth, in_axes=(None, 0, 0, None))
    return jax.tree.map(np.asarray, run(params, inputs, out, options))


# ---------------------------------------------------------------------------------------------
# loops


class Loops(NamedTuple):
    """The loop detector's result on one log."""

    table: dict  # loops.csv columns, in log time; landmarks by their unique number
    report: dict  # report.json "loops"
    landmark_xy: np.ndarray | None  # final map position of the landmark defining each loop


def detect_loops(result: LogResult, cfg: Config) -> Loops:
    """The five-rule detector over this log's filter outputs, scored against the log's true
    loop events when it has them."""
    from jaxslam import loop_closure

    info, o, fin = result.info, result.outputs, result.final
    d = cfg.detector
    inputs = jax.tree.map(jnp.asarray, loop_closure.inputs_from_outputs(o))
    det = loop_closure.detect(
        cfg.detector_params(o.pose.dtype),
        inputs,
        n_max=int(fin.active.shape[0]),
        anchor=d.anchor,
        buffer=d.buffer,
    )
    table = loop_closure.detections_table(det)
    offset = float(info.t[0]) - float(o.t[0]) if result.steps else 0.0  # filter t -> log t
    table["t"] = table["t"] + offset
    table["loop_start_t"] = table["loop_start_t"] + offset
    landmarks = fin.mean[fin.nav_dim :].reshape(-1, 2)
    loop_xy = landmarks[table["landmark"]].astype(float) if len(table["t"]) else None
    # map.csv and associations.csv name landmarks by their unique number, not their slot
    table["landmark"] = o.assoc_uid[table["step"], table["return_index"]]
    report = {
        "detections": int(len(table["t"])),
        "anchor": d.anchor,
        "settings": {k: getattr(d, k) for k in ("dt1", "dt2", "dt3", "dist", "dist_fraction")},
    }
    gt = result.log.loops_gt
    if gt is not None:
        events = np.stack([gt["start"], gt["end"]], axis=1).reshape(-1, 2)
        score = loop_closure.score_events(
            jnp.asarray(table["t"] >= -np.inf),
            jnp.asarray(table["t"]),
            jnp.asarray(events),
            tol=d.tol,
        )
        report["score"] = {k: float(v) for k, v in score._asdict().items()}
        report["true_events"] = int(len(events))
    return Loops(table, report, loop_xy)


# ---------------------------------------------------------------------------------------------
# one log's result


def nis_consistency(o: StepOutputs) -> dict:
    """Per sensor, the innovations' NIS per degree of freedom over the run, with the 95 %
    chi-square interval a consistent filter would give: far outside it, the noise settings do
    not describe the sensor (too small above, too large below)."""
    from jaxslam.montecarlo import nis_per_dof

    out = {}
    for name, nis, dof in (
        ("compass", o.nis_compass, o.dof_compass),
        ("dvl", o.nis_dvl, o.dof_dvl),
        ("sonar", o.nis_sonar, o.dof_sonar),
        ("fixes", o.nis_fix, o.dof_fix),
    ):
        d = float(np.sum(dof))
        if d == 0:
            continue
        total = float(np.sum(np.where(np.asarray(dof) > 0, nis, 0.0)))
        per_dof, bounds = nis_per_dof(total, d)
        out[name] = {"nis_per_dof": per_dof, "dof": int(d), "bounds_95": bounds}
    return out


@dataclasses.dataclass(frozen=True)
class RunResult:
    """Everything ``jaxslam run`` writes about one log (numpy; the writers only write it)."""

    log: MissionLog  # truth rows with non-finite values left out
    t: np.ndarray  # (T + 1,) log time of the initial state and of every step
    pose: np.ndarray  # (T + 1, 5) the initial state used, then the filter's estimate
    pose_cov: np.ndarray  # (T + 1, 5, 5)
    dr_pose: np.ndarray  # (T + 1, 5) dead reckoning (the same filter without sonar)
    landmark_uid: np.ndarray  # (K,) the map's landmarks (active slots)
    landmark_xy: np.ndarray  # (K, 2)
    landmark_cov: np.ndarray  # (K, 2, 2)
    observations: np.ndarray  # (K,)
    landmark_label: np.ndarray  # (K,) the log's landmark_id that started it (-1: none)
    tentative: np.ndarray  # (K,) seen once, still inside the tentative window
    bias_names: tuple[str, ...]  # the bias states of the config's model (state order)
    bias: np.ndarray  # (T + 1, B) their initial value (0), then the filter's estimate
    bias_std: np.ndarray  # (T + 1, B) ... and its standard deviation
    loops: Loops
    association_status: np.ndarray  # (returns,) one word per row of sonar.csv
    association_map_id: np.ndarray  # (returns,) -1 unless fused or new
    report: dict  # report.json without provenance and output notes
    nonfinite: dict  # report.json "nonfinite_outputs" of the estimates (the figure's: writer)
    title: str  # of the figure
    smoothed_pose: np.ndarray | None = None  # (T + 1, 5) the initial state, then smoothed
    smoothed_cov: np.ndarray | None = None  # (T + 1, 5, 5)


def _associations(result: LogResult) -> tuple[np.ndarray, np.ndarray]:
    """One status word and map id per sonar return of the log, in file order."""
    log, info, o = result.log, result.info, result.outputs
    kinds = {int(k): k.name.lower() for k in Assoc}
    n_sonar = 0 if log.sonar is None else len(log.sonar["t"])
    status = np.full(n_sonar, "invalid", dtype=object)
    map_id = np.full(n_sonar, -1, np.int64)
    steps_, slots = np.nonzero(info.sonar_row[: result.steps] >= 0)
    rows = info.sonar_row[steps_, slots]
    kind = o.assoc_kind[steps_, slots]
    status[rows] = [kinds[int(k)] for k in kind]
    map_id[rows] = o.assoc_uid[steps_, slots]  # the filter leaves -1 unless fused or new
    status[info.sonar_dropped_rows] = "overflow"
    status[info.sonar_early_rows] = "before_imu"  # more than one step before the first IMU
    return status, map_id


@np.errstate(over="ignore", invalid="ignore")  # non-finite results: see nonfinite_outputs
def analyse(result: LogResult, cfg: Config) -> RunResult:
    """One log's outputs: trajectory from the initial state used, map, associations, loops
    (:func:`detect_loops`), the report (counts, consistency, scores against the truth)."""
    from jaxslam import metrics

    log, info, o, fin = result.log, result.info, result.outputs, result.final
    t = np.concatenate([[info.t0], info.t])
    pose0, std0 = result.initial_pose, result.initial_std
    pose = np.concatenate([pose0[None], o.pose.astype(float)])
    pose_cov = np.concatenate([np.diag(std0 * std0)[None], o.pose_cov.astype(float)])
    dr_pose = np.concatenate([pose0[None], result.dead_reckoning.pose.astype(float)])
    model = cfg.options().model  # the bias states follow the pose, then the landmarks
    active = np.flatnonzero(fin.active)
    lm_xy = fin.mean[fin.nav_dim :].reshape(-1, 2)[active].astype(float)
    idx = fin.nav_dim + 2 * active[:, None] + np.arange(2)[None, :]
    lm_cov = fin.cov[idx[:, :, None], idx[:, None, :]].astype(float)
    observations = fin.obs_count[active].astype(int)
    lm_label = grid.original_ids(info, fin.label[active])
    tentative = is_tentative(
        np.asarray(fin.active)[active], observations, cfg.association.tentative_window
    )
    loops = detect_loops(result, cfg)
    status, map_id = _associations(result)
    c = fin.counts
    report = {
        "log": log.name,
        "steps": int(result.steps),
        "dt": float(info.t[1] - info.t[0]) if result.steps > 1 else None,
        "duration_s": float(info.t[result.steps - 1] - info.t0),
        "association": cfg.association.method,
        "landmarks": int(len(active)),
        "tentative_landmarks": int(tentative.sum()),  # of those: seen once, not yet confirmed
        "counts": {k: int(getattr(c, k)) for k in c._fields},
        "overflows": {
            "landmarks": int(c.landmark_overflow),
            "returns": int(c.return_overflow),
        },
        "rejected_readings": {
            "sonar_rejected": int(c.rejected),
            "invalid_in_filter": int(c.invalid),  # non-finite or non-positive range
            "nonfinite_in_log": info.nonfinite,
        },
        "loops": loops.report,
        "status": int(fin.status),
        "run_time_s": result.run_time,
        "run_time_note": "one batched call for all logs of this run, compilation included",
        "n_max": int(fin.active.shape[0]),
        "m_max": int(o.assoc_kind.shape[1]),
        "grid": {"t0": info.t0, "outside_imu": info.outside_imu, **_imu_gap(log.imu["t"])},
    }
    report["consistency"] = nis_consistency(o)
    bias, bias_std = _bias_track(o, model, cfg)
    # Truth rows with a non-finite value cannot be scored: they are left out and counted.
    gt, lm_truth, nonfinite_truth = _finite_truth(log)
    if nonfinite_truth:
        report["truth_nonfinite_rows"] = nonfinite_truth
        log = dataclasses.replace(log, groundtruth=gt, landmarks=lm_truth)
    if log.groundtruth is not None:
        # Step 0 is the given initial pose (zero covariance): score the filtered steps only.
        report["slam"] = metrics.evaluate(
            info.t[: result.steps], o.pose, o.pose_cov, log.groundtruth
        )
        dr = result.dead_reckoning
        report["dead_reckoning"] = metrics.evaluate(
            info.t[: result.steps], dr.pose, dr.pose_cov, log.groundtruth
        )
        if not report["slam"]:
            report["truth_note"] = (
                "groundtruth.csv does not overlap the log's time span: no ATE/NEES computed"
            )
        if result.smoothed is not None and report["slam"]:
            sm = result.smoothed
            report["smoothed"] = metrics.evaluate(
                info.t[: result.steps], sm.mean[:, :5], sm.cov[:, :5, :5], log.groundtruth
            )
    if log.landmarks is not None:
        report["map"] = metrics.map_error(lm_xy, lm_label, log.landmarks)
    if model.n_bias:
        report["biases"] = final_biases(
            model.biases,
            t[result.steps],
            bias[result.steps],
            bias_std[result.steps],
            log.groundtruth,
        )
    # what made this output: the resolved config (every section, defaults filled)
    report["config"] = cfg.to_dict()
    return RunResult(
        log=log,
        t=t,
        pose=pose,
        pose_cov=pose_cov,
        dr_pose=dr_pose,
        landmark_uid=fin.uid[active],
        landmark_xy=lm_xy,
        landmark_cov=lm_cov,
        observations=observations,
        landmark_label=lm_label,
        tentative=tentative,
        bias_names=model.biases,
        bias=bias,
        bias_std=bias_std,
        loops=loops,
        association_status=status,
        association_map_id=map_id,
        report=report,
        nonfinite=nonfinite_outputs(pose, pose_cov, dr_pose, lm_xy, lm_cov, bias, bias_std),
        title=f"{log.name}: EKF-SLAM ({cfg.association.method} association)",
        **_smoothed_track(result, pose0, std0),
    )


def _smoothed_track(result: LogResult, pose0, std0) -> dict:
    """RunResult's smoothed_pose and smoothed_cov (with the initial state first), if any."""
    if result.smoothed is None:
        return {}
    sm = result.smoothed
    return {
        "smoothed_pose": np.concatenate([pose0[None], sm.mean[:, :5].astype(float)]),
        "smoothed_cov": np.concatenate(
            [np.diag(std0 * std0)[None], sm.cov[:, :5, :5].astype(float)]
        ),
    }


def _bias_track(o: StepOutputs, model, cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """The bias states over the run, ``(T + 1, B)`` estimates and standard deviations: first
    the initial belief's (0, the noise section's ``<name>_std``), then the filter's."""
    std0 = np.array([getattr(cfg.noise, f"{name}_std") for name in model.biases], float)
    n, b = len(o.pose), model.n_bias
    steps = np.asarray(o.bias, float).reshape(n, b)
    cov = np.asarray(o.bias_cov, float).reshape(n, b, b)
    std = np.sqrt(np.maximum(np.diagonal(cov, axis1=1, axis2=2), 0.0))
    return np.concatenate([np.zeros((1, b)), steps]), np.concatenate([std0[None], std])


def final_biases(names, t: float, estimate, std, groundtruth: dict | None) -> dict:
    """report.json ``biases``: each bias state's final estimate (at log time ``t``) and its
    standard deviation, and, where the log's groundtruth.csv holds its true value (a simulated
    log), the truth at ``t`` (interpolated) and the error ``estimate - truth``."""
    out = {}
    for j, name in enumerate(names):
        entry = {"estimate": float(estimate[j]), "std": float(std[j])}
        if groundtruth is not None and name in groundtruth and len(groundtruth[name]):
            truth = float(np.interp(t, groundtruth["t"], groundtruth[name]))
            entry.update(true=truth, error=float(estimate[j]) - truth)
        out[name] = entry
    return out


def nonfinite_outputs(pose, pose_cov, dr_pose, lm_xy, lm_cov, bias=None, bias_std=None) -> dict:
    """Which outputs hold NaN/inf (report.json ``nonfinite_outputs``): steps or landmarks per
    file, and the first step of the trajectory that is not finite."""
    out = {}
    steps = ~np.all(np.isfinite(pose), axis=1)
    checks = []
    if bias is not None and bias.shape[1]:
        checks.append(("biases.csv", ~np.all(np.isfinite(bias) & np.isfinite(bias_std), axis=1)))
    for key, bad in (
        ("trajectory.tum", steps),
        ("trajectory_cov.csv", ~np.all(np.isfinite(pose_cov.reshape(len(pose_cov), -1)), axis=1)),
        ("dead_reckoning", ~np.all(np.isfinite(dr_pose), axis=1)),
        ("map.csv", ~(np.all(np.isfinite(lm_xy), axis=1) & np.all(np.isfinite(lm_cov), (1, 2)))),
        *checks,
    ):
        if bad.any():
            out[key] = int(bad.sum())
    if steps.any():
        out["first_step"] = int(np.argmax(steps))  # row of trajectory.tum (0: the initial pose)
    return out


def _imu_gap(t: np.ndarray) -> dict:
    """The longest interval between IMU samples and where it starts (report.json "grid")."""
    if len(t) < 2:
        return {"imu_max_gap_s": 0.0, "imu_gap_at": float(t[0])}
    i = int(np.argmax(np.diff(t)))
    return {"imu_max_gap_s": float(t[i + 1] - t[i]), "imu_gap_at": float(t[i])}


def _finite_truth(log):
    """groundtruth and landmarks tables without rows holding NaN/inf (they cannot be scored),
    and the number of rows left out per file."""
    out, counts = [], {}
    for fname, table, cols in (
        ("groundtruth.csv", log.groundtruth, ("t", "x", "y", "heading")),
        ("landmarks.csv", log.landmarks, ("x", "y")),
    ):
        if table is not None:
            ok = np.all([np.isfinite(table[c]) for c in cols], axis=0)
            if not ok.all():
                counts[fname] = int(np.sum(~ok))
                table = {k: v[ok] for k, v in table.items()}
        out.append(table)
    return out[0], out[1], counts


# ---------------------------------------------------------------------------------------------
# what a user should know about a run

_GAP_STEPS = 10  # an IMU gap longer than this many grid steps is warned about


# A sensor whose innovations average more than this factor (or less than its inverse) of what
# the noise model predicts, per degree of freedom, gets a warning: its sigma is off by sqrt.
NIS_WARN_FACTOR = 2.0
_NIS_SETTINGS = {
    "compass": "noise.compass_std or heading_process_std",
    "dvl": "noise.dvl_std or velocity_process_std",
    "sonar": "noise.range_std / bearing_std",
    "fixes": "the std column of fixes.csv",
}


def run_warnings(report: dict) -> list[str]:
    """One line per problem of a run worth a warning, from its report (map full, returns
    dropped, failed updates, inconsistent noise settings, gaps, non-finite results...)."""
    return [
        *_count_warnings(report),
        *_consistency_warnings(report),
        *_input_warnings(report),
        *_output_warnings(report.get("nonfinite_outputs", {})),
    ]


def _count_warnings(report: dict) -> list[str]:
    c = report["counts"]
    out = []
    if c["landmark_overflow"]:
        out.append(
            f"{c['landmark_overflow']} returns could not start a landmark: the map is full "
            f"(n_max = {report['n_max']}); raise filter.n_max"
        )
    if c["return_overflow"]:
        out.append(
            f"{c['return_overflow']} returns did not fit into m_max = {report['m_max']} slots "
            "per step; raise filter.m_max"
        )
    if c["failed_updates"]:
        out.append(f"{c['failed_updates']} updates failed (not positive definite) and were skipped")
    if c.get("nav_rejected"):
        out.append(
            f"{c['nav_rejected']} compass/DVL readings were rejected as outliers "
            "(association.nav_gate_prob; 1 switches the gate off)"
        )
    return out


def _consistency_warnings(report: dict) -> list[str]:
    out = []
    for sensor, v in report.get("consistency", {}).items():
        r = v["nis_per_dof"]
        if not (1 / NIS_WARN_FACTOR <= r <= NIS_WARN_FACTOR):
            lo, hi = v["bounds_95"]
            word = "larger" if r > 1 else "smaller"
            out.append(
                f"{sensor}: innovations {math.sqrt(r):.2g}x {word} than the noise model predicts "
                f"(NIS per dof {r:.3g}, 95% bounds {lo:.3g}-{hi:.3g} over {v['dof']} dof): "
                f"adjust {_NIS_SETTINGS[sensor]}, or fit them with jaxslam fit-noise"
            )
    return out


def _input_warnings(report: dict) -> list[str]:
    out = []
    bad = (
        sum(report["rejected_readings"]["nonfinite_in_log"].values()) + report["counts"]["invalid"]
    )
    if bad:
        out.append(f"{bad} non-finite or invalid readings were skipped")
    for sensor, n in report["grid"]["outside_imu"].items():
        skipped = n.get("skipped", 0)
        early = f" ({skipped} of them more than one step earlier: skipped)" if skipped else ""
        out.append(
            f"{sensor}: {n['before']} readings before the first IMU sample{early}, the others "
            f"applied at the first step, and {n['after']} after the last (the last control is "
            "held)"
        )
    gap = report["grid"].get("imu_max_gap_s", 0.0)
    if report["dt"] is not None and gap > _GAP_STEPS * report["dt"]:
        out.append(
            f"imu.csv: {gap:g} s without an IMU sample after t = {report['grid']['imu_gap_at']!r} "
            "(the last control is held through the gap)"
        )
    for fname, k in report.get("truth_nonfinite_rows", {}).items():
        out.append(f"{fname}: {k} rows with a non-finite value were left out of the scoring")
    if report["dt"] is not None and report["dt"] > 1.0:
        out.append(f"the grid step is {report['dt']:g} s: are the time stamps in seconds?")
    if report.get("truth_note"):
        out.append(report["truth_note"])
    return out


def _output_warnings(bad_out: dict) -> list[str]:
    out = []
    files = {k: v for k, v in bad_out.items() if isinstance(v, int) and k != "first_step"}
    if files:
        where = ", ".join(f"{k} ({v})" for k, v in files.items())
        first = bad_out.get("first_step")
        since = f", from trajectory row {first}" if first is not None else ""
        out.append(f"non-finite results (steps or landmarks) in {where}{since}")
    if bad_out.get("report.json"):
        keys = ", ".join(bad_out["report.json"])
        out.append(f"report.json: non-finite {keys} written as null")
    if "figure.png" in bad_out:
        out.append(f"figure.png: {bad_out['figure.png']}")
    return out
