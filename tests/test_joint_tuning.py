"""The joint search of issue 22 (tuning.joint, ``jaxslam tune --search filter|all``): K filter
settings x B missions in one compiled program, each setting's passes equal to the filter
run with that setting as a config, the joint search with the filter frozen equal to the
threshold search, the ranking (ATE limit, combined objective), resume, and the command end
to end."""

from __future__ import annotations

import dataclasses
import json

import jax
import numpy as np
import pytest

from jaxslam import cli, logs, pipeline, runner, sim
from jaxslam import config as config_mod
from jaxslam import loop_closure as lc
from tuning import gradient, joint
from tuning import noise as noise_mod
from tuning import problem as problem_mod
from tuning import search as search_mod
from tuning.objectives import Objective
from tuning.space import FilterSpace, SearchSpace

N_MAX = 64
CFG = config_mod.merge({"sim": {"realistic": True}})


@pytest.fixture(scope="module")
def missions():
    return joint.simulate("one_loop", CFG, missions=2, seed=3)


def _tables_close(a, b):
    """Equal detection tables, ``a`` padded to a larger capacity (its extra rows invalid)."""
    cap = b.tables.t.shape[1]
    assert not np.any(np.asarray(a.tables.valid)[:, cap:])
    for name in a.tables._fields:
        x, y = np.asarray(getattr(a.tables, name)), np.asarray(getattr(b.tables, name))
        x = x[:, :cap] if x.ndim > 1 else x
        assert x.shape == y.shape, name
        if x.dtype.kind == "f":
            np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-9, err_msg=name)
        else:
            np.testing.assert_array_equal(x, y, err_msg=name)


def test_k_settings_by_b_missions_compile_once_and_each_equals_its_own_config(missions):
    space = FilterSpace.of(["compass_std", "heading_process_std", "gate_prob"])
    rng = np.random.default_rng(0)
    units = rng.uniform(size=(3, space.dim))
    units[0] = 0.5
    base = CFG.filter_params()
    first = joint.evaluate(missions, space.params(units, base), CFG, n_max=N_MAX)
    programs = runner.run_batch._cache_size()
    again = joint.evaluate(missions, space.params(units[::-1], base), CFG, n_max=N_MAX)
    assert runner.run_batch._cache_size() == programs  # other values, no new program
    np.testing.assert_allclose(again.ate[::-1], first.ate, rtol=1e-12)
    assert first.ate.shape == (3, 2)
    # each setting's passes are those of the filter run with that setting as its config
    for k in range(3):
        cfg_k = CFG.updated(space.changes(units[k], CFG))
        ref = problem_mod.simulate("one_loop", cfg_k, missions=2, seed=3, n_max=N_MAX)
        _tables_close(first.problems[k], ref)
        _, _, out = pipeline.simulate_and_filter(cfg_k, "one_loop", np.arange(2), 3, n_max=N_MAX)
        ate = joint.mission_ate(np.asarray(out.pose)[..., :2], missions.true_xy)
        np.testing.assert_allclose(first.ate[k], ate, rtol=1e-9)
    # the dead-reckoning reference: the true-position error of the sonar-free filter
    assert missions.dr_ate.shape == (2,) and np.all(missions.dr_ate > 0)


def test_joint_search_with_the_filter_frozen_is_the_threshold_search(missions):
    objective = Objective("f1")
    thresholds = search_mod.SearchSettings(candidates=64, seed=5)
    settings = joint.JointSettings(search="all", candidates=4, thresholds=thresholds)
    result = joint.search(missions, CFG, FilterSpace(), objective, settings, n_max=N_MAX)
    assert result.unit.shape == (1, 0) and result.filter_passes == 2
    problem = problem_mod.simulate("one_loop", CFG, missions=2, seed=3, n_max=N_MAX)
    base = CFG.detector_params()
    alone = search_mod.search(
        search_mod.Evaluator(problem, SearchSpace(), objective, base), "lhs", thresholds
    )
    np.testing.assert_array_equal(result.threshold_unit[0], alone.best_unit)
    assert result.objective[0] == alone.score
    assert tuple(result.counts[0]) == alone.counts
    assert result.threshold_evaluations == alone.evaluations


def test_ranking_limits_the_ate_and_weighs_it_in_the_combined_objective():
    s = joint.JointSettings(ate_weight=0.5, max_ate_ratio=1.05)
    dr = np.array([10.0, 20.0])
    ate = np.array([5.0, 10.0])
    # objective - lambda * mean(ATE / DR), written out: 0.8 - 0.5 * 0.5
    assert joint._rank(0.8, ate, dr, 7.5, s) == pytest.approx(0.8 - 0.25)
    # 6 % more mean ATE than the base: below every feasible setting, the worse the lower
    worse = joint._rank(1.0, ate * 1.06, dr, 7.5, s)
    much_worse = joint._rank(1.0, ate * 1.5, dr, 7.5, s)
    assert much_worse < worse < joint.INFEASIBLE + 0.01 < -1.0
    assert joint._rank(1.0, ate * np.nan, dr, 7.5, s) < much_worse


def test_interrupted_joint_search_resumes_to_the_same_result(missions):
    space = FilterSpace.of(["compass_std", "gate_prob"])
    objective = Objective("f1")
    settings = joint.JointSettings(search="filter", method="cem", candidates=6, per_round=2, seed=1)
    whole = joint.search(missions, CFG, space, objective, settings, n_max=N_MAX)
    saved = []

    def stop_after_one(state):
        saved.append(json.loads(json.dumps(state)))
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        joint.search(
            missions, CFG, space, objective, settings, n_max=N_MAX, checkpoint=stop_after_one
        )
    assert saved[0]["round"] == 1 and joint.check_state(saved[0], settings) is None
    resumed = joint.search(missions, CFG, space, objective, settings, n_max=N_MAX, state=saved[0])
    np.testing.assert_array_equal(resumed.unit, whole.unit)
    np.testing.assert_array_equal(resumed.score, whole.score)
    assert resumed.best == whole.best
    np.testing.assert_array_equal(resumed.unit[0], space.base_unit())  # the base first
    other = joint.JointSettings(search="all", method="cem", candidates=6, per_round=2, seed=1)
    assert "search" in joint.check_state(saved[0], other)


def _tune_argv(out, filter_settings):
    return [
        "tune",
        "--scenario",
        "one_loop",
        "--realistic",
        "--missions",
        "2",
        "--candidates",
        "24",
        "--search",
        "all",
        "--filter-candidates",
        "3",
        "--per-round",
        "2",
        "--filter-settings",
        filter_settings,
        "--n-max",
        str(N_MAX),
        "--out",
        str(out),
    ]


def test_tune_searches_filter_settings_and_writes_the_whole_config(tmp_path, capsys):
    out = tmp_path / "tuned.json"
    assert cli.main(_tune_argv(out, "compass_std,bearing_std,gate_prob")) == 0
    report = json.loads((tmp_path / "tuned.report.json").read_text())
    tuned = config_mod.load(out)
    for name, value in report["joint"]["filter"].items():
        section = tuned.association if name == "gate_prob" else tuned.noise
        assert getattr(section, name) == pytest.approx(value)
    for name, value in report["joint"]["detector"].items():
        assert getattr(tuned.detector, name) == pytest.approx(value)
    for split in ("train", "test"):
        assert set(report[split]) == {"default", "thresholds_only", "joint"}
        for row in report[split].values():
            assert row["ate_m"] > 0 and row["ate_over_dr"] > 0
    # the base config is the first candidate, and what was chosen is the best ranked
    assert report["history"]["settings"][0] == report["default"]["filter"]
    best = int(np.argmax(report["history"]["score"]))
    assert report["history"]["settings"][best] == report["joint"]["filter"]
    train = report["train"]
    assert train["joint"]["objective"] >= train["thresholds_only"]["objective"]
    assert train["thresholds_only"]["objective"] >= train["default"]["objective"]
    assert report["evaluations"] == 3 and (tmp_path / "tuned.png").stat().st_size > 0
    assert not (tmp_path / "tuned.json.work").exists()
    capsys.readouterr()
    assert cli.main(_tune_argv(tmp_path / "other.json", "compass_std,sonar_gain")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sonar_gain" in err[0]


def test_smooth_objective_gradient_through_the_filter_matches_finite_differences(missions):
    _, _, out = pipeline.simulate_and_filter(CFG, "one_loop", np.arange(2), 3, n_max=N_MAX)
    labels = noise_mod.labels_from(np.asarray(out.assoc_kind), np.asarray(out.assoc_uid))
    labelled = gradient.label(missions, labels, CFG)
    names = ("compass_std", "bearing_std")
    objective = Objective("f1")
    st = gradient.statics(names, CFG, labelled, objective)
    det = CFG.detector_params()
    base = CFG.filter_params()
    temperature = 0.5
    args = (base, det, gradient.arrays(labelled), temperature)
    theta0 = np.zeros(len(names))
    value, grad = gradient.value_and_grad(theta0, *args, st)
    # at the labelling point the replay is the pass that labelled it: the smooth objective of
    # that pass's own detection tables
    problem = problem_mod.from_outputs(
        out, missions.events, n_max=N_MAX, options=CFG.options(), tol=CFG.detector.tol
    )
    counts = np.zeros(3)
    for b in range(2):
        table = jax.tree.map(lambda a, b=b: a[b], problem.tables)
        intensity = lc.smooth_table(det, table, temperature)
        c = lc.smooth_counts(intensity, table.t, problem.events[b], problem.event_valid[b], 15.0)
        counts += np.asarray(c)
    assert float(value) == pytest.approx(float(objective.soft(*counts)), rel=1e-6, abs=1e-9)
    # the gradient against central differences of the same replay
    assert np.all(np.isfinite(grad)) and np.any(np.abs(grad) > 1e-6)
    h = 1e-4
    for i in range(len(names)):
        e = np.zeros(len(names))
        e[i] = h
        up = float(gradient.value_and_grad(theta0 + e, *args, st)[0])
        down = float(gradient.value_and_grad(theta0 - e, *args, st)[0])
        assert float(grad[i]) == pytest.approx((up - down) / (2 * h), rel=1e-3, abs=1e-7)


def test_logs_of_simulated_missions_are_the_same_missions(missions):
    batch = jax.tree.map(
        np.asarray, sim.simulate_batch(pipeline.mission_keys(3, np.arange(2)), "one_loop", CFG.sim)
    )
    logs_ = [
        pipeline.mission_to_log(jax.tree.map(lambda a, i=i: a[i], batch), "one_loop", i, CFG.sim)
        for i in range(2)
    ]
    from_logs = joint.from_logs(logs_, CFG)
    assert from_logs.names == [log.name for log in logs_]
    for b in range(2):  # the loop events in the filter's time, the truth on its grid
        np.testing.assert_allclose(from_logs.events[b], missions.events[b], atol=1e-6)
    np.testing.assert_allclose(from_logs.true_xy, missions.true_xy, atol=1e-6)
    np.testing.assert_array_equal(from_logs.inputs.sonar_valid, missions.inputs.sonar_valid)
    np.testing.assert_allclose(from_logs.pose0, missions.pose0, atol=1e-12)
    without = dataclasses.replace(logs_[0], loops_gt=None)
    with pytest.raises(ValueError, match="has no loops_gt.csv"):
        joint.from_logs([without], CFG)


def test_tune_on_logs_splits_train_and_test_by_log(tmp_path, capsys):
    batch = jax.tree.map(
        np.asarray, sim.simulate_batch(pipeline.mission_keys(7, np.arange(3)), "one_loop", CFG.sim)
    )
    dirs = []
    for i in range(3):
        log = pipeline.mission_to_log(
            jax.tree.map(lambda a, i=i: a[i], batch), "one_loop", i, CFG.sim
        )
        logs.write_log(tmp_path / f"log{i}", log)
        dirs.append(str(tmp_path / f"log{i}"))
    out = tmp_path / "tuned.json"
    argv = ["tune", "--logs", *dirs[:2], "--test-logs", dirs[2], "--search", "filter"]
    argv += ["--filter-settings", "compass_std", "--filter-candidates", "2", "--out", str(out)]
    argv += ["--n-max", str(N_MAX)]
    assert cli.main(argv) == 0
    report = json.loads((tmp_path / "tuned.report.json").read_text())
    assert report["missions"]["train"] == 2 and report["missions"]["test"] == 1
    assert report["logs"] == {"train": dirs[:2], "test": dirs[2:]}
    assert report["test"]["default"]["ate_m"] > 0  # the logs' groundtruth scores the track
    assert config_mod.load(out).noise.compass_std == pytest.approx(
        report["joint"]["filter"]["compass_std"]
    )
    capsys.readouterr()
    (tmp_path / "log2" / "loops_gt.csv").unlink()
    argv = ["tune", "--logs", dirs[2], "--out", str(tmp_path / "t2.json")]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "loops_gt.csv" in err[0], err


def test_tune_interrupted_after_a_round_resumes_to_the_uninterrupted_result(
    tmp_path, monkeypatch, capsys
):
    from tuning import cli as tuning_cli

    def argv(out):
        return [
            *_tune_argv(out, "compass_std,gate_prob")[:-2],
            "--search",
            "filter",
            "--filter-candidates",
            "4",
            "--out",
            str(out),
        ]

    whole = tmp_path / "whole.json"
    assert cli.main(argv(whole)) == 0
    out = tmp_path / "cut.json"
    real = tuning_cli.write_text_atomic

    def cut(path, text):
        real(path, text)
        if path.name == "state.json":
            raise KeyboardInterrupt  # as Ctrl-C right after the first round was saved

    monkeypatch.setattr(tuning_cli, "write_text_atomic", cut)
    assert cli.main(argv(out)) != 0
    monkeypatch.setattr(tuning_cli, "write_text_atomic", real)
    state = json.loads((tmp_path / "cut.json.work" / "state.json").read_text())
    assert state["round"] == 1 and len(state["score"]) == 2
    assert cli.main(argv(out)) == 2  # the saved work is not thrown away without --resume
    assert cli.main([*argv(out), "--resume"]) == 0
    a = json.loads((tmp_path / "whole.report.json").read_text())
    b = json.loads((tmp_path / "cut.report.json").read_text())
    assert a["history"]["score"] == b["history"]["score"]
    assert a["joint"] == b["joint"] and a["test"] == b["test"]
    capsys.readouterr()


def test_gradient_searcher_steps_along_the_gradient_of_its_own_labels(missions):
    names = ("compass_std", "bearing_std")
    space = FilterSpace.of(names)
    objective = Objective("f1")
    settings = joint.JointSettings(
        search="filter", method="grad", candidates=2, learning_rate=0.05, temperature=0.5
    )
    saved = []
    result = joint.search(
        missions,
        CFG,
        space,
        objective,
        settings,
        n_max=N_MAX,
        checkpoint=lambda s: saved.append(json.loads(json.dumps(s))),
    )
    assert result.unit.shape == (2, 2) and result.gradient_evaluations == 1
    np.testing.assert_array_equal(result.unit[0], space.base_unit())
    # the gradient it stepped on: that of the base config's own labels, in the unit box
    _, _, out = pipeline.simulate_and_filter(CFG, "one_loop", np.arange(2), 3, n_max=N_MAX)
    labels = noise_mod.labels_from(np.asarray(out.assoc_kind), np.asarray(out.assoc_uid))
    labelled = gradient.label(missions, labels, CFG)
    st = gradient.statics(names, CFG, labelled, objective)
    args = (CFG.filter_params(), CFG.detector_params(), gradient.arrays(labelled), 0.5)
    _, g = gradient.value_and_grad(np.zeros(2), *args, st)
    want = 2.0 * np.asarray(space.spans) * np.asarray(g)
    np.testing.assert_allclose(saved[0]["gradient"], want, rtol=1e-6, atol=1e-12)
    # Adam's first step is the learning rate along the sign of the gradient (ascent)
    step = np.where(np.abs(want) > 0, 0.05 * np.sign(want), 0.0)
    np.testing.assert_allclose(result.unit[1], np.clip(0.5 + step, 0, 1), atol=1e-6)
