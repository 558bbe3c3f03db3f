"""The figures' geometry: the 95 % ellipses against the covariance they draw, and which
landmarks are drawn as mapped or tentative."""

import numpy as np
from matplotlib.patches import Ellipse

from jaxslam import plotting
from jaxslam.metrics import CHI2_95


def test_ellipse_boundary_is_the_chi2_contour_of_the_covariance():
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = rng.normal(size=(2, 2))
        cov = a @ a.T + 0.01 * np.eye(2)
        w, h, angle = plotting.ellipse_params(cov)
        th = np.radians(angle)
        rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        s = np.linspace(0, 2 * np.pi, 50)
        pts = rot @ np.stack([0.5 * w * np.cos(s), 0.5 * h * np.sin(s)])
        mahal = np.einsum("in,ij,jn->n", pts, np.linalg.inv(cov), pts)
        np.testing.assert_allclose(mahal, CHI2_95[2], rtol=1e-9)


def test_tentative_landmarks_are_drawn_apart_without_ellipses():
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(1)
    xy = rng.uniform(0, 50, (7, 2))
    cov = np.tile(np.eye(2), (7, 1, 1))
    tentative = np.array([0, 1, 0, 0, 1, 0, 0], bool)
    path = np.cumsum(rng.normal(size=(30, 2)), axis=0)
    fig, ax = plt.subplots()
    plotting._draw(ax, plotting.MapLayers(path, xy, cov, tentative=tentative))
    lines = {line.get_label(): np.asarray(line.get_xydata()) for line in ax.get_lines()}
    np.testing.assert_array_equal(lines["estimated landmarks (95% ellipses)"], xy[~tentative])
    np.testing.assert_array_equal(lines["tentative (seen once)"], xy[tentative])
    ellipses = [p for p in ax.patches if isinstance(p, Ellipse)]
    np.testing.assert_array_equal(sorted(map(tuple, (e.center for e in ellipses))),
                                  sorted(map(tuple, xy[~tentative])))  # fmt: skip
    plt.close(fig)
    fig, ax = plt.subplots()  # no mask: every landmark mapped
    plotting._draw(ax, plotting.MapLayers(path, xy, cov))
    assert "tentative (seen once)" not in {line.get_label() for line in ax.get_lines()}
    assert len(ax.patches) == 7
    plt.close(fig)
