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

from drsmc_jax import scalarize


def spd_solve(A, b):
    """x with A x = b for a symmetric positive definite (n, n) `A` and (n,) `b`
    (n is static and small: the loops unroll at trace time). `A` and `b` may also be
    nested lists of scalars (no stack and slice in between)."""
    n = len(b)
    # divisions by the pivots as written: in the GPU kernel scalarize makes them products with
    # one rsqrt a pivot; here that rewrite cost XLA's CPU loop 30 % (BENCHMARKS.md)
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        s = A[j][j] - sum((L[j][k] * L[j][k] for k in range(j)), jnp.zeros_like(A[j][j]))
        L[j][j] = jnp.sqrt(s)
        for i in range(j + 1, n):
            s = A[i][j] - sum((L[i][k] * L[j][k] for k in range(j)), jnp.zeros_like(A[i][j]))
            L[i][j] = s / L[j][j]
    y = [None] * n
    for i in range(n):  # L y = b
        y[i] = (b[i] - sum((L[i][k] * y[k] for k in range(i)), jnp.zeros_like(b[i]))) / L[i][i]
    x = [None] * n
    for i in reversed(range(n)):  # L^T x = y
        x[i] = (y[i] - sum((L[k][i] * x[k] for k in range(i + 1, n)), jnp.zeros_like(b[i]))) / L[i][i]
    return jnp.stack(x)


def spd_solve_lists(A, b):
    return spd_solve(A, b)


_shared_solve = scalarize.shareable(spd_solve_lists)


def spd_solve_shareable(A, b):
    """spd_solve as one `scalarize.shareable` call on nested lists, so the fused kernel can
    run two solves of a step (DRSMC's b0u and the plant's acceleration) as one piece of code."""
    n = len(b)
    dt = jnp.result_type(*[A[i][j] for i in range(n) for j in range(i + 1)], *[b[i] for i in range(n)])
    return _shared_solve([[jnp.asarray(A[i][j], dt) for j in range(n)] for i in range(n)],
                         [jnp.asarray(b[i], dt) for i in range(n)])


def matvec(A, x):
    """A @ x for an (n, n) `A` given as an array or nested lists of scalars, as sums of
    products (a small dot is a kernel of its own; these fuse with their neighbours)."""
    n = len(x)
    return jnp.stack([sum((A[i][j] * x[j] for j in range(1, n)), A[i][0] * x[0]) for i in range(n)])


def expm(A, theta: float = 0.5, order: int = 12, max_squarings: int = 24):
    """Matrix exponential of a small (..., n, n) `A` by scaling and squaring a Taylor
    polynomial: only matrix products, no LAPACK call (the Pade form needs an LU
    solve, the custom call that hung on the CPU). A is scaled by 2^-s so that its
    1-norm is <= theta (truncation error <= theta^(order+1)/(order+1)! ~ 2e-14),
    then squared s times; s is data, the loop is a fixed `max_squarings` long with
    the surplus squarings masked, so it jits, vmaps and differentiates."""
    norm = jnp.max(jnp.sum(jnp.abs(A), axis=-2), axis=-1)  # 1-norm
    s = jnp.clip(jnp.ceil(jnp.log2(jnp.maximum(norm, 1e-300) / theta)), 0, max_squarings)
    As = A / (2.0 ** s)[..., None, None]
    eye = jnp.broadcast_to(jnp.eye(A.shape[-1], dtype=A.dtype), A.shape)
    T, term = eye, eye
    for k in range(1, order + 1):
        term = term @ As / k
        T = T + term
    for k in range(max_squarings):
        T = jnp.where((k < s)[..., None, None], T @ T, T)
    return T
