"""Evaluation against truth: ATE, final error, NEES, map error (numpy, float64)."""

from __future__ import annotations

import numpy as np

from jaxslam.models import wrap_angle

CHI2_95 = {1: 3.841458820694124, 2: 5.991464547107979, 3: 7.814727903251178}


def ate(estimate_xy, true_xy) -> float:
    """Absolute trajectory error: RMSE of the position (no alignment: both share the frame)."""
    d = np.asarray(estimate_xy, float) - np.asarray(true_xy, float)
    return float(np.sqrt(np.mean(np.sum(d * d, axis=-1))))


def align_se2(estimate_xy, true_xy) -> tuple[np.ndarray, np.ndarray]:
    """The rotation ``R`` (2x2) and translation ``t`` that minimise
    ``sum |R e_i + t - g_i|^2`` (Umeyama / Horn least squares without scale, as evo's ``-a``):
    apply as ``estimate_xy @ R.T + t``."""
    e = np.asarray(estimate_xy, float)
    g = np.asarray(true_xy, float)
    me, mg = e.mean(axis=0), g.mean(axis=0)
    u, _, vt = np.linalg.svd((g - mg).T @ (e - me))
    d = np.diag([1.0, np.sign(np.linalg.det(u @ vt)) or 1.0])
    r = u @ d @ vt
    return r, mg - r @ me


def ate_aligned(estimate_xy, true_xy) -> float:
    """ATE after the least-squares SE(2) alignment of the estimate onto the truth
    (:func:`align_se2`): evo's ``evo_ape ... -a`` translation RMSE."""
    e, g = np.asarray(estimate_xy, float), np.asarray(true_xy, float)
    if not (np.isfinite(e).all() and np.isfinite(g).all()):
        return float("nan")  # a non-finite track has no alignment (report.json: null)
    try:
        r, t = align_se2(e, g)
    except np.linalg.LinAlgError:  # e.g. values so huge that the SVD overflows
        return float("nan")
    return ate(e @ r.T + t, g)


def interpolate_truth(groundtruth: dict, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Truth pose ``[x, y, heading]`` at times ``t`` and a mask of the times it covers."""
    gt_t = np.asarray(groundtruth["t"], float)
    inside = (t >= gt_t[0]) & (t <= gt_t[-1])
    heading = np.unwrap(np.asarray(groundtruth["heading"], float))
    pose = np.stack(
        [
            np.interp(t, gt_t, groundtruth["x"]),
            np.interp(t, gt_t, groundtruth["y"]),
            wrap_angle(np.interp(t, gt_t, heading)),
        ],
        axis=1,
    )
    return pose, inside


def pose_nees(estimate, cov, truth) -> np.ndarray:
    """Per-step NEES of ``[x, y, heading]`` (heading error wrapped)."""
    e = np.asarray(estimate, float)[:, :3] - np.asarray(truth, float)[:, :3]
    e[:, 2] = wrap_angle(e[:, 2])
    c = np.asarray(cov, float)[:, :3, :3]
    # a step whose covariance is not positive definite (a zero initial std) has no NEES: NaN
    eye = np.broadcast_to(np.eye(3), c.shape)
    ok = np.isfinite(c).all(axis=(1, 2))
    sym = np.where(ok[:, None, None], 0.5 * (c + np.swapaxes(c, 1, 2)), eye)
    ok &= np.linalg.eigvalsh(sym)[:, 0] > 0
    sol = np.linalg.solve(np.where(ok[:, None, None], c, eye), e[:, :, None])[:, :, 0]
    return np.where(ok, np.einsum("ti,ti->t", e, sol), np.nan)


def evaluate(t, pose, pose_cov, groundtruth: dict | None) -> dict:
    """ATE, final error and NEES of a pose track against a ground-truth table."""
    if groundtruth is None or len(groundtruth["t"]) == 0:
        return {}
    truth, inside = interpolate_truth(groundtruth, np.asarray(t, float))
    if not inside.any():
        return {}
    est = np.asarray(pose, float)[inside]
    tr = truth[inside]
    nees = pose_nees(est, np.asarray(pose_cov)[inside], tr)
    return {
        "ate_rmse": ate(est[:, :2], tr[:, :2]),
        "ate_aligned": False,  # ate_rmse compares in the log's own frame, as the filter ran
        "ate_rmse_se2_aligned": ate_aligned(est[:, :2], tr[:, :2]),  # evo's -a
        "final_error": float(np.linalg.norm(est[-1, :2] - tr[-1, :2])),
        "max_error": float(np.max(np.linalg.norm(est[:, :2] - tr[:, :2], axis=1))),
        # over the steps that have a NEES (None where none has)
        "nees_mean": float(np.mean(nees[np.isfinite(nees)])) if np.isfinite(nees).any() else None,
        "nees_within_95": (
            float(np.mean(nees[np.isfinite(nees)] <= CHI2_95[3]))
            if np.isfinite(nees).any()
            else None
        ),
        "truth_steps": int(inside.sum()),
    }


def map_error(landmark_xy, landmark_label, truth: dict | None) -> dict:
    """RMSE between map landmarks and the true landmark of the return that started each."""
    if truth is None or len(landmark_label) == 0:
        return {}
    lookup = {int(i): (x, y) for i, x, y in zip(truth["id"], truth["x"], truth["y"], strict=True)}
    pairs = [
        (xy, lookup[int(lab)])
        for xy, lab in zip(landmark_xy, landmark_label, strict=True)
        if int(lab) in lookup
    ]
    if not pairs:
        return {}
    d = np.array([np.subtract(a, b) for a, b in pairs])
    return {
        "map_rmse": float(np.sqrt(np.mean(np.sum(d * d, axis=1)))),
        "landmarks_scored": len(pairs),
        "true_landmarks_mapped": len({int(lab) for lab in landmark_label if int(lab) in lookup}),
        "true_landmarks": len(lookup),
    }
