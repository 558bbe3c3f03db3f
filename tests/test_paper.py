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

from jaxslam import filter as filt
from jaxslam import sim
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
        b0 = filt.init_belief(mission.initial_pose, std, n_max)
        _, out = filt.run_filter(params, b0, mission.inputs, association="icnn")
        err = np.linalg.norm(np.asarray(out.pose)[:, :2] - truth, axis=1)
        ate.append(np.sqrt(np.mean(err**2)))
        final.append(err[-1])
        dr0 = filt.init_belief(mission.initial_pose, std, 1)
        _, dr = filt.run_filter(params, dr0, filt.no_sonar(mission.inputs), association="icnn")
        dr_err = np.linalg.norm(np.asarray(dr.pose)[:, :2] - truth, axis=1)
        dr_ate.append(np.sqrt(np.mean(dr_err**2)))
    np.testing.assert_allclose(whole["slam"]["ate"], np.mean(ate), rtol=1e-9)
    np.testing.assert_allclose(whole["slam"]["final_error"], np.mean(final), rtol=1e-9)
    np.testing.assert_allclose(whole["dead_reckoning"]["ate"], np.mean(dr_ate), rtol=1e-9)
    assert whole["missions"] == 2
    assert set(whole["detectors"]) >= {"five_rules_first", "five_rules_nearest", "oracle"}
