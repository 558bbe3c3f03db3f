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
    from matplotlib.figure import Figure

    rng = np.random.default_rng(1)
    xy = rng.uniform(0, 50, (7, 2))
    cov = np.tile(np.eye(2), (7, 1, 1))
    tentative = np.array([0, 1, 0, 0, 1, 0, 0], bool)
    path = np.cumsum(rng.normal(size=(30, 2)), axis=0)
    ax = Figure().subplots()
    plotting._draw(ax, plotting.MapLayers(path, xy, cov, tentative=tentative))
    lines = {line.get_label(): np.asarray(line.get_xydata()) for line in ax.get_lines()}
    np.testing.assert_array_equal(lines["estimated landmarks (95% ellipses)"], xy[~tentative])
    np.testing.assert_array_equal(lines["tentative (seen once)"], xy[tentative])
    ellipses = [p for p in ax.patches if isinstance(p, Ellipse)]
    np.testing.assert_array_equal(sorted(map(tuple, (e.center for e in ellipses))),
                                  sorted(map(tuple, xy[~tentative])))  # fmt: skip
    ax = Figure().subplots()  # no mask: every landmark mapped
    plotting._draw(ax, plotting.MapLayers(path, xy, cov))
    assert "tentative (seen once)" not in {line.get_label() for line in ax.get_lines()}
    assert len(ax.patches) == 7


def test_importing_the_figure_writers_leaves_matplotlibs_backend_alone():
    """A notebook's or an application's backend is theirs: importing jaxslam's figure writers
    must not switch it (they draw with the object interface, never pyplot)."""
    import subprocess
    import sys

    code = (
        "import matplotlib; matplotlib.use('svg'); "
        "import jaxslam.plotting, jaxslam.writers; print(matplotlib.get_backend())"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "svg"


def test_mission_figure_writes_a_png_of_its_size_from_two_threads_at_once(tmp_path):
    """The figure file is a PNG of figsize x dpi pixels (14 x 6.5 in at 100 dpi), also when
    two threads draw at the same time (the two lanes of experiments/paper.py)."""
    import struct
    import threading

    rng = np.random.default_rng(2)
    path = np.cumsum(rng.normal(size=(40, 2)), axis=0)
    layers = plotting.MapLayers(path, rng.uniform(0, 20, (5, 2)), np.tile(np.eye(2), (5, 1, 1)))
    files = [tmp_path / f"m{i}.png" for i in range(2)]
    threads = [
        threading.Thread(target=plotting.mission_figure, args=(f, f"mission {i}", layers))
        for i, f in enumerate(files)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for f in files:
        head = f.read_bytes()[:24]
        assert head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR"
        assert struct.unpack(">II", head[16:24]) == (1400, 650)
