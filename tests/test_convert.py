"""Converters of the real datasets (MRCLAM, St Pere): units, frames, dropped subjects, bad lines,
loop truth. The expected values are worked out by hand or built with independent rotation
code from the documented mounting, never from the converter's own output."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxslam import cli, logs
from jaxslam.convert import convert_mrclam, convert_stpere, revisit_truth
from jaxslam.logs import LogFormatError

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
HEAD = "# UTIAS Multi-Robot Cooperative Localization and Mapping Dataset\n# comment\n"


def _write(path: Path, lines) -> None:
    path.write_text(HEAD + "".join(f"{line}\n" for line in lines), encoding="latin-1")


def mrclam_dir(tmp_path: Path, robot: int = 1, **overrides) -> Path:
    root = tmp_path / "MRCLAM_test"
    root.mkdir(exist_ok=True)
    files = {
        "Barcodes.dat": ["  1 \t 5", "  2 \t 14", "  6 \t 63", "  7 \t 81"],
        "Landmark_Groundtruth.dat": [
            "  6 \t 1.0 \t 2.0 \t 0.001 \t 0.001",
            "  7 \t -3.0 \t 0.5 \t 0.001 \t 0.001",
        ],
        f"Robot{robot}_Odometry.dat": [
            "100.0 \t 0.0 \t 0.1",
            "100.5 \t 0.2 \t 0.1",
            "101.0 \t 0.3 \t -0.2",
            "101.0 \t 0.3 \t -0.2",  # repeated stamp
            "102.0 \t 0.1 \t 0.0",
        ],
        f"Robot{robot}_Measurement.dat": [
            "100.2 \t 63 \t 2.5 \t 0.1",  # subject 6
            "100.2 \t 5 \t 1.5 \t -0.2",  # robot 1: dropped
            "100.7 \t 34 \t 3.0 \t 0.0",  # unknown barcode: dropped
            "101.5 \t 81 \t 4.0 \t 0.3",  # subject 7
        ],
        f"Robot{robot}_Groundtruth.dat": [
            "99.0 \t 0.0 \t 0.0 \t 3.0",
            "101.0 \t 2.0 \t 4.0 \t -3.0",  # heading crosses +-pi
            "103.0 \t 2.0 \t 4.0 \t -3.0",
        ],
    }
    files.update(overrides)
    for name, lines in files.items():
        if lines is None:
            (root / name).unlink(missing_ok=True)
        else:
            _write(root / name, lines)
    return root


def test_mrclam_units_and_dropped_subjects(tmp_path):
    log = convert_mrclam(mrclam_dir(tmp_path), 1)
    np.testing.assert_array_equal(log.imu["t"], [100.0, 100.5, 101.0, 101.0, 102.0])
    np.testing.assert_array_equal(log.imu["wz"], [0.1, 0.1, -0.2, -0.2, 0.0])
    np.testing.assert_array_equal(log.dvl["vx"], [0.0, 0.2, 0.3, 0.3, 0.1])
    np.testing.assert_array_equal(log.dvl["vy"], np.zeros(5))
    # forward differences by hand: 0.2/0.5, 0.1/0.5, equal stamps 0, -0.2/1, last 0
    np.testing.assert_allclose(log.imu["ax"], [0.4, 0.2, 0.0, -0.2, 0.0], atol=1e-12)
    np.testing.assert_array_equal(log.imu["ay"], np.zeros(5))
    assert log.compass is None
    np.testing.assert_array_equal(log.sonar["t"], [100.2, 101.5])
    np.testing.assert_array_equal(log.sonar["landmark_id"], [6, 7])
    np.testing.assert_array_equal(log.sonar["range"], [2.5, 4.0])
    np.testing.assert_array_equal(log.sonar["bearing"], [0.1, 0.3])
    dropped = log.meta["dropped_returns"]
    assert (dropped["other_robots"], dropped["unknown_barcodes"]) == (1, 1)
    assert dropped["unknown_barcode_values"] == [34]
    np.testing.assert_array_equal(log.landmarks["id"], [6, 7])
    np.testing.assert_array_equal(log.landmarks["x"], [1.0, -3.0])
    # initial pose: Vicon at t0 = 100, halfway from (0, 0, 3) to (2, 4, -3) the short way
    # round (through pi): heading 3 + (2 pi - 6) / 2 = pi
    x, y, h = log.initial_pose
    assert (x, y) == pytest.approx((1.0, 2.0))
    assert abs(math.remainder(h - math.pi, 2 * math.pi)) < 1e-12
    assert log.meta["initial_velocity"] == [0.0, 0.0]
    assert log.meta["sensors"]["sonar"]["max_range"] == 4.0
    # stamp gaps 0.5, 0.5, (0), 1.0 s: the median of the positive ones is 0.5 s
    assert log.meta["sensors"]["imu"]["rate_hz"] == pytest.approx(2.0)
    # the written log reads back unchanged
    out = logs.write_log(tmp_path / "out", log)
    back = logs.read_log(out)
    np.testing.assert_array_equal(back.sonar["landmark_id"], [6, 7])
    np.testing.assert_array_equal(back.imu["ax"], log.imu["ax"])


def test_mrclam_zero_acceleration_option(tmp_path):
    log = convert_mrclam(mrclam_dir(tmp_path), 1, accel="zero")
    np.testing.assert_array_equal(log.imu["ax"], np.zeros(5))
    with pytest.raises(ValueError, match="accel"):
        convert_mrclam(mrclam_dir(tmp_path), 1, accel="spline")


@pytest.mark.parametrize(
    ("file", "lines", "row", "problem"),
    [
        ("Robot1_Odometry.dat", ["100.0 0.0 0.1", "100.5 x 0.1"], 4, "column 2: not a number"),
        ("Robot1_Odometry.dat", ["100.0 0.0 0.1", "100.5 0.1"], 4, "truncated line"),
        ("Robot1_Odometry.dat", ["100.0 0.0 0.1", "99.5 0.1 0.1"], 4, "time goes backwards"),
        ("Robot1_Measurement.dat", ["100.2 63 2.5 nan"], 3, "not finite"),
        ("Robot1_Groundtruth.dat", ["1 2"], 3, "expected 4 columns, got 2"),
        ("Landmark_Groundtruth.dat", ["6 1 2 0 0", "6 1 2 0 0"], 4, "duplicate subject 6"),
    ],
)
def test_mrclam_bad_lines_name_file_and_row(tmp_path, file, lines, row, problem):
    root = mrclam_dir(tmp_path, **{file: lines})
    with pytest.raises(LogFormatError) as err:
        convert_mrclam(root, 1)
    assert err.value.path == str(root / file)
    assert err.value.row == row
    assert problem in err.value.problem
    assert "\n" not in str(err.value)


def test_mrclam_missing_robot_lists_the_robots_found(tmp_path):
    root = mrclam_dir(tmp_path)
    with pytest.raises(LogFormatError, match=r"Robot4_Odometry.dat: required file is missing "):
        convert_mrclam(root, 4)
    with pytest.raises(LogFormatError, match="robots found: Robot1"):
        convert_mrclam(root, 4)
    with pytest.raises(LogFormatError, match="Barcodes.dat: required file is missing"):
        convert_mrclam(mrclam_dir(tmp_path, **{"Barcodes.dat": None}), 1)


def test_mrclam_works_for_any_robot_number(tmp_path):
    log = convert_mrclam(mrclam_dir(tmp_path, robot=5), 5)
    assert log.name.endswith("robot5")


def test_cli_convert_writes_a_log_and_fails_in_one_line(tmp_path, capsys):
    root = mrclam_dir(tmp_path)
    out = tmp_path / "log"
    assert cli.main(["convert", "mrclam", str(root), "--robot", "1", "--out", str(out)]) == 0
    assert logs.read_log(out).sonar["landmark_id"].tolist() == [6, 7]
    assert "dropped 1 detections of other robots" in capsys.readouterr().out
    _write(root / "Robot1_Odometry.dat", ["100.0 0.0 0.1", "oops 0.1 0.1"])
    bad = tmp_path / "bad"
    assert cli.main(["convert", "mrclam", str(root), "--robot", "1", "--out", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0
    assert "Robot1_Odometry.dat: row 4: column 1: not a number" in err
    assert not bad.exists() and not list(tmp_path.glob(".bad*"))
    # an existing non-log folder is never overwritten
    (tmp_path / "keep").mkdir()
    (tmp_path / "keep" / "notes.txt").write_text("mine")
    args = ["convert", "mrclam", str(mrclam_dir(tmp_path)), "--robot", "1"]
    assert cli.main([*args, "--out", str(tmp_path / "keep")]) == 2
    assert (tmp_path / "keep" / "notes.txt").read_text() == "mine"


# ---------------------------------------------------------------------------------------------
# St Pere


def _rot(axis: str, deg: float) -> np.ndarray:
    """Rotation matrix (written here independently of the converter)."""
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def stpere_dir(tmp_path: Path, psi_deg=30.0, speed=0.5, roll_deg=4.0, pitch_deg=-3.0, id_col=False):
    """Synthetic logs of a vehicle on compass heading ``psi`` moving straight ahead at
    ``speed``, with the authors' mounting (MTi yaw offset -86, DVL yaw 60 roll 180)."""
    root = tmp_path / "marina"
    root.mkdir(parents=True, exist_ok=True)
    sid = " 7" if id_col else ""
    # DVL: sensor velocity = mount^T @ vehicle velocity (x fwd, y starboard, z down), in cm/s
    mount = _rot("z", 60.0) @ _rot("x", 180.0)
    v_dvl = mount.T @ np.array([speed, 0.0, 0.0]) * 100.0
    dvl = ["% header", "% time, [idSensor], year, ...", ""]
    for k in range(4):
        status = 0 if k == 2 else 1
        vel = v_dvl if status else np.array([999.0, 999.0, 999.0])
        cells = [f"{1000.0 + k:.3f}{sid}", "2007 3 16 13 0 56", "1 2 3 1"]
        cells += [" ".join(f"{c:.6f}" for c in vel), str(status)]
        cells += ["1.8 1.8 1.8 140 140 140 100 207 -0.5 1.6 14 1488 12.8 0.5 1.5 0.1 0.2"]
        dvl.append(" ".join(cells))
    (root / "_x_DVL.log").write_text("\r\n".join(dvl) + "\r\n", encoding="latin-1")
    # MTi: a static, tilted sensor reads specific force -g in its own axes
    g = 9.80665
    r, p = math.radians(roll_deg), math.radians(pitch_deg)
    f = -g * np.array([-math.sin(p), math.sin(r) * math.cos(p), math.cos(r) * math.cos(p)])
    yaw = psi_deg + 86.0  # psi = yaw + offset, offset -86
    mti = ["% MTi"]
    for k in range(31):
        mti.append(
            f"{999.5 + 0.1 * k:.3f}{sid} {roll_deg} {pitch_deg} {yaw} 0.01 0.02 0.05 "
            + " ".join(f"{c:.9f}" for c in f)
            + " "
        )
    (root / "_x_MTI.log").write_text("\n".join(mti) + "\n", encoding="latin-1")
    gps = ["% time, latitude, longitude, status, ... trueCourse(\xba)"]
    for k, (lat, lon, st) in enumerate(
        [(4212.225, 306.2832, 1), (4212.226, 306.2832, 1), (4212.226, 306.2842, 1), (0, 0, 0)]
    ):
        gps.append(f"{999.9 + k}{sid} {lat} {lon} {st} -2.1 51.8 23.6 24 0.1 0.1")
    (root / "_x_DGPS.log").write_bytes(("\n".join(gps) + "\n").encode("latin-1"))
    return root


@pytest.mark.parametrize("id_col", [False, True])
def test_stpere_frames_and_units(tmp_path, id_col):
    log = convert_stpere(stpere_dir(tmp_path, psi_deg=30.0, speed=0.5, id_col=id_col))
    # DVL: straight ahead at 0.5 m/s in the vehicle frame; the invalid ping is dropped
    np.testing.assert_array_equal(log.dvl["t"], [1000.0, 1001.0, 1003.0])
    np.testing.assert_allclose(log.dvl["vx"], 0.5, atol=1e-6)
    np.testing.assert_allclose(log.dvl["vy"], 0.0, atol=1e-6)
    # compass: psi 30 deg clockwise from north is 60 deg counter-clockwise from east
    np.testing.assert_allclose(log.compass["heading"], math.radians(60.0), atol=1e-9)
    # a static tilted sensor: no acceleration once gravity is removed; yaw rate z-up
    np.testing.assert_allclose(log.imu["ax"], 0.0, atol=1e-6)
    np.testing.assert_allclose(log.imu["ay"], 0.0, atol=1e-6)
    np.testing.assert_allclose(log.imu["wz"], -0.05)
    # DGPS: 0.001' of latitude north is 1.852 m (a nautical mile per minute, within 0.6 %),
    # 0.001' of longitude east is that times cos(latitude); the no-fix line is dropped
    gt = log.groundtruth
    assert len(gt["t"]) == 3
    assert (gt["x"][0], gt["y"][0]) == (0.0, 0.0)
    assert gt["y"][1] == pytest.approx(1.852, rel=6e-3) and abs(gt["x"][1]) < 1e-9
    lat = math.radians(42 + 12.226 / 60)
    assert gt["x"][2] == pytest.approx(1.852 * math.cos(lat), rel=6e-3)
    assert gt["y"][2] == pytest.approx(gt["y"][1])
    np.testing.assert_allclose(log.initial_pose, [0.0, 0.0, math.radians(60.0)], atol=1e-9)
    logs.read_log(logs.write_log(tmp_path / "out", log))


def test_stpere_mounting_options_change_the_frames(tmp_path):
    root = stpere_dir(tmp_path, psi_deg=30.0)
    log = convert_stpere(root, mti_yaw_offset_deg=-76.0, dvl_yaw_deg=0.0, dvl_roll_deg=0.0)
    np.testing.assert_allclose(log.compass["heading"], math.radians(50.0), atol=1e-9)
    # without the mounting, the sensor-frame velocity (x fwd, y starboard) shows through
    mount = _rot("z", 60.0) @ _rot("x", 180.0)
    v = mount.T @ np.array([0.5, 0.0, 0.0])
    np.testing.assert_allclose(log.dvl["vx"], v[0], atol=1e-6)
    np.testing.assert_allclose(log.dvl["vy"], -v[1], atol=1e-6)


def test_stpere_dgps_fixes_of_the_first_seconds_on_request(tmp_path):
    root = stpere_dir(tmp_path)
    assert convert_stpere(root).fixes is None  # by default the DGPS is truth only
    # the MTi starts at 999.5: fixes within 1.5 s are the valid ones at 999.9 and 1000.9
    log = convert_stpere(root, dgps_fixes=1.5, dgps_std=2.5)
    f, gt = log.fixes, log.groundtruth
    np.testing.assert_array_equal(f["t"], [999.9, 1000.9])
    np.testing.assert_array_equal(f["x"], gt["x"][:2])
    np.testing.assert_array_equal(f["y"], gt["y"][:2])
    np.testing.assert_array_equal(f["std"], [2.5, 2.5])
    assert log.meta["fixes"] == {"from": "DGPS", "first_s": 1.5, "std_m": 2.5, "count": 2}
    every = convert_stpere(root, dgps_fixes=math.inf)
    assert len(every.fixes["t"]) == 3 and every.meta["fixes"]["first_s"] == "all"
    back = logs.read_log(logs.write_log(tmp_path / "out", log))
    np.testing.assert_array_equal(back.fixes["x"], f["x"])
    with pytest.raises(ValueError, match="dgps_std positive"):
        convert_stpere(root, dgps_fixes=10.0, dgps_std=0.0)


def test_stpere_bad_input(tmp_path):
    root = stpere_dir(tmp_path)
    text = (root / "_x_DGPS.log").read_text(encoding="latin-1").splitlines()
    text[2] = text[2].replace("306.2832", "306.28x2")
    (root / "_x_DGPS.log").write_text("\n".join(text) + "\n", encoding="latin-1")
    with pytest.raises(LogFormatError, match=r"_x_DGPS.log: row 3: column 3: not a number"):
        convert_stpere(root)
    (root / "_x_MTI.log").unlink()
    with pytest.raises(LogFormatError, match=r"\*_MTI.log: required file is missing"):
        convert_stpere(root)
    root2 = stpere_dir(tmp_path / "b")
    (root2 / "_y_DVL.log").write_text((root2 / "_x_DVL.log").read_text())
    with pytest.raises(LogFormatError, match="several DVL logs"):
        convert_stpere(root2)
    assert convert_stpere(root2, prefix="_x").dvl is not None


# ---------------------------------------------------------------------------------------------
# loop truth


def _brute_force_returns(t, xy, path, ids, r_gt, l_min):
    out = []
    for k in range(len(t)):
        out.append(
            any(
                ids[j] == ids[k] and path[k] - path[j] >= l_min and math.dist(xy[k], xy[j]) <= r_gt
                for j in range(len(t))
            )
        )
    return np.array(out)


def test_revisit_truth_scales_to_the_arena_and_matches_brute_force():
    # a 10 m x 10 m square driven twice at 1 m/s, a landmark seen from each corner
    corners = np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float)
    t = np.arange(0.0, 80.0 + 1e-9, 0.5)
    s = t % 40.0
    side = np.minimum((s // 10).astype(int), 3)
    frac = (s - 10 * side)[:, None] / 10
    xy = corners[side] + frac * (corners[(side + 1) % 4] - corners[side])
    gt = {"t": t, "x": xy[:, 0], "y": xy[:, 1]}
    sonar_t = np.array([0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 70.5])
    ids = np.array([1, 2, 3, 4, 1, 2, 4])
    truth = revisit_truth(gt, {"t": sonar_t, "landmark_id": ids})
    d = math.hypot(10, 10)
    assert truth.settings["r_gt"] == pytest.approx(d / 45)
    assert truth.settings["l_min"] == pytest.approx(d / 3)
    assert truth.settings["median_speed"] == pytest.approx(1.0)
    assert truth.settings["gap_s"] == pytest.approx(d / 12)
    pos = np.stack([np.interp(sonar_t, t, xy[:, 0]), np.interp(sonar_t, t, xy[:, 1])], 1)
    path = sonar_t * 1.0
    expected = _brute_force_returns(sonar_t, pos, path, ids, d / 45, d / 3)
    np.testing.assert_array_equal(expected, [0, 0, 0, 0, 1, 1, 0])  # 70.5: 0.5 m off the corner
    # loop returns at 40 and 50 s are further apart than the gap (1.18 s): two events
    np.testing.assert_allclose(truth.events, [[40.0, 40.0], [50.0, 50.0]])
    # r_gt 1 m takes the return 0.5 m off the corner too; 40 and 50 s merge across a 15 s gap
    wide = revisit_truth(gt, {"t": sonar_t, "landmark_id": ids}, r_gt=1.0, gap=15.0)
    np.testing.assert_allclose(wide.events, [[40.0, 50.0], [70.5, 70.5]])


# ---------------------------------------------------------------------------------------------
# the shipped datasets (excerpts, so that the test stays fast)


def _excerpt(src: Path, dst: Path, lines: int) -> None:
    dst.mkdir(parents=True, exist_ok=True)
    for f in src.iterdir():
        with open(f, "rb") as fh:
            head = [fh.readline() for _ in range(lines)]
        (dst / f.name).write_bytes(b"".join(head))


@pytest.mark.skipif(not (SHARED / "mrclam7").is_dir(), reason="shared MRCLAM data absent")
def test_mrclam_shipped_excerpt(tmp_path):
    _excerpt(SHARED / "mrclam7", tmp_path / "m", 3000)
    log = convert_mrclam(tmp_path / "m", 3)
    # independent count of the landmark detections in the excerpt
    bar = {}
    for line in (SHARED / "mrclam7" / "Barcodes.dat").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            s, b = line.split()
            bar[int(b)] = int(s)
    rows = [
        line.split()
        for line in (tmp_path / "m" / "Robot3_Measurement.dat").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    ]
    landmark = [r for r in rows if 6 <= bar.get(int(r[1]), -1) <= 20]
    assert len(log.sonar["t"]) == len(landmark)
    assert set(log.sonar["landmark_id"]) <= set(range(6, 21))
    assert len(log.landmarks["id"]) == 15
    assert 0.0 < np.max(log.sonar["range"]) < 10.0  # metres, not mm or cm
    assert np.max(np.abs(log.sonar["bearing"])) < 1.0  # radians of a +-0.6 rad camera


@pytest.mark.skipif(not (SHARED / "stpere_marina").is_dir(), reason="shared St Pere data absent")
def test_stpere_shipped_excerpt(tmp_path):
    _excerpt(SHARED / "stpere_marina", tmp_path / "s", 400)
    log = convert_stpere(tmp_path / "s")
    speed = np.hypot(log.dvl["vx"], log.dvl["vy"])
    assert 0.05 < np.median(speed) < 1.0  # m/s (the log's cm/s converted)
    # forward motion dominates once the DVL's 60 deg mounting is undone
    assert np.median(log.dvl["vx"]) > 3 * abs(np.median(log.dvl["vy"]))
    assert np.ptp(log.groundtruth["x"]) < 1000.0  # local metres, not degrees or NMEA
    # gravity removed: the mean acceleration of a slow vehicle is far below 1 m/s^2
    assert abs(np.mean(log.imu["ax"])) < 0.1 and abs(np.mean(log.imu["ay"])) < 0.1


def test_convert_help_runs():
    out = subprocess.run(
        [sys.executable, "-m", "jaxslam", "convert", "stpere", "--help"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert "--mti-yaw-offset" in out.stdout
