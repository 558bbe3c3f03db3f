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
- position fixes: every fix in ``(t_{k-1}, t_k]`` is used: several in a step are combined by
  their information (the mean weighted by ``1/std**2``) and passed on as ``fix_count`` fixes of
  ``fix_std = sqrt(count / sum(1/std**2))`` each, so that the filter's ``fix_std**2 / count``
  is the combined variance ``1 / sum(1/std**2)`` (equal stds: the plain mean, ``std`` each);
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
from jaxslam.logs import LogFormatError, MissionLog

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


class _Grid(NamedTuple):
    """The grid of one log: first IMU time, step, number of steps, readings-before limit."""

    t0: float
    dt: float
    n: int
    early_limit: float  # readings before this are skipped


def _make_grid(log: MissionLog, dt: float) -> _Grid:
    """The grid's steps: from the first IMU sample to the last reading of any sensor."""
    imu_t = log.imu["t"]
    t0 = float(imu_t[0])
    last = [("imu.csv", float(imu_t[-1]) + dt)]  # the last IMU sample controls one more step
    for fname, table in (
        ("compass.csv", log.compass),
        ("dvl.csv", log.dvl),
        ("sonar.csv", log.sonar),
        ("fixes.csv", log.fixes),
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
    return _Grid(t0, dt, n, t0 - dt * (1 + _TOL))


def _grid_imu(log: MissionLog, g: _Grid) -> tuple[np.ndarray, int]:
    """IMU: mean of the samples in [t_{k-1}, t_k) -> step k; held through empty steps.
    Returns the (n, 3) controls and the number of non-finite samples skipped."""
    n = g.n
    u = np.stack([log.imu["ax"], log.imu["ay"], log.imu["wz"]], axis=1)
    ok = np.all(np.isfinite(u), axis=1)
    k_imu = np.floor((log.imu["t"][ok] - g.t0) / g.dt + _TOL).astype(np.int64) + 1
    sums = np.zeros((n + 1, 3))
    np.add.at(sums, np.clip(k_imu, 1, n), u[ok])
    cnt = np.bincount(np.clip(k_imu, 1, n), minlength=n + 1).astype(float)
    control = np.zeros((n + 1, 3))
    have = cnt > 0
    control[have] = sums[have] / cnt[have, None]
    last_idx = np.maximum.accumulate(np.where(have, np.arange(n + 1), 0))
    return control[last_idx][1:], int(np.sum(~ok))


def _combine(table, cols, g: _Grid, circular=()):
    """A nav sensor's readings averaged per step (circular mean for angles): values (n, k),
    counts (n,) and the number of non-finite readings skipped."""
    n = g.n
    values = np.zeros((n + 1, len(cols)))
    count = np.zeros(n + 1, np.int64)
    if table is None or table["t"].size == 0:
        return values[1:], count[1:], 0
    v = np.stack([table[c] for c in cols], axis=1)
    early = table["t"] < g.early_limit
    finite = np.all(np.isfinite(v), axis=1)
    good = finite & ~early
    k = _end_step(table["t"][good], g.t0, g.dt)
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


def _grid_fixes(table, g: _Grid):
    """Position fixes per step, combined by information: (n, 2) means, (n,) per-fix stds
    (1 where none), (n,) counts, and the number of non-finite fixes skipped."""
    n = g.n
    fix, std, count = np.zeros((n + 1, 2)), np.ones(n + 1), np.zeros(n + 1, np.int64)
    if table is None or table["t"].size == 0:
        return fix[1:], std[1:], count[1:], 0
    xy = np.stack([table["x"], table["y"]], axis=1)
    early = table["t"] < g.early_limit
    finite = np.all(np.isfinite(xy), axis=1)
    good = finite & ~early
    k = _end_step(table["t"][good], g.t0, g.dt)
    w = 1.0 / table["std"][good] ** 2  # the reader checked std > 0
    count = np.bincount(k, minlength=n + 1)
    info = np.bincount(k, w, minlength=n + 1)
    have = count > 0
    for j in range(2):
        fix[have, j] = np.bincount(k, w * xy[good, j], minlength=n + 1)[have] / info[have]
    std[have] = np.sqrt(count[have] / info[have])
    return fix[1:], std[1:], count[1:], int(np.sum(~finite & ~early))


class _Sonar(NamedTuple):
    sonar: np.ndarray  # (n, m, 2)
    row: np.ndarray  # (n, m) row of sonar.csv, -1 empty
    landmark_id: np.ndarray  # (n, m) dense landmark index, -1 unknown
    overflow: np.ndarray  # (n,) returns that did not fit
    dropped: np.ndarray  # rows that did not fit
    nonfinite_rows: np.ndarray
    early_rows: np.ndarray
    landmark_ids: np.ndarray  # the log's ids of the dense indices


def _grid_sonar(log: MissionLog, g: _Grid, m_max: int | None) -> _Sonar:
    """Sonar: slot = rank of the return within its step, in file order."""
    n = g.n
    empty = np.zeros(0, np.int64)
    if log.sonar is None or not log.sonar["t"].size:
        m = int(m_max) if m_max else 1
        none = np.full((n, m), -1, np.int64)
        return _Sonar(np.zeros((n, m, 2)), none, none.copy(), np.zeros(n, np.int64), *[empty] * 4)
    s = log.sonar
    z = np.stack([s["range"], s["bearing"]], axis=1)
    early = s["t"] < g.early_limit
    finite = np.all(np.isfinite(z), axis=1)
    rows = np.flatnonzero(finite & ~early)
    k = _end_step(s["t"][rows], g.t0, g.dt)
    rank = np.arange(k.size) - np.searchsorted(k, k, side="left")
    per_step = np.bincount(k, minlength=n + 1)
    m = int(m_max) if m_max else min(AUTO_M_MAX, max(1, int(per_step.max(initial=0))))
    fits = rank < m
    sonar = np.zeros((n, m, 2))
    sonar_row = np.full((n, m), -1, np.int64)
    sonar[k[fits] - 1, rank[fits]] = z[rows[fits]]
    sonar_row[k[fits] - 1, rank[fits]] = rows[fits]
    ids = s.get("landmark_id")
    sonar_id = np.full((n, m), -1, np.int64)
    landmark_ids = empty
    if ids is not None:
        ids = np.asarray(ids, np.int64)
        landmark_ids = np.unique(ids[ids >= 0])
        dense = np.where(ids >= 0, np.searchsorted(landmark_ids, ids), -1)
        sonar_id[k[fits] - 1, rank[fits]] = dense[rows[fits]]
    return _Sonar(
        sonar,
        sonar_row,
        sonar_id,
        np.maximum(per_step[1:] - m, 0),
        rows[~fits],
        np.flatnonzero(~finite & ~early),
        np.flatnonzero(early),
        landmark_ids,
    )


def _outside(log: MissionLog, g: _Grid) -> dict:
    """Readings before the first or after the last IMU sample, per sensor."""
    outside = {}
    t_end = float(log.imu["t"][-1]) + g.dt
    tables = (("compass", log.compass), ("dvl", log.dvl), ("sonar", log.sonar))
    for name, table in (*tables, ("fixes", log.fixes)):
        if table is not None and table["t"].size:
            before = int(np.sum(table["t"] < g.t0))
            after = int(np.sum(table["t"] > t_end))
            skipped = int(np.sum(table["t"] < g.early_limit))
            if before or after:
                outside[name] = {"before": before, "after": after, "skipped": skipped}
    return outside


def grid_log(
    log: MissionLog, dt: float | None = None, m_max: int | None = None, steps: int | None = None
) -> tuple[StepInputs, GridInfo]:
    """Grid ``log``. ``m_max=None`` uses the largest number of returns in any step;
    ``steps`` pads (zero ``dt``, no readings) to a common length for batching."""
    dt = float(dt) if dt else median_dt(log)
    g = _make_grid(log, dt)
    n = g.n
    if steps is not None and steps < n:
        raise ValueError(f"{log.name}: needs {n} steps, more than the requested {steps}")
    total = n if steps is None else steps
    nonfinite = {}
    control, nonfinite["imu"] = _grid_imu(log, g)
    compass, compass_count, nonfinite["compass"] = _combine(
        log.compass, ("heading",), g, circular=("heading",)
    )
    dvl, dvl_count, nonfinite["dvl"] = _combine(log.dvl, ("vx", "vy"), g)
    so = _grid_sonar(log, g, m_max)
    nonfinite["sonar"] = int(so.nonfinite_rows.size)
    fixes = None
    if log.fixes is not None:  # a log without fixes.csv: the default (none) inputs, as before
        fix, fix_std, fix_count, nonfinite["fixes"] = _grid_fixes(log.fixes, g)
        fixes = {"fix": fix, "fix_std": fix_std, "fix_count": fix_count.astype(np.int32)}

    inputs = step_inputs(
        np.full(n, dt),
        control,
        compass=compass[:, 0],
        compass_count=compass_count.astype(np.int32),
        dvl=dvl,
        dvl_count=dvl_count.astype(np.int32),
        sonar=so.sonar,
        sonar_valid=so.row >= 0,
        sonar_id=so.landmark_id.astype(np.int32),
        sonar_overflow=so.overflow.astype(np.int32),
        **(fixes or {}),
    )
    sonar_row = so.row
    t = g.t0 + dt * np.arange(1, n + 1)
    if total > n:
        inputs = pad_inputs(inputs, total)
        sonar_row = np.concatenate([sonar_row, np.full((total - n, so.row.shape[1]), -1)])
        t = np.concatenate([t, np.full(total - n, t[-1])])
    info = GridInfo(
        g.t0,
        t,
        sonar_row,
        so.dropped,
        so.nonfinite_rows,
        nonfinite,
        _outside(log, g),
        so.early_rows,
        so.landmark_ids,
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
        fix=pad(inputs.fix),
        fix_std=pad(inputs.fix_std, 1),
        fix_count=pad(inputs.fix_count),
    )
