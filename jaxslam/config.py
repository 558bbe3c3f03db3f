"""Run configuration: JSON with documented defaults, parsed once at the edge into a typed,
frozen :class:`Config`; unknown keys are errors.

Every setting, its default and its unit (SI, radians; process sigmas per sqrt(second)); the
values live in :mod:`jaxslam.defaults`, which the library's defaults read too:

.. code-block:: json

    {
      "noise": {"position_process_std": [0.01, 0.01], "heading_process_std": 0.001,
                "velocity_process_std": [0.005, 0.005], "range_std": 0.5,
                "bearing_std": 0.01745, "compass_std": 0.01745, "dvl_std": [0.02, 0.02],
                "gyro_bias_std": 0.005, "gyro_bias_walk": 0.0001,
                "compass_bias_std": 0.08727, "compass_bias_walk": 0.0005,
                "dvl_scale_std": 0.02, "dvl_scale_walk": 1e-05,
                "dvl_misalignment_std": 0.03491,
                "sonar_model": "gaussian", "sonar_dof": 4.0, "heading_turn_std": 0.0},
      "model": {"compass_bias": false, "dvl_scale": false, "gyro_bias": false,
                "dvl_misalignment": false},
      "association": {"method": "icnn", "gate_prob": 0.99, "new_landmark_prob": 0.9999,
                      "max_nodes": 1000, "tentative_window": 15.0,
                      "nav_gate_prob": 1.0, "nav_gate_streak": 5,
                      "exclusive_returns": false},
      "detector": {"dt1": 60.0, "dt2": 120.0, "dt3": 300.0, "dist": 0.0,
                   "dist_fraction": 0.005, "anchor": "nearest", "anchor_spacing": 5.0,
                   "buffer": 8, "tol": 15.0},
      "filter": {"n_max": 256, "m_max": null, "dt": null, "dtype": "float64",
                 "initial_std": [0.1, 0.1, 0.01745, 0.05, 0.05], "jacobians": "standard"},
      "sim": {... any field of jaxslam.sim.SimConfig ...}
    }

``m_max: null`` takes the largest number of returns in any grid step; ``dt: null`` the median
IMU period of each log. "Gate" means one thing: a chi-square test on innovations.
``gate_prob`` is the sonar association gate, ``nav_gate_prob`` the compass/DVL outlier gate
(a reading whose own NIS exceeds the chi-square quantile of this probability is skipped; 1
switches it off); ``nav_gate_streak`` readings of a sensor rejected in a row let its next one
through; ``jacobians`` is ``"standard"`` (EKF) or ``"fej"`` (first-estimates Jacobians).

``model`` switches the bias states of the navigation state on (:class:`jaxslam.NavModel`; all
off: the paper's model, bit for bit); the noise section's ``*_bias_std``, ``dvl_scale_std``
and ``dvl_misalignment_std`` are their initial standard deviations ([rad/s], [rad], [1],
[rad]), the ``*_walk`` settings their random-walk densities ([rad/s/sqrt(s)],
[rad/sqrt(s)], [1/sqrt(s)]; 0: a constant), read only where the state is on
(``docs/model.md``).

``noise.sonar_model`` is ``"gaussian"`` (the paper's eq. 3) or ``"student_t"``: heavy-tailed
returns of ``sonar_dof`` degrees of freedom, ``range_std`` and ``bearing_std`` then the t's
scale (its robust sigma), each return weighted in the update and the gates at the t's
quantiles (``docs/model.md``). ``noise.heading_turn_std`` [rad/sqrt(rad)] adds heading noise
that grows with the angle turned (odometry slip in turns; 0: off, the paper's model).

One name per noise number: the long names above (what ``jaxslam fit-noise`` writes; a scalar
sets both components of a two-component setting). The filter's short names (``q_xy``,
``q_phi``, ``q_v``, ``r_range``, ``r_bearing``, ``r_heading``, ``r_vel``; :data:`NOISE_ALIASES`)
are still accepted, each with a one-line :class:`DeprecatedKeyWarning` naming the new key.
The noise section also takes an informational ``standard_errors`` object. A ``"comment"`` (a
string or an object) is accepted and ignored at the top level and in every section, e.g.
``{"comment": "tuned for St Pere", "noise": {"comment": {"by": "fit-noise"}, ...}}``; an
unknown key is an error that lists the accepted names.

Limits (anything else is a :class:`ConfigError`): noise sigmas lie in [1e-9, 1e3] (a bias
random walk may also be 0) and
``initial_std`` entries are 0 or in that range (outside it squares underflow or the
covariance overflows); ``filter.dt`` is at most 3600 s; ``n_max`` <= 16384, ``m_max`` <= 1024,
``detector.buffer`` <= 1024, other integers < 2**31; a gate probability below 1 must not round
to 1 (or 0) in ``filter.dtype`` (in float32, 0.99999999 is 1). What changes the compiled
program reaches the filter as one static :class:`jaxslam.contracts.FilterOptions`
(:meth:`Config.options`), the rest of ``noise`` and ``association`` as traced floats
(:meth:`Config.filter_params`). ``jaxslam run`` and ``montecarlo`` also refuse, before
compiling, an ``n_max`` whose estimated memory exceeds the machine's (:mod:`jaxslam.memory`).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import warnings
from functools import partial
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from jaxslam import defaults as _defaults
from jaxslam.contracts import ANCHORS, JACOBIANS, SONAR_MODELS, FilterOptions, NavModel
from jaxslam.contracts import ASSOCIATION_METHODS as METHODS
from jaxslam.ekf import FilterParams, NoiseParams
from jaxslam.loop_closure import DetectorParams
from jaxslam.sim import SimConfig

_DEG = math.radians(1.0)

# The noise settings by the names users read (canonical) and the filter's short names
# (NoiseParams fields; deprecated in a config file, accepted with a warning). A scalar for a
# two-component setting applies to both components.
NOISE_ALIASES = {
    "position_process_std": "q_xy",
    "heading_process_std": "q_phi",
    "velocity_process_std": "q_v",
    "range_std": "r_range",
    "bearing_std": "r_bearing",
    "compass_std": "r_heading",
    "dvl_std": "r_vel",
}
DEPRECATED_NOISE_KEYS = {short: long for long, short in NOISE_ALIASES.items()}
# The bias states' noise settings (jaxslam.defaults.BIAS_NOISE): one name, the NoiseParams
# field's, in the config and the filter.
BIAS_NOISE_KEYS = tuple(_defaults.BIAS_NOISE)
# ... of which the random-walk densities, which may be 0 (a constant state).
_WALKS = tuple(k for k in BIAS_NOISE_KEYS if k.endswith("_walk"))
# ... and the settings that may be 0: the walks and the heading noise from turns (off)
_MAY_BE_ZERO = (*_WALKS, *_defaults.MOTION)

# One set of defaults, shared with the library (jaxslam.defaults): default_params(),
# default_detector() and the keywords of run_filter / loop_closure.detect read the same values.
DEFAULTS: dict[str, dict[str, Any]] = {
    "noise": {
        **{long: copy.deepcopy(_defaults.NOISE[short]) for long, short in NOISE_ALIASES.items()},
        **copy.deepcopy(_defaults.BIAS_NOISE),
        **copy.deepcopy(_defaults.SONAR),
        **copy.deepcopy(_defaults.MOTION),
    },
    "model": copy.deepcopy(_defaults.MODEL),
    "association": copy.deepcopy(_defaults.ASSOCIATION),
    "detector": copy.deepcopy(_defaults.DETECTOR),
    "filter": copy.deepcopy(_defaults.FILTER),
    "sim": {f.name: f.default for f in dataclasses.fields(SimConfig)},
}

HELP = {
    "noise": (
        "noise standard deviations (process per sqrt(s)); the bias states' initial stds and "
        "random walks (read where 'model' enables the state); sonar_model 'gaussian' or "
        "'student_t' (heavy-tailed returns of sonar_dof degrees of freedom); heading_turn_std "
        "[rad/sqrt(rad)]: heading noise growing with the angle turned (0: off)"
    ),
    "model": (
        "bias states of the navigation state (true/false each): compass_bias, dvl_scale, "
        "gyro_bias, dvl_misalignment; all false: the paper's model"
    ),
    "association": (
        f"method one of {METHODS}; chi-square gate probabilities (2 dof); max_nodes: JCBB "
        "work bound per step; tentative_window [s]: drop landmarks not re-observed (0: off); "
        "nav_gate_prob: compass/DVL outlier gate (1: off); exclusive_returns: each landmark "
        "gives at most one return a step (a camera frame)"
    ),
    "detector": (
        "loop-closure rules (jaxslam.loop_closure): dt1, dt2, dt3 [s]; deviation threshold "
        "dist [m] + dist_fraction * distance travelled; anchor 'first' (the paper) or "
        "'nearest'; anchor_spacing [s] and buffer (entries per landmark) of 'nearest'; tol [s] "
        "of the event scoring"
    ),
    "filter": (
        "capacities (n_max landmarks: a ceiling, the run uses the smallest of 64, 96, 128, "
        "192, ... slots that holds the map; m_max returns per step), grid dt [s], dtype, "
        "jacobians 'standard' or 'fej' (first estimates)"
    ),
    "sim": "simulator settings (jaxslam.sim.SimConfig)",
}


# A key accepted at the top level and in every section, ignored: a string or an object (a
# tuned config's rationale, say).
COMMENT = "comment"


class DeprecatedKeyWarning(DeprecationWarning):
    """A config file used an old name of a setting (one line naming the new one). The command
    line prints it on stderr as ``jaxslam: warning: ...``."""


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
# noise.sonar_dof in this range (above it the Student-t is the Gaussian to many digits)
MIN_SONAR_DOF, MAX_SONAR_DOF = 0.5, 1e6
# filter.dt at most this [s] (sigma**2 * dt must stay finite).
_MAX_DT = 3600.0


def _show(value: Any) -> str:
    """A JSON value for an error message, shortened."""
    text = json.dumps(value)
    return text if len(text) <= 60 else text[:56] + " ..."


def _check_value(where: str, key: str, value: Any, default: Any) -> Any:
    """``value`` of the type of ``default`` (booleans, strings, lists of numbers, numbers)."""
    name = f"{where}: '{key}'"
    for kind, what in ((bool, "true or false"), (str, "a string")):
        if isinstance(default, kind):
            if not isinstance(value, kind):
                raise ConfigError(f"{name} must be {what}, got {_show(value)}")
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
        return _check_integer(name, key, value)
    return float(value)


def _check_integer(name: str, key: str, value: float) -> int:
    """An integral number within the key's limit."""
    if not float(value).is_integer():
        raise ConfigError(f"{name} must be an integer, got {_show(value)}")
    limit = _LIMITS.get(key, _MAX_INT)
    if abs(value) > limit:
        raise ConfigError(f"{name} must be at most {limit}, got {_show(value)}")
    return int(value)


def _is_number(v: Any) -> bool:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:  # an integer too large for a float
        return False


def merge(user: dict, where: str = "config", *, warn: bool = True) -> Config:
    """The :class:`Config` of ``user`` (a JSON object; defaults fill what it leaves out);
    raises ConfigError on unknown keys or bad values. A deprecated key is a
    :class:`DeprecatedKeyWarning` (once the whole config is valid), unless not ``warn``."""
    deprecated: list[str] = []
    cfg = _merge_dict(user, where, deprecated)
    if warn:
        for message in deprecated:
            warnings.warn(message, DeprecatedKeyWarning, stacklevel=2)
    return Config.from_dict(cfg)


parse = merge


def _merge_dict(user: dict, where: str, deprecated: list[str]) -> dict:
    """The validated JSON form of ``user`` (every section, defaults filled, long names)."""
    if not isinstance(user, dict):
        raise ConfigError(f"{where}: the top level must be a JSON object")
    cfg = copy.deepcopy(DEFAULTS)
    noise_spelled: dict[str, str] = {}
    for section, values in _without_comment(user, where, "").items():
        if section not in cfg:
            raise ConfigError(
                f"{where}: unknown section '{section}' (known: {', '.join(DEFAULTS)}, {COMMENT})"
            )
        if not isinstance(values, dict):
            raise ConfigError(f"{where}: section '{section}' must be an object")
        values = _without_comment(values, where, f"{section}.")
        spelled = {}  # the key as the user wrote it, for the messages
        if section == "noise":
            values, spelled = _noise_aliases(values, where, deprecated)
        for key, value in values.items():
            if key not in cfg[section]:
                raise ConfigError(
                    f"{where}: unknown key '{section}.{key}' (known: {_known_keys(section)})"
                )
            cfg[section][key] = _check_value(
                where, f"{section}.{spelled.get(key, key)}", value, DEFAULTS[section][key]
            )
        if section == "noise":
            noise_spelled = spelled
    _validate(cfg, where, noise_spelled)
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
    """The keys a section accepts, for an error message (the noise section's deprecated short
    names beside the long ones)."""
    if section != "noise":
        return ", ".join([*DEFAULTS[section], COMMENT])
    names = [
        f"{k} (or the deprecated {NOISE_ALIASES[k]})" if k in NOISE_ALIASES else k
        for k in DEFAULTS["noise"]
    ]
    return ", ".join([*names, "standard_errors", COMMENT])


def _noise_aliases(values: dict, where: str, deprecated: list[str]) -> tuple[dict, dict]:
    """The noise section with the deprecated short names mapped to the long ones (a message
    for each appended to ``deprecated``), and the user's spelling of each long name;
    ``standard_errors`` (informational, written by fit-noise) is checked and dropped."""
    out, spelled = {}, {}
    for key, value in values.items():
        if key == "standard_errors":
            if not isinstance(value, dict) or not all(
                k in DEFAULTS["noise"] and (v is None or (_is_number(v) and v >= 0))
                for k, v in value.items()
            ):
                raise ConfigError(
                    f"{where}: 'noise.standard_errors' must map names of "
                    f"{', '.join(DEFAULTS['noise'])} to non-negative numbers or null"
                )
            continue
        name = DEPRECATED_NOISE_KEYS.get(key, key)
        if name in out:
            raise ConfigError(f"{where}: 'noise.{key}' sets '{name}' a second time")
        if key in DEPRECATED_NOISE_KEYS:
            deprecated.append(
                f"{where}: 'noise.{key}' is deprecated: write 'noise.{name}' (the same value)"
            )
            spelled[name] = key
        elif (
            key in NOISE_ALIASES and isinstance(DEFAULTS["noise"][key], list) and _is_number(value)
        ):
            value = [value] * len(DEFAULTS["noise"][key])
        out[name] = value
    return out, spelled


def _validate(cfg: dict, where: str, spelled: dict) -> None:
    """Ranges and choices of every section (the types are checked on reading)."""
    _validate_noise(cfg["noise"], where, spelled)
    _validate_association(cfg["association"], where)
    _validate_detector(cfg["detector"], where)
    _validate_filter(cfg["filter"], where)
    _check_probabilities_in_dtype(cfg["association"], cfg["filter"]["dtype"], where)
    try:
        SimConfig(**cfg["sim"])
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: 'sim': {e}") from None


def _validate_noise(noise: dict, where: str, spelled: dict) -> None:
    if noise["sonar_model"] not in SONAR_MODELS:
        raise ConfigError(
            f"{where}: 'noise.sonar_model' must be one of {SONAR_MODELS}, "
            f"got {_show(noise['sonar_model'])}"
        )
    if not MIN_SONAR_DOF <= noise["sonar_dof"] <= MAX_SONAR_DOF:
        raise ConfigError(
            f"{where}: 'noise.sonar_dof' must lie in [{MIN_SONAR_DOF:g}, {MAX_SONAR_DOF:g}], "
            f"got {noise['sonar_dof']!r}"
        )
    for name, v in noise.items():
        if name in _defaults.SONAR:
            continue
        key = spelled.get(name, name)
        if name in _MAY_BE_ZERO and v == 0:
            continue  # a constant bias state, no heading noise from turns
        if name in _MAY_BE_ZERO and v < 0:
            raise ConfigError(f"{where}: 'noise.{key}' must be 0 or positive, got {v!r}")
        if any(x <= 0 for x in (v if isinstance(v, list) else [v])):
            raise ConfigError(f"{where}: 'noise.{key}' must be positive, got {v!r}")
        if any(not _MIN_STD <= x <= _MAX_STD for x in (v if isinstance(v, list) else [v])):
            raise ConfigError(
                f"{where}: 'noise.{key}' must lie in [{_MIN_STD:g}, {_MAX_STD:g}], got {v!r}"
            )


def _validate_association(a: dict, where: str) -> None:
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


def _validate_detector(d: dict, where: str) -> None:
    for key in ("dt1", "dt2", "dt3", "dist", "dist_fraction", "tol"):
        if d[key] < 0:
            raise ConfigError(f"{where}: 'detector.{key}' must be >= 0, got {d[key]!r}")
    if d["anchor"] not in ANCHORS:
        raise ConfigError(f"{where}: 'detector.anchor' must be one of {ANCHORS}")
    if d["anchor_spacing"] <= 0 or d["buffer"] < 1:
        raise ConfigError(
            f"{where}: 'detector.anchor_spacing' must be positive and 'detector.buffer' >= 1"
        )


def _validate_filter(f: dict, where: str) -> None:
    if f["n_max"] < 1:
        raise ConfigError(f"{where}: 'filter.n_max' must be at least 1")
    if f["m_max"] is not None and f["m_max"] < 1:
        raise ConfigError(f"{where}: 'filter.m_max' must be at least 1 or null")
    if f["dt"] is not None and not 0 < f["dt"] <= _MAX_DT:
        raise ConfigError(f"{where}: 'filter.dt' must be positive (at most {_MAX_DT:g} s) or null")
    if f["dtype"] not in ("float32", "float64"):
        raise ConfigError(f"{where}: 'filter.dtype' must be 'float32' or 'float64'")
    if f["jacobians"] not in JACOBIANS:
        raise ConfigError(f"{where}: 'filter.jacobians' must be one of {JACOBIANS}")
    if any(x < 0 for x in f["initial_std"]):
        raise ConfigError(f"{where}: 'filter.initial_std' must be non-negative")
    if any(x != 0 and not _MIN_STD <= x <= _MAX_STD for x in f["initial_std"]):
        raise ConfigError(
            f"{where}: 'filter.initial_std' entries must be 0 or lie in "
            f"[{_MIN_STD:g}, {_MAX_STD:g}], got {f['initial_std']!r}"
        )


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


def load(path: str | Path | None) -> Config:
    """Read and validate a JSON config file into a :class:`Config` (``None``: the defaults)."""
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


load_config = load


# ---------------------------------------------------------------------------------------------
# The typed config


def _frozen(value):
    return tuple(value) if isinstance(value, list) else value


def _json(value):
    return list(value) if isinstance(value, tuple) else value


class _Section:
    """A config section: a frozen dataclass whose fields are the section's keys."""

    @classmethod
    def from_dict(cls, values: dict):
        return cls(**{k: _frozen(v) for k, v in values.items()})

    def to_dict(self) -> dict:
        return {f.name: _json(getattr(self, f.name)) for f in dataclasses.fields(self)}


def _default(section: str, key: str):
    return dataclasses.field(default=_frozen(DEFAULTS[section][key]))


@dataclasses.dataclass(frozen=True)
class NoiseConfig(_Section):
    """Noise standard deviations (process sigmas per sqrt(s)), by their long names."""

    position_process_std: tuple[float, float] = _default("noise", "position_process_std")
    heading_process_std: float = _default("noise", "heading_process_std")
    velocity_process_std: tuple[float, float] = _default("noise", "velocity_process_std")
    range_std: float = _default("noise", "range_std")
    bearing_std: float = _default("noise", "bearing_std")
    compass_std: float = _default("noise", "compass_std")
    dvl_std: tuple[float, float] = _default("noise", "dvl_std")
    gyro_bias_std: float = _default("noise", "gyro_bias_std")  # [rad/s]
    gyro_bias_walk: float = _default("noise", "gyro_bias_walk")  # [rad/s / sqrt(s)]
    compass_bias_std: float = _default("noise", "compass_bias_std")  # [rad]
    compass_bias_walk: float = _default("noise", "compass_bias_walk")  # [rad / sqrt(s)]
    dvl_scale_std: float = _default("noise", "dvl_scale_std")  # [1]
    dvl_scale_walk: float = _default("noise", "dvl_scale_walk")  # [1 / sqrt(s)]
    dvl_misalignment_std: float = _default("noise", "dvl_misalignment_std")  # [rad]
    sonar_model: str = _default("noise", "sonar_model")  # "gaussian" | "student_t"
    sonar_dof: float = _default("noise", "sonar_dof")  # Student-t degrees of freedom
    heading_turn_std: float = _default("noise", "heading_turn_std")  # [rad / sqrt(rad)]


@dataclasses.dataclass(frozen=True)
class ModelConfig(_Section):
    """The ``model`` section: which bias states augment the navigation state."""

    compass_bias: bool = _default("model", "compass_bias")
    dvl_scale: bool = _default("model", "dvl_scale")
    gyro_bias: bool = _default("model", "gyro_bias")
    dvl_misalignment: bool = _default("model", "dvl_misalignment")

    def nav_model(self) -> NavModel:
        """The filter's :class:`jaxslam.contracts.NavModel` of this section."""
        return NavModel(**self.to_dict())


@dataclasses.dataclass(frozen=True)
class AssociationConfig(_Section):
    """The ``association`` section: data association and the gates' probabilities."""

    method: str = _default("association", "method")
    gate_prob: float = _default("association", "gate_prob")
    new_landmark_prob: float = _default("association", "new_landmark_prob")
    max_nodes: int = _default("association", "max_nodes")
    tentative_window: float = _default("association", "tentative_window")
    nav_gate_prob: float = _default("association", "nav_gate_prob")
    nav_gate_streak: int = _default("association", "nav_gate_streak")
    exclusive_returns: bool = _default("association", "exclusive_returns")


@dataclasses.dataclass(frozen=True)
class DetectorConfig(_Section):
    """The ``detector`` section: the five rules' thresholds and the anchors."""

    dt1: float = _default("detector", "dt1")
    dt2: float = _default("detector", "dt2")
    dt3: float = _default("detector", "dt3")
    dist: float = _default("detector", "dist")
    dist_fraction: float = _default("detector", "dist_fraction")
    anchor: str = _default("detector", "anchor")
    anchor_spacing: float = _default("detector", "anchor_spacing")
    buffer: int = _default("detector", "buffer")
    tol: float = _default("detector", "tol")


@dataclasses.dataclass(frozen=True)
class FilterConfig(_Section):
    """The ``filter`` section: capacities, grid step, dtype, initial sigmas, Jacobians."""

    n_max: int = _default("filter", "n_max")
    m_max: int | None = _default("filter", "m_max")
    dt: float | None = _default("filter", "dt")
    dtype: str = _default("filter", "dtype")
    initial_std: tuple[float, float, float, float, float] = _default("filter", "initial_std")
    jacobians: str = _default("filter", "jacobians")

    @property
    def itemsize(self) -> int:
        """Bytes per floating number of the filter's arrays."""
        return 8 if self.dtype == "float64" else 4


_SECTIONS = {
    "noise": NoiseConfig,
    "model": ModelConfig,
    "association": AssociationConfig,
    "detector": DetectorConfig,
    "filter": FilterConfig,
}


@dataclasses.dataclass(frozen=True)
class Config:
    """A validated run configuration (frozen, hashable), one typed section per JSON section;
    build it with :func:`load` / :func:`merge` (never directly from unchecked values)."""

    noise: NoiseConfig = NoiseConfig()
    model: ModelConfig = ModelConfig()
    association: AssociationConfig = AssociationConfig()
    detector: DetectorConfig = DetectorConfig()
    filter: FilterConfig = FilterConfig()
    sim: SimConfig = SimConfig()

    @classmethod
    def from_dict(cls, cfg: dict) -> Config:
        """From the validated JSON form (every section, long noise names)."""
        return cls(
            **{name: kind.from_dict(cfg[name]) for name, kind in _SECTIONS.items()},
            sim=SimConfig(**cfg["sim"]),
        )

    def to_dict(self) -> dict:
        """The JSON form (what report.json and the written configs hold; :func:`merge` of it
        gives this config back)."""
        out = {name: getattr(self, name).to_dict() for name in _SECTIONS}
        out["sim"] = {f.name: getattr(self.sim, f.name) for f in dataclasses.fields(SimConfig)}
        return out

    def dumps(self) -> str:
        """The config as JSON text (long names), as ``jaxslam`` writes it."""
        return json.dumps(self.to_dict(), indent=2)

    def updated(self, changes: dict, where: str = "config") -> Config:
        """This config with ``changes`` (a JSON object of sections) applied and validated."""
        cfg = self.to_dict()
        for section, values in changes.items():
            cfg.setdefault(section, {}).update(values)
        return merge(cfg, where)

    @property
    def dtype(self):
        """The filter's floating dtype (``jnp.float64`` or ``jnp.float32``)."""
        return jnp.float64 if self.filter.dtype == "float64" else jnp.float32

    def filter_params(self, dtype=None) -> FilterParams:
        """Traced parameters (noise, gate probabilities; floats only); what changes the
        compiled program is :meth:`options`."""
        dtype = dtype or self.filter.dtype

        def f(v):
            return jnp.asarray(v, dtype)

        n = self.noise
        noise = NoiseParams(
            **{short: f(getattr(n, long)) for long, short in NOISE_ALIASES.items()},
            **{name: f(getattr(n, name)) for name in BIAS_NOISE_KEYS},
            sonar_dof=f(n.sonar_dof),
            heading_turn_std=f(n.heading_turn_std),
        )
        a = self.association
        return FilterParams(
            noise,
            gate_prob=f(a.gate_prob),
            new_landmark_prob=f(a.new_landmark_prob),
            tentative_window=f(a.tentative_window),
            nav_gate_prob=f(a.nav_gate_prob),
        )

    def static_settings(self) -> dict[str, int]:
        """``max_nodes`` and ``nav_gate_streak`` as keyword arguments of
        :func:`jaxslam.ekf.run_filter`, ``step`` and ``gated_step``."""
        a = self.association
        return {"max_nodes": int(a.max_nodes), "nav_gate_streak": int(a.nav_gate_streak)}

    def options(self, **changes) -> FilterOptions:
        """The filter's static options (association method, Jacobians, JCBB bound, nav-gate
        streak, the detector's anchor and buffer, the bias states of ``model``); ``changes``
        override fields (e.g. ``loop_gate=True``)."""
        a, d = self.association, self.detector
        return FilterOptions(
            association=a.method,
            jacobians=self.filter.jacobians,
            max_nodes=int(a.max_nodes),
            nav_gate_streak=int(a.nav_gate_streak),
            anchor=d.anchor,
            buffer=int(d.buffer),
            exclusive_returns=a.exclusive_returns,
            model=self.model.nav_model(),
            sonar_model=self.noise.sonar_model,
        ).replace(**changes)

    def detector_params(self, dtype=None) -> DetectorParams:
        """Traced loop-detector thresholds (anchor and buffer are static: :meth:`options`)."""
        dtype = dtype or self.filter.dtype
        d = self.detector
        f = partial(jnp.asarray, dtype=dtype)
        return DetectorParams(
            dt1=f(d.dt1),
            dt2=f(d.dt2),
            dt3=f(d.dt3),
            dist=f(d.dist),
            dist_fraction=f(d.dist_fraction),
            anchor_spacing=f(d.anchor_spacing),
            rules=jnp.ones(5, bool),
        )

    def sim_config(self, **overrides) -> SimConfig:
        """The simulator settings, with ``overrides`` (SimConfig fields)."""
        return self.sim.replace(**overrides) if overrides else self.sim


# Module-level forms of the Config methods (for callers that pass the config along).


def filter_params(cfg: Config, dtype=None) -> FilterParams:
    """:meth:`Config.filter_params`."""
    return cfg.filter_params(dtype)


def static_settings(cfg: Config) -> dict[str, int]:
    """:meth:`Config.static_settings`."""
    return cfg.static_settings()


def detector_params(cfg: Config, dtype=None) -> DetectorParams:
    """:meth:`Config.detector_params`."""
    return cfg.detector_params(dtype)


def sim_config(cfg: Config, **overrides) -> SimConfig:
    """:meth:`Config.sim_config`."""
    return cfg.sim_config(**overrides)


def dumps(cfg: Config | dict) -> str:
    """A config (or a JSON object of config sections) as indented JSON."""
    return cfg.dumps() if isinstance(cfg, Config) else json.dumps(cfg, indent=2)
