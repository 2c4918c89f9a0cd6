"""Minimum-norm contact forces of a three-finger grasp (the paper's T1 criterion).

Problem (one grasp; vmap for a batch)::

    minimise   T1 = 1/2 sum_i |f_i|^2
    subject to sum_i f_i + F_ext = 0,   sum_i (p_i - c) x f_i + tau_ext = 0,
               f_i in the friction cone of contact i,   n_i . f_i >= f_min.

The cone is the inscribed ``m``-facet pyramid (``facets``, the paper's linearisation) or the
exact Coulomb cone ``|f_t| <= mu f_n``.

Method. For non-collinear contacts the equilibrium set is ``f = f0 + N s``: ``f0`` is the
minimum-norm particular solution (closed form about the contacts' centroid, where ``G G^T`` is
block diagonal) and ``N`` (9 x 3) an orthonormal basis of the internal (edge-squeezing) forces,
so ``T1 = 1/2 |f0|^2 + 1/2 |s|^2``: the QP is the projection of the origin onto a convex set of
R^3 (the minimum-distance form of the paper's reference [3]). It is solved in two stages:

1. Goldfarb-Idnani's dual active-set method (identity Hessian), at most ``iterations`` steps:
   start at ``s = 0``, add the most violated constraint, drop an active one whose multiplier
   would turn negative; at most three are active. Pyramid facets are fixed rows; the exact cone
   enters as the supporting plane at the current force (a cutting plane). Infeasibility is
   certified when the added row is a non-positive combination of the active ones (Farkas).
2. Newton's method on the KKT system of the active constraints (the smooth cone
   ``mu f_n - |f_t|`` for the exact cone): one step for the pyramid (exact, the constraints are
   linear), ``newton_steps`` for the exact cone.

Status, per grasp (never NaN, never an exception):

* ``SOLVED``: the forces meet every constraint to ``tol`` (relative to the force scale).
* ``INFEASIBLE``: certified (stage 1). Forces are the last iterate (finite), ``t1`` theirs.
* ``NOT_CONVERGED``: neither of the above within ``iterations``.
* ``DEGENERATE``: non-finite input, coincident or collinear contacts, zero normals,
  ``mu <= 0`` or ``f_min < 0``; forces and ``t1`` are 0.

Gradients: implicit differentiation at the solution. Stage 1 and all but the last Newton step
are under ``stop_gradient``; the last Newton step from the converged point carries the
derivative, which is then the implicit-function derivative of the KKT system on the active set
(exact wherever the active set is locally constant).
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import backend
from jaxgrasp.closure import (
    HIGHEST,
    contact_plane,
    internal_force_basis,
    safe_norm,
    safe_normalize,
)
from jaxgrasp.errors import ParameterError
from jaxgrasp.geometry import axis_sum
from jaxgrasp.linalg import det, orthonormal_columns, solve, solve_and_det

SOLVED = 0
INFEASIBLE = 1
NOT_CONVERGED = 2
DEGENERATE = 3

CONES = ("pyramid", "exact")
_IDENTIFY_TOL = 1e-4  # relative violation at which cutting planes hand over to Newton


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ForceConfig:
    """Settings of `contact_forces`.

    Static (changing one recompiles): ``facets`` (pyramid sides, >= 3), ``cone``
    ("pyramid" | "exact"), ``iterations`` (cap on the active-set steps), ``untested_steps``
    (steps taken before the first convergence test, a loop of known trip count in which
    converged grasps stay put: on a GPU each tested step costs a device-to-host copy of the
    test, about a third of a step's time in the evaluator; None: ``3 * iterations // 4`` on
    a GPU, 0 elsewhere, where a loop stops as soon as every grasp of the batch has
    converged), ``newton_steps`` (KKT Newton steps of the exact cone). Traced: ``f_min``
    (minimum normal force, N) and ``tol`` (relative constraint tolerance for ``SOLVED``; None:
    ``sqrt(eps) / 10`` of the dtype, 3e-5 in float32, 1.5e-9 in float64).
    """

    facets: int = dataclasses.field(default=8, metadata=dict(static=True))
    cone: str = dataclasses.field(default="pyramid", metadata=dict(static=True))
    iterations: int = dataclasses.field(default=32, metadata=dict(static=True))
    untested_steps: int | None = dataclasses.field(default=None, metadata=dict(static=True))
    newton_steps: int = dataclasses.field(default=6, metadata=dict(static=True))
    f_min: float | jax.Array = 0.0
    tol: float | jax.Array | None = None

    def __post_init__(self):
        if self.cone not in CONES:
            raise ParameterError(f"ForceConfig.cone must be one of {CONES}, got {self.cone!r}")
        if not (isinstance(self.facets, int) and self.facets >= 3):
            raise ParameterError(f"ForceConfig.facets must be an int >= 3, got {self.facets!r}")
        for name in ("iterations", "newton_steps"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ParameterError(f"ForceConfig.{name} must be an int >= 1, got {value!r}")
        steps = self.untested_steps
        if steps is not None and not (isinstance(steps, int) and 0 <= steps <= self.iterations):
            raise ParameterError(f"ForceConfig.untested_steps must be None or an int in "
                                 f"[0, iterations={self.iterations}], got {steps!r}")

    def first_test(self) -> int:
        """`untested_steps`, its default resolved for the default backend (at trace time)."""
        if self.untested_steps is not None:
            return self.untested_steps
        return 3 * self.iterations // 4 if backend.on_gpu() else 0


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ForceSolution:
    """Result of `contact_forces` (batch dimensions lead when vmapped).

    Attributes:
      forces: force of each finger on the object, hand frame. Shape: (3, 3).
      t1: 1/2 sum |f_i|^2 of ``forces``. Shape: ().
      status: SOLVED, INFEASIBLE, NOT_CONVERGED or DEGENERATE (int32). Shape: ().
      residual: largest violation of equilibrium, cone and f_min constraints by ``forces``,
        relative to the force scale ``|f0| + f_min``. Shape: ().
    """

    forces: jax.Array
    t1: jax.Array
    status: jax.Array
    residual: jax.Array


def tangent_frame(n: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Unit tangents ``t1 = n x e_k`` (``e_k`` the normal's smallest axis), ``t2 = n x t1``."""
    helper = jnp.eye(3, dtype=n.dtype)[jnp.argmin(jnp.abs(n))]
    t1 = safe_normalize(jnp.cross(n, helper))
    return t1, jnp.cross(n, t1)


def pyramid_facets(n: jax.Array, mu: jax.Array, facets: int) -> jax.Array:
    """Unit inward normals ``g_k`` of the inscribed friction pyramid: ``g_k . f >= 0``.

    The pyramid's edges are ``n + mu (cos a_k t1 + sin a_k t2)``, ``a_k = 2 pi k / facets``.

    Args:
      n: unit inward normal. Shape: (3,).
      mu: friction coefficient (scalar).
      facets: number of sides (static).

    Returns:
      Shape: (facets, 3).
    """
    t1, t2 = tangent_frame(n)
    mid = 2 * np.pi * (np.arange(facets) + 0.5) / facets
    cos, sin = (jnp.asarray(x, n.dtype)[:, None] for x in (np.cos(mid), np.sin(mid)))
    radial = cos * t1 + sin * t2  # in the normal's dtype (float32 stays float32 under x64)
    return safe_normalize(mu * float(np.cos(np.pi / facets)) * n - radial)


def _equilibrium_set(p, w_ext, c):
    """``f0`` (9,), orthonormal internal-force basis ``N`` (9, 3), length scale (scalar)."""
    centroid = jnp.mean(p, axis=0)
    r = p - centroid
    length = jnp.sqrt(jnp.mean(jnp.sum(r * r, axis=-1)))
    r = r / length  # unit-free lever arms keep the 3 x 3 solves well scaled
    force, torque = w_ext[:3], (w_ext[3:] + jnp.cross(c - centroid, w_ext[:3])) / length
    second_moment = jnp.sum(r * r) * jnp.eye(3, dtype=p.dtype) - jnp.einsum(
        "ia,ib->ab", r, r, precision=HIGHEST
    )
    y_torque = -solve(second_moment, torque)
    f0 = -force / 3 + jnp.cross(y_torque, r)
    null = orthonormal_columns(internal_force_basis(p).reshape(9, 3))
    return f0.reshape(9), null, length


def _constraint_values(cone, facets, params, s):
    """Constraint functions ``c_k(s) >= 0`` (facets or cones first, then f_min). Shape: (K,)."""
    f0, null, n, mu, f_min = params
    forces = (f0 + jnp.dot(null, s, precision=HIGHEST)).reshape(3, 3)
    normal = jnp.einsum("ix,ix->i", forces, n)
    if cone == "pyramid":
        g = jax.vmap(pyramid_facets, in_axes=(0, None, None))(n, mu, facets)
        friction = axis_sum(g * forces[:, None, :]).reshape(-1)
    else:
        tangential = safe_norm(forces - normal[:, None] * n)
        friction = (mu * normal - tangential) / jnp.sqrt(1 + mu * mu)
    return jnp.concatenate([friction, normal - f_min])


def _pyramid_rows(facets, params):
    """The pyramid's constraints as half-spaces ``a . s >= b`` (those of `_constraint_values`,
    in its order), formed directly: (K, 3), (K,). Shape-(3, 3) products written out: the
    linearisation's transposes and concatenates cost the CPU a third of the QP's setup."""
    f0, null, n, mu, f_min = params
    g = jax.vmap(pyramid_facets, in_axes=(0, None, None))(n, mu, facets)  # (3, facets, 3)
    blocks, f0 = null.reshape(3, 3, 3), f0.reshape(3, 3)  # contact, xyz, tension
    friction = axis_sum(g[:, :, :, None] * blocks[:, None], axis=2)  # (3, facets, 3)
    normal = axis_sum(n[:, :, None] * blocks, axis=1)  # (3, 3)
    a = jnp.concatenate([friction.reshape(-1, 3), normal])
    b = -jnp.concatenate([axis_sum(g * f0[:, None, :]).reshape(-1), axis_sum(n * f0) - f_min])
    return a, b


def _linearise(values, s):
    """Half-spaces ``a . s' >= b`` of the linearisation of ``values`` at ``s``: (K, 3), (K,)."""
    c, jvp = jax.linearize(values, s)
    a = jax.vmap(jvp, out_axes=1)(jnp.eye(3, dtype=s.dtype))
    return a, jnp.dot(a, s, precision=HIGHEST) - c


class _DualState(NamedTuple):
    s: jax.Array  # (3,) primal iterate
    rows: jax.Array  # (3, 3) active rows a_j
    rhs: jax.Array  # (3,) their b_j
    keys: jax.Array  # (3,) int, their index in the constraint table
    active: jax.Array  # (3,) bool
    lam: jax.Array  # (3,) multipliers
    add_row: jax.Array  # (3,) constraint being added (a_p), while `adding`
    add_rhs: jax.Array  # () b_p
    add_key: jax.Array  # () int
    add_lam: jax.Array  # () u_p
    adding: jax.Array  # () bool
    done: jax.Array  # () bool
    infeasible: jax.Array  # () bool: Farkas certificate found
    count: jax.Array  # () int


def _dual_active_set(table, tol, iterations, untested, dtype):
    """Goldfarb-Idnani dual active-set method for ``min 1/2 |s|^2`` s.t. ``a_k . s >= b_k``.

    Starts at ``s = 0`` and adds the most violated constraint, dropping active ones whose
    multiplier would turn negative; at most three are active (s is in R^3). When the added
    row is a non-positive combination of the active ones it certifies infeasibility (Farkas:
    ``a_p - sum r_j a_j = 0`` with ``r <= 0`` and ``b_p - sum r_j b_j = b_p - a_p . s > 0``).

    Args:
      table: ``s -> (a (K, 3), b (K,))``, the constraints (cutting planes may depend on s).
      tol: violation accepted at the optimum (absolute, scalar).
      iterations: cap on the steps (static).
      untested: steps taken before the first convergence test (static, <= iterations); a
        converged state is left as it is.

    Returns:
      The final `_DualState`; ``done & ~infeasible`` is optimal.
    """
    eps = jnp.finfo(dtype).eps
    zero3 = jnp.zeros(3, dtype)

    def step(st: _DualState) -> _DualState:
        a, b = table(st.s)
        violation = b - axis_sum(a * st.s)
        worst = jnp.argmax(violation).astype(jnp.int32)
        start = ~st.adding
        optimal = start & (violation[worst] <= tol)
        a_p = jnp.where(start, a[worst], st.add_row)
        b_p = jnp.where(start, b[worst], st.add_rhs)
        key_p = jnp.where(start, worst, st.add_key)
        u_p = jnp.where(start, 0.0, st.add_lam).astype(dtype)

        mask = st.active.astype(dtype)
        gram = axis_sum(st.rows[:, None, :] * st.rows[None, :, :])
        system = mask[:, None] * gram * mask[None, :] + jnp.diag(1 - mask)
        # Active rows are independent by construction; guard the numerically singular case
        # (no derivative passes here, so the solve may see the singular system).
        r, system_det = solve_and_det(system, mask * axis_sum(st.rows * a_p))
        r = mask * r
        independent = (jnp.abs(system_det) > eps**2) & jnp.all(jnp.isfinite(r))
        r = jnp.where(independent, r, 0.0)
        z = a_p - axis_sum(st.rows * r[:, None], axis=0)
        curvature = axis_sum(z * a_p)
        # Three independent active rows span R^3: z is zero but for rounding.
        primal = ~jnp.all(st.active) & (curvature > 64 * eps * axis_sum(a_p * a_p))
        gap = b_p - axis_sum(a_p * st.s)
        t_primal = jnp.where(primal, gap / jnp.where(primal, curvature, 1.0), jnp.inf)
        blocking = st.active & (r > 64 * eps)
        ratios = jnp.where(blocking, st.lam / jnp.where(blocking, r, 1.0), jnp.inf)
        drop = jnp.argmin(ratios)
        t = jnp.minimum(t_primal, ratios[drop])
        infeasible = independent & ~optimal & ~jnp.isfinite(t)
        stuck = ~independent & ~optimal  # numerically dependent active rows: give up
        go = ~optimal & ~infeasible & ~stuck
        t = jnp.where(go, t, 0.0)
        full = go & (t_primal <= ratios[drop])
        partial = go & ~full

        s = st.s + jnp.where(primal, t, 0.0) * z
        lam = jnp.maximum(st.lam - t * r, 0.0)
        active = st.active.at[drop].set(st.active[drop] & ~partial)
        slot = jnp.argmin(active)  # a free slot exists whenever the full step is taken
        put = full & (jnp.arange(3) == slot)
        return _DualState(
            s=s,
            rows=jnp.where(put[:, None], a_p, st.rows),
            rhs=jnp.where(put, b_p, st.rhs),
            keys=jnp.where(put, key_p, st.keys),
            active=active | put,
            lam=jnp.where(put, u_p + t, lam),
            add_row=a_p, add_rhs=b_p, add_key=key_p, add_lam=u_p + t,
            adding=partial,
            done=optimal | infeasible | stuck,
            infeasible=infeasible,
            count=st.count + 1,
        )

    init = _DualState(
        s=zero3, rows=jnp.zeros((3, 3), dtype), rhs=zero3, keys=jnp.zeros(3, jnp.int32),
        active=jnp.zeros(3, bool), lam=zero3, add_row=zero3, add_rhs=jnp.zeros((), dtype),
        add_key=jnp.zeros((), jnp.int32), add_lam=jnp.zeros((), dtype),
        adding=jnp.zeros((), bool), done=jnp.zeros((), bool), infeasible=jnp.zeros((), bool),
        count=jnp.zeros((), jnp.int32),
    )
    def step_unless_done(_, st: _DualState) -> _DualState:
        return jax.tree.map(partial(jnp.where, st.done), st, step(st))

    untested_state = jax.lax.fori_loop(0, untested, step_unless_done, init)
    return jax.lax.while_loop(lambda st: ~st.done & (st.count < iterations), step,
                              untested_state)


def _newton_kkt(values, s, lam, keys, active):
    """One Newton step on ``s = J^T lam``, ``c_S(s) = 0`` for the active constraints.

    Args:
      values: ``s -> (K,)`` constraint functions.
      s: Shape: (3,). lam: multipliers of the slots. Shape: (3,).
      keys: constraint index of each slot. Shape: (3,) int. active: Shape: (3,) bool.

    Returns:
      ``(s, lam)`` after the step. Shapes: (3,), (3,).
    """
    dtype = s.dtype
    earlier = (keys[:, None] == keys[None, :]) & active[None, :] & jnp.tri(3, k=-1, dtype=bool)
    mask = (active & ~jnp.any(earlier, axis=1)).astype(dtype)  # a key counts once
    lam = lam * mask

    def active_values(x):
        return values(x)[keys] * mask

    c, jac = active_values(s), jax.jacfwd(active_values)(s)
    hess = jax.hessian(lambda x: jnp.dot(lam, active_values(x)))(s)
    eye = jnp.eye(3, dtype=dtype)
    # The KKT system [[A, -Jᵀ], [J, D]] [ds; dlam] = [r_s; r_c], A = I - hess (>= I: the
    # constraints are concave), D = diag(1 - mask), by its Schur complement S = D + J A⁻¹ Jᵀ
    # (det = det A det S): three 3 x 3 eliminations instead of one 6 x 6.
    r_s, r_c = jnp.dot(jac.T, lam, precision=HIGHEST) - s, -(c + (1 - mask) * lam)
    w, det_a = solve_and_det(eye - hess, jnp.concatenate([r_s[:, None], jac.T], axis=1))
    schur = jnp.diag(1 - mask) + jnp.dot(jac, w[:, 1:], precision=HIGHEST)
    usable = jnp.abs(det_a * det(schur)) > jnp.finfo(dtype).eps ** 2
    dlam = solve(jnp.where(usable, schur, eye), r_c - jnp.dot(jac, w[:, 0], precision=HIGHEST))
    ds = w[:, 0] + jnp.dot(w[:, 1:], dlam, precision=HIGHEST)
    return s + jnp.where(usable, ds, 0.0), lam + jnp.where(usable, dlam, 0.0)


def contact_forces(
    p: jax.Array,
    n_in: jax.Array,
    mu: jax.Array,
    w_ext: jax.Array,
    c: jax.Array,
    *,
    config: ForceConfig = ForceConfig(),
) -> ForceSolution:
    """Minimum-norm contact forces that hold the object in equilibrium. One grasp; vmap it.

    Args:
      p: contact points, hand frame. Shape: (3, 3).
      n_in: normals pointing into the object (normalised here). Shape: (3, 3).
      mu: Coulomb friction coefficient (scalar).
      w_ext: external wrench on the object (force, torque about ``c``), e.g. its weight
        ``(m g, 0)`` plus a disturbance. Shape: (6,).
      c: wrench reference point, the object's centre of mass. Shape: (3,).
      config: see `ForceConfig`.

    Returns:
      `ForceSolution`, in the inputs' dtype.
    """
    dtype = jnp.result_type(p, n_in, mu, w_ext, c)
    p, n_in, mu, w_ext, c = (jnp.asarray(x, dtype) for x in (p, n_in, mu, w_ext, c))
    f_min = jnp.asarray(config.f_min, dtype)
    tol = np.sqrt(np.finfo(dtype).eps) / 10 if config.tol is None else config.tol
    tol = jnp.asarray(tol, dtype)

    _e, plane_ok = contact_plane(p)
    norms = safe_norm(n_in)
    ok = (plane_ok & jnp.all(jnp.isfinite(n_in)) & jnp.all(norms > 0) & jnp.isfinite(mu)
          & (mu > 0) & jnp.all(jnp.isfinite(w_ext)) & jnp.all(jnp.isfinite(c))
          & jnp.isfinite(f_min) & (f_min >= 0))
    # Replace degenerate input by a well-posed grasp so that no NaN appears, even in gradients.
    angles = 2 * np.pi * np.arange(3) / 3
    ring = np.stack([np.cos(angles), np.sin(angles), np.zeros(3)], axis=-1).astype(dtype)
    p = jnp.where(ok, p, ring)
    n_in = jnp.where(ok, n_in / jnp.where(norms > 0, norms, 1.0)[:, None], -ring)
    mu, w_ext, c, f_min = (jnp.where(ok, x, d) for x, d in
                           ((mu, 1.0), (w_ext, jnp.zeros(6, dtype)), (c, jnp.zeros(3, dtype)),
                            (f_min, 0.0)))

    f0, null, length = _equilibrium_set(p, w_ext, c)
    scale = safe_norm(f0) + 3**0.5 * f_min + jnp.finfo(dtype).tiny ** 0.5
    values = partial(_constraint_values, config.cone, config.facets)
    params = (f0, null, n_in, mu, f_min)
    fixed = jax.lax.stop_gradient(params)
    if config.cone == "pyramid":  # fixed rows; the active set is exact
        rows = _pyramid_rows(config.facets, fixed)
        table = lambda s: rows
        newton_steps, identify_tol = 1, tol
    else:  # cutting planes only need to find the active set; Newton converges on it
        table = partial(_linearise, partial(values, fixed))
        newton_steps, identify_tol = config.newton_steps, jnp.maximum(tol, _IDENTIFY_TOL)
    st = _dual_active_set(table, identify_tol * scale, config.iterations, config.first_test(),
                          dtype)
    s, lam, active = st.s, st.lam, st.active
    for _ in range(newton_steps - 1):
        s, lam = _newton_kkt(partial(values, fixed), s, lam, st.keys, active)
        active = active & (lam >= 0)  # a negative multiplier: the constraint leaves the set
    s, lam = jax.lax.stop_gradient((s, lam))
    s_kkt, lam_kkt = _newton_kkt(partial(values, params), s, lam, st.keys, active)
    dual_ok = jnp.all(jax.lax.stop_gradient(lam_kkt) >= -tol * scale)

    def violation(s):
        forces = (f0 + axis_sum(null * s)).reshape(3, 3)
        equilibrium = jnp.maximum(
            safe_norm(jnp.sum(forces, axis=0) + w_ext[:3]),
            safe_norm(jnp.sum(jnp.cross(p - c, forces), axis=0) + w_ext[3:]) / length,
        )
        return forces, jnp.maximum(jnp.maximum(equilibrium, jnp.max(-values(params, s))), 0.0)

    # The Newton point is kept unless it is worse than the active-set iterate (wrong set).
    forces_kkt, violation_kkt = violation(s_kkt)
    forces_dual, violation_dual = violation(jax.lax.stop_gradient(st.s))
    better = dual_ok & (violation_kkt <= jnp.maximum(violation_dual, tol * scale))
    forces = jnp.where(better, forces_kkt, forces_dual)
    residual = jnp.where(better, violation_kkt, violation_dual) / scale
    finite = jnp.all(jnp.isfinite(forces)) & jnp.isfinite(residual)
    status = jnp.where(
        residual <= tol, SOLVED, jnp.where(st.infeasible, INFEASIBLE, NOT_CONVERGED)
    )
    # Last line of defence: a non-finite solve is reported as not converged, never returned.
    status = jnp.where(finite, status, NOT_CONVERGED)
    forces = jnp.where(ok & finite, forces, 0.0)
    return ForceSolution(
        forces=forces,
        t1=0.5 * jnp.sum(forces * forces),
        status=jnp.where(ok, status, DEGENERATE).astype(jnp.int32),
        residual=jnp.where(ok & finite, residual, 0.0),
    )
