"""Specification of keypoint_net.voting (RANSAC voting) and keypoint_net.calibrate."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from keypoint_net import calibrate, voting

H, W = 48, 64
KP = np.array([[30.3, 20.7], [5.4, 44.6], [60.2, 3.1]], np.float32)  # inside and outside the mask


def _field(noise: float = 0.0, seed: int = 0):
    """Mask logits (H, W) of a rectangle and unit vectors (H, W, K, 2) at KP, plus noise."""
    yy, xx = np.mgrid[0:H, 0:W]
    p = np.stack([xx, yy], -1).astype(np.float32)
    v = KP[None, None] - p[:, :, None]
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    v = v + noise * np.random.default_rng(seed).normal(size=v.shape).astype(np.float32)
    seg = np.where((xx > 15) & (xx < 45) & (yy > 10) & (yy < 35), 4.0, -4.0)
    return jnp.asarray(seg, jnp.float32), jnp.asarray(v)


@pytest.fixture(scope="module")
def vote():
    return jax.jit(voting.vote, static_argnames="cfg")


def test_perfect_field_gives_exact_keypoints(vote):
    seg, v = _field()
    r = vote(jax.random.PRNGKey(0), seg, v)
    assert bool(r.detected) and bool(np.all(r.ok))
    np.testing.assert_allclose(np.asarray(r.uv), KP, atol=2e-2)


def test_covariance_shrinks_with_less_vector_noise(vote):
    traces = []
    for noise in (0.2, 0.05, 0.01):
        seg, v = _field(noise)
        r = vote(jax.random.PRNGKey(1), seg, v)
        traces.append(np.asarray(jnp.trace(r.cov, axis1=-2, axis2=-1)))
    traces = np.array(traces)  # (noise level, K)
    assert np.all(np.diff(traces, axis=0) < 0), traces


def test_covariances_are_symmetric_positive_definite(vote):
    seg, v = _field(0.05)
    c = np.asarray(vote(jax.random.PRNGKey(2), seg, v).cov)
    np.testing.assert_allclose(c, np.swapaxes(c, -1, -2), atol=1e-6)
    assert np.all(np.linalg.eigvalsh(c) > 0)


def test_empty_mask_is_not_detected_and_has_no_nan(vote):
    _, v = _field()
    r = vote(jax.random.PRNGKey(0), -jnp.ones((H, W), jnp.float32), v)
    assert not bool(r.detected) and not np.any(r.ok)
    for a in (r.uv, r.cov, r.inlier_ratio):
        assert np.all(np.isfinite(np.asarray(a)))


def test_tiny_mask_is_not_detected(vote):
    _, v = _field()
    seg = -jnp.ones((H, W), jnp.float32).at[10:13, 10:13].set(1.0)  # 9 pixels < min_pixels
    assert not bool(vote(jax.random.PRNGKey(0), seg, v).detected)


def test_vote_batch_matches_shapes():
    seg, v = _field()
    empty = -jnp.abs(seg)
    r = jax.jit(voting.vote_batch)(
        jax.random.PRNGKey(0), jnp.stack([seg, empty]), jnp.stack([v, v])
    )
    assert r.uv.shape == (2, 3, 2) and r.cov.shape == (2, 3, 2, 2)
    assert r.detected.tolist() == [True, False]


def test_wrong_vector_shape_is_a_value_error():
    seg, v = _field()
    with pytest.raises(ValueError, match="vectors"):
        voting.vote(jax.random.PRNGKey(0), seg, v[:-1])


def test_calibrated_scale_gives_95_percent_coverage():
    rng = np.random.default_rng(0)
    n = 4000
    true_cov = np.array([[4.0, 1.0], [1.0, 2.0]])
    err = rng.multivariate_normal([0, 0], true_cov, size=n)
    truth = rng.uniform(0, 100, (n, 2))
    raw = np.broadcast_to(true_cov / 9.0, (n, 2, 2))  # overconfident by a factor 9
    s = calibrate.fit_scale(truth + err, raw, truth, np.ones(n, bool), min_var=0.0)
    assert 7.5 < s < 10.5
    cov = calibrate.coverage(truth + err, s * raw, truth)
    assert 0.94 < cov < 0.96
