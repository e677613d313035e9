"""Small fixed-size linear algebra, unrolled for the CPU.

Under ``jax.vmap`` on the CPU, ``jnp.linalg.cholesky`` and batched ``@`` on 6x6 matrices go
through one library call per matrix; the versions below are written as elementwise arithmetic on
scalars (unrolled at trace time), which XLA fuses into one vectorised loop over the batch. On the
2-core reference machine this is about 7x faster for a 6x6 product and 5x for a Cholesky factor
(see BENCHMARKS.md). All functions accept leading batch dimensions.
"""

from __future__ import annotations

import jax.numpy as jnp


def matmul(a, b):
    """``a @ b`` for small matrices, as a broadcast multiply and sum (fuses under vmap)."""
    return (a[..., :, :, None] * b[..., None, :, :]).sum(-2)


def matvec(a, x):
    """``a @ x`` for a small matrix ``a`` (..., m, n) and vector ``x`` (..., n)."""
    return (a * x[..., None, :]).sum(-1)


def sandwich(a, p):
    """``a @ p @ a.T``, symmetrised."""
    s = matmul(matmul(a, p), jnp.swapaxes(a, -1, -2))
    return 0.5 * (s + jnp.swapaxes(s, -1, -2))


def symmetrize(p):
    return 0.5 * (p + jnp.swapaxes(p, -1, -2))


def _stack(rows):
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def cholesky(a):
    """Lower Cholesky factor of an SPD matrix (..., n, n), unrolled.

    A matrix that is not positive definite gives NaN entries (as ``jnp.linalg.cholesky``);
    callers that must not produce NaN test ``jnp.isfinite`` on the diagonal.
    """
    n = a.shape[-1]
    low = [[None] * n for _ in range(n)]
    for j in range(n):
        s = a[..., j, j]
        for k in range(j):
            s = s - low[j][k] * low[j][k]
        d = jnp.sqrt(s)
        low[j][j] = d
        inv_d = 1.0 / d
        for i in range(j + 1, n):
            s = a[..., i, j]
            for k in range(j):
                s = s - low[i][k] * low[j][k]
            low[i][j] = s * inv_d
    zero = jnp.zeros_like(a[..., 0, 0])
    return _stack([[low[i][j] if j <= i else zero for j in range(n)] for i in range(n)])


def tril_inverse(low):
    """Inverse of a lower-triangular matrix (..., n, n) by forward substitution, unrolled."""
    n = low.shape[-1]
    inv = [[None] * n for _ in range(n)]
    for i in range(n):
        inv[i][i] = 1.0 / low[..., i, i]
    for j in range(n):
        for i in range(j + 1, n):
            s = low[..., i, j] * inv[j][j]
            for k in range(j + 1, i):
                s = s + low[..., i, k] * inv[k][j]
            inv[i][j] = -s * inv[i][i]
    zero = jnp.zeros_like(low[..., 0, 0])
    return _stack([[inv[i][j] if j <= i else zero for j in range(n)] for i in range(n)])


def spd_inverse(a):
    """Inverse of an SPD matrix through its Cholesky factor: ``L^-T L^-1``, symmetric by build."""
    li = tril_inverse(cholesky(a))
    return matmul(jnp.swapaxes(li, -1, -2), li)


def spd_inverse_and_logdet(a):
    """``(inv(a), log det a)`` for SPD ``a`` from one Cholesky factorisation."""
    low = cholesky(a)
    li = tril_inverse(low)
    logdet = 2.0 * jnp.log(jnp.diagonal(low, axis1=-2, axis2=-1)).sum(-1)
    return matmul(jnp.swapaxes(li, -1, -2), li), logdet


def logdet_spd(a):
    """``log det a`` of an SPD matrix from its Cholesky factor (NaN if not positive definite)."""
    low = cholesky(a)
    return 2.0 * jnp.log(jnp.diagonal(low, axis1=-2, axis2=-1)).sum(-1)


def inv2(a):
    """Closed-form inverse of 2x2 matrices (..., 2, 2) and their determinants."""
    a00, a01, a10, a11 = a[..., 0, 0], a[..., 0, 1], a[..., 1, 0], a[..., 1, 1]
    det = a00 * a11 - a01 * a10
    inv = _stack([[a11, -a01], [-a10, a00]]) / det[..., None, None]
    return inv, det
