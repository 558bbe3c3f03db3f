"""Batch-mode selection and equivalence of vmap and lax.map."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam import batching


def test_auto_mode_follows_the_measured_rule():
    assert batching.resolve("auto", 16, "cpu") == "vmap"
    assert batching.resolve("auto", 64, "cpu") == "map"
    assert batching.resolve("auto", 256, "gpu") == "vmap"
    assert batching.resolve("map", 4, "gpu") == "map"
    with pytest.raises(ValueError, match="unknown batch mode"):
        batching.resolve("pmap", 4)


def test_vmap_and_map_agree():
    def f(a, b):
        return jnp.sin(a) * b, jnp.sum(a)

    a = jnp.arange(12.0).reshape(4, 3)
    b = jnp.arange(4.0)[:, None] * jnp.ones((4, 3))
    ref = (np.sin(np.asarray(a)) * np.asarray(b), np.asarray(a).sum(axis=1))
    for mode in ("vmap", "map"):
        out = batching.over_missions(f, mode)(a, b)
        np.testing.assert_allclose(out[0], ref[0], rtol=1e-12)
        np.testing.assert_allclose(out[1], ref[1], rtol=1e-12)
