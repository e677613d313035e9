"""Specification of ``jaxvs.se3``: rigid transforms, twists ``xi = [rho, phi]`` (translation first).

``exp(xi) = [[exp(phi^), J_l(phi) rho], [0, 1]]``, ``log`` its inverse with ``|phi| <= pi``,
``T exp(xi) T^-1 = exp(adjoint(T) xi)`` (CONVENTIONS.md, Barfoot). Float64 is held to ~1e-12,
float32 to ~1e-5; rotation angles cover 0, 1e-9, the series switch, pi - 1e-6 and exactly pi.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import FunctionTable, angles, assert_close, half_turn, pose, rodrigues_ref, unit_axes
from helpers import hat as hat_np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from jaxvs import se3, so3

SETTINGS = settings(max_examples=50, deadline=None)
TOL = {np.float64: 1e-12, np.float32: 1e-5}
DTYPES = [np.float64, np.float32]
PI = math.pi

# ---------------------------------------------------------------------------------------------
# Strategies and references
# ---------------------------------------------------------------------------------------------

axes = unit_axes()
# Components within [-2, 2], flushed to 0 below 1e-100 (XLA flushes subnormal products to zero).
translations = hnp.arrays(
    np.float64, 3, elements=st.floats(-2.0, 2.0).map(lambda x: x if abs(x) > 1e-100 else 0.0)
)


def twists(max_angle: float = 3.0, dtype=np.float64):
    """``xi = [rho, phi]`` with ``|phi|`` in [0, max_angle], rich in branch-switch angles."""
    return st.builds(
        lambda rho, u, t: np.concatenate([rho, u * t]).astype(dtype),
        translations,
        axes,
        angles(max_angle),
    )


# Transforms built without se3.exp: a NumPy rotation (any angle up to 2 pi) and a translation.
transforms = st.builds(
    lambda u, a, t: pose(rodrigues_ref(u * a), t),
    axes,
    angles(2 * PI),
    translations,
)


# ---------------------------------------------------------------------------------------------
# Functions under test, jitted once (one compile per dtype)
# ---------------------------------------------------------------------------------------------

exp = jax.jit(se3.exp)
log = jax.jit(se3.log)
inverse = jax.jit(se3.inverse)
adjoint = jax.jit(se3.adjoint)
compose = jax.jit(se3.compose)
transform = jax.jit(se3.transform)
log_exp = jax.jit(lambda xi: se3.log(se3.exp(xi)))
so3_exp = jax.jit(so3.exp)
so3_log = jax.jit(so3.log)
so3_left_jacobian = jax.jit(so3.left_jacobian)

# ---------------------------------------------------------------------------------------------
# exp
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
def test_exp_of_zero_is_identity(dtype):
    np.testing.assert_array_equal(exp(np.zeros(6, dtype)), np.eye(4))


def test_exp_of_screw_quarter_turn_about_z_is_exact():
    # rho = e_x, phi = pi/2 e_z: a quarter turn about the z-parallel axis through (0, 2/pi, 0),
    # which takes the origin to (2/pi, 2/pi, 0).
    expected = np.array(
        [
            [0.0, -1.0, 0.0, 2 / PI],
            [1.0, 0.0, 0.0, 2 / PI],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )
    assert_close(exp(np.array([1.0, 0.0, 0.0, 0.0, 0.0, PI / 2])), expected, 1e-15)


@SETTINGS
@given(rho=translations)
def test_exp_of_pure_translation_is_that_translation(rho):
    np.testing.assert_array_equal(exp(np.concatenate([rho, np.zeros(3)])), pose(np.eye(3), rho))


@SETTINGS
@given(xi=twists(max_angle=4 * PI))
def test_exp_is_rotation_exp_and_left_jacobian_times_rho(xi):
    T = np.asarray(exp(xi))
    np.testing.assert_array_equal(T[3], [0.0, 0.0, 0.0, 1.0])
    assert_close(T[:3, :3], so3_exp(xi[3:]), 1e-15)
    assert_close(T[:3, 3], so3_left_jacobian(xi[3:]) @ xi[:3], 1e-14)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-9, 1e-7])
@SETTINGS
@given(rho=translations, u=axes)
def test_exp_translation_is_exact_at_tiny_angles(angle, rho, u):
    # (I + phi^/2 + phi^2/6) rho is J_l(phi) rho to far below float64 precision at these angles.
    # The tolerance, 1e-15 |rho|, is a millionth of the first-order term phi^ rho / 2 at 1e-9 rad:
    # replacing J_l by exp(phi^) (twice that term) or by I (none of it) is caught.
    W = hat_np(u * angle)
    expected = (np.eye(3) + W / 2 + W @ W / 6) @ rho
    t = np.asarray(exp(np.concatenate([rho, u * angle])))[:3, 3]
    assert_close(t, expected, 1e-15 * np.abs(rho).max())


@SETTINGS
@given(xi=twists())
def test_exp_of_negated_twist_is_inverse(xi):
    assert_close(exp(-xi), np.linalg.inv(np.asarray(exp(xi))), 1e-12)


# ---------------------------------------------------------------------------------------------
# log
# ---------------------------------------------------------------------------------------------


def test_log_of_screw_quarter_turn_about_z_is_exact():
    T = np.array(
        [
            [0.0, -1.0, 0.0, 2 / PI],
            [1.0, 0.0, 0.0, 2 / PI],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )
    assert_close(log(T), [1.0, 0.0, 0.0, 0.0, 0.0, PI / 2], 1e-15)


@pytest.mark.parametrize("dtype", DTYPES)
def test_log_of_identity_is_zero(dtype):
    np.testing.assert_array_equal(log(np.eye(4, dtype=dtype)), np.zeros(6))


@pytest.mark.parametrize("dtype", DTYPES)
@SETTINGS
@given(data=st.data())
def test_log_inverts_exp(dtype, data):
    xi = data.draw(twists(dtype=dtype))
    assert_close(log_exp(xi), xi, TOL[dtype])


@SETTINGS
@given(rho=translations, u=axes, t=st.sampled_from([1e-12, 1e-9, 1e-6]))
def test_log_inverts_exp_at_tiny_angles_to_relative_precision(rho, u, t):
    xi = np.concatenate([rho, u * t])
    out = np.asarray(log_exp(xi))
    assert_close(out[:3], rho, 1e-15 * max(np.abs(rho).max(), 1e-300))
    assert_close(out[3:], u * t, 1e-14 * t)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("angle", [PI - 1e-3, PI - 1e-6], ids=["pi-1e-3", "pi-1e-6"])
@SETTINGS
@given(rho=translations, u=axes)
def test_log_inverts_exp_near_pi(dtype, angle, rho, u):
    xi = np.concatenate([rho, u * angle]).astype(dtype)
    assert_close(log_exp(xi), xi, TOL[dtype])


@pytest.mark.parametrize("dtype", DTYPES)
@SETTINGS
@given(rho=translations, u=axes)
def test_log_of_exp_at_exactly_pi_is_the_same_transform_up_to_sign(dtype, rho, u):
    xi = np.concatenate([rho, u * PI]).astype(dtype)
    T = exp(xi)
    out = np.asarray(log(T), np.float64)
    assert abs(np.linalg.norm(out[3:]) - PI) < 10 * TOL[dtype]
    assert min(np.abs(out - xi).max(), np.abs(out[3:] + xi[3:]).max()) < 10 * TOL[dtype]
    assert_close(exp(out.astype(dtype)), T, 10 * TOL[dtype])


@pytest.mark.parametrize(
    "u", [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -2, 3], [-0.3, 0.1, 0.9]]
)
def test_log_of_exact_half_turn_has_rotation_norm_pi_and_exp_reproduces_it(u):
    T = pose(half_turn(u), [0.3, -1.2, 0.7])
    xi = np.asarray(log(T))
    assert abs(np.linalg.norm(xi[3:]) - PI) < 1e-14
    assert_close(exp(xi), T, 1e-14)


@pytest.mark.parametrize("dtype", DTYPES)
@SETTINGS
@given(T=transforms)
def test_exp_inverts_log(dtype, T):
    T = T.astype(dtype)
    assert_close(exp(log(T)), T, 10 * TOL[dtype])


@SETTINGS
@given(T=transforms)
def test_log_rotation_part_is_so3_log_with_norm_at_most_pi(T):
    xi = np.asarray(log(T))
    assert_close(xi[3:], so3_log(T[:3, :3]), 1e-15)
    assert np.linalg.norm(xi[3:]) <= PI + 1e-12


# ---------------------------------------------------------------------------------------------
# inverse, compose, transform, from_rt / to_rt
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
@SETTINGS
@given(T=transforms)
def test_inverse_composes_to_identity(dtype, T):
    T = T.astype(dtype)
    T_inv = np.asarray(inverse(T))
    assert_close(T @ T_inv, np.eye(4), 10 * TOL[dtype])
    assert_close(T_inv @ T, np.eye(4), 10 * TOL[dtype])


@SETTINGS
@given(T=transforms)
def test_inverse_is_a_rigid_transform(T):
    T_inv = np.asarray(inverse(T))
    np.testing.assert_array_equal(T_inv[3], [0.0, 0.0, 0.0, 1.0])
    np.testing.assert_array_equal(T_inv[:3, :3], T[:3, :3].T)


@SETTINGS
@given(A=transforms, B=transforms)
def test_compose_is_the_matrix_product(A, B):
    assert_close(compose(A, B), A @ B, 1e-14)


@SETTINGS
@given(T=transforms, p=translations)
def test_transform_applies_rotation_then_translation(T, p):
    assert_close(transform(T, p), T[:3, :3] @ p + T[:3, 3], 1e-14)
    assert_close(transform(T, p), (T @ np.append(p, 1.0))[:3], 1e-14)


@SETTINGS
@given(A=transforms, B=transforms, p=translations)
def test_transform_by_composition_is_nested_transform(A, B, p):
    assert_close(transform(compose(A, B), p), transform(A, transform(B, p)), 1e-13)


@SETTINGS
@given(T=transforms)
def test_from_rt_inverts_to_rt(T):
    C, t = se3.to_rt(T)
    np.testing.assert_array_equal(C, T[:3, :3])
    np.testing.assert_array_equal(t, T[:3, 3])
    np.testing.assert_array_equal(se3.from_rt(C, t), T)


def test_from_rt_broadcasts_rotation_over_batched_translations():
    C = rodrigues_ref(np.array([0.1, 0.2, 0.3]))
    t = np.arange(12.0).reshape(4, 3)
    T = np.asarray(se3.from_rt(C, t))
    assert T.shape == (4, 4, 4)
    for i in range(4):
        np.testing.assert_array_equal(T[i], pose(C, t[i]))


# ---------------------------------------------------------------------------------------------
# adjoint
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
@SETTINGS
@given(data=st.data())
def test_adjoint_transports_twists(dtype, data):
    T = data.draw(transforms).astype(dtype)
    xi = data.draw(twists(dtype=dtype))
    lhs = T @ np.asarray(exp(xi)) @ np.asarray(inverse(T))
    assert_close(exp(np.asarray(adjoint(T)) @ xi), lhs, 10 * TOL[dtype])


@SETTINGS
@given(A=transforms, B=transforms)
def test_adjoint_is_a_homomorphism(A, B):
    assert_close(adjoint(A @ B), np.asarray(adjoint(A)) @ np.asarray(adjoint(B)), 1e-12)


@SETTINGS
@given(T=transforms)
def test_adjoint_of_inverse_is_inverse_of_adjoint(T):
    assert_close(adjoint(inverse(T)), np.linalg.inv(np.asarray(adjoint(T))), 1e-12)


def test_adjoint_of_pure_translation_is_exact():
    t = np.array([1.0, 2.0, 3.0])
    expected = np.eye(6)
    expected[:3, 3:] = hat_np(t)
    np.testing.assert_array_equal(adjoint(pose(np.eye(3), t)), expected)


# ---------------------------------------------------------------------------------------------
# Gradients through log(exp(.))
# ---------------------------------------------------------------------------------------------

_RHO = np.array([0.4, -1.1, 0.7])
GRAD_POINTS = {
    "0": np.zeros(6),
    "rho_only": np.concatenate([_RHO, np.zeros(3)]),
    "1e-9": np.concatenate([_RHO, 1e-9 * np.array([0.6, 0.0, 0.8])]),
    "pi-1e-4": np.concatenate([_RHO, (PI - 1e-4) * np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0)]),
    "pi-1e-6": np.concatenate([_RHO, (PI - 1e-6) * np.array([0.0, 0.6, -0.8])]),
    "pi_x": np.concatenate([_RHO, [PI, 0.0, 0.0]]),
    "pi_oblique": np.concatenate([_RHO, PI * np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0)]),
}


@jax.jit
def derivatives_of_log_exp(x):
    """Reverse mode (``jax.grad`` of the sum) and forward mode (``jax.jacfwd``), one compile."""

    def log_exp(x):
        return se3.log(se3.exp(x))

    return {"grad": jax.grad(lambda x: jnp.sum(log_exp(x)))(x), "jacfwd": jax.jacfwd(log_exp)(x)}


@pytest.mark.parametrize("point", GRAD_POINTS.values(), ids=GRAD_POINTS.keys())
def test_grad_of_log_exp_is_finite(point):
    assert np.all(np.isfinite(derivatives_of_log_exp(point)["grad"]))


@pytest.mark.parametrize("point", GRAD_POINTS.values(), ids=GRAD_POINTS.keys())
def test_jacfwd_of_log_exp_is_finite(point):
    assert np.all(np.isfinite(derivatives_of_log_exp(point)["jacfwd"]))


@pytest.mark.parametrize("point", ["0", "rho_only", "1e-9", "pi-1e-4"])
def test_jacobian_of_log_exp_is_identity_away_from_pi(point):
    assert_close(derivatives_of_log_exp(GRAD_POINTS[point])["jacfwd"], np.eye(6), 1e-12)


@pytest.mark.parametrize("point", ["0", "rho_only", "1e-9", "pi-1e-4"])
def test_grad_of_log_exp_is_that_of_the_identity_away_from_pi(point):
    # Reverse mode: grad of sum(log(exp(x))) = J^T 1 = 1.
    assert_close(derivatives_of_log_exp(GRAD_POINTS[point])["grad"], np.ones(6), 1e-12)


# ---------------------------------------------------------------------------------------------
# jit, vmap, batch dimensions, dtypes
# ---------------------------------------------------------------------------------------------

BATCH_ANGLES = [0.0, 1e-9, 0.1, 0.5, 1.5, 3.0, PI - 1e-6]  # a batch mixing every branch


def _xi(i):
    rng = np.random.default_rng(i)
    u = rng.normal(size=3)
    return np.concatenate([rng.normal(size=3), u / np.linalg.norm(u) * BATCH_ANGLES[i % 7]])


def _T(i):
    xi = _xi(i)
    return pose(rodrigues_ref(xi[3:]), xi[:3])


# Each public function with a factory for its i-th argument tuple.
CASES = {
    "exp": (se3.exp, lambda i: (_xi(i),)),
    "log": (se3.log, lambda i: (_T(i),)),
    "inverse": (se3.inverse, lambda i: (_T(i),)),
    "adjoint": (se3.adjoint, lambda i: (_T(i),)),
    "from_rt": (se3.from_rt, lambda i: (_T(i)[:3, :3], _T(i)[:3, 3])),
    "to_rt": (se3.to_rt, lambda i: (_T(i),)),
    "compose": (se3.compose, lambda i: (_T(i), _T(i + 10))),
    "transform": (se3.transform, lambda i: (_T(i), _xi(i + 20)[:3])),
}
TABLE = FunctionTable(CASES)


def test_every_public_function_is_covered():
    assert set(CASES) == set(se3.__all__)


@pytest.mark.parametrize("name", CASES)
def test_jit_matches_eager(name):
    TABLE.assert_jit_matches_eager(name, len(BATCH_ANGLES), atol=1e-15)


@pytest.mark.parametrize("name", CASES)
def test_vmap_matches_per_item_loop(name):
    TABLE.assert_vmap_matches_loop(name, 7, atol=1e-14)


@pytest.mark.parametrize("name", CASES)
def test_accepts_leading_batch_dimensions(name):
    TABLE.assert_leading_batch_dims(name, (2, 3), atol=1e-14)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("name", CASES)
def test_output_dtype_follows_input_dtype(name, dtype):
    dtypes = TABLE.output_dtypes(name, dtype)
    assert dtypes and all(d == dtype for d in dtypes)


# ---------------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------------

T0 = np.eye(4)
BAD_SHAPES = [
    ("exp", (np.zeros(3),), "xi"),
    ("exp", (np.zeros((4, 4)),), "xi"),
    ("log", (np.eye(3),), "T"),
    ("log", (np.zeros(6),), "T"),
    ("inverse", (np.eye(3),), "T"),
    ("adjoint", (np.zeros((6, 6)),), "T"),
    ("to_rt", (np.zeros((3, 4)),), "T"),
    ("from_rt", (np.eye(4), np.zeros(3)), "C"),
    ("from_rt", (np.eye(3), np.zeros(4)), "t"),
    ("compose", (np.eye(3), T0), "T_ab"),
    ("compose", (T0, np.eye(3)), "T_bc"),
    ("transform", (np.eye(3), np.zeros(3)), "T"),
    ("transform", (T0, np.zeros(4)), "p"),
]


@pytest.mark.parametrize(
    ("name", "args", "arg"), BAD_SHAPES, ids=[f"{n}-{a}" for n, _, a in BAD_SHAPES]
)
def test_wrong_shape_raises_naming_the_argument(name, args, arg):
    with pytest.raises(ValueError, match=rf"^{arg} must have shape"):
        getattr(se3, name)(*args)


BAD_DTYPES = [
    ("exp", (np.zeros(6, np.int32),), "xi"),
    ("log", (np.eye(4, dtype=np.int64),), "T"),
    ("inverse", (np.eye(4, dtype=np.int32),), "T"),
    ("adjoint", (np.eye(4, dtype=np.int32),), "T"),
    ("to_rt", (np.eye(4, dtype=np.int32),), "T"),
    ("from_rt", (np.eye(3, dtype=np.int32), np.zeros(3)), "C"),
    ("from_rt", (np.eye(3), np.zeros(3, np.int32)), "t"),
    ("compose", (np.eye(4, dtype=np.int32), T0), "T_ab"),
    ("compose", (T0, np.eye(4, dtype=np.int32)), "T_bc"),
    ("transform", (T0, np.zeros(3, np.int32)), "p"),
    ("exp", (np.zeros(6, bool),), "xi"),
]


@pytest.mark.parametrize(
    ("name", "args", "arg"), BAD_DTYPES, ids=[f"{n}-{a}" for n, _, a in BAD_DTYPES]
)
def test_non_floating_dtype_raises_naming_the_argument(name, args, arg):
    with pytest.raises(ValueError, match=rf"^{arg} must be a floating-point array"):
        getattr(se3, name)(*args)


def test_wrong_shape_raises_under_jit_at_trace_time():
    with pytest.raises(ValueError, match=r"^T must have shape"):
        jax.jit(se3.log)(jnp.eye(3))
