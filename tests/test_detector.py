"""Specification of jaxvs.detector: the Measurement pytree and the synthetic keypoint detector.

The reference projection is NumPy (tests/helpers.project); statistics are over a few thousand
PRNG keys, with tolerances of several standard errors.
"""

import dataclasses
import functools
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import HEIGHT, T_CO, WIDTH, X_O, K, pose, project, rot
from jaxvs.detector import Measurement, SyntheticNoise

from jaxvs import detector

N = X_O.shape[0]
KEYS = jax.random.split(jax.random.PRNGKey(0), 4000)

_synthetic = jax.jit(detector.synthetic, static_argnames="noise")
_batch = jax.jit(
    jax.vmap(detector.synthetic, in_axes=(0, None, None, None, None)), static_argnums=4
)


def _binomial_ok(count, n, p, n_sigma=5.0):
    return abs(count - n * p) <= n_sigma * np.sqrt(n * p * (1 - p))


# Near-exact keypoints (sigma_px must be > 0: the reported covariance is sigma_px^2 I).
NOISELESS = SyntheticNoise(sigma_px=1e-9)
# One noisy configuration for all the statistics (one compile): frame drops, then dropouts among
# the kept frames, then outliers among the reported keypoints, then Gaussian noise on the rest.
NOISY = SyntheticNoise(sigma_px=1.5, p_outlier=0.2, p_dropout=0.3, p_frame_drop=0.25)


@functools.cache
def noisy_batch():
    m = jax.device_get(_batch(KEYS, T_CO, X_O, K, NOISY))
    e = np.asarray(m.z) - project(K, T_CO, X_O)
    return m, e


def _outliers(m, e):
    # Inliers lie within 8 px = 5.3 sigma (probability 7e-7 each to lie beyond); an outlier
    # lands within 8 px of the truth with probability pi 64 / (640 480) ~ 7e-4.
    return np.asarray(m.mask) & (np.linalg.norm(e, axis=-1) > 8.0)


def test_noiseless_detector_returns_the_true_projection():
    m = _synthetic(KEYS[0], T_CO, X_O, K, NOISELESS)
    uv, depth = jax.jit(detector.project_model)(T_CO, X_O, K)
    # Equal to the noise (1e-9 px; 100 sigma here).
    np.testing.assert_allclose(np.asarray(m.z), np.asarray(uv), rtol=0, atol=1e-7)
    np.testing.assert_allclose(np.asarray(uv), project(K, T_CO, X_O), rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(depth), (X_O @ T_CO[:3, :3].T + T_CO[:3, 3])[:, 2])
    assert np.all(np.asarray(m.mask)) and bool(m.frame_ok)
    np.testing.assert_allclose(np.asarray(m.Q), np.broadcast_to(1e-18 * np.eye(2), (N, 2, 2)))


def test_pixel_noise_has_the_configured_standard_deviation():
    m, e = noisy_batch()
    inl = np.asarray(m.mask) & ~_outliers(m, e)
    ei = e[inl]  # (n, 2), ~19000 keypoints
    sigma = NOISY.sigma_px
    # The std is known to ~0.5 %, the mean to ~0.01 sigma.
    np.testing.assert_allclose(ei.std(0), sigma, rtol=0.03)
    assert np.all(np.abs(ei.mean(0)) < 0.03 * sigma)
    assert abs(np.corrcoef(ei[:, 0], ei[:, 1])[0, 1]) < 0.03
    # Reported covariance: sigma^2 I for every keypoint.
    Q = np.asarray(m.Q)
    np.testing.assert_allclose(Q, np.broadcast_to(sigma**2 * np.eye(2), Q.shape))


def test_dropout_rate_matches_its_parameter():
    m, _ = noisy_batch()
    mask, frame_ok = np.asarray(m.mask), np.asarray(m.frame_ok)
    kept = mask[frame_ok]  # all keypoints are in view: only dropouts remove them
    p = NOISY.p_dropout
    assert _binomial_ok(int((~kept).sum()), kept.size, p)
    # Independent across keypoints: every keypoint drops at the same rate.
    per_kp = (~kept).mean(0)
    assert np.all(np.abs(per_kp - p) < 5 * np.sqrt(p * (1 - p) / kept.shape[0]))
    # Missing keypoints carry finite placeholder values.
    z = np.asarray(m.z)
    assert np.all(np.isfinite(z))
    np.testing.assert_array_equal(z[~mask], 0.0)


def test_outlier_rate_matches_its_parameter_and_outliers_are_uniform_in_the_image():
    m, e = noisy_batch()
    mask = np.asarray(m.mask)
    out = _outliers(m, e)
    p = NOISY.p_outlier
    assert _binomial_ok(int(out.sum()), int(mask.sum()), p * (1 - 7e-4))
    # Outliers are reported (mask True) with the nominal, over-confident covariance.
    Qo = np.asarray(m.Q)[out]
    np.testing.assert_allclose(Qo, np.broadcast_to(NOISY.sigma_px**2 * np.eye(2), Qo.shape))
    zo = np.asarray(m.z)[out]
    assert np.all((zo >= 0) & (zo <= [WIDTH, HEIGHT]))
    np.testing.assert_allclose(zo.mean(0), [WIDTH / 2, HEIGHT / 2], rtol=0.03)
    np.testing.assert_allclose(zo.std(0), np.array([WIDTH, HEIGHT]) / np.sqrt(12), rtol=0.03)


def test_frame_drop_rate_matches_its_parameter():
    m, _ = noisy_batch()
    mask, frame_ok = np.asarray(m.mask), np.asarray(m.frame_ok)
    dropped = ~frame_ok
    assert _binomial_ok(int(dropped.sum()), len(KEYS), NOISY.p_frame_drop, n_sigma=5.0)
    assert not np.any(mask[dropped])
    np.testing.assert_array_equal(frame_ok, mask.any(-1))


def test_certain_frame_drop_reports_no_keypoint():
    m = _batch(KEYS[:64], T_CO, X_O, K, SyntheticNoise(p_frame_drop=1.0))
    assert not np.any(np.asarray(m.mask))
    assert not np.any(np.asarray(m.frame_ok))
    assert np.all(np.isfinite(np.asarray(m.z)))


def test_keypoints_outside_the_image_or_behind_the_camera_are_not_reported():
    # Nine points in the camera frame (T = I), N as the model so the compile is shared.
    X_c = np.array(
        [
            [0.0, 0.0, 0.01],  # in the image, closer than min_depth (0.02 m)
            [0.0, 0.0, 0.019],  # closer than min_depth
            [0.0, 0.0, 0.021],  # seen
            [0.1, 0.05, -0.5],  # behind; its formal projection (197, 178) is in the image
            [0.0, 0.0, -0.1],  # behind, on the axis
            [0.3, 0.0, 0.5],  # u = 689: right of the image
            [-0.27, 0.0, 0.5],  # u = -12: left
            [0.0, 0.2, 0.5],  # v = 486: below
            [0.0, -0.19, 0.5],  # v = 6.3: seen
        ]
    )
    expected = np.array([False, False, True, False, False, False, False, False, True])
    m = _synthetic(KEYS[1], np.eye(4), X_c, K, NOISELESS)
    np.testing.assert_array_equal(np.asarray(m.mask), expected)
    assert bool(m.frame_ok)
    assert np.all(np.isfinite(np.asarray(m.z)))
    # The object itself across the image borders, against the NumPy reference.
    for T in [
        pose(rot([0.0, 0.3, 0.0]), [0.075, 0.0, 0.15]),  # right border
        pose(rot([0.2, 0.0, 0.1]), [0.0, -0.058, 0.15]),  # top border
    ]:
        uv = project(K, T, X_O)
        seen = (uv[:, 0] >= 0) & (uv[:, 0] < WIDTH) & (uv[:, 1] >= 0) & (uv[:, 1] < HEIGHT)
        assert 0 < seen.sum() < N
        m = _synthetic(KEYS[1], T, X_O, K, NOISELESS)
        np.testing.assert_array_equal(np.asarray(m.mask), seen)


def test_image_size_is_respected():
    # A smaller image crops keypoints the 640x480 image sees.
    T = pose(np.eye(3), [0.03, 0.0, 0.15])
    full = _synthetic(KEYS[2], T, X_O, K, NOISELESS)
    small = _synthetic(KEYS[2], T, X_O, K, SyntheticNoise(sigma_px=1e-9, width=420))
    uv = project(K, T, X_O)
    assert np.all(np.asarray(full.mask))
    np.testing.assert_array_equal(np.asarray(small.mask), uv[:, 0] < 420)


def test_same_key_same_measurement_different_key_different_noise():
    a = _synthetic(KEYS[5], T_CO, X_O, K, NOISY)
    b = _synthetic(KEYS[5], T_CO, X_O, K, NOISY)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # The batched detector gives the same measurement for the same key.
    m, _ = noisy_batch()
    for k in (5, 17):
        a = _synthetic(KEYS[k], T_CO, X_O, K, NOISY)
        np.testing.assert_array_equal(np.asarray(a.mask), m.mask[k])
        np.testing.assert_allclose(np.asarray(a.z), m.z[k], rtol=1e-14, atol=1e-12)
    # Different keys, different noise.
    assert not np.allclose(m.z[0], m.z[1])


def test_float32_model_gives_float32_measurements():
    f32 = np.float32
    m = _synthetic(KEYS[0], T_CO.astype(f32), X_O.astype(f32), K.astype(f32), NOISY)
    assert m.z.dtype == jnp.float32 and m.Q.dtype == jnp.float32
    assert m.mask.dtype == jnp.bool_
    assert np.all(np.isfinite(np.asarray(m.z)))


def test_measurement_is_a_pytree_that_vmaps():
    m, _ = noisy_batch()
    B = len(KEYS)
    assert isinstance(m, Measurement)
    assert m.z.shape == (B, N, 2) and m.Q.shape == (B, N, 2, 2)
    assert m.mask.shape == (B, N) and m.frame_ok.shape == (B,)
    leaves, treedef = jax.tree.flatten(m)
    assert len(leaves) == 4
    assert isinstance(jax.tree.unflatten(treedef, leaves), Measurement)


def test_measurement_create_validates_and_derives_frame_ok():
    z = project(K, T_CO, X_O)
    Q = np.broadcast_to(np.eye(2), (N, 2, 2))
    m = Measurement.create(z, Q)
    assert np.all(np.asarray(m.mask)) and bool(m.frame_ok)
    m = Measurement.create(z, Q, np.zeros(N, bool))
    assert not bool(m.frame_ok)
    m = Measurement.create(z.astype(np.float32), Q)
    assert m.Q.dtype == m.z.dtype == jnp.float32


@pytest.mark.parametrize(
    "args, name",
    [
        ((np.zeros((N, 3)), np.ones((N, 2, 2))), "z"),
        ((np.zeros(N), np.ones((N, 2, 2))), "z"),
        ((np.zeros((N, 2), int), np.ones((N, 2, 2))), "z"),
        ((np.zeros((N, 2)), np.ones((N, 2))), "Q"),
        ((np.zeros((N, 2)), np.ones((N, 3, 3))), "Q"),
        ((np.zeros((N, 2)), np.ones((N - 1, 2, 2))), "Q"),
        ((np.zeros((N, 2)), np.ones((N, 2, 2)), np.ones(N - 1, bool)), "mask"),
        ((np.zeros((N, 2)), np.ones((N, 2, 2)), np.ones((N, 1), bool)), "mask"),
    ],
)
def test_measurement_create_rejects_bad_shapes_naming_the_argument(args, name):
    with pytest.raises(ValueError, match=rf"\b{re.escape(name)}\b"):
        Measurement.create(*args)


@pytest.mark.parametrize("sigma", [0.0, -1.0, float("nan"), float("inf")])
def test_synthetic_noise_refuses_a_sigma_that_is_not_positive_and_finite(sigma):
    # A zero covariance marks every keypoint invalid: PnP and the EKF would never start.
    with pytest.raises(ValueError, match=r"sigma_px.*> 0.*covariance"):
        SyntheticNoise(sigma_px=sigma)


@pytest.mark.parametrize(
    "kw, name",
    [
        ({"p_outlier": 1.5}, "p_outlier"),
        ({"p_dropout": -0.1}, "p_dropout"),
        ({"p_frame_drop": float("nan")}, "p_frame_drop"),
        ({"width": 0}, "width"),
        ({"height": 480.0}, "height"),
        ({"min_depth": float("nan")}, "min_depth"),
        ({"sigma_px": "1"}, "sigma_px"),
    ],
)
def test_synthetic_noise_refuses_bad_rates_and_sizes_naming_the_field(kw, name):
    with pytest.raises(ValueError, match=rf"^{name}\b"):
        SyntheticNoise(**kw)


def test_synthetic_noise_is_a_pytree_of_its_rates_with_the_image_size_static():
    noise = SyntheticNoise(sigma_px=2.0, p_outlier=0.1, width=320, height=240, min_depth=0.05)
    leaves, treedef = jax.tree.flatten(noise)
    assert leaves == [2.0, 0.1, 0.0, 0.0, 0.05]
    assert jax.tree.unflatten(treedef, leaves) == noise
    other = jax.tree.structure(SyntheticNoise(width=640, height=240))
    assert treedef != other  # the image size is part of the structure (a new compile)


def test_one_compiled_synthetic_detector_serves_every_noise_level():
    traces = []

    def measure(key, noise):
        traces.append(None)
        return detector.synthetic(key, T_CO, X_O, K, noise)

    f = jax.jit(measure)
    for noise in (SyntheticNoise(sigma_px=0.5), NOISY):
        got = f(KEYS[3], noise)
        want = _synthetic(KEYS[3], T_CO, X_O, K, noise)
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert len(traces) == 1


def test_vmap_over_a_batch_of_noise_levels_equals_each_level_alone():
    sigmas = np.array([0.5, 1.0, 3.0])
    noise = SyntheticNoise(sigma_px=sigmas, p_dropout=np.array([0.0, 0.5, 0.9]))
    axes = jax.tree.map(lambda x: 0 if np.ndim(x) else None, noise)
    batch = jax.jit(jax.vmap(detector.synthetic, in_axes=(None, None, None, None, axes)))
    m = batch(KEYS[4], T_CO, X_O, K, noise)
    for i, s in enumerate(sigmas):
        one = _synthetic(
            KEYS[4], T_CO, X_O, K, SyntheticNoise(sigma_px=s, p_dropout=[0, 0.5, 0.9][i])
        )
        np.testing.assert_allclose(np.asarray(m.z[i]), np.asarray(one.z), rtol=1e-6, atol=1e-4)
        np.testing.assert_array_equal(np.asarray(m.mask[i]), np.asarray(one.mask))
        np.testing.assert_allclose(np.asarray(m.Q[i, :, 0, 0]), s**2, rtol=1e-6)


@pytest.mark.parametrize(
    "kw, name",
    [
        ({"sigma_px": np.array([1.0, 0.0])}, "sigma_px"),
        ({"p_dropout": np.array([0.5, 1.5])}, "p_dropout"),
        ({"min_depth": np.array([0.1, np.inf])}, "min_depth"),
    ],
)
def test_a_batch_of_rates_is_checked_entry_by_entry(kw, name):
    with pytest.raises(ValueError, match=rf"^{name}\b"):
        SyntheticNoise(**kw)


def _frame(variances, mask):
    Q = jnp.stack([jnp.diag(jnp.asarray(v, jnp.float32)) for v in variances])
    z = jnp.arange(2.0 * len(variances), dtype=jnp.float32).reshape(-1, 2)
    return Measurement.create(z, Q, jnp.asarray(mask))


def test_isotropic_gives_every_keypoint_the_frames_mean_eigenvalue():
    m = _frame([[1.0, 3.0], [5.0, 7.0], [1e6, 1e6]], [True, True, False])
    iso = jax.jit(detector.isotropic)(m)
    np.testing.assert_allclose(np.asarray(iso.Q), np.broadcast_to(4.0 * np.eye(2), (3, 2, 2)))
    for f in ("z", "mask", "frame_ok"):
        np.testing.assert_array_equal(np.asarray(getattr(iso, f)), np.asarray(getattr(m, f)))


def test_isotropic_of_a_frame_without_keypoints_is_finite():
    iso = detector.isotropic(_frame([[2.0, 2.0], [3.0, 3.0]], [False, False]))
    np.testing.assert_array_equal(np.asarray(iso.Q), np.broadcast_to(np.eye(2), (2, 2, 2)))


def test_isotropic_vmaps_over_frames():
    a = _frame([[1.0, 1.0], [3.0, 3.0]], [True, True])
    b = _frame([[8.0, 8.0], [0.5, 0.5]], [True, False])
    both = jax.tree.map(lambda x, y: jnp.stack([x, y]), a, b)
    Q = np.asarray(jax.vmap(detector.isotropic)(both).Q)
    np.testing.assert_allclose(Q[:, 0, 0, 0], [2.0, 8.0])


def test_map_measurements_applies_to_measure_and_measure_active():
    base = detector.Detector(
        init=lambda key, scenario: jnp.zeros((), jnp.int32),
        measure=lambda s, key, T: (s + 1, _frame([[1.0, 1.0], [3.0, 3.0]], [True, True])),
        measure_active=lambda s, key, T, on: (
            s + 2,
            _frame([[5.0, 5.0], [7.0, 7.0]], [True, True]),
        ),
    )
    det = detector.map_measurements(base, detector.isotropic)
    s0 = det.init(None, None)
    s1, m1 = det.measure(s0, None, None)
    s2, m2 = det.measure_active(s0, None, None, True)
    assert int(s1) == 1 and int(s2) == 2
    np.testing.assert_allclose(np.asarray(m1.Q)[:, 0, 0], [2.0, 2.0])
    np.testing.assert_allclose(np.asarray(m2.Q)[:, 0, 0], [6.0, 6.0])
    plain = detector.map_measurements(
        detector.stateless(lambda k, T: base.measure(0, k, T)[1]), detector.isotropic
    )
    assert plain.measure_active is None and plain.measure_guided is None
    assert det.measure_guided is None


def test_map_measurements_applies_to_measure_guided_and_passes_the_prior_on():
    """The mapped ``measure_guided`` gets the prior (here: a frame whose variances say whether
    it was told a prediction) and returns ``fn`` of its frame."""
    base = detector.Detector(
        init=lambda key, scenario: jnp.zeros((), jnp.int32),
        measure=lambda s, key, T: (s + 1, _frame([[1.0, 1.0], [3.0, 3.0]], [True, True])),
        measure_guided=lambda s, key, T, prior, on: (
            s + 3,
            _frame(jnp.where(prior.ok & on, 9.0, 5.0) * jnp.ones((2, 2)), [True, True]),
        ),
    )
    det = detector.map_measurements(base, detector.isotropic)
    assert det.measure_active is None
    s0 = det.init(None, None)
    told = dataclasses.replace(detector.Prior.none(jnp.float32), ok=jnp.array(True))
    s1, m1 = det.measure_guided(s0, None, None, told, True)
    _, m2 = det.measure_guided(s0, None, None, detector.Prior.none(jnp.float32), True)
    assert int(s1) == 3
    np.testing.assert_allclose(np.asarray(m1.Q)[:, 0, 0], [9.0, 9.0])
    np.testing.assert_allclose(np.asarray(m2.Q)[:, 0, 0], [5.0, 5.0])


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_prior_none_is_no_prediction_with_finite_values(dtype):
    p = detector.Prior.none(dtype)
    assert not bool(p.ok) and p.ok.shape == () and p.ok.dtype == jnp.bool_
    np.testing.assert_array_equal(np.asarray(p.T_co), np.eye(4))
    np.testing.assert_array_equal(np.asarray(p.P), np.eye(6))
    assert p.T_co.dtype == p.P.dtype == dtype


def test_prior_is_a_pytree_that_vmaps():
    p = detector.Prior.none(jnp.float32)
    assert len(jax.tree.leaves(p)) == 3
    batch = jax.vmap(lambda x: dataclasses.replace(p, T_co=p.T_co * x, ok=x > 1.0))(jnp.arange(3.0))
    assert isinstance(batch, detector.Prior)
    assert batch.T_co.shape == (3, 4, 4) and batch.P.shape == (3, 6, 6)
    np.testing.assert_array_equal(np.asarray(batch.ok), [False, False, True])
    assert "Prior" in detector.__all__


@pytest.mark.parametrize(
    "kw, name",
    [
        ({"sigma_px": 0.0}, "sigma_px"),  # would make every noise factor NaN: empty frames
        ({"p_dropout": 2.0}, "p_dropout"),
        ({"burst_outlier": -0.1}, "burst_outlier"),
        ({"burst_frames": 0.5}, "burst_frames"),
        ({"anisotropy": 0.5}, "anisotropy"),
        ({"sigma_spread": float("nan")}, "sigma_spread"),
    ],
)
def test_conditions_refuse_bad_rates_naming_the_field(kw, name):
    with pytest.raises(ValueError, match=rf"^{name}\b"):
        detector.Conditions(**kw)


def test_conditions_rebuild_from_placeholder_leaves_for_vmap():
    # vmap's in_axes written as the tree of zeros: not a condition a user built.
    batch = jax.tree.map(lambda x: jnp.full((3,), x), detector.ADVERSE)
    axes = jax.tree.map(lambda _: 0, detector.ADVERSE)
    out = jax.vmap(lambda c: c.sigma_px * c.p_dropout, in_axes=(axes,))(batch)
    np.testing.assert_allclose(np.asarray(out), 1.5 * 0.03, rtol=1e-6)


def test_isotropic_leaves_a_keypoint_without_a_usable_covariance_out_of_the_mean():
    # One NaN covariance stays out of the frame's mean: otherwise every keypoint's covariance
    # would be NaN, and the frame would lose them all.
    m = _frame([[1.0, 3.0], [5.0, 7.0], [1.0, 1.0]], [True, True, True])
    Q = m.Q.at[2].set(jnp.nan)
    iso = detector.isotropic(dataclasses.replace(m, Q=Q))
    np.testing.assert_allclose(np.asarray(iso.Q[:2]), np.broadcast_to(4.0 * np.eye(2), (2, 2, 2)))
    assert np.all(np.isnan(np.asarray(iso.Q[2])))  # still not a covariance: still left out


def test_synthetic_takes_model_points_as_a_list():
    key = jax.random.PRNGKey(3)
    as_list = detector.synthetic(key, T_CO, np.asarray(X_O).tolist(), K, NOISELESS)
    as_array = detector.synthetic(key, T_CO, jnp.asarray(X_O), K, NOISELESS)
    np.testing.assert_array_equal(as_list.z, as_array.z)
    np.testing.assert_array_equal(as_list.mask, as_array.mask)


def test_usable_keypoints_are_the_reported_ones_of_a_frame_that_is_not_dropped():
    mask = jnp.array([True, False, True])
    kept = detector.Measurement(jnp.zeros((3, 2)), jnp.zeros((3, 2, 2)), mask, jnp.array(True))
    dropped = dataclasses.replace(kept, frame_ok=jnp.array(False))
    np.testing.assert_array_equal(kept.usable, mask)
    np.testing.assert_array_equal(dropped.usable, [False, False, False])
    stacked = jax.tree.map(lambda a, b: jnp.stack([a, b]), kept, dropped)  # (T, N) frames
    np.testing.assert_array_equal(stacked.usable, [mask, [False, False, False]])
