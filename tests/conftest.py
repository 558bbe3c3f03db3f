"""Test-wide JAX settings: float64 and strict rank promotion (the library never sets them), and
one persistent compilation cache for the whole run.

The cache: every pytest process of ``make test`` and every ``jaxslam`` subprocess the tests
start (they inherit the environment set here) store the programs they compile in one folder,
``.pytest_cache/jax-compilation-cache`` unless ``JAX_COMPILATION_CACHE_DIR`` names another, and
load them instead of compiling again: the suite compiles the same filter, simulator and
detector programs in many tests and processes. A cached program is the compiled program
itself (the key covers the computation, its shapes, the compiler options and the JAX and XLA
versions), so results are the same with or without it. ``make clean`` removes it.
"""

import os
from pathlib import Path

import jax
import pytest

_CACHE = {
    "JAX_COMPILATION_CACHE_DIR": str(
        Path(__file__).resolve().parents[1] / ".pytest_cache" / "jax-compilation-cache"
    ),
    "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
    "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0",
}
for _name, _value in _CACHE.items():
    os.environ.setdefault(_name, _value)  # for the subprocesses; this one is set below

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update(
    "jax_persistent_cache_min_compile_time_secs",
    float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]),
)
jax.config.update(
    "jax_persistent_cache_min_entry_size_bytes",
    int(os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"]),
)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's compiled programs after each test module: the suite compiles hundreds of
    them, and holding all in one process has aborted XLA's compiler on a small machine."""
    yield
    jax.clear_caches()


# `make test-fast` runs the tests not marked slow (`pytest -m "not slow"`). Slow: whole modules
# whose tests run missions end to end, and single tests measured above a few seconds
# (`pytest --durations`), with the tests that share their module-scoped fixtures.
SLOW_MODULES: frozenset[str] = frozenset()
SLOW_TESTS: frozenset[str] = frozenset()


def pytest_collection_modifyitems(items):
    for item in items:
        module = item.path.name
        if module in SLOW_MODULES or f"{module}::{item.originalname}" in SLOW_TESTS:
            item.add_marker(pytest.mark.slow)
