"""Unrolled small dense linear algebra against numpy (float64), and its jaxpr has no custom call."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxgrasp import linalg

SIZES = (1, 3, 7)  # 7: the IK's KKT system
BATCH = 64


def _matrices(n, cond, seed):
    """``BATCH`` random n x n matrices ``U diag(s) V^T`` of condition number ``cond``, their
    ``|det| = prod(s)`` and right-hand sides. Shapes: (B, n, n), (), (B, n, 2)."""
    rng = np.random.default_rng(seed)
    u, _ = np.linalg.qr(rng.normal(size=(BATCH, n, n)))
    v, _ = np.linalg.qr(rng.normal(size=(BATCH, n, n)))
    s = np.logspace(0, -np.log10(cond), n) if n > 1 else np.ones(1)
    a = u * s[None, None, :] @ np.swapaxes(v, -1, -2)
    return a, np.prod(s), rng.normal(size=(BATCH, n, 2))


@jax.jit
@jax.vmap
def _solve_and_det(a, b):
    """Every entry point in one program (one compile per size)."""
    x, d = linalg.solve_and_det(a, b)
    return x, d, linalg.det(a), linalg.solve(a, b[:, 0])


@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("cond", [1e1, 1e10])
def test_solve_and_det_equal_numpy(n, cond):
    a, abs_det, b = _matrices(n, cond, seed=n)
    with jax.enable_x64(True):
        x, d, d_only, x1 = (np.asarray(v) for v in _solve_and_det(jnp.asarray(a), jnp.asarray(b)))
    # Backward stable: relative errors of x and det within a small multiple of cond * eps.
    bound = 20 * n * cond * np.finfo(np.float64).eps
    expected = np.linalg.solve(a, b)
    scale = np.abs(expected).max(axis=(1, 2), keepdims=True)
    np.testing.assert_array_less(np.abs(x - expected) / scale, bound)
    np.testing.assert_allclose(x1, x[:, :, 0], rtol=1e-13, atol=0)
    np.testing.assert_array_equal(np.sign(d), np.sign(np.linalg.det(a)))
    np.testing.assert_allclose(np.abs(d), abs_det, rtol=bound)
    np.testing.assert_allclose(d_only, d, rtol=1e-13, atol=0)


@jax.jit
def _special(a, b):
    """solve_and_det of each matrix, and the gradient of det + sum(solve) at the first."""
    scalar = lambda m: linalg.det(m) + jnp.sum(linalg.solve(m, b[0]))
    return jax.vmap(linalg.solve_and_det)(a, b), jax.grad(scalar)(a[0])


def test_partial_pivoting_singular_and_gradient():
    a = np.array([[[0.0, 1.0, 2.0], [1e-20, 3.0, 1.0], [4.0, 0.0, 1.0]],  # zero leading entry
                  [[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [1.0, 0.0, 1.0]],  # singular (round-off)
                  [[1.0, 0.0, 2.0], [3.0, 0.0, 4.0], [5.0, 0.0, 6.0]]])  # a zero pivot
    b = np.array([[1.0, 2.0, 3.0]] * 3)
    with jax.enable_x64(True):
        (x, d), grad = (jax.tree.map(np.asarray, v) for v in _special(a, b))
    np.testing.assert_allclose(x[0], np.linalg.solve(a[0], b[0]), rtol=1e-14)
    np.testing.assert_allclose(d[0], np.linalg.det(a[0]), rtol=1e-14)
    assert np.all(np.abs(d[1:]) < 1e-14) and np.all(np.isfinite(x))
    inv_t = np.linalg.inv(a[0]).T  # d det = det A^-T, d sum(A^-1 b) = -A^-T 1 x^T
    expected = np.linalg.det(a[0]) * inv_t - inv_t @ np.ones((3, 1)) @ x[0][None]
    np.testing.assert_allclose(grad, expected, rtol=1e-12)


def test_orthonormal_columns_is_thin_qr():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(BATCH, 9, 3)) * np.array([1.0, 1e-4, 1e3])
    a[:, :, 2] += 1e3 * a[:, :, 0]  # ill-conditioned columns
    with jax.enable_x64(True):
        q = np.asarray(jax.jit(jax.vmap(linalg.orthonormal_columns))(jnp.asarray(a)))
    q_np, r_np = np.linalg.qr(a)
    q_np = q_np * np.sign(np.diagonal(r_np, axis1=1, axis2=2))[:, None, :]  # R_kk > 0
    np.testing.assert_allclose(q, q_np, atol=1e-9)
    np.testing.assert_allclose(np.swapaxes(q, 1, 2) @ q, np.broadcast_to(np.eye(3), (BATCH, 3, 3)),
                               atol=1e-12)


def test_no_custom_calls_and_bad_shapes():
    a, b = jnp.eye(3), jnp.ones((3, 2))
    hlo = jax.jit(jax.vmap(linalg.solve_and_det)).lower(a[None], b[None]).as_text()
    hlo += jax.jit(linalg.orthonormal_columns).lower(jnp.ones((9, 3))).as_text()
    assert "custom_call" not in hlo
    for bad in (jnp.ones((3, 4)), jnp.ones((linalg.MAX_N + 1,) * 2), jnp.ones(3)):
        with pytest.raises(ValueError):
            linalg.det(bad)
    with pytest.raises(ValueError):
        linalg.solve(jnp.eye(3), jnp.ones(4))
