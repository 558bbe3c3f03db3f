"""Run configuration: JSON with documented defaults; unknown keys are errors.

Every setting, its default and its unit (SI, radians; process sigmas per sqrt(second)); the
values live in :mod:`jaxslam.defaults`, which the library's defaults read too:

.. code-block:: json

    {
      "noise": {"q_xy": [0.01, 0.01], "q_phi": 0.001, "q_v": [0.005, 0.005],
                "r_range": 0.5, "r_bearing": 0.01745, "r_heading": 0.01745,
                "r_vel": [0.02, 0.02]},
      "association": {"method": "icnn", "gate_prob": 0.99, "new_landmark_prob": 0.9999,
                      "max_nodes": 1000, "tentative_window": 15.0,
                      "nav_gate_prob": 1.0, "nav_gate_streak": 5},
      "detector": {"dt1": 60.0, "dt2": 120.0, "dt3": 300.0, "dist": 0.0,
                   "dist_fraction": 0.005, "anchor": "nearest", "anchor_spacing": 5.0,
                   "buffer": 8, "tol": 15.0},
      "filter": {"n_max": 256, "m_max": null, "dt": null, "dtype": "float64",
                 "initial_std": [0.1, 0.1, 0.01745, 0.05, 0.05], "jacobians": "standard"},
      "sim": {... any field of jaxslam.sim.SimConfig ...}
    }

``m_max: null`` takes the largest number of returns in any grid step; ``dt: null`` the median
IMU period of each log. ``nav_gate_prob`` is the compass/DVL outlier gate (a reading whose
own NIS exceeds the chi-square quantile of this probability is skipped; 1 switches it off);
``nav_gate_streak`` readings of a sensor rejected in a row let its next one through;
``jacobians`` is ``"standard"`` (EKF) or ``"fej"`` (first-estimates Jacobians). The noise
section also takes the descriptive names that ``jaxslam fit-noise`` writes
(:data:`NOISE_ALIASES`: ``compass_std``, ``dvl_std``, ``range_std``, ``bearing_std``,
``position_process_std``, ``heading_process_std``, ``velocity_process_std``; a scalar sets
both components) and an informational ``standard_errors`` object. A ``"comment"`` (a string
or an object) is accepted and ignored at the top level and in every section, e.g.
``{"comment": "tuned for St Pere", "noise": {"comment": {"by": "fit-noise"}, ...}}``; an
unknown key is an error that lists the accepted names (both names of each noise setting).

Limits (anything else is a :class:`ConfigError`): noise sigmas lie in [1e-9, 1e3] and
``initial_std`` entries are 0 or in that range (outside it squares underflow or the
covariance overflows); ``filter.dt`` is at most 3600 s; ``n_max`` <= 16384, ``m_max`` <= 1024,
``detector.buffer`` <= 1024, other integers < 2**31; a gate probability below 1 must not round
to 1 (or 0) in ``filter.dtype`` (in float32, 0.99999999 is 1). ``max_nodes`` and
``nav_gate_streak`` reach the filter as static arguments (:func:`static_settings`), the rest of
``noise`` and ``association`` as traced floats (:func:`filter_params`). ``jaxslam run`` and
``montecarlo`` also refuse, before compiling, an ``n_max`` whose estimated memory exceeds the
machine's (:mod:`jaxslam.memory`).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
from functools import partial
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from jaxslam import defaults as _defaults
from jaxslam.association import METHODS
from jaxslam.ekf import JACOBIANS, FilterParams, NoiseParams
from jaxslam.loop_closure import ANCHORS, DetectorParams
from jaxslam.sim import SimConfig

_DEG = math.radians(1.0)

# One set of defaults, shared with the library (jaxslam.defaults): default_params(),
# default_detector() and the keywords of run_filter / loop_closure.detect read the same values.
DEFAULTS: dict[str, dict[str, Any]] = {
    "noise": copy.deepcopy(_defaults.NOISE),
    "association": copy.deepcopy(_defaults.ASSOCIATION),
    "detector": copy.deepcopy(_defaults.DETECTOR),
    "filter": copy.deepcopy(_defaults.FILTER),
    "sim": {f.name: f.default for f in dataclasses.fields(SimConfig)},
}

HELP = {
    "noise": "noise standard deviations (process per sqrt(s))",
    "association": (
        f"method one of {METHODS}; chi-square gate probabilities (2 dof); max_nodes: JCBB "
        "work bound per step; tentative_window [s]: drop landmarks not re-observed (0: off); "
        "nav_gate_prob: compass/DVL outlier gate (1: off)"
    ),
    "detector": (
        "loop-closure rules (jaxslam.loop_closure): dt1, dt2, dt3 [s]; deviation threshold "
        "dist [m] + dist_fraction * distance travelled; anchor 'first' (the paper) or "
        "'nearest'; anchor_spacing [s] and buffer (entries per landmark) of 'nearest'; tol [s] "
        "of the event scoring"
    ),
    "filter": (
        "capacities (n_max landmarks, m_max returns per step), grid dt [s], dtype, "
        "jacobians 'standard' or 'fej' (first estimates)"
    ),
    "sim": "simulator settings (jaxslam.sim.SimConfig)",
}


# Descriptive names accepted in the noise section (what `jaxslam fit-noise` writes); a scalar
# for a two-component setting applies to both components.
NOISE_ALIASES = {
    "position_process_std": "q_xy",
    "heading_process_std": "q_phi",
    "velocity_process_std": "q_v",
    "range_std": "r_range",
    "bearing_std": "r_bearing",
    "compass_std": "r_heading",
    "dvl_std": "r_vel",
}


# A key accepted at the top level and in every section, ignored: a string or an object (a
# tuned config's rationale, say).
COMMENT = "comment"


class ConfigError(ValueError):
    """A one-line problem with a configuration file (whitespace runs, newlines included, are
    collapsed to one space, so a key or value with a newline cannot break the line)."""

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))


_NULLABLE_INTEGERS = {"filter.m_max"}
_MAX_INT = 2**31 - 1  # integer settings become int32 (or shapes) in the filter
# Upper bounds of the settings that size arrays: larger values cannot be allocated (the
# covariance has (5 + 2 n_max)**2 entries) or run for hours per step, so they are errors.
MAX_N_MAX = 16384
_LIMITS = {"filter.n_max": MAX_N_MAX, "filter.m_max": 1024, "detector.buffer": 1024}
# Noise standard deviations and initial_std must lie in [_MIN_STD, _MAX_STD] (initial_std
# may also be 0): outside it, squares underflow to 0 or overflow the covariance.
_MIN_STD, _MAX_STD = 1e-9, 1e3
# filter.dt at most this [s] (sigma**2 * dt must stay finite).
_MAX_DT = 3600.0


def _show(value: Any) -> str:
    """A JSON value for an error message, shortened."""
    text = json.dumps(value)
    return text if len(text) <= 60 else text[:56] + " ..."


def _check_value(where: str, key: str, value: Any, default: Any) -> Any:
    name = f"{where}: '{key}'"
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{name} must be true or false, got {_show(value)}")
        return value
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"{name} must be a string, got {_show(value)}")
        return value
    if isinstance(default, list):
        if not (
            isinstance(value, list)
            and len(value) == len(default)
            and all(_is_number(v) for v in value)
        ):
            raise ConfigError(
                f"{name} must be a list of {len(default)} numbers, got {_show(value)}"
            )
        return [float(v) for v in value]
    if value is None:
        if default is None:
            return None
        raise ConfigError(f"{name} must be a number, got null")
    if not _is_number(value):
        raise ConfigError(f"{name} must be a number, got {_show(value)}")
    if isinstance(default, int) or key in _NULLABLE_INTEGERS:
        if not float(value).is_integer():
            raise ConfigError(f"{name} must be an integer, got {_show(value)}")
        limit = _LIMITS.get(key, _MAX_INT)
        if abs(value) > limit:
            raise ConfigError(f"{name} must be at most {limit}, got {_show(value)}")
        return int(value)
    return float(value)


def _is_number(v: Any) -> bool:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:  # an integer too large for a float
        return False


def merge(user: dict, where: str = "config") -> dict:
    """Defaults updated with ``user``; raises ConfigError on unknown keys or bad values."""
    if not isinstance(user, dict):
        raise ConfigError(f"{where}: the top level must be a JSON object")
    cfg = copy.deepcopy(DEFAULTS)
    for section, values in _without_comment(user, where, "").items():
        if section not in cfg:
            raise ConfigError(
                f"{where}: unknown section '{section}' (known: {', '.join(DEFAULTS)}, {COMMENT})"
            )
        if not isinstance(values, dict):
            raise ConfigError(f"{where}: section '{section}' must be an object")
        values = _without_comment(values, where, f"{section}.")
        if section == "noise":
            values = _noise_aliases(values, where)
        for key, value in values.items():
            if key not in cfg[section]:
                raise ConfigError(
                    f"{where}: unknown key '{section}.{key}' (known: {_known_keys(section)})"
                )
            cfg[section][key] = _check_value(
                where, f"{section}.{key}", value, DEFAULTS[section][key]
            )
    _validate(cfg, where)
    return cfg


def _without_comment(values: dict, where: str, prefix: str) -> dict:
    """``values`` without its ``comment`` (a string or an object, free text for people)."""
    if COMMENT not in values:
        return values
    if not isinstance(values[COMMENT], str | dict):
        raise ConfigError(
            f"{where}: '{prefix}{COMMENT}' must be a string or an object, "
            f"got {_show(values[COMMENT])}"
        )
    return {k: v for k, v in values.items() if k != COMMENT}


def _known_keys(section: str) -> str:
    """The keys a section accepts, for an error message (the noise section's descriptive
    aliases beside the names they stand for)."""
    if section != "noise":
        return ", ".join([*DEFAULTS[section], COMMENT])
    long = {v: k for k, v in NOISE_ALIASES.items()}
    names = [f"{k} or {long[k]}" if k in long else k for k in DEFAULTS["noise"]]
    return ", ".join([*names, "standard_errors", COMMENT])


def _noise_aliases(values: dict, where: str) -> dict:
    """The noise section with descriptive names mapped to the filter's; ``standard_errors``
    (informational, written by fit-noise) is checked and dropped."""
    out = {}
    for key, value in values.items():
        if key == "standard_errors":
            if not isinstance(value, dict) or not all(
                k in NOISE_ALIASES and (v is None or (_is_number(v) and v >= 0))
                for k, v in value.items()
            ):
                raise ConfigError(
                    f"{where}: 'noise.standard_errors' must map names of "
                    f"{', '.join(NOISE_ALIASES)} to non-negative numbers or null"
                )
            continue
        name = NOISE_ALIASES.get(key, key)
        if name in out:
            raise ConfigError(f"{where}: 'noise.{key}' sets '{name}' a second time")
        if key in NOISE_ALIASES and isinstance(DEFAULTS["noise"][name], list) and _is_number(value):
            value = [value] * len(DEFAULTS["noise"][name])
        out[name] = value
    return out


def _validate(cfg: dict, where: str) -> None:
    for key, v in cfg["noise"].items():
        if any(x <= 0 for x in (v if isinstance(v, list) else [v])):
            raise ConfigError(f"{where}: 'noise.{key}' must be positive, got {v!r}")
        if any(not _MIN_STD <= x <= _MAX_STD for x in (v if isinstance(v, list) else [v])):
            raise ConfigError(
                f"{where}: 'noise.{key}' must lie in [{_MIN_STD:g}, {_MAX_STD:g}], got {v!r}"
            )
    a = cfg["association"]
    if a["method"] not in METHODS:
        raise ConfigError(f"{where}: 'association.method' must be one of {METHODS}")
    for key in ("gate_prob", "new_landmark_prob"):
        if not 0 < a[key] < 1:
            raise ConfigError(f"{where}: 'association.{key}' must lie in (0, 1)")
    if a["new_landmark_prob"] < a["gate_prob"]:
        raise ConfigError(f"{where}: 'association.new_landmark_prob' must be >= 'gate_prob'")
    if a["max_nodes"] < 1:
        raise ConfigError(f"{where}: 'association.max_nodes' must be at least 1")
    if a["tentative_window"] < 0:
        raise ConfigError(f"{where}: 'association.tentative_window' must be >= 0 (0: off)")
    if not 0 < a["nav_gate_prob"] <= 1:
        raise ConfigError(f"{where}: 'association.nav_gate_prob' must lie in (0, 1] (1: off)")
    if a["nav_gate_streak"] < 0:
        raise ConfigError(f"{where}: 'association.nav_gate_streak' must be >= 0")
    d = cfg["detector"]
    for key in ("dt1", "dt2", "dt3", "dist", "dist_fraction", "tol"):
        if d[key] < 0:
            raise ConfigError(f"{where}: 'detector.{key}' must be >= 0, got {d[key]!r}")
    if d["anchor"] not in ANCHORS:
        raise ConfigError(f"{where}: 'detector.anchor' must be one of {ANCHORS}")
    if d["anchor_spacing"] <= 0 or d["buffer"] < 1:
        raise ConfigError(
            f"{where}: 'detector.anchor_spacing' must be positive and 'detector.buffer' >= 1"
        )
    f = cfg["filter"]
    if f["n_max"] < 1:
        raise ConfigError(f"{where}: 'filter.n_max' must be at least 1")
    if f["m_max"] is not None and f["m_max"] < 1:
        raise ConfigError(f"{where}: 'filter.m_max' must be at least 1 or null")
    if f["dt"] is not None and not 0 < f["dt"] <= _MAX_DT:
        raise ConfigError(f"{where}: 'filter.dt' must be positive (at most {_MAX_DT:g} s) or null")
    if f["dtype"] not in ("float32", "float64"):
        raise ConfigError(f"{where}: 'filter.dtype' must be 'float32' or 'float64'")
    _check_probabilities_in_dtype(a, f["dtype"], where)
    if f["jacobians"] not in JACOBIANS:
        raise ConfigError(f"{where}: 'filter.jacobians' must be one of {JACOBIANS}")
    if any(x < 0 for x in f["initial_std"]):
        raise ConfigError(f"{where}: 'filter.initial_std' must be non-negative")
    if any(x != 0 and not _MIN_STD <= x <= _MAX_STD for x in f["initial_std"]):
        raise ConfigError(
            f"{where}: 'filter.initial_std' entries must be 0 or lie in "
            f"[{_MIN_STD:g}, {_MAX_STD:g}], got {f['initial_std']!r}"
        )
    try:
        SimConfig(**cfg["sim"])
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: 'sim': {e}") from None


def _check_probabilities_in_dtype(a: dict, dtype: str, where: str) -> None:
    """The gate probabilities must survive the cast to the filter's dtype: in float32,
    0.99999999 is 1.0 (every return is then rejected, or the nav gate silently off)."""
    for key in ("gate_prob", "new_landmark_prob", "nav_gate_prob"):
        v = a[key]
        r = float(np.asarray(v, dtype))
        if 0 < v < 1 and r in (0.0, 1.0):
            edge = np.nextafter(np.asarray(r, dtype), np.asarray(0.5, dtype))
            raise ConfigError(
                f"{where}: 'association.{key}' = {v!r} rounds to {r:g} in {dtype} (filter.dtype): "
                f"use a value {'at most' if r else 'at least'} {float(edge)!r}, or float64"
            )


def load(path: str | Path | None) -> dict:
    """Read and validate a JSON config file (``None``: the defaults)."""
    if path is None:
        return merge({})
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: file not found") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{p}: not UTF-8 text") from None
    except IsADirectoryError:
        raise ConfigError(f"{p}: is a directory, not a JSON file") from None
    except OSError as e:
        raise ConfigError(f"{p}: cannot read: {e.strerror}") from None
    try:
        user = json.loads(text)
    except json.JSONDecodeError as e:
        raise ConfigError(f"{p}: row {e.lineno}: invalid JSON: {e.msg}") from None
    except RecursionError:
        raise ConfigError(f"{p}: invalid JSON: nested too deeply") from None
    except ValueError as e:  # e.g. an integer literal with more than 4300 digits
        raise ConfigError(f"{p}: invalid JSON: {e}") from None
    return merge(user, str(p))


def filter_params(cfg: dict, dtype=None) -> FilterParams:
    """Traced parameters (noise, gates; floats only) from a merged config; the integer
    settings are :func:`static_settings`."""
    dtype = dtype or cfg["filter"]["dtype"]
    n = cfg["noise"]

    def f(v):
        return jnp.asarray(v, dtype)

    noise = NoiseParams(
        q_xy=f(n["q_xy"]),
        q_phi=f(n["q_phi"]),
        q_v=f(n["q_v"]),
        r_range=f(n["r_range"]),
        r_bearing=f(n["r_bearing"]),
        r_heading=f(n["r_heading"]),
        r_vel=f(n["r_vel"]),
    )
    a = cfg["association"]
    return FilterParams(
        noise,
        gate_prob=f(a["gate_prob"]),
        new_landmark_prob=f(a["new_landmark_prob"]),
        tentative_window=f(a["tentative_window"]),
        nav_gate_prob=f(a["nav_gate_prob"]),
    )


def static_settings(cfg: dict) -> dict[str, int]:
    """The filter's static (integer) settings from a merged config, as keyword arguments of
    :func:`jaxslam.ekf.run_filter`, ``step`` and ``gated_step``: ``max_nodes`` and
    ``nav_gate_streak`` (the ``association`` section). :func:`filter_params` holds the traced,
    floating ones."""
    a = cfg["association"]
    return {"max_nodes": int(a["max_nodes"]), "nav_gate_streak": int(a["nav_gate_streak"])}


def detector_params(cfg: dict, dtype=None) -> DetectorParams:
    """Traced loop-detector thresholds from a merged config (anchor and buffer are static:
    ``cfg['detector']['anchor']``, ``cfg['detector']['buffer']``)."""
    dtype = dtype or cfg["filter"]["dtype"]
    d = cfg["detector"]
    f = partial(jnp.asarray, dtype=dtype)
    return DetectorParams(
        dt1=f(d["dt1"]),
        dt2=f(d["dt2"]),
        dt3=f(d["dt3"]),
        dist=f(d["dist"]),
        dist_fraction=f(d["dist_fraction"]),
        anchor_spacing=f(d["anchor_spacing"]),
        rules=jnp.ones(5, bool),
    )


def sim_config(cfg: dict, **overrides) -> SimConfig:
    return SimConfig(**{**cfg["sim"], **overrides})


def dumps(cfg: dict) -> str:
    return json.dumps(cfg, indent=2)
