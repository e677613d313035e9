"""Specification of jaxvs.pnp.solve: uncertainty-weighted PnP by Levenberg-Marquardt on SE(3).

References are independent: NumPy/SciPy projections and rotations (tests/helpers.py) and OpenCV's
``cv2.solvePnP`` (SOLVEPNP_ITERATIVE, the same reprojection cost for ``Q = I``). Every jitted
variant is compiled once at module import and reused (compiling is most of the cost).
"""

import itertools
import re

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import T_CO, X_O, K, pose, project, rot
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from jaxvs import pnp

SETTINGS = settings(max_examples=25, deadline=None)
N = X_O.shape[0]
I2 = np.broadcast_to(np.eye(2), (N, 2, 2)).copy()

# One compile per static configuration, reused by every test.
_solve_jit = jax.jit(pnp.solve, static_argnames=("robust", "iterations", "canonical_starts"))


def _solve(z, Q, X_o, K_, mask=None, **kw):
    """The jitted solve, always with an explicit mask (``mask=None`` would be another compile)."""
    mask = np.ones(np.shape(z)[0], bool) if mask is None else mask
    return _solve_jit(z, Q, X_o, K_, mask=mask, **kw)


# Batched over (z, Q, mask) with X_O and K fixed, compiled for one chunk size only.
CHUNK = 250
_solve_chunk = jax.jit(jax.vmap(lambda z, Q, m: pnp.solve(z, Q, X_O, K, mask=m)))


def _solve_batch(zs, Qs, ms):
    """``vmap(solve)`` over any batch size, in chunks of CHUNK (padded) to reuse one compile."""
    zs, Qs, ms = np.asarray(zs), np.asarray(Qs), np.asarray(ms)
    n = zs.shape[0]
    pad = -n % CHUNK
    if pad:
        zs = np.concatenate([zs, np.repeat(zs[-1:], pad, 0)])
        Qs = np.concatenate([Qs, np.repeat(Qs[-1:], pad, 0)])
        ms = np.concatenate([ms, np.repeat(ms[-1:], pad, 0)])
    outs = [
        _solve_chunk(zs[i : i + CHUNK], Qs[i : i + CHUNK], ms[i : i + CHUNK])
        for i in range(0, n + pad, CHUNK)
    ]
    return jax.tree.map(lambda *x: np.concatenate(x)[:n], *outs)


def _random_pose(rng, max_angle=np.pi):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    t = [rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), rng.uniform(0.15, 0.5)]
    return pose(rot(axis * rng.uniform(0.0, max_angle)), t)


def _pose_errors(T_est, T_true):
    """Translation (m) and rotation (rad) errors, batched over a leading axis (NumPy/SciPy)."""
    T_est = np.asarray(T_est).reshape(-1, 4, 4)
    T_true = np.broadcast_to(np.asarray(T_true), T_est.shape)
    et = np.linalg.norm(T_est[:, :3, 3] - T_true[:, :3, 3], axis=-1)
    dC = T_est[:, :3, :3] @ np.swapaxes(T_true[:, :3, :3], -1, -2)
    er = np.linalg.norm(Rotation.from_matrix(dC).as_rotvec(), axis=-1)
    return et, er


def _add(T_est, T_true):
    """ADD over the model keypoints, m."""
    p_e = X_O @ np.asarray(T_est)[:3, :3].T + np.asarray(T_est)[:3, 3]
    p_t = X_O @ T_true[:3, :3].T + T_true[:3, 3]
    return float(np.mean(np.linalg.norm(p_e - p_t, axis=-1)))


def _has_collinear_triple(idx):
    for a, b, c in itertools.combinations(idx, 3):
        if np.linalg.norm(np.cross(X_O[b] - X_O[a], X_O[c] - X_O[a])) < 1e-9:
            return True
    return False


def _is_coplanar(idx):
    P = X_O[list(idx)]
    return np.linalg.svd(P - P.mean(0))[1][-1] < 1e-9


# Subsets of the 9 box keypoints (centre + 8 corners). Three of them collinear (the centre and two
# opposite corners) is a degenerate configuration, excluded; 4 coplanar points are tested apart.
SUBSETS_4_SOLID = [
    s
    for s in itertools.combinations(range(N), 4)
    if not _has_collinear_triple(s) and not _is_coplanar(s)
]
SUBSETS_4_PLANAR = [
    s
    for s in itertools.combinations(range(N), 4)
    if not _has_collinear_triple(s) and _is_coplanar(s)
]
SUBSETS_5 = [s for s in itertools.combinations(range(N), 5) if not _has_collinear_triple(s)]

unit_axes = (
    st.tuples(*[st.floats(-1.0, 1.0)] * 3).map(np.array).filter(lambda a: np.linalg.norm(a) > 0.1)
)
poses = st.tuples(
    unit_axes,
    st.floats(0.0, 0.999 * np.pi),
    st.floats(-0.03, 0.03),
    st.floats(-0.03, 0.03),
    st.floats(0.15, 0.5),
).map(lambda a: pose(rot(a[0] / np.linalg.norm(a[0]) * a[1]), [a[2], a[3], a[4]]))


# --------------------------------------------------------------------------------------------
# Accuracy
# --------------------------------------------------------------------------------------------


@SETTINGS
@given(T=poses)
def test_recovers_exact_pose_from_noiseless_keypoints(T):
    z = project(K, T, X_O)
    T_est, info = _solve(z, I2, X_O, K)
    assert bool(info.ok)
    assert np.max(np.abs(np.asarray(T_est) - T)) <= 1e-6
    assert float(info.rmse_px) < 1e-6


@SETTINGS
@given(T=poses, seed=st.integers(0, 2**31 - 1))
@example(T=pose(rot(np.array([0.0, 1.0, 0.0])), [0.0, 0.0, 0.5]), seed=2344)
def test_agrees_with_opencv_solvepnp_on_noisy_keypoints(T, seed):
    # Both minimise the same sum of squared pixel errors (Q = I). Over 1000 random poses the
    # largest differences were 3e-5 rad and 1.6e-6 m, all due to OpenCV stopping early (its
    # cost was never below ours); the tolerances leave a ~6x margin.
    z = project(K, T, X_O) + np.random.default_rng(seed).normal(size=(N, 2))
    T_est, info = _solve(z, I2, X_O, K)
    ok, rvec, tvec = cv2.solvePnP(X_O, z, K, np.zeros(5), flags=cv2.SOLVEPNP_ITERATIVE)
    assert ok and bool(info.ok)
    R_cv, _ = cv2.Rodrigues(rvec)
    T_cv = pose(R_cv, tvec.ravel())
    cost_ours = np.sum((project(K, np.asarray(T_est), X_O) - z) ** 2)
    cost_cv = np.sum((project(K, T_cv, X_O) - z) ** 2)
    assert cost_ours <= cost_cv * (1 + 1e-9) + 1e-12
    np.testing.assert_allclose(float(info.cost), cost_ours, rtol=1e-8)
    if T_cv[2, 3] > 0:  # OpenCV's local solver can end in the mirror image behind the camera
        et, er = _pose_errors(T_est, T_cv)
        assert er[0] < 2e-4
        assert et[0] < 1e-5
    else:  # (a turn of 1 rad about y at 0.5 m, seed 2344): then ours is near the truth
        assert np.asarray(T_est)[2, 3] > 0
        et, er = _pose_errors(T_est, T)
        assert er[0] < 0.05 and et[0] < 0.01


def _subset_problems(rng, subsets, n):
    Ts, zs, ms = [], [], []
    for _ in range(n):
        T = _random_pose(rng)
        m = np.zeros(N, bool)
        m[list(subsets[rng.integers(len(subsets))])] = True
        Ts.append(T)
        zs.append(project(K, T, X_O))
        ms.append(m)
    Qs = np.broadcast_to(I2, (n, N, 2, 2))
    return np.array(Ts), np.array(zs), Qs, np.array(ms)


@pytest.mark.slow
@pytest.mark.parametrize(
    "n_points, subsets", [(4, SUBSETS_4_SOLID), (5, SUBSETS_5)], ids=["4-solid", "5"]
)
def test_four_or_five_noiseless_keypoints_recover_the_pose(n_points, subsets):
    # Random subsets of non-coplanar points (no three collinear), rotations up to pi: the DLT is
    # under-determined, the canonical starts must find the global minimum.
    rng = np.random.default_rng(n_points)
    Ts, zs, Qs, ms = _subset_problems(rng, subsets, CHUNK)
    T_est, info = _solve_batch(zs, Qs, ms)
    assert np.all(np.asarray(info.ok))
    assert np.all(np.asarray(info.n_valid) == n_points)
    err = np.max(np.abs(np.asarray(T_est) - Ts), axis=(1, 2))
    # LM runs a fixed 15 iterations; a few 4-point starts are still converging (~1e-6).
    assert np.max(err) <= 1e-5, np.sort(err)[-5:]


def test_four_coplanar_noiseless_keypoints_recover_the_pose():
    # With only the 12-parameter DLT and the canonical starts, LM landed in the planar "flip"
    # local minimum for ~2.5 % of random poses; the planar homography start makes it exact.
    rng = np.random.default_rng(44)
    Ts, zs, Qs, ms = _subset_problems(rng, SUBSETS_4_PLANAR, CHUNK)
    T_est, info = _solve_batch(zs, Qs, ms)
    err = np.max(np.abs(np.asarray(T_est) - Ts), axis=(1, 2))
    bad = np.flatnonzero(err > 1e-5)
    assert bad.size == 0, (
        f"{bad.size}/{len(err)} wrong poses; costs {np.asarray(info.cost)[bad][:5]}"
    )


# --------------------------------------------------------------------------------------------
# Degenerate and invalid input
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n_valid", [0, 1, 3])
def test_fewer_than_four_keypoints_fail_to_identity_never_nan(n_valid):
    z = project(K, T_CO, X_O)
    m = np.arange(N) < n_valid
    T_est, info = _solve(z, I2, X_O, K, mask=m)
    assert not bool(info.ok)
    assert int(info.n_valid) == n_valid
    np.testing.assert_array_equal(np.asarray(T_est), np.eye(4))
    for leaf in jax.tree.leaves(info):
        assert not np.any(np.isnan(np.asarray(leaf)))
    assert np.all(np.isfinite(np.asarray(info.cov)))


@pytest.mark.slow
def test_fewer_than_four_keypoints_with_init_return_init():
    z = project(K, T_CO, X_O)
    init = pose(rot([0.1, -0.1, 0.05]) @ T_CO[:3, :3], T_CO[:3, 3] + 0.01)
    m = np.arange(N) < 3
    T_est, info = _solve(z, I2, X_O, K, init=init, mask=m, canonical_starts=False)
    assert not bool(info.ok)
    np.testing.assert_array_equal(np.asarray(T_est), init)


@pytest.mark.parametrize(
    "where", ["z_nan", "z_inf", "Q_nan", "Q_inf", "Q_not_spd", "Q_not_symmetric"]
)
def test_non_finite_or_invalid_keypoints_are_ignored_like_masked_ones(where):
    rng = np.random.default_rng(3)
    z = project(K, T_CO, X_O) + rng.normal(size=(N, 2))
    Q = I2.copy()
    bad = [2, 6]
    z_bad, Q_bad = z.copy(), Q.copy()
    if where == "z_nan":
        z_bad[bad, 0] = np.nan
    elif where == "z_inf":
        z_bad[bad, 1] = np.inf
    elif where == "Q_nan":
        Q_bad[bad, 0, 1] = np.nan
    elif where == "Q_inf":
        Q_bad[bad, 1, 1] = np.inf
    elif where == "Q_not_symmetric":  # positive definite, but not a covariance
        Q_bad[bad] = [[1.0, 0.5], [0.0, 1.0]]
    else:
        Q_bad[bad] = np.diag([1.0, -1.0])
    m = np.ones(N, bool)
    m[bad] = False
    T_a, info_a = _solve(z_bad, Q_bad, X_O, K)
    T_b, info_b = _solve(z, Q, X_O, K, mask=m)
    assert bool(info_a.ok)
    assert int(info_a.n_valid) == N - len(bad)
    np.testing.assert_allclose(np.asarray(T_a), np.asarray(T_b), rtol=0, atol=1e-12)
    cov_b = np.asarray(info_b.cov)
    np.testing.assert_allclose(info_a.cov, cov_b, rtol=0, atol=1e-10 * np.abs(cov_b).max())
    assert np.all(np.asarray(info_a.weights)[bad] == 0)


@pytest.mark.slow
@pytest.mark.parametrize("robust", ["huber", "cauchy"])
@pytest.mark.parametrize("seed", range(4))
def test_robust_kernels_reject_gross_outliers(robust, seed):
    rng = np.random.default_rng(100 + seed)
    z = project(K, T_CO, X_O) + 0.5 * rng.normal(size=(N, 2))
    n_out = 1 + seed % 2
    bad = rng.choice(N, n_out, replace=False)
    z[bad] += rng.choice([-80.0, 80.0], size=(n_out, 2))
    T_plain, _ = _solve(z, I2, X_O, K, robust="none")
    T_rob, info = _solve(z, I2, X_O, K, robust=robust)
    add_plain, add_rob = _add(T_plain, T_CO), _add(T_rob, T_CO)
    assert bool(info.ok)
    assert add_rob < 0.1 * add_plain, (add_rob, add_plain)
    assert add_rob < 3e-3
    w = np.asarray(info.weights)
    assert np.all(w[bad] < 0.1)
    assert np.all(np.delete(w, bad) > 0.5)


@pytest.mark.parametrize("robust", ["huber", "cauchy"])
def test_inlier_statistics_leave_the_gross_outliers_out(robust):
    rng = np.random.default_rng(7)
    z = project(K, T_CO, X_O) + 0.5 * rng.normal(size=(N, 2))
    z[[1, 5]] += [[80.0, -80.0], [-80.0, 80.0]]
    _, info = _solve(z, I2, X_O, K, robust=robust)
    assert int(info.n_inliers) == N - 2 and int(info.n_valid) == N
    assert float(info.rmse_inliers_px) < 1.5 < 20.0 < float(info.rmse_px)


def test_without_a_kernel_every_valid_keypoint_is_an_inlier():
    mask = np.ones(N, bool)
    mask[0] = False
    _, info = _solve(project(K, T_CO, X_O) + 0.3, I2, X_O, K, mask=mask)
    assert int(info.n_inliers) == int(info.n_valid) == N - 1
    np.testing.assert_allclose(info.rmse_inliers_px, info.rmse_px, rtol=1e-6)


# Six keypoints on one line (the rotation about it is unobservable) and six on the optical axis
# (the columns of H for t_z and the rotation about z are zero but for rounding).
COLLINEAR = np.stack([np.linspace(-0.03, 0.03, 6), np.zeros(6), np.zeros(6)], axis=1)
ON_THE_AXIS = np.stack([np.zeros(6), np.zeros(6), np.linspace(-0.03, 0.03, 6)], axis=1)
DEGENERATE = {
    "collinear": (COLLINEAR, T_CO),
    "on the optical axis": (ON_THE_AXIS, pose(np.eye(3), [0.0, 0.0, 0.3])),
}


@pytest.mark.slow
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("noise_px", [0.0, 1.0])
@pytest.mark.parametrize("name", list(DEGENERATE))
def test_solve_is_not_ok_for_unobservable_geometry_in_either_dtype(name, noise_px, dtype):
    # Seen before: float64 reported ok for collinear keypoints with a pose 27 deg / 137 mm off
    # and a covariance with a negative eigenvalue; float32 ok or not by the rounding.
    X, T = DEGENERATE[name]
    z = project(K, T, X) + noise_px * np.random.default_rng(3).normal(size=(6, 2))
    args = (np.asarray(a, dtype) for a in (z, np.broadcast_to(np.eye(2), (6, 2, 2)), X, K))
    T_est, info = _solve(*args)
    assert not bool(info.ok)
    np.testing.assert_array_equal(np.asarray(T_est), np.eye(4))
    np.testing.assert_array_equal(np.asarray(info.cov), np.eye(6))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_solve_is_ok_with_a_positive_definite_covariance_for_noisy_general_keypoints(dtype):
    # 4, 5 and 6 of the box keypoints (no three collinear) and all 9, 1 px noise, 12 poses each.
    rng = np.random.default_rng(21)
    subsets = {
        4: SUBSETS_4_SOLID + SUBSETS_4_PLANAR,
        5: SUBSETS_5,
        6: [s for s in itertools.combinations(range(N), 6) if not _has_collinear_triple(s)],
        N: [tuple(range(N))],
    }
    for n_points, choices in subsets.items():
        for _ in range(12):
            mask = np.isin(np.arange(N), choices[rng.integers(len(choices))])
            T = _random_pose(rng, 1.8)
            z = project(K, T, X_O) + rng.normal(size=(N, 2))
            _, info = _solve(*(np.asarray(a, dtype) for a in (z, I2, X_O, K)), mask=mask)
            assert bool(info.ok), (n_points, T)
            assert np.linalg.eigvalsh(np.asarray(info.cov, np.float64)).min() > 0


@pytest.mark.parametrize("robust", ["huber", "cauchy"])
@pytest.mark.parametrize(
    "scale", [0.0, -2.0, np.nan, np.inf, np.float32(0.0)], ids=["0", "-2", "nan", "inf", "f32 0"]
)
def test_robust_scale_must_be_finite_and_positive_with_a_kernel(robust, scale):
    # Seen before: huber with scale 0 gave all weights 0, cost 0 and ok True.
    with pytest.raises(ValueError, match=r"\brobust_scale\b"):
        pnp.solve(project(K, T_CO, X_O), I2, X_O, K, robust=robust, robust_scale=scale)


@pytest.mark.parametrize("iterations", [-1, 2.0, None, True])
def test_iterations_must_be_an_int_of_at_least_zero(iterations):
    with pytest.raises(ValueError, match=r"\biterations\b"):
        pnp.solve(project(K, T_CO, X_O), I2, X_O, K, iterations=iterations)


@pytest.mark.slow
def test_iterations_may_be_a_numpy_int():
    z = project(K, T_CO, X_O)
    T_np, _ = pnp.solve(z, I2, X_O, K, iterations=np.int64(5))
    T_py, _ = pnp.solve(z, I2, X_O, K, iterations=5)
    np.testing.assert_array_equal(np.asarray(T_np), np.asarray(T_py))


_XY = (project(K, T_CO, X_O) - K[:2, 2]) / np.diag(K)[:2]  # normalised image points
_VALID = np.ones(N, bool)


@pytest.mark.parametrize("start", [pnp.dlt, pnp.homography_start], ids=["dlt", "homography"])
@pytest.mark.parametrize(
    "args, name",
    [
        ((_XY[:, :1], X_O, _VALID), "xy"),
        ((np.zeros((N, 3)), X_O, _VALID), "xy"),
        ((_XY, X_O[:, :2], _VALID), "X_o"),
        ((_XY, X_O[:-1], _VALID), "X_o"),
        ((_XY, (100 * X_O).astype(np.int32), _VALID), "X_o"),
        ((_XY, X_O, _VALID[:-1]), "valid"),
    ],
    ids=["xy (N,1)", "xy (N,3)", "X_o (N,2)", "X_o N-1", "X_o int", "valid N-1"],
)
def test_closed_form_starts_reject_bad_arguments_naming_them(start, args, name):
    with pytest.raises(ValueError, match=rf"\b{name}\b"):
        start(*args)


@pytest.mark.parametrize("start", [pnp.dlt, pnp.homography_start], ids=["dlt", "homography"])
def test_closed_form_starts_take_valid_none_as_all_valid(start):
    t_none, C_none = start(_XY, X_O.tolist(), None)
    t_all, C_all = start(_XY, X_O, _VALID)
    np.testing.assert_array_equal(np.asarray(t_none), np.asarray(t_all))
    np.testing.assert_array_equal(np.asarray(C_none), np.asarray(C_all))


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(t=np.zeros(4)), "t"),
        (dict(C=np.eye(4)), "C"),
        (dict(z=np.zeros((N, 3))), "z"),
        (dict(W=np.ones((N, 2))), "W"),
        (dict(X_o=X_O[:-1]), "X_o"),
        (dict(K=np.eye(2)), "K"),
        (dict(valid=np.ones(N + 1, bool)), "valid"),
        (dict(robust="tukey"), "robust"),
    ],
)
def test_reprojection_cost_rejects_bad_arguments_naming_them(kwargs, name):
    args = dict(t=T_CO[:3, 3], C=T_CO[:3, :3], z=project(K, T_CO, X_O), W=I2, X_o=X_O, K=K)
    args.update(valid=_VALID)
    args.update(kwargs)
    with pytest.raises(ValueError, match=rf"\b{re.escape(name)}\b"):
        pnp.reprojection_cost(**args)


# --------------------------------------------------------------------------------------------
# Uncertainty
# --------------------------------------------------------------------------------------------


def test_covariance_matches_monte_carlo_spread():
    # 1000 draws (4 chunks) of sigma = 1 px isotropic noise at a fixed pose; the error state is
    # [t_est - t, log(C_est C^T)] (left perturbation, as the EKF). The sample covariance,
    # whitened by info.cov, should be the identity: Frobenius deviation / sqrt(6) ~ 0.08 for
    # 1000 draws when consistent.
    sigma, n = 1.0, 1000
    rng = np.random.default_rng(7)
    z0 = project(K, T_CO, X_O)
    zs = z0 + sigma * rng.normal(size=(n, N, 2))
    Qs = np.broadcast_to(sigma**2 * I2, (n, N, 2, 2))
    T_est, info = _solve_batch(zs, Qs, np.ones((n, N), bool))
    T_est = np.asarray(T_est)
    assert np.all(np.asarray(info.ok))
    dC = T_est[:, :3, :3] @ T_CO[:3, :3].T
    e = np.concatenate([T_est[:, :3, 3] - T_CO[:3, 3], Rotation.from_matrix(dC).as_rotvec()], 1)
    S = np.cov(e.T)
    P = np.mean(np.asarray(info.cov), axis=0)
    Li = np.linalg.inv(np.linalg.cholesky(P))
    W = Li @ S @ Li.T
    assert np.linalg.norm(W - np.eye(6)) / np.sqrt(6) < 0.25
    assert np.linalg.norm(S - P) / np.linalg.norm(P) < 0.25
    np.testing.assert_allclose(np.diag(S) / np.diag(P), 1.0, atol=0.25)
    # Unbiased to first order: the mean error is within 4 standard errors.
    assert np.all(np.abs(e.mean(0)) < 4 * np.sqrt(np.diag(P) / n))


def test_uncertainty_weighting_lowers_the_error_with_heteroscedastic_noise():
    # Alternate keypoints have 5 px and 0.5 px noise; the weighted solve is told so, the
    # unweighted one uses Q = I. Means over 250 draws (seen: 3x lower translation error,
    # 4x lower rotation error).
    n = CHUNK
    rng = np.random.default_rng(11)
    sd = np.where(np.arange(N) % 2 == 0, 5.0, 0.5)
    Q_true = (sd**2)[:, None, None] * np.eye(2)
    zs = project(K, T_CO, X_O) + sd[None, :, None] * rng.normal(size=(n, N, 2))
    mask = np.ones((n, N), bool)
    T_w, _ = _solve_batch(zs, np.broadcast_to(Q_true, (n, N, 2, 2)), mask)
    T_u, _ = _solve_batch(zs, np.broadcast_to(I2, (n, N, 2, 2)), mask)
    et_w, er_w = _pose_errors(T_w, T_CO)
    et_u, er_u = _pose_errors(T_u, T_CO)
    assert et_w.mean() < 0.7 * et_u.mean()
    assert er_w.mean() < 0.7 * er_u.mean()


def test_warm_start_without_canonical_starts_converges_to_the_same_pose():
    rng = np.random.default_rng(5)
    z = project(K, T_CO, X_O) + rng.normal(size=(N, 2))
    T_ref, info_ref = _solve(z, I2, X_O, K)
    init = pose(rot([0.1, -0.15, 0.1]) @ T_CO[:3, :3], T_CO[:3, 3] + [0.01, -0.01, 0.02])
    T_warm, info = _solve(z, I2, X_O, K, init=init, canonical_starts=False)
    assert bool(info.ok)
    np.testing.assert_allclose(np.asarray(T_warm), np.asarray(T_ref), atol=1e-10)
    np.testing.assert_allclose(float(info.cost), float(info_ref.cost), rtol=1e-8)


# --------------------------------------------------------------------------------------------
# JAX transformations, dtypes, argument checks
# --------------------------------------------------------------------------------------------


def test_vmap_over_a_batch_equals_the_per_item_loop():
    rng = np.random.default_rng(9)
    B = 8
    Ts = [_random_pose(rng, 1.5) for _ in range(B)]
    zs = np.array([project(K, T, X_O) for T in Ts]) + rng.normal(size=(B, N, 2))
    Qs = np.array([(rng.uniform(0.5, 2.0) ** 2) * I2 for _ in range(B)])
    ms = rng.uniform(size=(B, N)) > 0.2
    ms[:, :5] = True
    T_b, info_b = _solve_batch(zs, Qs, ms)
    for i in range(B):
        T_i, info_i = _solve(zs[i], Qs[i], X_O, K, mask=ms[i])
        np.testing.assert_allclose(np.asarray(T_b[i]), np.asarray(T_i), atol=1e-10)
        cov_i = np.asarray(info_i.cov)
        np.testing.assert_allclose(info_b.cov[i], cov_i, atol=1e-8 * np.abs(cov_i).max())
        assert bool(info_b.ok[i]) == bool(info_i.ok)
        assert int(info_b.n_valid[i]) == int(info_i.n_valid)


def test_float32_in_float32_out():
    f32 = np.float32
    z = project(K, T_CO, X_O)
    T_est, info = _solve(z.astype(f32), I2.astype(f32), X_O.astype(f32), K.astype(f32))
    assert T_est.dtype == jnp.float32
    for name in ("cost", "rmse_px", "cov", "weights"):
        assert getattr(info, name).dtype == jnp.float32, name
    assert bool(info.ok)
    assert np.max(np.abs(np.asarray(T_est) - T_CO)) < 1e-4


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(z=np.zeros((N, 3))), "z"),
        (dict(z=np.zeros((2 * N,))), "z"),
        (dict(Q=np.ones((N, 2))), "Q"),
        (dict(Q=np.broadcast_to(np.eye(2), (N - 1, 2, 2))), "Q"),
        (dict(X_o=X_O[:-1]), "X_o"),
        (dict(X_o=X_O[:, :2]), "X_o"),
        (dict(K=np.eye(4)), "K"),
        (dict(init=np.eye(3)), "init"),
        (dict(mask=np.ones(N - 1, bool)), "mask"),
        (dict(robust="tukey"), "robust"),
        (dict(z=np.zeros((N, 2), int)), "z"),
    ],
)
def test_bad_arguments_raise_value_error_naming_the_argument(kwargs, name):
    args = dict(z=project(K, T_CO, X_O), Q=I2, X_o=X_O, K=K)
    args.update(kwargs)
    with pytest.raises(ValueError, match=rf"\b{re.escape(name)}\b"):
        pnp.solve(**args)


def _lapack_calls_are_chained(hlo_text):
    """``(n, ok)``: the number of LAPACK custom calls in an HLO module and whether, within each
    computation (the entry, a while body, ...), every pair is ordered by data: one reachable from
    the other through operands. XLA's CPU runtime runs unordered thunks concurrently."""
    n, ok = 0, True
    for block in re.split(r"\n(?=\S)", hlo_text):  # one computation per unindented header
        defs, calls = {}, []
        for line in block.splitlines():
            m = re.match(r"\s*(?:ROOT )?%([\w.\-]+) = .*?\((.*)", line)
            if not m:
                continue
            name, rest = m.groups()
            defs[name] = set(re.findall(r"%([\w.\-]+)", rest))
            if 'custom_call_target="lapack_' in line:
                calls.append(name)

        def reaches(a, b, defs=defs):
            seen, stack = set(), [a]
            while stack:
                x = stack.pop()
                if x == b:
                    return True
                if x not in seen:
                    seen.add(x)
                    stack.extend(defs.get(x, ()))
            return False

        n += len(calls)
        pairs = itertools.combinations(calls, 2)
        ok &= all(reaches(a, b) or reaches(b, a) for a, b in pairs)
    return n, ok


@pytest.mark.slow
def test_batched_solve_runs_its_lapack_calls_one_after_another():
    # Two batched LAPACK calls at once can deadlock XLA's CPU thread pool (seen with 1024 trials
    # on 2 cores): the compiled program must order all of them by data.
    f = jax.jit(jax.vmap(lambda z, Q, m: pnp.solve(z, Q, X_O, K, mask=m)))
    z = np.zeros((8, N, 2), np.float32)
    Q = np.broadcast_to(np.eye(2, dtype=np.float32), (8, N, 2, 2))
    text = f.lower(z, Q, np.ones((8, N), bool)).compile().as_text()
    n, chained = _lapack_calls_are_chained(text)
    assert n >= 2 and chained


@pytest.mark.slow
@pytest.mark.parametrize("method", ["ekf", "pbvs", "ibvs"])
def test_batched_episodes_run_their_lapack_calls_one_after_another(method):
    # The same property for whole episodes (start, and the per-frame PnP and IBVS pseudo-inverse).
    from jaxvs import detector, servo, trials, worlds

    X_o, Kf = jnp.asarray(X_O, jnp.float32), jnp.asarray(K, jnp.float32)
    tr = trials.sample_batch(jax.random.PRNGKey(0), 8, X_o, Kf)
    ctrl = servo.make_controller(method, X_o, Kf, 1 / 30)
    det = lambda k, T: detector.synthetic(k, T, X_o, Kf)  # noqa: E731
    cfg = servo.EpisodeConfig(steps=3)
    run = jax.jit(lambda k, b: servo.run(k, b, worlds.free_camera(), det, ctrl, cfg))
    n, chained = _lapack_calls_are_chained(run.lower(jax.random.PRNGKey(1), tr).compile().as_text())
    assert n >= 2 and chained


@pytest.mark.slow
@pytest.mark.parametrize("method", ["ekf", "pbvs", "ibvs"])
def test_batched_teachers_run_their_lapack_calls_one_after_another(method):
    # Teach-by-showing: a PnP of all frames, then (PBVS, IBVS) one per frame started from it.
    # Unordered, a large batch of vmapped teachers can hang a machine with few cores.
    from jaxvs import detector, servo

    X_o, Kf = jnp.asarray(X_O, jnp.float32), jnp.asarray(K, jnp.float32)
    teach = servo.make_controller(method, X_o, Kf, 1 / 30).teach
    B, F = 8, 4
    meas = detector.Measurement(
        z=jnp.zeros((B, F, N, 2), jnp.float32),
        Q=jnp.broadcast_to(jnp.eye(2, dtype=jnp.float32), (B, F, N, 2, 2)),
        mask=jnp.ones((B, F, N), bool),
        frame_ok=jnp.ones((B, F), bool),
    )
    n, chained = _lapack_calls_are_chained(jax.jit(jax.vmap(teach)).lower(meas).compile().as_text())
    assert n >= 2 and chained


@pytest.mark.slow
def test_batched_taught_episodes_run_their_lapack_calls_one_after_another():
    # The episode's own PnP start must follow the teach's PnPs.
    from jaxvs import detector, servo, trials, worlds

    X_o, Kf = jnp.asarray(X_O, jnp.float32), jnp.asarray(K, jnp.float32)
    tr = trials.sample_batch(jax.random.PRNGKey(0), 8, X_o, Kf)
    ctrl = servo.make_controller("pbvs", X_o, Kf, 1 / 30)
    det = lambda k, T: detector.synthetic(k, T, X_o, Kf)  # noqa: E731
    cfg = servo.EpisodeConfig(steps=3, desired="taught", teach_frames=2)
    run = jax.jit(lambda k, b: servo.run(k, b, worlds.free_camera(), det, ctrl, cfg))
    n, chained = _lapack_calls_are_chained(run.lower(jax.random.PRNGKey(1), tr).compile().as_text())
    assert n >= 2 and chained
