"""The gyro-bias state on a converted wheeled-robot log (MRCLAM dataset 7, robot 3, from
../shared): a yaw-rate bias added to the odometry is estimated, and the state keeps the track
where the paper's model drifts."""

import dataclasses
import json
from pathlib import Path

import pytest

from jaxslam import config, pipeline
from jaxslam.convert import convert_mrclam
from jaxslam.logs import MissionLog

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "mrclam7"
ROOT = Path(__file__).resolve().parents[1]
BIAS = 0.02  # [rad/s] added to the odometry's yaw rate (1.1 deg/s)


def _first(log: MissionLog, seconds: float) -> MissionLog:
    t_end = log.imu["t"][0] + seconds

    def cut(table):
        return None if table is None else {k: v[table["t"] <= t_end] for k, v in table.items()}

    return dataclasses.replace(
        log,
        imu=cut(log.imu),
        dvl=cut(log.dvl),
        sonar=cut(log.sonar),
        groundtruth=cut(log.groundtruth),
        loops_gt=None,
    )


@pytest.fixture(scope="module")
def excerpt(tmp_path_factory):
    if not SHARED.is_dir():
        pytest.skip("shared MRCLAM data absent")
    return _first(convert_mrclam(SHARED, 3), 150.0)


def _run(log, model, heading_process_std=None):
    cfg = json.loads((ROOT / "experiments" / "configs" / "mrclam_student_t.json").read_text())
    cfg["association"]["method"] = "known"
    cfg["model"] = model
    cfg["noise"]["gyro_bias_std"] = 0.05
    if heading_process_std is not None:
        cfg["noise"]["heading_process_std"] = heading_process_std
    cfg = config.merge(cfg)
    result = pipeline.run_logs([log], cfg)[0]
    return pipeline.analyse(result, cfg).report


def test_a_yaw_rate_bias_of_converted_odometry_is_estimated(excerpt):
    biased = dataclasses.replace(excerpt, imu={**excerpt.imu, "wz": excerpt.imu["wz"] + BIAS})
    on = {"gyro_bias": True}
    clean = _run(excerpt, on)["biases"]["gyro_bias"]
    shifted = _run(biased, on)
    got = shifted["biases"]["gyro_bias"]
    # the state takes up the added bias (the log's own small bias cancels in the difference)
    assert abs((got["estimate"] - clean["estimate"]) - BIAS) < 0.2 * BIAS, (got, clean)
    assert got["std"] < 0.25 * BIAS
    # Where the heading random walk is the gyro's own (tight), the paper's model cannot absorb
    # the bias and its track drifts; the bias state's does not. (With the config's 0.05
    # rad/sqrt(s) the random walk absorbs a 1 deg/s bias between landmark sightings and both
    # tracks are alike: docs/real-data.md.)
    tight = 0.005
    with_state = _run(biased, on, tight)["slam"]["ate_rmse"]
    paper = _run(biased, {}, tight)["slam"]["ate_rmse"]
    assert with_state < 0.9 * paper, (with_state, paper)
