"""Specification of jaxvs._backend: the unrolled small-matrix routines agree with NumPy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import random_spd
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxvs import _backend as la
from jaxvs import xla_options

SETTINGS = settings(max_examples=40, deadline=None)
DTYPES = [np.float32, np.float64]
# Relative tolerances per dtype for well-conditioned (cond <= 100) inputs.
RTOL = {np.float32: 2e-4, np.float64: 1e-11}

_cholesky = jax.jit(la.cholesky)
_tril_inverse = jax.jit(la.tril_inverse)
_spd_inverse = jax.jit(la.spd_inverse)
_logdet = jax.jit(la.logdet_spd)
_inv_logdet = jax.jit(la.spd_inverse_and_logdet)
_sandwich = jax.jit(la.sandwich)

sizes = st.sampled_from([1, 2, 3, 6])  # a few static shapes: each one is compiled once
seeds = st.integers(0, 2**32 - 1)
dtypes = st.sampled_from(DTYPES)


def _spd(seed, n, dtype, cond=100.0):
    return random_spd(np.random.default_rng(seed), n, cond=cond).astype(dtype)


@SETTINGS
@given(seed=seeds, n=sizes, dtype=dtypes)
def test_cholesky_equals_numpy_lower_factor(seed, n, dtype):
    A = _spd(seed, n, dtype)
    L = np.asarray(_cholesky(A))
    assert L.dtype == dtype
    np.testing.assert_allclose(
        L, np.linalg.cholesky(A.astype(np.float64)), rtol=RTOL[dtype], atol=RTOL[dtype]
    )
    assert np.all(np.triu(L, 1) == 0)


@SETTINGS
@given(seed=seeds, n=sizes, dtype=dtypes)
def test_tril_inverse_equals_numpy_inverse(seed, n, dtype):
    L = np.linalg.cholesky(_spd(seed, n, np.float64)).astype(dtype)
    Li = np.asarray(_tril_inverse(L))
    assert Li.dtype == dtype
    ref = np.linalg.inv(L.astype(np.float64))
    np.testing.assert_allclose(Li, ref, rtol=RTOL[dtype], atol=RTOL[dtype] * np.abs(ref).max())
    assert np.all(np.triu(Li, 1) == 0)


@SETTINGS
@given(seed=seeds, n=sizes, dtype=dtypes)
def test_spd_inverse_equals_numpy_inverse_and_is_symmetric(seed, n, dtype):
    A = _spd(seed, n, dtype)
    Ai = np.asarray(_spd_inverse(A))
    assert Ai.dtype == dtype
    ref = np.linalg.inv(A.astype(np.float64))
    np.testing.assert_allclose(Ai, ref, rtol=0, atol=10 * RTOL[dtype] * np.abs(ref).max())
    np.testing.assert_array_equal(Ai, Ai.T)


@SETTINGS
@given(seed=seeds, n=sizes, dtype=dtypes)
def test_logdet_spd_equals_numpy_slogdet(seed, n, dtype):
    A = _spd(seed, n, dtype) * 1e-3  # a scale far from 1, as velocity covariances are
    sign, ref = np.linalg.slogdet(A.astype(np.float64))
    assert sign > 0
    got = _logdet(A)
    assert got.dtype == dtype
    np.testing.assert_allclose(float(got), ref, rtol=RTOL[dtype], atol=n * RTOL[dtype])


@SETTINGS
@given(seed=seeds, n=sizes, dtype=dtypes)
def test_spd_inverse_and_logdet_agree_with_separate_routines(seed, n, dtype):
    A = _spd(seed, n, dtype)
    inv, logdet = _inv_logdet(A)
    np.testing.assert_allclose(np.asarray(inv), np.asarray(_spd_inverse(A)), rtol=RTOL[dtype])
    np.testing.assert_allclose(float(logdet), float(_logdet(A)), rtol=RTOL[dtype], atol=RTOL[dtype])


def test_routines_accept_leading_batch_dimensions():
    rng = np.random.default_rng(0)
    A = np.stack([random_spd(rng, 6) for _ in range(12)]).reshape(3, 4, 6, 6)
    np.testing.assert_allclose(
        np.asarray(la.cholesky(A)), np.linalg.cholesky(A), rtol=1e-11, atol=1e-12
    )
    np.testing.assert_allclose(
        np.asarray(la.spd_inverse(A)), np.linalg.inv(A), rtol=1e-9, atol=1e-9
    )
    np.testing.assert_allclose(
        np.asarray(la.logdet_spd(A)), np.linalg.slogdet(A)[1], rtol=1e-11, atol=1e-11
    )


def test_cholesky_of_a_non_positive_definite_matrix_is_not_finite():
    A = np.diag([1.0, -1.0, 2.0])
    assert not np.all(np.isfinite(np.asarray(la.cholesky(A))))
    assert not np.isfinite(float(la.logdet_spd(A)))


@pytest.mark.parametrize("dtype", DTYPES)
def test_matmul_matvec_sandwich_symmetrize_equal_numpy(dtype):
    rng = np.random.default_rng(1)
    a = rng.standard_normal((2, 6, 6)).astype(dtype)
    b = rng.standard_normal((2, 6, 4)).astype(dtype)
    x = rng.standard_normal((2, 6)).astype(dtype)
    p = np.stack([random_spd(rng, 6) for _ in range(2)]).astype(dtype)
    tol = RTOL[dtype] * 10
    np.testing.assert_allclose(np.asarray(la.matmul(a, b)), a @ b, rtol=tol, atol=tol)
    np.testing.assert_allclose(
        np.asarray(la.matvec(a, x)), (a @ x[..., None])[..., 0], rtol=tol, atol=tol
    )
    S = np.asarray(_sandwich(a, p))
    np.testing.assert_allclose(S, a @ p @ np.swapaxes(a, -1, -2), rtol=tol, atol=tol)
    np.testing.assert_array_equal(S, np.swapaxes(S, -1, -2))
    sym = np.asarray(la.symmetrize(a))
    np.testing.assert_array_equal(sym, np.swapaxes(sym, -1, -2))
    np.testing.assert_allclose(sym, 0.5 * (a + np.swapaxes(a, -1, -2)), rtol=tol)


@pytest.mark.parametrize("dtype", DTYPES)
def test_inv2_equals_numpy_inverse_and_determinant(dtype):
    rng = np.random.default_rng(2)
    a = rng.standard_normal((5, 2, 2)).astype(dtype) + 3 * np.eye(2, dtype=dtype)
    inv, det = la.inv2(a)
    assert inv.dtype == dtype and det.dtype == dtype
    np.testing.assert_allclose(
        np.asarray(inv), np.linalg.inv(a.astype(np.float64)), rtol=RTOL[dtype] * 10
    )
    np.testing.assert_allclose(
        np.asarray(det), np.linalg.det(a.astype(np.float64)), rtol=RTOL[dtype] * 10
    )


def test_spd_inverse_under_vmap_equals_per_matrix_calls():
    rng = np.random.default_rng(3)
    A = np.stack([random_spd(rng, 6) for _ in range(5)])
    batched = np.asarray(jax.jit(jax.vmap(la.spd_inverse))(A))
    looped = np.stack([np.asarray(la.spd_inverse(jnp.asarray(a))) for a in A])
    np.testing.assert_allclose(batched, looped, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("dtype", DTYPES)
def test_det3_equals_numpy_determinant(dtype):
    rng = np.random.default_rng(3)
    a = rng.standard_normal((7, 3, 3)).astype(dtype)
    d = la.det3(a)
    assert d.dtype == dtype and d.shape == (7,)
    np.testing.assert_allclose(
        np.asarray(d), np.linalg.det(a.astype(np.float64)), rtol=RTOL[dtype] * 10, atol=1e-6
    )


@pytest.mark.parametrize("dtype", DTYPES)
def test_materialize_returns_its_input_bit_for_bit_nan_and_inf_included(dtype):
    x = np.array([0.0, -0.0, 1.5, -3e-30, 7e30, np.inf, -np.inf, np.nan], dtype)
    y = np.asarray(jax.jit(la.materialize)(x))
    assert y.dtype == dtype
    np.testing.assert_array_equal(y.view(np.uint8), x.view(np.uint8))
    assert float(jax.grad(lambda a: la.materialize(a).sum())(dtype(2.0))) == 1.0


def _fusions_computing(hlo: str, opcode: str) -> list[str]:
    """The root lines of the fused computations of ``hlo`` that contain ``opcode``."""
    roots = []
    for block in hlo.split("\n\n"):
        if block.lstrip().startswith("%fused") and f" {opcode}(" in block:
            roots += [line for line in block.splitlines() if line.lstrip().startswith("ROOT")]
    return roots


def test_materialize_keeps_a_producer_chain_out_of_a_reducing_consumer():
    # Noise generation (log1p, then a long chain of cheap ops) feeding a 6x6 product: without
    # the materialisation XLA:CPU copies the chain after log1p into the product's reduction,
    # which recomputes it for each of the 36 outputs.
    W = jnp.asarray(np.random.default_rng(0).normal(size=(6, 6)), jnp.float32)

    def product(key, barrier):
        noise = jax.random.normal(key, (6, 6), jnp.float32)
        return la.matmul(W, barrier(noise))

    keys = jax.random.split(jax.random.PRNGKey(0), 64)

    def chain_roots(barrier):
        f = jax.jit(jax.vmap(lambda k: product(k, barrier)))
        hlo = f.lower(keys).compile(compiler_options=xla_options.compiler_options()).as_text()
        return _fusions_computing(hlo, "clamp") + _fusions_computing(hlo, "maximum")

    # erf_inv's clamp of its argument sits in the chain after log1p.
    assert any(" reduce(" in r for r in chain_roots(lambda x: x)), "premise: XLA fuses the chain"
    roots = chain_roots(la.materialize)
    assert roots and not any(" reduce(" in r for r in roots)


def _batched_spd(n, batch=5, seed=0):
    a = np.random.default_rng(seed).normal(size=(batch, n, n))
    return jnp.asarray(a @ np.swapaxes(a, -1, -2) + n * np.eye(n))


def test_one_matrix_at_a_time_eigh_and_svd_equal_the_batched_routines():
    a = _batched_spd(4)
    for mine, ref in [
        (la._eigh_each, jnp.linalg.eigh),
        (la._svd_each, jnp.linalg.svd),
        (la._svd_thin_each, lambda m: jnp.linalg.svd(m, full_matrices=False)),
    ]:
        for x, y in zip(jax.vmap(mine)(a), ref(a), strict=True):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)
    nested = jax.vmap(jax.vmap(la._eigh_each))(jnp.stack([a, 2 * a]))[0]
    np.testing.assert_allclose(np.asarray(nested[1]), 2 * np.asarray(jnp.linalg.eigh(a)[0]), 1e-5)


def test_one_matrix_at_a_time_makes_one_lapack_call_per_matrix_under_vmap():
    # A batched call splits its batch over XLA's CPU pool and waits: two at once (two devices)
    # can deadlock. Under vmap the one-at-a-time routines call LAPACK on (n, n) operands only.
    a = _batched_spd(3, batch=8)

    def lapack_result_shapes(f):
        hlo = jax.jit(jax.vmap(f)).lower(a).compile().as_text()
        return [ln.split("=")[1].split("custom-call")[0] for ln in hlo.splitlines()
                if "custom_call_target=\"lapack" in ln]  # fmt: skip

    assert all("[8," in s for s in lapack_result_shapes(jnp.linalg.eigh)), "premise: batched"
    shapes = lapack_result_shapes(la._eigh_each)
    assert shapes and not any("[8," in s for s in shapes)


def test_one_matrix_at_a_time_routines_have_the_derivatives_of_the_batched_ones():
    a = _batched_spd(3, batch=4)[:, :, :2]  # (4, 3, 2): a thin SVD
    for mine, ref in [
        (lambda m: la._svd_thin_each(m)[1].sum(), lambda m: jnp.linalg.svd(m, False)[1].sum()),
        (lambda m: la._eigh_each(m @ m.T)[0][-1], lambda m: jnp.linalg.eigh(m @ m.T)[0][-1]),
    ]:
        for d in (jax.grad, jax.jacfwd):
            np.testing.assert_allclose(
                np.asarray(jax.vmap(d(mine))(a)), np.asarray(jax.vmap(d(ref))(a)), 1e-5, 1e-6
            )


# --------------------------------------------------------------------------------------------
# by_batching: one problem gets elementwise kernels, a vmapped batch the reductions it had


def _reduces(f, *args):
    hlo = jax.jit(f).lower(*args).compile(compiler_options=xla_options.compiler_options())
    return hlo.as_text().count(" reduce(")


def _small_operands(dtype, seed=2):
    rng = np.random.default_rng(seed)
    return (
        rng.standard_normal((9, 2, 6)).astype(dtype),
        rng.standard_normal((6, 6)).astype(dtype),
        rng.standard_normal(6).astype(dtype),
    )


@pytest.mark.parametrize("dtype", DTYPES)
def test_one_problem_products_and_sums_equal_the_plain_operations(dtype):
    h, a, x = _small_operands(dtype)
    tol = RTOL[dtype] * 10
    np.testing.assert_allclose(np.asarray(jax.jit(la.matmul)(h, a)), h @ a, rtol=tol, atol=tol)
    np.testing.assert_allclose(np.asarray(jax.jit(la.matvec)(a, x)), a @ x, rtol=tol, atol=tol)
    for axis in (None, -1, 0, (1, 2), (0, 1)):
        got = jax.jit(lambda v, axis=axis: la.small_sum(v, axis))(h)
        assert got.dtype == dtype
        np.testing.assert_allclose(np.asarray(got), h.sum(axis), rtol=tol, atol=tol)
        np.testing.assert_array_equal(
            np.asarray(jax.jit(lambda v, axis=axis: la.small_all(v > 0, axis))(h)),
            np.all(h > 0, axis),
        )


def test_one_problem_products_and_sums_compile_without_reductions():
    h, a, x = _small_operands(np.float32)
    assert _reduces(la.matmul, h, a) == 0
    assert _reduces(la.matvec, a, x) == 0
    assert _reduces(lambda v: la.small_sum(v, (1, 2)), h) == 0
    assert _reduces(lambda v: la.small_all(v > 0, -1), h) == 0
    # The premise: the plain operations are reductions.
    assert _reduces(lambda u, v: la._matmul_sum(u, v), h, a) > 0


def test_under_vmap_products_and_sums_are_the_plain_programs_bit_for_bit():
    # What a batch of trials computes must not change with the one-problem kernels: vmap (and
    # vmap of a scan body, batched on its jaxpr) gets the plain broadcast-multiply-and-sum.
    rng = np.random.default_rng(3)
    hs = jnp.asarray(rng.standard_normal((64, 9, 2, 6)), jnp.float32)
    a = jnp.asarray(rng.standard_normal((6, 6)), jnp.float32)
    mine = jax.jit(jax.vmap(lambda h: la.small_sum(la.matmul(h, a), (0, 1))))(hs)
    plain = jax.jit(jax.vmap(lambda h: jnp.sum(la._matmul_sum(h, a), (0, 1))))(hs)
    np.testing.assert_array_equal(np.asarray(mine), np.asarray(plain))

    def scanned(step):
        def one(h):
            return jax.lax.scan(lambda c, _: (step(h, c), None), a, None, length=3)[0]

        return jax.vmap(one)

    squares = hs[:, :6, 0, :]  # (64, 6, 6)
    mine, plain = scanned(lambda h, c: la.matmul(h, c)), scanned(la._matmul_sum)
    np.testing.assert_array_equal(
        np.asarray(jax.jit(mine)(squares)), np.asarray(jax.jit(plain)(squares))
    )
    assert _reduces(mine, squares) > 0
    assert _reduces(jax.vmap(la.matmul), hs, jnp.broadcast_to(a, (64, 6, 6))) > 0
    # Any batch axis: the rule gets it first, as vmap gives it.
    moved = jax.vmap(la.matmul, in_axes=(2, None), out_axes=1)(jnp.moveaxis(hs, 0, 2), a)
    np.testing.assert_array_equal(
        np.asarray(jnp.moveaxis(moved, 1, 0)),
        np.asarray(jax.vmap(la._matmul_sum, (0, None))(hs, a)),
    )


@pytest.mark.parametrize("dtype", DTYPES)
def test_by_batching_routines_have_the_derivatives_of_the_plain_operations(dtype):
    h, a, x = (jnp.asarray(v) for v in _small_operands(dtype))
    tol = RTOL[dtype] * 10
    pairs = [
        (lambda m: la.matmul(h, m).sum(), lambda m: (h @ m).sum()),
        (lambda m: la.matvec(m, x) @ x, lambda m: (m @ x) @ x),
        (lambda m: la.small_sum(m * m, -1)[2], lambda m: jnp.sum(m * m, -1)[2]),
    ]
    for mine, ref in pairs:
        for d in (jax.grad, jax.jacfwd, jax.jacrev):
            np.testing.assert_allclose(
                np.asarray(jax.jit(d(mine))(a)), np.asarray(d(ref)(a)), rtol=tol, atol=tol
            )


def test_a_constant_operand_does_not_enter_the_derivative():
    # Symbolic zeros stay symbolic: differentiating m @ a in m only, where m holds an inf, the
    # constant a's zero tangent must not add m @ 0 (inf * 0 = NaN) to the derivative.
    m = jnp.array([[1.0, jnp.inf], [0.0, 1.0]])
    a = jnp.array([[2.0, 0.5], [1.0, 3.0]])
    ref = np.asarray(jax.jacfwd(lambda x: la._matmul_sum(x, a))(m))
    assert np.all(np.isfinite(ref)), "premise: the plain derivative is finite"
    for d in (jax.jacfwd, jax.jacrev):
        np.testing.assert_array_equal(np.asarray(d(lambda x: la.matmul(x, a))(m)), ref)


def test_small_sum_keeps_jnp_sums_dtypes_and_edge_cases():
    b = jnp.array([[True, False, True], [True, True, True]])
    assert la.small_sum(b).dtype == jnp.sum(b).dtype and int(la.small_sum(b)) == 5
    np.testing.assert_array_equal(np.asarray(la.small_sum(b, -1)), [2, 3])
    assert la.small_sum(jnp.zeros((0, 3)), 0).shape == (3,)
    assert bool(la.small_all(jnp.zeros((0,), bool)))
    long = jnp.arange(100.0)
    assert float(la.small_sum(long)) == 4950.0 and _reduces(la.small_sum, long) == 1


def test_small_argmax_is_jnp_argmax_first_maximum_and_nan_included():
    nan = np.nan
    x = jnp.array(
        [[1.0, 3.0, 3.0, 2.0], [4.0, 4.0, 4.0, 4.0], [1.0, nan, 5.0, nan], [nan, 9.0, 1.0, 2.0],
         [-np.inf, -np.inf, -1.0, -np.inf], [0.0, -0.0, 0.0, 0.0]]
    )  # fmt: skip
    rows = np.asarray(x)
    x = jnp.concatenate([x, jnp.asarray(np.random.default_rng(4).normal(size=(50, 4)))])
    got = jax.jit(la.small_argmax)(x)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(jnp.argmax(x, axis=-1)))
    assert got.dtype == jnp.argmax(x, axis=-1).dtype
    np.testing.assert_array_equal(np.asarray(got[: len(rows)]), [1, 0, 1, 0, 2, 0])
    assert _reduces(la.small_argmax, x) == 0
    batched = jax.vmap(la.small_argmax)(x)
    np.testing.assert_array_equal(np.asarray(batched), np.asarray(jnp.argmax(x, axis=-1)))
    assert _reduces(jax.vmap(la.small_argmax), x) > 0
