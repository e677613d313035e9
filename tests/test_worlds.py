"""Specification of jaxvs.worlds' argument checks (the free camera's motion: tests/test_servo.py)."""

import numpy as np
import pytest

from jaxvs import worlds


@pytest.mark.parametrize("name", ["max_linear", "max_angular"])
@pytest.mark.parametrize("value", [-0.1, 0.0, float("nan"), float("inf"), "0.1"])
def test_free_camera_refuses_a_limit_that_is_not_a_finite_positive_number(name, value):
    # jnp.clip(x, 0.1, -0.1) is -0.1 everywhere: a zero command would move the camera.
    with pytest.raises(ValueError, match=rf"^{name} must be (None or )?a (finite|real) number"):
        worlds.free_camera(**{name: value})


def test_free_camera_accepts_positive_limits_of_any_real_type():
    for lim in (1, 0.3, np.float32(0.3), np.float64(1.0)):
        assert worlds.free_camera(max_linear=lim, max_angular=lim).limit is not None
