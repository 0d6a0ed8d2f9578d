"""Small dense solves written out in array ops.

`jnp.linalg.solve` on a 6x6 matrix is a LAPACK/cuSOLVER custom call: a
separate kernel per control step that XLA cannot fuse, and on the CPU (jaxlib
0.10) a batched call inside a long vmapped scan was seen to deadlock in its
thread pool. The mass matrix is symmetric positive definite, so an unrolled
Cholesky factorisation and two triangular substitutions (about n^3/6 scalar
operations, vectorised over any batch) do the same job in plain fused ops.
"""
from __future__ import annotations

import jax.numpy as jnp


def spd_solve(A, b):
    """x with A x = b for a symmetric positive definite (n, n) `A` and (n,) `b`
    (n is static and small: the loops unroll at trace time)."""
    n = A.shape[-1]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        s = A[j, j] - sum((L[j][k] * L[j][k] for k in range(j)), jnp.zeros_like(A[j, j]))
        L[j][j] = jnp.sqrt(s)
        for i in range(j + 1, n):
            s = A[i, j] - sum((L[i][k] * L[j][k] for k in range(j)), jnp.zeros_like(A[i, j]))
            L[i][j] = s / L[j][j]
    y = [None] * n
    for i in range(n):  # L y = b
        y[i] = (b[i] - sum((L[i][k] * y[k] for k in range(i)), jnp.zeros_like(b[i]))) / L[i][i]
    x = [None] * n
    for i in reversed(range(n)):  # L^T x = y
        x[i] = (y[i] - sum((L[k][i] * x[k] for k in range(i + 1, n)), jnp.zeros_like(b[i]))) / L[i][i]
    return jnp.stack(x)
