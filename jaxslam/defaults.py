"""The one set of defaults of jaxslam: the library (:func:`jaxslam.default_noise`,
:func:`jaxslam.default_params`, :class:`jaxslam.FilterParams`,
:func:`jaxslam.loop_closure.default_detector`, the ``association``, ``anchor``, ``buffer`` and
``jacobians`` keywords of :func:`jaxslam.run_filter`, :func:`jaxslam.loop_closure.detect` and
their kin) and the command line's run configuration (:data:`jaxslam.config.DEFAULTS`) both
read these plain Python values, so they cannot drift apart.

Two values differ from the paper (Ribas et al.) and were chosen by measurement (README,
experiments/README.md): ``tentative_window`` 15 s (landmarks seen once and not re-observed
within 15 s are dropped: clutter rejection; 0 switches it off, as in the paper) and the
detector's ``anchor`` ``"nearest"`` (the closest earlier position from which the landmark was
seen; ``"first"`` is the paper's rule 4). Pass ``tentative_window=0`` and ``anchor="first"``
to reproduce the paper's setting.

This module imports nothing (no JAX), so any module may read it.
"""

from __future__ import annotations

import math

_DEG = math.radians(1.0)

NOISE = {  # standard deviations; process sigmas per sqrt(s); matches the simulator's sensors
    "q_xy": [0.01, 0.01],
    "q_phi": 0.001,
    "q_v": [0.005, 0.005],
    "r_range": 0.5,
    "r_bearing": _DEG,
    "r_heading": _DEG,
    "r_vel": [0.02, 0.02],
}

# The bias states' noise (used only where the config's "model" enables the state): initial
# standard deviations and random-walk densities. Chosen for a generic AUV, not for the
# simulator: a compass mounted within a few degrees (St Pere's fitted offset is 6.6 degrees
# from the authors' mounting), a DVL scale within 2 %, a MEMS-class gyro bias.
BIAS_NOISE = {
    "gyro_bias_std": 0.005,  # [rad/s]
    "gyro_bias_walk": 1e-4,  # [rad/s / sqrt(s)]
    "compass_bias_std": 5 * _DEG,  # [rad]
    "compass_bias_walk": 5e-4,  # [rad / sqrt(s)]
    "dvl_scale_std": 0.02,  # [1]
    "dvl_scale_walk": 1e-5,  # [1 / sqrt(s)]
    "dvl_misalignment_std": 2 * _DEG,  # [rad] (constant)
}

# The sonar (camera) measurement model: "gaussian" (the paper's eq. 3 noise) or "student_t"
# (heavy-tailed returns, range and bearing errors a bivariate Student-t of scale
# diag(range_std, bearing_std)^2 and sonar_dof degrees of freedom: each return is weighted in
# the update by a fixed number of variational-Bayes iterations and the gates are the t's
# quantiles; docs/model.md). dof 4: tails that hold the MRCLAM camera's bearing errors (a robust
# sigma of 0.007 rad, a standard deviation of 0.08 rad) without giving up the Gaussian core.
SONAR = {"sonar_model": "gaussian", "sonar_dof": 4.0}
SONAR_ITERATIONS = 3  # variational-Bayes reweighting iterations of the Student-t update

# Heading noise that grows with the angle turned, [rad / sqrt(rad)] (wheel slip and gyro
# scale error in turns, Thrun's odometry alpha_1): the heading's variance grows by
# heading_turn_std^2 * |w| * dt on top of heading_process_std^2 * dt. 0: the paper's model. The
# MRCLAM robots' odometry: about 0.15 with a heading_process_std of about 0.012 (docs/model.md).
MOTION = {"heading_turn_std": 0.0}

MODEL = {"compass_bias": False, "dvl_scale": False, "gyro_bias": False, "dvl_misalignment": False}

ASSOCIATION = {
    "method": "icnn",
    "gate_prob": 0.99,
    "new_landmark_prob": 0.9999,
    "max_nodes": 1000,
    "tentative_window": 15.0,  # [s]; 0: off (the paper)
    "nav_gate_prob": 1.0,  # the compass/DVL outlier gate: off (1 - 1e-6 to switch it on)
    "nav_gate_streak": 5,
    # each landmark gives at most one return a step (a camera frame): off for sonar, whose
    # extended targets can return several
    "exclusive_returns": False,
}

DETECTOR = {
    "dt1": 60.0,
    "dt2": 120.0,
    "dt3": 300.0,
    "dist": 0.0,
    "dist_fraction": 0.005,
    "anchor": "nearest",  # "first": the paper
    "anchor_spacing": 5.0,
    "buffer": 8,
    "tol": 15.0,
}

FILTER = {
    "n_max": 256,
    "m_max": None,
    "dt": None,
    "dtype": "float64",
    "initial_std": [0.1, 0.1, _DEG, 0.05, 0.05],
    "jacobians": "standard",
}
