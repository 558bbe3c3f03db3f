"""True loop events of a real log: the simulator's definition (:func:`jaxslam.sim.loop_events`)
applied to the ground-truth track and the true landmark identities of the returns.

The simulator's thresholds (``r_gt`` 8 m, ``l_min`` 120 m, events merged across gaps of 20 s at
1.5 m/s, i.e. 30 m of path) belong to its roughly 360 m three_loops track; on a real log they
are scaled to the arena, the diagonal ``D`` of the ground-truth track's bounding box:
``r_gt = D / 45``, ``l_min = D / 3`` and a merging gap of ``D / 12`` metres of path, turned into
seconds at the track's median moving speed.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from jaxslam.sim import loop_events

R_GT_PER_ARENA = 1.0 / 45.0
L_MIN_PER_ARENA = 1.0 / 3.0
GAP_PATH_PER_ARENA = 1.0 / 12.0


class RevisitTruth(NamedTuple):
    """Loop events found in a ground-truth track, and the thresholds that found them."""

    events: np.ndarray  # (E, 2) start, end [s]
    settings: dict  # the thresholds used, for mission.json


def revisit_truth(
    groundtruth: dict,
    sonar: dict,
    *,
    r_gt: float | None = None,
    l_min: float | None = None,
    gap: float | None = None,
) -> RevisitTruth:
    """Loop events from ``groundtruth`` (t, x, y) and ``sonar`` (t, landmark_id) tables.

    Thresholds left ``None`` are scaled to the arena (module docstring).
    """
    gt_t = np.asarray(groundtruth["t"], float)
    xy = np.stack([np.asarray(groundtruth["x"], float), np.asarray(groundtruth["y"], float)], 1)
    arena = float(np.hypot(*(xy.max(0) - xy.min(0)))) if len(xy) else 0.0
    step = np.hypot(*np.diff(xy, axis=0).T) if len(xy) > 1 else np.zeros(0)
    path = np.concatenate([[0.0], np.cumsum(step)])
    dt = np.diff(gt_t)
    moving = (dt > 0) & (step > 0)
    speed = float(np.median(step[moving] / dt[moving])) if moving.any() else 0.0
    r_gt = float(r_gt) if r_gt is not None else arena * R_GT_PER_ARENA
    l_min = float(l_min) if l_min is not None else arena * L_MIN_PER_ARENA
    if gap is None:
        gap = arena * GAP_PATH_PER_ARENA / speed if speed > 0 else 20.0
    settings = {
        "r_gt": r_gt,
        "l_min": l_min,
        "gap_s": float(gap),
        "arena_diagonal": arena,
        "median_speed": speed,
    }
    ids = np.asarray(sonar.get("landmark_id", np.zeros(0)), np.int64)
    t = np.asarray(sonar["t"], float)
    inside = (t >= gt_t[0]) & (t <= gt_t[-1]) if len(gt_t) else np.zeros(t.shape, bool)
    if not inside.any() or r_gt <= 0 or l_min <= 0:
        return RevisitTruth(np.zeros((0, 2)), settings)
    t, ids = t[inside], ids[inside]
    pos = np.stack([np.interp(t, gt_t, xy[:, 0]), np.interp(t, gt_t, xy[:, 1])], 1)
    truth = loop_events(t, pos, np.interp(t, gt_t, path), ids, r_gt, l_min, float(gap))
    return RevisitTruth(truth.events, settings)
