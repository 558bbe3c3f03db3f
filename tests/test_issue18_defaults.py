"""One set of defaults for the library and the command line (issue 18 item 6)."""

import dataclasses
import inspect

import jax.numpy as jnp
import numpy as np

from jaxslam import config, contracts, ekf, loop_closure, montecarlo

# settings of the run config that the library has no default for (per-run capacities and grid)
CLI_ONLY = {"filter": {"n_max", "m_max", "dt", "dtype", "initial_std"}}


def _keyword_defaults(fn):
    return {
        k: p.default
        for k, p in inspect.signature(fn).parameters.items()
        if p.default is not inspect.Parameter.empty
    }


def _library_defaults() -> dict[tuple[str, str], list]:
    """Every default value the library holds, keyed by (config section, setting), with the
    place it came from."""
    found: dict[tuple[str, str], list] = {}

    def add(section, key, value, where):
        found.setdefault((section, key), []).append((where, value))

    for k, v in ekf.default_noise(jnp.float64)._asdict().items():
        add("noise", config.DEPRECATED_NOISE_KEYS.get(k, k), v, "default_noise()")  # long name
    params = ekf.default_params(jnp.float64)
    for k, v in params._asdict().items():
        if k != "noise":
            add("association", k, v, "default_params()")
    for k, v in ekf.FilterParams._field_defaults.items():
        add("association", k, v, "FilterParams field default")
    for k, v in loop_closure.default_detector(jnp.float64)._asdict().items():
        if k != "rules":
            add("detector", k, v, "default_detector()")
    for k, v in loop_closure.DetectorParams._field_defaults.items():
        if k != "rules":
            add("detector", k, v, "DetectorParams field default")
    functions = [
        ekf.run_filter,
        ekf.step,
        ekf.gated_step,
        ekf.predict,
        loop_closure.detect,
        loop_closure.detect_smooth,
        loop_closure.detector_step,
        loop_closure.build_table,
        loop_closure.score_events,
        montecarlo.run_montecarlo,
    ]
    keyword_section = {
        "association": ("association", "method"),
        "anchor": ("detector", "anchor"),
        "buffer": ("detector", "buffer"),
        "anchor_spacing": ("detector", "anchor_spacing"),
        "tol": ("detector", "tol"),
        "jacobians": ("filter", "jacobians"),
        "max_nodes": ("association", "max_nodes"),  # static keywords (issue 18 item 2)
        "nav_gate_streak": ("association", "nav_gate_streak"),
        "sonar_model": ("noise", "sonar_model"),  # issue 23
        "exclusive_returns": ("association", "exclusive_returns"),
    }
    for field in dataclasses.fields(contracts.FilterOptions):
        if field.name in keyword_section:
            add(*keyword_section[field.name], field.default, "FilterOptions field default")
    for fn in functions:
        for k, v in _keyword_defaults(fn).items():
            # None: the keyword only overrides the options (whose defaults are checked above)
            if k in keyword_section and v is not None:
                add(*keyword_section[k], v, f"{fn.__name__}({k}=...)")
    return found


# issue 18 item 6
def test_issue18_library_defaults_equal_config_defaults_for_every_shared_setting():
    found = _library_defaults()
    for section in ("noise", "association", "detector", "filter"):
        for key, expected in config.DEFAULTS[section].items():
            if key in CLI_ONLY.get(section, ()):
                continue
            places = found.get((section, key))
            assert places, f"{section}.{key}: no library default found"
            for where, value in places:
                if isinstance(expected, str):
                    assert value == expected, (section, key, where, value, expected)
                else:
                    np.testing.assert_allclose(
                        np.asarray(value, float),
                        np.asarray(expected, float),
                        rtol=1e-15,
                        err_msg=f"{section}.{key}: {where}",
                    )
    # and the library has no default setting that the config does not know
    for section, key in found:
        assert key in config.DEFAULTS[section], (section, key)


# issue 18 item 6
def test_issue18_defaults_are_the_measured_ones_and_the_paper_setting_stays_reachable():
    # chosen by measurement (README): tentative landmarks dropped after 15 s, anchor "nearest"
    assert config.DEFAULTS["association"]["tentative_window"] > 0
    assert config.DEFAULTS["detector"]["anchor"] == "nearest"
    assert float(ekf.default_params().tentative_window) > 0
    assert "first" in loop_closure.ANCHORS
