"""St Pere marina with the bias states: DGPS as position fixes during the first 10 minutes
only, then DVL + MTi alone (issue 20).

    python experiments/stpere_bias.py            # convert, run, table
    python experiments/stpere_bias.py --readme   # no runs: the table into docs/real-data.md

The log is converted with the authors' mounting (MTi -86 deg) and ``--dgps-fixes 600
--dgps-std 1``; the filter is experiments/configs/stpere.json's nominal noise with the bias
states of ``MODELS`` and their noise of ``BIAS_NOISE`` (chosen a priori for a real vehicle, not
on this log: see docs/real-data.md). Drift: the final error against DGPS over the distance
travelled after the fixes end (and, as in real_data.py, over the whole log's distance).
Writes experiments/results/stpere_bias.json and stpere_bias.md.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import common
import numpy as np
from common import CONFIGS, RESULTS, ROOT, SHARED
from real_data import jaxslam, run

from jaxslam import defaults, logs, metrics

FIX_SECONDS = 600.0
DGPS_STD = 1.0  # [m] per axis: a DGPS position, with margin for its correlated error
# A priori for a real AUV, not fitted to this log: the project's defaults
# (jaxslam.defaults.BIAS_NOISE: a compass mounted within 5 deg, a DVL scale within 2 %, a
# MEMS-class gyro bias)
BIAS_NOISE = dict(defaults.BIAS_NOISE)
MODELS = {
    "fixes 10 min, no bias states": {},
    "fixes 10 min, compass bias": {"compass_bias": True},
    "fixes 10 min, compass bias + DVL scale": {"compass_bias": True, "dvl_scale": True},
    "fixes 10 min, compass bias + DVL scale + gyro bias": {
        "compass_bias": True,
        "dvl_scale": True,
        "gyro_bias": True,
    },
}


def segment_errors(log_dir: Path, run_dir: Path, t_end: float) -> dict:
    log = logs.read_log(log_dir)
    est = np.loadtxt(run_dir / "trajectory.tum", ndmin=2)
    gt = log.groundtruth
    truth, inside = metrics.interpolate_truth(gt, est[:, 0])
    err = np.hypot(*(est[inside, 1:3] - truth[inside, :2]).T)
    t = est[inside, 0]
    step = np.hypot(np.diff(gt["x"]), np.diff(gt["y"]))
    after = gt["t"][1:] > t_end
    travelled_after = float(step[after].sum())
    return {
        "final_error": float(err[-1]),
        "error_at_fix_end": float(err[np.searchsorted(t, t_end)]),
        "ate_after_fixes": float(np.sqrt(np.mean(err[t > t_end] ** 2))),
        "distance_after_fixes": travelled_after,
        "distance_travelled": float(step.sum()),
        "drift_percent_after_fixes": 100.0 * float(err[-1]) / travelled_after,
        "drift_percent": 100.0 * float(err[-1]) / float(step.sum()),
    }


def final_biases(run_dir: Path) -> dict:
    path = run_dir / "biases.csv"
    if not path.is_file():
        return {}
    with open(path) as fh:
        header = fh.readline().strip().split(",")
    last = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)[-1]
    return {h: float(v) for h, v in zip(header, last, strict=True) if h != "t"}


def experiment(work: Path) -> dict:
    log_dir = work / "stpere_fixes"
    jaxslam(
        "convert", "stpere", SHARED / "stpere_marina", "--out", log_dir,
        "--dgps-fixes", FIX_SECONDS, "--dgps-std", DGPS_STD,
    )  # fmt: skip
    t_end = float(logs.read_log(log_dir).imu["t"][0]) + FIX_SECONDS
    nominal = json.loads((CONFIGS / "stpere.json").read_text())
    out: dict = {"fix_seconds": FIX_SECONDS, "dgps_std": DGPS_STD, "bias_noise": BIAS_NOISE}
    runs = {}
    for k, (name, model) in enumerate(MODELS.items()):
        cfg = json.loads(json.dumps(nominal))
        cfg["model"] = model
        cfg["noise"].update(BIAS_NOISE)
        rep = run(log_dir, cfg, work / f"run_stpere_bias_{k}", work)
        runs[name] = {
            **segment_errors(log_dir, Path(rep["_dir"]), t_end),
            "biases": final_biases(Path(rep["_dir"])),
        }
        print(name, json.dumps(runs[name]), flush=True)
    out["runs"] = runs
    prior = RESULTS / "real_data.json"
    if prior.is_file():
        s = json.loads(prior.read_text())["stpere"]
        out["reference"] = {
            "authors' mounting, no fixes, no bias states": s["mounting"][next(iter(s["mounting"]))],
            "offset fitted to the whole DGPS track": s["mounting"][list(s["mounting"])[-1]],
            "heading_offset_fitted_deg": s["heading_offset_fitted_deg"],
        }
    return out


def table(res: dict) -> str:
    lines = [
        f"St Pere marina (Ribas et al. 2007): DGPS fixes (std {res['dgps_std']:g} m) for the first "
        f"{res['fix_seconds']:g} s only, then DVL + MTi alone; authors' mounting (MTi -86 deg).",
        "",
        *common.md_table(
            "run | error at fix end [m] | final error [m] | ATE after fixes [m] | "
            "drift after fixes [% of distance after] | drift [% of whole distance]",
            (
                f"{n} | {r['error_at_fix_end']:.2f} | {r['final_error']:.2f} | "
                f"{r['ate_after_fixes']:.2f} | {r['drift_percent_after_fixes']:.2f} | "
                f"{r['drift_percent']:.2f}"
                for n, r in res["runs"].items()
            ),
        ),
    ]
    ref = res.get("reference")
    if ref:
        a, f = (
            ref["authors' mounting, no fixes, no bias states"],
            ref["offset fitted to the whole DGPS track"],
        )
        lines += [
            "",
            f"References (real_data.py, no fixes, no bias states, whole log): authors' mounting "
            f"{a['drift_percent']:.2f} %, MTi offset fitted to the whole DGPS track "
            f"({ref['heading_offset_fitted_deg']:.1f} deg) {f['drift_percent']:.2f} %.",
        ]
    rows = []
    offset = None if not ref else ref["heading_offset_fitted_deg"] + 86.0
    for n, r in res["runs"].items():
        b = r["biases"]
        if "compass_bias" not in b:
            continue
        cb, cs = math.degrees(b["compass_bias"]), math.degrees(b["compass_bias_std"])
        gyro = (
            f"{math.degrees(b['gyro_bias']):.4f} ± {math.degrees(b['gyro_bias_std']):.4f}"
            if "gyro_bias" in b
            else "-"
        )
        scale = f"{b['dvl_scale']:.4f} ± {b['dvl_scale_std']:.4f}" if "dvl_scale" in b else "-"
        rows.append(f"{n} | {cb:.2f} ± {cs:.2f} | {scale} | {gyro}")
    if rows:
        note = (
            f" (fitted offset: {offset:.1f} deg from the authors' mounting, i.e. a compass bias of "
            f"{offset:.1f} deg in the filter's ccw heading)"
            if offset is not None
            else ""
        )
        lines += [
            "",
            f"Final bias estimates ± std{note}:",
            "",
            *common.md_table("run | compass bias [deg] | DVL scale | gyro bias [deg/s]", rows),
        ]
    return "\n".join(lines)


def write_tables(res: dict) -> str:
    md = table(res)
    logs.write_text_atomic(RESULTS / "stpere_bias.md", md + "\n")
    if logs.replace_marked_block(ROOT / "docs" / "real-data.md", "stpere_bias", md):
        print(f"[stpere_bias] wrote {ROOT / 'docs' / 'real-data.md'}", flush=True)
    return md


def main(argv=None) -> None:
    ap = common.parser(__doc__)
    ap.add_argument("--work", default=str(RESULTS / "real_data_work"), help="scratch folder")
    ap.add_argument("--readme", action="store_true", help="no runs: the table into the docs")
    args = ap.parse_args(argv)
    path = RESULTS / "stpere_bias.json"
    if not args.readme:
        work = Path(args.work) / "stpere_bias"
        work.mkdir(parents=True, exist_ok=True)
        common.write_json(path, experiment(work), indent=1)
    print(write_tables(json.loads(path.read_text())))


if __name__ == "__main__":
    main()
