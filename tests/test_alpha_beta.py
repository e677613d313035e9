"""The alpha-beta pose filter (jaxvs.alpha_beta) and PBVS on it (the ``pbvs-ab`` baseline)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvs import alpha_beta, detector, evaluation, se3, servo, so3

DT = 1 / 30


def _pose(t, phi):
    return jnp.asarray(t, jnp.float64), so3.exp(jnp.asarray(phi, jnp.float64))


def test_gains_one_and_zero_pass_the_measurement_through():
    st = alpha_beta.init(*_pose([0, 0, 0.3], [0, 0, 0]))
    t_m, C_m = _pose([0.01, -0.02, 0.31], [0.1, -0.05, 0.2])
    new = alpha_beta.update(st, t_m, C_m, jnp.array(True), DT, 1.0, 0.0)
    np.testing.assert_allclose(new.t, t_m, atol=1e-12)
    np.testing.assert_allclose(new.C, C_m, atol=1e-12)
    np.testing.assert_allclose(new.w, 0.0, atol=1e-12)
    assert alpha_beta.variance_factor(1.0, 0.0) == pytest.approx(1.0)


def test_it_locks_onto_a_constant_velocity_motion_without_lag():
    v = np.array([0.02, -0.01, 0.03])  # m/s
    w = np.array([0.0, 0.1, -0.2])  # rad/s, applied as exp((w t)^) C0
    t0, C0 = np.array([0.0, 0.0, 0.3]), np.eye(3)
    st = alpha_beta.init(jnp.asarray(t0), jnp.asarray(C0))
    update = jax.jit(alpha_beta.update, static_argnums=(4, 5, 6))
    for k in range(1, 200):
        t_m = jnp.asarray(t0 + v * k * DT)
        C_m = so3.exp(jnp.asarray(w * k * DT)) @ jnp.asarray(C0)
        st = update(st, t_m, C_m, jnp.array(True), DT, 0.5, 0.5**2 / 1.5)
    np.testing.assert_allclose(st.t, t_m, atol=1e-9)
    np.testing.assert_allclose(st.C, C_m, atol=1e-9)
    np.testing.assert_allclose(st.w, np.concatenate([v, w]), atol=1e-7)


def test_on_a_still_pose_it_shrinks_white_noise_by_the_steady_state_factor():
    alpha, beta = 0.5, 0.5**2 / 1.5
    rng = np.random.default_rng(0)
    sigma = 1e-3
    t_true, C_true = _pose([0.0, 0.0, 0.3], [0.2, 0.1, 0.0])
    st = alpha_beta.init(t_true, C_true)

    def body(st, noise):
        t_m = t_true + noise[:3]
        C_m = so3.exp(noise[3:]) @ C_true
        st = alpha_beta.update(st, t_m, C_m, jnp.array(True), DT, alpha, beta)
        err = jnp.concatenate([st.t - t_true, so3.log(st.C @ C_true.T)])
        return st, err

    noise = jnp.asarray(rng.normal(0.0, sigma, (40000, 6)))
    _, err = jax.lax.scan(body, st, noise)
    ratio = np.var(np.asarray(err)[1000:], axis=0) / sigma**2
    np.testing.assert_allclose(ratio, alpha_beta.variance_factor(alpha, beta), rtol=0.05)
    assert alpha_beta.variance_factor(alpha, beta) < 0.5  # it does smooth


def test_a_frame_without_a_measurement_coasts_on_the_prediction():
    st = alpha_beta.AlphaBetaState(
        t=jnp.array([0.0, 0.0, 0.3]), C=jnp.eye(3), w=jnp.array([0.03, 0, 0, 0, 0, 0.3])
    )
    far, C_far = _pose([5.0, 5.0, 5.0], [1.0, 0, 0])
    new = alpha_beta.update(st, far, C_far, jnp.array(False), DT, 0.5, 0.1)
    t_p, C_p = alpha_beta.predict(st, DT)
    np.testing.assert_allclose(new.t, t_p, atol=1e-15)
    np.testing.assert_allclose(new.C, C_p, atol=1e-15)
    np.testing.assert_allclose(new.w, st.w, atol=1e-15)
    nan = alpha_beta.update(st, jnp.full(3, jnp.nan), C_far, jnp.array(True), DT, 0.5, 0.1)
    assert np.all(np.isfinite(np.asarray(nan.t))) and np.all(np.isfinite(np.asarray(nan.w)))


def test_gains_outside_the_stability_region_are_refused_by_name():
    for a, b, word in [(0.0, 0.1, "alpha"), (1.5, 0.1, "alpha"), (0.5, -0.1, "beta"),
                       (0.5, 3.0, "beta"), (float("nan"), 0.1, "alpha")]:  # fmt: skip
        with pytest.raises(ValueError, match=word):
            alpha_beta.check_gains(a, b)


# PBVS on the filter


def _scene(noise, seed=0):
    """Keypoint frames of a still part with white pixel noise (the synthetic detector's)."""
    from jaxvs import objects

    obj = objects.get("gear")
    X = jnp.asarray(obj.keypoints, jnp.float64)
    K = jnp.array([[615.0, 0, 319.5], [0, 615.0, 239.5], [0, 0, 1]], jnp.float64)
    T = se3.from_rt(so3.exp(jnp.array([0.1, -0.2, 0.05])), jnp.array([0.01, -0.01, 0.25]))
    uv, _ = detector.project_model(T, X, K)
    rng = np.random.default_rng(seed)
    frames = []
    for _ in range(60):
        z = uv + jnp.asarray(rng.normal(0, noise, uv.shape))
        Q = jnp.broadcast_to(noise**2 * jnp.eye(2), (X.shape[0], 2, 2))
        frames.append(
            detector.Measurement(
                z=z, Q=Q, mask=jnp.ones(X.shape[0], bool), frame_ok=jnp.array(True)
            )
        )
    return X, K, T, frames


@pytest.mark.slow
def test_pbvs_on_alpha_beta_with_unit_gains_is_pbvs():
    X, K, T, frames = _scene(1.0)
    T_cdo = se3.from_rt(jnp.eye(3), jnp.array([0.0, 0.0, 0.2]))
    plain = servo.pbvs_controller(X, K, robust="cauchy")
    ab = servo.pbvs_controller(X, K, robust="cauchy", alpha_beta=(1.0, 0.0), dt=DT)
    s_p, s_a = plain.init(T_cdo, frames[0]), ab.init(T_cdo, frames[0])
    step_p, step_a = jax.jit(plain.step), jax.jit(ab.step)
    for m in frames[1:6]:
        s_p, v_p, _ = step_p(s_p, m)
        s_a, v_a, _ = step_a(s_a, m)
        np.testing.assert_allclose(v_a, v_p, atol=1e-9)


@pytest.mark.slow
def test_pbvs_on_alpha_beta_commands_a_steadier_velocity_than_pbvs():
    X, K, T, frames = _scene(2.0)
    T_cdo = se3.from_rt(jnp.eye(3), jnp.array([0.0, 0.0, 0.2]))
    opts = evaluation.METHODS["pbvs-ab"][1]
    plain = servo.pbvs_controller(X, K, robust="cauchy")
    ab = servo.make_controller("pbvs", X, K, DT, **opts)
    s_p, s_a = plain.init(T_cdo, frames[0]), ab.init(T_cdo, frames[0])
    v_ps, v_as = [], []
    step_p, step_a = jax.jit(plain.step), jax.jit(ab.step)
    for m in frames[1:]:
        s_p, v_p, _ = step_p(s_p, m)
        s_a, v_a, ex = step_a(s_a, m)
        v_ps.append(v_p)
        v_as.append(v_a)
        assert bool(ex.ok)
    # The part holds still: the frame-to-frame jitter of the command is the noise's.
    jitter_p = np.std(np.diff(np.asarray(v_ps)[20:], axis=0), axis=0)
    jitter_a = np.std(np.diff(np.asarray(v_as)[20:], axis=0), axis=0)
    assert np.all(jitter_a < 0.7 * jitter_p), (jitter_a, jitter_p)


@pytest.mark.slow
def test_pbvs_on_alpha_beta_stops_after_lost_frames_and_restarts_on_a_pose():
    X, K, T, frames = _scene(1.0)
    T_cdo = se3.from_rt(jnp.eye(3), jnp.array([0.0, 0.0, 0.2]))
    ctrl = servo.pbvs_controller(X, K, robust="cauchy", alpha_beta=(0.5, 0.1), dt=DT,
                                 lost_frames=3)  # fmt: skip
    gone = detector.Measurement(
        z=frames[0].z, Q=frames[0].Q, mask=jnp.zeros(X.shape[0], bool), frame_ok=jnp.array(False)
    )
    s = ctrl.init(T_cdo, frames[0])
    step = jax.jit(ctrl.step)
    s, v, ex = step(s, frames[1])
    assert bool(ex.ok) and np.linalg.norm(v) > 0
    for k in range(3):  # coasting, then stopped at the third lost frame
        s, v, ex = step(s, gone)
        assert bool(ex.ok) == (k < 2)
        assert (np.linalg.norm(v) > 0) == (k < 2)
    s, v, ex = step(s, frames[2])  # a pose again: restarted at that pose, at rest
    assert bool(ex.ok)
    np.testing.assert_allclose(s.aux[0].w, 0.0)


def test_pbvs_alpha_beta_options_are_checked_by_name():
    X, K, _, _ = _scene(1.0)
    with pytest.raises(ValueError, match="dt"):
        servo.pbvs_controller(X, K, alpha_beta=(0.5, 0.1))
    with pytest.raises(ValueError, match="alpha_beta"):
        servo.pbvs_controller(X, K, alpha_beta=(0.5,), dt=DT)
    with pytest.raises(ValueError, match="beta"):
        servo.pbvs_controller(X, K, alpha_beta=(0.5, 9.0), dt=DT)
    with pytest.raises(ValueError, match="lost_frames"):
        servo.pbvs_controller(X, K, alpha_beta=(0.5, 0.1), dt=DT, lost_frames=0)
