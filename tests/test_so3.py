"""Specification of ``jaxvs.so3``: exp/log, hat/vee and the SO(3) Jacobians.

Conventions (CONVENTIONS.md): ``exp(phi + d) ~= exp(J_l(phi) d) exp(phi) = exp(phi) exp(J_r(phi) d)``,
``|log(C)| <= pi``. Float64 is held to ~1e-12 (a few ulps where a reference is available), float32 to
~1e-5. Angles cover 0, 1e-9, both sides of the Taylor-series switch (0.3 rad in float64, 1 rad in
float32), up to pi - 1e-6 and exactly pi.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import FunctionTable, angles, assert_close, half_turn, rodrigues_ref, unit_axes
from helpers import hat as hat_np
from hypothesis import example, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from jaxvs import so3

PI = math.pi
SETTINGS = settings(max_examples=50, deadline=None)
TOL = {np.float64: 1e-12, np.float32: 1e-5}
DTYPES = [np.float64, np.float32]


def at_series_edge(test):
    """Always try the last angle of the float64 Taylor branch, where truncation error peaks."""
    return example(phi=np.array([0.0, 0.2999, 0.0]))(test)


# ---------------------------------------------------------------------------------------------
# Strategies and references
# ---------------------------------------------------------------------------------------------

axes = unit_axes()


def rotvecs(max_angle: float = 3.0, dtype=np.float64):
    """Axis-angle vectors with angles in [0, max_angle], rich in branch-switch angles."""
    return st.builds(lambda u, t: (u * t).astype(dtype), axes, angles(max_angle))


def left_jacobian_ref(phi):
    """``J_l(phi)`` in NumPy float64; ``(t - sin t)/t^3`` by its full Taylor series (t <= pi)."""
    phi = np.asarray(phi, np.float64)
    t = np.linalg.norm(phi)
    W = hat_np(phi)
    b = 2.0 * (np.sin(t / 2) / t) ** 2 if t > 0 else 0.5
    c = sum((-1) ** k * t ** (2 * k) / math.factorial(2 * k + 3) for k in range(30))
    return np.eye(3) + b * W + c * W @ W


# ---------------------------------------------------------------------------------------------
# Functions under test, jitted once (one compile per dtype)
# ---------------------------------------------------------------------------------------------

exp = jax.jit(so3.exp)
log = jax.jit(so3.log)
hat = jax.jit(so3.hat)
vee = jax.jit(so3.vee)
J_l = jax.jit(so3.left_jacobian)
J_r = jax.jit(so3.right_jacobian)
J_l_inv = jax.jit(so3.left_jacobian_inv)
J_r_inv = jax.jit(so3.right_jacobian_inv)
log_exp = jax.jit(lambda phi: so3.log(so3.exp(phi)))


def _mT(C):
    return jnp.swapaxes(C, -1, -2)


@jax.jit
def numeric_jacobians(phi):
    """Autodiff of what each analytic Jacobian linearises, at ``d = 0`` (one compile)."""

    def at_zero(f):
        return jax.jacfwd(f)(jnp.zeros_like(phi))

    C = so3.exp(phi)
    return {
        # exp(phi + d) ~= exp(J_l d) exp(phi)
        "left_jacobian": at_zero(lambda d: so3.log(so3.exp(phi + d) @ _mT(C))),
        # exp(phi + d) ~= exp(phi) exp(J_r d)
        "right_jacobian": at_zero(lambda d: so3.log(_mT(C) @ so3.exp(phi + d))),
        # log(exp(d) exp(phi)) ~= phi + J_l^-1 d
        "left_jacobian_inv": at_zero(lambda d: so3.log(so3.exp(d) @ C)),
        # log(exp(phi) exp(d)) ~= phi + J_r^-1 d
        "right_jacobian_inv": at_zero(lambda d: so3.log(C @ so3.exp(d))),
    }


# ---------------------------------------------------------------------------------------------
# hat / vee
# ---------------------------------------------------------------------------------------------

# XLA flushes subnormals to zero on the CPU; they are not part of the contract.
finite = st.floats(-10.0, 10.0, allow_subnormal=False)
vectors = hnp.arrays(np.float64, 3, elements=finite)


@SETTINGS
@given(a=vectors, b=vectors)
def test_hat_is_the_cross_product_matrix(a, b):
    assert_close(hat(a) @ b, np.cross(a, b), 1e-12)


@SETTINGS
@given(a=vectors)
def test_hat_is_antisymmetric(a):
    W = np.asarray(hat(a))
    np.testing.assert_array_equal(W, -W.T)


@SETTINGS
@given(a=vectors)
def test_vee_inverts_hat(a):
    np.testing.assert_array_equal(vee(hat(a)), a)


@SETTINGS
@given(a=vectors)
def test_hat_inverts_vee_on_antisymmetric_matrices(a):
    W = hat_np(a)
    np.testing.assert_array_equal(hat(vee(W)), W)


@SETTINGS
@given(M=hnp.arrays(np.float64, (3, 3), elements=finite))
def test_vee_reads_the_antisymmetric_part(M):
    assert_close(vee(M), vee(0.5 * (M - M.T)), 1e-14)


# ---------------------------------------------------------------------------------------------
# exp
# ---------------------------------------------------------------------------------------------


def test_exp_of_quarter_turn_about_z_is_exact():
    expected = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    assert_close(exp(np.array([0.0, 0.0, PI / 2])), expected, 1e-15)


def test_exp_of_quarter_turn_about_x_is_exact():
    expected = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    assert_close(exp(np.array([PI / 2, 0.0, 0.0])), expected, 1e-15)


@pytest.mark.parametrize("dtype", DTYPES)
def test_exp_of_zero_is_identity(dtype):
    np.testing.assert_array_equal(exp(np.zeros(3, dtype)), np.eye(3))


@pytest.mark.parametrize("dtype", DTYPES)
@SETTINGS
@given(data=st.data())
def test_exp_is_orthonormal_with_unit_determinant(dtype, data):
    phi = data.draw(rotvecs(max_angle=4 * PI, dtype=dtype))
    C = np.asarray(exp(phi), np.float64)
    assert_close(C @ C.T, np.eye(3), 10 * TOL[dtype])
    assert abs(np.linalg.det(C) - 1.0) < 10 * TOL[dtype]


@SETTINGS
@given(phi=rotvecs(max_angle=PI))
@at_series_edge
def test_exp_matches_rodrigues_reference_to_a_few_ulps(phi):
    assert_close(exp(phi), rodrigues_ref(phi), 4e-15)


@SETTINGS
@given(u=axes, t=angles(PI))
def test_exp_rotates_about_its_axis_by_its_angle(u, t):
    C = np.asarray(exp(u * t))
    assert_close(C @ u, u, 1e-14)  # the axis is fixed
    assert abs(np.trace(C) - (1.0 + 2.0 * np.cos(t))) < 1e-14  # the angle is t


# ---------------------------------------------------------------------------------------------
# log
# ---------------------------------------------------------------------------------------------


def test_log_of_quarter_turn_about_z_is_exact():
    C = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    assert_close(log(C), [0.0, 0.0, PI / 2], 1e-15)


@pytest.mark.parametrize("dtype", DTYPES)
def test_log_of_identity_is_zero(dtype):
    np.testing.assert_array_equal(log(np.eye(3, dtype=dtype)), np.zeros(3))


@pytest.mark.parametrize("dtype", DTYPES)
@SETTINGS
@given(data=st.data())
def test_log_inverts_exp(dtype, data):
    phi = data.draw(rotvecs(max_angle=3.0, dtype=dtype))
    assert_close(log_exp(phi), phi, TOL[dtype])


@SETTINGS
@given(u=axes, t=st.sampled_from([1e-12, 1e-9, 1e-6]))
def test_log_inverts_exp_at_tiny_angles_to_relative_precision(u, t):
    phi = u * t
    assert_close(log_exp(phi), phi, 1e-14 * t)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("angle", [PI - 1e-3, PI - 1e-6], ids=["pi-1e-3", "pi-1e-6"])
@SETTINGS
@given(u=axes)
def test_log_inverts_exp_near_pi(dtype, angle, u):
    phi = (u * angle).astype(dtype)
    assert_close(log_exp(phi), phi, TOL[dtype])


@pytest.mark.parametrize("dtype", DTYPES)
@SETTINGS
@given(data=st.data())
def test_exp_inverts_log(dtype, data):
    # Any rotation, including those reached by angles beyond pi.
    C = np.asarray(exp(data.draw(rotvecs(max_angle=4 * PI))), dtype)
    assert_close(exp(log(C)), C, 10 * TOL[dtype])


@SETTINGS
@given(phi=rotvecs(max_angle=4 * PI))
def test_log_has_norm_at_most_pi(phi):
    assert np.linalg.norm(log(exp(phi))) <= PI + 1e-12


@SETTINGS
@given(u=axes, t=st.floats(PI + 1e-3, 2 * PI - 1e-3))
def test_log_wraps_angles_beyond_pi_to_the_short_way_round(u, t):
    assert_close(log_exp(u * t), -u * (2 * PI - t), 1e-12)


@pytest.mark.parametrize(
    "u", [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -2, 3], [-0.3, 0.1, 0.9]]
)
def test_log_of_exact_half_turn_has_norm_pi_and_exp_reproduces_it(u):
    C = half_turn(u)
    phi = np.asarray(log(C))
    unit = np.asarray(u, float) / np.linalg.norm(u)
    assert abs(np.linalg.norm(phi) - PI) < 1e-14
    assert min(np.abs(phi - PI * unit).max(), np.abs(phi + PI * unit).max()) < 1e-14
    assert_close(exp(phi), C, 1e-14)


@pytest.mark.parametrize("dtype", DTYPES)
@SETTINGS
@given(u=axes)
def test_log_of_exp_at_exactly_pi_is_the_same_half_turn_up_to_sign(dtype, u):
    phi = (u * PI).astype(dtype)
    C = exp(phi)
    out = np.asarray(log(C), np.float64)
    assert abs(np.linalg.norm(out) - PI) < 10 * TOL[dtype]
    assert min(np.abs(out - phi).max(), np.abs(out + phi).max()) < 10 * TOL[dtype]
    assert_close(exp(out.astype(dtype)), C, 10 * TOL[dtype])


# ---------------------------------------------------------------------------------------------
# Gradients through log(exp(.))
# ---------------------------------------------------------------------------------------------

GRAD_POINTS = {
    "0": np.zeros(3),
    "1e-9": 1e-9 * np.array([0.6, 0.0, 0.8]),
    "pi-1e-4": (PI - 1e-4) * np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0),
    "pi-1e-6": (PI - 1e-6) * np.array([0.0, 0.6, -0.8]),
    "pi_x": PI * np.array([1.0, 0.0, 0.0]),
    "pi_oblique": PI * np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0),
}


@jax.jit
def derivatives_of_log_exp(x):
    """Reverse mode (``jax.grad`` of the sum) and forward mode (``jax.jacfwd``), one compile."""

    def log_exp(x):
        return so3.log(so3.exp(x))

    return {"grad": jax.grad(lambda x: jnp.sum(log_exp(x)))(x), "jacfwd": jax.jacfwd(log_exp)(x)}


@pytest.mark.parametrize("point", GRAD_POINTS.values(), ids=GRAD_POINTS.keys())
def test_grad_of_log_exp_is_finite(point):
    assert np.all(np.isfinite(derivatives_of_log_exp(point)["grad"]))


@pytest.mark.parametrize("point", GRAD_POINTS.values(), ids=GRAD_POINTS.keys())
def test_jacfwd_of_log_exp_is_finite(point):
    assert np.all(np.isfinite(derivatives_of_log_exp(point)["jacfwd"]))


@pytest.mark.parametrize("point", ["0", "1e-9", "pi-1e-4"])
def test_jacobian_of_log_exp_is_identity_away_from_pi(point):
    assert_close(derivatives_of_log_exp(GRAD_POINTS[point])["jacfwd"], np.eye(3), 1e-12)


@pytest.mark.parametrize("point", ["0", "1e-9", "pi-1e-4"])
def test_grad_of_log_exp_is_that_of_the_identity_away_from_pi(point):
    # Reverse mode: grad of sum(log(exp(x))) = J^T 1 = 1.
    assert_close(derivatives_of_log_exp(GRAD_POINTS[point])["grad"], np.ones(3), 1e-12)


DIFFERENTIABLE = {
    name: getattr(so3, name)
    for name in [
        "exp",
        "left_jacobian",
        "left_jacobian_inv",
        "right_jacobian",
        "right_jacobian_inv",
    ]
}
# Forward mode: one compile for all (tangents of distinct outputs do not mix).
jacfwd_of_all = jax.jit(jax.jacfwd(lambda phi: {n: f(phi) for n, f in DIFFERENTIABLE.items()}))
# Reverse mode: one compile each (a NaN in one output's pullback would leak into the others').
JACREV = {name: jax.jit(jax.jacrev(f)) for name, f in DIFFERENTIABLE.items()}


@pytest.mark.parametrize("name", JACREV)
def test_forward_derivative_at_zero_is_finite(name):
    assert np.all(np.isfinite(jacfwd_of_all(np.zeros(3))[name]))


@pytest.mark.parametrize("name", JACREV)
def test_reverse_derivative_at_zero_is_finite(name):
    assert np.all(np.isfinite(JACREV[name](np.zeros(3))))


# ---------------------------------------------------------------------------------------------
# Jacobians: analytic vs autodiff of what they linearise
# ---------------------------------------------------------------------------------------------


@SETTINGS
@given(phi=rotvecs())
@at_series_edge
def test_left_jacobian_linearises_exp_on_the_left(phi):
    assert_close(J_l(phi), numeric_jacobians(phi)["left_jacobian"], 1e-12)


@SETTINGS
@given(phi=rotvecs())
@at_series_edge
def test_right_jacobian_linearises_exp_on_the_right(phi):
    assert_close(J_r(phi), numeric_jacobians(phi)["right_jacobian"], 1e-12)


@SETTINGS
@given(phi=rotvecs())
@at_series_edge
def test_left_jacobian_inv_is_derivative_of_log_under_left_perturbation(phi):
    assert_close(J_l_inv(phi), numeric_jacobians(phi)["left_jacobian_inv"], 1e-12)


@SETTINGS
@given(phi=rotvecs())
@at_series_edge
def test_right_jacobian_inv_is_derivative_of_log_under_right_perturbation(phi):
    assert_close(J_r_inv(phi), numeric_jacobians(phi)["right_jacobian_inv"], 1e-12)


@pytest.mark.parametrize("dtype", DTYPES)
@SETTINGS
@given(data=st.data())
def test_left_jacobian_inv_inverts_left_jacobian(dtype, data):
    phi = data.draw(rotvecs(max_angle=PI, dtype=dtype))
    assert_close(J_l_inv(phi) @ J_l(phi), np.eye(3), TOL[dtype])
    assert_close(J_l(phi) @ J_l_inv(phi), np.eye(3), TOL[dtype])


@pytest.mark.parametrize("dtype", DTYPES)
@SETTINGS
@given(data=st.data())
def test_right_jacobian_inv_inverts_right_jacobian(dtype, data):
    phi = data.draw(rotvecs(max_angle=PI, dtype=dtype))
    assert_close(J_r_inv(phi) @ J_r(phi), np.eye(3), TOL[dtype])
    assert_close(J_r(phi) @ J_r_inv(phi), np.eye(3), TOL[dtype])


@SETTINGS
@given(phi=rotvecs(max_angle=PI))
def test_right_jacobian_is_transpose_of_left(phi):
    assert_close(J_r(phi), np.asarray(J_l(phi)).T, 1e-15)
    assert_close(J_r_inv(phi), np.asarray(J_l_inv(phi)).T, 1e-15)


@SETTINGS
@given(phi=rotvecs(max_angle=PI))
def test_right_jacobian_is_left_jacobian_of_negated_vector(phi):
    assert_close(J_r(phi), J_l(-phi), 1e-15)


@SETTINGS
@given(phi=rotvecs(max_angle=PI))
@at_series_edge
def test_left_jacobian_matches_reference_to_a_few_ulps(phi):
    assert_close(J_l(phi), left_jacobian_ref(phi), 2e-15)


@SETTINGS
@given(phi=rotvecs(max_angle=PI))
@at_series_edge
def test_left_jacobian_inv_matches_inverse_of_reference_to_a_few_ulps(phi):
    assert_close(J_l_inv(phi), np.linalg.inv(left_jacobian_ref(phi)), 4e-15)


@SETTINGS
@given(phi=rotvecs(max_angle=PI))
@at_series_edge
def test_exp_equals_identity_plus_left_jacobian_times_hat(phi):
    # exp(phi^) = I + J_l(phi) phi^ (Barfoot Eq. 7.85), independently of the series switch.
    assert_close(exp(phi), np.eye(3) + np.asarray(J_l(phi)) @ hat_np(phi), 1e-14)


def test_left_jacobian_of_quarter_turn_about_z_is_exact():
    a = 2.0 / PI
    expected = np.array([[a, -a, 0.0], [a, a, 0.0], [0.0, 0.0, 1.0]])
    assert_close(J_l(np.array([0.0, 0.0, PI / 2])), expected, 1e-15)


def test_left_jacobian_inv_of_quarter_turn_about_z_is_exact():
    q = PI / 4
    expected = np.array([[q, q, 0.0], [-q, q, 0.0], [0.0, 0.0, 1.0]])
    assert_close(J_l_inv(np.array([0.0, 0.0, PI / 2])), expected, 1e-15)


def test_jacobians_of_zero_are_identity():
    for J in (J_l, J_r, J_l_inv, J_r_inv):
        np.testing.assert_array_equal(J(np.zeros(3)), np.eye(3))


def test_left_jacobian_inv_is_finite_at_pi():
    phi = PI * np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0)
    assert_close(J_l_inv(phi) @ J_l(phi), np.eye(3), 1e-12)


# ---------------------------------------------------------------------------------------------
# renormalize
# ---------------------------------------------------------------------------------------------


def _orthonormality_error(C):
    C = np.asarray(C, np.float64)
    return np.abs(np.swapaxes(C, -1, -2) @ C - np.eye(3)).max()


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("angle", [0.0, 1e-6, 0.5, 2.0, PI - 1e-6, PI])
def test_renormalize_leaves_a_rotation_unchanged(dtype, angle):
    C = rodrigues_ref(np.array([0.6, -0.8, 0.0]) * angle).astype(dtype)
    assert_close(jax.jit(so3.renormalize)(C), C, 4 * np.finfo(dtype).eps)


@pytest.mark.parametrize("size", [1e-2, 1e-3, 1e-4])
def test_renormalize_squares_the_distance_from_so3(size):
    C = np.stack([_drifted(i, size) for i in range(20)])
    e_in = _orthonormality_error(C)
    e_out = _orthonormality_error(so3.renormalize(C))
    assert e_in > size / 2
    assert e_out < 10 * e_in**2


@pytest.mark.parametrize("dtype", DTYPES)
def test_renormalize_keeps_the_rotation_nearest_the_drifted_matrix(dtype):
    # The polar factor of C is the nearest rotation (Frobenius); one Newton step lands on it to
    # second order in the drift.
    C = _drifted(3, 1e-3)
    U, _, Vt = np.linalg.svd(C)
    out = np.asarray(so3.renormalize(C.astype(dtype)), np.float64)
    assert_close(out, U @ Vt, {np.float64: 1e-5, np.float32: 1e-5}[dtype])


def test_renormalize_holds_a_float32_product_of_1e4_rotations_on_so3():
    phis = jax.random.normal(jax.random.PRNGKey(0), (10_000, 3), jnp.float32) * 0.05

    @jax.jit
    def compose(phis, renormalize):
        def step(C, phi):
            C = so3.exp(phi) @ C
            C = jnp.where(renormalize, so3.renormalize(C), C)
            return C, jnp.max(jnp.abs(C.T @ C - jnp.eye(3, dtype=C.dtype)))

        return jax.lax.scan(step, jnp.eye(3, dtype=jnp.float32), phis)[1].max()

    assert float(compose(phis, True)) < 1e-6
    assert float(compose(phis, False)) > 1e-6  # the drift it removes is there without it


def test_renormalize_of_wrong_shape_raises_naming_C():
    with pytest.raises(ValueError, match=r"^C must have shape"):
        so3.renormalize(np.zeros((3, 4)))


# ---------------------------------------------------------------------------------------------
# jit, vmap, batch dimensions, dtypes
# ---------------------------------------------------------------------------------------------

BATCH_ANGLES = [0.0, 1e-9, 0.1, 0.5, 1.5, 3.0, PI - 1e-6]  # a batch mixing every branch


def _phi(i):
    u = np.random.default_rng(i).normal(size=3)
    return u / np.linalg.norm(u) * BATCH_ANGLES[i % len(BATCH_ANGLES)]


def _drifted(i, size=1e-4):
    """A rotation ``_phi(i)`` moved off SO(3) by a random matrix of entries ``size``."""
    E = np.random.default_rng(100 + i).uniform(-size, size, (3, 3))
    return rodrigues_ref(_phi(i)) + E


# Each public function with a factory for its i-th argument tuple.
CASES = {
    "hat": (so3.hat, lambda i: (_phi(i),)),
    "vee": (so3.vee, lambda i: (np.random.default_rng(i).normal(size=(3, 3)),)),
    "exp": (so3.exp, lambda i: (_phi(i),)),
    "log": (so3.log, lambda i: (rodrigues_ref(_phi(i)),)),
    "left_jacobian": (so3.left_jacobian, lambda i: (_phi(i),)),
    "left_jacobian_inv": (so3.left_jacobian_inv, lambda i: (_phi(i),)),
    "right_jacobian": (so3.right_jacobian, lambda i: (_phi(i),)),
    "right_jacobian_inv": (so3.right_jacobian_inv, lambda i: (_phi(i),)),
    "renormalize": (so3.renormalize, lambda i: (_drifted(i),)),
}


TABLE = FunctionTable(CASES)


def test_every_public_function_is_covered():
    assert set(CASES) == set(so3.__all__)


@pytest.mark.parametrize("name", CASES)
def test_jit_matches_eager(name):
    TABLE.assert_jit_matches_eager(name, len(BATCH_ANGLES), atol=1e-15)


@pytest.mark.parametrize("name", CASES)
def test_vmap_matches_per_item_loop(name):
    TABLE.assert_vmap_matches_loop(name, 7, atol=1e-15)


@pytest.mark.parametrize("name", CASES)
def test_accepts_leading_batch_dimensions(name):
    TABLE.assert_leading_batch_dims(name, (2, 3), atol=1e-15)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("name", CASES)
def test_output_dtype_follows_input_dtype(name, dtype):
    assert TABLE.output_dtypes(name, dtype) == [dtype]


# ---------------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------------

VECTOR_FUNCTIONS = ["hat", "exp", "left_jacobian", "left_jacobian_inv"]
VECTOR_FUNCTIONS += ["right_jacobian", "right_jacobian_inv"]


@pytest.mark.parametrize("shape", [(4,), (), (3, 2), (2, 4)])
@pytest.mark.parametrize("name", VECTOR_FUNCTIONS)
def test_wrong_vector_shape_raises_naming_phi(name, shape):
    with pytest.raises(ValueError, match=r"^phi must have shape \(\.\.\., 3\)"):
        getattr(so3, name)(np.zeros(shape))


@pytest.mark.parametrize("shape", [(3,), (3, 4), (4, 4), (9,)])
def test_log_of_wrong_shape_raises_naming_C(shape):
    with pytest.raises(ValueError, match=r"^C must have shape"):
        so3.log(np.zeros(shape))


@pytest.mark.parametrize("shape", [(3,), (2, 3), (4, 4)])
def test_vee_of_wrong_shape_raises_naming_W(shape):
    with pytest.raises(ValueError, match=r"^W must have shape"):
        so3.vee(np.zeros(shape))


@pytest.mark.parametrize("name", VECTOR_FUNCTIONS)
def test_integer_vector_raises_naming_phi(name):
    with pytest.raises(ValueError, match=r"^phi must be a floating-point array"):
        getattr(so3, name)(np.array([1, 2, 3]))


@pytest.mark.parametrize(("name", "arg"), [("log", "C"), ("vee", "W")])
def test_integer_matrix_raises_naming_the_argument(name, arg):
    with pytest.raises(ValueError, match=rf"^{arg} must be a floating-point array"):
        getattr(so3, name)(np.eye(3, dtype=np.int32))


def test_wrong_shape_raises_under_jit_at_trace_time():
    with pytest.raises(ValueError, match=r"^phi must have shape"):
        jax.jit(so3.exp)(jnp.zeros(4))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_log_inverts_exp_in_one_program_at_the_series_boundary(dtype):
    # At |phi| = the small-angle threshold, exp's series-or-closed-form predicate is decided by
    # the last bit of |phi|^2. Compiled in one program with log, every consumer must see the
    # same |phi|^2: a sum recomputed in each consumer (and contracted into FMAs differently)
    # can mix the series' t = 1 with the closed forms, a 15 % error in the angle.
    rng = np.random.default_rng(0)
    u = np.array([0.00276213, 0.70710408, 0.70710408]) + rng.normal(size=(400, 3)) * 1e-8
    phi = (u / np.linalg.norm(u, axis=1, keepdims=True) * so3._small_angle(dtype)).astype(dtype)
    log_exp = jax.jit(lambda p: so3.log(so3.exp(p)))
    got = np.stack([np.asarray(log_exp(p)) for p in phi])
    np.testing.assert_allclose(got, phi, rtol=0, atol=1e-12 if dtype == np.float64 else 2e-6)
