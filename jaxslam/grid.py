"""Place a mission log's multi-rate readings on the filter's uniform time grid.

Grid: ``t_k = t0 + k * dt`` for ``k = 0..T`` with ``t0`` the first IMU time stamp and ``T``
large enough to cover the last reading of any sensor (a sensor that outlives the IMU is kept;
the last IMU control is held). Step ``k`` (1-based) covers ``(t_{k-1}, t_k]``:

- control: the mean of the IMU samples stamped in ``[t_{k-1}, t_k)`` (zero-order hold, as in
  eq. 2); a step without a sample holds the previous control;
- compass / DVL: every reading in ``(t_{k-1}, t_k]`` is used: several readings of one sensor in
  a step are averaged (circular mean for the heading) and their count is passed on, so the
  filter applies variance ``sigma**2 / count`` (the information of all readings, combined);
- sonar: every return in ``(t_{k-1}, t_k]``, in file order, up to ``m_max`` slots; the surplus
  is counted per step (``sonar_overflow``) and reported, never silently lost;
- readings stamped at or before ``t0`` but no more than one step ``dt`` before it go to the
  first step; earlier ones are skipped and counted (``GridInfo.outside_imu[sensor]
  ['skipped']``): the initial pose is the state at ``t0``, and piling minutes of earlier
  readings onto step 1 would both overweight them and widen every step to as many sonar slots;
- non-finite readings are skipped and counted (``GridInfo.nonfinite``);
- a grid of more than :data:`MAX_STEPS` steps (time stamps on different clocks, in
  milliseconds, or a reading far from the rest) is a :class:`LogFormatError` naming the file,
  raised before anything is allocated.

``m_max=None`` uses the most returns of any step, but at most :data:`AUTO_M_MAX` (a surplus is
counted as overflow, as with an explicit ``m_max``).

Time stamps stay float64 here (Unix seconds lose precision in float32); the filter sees only
``dt`` and times relative to ``t0``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from jaxslam.contracts import StepInputs, step_inputs
from jaxslam.io import LogFormatError, MissionLog

_TOL = 1e-6  # fraction of dt within which a stamp counts as lying on a grid line
MAX_STEPS = 10_000_000  # longest grid (steps); e.g. 11.6 days at dt = 0.1 s
AUTO_M_MAX = 64  # most return slots per step that m_max=None chooses


class GridInfo(NamedTuple):
    """Where each log row went on the grid, and what was skipped (for reports)."""

    t0: float
    t: np.ndarray  # (T,) float64 end time of each step, in the log's own clock
    sonar_row: np.ndarray  # (T, M) row of sonar.csv in each slot, -1 empty
    sonar_dropped_rows: np.ndarray  # rows that did not fit into M slots
    sonar_nonfinite_rows: np.ndarray  # rows skipped for NaN/inf
    nonfinite: dict  # sensor -> number of non-finite readings skipped
    # sensor -> {"before", "after", "skipped"}: readings stamped before the first / after the
    # last IMU sample; "skipped": those more than one step before it (not applied)
    outside_imu: dict
    sonar_early_rows: np.ndarray = np.zeros(0, np.int64)  # rows skipped as "skipped" above
    # The log's landmark ids (int64, sorted, distinct, >= 0): the filter sees the dense index
    # into this table (int32 ``sonar_id``, -1 unknown), never the id itself, so ids up to
    # 2**53 stay exact; ``landmark_ids[label]`` maps a slot's label back to the log's id.
    landmark_ids: np.ndarray = np.zeros(0, np.int64)


def original_ids(info: GridInfo, index) -> np.ndarray:
    """The log's landmark ids of dense indices ``index`` (as in ``sonar_id``, ``Belief.label``);
    -1 stays -1."""
    index = np.asarray(index, np.int64)
    table = np.asarray(info.landmark_ids, np.int64)
    safe = np.clip(index, 0, max(len(table) - 1, 0))
    ids = table[safe] if len(table) else np.zeros_like(index)
    return np.where(index >= 0, ids, -1)


def median_dt(log: MissionLog) -> float:
    """The median IMU period, rounded to the microsecond (Unix stamps carry ~0.1 us noise)."""
    t = log.imu["t"]
    d = np.diff(t)
    d = d[d > 0]
    if d.size == 0:
        where = (log.path / "imu.csv") if log.path is not None else f"{log.name}: imu.csv"
        raise LogFormatError(
            where, "needs two distinct time stamps to choose the grid step (or set filter.dt)"
        )
    dt = float(np.median(d))
    return round(dt, 6) if dt >= 1e-4 else dt


def _end_step(t, t0, dt):
    """Grid step whose interval (t_{k-1}, t_k] contains ``t`` (at least 1)."""
    x = (t - t0) / dt
    k = np.ceil(x - _TOL)
    return np.maximum(k, 1).astype(np.int64)


def grid_log(
    log: MissionLog, dt: float | None = None, m_max: int | None = None, steps: int | None = None
) -> tuple[StepInputs, GridInfo]:
    """Grid ``log``. ``m_max=None`` uses the largest number of returns in any step;
    ``steps`` pads (zero ``dt``, no readings) to a common length for batching."""
    dt = float(dt) if dt else median_dt(log)
    imu_t = log.imu["t"]
    t0 = float(imu_t[0])
    last = [("imu.csv", float(imu_t[-1]) + dt)]  # the last IMU sample controls one more step
    for fname, table in (
        ("compass.csv", log.compass),
        ("dvl.csv", log.dvl),
        ("sonar.csv", log.sonar),
    ):
        if table is not None and table["t"].size:
            last.append((fname, float(table["t"][-1])))
    fname, t_last = max(last, key=lambda item: item[1])
    span = (t_last - t0) / dt
    if not span <= MAX_STEPS:  # checked in float: also catches inf and int64 overflow
        where = (log.path / fname) if log.path is not None else f"{log.name}: {fname}"
        raise LogFormatError(
            where,
            f"the readings span {t_last - t0:.6g} s (from the first IMU sample at {t0!r} to "
            f"{t_last!r}): {span:.3g} grid steps of dt = {dt:g} s, more than {MAX_STEPS}; "
            "are all files on one clock and in seconds? (or set a larger filter.dt)",
        )
    n = int(_end_step(np.asarray(t_last), t0, dt))
    early_limit = t0 - dt * (1 + _TOL)  # readings before this are skipped
    if steps is not None:
        if steps < n:
            raise ValueError(f"{log.name}: needs {n} steps, more than the requested {steps}")
    total = n if steps is None else steps
    nonfinite = {}

    # IMU: mean of the samples in [t_{k-1}, t_k) -> step k; hold through empty steps.
    u = np.stack([log.imu["ax"], log.imu["ay"], log.imu["wz"]], axis=1)
    ok = np.all(np.isfinite(u), axis=1)
    nonfinite["imu"] = int(np.sum(~ok))
    k_imu = np.floor((imu_t[ok] - t0) / dt + _TOL).astype(np.int64) + 1
    sums = np.zeros((n + 1, 3))
    np.add.at(sums, np.clip(k_imu, 1, n), u[ok])
    cnt = np.bincount(np.clip(k_imu, 1, n), minlength=n + 1).astype(float)
    control = np.zeros((n + 1, 3))
    have = cnt > 0
    control[have] = sums[have] / cnt[have, None]
    last_idx = np.maximum.accumulate(np.where(have, np.arange(n + 1), 0))
    control = control[last_idx][1:]

    def combine(table, cols, circular=()):
        values = np.zeros((n + 1, len(cols)))
        count = np.zeros(n + 1, np.int64)
        if table is None or table["t"].size == 0:
            return values[1:], count[1:], 0
        v = np.stack([table[c] for c in cols], axis=1)
        early = table["t"] < early_limit
        finite = np.all(np.isfinite(v), axis=1)
        good = finite & ~early
        k = _end_step(table["t"][good], t0, dt)
        count = np.bincount(k, minlength=n + 1)
        for j, c in enumerate(cols):
            if c in circular:
                s = np.bincount(k, np.sin(v[good, j]), minlength=n + 1)
                co = np.bincount(k, np.cos(v[good, j]), minlength=n + 1)
                values[:, j] = np.arctan2(s, co)
            else:
                tot = np.bincount(k, v[good, j], minlength=n + 1)
                values[:, j] = tot / np.maximum(count, 1)
        return values[1:], count[1:], int(np.sum(~finite & ~early))

    compass, compass_count, nonfinite["compass"] = combine(
        log.compass, ("heading",), circular=("heading",)
    )
    dvl, dvl_count, nonfinite["dvl"] = combine(log.dvl, ("vx", "vy"))

    # Sonar: slot = rank of the return within its step, in file order.
    landmark_ids = np.zeros(0, np.int64)
    if log.sonar is not None and log.sonar["t"].size:
        s = log.sonar
        z = np.stack([s["range"], s["bearing"]], axis=1)
        early = s["t"] < early_limit
        finite = np.all(np.isfinite(z), axis=1)
        good = finite & ~early
        rows = np.flatnonzero(good)
        k = _end_step(s["t"][rows], t0, dt)
        first = np.searchsorted(k, k, side="left")
        rank = np.arange(k.size) - first
        per_step = np.bincount(k, minlength=n + 1)
        m = int(m_max) if m_max else min(AUTO_M_MAX, max(1, int(per_step.max(initial=0))))
        fits = rank < m
        sonar = np.zeros((n, m, 2))
        sonar_row = np.full((n, m), -1, np.int64)
        sonar[k[fits] - 1, rank[fits]] = z[rows[fits]]
        sonar_row[k[fits] - 1, rank[fits]] = rows[fits]
        ids = s.get("landmark_id")
        sonar_id = np.full((n, m), -1, np.int64)
        if ids is not None:
            ids = np.asarray(ids, np.int64)
            landmark_ids = np.unique(ids[ids >= 0])
            dense = np.where(ids >= 0, np.searchsorted(landmark_ids, ids), -1)
            sonar_id[k[fits] - 1, rank[fits]] = dense[rows[fits]]
        overflow = np.maximum(per_step[1:] - m, 0)
        dropped = rows[~fits]
        nonfinite_rows = np.flatnonzero(~finite & ~early)
        early_rows = np.flatnonzero(early)
    else:
        m = int(m_max) if m_max else 1
        sonar = np.zeros((n, m, 2))
        sonar_row = np.full((n, m), -1, np.int64)
        sonar_id = np.full((n, m), -1, np.int64)
        overflow = np.zeros(n, np.int64)
        dropped = nonfinite_rows = early_rows = np.zeros(0, np.int64)
    nonfinite["sonar"] = int(nonfinite_rows.size)

    inputs = step_inputs(
        np.full(n, dt),
        control,
        compass=compass[:, 0],
        compass_count=compass_count.astype(np.int32),
        dvl=dvl,
        dvl_count=dvl_count.astype(np.int32),
        sonar=sonar,
        sonar_valid=sonar_row >= 0,
        sonar_id=sonar_id.astype(np.int32),
        sonar_overflow=overflow.astype(np.int32),
    )
    t = t0 + dt * np.arange(1, n + 1)
    if total > n:
        inputs = pad_inputs(inputs, total)
        sonar_row = np.concatenate([sonar_row, np.full((total - n, m), -1, np.int64)])
        t = np.concatenate([t, np.full(total - n, t[-1])])
    outside = {}
    t_end = float(imu_t[-1]) + dt
    for name, table in (("compass", log.compass), ("dvl", log.dvl), ("sonar", log.sonar)):
        if table is not None and table["t"].size:
            before = int(np.sum(table["t"] < t0))
            after = int(np.sum(table["t"] > t_end))
            skipped = int(np.sum(table["t"] < early_limit))
            if before or after:
                outside[name] = {"before": before, "after": after, "skipped": skipped}
    info = GridInfo(
        t0, t, sonar_row, dropped, nonfinite_rows, nonfinite, outside, early_rows, landmark_ids
    )
    return inputs, info


def pad_inputs(inputs: StepInputs, steps: int, m: int | None = None) -> StepInputs:
    """Pad to ``steps`` grid steps (and ``m`` return slots) with no-op steps / empty slots."""
    n, m0 = inputs.sonar_valid.shape
    m = m0 if m is None else m
    if steps < n or m < m0:
        raise ValueError(f"cannot pad inputs of shape ({n}, {m0}) down to ({steps}, {m})")

    def pad(a, value=0, slots=False):
        a = np.asarray(a)
        widths = [(0, steps - n), (0, m - m0) if slots else (0, 0)][: a.ndim]
        widths += [(0, 0)] * (a.ndim - len(widths))
        return np.pad(a, widths, constant_values=value)

    return step_inputs(
        pad(inputs.dt),
        pad(inputs.control),
        compass=pad(inputs.compass),
        compass_count=pad(inputs.compass_count),
        dvl=pad(inputs.dvl),
        dvl_count=pad(inputs.dvl_count),
        sonar=pad(inputs.sonar, slots=True),
        sonar_valid=pad(inputs.sonar_valid, False, slots=True),
        sonar_id=pad(inputs.sonar_id, -1, slots=True),
        sonar_overflow=pad(inputs.sonar_overflow),
    )
