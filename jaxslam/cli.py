"""Command line: ``jaxslam simulate``, ``convert``, ``run``, ``montecarlo`` and ``bench``, plus
the commands of installed plugins (``tune`` and ``fit-noise`` from ``tuning``).

Bad input ends with one line on stderr (``jaxslam: error: ...``) and exit status 2; output
directories are written to a temporary sibling and renamed into place, so a failed run never
leaves a half-written result (see :mod:`jaxslam.outputs`: locations checked before any work,
only a command's own earlier outputs replaced, Ctrl-C and SIGTERM end it with one line).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import hashlib
import json
import logging
import math
import re
import sys
import textwrap
from contextlib import contextmanager
from functools import partial
from pathlib import Path

import jax
import numpy as np

from jaxslam import config as config_mod
from jaxslam import outputs
from jaxslam.argtypes import SEED, HelpFormatter, Parser, count, finite_float
from jaxslam.contracts import Assoc
from jaxslam.io import LogFormatError

# `jaxslam run` exit status when sonar returns were lost because the map was full (all
# filter.n_max landmark slots used): the outputs are written, but the result is incomplete.
EXIT_MAP_FULL = 3

_EPILOG_EXIT = (
    textwrap.fill(
        "exit status: 0 done; 2 bad input (one line on stderr, nothing written); "
        f"{EXIT_MAP_FULL} done, all outputs written, but returns were lost because the map was "
        "full (all filter.n_max slots used; 'map_full' in associations.csv): raise filter.n_max",
        78,
    )
    + "\n\n"
)

_EPILOG_CONFIG = (
    "CONFIG is a JSON file; these are the defaults (SI units, radians; process sigmas per "
    "sqrt(s)); a 'sim' section takes the simulator settings:\n"
) + json.dumps({k: v for k, v in config_mod.DEFAULTS.items() if k != "sim"}, indent=1)


class CliError(Exception):
    pass


# Warnings go through logging to stderr (stdout carries the results, and can be piped).
logger = logging.getLogger("jaxslam")


class _StderrHandler(logging.Handler):
    """Writes to the sys.stderr of the moment (not the one at set-up)."""

    def emit(self, record):
        try:
            text = f"jaxslam: {record.levelname.lower()}: {record.getMessage()}"
            print(text, file=sys.stderr, flush=True)
        except Exception:  # noqa: BLE001 - logging must not fail the command
            self.handleError(record)


def _setup_logging() -> None:
    if not any(isinstance(h, _StderrHandler) for h in logger.handlers):
        logger.addHandler(_StderrHandler())
        logger.setLevel(logging.INFO)
        logger.propagate = False


_SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]*")


def _add_convert(sub) -> None:
    cv = sub.add_parser(
        "convert", help="convert a real dataset to a mission log", formatter_class=HelpFormatter
    )
    kinds = cv.add_subparsers(dest="dataset", required=True)
    fmt = HelpFormatter
    m = kinds.add_parser("mrclam", help="a UTIAS MRCLAM robot", formatter_class=fmt)
    m.add_argument("dataset_dir", metavar="DATASET_DIR", help="folder of RobotN_*.dat files")
    m.add_argument("--robot", type=count(1), required=True, help="robot number N")
    m.add_argument("--out", required=True, help="mission log directory to write")
    m.add_argument(
        "--accel",
        default="difference",
        choices=("difference", "zero"),
        help="IMU surge acceleration: forward difference of the odometry speed, or zero",
    )
    m.add_argument(
        "--r-gt",
        type=finite_float(0, lo_open=True),
        default=None,
        help="loop truth radius [m] (auto)",
    )
    m.add_argument(
        "--l-min",
        type=finite_float(0, lo_open=True),
        default=None,
        help="loop truth path length [m] (auto)",
    )
    m.set_defaults(func=cmd_convert)
    s = kinds.add_parser("stpere", help="the Sant Pere Pescador marina logs", formatter_class=fmt)
    s.add_argument("log_dir", metavar="LOG_DIR_IN", help="folder of *_DVL/_MTI/_DGPS.log")
    s.add_argument("--out", required=True, help="mission log directory to write")
    s.add_argument("--prefix", default=None, help="file prefix when the folder holds several")
    s.add_argument(
        "--mti-yaw-offset", type=finite_float(), default=-86.0, help="heading = yaw + this [deg]"
    )
    s.add_argument("--dvl-yaw", type=finite_float(), default=60.0, help="DVL mounting yaw [deg]")
    s.add_argument("--dvl-roll", type=finite_float(), default=180.0, help="DVL mounting roll [deg]")
    s.set_defaults(func=cmd_convert)


# Longest output folder name (bytes): its temporary siblings '.NAME.XXXXXXXX' and
# '.NAME.old.PID' must stay under the file system's 255-byte limit on one name.
MAX_NAME = 200


def safe_name(name: str, fallback: str) -> str:
    """A folder name that stays inside the output directory (``fallback`` if ``name`` is not)
    and is at most :data:`MAX_NAME` characters (a longer one is cut, with a digest of the
    whole name appended so that different long names stay apart)."""
    usable = [c for c in (name, fallback) if _SAFE_NAME.fullmatch(c) and ".." not in c]
    for candidate in usable:
        if len(candidate) <= MAX_NAME:
            return candidate
    if usable:
        digest = hashlib.sha256(usable[0].encode()).hexdigest()[:12]
        return f"{usable[0][: MAX_NAME - 13].rstrip('.')}-{digest}"
    raise CliError(f"cannot derive a safe output folder name from {name!r} or {fallback!r}")


def check_target(target: Path, marker: str, what: str) -> None:
    """Refuse to write over anything but an earlier output of the same kind (``marker`` file)."""
    if target.is_symlink() or (target.exists() and not target.is_dir()):
        raise CliError(f"{target}: exists and is not a directory")
    if target.is_dir() and any(target.iterdir()) and not (target / marker).is_file():
        raise CliError(
            f"{target}: exists and is not an earlier {what} (no {marker}); "
            "choose another --out or remove it"
        )
    outputs.prepare_output(target)  # parents created and writable before the work, not after


def _provenance() -> dict:
    from jaxslam.provenance import provenance

    return provenance()


def _same_json(a, b) -> bool:
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def check_same_config(target: Path, record: str, expected: dict, force: bool) -> None:
    """Refuse to replace an earlier output (``target/record``, a JSON file) that was made with
    other settings than ``expected`` (the keys it must hold, e.g. ``{"config": cfg}``), unless
    ``force``: a parameter sweep into one --out must not overwrite its own results."""
    path = target / record
    if force or not path.is_file():
        return
    try:
        old = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        old = None
    same = isinstance(old, dict) and all(
        k in old and _same_json(old[k], v) for k, v in expected.items()
    )
    if not same:
        what = ", ".join(expected)
        raise CliError(
            f"{target}: holds an output made with another {what} (see its {record}); pass "
            "--force to replace it, or choose another --out"
        )


@contextmanager
def atomic_dir(target: Path, marker: str | None = None):
    """Yield a temporary directory that replaces ``target`` only if the block succeeds."""
    with outputs.atomic_directory(target, marker=marker) as tmp:
        yield tmp


def check_memory(need: int, what: str, hint: str) -> None:
    """Refuse, before compiling, a run whose estimated memory ``need`` exceeds what there is."""
    from jaxslam import memory

    have = memory.available_bytes()
    if have is not None and need > have:
        raise CliError(
            f"{what} needs about {memory.gigabytes(need)} (the covariance has (5 + 2 n_max)^2 "
            f"entries), more than the {memory.gigabytes(have)} of memory available; {hint}"
        )


def _enable_x64(cfg: dict) -> None:
    import jax

    if cfg["filter"]["dtype"] == "float64":
        jax.config.update("jax_enable_x64", True)


# ---------------------------------------------------------------------------------------------
# simulate


def cmd_simulate(args) -> None:
    import jax

    from jaxslam import io, pipeline, sim

    cfg = config_mod.load(args.config)
    out = Path(args.out)
    outputs.check_replaceable_dir(out, "jaxslam simulate")
    outputs.prepare_output(out)
    jax.config.update("jax_enable_x64", True)  # logs are float64 text
    sc = config_mod.sim_config(cfg, realistic=args.realistic or cfg["sim"]["realistic"])
    mission = sim.simulate_jit(jax.random.key(args.seed), args.scenario, sc)
    log = pipeline.mission_to_log(mission, args.scenario, args.seed, sc)
    io.write_log(out, log, overwrite=True, marker="jaxslam simulate")
    n_ret = len(log.sonar["t"])
    print(
        f"wrote {out}: {args.scenario}, seed {args.seed}, {len(log.imu['t'])} IMU samples, "
        f"{n_ret} sonar returns, {len(log.landmarks['id'])} landmarks, "
        f"{len(log.loops_gt['start'])} true loop event(s)"
    )


# ---------------------------------------------------------------------------------------------
# convert


def cmd_convert(args) -> None:
    from jaxslam import convert, io

    out = Path(args.out)
    command = f"jaxslam convert {args.dataset}"
    outputs.check_replaceable_dir(out, command)
    outputs.prepare_output(out)
    if args.dataset == "mrclam":
        if args.robot < 1:
            raise CliError(f"--robot must be a robot number >= 1, got {args.robot}")
        log = convert.convert_mrclam(
            args.dataset_dir, args.robot, accel=args.accel, r_gt=args.r_gt, l_min=args.l_min
        )
    else:
        log = convert.convert_stpere(
            args.log_dir,
            prefix=args.prefix,
            mti_yaw_offset_deg=args.mti_yaw_offset,
            dvl_yaw_deg=args.dvl_yaw,
            dvl_roll_deg=args.dvl_roll,
        )
    io.write_log(out, log, overwrite=True, marker=command)
    parts = [f"{len(log.imu['t'])} IMU samples"]
    for field in ("compass", "dvl", "sonar", "groundtruth", "loops_gt"):
        table = getattr(log, field)
        if table is not None:
            parts.append(f"{len(next(iter(table.values())))} {field} rows")
    print(f"wrote {out}: {log.name}, " + ", ".join(parts))
    dropped = log.meta.get("dropped_returns")
    if dropped:
        print(
            f"  dropped {dropped['other_robots']} detections of other robots and "
            f"{dropped['unknown_barcodes']} of unknown barcodes {dropped['unknown_barcode_values']}"
        )


# ---------------------------------------------------------------------------------------------
# run


def _write_csv(path: Path, header: list[str], rows) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)


def _fmt(a) -> list[str]:
    return [repr(float(v)) for v in a]


def _write_tum(path: Path, t, x, y, heading) -> None:
    """TUM trajectory format (evo): ``t x y z qx qy qz qw``, z = 0, a yaw-only quaternion."""
    half = np.asarray(heading, float) / 2
    with open(path, "w") as fh:
        fh.write("# t x y z qx qy qz qw\n")
        for row in zip(t, x, y, half, strict=True):
            ti, xi, yi, h = (float(v) for v in row)
            vals = (ti, xi, yi, 0.0, 0.0, 0.0, np.sin(h), np.cos(h))
            fh.write(" ".join(_fmt(vals)) + "\n")


@np.errstate(over="ignore", invalid="ignore")  # non-finite results: see nonfinite_outputs
def write_result(out_dir: Path, result, cfg: dict) -> dict:
    """Write one log's outputs into ``out_dir`` (already a fresh directory); return the report."""
    from jaxslam import metrics, plotting

    log, info, o, fin = result.log, result.info, result.outputs, result.final
    t = np.concatenate([[info.t0], info.t])
    from jaxslam import grid
    from jaxslam.ekf import is_tentative
    from jaxslam.runner import initial_state

    pose0, std0 = initial_state(log, cfg)
    pose = np.concatenate([pose0[None], o.pose.astype(float)])
    cov0 = np.diag(std0 * std0)[None]
    pose_cov = np.concatenate([cov0, o.pose_cov.astype(float)])
    dr_pose = np.concatenate([pose0[None], result.dead_reckoning.pose.astype(float)])

    _write_tum(out_dir / "trajectory.tum", t, pose[:, 0], pose[:, 1], pose[:, 2])
    _write_csv(
        out_dir / "trajectory_cov.csv",
        ["t", "xx", "xy", "yy", "phiphi"],
        (
            [repr(float(ti)), *_fmt([c[0, 0], c[0, 1], c[1, 1], c[2, 2]])]
            for ti, c in zip(t, pose_cov, strict=True)
        ),
    )
    active = np.flatnonzero(fin.active)
    lm_xy = fin.mean[5:].reshape(-1, 2)[active].astype(float)
    idx = 5 + 2 * active[:, None] + np.arange(2)[None, :]
    lm_cov = fin.cov[idx[:, :, None], idx[:, None, :]].astype(float)
    observations = fin.obs_count[active].astype(int)
    # the log's landmark_id of the return that started each landmark (-1: none)
    lm_label = grid.original_ids(info, fin.label[active])
    # seen once and still inside the tentative window: not (yet) a landmark of the map
    window = cfg["association"]["tentative_window"]
    tentative = is_tentative(np.asarray(fin.active)[active], observations, window)
    _write_csv(
        out_dir / "map.csv",
        ["id", "x", "y", "cov_xx", "cov_xy", "cov_yy", "observations", "landmark_id"],
        (
            [int(j), *_fmt([*xy, c[0, 0], c[0, 1], c[1, 1]]), int(n), int(lab)]
            for j, xy, c, n, lab in zip(
                fin.uid[active], lm_xy, lm_cov, observations, lm_label, strict=True
            )
        ),
    )
    loops, loop_report, loop_xy = _detect_loops(result, cfg)
    _write_csv(
        out_dir / "loops.csv",
        ["t", "x", "y", "landmark", "loop_start_t", "loop_start_x", "loop_start_y", "deviation"],
        (
            [
                repr(float(loops["t"][i])),
                *_fmt([loops["x"][i], loops["y"][i]]),
                int(loops["landmark"][i]),
                repr(float(loops["loop_start_t"][i])),
                *_fmt([loops["loop_start_x"][i], loops["loop_start_y"][i], loops["deviation"][i]]),
            ]
            for i in range(len(loops["t"]))
        ),
    )
    # associations.csv: one row per sonar return of the log, in file order.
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
    if n_sonar:
        s = log.sonar
        landmark = np.where(
            status == "fused", map_id.astype(str), np.where(status == "new", "new", "rejected")
        )
        _write_csv(
            out_dir / "associations.csv",
            ["t", "range", "bearing", "landmark", "map_id", "status"],
            (
                [
                    repr(float(s["t"][i])),
                    repr(float(s["range"][i])),
                    repr(float(s["bearing"][i])),
                    landmark[i],
                    int(map_id[i]),
                    status[i],
                ]
                for i in range(n_sonar)
            ),
        )
    else:
        _write_csv(
            out_dir / "associations.csv",
            ["t", "range", "bearing", "landmark", "map_id", "status"],
            [],
        )

    c = fin.counts
    report = {
        "log": log.name,
        "steps": int(result.steps),
        "dt": float(info.t[1] - info.t[0]) if result.steps > 1 else None,
        "duration_s": float(info.t[result.steps - 1] - info.t0),
        "association": cfg["association"]["method"],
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
        "loops": loop_report,
        "status": int(fin.status),
        "run_time_s": result.run_time,
        "run_time_note": "one batched call for all logs of this run, compilation included",
        "n_max": int(fin.active.shape[0]),
        "m_max": int(o.assoc_kind.shape[1]),
        "grid": {"t0": info.t0, "outside_imu": info.outside_imu, **_imu_gap(log.imu["t"])},
    }
    report["consistency"] = nis_consistency(o)
    truth_xy = None
    # Truth rows with a non-finite value cannot be scored: they are left out and counted.
    gt, lm_truth, nonfinite_truth = _finite_truth(log)
    if nonfinite_truth:
        report["truth_nonfinite_rows"] = nonfinite_truth
    if nonfinite_truth:
        log = dataclasses.replace(log, groundtruth=gt, landmarks=lm_truth)
    if log.groundtruth is not None and len(log.groundtruth["t"]):
        g = log.groundtruth  # beside trajectory.tum, for evo (finite rows, the log's stamps)
        _write_tum(out_dir / "groundtruth.tum", g["t"], g["x"], g["y"], g["heading"])
    if log.groundtruth is not None:
        # Step 0 is the given initial pose (zero covariance): score the filtered steps only.
        report["slam"] = metrics.evaluate(
            info.t[: result.steps], o.pose, o.pose_cov, log.groundtruth
        )
        dr = result.dead_reckoning
        report["dead_reckoning"] = metrics.evaluate(
            info.t[: result.steps], dr.pose, dr.pose_cov, log.groundtruth
        )
        truth_xy = np.stack([log.groundtruth["x"], log.groundtruth["y"]], axis=1)
        if not report["slam"]:
            report["truth_note"] = (
                "groundtruth.csv does not overlap the log's time span: no ATE/NEES computed"
            )
    if log.landmarks is not None:
        report["map"] = metrics.map_error(lm_xy, lm_label, log.landmarks)
    # what made this output: the resolved config (every section, defaults filled) and the code
    report["config"] = cfg
    report.update(_provenance())
    nonfinite = _nonfinite_outputs(pose, pose_cov, dr_pose, lm_xy, lm_cov)
    true_lm = None
    if log.landmarks is not None:
        true_lm = np.stack([log.landmarks["x"], log.landmarks["y"]], axis=1)
    # Non-finite (or overflowing) results must not lose the others: the figure shows the
    # finite part, and is skipped with a note where even that cannot be drawn.
    ok_pose = _finite_rows(pose[:, :2])
    ok_lm = _finite_rows(lm_xy) & _finite_rows(lm_cov.reshape(len(lm_cov), 4))
    try:
        plotting.mission_figure(
            out_dir / "figure.png",
            f"{log.name}: EKF-SLAM ({cfg['association']['method']} association)",
            pose[ok_pose, :2] if ok_pose.any() else np.zeros((1, 2)),
            lm_xy[ok_lm],
            lm_cov[ok_lm],
            truth_xy=truth_xy,
            true_landmarks=true_lm,
            dead_reckoning_xy=dr_pose[_finite_rows(dr_pose[:, :2]), :2],
            loop_landmarks=None if loop_xy is None else loop_xy[_finite_rows(loop_xy)],
            tentative=tentative[ok_lm],
        )
    except (ValueError, OverflowError, FloatingPointError, np.linalg.LinAlgError) as e:
        Path(out_dir / "figure.png").unlink(missing_ok=True)
        nonfinite["figure.png"] = f"not drawn: {_one_line(e)}"
    else:
        hidden = int(np.sum(~ok_pose)) + int(np.sum(~ok_lm))
        if hidden:
            nonfinite["figure.png"] = (
                f"{hidden} non-finite or huge (|value| >= {_PLOT_LIMIT:g}) steps/landmarks "
                "not drawn"
            )
    fields = []
    clean = _json_safe(report, fields)
    if fields:
        nonfinite["report.json"] = fields  # written as null
    if nonfinite:
        report["nonfinite_outputs"] = clean["nonfinite_outputs"] = nonfinite
    with open(out_dir / "report.json", "w") as fh:
        json.dump(clean, fh, indent=2, allow_nan=False)
    return report


_PLOT_LIMIT = 1e15  # |coordinate| [m] beyond which a value is not drawn (it overflows the axes)


def _finite_rows(a: np.ndarray) -> np.ndarray:
    """Rows of ``a`` (2-D) whose entries are all finite and drawable."""
    a = np.asarray(a, float)
    if a.ndim == 1:
        a = a[:, None]
    with np.errstate(invalid="ignore"):
        return np.all(np.isfinite(a) & (np.abs(a) < _PLOT_LIMIT), axis=1)


def _nonfinite_outputs(pose, pose_cov, dr_pose, lm_xy, lm_cov) -> dict:
    """Which outputs hold NaN/inf (report.json ``nonfinite_outputs``): steps or landmarks per
    file, and the first step of the trajectory that is not finite."""
    out = {}
    steps = ~np.all(np.isfinite(pose), axis=1)
    for key, bad in (
        ("trajectory.tum", steps),
        ("trajectory_cov.csv", ~np.all(np.isfinite(pose_cov.reshape(len(pose_cov), -1)), axis=1)),
        ("dead_reckoning", ~np.all(np.isfinite(dr_pose), axis=1)),
        ("map.csv", ~(np.all(np.isfinite(lm_xy), axis=1) & np.all(np.isfinite(lm_cov), (1, 2)))),
    ):
        if bad.any():
            out[key] = int(bad.sum())
    if steps.any():
        out["first_step"] = int(np.argmax(steps))  # row of trajectory.tum (0: the initial pose)
    return out


def _json_safe(value, found: list, where: str = ""):
    """``value`` with every non-finite float replaced by None (report.json is strict JSON);
    the dotted key of each one is appended to ``found``."""
    if isinstance(value, dict):
        return {k: _json_safe(v, found, f"{where}{k}.") for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v, found, f"{where}{i}.") for i, v in enumerate(value)]
    if isinstance(value, float | np.floating) and not np.isfinite(value):
        found.append(where[:-1])
        return None
    if isinstance(value, np.generic):
        return value.item()
    return value


def _detect_loops(result, cfg: dict):
    """The five-rule detector over this log's filter outputs: (loops.csv columns in log time,
    report entry, final map position of the landmark that defines each loop)."""
    import jax.numpy as jnp

    from jaxslam import loop_closure

    info, o, fin = result.info, result.outputs, result.final
    d = cfg["detector"]
    dtype = o.pose.dtype
    inputs = jax.tree.map(jnp.asarray, loop_closure.inputs_from_outputs(o))
    det = loop_closure.detect(
        config_mod.detector_params(cfg, dtype),
        inputs,
        n_max=int(fin.active.shape[0]),
        anchor=d["anchor"],
        buffer=d["buffer"],
    )
    table = loop_closure.detections_table(det)
    offset = float(info.t[0]) - float(o.t[0]) if result.steps else 0.0  # filter t -> log t
    table["t"] = table["t"] + offset
    table["loop_start_t"] = table["loop_start_t"] + offset
    landmarks = fin.mean[5:].reshape(-1, 2)
    loop_xy = landmarks[table["landmark"]].astype(float) if len(table["t"]) else None
    # map.csv and associations.csv name landmarks by their unique number, not their slot
    table["landmark"] = o.assoc_uid[table["step"], table["return_index"]]
    report = {
        "detections": int(len(table["t"])),
        "anchor": d["anchor"],
        "settings": {k: d[k] for k in ("dt1", "dt2", "dt3", "dist", "dist_fraction")},
    }
    gt = result.log.loops_gt
    if gt is not None:
        events = np.stack([gt["start"], gt["end"]], axis=1).reshape(-1, 2)
        score = loop_closure.score_events(
            jnp.asarray(table["t"] >= -np.inf),
            jnp.asarray(table["t"]),
            jnp.asarray(events),
            tol=d["tol"],
        )
        report["score"] = {k: float(v) for k, v in score._asdict().items()}
        report["true_events"] = int(len(events))
    return table, report, loop_xy


_GAP_STEPS = 10  # an IMU gap longer than this many grid steps is warned about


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


# A sensor whose innovations average more than this factor (or less than its inverse) of what
# the noise model predicts, per degree of freedom, gets a warning: its sigma is off by sqrt.
NIS_WARN_FACTOR = 2.0
_NIS_SETTINGS = {
    "compass": "noise.compass_std (r_heading) or heading_process_std",
    "dvl": "noise.dvl_std (r_vel) or velocity_process_std",
    "sonar": "noise.range_std / bearing_std",
}


def nis_consistency(o) -> dict:
    """Per sensor, the innovations' NIS per degree of freedom over the run, with the 95 %
    chi-square interval a consistent filter would give: far outside it, the noise settings do
    not describe the sensor (too small above, too large below)."""
    from jaxslam.montecarlo import nis_per_dof

    out = {}
    for name, nis, dof in (
        ("compass", o.nis_compass, o.dof_compass),
        ("dvl", o.nis_dvl, o.dof_dvl),
        ("sonar", o.nis_sonar, o.dof_sonar),
    ):
        d = float(np.sum(dof))
        if d == 0:
            continue
        total = float(np.sum(np.where(np.asarray(dof) > 0, nis, 0.0)))
        per_dof, bounds = nis_per_dof(total, d)
        out[name] = {"nis_per_dof": per_dof, "dof": int(d), "bounds_95": bounds}
    return out


def _warnings(report: dict) -> list[str]:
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
    bad = sum(report["rejected_readings"]["nonfinite_in_log"].values()) + c["invalid"]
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
    bad_out = report.get("nonfinite_outputs", {})
    if bad_out:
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


def cmd_run(args) -> int:
    from jaxslam import io

    cfg = config_mod.load(args.config)
    logs = [io.read_log(p) for p in args.logs]
    folders = [Path(p).resolve().name for p in args.logs]
    names = [safe_name(log.name, f) for log, f in zip(logs, folders, strict=True)]
    if len(set(names)) != len(names):
        names = [safe_name(f, f) for f in folders]
    if len(set(names)) != len(names):
        raise CliError("logs share a name; give each log its own directory name")
    if cfg["association"]["method"] == "known":
        for p, log in zip(args.logs, logs, strict=True):
            if log.sonar is not None and len(log.sonar["t"]) and "landmark_id" not in log.sonar:
                raise CliError(
                    f"{Path(p) / 'sonar.csv'}: association 'known' needs a landmark_id column"
                )
    out = Path(args.out)
    with _removed_if_left_empty(out):
        return _run_into(args, cfg, logs, names, out)


@contextmanager
def _removed_if_left_empty(folder: Path):
    """An output folder this command creates is removed again if the command fails before
    writing anything into it: an error leaves no trace."""
    existed = folder.exists()
    try:
        yield
    except BaseException:
        if not existed and folder.is_dir() and not any(folder.iterdir()):
            folder.rmdir()
        raise


def _run_into(args, cfg: dict, logs: list, names: list[str], out: Path) -> int:
    from jaxslam import runner

    for name in names:  # before the (possibly long) run, not after
        check_target(out / name, "report.json", "jaxslam run output")
        check_same_config(out / name, "report.json", {"config": cfg}, args.force)
    _enable_x64(cfg)
    from jaxslam import memory

    f = cfg["filter"]
    shapes = [memory.log_shape(log, f["dt"], f["m_max"]) for log in logs]
    steps, m = max(s for s, _ in shapes), max(k for _, k in shapes)
    itemsize = 8 if f["dtype"] == "float64" else 4
    check_memory(
        memory.run_bytes(len(logs), steps, m, f["n_max"], itemsize),
        f"filter.n_max = {f['n_max']} ({f['dtype']}, {len(logs)} log(s) of up to {steps} steps)",
        "lower filter.n_max, or run fewer logs at once",
    )
    from jaxslam.progress import Progress

    label = f"run ({len(logs)} logs)" if len(logs) > 1 else "run"
    progress = Progress(0, label=label, unit="steps")
    try:
        results = runner.run_logs(logs, cfg, progress=progress)
    except BaseException:
        progress.abandon()  # stop the ticker, end the bar's line
        raise
    progress.close()
    map_full = []  # (output folder, returns lost to a full map)
    for name, result in zip(names, results, strict=True):
        with atomic_dir(out / name) as tmp:
            report = write_result(tmp, result, cfg)
        slam = report.get("slam", {})
        dr = report.get("dead_reckoning", {})
        line = f"{out / name}: {report['steps']} steps, {report['landmarks']} landmarks"
        if slam:
            line += (
                f", ATE {slam['ate_rmse']:.3f} m (dead reckoning {dr['ate_rmse']:.3f} m), "
                f"final error {slam['final_error']:.3f} m"
            )
        print(line, flush=True)
        for warning in _warnings(report):
            logger.warning("%s: %s", out / name, warning)
        if report["counts"]["landmark_overflow"]:
            map_full.append((out / name, report["counts"]["landmark_overflow"]))
    for where, lost in map_full:  # after every output is in place
        logger.warning(
            "%s: %d sonar returns were LOST because the map was full (filter.n_max = %d; "
            "'map_full' in associations.csv): raise filter.n_max; exit status %d",
            where,
            lost,
            cfg["filter"]["n_max"],
            EXIT_MAP_FULL,
        )
    return EXIT_MAP_FULL if map_full else 0


# ---------------------------------------------------------------------------------------------
# montecarlo


def cmd_montecarlo(args) -> None:
    import jax

    cfg = config_mod.load(args.config)
    if args.missions < 1:
        raise CliError("--missions must be at least 1")
    distributed = args.distributed or args.coordinator is not None
    if args.devices is not None:
        if args.devices < 1:
            raise CliError("--devices must be at least 1")
        if not distributed:
            # Host (CPU) devices must be asked for before the backend starts.
            jax.config.update("jax_num_cpu_devices", args.devices)
    from jaxslam import montecarlo, plotting

    if distributed:
        if args.coordinator is not None and (args.num_processes is None or args.process_id is None):
            raise CliError("--coordinator needs --num-processes and --process-id")
        montecarlo.init_distributed(args.coordinator, args.num_processes, args.process_id)
    _enable_x64(cfg)

    if args.devices is not None and args.devices > len(jax.devices()):
        raise CliError(f"--devices {args.devices}: only {len(jax.devices())} devices available")
    sc = config_mod.sim_config(cfg, realistic=args.realistic or cfg["sim"]["realistic"])
    if cfg["filter"]["m_max"] is not None:
        sc = sc.replace(m_max=cfg["filter"]["m_max"])
    params = config_mod.filter_params(cfg)
    n_max = cfg["filter"]["n_max"]
    itemsize = 8 if cfg["filter"]["dtype"] == "float64" else 4
    check_memory(  # one mission at least must fit (--memory-gb sizes the chunks)
        montecarlo.bytes_per_mission(args.scenario, sc, n_max, itemsize),
        f"one mission of {args.scenario} with filter.n_max = {n_max} ({cfg['filter']['dtype']})",
        "lower filter.n_max",
    )
    out = outputs.absolute(args.out)  # `--out .` has a name and a parent for the checkpoint
    writer = jax.process_index() == 0  # in a multi-process run, process 0 writes the results
    identity = {
        "config": cfg,
        "scenario": args.scenario,
        "missions": args.missions,
        "seed": args.seed,
        "realistic": bool(sc.realistic),
        "compass": not args.no_compass,
    }
    if writer:
        check_target(out, "summary.json", "jaxslam montecarlo output")
        check_same_config(out, "summary.json", identity, args.force)
    if args.chunk is not None and args.chunk < 1:
        raise CliError("--chunk must be at least 1")
    devices = args.devices if args.devices is not None else (None if distributed else 1)
    # Progress is saved after every chunk; an interrupted run continues with --resume.
    checkpoint = out.with_name(f".{out.name}.checkpoint.npz")
    if checkpoint.exists() and not args.resume:
        raise CliError(
            f"{checkpoint}: an interrupted run left this checkpoint; pass --resume to continue "
            "it, or delete it to start afresh"
        )

    from jaxslam.progress import Progress

    bar = Progress(args.missions, label=f"montecarlo {args.scenario}", unit="missions")

    def progress(done, total, seconds):
        bar.phase("simulating and filtering")
        bar.update(done)

    run = partial(
        montecarlo.run_montecarlo,
        params,
        args.scenario,
        args.missions,
        seed=args.seed,
        sim_config=sc,
        n_max=cfg["filter"]["n_max"],
        association=cfg["association"]["method"],
        initial_std=tuple(cfg["filter"]["initial_std"]),
        memory_gb=args.memory_gb,
        chunk=args.chunk,
        devices=devices,
        progress=progress if writer else None,
        jacobians=cfg["filter"]["jacobians"],
        compass=not args.no_compass,
        **config_mod.static_settings(cfg),
        detector=config_mod.detector_params(cfg),
        anchor=cfg["detector"]["anchor"],
        buffer=cfg["detector"]["buffer"],
        tol=cfg["detector"]["tol"],
    )
    try:
        with bar if writer else contextlib.nullcontext():
            bar.phase("compiling")
            result = run(checkpoint=checkpoint if writer else None)
    except montecarlo.CheckpointError as e:
        raise CliError(str(e)) from None
    if not writer:
        return
    summary = montecarlo.summarize(result)
    summary.update(
        scenario=args.scenario,
        realistic=sc.realistic,
        seed=args.seed,
        devices=len(jax.devices()) if devices is None else devices,
        processes=jax.process_count(),
        device_kind=jax.devices()[0].device_kind,
        compass=not args.no_compass,
        config=cfg,
        missions=args.missions,
        **_provenance(),
    )
    with atomic_dir(out) as tmp:
        with open(tmp / "summary.json", "w") as fh:
            json.dump(summary, fh, indent=2)
        m = result.missions
        _write_csv(
            tmp / "missions.csv",
            ["mission", *montecarlo.SCALARS],
            ([i, *(m[k][i].item() for k in montecarlo.SCALARS)] for i in range(args.missions)),
        )
        anees, lo, hi = montecarlo.nees_bounds_series(result)
        plotting.montecarlo_figures(
            tmp, args.scenario, m["ate"], m["dr_ate"], result.t, anees, lo, hi
        )
    checkpoint.unlink(missing_ok=True)  # the results are in place: nothing left to resume
    ate = summary["metrics"]["ate"]["median"]
    dr = summary["metrics"]["dr_ate"]["median"]
    nees = summary["nees"]
    print(
        f"wrote {out}: {args.missions} missions of {args.scenario} in {result.seconds:.1f} s "
        f"(compile {result.compile_seconds:.1f} s); ATE median {ate:.3f} m "
        f"(dead reckoning {dr:.3f} m); average NEES {nees['average_over_time']:.2f} "
        f"(95% bounds {lo:.2f}-{hi:.2f}, {100 * nees['fraction_inside']:.0f}% of steps inside); "
        f"loops {summary['loops']['detections']} detected of {summary['loops']['events']} "
        f"events, precision {summary['loops']['precision']:.2f}, "
        f"recall {summary['loops']['recall']:.2f}"
    )


# ---------------------------------------------------------------------------------------------
# bench


def cmd_bench(args) -> None:
    from jaxslam import benchmark

    forwarded = list(args.bench_args)
    if forwarded[:1] == ["--"]:
        forwarded = forwarded[1:]
    benchmark.main(forwarded, prog="jaxslam bench --")


# ---------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    from jaxslam import sim

    p = Parser(prog="jaxslam", description="EKF-SLAM with loop-closure detection for AUVs (JAX).")
    from jaxslam import __version__

    p.add_argument("--version", action="version", version=f"jaxslam {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser(
        "simulate",
        help="simulate a mission and write its log",
        formatter_class=HelpFormatter,
    )
    s.add_argument(
        "--scenario", default="one_loop", choices=sim.SCENARIOS, help="mission to simulate"
    )
    s.add_argument("--seed", type=SEED, default=0, help="PRNG seed, 0 to 2**31 - 1")
    s.add_argument("--out", required=True, help="mission log directory to write")
    s.add_argument("--realistic", action="store_true", help="compass bias and DVL scale error")
    s.add_argument("--config", default=None, help="JSON config (its 'sim' section is used)")
    s.set_defaults(func=cmd_simulate)
    _add_convert(sub)
    r = sub.add_parser(
        "run",
        help="run EKF-SLAM on mission logs",
        epilog=_EPILOG_EXIT + _EPILOG_CONFIG,
        formatter_class=HelpFormatter,
    )
    r.add_argument("logs", nargs="+", metavar="LOG_DIR", help="mission log directories")
    r.add_argument("--out", required=True, help="output directory (one folder per log)")
    r.add_argument("--config", default=None, help="JSON config; defaults shown below")
    r.add_argument(
        "--force",
        action="store_true",
        help="replace outputs in OUT made with another config (refused otherwise)",
    )
    r.set_defaults(func=cmd_run)
    mc = sub.add_parser(
        "montecarlo",
        help="simulate, filter and score many missions in one batched program",
        formatter_class=HelpFormatter,
    )
    mc.add_argument("--scenario", default="one_loop", choices=sim.SCENARIOS, help="mission")
    mc.add_argument("--missions", type=count(1), default=64, help="number of missions B")
    mc.add_argument(
        "--seed", type=SEED, default=0, help="mission i uses fold_in(key(seed), i); 0 to 2**31 - 1"
    )
    mc.add_argument("--realistic", action="store_true", help="compass bias and DVL scale error")
    mc.add_argument("--config", default=None, help="JSON config (noise, filter, sim sections)")
    mc.add_argument(
        "--devices", type=count(1), default=None, help="shard missions over this many devices"
    )
    mc.add_argument(
        "--memory-gb",
        type=finite_float(0, lo_open=True),
        default=2.0,
        help="memory budget of one chunk [GiB]",
    )
    mc.add_argument(
        "--chunk",
        type=count(1),
        default=None,
        help="missions per chunk (default: from --memory-gb)",
    )
    mc.add_argument("--no-compass", action="store_true", help="drop every compass reading")
    mc.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted run from its checkpoint (.OUT.checkpoint.npz beside OUT)",
    )
    mc.add_argument(
        "--distributed",
        action="store_true",
        help="join a multi-process run, cluster detected by jax.distributed (SLURM, Open MPI)",
    )
    mc.add_argument("--coordinator", default=None, help="host:port of process 0 (explicit setup)")
    mc.add_argument("--num-processes", type=count(1), default=None, help="processes in the run")
    mc.add_argument("--process-id", type=count(0), default=None, help="this process's id")
    mc.add_argument("--out", required=True, help="output directory")
    mc.add_argument(
        "--force",
        action="store_true",
        help="replace an output in OUT made with other settings (refused otherwise)",
    )
    mc.set_defaults(func=cmd_montecarlo)
    b = sub.add_parser(
        "bench",
        help="time jaxslam against its floor (options after --; peers: experiments/bench.py)",
        formatter_class=HelpFormatter,
    )
    b.add_argument("bench_args", nargs=argparse.REMAINDER, help="e.g. -- --full --repeats 5")
    b.set_defaults(func=cmd_bench)
    _register_plugins(sub)
    return p


def _register_plugins(sub) -> None:
    """Commands of other installed packages (group ``jaxslam.commands``, an entry point
    ``register(subparsers)``): ``tune`` and ``fit-noise`` come from ``tuning`` this way, so
    that ``jaxslam`` itself never imports it."""
    from importlib.metadata import entry_points

    for ep in entry_points(group="jaxslam.commands"):
        ep.load()(sub)


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split())


def main(argv=None) -> int:
    """The ``jaxslam`` command: its exit status (0, 2 for bad input, 128 + the signal number
    when SIGINT or SIGTERM ended it)."""
    outputs.safe_streams()  # paths that are not valid UTF-8 print escaped, never crash
    return outputs.run_interruptible(partial(_main, argv))


def _main(argv=None) -> int:
    _setup_logging()
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help (0), or a one-line usage error (2)
        return e.code if isinstance(e.code, int) else int(e.code is not None)
    try:
        rc = args.func(args)
    except (LogFormatError, config_mod.ConfigError, CliError, FileExistsError) as e:
        print(f"jaxslam: error: {_one_line(e)}", file=sys.stderr)
        return 2
    except MemoryError:
        print("jaxslam: error: out of memory (a smaller filter.n_max or m_max?)", file=sys.stderr)
        return 2
    except jax.errors.JaxRuntimeError as e:  # XLA's out of memory, on the host or a GPU
        if outputs.interrupted() is not None:  # a signal that surfaced as a JAX error
            raise outputs.Interrupted(outputs.interrupted()) from None
        if "RESOURCE_EXHAUSTED" not in str(e):
            raise
        detail = _one_line(str(e).splitlines()[0])[:200]
        print(
            f"jaxslam: error: out of memory ({detail}); a smaller filter.n_max or m_max, or "
            "montecarlo --memory-gb / --chunk?",
            file=sys.stderr,
        )
        return 2
    except OSError as e:  # e.g. an output folder that cannot be created
        where = f"{e.filename}: " if e.filename else ""
        print(f"jaxslam: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    except Exception:
        if outputs.interrupted() is not None:  # a signal that surfaced as another error
            raise outputs.Interrupted(outputs.interrupted()) from None
        raise
    return rc or 0


if __name__ == "__main__":
    sys.exit(main())
