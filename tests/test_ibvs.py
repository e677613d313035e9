"""Properties of the IBVS baseline (jaxvs.ibvs): ViSP's point-feature interaction matrix and law."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from jaxvs import camera, ibvs, metrics, se3, so3

MODES = ("current", "desired", "mean")
K = np.array([[600.0, 0.0, 320.0], [0.0, 610.0, 240.0], [0.0, 0.0, 1.0]])

# Jitted once per shape and mode (eager dispatch of the SVD path is slow to warm up).
_velocity = jax.jit(ibvs.velocity, static_argnames=("mode", "min_points"))
_velocity_px = jax.jit(ibvs.velocity_pixels, static_argnames=("mode",))
_features = jax.jit(ibvs.desired_features)


def _scene(seed, n=6):
    """Random current and desired features of n points in front of both cameras."""
    rng = np.random.default_rng(seed)
    s = rng.uniform(-0.3, 0.3, (n, 2))
    s_star = rng.uniform(-0.3, 0.3, (n, 2))
    Z = rng.uniform(0.2, 1.5, n)
    Z_star = rng.uniform(0.2, 1.5, n)
    return s, s_star, Z, Z_star


def _numpy_L(s, Z):
    rows = []
    for (x, y), z in zip(s, Z, strict=True):
        rows.append([-1 / z, 0, x / z, x * y, -(1 + x * x), y])
        rows.append([0, -1 / z, y / z, 1 + y * y, -x * y, -x])
    return np.array(rows)


def _numpy_velocity(s, s_star, Z, Z_star, gain, mode):
    if mode == "current":
        L = _numpy_L(s, Z)
    elif mode == "desired":
        L = _numpy_L(s_star, Z_star)
    else:
        L = 0.5 * (_numpy_L(s, Z) + _numpy_L(s_star, Z_star))
    return -gain * np.linalg.pinv(L) @ (s - s_star).reshape(-1)


# Object keypoints (m), not coplanar, about 8 cm across; desired camera 30 cm above.
X_O = np.array(
    [
        [0.04, 0.04, 0.0],
        [-0.04, 0.04, 0.01],
        [-0.04, -0.04, 0.0],
        [0.04, -0.04, -0.01],
        [0.0, 0.0, 0.03],
        [0.02, -0.01, -0.02],
    ]
)
T_CDO = np.array(se3.from_rt(np.eye(3), np.array([0.01, -0.01, 0.3])))


def test_interaction_matrix_matches_hand_derived_values():
    x, y, Z = 0.1, -0.2, 0.5
    expected = np.array(
        [
            [-2.0, 0.0, 0.2, -0.02, -1.01, -0.2],
            [0.0, -2.0, -0.4, 1.04, 0.02, -0.1],
        ]
    )
    np.testing.assert_allclose(ibvs.interaction_matrix(x, y, Z), expected, rtol=0, atol=1e-15)


@settings(max_examples=40, deadline=None)
@given(
    p=hnp.arrays(np.float64, 3, elements=st.floats(-0.3, 0.3)),
    depth=st.floats(0.2, 2.0),
    twist=hnp.arrays(np.float64, 6, elements=st.floats(-1.0, 1.0)),
)
def test_interaction_matrix_predicts_feature_motion_under_camera_twist(p, depth, twist):
    # A camera twist (v, w) moves a static point as dp/dt = -v - w x p; s = (X/Z, Y/Z).
    p = p.copy()
    p[2] = depth

    def s_of(q):
        return q[:2] / q[2]

    def p_dot(q):
        return -twist[:3] - np.cross(twist[3:], q)

    h = 1e-6
    ds_dt = (s_of(p + h * p_dot(p)) - s_of(p - h * p_dot(p))) / (2 * h)
    x, y = s_of(p)
    L = np.asarray(ibvs.interaction_matrix(x, y, p[2]))
    np.testing.assert_allclose(L @ twist, ds_dt, rtol=1e-6, atol=1e-6)


def test_interaction_matrices_stack_points_in_error_order():
    s, _, Z, _ = _scene(0, n=4)
    L = np.asarray(ibvs.interaction_matrices(s, Z))
    assert L.shape == (8, 6)
    for i in range(4):
        np.testing.assert_array_equal(L[2 * i : 2 * i + 2], ibvs.interaction_matrix(*s[i], Z[i]))


def test_pinv_matches_numpy_including_rank_deficient():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(8, 6))
    B = A.copy()
    B[:, 5] = B[:, 4]  # rank 5
    for M in (A, B, np.zeros((4, 6))):
        np.testing.assert_allclose(ibvs.pinv(M), np.linalg.pinv(M, rcond=1e-6), atol=1e-10)


@pytest.mark.parametrize("mode", MODES)
@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), gain=st.floats(0.1, 2.0))
def test_velocity_equals_numpy_pinv_law(mode, seed, gain):
    s, s_star, Z, Z_star = _scene(seed)
    v, info = _velocity(s, s_star, Z, Z_star, gain, mode)
    assert bool(info.ok) and int(info.n_used) == 6 and int(info.rank) == 6
    np.testing.assert_allclose(
        v, _numpy_velocity(s, s_star, Z, Z_star, gain, mode), rtol=1e-9, atol=1e-12
    )


@pytest.mark.parametrize("mode", MODES)
def test_velocity_is_zero_at_desired_features(mode):
    s, _, Z, _ = _scene(2)
    v, info = _velocity(s, s, Z, Z, 0.7, mode)
    assert bool(info.ok)
    np.testing.assert_array_equal(v, np.zeros(6))
    assert float(info.error_norm) == 0.0


@pytest.mark.parametrize("mode", MODES)
def test_pixel_entry_point_equals_normalised(mode):
    s, s_star, Z, Z_star = _scene(3)
    uv = camera.denormalize(K, s)
    uv_star = camera.denormalize(K, s_star)
    v_px, info_px = _velocity_px(uv, uv_star, Z, Z_star, K, 0.5, mode)
    v, info = _velocity(s, s_star, Z, Z_star, 0.5, mode)
    np.testing.assert_allclose(v_px, v, rtol=1e-10, atol=1e-12)
    assert bool(info_px.ok) == bool(info.ok)


@pytest.mark.parametrize("mode", MODES)
def test_masked_points_do_not_affect_velocity(mode):
    s, s_star, Z, Z_star = _scene(4, n=8)
    keep = np.array([True, False, True, True, False, True, True, False])
    # Garbage (NaN, negative depth) at the masked points must not leak in.
    s_g, Z_g = s.copy(), Z.copy()
    s_g[1] = np.nan
    Z_g[4] = -1.0
    Z_g[7] = np.inf
    v_masked, info = _velocity(s_g, s_star, Z_g, Z_star, 0.5, mode, keep)
    v_subset, _ = _velocity(s[keep], s_star[keep], Z[keep], Z_star[keep], 0.5, mode)
    np.testing.assert_allclose(v_masked, v_subset, rtol=1e-10, atol=1e-13)
    assert int(info.n_used) == 5 and int(info.n_masked) == 3 and int(info.n_invalid) == 0


@pytest.mark.parametrize("mode", MODES)
def test_unusable_points_are_excluded_like_masked_ones(mode):
    s, s_star, Z, Z_star = _scene(5, n=6)
    s_bad, Z_bad, Zs_bad = s.copy(), Z.copy(), Z_star.copy()
    s_bad[0, 1] = np.nan
    Z_bad[2] = -0.5  # behind the current camera (used by current and mean)
    Zs_bad[3] = 0.0  # at the desired camera centre (used by desired and mean)
    bad = {"current": [0, 2], "desired": [0, 3], "mean": [0, 2, 3]}[mode]
    keep = np.ones(6, bool)
    keep[bad] = False
    v_ref, _ = _velocity(s, s_star, Z, Z_star, 0.5, mode, keep)
    v, info = _velocity(s_bad, s_star, Z_bad, Zs_bad, 0.5, mode)
    np.testing.assert_allclose(v, v_ref, rtol=1e-10, atol=1e-13)
    assert int(info.n_invalid) == len(bad)
    np.testing.assert_array_equal(info.used, keep)


@pytest.mark.parametrize("mode", MODES)
def test_all_masked_gives_zero_velocity_and_not_ok(mode):
    s, s_star, Z, Z_star = _scene(6)
    v, info = _velocity(s, s_star, Z, Z_star, 0.5, mode, np.zeros(6, bool))
    np.testing.assert_array_equal(v, np.zeros(6))
    assert not bool(info.ok) and int(info.n_used) == 0 and int(info.rank) == 0
    assert np.all(np.isfinite(info.error_norm))


@pytest.mark.parametrize("mode", MODES)
def test_non_finite_inputs_give_zero_velocity_and_not_ok(mode):
    s, s_star, Z, Z_star = _scene(7)
    nan = np.full_like(s, np.nan)
    cases = [
        (nan, s_star, Z, Z_star, 0.5),
        (s, s_star, np.full_like(Z, np.nan), np.full_like(Z_star, np.nan), 0.5),
        (s, s_star, Z, Z_star, np.nan),  # a NaN gain poisons every component
    ]
    for args in cases:
        v, info = _velocity(*args, mode)
        np.testing.assert_array_equal(v, np.zeros(6))
        assert not bool(info.ok)


def test_conditioning_is_infinite_whenever_the_rank_is_below_six():
    # Three collinear points and three coincident ones: rank 5 and 4, though the smallest
    # singular value is a rounding residue above zero.
    for s in (
        np.array([[0.0, 0.0], [0.1, 0.0], [0.2, 0.0]]),
        np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.1, 0.1]]),
    ):
        Z = np.full(len(s), 0.3)
        _, info = _velocity(s, s + 0.01, Z, Z, 0.5, "current")
        assert int(info.rank) < 6 and np.isinf(float(info.cond))


def test_fewer_than_three_points_give_zero_velocity():
    s, s_star, Z, Z_star = _scene(8, n=4)
    v, info = _velocity(s, s_star, Z, Z_star, 0.5, "current", np.array([1, 1, 0, 0], bool))
    assert not bool(info.ok) and int(info.n_used) == 2 and np.isinf(float(info.cond))
    np.testing.assert_array_equal(v, np.zeros(6))
    v2, info2 = _velocity(s[:2], s_star[:2], Z[:2], Z_star[:2], 0.5, "current")
    assert not bool(info2.ok)
    np.testing.assert_array_equal(v2, np.zeros(6))


def test_desired_features_and_depths_project_the_model():
    rng = np.random.default_rng(9)
    T = np.array(se3.exp(np.concatenate([rng.normal(0, 0.02, 3), rng.normal(0, 0.3, 3)])))
    T = T @ T_CDO
    p_c = np.asarray(se3.transform(T, X_O))
    s_star, Z_star = _features(T, X_O)
    np.testing.assert_allclose(s_star, camera.normalize(K, camera.project(K, p_c)), atol=1e-12)
    np.testing.assert_allclose(Z_star, p_c[:, 2], atol=1e-15)
    np.testing.assert_allclose(ibvs.depths(T, X_O), p_c[:, 2], atol=1e-15)
    uv_star, _ = jax.jit(ibvs.desired_pixels)(T, X_O, K)
    np.testing.assert_allclose(uv_star, camera.project(K, p_c), atol=1e-9)


def test_desired_features_are_finite_for_a_point_in_the_camera_plane():
    T = np.eye(4)
    s_star, Z_star = ibvs.desired_features(T, np.array([[0.1, 0.0, 0.0], [0.0, 0.1, 0.5]]))
    assert np.all(np.isfinite(s_star)) and float(Z_star[0]) == 0.0


def _episode(mode, xi0, gain=1.0, dt=0.05, steps=200):
    """Kinematic eye-in-hand loop: the camera moves with v for dt, T_co <- exp(-v dt) T_co.

    Returns the final pose, its TE and RE against T_CDO, and the velocities and ok flags.
    """

    @jax.jit
    def run(xi0):
        s_star, Z_star = ibvs.desired_features(T_CDO, X_O)

        def step(T_co, _):
            s, Z = ibvs.desired_features(T_co, X_O)
            v, info = ibvs.velocity(s, s_star, Z, Z_star, gain, mode)
            return se3.exp(-v * dt) @ T_co, (v, info.ok)

        T, (vs, oks) = jax.lax.scan(step, se3.exp(xi0) @ T_CDO, None, length=steps)
        te = metrics.translation_error(T, T_CDO)
        re = metrics.rotation_error(T, T_CDO)
        return T, te, re, vs, oks

    return run(jnp.asarray(xi0))


@pytest.mark.parametrize("mode", MODES)
def test_closed_loop_converges_from_a_moderate_start(mode):
    axis = np.array([1.0, -0.6, 0.4]) / np.linalg.norm([1.0, -0.6, 0.4])
    xi0 = np.concatenate([[0.03, -0.02, 0.04], np.deg2rad(15.0) * axis])
    _, te, re, vs, oks = _episode(mode, xi0)
    assert bool(np.all(oks))
    assert float(te) < 1e-4 and float(re) < 1e-3
    assert float(np.linalg.norm(vs[-1])) < 1e-4


def test_jit_and_vmap_equal_a_loop():
    scenes = [_scene(100 + i) for i in range(5)]
    s, s_star, Z, Z_star = (np.stack(a) for a in zip(*scenes, strict=True))
    masks = np.ones((5, 6), bool)
    masks[1, :2] = False
    masks[3, :] = False

    def v_of(s, s_star, Z, Z_star, mask):
        return ibvs.velocity(s, s_star, Z, Z_star, 0.8, "mean", mask)[0]

    batched = jax.jit(jax.vmap(v_of))
    v_b = batched(s, s_star, Z, Z_star, masks)
    for i in range(5):
        v_i, _ = ibvs.velocity(s[i], s_star[i], Z[i], Z_star[i], 0.8, "mean", masks[i])
        np.testing.assert_allclose(v_b[i], v_i, rtol=1e-10, atol=1e-13)


@pytest.mark.parametrize("mode", MODES)
def test_float32_in_float32_out(mode):
    s, s_star, Z, Z_star = _scene(10)
    args32 = [a.astype(np.float32) for a in (s, s_star, Z, Z_star)]
    v32, info = _velocity(*args32, 0.5, mode)
    v64, _ = _velocity(s, s_star, Z, Z_star, 0.5, mode)
    assert v32.dtype == jnp.float32 and info.cond.dtype == jnp.float32
    np.testing.assert_allclose(v32, v64, rtol=1e-3, atol=1e-5)
    uv32 = camera.denormalize(K, s).astype(np.float32)
    v_px, _ = _velocity_px(uv32, uv32, *args32[2:], K, 0.5, mode)
    assert v_px.dtype == jnp.float32
    s_star32, Z_star32 = _features(T_CDO.astype(np.float32), X_O.astype(np.float32))
    assert s_star32.dtype == jnp.float32 and Z_star32.dtype == jnp.float32
    assert ibvs.interaction_matrix(*args32[0][0], args32[2][0]).dtype == jnp.float32


def _raises_naming(name, fn, *args, **kwargs):
    with pytest.raises(ValueError) as exc:
        fn(*args, **kwargs)
    assert re.search(rf"\b{name}\b", str(exc.value)), str(exc.value)


def test_bad_shapes_raise_naming_the_argument():
    s, s_star, Z, Z_star = _scene(11)
    uv = camera.denormalize(K, s)
    _raises_naming("s", ibvs.velocity, s[:, :1], s_star, Z, Z_star, 0.5)
    _raises_naming("s_star", ibvs.velocity, s, s_star[:5], Z, Z_star, 0.5)
    _raises_naming("Z", ibvs.velocity, s, s_star, Z[:, None], Z_star, 0.5)
    _raises_naming("Z_star", ibvs.velocity, s, s_star, Z, Z_star[:4], 0.5)
    _raises_naming("mask", ibvs.velocity, s, s_star, Z, Z_star, 0.5, "current", np.ones(5, bool))
    _raises_naming("mode", ibvs.velocity, s, s_star, Z, Z_star, 0.5, "average")
    _raises_naming("gain", ibvs.velocity, s, s_star, Z, Z_star, np.ones(2))
    _raises_naming("s", ibvs.velocity, s.astype(int), s_star, Z, Z_star, 0.5)
    _raises_naming("uv_star", ibvs.velocity_pixels, uv, uv[:, :1], Z, Z_star, K, 0.5)
    _raises_naming("K", ibvs.velocity_pixels, uv, uv, Z, Z_star, K[:2], 0.5)
    _raises_naming("X_o", ibvs.desired_features, T_CDO, X_O[:, :2])
    _raises_naming("T_cdo", ibvs.desired_features, T_CDO[:3], X_O)
    _raises_naming("T_co", ibvs.depths, T_CDO[:3], X_O)
    _raises_naming("Z", ibvs.interaction_matrices, s, Z[:3])


def test_velocity_needs_at_least_one_point():
    # Seen before: N = 0 raised an IndexError from inside the SVD's singular values.
    e2, e1 = np.zeros((0, 2)), np.zeros(0)
    with pytest.raises(ValueError, match=r"\bs\b.*at least one row"):
        ibvs.velocity(e2, e2, e1, e1, 0.5)
    with pytest.raises(ValueError, match=r"\buv\b.*at least one row"):
        ibvs.velocity_pixels(e2, e2, e1, e1, K, 0.5)


def test_rotation_about_the_optical_axis_is_commanded_about_z():
    # Desired features rotated about the optical axis: the law commands mostly wz.
    s_star, Z_star = _features(T_CDO, X_O)
    C = so3.exp(np.array([0.0, 0.0, 0.2]))
    T = se3.from_rt(C, np.zeros(3)) @ T_CDO
    s, Z = _features(T, X_O)
    v, _ = _velocity(s, s_star, Z, Z_star, 1.0, "mean")
    assert float(v[5]) > 0.15 and float(np.linalg.norm(v[3:5])) < 0.02


# ViSP's textbook target: a centred square of four points, whose interaction matrix has two pairs
# of equal singular values (the SVD's own derivative divides by their difference).
SQUARE = np.array([[-0.1, -0.1], [0.1, -0.1], [0.1, 0.1], [-0.1, 0.1]])


def _square_velocity(s):
    s_star = 1.1 * SQUARE + 0.01
    Z = jnp.full(4, 0.3, s.dtype)
    return ibvs.velocity(s, jnp.asarray(s_star, s.dtype), Z, Z, 0.5)[0]


def _central_difference(f, x, h):
    cols = []
    for i in range(x.size):
        d = np.zeros(x.size)
        d[i] = h
        d = d.reshape(x.shape)
        cols.append((np.asarray(f(x + d)) - np.asarray(f(x - d))) / (2 * h))
    return np.stack(cols, -1).reshape(*np.shape(f(x)), *x.shape)


@pytest.mark.slow
def test_velocity_derivatives_are_finite_and_exact_at_repeated_singular_values():
    s = jnp.asarray(SQUARE, jnp.float64)
    sig = np.linalg.svd(
        np.asarray(ibvs.interaction_matrices(s, jnp.full(4, 0.3))), compute_uv=False
    )
    assert np.isclose(sig[0], sig[1]) and np.isclose(sig[4], sig[5])  # the degenerate case
    J_fwd = np.asarray(jax.jacfwd(_square_velocity)(s))
    J_rev = np.asarray(jax.jacrev(_square_velocity)(s))
    J_num = _central_difference(_square_velocity, np.asarray(s), 1e-6)
    assert np.all(np.isfinite(J_fwd)) and np.all(np.isfinite(J_rev))
    np.testing.assert_allclose(J_fwd, J_num, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(J_rev, J_fwd, rtol=1e-10, atol=1e-10)


def test_velocity_gradient_is_finite_at_repeated_singular_values_in_float32():
    g = jax.jit(jax.grad(lambda s: jnp.sum(_square_velocity(s))))(jnp.asarray(SQUARE, jnp.float32))
    assert np.all(np.isfinite(np.asarray(g)))


@pytest.mark.parametrize("shape", [(8, 6), (6, 8), (8, 6, "rank 4")])
def test_pinv_jacobian_equals_central_differences(shape):
    rng = np.random.default_rng(3)
    L = rng.normal(size=shape[:2])
    if len(shape) == 3:  # a rank-deficient matrix: the cut keeps the rank under the difference
        U, _, Vt = np.linalg.svd(L, full_matrices=False)
        L = U[:, :4] @ np.diag([3.0, 2.0, 1.5, 1.0]) @ Vt[:4]
    L = jnp.asarray(L, jnp.float64)
    J_fwd = np.asarray(jax.jacfwd(ibvs.pinv)(L))
    J_rev = np.asarray(jax.jacrev(ibvs.pinv)(L))
    if len(shape) == 3:
        # The pseudo-inverse is differentiable along rank-preserving directions only: compare
        # on perturbations inside the matrix's row and column spaces.
        U, _, Vt = np.linalg.svd(np.asarray(L), full_matrices=False)
        D = U[:, :4] @ rng.normal(size=(4, 4)) @ Vt[:4]
        h = 1e-6
        num = (np.linalg.pinv(np.asarray(L) + h * D) - np.linalg.pinv(np.asarray(L) - h * D)) / (
            2 * h
        )
        np.testing.assert_allclose(np.einsum("ijkl,kl->ij", J_fwd, D), num, rtol=1e-6, atol=1e-6)
    else:
        np.testing.assert_allclose(
            J_fwd, _central_difference(np.linalg.pinv, np.asarray(L), 1e-6), atol=1e-6
        )
    np.testing.assert_allclose(J_rev, J_fwd, rtol=1e-9, atol=1e-9)
