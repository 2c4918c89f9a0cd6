"""Small dense linear algebra in plain jnp: no LAPACK / cuSolver custom calls.

`jnp.linalg.solve`, ``det``, ``cholesky`` and ``solve_triangular`` lower to batched LAPACK
(CPU) or cuSolver (GPU) kernels. For the evaluator's 3×3 to 7×7 systems those are slow (one
library call per batch; the GPU's batched solvers are built for large matrices), and on the CPU
the LAPACK FFI kernels' thread pool (``ParallelBatchMap``) can wedge inside a vmapped jit
(jax 0.10). These routines are unrolled over the static size instead, for one matrix (vmap
for a batch), in the input's dtype, differentiable by ordinary autodiff.

Scalar form: a matrix is a list of rows of 0-d arrays, so that a batch is elementwise work
on (B,) arrays (no small reductions, which XLA's CPU backend hands to a library), and each
elimination step is one `fused` loop (the CPU backend would otherwise recompute every step
for every output entry).
"""

from __future__ import annotations

import functools
import operator

import jax
import jax.numpy as jnp

from jaxgrasp.hand import fused, reciprocal

MAX_N = 8
"""Largest size unrolled (the work and the program grow as n³)."""


def _entries(a: jax.Array) -> list[list[jax.Array]]:
    return [[a[i, j] for j in range(a.shape[1])] for i in range(a.shape[0])]


def _square(a: jax.Array) -> int:
    if a.ndim != 2 or a.shape[0] != a.shape[1] or not 1 <= a.shape[0] <= MAX_N:
        raise ValueError(f"expected one square matrix of size 1..{MAX_N}, got shape {a.shape}")
    return a.shape[0]


def _inverse(x: jax.Array) -> jax.Array:
    """``1 / x`` from multiplies (`reciprocal`), 0 where ``x == 0``; finite derivative."""
    zero = x == 0
    magnitude = reciprocal(jnp.maximum(jnp.abs(jnp.where(zero, 1, x)), jnp.finfo(x.dtype).tiny))
    return jnp.where(zero, 0, jnp.where(x < 0, -magnitude, magnitude))


def _eliminate(m: list[list[jax.Array]], n: int):
    """Gaussian elimination with partial pivoting on the first ``n`` columns of ``m``.

    ``m``: n rows of n + k entries, the augmented matrix ``[a | b]``. Returns the rows of
    ``[U | L⁻¹ P b]`` (entries below the diagonal are stale, never read), the reciprocals of
    the pivots ``U_kk`` (0 for a zero pivot, which then eliminates nothing: a singular matrix
    gives finite rows) and ``det(a)``.
    """
    m = [list(row) for row in m]
    sign = jnp.ones_like(m[0][0])
    pivots = []
    for k in range(n):
        for i in range(k + 1, n):  # the largest |entry| of column k moves up to row k
            swap = jnp.abs(m[i][k]) > jnp.abs(m[k][k])
            for j in range(k, len(m[k])):
                m[k][j], m[i][j] = (jnp.where(swap, m[i][j], m[k][j]),
                                    jnp.where(swap, m[k][j], m[i][j]))
            sign = jnp.where(swap, -sign, sign)
        inverse = _inverse(m[k][k])
        for i in range(k + 1, n):
            factor = m[i][k] * inverse
            for j in range(k + 1, len(m[k])):
                m[i][j] = m[i][j] - factor * m[k][j]
        active, sign = fused(([row[k:] for row in m[k:]], sign))  # the rows still in play
        m[k:] = [row[:k] + tail for row, tail in zip(m[k:], active, strict=True)]
        pivots.append(m[k][k])
    determinant = functools.reduce(operator.mul, pivots, sign)
    return m, [_inverse(p) for p in pivots], determinant


def solve_and_det(a: jax.Array, b: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``x = a⁻¹ b`` and ``det(a)`` from one LU factorisation with partial pivoting.

    For singular ``a`` the determinant is 0 (or round-off) and ``x`` is meaningless: test the
    determinant, and solve a substitute matrix instead where a derivative must stay finite.

    Shapes: a (n, n), b (n,) or (n, k) → x like b, det ().
    """
    n = _square(a)
    b2 = b[:, None] if b.ndim == 1 else b
    if b2.ndim != 2 or b2.shape[0] != n:
        raise ValueError(f"right-hand side of shape {b.shape} for a {n}x{n} matrix")
    rows = [r + rhs for r, rhs in zip(_entries(a), _entries(b2.astype(a.dtype)), strict=True)]
    m, inverses, determinant = _eliminate(rows, n)
    x = [None] * n
    for k in reversed(range(n)):  # back substitution
        x[k] = [
            (m[k][n + c] - sum(m[k][j] * x[j][c] for j in range(k + 1, n))) * inverses[k]
            for c in range(b2.shape[1])
        ]
    x, determinant = fused((x, determinant))
    x = jnp.stack([jnp.stack(row) for row in x])
    return (x[:, 0] if b.ndim == 1 else x), determinant


def solve(a: jax.Array, b: jax.Array) -> jax.Array:
    """``a⁻¹ b`` by Gaussian elimination with partial pivoting.

    Shapes: a (n, n), b (n,) or (n, k) → like b.
    """
    return solve_and_det(a, b)[0]


def det(a: jax.Array) -> jax.Array:
    """Determinant from the same elimination as `solve`. Shapes: a (n, n) → ()."""
    n = _square(a)
    return _eliminate(_entries(a), n)[2]


def orthonormal_columns(a: jax.Array) -> jax.Array:
    """``Q`` of the thin QR factorisation ``a = Q R`` (``R_kk > 0``), modified Gram-Schmidt.

    Equal to ``a L⁻ᵀ`` for the Cholesky factor ``L`` of ``aᵀ a``, without squaring the
    condition number. Columns must be independent (an exactly dependent one comes out as 0).

    Shapes: a (m, n), n <= m → (m, n).
    """
    if a.ndim != 2 or not 1 <= a.shape[1] <= min(a.shape[0], MAX_N):
        raise ValueError(f"expected an m x n matrix with 1 <= n <= min(m, {MAX_N}), got {a.shape}")
    tiny = jnp.finfo(a.dtype).tiny
    columns = [list(c) for c in zip(*_entries(a), strict=True)]
    dot = lambda u, v: sum(x * y for x, y in zip(u, v, strict=True))
    for k, column in enumerate(columns):
        square = dot(column, column)
        scale = jnp.where(square > tiny, jax.lax.rsqrt(jnp.maximum(square, tiny)), 0)
        q = columns[k] = [x * scale for x in column]
        for j in range(k + 1, len(columns)):
            projection = dot(q, columns[j])
            columns[j] = [x - projection * y for x, y in zip(columns[j], q, strict=True)]
    return jnp.stack([jnp.stack(c) for c in columns], axis=1)
