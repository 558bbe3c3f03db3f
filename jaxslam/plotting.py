"""Figures in the paper's style: true path green, estimate black, true landmarks blue '*',
estimated landmarks red '+' with 95% ellipses."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Ellipse

from jaxslam.metrics import CHI2_95

# Figures are made with matplotlib's object interface (Figure, saved to a file) and never
# through pyplot: importing this module leaves the user's backend and pyplot's figures alone,
# and figures can be drawn from several threads at once.


def ellipse_params(cov: np.ndarray, chi2: float = CHI2_95[2]) -> tuple[float, float, float]:
    """Width, height and angle (degrees) of the ``chi2`` confidence ellipse of a 2x2 cov."""
    vals, vecs = np.linalg.eigh(0.5 * (cov + cov.T))
    vals = np.clip(vals, 0.0, None)
    angle = np.degrees(np.arctan2(vecs[1, 1], vecs[0, 1]))
    return 2 * np.sqrt(chi2 * vals[1]), 2 * np.sqrt(chi2 * vals[0]), float(angle)


class MapLayers(NamedTuple):
    """What a mission figure draws: the estimated track (T, 2), the estimated landmarks (L, 2)
    with their covariances (L, 2, 2), and, where known, the true track and landmarks, the
    dead-reckoning track, the landmarks of detected loop closures and a mask of the tentative
    landmarks (seen once so far, drawn apart without ellipses)."""

    estimate_xy: np.ndarray
    landmark_xy: np.ndarray
    landmark_cov: np.ndarray
    truth_xy: np.ndarray | None = None
    true_landmarks: np.ndarray | None = None
    dead_reckoning_xy: np.ndarray | None = None
    loop_landmarks: np.ndarray | None = None
    tentative: np.ndarray | None = None


def _draw(ax, layers: MapLayers):
    estimate_xy, landmark_xy, landmark_cov, truth_xy, true_landmarks, dr_xy, loops, tentative = (
        layers
    )
    if truth_xy is not None:
        ax.plot(truth_xy[:, 0], truth_xy[:, 1], "-", color="green", lw=1.5, label="true path")
    if dr_xy is not None:
        ax.plot(*dr_xy.T, "--", color="0.6", lw=1, label="dead reckoning")
    ax.plot(estimate_xy[:, 0], estimate_xy[:, 1], "-", color="black", lw=1, label="SLAM estimate")
    if true_landmarks is not None and len(true_landmarks):
        ax.plot(*np.asarray(true_landmarks).T, "*", color="blue", ms=6, label="true landmarks")
    tentative = np.zeros(len(landmark_xy), bool) if tentative is None else np.asarray(tentative)
    mapped = ~tentative
    if mapped.any():
        ax.plot(
            *landmark_xy[mapped].T,
            "+",
            color="red",
            ms=7,
            label="estimated landmarks (95% ellipses)",
        )
        for xy, c in zip(landmark_xy[mapped], landmark_cov[mapped], strict=True):
            w, h, a = ellipse_params(c)
            ax.add_patch(Ellipse(xy, w, h, angle=a, fill=False, color="red", lw=0.6))
    if tentative.any():  # seen once so far: dropped unless re-observed in time
        ax.plot(
            *landmark_xy[tentative].T, "+", color="darkorange", ms=6, label="tentative (seen once)"
        )
    if loops is not None and len(loops):
        ax.plot(
            *np.asarray(loops).T,
            "p",
            color="limegreen",
            ms=14,
            mec="darkgreen",
            label="loop closure (first landmark)",
        )
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)


def mission_figure(path, title: str, layers: MapLayers, zoom: float | None = None) -> None:
    """The whole mission (left) and a zoom of ``zoom`` metres around the final estimate (right),
    where the 95% ellipses are visible. ``None``: 30 m, or a quarter of the mission's extent
    when that is smaller (an indoor arena of a few metres)."""
    fig = Figure(figsize=(14, 6.5), dpi=100)
    ax, az = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.4, 1]})
    estimate_xy = layers.estimate_xy
    _draw(ax, layers)
    ax.set_title(title)
    # Below the axes, so it never hides landmarks.
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=3, fontsize=8)
    _draw(az, layers)
    cx, cy = estimate_xy[-1]
    if zoom is None:
        extent = np.ptp(estimate_xy, axis=0).max() if len(estimate_xy) else 0.0
        zoom = float(min(30.0, max(extent / 4.0, 1e-3)))
    az.set_xlim(cx - zoom, cx + zoom)
    az.set_ylim(cy - zoom, cy + zoom)
    az.set_aspect("equal", adjustable="box")
    az.set_title(f"zoom: {2 * zoom:.3g} m around the final position")
    fig.tight_layout()
    fig.savefig(path)


def montecarlo_figures(out_dir, title: str, ate, dr_ate, t, anees, lo, hi) -> None:
    """ATE histogram (SLAM and dead reckoning) and average NEES over time with 95% bounds."""
    fig = Figure(figsize=(7, 4.5), dpi=100)
    ax = fig.subplots()
    bins = np.histogram_bin_edges(np.concatenate([ate, dr_ate]), bins=30)
    ax.hist(dr_ate, bins=bins, color="0.7", label="dead reckoning")
    ax.hist(ate, bins=bins, color="black", alpha=0.7, label="EKF-SLAM")
    ax.set_xlabel("ATE RMSE [m]")
    ax.set_ylabel("missions")
    ax.set_title(f"{title}: ATE over {len(ate)} missions")
    ax.legend()
    fig.tight_layout()
    fig.savefig(f"{out_dir}/ate_hist.png")

    fig = Figure(figsize=(8, 4.5), dpi=100)
    ax = fig.subplots()
    ax.plot(t, anees, color="black", lw=1, label="average NEES (x, y, heading)")
    ax.axhline(lo, color="red", ls="--", lw=1, label="95% chi-square bounds")
    ax.axhline(hi, color="red", ls="--", lw=1)
    ax.axhline(3.0, color="0.5", lw=0.8, label="expected (3)")
    ax.set_yscale("log")
    # The first steps start from the true pose (NEES near 0); keep the bounds readable.
    finite = anees[np.isfinite(anees) & (anees > 0)]
    top = max(hi * 3, float(finite.max()) * 1.2) if finite.size else hi * 3
    ax.set_ylim(lo / 5, top)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("NEES")
    ax.set_title(f"{title}: consistency over {len(ate)} missions")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(f"{out_dir}/nees.png")
