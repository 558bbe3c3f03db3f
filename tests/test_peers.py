"""The benchmark's batch-vectorized numpy peer computes the same filter as the reference."""

import numpy as np
import pytest

from experiments.peers import batched_reference
from jaxslam.benchmark import bench_mission, stack
from jaxslam.ekf import default_params
from tests.reference_ekf import run_reference


@pytest.mark.parametrize("n_landmarks", [3, 8])
def test_batched_reference_matches_per_mission_reference(n_landmarks):
    noise = {k: np.asarray(v) for k, v in default_params().noise._asdict().items()}
    steps = 30
    missions = [bench_mission(n_landmarks, steps, seed=s) for s in range(3)]
    batch = {k: np.stack([m[k] for m in missions]) for k in missions[0]}
    rng = np.random.default_rng(1)
    valid = rng.random(batch["ids"].shape) > 0.3  # some returns missing, per mission
    names = ("x0", "P0", "dt", "u", "compass", "compass_count", "dvl", "dvl_count")
    # capacity beyond the ids seen: the extra slots stay empty and change nothing
    x, P = batched_reference({**batch, "valid": valid}, noise, n_landmarks + 3)
    assert x.shape[1] == 5 + 2 * (n_landmarks + 3)
    for b, ms in enumerate(missions):
        ref = run_reference(
            *[ms[k] for k in names],
            ms["z"][..., 0],
            ms["z"][..., 1],
            ms["ids"],
            valid[b],
            noise,
        )[-1]
        idx = list(range(5)) + [5 + 2 * i + j for i in ref["landmark_ids"] for j in range(2)]
        np.testing.assert_allclose(x[b][idx], ref["x"], atol=1e-9)
        np.testing.assert_allclose(P[b][np.ix_(idx, idx)], ref["P"], atol=1e-9)


def test_stack_takes_the_first_steps_of_each_series():
    ms = bench_mission(4, 10)
    s = stack(ms, 3, 6)
    assert s["z"].shape == (3, 6, 4, 2) and s["x0"].shape == (3, 5)
    np.testing.assert_array_equal(s["u"][2], ms["u"][:6])
