"""Test-wide JAX settings: float64 and strict rank promotion (the library never sets them)."""

import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's compiled programs after each test module: the suite compiles hundreds of
    them, and holding all in one process has aborted XLA's compiler on a small machine."""
    yield
    jax.clear_caches()
