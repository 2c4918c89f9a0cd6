"""Force closure of three hard contacts with Coulomb friction (Li, Liu & Cai 2003).

What is implemented, exactly
----------------------------
Three point contacts with friction at non-collinear points ``p_i`` with inward unit normals
``n_i`` and friction coefficient ``mu`` (cone half-angle ``theta = atan(mu)``).

1. The grasp matrix ``G`` (6 x 9) of three non-collinear contacts has rank 6, so the grasp is
   force-closure iff some internal force (``G f = 0``) lies strictly inside every friction cone
   (Salisbury & Roth; Murray, Li & Sastry Prop. 5.2). The null space of ``G`` is spanned by the
   three *edge tensions*: a squeeze ``t_ij`` along the edge ``p_i p_j`` (``internal_force_basis``).
   Every internal force therefore lies in the plane of the contacts, which is the reduction of
   Li, Liu & Cai (T-RA 2003): the 3-D grasp is force-closure iff the contact plane cuts every
   friction cone (the angle ``gamma_i`` between ``n_i`` and the plane is below ``theta``) and
   the planar grasp made of the cones' sections is force-closure. The section of cone ``i`` is
   the 2-D wedge about the in-plane projection of ``n_i`` with half-angle ``beta_i``,
   ``cos(theta) = cos(gamma_i) cos(beta_i)`` (``friction_wedges``).
2. The planar test. Li, Jin & Liu (ICRA 2003) state it with the point where the three lines of
   action meet; that point may lie outside the contact triangle (two forces toward it, one away)
   or at infinity (parallel forces), cases a test restricted to the triangle's interior misses.
   We test the equivalent, exhaustive form: the edge tensions ``s`` (3,) that put each ``f_i``
   strictly inside its wedge form a polyhedral cone ``{s : R s > 0}`` cut out by 6 half-spaces
   (two edges per wedge), and the grasp is force-closure iff that cone has an interior.
3. The margin is the smaller of two sines, in [-1, 1], positive iff force-closure: the planar
   one, the largest ``min_k r_k . s`` over unit ``s`` (``r_k`` the unit rows of ``R``), i.e. the
   sine of the angular radius of the widest circular cone of edge tensions inside the feasible
   cone (its maximiser has at most three active rows, so it is computed exactly by enumerating
   the 76 candidate directions: single rows, bisectors of pairs, equal-value directions of
   triples); and the out-of-plane one, ``min_i (sin(theta) - |n_i . e|)``, ``e`` the plane's
   unit normal, how far the contact plane is from leaving a friction cone (negative when it
   misses one). A plane that grazes a cone leaves the planar margin of order ``sqrt`` of the
   out-of-plane one, so the planar margin alone overstated such grasps: the planner's
   0.01 accepted a grasp that a 0.5 % smaller friction coefficient breaks.

Degenerate input (non-finite values, coincident or collinear points, zero normals,
``mu <= 0``) gives ``fc = False`` and ``margin = -1``.
"""

from __future__ import annotations

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp.geometry import safe_norm
from jaxgrasp.hand import cross

HIGHEST = jax.lax.Precision.HIGHEST

_EDGES = ((0, 1), (0, 2), (1, 2))  # edge k joins contacts _EDGES[k]; tension s[k] squeezes it


def safe_normalize(x: jax.Array, axis: int = -1) -> jax.Array:
    """``x / |x|`` along ``axis``; zero where ``|x|`` is zero."""
    norm = safe_norm(x, axis=axis, keepdims=True)
    return x / jnp.where(norm > 0, norm, 1.0)


def collinear_tolerance(dtype) -> float:
    """Smallest ``2 area / longest_edge**2`` of a contact triangle treated as non-degenerate."""
    return float(np.sqrt(np.finfo(dtype).eps))


def contact_plane(p: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Unit normal of the plane through three contacts and whether the triangle is usable.

    Args:
      p: contact points. Shape: (3, 3).

    Returns:
      ``(e, ok)``: unit plane normal, shape (3,) (zero when degenerate), and ``ok`` (bool):
      the points are finite, distinct and not collinear (``2 area >= tol * longest_edge**2``).
    """
    finite = jnp.all(jnp.isfinite(p))
    p = jnp.where(finite, p, 0.0)
    cross = jnp.cross(p[1] - p[0], p[2] - p[0])
    edges = jnp.stack([p[j] - p[i] for i, j in _EDGES])
    longest_sq = jnp.max(jnp.sum(edges * edges, axis=-1))
    twice_area = safe_norm(cross)
    ok = finite & (longest_sq > 0) & (twice_area > collinear_tolerance(p.dtype) * longest_sq)
    return jnp.where(ok, safe_normalize(cross), 0.0), ok


def internal_force_basis(p: jax.Array) -> jax.Array:
    """Forces of a unit squeeze along each edge of the contact triangle.

    ``f_i = E[i] @ s`` for edge tensions ``s = (t01, t02, t12)``; positive tension pushes the two
    fingers of an edge toward each other. For non-collinear contacts the columns span the null
    space of the grasp matrix (the internal forces).

    Args:
      p: contact points. Shape: (3, 3).

    Returns:
      E. Shape: (3 contacts, 3 xyz, 3 tensions).
    """
    u01, u02, u12 = (safe_normalize(p[j] - p[i]) for i, j in _EDGES)
    zero = jnp.zeros(3, p.dtype)
    columns = [[u01, u02, zero], [-u01, zero, u12], [zero, -u02, -u12]]
    return jnp.stack([jnp.stack(cols, axis=-1) for cols in columns])


def friction_wedges(
    n_in: jax.Array, e: jax.Array, mu: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Sections of the friction cones by the contact plane, as inward edge normals.

    A force ``f`` in the plane lies in the section of cone ``i`` iff ``w[i, 0] . f >= 0`` and
    ``w[i, 1] . f >= 0``.

    Args:
      n_in: unit inward normals. Shape: (3, 3).
      e: unit normal of the contact plane. Shape: (3,).
      mu: friction coefficient (scalar).

    Returns:
      ``(w, cut_slack)``: in-plane unit edge normals, shape (3, 2, 3), and
      ``sin(theta) - |n_i . e|``, shape (3,): positive iff the plane cuts cone ``i``.
    """
    sin_theta = mu / jnp.sqrt(1.0 + mu * mu)
    cos_theta = 1.0 / jnp.sqrt(1.0 + mu * mu)
    off_plane = n_in @ e
    axis = safe_normalize(n_in - off_plane[:, None] * e)
    across = jnp.cross(e, axis)
    opening = jnp.sqrt(jnp.maximum(sin_theta**2 - off_plane**2, 0.0))  # sin(beta) cos(gamma)
    lower = opening[:, None] * axis - cos_theta * across
    upper = opening[:, None] * axis + cos_theta * across
    return safe_normalize(jnp.stack([lower, upper], axis=1)), sin_theta - jnp.abs(off_plane)


def _candidate_table(n_rows: int) -> np.ndarray:
    """Row indices ``(a, b, c)`` of each candidate direction of `_max_min_on_sphere`.

    ``(a, a, a)``: row ``a``; ``(a, b, b)``: the bisector of rows ``a < b``; ``(a, b, c)``,
    ``a < b < c``: the equal-value direction of a triple. Shape: (C, 3) int.
    """
    singles = [(a, a, a) for a in range(n_rows)]
    pairs = [(a, b, b) for a, b in itertools.combinations(range(n_rows), 2)]
    return np.array(singles + pairs + list(itertools.combinations(range(n_rows), 3)))


def _candidate(ra, rb, rc, pair, triple):
    """The unnormalised candidate direction of rows ``ra, rb, rc``: ``ra`` (a row), ``ra + rb``
    (``pair``, a bisector) or ``(ra − rb) × (ra − rc)`` (``triple``). Shapes: (3,) each.

    `_max_min_scalar`'s formulas on arrays, the kind chosen by traced flags (the JVP's one
    winning candidate); that loop keeps them in scalar form, each kind picked at trace time."""
    x = jnp.where(pair, ra + rb, ra)
    return jnp.where(triple, jnp.cross(ra - rb, ra - rc), x)


def _max_min_scalar(rows: jax.Array, track: bool):
    """`_max_min_on_sphere`'s value; with ``track`` also the winning candidate's index in
    `_candidate_table` (-1 where none is valid) and sign (-1: its opposite won)."""
    tiny = jnp.finfo(rows.dtype).tiny
    r = [tuple(rows[k, i] for i in range(3)) for k in range(rows.shape[0])]
    dot = lambda u, v: u[0] * v[0] + u[1] * v[1] + u[2] * v[2]
    sub = lambda u, v: tuple(x - y for x, y in zip(u, v, strict=True))
    best = jnp.full((), -1.0, rows.dtype)
    which, sign = jnp.full((), -1, jnp.int32), jnp.ones((), rows.dtype)
    for j, (a, b, c) in enumerate(_candidate_table(len(r))):
        if a == b:  # a unit row: always a candidate, and its opposite never wins
            direction, valid, signs = r[a], jnp.ones((), bool), (1.0,)
        else:  # zero vectors are no candidates
            x = (tuple(u + v for u, v in zip(r[a], r[b], strict=True)) if b == c
                 else cross(sub(r[a], r[b]), sub(r[a], r[c])))
            sq = dot(x, x)
            valid = sq > tiny
            inv = 1 / jnp.sqrt(jnp.where(valid, sq, 1))
            direction, signs = tuple(jnp.where(valid, v * inv, 0) for v in x), (1.0, -1.0)
        dots = [dot(direction, row) for row in r]
        for s in signs:
            value = functools.reduce(jnp.minimum, dots) if s > 0 else -functools.reduce(
                jnp.maximum, dots)
            if track:
                wins = valid & (value > best)
                which, sign = jnp.where(wins, j, which), jnp.where(wins, s, sign)
            best = jnp.where(valid, jnp.maximum(best, value), best)
    return (best, which, sign) if track else best


@jax.custom_jvp
def _max_min_on_sphere(rows: jax.Array) -> jax.Array:
    """``max_{|s|=1} min_k rows[k] . s`` for unit rows, by enumerating active sets.

    The 76 candidates are the rows, the bisectors of pairs and the equal-value directions of
    triples, each with its opposite (``min_k -c . r_k = -max_k c . r_k``: one set of dots
    serves both). Scalar form, elementwise under vmap: one loop instead of a batch of tiny
    matrix products (the CPU's library call for those took 8 % of the evaluator). The
    derivative is the winning candidate's, by a custom JVP (differentiating the select chains
    took XLA over a minute to compile).

    Args:
      rows: unit vectors. Shape: (6, 3).
    """
    return _max_min_scalar(rows, track=False)


@_max_min_on_sphere.defjvp
def _max_min_on_sphere_jvp(primals, tangents):
    """``d (s c . rows[k])`` on the current piece: ``c`` the winning candidate's unit
    direction (a function of its rows), ``s`` its sign, ``k`` its active row held fixed."""
    (rows,), (d_rows,) = primals, tangents
    best, which, sign = _max_min_scalar(rows, track=True)
    a, b, c = jnp.asarray(_candidate_table(rows.shape[0]))[jnp.maximum(which, 0)]
    pair, triple = (b == c) & (a != b), b != c

    def value(rows):
        x = _candidate(rows[a], rows[b], rows[c], pair, triple)
        direction = sign * x / jnp.sqrt(jnp.maximum(jnp.sum(x * x), jnp.finfo(x.dtype).tiny))
        dots = jnp.sum(rows * direction, axis=-1)
        return dots[jax.lax.stop_gradient(jnp.argmin(dots))]

    _, d_best = jax.jvp(value, (rows,), (d_rows,))
    return best, jnp.where(which >= 0, d_best, 0.0)


def force_closure(p: jax.Array, n_in: jax.Array, mu: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Whether three hard contacts with friction are force-closure, with a margin.

    See the module docstring for the test. One grasp; vmap for a batch.

    Args:
      p: contact points (any frame). Shape: (3, 3).
      n_in: normals pointing into the object (normalised here). Shape: (3, 3).
      mu: Coulomb friction coefficient (scalar).

    Returns:
      ``(fc, margin)``: bool and a scalar of the input dtype in [-1, 1]; ``fc == (margin > 0)``.
    """
    dtype = jnp.result_type(p, n_in, mu)
    p, n_in, mu = (jnp.asarray(x, dtype) for x in (p, n_in, mu))
    e, plane_ok = contact_plane(p)
    normals_ok = jnp.all(jnp.isfinite(n_in)) & jnp.all(safe_norm(n_in) > 0)
    mu_ok = jnp.isfinite(mu) & (mu > 0)
    ok = plane_ok & normals_ok & mu_ok
    n_unit = safe_normalize(jnp.where(normals_ok, n_in, 0.0))
    wedges, cut_slack = friction_wedges(n_unit, e, jnp.where(mu_ok, mu, 1.0))
    basis = internal_force_basis(jnp.where(plane_ok, p, 0.0))
    rows = jnp.einsum("iwx,ixk->iwk", wedges, basis, precision=HIGHEST)
    rows = safe_normalize(rows.reshape(6, 3))
    planar = _max_min_on_sphere(rows)
    cuts = jnp.all(cut_slack > 0)
    out_of_plane = jnp.min(cut_slack)
    margin = jnp.where(cuts, jnp.minimum(planar, out_of_plane), out_of_plane)
    margin = jnp.where(ok, margin, -1.0).astype(dtype)
    return margin > 0, margin
