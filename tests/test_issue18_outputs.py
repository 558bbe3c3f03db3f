"""Where and how the commands write: output locations checked before any work, the user's
umask, only a command's own outputs replaced, never over its inputs, odd paths, saved work kept,
and what signals leave behind (issue 18, items 1, 10, 21-24, 27, 28)."""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import jax
import pytest

from jaxslam import cli, logs
from tests.test_logs import random_log
from tests.test_paper import _paper

ROOT = Path(__file__).resolve().parents[1]
TINY_MC = {"sim": {"max_duration": 20.0}, "filter": {"n_max": 16}}
TINY_SIM = {"sim": {"max_duration": 15.0}}
GRACE_S = 3.0  # jaxslam.outputs.GRACE_S: how long a signal may wait for Python
# a folder that cannot be created, even by root (whom permission bits do not stop)
NOWHERE = Path("/proc/self/jaxslam-nowhere")


def _env(**extra):
    return {
        **os.environ,
        "PYTHONPATH": str(ROOT),
        "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false",
        "OMP_NUM_THREADS": "1",
        **extra,
    }


def _no_compute(*args, **kwargs):
    raise AssertionError("computed before checking where the output goes")


def _one_line_error(capsys, rc, *needles):
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert len(err.splitlines()) == 1 and err.startswith("jaxslam: error: "), err
    for n in needles:
        assert n in err, err
    return err


def _hidden(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def _mc(out, cfg, *extra):
    return cli.main(
        ["montecarlo", "--scenario", "no_loop", "--missions", "2", "--config", str(cfg)]
        + [*extra, "--out", str(out)]
    )


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    yield
    os.umask(old)


# issue 18 item 1 (and item 10: the folders it creates follow the umask)
def test_item1_montecarlo_into_a_folder_that_does_not_exist_yet(tmp_path, umask_022):
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps(TINY_MC))
    out = tmp_path / "NEW" / "deeper" / "d1"
    assert _mc(out, cfg) == 0
    assert json.loads((out / "summary.json").read_text())["missions"] == 2
    assert _hidden(out.parent) == []  # checkpoint and temporaries gone
    for folder in (out, out.parent, out.parent.parent):
        assert stat.S_IMODE(folder.stat().st_mode) == 0o755, folder


# issue 18 item 1
@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux's /proc")
@pytest.mark.parametrize("command", ["montecarlo", "run", "simulate", "tune", "fit-noise"])
def test_item1_an_output_that_cannot_be_created_fails_in_one_line_before_any_work(
    tmp_path, monkeypatch, capsys, command
):
    from jaxslam import montecarlo, pipeline, sim
    from tuning import noise, problem

    for module, name in (
        (montecarlo, "run_montecarlo"),
        (pipeline, "run_logs"),
        (sim, "simulate_jit"),
        (problem, "simulate"),
        (noise, "fit_noise"),
    ):
        monkeypatch.setattr(module, name, _no_compute)
    log = logs.write_log(tmp_path / "log", random_log(0, 20))
    bad = NOWHERE / "result"
    argv = {
        "montecarlo": ["montecarlo", "--missions", "2", "--out", str(bad)],
        "run": ["run", str(log), "--out", str(bad)],
        "simulate": ["simulate", "--out", str(bad)],
        "tune": ["tune", "--scenario", "one_loop", "--out", f"{bad}.json"],
        "fit-noise": ["fit-noise", str(log), "--out", f"{bad}.json"],
    }[command]
    rc = cli.main(argv)
    _one_line_error(capsys, rc, str(NOWHERE))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log"]


# issue 18 item 10 (run's folders: tests/test_cli.py::test_item10_run_folders_follow_the_umask)
def test_item10_simulate_folders_follow_the_umask(tmp_path, umask_022):
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps(TINY_SIM))
    log = tmp_path / "a" / "log"
    assert cli.main(["simulate", "--config", str(cfg), "--out", str(log)]) == 0
    for folder in (log, log.parent):
        assert stat.S_IMODE(folder.stat().st_mode) == 0o755, folder
    assert stat.S_IMODE((log / "imu.csv").stat().st_mode) == 0o644


# issue 18 item 21
def test_item21_simulate_and_convert_replace_only_what_they_wrote(tmp_path, capsys):
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps(TINY_SIM))
    hand = logs.write_log(tmp_path / "real", random_log(0, 20))  # a log written by hand
    (hand / "notes.txt").write_text("dive 3, keep")
    before = {p.name: p.read_bytes() for p in hand.iterdir()}
    rc = cli.main(["simulate", "--config", str(cfg), "--out", str(hand)])
    _one_line_error(capsys, rc, str(hand), "not written by jaxslam simulate")
    rc = cli.main(
        ["convert", "mrclam", str(tmp_path / "nothing"), "--robot", "1"] + ["--out", str(hand)]
    )
    _one_line_error(capsys, rc, str(hand), "not written by jaxslam convert")
    assert {p.name: p.read_bytes() for p in hand.iterdir()} == before

    sim_out = tmp_path / "sim"
    assert cli.main(["simulate", "--config", str(cfg), "--seed", "1", "--out", str(sim_out)]) == 0
    assert json.loads((sim_out / "mission.json").read_text())["seed"] == 1
    assert cli.main(["simulate", "--config", str(cfg), "--seed", "2", "--out", str(sim_out)]) == 0
    assert json.loads((sim_out / "mission.json").read_text())["seed"] == 2  # replaced
    assert _hidden(tmp_path) == []
    # what simulate wrote is still a plain mission log
    assert logs.read_log(sim_out).name


# issue 18 item 22
def test_item22_fit_noise_and_tune_never_overwrite_inputs_or_foreign_files(
    tmp_path, monkeypatch, capsys
):
    from tuning import noise, problem

    monkeypatch.setattr(noise, "fit_noise", _no_compute)
    monkeypatch.setattr(problem, "simulate", _no_compute)
    log = logs.write_log(tmp_path / "L", random_log(0, 20))
    mission = (log / "mission.json").read_bytes()
    rc = cli.main(["fit-noise", str(log), "--out", str(log / "mission.json")])
    _one_line_error(capsys, rc, "mission.json", "input")
    assert (log / "mission.json").read_bytes() == mission

    cfg = tmp_path / "start.json"
    cfg.write_text(json.dumps({"filter": {"n_max": 16}}))
    for argv in (
        ["fit-noise", str(log), "--config", str(cfg), "--out", str(cfg)],
        ["tune", "--scenario", "one_loop", "--config", str(cfg), "--out", str(cfg)],
    ):
        rc = cli.main(argv)
        _one_line_error(capsys, rc, "start.json", "input")
    mine = tmp_path / "mine.json"  # the user's own file, not written by either command
    mine.write_text('{"noise": {}}')
    for argv in (
        ["fit-noise", str(log), "--out", str(mine)],
        ["tune", "--scenario", "one_loop", "--out", str(mine)],
    ):
        rc = cli.main(argv)
        _one_line_error(capsys, rc, "mine.json", "not written by")
    # the report written beside the output is guarded too
    (tmp_path / "new.report.json").write_text("{}")
    rc = cli.main(["fit-noise", str(log), "--out", str(tmp_path / "new.json")])
    _one_line_error(capsys, rc, "new.report.json", "not written by")
    assert cfg.read_text() == json.dumps({"filter": {"n_max": 16}})
    assert (
        mine.read_text() == '{"noise": {}}' and (tmp_path / "new.report.json").read_text() == "{}"
    )
    # what a command wrote (its sidecar marker) it may replace; another command may not
    from jaxslam import outputs

    outputs.mark_file(mine, "jaxslam fit-noise")
    outputs.check_replaceable_file(mine, "jaxslam fit-noise")
    with pytest.raises(FileExistsError):
        outputs.check_replaceable_file(mine, "jaxslam tune")


# issue 18 item 23
def test_item23_montecarlo_out_dot(tmp_path, monkeypatch, capsys):
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps(TINY_MC))
    here = tmp_path / "here"
    here.mkdir()
    (here / "notes.txt").write_text("mine")
    monkeypatch.chdir(here)
    rc = _mc(".", cfg)  # a folder of the user's: refused in one line, no crash
    _one_line_error(capsys, rc, "not an earlier")
    assert (here / "notes.txt").read_text() == "mine"
    empty = tmp_path / "empty"
    empty.mkdir()
    monkeypatch.chdir(empty)
    assert _mc(".", cfg) == 0  # an empty folder: the results go into it
    assert json.loads((empty / "summary.json").read_text())["missions"] == 2
    assert _hidden(tmp_path) == []  # the checkpoint beside it is gone too


# issue 18 item 24
def test_item24_a_non_utf8_out_name_prints_under_a_strict_utf8_stdout(tmp_path):
    (tmp_path / "c.json").write_text(json.dumps(TINY_SIM))
    name = os.fsdecode(b"log-\xff")  # a byte that is not UTF-8, kept as a surrogate
    proc = subprocess.run(
        [sys.executable, "-m", "jaxslam", "simulate", "--config", "c.json", "--out", name],
        cwd=tmp_path,
        env=_env(PYTHONIOENCODING="utf-8:strict"),
        capture_output=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr.decode(errors="replace")
    assert b"wrote log-\\xff:" in proc.stdout
    assert b"Traceback" not in proc.stderr
    assert logs.read_log(tmp_path / name).imu["t"].size > 0


# issue 18 item 27
def test_item27_tune_refuses_to_discard_saved_work(tmp_path, monkeypatch, capsys):
    from tuning import problem

    monkeypatch.setattr(problem, "simulate", _no_compute)
    work = tmp_path / "tuned.json.work"
    work.mkdir()
    (work / "state.json").write_text('{"round": 7}')
    rc = cli.main(["tune", "--scenario", "one_loop", "--out", str(tmp_path / "tuned.json")])
    _one_line_error(capsys, rc, "tuned.json.work", "--resume")
    assert (work / "state.json").read_text() == '{"round": 7}'


# issue 18 item 27
def test_item27_paper_refuses_to_discard_progress_of_other_settings(tmp_path, monkeypatch):
    paper = _paper()
    monkeypatch.setattr(paper, "single", _no_compute)
    saved = tmp_path / ".paper_progress.json"
    earlier = {"job": {"size": "full", "missions": 100, "seed": 0}, "done": {"fig2": {}}}
    earlier.update(partial={}, seconds=3600.0)
    saved.write_text(json.dumps(earlier))
    x64 = jax.config.jax_enable_x64
    with pytest.raises(SystemExit) as e:
        paper.main(["--size", "demo", "--out", str(tmp_path)])
    assert jax.config.jax_enable_x64 == x64  # refused before it changed anything
    msg = str(e.value.code)
    assert len(msg.splitlines()) == 1 and ".paper_progress.json" in msg and "another job" in msg
    assert json.loads(saved.read_text()) == earlier


# ---------------------------------------------------------------------------------------------
# issue 18 item 28: temporaries a kill leaves behind, and signals at any point

KILLED_WRITER = """
import os, signal, sys
from jaxslam import outputs
with outputs.atomic_directory(sys.argv[1]) as tmp:
    (tmp / "half.csv").write_text("t,x\\n1,")
    os.kill(os.getpid(), signal.SIGKILL)
"""


def _killed_writer(target: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-c", KILLED_WRITER, str(target)], env=_env(), timeout=120
    )
    assert proc.returncode == -signal.SIGKILL


# issue 18 item 28
def test_item28_temporaries_of_killed_runs_are_removed_by_the_next_run(tmp_path, capsys):
    out = tmp_path / "log"
    _killed_writer(out)
    (first,) = _hidden(tmp_path)  # a half-written folder, hidden
    assert first.startswith(".log.tmp-")
    _killed_writer(out)  # the next writer removes it (and leaves its own)
    (second,) = _hidden(tmp_path)
    assert second.startswith(".log.tmp-") and second != first
    from jaxslam import outputs

    mine = outputs.temp_path(out)  # a live process's temporary (this one's) is kept
    mine.mkdir()
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps(TINY_SIM))
    assert cli.main(["simulate", "--config", str(cfg), "--out", str(out)]) == 0
    assert _hidden(tmp_path) == [mine.name]
    assert logs.read_log(out).imu["t"].size > 0


# issue 18 item 28
def test_item28_a_kill_between_the_renames_of_a_swap_keeps_the_old_output(tmp_path):
    target = logs.write_log(tmp_path / "m", random_log(0, 20))
    before = {p.name: p.read_bytes() for p in target.iterdir()}
    script = (
        "import os, signal, sys\n"
        "from pathlib import Path\n"
        "from jaxslam import outputs\n"
        "t = Path(sys.argv[1]); os.rename(t, outputs.temp_path(t, 'old'))\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    proc = subprocess.run([sys.executable, "-c", script, str(target)], env=_env(), timeout=120)
    assert proc.returncode == -signal.SIGKILL and not target.exists()
    from jaxslam import outputs

    outputs.prepare_output(target)  # what every writer does first
    assert {p.name: p.read_bytes() for p in target.iterdir()} == before
    assert _hidden(tmp_path) == []


def _start(args, tmp_path, **env):
    def default_signals():  # a background job starts with SIGINT ignored (see test_checkpoint)
        signal.signal(signal.SIGINT, signal.SIG_DFL)

    return subprocess.Popen(
        args,
        cwd=tmp_path,
        env=_env(**env),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=default_signals,
    )


def _threads(pid: int) -> int:
    try:
        return len(os.listdir(f"/proc/{pid}/task"))
    except OSError:
        return 0


# issue 18 item 28
@pytest.mark.parametrize(
    "sig, delay",
    [(signal.SIGINT, 0.0), (signal.SIGTERM, 0.0), (signal.SIGINT, 0.3), (signal.SIGINT, 1.5)],
)
def test_item28_a_signal_during_start_up_is_one_line(tmp_path, sig, delay):
    proc = _start([sys.executable, "-m", "jaxslam", "simulate", "--out", "x"], tmp_path)
    deadline = time.monotonic() + 2.0
    # from the moment the interrupt watchdog thread runs (JAX still being imported) on
    while _threads(proc.pid) < 2 and time.monotonic() < deadline:
        time.sleep(0.005)
    time.sleep(delay)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + sig, err
    assert err.strip().splitlines() == [
        f"jaxslam: interrupted ({signal.Signals(sig).name}); nothing half-written was kept"
    ]
    assert not (tmp_path / "x").exists()


LATE_START = """
import os, signal, threading, time
from jaxslam import outputs

where = []

def handler(signum, frame):
    where.append(os.path.basename(frame.f_code.co_filename))
    raise KeyboardInterrupt

class Late(threading.Thread):  # a signal comes while the main thread waits in start()
    def _bootstrap_inner(self):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.3)
        super()._bootstrap_inner()

signal.signal(signal.SIGTERM, handler)
thread = Late(target=lambda: None, daemon=True)
try:
    outputs._start_unsignalled(thread)
except KeyboardInterrupt:
    pass
thread.join(timeout=5)
print(len(where), where[0] != "threading.py", thread.is_alive())
"""


# the CI failure of stop 30: SIGTERM inside Thread.start's wait broke its lock
def test_a_signal_while_the_watchdog_starts_is_handled_outside_threading():
    out = subprocess.run(
        [sys.executable, "-c", LATE_START], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["1", "True", "False"], out.stdout + out.stderr


BLOCKED = """
import sys, time
import jax, jax.numpy as jnp
from jaxslam import cli, sim

def spin(c):
    return c[0] + 1.0, c[1] * 1.0000001

# an XLA loop of minutes: the main thread stays inside XLA, Python's handler cannot run
long = jax.jit(lambda x: jax.lax.while_loop(lambda c: c[0] < 1e12, spin, (0.0, x))[1])
short = jax.jit(lambda x: jax.lax.while_loop(lambda c: c[0] < 10.0, spin, (0.0, x))[1])
short(1.0).block_until_ready()  # the same program compiled: the loop bound is a constant

def in_xla(*args, **kwargs):
    print("computing", flush=True)
    return long(1.0).block_until_ready()

def swallowing(*args, **kwargs):  # as a finaliser or callback that eats KeyboardInterrupt
    print("computing", flush=True)
    while True:
        try:
            time.sleep(0.01)
        except KeyboardInterrupt:
            pass

sim.simulate_jit = {"xla": in_xla, "swallowed": swallowing}[sys.argv[1]]
sys.exit(cli.main(["simulate", "--out", "x"]))
"""


# issue 18 item 28
@pytest.mark.parametrize("where", ["xla", "swallowed"])
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_item28_a_signal_ends_a_run_stuck_in_xla_or_one_that_swallows_it(tmp_path, where, sig):
    proc = _start([sys.executable, "-c", BLOCKED, where], tmp_path)
    assert proc.stdout.readline().strip() == "computing"
    time.sleep(0.2)
    t0 = time.monotonic()
    proc.send_signal(sig)
    try:
        _, err = proc.communicate(timeout=GRACE_S + 30)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail("the signal did not end the process")
    assert proc.returncode == 128 + sig, err
    assert time.monotonic() - t0 < GRACE_S + 20
    assert err.strip().splitlines() == [
        f"jaxslam: interrupted ({signal.Signals(sig).name}); nothing half-written was kept"
    ]
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_item28_an_interrupt_an_import_turned_into_an_import_error_is_one_line(capsys):
    """numpy's import re-raises a signal's exception as ImportError: still 128 + SIGINT and
    one line, not a traceback; an ImportError of its own still raises."""
    from jaxslam import outputs

    def interrupted_import():
        try:
            raise outputs.Interrupted(signal.SIGINT)
        except KeyboardInterrupt as e:
            raise ImportError("numpy._core.multiarray failed to import") from e

    assert outputs.run_interruptible(interrupted_import) == 128 + signal.SIGINT
    err = capsys.readouterr().err
    assert err.strip().startswith("jaxslam: interrupted") and "Traceback" not in err

    def cut_chain_import():  # what numpy's C import does: print the error, raise a new one
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(5)
        except KeyboardInterrupt:
            sys.excepthook(*sys.exc_info())  # PyErr_Print
        raise ImportError("numpy._core.multiarray failed to import")

    # a background job (`make test &`, nohup) starts with SIGINT ignored, and an ignored
    # SIGINT stays ignored (by design): give this process Python's default handler meanwhile
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        status = outputs.run_interruptible(cut_chain_import)
    finally:
        signal.signal(signal.SIGINT, previous)
    assert status == 128 + signal.SIGINT
    err = capsys.readouterr().err
    assert err.strip().splitlines() == [
        "jaxslam: interrupted (SIGINT); nothing half-written was kept"
    ], err

    def broken_import():
        raise ImportError("no module named x")

    with pytest.raises(ImportError, match="no module named x"):
        outputs.run_interruptible(broken_import)
