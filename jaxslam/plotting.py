"""Figures in the paper's style: true path green, estimate black, true landmarks blue '*',
estimated landmarks red '+' with 95% ellipses."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")  # files only; no display needed

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Ellipse  # noqa: E402

from jaxslam.metrics import CHI2_95  # noqa: E402


def ellipse_params(cov: np.ndarray, chi2: float = CHI2_95[2]) -> tuple[float, float, float]:
    """Width, height and angle (degrees) of the ``chi2`` confidence ellipse of a 2x2 cov."""
    vals, vecs = np.linalg.eigh(0.5 * (cov + cov.T))
    vals = np.clip(vals, 0.0, None)
    angle = np.degrees(np.arctan2(vecs[1, 1], vecs[0, 1]))
    return 2 * np.sqrt(chi2 * vals[1]), 2 * np.sqrt(chi2 * vals[0]), float(angle)


def mission_figure(
    path,
    title: str,
    estimate_xy: np.ndarray,
    landmark_xy: np.ndarray,
    landmark_cov: np.ndarray,
    truth_xy: np.ndarray | None = None,
    true_landmarks: np.ndarray | None = None,
    dead_reckoning_xy: np.ndarray | None = None,
    loop_landmarks: np.ndarray | None = None,
) -> None:
    fig, ax = plt.subplots(figsize=(8, 7), dpi=110)
    if truth_xy is not None:
        ax.plot(truth_xy[:, 0], truth_xy[:, 1], "-", color="green", lw=1.5, label="true path")
    if dead_reckoning_xy is not None:
        ax.plot(*dead_reckoning_xy.T, "--", color="0.6", lw=1, label="dead reckoning")
    ax.plot(estimate_xy[:, 0], estimate_xy[:, 1], "-", color="black", lw=1, label="SLAM estimate")
    if true_landmarks is not None and len(true_landmarks):
        ax.plot(*np.asarray(true_landmarks).T, "*", color="blue", ms=6, label="true landmarks")
    if len(landmark_xy):
        ax.plot(*landmark_xy.T, "+", color="red", ms=7, label="estimated landmarks (95% ellipses)")
        for xy, c in zip(landmark_xy, landmark_cov, strict=True):
            w, h, a = ellipse_params(c)
            ax.add_patch(Ellipse(xy, w, h, angle=a, fill=False, color="red", lw=0.6))
    if loop_landmarks is not None and len(loop_landmarks):
        ax.plot(
            *np.asarray(loop_landmarks).T,
            "p",
            color="limegreen",
            ms=14,
            mec="darkgreen",
            label="loop closure (first landmark)",
        )
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
