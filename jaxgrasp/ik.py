"""Batched fingertip inverse kinematics: damped least squares with a null-space pull to mid-range.

One finger, one target (`finger_ik`); `hand_ik` vmaps it. Fixed iteration counts, 3×3 solves and
no data-dependent loop, so a batch of millions runs as one fused XLA program.

The redundant DoF (4 joints for a 3-D fingertip position) is resolved toward the joint
mid-range, i.e. the solver converges to a minimiser of the paper's T3 = Σ_j (q_j − q_mid,j)²
over the postures that reach the target.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import backend
from jaxgrasp.geometry import safe_norm
from jaxgrasp.hand import (
    FingerChains,
    chain_links,
    cos_sin,
    cross,
    finger_chain,
    finger_tip,
    finger_tip_and_jacobian,
    finger_tip_hessian,
    fused,
    jacobian_columns,
    reciprocal,
)
from jaxgrasp.linalg import solve

SEED_FRACTIONS = np.array(
    [[0.5, 0.5], [0.5, 0.15], [0.5, 0.85], [0.15, 0.5], [0.85, 0.5], [0.5, 0.0]]
)
"""Restart postures as (first joint, other joints) fractions of the joint range. Shape: (S, 2)."""
MAX_ERROR = 10.0
"""Largest target error component (m) an iteration acts on (far targets: the same direction)."""


class IKResult(NamedTuple):
    """Solution of one fingertip IK problem."""

    q: jax.Array
    """Joint angles, always within the limits. Shape: (J,)."""
    residual: jax.Array
    """Distance from the fingertip centre to the target in m. Shape: ()."""
    success: jax.Array
    """``residual < tol``, as the winning seed computed it. Shape: () bool."""


def _dot(a, b):
    return sum(x * y for x, y in zip(a, b, strict=True))


def _null_vector(cols):
    """A vector spanning the null space of a 3×J Jacobian given as J columns (0 if none).

    J = 4: the generalised cross product ``n_i = (−1)^i det J[:, ≠i]``, smooth in ``q`` and
    exactly in the null space; J = 3 has no null space.
    """
    if len(cols) == 3:
        return None
    if len(cols) != 4:
        raise ValueError(f"finger IK handles 3 or 4 joints per finger, not {len(cols)}")
    minors = [[c for k, c in enumerate(cols) if k != i] for i in range(4)]
    return [(-1) ** i * _dot(m[0], cross(m[1], m[2])) for i, m in enumerate(minors)]


def _dls_direction(cols, err, pull, free, damping, null_gain):
    """DLS step on the free joints plus the exact null-space projection of ``pull``.

    Scalar form: ``cols`` J Jacobian columns, ``err`` 3 scalars, ``pull`` and ``free`` J scalars
    (``free`` None: every joint). ``(J Jᵀ + damping I) x = err`` is solved by its adjugate
    (``Jᵀ x = Jᵀ adj(G) err / det G``); `reciprocal` instead of a divide, no sqrt, so the whole
    iteration stays one `fused` loop.
    """
    if free is not None:
        cols = [tuple(x * f for x in c) for c, f in zip(cols, free, strict=True)]
    g = {(a, b): _dot([c[a] for c in cols], [c[b] for c in cols]) for a in range(3)
         for b in range(a, 3)}
    g00, g11, g22 = (g[a, a] + damping for a in range(3))
    g01, g02, g12 = g[0, 1], g[0, 2], g[1, 2]
    adj = ((g11 * g22 - g12 * g12, g02 * g12 - g01 * g22, g01 * g12 - g02 * g11),
           (None, g00 * g22 - g02 * g02, g01 * g02 - g00 * g12),
           (None, None, g00 * g11 - g01 * g01))
    adj = [[adj[min(a, b)][max(a, b)] for b in range(3)] for a in range(3)]
    det = g00 * adj[0][0] + g01 * adj[0][1] + g02 * adj[0][2]
    # det G >= damping³ exactly (G >= damping I); the floor only catches round-off.
    inv_det = reciprocal(jnp.maximum(det, jnp.maximum(damping**3, jnp.finfo(det.dtype).tiny)))
    y = [_dot(row, err) * inv_det for row in adj]
    step = [_dot(c, y) for c in cols]
    n = _null_vector(cols)
    if n is not None:
        nn = _dot(n, n)
        scale = sum(_dot(c, c) for c in cols)
        ok = nn > jnp.finfo(nn.dtype).eps * scale**3
        coef = jnp.where(ok, null_gain * _dot(n, pull) * reciprocal(jnp.where(ok, nn, 1.0)), 0.0)
        step = [s + coef * v for s, v in zip(step, n, strict=True)]
    if free is not None:
        step = [s * f for s, f in zip(step, free, strict=True)]
    return step


def _iterate(chain, target, q0, lo, hi, q_mid, params, iterations):
    """``iterations`` projected DLS steps from ``q0`` (J scalars in, J scalars out)."""
    null_gain, null_radius, damping_floor, max_step = params
    target = tuple(target[i] for i in range(3))
    r2 = null_radius**2

    def body(_, q):
        links = chain_links(chain, [cos_sin(x) for x in q])
        tip, cols = links.tip, jacobian_columns(links)
        # Far (or infinite) targets: a bounded error keeps the float32 solve finite.
        err = tuple(
            jnp.clip(t - p, -MAX_ERROR, MAX_ERROR) for t, p in zip(target, tip, strict=True)
        )
        err2 = _dot(err, err)
        damping = 0.5 * err2 + damping_floor
        gain = null_gain * (r2 * reciprocal(r2 + err2)) ** 2
        pull = [m - x for m, x in zip(q_mid, q, strict=True)]
        step = _dls_direction(cols, err, pull, None, damping, gain)
        free = [
            1.0 - (((x <= a) & (s < 0)) | ((x >= b) & (s > 0))).astype(x.dtype)
            for x, a, b, s in zip(q, lo, hi, step, strict=True)
        ]
        step = _dls_direction(cols, err, pull, free, damping, gain)
        step = [jnp.where(jnp.isfinite(s), s, 0.0) for s in step]  # a NaN target: stay put
        largest = functools.reduce(jnp.maximum, [jnp.abs(s) for s in step])
        scale = max_step * reciprocal(jnp.maximum(largest, max_step))
        return fused(
            tuple(jnp.clip(x + scale * s, a, b) for x, s, a, b in zip(q, step, lo, hi, strict=True))
        )

    return jax.lax.fori_loop(0, iterations, body, fused(tuple(q0)))


def _solution_derivative(kin: FingerChains, finger, q: jax.Array, lo, hi, q_mid) -> jax.Array:
    """dq*/dtarget of the T3-minimising solution, joints at a limit held. Shape: (J, 3).

    Differentiates the KKT conditions of ``min ½|q − q_mid|²`` s.t. ``tip(q) = target`` over the
    free joints: ``[[I + Σ_k μ_k ∇²tip_k, Jᵀ], [J, −εI]] [dq; dμ] = [0; dtarget]``.
    """
    dtype = q.dtype
    _, jac = finger_tip_and_jacobian(kin, finger, q)
    hess = finger_tip_hessian(kin, finger, q)
    free = ((q > lo) & (q < hi)).astype(dtype)
    jac = jac * free
    gram = jac @ jac.T
    eps = jnp.finfo(dtype).eps * jnp.trace(gram)
    eye3, n_joints = jnp.eye(3, dtype=dtype), q.shape[0]
    mu = -solve(gram + eps * eye3, jac @ ((q - q_mid) * free))
    both_free = free[:, None] * free[None, :]
    lagrangian_hessian = jnp.eye(n_joints, dtype=dtype) + both_free * jnp.einsum(
        "k,kij->ij", mu, hess
    )
    kkt = jnp.block([[lagrangian_hessian, jac.T], [jac, -eps * eye3]])
    rhs = jnp.concatenate([jnp.zeros((n_joints, 3), dtype), eye3])
    return solve(kkt, rhs)[:n_joints]


@jax.custom_jvp
def _with_implicit_derivative(kin, finger, target, q_star, lo, hi, q_mid):
    return q_star


@_with_implicit_derivative.defjvp
def _with_implicit_derivative_jvp(primals, tangents):
    kin, finger, target, q_star, lo, hi, q_mid = primals
    return q_star, _solution_derivative(kin, finger, q_star, lo, hi, q_mid) @ tangents[2]


def _pick(best, values):
    """``values[best]`` (leading axis) as a select chain, not a gather: elementwise under vmap,
    and XLA 0.10's CPU emitter failed ("Failed to translate module to LLVM IR") on the gather
    fused with the residual after it."""
    return functools.reduce(
        lambda acc, k: jnp.where(best == k, values[k], acc), range(1, values.shape[0]), values[0]
    )


@functools.partial(backend.jit, static_argnames=("iterations", "restarts", "mid_seed"))
def finger_ik(
    kin: FingerChains,
    finger,
    target: jax.Array,
    q_init: jax.Array | None = None,
    *,
    iterations: int = 10,
    restarts: int = 4,
    mid_seed: bool = True,
    tol=1e-4,
    null_gain=0.5,
    null_radius=2e-5,
    damping_floor=1e-9,
    max_step=0.5,
) -> IKResult:
    """Joint angles that put one fingertip sphere centre on ``target``.

    Each iteration takes a damped least-squares step (damping ``½|e|² + damping_floor`` in m²,
    after Sugihara 2011) plus ``null_gain`` times the exact null-space projection of
    ``q_mid − q`` (the paper's T3 pull), recomputed with the joints that are at a limit and
    pushing outward frozen; the step is shortened to at most ``max_step`` rad per joint and
    clipped to the limits, so ``q`` is always within them. ``restarts`` seeds from
    `SEED_FRACTIONS` (plus ``q_init`` first, if given; less the first, mid-range, one if
    ``mid_seed`` is False) run in parallel; the successful seed
    closest to mid-range wins (``q_init``'s result wins whenever it succeeds, for tracking),
    else the one with the smallest residual.

    Derivatives: ``q`` is differentiable w.r.t. ``target`` through the implicit function
    theorem at the solution (a `jax.custom_jvp`; see `_solution_derivative`): the exact
    derivative of the T3-minimising posture with joints at a limit held fixed. Nothing is
    differentiated through the iterations; there is no derivative w.r.t. ``kin``.

    Args:
        kin: the hand's chains.
        finger: finger index (int or traced int).
        target: fingertip sphere centre in the hand frame. Shape: (3,).
        q_init: warm start. Shape: (J,).
        iterations: DLS iterations per seed (static).
        restarts: number of `SEED_FRACTIONS` seeds (static).
        mid_seed: whether those seeds include the first, the mid-range posture (static;
            False where ``q_init`` is that posture or takes its place: no seed runs twice).
        tol: success threshold on the residual in m (traced).
    """
    target = jnp.asarray(target)
    dtype = target.dtype
    lo, hi = (
        jnp.asarray(kin.q_lo).astype(dtype)[finger],
        jnp.asarray(kin.q_hi).astype(dtype)[finger],
    )
    q_mid = 0.5 * (lo + hi)
    fractions = jnp.asarray(SEED_FRACTIONS[:restarts][int(not mid_seed):], dtype)
    fractions = jnp.concatenate(
        [fractions[:, :1], jnp.repeat(fractions[:, 1:], lo.shape[0] - 1, axis=1)], axis=1
    )
    seeds = lo + fractions * (hi - lo)
    if q_init is not None:
        seeds = jnp.concatenate([jnp.clip(q_init.astype(dtype), lo, hi)[None], seeds])
    params = tuple(jnp.asarray(p, dtype) for p in (null_gain, null_radius, damping_floor, max_step))
    target_c = jax.lax.stop_gradient(target)
    limits = [list(x) for x in (lo, hi, q_mid)]
    chain = finger_chain(kin, finger, dtype)
    solve = lambda q0: jnp.stack(_iterate(chain, target_c, list(q0), *limits, params, iterations))
    qs = jax.vmap(solve)(seeds)
    tips = jax.vmap(lambda q: finger_tip(kin, finger, q))(qs)
    residuals = safe_norm(tips - target_c)
    solved = residuals < tol
    t3 = sum((qs[:, j] - q_mid[j]) ** 2 for j in range(qs.shape[1]))
    score = jnp.where(solved, t3, 1e3 + residuals)
    if q_init is not None:
        score = score.at[0].set(jnp.where(solved[0], -1.0, score[0]))
    best = jnp.argmin(score)
    q_star = _pick(best, qs)
    q_star = jax.lax.stop_gradient(q_star)
    q = _with_implicit_derivative(kin, finger, target, q_star, lo, hi, q_mid)
    residual = safe_norm(finger_tip(kin, finger, q) - target)  # differentiable in target
    # Success is the winning seed's (the same value): `residual < tol` came out False for
    # residuals of 1e-8 in 137 of 10,000 rows of the evaluator in `lax.map` chunks, at LLVM -O2
    # only, on this CPU with jax 0.10.2 (a miscompile; benchmarks.evaluate's chunk check).
    return IKResult(q=q, residual=residual, success=_pick(best, solved))


def hand_ik(
    kin: FingerChains,
    fingers: jax.Array,
    targets: jax.Array,
    q_init: jax.Array | None = None,
    **options,
) -> IKResult:
    """`finger_ik` vmapped over K (finger, target) pairs.

    Shapes: fingers (K,) int, targets (K, 3), q_init (K, J) → IKResult with q (K, J),
    residual (K,), success (K,).
    """
    solve = lambda f, t, q0: finger_ik(kin, f, t, q0, **options)
    return jax.vmap(solve)(fingers, targets, q_init)
