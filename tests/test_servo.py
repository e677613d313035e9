"""Specification of jaxvs.servo (controllers, closed-loop episodes, stop logic, scoring) and
jaxvs.worlds.free_camera.

Episodes run in float32 (the default use) on the kinematic free camera with the synthetic
detector (sigma = 1 px). Compiling an episode is costly, so each method's batched episode is
compiled once (``functools.cache``) and shared by every test that needs it; the batch holds a moderate hand-built trial, a trial whose object is behind the camera (it can never
converge) and six trials from the paper's sampler.
"""

import dataclasses
import functools
import inspect

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from helpers import X_O, K, pose, prior_covariance, rot, rotvec

from jaxvs import camera, control, detector, ekf, ibvs, metrics, se3, servo, trials, worlds

F32 = np.float32
X32 = jnp.asarray(X_O, F32)
K32 = jnp.asarray(K, F32)
CFG = servo.EpisodeConfig(steps=200)
NOISE = detector.SyntheticNoise(sigma_px=1.0)
WORLD = worlds.free_camera()
KEY = jax.random.PRNGKey(1)
DIAMETER = float(np.max(np.linalg.norm(X_O[:, None] - X_O[None], axis=-1)))
MODERATE, BEHIND = 0, 1  # indices of the hand-built trials in the batch


def detect(k, T_co):
    return detector.synthetic(k, T_co, X32, K32, NOISE)


def _moderate_trial():
    """Desired camera 15 cm above, start ~5 cm away and turned by 20 degrees."""
    T_ocd = np.asarray(trials.camera_above([0.01, -0.01, 0.0], 0.15, jnp.float64))
    T_oc = np.asarray(trials.camera_above([0.03, -0.02, 0.0], 0.19, jnp.float64))
    axis = np.array([1.0, -0.5, 0.7])
    T_oc = T_oc @ pose(rot(np.deg2rad(20.0) * axis / np.linalg.norm(axis)), np.zeros(3))
    return np.linalg.inv(T_oc), np.linalg.inv(T_ocd)


def _behind_trial():
    """The object 30 cm behind the camera: no keypoint is ever seen."""
    T_co = pose(np.eye(3), [0.0, 0.0, -0.3])
    _, T_cdo = _moderate_trial()
    return T_co, T_cdo


@functools.cache
def batch_trials():
    sample = jax.jit(trials.sample_batch, static_argnums=1)
    sampled = jax.device_get(sample(jax.random.PRNGKey(0), 6, X32, K32))
    hand = [_moderate_trial(), _behind_trial()]
    T_co = np.concatenate([np.array([h[0] for h in hand]), np.asarray(sampled.T_co)])
    T_cdo = np.concatenate([np.array([h[1] for h in hand]), np.asarray(sampled.T_cdo)])
    in_view = np.concatenate([[True, False], np.asarray(sampled.in_view)])
    return trials.Trial(
        T_co=jnp.asarray(T_co, F32), T_cdo=jnp.asarray(T_cdo, F32), in_view=jnp.asarray(in_view)
    )


def trial_at(i):
    return jax.tree.map(lambda x: x[i], batch_trials())


def controller(method):
    return servo.make_controller(method, X32, K32, CFG.dt)


@functools.cache
def batch_episodes(method):
    """``servo.run`` over the batch for one method (compiled once per method)."""
    f = jax.jit(lambda k, trs: servo.run(k, trs, WORLD, detect, controller(method), CFG))
    return jax.device_get(f(KEY, batch_trials()))


def ep_at(ep, i):
    return jax.tree.map(lambda x: x[i], ep)


_score_one = jax.jit(lambda ep, tr: servo.score(ep, tr, X32, DIAMETER, CFG))
_score_batch = jax.jit(jax.vmap(lambda ep, tr: servo.score(ep, tr, X32, DIAMETER, CFG)))


def _score(ep, trial):
    return jax.device_get(_score_one(ep, trial))


# --------------------------------------------------------------------------------------------
# Closed loop
# --------------------------------------------------------------------------------------------


def test_moderate_trial_is_in_view_and_sizeable():
    T_co, T_cdo = _moderate_trial()
    p = X_O @ T_co[:3, :3].T + T_co[:3, 3]
    uv = p[:, :2] / p[:, 2:] @ K[:2, :2].T + K[:2, 2]
    assert np.all(p[:, 2] > 0.1)
    assert np.all((uv >= 0) & (uv < [NOISE.width, NOISE.height]))
    T_cdc = T_cdo @ np.linalg.inv(T_co)
    te0 = np.linalg.norm(T_cdc[:3, 3])
    re0 = np.rad2deg(np.linalg.norm(rotvec(T_cdc[:3, :3])))
    assert 0.03 < te0 < 0.1 and 15.0 < re0 < 25.0


@pytest.mark.slow
@pytest.mark.parametrize("method", servo.METHODS)
def test_episode_converges_from_a_moderate_start(method):
    ep = ep_at(batch_episodes(method), MODERATE)
    sc = _score(ep, trial_at(MODERATE))
    assert bool(ep.converged)
    assert sc["te"] < 0.01
    assert np.rad2deg(sc["re"]) < 2.0
    assert bool(sc["success"])
    assert int(ep.steps_run) < CFG.steps


@pytest.mark.slow
@pytest.mark.parametrize("method", servo.METHODS)
def test_episodes_converge_on_the_sampled_trials(method):
    # The six sampler trials of seed 0 (rotations up to 75 degrees per axis): all converge for
    # every method in 200 steps (this is a regression check of the closed loop, not a claim
    # about the methods' success rates).
    ep = batch_episodes(method)
    tr = batch_trials()
    sc = jax.device_get(_score_batch(ep, tr))
    idx = np.arange(2, 8)
    assert np.all(np.asarray(ep.converged)[idx])
    assert np.all(np.asarray(sc["success"])[idx])
    assert np.all(np.asarray(sc["te"])[idx] < 0.01)
    assert np.all(np.rad2deg(np.asarray(sc["re"])[idx]) < 2.0)


@functools.cache
def loop_episodes(method):
    f = jax.jit(lambda k, tr: servo.episode(k, tr, WORLD, detect, controller(method), CFG))
    trs = batch_trials()
    B = trs.T_co.shape[0]
    keys = jax.random.split(KEY, B)
    return [jax.device_get(f(keys[i], trial_at(i))) for i in range(B)]


@pytest.mark.slow
def test_vmapped_run_equals_per_trial_episode_loop():
    method = "ekf"
    ep_b = batch_episodes(method)
    loop = loop_episodes(method)
    for i, ep_i in enumerate(loop):
        got = ep_at(ep_b, i)
        assert bool(got.converged) == bool(ep_i.converged), i
        assert int(got.steps_run) == int(ep_i.steps_run), i
        np.testing.assert_array_equal(got.active, ep_i.active)
        np.testing.assert_array_equal(got.n_used, ep_i.n_used)
        np.testing.assert_allclose(got.T_co, ep_i.T_co, atol=1e-5)
        np.testing.assert_allclose(got.v, ep_i.v, atol=1e-5)
        np.testing.assert_allclose(got.T_co_final, ep_i.T_co_final, atol=1e-5)


# --------------------------------------------------------------------------------------------
# Stop logic
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", servo.METHODS)
def test_after_convergence_velocity_is_zero_and_world_frozen(method):
    ep_all = batch_episodes(method)
    for i in np.flatnonzero(np.asarray(ep_all.converged)):
        ep = ep_at(ep_all, i)
        n = int(ep.steps_run)
        active = np.asarray(ep.active)
        # Active exactly for the first steps_run steps.
        np.testing.assert_array_equal(active, np.arange(CFG.steps) < n)
        assert n == int(active.sum())
        # Convergence: the last `window` active steps all had data, and their mean twist is
        # under tolerance; that mean is the final twist (it was not applied).
        v = np.asarray(ep.v)
        last = slice(n - CFG.window, n)
        assert np.all(np.asarray(ep.ok)[last])
        np.testing.assert_allclose(ep.v_final, v[last].mean(0), rtol=1e-5, atol=1e-7)
        assert np.linalg.norm(v[last, :3].mean(0)) < CFG.v_tol_lin
        assert np.linalg.norm(v[last, 3:].mean(0)) < CFG.v_tol_ang
        # It stopped at the first step where that held (checked in float64 with a margin for
        # the float32 rounding of the mean).
        for k in range(CFG.window - 1, n - 1):
            w = v[k - CFG.window + 1 : k + 1].astype(np.float64).mean(0)
            ok_window = np.all(np.asarray(ep.ok)[k - CFG.window + 1 : k + 1])
            clearly_small = (np.linalg.norm(w[:3]) < 0.999 * CFG.v_tol_lin) & (
                np.linalg.norm(w[3:]) < 0.999 * CFG.v_tol_ang
            )
            assert not (ok_window and clearly_small), (i, k)
        # Frozen: zero velocity recorded, and the pose no longer moves.
        np.testing.assert_array_equal(v[n:], 0.0)
        T = np.asarray(ep.T_co)
        np.testing.assert_array_equal(T[n - 1 :], np.broadcast_to(T[n - 1], T[n - 1 :].shape))
        np.testing.assert_array_equal(ep.T_co_final, T[n - 1])


@pytest.mark.slow
def test_engine_tells_a_detector_which_steps_it_discards():
    """``Detector.measure_active`` is told ``active`` False exactly after the stop, and what it
    returns then (here keypoints 50 px off, with their nominal covariance) never reaches the
    episode."""
    seen = []

    def measure_active(state, key, T_co, active):
        jax.debug.callback(lambda a: seen.append(bool(a)), active)
        m = detect(key, T_co)
        z = jnp.where(active, m.z, m.z + 50.0)
        return state, detector.Measurement(z=z, Q=m.Q, mask=m.mask, frame_ok=m.frame_ok)

    plain = detector.stateless(detect)
    told = plain._replace(measure_active=measure_active)
    tr, ctrl = trial_at(MODERATE), controller("ekf")
    run = lambda det: jax.device_get(  # noqa: E731
        jax.jit(lambda k: servo.episode(k, tr, WORLD, det, ctrl, CFG))(KEY)
    )
    ep_plain, ep_told = run(plain), run(told)
    assert bool(ep_plain.converged) and int(ep_plain.steps_run) < CFG.steps
    np.testing.assert_array_equal(seen, np.asarray(ep_plain.active))
    for name in ("T_co", "v", "active", "T_co_final", "v_final", "converged", "steps_run"):
        np.testing.assert_array_equal(getattr(ep_told, name), getattr(ep_plain, name), name)


# --------------------------------------------------------------------------------------------
# Perception guided by control (Detector.measure_guided, Controller.prior)
# --------------------------------------------------------------------------------------------

GUIDED_CFG = dataclasses.replace(CFG, steps=12)  # too short to converge: every frame active


def _exact(T_co):
    """The model keypoints' true projections at ``T_co`` (no noise), each reported with a 1 px^2
    covariance."""
    uv, _ = detector.project_model(T_co, X32, K32)
    n = uv.shape[0]
    Q = jnp.broadcast_to(jnp.eye(2, dtype=F32), (n, 2, 2))
    return detector.Measurement(z=uv, Q=Q, mask=jnp.ones(n, bool), frame_ok=jnp.array(True))


@functools.cache
def guided_episode(method):
    """``method`` on the moderate trial (``GUIDED_CFG``) with exact keypoints, from a detector
    whose ``measure_guided`` records what it is given: ``(episode, rows)``, one row per frame in
    frame order, ``(frame, active, true T_co, prior)`` (the prior as NumPy arrays)."""
    rows = []

    def record(frame, active, T_co, prior):
        rows.append((int(frame), bool(active), np.asarray(T_co), jax.tree.map(np.asarray, prior)))

    def measure_guided(frame, key, T_co, prior, active):  # state: the frame counter
        jax.debug.callback(record, frame, active, T_co, prior)
        return frame + 1, _exact(T_co)

    det = detector.Detector(
        init=lambda key, trial: jnp.zeros((), jnp.int32),
        measure=lambda frame, key, T_co: (frame, _exact(T_co)),
        measure_guided=measure_guided,
    )
    ctrl, tr = controller(method), trial_at(MODERATE)
    ep = jax.jit(lambda k: servo.episode(k, tr, WORLD, det, ctrl, GUIDED_CFG))(KEY)
    ep = jax.device_get(ep)
    rows.sort(key=lambda r: r[0])
    assert [r[0] for r in rows] == list(range(GUIDED_CFG.steps))
    assert all(r[1] for r in rows) and not bool(ep.converged)
    return ep, rows


def _pose_gap(T_a, T_b):
    """Translation (m) and rotation (deg) between two poses (NumPy/SciPy)."""
    C = T_a[:3, :3] @ T_b[:3, :3].T
    return np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]), np.rad2deg(np.linalg.norm(rotvec(C)))


def _assert_spd(P):
    np.testing.assert_array_equal(P, P.T)
    assert np.all(np.isfinite(P)) and np.linalg.eigvalsh(P.astype(np.float64)).min() > 0.0


@pytest.mark.slow
@pytest.mark.parametrize("method", ["ekf", "pbvs"])
def test_a_guided_detector_is_told_no_prediction_at_the_first_frame(method):
    _, rows = guided_episode(method)
    none = rows[0][3]
    assert not none.ok
    np.testing.assert_array_equal(none.T_co, np.eye(4))
    np.testing.assert_array_equal(none.P, np.eye(6))
    assert none.T_co.dtype == none.P.dtype == F32
    assert all(bool(r[3].ok) for r in rows[1:])


def test_the_ekf_tells_a_guided_detector_its_prediction_of_the_next_frame():
    """With exact keypoints of a static object, the EKF's prior for frame k (its posterior at
    frame k - 1 propagated with the executed twist) is within 1 mm and 0.1 deg of the true pose
    at frame k. The camera moves about 2 mm and 0.7 deg a frame, so the posterior itself (not
    propagated), a prior one frame late, or one propagated with zero twist would be off by
    that."""
    _, rows = guided_episode("ekf")
    for (_, _, T_before, _), (_, _, T_true, prior) in zip(rows[3:], rows[4:], strict=False):
        assert _pose_gap(T_true, T_before)[0] > 1.5e-3  # the camera does move
        te, re = _pose_gap(T_true, prior.T_co)
        assert te < 1e-3 and re < 0.1, (te, re)
    for _, _, _, prior in rows[1:]:
        _assert_spd(prior.P)
    # The filter's uncertainty shrinks frame after frame (exact keypoints, 1 px^2 reported).
    logdet = [np.linalg.slogdet(r[3].P.astype(np.float64))[1] for r in rows[1:]]
    assert np.all(np.diff(logdet) < 0.0), logdet
    assert np.trace(rows[-1][3].P) < 0.5 * np.trace(rows[1][3].P)


def test_pbvs_tells_a_guided_detector_its_last_pnp_pose_not_propagated():
    """PBVS has no motion model: the prior for frame k is the PnP pose of frame k - 1 (here,
    of exact keypoints, that frame's true pose) with the fit's covariance."""
    _, rows = guided_episode("pbvs")
    for (_, _, T_before, _), (_, _, T_true, prior) in zip(rows[:-1], rows[1:], strict=True):
        te, re = _pose_gap(T_before, prior.T_co)
        assert te < 1e-5 and re < 1e-3, (te, re)
        assert _pose_gap(T_true, prior.T_co)[0] > 1.5e-3
        _assert_spd(prior.P)


@pytest.mark.parametrize("method", servo.METHODS)
def test_a_guided_episode_vmaps_over_trials(method):
    det = detector.stateless(detect)._replace(
        measure_guided=lambda s, k, T_co, prior, active: (s, detect(k, T_co))
    )
    trs = jax.tree.map(lambda x: x[:2], batch_trials())
    ctrl = controller(method)
    ep = jax.eval_shape(lambda k: servo.run(k, trs, WORLD, det, ctrl, CFG), KEY)
    assert ep.T_co.shape == (2, CFG.steps, 4, 4)


def _refuses_to_predict(state):
    raise AssertionError("the engine asked for a prediction that no detector takes")


@pytest.mark.parametrize("active", [False, True])
def test_a_detector_without_measure_guided_is_never_given_a_prediction(active):
    """The engine asks the controller for its prior only for a detector that takes one: for
    the others (``measure`` or ``measure_active``) the episode is the program it was without
    priors."""
    ctrl, tr = controller("ekf"), trial_at(MODERATE)
    det = detector.stateless(detect)
    if active:
        det = det._replace(measure_active=lambda s, k, T_co, on: (s, detect(k, T_co)))

    def program(prior):
        c = ctrl._replace(prior=prior)
        return str(jax.make_jaxpr(lambda k: servo.episode(k, tr, WORLD, det, c, CFG))(KEY))

    assert program(_refuses_to_predict) == program(None)


@pytest.mark.slow
def test_a_guided_detector_that_ignores_the_prior_gives_the_plain_episode():
    """``measure_guided`` gets the true pose, the frame's key and ``active`` as
    ``measure_active`` does: one that ignores the prior (and returns keypoints 50 px off once
    told the episode stopped) gives the plain detector's episode, bit for bit over the steps it
    ran (the extras of the stopped steps are of discarded frames)."""
    seen = []

    def measure_guided(state, key, T_co, prior, active):
        jax.debug.callback(lambda a: seen.append(bool(a)), active)
        m = detect(key, T_co)
        z = jnp.where(active, m.z, m.z + 50.0)
        return state, dataclasses.replace(m, z=z)

    plain = detector.stateless(detect)
    guided = plain._replace(measure_guided=measure_guided)
    tr, ctrl = trial_at(MODERATE), controller("ekf")
    run = lambda det: jax.device_get(  # noqa: E731
        jax.jit(lambda k: servo.episode(k, tr, WORLD, det, ctrl, CFG))(KEY)
    )
    ep_plain, ep_guided = run(plain), run(guided)
    assert bool(ep_plain.converged) and int(ep_plain.steps_run) < CFG.steps
    np.testing.assert_array_equal(seen, np.asarray(ep_plain.active))
    on = np.asarray(ep_plain.active)
    for f in dataclasses.fields(servo.Episode):
        a, b = np.asarray(getattr(ep_guided, f.name)), np.asarray(getattr(ep_plain, f.name))
        if a.shape[:1] == on.shape:  # per step: the stopped steps' extras are discarded data
            a, b = a[on], b[on]
        np.testing.assert_array_equal(a, b, f.name)


def _no_keypoints(meas):
    return dataclasses.replace(meas, mask=jnp.zeros_like(meas.mask), frame_ok=jnp.array(False))


@pytest.mark.slow
@pytest.mark.parametrize(
    "method, kw, first_seen, ok_after_good",
    [
        ("ekf", {}, False, True),  # no first pose; a frame with keypoints starts the filter
        ("pbvs", {}, True, True),
        ("ibvs", {}, True, True),
        ("ibvs", {"mode": "desired"}, True, False),  # no PnP after the first frame
    ],
)
def test_a_controller_without_a_pose_predicts_nothing_and_finite(
    method, kw, first_seen, ok_after_good
):
    """``Controller.prior`` after a frame with keypoints and after one without: ``ok`` says
    whether there is a prediction, whose values are finite either way; a per-frame PnP
    strategy's prediction is the pose its law used."""
    T_co, T_cdo = (jnp.asarray(T, F32) for T in _moderate_trial())
    ctrl = servo.make_controller(method, X32, K32, CFG.dt, **kw)

    def f():
        good = _exact(T_co)
        none = _no_keypoints(good)
        cs0 = ctrl.init(T_cdo, good if first_seen else none)
        cs_good, _, ex = ctrl.step(cs0, good)
        cs_none, _, _ = ctrl.step(cs0, none)
        return ctrl.prior(cs_good), ex, ctrl.prior(cs_none)

    good, ex, none = jax.device_get(jax.jit(f)())
    assert bool(good.ok) == ok_after_good and not bool(none.ok)
    for p in (good, none):
        assert np.all(np.isfinite(p.T_co)) and np.all(np.isfinite(p.P))
        assert p.T_co.dtype == p.P.dtype == F32 and p.ok.shape == ()
    if ok_after_good:
        _assert_spd(good.P)
        if method != "ekf":
            np.testing.assert_array_equal(good.T_co, ex.T_co_est)


@pytest.mark.parametrize("method", servo.METHODS)
def test_episode_that_never_sees_the_object_does_not_converge(method):
    ep = ep_at(batch_episodes(method), BEHIND)
    sc = _score(ep, trial_at(BEHIND))
    assert not bool(ep.converged)
    assert not bool(sc["success"])
    assert int(ep.steps_run) == CFG.steps
    assert np.all(np.asarray(ep.active))
    assert not np.any(np.asarray(ep.ok))
    assert np.all(np.asarray(ep.n_used) == 0)
    # No data, no motion: the velocity is zero and the camera stays put.
    np.testing.assert_array_equal(ep.v, 0.0)
    np.testing.assert_array_equal(ep.T_co_final, trial_at(BEHIND).T_co)


# --------------------------------------------------------------------------------------------
# Extras
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["ekf", "pbvs"])
def test_velocity_covariance_is_symmetric_psd_with_finite_entropy(method):
    ep = batch_episodes(method)
    S = np.asarray(ep.Sigma_v, np.float64).reshape(-1, 6, 6)
    h = np.asarray(ep.entropy)
    assert np.all(np.isfinite(S))
    assert np.all(np.isfinite(h))
    scale = np.abs(S).max(axis=(1, 2), keepdims=True)
    assert np.all(np.abs(S - np.swapaxes(S, -1, -2)) <= 1e-5 * scale)
    eig = np.linalg.eigvalsh(0.5 * (S + np.swapaxes(S, -1, -2)))
    assert np.all(eig >= -1e-5 * scale[:, :, 0])
    # The entropy is that of Sigma_v (where it is positive definite in float64).
    pd = eig.min(-1) > 1e-6 * scale[:, 0, 0]
    _, logdet = np.linalg.slogdet(S[pd])
    np.testing.assert_allclose(
        h.reshape(-1)[pd], 0.5 * (6 * np.log(2 * np.pi * np.e) + logdet), atol=1e-2
    )
    # No slow-down configured: the scale is 1.
    np.testing.assert_array_equal(ep.scale, 1.0)


def test_ibvs_extras_have_no_velocity_covariance():
    ep = batch_episodes("ibvs")
    np.testing.assert_array_equal(ep.Sigma_v, 0.0)
    np.testing.assert_array_equal(ep.entropy, 0.0)
    np.testing.assert_array_equal(ep.scale, 1.0)


def _first_steps(controllers: dict):
    """Each controller's first EKF step on one frame of the moderate trial, from the state init()
    would give, built by hand (no PnP to compile): the true pose with a diagonal prior."""
    tr = trial_at(MODERATE)

    def f(key):
        meas = detect(key, tr.T_co)
        state0 = servo.EKFControllerState(
            filter=ekf.init(tr.T_co, jnp.asarray(prior_covariance(), F32)),
            v_prev=jnp.zeros(6, F32),
            T_cdo=tr.T_cdo,
            initialised=jnp.array(True),
        )
        return {name: c.step(state0, meas) for name, c in controllers.items()}

    return jax.device_get(jax.jit(f)(jax.random.PRNGKey(3)))


@functools.cache
def first_steps():
    """First EKF step on one frame without slow-down and with one that is always on."""
    always = servo.Slowdown(threshold=-1e9, slow_factor=0.25)
    return _first_steps({
        "none": servo.ekf_controller(X32, K32, CFG.dt),
        "always": servo.ekf_controller(X32, K32, CFG.dt, slowdown=always),
    })  # fmt: skip


@pytest.mark.slow
def test_ekf_slowdown_above_threshold_scales_the_first_command():
    out = first_steps()
    _, v0, ex0 = out["none"]
    assert np.linalg.norm(v0) > 1e-2 and bool(ex0.ok)
    assert float(ex0.scale) == 1.0
    state, v, ex = out["always"]
    factor = 0.25
    np.testing.assert_allclose(v, factor * v0, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(ex.scale, factor, rtol=1e-7)
    # The slowed twist is the next motion prior.
    np.testing.assert_array_equal(state.v_prev, v)
    # The covariance and entropy are those of the unscaled law.
    np.testing.assert_array_equal(ex.entropy, ex0.entropy)
    np.testing.assert_array_equal(ex.Sigma_v, ex0.Sigma_v)


@functools.cache
def inflated_steps():
    """First EKF step on one frame with the measurement covariance as given and inflated 10x."""
    return _first_steps(
        {k: servo.ekf_controller(X32, K32, CFG.dt, q_inflation=k) for k in (1.0, 10.0)}
    )


@pytest.mark.slow
def test_ekf_q_inflation_leaves_a_larger_posterior_and_velocity_covariance():
    out = inflated_steps()
    (s1, _, e1), (s10, _, e10) = out[1.0], out[10.0]
    # Less information from the same frame: P grows in the Loewner order, and Sigma_v with it.
    assert np.linalg.eigvalsh(np.asarray(s10.filter.P - s1.filter.P, np.float64)).min() > -1e-9
    assert np.trace(s10.filter.P) > 1.5 * np.trace(s1.filter.P)
    assert float(e10.entropy) > float(e1.entropy)


@pytest.mark.parametrize("bad", [0.5, 0.0, float("nan")])
def test_ekf_q_inflation_below_one_is_an_error_naming_it(bad):
    with pytest.raises(ValueError, match="q_inflation"):
        servo.ekf_controller(X32, K32, CFG.dt, q_inflation=bad)


@functools.cache
def initialised_on_a_frame_with_displaced_keypoints():
    """The EKF controller's init on one exact frame of the moderate trial in which two of the nine
    keypoints are displaced by 40 px (the scene detector's occluded keypoints) and one by 234 px
    (a gross outlier), all reported with the nominal 1 px covariance:
    ``{init_robust: translation error of the init, m}``."""
    tr = trial_at(MODERATE)
    uv = jax.vmap(lambda X: camera.project(K32, (tr.T_co[:3, :3] @ X) + tr.T_co[:3, 3]))(X32)
    uv = uv.at[jnp.array([0, 3, 6])].add(
        jnp.array([[40.0, 0.0], [0.0, -40.0], [-180.0, 150.0]], dtype=F32)
    )
    meas = detector.Measurement.create(uv, jnp.broadcast_to(jnp.eye(2, dtype=F32), (9, 2, 2)))
    out = {}
    for kind in ("none", "huber", "cauchy"):
        c = servo.ekf_controller(X32, K32, CFG.dt, gate=0.99, init_robust=kind)
        s = jax.jit(c.init)(tr.T_cdo, meas)
        out[kind] = float(jnp.linalg.norm(s.filter.t - tr.T_co[:3, 3]))
    return out


@pytest.mark.slow
def test_ekf_robust_initialisation_is_not_pulled_by_confidently_wrong_keypoints():
    err = initialised_on_a_frame_with_displaced_keypoints()
    assert err["cauchy"] < 2e-3  # m: the six correct keypoints decide
    assert err["huber"] < err["none"] / 10  # a bounded influence helps too (seen: 0.35 mm)
    assert err["none"] > 1e-2  # seen: 27 mm


def test_ekf_init_robust_must_name_a_kernel():
    with pytest.raises(ValueError, match="init_robust"):
        servo.ekf_controller(X32, K32, CFG.dt, init_robust="tukey")


def test_ibvs_desired_mode_uses_desired_depths_without_pnp():
    # mode="desired": the interaction matrix at s* with the desired depths; no per-frame PnP,
    # so the law is ibvs.velocity_pixels on the raw keypoints and the pose estimate is not
    # updated.
    tr = trial_at(MODERATE)
    c = servo.ibvs_controller(X32, K32, mode="desired", gain=0.7)
    uv_star, Z_star = ibvs.desired_pixels(tr.T_cdo, X32, K32)
    T_prev = jnp.eye(4, dtype=F32)
    state0 = servo.PnPControllerState(T_prev=T_prev, T_cdo=tr.T_cdo, aux=(uv_star, Z_star))

    def f(key):
        meas = detect(key, tr.T_co)
        state, v, ex = c.step(state0, meas)
        v_ref, _ = ibvs.velocity_pixels(
            meas.z, uv_star, Z_star, Z_star, K32, 0.7, "desired", meas.mask
        )
        return state, v, ex, v_ref

    state, v, ex, v_ref = jax.device_get(jax.jit(f)(jax.random.PRNGKey(4)))
    assert bool(ex.ok) and np.linalg.norm(v) > 1e-2
    np.testing.assert_allclose(v, v_ref, rtol=1e-6, atol=1e-8)
    np.testing.assert_array_equal(ex.T_co_est, T_prev)
    np.testing.assert_array_equal(state.T_prev, T_prev)


# --------------------------------------------------------------------------------------------
# Scoring and factories
# --------------------------------------------------------------------------------------------


# Scoring in float64 for hand-built episodes of 10 steps (one compile).
_score64 = jax.jit(lambda ep, tr: servo.score(ep, tr, X_O, DIAMETER))


def _perfect_episode(T_cdo, steps=10, n_active=7, converged=True, v_final=None):
    T = np.broadcast_to(np.asarray(T_cdo), (steps, 4, 4)).copy()
    return servo.Episode(
        T_co=jnp.asarray(T),
        v=jnp.zeros((steps, 6)),
        Sigma_v=jnp.zeros((steps, 6, 6)),
        entropy=jnp.zeros(steps),
        scale=jnp.ones(steps),
        est_te=jnp.zeros(steps),
        est_re=jnp.zeros(steps),
        n_used=jnp.full(steps, X_O.shape[0]),
        ok=jnp.ones(steps, bool),
        active=jnp.arange(steps) < n_active,
        T_co_final=jnp.asarray(T_cdo),
        v_final=jnp.zeros(6) if v_final is None else jnp.asarray(v_final),
        converged=jnp.asarray(converged),
        steps_run=jnp.asarray(n_active),
        T_cdo=jnp.asarray(T_cdo),
        teach_ok=jnp.array(True),
    )


def test_score_of_a_perfect_episode():
    _, T_cdo = _moderate_trial()
    tr = trials.Trial(T_co=jnp.asarray(T_cdo), T_cdo=jnp.asarray(T_cdo), in_view=jnp.array(True))
    sc = _score64(_perfect_episode(T_cdo), tr)
    assert float(sc["te"]) < 1e-12
    assert float(sc["re"]) < 1e-7
    assert float(sc["add"]) < 1e-12
    assert float(sc["path"]) == 0.0
    assert bool(sc["success"]) and bool(sc["converged"])
    assert int(sc["steps"]) == 7


def test_score_fails_without_convergence_or_with_residual_velocity():
    _, T_cdo = _moderate_trial()
    tr = trials.Trial(T_co=jnp.asarray(T_cdo), T_cdo=jnp.asarray(T_cdo), in_view=jnp.array(True))
    sc = _score64(_perfect_episode(T_cdo, converged=False), tr)
    assert not bool(sc["success"])
    v = [0.0, 0.0, 2 * metrics.V_TOL_LIN, 0.0, 0.0, 0.0]
    sc = _score64(_perfect_episode(T_cdo, v_final=v), tr)
    assert not bool(sc["success"])


def test_score_path_and_length_ratio_of_a_straight_episode():
    # The camera centre moves in a straight line from start to goal: LR = 1.
    _, T_cdo = _moderate_trial()
    steps = 10
    T_oc_goal = np.linalg.inv(T_cdo)
    T_list = []
    for k in range(steps):
        T_oc = T_oc_goal.copy()
        T_oc[:3, 3] += (1 - k / (steps - 1)) * np.array([0.02, -0.03, 0.06])
        T_list.append(np.linalg.inv(T_oc))
    ep = _perfect_episode(T_cdo, steps=steps, n_active=steps)
    ep = servo.Episode(**{**ep.__dict__, "T_co": jnp.asarray(np.array(T_list))})
    tr = trials.Trial(
        T_co=jnp.asarray(T_list[0]), T_cdo=jnp.asarray(T_cdo), in_view=jnp.array(True)
    )
    sc = _score64(ep, tr)
    np.testing.assert_allclose(float(sc["path"]), np.linalg.norm([0.02, -0.03, 0.06]), rtol=1e-9)
    np.testing.assert_allclose(float(sc["lr"]), 1.0, rtol=1e-9)


def test_make_controller_rejects_unknown_methods():
    with pytest.raises(ValueError, match="method"):
        servo.make_controller("nope", X32, K32, CFG.dt)


@pytest.mark.parametrize(
    "method, kw, match",
    [
        ("ekf", {"gate": 1.5}, "gate"),
        ("ekf", {"gate": 0.0}, "gate"),
        ("ekf", {"propagation": "foo"}, "propagation"),
        ("ekf", {"iterations": 0}, "iterations"),
        ("ekf", {"iterations": 2.0}, "iterations"),
        ("ibvs", {"mode": "foo"}, "mode"),
    ],
)
def test_controller_factories_refuse_bad_options_when_built_not_when_traced(method, kw, match):
    with pytest.raises(ValueError, match=match):
        servo.make_controller(method, X32, K32, CFG.dt, **kw)


def _exact_frame(T_co):
    """The keypoints of ``T_co`` projected without noise, 0.5 px standard deviations."""
    uv = jax.vmap(lambda X: camera.project(K32, T_co[:3, :3] @ X + T_co[:3, 3]))(X32)
    Q = jnp.broadcast_to(0.25 * jnp.eye(2, dtype=F32), (len(X_O), 2, 2))
    return detector.Measurement.create(uv, Q)


def _pixel_error(T_co, T_cdo):
    project = jax.vmap(lambda T, X: camera.project(K32, T[:3, :3] @ X + T[:3, 3]), (None, 0))
    return float(jnp.linalg.norm(project(T_co, X32) - project(T_cdo, X32)))


@pytest.mark.parametrize("method", servo.METHODS)
def test_make_controller_s_first_step_is_a_finite_twist_towards_the_goal(method):
    """Exact keypoints of the moderate trial: the first twist is a finite (6,) one from data, and
    the free camera moved along it for a frame is nearer the goal: in the image for IBVS, in
    pose for the PBVS laws, whose twist is then the law's at the true pose."""
    tr = trial_at(MODERATE)
    c = servo.make_controller(method, X32, K32, CFG.dt, gain=0.5)

    def first(tr):
        meas = _exact_frame(tr.T_co)
        _, v, ex = c.step(c.init(tr.T_cdo, meas), meas)
        return v, ex.ok, WORLD.T_co(WORLD.step(WORLD.reset(tr), v, CFG.dt))

    v, ok, T1 = jax.device_get(jax.jit(first)(tr))
    assert v.shape == (6,) and np.all(np.isfinite(v)) and np.any(v != 0) and bool(ok)
    if method == "ibvs":
        assert _pixel_error(T1, tr.T_cdo) < _pixel_error(tr.T_co, tr.T_cdo)
        return
    for error in (metrics.translation_error, metrics.rotation_error):
        assert float(error(T1, tr.T_cdo)) < float(error(tr.T_co, tr.T_cdo))
    np.testing.assert_allclose(v, control.pbvs_velocity(tr.T_co, tr.T_cdo, 0.5), atol=1e-4)


def _ekf_start(T_co, T_cdo):
    """An EKF-PBVS carry at ``T_co`` with a diagonal prior (no PnP to trace)."""
    return servo.EKFControllerState(
        filter=ekf.init(T_co, jnp.asarray(prior_covariance(), F32)),
        v_prev=jnp.zeros(6, F32),
        T_cdo=T_cdo,
        initialised=jnp.array(True),
    )


def test_ekf_controller_takes_its_config_s_options_and_defaults_and_builds_its_program():
    params = inspect.signature(servo.ekf_controller).parameters
    fields = dataclasses.fields(servo.EKFControllerConfig)
    assert list(params)[2:] == [f.name for f in fields]  # X_o, K, then dt and the options
    for f in fields[1:]:
        assert params[f.name].default == f.default, f.name
    tr = trial_at(MODERATE)
    kw = dict(gate=0.99, reinit_after=3, init_robust="cauchy", slowdown=servo.Slowdown(0.0))
    by_keywords = servo.ekf_controller(X32, K32, CFG.dt, **kw)
    by_config = servo.EKFControllerConfig(CFG.dt, **kw).controller(X32, K32)
    meas, s0 = _exact_frame(tr.T_co), _ekf_start(tr.T_co, tr.T_cdo)
    for name in ("step", "prior"):
        a, b = getattr(by_keywords, name), getattr(by_config, name)
        args = (s0, meas) if name == "step" else (s0,)
        assert str(jax.make_jaxpr(a)(*args)) == str(jax.make_jaxpr(b)(*args))


def test_ekf_controller_config_is_frozen_and_normalises_its_numbers_once():
    cfg = servo.EKFControllerConfig(1 / 30, q_inflation=2, reinit_after=np.int64(3))
    assert type(cfg.q_inflation) is float and type(cfg.reinit_after) is int
    assert cfg.reinit_robust == "cauchy" and cfg.kernels == ("none", "cauchy")
    assert servo.EKFControllerConfig(1 / 30, init_retry=False).kernels == ()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.gain = 2.0
    with pytest.raises(ValueError, match=r"^iterations must be an int >= 1"):
        servo.EKFControllerConfig(1 / 30, iterations=0)


# --------------------------------------------------------------------------------------------
# worlds.free_camera
# --------------------------------------------------------------------------------------------


def _twist_matrix(xi):
    """4x4 se(3) matrix of ``xi = [rho, phi]`` (reference for scipy.linalg.expm)."""
    rho, phi = xi[:3], xi[3:]
    M = np.zeros((4, 4))
    M[:3, :3] = [[0, -phi[2], phi[1]], [phi[2], 0, -phi[0]], [-phi[1], phi[0], 0]]
    M[:3, 3] = rho
    return M


T0 = pose(rot([0.2, -0.3, 0.1]), [0.02, -0.01, 0.3])


def _step(world, v, dt, T=T0):
    return np.asarray(world.T_co(world.step(world.reset(_Tr(T)), jnp.asarray(v), dt)))


class _Tr:
    def __init__(self, T):
        self.T_co = jnp.asarray(T)


def test_free_camera_translation_along_the_optical_axis_brings_the_object_closer():
    T1 = _step(worlds.free_camera(), [0.0, 0.0, 0.1, 0.0, 0.0, 0.0], 1.0)
    np.testing.assert_allclose(T1[:3, 3], T0[:3, 3] - [0.0, 0.0, 0.1], atol=1e-15)
    np.testing.assert_allclose(T1[:3, :3], T0[:3, :3], atol=1e-15)


def test_free_camera_pure_rotation_turns_the_object_the_other_way():
    w = np.array([0.1, -0.4, 0.25])
    dt = 0.5
    T1 = _step(worlds.free_camera(), np.concatenate([np.zeros(3), w]), dt)
    R = rot(-w * dt)
    np.testing.assert_allclose(T1, pose(R @ T0[:3, :3], R @ T0[:3, 3]), atol=1e-14)
    np.testing.assert_allclose(
        T1, np.asarray(se3.exp(jnp.asarray(-np.r_[0, 0, 0, w] * dt))) @ T0, atol=1e-15
    )


def test_free_camera_integrates_a_general_twist_exactly():
    v = np.array([0.05, -0.02, 0.1, 0.3, -0.2, 0.4])
    dt = 0.7
    T1 = _step(worlds.free_camera(), v, dt)
    np.testing.assert_allclose(T1, scipy.linalg.expm(-_twist_matrix(v) * dt) @ T0, atol=1e-13)
    # Two half steps equal one full step for a constant twist.
    w = worlds.free_camera()
    s = w.step(w.step(w.reset(_Tr(T0)), jnp.asarray(v), dt / 2), jnp.asarray(v), dt / 2)
    np.testing.assert_allclose(np.asarray(w.T_co(s)), T1, atol=1e-13)


def test_free_camera_velocity_limits_clamp_each_axis():
    v = np.array([0.2, -0.3, 0.01, 0.5, -0.5, 0.05])
    clipped = np.array([0.05, -0.05, 0.01, 0.1, -0.1, 0.05])
    limited = _step(worlds.free_camera(max_linear=0.05, max_angular=0.1), v, 0.1)
    np.testing.assert_allclose(limited, _step(worlds.free_camera(), clipped, 0.1), atol=1e-15)
    only_lin = _step(worlds.free_camera(max_linear=0.05), v, 0.1)
    np.testing.assert_allclose(
        only_lin, _step(worlds.free_camera(), np.r_[clipped[:3], v[3:]], 0.1), atol=1e-15
    )


def test_free_camera_limit_is_the_clamp_its_step_applies():
    w = worlds.free_camera(max_linear=0.05, max_angular=0.1)
    v = jnp.asarray([0.2, -0.3, 0.01, 0.5, -0.5, 0.05])
    np.testing.assert_array_equal(np.asarray(w.limit(v)), [0.05, -0.05, 0.01, 0.1, -0.1, 0.05])
    np.testing.assert_array_equal(_step(w, w.limit(v), 0.1), _step(w, v, 0.1))


def test_free_camera_without_limits_has_no_limit():
    assert worlds.free_camera().limit is None


def _recording_controller(v_cmd):
    """A stub strategy that commands ``v_cmd`` every step and records, in its ``Sigma_v``
    diagonal, the executed twist it was told of after the previous step (``applied``)."""
    v_cmd = jnp.asarray(v_cmd, F32)

    def init(T_cdo, meas):
        return jnp.zeros(6, F32)

    def step(told, meas):
        ex = servo.Extras(
            Sigma_v=jnp.diag(told),
            entropy=jnp.zeros((), F32),
            scale=jnp.ones((), F32),
            T_co_est=jnp.eye(4, dtype=F32),
            ok=jnp.array(True),
            n_used=jnp.zeros((), jnp.int32),
        )
        return told, v_cmd, ex

    return servo.Controller(init=init, step=step, applied=lambda told, v: v)


def test_episode_tells_the_controller_the_twist_the_world_executed():
    T_co, T_cdo = _moderate_trial()
    tr = trials.Trial(T_co=jnp.asarray(T_co, F32), T_cdo=jnp.asarray(T_cdo, F32), in_view=True)
    world = worlds.free_camera(max_linear=0.01, max_angular=0.02)
    v = [0.03, -0.005, 0.0, 0.05, 0.0, -0.01]
    cfg = dataclasses.replace(CFG, steps=3)
    ep = servo.episode(KEY, tr, world, detect, _recording_controller(v), cfg)
    told = np.asarray(jnp.diagonal(ep.Sigma_v, axis1=-2, axis2=-1))
    np.testing.assert_allclose(told[0], 0.0)  # nothing executed before the first step
    np.testing.assert_allclose(told[1:], [[0.01, -0.005, 0.0, 0.02, 0.0, -0.01]] * 2, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(ep.v), [v] * 3, rtol=1e-6)  # the command is recorded
    # and the camera moved with the executed twist
    T1 = np.asarray(world.T_co(world.step(world.reset(tr), jnp.asarray(v, F32), cfg.dt)))
    np.testing.assert_allclose(np.asarray(ep.T_co[1]), T1, atol=1e-6)


@pytest.mark.slow
def test_ekf_controller_takes_the_executed_twist_as_its_motion_prior():
    ctrl = servo.ekf_controller(X32, K32, 1 / 30)
    T_co, T_cdo = _moderate_trial()
    meas = detect(KEY, jnp.asarray(T_co, F32))
    cs = ctrl.init(jnp.asarray(T_cdo, F32), meas)
    told = ctrl.applied(cs, np.arange(6.0))  # float64 in, the state's float32 kept
    assert told.v_prev.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(told.v_prev), np.arange(6.0))


def test_free_camera_reset_and_accessor():
    w = worlds.free_camera()
    s = w.reset(_Tr(T0))
    np.testing.assert_array_equal(np.asarray(w.T_co(s)), T0)
    s1 = w.step(s, jnp.zeros(6), 1.0)
    np.testing.assert_array_equal(np.asarray(w.T_co(s1)), T0)


# --------------------------------------------------------------------------------------------
# Teach-by-showing (EpisodeConfig(desired="taught"))
# --------------------------------------------------------------------------------------------


@functools.cache
def _pnp_teacher64():
    """The PBVS teacher in float64, jitted once for the tests below (F = 3 frames)."""
    return jax.jit(servo.pnp_teacher(jnp.asarray(X_O, jnp.float64), jnp.asarray(K, jnp.float64)))


@pytest.mark.slow
def test_pnp_teacher_recovers_the_desired_pose_from_exact_frames():
    T_co, T_cdo = (jnp.asarray(T, jnp.float64) for T in _moderate_trial())
    X = jnp.asarray(X_O, jnp.float64)
    Kd = jnp.asarray(K, jnp.float64)
    z = camera.project(Kd, X @ T_cdo[:3, :3].T + T_cdo[:3, 3])
    F, N = 3, X.shape[0]
    meas = detector.Measurement(
        z=jnp.broadcast_to(z, (F, N, 2)),
        Q=jnp.broadcast_to(jnp.eye(2, dtype=jnp.float64), (F, N, 2, 2)),
        mask=jnp.ones((F, N), bool).at[0, :4].set(False),
        frame_ok=jnp.array([True, False, True]),
    )
    T, ok = _pnp_teacher64()(meas)
    assert bool(ok)
    np.testing.assert_allclose(np.asarray(T), np.asarray(T_cdo), atol=1e-8)


@pytest.mark.slow
def test_pnp_teacher_says_when_no_frame_gives_a_pose():
    X = jnp.asarray(X_O, jnp.float64)
    F, N = 3, X.shape[0]
    meas = detector.Measurement(
        z=jnp.full((F, N, 2), 100.0),
        Q=jnp.broadcast_to(jnp.eye(2, dtype=jnp.float64), (F, N, 2, 2)),
        mask=jnp.ones((F, N), bool),
        frame_ok=jnp.zeros(F, bool),
    )
    T, ok = _pnp_teacher64()(meas)
    assert not bool(ok)
    assert np.all(np.isfinite(np.asarray(T)))


def _biased_detect(k, T_co):
    """The synthetic detector plus a fixed pixel offset per keypoint, the same at every view
    (a bias that repeats from frame to frame, as a network's does at one view)."""
    m = detect(k, T_co)
    bias = jnp.asarray(np.random.default_rng(3).normal(0.0, 4.0, (X32.shape[0], 2)), F32)
    return detector.Measurement(z=m.z + bias, Q=m.Q, mask=m.mask, frame_ok=m.frame_ok)


@pytest.mark.slow
@pytest.mark.parametrize("method", servo.METHODS)
def test_teaching_cancels_a_detector_bias_that_repeats_at_the_same_view(method):
    tr, ctrl = trial_at(MODERATE), controller(method)
    # A tight stop, so that what is left is the target's error, not the stop's.
    cfg_given = servo.EpisodeConfig(steps=400, v_tol_lin=0.0005, v_tol_ang=0.002)
    cfg_taught = dataclasses.replace(cfg_given, desired="taught")
    run = lambda cfg: jax.device_get(  # noqa: E731
        jax.jit(lambda k: servo.episode(k, tr, WORLD, _biased_detect, ctrl, cfg))(KEY)
    )
    ep_given, ep_taught = run(cfg_given), run(cfg_taught)
    te_given = _score(ep_given, tr)["te"]
    sc_taught = _score(ep_taught, tr)
    # Each episode records the desired pose it servoed to: the trial's, or the taught one.
    np.testing.assert_array_equal(ep_given.T_cdo, np.asarray(tr.T_cdo))
    assert bool(ep_taught.teach_ok)
    assert np.linalg.norm(ep_taught.T_cdo[:3, 3] - np.asarray(tr.T_cdo[:3, 3])) > 1e-4
    assert bool(sc_taught["converged"])
    assert sc_taught["te"] < 0.002
    assert te_given > 4 * sc_taught["te"]


def _blind_detect(k, T_co):
    """Sees nothing at the desired pose (where the camera starts nowhere near), the synthetic
    detector elsewhere."""
    m = detect(k, T_co)
    at_goal = jnp.linalg.norm(T_co[:3, 3] - jnp.asarray(trial_at(MODERATE).T_cdo[:3, 3])) < 1e-6
    return detector.Measurement(
        z=m.z, Q=m.Q, mask=m.mask & ~at_goal, frame_ok=m.frame_ok & ~at_goal
    )


@pytest.mark.slow
def test_a_teach_that_finds_no_pose_aborts_the_episode_and_says_so():
    tr, ctrl = trial_at(MODERATE), controller("ekf")
    cfg = servo.EpisodeConfig(steps=20, desired="taught", teach_frames=3)
    ep = jax.device_get(
        jax.jit(lambda k: servo.episode(k, tr, WORLD, _blind_detect, ctrl, cfg))(KEY)
    )
    assert not bool(ep.teach_ok)
    assert not bool(ep.converged) and int(ep.steps_run) == 0
    np.testing.assert_array_equal(ep.T_co_final, np.asarray(tr.T_co))  # the robot never moved
    assert np.all(np.isfinite(ep.T_cdo))
    sc = _score(ep, tr)
    assert not bool(sc["success"]) and not bool(sc["teach_ok"])


def test_taught_desired_needs_a_controller_that_can_teach():
    ctrl = controller("ekf")._replace(teach=None)
    cfg = servo.EpisodeConfig(steps=5, desired="taught")
    with pytest.raises(ValueError, match="teach"):
        servo.episode(KEY, trial_at(MODERATE), WORLD, detect, ctrl, cfg)


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"desired": "shown"}, "desired"),
        ({"teach_frames": 0}, "teach_frames"),
        ({"teach_frames": True}, "teach_frames"),
        ({"teach_frames": 2.0}, "teach_frames"),
    ],
)
def test_episode_config_refuses_unknown_desired_and_teach_frames(kw, match):
    with pytest.raises(ValueError, match=match):
        servo.EpisodeConfig(**kw)


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"steps": 0}, r"^steps must be an int >= 1"),
        ({"steps": -5}, r"^steps must be an int >= 1"),
        ({"steps": 2.5}, r"^steps must be an int >= 1"),
        ({"window": 0}, r"^window must be an int >= 1"),
        ({"dt": -1.0}, r"^dt must be a finite number > 0"),
        ({"dt": 0.0}, r"^dt must be a finite number > 0"),
        ({"dt": float("inf")}, r"^dt must be a finite number > 0"),
        ({"v_tol_lin": -0.005}, r"^v_tol_lin must be > 0"),
        ({"v_tol_ang": 0.0}, r"^v_tol_ang must be > 0"),
        ({"v_tol_ang": float("nan")}, r"^v_tol_ang must be > 0"),
    ],
)
def test_episode_config_refuses_bad_steps_window_period_and_tolerances(kw, match):
    # window=0 averaged an empty buffer (v_final NaN, converged True); steps < 1 failed in XLA.
    with pytest.raises(ValueError, match=match):
        servo.EpisodeConfig(**kw)


def test_episode_config_accepts_numpy_integers_and_reals():
    cfg = servo.EpisodeConfig(steps=np.int64(20), window=np.int32(5), dt=np.float32(0.05))
    assert cfg.steps == 20 and cfg.window == 5


def _first_frames_dropped(n):
    """The synthetic detector with its first ``n`` frames dropped (a frame counter as state)."""

    def measure(count, key, T_co):
        m = detect(key, T_co)
        keep = count >= n
        return count + 1, dataclasses.replace(m, mask=m.mask & keep, frame_ok=m.frame_ok & keep)

    return detector.Detector(init=lambda key, trial: jnp.zeros((), jnp.int32), measure=measure)


@functools.cache
def ekf_episode_with_first_frames_dropped(n, reinit_after, init_retry=True):
    ctrl = servo.ekf_controller(
        X32,
        K32,
        CFG.dt,
        gate=0.99,
        init_robust="cauchy",
        reinit_after=reinit_after,
        init_retry=init_retry,
    )
    trial = trial_at(MODERATE)
    run = jax.jit(lambda k: servo.episode(k, trial, WORLD, _first_frames_dropped(n), ctrl, CFG))
    return jax.device_get(run(KEY))


@pytest.mark.slow
@pytest.mark.parametrize("reinit_after", [None, 15])
def test_ekf_without_a_first_pose_waits_then_starts_from_a_later_frame(reinit_after):
    ep = ekf_episode_with_first_frames_dropped(3, reinit_after)
    speed = np.abs(np.asarray(ep.v)).max(axis=1)
    assert np.all(speed[:2] == 0.0)  # no pose yet (the init's frame and two more dropped)
    assert speed[2] > 0.0  # the first frame with keypoints starts the filter and the servo
    score = servo.score(ep, trial_at(MODERATE), X32, DIAMETER, CFG)
    assert bool(score["success"])


def test_only_where_applies_fn_to_the_trials_that_need_it_and_keeps_the_others():
    need = jnp.array([True, False, True, False])
    out = jax.jit(jax.vmap(lambda n, x: servo._only_where(n, lambda x, d: x + d, x, 10.0)))(
        need, jnp.arange(4.0)
    )
    np.testing.assert_array_equal(out, [10.0, 1.0, 12.0, 3.0])


def test_only_where_under_vmap_skips_fn_in_a_step_in_which_no_trial_needs_it():
    calls = []

    def fn(x, d):
        jax.debug.callback(lambda: calls.append(1))
        return x + d

    f = jax.jit(jax.vmap(lambda n, x: servo._only_where(n, fn, x, 1.0)))
    jax.block_until_ready(f(jnp.zeros(4, bool), jnp.arange(4.0)))
    assert calls == []
    jax.block_until_ready(f(jnp.array([False, True, False, False]), jnp.arange(4.0)))
    assert calls


@pytest.mark.slow
def test_ekf_without_init_retry_stays_without_a_pose_for_its_caller_to_start():
    ep = ekf_episode_with_first_frames_dropped(3, None, init_retry=False)
    assert np.all(np.asarray(ep.v) == 0.0) and not np.any(np.asarray(ep.ok))


@pytest.mark.parametrize("bad", [1, "yes", None])
def test_ekf_init_retry_must_be_a_bool(bad):
    with pytest.raises(ValueError, match="init_retry"):
        servo.ekf_controller(X32, K32, CFG.dt, init_retry=bad)


def test_velocity_error_statistics_are_against_the_pose_the_episode_servoed_to():
    from jaxvs import evaluation

    ep = jax.tree.map(lambda x: jnp.asarray(x[MODERATE]), batch_episodes("ekf"))
    # As if taught: the episode servoed to another pose, and commanded exactly the law towards it.
    T_taught = jnp.asarray(pose(rot([0.0, 0.0, 0.3]), [0.01, 0.0, 0.0]), F32) @ ep.T_cdo
    v = jax.vmap(lambda T: control.pbvs_velocity(T, T_taught, 1.0))(ep.T_co) * ep.scale[:, None]
    ep = dataclasses.replace(ep, T_cdo=T_taught, v=v)
    stats = evaluation.monte_carlo._uncertainty_stats(ep, 1.0)
    assert float(stats["mean_err"]) < 1e-5


@pytest.mark.parametrize("method", ["ekf", "pbvs", "ibvs"])
@pytest.mark.parametrize("gain", [0.0, -1.0, float("nan")])
def test_controllers_refuse_a_gain_that_is_not_positive(method, gain):
    # A negative gain servoed away from the goal; NaN gave NaN twists.
    with pytest.raises(ValueError, match=r"^gain must be a finite number > 0"):
        servo.make_controller(method, X_O, K, 1 / 30, gain=gain)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(dt=0.0), r"^dt must be a finite number > 0"),
        (dict(dt=float("nan")), r"^dt must be a finite number > 0"),
        (dict(sigma_v=-0.01), r"^sigma_v must be finite and >= 0"),
        (dict(sigma_w=float("inf")), r"^sigma_w must be finite and >= 0"),
    ],
)
def test_the_ekf_controller_refuses_a_bad_period_or_noise(kw, match):
    args = dict(dt=1 / 30) | kw
    with pytest.raises(ValueError, match=match):
        servo.ekf_controller(X_O, K, args.pop("dt"), **args)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(threshold=0.0, slow_factor=-1.0), r"^slow_factor must lie in \[0, 1\]"),
        (dict(threshold=0.0, slow_factor=5.0), r"^slow_factor must lie in \[0, 1\]"),
        (dict(threshold=float("nan")), r"^threshold must be a number of nats"),
        (dict(threshold=0.0, smooth_width=0.0), r"^smooth_width must be a finite number > 0"),
    ],
)
def test_slowdown_refuses_what_would_not_slow_the_robot(kw, match):
    # slow_factor -1 reversed the twist above the threshold; a NaN threshold switched it off.
    with pytest.raises(ValueError, match=match):
        servo.Slowdown(**kw)


def test_slowdown_takes_traced_parameters_and_an_infinite_threshold():
    servo.Slowdown(float("inf"))  # never slows
    v = jax.jit(lambda thr, f: servo.Slowdown(thr, f).apply(jnp.ones(6), jnp.asarray(1.0))[0])(
        0.0, 0.5
    )
    np.testing.assert_allclose(np.asarray(v), 0.5)


@pytest.mark.parametrize(
    "floor",
    [(1e-3,) * 3, (1e-3,) * 7, (1e-3, 1e-3, 1e-3, 0.02, 0.02, -0.02), (0.0,) * 5 + (np.nan,)],
)
def test_the_ekf_controller_refuses_a_p0_floor_that_is_not_six_standard_deviations(floor):
    with pytest.raises(ValueError, match=r"^P0_floor must be 6 finite standard deviations"):
        servo.ekf_controller(X_O, K, 1 / 30, P0_floor=floor)
