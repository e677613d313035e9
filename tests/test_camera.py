"""Specification of ``jaxvs.camera``: the pinhole model in OpenCV/ViSP conventions.

``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]``, ``u = fx X/Z + s Y/Z + cx``, ``v = fy Y/Z + cy``
(CONVENTIONS.md; ``s`` is the skew, exercised non-zero here). Points are in front of the camera.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import FunctionTable, assert_close
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxvs import camera

SETTINGS = settings(max_examples=50, deadline=None)
DTYPES = [np.float64, np.float32]
RTOL = {np.float64: 1e-12, np.float32: 1e-5}
WIDTH, HEIGHT = 640, 480

# ---------------------------------------------------------------------------------------------
# Strategies
# ---------------------------------------------------------------------------------------------


def _floats(lo, hi):
    return st.floats(lo, hi, allow_subnormal=False)


def _K(fx, fy, cx, cy, s=0.0):
    return np.array([[fx, s, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


intrinsic_matrices = st.builds(
    _K,
    _floats(50.0, 3000.0),
    _floats(50.0, 3000.0),
    _floats(0.0, 1280.0),
    _floats(0.0, 960.0),
    st.one_of(st.just(0.0), _floats(-20.0, 20.0)),  # skew: zero as real cameras, or not
)
points_in_front = st.builds(
    lambda x, y, z: np.array([x, y, z]), _floats(-3.0, 3.0), _floats(-3.0, 3.0), _floats(0.05, 10.0)
)
pixels = st.builds(
    lambda u, v: np.array([u, v]), _floats(-1000.0, 3000.0), _floats(-1000.0, 3000.0)
)
normalized = st.builds(lambda x, y: np.array([x, y]), _floats(-2.0, 2.0), _floats(-2.0, 2.0))


# ---------------------------------------------------------------------------------------------
# Functions under test, jitted once (one compile per dtype)
# ---------------------------------------------------------------------------------------------

project = jax.jit(camera.project)
project_jacobian = jax.jit(camera.project_jacobian)
jacfwd_project = jax.jit(jax.jacfwd(camera.project, argnums=1))
normalize = jax.jit(camera.normalize)
denormalize = jax.jit(camera.denormalize)
in_image = jax.jit(camera.in_image, static_argnums=(1, 2))

K_HAND = _K(500.0, 400.0, 320.0, 240.0)
K_HAND_SKEW = _K(500.0, 400.0, 320.0, 240.0, s=2.0)
P_HAND = np.array([0.1, -0.2, 2.0])

# ---------------------------------------------------------------------------------------------
# intrinsics
# ---------------------------------------------------------------------------------------------


def test_intrinsics_builds_the_opencv_matrix():
    np.testing.assert_array_equal(camera.intrinsics(500.0, 400.0, 320.0, 240.0), K_HAND)


@pytest.mark.parametrize("dtype", DTYPES)
def test_intrinsics_honours_the_dtype_argument(dtype):
    assert camera.intrinsics(500.0, 400.0, 320.0, 240.0, dtype=dtype).dtype == dtype


# ---------------------------------------------------------------------------------------------
# project
# ---------------------------------------------------------------------------------------------


def test_project_of_known_point_by_hand():
    # u = 500 * 0.1/2 + 320 = 345, v = 400 * (-0.2)/2 + 240 = 200.
    assert_close(project(K_HAND, P_HAND), [345.0, 200.0], rtol=1e-15)


def test_project_with_skew_of_known_point_by_hand():
    # u gains s * Y/Z = 2 * (-0.1).
    assert_close(project(K_HAND_SKEW, P_HAND), [344.8, 200.0], rtol=1e-15)


@SETTINGS
@given(K=intrinsic_matrices, z=_floats(0.05, 10.0))
def test_project_of_point_on_optical_axis_is_principal_point(K, z):
    np.testing.assert_array_equal(project(K, np.array([0.0, 0.0, z])), K[:2, 2])


@SETTINGS
@given(K=intrinsic_matrices, p=points_in_front)
def test_project_follows_the_pinhole_formula(K, p):
    x, y = p[0] / p[2], p[1] / p[2]
    expected = [K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]]
    assert_close(project(K, p), expected, atol=1e-10, rtol=1e-14)


@SETTINGS
@given(K=intrinsic_matrices, p=points_in_front, scale=_floats(0.1, 10.0))
def test_project_is_invariant_to_scaling_along_the_ray(K, p, scale):
    assert_close(project(K, scale * p), project(K, p), atol=1e-9, rtol=1e-13)


def test_project_increases_u_with_x_and_v_with_y():
    # OpenCV axes: x right, y down, z forward; u grows to the right and v downwards.
    u0, v0 = np.asarray(project(K_HAND, np.array([0.0, 0.0, 1.0])))
    u1, v1 = np.asarray(project(K_HAND, np.array([0.1, 0.1, 1.0])))
    assert u1 > u0 and v1 > v0


# ---------------------------------------------------------------------------------------------
# project_jacobian
# ---------------------------------------------------------------------------------------------


def test_project_jacobian_of_known_point_by_hand():
    # [[fx/Z, s/Z, -(fx X + s Y)/Z^2], [0, fy/Z, -fy Y/Z^2]] with fx=500, s=2, fy=400, p=(.1,-.2,2).
    expected = [[250.0, 1.0, -12.4], [0.0, 200.0, 20.0]]
    assert_close(project_jacobian(K_HAND_SKEW, P_HAND), expected, rtol=1e-15)


@pytest.mark.parametrize("dtype", DTYPES)
@SETTINGS
@given(K=intrinsic_matrices, p=points_in_front)
def test_project_jacobian_is_the_derivative_of_project(dtype, K, p):
    K, p = K.astype(dtype), p.astype(dtype)
    J = np.asarray(jacfwd_project(K, p))
    assert_close(project_jacobian(K, p), J, atol=RTOL[dtype] * np.abs(J).max(), rtol=RTOL[dtype])


@SETTINGS
@given(K=intrinsic_matrices, p=points_in_front)
def test_project_jacobian_annihilates_the_viewing_ray(K, p):
    # Moving along the ray through p leaves the pixel unchanged: J p = 0.
    J = np.asarray(project_jacobian(K, p))
    assert_close(J @ p, np.zeros(2), atol=1e-12 * np.abs(J).max() * np.abs(p).max())


# ---------------------------------------------------------------------------------------------
# normalize / denormalize
# ---------------------------------------------------------------------------------------------


@SETTINGS
@given(K=intrinsic_matrices, uv=pixels)
def test_denormalize_inverts_normalize(K, uv):
    assert_close(denormalize(K, normalize(K, uv)), uv, atol=1e-10, rtol=1e-13)


@SETTINGS
@given(K=intrinsic_matrices, xy=normalized)
def test_normalize_inverts_denormalize(K, xy):
    assert_close(normalize(K, denormalize(K, xy)), xy, atol=1e-13, rtol=1e-13)


@SETTINGS
@given(K=intrinsic_matrices, p=points_in_front)
def test_normalize_of_projection_is_x_over_z_y_over_z(K, p):
    assert_close(normalize(K, project(K, p)), p[:2] / p[2], atol=1e-13, rtol=1e-12)


@SETTINGS
@given(K=intrinsic_matrices, p=points_in_front)
def test_denormalize_of_x_over_z_is_projection(K, p):
    assert_close(denormalize(K, p[:2] / p[2]), project(K, p), atol=1e-10, rtol=1e-14)


def test_normalize_of_principal_point_is_zero():
    np.testing.assert_array_equal(normalize(K_HAND_SKEW, np.array([320.0, 240.0])), [0.0, 0.0])


# ---------------------------------------------------------------------------------------------
# in_image
# ---------------------------------------------------------------------------------------------

IN_IMAGE_CASES = {
    "origin": ([0.0, 0.0], True),
    "centre": ([320.0, 240.0], True),
    "last_pixel": ([WIDTH - 1e-9, HEIGHT - 1e-9], True),
    "u_at_width": ([float(WIDTH), 10.0], False),
    "v_at_height": ([10.0, float(HEIGHT)], False),
    "u_negative": ([-1e-9, 10.0], False),
    "v_negative": ([10.0, -1e-9], False),
    "far_outside": ([-500.0, 5000.0], False),
    "nan": ([np.nan, 10.0], False),
}


@pytest.mark.parametrize(("uv", "inside"), IN_IMAGE_CASES.values(), ids=IN_IMAGE_CASES.keys())
def test_in_image_is_half_open_box(uv, inside):
    assert bool(in_image(np.array(uv), WIDTH, HEIGHT)) is inside


def test_in_image_is_elementwise_over_a_batch():
    uv = np.array([c[0] for c in IN_IMAGE_CASES.values()])
    expected = [c[1] for c in IN_IMAGE_CASES.values()]
    np.testing.assert_array_equal(in_image(uv.reshape(3, 3, 2), WIDTH, HEIGHT).ravel(), expected)


# ---------------------------------------------------------------------------------------------
# jit, vmap, batch dimensions, dtypes
# ---------------------------------------------------------------------------------------------


def _rng(i):
    return np.random.default_rng(100 + i)


def _K_i(i):
    r = _rng(i).uniform(size=5)
    return _K(300 + 600 * r[0], 300 + 600 * r[1], 200 + 200 * r[2], 150 + 150 * r[3], 4 * r[4] - 2)


def _p_i(i):
    return _rng(i).uniform([-1.0, -1.0, 0.2], [1.0, 1.0, 5.0])


def _uv_i(i):
    return _rng(i).uniform([-100.0, -100.0], [WIDTH + 100.0, HEIGHT + 100.0])


# Each public function: its callable, a factory for its i-th argument tuple, and which arguments
# accept leading batch dimensions.
CASES = {
    "project": (camera.project, lambda i: (_K_i(i), _p_i(i)), (False, True)),
    "project_jacobian": (camera.project_jacobian, lambda i: (_K_i(i), _p_i(i)), (False, True)),
    "normalize": (camera.normalize, lambda i: (_K_i(i), _uv_i(i)), (False, True)),
    "denormalize": (camera.denormalize, lambda i: (_K_i(i), _p_i(i)[:2]), (False, True)),
    "intrinsics": (camera.intrinsics, lambda i: tuple(_K_i(i)[[0, 1, 0, 1], [0, 1, 2, 2]]), ()),
    "in_image": (
        camera.in_image,
        lambda i: (_uv_i(i), np.float64(WIDTH - 10 * i), np.float64(HEIGHT - 10 * i)),
        (True, False, False),
    ),
}
TABLE = FunctionTable(CASES)
BATCHABLE = [name for name in CASES if any(TABLE.batched(name))]


def test_every_public_function_is_covered():
    assert set(CASES) == set(camera.__all__)


@pytest.mark.parametrize("name", CASES)
def test_jit_matches_eager(name):
    TABLE.assert_jit_matches_eager(name, 3, rtol=1e-15)


@pytest.mark.parametrize("name", CASES)
def test_vmap_matches_per_item_loop(name):
    TABLE.assert_vmap_matches_loop(name, 7, rtol=1e-15)


@pytest.mark.parametrize("name", BATCHABLE)
def test_accepts_leading_batch_dimensions(name):
    # Unbatched arguments (K, width, height) are shared by all items: those of item 0.
    TABLE.assert_leading_batch_dims(name, (2, 3), rtol=1e-15)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("name", CASES)
def test_output_dtype_follows_input_dtype(name, dtype):
    assert TABLE.output_dtypes(name, dtype) == [np.bool_ if name == "in_image" else dtype]


# ---------------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------------

K0, P0 = K_HAND, P_HAND
BAD_SHAPES = [
    ("project", (K0[:2], P0), "K"),
    ("project", (np.stack([K0, K0]), P0), "K"),
    ("project", (K0, P0[:2]), "p_c"),
    ("project", (K0, np.zeros((5, 4))), "p_c"),
    ("project_jacobian", (K0[:2], P0), "K"),
    ("project_jacobian", (K0, P0[:2]), "p_c"),
    ("normalize", (K0[:, :2], P0[:2]), "K"),
    ("normalize", (K0, P0), "uv"),
    ("denormalize", (K0.ravel(), P0[:2]), "K"),
    ("denormalize", (K0, P0), "xy"),
    ("in_image", (P0, WIDTH, HEIGHT), "uv"),
]
BAD_DTYPES = [
    ("project", (K0.astype(np.int64), P0), "K"),
    ("project", (K0, np.array([0, 0, 1])), "p_c"),
    ("project_jacobian", (K0.astype(np.int32), P0), "K"),
    ("project_jacobian", (K0, np.array([0, 0, 1])), "p_c"),
    ("normalize", (K0, np.array([320, 240])), "uv"),
    ("denormalize", (K0, np.array([0, 0])), "xy"),
    ("in_image", (np.array([320, 240]), WIDTH, HEIGHT), "uv"),
]


def _ids(cases):
    return [f"{name}-{arg}-{i}" for i, (name, _, arg) in enumerate(cases)]


@pytest.mark.parametrize(("name", "args", "arg"), BAD_SHAPES, ids=_ids(BAD_SHAPES))
def test_wrong_shape_raises_naming_the_argument(name, args, arg):
    with pytest.raises(ValueError, match=rf"^{arg} must have shape"):
        getattr(camera, name)(*args)


@pytest.mark.parametrize(("name", "args", "arg"), BAD_DTYPES, ids=_ids(BAD_DTYPES))
def test_non_floating_dtype_raises_naming_the_argument(name, args, arg):
    with pytest.raises(ValueError, match=rf"^{arg} must be a floating-point array"):
        getattr(camera, name)(*args)


def test_wrong_shape_raises_under_jit_at_trace_time():
    with pytest.raises(ValueError, match=r"^K must have shape"):
        jax.jit(camera.project)(jnp.zeros((2, 3)), jnp.ones(3))
