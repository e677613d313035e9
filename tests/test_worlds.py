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


def test_free_camera_refuses_an_unknown_saturation():
    with pytest.raises(ValueError, match="saturation"):
        worlds.free_camera(0.3, 1.0, saturation="scale")


def test_uniform_saturation_keeps_the_twist_direction_where_the_clip_turns_it():
    v = np.array([0.6, 0.15, 0.0, 0.0, 0.0, 0.5], np.float32)  # x at 2x its limit
    clipped = np.asarray(worlds.free_camera(0.3, 1.0).limit(v))
    uniform = np.asarray(worlds.free_camera(0.3, 1.0, saturation="uniform").limit(v))
    np.testing.assert_allclose(clipped, [0.3, 0.15, 0, 0, 0, 0.5])
    np.testing.assert_allclose(uniform, v / 2, rtol=1e-6)


def test_uniform_saturation_limits_translation_and_rotation_with_one_factor():
    v = np.array([0.1, 0.0, 0.0, 0.0, 3.0, 0.0], np.float32)  # only w_y over (3x)
    out = np.asarray(worlds.free_camera(0.3, 1.0, saturation="uniform").limit(v))
    np.testing.assert_allclose(out, v / 3, rtol=1e-6)
    only_angular = worlds.free_camera(max_angular=1.0, saturation="uniform").limit
    np.testing.assert_allclose(np.asarray(only_angular(v)), v / 3, rtol=1e-6)


def test_free_camera_step_moves_with_the_limited_twist():
    import jax.numpy as jnp

    from jaxvs import se3

    world = worlds.free_camera(0.3, 1.0, saturation="uniform")
    T0 = jnp.eye(4).at[2, 3].set(0.3)
    v = jnp.array([0.6, 0.0, 0.0, 0.0, 0.0, 1.0])
    T1 = world.step(worlds.FreeCameraState(T_co=T0), v, 0.1).T_co
    np.testing.assert_allclose(np.asarray(T1), np.asarray(se3.exp(-v / 2 * 0.1) @ T0), atol=1e-6)


def test_the_evaluation_world_passes_its_saturation_to_the_free_camera():
    from jaxvs import evaluation

    v = np.array([0.6, 0.15, 0.0, 0.0, 0.0, 0.5], np.float32)
    limit = evaluation.make_world("free", 1 / 30, saturation="uniform").limit
    np.testing.assert_allclose(np.asarray(limit(v)), v / 2, rtol=1e-6)
    clip = evaluation.make_world("free", 1 / 30).limit  # the default, per axis
    np.testing.assert_allclose(np.asarray(clip(v)), [0.3, 0.15, 0, 0, 0, 0.5])
