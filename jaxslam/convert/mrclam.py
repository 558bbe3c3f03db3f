"""UTIAS MRCLAM (Leung, Halpern, Barfoot, Liu, IJRR 2011): one robot of one dataset to a
mission log.

Mapping (documented in docs/real-data.md):
- ``RobotN_Odometry.dat`` (t, v, w): the DVL reads ``vx = v, vy = 0``; the IMU yaw rate is
  ``wz = w``; the IMU surge acceleration is the forward difference of ``v`` (``ax_k =
  (v_{k+1} - v_k) / (t_{k+1} - t_k)``, 0 on the last sample and between equal stamps), so that
  integrating the controls reproduces the odometry speed; ``ay = 0``. ``accel="zero"`` writes
  zeros instead and leaves the speed to the DVL updates.
- ``RobotN_Measurement.dat`` (t, barcode, range, bearing): barcodes are mapped to subjects by
  ``Barcodes.dat``; subjects listed in ``Landmark_Groundtruth.dat`` become sonar returns with
  ``landmark_id`` = subject (for scoring only); other robots and unknown barcodes (misreads)
  are dropped and counted in ``mission.json``.
- ``RobotN_Groundtruth.dat`` (Vicon): ``groundtruth.csv``; the initial pose is the Vicon pose
  interpolated at the first odometry stamp. No compass.
- Time stamps stay Unix seconds.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from jaxslam.convert._text import check_time, rate_hz, read_table
from jaxslam.convert.truth import revisit_truth
from jaxslam.logs import LogFormatError, MissionLog

CITATION = (
    "K. Y. K. Leung, Y. Halpern, T. D. Barfoot, H. H. T. Liu, 'The UTIAS Multi-Robot "
    "Cooperative Localization and Mapping Dataset', IJRR 30(8), 2011"
)


def _interp_pose(t: np.ndarray, gt_t: np.ndarray, gt: np.ndarray) -> np.ndarray:
    heading = np.unwrap(gt[:, 2])
    out = np.stack([np.interp(t, gt_t, gt[:, 0]), np.interp(t, gt_t, gt[:, 1])], axis=-1)
    h = np.interp(t, gt_t, heading)
    return np.concatenate([out, np.angle(np.exp(1j * h))[..., None]], axis=-1)


def convert_mrclam(
    dataset_dir: str | os.PathLike,
    robot: int,
    *,
    accel: str = "difference",
    r_gt: float | None = None,
    l_min: float | None = None,
) -> MissionLog:
    """Read robot ``robot`` of an MRCLAM dataset directory and return its mission log.

    Raises:
      LogFormatError: a file is missing or a line is malformed (file and line named).
      ValueError: bad arguments.
    """
    root = Path(dataset_dir)
    if not root.is_dir():
        raise LogFormatError(root, "not a directory (expected an MRCLAM dataset directory)")
    if accel not in ("difference", "zero"):
        raise ValueError(f"accel must be 'difference' or 'zero', got {accel!r}")
    robot = int(robot)
    prefix = f"Robot{robot}_"
    odo_path = root / f"{prefix}Odometry.dat"
    if not odo_path.is_file():
        found = sorted(p.name.split("_")[0] for p in root.glob("Robot*_Odometry.dat"))
        raise LogFormatError(
            odo_path, f"required file is missing (robots found: {', '.join(found) or 'none'})"
        )

    barcodes, _ = read_table(root / "Barcodes.dat", (2,))
    landmarks, lm_lines = read_table(root / "Landmark_Groundtruth.dat", (3, 5))
    odo, odo_lines = read_table(odo_path, (3,))
    meas_path = root / f"{prefix}Measurement.dat"
    meas, meas_lines = read_table(meas_path, (4,))
    gt_path = root / f"{prefix}Groundtruth.dat"
    gt, gt_lines = read_table(gt_path, (4,))
    for path, table, lines in (
        (odo_path, odo, odo_lines),
        (meas_path, meas, meas_lines),
        (gt_path, gt, gt_lines),
    ):
        check_time(path, table[:, 0], lines)

    subject_of = {int(b): int(s) for s, b in barcodes}
    landmark_ids = landmarks[:, 0].astype(np.int64)
    if len(set(landmark_ids.tolist())) != len(landmark_ids):
        dup = next(i for i, s in enumerate(landmark_ids) if s in landmark_ids[:i])
        raise LogFormatError(
            root / "Landmark_Groundtruth.dat",
            f"duplicate subject {landmark_ids[dup]}",
            int(lm_lines[dup]),
        )
    subject = np.array([subject_of.get(int(round(b)), -1) for b in meas[:, 1]], dtype=np.int64)
    is_landmark = np.isin(subject, landmark_ids)
    unknown = subject < 0
    dropped_robots = int(np.sum(~is_landmark & ~unknown))
    dropped_unknown = int(np.sum(unknown))
    unknown_barcodes = sorted({int(round(b)) for b in meas[unknown, 1]})

    t, v, w = odo.T
    ax = np.zeros_like(v)
    if accel == "difference":
        dt = np.diff(t)
        ax[:-1] = np.where(dt > 0, np.diff(v) / np.where(dt > 0, dt, 1.0), 0.0)
    t0 = t[0]
    if gt[0, 0] > t0 or gt[-1, 0] < t0:
        raise LogFormatError(gt_path, f"ground truth does not cover the first odometry stamp {t0}")
    initial = _interp_pose(np.asarray([t0]), gt[:, 0], gt[:, 1:])[0]

    m = meas[is_landmark]
    sonar = {
        "t": m[:, 0],
        "range": m[:, 2],
        "bearing": m[:, 3],
        "landmark_id": subject[is_landmark],
    }
    groundtruth = {"t": gt[:, 0], "x": gt[:, 1], "y": gt[:, 2], "heading": gt[:, 3]}
    lm_table = {"id": landmark_ids, "x": landmarks[:, 1], "y": landmarks[:, 2]}
    truth = revisit_truth(groundtruth, sonar, r_gt=r_gt, l_min=l_min)
    name = f"mrclam-{safe_folder(root)}-robot{robot}"
    meta = {
        "name": name,
        "initial_velocity": [float(v[0]), 0.0],
        "source": {
            "dataset": "UTIAS MRCLAM",
            "directory": root.name,
            "robot": robot,
            "citation": CITATION,
            "converter": "jaxslam convert mrclam",
        },
        "sensors": {
            "imu": {"from": "odometry angular velocity; ax = " + accel, "rate_hz": rate_hz(t)},
            "dvl": {"from": "odometry forward velocity (vy = 0)", "rate_hz": rate_hz(t)},
            "sonar": {
                "from": "monocular camera barcode detections (landmark subjects only)",
                "max_range": float(np.max(m[:, 2])) if len(m) else 0.0,
                "fov": [float(np.min(m[:, 3])), float(np.max(m[:, 3]))] if len(m) else [0, 0],
            },
            "compass": "none",
        },
        "dropped_returns": {
            "other_robots": dropped_robots,
            "unknown_barcodes": dropped_unknown,
            "unknown_barcode_values": unknown_barcodes,
        },
        "loops_gt": truth.settings,
    }
    return MissionLog(
        name=name,
        meta=meta,
        initial_pose=initial,
        imu={"t": t, "ax": ax, "ay": np.zeros_like(t), "wz": w},
        compass=None,
        dvl={"t": t.copy(), "vx": v, "vy": np.zeros_like(v)},
        sonar=sonar,
        groundtruth=groundtruth,
        landmarks=lm_table,
        loops_gt={"start": truth.events[:, 0], "end": truth.events[:, 1]},
    )


def safe_folder(root: Path) -> str:
    """A folder name made of the dataset folder's name (letters, digits, ``-_.`` only)."""
    name = "".join(c if c.isalnum() or c in "-_." else "_" for c in root.resolve().name)
    return name.strip("._") or "dataset"
