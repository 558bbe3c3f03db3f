"""Gridding of multi-rate logs: hand-built cases and the simulator round trip."""

import dataclasses

import jax
import numpy as np
import pytest

from jaxslam import grid, logs, pipeline, sim
from jaxslam.models import wrap_angle


def make_log(imu_t, compass=None, dvl=None, sonar=None):
    n = len(imu_t)
    imu = {"t": np.asarray(imu_t, float)}
    for j, c in enumerate(("ax", "ay", "wz")):
        imu[c] = np.arange(n, dtype=float) + 10 * j
    return logs.MissionLog(
        name="hand",
        meta={},
        initial_pose=np.zeros(3),
        imu=imu,
        compass=compass,
        dvl=dvl,
        sonar=sonar,
        groundtruth=None,
        landmarks=None,
        loops_gt=None,
    )


def test_multirate_readings_each_land_in_their_interval():
    # IMU at 1 Hz from t=100; grid dt = 1: step k covers (100+k-1, 100+k].
    log = make_log(
        [100.0, 101.0, 102.0, 103.0],
        compass={
            "t": np.array([99.0, 101.2, 101.9, 103.5]),
            "heading": np.array([0.1, 3.1, -3.1, 0.2]),
        },
        dvl={
            "t": np.array([102.0, 102.0, 102.0]),
            "vx": np.array([1.0, 2.0, 6.0]),
            "vy": np.zeros(3),
        },
        sonar={
            "t": np.array([100.5, 100.6, 100.7, 103.0]),
            "range": np.array([5.0, 6.0, 7.0, 8.0]),
            "bearing": np.array([0.1, 0.2, 0.3, 0.4]),
            "landmark_id": np.array([3, 4, -1, 5]),
        },
    )
    inp, info = grid.grid_log(log, m_max=2)
    # The IMU's last sample controls a 4th step; the compass reading at 103.5 extends to step 4.
    assert inp.dt.shape == (4,)
    np.testing.assert_allclose(info.t, [101.0, 102.0, 103.0, 104.0])
    # Zero-order hold: step k uses the IMU sample at t_{k-1}.
    np.testing.assert_array_equal(inp.control[:, 0], [0, 1, 2, 3])
    # Before t0 -> step 1; two readings in (101, 102] -> step 2, circular mean of 3.1 and -3.1.
    np.testing.assert_array_equal(inp.compass_count, [1, 2, 0, 1])
    assert abs(wrap_angle(inp.compass[1] - np.pi)) < 1e-12
    np.testing.assert_allclose(inp.compass[[0, 3]], [0.1, 0.2])
    # Three DVL readings stamped on a grid line belong to the step that ends there.
    np.testing.assert_array_equal(inp.dvl_count, [0, 3, 0, 0])
    np.testing.assert_allclose(inp.dvl[1], [3.0, 0.0])
    # Three returns in step 1 with two slots: one counted as overflow, none silently lost.
    np.testing.assert_array_equal(inp.sonar_overflow, [1, 0, 0, 0])
    np.testing.assert_array_equal(inp.sonar_valid, [[1, 1], [0, 0], [1, 0], [0, 0]])
    # The filter sees dense indices into info.landmark_ids (the log's ids, sorted).
    np.testing.assert_array_equal(info.landmark_ids, [3, 4, 5])
    np.testing.assert_array_equal(inp.sonar_id[0], [0, 1])
    np.testing.assert_array_equal(grid.original_ids(info, inp.sonar_id[0]), [3, 4])
    np.testing.assert_array_equal(info.sonar_dropped_rows, [2])
    np.testing.assert_array_equal(info.sonar_row[2], [3, -1])
    # The early compass reading is reported; nothing comes after the IMU's last interval.
    assert info.outside_imu == {"compass": {"before": 1, "after": 0, "skipped": 0}}


def test_position_fixes_are_combined_by_their_information_in_each_step():
    # dt = 1 from t0 = 0: step k covers (k-1, k]
    log = make_log([0.0, 1.0, 2.0, 3.0])
    log = dataclasses.replace(
        log,
        fixes={
            "t": np.array([-5.0, 0.5, 1.5, 2.0, 2.5, 5.0]),
            "x": np.array([9.0, 1.0, 0.0, 10.0, np.nan, 7.0]),
            "y": np.array([9.0, 2.0, 0.0, 5.0, 1.0, 8.0]),
            "std": np.array([1.0, 2.0, 1.0, 2.0, 1.0, 3.0]),
        },
    )
    inp, info = grid.grid_log(log)
    # the fix at t = 5 extends the grid to step 5 (like any sensor's last reading)
    np.testing.assert_allclose(info.t, [1, 2, 3, 4, 5])
    np.testing.assert_array_equal(inp.fix_count, [1, 2, 0, 0, 1])
    # step 2: weights 1/1 and 1/4: x = (0 + 10/4) / 1.25 = 2, y = (0 + 5/4) / 1.25 = 1, and two
    # fixes of std sqrt(2 / 1.25) each: the filter's std**2 / count = 1 / 1.25, their
    # combined variance
    np.testing.assert_allclose(inp.fix, [[1, 2], [2, 1], [0, 0], [0, 0], [7, 8]], rtol=1e-15)
    np.testing.assert_allclose(inp.fix_std, [2, np.sqrt(1.6), 1, 1, 3], rtol=1e-15)
    assert inp.fix_std[1] ** 2 / inp.fix_count[1] == pytest.approx(1 / (1 / 1 + 1 / 4))
    # the NaN fix at 2.5 is skipped and counted; the one at -5 (before t0 - dt) skipped
    assert info.nonfinite["fixes"] == 1
    assert info.outside_imu["fixes"] == {"before": 1, "after": 1, "skipped": 1}
    # padding keeps no fix in the padded steps
    padded = grid.pad_inputs(inp, 7)
    np.testing.assert_array_equal(padded.fix_count, [1, 2, 0, 0, 1, 0, 0])
    np.testing.assert_array_equal(padded.fix_std[5:], 1.0)
    np.testing.assert_array_equal(padded.fix[:5], inp.fix)


def test_a_log_without_fixes_grids_to_no_fix_as_before():
    inp, info = grid.grid_log(make_log([0.0, 1.0, 2.0]))
    np.testing.assert_array_equal(inp.fix_count, 0)
    np.testing.assert_array_equal(inp.fix_std, 1.0)
    np.testing.assert_array_equal(inp.fix, 0.0)
    assert "fixes" not in info.nonfinite and "fixes" not in info.outside_imu


def test_nonfinite_readings_are_skipped_and_counted():
    log = make_log(
        [0.0, 1.0, 2.0],
        compass={"t": np.array([0.5, 0.7]), "heading": np.array([np.nan, 0.3])},
        sonar={"t": np.array([1.5]), "range": np.array([np.inf]), "bearing": np.array([0.0])},
    )
    inp, info = grid.grid_log(log)
    assert info.nonfinite["compass"] == 1 and info.nonfinite["sonar"] == 1
    np.testing.assert_array_equal(inp.compass_count, [1, 0, 0])
    assert inp.compass[0] == pytest.approx(0.3)
    assert not inp.sonar_valid.any()
    np.testing.assert_array_equal(info.sonar_nonfinite_rows, [0])


def test_padding_to_common_length_is_a_no_op_step():
    log = make_log([0.0, 1.0, 2.0])
    inp, info = grid.grid_log(log, steps=6)
    assert inp.dt.shape == (6,)
    np.testing.assert_array_equal(inp.dt, [1, 1, 1, 0, 0, 0])
    np.testing.assert_array_equal(inp.control[3:], 0)
    with pytest.raises(ValueError, match="more than the requested"):
        grid.grid_log(log, steps=2)


def test_simulated_log_round_trip_grids_back_to_the_simulator_inputs(tmp_path):
    cfg = sim.SimConfig()
    m = sim.simulate_jit(jax.random.key(3), "no_loop", cfg)
    log = pipeline.mission_to_log(m, "no_loop", 3, cfg)
    logs.write_log(tmp_path / "log", log)
    inp, info = grid.grid_log(logs.read_log(tmp_path / "log"), dt=cfg.dt, m_max=cfg.m_max)
    ref = jax.tree.map(np.asarray, m.inputs)
    np.testing.assert_allclose(info.t, ref.dt.cumsum(), atol=1e-9)
    np.testing.assert_array_equal(inp.control, ref.control)
    np.testing.assert_array_equal(inp.compass_count, ref.compass_count)
    c = ref.compass_count > 0
    np.testing.assert_allclose(wrap_angle(inp.compass[c] - ref.compass[c]), 0, atol=1e-12)
    d = ref.dvl_count > 0
    np.testing.assert_array_equal(inp.dvl_count, ref.dvl_count)
    np.testing.assert_allclose(inp.dvl[d], ref.dvl[d], atol=1e-15)
    np.testing.assert_array_equal(inp.sonar_valid, ref.sonar_valid)
    v = ref.sonar_valid
    np.testing.assert_array_equal(inp.sonar[v], ref.sonar[v])
    np.testing.assert_array_equal(grid.original_ids(info, inp.sonar_id[v]), ref.sonar_id[v])


def test_simulated_fixes_and_true_biases_round_trip_through_the_log(tmp_path):
    cfg = sim.SimConfig(realistic=True, fix_interval=2.0, fix_std=1.5, max_duration=120.0)
    m = sim.simulate_jit(jax.random.key(5), "one_loop", cfg)
    log = pipeline.mission_to_log(m, "one_loop", 5, cfg)
    logs.write_log(tmp_path / "log", log)
    back = logs.read_log(tmp_path / "log")
    inp, _ = grid.grid_log(back, dt=cfg.dt, m_max=cfg.m_max)
    ref = jax.tree.map(np.asarray, m.inputs)
    assert ref.fix_count.sum() == 60
    np.testing.assert_array_equal(inp.fix_count, ref.fix_count)
    f = ref.fix_count > 0
    np.testing.assert_allclose(inp.fix[f], ref.fix[f], atol=1e-12)
    np.testing.assert_array_equal(inp.fix_std[f], cfg.fix_std)
    # the truth holds every bias: row k the one in effect during step k, row 0 step 1's
    gt = back.groundtruth
    np.testing.assert_array_equal(gt["compass_bias"][1:], np.asarray(m.compass_bias))
    np.testing.assert_array_equal(gt["gyro_bias"][1:], np.asarray(m.gyro_bias))
    assert gt["gyro_bias"][0] == gt["gyro_bias"][1]
    np.testing.assert_allclose(gt["dvl_scale"], float(m.dvl_scale) - 1.0, rtol=0, atol=0)
    # a nominal mission without fixes writes neither
    plain = pipeline.mission_to_log(sim.simulate_jit(jax.random.key(5), "one_loop"), "one_loop", 5)
    assert plain.fixes is None and not set(logs.BIAS_TRUTH) & set(plain.groundtruth)
