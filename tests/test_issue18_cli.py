"""`jaxslam run` for users (issue 18 items 4, 7, 9, 13): configs and versions in the reports,
progress, warnings on stderr, evo-ready ground truth and aligned ATE."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from jaxslam import cli, commands, config, logs, runner
from jaxslam.argtypes import CliError
from tests.test_hostile import tiny_log

# room for the 30 s log's landmarks: a full map would end the run with exit 3 (item 11)
SMALL = {"filter": {"n_max": 32, "m_max": 2}}


def test_segment_length_is_one_length_for_every_log_up_to_the_limit():
    """Logs of different lengths share one compiled segment: SEGMENT steps for every log of
    up to SEGMENT * MAX_SEGMENTS steps; a longer one a power of two giving MAX_SEGMENTS / 2
    to MAX_SEGMENTS segments (a progress report each)."""
    from jaxslam import runner

    limit = runner.SEGMENT * runner.MAX_SEGMENTS
    for steps in (1, 63, 600, 6400, 6937, 8070, 16408, 55085, limit):
        assert runner.segment_length(steps) == runner.SEGMENT, steps
    for steps in (limit + 1, 3 * limit, 10**7 + 1):
        seg = runner.segment_length(steps)
        assert seg > runner.SEGMENT and seg & (seg - 1) == 0, (steps, seg)
        pieces = -(-steps // seg)
        assert runner.MAX_SEGMENTS // 2 <= pieces <= runner.MAX_SEGMENTS, (steps, seg, pieces)
        assert -(-steps // (seg // 2)) > runner.MAX_SEGMENTS


@pytest.fixture(scope="module")
def log_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("i18") / "short"
    logs.write_log(path, dataclasses.replace(tiny_log(seconds=30.0), name="short"))
    return path


# issue 18 item 7
def test_issue18_segmented_run_equals_one_scan(log_dir):
    """The filter run in segments of 7 steps (the belief carried, the last segment padded with
    no-op steps) gives exactly the outputs and final belief of one scan over the log."""
    import jax.numpy as jnp

    from jaxslam import grid
    from jaxslam.ekf import FilterOptions, init_belief

    jax.config.update("jax_enable_x64", True)
    cfg = config.merge(SMALL)
    inp, _ = grid.grid_log(logs.read_log(log_dir))
    n = inp.dt.shape[0]
    seg = 7 if n % 7 else 8
    assert n > 10 * seg and n % seg  # several segments, the last one padded
    padded = grid.pad_inputs(inp, seg * -(-n // seg))
    batch = jax.tree.map(lambda a: jnp.asarray(np.asarray(a)[None]), padded)
    b0 = jax.tree.map(lambda a: a[None], init_belief(np.zeros(5), np.full(5, 0.1), 4))
    params = cfg.filter_params(jnp.float64)
    args = (FilterOptions(association="icnn"), "vmap")
    final1, out1 = runner.run_batch(params, b0, jax.tree.map(lambda a: a[:, :n], batch), *args)
    final2, out2 = runner.run_segments(params, b0, batch, *args, segment=seg)
    for name, a, b in (
        *zip(out1._fields, out1, out2, strict=True),
        *zip(final1._fields, final1, final2, strict=True),
    ):
        a, b = np.asarray(a), np.asarray(b)
        if name in out1._fields and a.shape[1:2] == (n,):
            b = b[:, :n]
        assert a.shape == b.shape, name
        np.testing.assert_array_equal(a, b, err_msg=name)
    assert int(np.asarray(final2.active).sum()) > 0  # the log has landmarks to compare


@pytest.fixture(scope="module")
def first_run(log_dir, tmp_path_factory):
    """One `jaxslam run` with config a.json into OUT (compiled once for the module)."""
    base = tmp_path_factory.mktemp("i18run")
    a = base / "a.json"
    a.write_text(json.dumps(SMALL))
    out = base / "out"
    assert cli.main(["run", str(log_dir), "--out", str(out), "--config", str(a)]) == 0
    return base, out / "short"


# issue 18 item 4
def test_issue18_report_holds_the_resolved_config_and_version(first_run):
    import jaxslam

    _, out = first_run
    report = json.loads((out / "report.json").read_text())
    # defaults filled
    assert report["config"] == json.loads(json.dumps(config.merge(SMALL).to_dict()))
    assert set(report["config"]) == set(config.DEFAULTS)
    assert report["version"] == jaxslam.__version__
    git = report["git"]  # a checkout: HEAD and a dirty flag; else None
    assert git is None or (len(git["revision"]) == 40 and isinstance(git["dirty"], bool))


# issue 18 item 4
def test_issue18_run_with_another_config_refuses_then_force_replaces(first_run, log_dir, capsys):
    base, out = first_run
    b = base / "b.json"
    b.write_text(json.dumps({**SMALL, "association": {"gate_prob": 0.95}}))
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    capsys.readouterr()
    rc = cli.main(["run", str(log_dir), "--out", str(out.parent), "--config", str(b)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert str(out) in err[0] and "--force" in err[0] and "another --out" in err[0]
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # left intact
    rc = cli.main(["run", str(log_dir), "--out", str(out.parent), "--config", str(b), "--force"])
    assert rc == 0
    report = json.loads((out / "report.json").read_text())
    assert report["config"]["association"]["gate_prob"] == 0.95
    # the same config again replaces without --force, as before
    assert cli.main(["run", str(log_dir), "--out", str(out.parent), "--config", str(b)]) == 0


# issue 18 item 4
def test_issue18_check_same_config_refuses_unreadable_or_foreign_records(tmp_path):
    (tmp_path / "summary.json").write_text(json.dumps({"config": {"a": 1}, "seed": 0}))
    commands.check_same_config(tmp_path, "summary.json", {"config": {"a": 1}, "seed": 0}, False)
    for expected in ({"config": {"a": 2}, "seed": 0}, {"config": {"a": 1}, "seed": 1}):
        with pytest.raises(CliError, match="--force"):
            commands.check_same_config(tmp_path, "summary.json", expected, False)
        commands.check_same_config(tmp_path, "summary.json", expected, True)
    (tmp_path / "summary.json").write_text("not json")
    with pytest.raises(CliError, match="another config"):
        commands.check_same_config(tmp_path, "summary.json", {"config": {}}, False)


# issue 18 item 9
def test_issue18_warnings_go_to_stderr_and_stdout_has_only_results(first_run, log_dir, capsys):
    base, _ = first_run
    log = logs.read_log(log_dir)
    gt = {k: v.copy() for k, v in log.groundtruth.items()}
    gt["x"][3] = np.nan  # a truth row that cannot be scored: a warning
    logs.write_log(base / "nan_truth", dataclasses.replace(log, groundtruth=gt))
    capsys.readouterr()
    cfg = base / "a.json"
    assert (
        cli.main(["run", str(base / "nan_truth"), "--out", str(base / "w"), "--config", str(cfg)])
        == 0
    )
    cap = capsys.readouterr()
    assert "1 rows with a non-finite value" in cap.err
    assert "warning" in cap.err and "warning" not in cap.out
    assert cap.out.strip().splitlines()[0].startswith(str(base / "w"))
    assert len(cap.out.strip().splitlines()) == 1


# issue 18 item 9
def test_issue18_version_option_prints_the_version(capsys):
    import jaxslam

    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"jaxslam {jaxslam.__version__}"


# issue 18 item 7
def test_issue18_run_reports_progress_on_stderr(first_run, log_dir, capsys, monkeypatch):
    from jaxslam import progress, runner

    monkeypatch.setattr(progress, "PLAIN_EVERY", 0.0)  # a line at every update / tick
    monkeypatch.setattr(runner, "SEGMENT", 64)  # five segments of the 30 s log, not two
    base, _ = first_run
    capsys.readouterr()
    args = ["run", str(log_dir), "--out", str(base / "p"), "--config", str(base / "a.json")]
    assert cli.main(args) == 0
    cap = capsys.readouterr()
    lines = [line for line in cap.err.splitlines() if line.startswith("run: ")]
    assert lines and "steps" in lines[-1] and "100%" in lines[-1]
    assert any("left" in line for line in lines)  # the time left, after the first segment
    assert "run: " not in cap.out


# issue 18 item 13
def test_issue18_groundtruth_tum_matches_the_truth_and_report_says_ate_is_unaligned(
    first_run, log_dir
):
    _, out = first_run
    truth = logs.read_log(log_dir).groundtruth
    tum = np.loadtxt(out / "groundtruth.tum")
    assert tum.shape == (len(truth["t"]), 8)
    np.testing.assert_array_equal(tum[:, 0], truth["t"])
    np.testing.assert_array_equal(tum[:, 1], truth["x"])
    np.testing.assert_array_equal(tum[:, 2], truth["y"])
    np.testing.assert_array_equal(tum[:, 3:6], 0.0)
    heading = 2 * np.arctan2(tum[:, 6], tum[:, 7])
    d = np.angle(np.exp(1j * (heading - truth["heading"])))
    np.testing.assert_allclose(d, 0.0, atol=1e-12)
    slam = json.loads((out / "report.json").read_text())["slam"]
    assert slam["ate_aligned"] is False
    assert 0 <= slam["ate_rmse_se2_aligned"] <= slam["ate_rmse"] + 1e-12


def _reference_alignment(e, g):
    """Independent closed form for 2-D: the angle maximising sum g'.R e' (centred), by atan2
    of the summed cross and dot products; then t = mean(g) - R mean(e)."""
    ec, gc = e - e.mean(0), g - g.mean(0)
    theta = np.arctan2(
        np.sum(ec[:, 0] * gc[:, 1] - ec[:, 1] * gc[:, 0]),
        np.sum(ec[:, 0] * gc[:, 0] + ec[:, 1] * gc[:, 1]),
    )
    r = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    return theta, r, g.mean(0) - r @ e.mean(0)


# issue 18 item 13
@pytest.mark.parametrize("seed", range(5))
def test_issue18_se2_alignment_against_closed_form_and_brute_force(seed):
    from jaxslam import metrics

    rng = np.random.default_rng(seed)
    g = np.cumsum(rng.normal(size=(60, 2)), axis=0)
    theta0, shift = rng.uniform(-np.pi, np.pi), rng.normal(scale=50, size=2)
    rot = np.array([[np.cos(theta0), -np.sin(theta0)], [np.sin(theta0), np.cos(theta0)]])
    # a rotated and shifted copy of the truth aligns back to ~0
    e = (g - shift) @ rot  # g = rot e + shift
    assert metrics.ate(e, g) > 1.0
    assert metrics.ate_aligned(e, g) < 1e-9
    # with noise: the closed form, and no angle on a fine grid does better
    e = e + rng.normal(scale=0.5, size=e.shape)
    r, t = metrics.align_se2(e, g)
    theta, r_ref, t_ref = _reference_alignment(e, g)
    np.testing.assert_allclose(r, r_ref, atol=1e-12)
    np.testing.assert_allclose(t, t_ref, atol=1e-9)
    best = metrics.ate_aligned(e, g)
    for a in np.linspace(-np.pi, np.pi, 721):
        ra = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        ta = g.mean(0) - ra @ e.mean(0)  # the best shift for this angle
        assert metrics.ate(e @ ra.T + ta, g) >= best - 1e-12
    assert abs(np.angle(np.exp(1j * (theta - theta0)))) < 0.1


# issue 18 item 13
def test_issue18_aligned_ate_of_a_nonfinite_track_is_nan_not_an_error():
    from jaxslam import metrics

    g = np.arange(10.0).reshape(5, 2)
    e = g.copy()
    e[2, 0] = np.inf
    assert np.isnan(metrics.ate_aligned(e, g))
