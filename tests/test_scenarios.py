"""Scenarios (trial + scene) and the scene detector: adverse scenes hide keypoints behind their
occluders, lighting bursts and clutter happen at their configured rates, normal scenes have none."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvs import camera, detector, objects, raycast, scenarios, se3, trials

K = camera.intrinsics(615.0, 615.0, 320.0, 240.0)
X_O = jnp.asarray(objects.get("gear").keypoints)
N = X_O.shape[0]


@pytest.fixture(scope="module")
def batches():
    key = jax.random.PRNGKey(3)
    normal = jax.jit(lambda k: scenarios.sample_batch(k, 256, X_O, K, False))(key)
    adverse = jax.jit(lambda k: scenarios.sample_batch(k, 256, X_O, K, True))(key)
    return normal, adverse


@functools.cache
def _measure_fn(frames, persistent=0.0):
    """Jitted: ``frames`` measurements per scenario at its initial pose (compiled once per size)."""
    det = detector.scene_detector(X_O, K, persistent=persistent)

    def one(k, s):
        def body(st, kk):
            return det.measure(st, kk, s.T_co)

        _, ms = jax.lax.scan(body, det.init(k, s), jax.random.split(k, frames))
        return ms

    return jax.jit(jax.vmap(one))


def _measure_many(sc, frames, key=0, persistent=0.0):
    """``frames`` measurements per scenario of the batch ``sc`` at its initial pose."""
    n = sc.T_co.shape[0]
    return _measure_fn(frames, persistent)(jax.random.split(jax.random.PRNGKey(key), n), sc)


@pytest.mark.slow
def test_normal_scenes_have_no_occluders_and_adverse_scenes_have_two(batches):
    normal, adverse = batches
    assert not bool(jnp.any(normal.occluders.valid))
    assert bool(jnp.all(adverse.occluders.valid))
    assert adverse.occluders.valid.shape == (256, 2)


def test_same_key_gives_the_same_trials_for_both_conditions(batches):
    normal, adverse = batches
    np.testing.assert_array_equal(normal.T_co, adverse.T_co)
    np.testing.assert_array_equal(normal.T_cdo, adverse.T_cdo)


def test_conditions_are_the_named_defaults(batches):
    normal, adverse = batches
    for field in dataclasses.fields(detector.Conditions):
        n = np.asarray(getattr(normal.conditions, field.name))
        a = np.asarray(getattr(adverse.conditions, field.name))
        np.testing.assert_allclose(n, getattr(detector.NORMAL, field.name), rtol=1e-6)
        np.testing.assert_allclose(a, getattr(detector.ADVERSE, field.name), rtol=1e-6)


def test_occluders_stand_on_the_table_near_the_object(batches):
    _, adverse = batches
    c, h = np.asarray(adverse.occluders.centre), np.asarray(adverse.occluders.half)
    assert np.all(c[..., 2] - h[..., 2] >= -1e-6)  # nothing below the table
    r = np.linalg.norm(c[..., :2], axis=-1)
    assert np.all(r < 0.15)


def test_sampling_is_deterministic_by_seed():
    f = jax.jit(lambda k: scenarios.sample_batch(k, 8, X_O, K, True))
    a, b = f(jax.random.PRNGKey(1)), f(jax.random.PRNGKey(1))
    c = f(jax.random.PRNGKey(2))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.allclose(a.T_co, c.T_co)


def test_model_keypoints_may_be_a_list_and_give_the_scenario_of_the_array():
    cfg = trials.TrialConfig(candidates=8)
    a = scenarios.sample(jax.random.PRNGKey(1), X_O, K, True, cfg)
    b = scenarios.sample(jax.random.PRNGKey(1), np.asarray(X_O).tolist(), K, True, cfg)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize("n", [-1, 2.0, None])
def test_batch_size_must_be_an_int_of_at_least_zero(n):
    with pytest.raises(ValueError, match=r"^n must be an int >= 0"):
        scenarios.sample_batch(jax.random.PRNGKey(0), n, X_O, K, False)


@pytest.mark.slow
def test_normal_scene_reports_every_visible_keypoint_but_the_dropouts(batches):
    normal, _ = batches
    ms = _measure_many(normal, 60)
    rate = float(jnp.mean(ms.mask))
    assert abs(rate - (1 - detector.NORMAL.p_dropout)) < 0.01
    assert bool(jnp.all(ms.frame_ok))


@pytest.mark.slow
def test_keypoints_hidden_by_an_occluder_are_missing_or_displaced():
    # A box hovering between a camera straight above and the object hides every keypoint.
    box = raycast.Boxes(
        centre=jnp.array([[0.0, 0.0, 0.2]]),
        half=jnp.array([[0.1, 0.1, 0.01]]),
        C=jnp.eye(3)[None],
        valid=jnp.array([True]),
    )
    cond = dataclasses.replace(detector.NORMAL, p_dropout=0.0)
    batch = _fixed_scene(cond, 64, occluders=box, height=0.4)
    T_co = batch.T_co[0]
    ms = _measure_many(batch, 10)
    uv = camera.project(K, (se3.to_rt(T_co)[0] @ X_O.T).T + se3.to_rt(T_co)[1])
    reported = np.asarray(ms.mask)
    missing_rate = 1.0 - reported.mean()
    assert abs(missing_rate - cond.p_occluded_missing) < 0.05
    err = np.linalg.norm(np.asarray(ms.z) - np.asarray(uv), axis=-1)[reported]
    lo, hi = 0.3 * cond.occluded_offset_px, cond.occluded_offset_px
    assert np.all(err > lo - 6 * cond.sigma_px) and np.all(err < hi + 1e-3)


def test_adverse_scenes_have_bursts_clutter_and_dropped_frames(batches):
    _, adverse = batches
    ms = _measure_many(adverse, 60)
    frame_ok = np.asarray(ms.frame_ok)
    drop = 1.0 - frame_ok.mean()
    assert abs(drop - detector.ADVERSE.p_frame_drop) < 0.01
    # Adverse keypoint errors have heavy tails: outliers, clutter and occlusion.
    T = adverse.T_co
    uv = jax.vmap(lambda T: detector.project_model(T, X_O, K)[0])(T)
    err = np.linalg.norm(np.asarray(ms.z) - np.asarray(uv)[:, None], axis=-1)
    big = err[np.asarray(ms.mask)] > 20.0
    assert 0.01 < big.mean() < 0.3


def _fixed_scene(cond, n, occluders=None, height=0.3):
    """``n`` copies of one scene: camera ``height`` m straight above the object, looking down."""
    T_co = se3.from_rt(jnp.diag(jnp.array([1.0, -1.0, -1.0])), jnp.array([0.0, 0.0, height]))
    sc = scenarios.Scenario(
        T_co=T_co,
        T_cdo=T_co,
        in_view=jnp.array(True),
        occluders=raycast.Boxes.none(jnp.float32) if occluders is None else occluders,
        distractor=jnp.array([1.0, 1.0, 0.0]),
        conditions=cond,
        adverse=jnp.array(True),
    )
    return jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x), (n,) + jnp.shape(x)), sc)


@pytest.mark.slow
def test_burst_frames_have_inflated_noise():
    quiet = dataclasses.replace(detector.NORMAL, p_dropout=0.0, burst_outlier=0.0)
    burst = dataclasses.replace(quiet, p_burst_start=1.0, burst_frames=1e6)
    uv = detector.project_model(_fixed_scene(quiet, 1).T_co[0], X_O, K)[0]
    e_burst = np.asarray(_measure_many(_fixed_scene(burst, 64), 10).z) - np.asarray(uv)
    e_quiet = np.asarray(_measure_many(_fixed_scene(quiet, 64), 10).z) - np.asarray(uv)
    ratio = np.std(e_burst) / np.std(e_quiet)
    assert abs(ratio - burst.burst_noise_factor) < 0.6


def test_clutter_pulls_keypoints_to_the_distractor():
    cond = dataclasses.replace(detector.NORMAL, p_dropout=0.0, p_clutter=1.0)
    sc = _fixed_scene(cond, 64, height=0.5)
    sc = dataclasses.replace(sc, distractor=jnp.broadcast_to(jnp.array([0.05, 0.0, 0.0]), (64, 3)))
    ms = _measure_many(sc, 10)
    C, t = se3.to_rt(sc.T_co[0])
    uv_d = np.asarray(camera.project(K, C @ jnp.array([0.05, 0.0, 0.0]) + t))
    err = np.linalg.norm(np.asarray(ms.z) - uv_d, axis=-1)[np.asarray(ms.mask)]
    assert err.size > 0 and np.percentile(err, 99) < 6 * cond.sigma_px * cond.anisotropy


# Persistent noise: the fraction of the keypoint noise that stays the same over an episode.

QUIET = dataclasses.replace(detector.NORMAL, p_dropout=0.0)


def _errors(persistent, n=256, frames=6):
    """Pixel errors (n, frames, N, 2) and reported covariances of ``n`` copies of one scene."""
    sc = _fixed_scene(QUIET, n)
    uv = detector.project_model(sc.T_co[0], X_O, K)[0]
    ms = _measure_many(sc, frames, persistent=persistent)
    assert bool(jnp.all(ms.mask))
    return np.asarray(ms.z) - np.asarray(uv), np.asarray(ms.Q)


@pytest.mark.slow
def test_fully_persistent_noise_is_the_same_offset_in_every_frame():
    e, Q = _errors(1.0)
    np.testing.assert_allclose(e, np.broadcast_to(e[:, :1], e.shape), atol=1e-4)
    np.testing.assert_array_equal(Q, np.broadcast_to(Q[:, :1], Q.shape))
    assert np.std(e[:, 0]) > 0.5  # but differs from episode to episode


@pytest.mark.slow
def test_white_noise_changes_from_frame_to_frame():
    e, _ = _errors(0.0)
    r = np.corrcoef(e[:, 0].ravel(), e[:, 1].ravel())[0, 1]
    assert abs(r) < 0.1


@pytest.mark.slow
def test_half_persistent_noise_correlates_frames_by_one_half():
    e, _ = _errors(0.5)
    r = np.corrcoef(e[:, 0].ravel(), e[:, 1].ravel())[0, 1]
    assert 0.4 < r < 0.6


@pytest.mark.parametrize("persistent", [0.5, 1.0])
def test_persistence_leaves_the_marginal_spread_unchanged(persistent):
    white, _ = _errors(0.0)
    e, _ = _errors(persistent)
    assert np.std(e[:, 0]) / np.std(white[:, 0]) == pytest.approx(1.0, abs=0.1)


def test_reported_covariance_is_calibrated_under_persistent_noise():
    e, Q = _errors(1.0)
    d2 = np.einsum("...i,...ij,...j->...", e, np.linalg.inv(Q), e)[:, 0]  # test-side reference
    assert np.mean(d2) == pytest.approx(2.0, rel=0.1)  # chi-square, 2 dof


@pytest.mark.parametrize("bad", [-0.1, 1.5, float("nan"), None, "0.5"])
def test_persistent_outside_the_unit_interval_is_an_error_naming_it(bad):
    with pytest.raises(ValueError, match="persistent"):
        detector.scene_detector(X_O, K, persistent=bad)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(width=0), r"^width must be an int >= 1"),
        (dict(height=480.0), r"^height must be an int >= 1"),
        (dict(min_depth=float("nan")), r"^min_depth must be a finite number"),
        (dict(X_o=np.zeros((4, 2))), r"^X_o must have shape \(\.\.\., 3\)"),
    ],
)
def test_scene_detector_refuses_a_bad_image_size_depth_or_model_naming_it(kw, match):
    args = dict(X_o=X_O, K=K) | kw
    with pytest.raises(ValueError, match=match):
        detector.scene_detector(**args)


@pytest.mark.slow
def test_a_distractor_behind_the_camera_attracts_no_keypoint(batches):
    # It projects to a mirrored pixel inside the image; with p_clutter 1 every keypoint used
    # to be reported there.
    _, adverse = batches
    one = jax.tree.map(lambda x: x[:1], adverse)
    cond = dataclasses.replace(one.conditions, p_clutter=jnp.ones(1), p_outlier=jnp.zeros(1))
    C, t = se3.to_rt(one.T_co[0])
    behind = C.T @ (jnp.array([0.0, 0.0, -0.5]) - t)  # object frame, 0.5 m behind the camera
    sc = dataclasses.replace(one, conditions=cond, distractor=behind[None])
    det = detector.scene_detector(X_O, K)
    st = det.init(jax.random.PRNGKey(0), jax.tree.map(lambda x: x[0], sc))
    _, m = det.measure(st, jax.random.PRNGKey(1), one.T_co[0])
    p_d = C @ behind + t
    mirrored = np.asarray(camera.project(K, p_d))
    z = np.asarray(m.z)[np.asarray(m.mask)]
    assert z.shape[0] > 0
    assert np.all(np.linalg.norm(z - mirrored, axis=-1) > 20.0)
