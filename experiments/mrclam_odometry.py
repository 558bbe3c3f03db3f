"""The MRCLAM robots' odometry against Vicon (Leung, Halpern, Barfoot, Liu, IJRR 2011): how
its heading error grows, and when it is stamped. numpy only, a few seconds.

    python experiments/mrclam_odometry.py

For each robot of dataset 7, over windows of ``--window`` seconds (every 0.5 s):
- the heading error of the integrated yaw rate, ``e = (odometry's heading change) - (Vicon's)``;
- the least-squares fit of ``E[e^2] = q_phi^2 T + q_turn^2 |turned|`` (``|turned|`` the angle
  the odometry turned in the window), i.e. ``heading_process_std`` and ``heading_turn_std`` of
  ``docs/model.md``, weighted by the fitted variance (two passes), with the standard deviation
  of the normalized errors and their share beyond 3 sigma; and the constant density alone
  (``q_turn = 0``) for comparison, with its errors split by the angle turned;
- the time shift of the odometry that best matches Vicon's heading changes (the odometry is
  a velocity command: the robot carries it out later).

Writes experiments/results/mrclam_odometry.json and .md, and the table into docs/real-data.md
between its ``<!-- mrclam_odometry -->`` markers.
"""

from __future__ import annotations

import numpy as np
from common import RESULTS, ROOT, SHARED, md_table, parser, write_json, write_text

from jaxslam import logs

ROBOTS = (1, 2, 3, 4, 5)
LAGS = np.round(np.arange(-0.5, 0.501, 0.025), 3)


def _load(robot: int):
    base = SHARED / "mrclam7"
    odo = np.loadtxt(base / f"Robot{robot}_Odometry.dat", comments="#")
    gt = np.loadtxt(base / f"Robot{robot}_Groundtruth.dat", comments="#")
    return odo, gt


def windows(odo, gt, window: float, lag: float = 0.0, every: float = 0.5):
    """(e, T, |turned|) per window: the odometry's heading change minus Vicon's over
    ``window`` seconds, the odometry stamped ``lag`` seconds later than recorded."""
    t = odo[:, 0]
    dt = np.diff(t)
    heading = np.concatenate([[0.0], np.cumsum(odo[:-1, 2] * dt)])
    turned = np.concatenate([[0.0], np.cumsum(np.abs(odo[:-1, 2]) * dt)])
    vicon = np.interp(t + lag, gt[:, 0], np.unwrap(gt[:, 3]))
    starts = np.arange(t[0], t[-1] - window, every)
    i = np.searchsorted(t, starts)
    j = np.searchsorted(t, t[i] + window)
    ok = j < len(t)
    i, j = i[ok], j[ok]
    e = (heading[j] - heading[i]) - (vicon[j] - vicon[i])
    return e, t[j] - t[i], turned[j] - turned[i]


def fit_density(e, span, turned, turn: bool) -> dict:
    """Weighted least squares of e^2 on (T, |turned|) (or T alone), two passes."""
    design = np.stack([span, turned], 1) if turn else span[:, None]
    weight = np.ones_like(e)
    coef = np.zeros(design.shape[1])
    for _ in range(2):
        coef = np.linalg.lstsq(design * weight[:, None], e**2 * weight, rcond=None)[0]
        coef = np.maximum(coef, 1e-12)
        weight = 1.0 / (design @ coef)
    z = e / np.sqrt(design @ coef)
    out = {
        "heading_process_std": float(np.sqrt(coef[0])),
        "heading_turn_std": float(np.sqrt(coef[1])) if turn else 0.0,
        "z_std": float(np.std(z)),
        "z_beyond_3": float(np.mean(np.abs(z) > 3)),
    }
    if not turn:  # how the constant density fits straight runs and turns
        for name, lo, hi in (("straight", 0.0, 0.05), ("turning", 0.2, np.inf)):
            q = (turned >= lo) & (turned < hi)
            out[f"z_std_{name}"] = float(np.std(z[q])) if q.any() else None
    return out


def best_lag(odo, gt, window: float) -> dict:
    stds = [float(np.std(windows(odo, gt, window, lag)[0])) for lag in LAGS]
    k = int(np.argmin(stds))
    at_0 = stds[int(np.argmin(abs(LAGS)))]
    return {"lag": float(LAGS[k]), "std_at_lag": stds[k], "std_at_0": at_0}


def table(res: dict) -> str:
    w = res["window"]
    lines = [
        f"MRCLAM dataset 7, odometry heading against Vicon over {w:g} s windows: the fit of "
        "`heading_process_std` [rad/sqrt(s)] with and without `heading_turn_std` "
        "[rad/sqrt(rad)], the standard deviation of the normalized errors (1 for a right "
        "model; straight: windows turning < 0.05 rad, turning: > 0.2 rad) and their share "
        "beyond 3 sigma; the odometry's time shift that best matches Vicon [s].",
        "",
    ]
    head = ["robot", "constant: heading_process_std", "z std straight / turning",
            "with turns: heading_process_std", "heading_turn_std", "z std", "beyond 3 sigma",
            "best shift", "error std at 0 / at shift [rad]"]  # fmt: skip
    rows = []
    for r, v in res["robots"].items():
        c, t, lag = v["constant"], v["turn"], v["lag"]
        rows.append([
            r, f"{c['heading_process_std']:.4f}",
            f"{c['z_std_straight']:.2f} / {c['z_std_turning']:.2f}",
            f"{t['heading_process_std']:.4f}", f"{t['heading_turn_std']:.3f}",
            f"{t['z_std']:.2f}", f"{t['z_beyond_3']:.3f}", f"{lag['lag']:+.3f}",
            f"{lag['std_at_0']:.4f} / {lag['std_at_lag']:.4f}",
        ])  # fmt: skip
    return "\n".join(lines + md_table(head, rows))


def main(argv=None) -> None:
    ap = parser(__doc__)
    ap.add_argument("--window", type=float, default=1.0, help="window length [s]")
    args = ap.parse_args(argv)
    res = {"window": args.window, "robots": {}}
    for r in ROBOTS:
        odo, gt = _load(r)
        e, span, turned = windows(odo, gt, args.window)
        res["robots"][str(r)] = {
            "constant": fit_density(e, span, turned, turn=False),
            "turn": fit_density(e, span, turned, turn=True),
            "lag": best_lag(odo, gt, args.window),
        }
        print(f"mrclam_odometry: robot {r} done", flush=True)
    write_json(RESULTS / "mrclam_odometry.json", res, indent=1)
    md = table(res)
    write_text(RESULTS / "mrclam_odometry.md", md + "\n")
    logs.replace_marked_block(ROOT / "docs" / "real-data.md", "mrclam_odometry", md)
    print(md)


if __name__ == "__main__":
    main()
