"""Small, gradient-safe 3-D maths shared by the kernels (one item; callers vmap).

Quaternions are (w, x, y, z) as in MuJoCo. Every function keeps the input dtype.
"""

from __future__ import annotations

import functools
from functools import partial

import jax
import jax.numpy as jnp

#: matmul at full float32 precision (the GPU's default is reduced; see DESIGN.md).
matmul = partial(jnp.matmul, precision=jax.lax.Precision.HIGHEST)


def eps(x) -> jnp.ndarray:
    """A dtype-dependent small number: sqrt of the machine epsilon of `x`'s dtype."""
    return jnp.sqrt(jnp.finfo(jnp.result_type(x, jnp.float32)).eps)


#: Longest axis that `axis_sum` and `axis_max` write out term by term.
SHORT_AXIS = 4


def _short_reduce(op, full, x, axis, keepdims):
    """``full(x, axis)``, or ``op`` folded over the axis's entries when it is short."""
    if x.shape[axis] > SHORT_AXIS:
        return full(x, axis=axis, keepdims=keepdims)
    terms = [jax.lax.index_in_dim(x, i, axis, keepdims) for i in range(x.shape[axis])]
    return functools.reduce(op, terms[1:], terms[0])


def axis_sum(x: jnp.ndarray, axis: int = -1, keepdims: bool = False) -> jnp.ndarray:
    """``jnp.sum`` over one axis, added up term by term when the axis is short (≤ 4).

    XLA's CPU backend hands a small reduction to a library call (YNNPACK) that costs several
    times the arithmetic and ends the surrounding loop fusion; written-out adds stay inside it.
    """
    return _short_reduce(jnp.add, jnp.sum, x, axis, keepdims)


def axis_max(x: jnp.ndarray, axis: int = -1, keepdims: bool = False) -> jnp.ndarray:
    """``jnp.max`` over one axis, term by term when the axis is short (see `axis_sum`)."""
    return _short_reduce(jnp.maximum, jnp.max, x, axis, keepdims)


def safe_norm(v: jnp.ndarray, axis: int = -1, keepdims: bool = False) -> jnp.ndarray:
    """Euclidean norm with a finite, zero gradient at zero (double where)."""
    sq = axis_sum(v * v, axis, keepdims)
    nonzero = sq > jnp.finfo(sq.dtype).tiny
    return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, sq, 1)), 0)


def normalize(v: jnp.ndarray, axis: int = -1) -> jnp.ndarray:
    """`v / |v|`, zero where `|v|` is zero. Shape: as `v`."""
    n = safe_norm(v, axis=axis)
    return v / jnp.expand_dims(jnp.where(n > 0, n, 1), axis)


def quat_to_mat(q: jnp.ndarray) -> jnp.ndarray:
    """Rotation matrix of a (not necessarily unit) quaternion (w, x, y, z). Shape: (3, 3)."""
    w, x, y, z = normalize(q)
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_mul(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """Hamilton product `a ⊗ b` (apply b, then a). Shape: (4,)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return jnp.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def axis_angle_quat(axis: jnp.ndarray, angle: jnp.ndarray) -> jnp.ndarray:
    """Quaternion of a rotation by `angle` about `axis` (normalised here). Shape: (4,)."""
    half = 0.5 * angle
    return jnp.concatenate([jnp.cos(half)[None], jnp.sin(half) * normalize(axis)])


def euler_xyz_to_mat(phi: jnp.ndarray) -> jnp.ndarray:
    """Rz(φ3) · Ry(φ2) · Rx(φ1): rotations about the fixed X, then Y, then Z axes. Shape: (3, 3)."""
    c, s = jnp.cos(phi), jnp.sin(phi)
    one, zero = jnp.ones_like(c[0]), jnp.zeros_like(c[0])
    rx = jnp.array([[one, zero, zero], [zero, c[0], -s[0]], [zero, s[0], c[0]]])
    ry = jnp.array([[c[1], zero, s[1]], [zero, one, zero], [-s[1], zero, c[1]]])
    rz = jnp.array([[c[2], -s[2], zero], [s[2], c[2], zero], [zero, zero, one]])
    return matmul(rz, matmul(ry, rx))
