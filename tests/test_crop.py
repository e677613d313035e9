"""Specification of keypoint_net.crop: the second stage's zoom-in window on the part."""

from __future__ import annotations

import functools
import math

import jax
import numpy as np
import pytest
from helpers import T_CO, K
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxvs import camera
from keypoint_net import crop as C

CFG = C.CropConfig()
SMALL = C.CropConfig(size=32)
TINY = C.CropConfig(size=16)
DTYPES = (np.float32, np.float64)


def _radius_for_scale(s: float, cfg: C.CropConfig) -> float:
    """The image radius whose window has crop pixels of ``s`` image pixels."""
    return s * cfg.fill * cfg.size / 2


def _scale(crop) -> float:
    return float(np.sqrt(abs(np.linalg.det(np.asarray(crop.A[:, :2], np.float64)))))


def _centre(crop, cfg=CFG) -> np.ndarray:
    """The image position of the crop's centre pixel."""
    m = (cfg.size - 1) / 2
    return np.asarray(C.to_image(np.array([m, m]), np.eye(2), crop)[0])


def _positions(crop, cfg) -> np.ndarray:
    """Image positions (size, size, 2) of the crop's pixel centres, float64."""
    vc, uc = np.mgrid[0 : cfg.size, 0 : cfg.size]
    A = np.asarray(crop.A, np.float64)
    return np.stack([uc, vc], -1) @ A[:, :2].T + A[:, 2]


def _linear_image(h: int, w: int, a: float, b: float, c: float) -> np.ndarray:
    """(h, w, 1) uint8 with the value ``c + a u + b v`` (integers) at pixel (u, v)."""
    vv, uu = np.mgrid[0:h, 0:w]
    f = c + a * uu + b * vv
    assert f.max() <= 255 and np.allclose(f, np.round(f))
    return f.astype(np.uint8)[..., None]


# Jitted once per configuration: hypothesis calls these many times.
_window = jax.jit(C.window, static_argnames="cfg")
_to_crop = jax.jit(C.to_crop)
_to_image = jax.jit(C.to_image)
_sample = jax.jit(C.sample, static_argnames="cfg")

centres = st.tuples(st.floats(-200, 840), st.floats(-200, 680))
radii = st.floats(CFG.min_radius_px, 400.0)  # above the clip
angles = st.floats(-math.pi, math.pi)


@pytest.mark.parametrize("dtype", DTYPES)
@settings(max_examples=40, deadline=None)
@given(
    centre=centres,
    radius=radii,
    angle=angles,
    p=st.tuples(st.floats(-300, 940), st.floats(-300, 780)),
    q=st.tuples(st.floats(-64, 192), st.floats(-64, 192)),
)
def test_to_image_undoes_to_crop(dtype, centre, radius, angle, p, q):
    crop = _window(np.array(centre, dtype), dtype(radius), CFG, dtype(angle))
    assert crop.A.dtype == dtype and bool(crop.ok)
    eye = np.eye(2, dtype=dtype)
    p, q = np.array(p, dtype), np.array(q, dtype)
    # Image -> crop -> image, to float32's or float64's resolution of image coordinates ~1000 px.
    in_crop = _to_crop(p, crop)
    back, _ = _to_image(in_crop, eye, crop)
    assert in_crop.dtype == dtype and back.dtype == dtype
    np.testing.assert_allclose(np.asarray(back), p, atol=1e-2 if dtype == np.float32 else 1e-9)
    # Crop -> image -> crop (crop pixels of 0.08-8 image pixels).
    there, _ = _to_image(q, eye, crop)
    np.testing.assert_allclose(
        np.asarray(_to_crop(there, crop)), q, atol=2e-2 if dtype == np.float32 else 1e-8
    )


@settings(max_examples=30, deadline=None)
@given(centre=centres, radius=radii, angle=angles, direction=angles)
def test_centre_pixel_maps_to_centre_and_radius_to_fill(centre, radius, angle, direction):
    crop = _window(np.array(centre), radius, CFG, angle)
    m = (CFG.size - 1) / 2
    p, _ = _to_image(np.array([m, m]), np.eye(2), crop)
    np.testing.assert_allclose(np.asarray(p), centre, atol=1e-9)
    # A point radius_px from the centre lies fill * size / 2 crop pixels from the crop's centre.
    rim = np.array(centre) + radius * np.array([math.cos(direction), math.sin(direction)])
    d = np.linalg.norm(np.asarray(_to_crop(rim, crop)) - m)
    assert d == pytest.approx(CFG.fill * CFG.size / 2, rel=1e-9)


def test_angle_turns_the_crop_axes_in_the_image():
    crop = C.window(np.array([300.0, 200.0]), 48.0, CFG, math.pi / 2)
    A = np.asarray(crop.A)
    s = _scale(crop)
    # The crop's u axis points along +v of the image (image y is down: a clockwise turn on screen).
    np.testing.assert_allclose(A[:, 0], [0.0, s], atol=1e-12)
    np.testing.assert_allclose(A[:, 1], [-s, 0.0], atol=1e-12)


def test_radius_is_clipped_below_and_bad_windows_are_flagged_finite():
    small = C.window(np.array([10.0, 20.0]), 1.0, CFG)
    assert bool(small.ok)
    assert _scale(small) == pytest.approx(2 * CFG.min_radius_px / CFG.fill / CFG.size)
    win = jax.jit(C.window)
    for centre, radius, angle in [
        ([np.nan, 5.0], 20.0, 0.0),
        ([5.0, np.inf], 20.0, 0.0),
        ([5.0, 5.0], np.nan, 0.0),
        ([5.0, 5.0], 0.0, 0.0),
        ([5.0, 5.0], -3.0, 0.0),
        ([5.0, 5.0], 20.0, np.nan),
    ]:
        crop = win(np.array(centre), np.float64(radius), angle=np.float64(angle))
        assert not bool(crop.ok), (centre, radius, angle)
        assert np.all(np.isfinite(crop.A))
        assert _scale(crop) == pytest.approx(2 * CFG.min_radius_px / CFG.fill / CFG.size)


def test_sample_at_scale_up_to_one_is_exact_bilinear():
    img = _linear_image(64, 96, 1, 2, 20)  # 20 + u + 2 v
    for s, angle in [(0.8, 0.4), (1.0, -1.1), (0.37, 2.0)]:
        crop = C.window(np.array([47.3, 30.6]), _radius_for_scale(s, SMALL), SMALL, angle)
        p = _positions(crop, SMALL)
        assert p.min() >= 0 and p[..., 0].max() <= 95 and p[..., 1].max() <= 63
        out = np.asarray(_sample(img, crop, SMALL))[..., 0].astype(float)
        assert np.max(np.abs(out - (20 + p[..., 0] + 2 * p[..., 1]))) <= 0.5 + 1e-3, (s, angle)


@pytest.mark.parametrize("s", [2.0, 3.0, 3.9, 5.0, 7.5])
def test_pyramid_levels_are_aligned_with_level_zero(s):
    # Box averages of a linear image are the same linear function at the level's pixel centres
    # 2^l u_l + (2^l - 1) / 2: any offset error shows as a value error of 1 or more.
    img = _linear_image(128, 128, 1, 1, 0)
    crop = C.window(np.array([64.2, 63.7]), _radius_for_scale(s, TINY), TINY)
    p = _positions(crop, TINY)
    assert p.min() >= 1.5 and p.max() <= 125.5  # within level 2's pixel centres
    out = np.asarray(_sample(img, crop, TINY))[..., 0].astype(float)
    assert np.max(np.abs(out - (p[..., 0] + p[..., 1]))) <= 0.5 + 1e-3


def test_pyramid_removes_aliasing_when_the_crop_shrinks_the_image():
    vv, uu = np.mgrid[0:256, 0:256]
    board = (255 * ((uu + vv) % 2)).astype(np.uint8)[..., None]  # 1-pixel checkerboard

    def spread(s, cfg):
        crop = C.window(np.array([127.3, 126.8]), _radius_for_scale(s, cfg), cfg, 0.1)
        out = np.asarray(_sample(board, crop, cfg)).astype(float)
        return np.max(np.abs(out - 127.5))

    assert spread(2.1, SMALL) <= 1.0  # level 1: every 2x2 average is 127.5
    assert spread(3.9, SMALL) <= 1.0
    assert spread(1.9, SMALL) > 60  # level 0: the checkerboard itself
    assert spread(3.0, C.CropConfig(size=32, levels=1)) > 60  # no pyramid: aliasing


def test_sample_is_zero_outside_the_image():
    img = np.repeat(_linear_image(64, 96, 1, 2, 20), 3, axis=-1)  # RGB, >= 20 inside
    for s in (0.9, 2.5):  # levels 0 and 1
        crop = C.window(np.array([2.0, 60.0]), _radius_for_scale(s, SMALL), SMALL, 0.3)
        p = _positions(crop, SMALL)
        out = np.asarray(_sample(img, crop, SMALL))
        assert out.shape == (32, 32, 3) and out.dtype == np.uint8
        outside = (p[..., 0] < -0.5) | (p[..., 1] > 63.5)
        inside = (p[..., 0] > -0.49) & (p[..., 1] < 63.49)
        assert outside.sum() > 100 and inside.sum() > 100
        assert np.all(out[outside] == 0)
        assert np.all(out[inside] >= 19)


def test_sample_mask_is_nearest_neighbour_and_false_outside():
    vv, uu = np.mgrid[0:48, 0:64]
    mask = (uu - 30.0) ** 2 + (vv - 20.0) ** 2 < 12.0**2
    crop = C.window(np.array([40.0, 10.0]), 15.0, SMALL, 0.7)
    p = _positions(crop, SMALL)
    iu, iv = np.floor(p[..., 0] + 0.5).astype(int), np.floor(p[..., 1] + 0.5).astype(int)
    inside = (iu >= 0) & (iu < 64) & (iv >= 0) & (iv < 48)
    expected = inside & mask[np.clip(iv, 0, 47), np.clip(iu, 0, 63)]
    out = np.asarray(jax.jit(C.sample_mask, static_argnames="cfg")(mask, crop, SMALL))
    assert out.dtype == bool and (~inside).sum() > 50 and expected.sum() > 50
    np.testing.assert_array_equal(out, expected)


@pytest.mark.parametrize("dtype", DTYPES)
def test_from_pose_agrees_with_the_camera_projection(dtype):
    centre_o, radius_o = np.array([0.01, -0.02, 0.005]), 0.04
    args = T_CO.astype(dtype), centre_o.astype(dtype), dtype(radius_o), K.astype(dtype)
    crop = jax.jit(C.from_pose)(*args)
    assert bool(crop.ok) and crop.A.dtype == dtype
    p_c = T_CO[:3, :3] @ centre_o + T_CO[:3, 3]
    uv = np.asarray(camera.project(K, p_c))
    expected = C.window(uv, 0.5 * (K[0, 0] + K[1, 1]) * radius_o / p_c[2], CFG)
    tol = 1e-4 if dtype == np.float32 else 1e-10
    np.testing.assert_allclose(np.asarray(crop.A), np.asarray(expected.A), rtol=tol, atol=tol)


def test_from_pose_behind_or_at_the_camera_is_not_ok_and_finite():
    for z in (-0.3, 0.0, 5e-4, np.nan):
        T = T_CO.copy()
        T[2, 3] = z
        crop = jax.jit(C.from_pose)(T, np.zeros(3), 0.04, K)
        assert not bool(crop.ok), z
        assert np.all(np.isfinite(crop.A))


def test_from_keypoints_centres_on_the_last_keypoint_when_detected():
    z = np.array([[110, 200], [90, 200], [100, 230], [103, 180], [500, 500], [103, 201]], float)
    mask = np.array([True, True, True, True, False, True])  # the far-off one is not detected
    crop = jax.jit(C.from_keypoints)(z, mask)
    assert bool(crop.ok)
    np.testing.assert_allclose(_centre(crop), z[-1], atol=1e-9)
    d = np.linalg.norm(z[:4] - z[-1], axis=-1)  # an even count: the mean of the middle two
    expected = 1.25 * np.median(d)
    assert _scale(crop) == pytest.approx(2 * expected / CFG.fill / CFG.size, rel=1e-9)


def test_from_keypoints_falls_back_to_the_median_of_the_detected():
    z = np.array([[10.0, 0.0], [0.0, 10.0], [30.0, 20.0], [np.nan, 1e9], [7.0, 7.0]])
    mask = np.array([True, True, True, True, False])  # the NaN one counts as not detected
    crop = jax.jit(C.from_keypoints)(z, mask)
    assert bool(crop.ok) and np.all(np.isfinite(crop.A))
    centre = np.median(z[:3], axis=0)  # per axis: (10, 10)
    np.testing.assert_allclose(_centre(crop), centre, atol=1e-9)
    expected = 1.25 * np.median(np.linalg.norm(z[:3] - centre, axis=-1))
    assert _scale(crop) == pytest.approx(2 * expected / CFG.fill / CFG.size, rel=1e-9)


def test_from_keypoints_needs_three_detected():
    z = np.array([[10.0, 0.0], [0.0, 10.0], [30.0, 20.0], [7.0, 7.0]])
    f = jax.jit(C.from_keypoints)
    assert bool(f(z, np.array([True, False, True, True])).ok)
    for mask in ([True, False, False, True], [False, True, True, False], [False] * 4):
        crop = f(z, np.array(mask))
        assert not bool(crop.ok), mask
        assert np.all(np.isfinite(crop.A))


@pytest.mark.parametrize("dtype", DTYPES)
def test_to_image_covariance_is_the_jacobian_sandwich(dtype):
    crop = C.window(np.array([320.0, 240.0], dtype), dtype(60.0), CFG, dtype(0.7))
    uv = np.array([[10.0, 100.0], [64.0, 3.0]], dtype)
    cov = np.array([[[4.0, 1.0], [1.0, 2.0]], [[1.0, -0.5], [-0.5, 3.0]]], dtype)
    out_uv, out_cov = C.to_image(uv, cov, crop)
    assert out_uv.shape == (2, 2) and out_cov.shape == (2, 2, 2) and out_cov.dtype == dtype
    for i in range(2):
        J = jax.jacfwd(lambda x, i=i: C.to_image(x, cov[i], crop)[0])(uv[i])
        tol = 1e-5 if dtype == np.float32 else 1e-12
        np.testing.assert_allclose(np.asarray(out_cov[i]), np.asarray(J @ cov[i] @ J.T), rtol=tol)


def test_jitter_is_deterministic_and_identity_at_zero_spread():
    crop = C.window(np.array([320.0, 240.0]), 50.0, CFG, 0.2)
    key = jax.random.PRNGKey(3)
    a = C.jitter(key, crop, max_angle=0.5)
    b = C.jitter(key, crop, max_angle=0.5)
    np.testing.assert_array_equal(np.asarray(a.A), np.asarray(b.A))
    assert not np.allclose(np.asarray(a.A), np.asarray(crop.A))
    same = jax.jit(C.jitter)(key, crop, 0.0, 0.0, 0.0)
    np.testing.assert_array_equal(np.asarray(same.A), np.asarray(crop.A))
    assert bool(same.ok)


def test_jitter_statistics_match_the_sigmas():
    radius, angle_0 = 150.0, 0.2  # crop pixels of 3.1 image pixels
    crop = C.window(np.array([320.0, 240.0]), radius, CFG, angle_0)
    keys = jax.random.split(jax.random.PRNGKey(0), 4000)
    f = jax.jit(jax.vmap(lambda k: C.jitter(k, crop, 0.1, 0.15, 0.3)))
    A = np.asarray(f(keys).A)
    m = (CFG.size - 1) / 2
    shift = A[:, :, :2] @ np.array([m, m]) + A[:, :, 2] - np.array([320.0, 240.0])
    np.testing.assert_allclose(shift.mean(0), 0.0, atol=1.0)  # 15 px / sqrt(4000) = 0.24
    np.testing.assert_allclose(shift.std(0), 0.1 * radius, rtol=0.08)
    s = np.sqrt(np.abs(np.linalg.det(A[:, :, :2])))
    log_g = np.log(s / _scale(crop))
    assert abs(log_g.mean()) < 0.02 and log_g.std() == pytest.approx(0.15, rel=0.08)
    turn = np.arctan2(A[:, 1, 0], A[:, 0, 0]) - angle_0
    assert np.all(np.abs(turn) <= 0.3 + 1e-9) and np.abs(turn).max() > 0.29
    assert turn.std() == pytest.approx(0.3 / math.sqrt(3), rel=0.08)  # uniform on [-0.3, 0.3]


def test_jit_and_vmap_over_crops_and_images():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (64, 80, 3), dtype=np.uint8)
    centres = np.array([[40.0, 30.0], [10.0, 50.0], [70.0, 5.0], [33.3, 33.3]])
    radii = np.array([6.0, 20.0, 40.0, 13.0])
    angles = np.array([0.0, 0.5, -1.0, 2.0])
    crops = jax.vmap(functools.partial(C.window, cfg=SMALL))(centres, radii, angle=angles)
    assert crops.A.shape == (4, 2, 3) and crops.ok.shape == (4,)
    one = [_sample(img, C.Crop(crops.A[i], crops.ok[i]), SMALL) for i in range(4)]
    batch = jax.jit(jax.vmap(lambda c: C.sample(img, c, SMALL)))(crops)
    assert batch.shape == (4, 32, 32, 3)
    np.testing.assert_array_equal(np.asarray(batch), np.asarray(one))
    imgs = np.stack([img, img[::-1], 255 - img, img[:, ::-1]])
    both = jax.jit(jax.vmap(lambda im, c: C.sample(im, c, SMALL)))(imgs, crops)
    for i in range(4):
        crop_i = C.Crop(crops.A[i], crops.ok[i])
        np.testing.assert_array_equal(
            np.asarray(both[i]), np.asarray(_sample(imgs[i], crop_i, SMALL))
        )


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"size": 100}, "size"),
        ({"size": 0}, "size"),
        ({"size": True}, "size"),
        ({"size": 128.0}, "size"),
        ({"fill": 0}, "fill"),
        ({"fill": 1.5}, "fill"),
        ({"fill": math.nan}, "fill"),
        ({"levels": 0}, "levels"),
        ({"levels": True}, "levels"),
        ({"min_radius_px": 0.0}, "min_radius_px"),
    ],
)
def test_config_rejects_bad_values(kwargs, name):
    with pytest.raises(ValueError, match=name):
        C.CropConfig(**kwargs)


def test_bad_input_raises_value_error_naming_the_argument():
    crop = C.window(np.array([30.0, 20.0]), 10.0, SMALL)
    img = np.zeros((48, 64, 3), np.uint8)
    cases = [
        (lambda: C.sample(img.astype(np.float32), crop, SMALL), "image"),
        (lambda: C.sample(img[..., 0], crop, SMALL), "image"),
        (lambda: C.sample(np.zeros((48, 64, 2), np.uint8), crop, SMALL), "image"),
        (lambda: C.sample(np.zeros((1, 64, 3), np.uint8), crop, SMALL), "image"),
        (lambda: C.sample(img, C.Crop(crop.A[:, :2], crop.ok), SMALL), "crop.A"),
        (lambda: C.sample_mask(img[..., 0], crop, SMALL), "mask"),
        (lambda: C.window(np.zeros(3), 10.0), "centre"),
        (lambda: C.window(np.zeros(2), np.ones(2)), "radius_px"),
        (lambda: C.window(np.zeros(2), 10.0, angle=np.zeros(2)), "angle"),
        (lambda: C.window(np.array([True, False]), 10.0), "centre"),
        (lambda: C.from_pose(np.eye(3), np.zeros(3), 0.1, K), "T_co"),
        (lambda: C.from_pose(np.eye(4), np.zeros(2), 0.1, K), "centre_o"),
        (lambda: C.from_pose(np.eye(4), np.zeros(3), np.ones(1), K), "radius_o"),
        (lambda: C.from_pose(np.eye(4), np.zeros(3), 0.1, K[:2]), "K"),
        (lambda: C.from_keypoints(np.zeros((4, 3)), np.ones(4, bool)), "z"),
        (lambda: C.from_keypoints(np.zeros((2, 2)), np.ones(2, bool)), "z"),
        (lambda: C.from_keypoints(np.zeros((4, 2)), np.ones(4)), "mask"),
        (lambda: C.from_keypoints(np.zeros((4, 2)), np.ones(3, bool)), "mask"),
        (lambda: C.to_crop(np.zeros((5, 3)), crop), "uv"),
        (lambda: C.to_image(np.zeros((5, 2)), np.zeros((4, 2, 2)), crop), "cov"),
        (lambda: C.to_image(np.zeros((5, 2)), np.zeros((5, 2)), crop), "cov"),
        (lambda: C.jitter(jax.random.PRNGKey(0), crop, sigma_centre=-1.0), "sigma_centre"),
        (lambda: C.jitter(jax.random.PRNGKey(0), crop, max_angle=math.inf), "max_angle"),
    ]
    for call, name in cases:
        with pytest.raises(ValueError, match=name):
            call()
