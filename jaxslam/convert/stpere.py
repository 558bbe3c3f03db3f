"""Sant Pere Pescador marina logs (Ribas, Ridao, Tardós, Neira, IROS 2007 / JFR 2008; Ictineu
AUV): DVL, Xsens MTi and DGPS to a mission log (navigation only: no sonar beams).

Frames (evidence in docs/real-data.md and experiments/real_data.py):
- world: local east-north (metres) on the WGS84 tangent plane at the first valid DGPS fix;
  jaxslam's heading ``phi`` is counter-clockwise from east, so ``phi = pi/2 - psi`` for a
  compass heading ``psi`` (clockwise from north);
- vehicle: x forward, y left (the log's sensors are x forward, y starboard, z down, so y and
  the yaw rate change sign);
- MTi: ``psi = yaw + mti_yaw_offset`` (default -86 deg, the original authors'); the sensor's
  axes are the vehicle's turned by ``-mti_yaw_offset`` about z, so its accelerations are
  turned back; gravity is removed with the MTi's roll and pitch;
- DVL: bottom-track velocity (cm/s), valid pings (status 1) only, turned into the vehicle
  frame by ``Rz(dvl_yaw) Rx(dvl_roll)`` (default yaw 60 deg, roll 180 deg, the authors');
- DGPS: the reference track (``groundtruth.csv``) and, on request (``dgps_fixes``), the
  position fixes of the log's first seconds (``fixes.csv``, std ``dgps_std`` per axis).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from jaxslam.convert._text import check_time, rate_hz, read_table
from jaxslam.logs import LogFormatError, MissionLog

CITATION = (
    "D. Ribas, P. Ridao, J. D. Tardos, J. Neira, 'Underwater SLAM in man-made structured "
    "environments', Journal of Field Robotics 25(11-12), 2008 (IROS 2007)"
)
GRAVITY = 9.80665
WGS84_A = 6378137.0
WGS84_E2 = 6.69437999014e-3

# column of each quantity without the optional [idSensor] column (with it: +1 after time)
_DVL_COLUMNS = {"bottom_v": (11, 12, 13), "bottom_status": 14}
_DVL_WIDTH = 32
_MTI_WIDTH = 10  # t, roll, pitch, yaw [deg], gyro x y z [rad/s], acc x y z [m/s^2]
_DGPS_WIDTH = 10  # t, lat, lon (NMEA), status, altitude, geoid, course, mag course, kts, km/h


def _find(root: Path, kind: str, prefix: str | None) -> Path:
    pattern = f"{prefix}_{kind}.log" if prefix else f"*_{kind}.log"
    found = sorted(root.glob(pattern))
    if not found:
        raise LogFormatError(root / pattern, "required file is missing")
    if len(found) > 1:
        names = ", ".join(p.name for p in found)
        raise LogFormatError(root, f"several {kind} logs ({names}); choose one with --prefix")
    return found[0]


def _columns(data: np.ndarray, width: int) -> np.ndarray:
    """Drop the optional idSensor column (the second) so indices match the documented layout."""
    return data if data.shape[1] == width else np.delete(data, 1, axis=1)


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def nmea_degrees(value: np.ndarray) -> np.ndarray:
    """NMEA ``ddmm.mmmm`` / ``dddmm.mmmm`` to decimal degrees (sign kept)."""
    a = np.abs(value)
    return np.sign(value) * (np.floor(a / 100.0) + np.mod(a, 100.0) / 60.0)


def local_metres(lat: np.ndarray, lon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """East, north [m] of each fix from the first, on the WGS84 tangent plane (radii of
    curvature at the first fix; ample for a few km)."""
    phi0 = np.deg2rad(lat[0])
    w = np.sqrt(1.0 - WGS84_E2 * np.sin(phi0) ** 2)
    north_radius = WGS84_A * (1.0 - WGS84_E2) / w**3
    east_radius = WGS84_A / w * np.cos(phi0)
    return np.deg2rad(lon - lon[0]) * east_radius, np.deg2rad(lat - lat[0]) * north_radius


def convert_stpere(
    log_dir: str | os.PathLike,
    *,
    prefix: str | None = None,
    mti_yaw_offset_deg: float = -86.0,
    dvl_yaw_deg: float = 60.0,
    dvl_roll_deg: float = 180.0,
    dvl_scale: float = 0.01,
    dgps_fixes: float | None = None,
    dgps_std: float = 1.0,
) -> MissionLog:
    """Read one experiment's ``*_DVL.log``, ``*_MTI.log`` and ``*_DGPS.log`` from ``log_dir``.

    ``dvl_scale`` converts the DVL's velocity unit to m/s (cm/s: 0.01). ``dgps_fixes``: the
    valid DGPS fixes stamped within this many seconds of the first MTi sample become the log's
    position fixes (``fixes.csv``; ``None``: no fixes, the DGPS is truth only; ``math.inf``:
    all of them), each with standard deviation ``dgps_std`` [m] per axis (an assumption: the
    fixes scatter by about 5 cm from second to second, and a DGPS's slowly varying error is of
    the order of a metre). Those fixes stay in ``groundtruth.csv`` too: score the drift after
    them.

    Raises:
      LogFormatError: a file is missing or a line is malformed (file and line named).
    """
    root = Path(log_dir)
    if not root.is_dir():
        raise LogFormatError(root, "not a directory (expected the marina log directory)")
    dvl_path, mti_path, gps_path = (_find(root, k, prefix) for k in ("DVL", "MTI", "DGPS"))
    dvl, dvl_lines = read_table(dvl_path, (_DVL_WIDTH, _DVL_WIDTH + 1))
    mti, mti_lines = read_table(mti_path, (_MTI_WIDTH, _MTI_WIDTH + 1))
    gps, gps_lines = read_table(gps_path, (_DGPS_WIDTH, _DGPS_WIDTH + 1))
    dvl, mti, gps = _columns(dvl, _DVL_WIDTH), _columns(mti, _MTI_WIDTH), _columns(gps, _DGPS_WIDTH)
    for path, table, lines in ((dvl_path, dvl, dvl_lines), (mti_path, mti, mti_lines)):
        check_time(path, table[:, 0], lines)
    check_time(gps_path, gps[:, 0], gps_lines)

    # --- MTi: heading, yaw rate, gravity-free accelerations in the vehicle frame
    offset = np.deg2rad(mti_yaw_offset_deg)
    t_mti = mti[:, 0]
    roll, pitch, yaw = np.deg2rad(mti[:, 1]), np.deg2rad(mti[:, 2]), np.deg2rad(mti[:, 3])
    psi = yaw + offset
    heading = np.angle(np.exp(1j * (np.pi / 2 - psi)))
    # specific force + gravity expressed in the sensor's x-forward, y-right, z-down axes
    g_sensor = GRAVITY * np.stack(
        [-np.sin(pitch), np.sin(roll) * np.cos(pitch), np.cos(roll) * np.cos(pitch)], axis=1
    )
    acc_sensor = mti[:, 7:10] + g_sensor
    acc_vehicle = acc_sensor @ _rot_z(-offset).T  # sensor axes -> vehicle (FRD)
    imu = {
        "t": t_mti,
        "ax": acc_vehicle[:, 0],
        "ay": -acc_vehicle[:, 1],  # FRD -> FLU
        "wz": -mti[:, 6],  # z down -> z up
    }
    compass = {"t": t_mti.copy(), "heading": heading}

    # --- DVL: valid bottom-track pings, sensor -> vehicle (FRD) -> FLU
    valid = dvl[:, _DVL_COLUMNS["bottom_status"]] == 1
    v_sensor = dvl[valid][:, list(_DVL_COLUMNS["bottom_v"])] * dvl_scale
    mount = _rot_z(np.deg2rad(dvl_yaw_deg)) @ _rot_x(np.deg2rad(dvl_roll_deg))
    v_vehicle = v_sensor @ mount.T
    dvl_table = {"t": dvl[valid, 0], "vx": v_vehicle[:, 0], "vy": -v_vehicle[:, 1]}

    # --- DGPS: valid fixes to local east-north metres
    fix = gps[:, 3] >= 1
    if not fix.any():
        raise LogFormatError(gps_path, "no valid fix (status >= 1)")
    bad = fix & ((np.mod(np.abs(gps[:, 1]), 100) >= 60) | (np.mod(np.abs(gps[:, 2]), 100) >= 60))
    if bad.any():
        k = int(np.argmax(bad))
        raise LogFormatError(
            gps_path, "latitude/longitude minutes >= 60 (expected NMEA ddmm.mmmm)", gps_lines[k]
        )
    g = gps[fix]
    east, north = local_metres(nmea_degrees(g[:, 1]), nmea_degrees(g[:, 2]))
    unwrapped = np.unwrap(heading)
    gt_heading = np.angle(np.exp(1j * np.interp(g[:, 0], t_mti, unwrapped)))
    groundtruth = {"t": g[:, 0], "x": east, "y": north, "heading": gt_heading}

    t0 = t_mti[0]
    fixes = None
    if dgps_fixes is not None:
        if not (dgps_fixes >= 0 and 0 < dgps_std < np.inf):
            raise ValueError(
                f"dgps_fixes must be >= 0 seconds and dgps_std positive, got {dgps_fixes!r} "
                f"and {dgps_std!r}"
            )
        used = g[:, 0] <= t0 + dgps_fixes
        fixes = {
            "t": g[used, 0],
            "x": east[used],
            "y": north[used],
            "std": np.full(int(used.sum()), float(dgps_std)),
        }
    initial = np.array([np.interp(t0, g[:, 0], east), np.interp(t0, g[:, 0], north), heading[0]])
    v0 = [float(dvl_table["vx"][0]), float(dvl_table["vy"][0])] if valid.any() else [0.0, 0.0]
    stem = dvl_path.name.removesuffix("_DVL.log").strip("_") or "marina"
    name = f"stpere-{stem}"
    meta = {
        "name": name,
        "initial_velocity": v0,
        "initial_pose_std": [1.0, 1.0, float(np.deg2rad(3.0))],
        "source": {
            "dataset": "Sant Pere Pescador marina (Ictineu AUV)",
            "files": [dvl_path.name, mti_path.name, gps_path.name],
            "citation": CITATION,
            "converter": "jaxslam convert stpere",
        },
        "origin": {
            "latitude": float(nmea_degrees(g[:1, 1])[0]),
            "longitude": float(nmea_degrees(g[:1, 2])[0]),
        },
        "frames": {
            "world": "east-north metres from the first DGPS fix; heading ccw from east",
            "vehicle": "x forward, y left",
            "mti_yaw_offset_deg": float(mti_yaw_offset_deg),
            "dvl_yaw_deg": float(dvl_yaw_deg),
            "dvl_roll_deg": float(dvl_roll_deg),
            "dvl_scale": float(dvl_scale),
        },
        "groundtruth": {"position": "DGPS", "heading": "the MTi compass (not independent)"},
        **(
            {
                "fixes": {
                    "from": "DGPS",
                    "first_s": float(dgps_fixes) if np.isfinite(dgps_fixes) else "all",
                    "std_m": float(dgps_std),
                    "count": len(fixes["t"]),
                }
            }
            if fixes is not None
            else {}
        ),
        "sensors": {
            "imu": {"from": "MTi gyro z and gravity-free accelerations", "rate_hz": rate_hz(t_mti)},
            "compass": {"from": "MTi yaw", "rate_hz": rate_hz(t_mti)},
            "dvl": {
                "from": "bottom-track velocity, valid pings",
                "rate_hz": rate_hz(dvl_table["t"]),
                "valid_pings": int(valid.sum()),
                "invalid_pings": int((~valid).sum()),
            },
        },
    }
    return MissionLog(
        name=name,
        meta=meta,
        initial_pose=initial,
        imu=imu,
        compass=compass,
        dvl=dvl_table,
        sonar=None,
        groundtruth=groundtruth,
        landmarks=None,
        loops_gt=None,
        fixes=fixes,
    )
