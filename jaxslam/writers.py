"""The files the commands write, from the pipeline's results (:mod:`jaxslam.pipeline`): no
estimate is computed here, only written.

``jaxslam run`` (:func:`write_run`, one folder per log): ``trajectory.tum`` (evo's TUM format),
``trajectory_cov.csv``, ``map.csv``, ``loops.csv``, ``associations.csv``, ``biases.csv`` (only
when the config's ``model`` enables a bias state), ``trajectory_smoothed.tum`` (``run
--smooth``), ``groundtruth.tum`` (when the log has
truth), ``figure.png`` and ``report.json`` (strict JSON: non-finite numbers written as null and
listed). ``jaxslam montecarlo`` (:func:`write_montecarlo`):
``summary.json``, ``missions.csv`` and its figures. The callers write into a fresh temporary
folder that :func:`jaxslam.outputs.atomic_directory` renames into place.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from jaxslam.pipeline import RunResult

_PLOT_LIMIT = 1e15  # |coordinate| [m] beyond which a value is not drawn (it overflows the axes)


def write_csv(path: Path, header: list[str], rows) -> None:
    """A CSV file with ``header`` and ``rows``."""
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)


def _fmt(a) -> list[str]:
    return [repr(float(v)) for v in a]


def write_tum(path: Path, t, x, y, heading) -> None:
    """TUM trajectory format (evo): ``t x y z qx qy qz qw``, z = 0, a yaw-only quaternion."""
    half = np.asarray(heading, float) / 2
    with open(path, "w") as fh:
        fh.write("# t x y z qx qy qz qw\n")
        for row in zip(t, x, y, half, strict=True):
            ti, xi, yi, h = (float(v) for v in row)
            vals = (ti, xi, yi, 0.0, 0.0, 0.0, np.sin(h), np.cos(h))
            fh.write(" ".join(_fmt(vals)) + "\n")


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split())


@np.errstate(over="ignore", invalid="ignore")  # non-finite results: see nonfinite_outputs
def write_run(out_dir: Path, run: RunResult, provenance: dict) -> dict:
    """Write one log's outputs into ``out_dir`` (already a fresh directory); return the report
    as written (``provenance``: what made it, :func:`jaxslam.provenance.provenance`)."""
    t, pose, pose_cov = run.t, run.pose, run.pose_cov
    write_tum(out_dir / "trajectory.tum", t, pose[:, 0], pose[:, 1], pose[:, 2])
    write_csv(
        out_dir / "trajectory_cov.csv",
        ["t", "xx", "xy", "yy", "phiphi"],
        (
            [repr(float(ti)), *_fmt([c[0, 0], c[0, 1], c[1, 1], c[2, 2]])]
            for ti, c in zip(t, pose_cov, strict=True)
        ),
    )
    write_csv(
        out_dir / "map.csv",
        ["id", "x", "y", "cov_xx", "cov_xy", "cov_yy", "observations", "landmark_id"],
        (
            [int(j), *_fmt([*xy, c[0, 0], c[0, 1], c[1, 1]]), int(n), int(lab)]
            for j, xy, c, n, lab in zip(
                run.landmark_uid,
                run.landmark_xy,
                run.landmark_cov,
                run.observations,
                run.landmark_label,
                strict=True,
            )
        ),
    )
    if run.smoothed_pose is not None:
        sp = run.smoothed_pose
        write_tum(out_dir / "trajectory_smoothed.tum", t, sp[:, 0], sp[:, 1], sp[:, 2])
    if run.bias_names:
        write_biases(out_dir / "biases.csv", t, run.bias_names, run.bias, run.bias_std)
    _write_loops(out_dir / "loops.csv", run.loops.table)
    _write_associations(out_dir / "associations.csv", run)
    log = run.log
    if log.groundtruth is not None and len(log.groundtruth["t"]):
        g = log.groundtruth  # beside trajectory.tum, for evo (finite rows, the log's stamps)
        write_tum(out_dir / "groundtruth.tum", g["t"], g["x"], g["y"], g["heading"])
    report = {**run.report, **provenance}
    nonfinite = dict(run.nonfinite)
    figure = _write_figure(out_dir / "figure.png", run)
    if figure:
        nonfinite["figure.png"] = figure
    fields = []
    clean = _json_safe(report, fields)
    if fields:
        nonfinite["report.json"] = fields  # written as null
    if nonfinite:
        report["nonfinite_outputs"] = clean["nonfinite_outputs"] = nonfinite
    with open(out_dir / "report.json", "w") as fh:
        json.dump(clean, fh, indent=2, allow_nan=False)
    return report


def write_biases(path: Path, t, names, bias, bias_std) -> None:
    """``biases.csv``: ``t``, then each bias state's estimate and standard deviation
    (``<name>,<name>_std``, in state order), one row per row of ``trajectory_cov.csv``."""
    header = ["t", *(c for name in names for c in (name, f"{name}_std"))]
    write_csv(
        path,
        header,
        (
            [repr(float(ti)), *_fmt(np.stack([b, s], axis=1).ravel())]
            for ti, b, s in zip(t, bias, bias_std, strict=True)
        ),
    )


def _write_loops(path: Path, loops: dict) -> None:
    write_csv(
        path,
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


def _write_associations(path: Path, run: RunResult) -> None:
    """One row per sonar return of the log, in file order."""
    header = ["t", "range", "bearing", "landmark", "map_id", "status"]
    s, status, map_id = run.log.sonar, run.association_status, run.association_map_id
    if not len(status):
        write_csv(path, header, [])
        return
    landmark = np.where(
        status == "fused", map_id.astype(str), np.where(status == "new", "new", "rejected")
    )
    write_csv(
        path,
        header,
        (
            [
                repr(float(s["t"][i])),
                repr(float(s["range"][i])),
                repr(float(s["bearing"][i])),
                landmark[i],
                int(map_id[i]),
                status[i],
            ]
            for i in range(len(status))
        ),
    )


def _write_figure(path: Path, run: RunResult) -> str | None:
    """The mission figure; non-finite (or overflowing) results must not lose the others: the
    finite part is drawn, and the figure is skipped where even that cannot be drawn. Returns
    the note for report.json's ``nonfinite_outputs`` (None: all drawn)."""
    from jaxslam import plotting

    pose, lm_xy, lm_cov, log = run.pose, run.landmark_xy, run.landmark_cov, run.log
    truth_xy = true_lm = None
    if log.groundtruth is not None:
        truth_xy = np.stack([log.groundtruth["x"], log.groundtruth["y"]], axis=1)
    if log.landmarks is not None:
        true_lm = np.stack([log.landmarks["x"], log.landmarks["y"]], axis=1)
    loop_xy = run.loops.landmark_xy
    ok_pose = _finite_rows(pose[:, :2])
    ok_lm = _finite_rows(lm_xy) & _finite_rows(lm_cov.reshape(len(lm_cov), 4))
    try:
        layers = plotting.MapLayers(
            pose[ok_pose, :2] if ok_pose.any() else np.zeros((1, 2)),
            lm_xy[ok_lm],
            lm_cov[ok_lm],
            truth_xy=truth_xy,
            true_landmarks=true_lm,
            dead_reckoning_xy=run.dr_pose[_finite_rows(run.dr_pose[:, :2]), :2],
            loop_landmarks=None if loop_xy is None else loop_xy[_finite_rows(loop_xy)],
            tentative=run.tentative[ok_lm],
        )
        plotting.mission_figure(path, run.title, layers)
    except (ValueError, OverflowError, FloatingPointError, np.linalg.LinAlgError) as e:
        Path(path).unlink(missing_ok=True)
        return f"not drawn: {_one_line(e)}"
    hidden = int(np.sum(~ok_pose)) + int(np.sum(~ok_lm))
    if hidden:
        return f"{hidden} non-finite or huge (|value| >= {_PLOT_LIMIT:g}) steps/landmarks not drawn"
    return None


def _finite_rows(a: np.ndarray) -> np.ndarray:
    """Rows of ``a`` (2-D) whose entries are all finite and drawable."""
    a = np.asarray(a, float)
    if a.ndim == 1:
        a = a[:, None]
    with np.errstate(invalid="ignore"):
        return np.all(np.isfinite(a) & (np.abs(a) < _PLOT_LIMIT), axis=1)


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


def write_montecarlo(out_dir: Path, scenario: str, result, summary: dict) -> None:
    """``summary.json``, ``missions.csv`` (one row per mission) and the Monte-Carlo figures."""
    from jaxslam import montecarlo, plotting

    with open(out_dir / "summary.json", "w") as fh:
        json.dump(summary, fh, indent=2)
    m = result.missions
    write_csv(
        out_dir / "missions.csv",
        ["mission", *montecarlo.SCALARS],
        ([i, *(m[k][i].item() for k in montecarlo.SCALARS)] for i in range(len(m["ate"]))),
    )
    anees, lo, hi = montecarlo.nees_bounds_series(result)
    plotting.montecarlo_figures(out_dir, scenario, m["ate"], m["dr_ate"], result.t, anees, lo, hi)
