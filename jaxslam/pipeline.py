"""The pipeline: simulate, grid, filter and detect, the steps every front end calls.

The command line, the Monte-Carlo driver, the tuner and the experiments compose these; the
layers below (simulator, gridder, filter, detector) do not import this module.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np

from jaxslam import sim
from jaxslam.io import MissionLog


def mission_to_log(
    mission: sim.SimMission, scenario: str, seed: int, config: sim.SimConfig | None = None
) -> MissionLog:
    """A simulated mission as a mission log (sensor files plus truth), on the same grid."""
    config = sim.SimConfig() if config is None else config
    inp = jax.tree.map(np.asarray, mission.inputs)
    t = np.asarray(mission.t, np.float64)
    t_imu = t - config.dt
    pose0 = np.asarray(mission.initial_pose, np.float64)
    truth = np.concatenate([pose0[None], np.asarray(mission.true_pose, np.float64)])
    t_truth = np.concatenate([[0.0], t])
    c = inp.compass_count > 0
    d = inp.dvl_count > 0
    k, j = np.nonzero(inp.sonar_valid)
    lt = sim.mission_loop_truth(mission, config)
    lms = np.asarray(mission.landmarks, np.float64)
    meta = {
        "name": f"{scenario}_seed{seed}" + ("_realistic" if config.realistic else ""),
        "initial_pose": pose0[:3].tolist(),
        "initial_velocity": pose0[3:5].tolist(),
        "initial_pose_std": [0.1, 0.1, math.radians(1.0)],
        "source": "jaxslam simulate",
        "scenario": scenario,
        "seed": seed,
        "sensors": {
            "sonar_fov_deg": config.sonar_fov_deg,
            "sonar_min_range": config.sonar_min_range,
            "sonar_max_range": config.sonar_max_range,
            "compass_rate": config.compass_rate,
            "dvl_rate": config.dvl_rate,
            "imu_rate": 1.0 / config.dt,
        },
        "simulator": dataclasses.asdict(config),
    }
    return MissionLog(
        name=meta["name"],
        meta=meta,
        initial_pose=pose0[:3],
        imu={
            "t": t_imu,
            "ax": inp.control[:, 0].astype(np.float64),
            "ay": inp.control[:, 1].astype(np.float64),
            "wz": inp.control[:, 2].astype(np.float64),
        },
        compass={"t": t[c], "heading": inp.compass[c].astype(np.float64)},
        dvl={"t": t[d], "vx": inp.dvl[d, 0].astype(np.float64), "vy": inp.dvl[d, 1]},
        sonar={
            "t": t[k],
            "range": inp.sonar[k, j, 0].astype(np.float64),
            "bearing": inp.sonar[k, j, 1].astype(np.float64),
            "landmark_id": inp.sonar_id[k, j].astype(np.int64),
        },
        groundtruth={
            "t": t_truth,
            "x": truth[:, 0],
            "y": truth[:, 1],
            "heading": truth[:, 2],
            "vx": truth[:, 3],
            "vy": truth[:, 4],
        },
        landmarks={"id": np.arange(lms.shape[0], dtype=np.int64), "x": lms[:, 0], "y": lms[:, 1]},
        loops_gt={"start": lt.events[:, 0], "end": lt.events[:, 1]},
    )
