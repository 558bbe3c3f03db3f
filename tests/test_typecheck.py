"""The shape annotations are checked at runtime in the tests (tests/conftest.py)."""

import importlib

import jax.numpy as jnp
import numpy as np
import pytest
from jaxtyping import TypeCheckError

from jaxslam import models
from tests.conftest import TYPECHECKED


@pytest.mark.parametrize("name", TYPECHECKED)
def test_the_typed_modules_are_imported_through_the_hook(name):
    module = importlib.import_module(name)
    assert module.__name__ == name
    # jaxtyping's hook decorates every function it rewrites; at least one of them here
    wrapped = [
        obj
        for obj in vars(module).values()
        if callable(obj)
        and getattr(obj, "__module__", None) == name
        and hasattr(obj, "__wrapped__")
    ]
    assert wrapped, f"{name}: no function is checked"


def test_a_wrong_shape_is_refused():
    pose = jnp.zeros(5)
    control = jnp.zeros(3)
    assert models.motion(pose, control, 0.1).shape == (5,)  # numpy/Python scalars are valid
    with pytest.raises(TypeCheckError):
        models.motion(jnp.zeros(4), control, 0.1)  # a 4-vector is not a pose
    with pytest.raises(TypeCheckError):
        models.sonar(jnp.zeros(3), jnp.zeros(3))  # a landmark is 2-D
    with pytest.raises(TypeCheckError):
        models.motion(pose, np.zeros(3, np.int32), 0.1)  # controls are floats


def test_a_named_dimension_must_agree():
    from jaxslam import association

    association.landmark_blocks(jnp.eye(7), 1)  # 5 + 2 * 1
    with pytest.raises(TypeCheckError):
        association.landmark_blocks(jnp.zeros((7, 6)), 1)  # "n n": not square
