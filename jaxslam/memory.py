"""How much memory a run needs, checked before compiling, against how much there is.

The covariance has ``(5 + 2 n_max)**2`` entries per mission; the filter's scan holds it, its
update and the select copies of the batched skip branches at once (the factor
:data:`COVARIANCE_COPIES`, as :func:`jaxslam.montecarlo.bytes_per_mission` counts it), and the
per-step outputs grow with the number of steps. A capacity whose estimate exceeds the
memory available is refused in one line instead of ending in XLA's ``RESOURCE_EXHAUSTED``.
"""

from __future__ import annotations

import os

import numpy as np

COVARIANCE_COPIES = 8  # covariance, its update and the select copies under vmap
MAX_RETURNS = 64  # grid.py's default m_max bound (the most returns of any step, at most this)


def available_bytes() -> int | None:
    """Memory the run can use: an accelerator's own memory limit when the default device is
    not the CPU, else the host's available memory (``MemAvailable`` of ``/proc/meminfo``, or
    physical memory); ``None`` when unknown."""
    try:
        import jax

        device = jax.devices()[0]
        if device.platform != "cpu":
            stats = device.memory_stats() or {}
            if stats.get("bytes_limit"):
                return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))
    except Exception:  # pragma: no cover - no backend information: use the host's
        pass
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):  # pragma: no cover - not POSIX
        return None


def filter_bytes(n_max: int, itemsize: int) -> int:
    """Working memory of one mission's filter state (covariance and its copies)."""
    n = 5 + 2 * n_max
    return COVARIANCE_COPIES * n * n * itemsize


def run_bytes(missions: int, steps: int, m_max: int, n_max: int, itemsize: int) -> int:
    """A conservative estimate for ``missions`` logs of ``steps`` grid steps filtered in one
    batched call: the filter state of each plus its inputs and per-step outputs."""
    per_step = (3 * m_max + 12) + (6 * m_max + 45)  # inputs + StepOutputs entries
    return missions * (filter_bytes(n_max, itemsize) + steps * per_step * itemsize)


def log_shape(log, dt: float | None, m_max: int | None) -> tuple[int, int]:
    """(grid steps, returns per step) a log will have, roughly as :func:`jaxslam.grid.grid_log`
    makes them: the IMU span over ``dt`` (None: the median IMU period), and ``m_max`` or the
    most sonar returns of any step (at most :data:`MAX_RETURNS`)."""
    from jaxslam.grid import MAX_STEPS

    t = np.asarray(log.imu["t"], float)
    t = t[np.isfinite(t)]
    if t.size < 2:
        return 1, m_max or 1
    step = dt if dt is not None else float(np.median(np.diff(t)))
    if not step > 0:
        step = 1.0
    span = (t[-1] - t[0]) / step
    steps = int(min(span, MAX_STEPS)) + 2 if np.isfinite(span) else MAX_STEPS
    if m_max is not None:
        return steps, m_max
    m = 1
    if log.sonar is not None and len(log.sonar["t"]):
        ts = np.asarray(log.sonar["t"], float)
        k = np.clip((ts[np.isfinite(ts)] - t[0]) / step, 0, steps).astype(np.int64)
        if k.size:
            m = int(np.bincount(k).max())
    return steps, max(1, min(m, MAX_RETURNS))


def gigabytes(n: float) -> str:
    """``n`` bytes as a short GB figure for messages."""
    return f"{n / 1e9:.3g} GB"
