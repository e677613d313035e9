"""The backend's workarounds, fenced: the one private module through which the math of every
layer calls what XLA needs said differently (``from jaxvs import _backend as xb``).

- :func:`full_precision`: float32 matrix products at full precision on every backend (a GPU's
  default is TF32), applied as a decorator to each numeric module's public functions.
- Small fixed-size linear algebra unrolled for the CPU. Under ``jax.vmap`` on the CPU,
  ``jnp.linalg.cholesky`` and batched ``@`` on 6x6 matrices go through one library call per
  matrix; the versions below are written as elementwise arithmetic on scalars (unrolled at trace
  time), which XLA fuses into one vectorised loop over the batch (about 7x faster for a 6x6
  product and 5x for a Cholesky factor on a 2-core CPU; BENCHMARKS.md). All accept leading batch
  dimensions.
- :func:`by_batching`: one problem at a time (a robot's loop, ``jaxvs serve``) is a different
  machine: there XLA:CPU's price per kernel is what counts, above all the price of a reduction.
  :func:`matmul`, :func:`matvec`, :func:`small_sum`, :func:`small_all` and
  :func:`small_argmax` therefore compile to elementwise kernels on one problem and to the plain
  reductions under ``vmap``, where a batch of trials computes bit for bit what it did before.
- :func:`after` and :func:`materialize`: data dependencies and buffers that keep XLA:CPU from
  deadlocking its thread pool or recomputing a producer in every consumer.
- :func:`eigh`, :func:`svd`: LAPACK one matrix at a time where several CPU devices would
  otherwise run them concurrently.

Plain ``@`` stays where a product is not on a hot path of one problem (host-side code, one-off
set-up, products under ``vmap`` only); :func:`matmul` where a step of the loop computes it.
"""

from __future__ import annotations

import functools
import math
import operator

import jax
import jax.numpy as jnp

from jaxvs.xla_options import full_precision  # noqa: F401  (re-exported: the math calls xb.full_precision)


def after(x, dep):
    """``x`` unchanged, but computed from ``dep`` (a finite array): a data dependency.

    Closed-form PnP starts call LAPACK (eigh, SVD) on the CPU. Run concurrently under ``vmap``,
    two such calls can deadlock XLA's CPU thread pool: each splits its batch over the pool and
    blocks until the pieces are done, while the pool's threads are the ones blocking (seen with
    1024 trials on a 2-core machine). XLA's thunk runtime orders work by data only
    (``lax.optimization_barrier`` does not survive to it), so a later call is made to read an
    earlier one's result. ``0 * dep`` is not folded away for floating point.
    """
    return x + jnp.zeros_like(x) * jnp.sum(dep)


def materialize(x):
    """``x``, bit for bit (NaN and inf included), computed once into a buffer of its own.

    XLA:CPU copies cheap elementwise producers into every consumer fusion, also into consumers
    that read each element many times (reductions, the small products above). A chain such as
    random-noise generation feeding a ``(N, 2) -> (6,)`` reduction is then recomputed for each
    output entry. A floating-point divide is one of the ops XLA does not duplicate into such
    consumers, so ``x / (x == x)`` (1 where ``x`` is a number, 0 where it is NaN, which stays
    NaN) ends the chain here. Divisors of the same shape as ``x`` also escape XLA's rewrite of
    ``x / broadcast(c)`` into a multiply.
    """
    return x / (x == x).astype(x.dtype)


def by_batching(single, batched):
    """One function, computed by ``single`` on one problem and by ``batched`` under ``vmap``.

    Both must compute the same mathematical function of the same arguments (arrays); they differ
    in the kernels XLA:CPU makes of them. A call on one problem pays a fixed price per kernel,
    and more for a kernel holding a reduction: on every call, XLA:CPU's PjRt client (jaxlib
    0.10.2) heap-allocates and frees a descriptor for each thread-local buffer of the program,
    and each scalar of each reduction's combiner is one; glibc serves those aligned allocations
    slowly. A reduction costs about 0.4 us a call on the 2-core reference machine, an elementwise
    kernel about 0.05 us (BENCHMARKS.md, "One perception-control step"). Under ``vmap`` over
    thousands of trials the price per call does not count and the work per trial does, which
    the plain reductions do best.

    Under ``vmap`` (also of a ``lax.scan`` body, whose batching happens on its jaxpr) the result
    is exactly ``vmap(batched)``. Derivatives are always ``batched``'s (``jax.jvp``, symbolic
    zeros kept symbolic), so ``jax.grad``, ``jax.jacfwd`` and ``jax.jacrev`` see plain JAX
    operations.
    """
    f = jax.custom_batching.custom_vmap(single)

    @f.def_vmap
    def _rule(axis_size, in_batched, *args):
        del axis_size
        out = jax.vmap(batched, in_axes=tuple(0 if b else None for b in in_batched))(*args)
        return out, jax.tree.map(lambda _: True, out)

    return functools.wraps(single)(_derivatives_of(f, batched))


def _derivatives_of(f, plain):
    """``f`` (a ``custom_vmap``, which has no differentiation rule of its own) with the
    derivatives of ``plain``, a function of the same value: ``jax.jvp(plain)``, zero tangents kept
    symbolic (a constant operand's zero tangent never meets an inf of the other as ``inf * 0``)."""
    g = jax.custom_jvp(lambda *args: f(*args))

    def _jvp(primals, tangents):
        live = [not isinstance(t, jax.custom_derivatives.SymbolicZero) for t in tangents]

        def of_live(*xs):
            it = iter(xs)
            return plain(*(next(it) if lv else p for p, lv in zip(primals, live, strict=True)))

        return jax.jvp(
            of_live,
            tuple(p for p, lv in zip(primals, live, strict=True) if lv),
            tuple(t for t, lv in zip(tangents, live, strict=True) if lv),
        )

    g.defjvp(_jvp, symbolic_zeros=True)
    return g


def _matmul_sum(a, b):
    return (a[..., :, :, None] * b[..., None, :, :]).sum(-2)


def _matmul_outer(a, b):
    # sum over j of the outer product of a's column j and b's row j: elementwise, no reduction;
    # materialised, as a reduction's output is, so that consumers do not recompute it.
    terms = [a[..., :, j, None] * b[..., None, j, :] for j in range(a.shape[-1])]
    return materialize(functools.reduce(operator.add, terms))


def _matvec_sum(a, x):
    return (a * x[..., None, :]).sum(-1)


def _matvec_outer(a, x):
    return materialize(
        functools.reduce(operator.add, [a[..., :, j] * x[..., j, None] for j in range(a.shape[-1])])
    )


_matmul = by_batching(_matmul_outer, _matmul_sum)
_matvec = by_batching(_matvec_outer, _matvec_sum)


_MAX_UNROLLED = 64  # terms; a longer reduction stays a reduction on one problem too


def _axes(ndim: int, axis) -> tuple[int, ...]:
    axis = tuple(range(ndim)) if axis is None else (axis,) if isinstance(axis, int) else axis
    return tuple(a % ndim for a in axis)  # in the caller's order, as jnp.sum gets them


def _unrolled(op, x, axes):
    """``x`` reduced over ``axes`` by ``op`` term by term, in index order (elementwise)."""
    x = jnp.moveaxis(x, axes, tuple(range(x.ndim - len(axes), x.ndim)))
    x = x.reshape(x.shape[: x.ndim - len(axes)] + (-1,))
    return functools.reduce(op, [x[..., i] for i in range(x.shape[-1])])


@functools.cache
def _reduction(kind: str, axes: tuple[int, ...]):
    plain = functools.partial(jnp.sum if kind == "sum" else jnp.all, axis=axes)

    def single(x):
        n = math.prod(x.shape[a] for a in axes)
        if n == 0 or n > _MAX_UNROLLED:
            return plain(x)
        if kind == "sum":
            total = _unrolled(operator.add, x.astype(jax.eval_shape(plain, x).dtype), axes)
            # Computed once, as a reduction's output is: XLA would otherwise copy the adds into
            # each consumer, where LLVM may contract them into FMAs differently, and a predicate
            # such as so3's small-angle test could then differ between two consumers.
            return materialize(total) if jnp.issubdtype(total.dtype, jnp.inexact) else total
        return _unrolled(operator.and_, x.astype(bool), axes)

    return by_batching(single, plain)


def _argmax_single(x):
    # The first maximum, NaN counting as the largest (jnp.argmax's rule), by comparisons.
    dtype = jax.eval_shape(lambda v: jnp.argmax(v, axis=-1), x).dtype
    if jnp.issubdtype(x.dtype, jnp.inexact):
        x = materialize(x)  # every consumer of the index compares the same values
    best, idx = x[..., 0], jnp.zeros(x.shape[:-1], dtype)
    for i in range(1, x.shape[-1]):
        v = x[..., i]
        better = (v > best) | (jnp.isnan(v) & ~jnp.isnan(best))
        best, idx = jnp.where(better, v, best), jnp.where(better, jnp.asarray(i, dtype), idx)
    return idx


_argmax = by_batching(_argmax_single, lambda x: jnp.argmax(x, axis=-1))


def small_argmax(x):
    """``jnp.argmax(x, axis=-1)`` over a short last axis; on one problem by comparisons instead
    of a reduction (see :func:`by_batching`)."""
    return _argmax(jnp.asarray(x))


def small_sum(x, axis=None):
    """``jnp.sum(x, axis)`` (``axis`` an int, a tuple or None); on one problem, for up to 64
    terms, as a chain of adds in index order instead of a reduction (see :func:`by_batching`)."""
    x = jnp.asarray(x)
    return _reduction("sum", _axes(x.ndim, axis))(x)


def small_all(x, axis=None):
    """``jnp.all(x, axis)``; on one problem a chain of ``&`` as :func:`small_sum`."""
    x = jnp.asarray(x)
    return _reduction("all", _axes(x.ndim, axis))(x)


def matmul(a, b):
    """``a @ b`` for small matrices (..., n, k) and (..., k, m), broadcasting leading axes.

    Under ``vmap``: a broadcast multiply and sum, which XLA fuses into one loop over the batch.
    On one problem: a sum of ``k`` outer products, elementwise (see :func:`by_batching`).
    """
    return _matmul(a, b)


def matvec(a, x):
    """``a @ x`` for a small matrix ``a`` (..., m, n) and vector ``x`` (..., n); as
    :func:`matmul`, a sum of ``n`` columns on one problem."""
    return _matvec(a, x)


def sandwich(a, p):
    """``a @ p @ a.T``, symmetrised."""
    s = matmul(matmul(a, p), jnp.swapaxes(a, -1, -2))
    return 0.5 * (s + jnp.swapaxes(s, -1, -2))


def symmetrize(p):
    return 0.5 * (p + jnp.swapaxes(p, -1, -2))


def cholesky(a):
    """Lower Cholesky factor of an SPD matrix (..., n, n), column by column, unrolled.

    A matrix that is not positive definite gives NaN entries (as ``jnp.linalg.cholesky``);
    callers that must not produce NaN test ``jnp.isfinite`` on the diagonal.
    """
    n = a.shape[-1]
    below = jnp.arange(n)
    cols = []
    for j in range(n):
        v = a[..., :, j]
        for k in range(j):
            v = v - cols[k] * cols[k][..., j : j + 1]
        d = jnp.sqrt(v[..., j : j + 1])
        cols.append(jnp.where(below >= j, v / d, 0.0))
    return materialize(jnp.stack(cols, axis=-1))


def tril_inverse(low):
    """Inverse of a lower-triangular matrix (..., n, n) by forward substitution, row by row."""
    n = low.shape[-1]
    eye = jnp.eye(n, dtype=low.dtype)
    rows = []
    for i in range(n):
        r = jnp.broadcast_to(eye[i], low.shape[:-1])
        for k in range(i):
            r = r - low[..., i, k : k + 1] * rows[k]
        rows.append(r / low[..., i, i : i + 1])
    return materialize(jnp.stack(rows, axis=-2))


def spd_inverse(a):
    """Inverse of an SPD matrix through its Cholesky factor: ``L^-T L^-1``, symmetric by build."""
    li = tril_inverse(cholesky(a))
    return matmul(jnp.swapaxes(li, -1, -2), li)


def spd_inverse_and_logdet(a):
    """``(inv(a), log det a)`` for SPD ``a`` from one Cholesky factorisation."""
    low = cholesky(a)
    li = tril_inverse(low)
    logdet = 2.0 * small_sum(jnp.log(jnp.diagonal(low, axis1=-2, axis2=-1)), -1)
    return matmul(jnp.swapaxes(li, -1, -2), li), logdet


def logdet_spd(a):
    """``log det a`` of an SPD matrix from its Cholesky factor (NaN if not positive definite)."""
    low = cholesky(a)
    return 2.0 * small_sum(jnp.log(jnp.diagonal(low, axis1=-2, axis2=-1)), -1)


def det3(a):
    """Determinant of 3x3 matrices (..., 3, 3), closed form (no LAPACK call)."""
    return (
        a[..., 0, 0] * (a[..., 1, 1] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 1])
        - a[..., 0, 1] * (a[..., 1, 0] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 0])
        + a[..., 0, 2] * (a[..., 1, 0] * a[..., 2, 1] - a[..., 1, 1] * a[..., 2, 0])
    )


def is_covariance2(q, rtol: float = 1e-5):
    """(...,) bool: each 2x2 ``q`` (..., 2, 2) is a covariance: finite, symmetric (``|q_01 -
    q_10| <= rtol (|q_00| + |q_11|)``, rounding allowed) and positive definite (``q_00 > 0``,
    ``det q > 0``)."""
    q00, q01, q10, q11 = q[..., 0, 0], q[..., 0, 1], q[..., 1, 0], q[..., 1, 1]
    finite = small_all(jnp.isfinite(q), (-1, -2))
    symmetric = jnp.abs(q01 - q10) <= rtol * (jnp.abs(q00) + jnp.abs(q11))
    return finite & symmetric & (q00 > 0) & (q00 * q11 - q01 * q10 > 0)


def inv2(a):
    """Closed-form inverse of 2x2 matrices (..., 2, 2) and their determinants."""
    a00, a01, a10, a11 = a[..., 0, 0], a[..., 0, 1], a[..., 1, 0], a[..., 1, 1]
    det = a00 * a11 - a01 * a10
    inv = (
        jnp.stack([jnp.stack([a11, -a01], axis=-1), jnp.stack([-a10, a00], axis=-1)], axis=-2)
        / det[..., None, None]
    )
    return inv, det


# --------------------------------------------------------------------------------------------
# LAPACK routines that stay safe on several CPU devices


def _one_matrix_at_a_time(fn):
    """``fn`` whose ``vmap`` is a ``lax.map`` over the batch: one LAPACK call per matrix.

    A batched LAPACK call on the CPU splits its batch over XLA's shared thread pool and blocks
    until the pieces are done; two such calls at once (two CPU devices each running its partition
    of a sharded batch) can take every pool thread and wait on each other forever. One matrix per
    call never splits, so it cannot. Derivatives are ``fn``'s own, batched as usual (jaxvs
    differentiates neither PnP's closed-form starts nor IBVS's pseudo-inverse).
    """
    f = jax.custom_batching.custom_vmap(fn)

    @f.def_vmap
    def _rule(axis_size, in_batched, *args):
        args = tuple(
            a if b else jnp.broadcast_to(a, (axis_size, *a.shape))
            for a, b in zip(args, in_batched, strict=True)
        )
        out = jax.lax.map(lambda xs: f(*xs), args)
        return out, jax.tree.map(lambda _: True, out)

    return _derivatives_of(f, fn)  # fn's derivatives, batched as usual


def _several_cpu_devices() -> bool:
    return jax.default_backend() == "cpu" and jax.local_device_count() > 1


_eigh_each = _one_matrix_at_a_time(lambda a: jnp.linalg.eigh(a))
_svd_each = _one_matrix_at_a_time(lambda a: jnp.linalg.svd(a))
_svd_thin_each = _one_matrix_at_a_time(lambda a: jnp.linalg.svd(a, full_matrices=False))


def eigh(a):
    """``jnp.linalg.eigh(a)``; under ``vmap`` on several CPU devices, one matrix per LAPACK call
    (see :func:`_one_matrix_at_a_time`), batched otherwise (faster on one device)."""
    return _eigh_each(a) if _several_cpu_devices() else jnp.linalg.eigh(a)


def svd(a, full_matrices: bool = True):
    """``jnp.linalg.svd(a, full_matrices)``, on several CPU devices as :func:`eigh`."""
    if not _several_cpu_devices():
        return jnp.linalg.svd(a, full_matrices=full_matrices)
    return (_svd_each if full_matrices else _svd_thin_each)(a)
