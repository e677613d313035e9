"""Specification of the closed-form velocity Jacobian (``jacobian="analytic"`` in
``jaxvs.control``; the ``velocity_jacobian`` option of ``jaxvs.servo``'s PBVS controllers):
it is the ``jax.jacfwd`` Jacobian of the law through the filter's injection, to rounding.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import T_CDO, T_CO, X_O, K, perturb, pose, prior_covariance, random_spd, rot
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxvs import control, detector, ekf, servo

SETTINGS = settings(max_examples=40, deadline=None)


def _jac(jacobian):
    return jax.jit(lambda s, T, g: control.velocity_jacobian(s, T, g, jacobian=jacobian))


def _vel_cov(jacobian):
    return jax.jit(lambda s, T, g: control.velocity_and_covariance(s, T, g, jacobian=jacobian))


JACFWD, ANALYTIC = _jac("jacfwd"), _jac("analytic")
VC_JACFWD, VC_ANALYTIC = _vel_cov("jacfwd"), _vel_cov("analytic")


def _vec(lo, hi):
    return st.lists(st.floats(lo, hi, allow_nan=False), min_size=3, max_size=3).map(np.array)


translations = st.tuples(st.floats(-0.05, 0.05), st.floats(-0.05, 0.05), st.floats(0.15, 0.6)).map(
    np.array
)
poses = st.tuples(_vec(-1.4, 1.4), translations).map(lambda a: pose(rot(a[0]), a[1]))
# T_cdc within a ~170 degree turn of identity (log has two answers only at the half-turn).
relative = st.tuples(_vec(-1.7, 1.7), _vec(-0.2, 0.2)).map(lambda a: pose(rot(a[0]), a[1]))
gains = st.floats(0.05, 5.0)


def state_of(T, P, dtype=np.float64):
    return ekf.init(jnp.asarray(T, dtype), jnp.asarray(P, dtype))


def _with_rotation_error(angle, dtype=np.float64):
    """A state and a desired pose whose ``C_cdc`` turns by ``angle`` rad about a fixed axis."""
    axis = np.array([0.3, -0.8, 0.52])
    axis /= np.linalg.norm(axis)
    T_cdo = pose(rot(angle * axis) @ T_CO[:3, :3], [0.004, -0.01, 0.15])
    s = state_of(T_CO, random_spd(np.random.default_rng(0), 6, scale=1e-4), dtype)
    return s, jnp.asarray(T_cdo, dtype)


@SETTINGS
@given(T_co=poses, T_cdc=relative, gain=gains)
def test_analytic_velocity_jacobian_equals_jacfwd(T_co, T_cdc, gain):
    s = state_of(T_co, np.eye(6))
    T_cdo = T_cdc @ T_co
    np.testing.assert_allclose(
        np.asarray(ANALYTIC(s, T_cdo, gain)),
        np.asarray(JACFWD(s, T_cdo, gain)),
        rtol=1e-9,
        atol=1e-12 * gain,
    )


@SETTINGS
@given(T_co=poses, T_cdc=relative, gain=gains)
def test_analytic_twist_and_velocity_covariance_equal_the_jacfwd_pass(T_co, T_cdc, gain):
    s = state_of(T_co, random_spd(np.random.default_rng(1), 6, scale=1e-4))
    T_cdo = T_cdc @ T_co
    v_a, S_a = VC_ANALYTIC(s, T_cdo, gain)
    v_j, S_j = VC_JACFWD(s, T_cdo, gain)
    np.testing.assert_allclose(np.asarray(v_a), np.asarray(v_j), rtol=1e-10, atol=1e-13 * gain)
    np.testing.assert_allclose(np.asarray(S_a), np.asarray(S_j), rtol=1e-9, atol=1e-16)


@pytest.mark.parametrize(
    "angle", [0.0, 1e-9, 1e-4, 1.0, np.pi - 1e-3, np.pi - 1e-6], ids=lambda a: f"{a:.6g}"
)
def test_analytic_jacobian_equals_jacfwd_near_zero_and_near_pi_in_float64(angle):
    s, T_cdo = _with_rotation_error(angle)
    J_a = np.asarray(ANALYTIC(s, T_cdo, 0.7))
    assert np.all(np.isfinite(J_a))
    np.testing.assert_allclose(J_a, np.asarray(JACFWD(s, T_cdo, 0.7)), rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("angle", [0.0, 1e-6, 1.0, np.pi - 1e-2], ids=lambda a: f"{a:.6g}")
def test_analytic_jacobian_in_float32_is_the_float64_one_to_float32_rounding(angle):
    s64, T64 = _with_rotation_error(angle)
    s32, T32 = _with_rotation_error(angle, np.float32)
    J32 = ANALYTIC(s32, T32, np.float32(0.7))
    assert J32.dtype == jnp.float32
    J64 = np.asarray(ANALYTIC(s64, T64, 0.7))
    np.testing.assert_allclose(
        np.asarray(J32, np.float64), J64, rtol=0, atol=2e-3 * np.abs(J64).max()
    )


@pytest.mark.parametrize("jacobian", ["jacfwd", "analytic"])
def test_either_jacobian_computes_in_the_filters_precision_whatever_the_targets(jacobian):
    s32, _ = _with_rotation_error(0.3, np.float32)
    T_cdo64 = np.asarray(T_CDO, np.float64)  # a NumPy pose: float64 under jax_enable_x64
    v, Sigma = control.velocity_and_covariance(s32, T_cdo64, 0.7, jacobian=jacobian)
    assert v.dtype == Sigma.dtype == jnp.float32
    assert control.pbvs_velocity_from_state(s32, T_cdo64, 0.7).dtype == jnp.float32


@pytest.mark.parametrize("jacobian", ["jacfwd", "analytic"])
def test_velocity_covariance_is_in_the_filters_precision_whatever_the_dtype_of_P(jacobian):
    s32, T_cdo = _with_rotation_error(0.3, np.float32)
    s = ekf.EKFState(t=s32.t, C=s32.C, P=np.asarray(s32.P, np.float64))  # float64 P
    Sigma = control.velocity_covariance(s, T_cdo, 0.7, jacobian=jacobian)
    v, Sigma_vc = control.velocity_and_covariance(s, T_cdo, 0.7, jacobian=jacobian)
    assert Sigma.dtype == Sigma_vc.dtype == v.dtype == jnp.float32
    np.testing.assert_array_equal(
        np.asarray(Sigma),
        np.asarray(control.velocity_covariance(s32, T_cdo, 0.7, jacobian=jacobian)),
    )


def test_analytic_velocity_covariance_is_J_P_Jt():
    s = state_of(T_CO, random_spd(np.random.default_rng(2), 6, scale=1e-4))
    J = np.asarray(ANALYTIC(s, T_CDO, 0.5))
    Sigma = control.velocity_covariance(s, T_CDO, 0.5, jacobian="analytic")
    np.testing.assert_allclose(np.asarray(Sigma), J @ np.asarray(s.P) @ J.T, rtol=1e-10, atol=1e-18)


def test_an_unknown_jacobian_is_an_error_naming_the_argument():
    s = state_of(T_CO, np.eye(6))
    with pytest.raises(ValueError, match="jacobian"):
        control.velocity_jacobian(s, T_CDO, 0.5, jacobian="finite-difference")


# --------------------------------------------------------------------------------------------
# The controllers' option
# --------------------------------------------------------------------------------------------

F32 = np.float32
X32, K32 = jnp.asarray(X_O, F32), jnp.asarray(K, F32)


def _first_ekf_step(velocity_jacobian):
    """One EKF-PBVS step on one noisy frame from a filter started at a perturbed pose."""
    c = servo.ekf_controller(X32, K32, 1 / 30, velocity_jacobian=velocity_jacobian)
    T0 = perturb(T_CO, [0.01, -0.005, 0.02, 0.05, -0.03, 0.08])
    state0 = servo.EKFControllerState(
        filter=ekf.init(jnp.asarray(T0, F32), jnp.asarray(prior_covariance(), F32)),
        v_prev=jnp.zeros(6, F32),
        T_cdo=jnp.asarray(T_CDO, F32),
        initialised=jnp.array(True),
    )
    meas = detector.synthetic(
        jax.random.PRNGKey(0), jnp.asarray(T_CO, F32), X32, K32, detector.SyntheticNoise(1.0)
    )
    return jax.device_get(jax.jit(c.step)(state0, meas))


@pytest.mark.slow
def test_ekf_controller_with_the_analytic_jacobian_commands_the_same_twist_and_covariance():
    (s_a, v_a, ex_a), (s_j, v_j, ex_j) = _first_ekf_step("analytic"), _first_ekf_step("jacfwd")
    assert np.linalg.norm(v_j) > 1e-2
    np.testing.assert_allclose(v_a, v_j, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(ex_a.Sigma_v, ex_j.Sigma_v, rtol=1e-4, atol=1e-12)
    np.testing.assert_allclose(ex_a.entropy, ex_j.entropy, rtol=1e-5)
    # The filter's update is the same computation either way (to rounding: two programs).
    np.testing.assert_allclose(s_a.filter.P, s_j.filter.P, rtol=1e-6, atol=1e-12)


@pytest.mark.parametrize("factory", [servo.ekf_controller, servo.pbvs_controller])
def test_controllers_reject_an_unknown_velocity_jacobian_naming_it(factory):
    args = (X32, K32, 1 / 30) if factory is servo.ekf_controller else (X32, K32)
    with pytest.raises(ValueError, match="velocity_jacobian"):
        factory(*args, velocity_jacobian="numeric")
