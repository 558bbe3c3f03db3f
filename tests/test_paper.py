"""experiments/paper.py's Monte-Carlo part: chunked and resumed runs give the numbers of one
uninterrupted batch, and those numbers are the per-mission averages of single filter runs
against the simulator's truth, computed here one mission at a time."""

import importlib.util
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam import ekf, sim
from tuning.problem import auto_n_max

ROOT = Path(__file__).resolve().parents[1]
KW = dict(scenario="one_loop", missions=2, realistic=False, seed=7, max_duration=40.0)


def _paper():
    sys.path.insert(0, str(ROOT / "experiments"))
    spec = importlib.util.spec_from_file_location("paper", ROOT / "experiments" / "paper.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _assert_close(a, b):
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            if k != "seconds_filtering":
                _assert_close(a[k], b[k])
    elif isinstance(a, float):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)
    else:
        assert a == b


def test_monte_carlo_chunked_and_resumed_equal_one_batch_and_single_runs():
    paper = _paper()
    whole = paper.monte_carlo(**KW, chunk=2)
    states = []
    chunked = paper.monte_carlo(**KW, chunk=1, save=lambda s: states.append(json.dumps(s)))
    assert len(states) == 2  # saved after each chunk, as JSON
    # resumed from the state saved after the first chunk, as a restarted process reads it
    resumed = paper.monte_carlo(**KW, chunk=1, state=json.loads(states[0]))
    _assert_close(whole, chunked)
    _assert_close(whole, resumed)

    sc = sim.SimConfig(max_duration=KW["max_duration"])
    n_max = auto_n_max(KW["scenario"], sc)
    params = paper.params_of(paper.config_mod.load(None))
    std = jnp.asarray(paper.INITIAL_STD)
    ate, final, dr_ate = [], [], []
    for i in range(KW["missions"]):
        key = jax.random.fold_in(jax.random.key(KW["seed"]), i)
        mission = sim.simulate_jit(key, KW["scenario"], sc)
        truth = np.asarray(mission.true_pose)[:, :2]
        b0 = ekf.init_belief(mission.initial_pose, std, n_max)
        _, out = ekf.run_filter(params, b0, mission.inputs, association="icnn")
        err = np.linalg.norm(np.asarray(out.pose)[:, :2] - truth, axis=1)
        ate.append(np.sqrt(np.mean(err**2)))
        final.append(err[-1])
        dr0 = ekf.init_belief(mission.initial_pose, std, 1)
        _, dr = ekf.run_filter(params, dr0, ekf.no_sonar(mission.inputs), association="icnn")
        dr_err = np.linalg.norm(np.asarray(dr.pose)[:, :2] - truth, axis=1)
        dr_ate.append(np.sqrt(np.mean(dr_err**2)))
    np.testing.assert_allclose(whole["slam"]["ate"], np.mean(ate), rtol=1e-9)
    np.testing.assert_allclose(whole["slam"]["final_error"], np.mean(final), rtol=1e-9)
    np.testing.assert_allclose(whole["dead_reckoning"]["ate"], np.mean(dr_ate), rtol=1e-9)
    assert whole["missions"] == 2
    assert set(whole["detectors"]) >= {"five_rules_first", "five_rules_nearest", "oracle"}


def _results(missions: int) -> dict:
    """A results dict of paper.json's shape, with numbers that differ per field."""
    rng = np.random.default_rng(3)

    def fig(name):
        return {
            "figure": f"{name}.png", "seed": 0, "detections": int(rng.integers(5)),
            "true_events": 1, "loop_score": {"tp": 1}, "ate": rng.uniform(),
            "dr_ate": rng.uniform(), "landmarks": int(rng.integers(50, 90)),
        }  # fmt: skip

    errors = {k: rng.uniform() for k in ("ate", "final_error", "pose_trace_final")}
    mc = {
        "scenario": "one_loop",
        "missions": missions,
        **{r: {k: v * (i + 1) for k, v in errors.items()} for i, r in enumerate(_paper().RUNS)},
        "detectors": {
            "five_rules_first": {
                "detections_per_mission": 1.0, "precision": 0.9, "recall": 0.8, "f1": 0.85
            }
        },
    }  # fmt: skip
    loop = {
        "t": 700.0, "pose_trace_60s_before": 0.5, "pose_trace_after_60s": 0.1,
        "landmark_trace_60s_before": 0.4, "landmark_trace_after_60s": 0.2,
        "landmarks_mapped_before": 30,
    }  # fmt: skip
    return {
        "size": "full", "missions": missions, "seconds": 1234.0,
        "fig2": fig("fig2_no_loop"), "fig3": fig("fig3_one_loop"),
        "fig5": fig("fig5_three_loops"), "mrclam": None,
        "uncertainty": {"figure": "fig3_uncertainty.png", "loops": [loop]},
        "monte_carlo": [mc, {**mc, "realistic": True}], "tuned": [],
    }  # fmt: skip


def test_write_readmes_fills_the_marked_blocks_from_the_results(tmp_path):
    paper = _paper()
    (tmp_path / "experiments").mkdir()
    (tmp_path / "docs").mkdir()
    exp_readme, readme = tmp_path / "experiments" / "README.md", tmp_path / "docs" / "paper.md"
    exp_readme.write_text("# Experiments\n\n<!-- paper -->\nold\n<!-- /paper -->\n\ntail\n")
    readme.write_text("# top\n\nno markers here\n")
    out = tmp_path / "experiments" / "results" / "paper"
    res = _results(100)
    assert paper.write_readmes(res, out, root=tmp_path) == [exp_readme]
    assert readme.read_text() == "# top\n\nno markers here\n"  # no markers: untouched
    text = exp_readme.read_text()
    assert text.startswith("# Experiments\n\n<!-- paper -->\n") and text.endswith("\ntail\n")
    assert "\nold\n" not in text
    # the figures relative to experiments/README.md, the numbers the results' own
    for name in ("fig2_no_loop", "fig3_one_loop", "fig3_uncertainty", "fig5_three_loops"):
        assert f"(results/paper/{name}.png)" in text
    mc = res["monte_carlo"][0]
    for run in paper.RUNS:
        assert "| one_loop | nominal | 100 | " in text and f"| {mc[run]['ate']:.3f} |" in text
    assert "| one_loop | realistic | 100 | EKF-SLAM with loop closures |" in text
    assert "in 1234 s" in text and "### Fig. 2 analogue" in text
    # written again from other results: the block is replaced, not appended to
    readme.write_text("# top\n\n<!-- paper -->\n<!-- /paper -->\n")
    assert paper.write_readmes(_results(7), out, root=tmp_path) == [exp_readme, readme]
    again = exp_readme.read_text()
    assert again.count("<!-- paper -->") == 1 and "| one_loop | nominal | 7 | " in again
    assert "| one_loop | nominal | 100 | " not in again
    top = readme.read_text()
    assert "one_loop (7 missions)" in top and "one_loop (7 missions, realistic sensors)" in top
    assert ".png" not in top


def test_readme_without_results_is_a_one_line_error(tmp_path):
    import pytest

    with pytest.raises(SystemExit) as err:
        _paper().main(["--readme", "--out", str(tmp_path)])
    assert str(err.value) == f"paper: {tmp_path / 'paper.json'}: no results to write " + (
        "(run the same without --readme)"
    )


def test_two_lanes_run_side_by_side_and_an_error_of_either_is_raised_after_both():
    """``make demo``'s two lanes: the background lane runs while the foreground one does (it
    waits for an event only the foreground sets); an error of either comes out after both
    have finished their work."""
    import threading

    import pytest

    paper = _paper()
    started, seen, done = threading.Event(), [], []

    def background():
        seen.append(started.wait(timeout=10))
        raise RuntimeError("lane failed")

    def foreground():
        started.set()
        done.append(True)

    with pytest.raises(RuntimeError, match="lane failed"):
        paper.side_by_side(background, foreground)
    assert seen == [True] and done == [True]

    def failing_foreground():
        raise ValueError("foreground failed")

    finished = []

    def slow_background():
        started.clear()
        started.wait(timeout=0.5)  # still running when the foreground fails
        finished.append(1)

    with pytest.raises(ValueError, match="foreground failed"):
        paper.side_by_side(slow_background, failing_foreground)
    assert finished == [1]  # the background's step was waited for, not abandoned
