"""All five robots of UTIAS MRCLAM dataset 7 (Leung, Halpern, Barfoot, Liu, IJRR 2011), each its
own mission, one config for all, with the command line a user would type.

    python experiments/mrclam_robots.py            # convert, fit (cached), run, table
    python experiments/mrclam_robots.py --refit    # fit the noise again
    python experiments/mrclam_robots.py --table    # the table again from the JSON, no runs

The noise is fitted by ``jaxslam fit-noise`` to the first ``--fit-seconds`` of robot 3 (the
Student-t model: its scale and degrees of freedom with the rest; the labels from the config's
own ICNN association, never the barcodes), starting from ``experiments/configs/
mrclam_student_t.json``. Then ``jaxslam run --smooth`` on the five whole logs in one batched
call, for each configuration of :data:`RUNS`; scored against the Vicon track (ATE of the
causal and the smoothed track, dead reckoning), the map against the 15 surveyed landmarks
(RMSE of the mapped ones, landmarks in the map), the association against the barcode
subjects (precision / recall, as in ``experiments/real_data.py``) and the wall time.

Writes experiments/results/mrclam_robots.json and mrclam_robots.md (and the table into
docs/real-data.md between its ``<!-- mrclam_robots -->`` markers).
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
from real_data import association_scores, head, jaxslam

from jaxslam import logs
from jaxslam.argtypes import finite_float

ROBOTS = (1, 2, 3, 4, 5)
FIT_ROBOT = 3
START = CONFIGS / "mrclam_student_t.json"
WIDE = CONFIGS / "mrclam_wide.json"
# The odometry's heading noise fitted against Vicon on all five robots (docs/model.md): a
# small density going straight and a part that grows with the angle turned
TURN = {"heading_process_std": 0.012, "heading_turn_std": 0.15}


def _with(config: dict, **sections) -> dict:
    out = json.loads(json.dumps(config))
    for name, values in sections.items():
        out.setdefault(name, {}).update(values)
    return out


def runs(fitted: dict) -> dict[str, dict]:
    """The configurations compared (name -> config JSON)."""
    wide = json.loads(WIDE.read_text())
    exclusive = {"exclusive_returns": True}
    start = json.loads(START.read_text())
    return {
        "Gaussian, wide camera noise (configs/mrclam_wide.json), ICNN": wide,
        "Student-t, start (configs/mrclam_student_t.json), ICNN": start,
        "Student-t, start, ICNN, exclusive returns": _with(start, association=exclusive),
        "Student-t, start, ICNN, exclusive returns, FEJ": _with(
            start, association=exclusive, filter={"jacobians": "fej"}
        ),
        "Student-t, start, ICNN, exclusive returns, heading noise from turns": _with(
            start, association=exclusive, noise=TURN
        ),
        "Student-t, start, known association (barcodes)": _with(
            start, association={"method": "known"}
        ),
        "Student-t, start, known association, heading noise from turns": _with(
            start, association={"method": "known"}, noise=TURN
        ),
        "Student-t, fitted (robot 3, first 200 s), ICNN": fitted,
        "Student-t, fitted, ICNN, exclusive returns": _with(fitted, association=exclusive),
        "Student-t, fitted, JCBB, exclusive returns": _with(
            fitted, association={**exclusive, "method": "jcbb"}
        ),
        "Student-t, fitted, ICNN, exclusive returns, gyro bias state": _with(
            fitted, association=exclusive, model={"gyro_bias": True}
        ),
        "Student-t, fitted, known association (barcodes)": _with(
            fitted, association={"method": "known"}
        ),
        "Gaussian, wide, known association": _with(wide, association={"method": "known"}),
    }


def wrong_fusions(log_dir: Path, run_dir: Path) -> dict:
    """Where the wrong fusions go (labels as in :func:`real_data.association_scores`): the
    share whose return's landmark and the map landmark's label are within 0.3 m (the same
    cluster) and the share whose true landmark had no map landmark yet (merged into a
    neighbour rather than started)."""
    log = logs.read_log(log_dir)
    truth = log.sonar["landmark_id"]
    lm = log.landmarks
    where = {int(i): (x, y) for i, x, y in zip(lm["id"], lm["x"], lm["y"], strict=True)}
    with open(run_dir / "associations.csv") as fh:
        rows = list(csv.DictReader(fh))
    label: dict[int, int] = {}
    wrong = cluster = unmapped = 0
    for row, subject in zip(rows, truth, strict=True):
        uid = int(row["map_id"])
        if row["status"] == "new":
            label[uid] = int(subject)
        elif row["status"] == "fused" and label.get(uid) != subject:
            wrong += 1
            a, b = where[label[uid]], where[int(subject)]
            cluster += math.hypot(a[0] - b[0], a[1] - b[1]) < 0.3
            unmapped += int(subject) not in label.values()
    return {
        "wrong": wrong,
        "within_cluster": cluster / max(wrong, 1),
        "true_landmark_unmapped": unmapped / max(wrong, 1),
    }


def convert(work: Path) -> dict[int, Path]:
    dirs = {}
    for r in ROBOTS:
        dirs[r] = work / f"robot{r}"
        jaxslam("convert", "mrclam", SHARED / "mrclam7", "--robot", r, "--out", dirs[r])
    return dirs


def fit(log_dir: Path, work: Path, seconds: float, refit: bool, rounds: int, steps: int) -> dict:
    cached = RESULTS / "mrclam_robots_noise.json"
    if cached.is_file() and not refit:
        return json.loads(cached.read_text())
    short = head(log_dir, work / "fit_excerpt", seconds)
    started = time.perf_counter()
    jaxslam(
        "fit-noise",
        short,
        "--config",
        START,
        "--out",
        cached,
        "--max-rounds",
        rounds,
        "--max-steps",
        steps,
    )
    cfg = json.loads(cached.read_text())
    cfg["comment"] = {
        "by": "experiments/mrclam_robots.py",
        "fit": f"jaxslam fit-noise on the first {seconds:g} s of MRCLAM 7 robot {FIT_ROBOT}, "
        f"{rounds} association rounds of at most {steps} BFGS steps",
        "seconds": round(time.perf_counter() - started, 1),
    }
    common.write_json(cached, cfg, indent=1)
    return cfg


def run_all(dirs: dict[int, Path], config: dict, out: Path, work: Path) -> dict:
    path = work / f"{out.name}.config.json"
    common.write_json(path, config, indent=1)
    if out.exists():
        shutil.rmtree(out)
    started = time.perf_counter()
    jaxslam("run", *[dirs[r] for r in ROBOTS], "--out", out, "--config", path, "--smooth")
    seconds = time.perf_counter() - started
    per_robot = {}
    for r in ROBOTS:
        (folder,) = [p for p in out.iterdir() if p.name.endswith(f"robot{r}")]
        rep = json.loads((folder / "report.json").read_text())
        assoc = association_scores(dirs[r], folder)
        wrong = wrong_fusions(dirs[r], folder)
        per_robot[r] = {
            "ate": rep["slam"]["ate_rmse"],
            "ate_smoothed": rep["smoothed"]["ate_rmse"],
            "ate_aligned": rep["slam"]["ate_rmse_se2_aligned"],
            "ate_dead_reckoning": rep["dead_reckoning"]["ate_rmse"],
            "map_rmse": rep.get("map", {}).get("map_rmse"),
            "landmarks": rep["landmarks"],
            "true_landmarks_mapped": rep.get("map", {}).get("true_landmarks_mapped"),
            "precision": assoc["precision"],
            "recall": assoc["recall"],
            "duplicates": assoc["duplicates"],
            "wrong_within_cluster": wrong["within_cluster"],
            "wrong_true_unmapped": wrong["true_landmark_unmapped"],
            "seconds": seconds,
        }
    ate = [v["ate"] for v in per_robot.values()]
    return {
        "robots": per_robot,
        "median_ate": float(np.median(ate)),
        "median_ate_smoothed": float(np.median([v["ate_smoothed"] for v in per_robot.values()])),
        "median_ate_aligned": float(np.median([v["ate_aligned"] for v in per_robot.values()])),
        "better_than_dead_reckoning": int(
            sum(v["ate"] < v["ate_dead_reckoning"] for v in per_robot.values())
        ),
        "seconds": seconds,
        "seconds_note": "one jaxslam run of all five logs (filter, dead reckoning, smoother), "
        "compilation included, 2-core CPU",
    }


def _f(v, digits=3) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def table(res: dict) -> str:
    lines = [
        "MRCLAM dataset 7, robots 1-5 (Leung et al., IJRR 2011): one config for all five, "
        f"noise fitted on robot {FIT_ROBOT}'s first {res['fit_seconds']:g} s; ATE against Vicon "
        "[m], causal / smoothed (`run --smooth`) / dead reckoning, and the causal track's after "
        "its least-squares SE(2) alignment onto Vicon (evo's `-a`: the error left once a "
        "rotation of the whole map and track is taken out); map RMSE of the mapped "
        "landmarks [m]; association precision / recall against the barcodes.",
        "",
    ]
    head_row = ["run", "median ATE", "median smoothed", "median aligned",
                "robots better than DR", "time [s]"]  # fmt: skip
    rows = [
        [name, _f(r["median_ate"]), _f(r["median_ate_smoothed"]),
         _f(r.get("median_ate_aligned")), f"{r['better_than_dead_reckoning']}/5",
         _f(r["seconds"], 0)]
        for name, r in res["runs"].items()
    ]  # fmt: skip
    lines += common.md_table(head_row, rows)
    for name, r in res["runs"].items():
        lines += ["", f"**{name}**", ""]
        per = ["robot", "ATE", "smoothed", "aligned", "DR", "map RMSE", "landmarks", "precision",
               "recall", "wrong: same cluster", "wrong: true one unmapped"]  # fmt: skip
        lines += common.md_table(
            per,
            (
                [
                    k,
                    _f(v["ate"]),
                    _f(v["ate_smoothed"]),
                    _f(v.get("ate_aligned")),
                    _f(v["ate_dead_reckoning"]),
                    _f(v["map_rmse"]),
                    str(v["landmarks"]),
                    _f(v["precision"]),
                    _f(v["recall"]),
                    _f(v["wrong_within_cluster"], 2),
                    _f(v["wrong_true_unmapped"], 2),
                ]
                for k, v in r["robots"].items()
            ),  # fmt: skip
        )
    fitted = res["fitted_noise"]
    lines += [
        "",
        "Fitted noise (robot 3, first 200 s): "
        + ", ".join(
            f"{k} {_f(v if not isinstance(v, list) else v[0], 4)}" for k, v in fitted.items()
        ),
    ]
    return "\n".join(lines)


def write_tables(res: dict) -> str:
    md = table(res)
    logs.write_text_atomic(RESULTS / "mrclam_robots.md", md + "\n")
    logs.replace_marked_block(ROOT / "docs" / "real-data.md", "mrclam_robots", md)
    return md


def main(argv=None) -> None:
    ap = common.parser(__doc__)
    ap.add_argument("--work", default=str(RESULTS / "mrclam_robots_work"), help="scratch folder")
    ap.add_argument(
        "--fit-seconds", type=finite_float(0, lo_open=True), default=200.0, help="fit excerpt"
    )
    ap.add_argument("--refit", action="store_true", help="fit the noise again")
    # about 13 s per BFGS step on a 2-core CPU (the Student-t fit of 4000 steps): the
    # defaults keep the fit near 15 minutes
    ap.add_argument("--fit-rounds", type=int, default=2, help="fit-noise --max-rounds")
    ap.add_argument("--fit-steps", type=int, default=20, help="fit-noise --max-steps")
    ap.add_argument("--table", action="store_true", help="no runs: the tables from the JSON")
    ap.add_argument(
        "--only", default=None, help="run only the configurations whose name contains this"
    )
    args = ap.parse_args(argv)
    path = RESULTS / "mrclam_robots.json"
    if args.table:
        print(write_tables(json.loads(path.read_text())))
        return
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    dirs = convert(work)
    fitted = fit(
        dirs[FIT_ROBOT], work, args.fit_seconds, args.refit, args.fit_rounds, args.fit_steps
    )
    res = json.loads(path.read_text()) if path.is_file() else {}
    res.update(
        fit_seconds=args.fit_seconds,
        fitted_noise={k: fitted["noise"][k] for k in fitted["noise"]["standard_errors"]},
    )
    res.setdefault("runs", {})
    configs = runs(fitted)
    for i, (name, config) in enumerate(configs.items()):
        if args.only is not None and args.only not in name:
            continue
        print(f"mrclam_robots: run {i + 1}/{len(configs)}: {name}", flush=True)
        res["runs"][name] = run_all(dirs, config, work / f"run{i}", work)
        common.write_json(path, res, indent=1)  # progress kept after every run
    res["runs"] = {k: res["runs"][k] for k in configs if k in res["runs"]}
    common.write_json(path, res, indent=1)
    print(write_tables(res))


if __name__ == "__main__":
    main()
