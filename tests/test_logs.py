"""Tests for jaxslam.logs: mission log reading/writing, validation errors, atomic writes."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import jaxslam.logs as jio
from jaxslam.logs import FILES, LogFormatError, MissionLog, read_csv_table, read_log, write_log

MISSION = {"name": "m1", "initial_pose": [1.0, 2.0, 0.5]}
IMU = "t,ax,ay,wz\n0.0,0.1,0.2,0.3\n0.1,0.4,0.5,0.6\n0.2,0.7,0.8,0.9\n"


def make_log_dir(root: Path, files: dict[str, str | bytes] | None = None, mission=MISSION) -> Path:
    """A minimal valid mission directory, with `files` added or replacing the defaults."""
    root.mkdir(parents=True, exist_ok=True)
    contents: dict[str, str | bytes] = {"imu.csv": IMU}
    if mission is not None:
        contents["mission.json"] = json.dumps(mission)
    contents.update(files or {})
    for name, text in contents.items():
        if text is None:
            continue
        data = text.encode("utf-8") if isinstance(text, str) else text
        (root / name).write_bytes(data)
    return root


def expect_error(path: Path, fname: str, row: int | None, *fragments: str) -> LogFormatError:
    """read_log(path) must raise a one-line LogFormatError naming fname, row and the problem."""
    with pytest.raises(LogFormatError) as info:
        read_log(path)
    err = info.value
    msg = str(err)
    assert isinstance(err, ValueError)
    assert "\n" not in msg and "\r" not in msg
    assert fname in msg
    if row is None:
        assert "row " not in msg
        assert err.row is None
    else:
        assert f": row {row}: " in msg
        assert err.row == row
    for frag in fragments:
        assert frag in msg, (frag, msg)
    return err


# ------------------------------------------------------------------------------------------
# Valid input
# ------------------------------------------------------------------------------------------


def test_minimal_log(tmp_path):
    d = make_log_dir(tmp_path / "m", mission={**MISSION, "sensors": {"imu": {}}, "extra": 7})
    log = read_log(d)
    assert log.name == "m1"
    assert log.path == d
    assert log.meta["extra"] == 7 and log.meta["sensors"] == {"imu": {}}
    np.testing.assert_array_equal(log.initial_pose, [1.0, 2.0, 0.5])
    assert log.initial_pose.dtype == np.float64
    assert set(log.imu) == {"t", "ax", "ay", "wz"}
    for v in log.imu.values():
        assert v.dtype == np.float64 and v.shape == (3,)
    np.testing.assert_array_equal(log.imu["wz"], [0.3, 0.6, 0.9])
    assert log.compass is log.dvl is log.sonar is log.fixes is None
    assert log.groundtruth is log.landmarks is log.loops_gt is None


def test_columns_in_any_order_bom_whitespace_crlf_blank_lines(tmp_path):
    imu = "\ufeff wz , t,ax ,  ay\r\n 0.3 , 0 ,0.1,0.2 \r\n\r\n   \r\n0.6,1,0.4,0.5\r\n"
    d = make_log_dir(tmp_path / "m", {"imu.csv": imu})
    log = read_log(d)
    np.testing.assert_array_equal(log.imu["t"], [0.0, 1.0])
    np.testing.assert_array_equal(log.imu["ax"], [0.1, 0.4])
    np.testing.assert_array_equal(log.imu["ay"], [0.2, 0.5])
    np.testing.assert_array_equal(log.imu["wz"], [0.3, 0.6])


def test_bom_in_mission_json(tmp_path):
    d = make_log_dir(
        tmp_path / "m", {"mission.json": b"\xef\xbb\xbf" + json.dumps(MISSION).encode()}
    )
    assert read_log(d).name == "m1"


def test_header_only_optional_files(tmp_path):
    files = {fname: ",".join(req + opt) + "\n" for f, (fname, req, opt) in FILES.items()}
    files["imu.csv"] = IMU
    d = make_log_dir(tmp_path / "m", files)
    log = read_log(d)
    for field, (_, req, opt) in FILES.items():
        if field == "imu":
            continue
        table = getattr(log, field)
        assert set(table) == set(req + opt)
        for name, arr in table.items():
            assert arr.shape == (0,)
            assert arr.dtype == (np.int64 if name in ("id", "landmark_id") else np.float64)


def test_optional_columns(tmp_path):
    d = make_log_dir(
        tmp_path / "m",
        {
            "sonar.csv": "t,range,bearing\n0,5,0.1\n",
            "groundtruth.csv": "t,x,y,heading,vx,vy\n0,1,2,3,4,5\n",
            "landmarks.csv": "id,x,y\n7,1,2\n-3,4,5\n",
            "loops_gt.csv": "start,end\n1.5,1.5\n0,9\n",
        },
    )
    log = read_log(d)
    assert set(log.sonar) == {"t", "range", "bearing"}
    assert set(log.groundtruth) == {"t", "x", "y", "heading", "vx", "vy"}
    np.testing.assert_array_equal(log.landmarks["id"], [7, -3])
    assert log.landmarks["id"].dtype == np.int64
    np.testing.assert_array_equal(log.loops_gt["end"], [1.5, 9.0])


def test_position_fixes_and_the_true_biases_are_read(tmp_path):
    d = make_log_dir(
        tmp_path / "m",
        {
            "fixes.csv": "std,t,x,y\n2.5,0.1,10.0,-3.0\n1e-3,0.1,nan,4.0\n",
            "groundtruth.csv": "t,x,y,heading,compass_bias,gyro_bias,dvl_scale\n0,1,2,3,4,5,6\n",
        },
    )
    log = read_log(d)
    assert list(log.fixes) == ["std", "t", "x", "y"]  # header order, like every table
    np.testing.assert_array_equal(log.fixes["t"], [0.1, 0.1])
    np.testing.assert_array_equal(log.fixes["x"], [10.0, np.nan])  # the gridder skips NaN
    np.testing.assert_array_equal(log.fixes["std"], [2.5, 1e-3])
    assert log.groundtruth["compass_bias"][0] == 4.0 and log.groundtruth["dvl_scale"][0] == 6.0
    assert jio.BIAS_TRUTH == ("gyro_bias", "compass_bias", "dvl_scale")


def test_nan_and_inf_values_pass_through(tmp_path):
    imu = "t,ax,ay,wz\n0,nan,inf,-inf\n1,NaN,-Infinity,1\n"
    d = make_log_dir(tmp_path / "m", {"imu.csv": imu, "compass.csv": "t,heading\n0,nan\n"})
    log = read_log(d)
    assert np.isnan(log.imu["ax"]).all()
    assert log.imu["ay"][0] == np.inf and log.imu["ay"][1] == -np.inf
    assert log.imu["wz"][0] == -np.inf
    assert np.isnan(log.compass["heading"][0])


def test_equal_time_stamps_allowed(tmp_path):
    d = make_log_dir(tmp_path / "m", {"dvl.csv": "t,vx,vy\n1,0,0\n1,0,0\n2,0,0\n"})
    np.testing.assert_array_equal(read_log(d).dvl["t"], [1.0, 1.0, 2.0])


def test_slow_path_agrees_with_fast_path(tmp_path):
    """Whitespace-only lines and `1_0` defeat np.loadtxt; the row scan must give float() values."""
    rng = np.random.default_rng(1)
    vals = rng.standard_normal((50, 3)) * 10.0 ** rng.integers(-300, 300, (50, 3))
    text = "a,b,c\n" + "".join(",".join(map(repr, r)) + "\n" for r in vals.tolist())
    fast = tmp_path / "fast.csv"
    slow = tmp_path / "slow.csv"
    fast.write_text(text)
    slow.write_text(text.replace("\n", "\n  \n", 3) + "1_0,2,3\n")
    a = read_csv_table(fast, ("a", "b", "c"), time_column=None)
    b = read_csv_table(slow, ("a", "b", "c"), time_column=None)
    for k in "abc":
        assert a[k].tobytes() == b[k][:-1].tobytes()
        assert a[k].tobytes() == vals[:, "abc".index(k)].tobytes()
    assert b["a"][-1] == 10.0


def test_read_csv_table_generic(tmp_path):
    p = tmp_path / "x.csv"
    p.write_text("q,t,id\n1,0,3\n2,0.5,4\n")
    out = read_csv_table(p, ("t", "q"), optional=("id", "z"))
    assert list(out) == ["q", "t", "id"]
    assert out["id"].dtype == np.int64
    with pytest.raises(LogFormatError, match=r"x\.csv: 2 data rows, at least 3 required"):
        read_csv_table(p, ("t", "q"), optional=("id",), min_rows=3)
    with pytest.raises(LogFormatError, match=r"nope\.csv: file not found"):
        read_csv_table(tmp_path / "nope.csv", ("t",))


def test_read_large_file_bit_exact(tmp_path):
    # Speed is measured by benchmarks, not tests; this checks the fast path on a big file.
    n = 200_000
    rng = np.random.default_rng(0)
    imu = {
        "t": np.cumsum(rng.random(n)),
        **{k: rng.standard_normal(n) for k in ("ax", "ay", "wz")},
    }
    d = make_log_dir(tmp_path / "m")
    jio._write_csv(d / "imu.csv", imu)
    log = read_log(d)
    for k in imu:
        assert log.imu[k].tobytes() == imu[k].tobytes()


# ------------------------------------------------------------------------------------------
# Round trip
# ------------------------------------------------------------------------------------------


def random_floats(rng, n, finite_only=False):
    """Random float64 bit patterns (subnormals, huge, tiny, -0.0, inf), no NaN."""
    x = rng.integers(0, 2**64, n, dtype=np.uint64).view(np.float64)
    x = np.where(np.isnan(x), 0.0, x)
    special = np.array([-0.0, 0.0, 5e-324, 1.7976931348623157e308, 0.1, np.inf, -np.inf])
    k = min(n, len(special))
    x[:k] = special[:k]
    if finite_only:
        x = np.where(np.isfinite(x), x, 1.0)
    rng.shuffle(x)
    return x


def random_log(seed: int, n: int = 200) -> MissionLog:
    rng = np.random.default_rng(seed)

    def times(m):
        t = np.sort(1.7e9 + rng.random(m) * 1e4)
        if m > 2:
            t[1] = t[0]  # equal stamps allowed
        return t

    def sensor(m, *names):
        return {"t": times(m), **{k: random_floats(rng, m) for k in names}}

    return MissionLog(
        name="random mission é",
        meta={"sensors": {"dvl": {"rate": 5}}, "note": [1, "two", None], "name": "ignored"},
        initial_pose=random_floats(rng, 3, finite_only=True),
        imu=sensor(n, "ax", "ay", "wz"),
        compass=sensor(n // 2, "heading"),
        dvl=sensor(0, "vx", "vy"),
        sonar={
            **sensor(n // 3, "range", "bearing"),
            "landmark_id": rng.integers(-1, 2**40, n // 3),
        },
        groundtruth=sensor(n, "x", "y", "heading", "vx", "vy", *jio.BIAS_TRUTH),
        landmarks={
            "id": rng.permutation(2**20)[:17].astype(np.int64),
            "x": random_floats(rng, 17),
            "y": random_floats(rng, 17),
        },
        loops_gt={"start": np.array([1.0, 5.0, -0.0]), "end": np.array([2.0, 5.0, 0.0])},
        fixes={**sensor(n // 4, "x", "y"), "std": 10.0 ** rng.uniform(-9, 3, n // 4)},
    )


def assert_tables_bit_equal(a: dict | None, b: dict | None):
    if a is None or b is None:
        assert a is None and b is None
        return
    assert list(a) == list(b)
    for k in a:
        assert a[k].dtype == b[k].dtype, k
        assert a[k].shape == b[k].shape, k
        assert a[k].tobytes() == b[k].tobytes(), k


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_round_trip_bit_exact(tmp_path, seed):
    log = random_log(seed)
    out = write_log(tmp_path / "mission", log)
    assert out == tmp_path / "mission"
    back = read_log(out)
    assert back.name == log.name
    assert back.initial_pose.tobytes() == log.initial_pose.tobytes()
    assert back.meta["sensors"] == {"dvl": {"rate": 5}} and back.meta["note"] == [1, "two", None]
    assert back.meta["name"] == log.name
    for field in FILES:
        assert_tables_bit_equal(getattr(log, field), getattr(back, field))
    # and once more, through the written files
    write_log(tmp_path / "again", back)
    for field in FILES:
        f = FILES[field][0]
        assert (tmp_path / "again" / f).read_bytes() == (out / f).read_bytes()


def test_round_trip_nan_and_absent_tables(tmp_path):
    imu = {
        "t": np.array([0.0, 1.0]),
        "ax": np.array([np.nan, 1.0]),
        "ay": np.array([0.0, np.inf]),
        "wz": np.array([-np.inf, -0.0]),
    }
    log = MissionLog("n", {}, np.zeros(3), imu, None, None, None, None, None, None)
    back = read_log(write_log(tmp_path / "m", log))
    assert sorted(p.name for p in (tmp_path / "m").iterdir()) == ["imu.csv", "mission.json"]
    assert np.isnan(back.imu["ax"][0]) and back.imu["ax"][1] == 1.0
    assert back.imu["wz"].tobytes() == imu["wz"].tobytes()
    assert back.compass is None and back.landmarks is None


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
values = st.floats(allow_nan=False, width=64)


@settings(max_examples=40, deadline=None)
@given(
    t=st.lists(finite, min_size=1, max_size=30),
    v=st.lists(values, min_size=90, max_size=90),
    pose=st.lists(finite, min_size=3, max_size=3),
)
def test_round_trip_property(t, v, pose):
    t = np.sort(np.array(t))
    n = len(t)
    v = np.array(v[: 3 * n]).reshape(3, n)
    imu = {"t": t, "ax": v[0], "ay": v[1], "wz": v[2]}
    log = MissionLog("p", {"k": 1}, np.array(pose), imu, None, None, None, None, None, None)
    with tempfile.TemporaryDirectory() as d:
        back = read_log(write_log(Path(d) / "m", log))
    assert_tables_bit_equal(log.imu, back.imu)
    assert back.initial_pose.tobytes() == log.initial_pose.tobytes()


# ------------------------------------------------------------------------------------------
# Errors: directory and mission.json
# ------------------------------------------------------------------------------------------


def test_missing_directory(tmp_path):
    expect_error(tmp_path / "nowhere", "nowhere", None, "does not exist")


def test_not_a_directory(tmp_path):
    (tmp_path / "file").write_text("x")
    expect_error(tmp_path / "file", "file", None, "not a directory")


def test_missing_imu(tmp_path):
    d = make_log_dir(tmp_path / "m")
    (d / "imu.csv").unlink()
    expect_error(d, "imu.csv", None, "required file is missing")


def test_missing_mission_json(tmp_path):
    d = make_log_dir(tmp_path / "m", mission=None)
    expect_error(d, "mission.json", None, "required file is missing")


def test_invalid_json_reports_line(tmp_path):
    d = make_log_dir(
        tmp_path / "m", {"mission.json": '{\n  "name": "x",\n  "initial_pose": [1, 2\n}'}
    )
    expect_error(d, "mission.json", 4, "invalid JSON")


def test_json_not_an_object(tmp_path):
    d = make_log_dir(tmp_path / "m", {"mission.json": "[1, 2, 3]"})
    expect_error(d, "mission.json", None, "JSON object", "list")


def test_json_not_utf8(tmp_path):
    d = make_log_dir(tmp_path / "m", {"mission.json": b'{\n"name": "\xff"}'})
    expect_error(d, "mission.json", 2, "invalid UTF-8 byte 0xff")


def test_json_huge_integer(tmp_path):
    text = '{"name": "x", "initial_pose": [1, 2, ' + "9" * 5000 + "]}"
    d = make_log_dir(tmp_path / "m", {"mission.json": text})
    expect_error(d, "mission.json", None, "invalid JSON")


@pytest.mark.parametrize(
    "mission, problem",
    [
        ({"initial_pose": [0, 0, 0]}, "missing required key 'name'"),
        ({"name": 3, "initial_pose": [0, 0, 0]}, "'name' must be a non-empty string"),
        ({"name": "", "initial_pose": [0, 0, 0]}, "'name' must be a non-empty string"),
        ({"name": "x"}, "missing required key 'initial_pose'"),
        ({"name": "x", "initial_pose": [0, 0]}, "'initial_pose' must be a list of 3 finite"),
        ({"name": "x", "initial_pose": "0,0,0"}, "'initial_pose' must be a list of 3 finite"),
        ({"name": "x", "initial_pose": [0, "a", 0]}, "'initial_pose' must be a list of 3 finite"),
        ({"name": "x", "initial_pose": [0, True, 0]}, "'initial_pose' must be a list of 3 finite"),
        ({"name": "x", "initial_pose": [0, float("nan"), 0]}, "'initial_pose' must be a list"),
        ({"name": "x", "initial_pose": [0, 10**400, 0]}, "'initial_pose' must be a list"),
        ({**MISSION, "initial_velocity": [1]}, "'initial_velocity' must be a list of 2 finite"),
        ({**MISSION, "initial_pose_std": [1, 0, 1]}, "'initial_pose_std' must be a list of 3 pos"),
        ({**MISSION, "sensors": [1]}, "'sensors' must be an object"),
    ],
)
def test_bad_mission_fields(tmp_path, mission, problem):
    d = make_log_dir(tmp_path / "m", {"mission.json": json.dumps(mission)})
    expect_error(d, "mission.json", None, problem)


# ------------------------------------------------------------------------------------------
# Errors: CSV files
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "fname, text, row, fragments",
    [
        # header problems
        ("imu.csv", "t,ax,ay\n0,1,2\n", 1, ["header", "missing required column 'wz'"]),
        ("imu.csv", "t,ax,ay,wz,foo\n0,1,2,3,4\n", 1, ["header", "unknown column 'foo'"]),
        ("imu.csv", "t,ax,ay,wz,ax\n0,1,2,3,4\n", 1, ["header", "duplicate column 'ax'"]),
        ("imu.csv", "t,ax,,ay,wz\n", 1, ["header", "empty column name (column 3)"]),
        ("dvl.csv", "\n\nt,vx,vy,vz\n", 3, ["unknown column 'vz'"]),
        ("sonar.csv", "t,range\n", 1, ["missing required column 'bearing'"]),
        ("groundtruth.csv", "t,x,y,heading,vx\n", 1, ["column 'vx' without 'vy'"]),
        # cell problems
        ("imu.csv", IMU + "0.3,1,2\n", 5, ["expected 4 cells", "got 3"]),
        ("imu.csv", IMU + "0.3,1,2,3,\n", 5, ["expected 4 cells", "got 5"]),
        ("imu.csv", "t,ax,ay,wz\n0,1,2,3\n\n\n1,1,abc,3\n", 5, ["column 'ay'", "'abc'"]),
        ("imu.csv", "t,ax,ay,wz\n0,1,,3\n", 2, ["column 'ay'", "not a number: ''"]),
        ("compass.csv", "t,heading\n0,0x10\n", 2, ["column 'heading'", "not a number"]),
        ("compass.csv", "t,heading\n0,1#c\n", 2, ["column 'heading'", "not a number"]),
        ("compass.csv", 'heading,t\n"1",0\n', 2, ["column 'heading'", "not a number"]),
        # time column
        ("imu.csv", "t,ax,ay,wz\n0,1,2,3\nnan,1,2,3\n", 3, ["column 't'", "finite", "nan"]),
        ("dvl.csv", "t,vx,vy\n\n-inf,0,0\n", 3, ["column 't'", "finite", "-inf"]),
        ("imu.csv", IMU + "\n0.15,1,2,3\n", 6, ["backwards", "0.15 after 0.2", "(row 4)"]),
        ("groundtruth.csv", "t,x,y,heading\n5,0,0,0\n4,0,0,0\n", 3, ["backwards", "4.0 after"]),
        # integer columns
        ("sonar.csv", "t,range,bearing,landmark_id\n0,1,2,3\n1,1,2,3.5\n", 3, ["integer", "3.5"]),
        ("landmarks.csv", "id,x,y\n1,0,0\nnan,0,0\n", 3, ["column 'id'", "integer", "nan"]),
        ("landmarks.csv", "id,x,y\n1,0,0\n2,0,0\n1,5,5\n", 4, ["duplicate landmark id 1"]),
        # loops
        ("loops_gt.csv", "start,end\n1,2\n\n5,4\n", 4, ["start must be <= end", "5.0", "4.0"]),
        ("loops_gt.csv", "start,end\nnan,4\n", 2, ["start must be <= end", "nan"]),
        # position fixes: std a positive number of metres, time non-decreasing
        ("fixes.csv", "t,x,y\n0,1,2\n", 1, ["missing required column 'std'"]),
        ("fixes.csv", "t,x,y,std\n0,1,2,1\n\n1,1,2,0\n", 4, ["column 'std'", "got 0.0"]),
        ("fixes.csv", "t,x,y,std\n0,1,2,-1\n", 2, ["column 'std'", "[1e-09, 1000]", "-1.0"]),
        ("fixes.csv", "t,x,y,std\n0,1,2,nan\n", 2, ["column 'std'", "nan"]),
        ("fixes.csv", "t,x,y,std\n0,1,2,inf\n", 2, ["column 'std'", "inf"]),
        ("fixes.csv", "t,x,y,std\n0,1,2,1e4\n", 2, ["column 'std'", "10000.0"]),
        ("fixes.csv", "t,x,y,std\n3,1,2,1\n2,1,2,1\n", 3, ["backwards", "2.0 after 3.0"]),
        ("fixes.csv", "t,x,y,std\n0,1,abc,1\n", 2, ["column 'y'", "'abc'"]),
    ],
)
def test_csv_errors(tmp_path, fname, text, row, fragments):
    d = make_log_dir(tmp_path / "m", {fname: text})
    expect_error(d, fname, row, *fragments)


@pytest.mark.parametrize("fname", ["imu.csv", "compass.csv", "landmarks.csv"])
@pytest.mark.parametrize("text", ["", "\n\n  \n", "\ufeff"])
def test_empty_file_is_an_error(tmp_path, fname, text):
    d = make_log_dir(tmp_path / "m", {fname: text})
    expect_error(d, fname, None, "empty file (no header row)")


def test_imu_needs_a_row(tmp_path):
    d = make_log_dir(tmp_path / "m", {"imu.csv": "t,ax,ay,wz\n\n"})
    expect_error(d, "imu.csv", None, "0 data rows, at least 1 required")


@pytest.mark.parametrize(
    "data, row",
    [
        (b"t,ax,ay,wz\n0,1,2,3\n1,\xff,2,3\n", 3),
        (b"t,a\xe9x,ay,wz\n0,1,2,3\n", 1),
        (b"t,ax,ay,wz\r\n0,1,2,3\r\n\r\n1,1,2,\xc3\r\n", 4),
    ],
)
def test_non_utf8_bytes(tmp_path, data, row):
    d = make_log_dir(tmp_path / "m", {"imu.csv": data})
    expect_error(d, "imu.csv", row, "invalid UTF-8 byte")


def test_error_row_after_fast_path_with_many_rows(tmp_path):
    n = 50_000
    t = np.arange(n, dtype=np.float64)
    t[40_000] = 1.0
    lines = ["t,heading"] + [f"{x!r},0" for x in t.tolist()]
    lines.insert(10, "")  # a blank line shifts rows below it
    d = make_log_dir(tmp_path / "m", {"compass.csv": "\n".join(lines) + "\n"})
    expect_error(d, "compass.csv", 40_003, "backwards", "1.0 after 39999.0")


def test_error_message_truncates_long_cells(tmp_path):
    d = make_log_dir(tmp_path / "m", {"compass.csv": "t,heading\n0," + "x" * 10_000 + "\n"})
    err = expect_error(d, "compass.csv", 2, "column 'heading'")
    assert len(str(err)) < 300


def test_log_format_error_pickles():
    import pickle

    err = pickle.loads(pickle.dumps(LogFormatError("a.csv", "bad", 3)))
    assert str(err) == "a.csv: row 3: bad" and err.row == 3
    assert str(LogFormatError("a.csv", "multi\nline")) == "a.csv: multi line"


# ------------------------------------------------------------------------------------------
# Robustness: garbage never escapes as anything but LogFormatError
# ------------------------------------------------------------------------------------------


def _read_or_format_error(files: dict[str, bytes]) -> None:
    with tempfile.TemporaryDirectory() as d:
        root = make_log_dir(Path(d) / "m", files)
        try:
            log = read_log(root)
        except LogFormatError as err:
            assert "\n" not in str(err)
        else:
            assert isinstance(log, MissionLog)
            assert len(log.imu["t"]) >= 1


VALID_SONAR = (
    b"\xef\xbb\xbft,range,bearing,landmark_id\r\n0,1.5,0.1,3\r\n0.5,nan,-0.2,-1\n\n1,2e3,1,4\n"
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    target=st.sampled_from(["imu.csv", "sonar.csv", "landmarks.csv", "mission.json"]),
    garbage=st.binary(max_size=200),
)
def test_random_garbage(target, garbage):
    _read_or_format_error({target: garbage})


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    which=st.sampled_from(["imu.csv", "sonar.csv", "mission.json"]),
    data=st.data(),
)
def test_random_truncation_and_corruption(which, data):
    original = {
        "imu.csv": IMU.encode(),
        "sonar.csv": VALID_SONAR,
        "mission.json": json.dumps({**MISSION, "initial_pose_std": [1, 1, 0.1]}).encode(),
    }[which]
    cut = data.draw(st.integers(0, len(original)), label="cut")
    corrupted = bytearray(original[:cut])
    for _ in range(data.draw(st.integers(0, 3), label="n_flips")):
        if corrupted:
            pos = data.draw(st.integers(0, len(corrupted) - 1), label="pos")
            corrupted[pos] = data.draw(st.integers(0, 255), label="byte")
    _read_or_format_error({which: bytes(corrupted)})


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    text=st.text(
        alphabet=st.sampled_from(list("0123456789.,-+eEnaifINF_ \t\r\nx\ufeff\u00a0")),
        max_size=120,
    )
)
def test_random_csv_like_text(text):
    _read_or_format_error({"compass.csv": ("t,heading\n" + text).encode()})


# ------------------------------------------------------------------------------------------
# write_log: atomicity and validation
# ------------------------------------------------------------------------------------------


def snapshot(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())}


def failing_after(k: int, real):
    calls = {"n": 0}

    def writer(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > k:
            raise OSError("disk full (simulated)")
        return real(*args, **kwargs)

    return writer


def test_failed_write_leaves_no_partial_directory(tmp_path, monkeypatch):
    monkeypatch.setattr(jio, "_write_csv", failing_after(2, jio._write_csv))
    with pytest.raises(OSError, match="simulated"):
        write_log(tmp_path / "m", random_log(0, 20))
    assert list(tmp_path.iterdir()) == []


def test_failed_overwrite_keeps_old_directory(tmp_path, monkeypatch):
    target = write_log(tmp_path / "m", random_log(0, 20))
    before = snapshot(target)
    monkeypatch.setattr(jio, "_write_csv", failing_after(3, jio._write_csv))
    with pytest.raises(OSError, match="simulated"):
        write_log(target, random_log(1, 30), overwrite=True)
    assert snapshot(target) == before
    assert [p.name for p in tmp_path.iterdir()] == ["m"]


def test_failed_final_swap_restores_old_directory(tmp_path, monkeypatch):
    target = write_log(tmp_path / "m", random_log(0, 20))
    before = snapshot(target)
    real_rename = os.rename

    def rename(src, dst):
        if Path(src).name.startswith(".m.tmp-"):
            raise OSError("rename failed (simulated)")
        return real_rename(src, dst)

    monkeypatch.setattr(jio.os, "rename", rename)
    with pytest.raises(OSError, match="simulated"):
        write_log(target, random_log(1, 30), overwrite=True)
    assert snapshot(target) == before
    assert [p.name for p in tmp_path.iterdir()] == ["m"]


def test_existing_target_requires_overwrite(tmp_path):
    target = write_log(tmp_path / "m", random_log(0, 20))
    (target / "notes.txt").write_text("keep me")
    before = snapshot(target)
    with pytest.raises(FileExistsError):
        write_log(target, random_log(1, 20))
    assert snapshot(target) == before
    write_log(target, random_log(1, 20), overwrite=True)
    assert not (target / "notes.txt").exists()
    assert_tables_bit_equal(read_log(target).imu, random_log(1, 20).imu)
    assert [p.name for p in tmp_path.iterdir()] == ["m"]


def test_overwrite_refuses_to_replace_a_file(tmp_path):
    (tmp_path / "m").write_text("x")
    with pytest.raises(FileExistsError):
        write_log(tmp_path / "m", random_log(0, 5), overwrite=True)
    assert (tmp_path / "m").read_text() == "x"


@pytest.mark.parametrize(
    "change, match",
    [
        ({"imu": {"t": np.zeros(2), "ax": np.zeros(2), "ay": np.zeros(2)}}, "missing required"),
        ({"dvl": {"t": np.zeros(1), "vx": np.zeros(1), "vy": np.zeros(1), "q": 1}}, "unknown"),
        ({"compass": {"t": np.zeros(2), "heading": np.zeros(3)}}, "different lengths"),
        ({"compass": {"t": np.zeros((2, 1)), "heading": np.zeros(2)}}, "1-D"),
        ({"landmarks": {"id": np.array([1.5]), "x": np.zeros(1), "y": np.zeros(1)}}, "integer"),
        ({"initial_pose": np.zeros(2)}, "initial_pose"),
        ({"name": ""}, "name"),
    ],
)
def test_write_log_validates_before_writing(tmp_path, change, match):
    import dataclasses

    log = dataclasses.replace(random_log(0, 5), **change)
    with pytest.raises(ValueError, match=match):
        write_log(tmp_path / "m", log)
    assert list(tmp_path.iterdir()) == []


def test_write_log_creates_parents_and_accepts_int_arrays(tmp_path):
    imu = {"t": np.arange(3), "ax": np.zeros(3), "ay": np.ones(3), "wz": [0, 1, 2]}
    lm = {"id": np.array([1.0, 2.0]), "x": np.zeros(2), "y": np.zeros(2)}
    log = MissionLog("ints", {}, [0, 0, 0], imu, None, None, None, None, lm, None)
    out = write_log(tmp_path / "a" / "b", log)
    back = read_log(out)
    assert back.imu["t"].dtype == np.float64
    np.testing.assert_array_equal(back.imu["wz"], [0.0, 1.0, 2.0])
    assert back.landmarks["id"].dtype == np.int64
    assert (out / "landmarks.csv").read_text().splitlines()[1] == "1,0.0,0.0"


def test_write_text_atomic_replaces_whole_and_keeps_the_old_file_on_failure(tmp_path):
    path = tmp_path / "deep" / "state.json"
    jio.write_text_atomic(path, "first")  # creates the folder
    assert path.read_text() == "first"
    jio.write_text_atomic(path, "second, longer than the first")
    assert path.read_text() == "second, longer than the first"
    with pytest.raises(UnicodeEncodeError):  # fails while writing: the old file is untouched
        jio.write_text_atomic(path, "bad \udc80 surrogate")
    assert path.read_text() == "second, longer than the first"
    assert sorted(p.name for p in path.parent.iterdir()) == ["state.json"]  # no temporary left


def test_replace_marked_block_replaces_only_between_the_markers(tmp_path):
    doc = tmp_path / "README.md"
    before = "# t\n\n<!-- x -->\nold\nlines\n<!-- /x -->\n\n<!-- y -->\nkeep\n<!-- /y -->\nend\n"
    doc.write_text(before)
    assert jio.replace_marked_block(doc, "x", "new")
    expected = "# t\n\n<!-- x -->\nnew\n<!-- /x -->\n\n<!-- y -->\nkeep\n<!-- /y -->\nend\n"
    assert doc.read_text() == expected
    assert jio.replace_marked_block(doc, "x", "new")  # again: the same file, not a second block
    assert doc.read_text() == expected
    for missing in ("z", "/x"):  # no such block: False, the file untouched
        assert not jio.replace_marked_block(doc, missing, "other")
        assert doc.read_text() == expected
    doc.write_text("<!-- /x -->\n<!-- x -->\n")  # the end before the start is no block
    assert not jio.replace_marked_block(doc, "x", "other")
    assert doc.read_text() == "<!-- /x -->\n<!-- x -->\n"
