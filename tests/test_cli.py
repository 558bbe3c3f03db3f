"""The command line end to end: simulate, run, outputs, and one-line errors."""

import json
import runpy
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from jaxslam import cli, logs, pipeline, sim

ROOT = Path(__file__).resolve().parents[1]


def short_log(path: Path, seconds=120.0) -> Path:
    """A simulated one_loop log cut to its first ``seconds`` (keeps the tests quick)."""
    cfg = sim.SimConfig()
    m = sim.simulate_jit(jax.random.key(7), "one_loop", cfg)
    log = pipeline.mission_to_log(m, "one_loop", 7, cfg)

    def cut(table):
        keep = table["t"] <= seconds
        return {k: v[keep] for k, v in table.items()}

    logs.write_log(path, derived_log(log, "short", cut, {"start": np.zeros(0), "end": np.zeros(0)}))
    return path


def derived_log(log: logs.MissionLog, name: str, change, loops_gt) -> logs.MissionLog:
    """``log`` renamed, with ``change`` applied to each time-stamped sensor and truth table."""

    def apply(table):
        return None if table is None else change(table)

    return logs.MissionLog(
        name=name,
        meta={**log.meta, "name": name},
        initial_pose=log.initial_pose,
        imu=apply(log.imu),
        compass=apply(log.compass),
        dvl=apply(log.dvl),
        sonar=apply(log.sonar),
        groundtruth=apply(log.groundtruth),
        landmarks=log.landmarks,
        loops_gt=loops_gt,
    )


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    base = tmp_path_factory.mktemp("cli")
    log_dir = short_log(base / "short")
    config = base / "config.json"
    config.write_text(json.dumps({"filter": {"n_max": 48}}))
    rc = cli.main(["run", str(log_dir), "--out", str(base / "out"), "--config", str(config)])
    assert rc == 0
    return log_dir, base / "out" / "short"


# issue 18 item 10
def test_item10_run_folders_follow_the_umask(run_dir):
    import os
    import stat

    umask = os.umask(0)
    os.umask(umask)
    _, out = run_dir
    for folder in (out, out.parent):  # not tempfile.mkdtemp's 0o700
        assert stat.S_IMODE(folder.stat().st_mode) == 0o777 & ~umask, folder


# the files `jaxslam run` writes for every log
OUTPUTS = (
    "trajectory.tum",
    "trajectory_cov.csv",
    "map.csv",
    "loops.csv",
    "associations.csv",
    "report.json",
    "figure.png",
)


def test_run_writes_every_output_with_the_logs_own_time_stamps(run_dir):
    log_dir, out = run_dir
    for name in OUTPUTS:
        assert (out / name).stat().st_size > 0, name
    log = logs.read_log(log_dir)
    tum = np.loadtxt(out / "trajectory.tum")
    assert tum.shape[1] == 8
    # Grid times are the log's own: first IMU stamp, then every dt.
    np.testing.assert_allclose(tum[0, 0], log.imu["t"][0])
    np.testing.assert_allclose(np.diff(tum[:, 0]), 0.1, atol=1e-9)
    # Yaw-only unit quaternion.
    np.testing.assert_allclose(np.linalg.norm(tum[:, 4:8], axis=1), 1.0, atol=1e-12)
    np.testing.assert_array_equal(tum[:, 2:6][:, [1, 2, 3]], 0.0)
    assert (out / "loops.csv").read_text().startswith("t,x,y,landmark,loop_start_t")
    # the paper's model (no bias state on): no biases.csv, no report entry
    assert not (out / "biases.csv").exists()
    assert "biases" not in json.loads((out / "report.json").read_text())


def test_report_ate_matches_an_independent_computation(run_dir):
    log_dir, out = run_dir
    log = logs.read_log(log_dir)
    report = json.loads((out / "report.json").read_text())
    tum = np.loadtxt(out / "trajectory.tum")[1:]  # row 0 is the given initial pose
    gt = log.groundtruth
    x = np.interp(tum[:, 0], gt["t"], gt["x"])
    y = np.interp(tum[:, 0], gt["t"], gt["y"])
    inside = tum[:, 0] <= gt["t"][-1]
    err = np.hypot(tum[inside, 1] - x[inside], tum[inside, 2] - y[inside])
    assert report["slam"]["ate_rmse"] == pytest.approx(np.sqrt(np.mean(err**2)), rel=1e-9)
    assert report["slam"]["final_error"] == pytest.approx(err[-1], rel=1e-9)
    assert report["dead_reckoning"]["ate_rmse"] > 0
    assert report["status"] == 0
    assert report["steps"] == len(tum)


def test_associations_cover_every_return_and_agree_with_the_map(run_dir):
    log_dir, out = run_dir
    log = logs.read_log(log_dir)
    report = json.loads((out / "report.json").read_text())
    rows = (out / "associations.csv").read_text().splitlines()
    assert rows[0] == "t,range,bearing,landmark,map_id,status"
    body = [r.split(",") for r in rows[1:]]
    assert len(body) == len(log.sonar["t"])
    np.testing.assert_array_equal([float(r[0]) for r in body], log.sonar["t"])
    statuses = [r[5] for r in body]
    c = report["counts"]
    assert statuses.count("new") == c["new"] == report["landmarks"] + c["removed"]
    assert statuses.count("fused") == c["fused"]
    map_ids = {int(r.split(",")[0]) for r in (out / "map.csv").read_text().splitlines()[1:]}
    new_ids = [int(r[4]) for r in body if r[5] == "new"]
    # every landmark has its own number (slots are reused after a removal, numbers are not)
    assert sorted(new_ids) == list(range(c["new"]))
    assert map_ids <= set(new_ids) and len(map_ids) == report["landmarks"]
    # a landmark that was fused was re-observed, so it is never removed as tentative
    assert all(int(r[3]) in map_ids for r in body if r[5] == "fused")


def test_map_observations_count_the_landmarks_returns_in_the_associations(run_dir):
    _, out = run_dir
    report = json.loads((out / "report.json").read_text())
    rows = (out / "map.csv").read_text().splitlines()
    assert rows[0] == "id,x,y,cov_xx,cov_xy,cov_yy,observations,landmark_id"
    observations = {int(r.split(",")[0]): int(r.split(",")[6]) for r in rows[1:]}
    body = [r.split(",") for r in (out / "associations.csv").read_text().splitlines()[1:]]
    # one observation for the return that made it, one for every return fused into it
    counted = {j: 0 for j in observations}
    for r in body:
        if r[5] in ("new", "fused") and int(r[4]) in counted:
            counted[int(r[4])] += 1
    assert observations == counted
    once = sum(n == 1 for n in observations.values())
    assert 0 < report["tentative_landmarks"] == once < report["landmarks"]


def test_bad_config_key_is_one_line_and_writes_nothing(tmp_path, capsys):
    log_dir = short_log(tmp_path / "log", seconds=5)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"filter": {"n_maxx": 3}}))
    rc = cli.main(["run", str(log_dir), "--out", str(tmp_path / "out"), "--config", str(bad)])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1
    assert "bad.json" in err and "filter.n_maxx" in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "content, problem",
    [
        ('{"noise": {"r_range": -1}}', "noise.r_range"),
        ('{"association": {"method": "magic"}}', "association.method"),
        ('{"filter": {"n_max": 2.5}}', "filter.n_max"),
        ('{"filter": ', "row 1"),
        ('{"bogus": {}}', "bogus"),
        ('{"detector": {"anchor": "last"}}', "detector.anchor"),
        ('{"detector": {"dt3": -5}}', "detector.dt3"),
        ('{"association": {"max_nodes": 0}}', "association.max_nodes"),
        ('{"association": {"tentative_window": -1}}', "association.tentative_window"),
    ],
)
def test_bad_configs_fail_with_one_line(tmp_path, capsys, content, problem):
    path = tmp_path / "c.json"
    path.write_text(content)
    rc = cli.main(["simulate", "--out", str(tmp_path / "o"), "--config", str(path)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and problem in err and "c.json" in err
    assert not (tmp_path / "o").exists()


def test_bad_log_is_one_line_and_keeps_existing_output(tmp_path, capsys):
    log_dir = short_log(tmp_path / "log", seconds=5)
    out = tmp_path / "out"
    (out / "short").mkdir(parents=True)
    (out / "short" / "keep.txt").write_text("old result")
    text = (log_dir / "dvl.csv").read_text().splitlines()
    text[3] = "1.0,abc,0.0"
    (log_dir / "dvl.csv").write_text("\n".join(text) + "\n")
    rc = cli.main(["run", str(log_dir), "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1
    assert "dvl.csv" in err and "row 4" in err and "vx" in err
    assert (out / "short" / "keep.txt").read_text() == "old result"


def test_console_script_help_lists_defaults():
    proc = subprocess.run(
        [sys.executable, "-m", "jaxslam.cli", "run", "--help"], capture_output=True, text=True
    )
    assert proc.returncode == 0
    assert "n_max" in proc.stdout and "gate_prob" in proc.stdout
    proc = subprocess.run(
        [sys.executable, "-m", "jaxslam.cli", "simulate", "--help"], capture_output=True, text=True
    )
    assert "default: one_loop" in proc.stdout


def test_readme_example_runs(capsys):
    runpy.run_path(str(ROOT / "experiments" / "readme_example.py"))
    line = capsys.readouterr().out.strip()
    assert line.startswith("ATE [m]:")
    assert 0 < float(line.split(":")[1]) < 5.0


def test_batched_run_of_two_logs_equals_separate_runs(tmp_path):
    # Logs of different lengths share one padded, vmapped call; padding must change nothing.
    a = short_log(tmp_path / "a", seconds=40)
    b = short_log(tmp_path / "b", seconds=25)  # same log name: outputs use the folder names
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"filter": {"n_max": 24, "m_max": 4}}))
    assert (
        cli.main(["run", str(a), str(b), "--out", str(tmp_path / "both"), "--config", str(cfg)])
        == 0
    )
    assert sorted(p.name for p in (tmp_path / "both").iterdir()) == ["a", "b"]
    for d in (a, b):
        out = tmp_path / f"alone_{d.name}"
        assert cli.main(["run", str(d), "--out", str(out), "--config", str(cfg)]) == 0
        both = np.loadtxt(tmp_path / "both" / d.name / "trajectory.tum")
        alone = np.loadtxt(out / "short" / "trajectory.tum")
        assert both.shape == alone.shape
        np.testing.assert_allclose(both, alone, rtol=0, atol=1e-9)


def test_unsafe_mission_names_stay_inside_out(tmp_path, capsys):
    log_dir = short_log(tmp_path / "safe_folder", seconds=5)
    meta = json.loads((log_dir / "mission.json").read_text())
    meta["name"] = "../victim"
    (log_dir / "mission.json").write_text(json.dumps(meta))
    (tmp_path / "victim").mkdir()
    (tmp_path / "victim" / "data.txt").write_text("precious")
    assert cli.main(["run", str(log_dir), "--out", str(tmp_path / "o")]) == 0
    assert (tmp_path / "victim" / "data.txt").read_text() == "precious"
    assert (tmp_path / "o" / "safe_folder" / "report.json").is_file()


def test_outputs_never_overwrite_foreign_folders(tmp_path, capsys):
    foreign = tmp_path / "thesis"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("years of work")
    rc = cli.main(["simulate", "--scenario", "no_loop", "--out", str(foreign)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "thesis" in err
    assert (foreign / "thesis.tex").read_text() == "years of work"
    log_dir = short_log(tmp_path / "log", seconds=5)
    (tmp_path / "o" / "short").mkdir(parents=True)
    (tmp_path / "o" / "short" / "notes.txt").write_text("mine")
    rc = cli.main(["run", str(log_dir), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "notes.txt" not in err and "report.json" in err
    assert (tmp_path / "o" / "short" / "notes.txt").read_text() == "mine"
    # An earlier run output is replaced.
    (tmp_path / "o" / "short" / "notes.txt").unlink()
    assert cli.main(["run", str(log_dir), "--out", str(tmp_path / "o")]) == 0
    assert cli.main(["run", str(log_dir), "--out", str(tmp_path / "o")]) == 0


@pytest.mark.parametrize("case", ["out_is_file", "out_under_file", "config_is_dir", "one_imu_row"])
def test_more_bad_inputs_are_one_line(tmp_path, capsys, case):
    log_dir = short_log(tmp_path / "log", seconds=5)
    args = ["run", str(log_dir), "--out", str(tmp_path / "o")]
    expect = None
    if case == "out_is_file":
        (tmp_path / "f.txt").write_text("x")
        args[-1] = str(tmp_path / "f.txt")
        expect = "f.txt"
    elif case == "out_under_file":
        (tmp_path / "f.txt").write_text("x")
        args[-1] = str(tmp_path / "f.txt" / "sub")
        expect = "f.txt"
    elif case == "config_is_dir":
        args += ["--config", str(tmp_path)]
        expect = "directory"
    else:
        lines = (log_dir / "imu.csv").read_text().splitlines()
        (log_dir / "imu.csv").write_text("\n".join(lines[:2]) + "\n")
        expect = "imu.csv"
    rc = cli.main(args)
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and expect in err, err


def test_bench_subcommand_forwards_to_the_experiment_script():
    proc = subprocess.run(
        [sys.executable, "-m", "jaxslam.cli", "bench", "--", "--help"],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "--full" in proc.stdout and "dynamax" in proc.stdout


def test_run_detects_the_loop_of_a_one_loop_log_in_the_logs_own_time(tmp_path):
    """A whole one_loop mission, its clock shifted by 5000 s: loops.csv holds the detection in
    log time, inside the true event, with a consistent anchor; report.json scores it."""
    cfg = sim.SimConfig()
    m = sim.simulate_jit(jax.random.key(1), "one_loop", cfg)
    log = pipeline.mission_to_log(m, "one_loop", 1, cfg)
    shift = 5000.0

    log = derived_log(
        log,
        "loop",
        lambda table: {**table, "t": table["t"] + shift},
        {"start": log.loops_gt["start"] + shift, "end": log.loops_gt["end"] + shift},
    )
    logs.write_log(tmp_path / "loop", log)
    assert cli.main(["run", str(tmp_path / "loop"), "--out", str(tmp_path / "out")]) == 0
    out = tmp_path / "out" / "loop"
    loops = np.atleast_2d(np.loadtxt(out / "loops.csv", delimiter=",", skiprows=1))
    assert loops.shape[0] >= 1 and loops.shape[1] == 8
    t, x, y, _, t0, x0, y0, dev = loops.T
    lo, hi = log.loops_gt["start"] - 15.0, log.loops_gt["end"] + 15.0
    assert np.all((t[:, None] >= lo) & (t[:, None] <= hi))  # every detection is a true loop
    assert np.all(t - t0 >= 120.0) and np.all(t0 >= shift)  # rule 2, in log time
    np.testing.assert_allclose(np.hypot(x - x0, y - y0), dev, atol=1e-6)
    report = json.loads((out / "report.json").read_text())
    assert report["loops"]["detections"] == loops.shape[0]
    assert report["loops"]["score"]["tp"] == len(log.loops_gt["start"])


def test_realistic_simulation_with_fixes_run_with_the_bias_states(tmp_path, capsys):
    """simulate --realistic writes the true biases and the fixes; run with the model on
    writes biases.csv and the final biases in report.json, scored against that truth."""
    config = tmp_path / "bias.json"
    config.write_text(
        json.dumps(
            {
                "sim": {"max_duration": 120.0, "fix_interval": 10.0, "fix_std": 2.0},
                "filter": {"n_max": 48},
                "model": {"compass_bias": True, "dvl_scale": True, "gyro_bias": True},
            }
        )
    )
    log_dir, out = tmp_path / "log", tmp_path / "out"
    argv = ["--config", str(config)]
    rc = cli.main(
        ["simulate", "--scenario", "one_loop", "--realistic", "--out", str(log_dir), *argv]
    )
    assert rc == 0 and "12 position fixes" in capsys.readouterr().out
    log = logs.read_log(log_dir)
    assert len(log.fixes["t"]) == 12 and set(logs.BIAS_TRUTH) <= set(log.groundtruth)
    np.testing.assert_array_equal(log.fixes["std"], 2.0)
    assert cli.main(["run", str(log_dir), "--out", str(out), *argv]) == 0
    folder = out / log.name
    names = ("gyro_bias", "compass_bias", "dvl_scale")  # state order
    header = (folder / "biases.csv").read_text().split("\n", 1)[0]
    assert header == "t," + ",".join(f"{n},{n}_std" for n in names)
    table = np.loadtxt(folder / "biases.csv", delimiter=",", skiprows=1)
    cov = np.loadtxt(folder / "trajectory_cov.csv", delimiter=",", skiprows=1)
    np.testing.assert_array_equal(table[:, 0], cov[:, 0])  # one row per trajectory row
    # the first row is the initial belief: 0 with the noise section's initial stds
    np.testing.assert_array_equal(table[0, 1:], [0, 0.005, 0, np.radians(5.0), 0, 0.02])
    assert np.isfinite(table).all() and (table[:, 2::2] > 0).all()
    report = json.loads((folder / "report.json").read_text())
    assert list(report["biases"]) == list(names)
    gt = log.groundtruth
    for j, name in enumerate(names):
        b = report["biases"][name]
        assert (b["estimate"], b["std"]) == (table[-1, 1 + 2 * j], table[-1, 2 + 2 * j])
        assert b["true"] == pytest.approx(np.interp(table[-1, 0], gt["t"], gt[name]), abs=1e-15)
        assert b["error"] == pytest.approx(b["estimate"] - b["true"], abs=1e-15)
        # the fixes make the compass bias and the scale observable: within 3 sigma
        assert abs(b["error"]) <= 3 * b["std"], (name, b)
    assert report["consistency"]["fixes"]["dof"] == 24  # 12 fixes, 2 components each
    assert report["config"]["model"]["compass_bias"] is True
