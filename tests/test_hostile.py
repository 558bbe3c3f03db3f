"""Hostile input through the log reader, the grid, the config and ``jaxslam run``.

Every case either runs with the documented behaviour (docs/log-format.md, "How the filter
uses the readings") or fails with exit status 2 and exactly one line on stderr that names the
file and the problem; none gives a traceback, hangs, or creates or changes an output folder.

Audit of the issue's list against the tests (``logs`` = tests/test_logs.py, ``cli`` =
tests/test_cli.py, ``here`` = this file):

- truncated files: logs ``test_random_truncation_and_corruption`` (imu, sonar, mission.json);
  here ``test_config_bytes_property`` (config files)
- empty files: logs ``test_empty_file_is_an_error``, ``test_imu_needs_a_row``; here
  ``test_config_bytes_property`` (empty config)
- wrong headers: logs ``test_csv_errors`` (missing, unknown, duplicate, empty column names)
- NaN/inf cells: logs ``test_nan_and_inf_values_pass_through``, test_grid
  ``test_nonfinite_readings_are_skipped_and_counted``; here ``test_nonfinite_cells_through_run``
  (every file through ``jaxslam run``, truth files included), ``test_config_property``
- duplicate and backwards time stamps: logs ``test_equal_time_stamps_allowed`` (dvl),
  ``test_csv_errors`` (imu, dvl, groundtruth backwards); here
  ``test_duplicate_time_stamps_in_every_file_run``, ``test_backwards_time_in_every_file_run``,
  ``test_grid_property`` (random stamps)
- huge gaps: none before; here ``test_one_hour_gaps_run``, ``test_far_away_stamp_is_one_line``,
  ``test_grid_property``
- sensors that start after the IMU or stop early, readings outside the IMU span: test_grid
  (one compass reading before t0); here ``test_late_and_early_sensors_run``,
  ``test_readings_long_before_the_imu_are_skipped_and_counted``, ``test_one_hour_gaps_run``
- non-UTF-8 bytes: logs ``test_non_utf8_bytes``, ``test_json_not_utf8``, ``test_random_garbage``;
  here ``test_config_bytes_property`` (config)
- a 10**7-row file: logs ``test_read_large_file_bit_exact`` (2e5 rows); here
  ``test_ten_million_row_compass`` (read in about 1 s; an error in the last row of 10**6 rows)
- config (random values, wrong types, unknown keys, NaN/negative/infinite noise and
  thresholds): cli ``test_bad_configs_fail_with_one_line`` (fixed cases); here
  ``test_config_property``, ``test_config_bytes_property``, ``test_config_extremes``

All ``jaxslam run`` calls use one tiny log (5 s) and ``n_max = 4, m_max = 2``, so they share
one compiled filter (and one more for the 36 051-step gap runs).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from jaxslam import cli, grid, logs
from jaxslam import config as config_mod
from jaxslam.logs import LogFormatError, MissionLog

CFG = {"filter": {"n_max": 4, "m_max": 2}}
T0 = 1000.0


def tiny_log(seconds: float = 5.0, dt: float = 0.1) -> MissionLog:
    """IMU at 10 Hz, compass 5 Hz, DVL 2 Hz, a sonar return every 0.3 s, truth, landmarks."""
    t = np.round(np.arange(0.0, seconds + 1e-9, dt), 6) + T0
    n = len(t)
    imu = {"t": t, "ax": np.zeros(n), "ay": np.zeros(n), "wz": np.full(n, 0.01)}
    tc, td, ts = t[::2], t[::5], t[::3]
    return MissionLog(
        name="tiny",
        meta={},
        initial_pose=np.zeros(3),
        imu=imu,
        compass={"t": tc, "heading": 0.01 * (tc - T0)},
        dvl={"t": td, "vx": np.ones(len(td)), "vy": np.zeros(len(td))},
        sonar={
            "t": ts,
            "range": np.full(len(ts), 10.0),
            "bearing": np.full(len(ts), 0.3),
            "landmark_id": np.zeros(len(ts), np.int64),
        },
        groundtruth={"t": t, "x": t - T0, "y": np.zeros(n), "heading": 0.01 * (t - T0)},
        landmarks={"id": np.array([0]), "x": np.array([10.0]), "y": np.array([3.0])},
        loops_gt=None,
    )


def copy_log(log: MissionLog, **tables) -> MissionLog:
    def copy(t):
        return None if t is None else {k: np.array(v, copy=True) for k, v in t.items()}

    fields = {f: copy(getattr(log, f)) for f in logs.FILES}
    fields.update(tables)
    return dataclasses.replace(log, **fields)


def snapshot(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


def strict_json(text: str):
    def bad(c):
        raise ValueError(f"non-finite number {c} in report.json")

    return json.loads(text, parse_constant=bad)


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """A folder with the tiny log, the small config and one earlier run output (compiled)."""
    b = tmp_path_factory.mktemp("hostile")
    logs.write_log(b / "log", tiny_log())
    (b / "cfg.json").write_text(json.dumps(CFG))
    assert (
        cli.main(["run", str(b / "log"), "--out", str(b / "out"), "--config", str(b / "cfg.json")])
        == 0
    )
    return b


def run(capsys, log_dir: Path, out: Path, config: Path):
    capsys.readouterr()
    # --force: these tests rerun one OUT with many configs (refused without it: issue 18 item 4)
    args = ["run", str(log_dir), "--out", str(out), "--config", str(config), "--force"]
    rc = cli.main(args)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def completed(rc: int, out_dir: Path) -> bool:
    """The run finished and wrote its outputs: exit 0, or exit 3 when (and only when) returns
    were lost to a full map (the tiny filter has 4 landmark slots; issue 18 item 11)."""
    if rc == cli.EXIT_MAP_FULL:
        report = strict_json((out_dir / "report.json").read_text())
        assert report["counts"]["landmark_overflow"] > 0
        return True
    return rc == 0


def assert_one_line_error(rc, err, *fragments):
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("jaxslam: error: ") and "Traceback" not in err
    for f in fragments:
        assert f in lines[0], (f, lines[0])


def assert_good_output(out_dir: Path) -> dict:
    report = strict_json((out_dir / "report.json").read_text())
    tum = np.loadtxt(out_dir / "trajectory.tum")
    assert np.isfinite(tum).all()
    cov = np.loadtxt(out_dir / "trajectory_cov.csv", delimiter=",", skiprows=1)
    assert np.isfinite(cov).all()
    assert report["steps"] == len(tum) - 1
    return report


def check_config(capsys, base: Path, cfg_path: Path, text_or_bytes) -> None:
    """Run with a config file: accepted and a good output, or one line naming the file and
    nothing written (the earlier output is unchanged, no temporary folder is left)."""
    data = text_or_bytes.encode() if isinstance(text_or_bytes, str) else text_or_bytes
    cfg_path.write_bytes(data)
    out = base / "out"
    before = snapshot(out)
    names = sorted(p.name for p in base.iterdir())
    rc, _, err = run(capsys, base / "log", out, cfg_path)
    if rc in (0, cli.EXIT_MAP_FULL) and completed(rc, out / "tiny"):
        assert err.strip() == "" or "Traceback" not in err
        assert_good_output(out / "tiny")
    else:
        assert_one_line_error(rc, err, cfg_path.name)
        assert snapshot(out) == before
    assert sorted(p.name for p in base.iterdir()) == names  # no temporary folder left behind


# ---------------------------------------------------------------------------------------------
# config


# Settings that fix a compiled shape or a static argument: only invalid values are drawn for
# them (a valid one would compile a new filter for each example).
STATIC = {
    ("filter", "n_max"),
    ("filter", "m_max"),
    ("filter", "dt"),
    ("filter", "dtype"),
    ("filter", "jacobians"),
    ("association", "method"),
    ("detector", "anchor"),
    ("detector", "buffer"),
}
KEYS = [
    (s, k)
    for s in ("noise", "association", "detector", "filter", "sim")
    for k in config_mod.DEFAULTS[s]
]

numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-10, max_value=10),
    st.sampled_from([0, -1, 1e-300, 1e-12, 1e-9, 1e3, 1e4, 1e300, 2**31, 10**400, 0.5, 1 - 1e-16]),
    st.integers(),
)
# values that many settings accept (noise sigmas, probabilities, thresholds, windows)
plausible = st.one_of(
    st.floats(min_value=1e-9, max_value=1e3),
    st.floats(min_value=0.9, max_value=0.999999),
    st.sampled_from([1e-9, 1e3, 0.99, 1.0]),
)
junk = st.one_of(
    st.none(),
    st.booleans(),
    st.text(max_size=5),
    st.lists(numbers, max_size=6),
    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
)


def invalid_for_static(section: str, key: str):
    return st.one_of(
        junk.filter(lambda v: not (key == "m_max" and v is None) and not isinstance(v, str)),
        st.sampled_from([0, -3, 2.5, 1e300, 10**400, float("nan"), 10**6]),
    ).filter(
        lambda v: (
            not (
                key == "dt"
                and (
                    v is None
                    or (isinstance(v, int | float) and 0 < v <= 3600 and not isinstance(v, bool))
                )
            )
        )
    )


@st.composite
def configs(draw):
    cfg: dict = {"filter": dict(CFG["filter"])}
    for _ in range(draw(st.integers(1, 3))):
        section, key = draw(st.sampled_from(KEYS))
        default = config_mod.DEFAULTS[section][key]
        if (section, key) in STATIC:
            value = draw(invalid_for_static(section, key))
        elif isinstance(default, list):
            n = len(default)
            value = draw(
                st.one_of(
                    st.lists(plausible, min_size=n, max_size=n),
                    st.lists(plausible, min_size=n, max_size=n),
                    st.lists(numbers, min_size=n, max_size=n),
                    junk,
                    numbers,
                )
            )
        else:
            value = draw(st.one_of(plausible, plausible, numbers, junk))
        cfg.setdefault(section, {})[key] = value
    if draw(st.integers(0, 9)) == 0:  # an unknown key or section
        section = draw(st.sampled_from(["noise", "filter", "bogus", "noise\n", ""]))
        cfg.setdefault(section, {})[draw(st.text(max_size=4))] = 1
    return cfg


@settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck))
@given(cfg=configs())
def test_config_property(base, capsys, cfg):
    try:
        text = json.dumps(cfg)
    except ValueError:  # pragma: no cover - json.dumps writes NaN and 10**400 happily
        assume(False)
    check_config(capsys, base, base / "c.json", text)


log_uniform = st.floats(min_value=-9, max_value=3).map(lambda e: 10.0**e)


@st.composite
def valid_configs(draw):
    """Settings inside the documented limits (the traced ones: no recompilation)."""
    noise = {}
    for key, default in config_mod.DEFAULTS["noise"].items():
        if key == "sonar_model":  # a static setting (another program), not a traced one
            continue
        if key == "sonar_dof":
            if draw(st.booleans()):
                noise[key] = draw(st.floats(0.5, 1e6))
            continue
        if draw(st.booleans()):
            n = len(default) if isinstance(default, list) else 0
            noise[key] = (
                draw(st.lists(log_uniform, min_size=n, max_size=n)) if n else draw(log_uniform)
            )
    gate = draw(st.floats(1e-6, 0.999999))
    std = draw(st.lists(st.one_of(st.just(0.0), log_uniform), min_size=5, max_size=5))
    return {
        "noise": noise,
        "association": {
            "gate_prob": gate,
            "new_landmark_prob": draw(st.floats(gate, 0.999999)),
            "tentative_window": draw(st.sampled_from([0.0, 0.5, 1e9])),
        },
        "detector": {k: draw(st.sampled_from([0.0, 1.0, 1e9])) for k in ("dt1", "dist", "tol")},
        "filter": {**CFG["filter"], "initial_std": std},
    }


@settings(max_examples=30, deadline=None, suppress_health_check=list(HealthCheck))
@given(cfg=valid_configs())
def test_valid_configs_run_with_finite_outputs(base, capsys, cfg):
    (base / "v.json").write_text(json.dumps(cfg))
    rc, _, err = run(capsys, base / "log", base / "out", base / "v.json")
    assert completed(rc, base / "out" / "tiny"), err
    assert_good_output(base / "out" / "tiny")


@settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck))
@given(data=st.data())
def test_config_bytes_property(base, capsys, data):
    original = json.dumps(
        {"noise": {"r_range": 0.4, "q_xy": [0.02, 0.02]}, "detector": {"dt1": 30}, **CFG},
        indent=1,
    ).encode()
    cut = data.draw(st.integers(0, len(original)), label="cut")
    corrupted = bytearray(original[:cut])
    for _ in range(data.draw(st.integers(0, 3), label="n_flips")):
        if corrupted:
            pos = data.draw(st.integers(0, len(corrupted) - 1), label="pos")
            corrupted[pos] = data.draw(st.sampled_from([0xFF, 0xC3, 0x00, ord("\n"), ord("9")]))
    check_config(capsys, base, base / "b.json", bytes(corrupted))


@pytest.mark.parametrize(
    "text, fragment",
    [
        ('{"filter": {"n_max": ' + "1" * 400 + "}}", "filter.n_max"),
        ('{"noise": {"q_phi": ' + "1" * 400 + "}}", "noise.q_phi"),
        ('{"filter": {"n_max": ' + "9" * 5000 + "}}", "invalid JSON"),
        ("[" * 100_000, "invalid JSON"),
        ('{"noise": {"q_phi": NaN}}', "noise.q_phi"),
        ('{"noise": {"r_range": -Infinity}}', "noise.r_range"),
        ('{"noise": {"q_xy": [1e30, 1e30]}}', "noise.q_xy"),
        ('{"noise": {"q_xy": [1e-300, 1]}}', "noise.q_xy"),
        ('{"filter": {"n_max": 1e9}}', "filter.n_max"),
        ('{"filter": {"m_max": 100000}}', "filter.m_max"),
        ('{"filter": {"initial_std": [0, 0, 1e300, 0, 0]}}', "filter.initial_std"),
        ('{"filter": {"dt": 1e300}}', "filter.dt"),
        ('{"association": {"max_nodes": 1e12}}', "association.max_nodes"),
        ('{"detector": {"buffer": 1e300}}', "detector.buffer"),
        ('{"detector": {"dt1": -1e-9}}', "detector.dt1"),
        ('{"noise\\n": {}}', "unknown section"),
        ("\ufeff{}", "row 1"),
        ("", "row 1"),
        (b'{"noise": {"r_range": 0.\xff}}', "UTF-8"),
    ],
)
def test_config_extremes(base, capsys, text, fragment):
    check_config(capsys, base, base / "x.json", text)
    rc, _, err = run(capsys, base / "log", base / "out", base / "x.json")
    assert_one_line_error(rc, err, "x.json", fragment)


def test_config_tiny_filter_dt_is_one_line_about_the_grid(base, capsys):
    (base / "dt.json").write_text(json.dumps({"filter": {"n_max": 4, "m_max": 2, "dt": 1e-9}}))
    before = snapshot(base / "out")
    rc, _, err = run(capsys, base / "log", base / "out", base / "dt.json")
    assert_one_line_error(rc, err, "imu.csv", "filter.dt", "grid steps")
    assert snapshot(base / "out") == before


# ---------------------------------------------------------------------------------------------
# time stamps through `jaxslam run`


def run_log(capsys, base: Path, name: str, log: MissionLog, expect_rc: int = 0):
    logs.write_log(base / name, log, overwrite=True)
    out = base / f"out_{name}"
    rc, stdout, err = run(capsys, base / name, out, base / "cfg.json")
    if expect_rc == 0:
        assert completed(rc, out / "tiny"), err
        # the warnings: on stderr, stdout has the results only (issue 18 item 9)
        return assert_good_output(out / "tiny"), err, out / "tiny"
    assert_one_line_error(rc, err)
    assert not out.exists()
    return None, err, None


def test_duplicate_time_stamps_in_every_file_run(base, capsys):
    log = tiny_log()
    dup = {}
    for f in ("imu", "compass", "dvl", "sonar", "groundtruth"):
        table = getattr(log, f)
        idx = np.sort(np.concatenate([np.arange(len(table["t"])), [3, 3, 4]]))
        dup[f] = {k: v[idx] for k, v in table.items()}
    report, _, out = run_log(capsys, base, "dup", copy_log(log, **dup))
    assert report["steps"] == 51  # same grid: duplicates do not add steps
    n = len(dup["sonar"]["t"])
    rows = (out / "associations.csv").read_text().splitlines()[1:]
    assert len(rows) == n  # every return has a row, none lost
    assert "overflow" not in {r.split(",")[-1] for r in rows} or report["overflows"]["returns"]


@pytest.mark.parametrize("field", ["imu", "compass", "dvl", "sonar", "groundtruth"])
def test_backwards_time_in_every_file_run(base, capsys, field):
    log = tiny_log()
    table = {k: v.copy() for k, v in getattr(log, field).items()}
    table["t"][5] = table["t"][4] - 0.05
    _, err, _ = run_log(capsys, base, f"back_{field}", copy_log(log, **{field: table}), 2)
    assert f"{field}.csv: row 7: column 't': time goes backwards" in err


def test_late_and_early_sensors_run(base, capsys):
    """Compass only in the last second, DVL only in the first, sonar from 2 s to 3 s: the
    grid is the IMU's; each reading is used in its step."""
    log = tiny_log()

    def window(table, lo, hi):
        keep = (table["t"] >= T0 + lo) & (table["t"] <= T0 + hi)
        return {k: v[keep] for k, v in table.items()}

    late = copy_log(
        log,
        compass=window(log.compass, 4.0, 5.0),
        dvl=window(log.dvl, 0.0, 1.0),
        sonar=window(log.sonar, 2.0, 3.0),
    )
    report, stdout, out = run_log(capsys, base, "late", late)
    assert report["steps"] == 51 and report["grid"]["outside_imu"] == {}
    assert "IMU sample" not in stdout  # no warning about the time grid
    rows = (out / "associations.csv").read_text().splitlines()[1:]
    assert len(rows) == len(late.sonar["t"]) and all(float(r.split(",")[0]) >= T0 + 2 for r in rows)


def test_readings_long_before_the_imu_are_skipped_and_counted(base, capsys):
    """An hour of compass, DVL and sonar before the first IMU sample: only the readings within
    one step before it are applied; the rest are skipped, counted and warned about (they used
    to be piled onto step 1, which widened every step to 7 200 sonar slots and hung)."""
    log = tiny_log()
    early = np.arange(-3600.0, 0.0, 0.5) + T0  # the last one is t0 - 0.5: skipped too
    near = np.array([T0 - 0.05])  # within one step: applied at step 1
    pre = np.concatenate([early, near])
    k = len(pre)
    # the stale readings are absurd (9 m/s, 2 rad); the one within a step is a sane copy of
    # the first real reading (it is applied, and no outlier gate is on by default)
    e = len(early)
    changed = copy_log(
        log,
        compass={
            "t": np.concatenate([pre, log.compass["t"]]),
            "heading": np.concatenate(
                [np.full(e, 2.0), log.compass["heading"][:1], log.compass["heading"]]
            ),
        },
        dvl={
            "t": np.concatenate([pre, log.dvl["t"]]),
            "vx": np.concatenate([np.full(e, 9.0), log.dvl["vx"][:1], log.dvl["vx"]]),
            "vy": np.concatenate([np.zeros(e), log.dvl["vy"][:1], log.dvl["vy"]]),
        },
        sonar={
            "t": np.concatenate([pre, log.sonar["t"]]),
            "range": np.concatenate([np.full(k, 5.0), log.sonar["range"]]),
            "bearing": np.concatenate([np.full(k, 0.1), log.sonar["bearing"]]),
            "landmark_id": np.concatenate([np.full(k, -1), log.sonar["landmark_id"]]),
        },
    )
    inputs, info = grid.grid_log(changed)  # m_max=None: the automatic choice
    assert inputs.sonar_valid.shape == (51, 2)  # t0 - 0.05 and t0 share step 1
    assert inputs.compass_count[0] == 2 and inputs.dvl_count[0] == 2
    for sensor in ("compass", "dvl", "sonar"):
        assert info.outside_imu[sensor] == {"before": k, "after": 0, "skipped": len(early)}
    np.testing.assert_array_equal(info.sonar_early_rows, np.arange(len(early)))

    report, stdout, out = run_log(capsys, base, "early", changed)
    assert report["grid"]["outside_imu"]["sonar"]["skipped"] == len(early)
    assert f"sonar: {k} readings before the first IMU sample ({len(early)} of them" in stdout
    status = [r.split(",")[-1] for r in (out / "associations.csv").read_text().splitlines()[1:]]
    assert status.count("before_imu") == len(early) and len(status) == len(changed.sonar["t"])

    # Dead reckoning is unaffected by the stale 9 m/s DVL readings and heading 2 rad.
    # (against a run of its own: base / "out" is rewritten by the random-config tests)
    # The same log with only the reading within a step: equal to rounding.
    def near_only(table):
        return {k: np.delete(v, np.arange(e)) for k, v in table.items()}

    plain = copy_log(
        log,
        compass=near_only(changed.compass),
        dvl=near_only(changed.dvl),
        sonar=near_only(changed.sonar),
    )
    base_report, _, _ = run_log(capsys, base, "plain", plain)
    assert report["dead_reckoning"]["ate_rmse"] == pytest.approx(
        base_report["dead_reckoning"]["ate_rmse"], rel=1e-9
    )


def test_one_hour_gaps_run(base, capsys):
    """A 1-hour gap inside the IMU, and a compass reading 1 hour after the IMU's end: the grid
    covers them (the last control is held), each run says so in a warning; both grids have the
    same 36 051 steps, so they share one compile."""
    log = tiny_log()
    imu = {k: v.copy() for k, v in log.imu.items()}
    imu["t"][25:] += 3600.0
    shifted = {}
    for f in ("compass", "dvl", "sonar", "groundtruth"):
        table = {k: v.copy() for k, v in getattr(log, f).items()}
        table["t"] = np.where(table["t"] >= imu["t"][24] + 0.05, table["t"] + 3600.0, table["t"])
        shifted[f] = table
    report, stdout, _ = run_log(capsys, base, "gap", copy_log(log, imu=imu, **shifted))
    assert report["steps"] == 36051
    assert report["grid"]["imu_max_gap_s"] == pytest.approx(3600.1)
    assert "3600.1 s without an IMU sample after t = 1002.4" in stdout

    compass = {k: v.copy() for k, v in log.compass.items()}
    compass["t"] = np.append(compass["t"], T0 + 3605.1)
    compass["heading"] = np.append(compass["heading"], 0.0)
    report, stdout, _ = run_log(capsys, base, "after", copy_log(log, compass=compass))
    assert report["steps"] == 36051
    assert report["grid"]["outside_imu"] == {"compass": {"before": 0, "after": 1, "skipped": 0}}
    assert "and 1 after the last (the last control is held)" in stdout


@pytest.mark.parametrize("t_far", [1.7e9, 1e300])
def test_far_away_stamp_is_one_line(base, capsys, t_far):
    """One sonar return stamped in Unix seconds while the rest count from 1000 s would need
    1.7e10 grid steps (it used to fail with a MemoryError traceback)."""
    log = tiny_log()
    sonar = {k: np.append(v, v[-1]) for k, v in log.sonar.items()}
    sonar["t"][-1] = t_far
    _, err, _ = run_log(capsys, base, "far", copy_log(log, sonar=sonar), 2)
    assert "sonar.csv" in err and "grid steps" in err and "one clock" in err


def test_nonfinite_cells_through_run(base, capsys):
    """NaN/inf in every sensor and truth file: skipped and counted, never NaN in the outputs
    (a NaN in groundtruth.csv used to make the ATE NaN and report.json invalid JSON)."""
    log = tiny_log()
    c = copy_log(log)
    c.imu["ax"][3] = np.nan
    c.imu["wz"][7] = np.inf
    c.compass["heading"][2] = -np.inf
    c.dvl["vy"][1] = np.nan
    c.sonar["range"][4] = np.inf
    c.groundtruth["x"][10] = np.nan
    c.groundtruth["heading"][11] = np.inf
    lm = {"id": np.array([0, 1]), "x": np.array([10.0, np.nan]), "y": np.array([3.0, 0.0])}
    c = dataclasses.replace(c, landmarks=lm)
    report, stdout, out = run_log(capsys, base, "nan", c)
    assert report["rejected_readings"]["nonfinite_in_log"] == {
        "imu": 2,
        "compass": 1,
        "dvl": 1,
        "sonar": 1,
    }
    assert report["truth_nonfinite_rows"] == {"groundtruth.csv": 2, "landmarks.csv": 1}
    assert math.isfinite(report["slam"]["ate_rmse"]) and report["slam"]["truth_steps"] == 50
    assert "groundtruth.csv: 2 rows with a non-finite value were left out" in stdout
    rows = (out / "associations.csv").read_text().splitlines()[1:]
    assert rows[4].endswith(",invalid") and len(rows) == len(c.sonar["t"])


# ---------------------------------------------------------------------------------------------
# the grid under random time stamps (no compile: grid_log only)


def _stamps(draw, n_max, start):
    steps = draw(
        st.lists(
            st.one_of(
                st.just(0.0),
                st.floats(0.01, 0.3),
                st.sampled_from([3600.0, 1e-7]),
            ),
            min_size=0,
            max_size=n_max,
        )
    )
    return start + np.cumsum(np.array(steps, float)) if steps else np.zeros(0)


@settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))
@given(data=st.data())
def test_grid_property(data):
    """Random stamps (duplicates, 1-hour gaps, readings before, inside and after the IMU):
    either a one-line error, or every reading is accounted for exactly once."""
    draw = data.draw
    imu_t = _stamps(draw, 12, draw(st.sampled_from([0.0, 1e9])))
    assume(len(imu_t) >= 1)
    n = len(imu_t)
    imu = {"t": imu_t, "ax": np.ones(n), "ay": np.zeros(n), "wz": np.zeros(n)}
    start = imu_t[0] + draw(st.sampled_from([-7200.0, -1.0, -0.05, 0.0, 0.5, 5000.0]))
    ct = _stamps(draw, 10, start)
    heading = np.array(
        draw(st.lists(st.sampled_from([0.1, np.nan, np.inf]), min_size=len(ct), max_size=len(ct)))
    )
    st_ = _stamps(draw, 10, imu_t[0] + draw(st.sampled_from([-7200.0, -0.05, 0.3])))
    rng_ = np.array(
        draw(st.lists(st.sampled_from([5.0, np.nan]), min_size=len(st_), max_size=len(st_)))
    )
    log = MissionLog(
        "g",
        {},
        np.zeros(3),
        imu,
        {"t": ct, "heading": heading},
        None,
        {"t": st_, "range": rng_, "bearing": np.zeros(len(st_))},
        None,
        None,
        None,
    )
    dt = draw(st.sampled_from([None, 0.1, 1e-6]))
    m_max = draw(st.sampled_from([None, 1, 2]))
    try:
        inputs, info = grid.grid_log(log, dt=dt, m_max=m_max)
    except LogFormatError as e:
        msg = str(e)
        assert "\n" not in msg and ("imu.csv" in msg or "compass.csv" in msg or "sonar.csv" in msg)
        return
    steps = inputs.dt.shape[0]
    assert steps <= grid.MAX_STEPS
    assert all(np.isfinite(np.asarray(a, float)).all() for a in inputs)
    d = inputs.dt[0]
    # compass: applied + skipped as early + non-finite == all
    early = ct < log.imu["t"][0] - d * (1 + 1e-6)
    finite = np.isfinite(heading)
    assert inputs.compass_count.sum() == np.sum(finite & ~early)
    assert info.nonfinite["compass"] == np.sum(~finite & ~early)
    if len(ct) and np.any(ct < imu_t[0]):
        assert info.outside_imu["compass"]["skipped"] == np.sum(early)
    # sonar: every row in exactly one of slots, overflow, non-finite, early
    placed = info.sonar_row[info.sonar_row >= 0]
    parts = np.concatenate(
        [placed, info.sonar_dropped_rows, info.sonar_nonfinite_rows, info.sonar_early_rows]
    )
    np.testing.assert_array_equal(np.sort(parts), np.arange(len(st_)))
    assert inputs.sonar_overflow.sum() == len(info.sonar_dropped_rows)
    assert inputs.sonar_valid.shape[1] <= max(grid.AUTO_M_MAX, m_max or 0)
    # the grid covers every applied reading
    if len(placed):
        assert info.t[-1] >= st_[placed].max() - 1e-6 * d


def test_many_returns_with_one_stamp_are_capped_and_counted():
    """10 000 sonar returns stamped at one instant: m_max=None takes at most AUTO_M_MAX slots;
    the surplus is counted as overflow, not silently lost."""
    log = tiny_log()
    k = 10_000
    sonar = {"t": np.full(k, T0 + 1.0), "range": np.full(k, 5.0), "bearing": np.zeros(k)}
    inputs, info = grid.grid_log(copy_log(log, sonar=sonar))
    assert inputs.sonar_valid.shape[1] == grid.AUTO_M_MAX
    assert inputs.sonar_overflow.sum() == k - grid.AUTO_M_MAX == len(info.sonar_dropped_rows)


# ---------------------------------------------------------------------------------------------
# a big file


def _compass_bytes(n: int) -> bytes:
    """'t,heading' and n rows '<8-digit t>,<digit>' built with numpy (t = row index)."""
    i = np.arange(n, dtype=np.int64)
    rows = np.empty((n, 11), np.uint8)
    for d in range(8):
        rows[:, 7 - d] = 48 + (i // 10**d) % 10
    rows[:, 8] = ord(",")
    rows[:, 9] = 48 + i % 7
    rows[:, 10] = ord("\n")
    return b"t,heading\n" + rows.tobytes()


def test_ten_million_row_compass(tmp_path):
    """A 10**7-row compass.csv (110 MB) is read correctly and fast (about 1 s here); an error in
    the last row of a 10**6-row file is named by its row (the row-by-row rescan: ~1 s)."""
    n = 10_000_000
    d = tmp_path / "m"
    logs.write_log(d, dataclasses.replace(tiny_log(), compass=None, sonar=None, dvl=None))
    (d / "compass.csv").write_bytes(_compass_bytes(n))
    start = time.perf_counter()
    log = logs.read_log(d)
    seconds = time.perf_counter() - start
    c = log.compass
    assert len(c["t"]) == n
    assert c["t"][0] == 0.0 and c["t"][-1] == n - 1 and c["t"][1_234_567] == 1_234_567.0
    np.testing.assert_array_equal(c["heading"][:9], [0, 1, 2, 3, 4, 5, 6, 0, 1])
    assert c["heading"][-1] == (n - 1) % 7
    assert seconds < 60, seconds
    del log, c
    n = 1_000_000
    data = _compass_bytes(n)
    (d / "compass.csv").write_bytes(data[:-2] + b"x\n")
    with pytest.raises(LogFormatError) as e:
        logs.read_log(d)
    assert str(e.value).endswith(f"compass.csv: row {n + 1}: column 'heading': not a number: 'x'")
    (d / "compass.csv").write_bytes(data[:-11] + b"00000001,0\n")
    with pytest.raises(LogFormatError, match=rf"row {n + 1}: column 't': time goes backwards"):
        logs.read_log(d)
