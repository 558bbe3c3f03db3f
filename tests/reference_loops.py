"""Independent plain-Python / numpy float64 reference for loop-closure detection (paper sec. III).

Written from the paper's five rules and the test brief alone, with explicit Python loops over
time and returns, so that it can serve as an oracle for the library's loop-closure detector:

* ``detect_reference`` the multi-restraint detector.  At each step a return of an existing
                       landmark slot qualifies when every enabled rule holds:

                       1. ``t[k] >= dt1``                      (no loop near the start T0 = 0);
                       2. ``t[k] - T_i >= dt2``                (the loop start is old enough);
                       3. the return is FUSED with an existing landmark (data association);
                       4. ``|xy[k] - xy_i| <= dist + dist_fraction * travelled``  (eq. 6);
                       5. ``t[k] - last_loop_t >= dt3``        (no loop right after a loop).

                       The loop start (T_i, xy_i) is either the landmark's first observation
                       (``anchor="first"``) or the nearest sufficiently old vehicle position
                       stored in a small per-slot ring buffer of past sightings
                       (``anchor="nearest"``).  At most one detection per step: the qualifying
                       return with the smallest deviation (ties: lowest return index).
* ``score_reference``  event-level scoring of detection times against ground-truth loop events
                       (true / false positives, false negatives, precision, recall, F1).
* ``fig1_timeline``    a hand-built timeline reproducing the walk-through of the paper's Fig. 1
                       (points A..I), with the expected detection times.

Association codes of a return (``kind``): 0 none, 1 FUSED, 2 NEW, 3 rejected, 4 map full,
5 invalid.  ``slot`` is the landmark slot index (>= 0) for FUSED and NEW returns, else -1.

Nothing here depends on jax or on the library under test; only numpy and the standard library.
Run ``python tests/reference_loops.py`` for a self-check on the Fig. 1 timeline.
"""

import math

import numpy as np

NONE, FUSED, NEW, REJECTED, MAP_FULL, INVALID = 0, 1, 2, 3, 4, 5


def _rule_enabled(params, index):
    """Whether rule ``index + 1`` is enabled (all rules enabled when ``rules`` is absent)."""
    rules = params.get("rules", (True,) * 5)
    return bool(rules[index])


def detect_reference(
    t, xy, kind, slot, first_t, first_xy, params, anchor="first", buffer=8, n_max=None
):
    """Run the five-rule loop-closure detector over a whole run, step by step.

    Parameters
    ----------
    t : (T,) step times [s], increasing; the run starts at T0 = 0.
    xy : (T, 2) estimated vehicle position at each step.
    kind : (T, M) int association code of each return slot (see module docstring).
    slot : (T, M) int landmark slot for FUSED / NEW returns, else -1.
    first_t : (T, M) first-observation time of the return's landmark slot (used by "first").
    first_xy : (T, M, 2) vehicle position at that first observation (used by "first").
    params : dict with dt1, dt2, dt3, dist, dist_fraction, anchor_spacing (floats) and
        rules (5 bools; ``rules[j]`` enables rule j + 1; a disabled rule counts as satisfied).
    anchor : "first" (loop start = first observation of the landmark) or "nearest" (loop start
        = nearest old enough stored sighting of the slot).
    buffer : ring-buffer length per slot for anchor "nearest".
    n_max : optional number of landmark slots; a return with ``slot >= n_max`` is an error.

    Returns
    -------
    list of dicts, one per detection, in time order, with keys t, x, y (step time and vehicle
    position), slot, return_index, loop_start_t, loop_start_x, loop_start_y, deviation.

    For anchor "nearest", ties between equally distant stored entries are broken by the lowest
    ring-buffer position.
    """
    if anchor not in ("first", "nearest"):
        raise ValueError(f"unknown anchor {anchor!r}")
    t = np.asarray(t, dtype=np.float64)
    xy = np.asarray(xy, dtype=np.float64)
    kind = np.asarray(kind, dtype=np.int64)
    slot = np.asarray(slot, dtype=np.int64)
    first_t = np.asarray(first_t, dtype=np.float64)
    first_xy = np.asarray(first_xy, dtype=np.float64)
    n_steps, n_returns = kind.shape
    if n_max is not None and np.any(slot >= n_max):
        raise ValueError("a return refers to a slot >= n_max")

    dt1 = float(params["dt1"])
    dt2 = float(params["dt2"])
    dt3 = float(params["dt3"])
    dist = float(params["dist"])
    dist_fraction = float(params["dist_fraction"])
    anchor_spacing = float(params.get("anchor_spacing", 0.0))
    use = [_rule_enabled(params, j) for j in range(5)]

    last_loop_t = -math.inf
    travelled = 0.0
    prev_xy = None
    # anchor "nearest": per-slot ring buffer of (time, x, y) or None, write position, last store.
    ring = {}
    write_pos = {}
    last_stored_t = {}

    def reset_slot(j):
        ring[j] = [None] * buffer
        write_pos[j] = 0
        last_stored_t[j] = -math.inf

    detections = []
    for k in range(n_steps):
        tk = float(t[k])
        xk = float(xy[k, 0])
        yk = float(xy[k, 1])

        # (a) threshold from the path length up to step k - 1.
        threshold = dist + dist_fraction * travelled

        # (c) per-step rules.
        r1 = (tk >= dt1) or not use[0]
        r5 = (tk - last_loop_t >= dt3) or not use[4]

        best = None  # (deviation, return index, anchor time, anchor x, anchor y)
        for i in range(n_returns):
            j = int(slot[k, i])
            if j < 0:
                continue
            # (b) anchor of this return.
            if anchor == "first":
                a_t = float(first_t[k, i])
                a_x = float(first_xy[k, i, 0])
                a_y = float(first_xy[k, i, 1])
                deviation = math.hypot(xk - a_x, yk - a_y)
                rule2_ok = tk - a_t >= dt2
            else:
                if j not in ring:
                    reset_slot(j)
                found = None
                for entry in ring[j]:
                    if entry is None:
                        continue
                    e_t, e_x, e_y = entry
                    if use[1] and not (tk - e_t >= dt2):
                        continue
                    d = math.hypot(xk - e_x, yk - e_y)
                    if found is None or d < found[0]:
                        found = (d, e_t, e_x, e_y)
                if found is None:
                    continue  # no old enough stored sighting: the return cannot qualify
                deviation, a_t, a_x, a_y = found
                rule2_ok = True
            # (c) per-return rules.
            r2 = rule2_ok or not use[1]
            r3 = (int(kind[k, i]) == FUSED) or not use[2]
            r4 = (deviation <= threshold) or not use[3]
            if r1 and r2 and r3 and r4 and r5:
                if best is None or deviation < best[0]:
                    best = (deviation, i, a_t, a_x, a_y)

        # (d) at most one detection per step.
        if best is not None:
            deviation, i, a_t, a_x, a_y = best
            detections.append(
                {
                    "t": tk,
                    "x": xk,
                    "y": yk,
                    "slot": int(slot[k, i]),
                    "return_index": int(i),
                    "loop_start_t": a_t,
                    "loop_start_x": a_x,
                    "loop_start_y": a_y,
                    "deviation": deviation,
                }
            )
            last_loop_t = tk

        # (e) path length.
        if prev_xy is not None:
            travelled += math.hypot(xk - prev_xy[0], yk - prev_xy[1])
        prev_xy = (xk, yk)

        # (f) ring-buffer update for anchor "nearest".
        if anchor == "nearest":
            for i in range(n_returns):
                j = int(slot[k, i])
                if int(kind[k, i]) == NEW and j >= 0:
                    reset_slot(j)
            # Every write of this step sees the state as it was before this step's writes.
            snap_pos = dict(write_pos)
            snap_last = dict(last_stored_t)
            for i in range(n_returns):
                j = int(slot[k, i])
                if j < 0 or int(kind[k, i]) not in (FUSED, NEW):
                    continue
                if j not in ring:
                    reset_slot(j)
                    snap_pos[j] = write_pos[j]
                    snap_last[j] = last_stored_t[j]
                if tk - snap_last[j] >= anchor_spacing:
                    pos = snap_pos[j]
                    ring[j][pos] = (tk, xk, yk)
                    write_pos[j] = (pos + 1) % buffer
                    last_stored_t[j] = tk
    return detections


def score_reference(detection_times, events, tol):
    """Score detection times against ground-truth loop events.

    Each detection belongs to the earliest event (in list order) whose window
    ``[start - tol, end + tol]`` contains it.  An event with at least one detection is a true
    positive; every other detection (duplicates, detections outside every window) is a false
    positive; an event without a detection is a false negative.

    Returns a dict with tp, fp, fn (ints) and precision, recall, f1 (floats); precision is 1.0
    with no detections, recall 1.0 with no events, f1 = 2 tp / (detections + events) and 1.0
    when both are empty.
    """
    events = [(float(s), float(e)) for s, e in events]
    tol = float(tol)
    hit = [False] * len(events)
    n_det = 0
    for td in detection_times:
        n_det += 1
        td = float(td)
        for e, (start, end) in enumerate(events):
            if start - tol <= td <= end + tol:
                hit[e] = True
                break
    tp = sum(hit)
    fp = n_det - tp
    fn = len(events) - tp
    precision = tp / n_det if n_det else 1.0
    recall = tp / len(events) if events else 1.0
    denom = n_det + len(events)
    f1 = 2.0 * tp / denom if denom else 1.0
    return {
        "tp": int(tp),
        "fp": int(fp),
        "fn": int(fn),
        "precision": float(precision),
        "recall": float(recall),
        "f1": float(f1),
    }


def _square_lap(s, side):
    """Position at arc length ``s`` on the square (0,0)->(side,0)->(side,side)->(0,side)."""
    s = s % (4.0 * side)
    if s < side:
        return (s, 0.0)
    if s < 2.0 * side:
        return (side, s - side)
    if s < 3.0 * side:
        return (3.0 * side - s, side)
    return (0.0, 4.0 * side - s)


def fig1_timeline():
    """Timeline reproducing the walk-through of the paper's Fig. 1 (anchor "first").

    The vehicle drives laps of a 10 m square at 1 m/s (dt = 1 s, one return slot per step),
    starting at A = (0, 0) at t = 0 and heading east along y = 0.  Rules: dt1 = 20 s,
    dt2 = 15 s, dt3 = 10 s, absolute Dist = 3 m (dist_fraction = 0).

    * A  t=0   (0, 0)   start, no return.
    * B  t=4   (4, 0)   landmark L1 (slot 0) first observed (NEW).
    * C  t=5   (5, 0)   landmark L2 (slot 1) first observed (NEW).
    *    t=6   (6, 0)   L2 re-observed early: rules 1 and 2 fail.
    * D  t=38  (0, 2)   L2 re-observed, time rules hold, D_CD = sqrt(29) > Dist: no loop.
    *    t=42  (2, 0)   a rejected return (kind 3, no slot): nothing.
    * E  t=43  (3, 0)   L2 re-observed, D_CE = 2 <= Dist: first loop.
    * F  t=45  (5, 0)   L2 re-observed, D_CF = 0, but only 2 s after E: rule 5 fails.
    * G  t=46  (6, 0)   L1 re-observed, D_BG = 2, 3 s after E: rule 5 fails.
    * H  t=58  (10, 8)  L1 re-observed after dt3, but D_BH = 10 > Dist: no loop.
    * I  t=84  (4, 0)   L1 re-observed on the third lap, D_BI = 0: second loop.

    Returns a dict with t, xy, kind, slot, first_t, first_xy, params, expected (the list of
    expected detection times [t_E, t_I]) and points (time of each point A..I).
    """
    side = 10.0
    n_steps = 86
    t = np.arange(n_steps, dtype=np.float64)
    xy = np.array([_square_lap(float(tk), side) for tk in t], dtype=np.float64)
    kind = np.zeros((n_steps, 1), dtype=np.int64)
    slot = np.full((n_steps, 1), -1, dtype=np.int64)
    first_t = np.full((n_steps, 1), np.nan, dtype=np.float64)
    first_xy = np.full((n_steps, 1, 2), np.nan, dtype=np.float64)

    points = {"A": 0, "B": 4, "C": 5, "D": 38, "E": 43, "F": 45, "G": 46, "H": 58, "I": 84}
    first_seen = {0: points["B"], 1: points["C"]}  # L1 -> slot 0 at B, L2 -> slot 1 at C

    def observe(k, j, code):
        kind[k, 0] = code
        slot[k, 0] = j
        k0 = first_seen[j]
        first_t[k, 0] = t[k0]
        first_xy[k, 0] = xy[k0]

    observe(points["B"], 0, NEW)
    observe(points["C"], 1, NEW)
    observe(6, 1, FUSED)
    observe(points["D"], 1, FUSED)
    kind[42, 0] = REJECTED
    observe(points["E"], 1, FUSED)
    observe(points["F"], 1, FUSED)
    observe(points["G"], 0, FUSED)
    observe(points["H"], 0, FUSED)
    observe(points["I"], 0, FUSED)

    params = {
        "dt1": 20.0,
        "dt2": 15.0,
        "dt3": 10.0,
        "dist": 3.0,
        "dist_fraction": 0.0,
        "anchor_spacing": 1.0,
        "rules": (True, True, True, True, True),
    }
    return {
        "t": t,
        "xy": xy,
        "kind": kind,
        "slot": slot,
        "first_t": first_t,
        "first_xy": first_xy,
        "params": params,
        "expected": [float(points["E"]), float(points["I"])],
        "points": {name: float(tk) for name, tk in points.items()},
    }


if __name__ == "__main__":
    tl = fig1_timeline()
    dets = detect_reference(
        tl["t"],
        tl["xy"],
        tl["kind"],
        tl["slot"],
        tl["first_t"],
        tl["first_xy"],
        tl["params"],
        anchor="first",
    )
    times = [d["t"] for d in dets]
    assert times == tl["expected"], times
    assert [d["slot"] for d in dets] == [1, 0], dets
    assert dets[0]["loop_start_t"] == tl["points"]["C"], dets
    assert dets[1]["loop_start_t"] == tl["points"]["B"], dets
    assert math.isclose(dets[0]["deviation"], 2.0) and dets[1]["deviation"] == 0.0, dets
    score = score_reference(times, [(43.0, 45.0), (84.0, 84.0)], tol=1.0)
    assert score == {"tp": 2, "fp": 0, "fn": 0, "precision": 1.0, "recall": 1.0, "f1": 1.0}
    print("fig1 detections:", times, "ok")
