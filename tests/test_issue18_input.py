"""Issue 18, items 15-18, 26 and 29: hostile input to the readers, and to the writers of
results (non-finite results, checkpoints and work folders read back on ``--resume``).

Every refusal is one line naming the file (CLI: exit status 2, ``jaxslam: error: ...``).
``jaxslam run`` calls use the tiny 5 s log of tests/test_hostile.py.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from jaxslam import cli, commands, grid, logs, montecarlo
from jaxslam import config as config_mod
from jaxslam.logs import LogFormatError
from tests.test_hostile import (
    CFG,
    assert_one_line_error,
    copy_log,
    strict_json,
    tiny_log,
)


def run_cli(capsys, *argv):
    capsys.readouterr()
    rc = cli.main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


@pytest.fixture()
def cfg_path(tmp_path):
    p = tmp_path / "cfg.json"
    p.write_text(json.dumps(CFG))
    return p


# ---------------------------------------------------------------------------------------------
# item 15: non-finite results


# issue 18 item 15
def test_item15_huge_reading_writes_every_log_and_says_what_was_not_finite(
    tmp_path, capsys, cfg_path
):
    """ax = 1e308 on a few IMU rows drives the estimate to inf: the run still writes every
    file of both logs, report.json is strict JSON that names the non-finite outputs, and a
    warning says so (it used to end in a matplotlib error, exit 1, the second log lost)."""
    huge = copy_log(tiny_log())
    huge.imu["ax"][10:20] = 1e308
    logs.write_log(tmp_path / "huge", huge)
    logs.write_log(tmp_path / "good", tiny_log())
    out = tmp_path / "out"
    rc, stdout, err = run_cli(
        capsys, "run", tmp_path / "huge", tmp_path / "good", "--out", out, "--config", cfg_path
    )
    assert rc == 0, err
    assert "Traceback" not in err
    files = {"trajectory.tum", "trajectory_cov.csv", "map.csv", "report.json", "associations.csv"}
    for name in ("huge", "good"):
        assert files <= {p.name for p in (out / name).iterdir()}, name
    bad = strict_json((out / "huge" / "report.json").read_text())
    tum = np.loadtxt(out / "huge" / "trajectory.tum")
    bad_steps = int(np.sum(~np.all(np.isfinite(tum[:, 1:]), axis=1)))
    nonfinite = bad["nonfinite_outputs"]
    assert bad_steps > 0 and nonfinite["trajectory.tum"] == bad_steps
    assert nonfinite["first_step"] == int(np.argmax(~np.all(np.isfinite(tum[:, 1:]), axis=1)))
    assert bad["slam"]["ate_rmse"] is None and "slam.ate_rmse" in nonfinite["report.json"]
    assert "non-finite results" in stdout + err and "trajectory.tum" in stdout + err
    # the figure is drawn from the finite part (or its absence is explained)
    assert (out / "huge" / "figure.png").is_file() or "not drawn" in nonfinite["figure.png"]
    good = strict_json((out / "good" / "report.json").read_text())
    assert "nonfinite_outputs" not in good and math.isfinite(good["slam"]["ate_rmse"])


# issue 18 item 15
def test_item15_a_run_without_landmarks_still_writes_its_figure(tmp_path, capsys, cfg_path):
    """The finite-part selection of the figure copes with an empty map."""
    log = dataclasses.replace(tiny_log(), sonar=None)
    logs.write_log(tmp_path / "m", log)
    rc, _, err = run_cli(
        capsys, "run", tmp_path / "m", "--out", tmp_path / "o", "--config", cfg_path
    )
    assert rc == 0, err
    report = strict_json((tmp_path / "o" / "tiny" / "report.json").read_text())
    assert report["landmarks"] == 0 and "nonfinite_outputs" not in report
    assert (tmp_path / "o" / "tiny" / "figure.png").stat().st_size > 0


# ---------------------------------------------------------------------------------------------
# item 16: optional files that are not regular files


def _make_not_regular(path: Path, kind: str) -> None:
    if kind == "directory":
        path.mkdir()
    elif kind == "dangling link":
        path.symlink_to(path.with_name("nowhere.csv"))
    elif kind == "link loop":
        path.symlink_to(path)
    elif kind == "fifo":
        os.mkfifo(path)


NOT_REGULAR = {
    "directory": "a directory",
    "dangling link": "dangling symbolic link",
    "link loop": "symbolic link loop",
    "fifo": "FIFO",
}


# issue 18 item 16
@pytest.mark.parametrize("fname", ["dvl.csv", "compass.csv", "groundtruth.csv", "imu.csv"])
@pytest.mark.parametrize("kind", list(NOT_REGULAR))
def test_item16_a_log_file_that_is_not_a_regular_file_is_refused(tmp_path, fname, kind):
    log = tiny_log()
    logs.write_log(tmp_path / "m", log)
    target = tmp_path / "m" / fname
    target.unlink()
    _make_not_regular(target, kind)
    with pytest.raises(LogFormatError) as e:
        logs.read_log(tmp_path / "m")  # a FIFO is never opened: this returns at once
    msg = str(e.value)
    assert len(msg.splitlines()) == 1
    assert msg.startswith(str(target) + ": ") and NOT_REGULAR[kind] in msg, msg


# issue 18 item 16
def test_item16_looping_dvl_csv_through_run_is_one_line(tmp_path, capsys, cfg_path):
    logs.write_log(tmp_path / "m", tiny_log())
    (tmp_path / "m" / "dvl.csv").unlink()
    (tmp_path / "m" / "dvl.csv").symlink_to("dvl.csv")
    rc, _, err = run_cli(
        capsys, "run", tmp_path / "m", "--out", tmp_path / "o", "--config", cfg_path
    )
    assert_one_line_error(rc, err, "dvl.csv", "symbolic link loop")
    assert not (tmp_path / "o").exists()


# issue 18 item 16
def test_item16_absent_optional_files_are_still_fine(tmp_path):
    log = dataclasses.replace(tiny_log(), dvl=None, compass=None, landmarks=None)
    logs.write_log(tmp_path / "m", log)
    back = logs.read_log(tmp_path / "m")
    assert back.dvl is None and back.compass is None and back.landmarks is None


# ---------------------------------------------------------------------------------------------
# item 17: landmark ids beyond int32


BIG_IDS = np.array([2**31 + 7, 2**32 + 7, 2**33 + 7, 2**40 + 7, 2**53 - 1], np.int64)


def _landmark_log() -> logs.MissionLog:
    """The tiny log seeing five landmarks with ids > 2**31 (int32 would fold several of them
    onto one), each return computed from the true pose."""
    log = copy_log(tiny_log())
    lm_xy = np.array([[3.0, 6.0], [5.0, -6.0], [8.0, 7.0], [1.0, -5.0], [6.0, 9.0]])
    gt = log.groundtruth
    ts = gt["t"][1::2]
    k = np.arange(len(ts)) % len(lm_xy)
    x, y, h = (np.interp(ts, gt["t"], gt[c]) for c in ("x", "y", "heading"))
    dx, dy = lm_xy[k, 0] - x, lm_xy[k, 1] - y
    bearing = np.arctan2(dy, dx) - h
    sonar = {
        "t": ts,
        "range": np.hypot(dx, dy),
        "bearing": np.arctan2(np.sin(bearing), np.cos(bearing)),
        "landmark_id": BIG_IDS[k],
    }
    landmarks = {"id": BIG_IDS.copy(), "x": lm_xy[:, 0], "y": lm_xy[:, 1]}
    return dataclasses.replace(log, sonar=sonar, landmarks=landmarks)


# issue 18 item 17
def test_item17_grid_keeps_landmark_ids_beyond_int32_exact():
    log = _landmark_log()
    inp, info = grid.grid_log(log, m_max=2)
    np.testing.assert_array_equal(info.landmark_ids, np.sort(BIG_IDS))
    valid = inp.sonar_valid
    assert inp.sonar_id.dtype == np.int32
    dense = inp.sonar_id[valid]
    assert len(np.unique(dense)) == 5  # five distinct identities reach the filter
    rows = info.sonar_row[valid]
    np.testing.assert_array_equal(grid.original_ids(info, dense), log.sonar["landmark_id"][rows])
    assert grid.original_ids(info, np.array([-1]))[0] == -1


# issue 18 item 17
def test_item17_known_association_with_ids_beyond_int32_maps_five_landmarks(tmp_path, capsys):
    logs.write_log(tmp_path / "m", _landmark_log())
    cfg = tmp_path / "known.json"
    cfg.write_text(
        json.dumps({"filter": {"n_max": 8, "m_max": 2}, "association": {"method": "known"}})
    )
    out = tmp_path / "o"
    rc, _, err = run_cli(capsys, "run", tmp_path / "m", "--out", out, "--config", cfg)
    assert rc == 0, err
    report = strict_json((out / "tiny" / "report.json").read_text())
    assert report["landmarks"] == 5
    assert report["map"]["true_landmarks_mapped"] == 5 and report["map"]["landmarks_scored"] == 5
    rows = (out / "tiny" / "map.csv").read_text().splitlines()
    assert rows[0].split(",")[-1] == "landmark_id"
    # the original ids, exactly (int64 text, not folded to int32)
    assert sorted(int(r.split(",")[-1]) for r in rows[1:]) == sorted(BIG_IDS.tolist())


# ---------------------------------------------------------------------------------------------
# item 18: lines without end


# issue 18 item 18
def test_item18_newline_free_file_is_refused_in_one_line_with_bounded_memory(tmp_path):
    logs.write_log(tmp_path / "m", tiny_log())
    path = tmp_path / "m" / "compass.csv"
    path.write_bytes(b"t,heading\n" + b"1" * 2_000_000)  # 2 MB, no line break
    tracemalloc.start()
    try:
        with pytest.raises(LogFormatError) as e:
            logs.read_log(tmp_path / "m")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert str(e.value).startswith(f"{path}: row 2: line longer than {logs.MAX_LINE_BYTES} bytes")
    assert len(str(e.value).splitlines()) == 1
    assert peak < 1_000_000, peak  # never the whole line in memory


# issue 18 item 18
@pytest.mark.parametrize("newline", [b"\n", b"\r\n", b"\r"])
def test_item18_long_line_names_its_row_with_a_lowered_limit(tmp_path, monkeypatch, newline):
    monkeypatch.setattr(logs, "MAX_LINE_BYTES", 100)
    path = tmp_path / "imu.csv"
    body = [b"t,ax,ay,wz", b"1,0,0,0", b"", b"2,0,0,0", b"3," + b"0" * 150 + b",0,0", b"4,0,0,0"]
    path.write_bytes(newline.join(body) + newline)
    with pytest.raises(LogFormatError, match=r"imu\.csv: row 5: line longer than 100 bytes"):
        logs.read_csv_table(path, ("t", "ax", "ay", "wz"))
    # a line of exactly the limit is fine, also across the reader's block boundaries
    for pad in range(0, 94, 3):
        ok = newline.join([b"t,ax,ay,wz"] + [b" " * pad + b"1,0,0,0"] * 3 + [b"2,0,0," + b"0" * 94])
        path.write_bytes(ok + newline)
        table = logs.read_csv_table(path, ("t", "ax", "ay", "wz"))
        assert len(table["t"]) == 4 and table["t"][-1] == 2.0


# issue 18 item 18
def test_item18_running_out_of_memory_reading_names_the_file_not_n_max(
    tmp_path, capsys, monkeypatch, cfg_path
):
    logs.write_log(tmp_path / "m", tiny_log())

    def no_memory(*args, **kwargs):
        raise MemoryError

    monkeypatch.setattr(logs.np, "loadtxt", no_memory)
    rc, _, err = run_cli(
        capsys, "run", tmp_path / "m", "--out", tmp_path / "o", "--config", cfg_path
    )
    assert_one_line_error(rc, err, "imu.csv", "out of memory reading this file")
    assert "n_max" not in err


# ---------------------------------------------------------------------------------------------
# item 26: corrupt checkpoints and work folders


def _valid_checkpoint(path: Path, missions: int = 4, done: int = 2, steps: int = 7) -> str:
    fingerprint = "f" * 64
    scalars = [{k: np.arange(done, dtype=np.float64) for k in montecarlo.SCALARS}]
    total = montecarlo.Series(*(np.ones(steps) for _ in montecarlo.Series._fields))
    montecarlo._save_checkpoint(path, fingerprint, done, scalars, total)
    return fingerprint


def _rewrite_npz(path: Path, **changes) -> None:
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    for k, v in changes.items():
        if v is None:
            arrays.pop(k)
        else:
            arrays[k] = v
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


CORRUPT = {
    "text": lambda p: p.write_text("hello\n"),
    "empty": lambda p: p.write_bytes(b""),
    "npy in its place": lambda p: np.save(open(p, "wb"), np.arange(3)),
    "truncated": lambda p: p.write_bytes(p.read_bytes()[:200]),
    "pickled object": lambda p: _rewrite_npz_pickled(p),
    "missing key": lambda p: _rewrite_npz(p, series_nees=None),
    "done too large": lambda p: _rewrite_npz(p, done=np.asarray(99)),
    "done not an integer": lambda p: _rewrite_npz(p, done=np.asarray(1.5)),
    "scalar of wrong length": lambda p: _rewrite_npz(p, scalar_ate=np.zeros(5)),
    "series of wrong length": lambda p: _rewrite_npz(p, series_count=np.zeros(3)),
    "series of strings": lambda p: _rewrite_npz(p, series_count=np.array(["a"] * 7)),
    "fingerprint not a string": lambda p: _rewrite_npz(p, fingerprint=np.zeros(2)),
}


def _rewrite_npz_pickled(path: Path) -> None:
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["scalar_ate"] = np.array([{"a": 1}, None], dtype=object)
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


# issue 18 item 26
@pytest.mark.parametrize("case", list(CORRUPT))
def test_item26_corrupt_checkpoint_is_refused_in_one_line(tmp_path, case):
    path = tmp_path / ".M.checkpoint.npz"
    fingerprint = _valid_checkpoint(path)
    assert montecarlo._load_checkpoint(path, fingerprint, 4, 7)[0] == 2  # valid as written
    CORRUPT[case](path)
    with pytest.raises(montecarlo.CheckpointError) as e:
        montecarlo._load_checkpoint(path, fingerprint, 4, 7)
    msg = str(e.value)
    assert len(msg.splitlines()) == 1 and msg.startswith(f"{path}: "), msg
    assert "not a valid checkpoint" in msg and "delete it" in msg


# issue 18 item 26
def test_item26_montecarlo_resume_from_a_text_checkpoint_is_one_line(tmp_path, capsys):
    out = tmp_path / "M"
    checkpoint = tmp_path / ".M.checkpoint.npz"
    checkpoint.write_text("hello\n")
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"sim": {"max_duration": 20.0}, "filter": {"n_max": 8}}))
    rc, _, err = run_cli(
        capsys, "montecarlo", "--missions", "2", "--config", cfg, "--out", out, "--resume"
    )
    assert_one_line_error(rc, err, str(checkpoint), "not a valid checkpoint")
    assert not out.exists() and checkpoint.read_text() == "hello\n"


# issue 18 item 26
def test_item26_tuning_problem_and_state_files_are_validated(tmp_path):
    from tuning import problem as problem_mod
    from tuning import search as search_mod

    path = tmp_path / "train.npz"
    for write in (
        lambda: path.write_text("hello\n"),
        lambda: np.save(open(path, "wb"), np.arange(3)),
        lambda: np.savez(open(path, "wb"), events=np.zeros((1, 1, 2))),
    ):
        write()
        with pytest.raises(ValueError, match="not a saved problem"):
            problem_mod.load(path)
    # what save() writes loads back
    from functools import partial

    import jax

    from jaxslam import loop_closure as lc
    from tests.test_loop_closure import _inputs, random_timeline

    tls = [random_timeline(s, steps=120) for s in range(2)]
    inputs = jax.tree.map(lambda *a: np.stack(a), *[_inputs(t) for t in tls])
    cap = lc.table_capacity(inputs)
    tables = jax.vmap(partial(lc.build_table, capacity=cap, n_max=12, anchor="nearest"))(inputs)
    ev, valid = problem_mod.pad_events([np.array([[t["t"][20], t["t"][90]]]) for t in tls])
    prob = problem_mod.LoopProblem(jax.tree.map(np.asarray, tables), ev, valid, np.asarray(15.0))
    problem_mod.save(prob, path)
    back = problem_mod.load(path)
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(prob), strict=True):
        np.testing.assert_array_equal(a, b)
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    np.savez(open(path, "wb"), **{**arrays, "events": arrays["events"][:1]})
    with pytest.raises(ValueError, match="disagree in shape"):
        problem_mod.load(path)
    good = search_mod._new_state("lhs", 3)
    assert search_mod.check_state(good, "lhs", 3) is None
    assert "method" in search_mod.check_state(good, "cem", 3)
    for bad in (
        [1, 2],
        "hello",
        {**good, "round": "x"},
        {**good, "score": [1.0]},
        {**good, "seconds": float("nan")},
        {k: v for k, v in good.items() if k != "unit"},
        {**good, "unit": [[0.1, 0.2]], "score": [1.0], "counts": [[1, 2]], "rounds": [0]},
    ):
        assert search_mod.check_state(bad, "lhs", 3), bad


# issue 18 item 26
@pytest.mark.parametrize("content", ["hello", "[1]", '"text"'])
def test_item26_tune_resume_with_a_corrupt_fingerprint_is_one_line(tmp_path, capsys, content):
    out = tmp_path / "t.json"
    work = tmp_path / "t.json.work"
    work.mkdir()
    (work / "fingerprint.json").write_text(content)
    rc, _, err = run_cli(
        capsys, "tune", "--scenario", "one_loop", "--missions", "2", "--out", out, "--resume"
    )
    assert_one_line_error(rc, err, "fingerprint.json")


# issue 18 item 26
def test_item26_tune_resume_with_corrupt_saved_problem_or_state_is_one_line(
    tmp_path, capsys, monkeypatch
):
    """A first run stopped right after it wrote its work folder's fingerprint; then a corrupt
    train.npz, and a corrupt state.json, on --resume: one line naming the file."""
    from tuning import problem as problem_mod

    def stop(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(problem_mod, "simulate", stop)
    out = tmp_path / "t.json"
    work = tmp_path / "t.json.work"
    argv = ["tune", "--scenario", "one_loop", "--missions", "2", "--out", out]
    rc, _, err = run_cli(capsys, *argv)
    assert rc == 130 and (work / "fingerprint.json").is_file(), err
    (work / "train.npz").write_text("hello\n")
    rc, _, err = run_cli(capsys, *argv, "--resume")
    assert rc == 2 and "Traceback" not in err
    last = err.strip().splitlines()[-1]  # after "resuming from WORK"
    assert_one_line_error(rc, last, str(work / "train.npz"), "not a saved problem")
    assert "allow_pickle" not in last  # no advice to unpickle a file of unknown origin
    # a corrupt search state: refused before anything is loaded or computed
    for state in ("hello", "[1]", json.dumps({"method": "lhs", "seed": 0, "round": -1})):
        (work / "state.json").write_text(state)
        rc, _, err = run_cli(capsys, *argv, "--resume")
        last = err.strip().splitlines()[-1]
        assert_one_line_error(rc, last, str(work / "state.json"))


# ---------------------------------------------------------------------------------------------
# item 29: long mission names, initial_pose_std out of range


# issue 18 item 29
def test_item29_long_mission_name_gets_a_short_safe_folder(tmp_path, capsys, cfg_path):
    long_name = "survey-" + "x" * 280
    log = dataclasses.replace(tiny_log(), name=long_name)
    # the log's folder name is long too, so neither can be used as it is
    log_dir = tmp_path / ("d" * 250)
    logs.write_log(tmp_path / "m", log)
    (tmp_path / "m").rename(log_dir)
    out = tmp_path / "o"
    rc, stdout, err = run_cli(capsys, "run", log_dir, "--out", out, "--config", cfg_path)
    assert rc == 0, err
    (folder,) = [p for p in out.iterdir() if not p.name.startswith(".")]
    assert len(folder.name) <= commands.MAX_NAME and folder.name.startswith("survey-xxx")
    assert strict_json((folder / "report.json").read_text())["log"] == long_name


# issue 18 item 29
def test_item29_shortened_names_stay_distinct():
    a, b = "a" * 300 + "1", "a" * 300 + "2"
    na, nb = commands.safe_name(a, a), commands.safe_name(b, b)
    assert na != nb and len(na) <= commands.MAX_NAME and len(nb) <= commands.MAX_NAME
    assert commands.safe_name("short", "folder") == "short"
    assert commands.safe_name("x" * 300, "folder") == "folder"  # a usable folder name first


# issue 18 item 29
@pytest.mark.parametrize("std", [[1e300, 1.0, 0.1], [1.0, 1e-12, 0.1], [1.0, 1.0, 1e4]])
def test_item29_initial_pose_std_out_of_the_config_range_is_refused_up_front(
    tmp_path, capsys, cfg_path, std
):
    log = dataclasses.replace(tiny_log(), meta={"initial_pose_std": std})
    logs.write_log(tmp_path / "m", log)
    with pytest.raises(LogFormatError, match=r"mission\.json: 'initial_pose_std' must be"):
        logs.read_log(tmp_path / "m")
    rc, _, err = run_cli(
        capsys, "run", tmp_path / "m", "--out", tmp_path / "o", "--config", cfg_path
    )
    assert_one_line_error(rc, err, "mission.json", "initial_pose_std", "[1e-09, 1000]")
    assert not (tmp_path / "o").exists()


# issue 18 item 29
def test_item29_mission_std_range_is_the_configs(tmp_path):
    assert (logs._MIN_STD, logs._MAX_STD) == (config_mod._MIN_STD, config_mod._MAX_STD)
    log = dataclasses.replace(tiny_log(), meta={"initial_pose_std": [1e-9, 1e3, 0.5]})
    logs.write_log(tmp_path / "m", log)  # the bounds themselves are accepted
    assert logs.read_log(tmp_path / "m").meta["initial_pose_std"] == [1e-9, 1e3, 0.5]
