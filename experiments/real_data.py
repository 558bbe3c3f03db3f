"""The two real datasets of ../shared/data through the whole pipeline, with the command line a
user would type (jaxslam convert, fit-noise, run).

    python experiments/real_data.py            # convert, fit (cached), run, tables, figures
    python experiments/real_data.py --refit    # fit the noise again

MRCLAM dataset 7, robot 3 (Leung et al., IJRR 2011), a wheeled robot with a camera reading
barcoded landmarks: the noise is fitted by ``jaxslam fit-noise`` to the log's first
``--fit-seconds`` seconds (held-out: the rest), starting from experiments/configs/mrclam.json;
then EKF-SLAM with unknown association (ICNN and JCBB) on the whole log against the Vicon
track and dead reckoning; association precision/recall against the barcode subjects; map size
against the true 15; loop detections against the revisit truth of the converter.

St Pere marina (Ribas et al., IROS 2007 / JFR 2008), Ictineu AUV, DVL + MTi, no sonar:
navigation-only filtering against DGPS (ATE, final error, drift as % of distance travelled)
with the nominal noise of experiments/configs/stpere.json and with the noise fitted by
``jaxslam fit-noise`` to the whole log; and the mounting evidence: the same filter on logs
converted with each documented offset removed, and with the heading offset that best fits
DGPS.

Writes experiments/results/real_data.json, real_data.md, mrclam.png and stpere.png.
"""

from __future__ import annotations

import csv
import json
import math
import shutil
import time
from pathlib import Path

import common
import numpy as np
from common import CONFIGS, RESULTS, ROOT, SHARED

from jaxslam import cli, logs, metrics
from jaxslam.argtypes import finite_float


def jaxslam(*args: str) -> None:
    rc = cli.main([str(a) for a in args])
    if rc != 0:
        raise SystemExit(f"jaxslam {' '.join(map(str, args))}: exit status {rc}")


def head(src: Path, dst: Path, seconds: float) -> Path:
    """The first ``seconds`` of a mission log (every stream cut at t0 + seconds)."""
    log = logs.read_log(src)
    t_end = log.imu["t"][0] + seconds

    def cut(table):
        if table is None:
            return None
        keep = table["t"] <= t_end
        return {k: v[keep] for k, v in table.items()}

    loops = log.loops_gt
    if loops is not None:
        keep = loops["end"] <= t_end
        loops = {k: v[keep] for k, v in loops.items()}
    short = logs.MissionLog(
        name=log.name + f"-first{seconds:g}s",
        meta=log.meta,
        initial_pose=log.initial_pose,
        imu=cut(log.imu),
        compass=cut(log.compass),
        dvl=cut(log.dvl),
        sonar=cut(log.sonar),
        groundtruth=cut(log.groundtruth),
        landmarks=log.landmarks,
        loops_gt=loops,
    )
    return logs.write_log(dst, short, overwrite=True)


def fitted(log_dirs: list[Path], start: Path, out: Path, refit: bool) -> dict:
    if refit or not out.is_file():
        t0 = time.perf_counter()
        out.unlink(missing_ok=True)
        jaxslam("fit-noise", *log_dirs, "--config", start, "--out", out)
        print(f"fit-noise: {time.perf_counter() - t0:.0f} s", flush=True)
    return json.loads(out.read_text())


def run(log_dir: Path, config: Path | dict, out: Path, work: Path) -> dict:
    if isinstance(config, dict):
        path = work / f"{out.name}.config.json"
        common.write_json(path, config, indent=1)
        config = path
    if out.exists():
        shutil.rmtree(out)
    jaxslam("run", log_dir, "--out", out, "--config", config)
    (run_dir,) = [p for p in out.iterdir() if p.is_dir()]
    report = json.loads((run_dir / "report.json").read_text())
    report["_dir"] = str(run_dir)
    return report


def association_scores(log_dir: Path, run_dir: Path) -> dict:
    """Pairings against the barcode subjects: a map landmark is labelled by the subject of the
    return that started it; a fused return is right when its subject is that label.
    Precision = right / fused; recall = right / returns of subjects already in the map."""
    truth = logs.read_log(log_dir).sonar["landmark_id"]
    with open(run_dir / "associations.csv") as fh:
        rows = list(csv.DictReader(fh))
    label: dict[int, int] = {}
    right = wrong = possible = duplicates = 0
    for row, subject in zip(rows, truth, strict=True):
        mapped = subject in label.values()
        status, uid = row["status"], int(row["map_id"])
        if status == "new":
            duplicates += mapped
            label[uid] = int(subject)
        elif status == "fused":
            possible += mapped
            if label.get(uid) == subject:
                right += 1
            else:
                wrong += 1
        else:
            possible += mapped
    return {
        "precision": right / max(right + wrong, 1),
        "recall": right / max(possible, 1),
        "fused": right + wrong,
        "wrong": wrong,
        "duplicates": duplicates,
        "subjects_mapped": len(set(label.values())),
    }


def track_errors(log_dir: Path, run_dir: Path) -> dict:
    """ATE, final error and drift (final error / distance travelled) against the truth."""
    log = logs.read_log(log_dir)
    est = np.loadtxt(run_dir / "trajectory.tum", ndmin=2)
    truth, inside = metrics.interpolate_truth(log.groundtruth, est[:, 0])
    err = np.hypot(*(est[inside, 1:3] - truth[inside, :2]).T)
    gt = log.groundtruth
    travelled = float(np.sum(np.hypot(np.diff(gt["x"]), np.diff(gt["y"]))))
    return {
        "ate_rmse": float(np.sqrt(np.mean(err**2))),
        "final_error": float(err[-1]),
        "max_error": float(err.max()),
        "distance_travelled": travelled,
        "drift_percent": 100.0 * float(err[-1]) / travelled,
    }


# ---------------------------------------------------------------------------------------------


def mrclam(work: Path, fit_seconds: float, refit: bool) -> dict:
    log_dir = work / "mrclam7_robot3"
    jaxslam("convert", "mrclam", SHARED / "mrclam7", "--robot", 3, "--out", log_dir)
    start = CONFIGS / "mrclam.json"
    short = head(log_dir, work / "mrclam_fit", fit_seconds)
    fit = fitted([short], start, RESULTS / "real_data_mrclam_noise.json", refit)
    out: dict = {"fit_seconds": fit_seconds, "noise_start": json.loads(start.read_text())["noise"]}
    out["noise_fitted"] = fit["noise"]
    rows = {}
    for name, cfg in (
        ("start noise, ICNN", json.loads(start.read_text())),
        ("fitted noise, ICNN", fit),
        ("fitted noise, JCBB", {**fit, "association": {**fit["association"], "method": "jcbb"}}),
        # wider range/bearing sigmas than the fit (the first setting tried): the camera's
        # errors are heavy-tailed, and a Gaussian fit to the inliers makes the gate too tight
        ("wide camera noise (configs/mrclam_wide.json), ICNN", _wide()),
    ):
        t0 = time.perf_counter()
        rep = run(log_dir, cfg, work / f"run_mrclam_{len(rows)}", work)
        run_dir = Path(rep["_dir"])
        rows[name] = {
            "ate": rep["slam"]["ate_rmse"],
            "final_error": rep["slam"]["final_error"],
            "dr_ate": rep["dead_reckoning"]["ate_rmse"],
            "dr_final_error": rep["dead_reckoning"]["final_error"],
            "landmarks": rep["landmarks"],
            "map_rmse": rep.get("map", {}).get("map_rmse"),
            "association": association_scores(log_dir, run_dir),
            "loops": rep["loops"],
            "nees_within_95": rep["slam"]["nees_within_95"],
            "seconds": time.perf_counter() - t0,
        }
        shutil.copy(run_dir / "figure.png", work / f"mrclam_{len(rows)}.png")
        print(name, json.dumps(rows[name]), flush=True)
    shutil.copy(work / "mrclam_2.png", RESULTS / "mrclam.png")  # the fitted ICNN run
    out["runs"] = rows
    out["loop_truth"] = logs.read_log(log_dir).meta["loops_gt"]
    out["true_landmarks"] = 15
    return out


def _wide() -> dict:
    return json.loads((CONFIGS / "mrclam_wide.json").read_text())


def stpere(work: Path, refit: bool) -> dict:
    src = SHARED / "stpere_marina"
    log_dir = work / "stpere"
    jaxslam("convert", "stpere", src, "--out", log_dir)
    nominal = json.loads((CONFIGS / "stpere.json").read_text())
    fit = fitted([log_dir], CONFIGS / "stpere.json", RESULTS / "real_data_stpere_noise.json", refit)
    out: dict = {"noise_start": nominal["noise"], "noise_fitted": fit["noise"]}
    runs = {}
    tracks = {}
    for name, cfg in (("nominal noise", nominal), ("fitted noise", fit)):
        rep = run(log_dir, cfg, work / f"run_stpere_{len(runs)}", work)
        runs[name] = track_errors(log_dir, Path(rep["_dir"]))
        tracks[name] = np.loadtxt(Path(rep["_dir"]) / "trajectory.tum", ndmin=2)[:, 1:3]
        print(name, json.dumps(runs[name]), flush=True)
    out["runs"] = runs
    # mounting evidence: the nominal filter on logs converted with each offset changed
    evidence = {}
    variants = {
        "authors' mounting (MTi -86 deg, DVL yaw 60 deg, roll 180 deg)": (-86.0, 60.0, 180.0),
        "without the MTi yaw offset": (0.0, 60.0, 180.0),
        "MTi offset with the opposite sign (+86 deg)": (86.0, 60.0, 180.0),
        "without the DVL yaw": (-86.0, 0.0, 180.0),
        "without the DVL roll": (-86.0, 60.0, 0.0),
    }
    best = _best_heading_offset(log_dir)
    variants[f"MTi offset fitted to DGPS ({best:.1f} deg)"] = (best, 60.0, 180.0)
    for name, (mti, yaw, roll) in variants.items():
        d = work / f"stpere_variant_{len(evidence)}"
        if d.exists():
            shutil.rmtree(d)
        jaxslam(
            "convert", "stpere", src, "--out", d, "--mti-yaw-offset", mti,
            "--dvl-yaw", yaw, "--dvl-roll", roll,
        )  # fmt: skip
        rep = run(d, nominal, work / f"run_stpere_variant_{len(evidence)}", work)
        evidence[name] = track_errors(d, Path(rep["_dir"]))
        if len(evidence) == len(variants):
            tracks[name] = np.loadtxt(Path(rep["_dir"]) / "trajectory.tum", ndmin=2)[:, 1:3]
        print(name, json.dumps(evidence[name]), flush=True)
    out["mounting"] = evidence
    # both fixes together: the fitted noise on the log converted with the DGPS-fitted offset
    rep = run(d, fit, work / "run_stpere_fitted_both", work)
    name = f"fitted noise, MTi offset fitted to DGPS ({best:.1f} deg)"
    runs[name] = track_errors(d, Path(rep["_dir"]))
    print(name, json.dumps(runs[name]), flush=True)
    out["raw_evidence"] = raw_evidence(src)
    out["heading_offset_fitted_deg"] = best
    _stpere_figure(logs.read_log(log_dir), tracks, RESULTS / "stpere.png")
    return out


def raw_evidence(src: Path) -> dict:
    """Checks of the frames on the raw St Pere files (plain numpy, independent of the
    converter's code): the sense of the MTi yaw, the DVL's own heading against it, the DVL
    velocity direction in its own frame, the MTi mounting seen in its accelerations, and the
    DVL unit."""
    from jaxslam.convert._text import read_table

    dvl, _ = read_table(next(src.glob("*_DVL.log")), (32,))
    mti, _ = read_table(next(src.glob("*_MTI.log")), (10,))
    gps, _ = read_table(next(src.glob("*_DGPS.log")), (10,))
    tm = mti[:, 0]
    yaw = np.unwrap(np.radians(mti[:, 3]))
    rate = np.diff(yaw) / np.diff(tm)
    slope, _ = np.polyfit(mti[1:, 6], rate, 1)
    ok = dvl[:, 14] == 1
    t = dvl[ok, 0]
    dvl_heading = np.radians(dvl[ok, 22])
    diff = np.angle(np.exp(1j * (dvl_heading - np.interp(t, tm, yaw))))
    mean_diff = np.angle(np.mean(np.exp(1j * diff)))
    v = dvl[ok, 11:13] / 100.0
    direction = np.angle(np.mean(np.exp(1j * np.arctan2(v[:, 1], v[:, 0]))))
    lat = np.floor(gps[:, 1] / 100) + np.mod(gps[:, 1], 100) / 60
    lon = np.floor(gps[:, 2] / 100) + np.mod(gps[:, 2], 100) / 60
    east = np.radians(lon - lon[0]) * 6378137.0 * np.cos(np.radians(lat[0]))
    north = np.radians(lat - lat[0]) * 6378137.0
    gps_speed = np.hypot(np.diff(east), np.diff(north)) / np.diff(gps[:, 0])
    # surge acceleration (gravity removed, sensor turned by a) against the rate of change of
    # the smoothed DVL surge velocity (DVL turned by its 60 deg / 180 deg mounting)
    roll, pitch = np.radians(mti[:, 1]), np.radians(mti[:, 2])
    acc = mti[:, 7:9] + 9.80665 * np.stack([-np.sin(pitch), np.sin(roll) * np.cos(pitch)], 1)
    c, s = math.cos(math.radians(60)), math.sin(math.radians(60))
    surge = c * v[:, 0] + s * v[:, 1]  # Rz(60) Rx(pi): x' = cos60 x + sin60 y
    grid = np.arange(t[0] + 30, t[-1] - 30, 1.0)
    width = 30
    smooth = np.convolve(surge, np.ones(width) / width, "same")
    dsurge = np.gradient(np.interp(grid, t, smooth), grid)
    corr = {}
    for a in (0.0, 86.0):
        ca, sa = math.cos(math.radians(a)), math.sin(math.radians(a))
        ax = ca * acc[:, 0] - sa * acc[:, 1]
        ax = np.convolve(ax, np.ones(7 * width) / (7 * width), "same")
        corr[f"{a:g}"] = float(np.corrcoef(np.interp(grid, tm, ax), dsurge)[0, 1])
    return {
        "yaw_rate_per_gyro_z": float(slope),
        "yaw_rate_gyro_z_correlation": float(np.corrcoef(mti[1:, 6], rate)[0, 1]),
        "dvl_heading_minus_mti_yaw_deg": float(np.degrees(mean_diff)),
        "dvl_heading_minus_mti_yaw_std_deg": float(
            np.degrees(np.std(np.angle(np.exp(1j * (diff - mean_diff)))))
        ),
        "dvl_velocity_direction_in_dvl_frame_deg": float(np.degrees(direction)),
        "surge_acceleration_correlation_by_mti_rotation_deg": corr,
        "dvl_median_speed_if_cm_per_s": float(np.median(np.hypot(v[:, 0], v[:, 1]))),
        "dgps_median_speed_moving": float(np.median(gps_speed[gps_speed > 0.05])),
    }


def _best_heading_offset(log_dir: Path) -> float:
    """The MTi yaw offset whose dead-reckoned DVL track (plain numpy integration of the valid
    pings, rotated by the compass heading) is closest to DGPS: golden-section search over
    -180..180 after a 1-degree scan. Uses the truth: evidence for the mounting, not an input to
    the filter."""
    log = logs.read_log(log_dir)
    meta = log.meta["frames"]
    t, vx, vy = log.dvl["t"], log.dvl["vx"], log.dvl["vy"]
    heading = np.interp(t, log.compass["t"], np.unwrap(log.compass["heading"]))
    gt = log.groundtruth
    dt = np.diff(t, prepend=t[0])

    def ate(offset_deg: float) -> float:
        # heading = pi/2 - (yaw + offset): changing the offset by d turns phi by -d
        phi = heading - math.radians(offset_deg - meta["mti_yaw_offset_deg"])
        c, s = np.cos(phi), np.sin(phi)
        x = np.cumsum((c * vx - s * vy) * dt)
        y = np.cumsum((s * vx + c * vy) * dt)
        px = np.interp(gt["t"], t, x)
        py = np.interp(gt["t"], t, y)
        px += gt["x"][0] - px[0]
        py += gt["y"][0] - py[0]
        return float(np.sqrt(np.mean((px - gt["x"]) ** 2 + (py - gt["y"]) ** 2)))

    scan = np.arange(-180.0, 180.0, 1.0)
    a = float(scan[int(np.argmin([ate(o) for o in scan]))])
    lo, hi = a - 1.0, a + 1.0
    g = (math.sqrt(5) - 1) / 2
    for _ in range(40):
        m1, m2 = hi - g * (hi - lo), lo + g * (hi - lo)
        if ate(m1) < ate(m2):
            hi = m2
        else:
            lo = m1
    return round((lo + hi) / 2, 2)


def _stpere_figure(log, tracks: dict, path: Path) -> None:
    plt = common.pyplot()
    fig, ax = plt.subplots(figsize=(7, 8), dpi=100)
    gt = log.groundtruth
    ax.plot(gt["x"], gt["y"], "g-", lw=1.5, label="DGPS")
    styles = ["k-", "b--", "m-."]
    for (name, xy), style in zip(tracks.items(), styles, strict=False):
        ax.plot(xy[:, 0], xy[:, 1], style, lw=1, label=f"filter, {name}")
    ax.plot(gt["x"][0], gt["y"][0], "go", label="start")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_title("St Pere marina (Ribas et al. 2007): DVL + MTi navigation against DGPS")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    common.save_figure(fig, path)


def table(res: dict) -> str:
    m = res["mrclam"]
    lines = [
        "MRCLAM dataset 7, robot 3 (Leung et al., IJRR 2011): noise fitted to the first "
        f"{m['fit_seconds']:g} s, scored on the whole log ({m['true_landmarks']} true landmarks; "
        f"loop truth r_gt {m['loop_truth']['r_gt']:.2f} m, l_min {m['loop_truth']['l_min']:.2f}"
        " m).",
        "",
    ]

    def mrclam_row(name: str, r: dict) -> str:
        a, lp = r["association"], r["loops"]
        s = lp.get("score", {})
        return (
            f"{name} | {r['ate']:.3f} | {r['dr_ate']:.3f} | {r['final_error']:.3f} | "
            f"{r['landmarks']} | {a['precision']:.3f} | {a['recall']:.3f} | "
            f"{lp['detections']} ({s.get('tp', 0):.0f}/{s.get('fp', 0):.0f}/"
            f"{s.get('fn', 0):.0f}) | {s.get('f1', float('nan')):.3f}"
        )

    lines += common.md_table(
        "run | ATE [m] | dead reckoning ATE [m] | final error [m] | landmarks | association "
        "precision | association recall | loop detections (TP/FP/FN) | loop F1",
        (mrclam_row(name, r) for name, r in m["runs"].items()),
    )
    s = res["stpere"]
    lines += [
        "",
        "St Pere marina (Ribas et al. 2007), navigation only (DVL + MTi) against DGPS:",
        "",
        *common.md_table(
            "run | ATE [m] | final error [m] | max error [m] | drift [% of distance]",
            (
                f"{name} | {r['ate_rmse']:.2f} | {r['final_error']:.2f} | {r['max_error']:.2f} | "
                f"{r['drift_percent']:.2f}"
                for name, r in {**s["runs"], **s["mounting"]}.items()
            ),
        ),
    ]
    noise = ("compass_std", "dvl_std", "heading_process_std", "velocity_process_std")
    fitn = s["noise_fitted"]
    se = fitn.get("standard_errors", {})
    start = s["noise_start"]
    lines += [
        "",
        *common.md_table(
            "St Pere noise | nominal | fitted (± standard error)",
            (
                f"{k} | {_fmt(start.get(k, start.get(_alias(k))))} | {_fmt(fitn.get(k))} "
                f"± {_fmt(se.get(k))}"
                for k in noise
            ),
        ),
    ]
    return "\n".join(lines)


def _alias(name: str) -> str:
    """The deprecated short name of a noise setting (results written before the long names)."""
    return {
        "compass_std": "r_heading",
        "dvl_std": "r_vel",
        "heading_process_std": "q_phi",
        "velocity_process_std": "q_v",
    }[name]


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, list):
        return "[" + ", ".join(f"{x:.4g}" for x in v) + "]"
    return f"{v:.4g}"


def main(argv=None) -> None:
    ap = common.parser(__doc__)
    ap.add_argument("--work", default=str(RESULTS / "real_data_work"), help="scratch folder")
    ap.add_argument(
        "--fit-seconds",
        type=finite_float(0, lo_open=True),
        default=200.0,
        help="MRCLAM fit excerpt",
    )
    ap.add_argument("--refit", action="store_true", help="fit the noise again")
    ap.add_argument("--only", choices=("mrclam", "stpere"), default=None, help="one dataset")
    ap.add_argument(
        "--readme",
        action="store_true",
        help="no runs: write real_data.json's tables into docs/real-data.md (a full run does this)",
    )
    args = ap.parse_args(argv)
    if args.readme:
        write_tables(json.loads((RESULTS / "real_data.json").read_text()))
        return
    work = Path(args.work)
    for part in ("mrclam", "stpere"):
        (work / part).mkdir(parents=True, exist_ok=True)
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / "real_data.json"

    def save(key: str, value: dict) -> dict:
        res = json.loads(path.read_text()) if path.is_file() else {}  # another part may have run
        res[key] = value
        common.write_json(path, res, indent=1)
        return res

    res: dict = {}
    if args.only in (None, "mrclam"):
        res = save("mrclam", mrclam(work / "mrclam", args.fit_seconds, args.refit))
    if args.only in (None, "stpere"):
        res = save("stpere", stpere(work / "stpere", args.refit))
    if "mrclam" in res and "stpere" in res:
        print(write_tables(res))


def write_tables(res: dict) -> str:
    """The tables into real_data.md and between docs/real-data.md's ``<!-- real_data -->`` markers,
    so that no table there predates the code that made it."""
    md = table(res)
    logs.write_text_atomic(RESULTS / "real_data.md", md + "\n")
    if logs.replace_marked_block(ROOT / "docs" / "real-data.md", "real_data", md):
        print(f"[real_data] wrote {ROOT / 'docs' / 'real-data.md'}", flush=True)
    return md


if __name__ == "__main__":
    main()
