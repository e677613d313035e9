"""Specification of jaxvs.ekf: the keypoint EKF on SE(3) (paper Section IV, CONVENTIONS.md).

Error state ``dx = [dt, dphi]`` injected as a left perturbation ``(t + dt, exp(dphi^) C)``.
Reference computations use NumPy/SciPy in float64 unless a test is about float32.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import (
    N_KP,
    T_CO,
    X_O,
    K,
    block_diag,
    perturb,
    pixel_covariances,
    pose_error,
    prior_covariance,
    project,
    random_spd,
    rot,
)
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from jaxvs import camera, control, ekf, se3, so3

SETTINGS = settings(max_examples=40, deadline=None)

# One compiled update per (shape, static options); every test reuses these.
update = jax.jit(ekf.update, static_argnames=("gate", "iterations", "min_depth"))
predict = jax.jit(ekf.predict, static_argnames=("propagation",))
transition_jacobians = jax.jit(ekf.transition_jacobians, static_argnames=("propagation",))
measurement_jacobian = jax.jit(ekf.measurement_jacobian)
error = jax.jit(ekf.error)
IDENTITY_Q = np.broadcast_to(np.eye(2), (N_KP, 2, 2)).copy()


# --------------------------------------------------------------------------------------------
# Strategies and small helpers
# --------------------------------------------------------------------------------------------


def _vec(lo, hi, n=3):
    return st.lists(st.floats(lo, hi, allow_nan=False), min_size=n, max_size=n).map(np.array)


rotvecs = _vec(-1.4, 1.4)  # |phi| <= 2.43 rad: away from the half-turn where log wraps
translations = st.tuples(st.floats(-0.05, 0.05), st.floats(-0.05, 0.05), st.floats(0.15, 0.6)).map(
    np.array
)
twists = st.tuples(_vec(-0.3, 0.3), _vec(-2.0, 2.0)).map(np.concatenate)
dts = st.floats(0.005, 0.1)
seeds = st.integers(0, 2**32 - 1)


def state_of(T, P, dtype=np.float64):
    return ekf.init(jnp.asarray(T, dtype), jnp.asarray(P, dtype))


def as_pose(state):
    return np.asarray(ekf.pose(state), dtype=np.float64)


def noisy_keypoints(rng, T, Q):
    """Pixels of the model keypoints at pose ``T`` plus N(0, Q_i) noise."""
    L = np.linalg.cholesky(Q)
    return project(K, T, X_O) + (L @ rng.standard_normal((len(Q), 2, 1)))[..., 0]


def prior_around(rng, T_true, P):
    """An estimate whose error ``error(T_true, estimate)`` is a draw from N(0, P)."""
    e0 = rng.multivariate_normal(np.zeros(6), P)
    return perturb(T_true, -e0), e0


def data_cost(T, z, Q):
    r = z - project(K, T, X_O)
    return float(np.einsum("ni,nij,nj->", r, np.linalg.inv(Q), r))


def map_cost(T, T_prior, P, z, Q):
    """The MAP objective of one update: data term + prior term in the left error state."""
    e = pose_error(T, T_prior)
    return data_cost(T, z, Q) + float(e @ np.linalg.solve(P, e))


def assert_states_close(a, b, rtol=1e-9, atol=1e-12):
    np.testing.assert_allclose(np.asarray(a.t), np.asarray(b.t), rtol=rtol, atol=atol)
    np.testing.assert_allclose(np.asarray(a.C), np.asarray(b.C), rtol=rtol, atol=atol)
    np.testing.assert_allclose(np.asarray(a.P), np.asarray(b.P), rtol=rtol, atol=atol)


# --------------------------------------------------------------------------------------------
# Jacobians against automatic differentiation
# --------------------------------------------------------------------------------------------


@jax.jit
def _measurement_jacobians(t, C):
    _, _, H = ekf.measurement_jacobian(t, C, X_O, K)

    def h(dx):
        t2, C2 = ekf.retract(t, C, dx)
        return camera.project(K, X_O @ C2.T + t2)

    return H, jax.jacfwd(h)(jnp.zeros(6))


@SETTINGS
@given(t=translations, phi=rotvecs)
def test_measurement_jacobian_equals_autodiff_of_projection_through_retract(t, phi):
    H, H_ad = _measurement_jacobians(t, rot(phi))
    assert H.shape == (N_KP, 2, 6)
    np.testing.assert_allclose(np.asarray(H), np.asarray(H_ad), rtol=1e-9, atol=1e-9)


def test_measurement_jacobian_returns_predicted_pixels_and_camera_points():
    uv, p_c, _ = measurement_jacobian(T_CO[:3, 3], T_CO[:3, :3], X_O, K)
    np.testing.assert_allclose(np.asarray(uv), project(K, T_CO, X_O), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(p_c), X_O @ T_CO[:3, :3].T + T_CO[:3, 3], rtol=1e-12)


def _output_error(t, C, v_c, dt, dx, n):
    """Left error of the propagated state when the input carries error ``dx`` and the velocity ``n``."""
    t_nom, C_nom = ekf.motion_model(t, C, v_c, dt)
    t_in, C_in = ekf.retract(t, C, dx)
    t_out, C_out = ekf.motion_model(t_in, C_in, v_c, dt, noise=n)
    return jnp.concatenate([t_out - t_nom, so3.log(C_out @ C_nom.T)])


@jax.jit
def _transition_jacobians(t, C, v_c, dt):
    zero = jnp.zeros(6)
    F_ad = jax.jacfwd(lambda dx: _output_error(t, C, v_c, dt, dx, zero))(zero)
    G_ad = jax.jacfwd(lambda n: _output_error(t, C, v_c, dt, zero, n))(zero)
    F, G = ekf.transition_jacobians(t, C, v_c, dt, "consistent")
    return F, G, F_ad, G_ad


@SETTINGS
@given(t=translations, phi=rotvecs, v_c=twists, dt=dts)
def test_consistent_F_equals_autodiff_of_motion_model_in_left_error_state(t, phi, v_c, dt):
    F, _, F_ad, _ = _transition_jacobians(t, rot(phi), v_c, dt)
    np.testing.assert_allclose(np.asarray(F), np.asarray(F_ad), rtol=1e-9, atol=1e-11)


@SETTINGS
@given(t=translations, phi=rotvecs, v_c=twists, dt=dts)
def test_consistent_G_equals_autodiff_of_motion_model_wrt_velocity_noise(t, phi, v_c, dt):
    _, G, _, G_ad = _transition_jacobians(t, rot(phi), v_c, dt)
    np.testing.assert_allclose(np.asarray(G), np.asarray(G_ad), rtol=1e-9, atol=1e-11)


@jax.jit
def _paper_jacobians(t, C, v_c, dt):
    R = so3.exp(-v_c[3:] * dt)
    J_ad = jax.jacfwd(lambda d: so3.log(R @ C @ so3.exp(d)))(jnp.zeros(3))
    F, G = ekf.transition_jacobians(t, C, v_c, dt, "paper")
    return F, G, R, J_ad


@SETTINGS
@given(t=translations, phi=rotvecs, v_c=twists, dt=dts)
def test_paper_F_rotation_block_equals_autodiff_of_right_perturbed_log(t, phi, v_c, dt):
    F, _, _, J_ad = _paper_jacobians(t, rot(phi), v_c, dt)
    np.testing.assert_allclose(np.asarray(F[3:, 3:]), np.asarray(J_ad), rtol=1e-9, atol=1e-11)


@SETTINGS
@given(t=translations, phi=rotvecs, v_c=twists, dt=dts)
def test_paper_F_translation_block_is_R_and_G_is_identity(t, phi, v_c, dt):
    F, G, R, _ = _paper_jacobians(t, rot(phi), v_c, dt)
    F, G = np.asarray(F), np.asarray(G)
    np.testing.assert_allclose(F[:3, :3], np.asarray(R), rtol=1e-12, atol=1e-14)
    assert np.all(F[:3, 3:] == 0) and np.all(F[3:, :3] == 0)
    np.testing.assert_array_equal(G, np.eye(6))


def test_paper_F_rotation_block_is_not_the_left_perturbation_jacobian():
    """CONVENTIONS.md item 2: J_r^-1(log(RC)) linearises a different error state than the filter's."""
    v_c = np.array([0.0, 0.0, 0.0, 0.1, 0.2, -0.1])
    F_paper, _ = transition_jacobians(T_CO[:3, 3], T_CO[:3, :3], v_c, 0.05, "paper")
    F_exact, _ = transition_jacobians(T_CO[:3, 3], T_CO[:3, :3], v_c, 0.05, "consistent")
    assert np.abs(np.asarray(F_paper[3:, 3:] - F_exact[3:, 3:])).max() > 0.1


@SETTINGS
@given(t=translations, phi=rotvecs, v_c=twists, dt=dts)
def test_motion_model_is_rotation_then_translation_by_commanded_twist(t, phi, v_c, dt):
    C = rot(phi)
    t2, C2 = ekf.motion_model(t, C, v_c, dt)
    R = rot(-v_c[3:] * dt)
    np.testing.assert_allclose(np.asarray(t2), R @ t - v_c[:3] * dt, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(np.asarray(C2), R @ C, rtol=1e-12, atol=1e-13)


def test_motion_model_noise_is_added_to_the_commanded_velocity():
    v_c = np.array([0.01, 0.02, -0.03, 0.1, -0.2, 0.3])
    n = np.array([0.001, -0.002, 0.003, 0.01, 0.02, -0.03])
    a = ekf.motion_model(T_CO[:3, 3], T_CO[:3, :3], v_c, 0.05, noise=n)
    b = ekf.motion_model(T_CO[:3, 3], T_CO[:3, :3], v_c + n, 0.05)
    np.testing.assert_allclose(np.asarray(a[0]), np.asarray(b[0]), rtol=1e-14)
    np.testing.assert_allclose(np.asarray(a[1]), np.asarray(b[1]), rtol=1e-14)


# --------------------------------------------------------------------------------------------
# Initialisation, error, NEES
# --------------------------------------------------------------------------------------------


def test_init_splits_pose_and_accepts_a_diagonal_covariance():
    P_diag = np.array([1e-4, 2e-4, 3e-4, 1e-3, 2e-3, 3e-3])
    s = ekf.init(T_CO, P_diag)
    np.testing.assert_array_equal(np.asarray(s.t), T_CO[:3, 3])
    np.testing.assert_array_equal(np.asarray(s.C), T_CO[:3, :3])
    np.testing.assert_array_equal(np.asarray(s.P), np.diag(P_diag))
    np.testing.assert_array_equal(np.asarray(ekf.pose(s)), T_CO)


def test_error_of_a_left_perturbed_truth_is_the_perturbation():
    e = np.array([0.003, -0.002, 0.004, 0.05, -0.03, 0.02])
    s = state_of(T_CO, prior_covariance())
    np.testing.assert_allclose(
        np.asarray(ekf.error(perturb(T_CO, e), s)), e, rtol=1e-10, atol=1e-14
    )


def test_retract_is_translation_plus_left_rotation():
    dx = np.array([0.003, -0.002, 0.004, 0.05, -0.03, 0.02])
    t, C = ekf.retract(T_CO[:3, 3], T_CO[:3, :3], dx)
    np.testing.assert_allclose(np.asarray(t), T_CO[:3, 3] + dx[:3], rtol=1e-14)
    np.testing.assert_allclose(np.asarray(C), rot(dx[3:]) @ T_CO[:3, :3], rtol=1e-12, atol=1e-14)


def test_nees_is_the_error_quadratic_form_under_P():
    rng = np.random.default_rng(0)
    P = random_spd(rng, 6, cond=1e3, scale=1e-3)
    e = rng.multivariate_normal(np.zeros(6), P)
    s = state_of(T_CO, P)
    np.testing.assert_allclose(
        float(ekf.nees(perturb(T_CO, e), s)), e @ np.linalg.solve(P, e), rtol=1e-8
    )


def test_chi2_2dof_equals_scipy_quantile():
    for p in (0.5, 0.9, 0.99, 0.999):
        assert ekf.chi2_2dof(p) == pytest.approx(stats.chi2.ppf(p, 2), rel=1e-12)


@pytest.mark.parametrize("p", [0.0, 1.0, 1.5, -0.1])
def test_chi2_2dof_rejects_a_probability_outside_the_open_unit_interval(p):
    with pytest.raises(ValueError, match="gate"):
        ekf.chi2_2dof(p)


# --------------------------------------------------------------------------------------------
# Prediction
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("propagation", ["consistent", "paper"])
def test_predict_mean_follows_the_motion_model(propagation):
    v_c = np.array([0.02, -0.01, 0.03, 0.2, -0.1, 0.3])
    s = predict(state_of(T_CO, prior_covariance()), v_c, 0.05, 0.01, 0.02, propagation=propagation)
    t2, C2 = ekf.motion_model(T_CO[:3, 3], T_CO[:3, :3], v_c, 0.05)
    np.testing.assert_allclose(np.asarray(s.t), np.asarray(t2), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(s.C), np.asarray(C2), rtol=1e-12, atol=1e-15)


def test_consistent_predict_covariance_is_F_P_Ft_plus_G_diag_sigma_squared_Gt():
    rng = np.random.default_rng(1)
    P = random_spd(rng, 6, scale=1e-4)
    v_c, dt, sv, sw = np.array([0.02, -0.01, 0.03, 0.2, -0.1, 0.3]), 0.05, 0.01, 0.02
    s = predict(state_of(T_CO, P), v_c, dt, sv, sw, propagation="consistent")
    F, G = (np.asarray(m) for m in transition_jacobians(T_CO[:3, 3], T_CO[:3, :3], v_c, dt))
    expected = F @ P @ F.T + G @ np.diag([sv**2] * 3 + [sw**2] * 3) @ G.T
    np.testing.assert_allclose(np.asarray(s.P), expected, rtol=1e-10, atol=1e-18)


def test_paper_predict_covariance_adds_diag_sigma_squared_times_dt():
    rng = np.random.default_rng(2)
    P = random_spd(rng, 6, scale=1e-4)
    v_c, dt, sv, sw = np.array([0.02, -0.01, 0.03, 0.2, -0.1, 0.3]), 0.05, 0.01, 0.02
    s = predict(state_of(T_CO, P), v_c, dt, sv, sw, propagation="paper")
    F, _ = (
        np.asarray(m) for m in transition_jacobians(T_CO[:3, 3], T_CO[:3, :3], v_c, dt, "paper")
    )
    expected = F @ P @ F.T + np.diag([sv**2] * 3 + [sw**2] * 3) * dt
    np.testing.assert_allclose(np.asarray(s.P), expected, rtol=1e-10, atol=1e-18)


@pytest.mark.parametrize("fn", ["predict", "transition_jacobians"])
def test_unknown_propagation_raises_value_error(fn):
    s = state_of(T_CO, prior_covariance())
    with pytest.raises(ValueError, match="propagation"):
        if fn == "predict":
            ekf.predict(s, np.zeros(6), 0.05, 0.01, 0.01, propagation="exact")
        else:
            ekf.transition_jacobians(s.t, s.C, jnp.zeros(6), 0.05, "Paper")


# --------------------------------------------------------------------------------------------
# Update: the estimate, the posterior, the innovation
# --------------------------------------------------------------------------------------------


def _scenario(seed, sd_t=0.004, sd_r=0.02, px=(0.5, 2.0)):
    rng = np.random.default_rng(seed)
    P = prior_covariance(sd_t, sd_r)
    T_prior, _ = prior_around(rng, T_CO, P)
    Q = pixel_covariances(rng, N_KP, *px)
    z = noisy_keypoints(rng, T_CO, Q)
    return T_prior, P, z, Q


@SETTINGS
@given(seed=seeds, sd_t=st.floats(0.0005, 0.01), sd_r=st.floats(0.002, 0.05))
def test_single_update_lowers_the_map_cost(seed, sd_t, sd_r):
    T_prior, P, z, Q = _scenario(seed, sd_t, sd_r)
    post, info = update(state_of(T_prior, P), z, Q, X_O, K)
    assert bool(info.applied)
    before = map_cost(T_prior, T_prior, P, z, Q)
    after = map_cost(as_pose(post), T_prior, P, z, Q)
    assert after < before


@SETTINGS
@given(seed=seeds, sd_t=st.floats(0.0005, 0.01), sd_r=st.floats(0.002, 0.05))
def test_single_update_moves_the_predicted_keypoints_toward_the_measurements(seed, sd_t, sd_r):
    T_prior, P, z, Q = _scenario(seed, sd_t, sd_r)
    post, _ = update(state_of(T_prior, P), z, Q, X_O, K)
    assert data_cost(as_pose(post), z, Q) < data_cost(T_prior, z, Q)


def test_paper_sign_of_H_would_move_the_estimate_away_from_the_measurements():
    """CONVENTIONS.md item 1: H = -dh/ddx flips K and so the increment, which raises the residual."""
    T_prior, P, z, Q = _scenario(3, sd_t=0.005, sd_r=0.03)
    post, _ = update(state_of(T_prior, P), z, Q, X_O, K)
    dx = pose_error(as_pose(post), T_prior)  # the increment the filter injected
    T_paper = perturb(T_prior, -dx)  # K_paper = P (-H)^T (H P H^T + Q)^-1 = -K
    assert data_cost(T_paper, z, Q) > data_cost(T_prior, z, Q) > data_cost(as_pose(post), z, Q)


def test_update_equals_dense_kalman_form():
    """dx = K eps, P+ = (I - K H) P with the full (2N)x(2N) S = H P H^T + Q (NumPy, float64)."""
    T_prior, P, z, Q = _scenario(4)
    post, _ = update(state_of(T_prior, P), z, Q, X_O, K)
    _, _, H = measurement_jacobian(T_prior[:3, 3], T_prior[:3, :3], X_O, K)
    H = np.asarray(H).reshape(-1, 6)
    eps = (z - project(K, T_prior, X_O)).reshape(-1)
    S = H @ P @ H.T + block_diag(Q)
    gain = P @ H.T @ np.linalg.inv(S)
    dx = gain @ eps
    P_post = (np.eye(6) - gain @ H) @ P
    np.testing.assert_allclose(np.asarray(post.t), T_prior[:3, 3] + dx[:3], rtol=1e-9, atol=1e-13)
    np.testing.assert_allclose(
        np.asarray(post.C), rot(dx[3:]) @ T_prior[:3, :3], rtol=1e-9, atol=1e-12
    )
    np.testing.assert_allclose(np.asarray(post.P), P_post, rtol=1e-7, atol=1e-15)


def test_nis_equals_dense_innovation_quadratic_form():
    T_prior, P, z, Q = _scenario(5)
    mask = np.ones(N_KP, bool)
    mask[2] = False  # the NIS is over the used keypoints only
    _, info = update(state_of(T_prior, P), z, Q, X_O, K, mask)
    _, _, H = measurement_jacobian(T_prior[:3, 3], T_prior[:3, :3], X_O, K)
    H = np.asarray(H)[mask].reshape(-1, 6)
    eps = (z - project(K, T_prior, X_O))[mask].reshape(-1)
    S = H @ P @ H.T + block_diag(Q[mask])
    np.testing.assert_allclose(float(info.nis), eps @ np.linalg.solve(S, eps), rtol=1e-9)


def test_mahalanobis_is_per_keypoint_innovation_quadratic_form():
    T_prior, P, z, Q = _scenario(6)
    _, info = update(state_of(T_prior, P), z, Q, X_O, K)
    _, _, H = measurement_jacobian(T_prior[:3, 3], T_prior[:3, :3], X_O, K)
    H = np.asarray(H)
    eps = z - project(K, T_prior, X_O)
    S = H @ P @ np.swapaxes(H, -1, -2) + Q
    expected = np.einsum("ni,nij,nj->n", eps, np.linalg.inv(S), eps)
    np.testing.assert_allclose(np.asarray(info.mahalanobis), expected, rtol=1e-9)


def test_noiseless_keypoints_with_a_slightly_wrong_prior_converge_to_the_true_pose():
    z = project(K, T_CO, X_O)
    e0 = np.array([0.008, -0.006, 0.01, 0.03, -0.02, 0.025])  # ~1.4 cm, ~2.6 deg
    s = state_of(perturb(T_CO, -e0), prior_covariance(0.01, 0.05))
    errors = [np.linalg.norm(e0)]
    for _ in range(5):
        s, info = update(s, z, IDENTITY_Q, X_O, K)
        assert bool(info.applied)
        errors.append(np.linalg.norm(np.asarray(error(T_CO, s))))
    assert all(b < a for a, b in zip(errors, errors[1:], strict=False))
    # Noiseless data leaves only the pull of the (confident) prior on the first update's
    # linearisation error, which decays like 1/k: after 5 updates < 0.5 mm and < 0.5 mrad.
    e = np.asarray(error(T_CO, s))
    assert np.linalg.norm(e[:3]) < 5e-4 and np.linalg.norm(e[3:]) < 5e-4


def test_iterated_update_beats_single_update_from_a_large_initial_error():
    z = project(K, T_CO, X_O)
    axis = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
    e0 = np.concatenate([np.array([0.02, -0.015, 0.0158]), np.deg2rad(20.0) * axis])  # 3 cm, 20 deg
    s0 = state_of(perturb(T_CO, -e0), prior_covariance(0.03, 0.35))
    ekf_err = np.asarray(error(T_CO, update(s0, z, IDENTITY_Q, X_O, K)[0]))
    iekf_err = np.asarray(error(T_CO, update(s0, z, IDENTITY_Q, X_O, K, iterations=3)[0]))
    assert np.linalg.norm(iekf_err[:3]) < 0.5 * np.linalg.norm(ekf_err[:3])
    assert np.linalg.norm(iekf_err[3:]) < 0.5 * np.linalg.norm(ekf_err[3:])


def _map_cost(state, z, Q, x):
    """The MAP cost that the iterated update minimises, at ``x = (t, C)``:
    ``sum_i |z_i - h_i(x)|^2_{Q_i^-1} + e^T P^-1 e`` with ``e = [t - t_prior, log(C C_prior^T)]``."""
    t, C = x
    r = z - jax.vmap(lambda X: camera.project(K, C @ X + t))(X_O)
    e = jnp.concatenate([t - state.t, so3.log(C @ state.C.T)])
    return jnp.sum(r * jnp.linalg.solve(Q, r[..., None])[..., 0]) + e @ jnp.linalg.solve(state.P, e)


@pytest.mark.slow
def test_iterated_update_converges_to_the_map_estimate_under_a_correlated_rotation_prior():
    # A prior 0.47 rad off with an anisotropic, correlated rotation block: the prior residual's
    # Jacobian diag(I, J_l^-1(e_rot)) matters (with it taken as I the fixed point is off the MAP
    # by about half the posterior's standard deviation here).
    P = np.diag([1e-4] * 3 + [0.01, 0.09, 0.25])
    P[3, 4] = P[4, 3] = 0.02
    s0 = state_of(perturb(T_CO, np.array([0.0, 0, 0, 0.3, -0.3, 0.2])), P)
    z = project(K, T_CO, X_O)
    Q = 25.0 * IDENTITY_Q
    s, info = update(s0, z, Q, X_O, K, iterations=20)
    assert bool(info.applied)
    grad = jax.grad(lambda dx: _map_cost(s0, z, Q, ekf.retract(s.t, s.C, dx)))(jnp.zeros(6))
    g0 = jax.grad(lambda dx: _map_cost(s0, z, Q, ekf.retract(s0.t, s0.C, dx)))(jnp.zeros(6))
    assert np.linalg.norm(grad) < 1e-8 * np.linalg.norm(g0)


# --------------------------------------------------------------------------------------------
# Update: gating, masks, invalid inputs
# --------------------------------------------------------------------------------------------


def _gating_scenario():
    P = prior_covariance(0.002, 0.01)
    T_prior = perturb(T_CO, [0.0005, -0.0003, 0.0008, 0.004, -0.003, 0.002])
    z = project(K, T_CO, X_O)
    z_out = z.copy()
    z_out[3] += [80.0, -60.0]
    return state_of(T_prior, P), z, z_out


def test_gate_rejects_a_gross_outlier_keypoint():
    s, _, z_out = _gating_scenario()
    _, info = update(s, z_out, IDENTITY_Q, X_O, K, gate=0.99)
    assert int(info.n_gated) == 1 and int(info.n_used) == N_KP - 1
    assert not bool(info.used[3]) and bool(np.all(np.delete(np.asarray(info.used), 3)))


def test_gated_estimate_is_close_to_the_estimate_without_the_outlier():
    s, z, z_out = _gating_scenario()
    gated, _ = update(s, z_out, IDENTITY_Q, X_O, K, gate=0.99)
    clean, _ = update(s, z, IDENTITY_Q, X_O, K, gate=0.99)
    e = pose_error(as_pose(gated), as_pose(clean))
    assert np.linalg.norm(e[:3]) < 1e-4 and np.linalg.norm(e[3:]) < 1e-3


def test_without_gate_the_outlier_pulls_the_estimate_away():
    s, z, z_out = _gating_scenario()
    clean, _ = update(s, z, IDENTITY_Q, X_O, K, gate=0.99)
    gated, _ = update(s, z_out, IDENTITY_Q, X_O, K, gate=0.99)
    ungated, info = update(s, z_out, IDENTITY_Q, X_O, K, gate=None)
    assert int(info.n_gated) == 0 and int(info.n_used) == N_KP
    d_gated = np.linalg.norm(pose_error(as_pose(gated), as_pose(clean)))
    d_ungated = np.linalg.norm(pose_error(as_pose(ungated), as_pose(clean)))
    assert d_ungated > 1e-3 and d_ungated > 10 * d_gated


MASK = np.array([True, False, True, True, False, True, True, False, True])


def test_masked_keypoints_do_not_affect_the_update():
    T_prior, P, z, Q = _scenario(7)
    z_garbage = z.copy()
    z_garbage[~MASK] = [[1e4, -1e4], [np.nan, 0.0], [np.inf, 3.0]]  # never read
    s = state_of(T_prior, P)
    masked, info = update(s, z_garbage, Q, X_O, K, MASK)
    subset, info_sub = update(s, z[MASK], Q[MASK], X_O[MASK], K)
    assert_states_close(masked, subset)
    np.testing.assert_allclose(float(info.nis), float(info_sub.nis), rtol=1e-9)
    assert int(info.n_masked) == 3 and int(info.n_invalid) == 0 and int(info.n_used) == 6
    np.testing.assert_array_equal(np.asarray(info.used), MASK)


def test_all_keypoints_masked_is_predict_only():
    T_prior, P, z, Q = _scenario(8)
    s = state_of(T_prior, P)
    out, info = update(s, z, Q, X_O, K, np.zeros(N_KP, bool))
    assert_states_close(out, s, rtol=0, atol=0)
    assert not bool(info.applied) and int(info.n_used) == 0 and float(info.nis) == 0.0
    assert int(info.n_masked) == N_KP


def _corrupt(kind, z, Q, X, j, C):
    z, Q, X = z.copy(), Q.copy(), X.copy()
    if kind == "nan_z":
        z[j, 0] = np.nan
    elif kind == "inf_z":
        z[j, 1] = -np.inf
    elif kind == "nan_Q":
        Q[j, 0, 1] = Q[j, 1, 0] = np.nan
    elif kind == "inf_Q":
        Q[j, 1, 1] = np.inf
    elif kind == "non_pd_Q":
        Q[j] = [[1.0, 2.0], [2.0, 1.0]]
    elif kind == "non_symmetric_Q":  # its determinant and diagonal positive, not a covariance
        Q[j] = [[Q[j, 0, 0], Q[j, 0, 0]], [0.0, Q[j, 1, 1]]]
    elif kind == "behind_camera":
        X[j] = -0.5 * C[2]  # its camera-frame depth becomes t_z - 0.5 < 0
    return z, Q, X


INVALID_KINDS = ["nan_z", "inf_z", "nan_Q", "inf_Q", "non_pd_Q", "non_symmetric_Q", "behind_camera"]


@pytest.mark.parametrize("kind", INVALID_KINDS)
def test_invalid_keypoint_is_excluded_and_counted(kind):
    T_prior, P, z, Q = _scenario(9)
    j = 4
    zc, Qc, Xc = _corrupt(kind, z, Q, X_O, j, T_prior[:3, :3])
    s = state_of(T_prior, P)
    out, info = update(s, zc, Qc, Xc, K)
    keep = np.arange(N_KP) != j
    ref, _ = update(s, z[keep], Q[keep], X_O[keep], K)
    assert int(info.n_invalid) == 1 and int(info.n_used) == N_KP - 1 and not bool(info.used[j])
    assert all(np.all(np.isfinite(np.asarray(x))) for x in (out.t, out.C, out.P, info.nis))
    assert_states_close(out, ref)


@pytest.mark.parametrize("kind", INVALID_KINDS)
def test_all_keypoints_invalid_leaves_a_finite_state_unchanged(kind):
    T_prior, P, z, Q = _scenario(10)
    zc, Qc, Xc = z, Q, X_O
    for j in range(N_KP):
        zc, Qc, Xc = _corrupt(kind, zc, Qc, Xc, j, T_prior[:3, :3])
    s = state_of(T_prior, P)
    out, info = update(s, zc, Qc, Xc, K)
    assert int(info.n_invalid) == N_KP and not bool(info.applied)
    assert_states_close(out, s, rtol=0, atol=0)
    assert np.isfinite(float(info.nis))


def test_a_masked_invalid_keypoint_counts_as_masked_not_invalid():
    T_prior, P, z, Q = _scenario(11)
    z = z.copy()
    z[1] = np.nan
    _, info = update(state_of(T_prior, P), z, Q, X_O, K, MASK)
    assert int(info.n_masked) == 3 and int(info.n_invalid) == 0


# --------------------------------------------------------------------------------------------
# Long-run numerical health (float32) and statistical consistency (float64)
# --------------------------------------------------------------------------------------------

LONG_STEPS = 100_000
LONG_DT = 1.0 / 30.0


@jax.jit
def _closed_loop_truth(key):
    """Truth moved by PBVS toward a wandering goal (stays in view); commands and noisy pixels."""
    amp = jnp.array([0.03, 0.03, 0.05, 0.4, 0.4, 0.8])
    freq = jnp.array([1.0, 1.3, 0.7, 0.9, 1.1, 0.5]) * 2 * jnp.pi / 3000.0
    sd_px = 1.0

    def step(T, xs):
        k, key = xs
        T_goal = se3.exp(amp * jnp.sin(freq * k)) @ jnp.asarray(T_CO)
        v_c = control.pbvs_velocity(T, T_goal, 1.0)
        t, C = ekf.motion_model(T[:3, 3], T[:3, :3], v_c, LONG_DT)
        T = se3.from_rt(C, t)
        z = camera.project(K, X_O @ C.T + t) + sd_px * jax.random.normal(key, (N_KP, 2))
        return T, (v_c, z)

    keys = jax.random.split(key, LONG_STEPS)
    _, (v, z) = jax.lax.scan(
        step, jnp.asarray(T_CO), (jnp.arange(LONG_STEPS, dtype=jnp.float64), keys)
    )
    return v, z


@jax.jit
def _long_float32_run(state, v, z):
    Q = jnp.broadcast_to(jnp.eye(2, dtype=jnp.float32), (N_KP, 2, 2))
    X, K32 = jnp.asarray(X_O, jnp.float32), jnp.asarray(K, jnp.float32)
    eye3 = jnp.eye(3, dtype=jnp.float32)

    def step(carry, xs):
        s, all_finite, all_applied, min_eig, max_asym, max_orth = carry
        s = ekf.predict(s, xs[0], LONG_DT, 0.01, 0.02)
        s, info = ekf.update(s, xs[1], Q, X, K32)
        eig = jnp.linalg.eigvalsh(s.P)
        finite = (
            jnp.all(jnp.isfinite(s.t)) & jnp.all(jnp.isfinite(s.C)) & jnp.all(jnp.isfinite(s.P))
        )
        asym = jnp.max(jnp.abs(s.P - s.P.T)) / jnp.max(jnp.abs(s.P))
        orth = jnp.max(jnp.abs(s.C.T @ s.C - eye3))
        carry = (
            s,
            all_finite & finite,
            all_applied & info.applied,
            jnp.minimum(min_eig, eig[0] / eig[-1]),
            jnp.maximum(max_asym, asym),
            jnp.maximum(max_orth, orth),
        )
        return carry, None

    f32 = jnp.float32
    init = (state, jnp.bool_(True), jnp.bool_(True), f32(jnp.inf), f32(0.0), f32(0.0))
    carry, _ = jax.lax.scan(step, init, (v, z))
    return carry


@functools.cache
def _long_run():
    """The 1e5-cycle float32 filter on a closed-loop truth (computed once for its tests)."""
    v, z = _closed_loop_truth(jax.random.PRNGKey(0))
    s0 = state_of(T_CO, prior_covariance(0.005, 0.03), np.float32)
    return _long_float32_run(s0, jnp.asarray(v, jnp.float32), jnp.asarray(z, jnp.float32))


@pytest.mark.slow
def test_P_stays_symmetric_positive_definite_over_1e5_float32_cycles():
    s, all_finite, all_applied, min_rel_eig, max_asym, _ = _long_run()
    assert s.P.dtype == jnp.float32
    assert bool(all_finite) and bool(all_applied)
    assert float(min_rel_eig) > 0.0  # the smallest eigenvalue stayed positive at every step
    assert float(max_asym) < 1e-6
    P = np.asarray(s.P, np.float64)
    np.linalg.cholesky(P)
    assert np.linalg.eigvalsh(P).min() > 0


def test_C_stays_orthonormal_over_1e5_float32_cycles():
    # Without re-orthonormalisation, exp(dx^) C and R C drift off SO(3) by float32 rounding
    # at every cycle (about 1e-5 in 1e4 compositions); with it the error stays at rounding.
    *_, max_orth = _long_run()
    assert float(max_orth) < 2e-6


def test_C_stays_orthonormal_over_1e4_float32_predictions_without_updates():
    # The part out of view: the filter only predicts, composing exp(-w dt) C every cycle.
    v = jax.random.normal(jax.random.PRNGKey(1), (10_000, 6), jnp.float32) * 0.3
    s0 = state_of(T_CO, prior_covariance(0.005, 0.03), np.float32)

    @jax.jit
    def run(s, v):
        def step(s, v_k):
            s = ekf.predict(s, v_k, LONG_DT, 0.01, 0.02)
            return s, jnp.max(jnp.abs(s.C.T @ s.C - jnp.eye(3, dtype=s.C.dtype)))

        return jax.lax.scan(step, s, v)[1].max()

    assert float(run(s0, v)) < 2e-6


NEES_RUNS, NEES_STEPS, NEES_DT = 200, 50, 0.05
NEES_SV, NEES_SW = 0.02, 0.1


def _nees_inputs():
    rng = np.random.default_rng(2024)
    P0 = prior_covariance(0.005, 0.03)
    e0 = rng.multivariate_normal(np.zeros(6), P0, NEES_RUNS)
    T_est = np.stack([perturb(T_CO, -e) for e in e0])
    Q = pixel_covariances(rng, N_KP, 0.5, 2.0)
    n = rng.standard_normal((NEES_RUNS, NEES_STEPS, 6)) * np.array([NEES_SV] * 3 + [NEES_SW] * 3)
    xi = rng.standard_normal((NEES_RUNS, NEES_STEPS, N_KP, 2))
    k = np.arange(NEES_STEPS) * NEES_DT
    w = 2 * np.pi / 2.5
    v_c = np.stack(
        [0.02 * np.sin(w * k), 0.02 * np.cos(w * k), 0.01 * np.ones_like(k),
         0.2 * np.cos(w * k), -0.2 * np.sin(w * k), 0.3 * np.ones_like(k)],
        axis=-1,
    )  # fmt: skip
    return T_est, P0, Q, n, xi, v_c


@jax.jit(static_argnames=("propagation",))
def _nees_monte_carlo(T_est, P0, Q, n, xi, v_c, propagation):
    L = jnp.linalg.cholesky(Q)

    def run(T_est, n, xi):
        def step(carry, xs):
            T_true, s = carry
            v, n_k, xi_k = xs
            t, C = ekf.motion_model(T_true[:3, 3], T_true[:3, :3], v, NEES_DT, noise=n_k)
            T_true = se3.from_rt(C, t)
            s = ekf.predict(s, v, NEES_DT, NEES_SV, NEES_SW, propagation)
            z = camera.project(K, X_O @ C.T + t) + (L @ xi_k[..., None])[..., 0]
            s, _ = ekf.update(s, z, Q, X_O, K)
            return (T_true, s), ekf.nees(T_true, s)

        _, nees = jax.lax.scan(step, (jnp.asarray(T_CO), ekf.init(T_est, P0)), (v_c, n, xi))
        return nees

    return jax.vmap(run)(T_est, n, xi)  # (runs, steps)


@pytest.mark.slow
def test_nees_of_consistent_propagation_is_chi_square_consistent():
    inputs = _nees_inputs()
    lo, hi = (stats.chi2.ppf(q, 6 * NEES_RUNS) / NEES_RUNS for q in (0.005, 0.995))
    summary = {}
    for propagation in ("consistent", "paper"):
        anees = np.asarray(_nees_monte_carlo(*inputs, propagation=propagation)).mean(0)
        inside = float(np.mean((anees >= lo) & (anees <= hi)))
        summary[propagation] = (anees, inside)
        print(
            f"\nNEES ({propagation}): mean over steps {anees.mean():.3f} (6 expected), "
            f"min {anees.min():.3f}, max {anees.max():.3f}, "
            f"{100 * inside:.0f}% of {NEES_STEPS} steps in the 99% band [{lo:.3f}, {hi:.3f}] "
            f"({NEES_RUNS} runs)"
        )
    assert summary["consistent"][1] >= 0.9


# --------------------------------------------------------------------------------------------
# jit, vmap, dtypes
# --------------------------------------------------------------------------------------------


def _trials(dtype, count=5, seed=12):
    """A batch of independent trial inputs (a dict of stacked arrays) and the shared constants."""
    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(count):
        T = perturb(T_CO, rng.normal(0, [0.01] * 3 + [0.1] * 3))
        P = random_spd(rng, 6, cond=50, scale=1e-4)
        Q = pixel_covariances(rng, N_KP)
        z = noisy_keypoints(rng, perturb(T, rng.normal(0, [0.003] * 3 + [0.01] * 3)), Q)
        z[rng.integers(N_KP)] += 100.0  # one outlier for the gate
        rows.append(
            dict(
                T=T, t=T[:3, 3], C=T[:3, :3], P=P, z=z, Q=Q,
                mask=rng.random(N_KP) > 0.2,
                v=rng.normal(0, [0.05] * 3 + [0.3] * 3),
                dt=rng.uniform(0.01, 0.1),
                n=rng.normal(0, [0.01] * 3 + [0.05] * 3),
                dx=rng.normal(0, [0.01] * 3 + [0.05] * 3),
            )
        )  # fmt: skip
    cast = {k: (lambda a: a) if k == "mask" else (lambda a: np.asarray(a, dtype)) for k in rows[0]}
    batch = {k: cast[k](np.stack([r[k] for r in rows])) for k in rows[0]}
    consts = dict(X=np.asarray(X_O, dtype), K=np.asarray(K, dtype))
    return batch, consts


def _st(a):
    return ekf.EKFState(t=a["t"], C=a["C"], P=a["P"])


EKF_CASES = {
    "init": lambda a, c: ekf.init(a["T"], a["P"]),
    "pose": lambda a, c: ekf.pose(_st(a)),
    "retract": lambda a, c: ekf.retract(a["t"], a["C"], a["dx"]),
    "motion_model": lambda a, c: ekf.motion_model(a["t"], a["C"], a["v"], a["dt"], noise=a["n"]),
    "transition_jacobians_consistent": lambda a, c: ekf.transition_jacobians(
        a["t"], a["C"], a["v"], a["dt"]
    ),
    "transition_jacobians_paper": lambda a, c: ekf.transition_jacobians(
        a["t"], a["C"], a["v"], a["dt"], "paper"
    ),
    "measurement_jacobian": lambda a, c: ekf.measurement_jacobian(a["t"], a["C"], c["X"], c["K"]),
    "predict_consistent": lambda a, c: ekf.predict(_st(a), a["v"], a["dt"], 0.01, 0.02),
    "predict_paper": lambda a, c: ekf.predict(_st(a), a["v"], a["dt"], 0.01, 0.02, "paper"),
    "update": lambda a, c: ekf.update(_st(a), a["z"], a["Q"], c["X"], c["K"]),
    "update_masked_gated_iterated": lambda a, c: ekf.update(
        _st(a), a["z"], a["Q"], c["X"], c["K"], a["mask"], gate=0.99, iterations=3
    ),
    "error": lambda a, c: ekf.error(a["T"], _st(a)),
    "nees": lambda a, c: ekf.nees(a["T"], _st(a)),
}


def _assert_trees_close(got, want, rtol, atol):
    got_leaves, got_def = jax.tree_util.tree_flatten(got)
    want_leaves, want_def = jax.tree_util.tree_flatten(want)
    assert got_def == want_def
    for g, w in zip(got_leaves, want_leaves, strict=True):
        assert g.dtype == w.dtype
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=rtol, atol=atol)


@pytest.mark.slow
@pytest.mark.parametrize("name", list(EKF_CASES))
def test_jit_vmap_over_trials_equals_python_loop(name):
    f = EKF_CASES[name]
    batch, consts = _trials(np.float64)
    batched = jax.jit(jax.vmap(lambda a: f(a, consts)))(batch)
    single = jax.jit(lambda a: f(a, consts))  # one trial at a time, compiled once
    rows = [single(jax.tree_util.tree_map(lambda x, i=i: x[i], batch)) for i in range(5)]
    looped = jax.tree_util.tree_map(lambda *xs: np.stack(xs), *rows)
    _assert_trees_close(batched, looped, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("name", list(EKF_CASES))
def test_float32_inputs_give_float32_outputs(name):
    f = EKF_CASES[name]
    batch, consts = _trials(np.float32)
    single = jax.tree_util.tree_map(lambda x: x[0], batch)
    for out in (
        jax.eval_shape(lambda a: f(a, consts), single),
        jax.eval_shape(jax.vmap(lambda a: f(a, consts)), batch),
    ):
        for leaf in jax.tree_util.tree_leaves(out):
            if jnp.issubdtype(leaf.dtype, jnp.floating):
                assert leaf.dtype == jnp.float32, (name, leaf)


def test_float32_update_is_finite_and_close_to_float64():
    batch, consts = _trials(np.float32)
    a32 = jax.tree_util.tree_map(lambda x: x[0], batch)
    a64 = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64) if x.dtype != bool else x, a32)
    s32, _ = update(_st(a32), a32["z"], a32["Q"], consts["X"], consts["K"])
    s64, _ = update(_st(a64), a64["z"], a64["Q"], X_O, K)
    np.testing.assert_allclose(np.asarray(s32.t, np.float64), np.asarray(s64.t), atol=1e-5)
    np.testing.assert_allclose(
        np.asarray(s32.P, np.float64), np.asarray(s64.P), rtol=1e-2, atol=1e-9
    )


# --------------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------------


def _good():
    T_prior, P, z, Q = _scenario(13)
    return state_of(T_prior, P), z, Q


BAD_UPDATE = {
    "z (N,3)": (dict(z=lambda z: np.zeros((N_KP, 3))), "z"),
    "z int": (dict(z=lambda z: z.astype(np.int32)), "z"),
    "Q (N,2)": (dict(Q=lambda Q: Q[:, 0, :]), "Q"),
    "Q int": (dict(Q=lambda Q: np.ones((N_KP, 2, 2), np.int64)), "Q"),
    "X_o other N": (dict(X=lambda X: X[:-1]), "X_o"),
    "X_o int": (dict(X=lambda X: (X * 100).astype(np.int64)), "X_o"),
    "K (3,4)": (dict(K=lambda K_: np.zeros((3, 4))), "K"),
    "K int": (dict(K=lambda K_: K_.astype(np.int64)), "K"),
    "mask (N-1,)": (dict(mask=lambda m: np.ones(N_KP - 1, bool)), "mask"),
    "iterations 0": (dict(iterations=lambda i: 0), "iterations"),
    "iterations True": (dict(iterations=lambda i: True), "iterations"),
    "iterations 2.0": (dict(iterations=lambda i: 2.0), "iterations"),
    "gate 1.5": (dict(gate=lambda g: 1.5), "gate"),
}


@pytest.mark.parametrize("case", list(BAD_UPDATE))
def test_update_rejects_bad_input_naming_the_argument(case):
    s, z, Q = _good()
    args = dict(z=z, Q=Q, X=X_O, K=K, mask=None, iterations=1, gate=None)
    change, match = BAD_UPDATE[case]
    for key, fn in change.items():
        args[key] = fn(args[key])
    with pytest.raises(ValueError, match=match):  # at trace time: the checks are static
        update(
            s,
            args["z"],
            args["Q"],
            args["X"],
            args["K"],
            args["mask"],
            gate=args["gate"],
            iterations=args["iterations"],
        )


@pytest.mark.parametrize(
    "v_c, match",
    [(np.zeros(5), "v_c"), (np.zeros((6, 1)), "v_c"), (np.zeros(6, np.int32), "v_c")],
)
def test_predict_rejects_bad_velocity_naming_it(v_c, match):
    s, _, _ = _good()
    with pytest.raises(ValueError, match=match):
        ekf.predict(s, v_c, 0.05, 0.01, 0.01)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(dt=np.full(2, 0.05)), r"^dt must be a scalar"),
        (dict(dt=np.full(3, 0.05)), r"^dt must be a scalar"),  # broadcast silently before
        (dict(sigma_v=np.full(2, 0.01)), r"^sigma_v must be a scalar or have shape \(3,\)"),
        (dict(sigma_w=np.ones((3, 3))), r"^sigma_w must be a scalar or have shape \(3,\)"),
    ],
)
def test_predict_rejects_bad_step_or_noise_naming_it(kw, match):
    s, _, _ = _good()
    args = dict(dt=0.05, sigma_v=0.01, sigma_w=0.01) | kw
    with pytest.raises(ValueError, match=match):
        ekf.predict(s, np.zeros(6), **args)


def test_predict_takes_per_axis_noise_as_three_scalars_would():
    s, _, _ = _good()
    v = np.array([0.05, -0.02, 0.01, 0.1, 0.0, -0.2])
    one = ekf.predict(s, v, 0.05, 0.01, 0.02)
    per_axis = ekf.predict(s, v, 0.05, np.full(3, 0.01), np.full(3, 0.02))
    np.testing.assert_array_equal(np.asarray(one.P), np.asarray(per_axis.P))
    anisotropic = ekf.predict(s, v, 0.05, np.array([0.01, 0.01, 0.05]), 0.02)
    assert float(anisotropic.P[2, 2]) > float(one.P[2, 2])
    assert float(anisotropic.P[0, 0]) == pytest.approx(float(one.P[0, 0]), rel=1e-12)


def test_pose_of_something_that_is_not_a_state_names_the_argument():
    with pytest.raises(ValueError, match=r"^state must be an EKFState"):
        ekf.pose((np.zeros(3), np.eye(3)))


@pytest.mark.parametrize(
    "T_co, P0, match",
    [
        (T_CO, np.eye(5), "P0"),
        (T_CO, np.ones(5), "P0"),
        (T_CO, np.eye(6, dtype=np.int64), "P0"),
        (T_CO, np.ones(6, np.int32), "P0"),
        (T_CO, np.array([1e-4] * 3 + [0.0] * 3), "positive definite"),
        (T_CO, -np.eye(6), "positive definite"),
        (T_CO[:3], np.eye(6), "T_co"),
        (np.eye(4, dtype=np.int64), np.eye(6), "T_co"),
    ],
)
def test_init_rejects_bad_pose_or_covariance_naming_it(T_co, P0, match):
    with pytest.raises(ValueError, match=match):
        ekf.init(T_co, P0)


def test_filter_functions_reject_a_state_with_a_bad_covariance_shape():
    s = ekf.EKFState(t=jnp.zeros(3), C=jnp.eye(3), P=jnp.eye(5))
    with pytest.raises(ValueError, match="state.P"):
        ekf.predict(s, np.zeros(6), 0.05, 0.01, 0.01)
    with pytest.raises(ValueError, match="state.P"):
        ekf.update(s, np.zeros((N_KP, 2)), IDENTITY_Q, X_O, K)


@pytest.mark.parametrize(
    "fn, args, match",
    [
        (ekf.retract, (np.zeros(3), np.eye(3), np.zeros(3)), "dx"),
        (ekf.retract, (np.zeros(2), np.eye(3), np.zeros(6)), "t"),
        (ekf.motion_model, (np.zeros(3), np.eye(3), np.zeros(3), 0.1), "v_c"),
        (ekf.transition_jacobians, (np.zeros(3), np.eye(2), np.zeros(6), 0.1), "C"),
        (ekf.measurement_jacobian, (np.zeros(3), np.eye(3), np.zeros((8, 2)), K), "X_o"),
        (ekf.error, (np.eye(3), ekf.init(T_CO, np.ones(6))), "T_true"),
    ],
)
def test_model_functions_reject_bad_shapes_naming_the_argument(fn, args, match):
    with pytest.raises(ValueError, match=match):
        fn(*args)
