"""Grasp quality (T1, T2, T3), constraints and the fitness of a whole population.

For one grasp (three contacts held by three fingers):

* T1 = ½ FᵀF = ½ Σ‖f_i‖², the contact forces of the force QP (`forces.contact_forces`);
* T2 = w1 + w2 + w3, the grasping fingers' manipulability √det(J Jᵀ);
* T3 = Σ_ij (q_ij − q_avg,ij)², the distance of the 12 grasping joints from mid-range.

Normalisation (§3.1): c1 = (T1max − T1)/(T1max − T1min), c2 = (T2 − T2min)/(T2max − T2min),
c3 = (T3max − T3)/(T3max − T3min), each larger when better. The paper writes
F_paper = A1·c1 + A2·c2 + A3·c3 yet calls the smallest value the best; we keep "smaller is
better" and rank exactly as the paper's formula intends by minimising

    F = (A1 + A2 + A3) − F_paper
      = A1·(T1 − T1min)/ΔT1 + A2·(T2max − T2)/ΔT2 + A3·(T3 − T3min)/ΔT3,

so the GA maximises F_paper. The terms are not clipped: a grasp better than the sampled bounds
scores below 0 in that term. An infeasible grasp has F = +inf and at least one reason bit.

Beyond the paper (the planner's lookahead): a problem with H ahead poses of its task adds
A4·(1 − reach/H), where `reach` counts the poses the grasp follows before a finger's IK fails
or a joint comes to its limit, so that the GA prefers grasps that let the task go on.

`evaluate_one` is two stages: `screen_one` (decoding, rays, IK, joint limits, collisions,
forbidden regions, force closure) and `finish_one` (the force QP, T1-T3, the gait's holds,
the lookahead, the fitness). The GA's fitness finishes only the grasps that pass the screening
(`synthesis.population_fitness`); `evaluate` finishes all, with every reason that applies.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import backend, closure, collision, forces, hand, ik, objects
from jaxgrasp import chromosome as chrom

#: Reason bits of an infeasible grasp, in the order of `REASONS`.
REASONS = (
    "not_finite",
    "centre_outside",
    "ray_miss",
    "ik_failed",
    "joint_limit",
    "forbidden_region",
    "collision_object",
    "collision_fingers",
    "collision_palm",
    "no_force_closure",
    "qp_infeasible",
    "qp_not_converged",
    "gait_hold",
    "gait_clash",
)
REASON_BIT = {name: 1 << i for i, name in enumerate(REASONS)}


def reason_names(bits: int) -> list[str]:
    """The names of the reasons set in `bits`."""
    return [name for name, bit in REASON_BIT.items() if int(bits) & bit]


class Evaluation(NamedTuple):
    """Everything computed for one grasp (a leading batch axis N when batched).

    fitness: Shape (), +inf when infeasible. feasible: Shape () bool.
    reasons: Shape () int32, bits of `REASONS`.
    t1, t2, t3: Shape (), the raw criteria. costs: Shape (3,), normalised cost terms.
    contacts_object, normals_object: Shape (3, 3), points and outward normals, object frame.
    contacts_hand, normals_hand: Shape (3, 3), the same in the hand frame.
    q: Shape (3, J), the grasping fingers' joints. q_full: Shape (F·J,), the whole hand.
    ik_residual: Shape (3,) (m). manipulability: Shape (3,).
    forces: Shape (3, 3), each finger's force on the object, hand frame.
    force_closure: Shape () bool. closure_margin: Shape (). qp_status: Shape () int.
    min_clearance: Shape (), smallest clearance among checked capsule pairs (m).
    reach: Shape () int32, how many of the problem's ahead poses the grasp follows (`reach`;
      0 when the problem has none).
    """

    fitness: jnp.ndarray
    feasible: jnp.ndarray
    reasons: jnp.ndarray
    t1: jnp.ndarray
    t2: jnp.ndarray
    t3: jnp.ndarray
    costs: jnp.ndarray
    contacts_object: jnp.ndarray
    normals_object: jnp.ndarray
    contacts_hand: jnp.ndarray
    normals_hand: jnp.ndarray
    q: jnp.ndarray
    q_full: jnp.ndarray
    ik_residual: jnp.ndarray
    manipulability: jnp.ndarray
    forces: jnp.ndarray
    force_closure: jnp.ndarray
    closure_margin: jnp.ndarray
    qp_status: jnp.ndarray
    min_clearance: jnp.ndarray
    reach: jnp.ndarray


def external_wrench(problem) -> tuple[jnp.ndarray, jnp.ndarray]:
    """The wrench on the object (weight + extra) about its centre of mass, and that centre.

    Shape: (6,), (3,), hand frame.
    """
    obj = problem.obj
    com = objects.to_hand(obj, obj.shape.com())
    weight = obj.mass * problem.gravity
    return problem.extra_wrench.at[:3].add(weight), com


def holding(problem, points: jnp.ndarray, normals: jnp.ndarray):
    """Whether three contacts (object frame, (3, 3) each) hold the object alone.

    Force closure with at least `problem.min_closure_margin` and a solved force QP.
    Returns (ok, closure margin, forces (3, 3) hand frame).
    """
    obj = problem.obj
    p_h = jax.vmap(partial(objects.to_hand, obj))(points)
    n_h = jax.vmap(partial(objects.rotate_to_hand, obj))(normals)
    fc, margin = closure.force_closure(p_h, -n_h, obj.mu)
    wrench, com = external_wrench(problem)
    qp = forces.contact_forces(p_h, -n_h, obj.mu, wrench, com, config=problem.force_config)
    holds = fc & (margin >= problem.min_closure_margin) & (qp.status == forces.SOLVED)
    return holds, margin, qp.forces


def _holds_fail(problem, points: jnp.ndarray, normals: jnp.ndarray) -> jnp.ndarray:
    """Whether an active grasp of `problem.holds` (gait intermediates) cannot hold, with the
    new contacts `points`, `normals` (object frame, (3, 3) each). Shape ()."""
    pool_p = jnp.concatenate([points, problem.kept_points, problem.leaving_point[None]])
    pool_n = jnp.concatenate([normals, problem.kept_normals, problem.leaving_normal[None]])
    ok = jax.vmap(lambda rows: holding(problem, pool_p[rows], pool_n[rows])[0])(problem.holds)
    return jnp.any(problem.holds_active & ~ok)


def gait_clash(problem, new: hand.Capsules) -> jnp.ndarray:
    """Whether a finger placed early meets a finger not yet moved, during the regrasp gait.

    new: the capsules of the new grasp's posture. Finger a stands at its new posture while
    finger b is still at its current one (`problem.q_rest`) where `problem.placed_before[a, b]`;
    their links must keep `problem.margin`. Shape () bool.
    """
    old = hand.link_capsules(problem.kin, problem.q_rest.reshape(-1))
    pair_i, pair_j = problem.capsule_pairs
    early = jnp.concatenate([pair_i, pair_j])  # both orders: either capsule may be the new one
    late = jnp.concatenate([pair_j, pair_i])
    k = new.radius.shape[0]
    gap = collision.finger_clearances(
        jnp.concatenate([new.p0, old.p0]), jnp.concatenate([new.p1, old.p1]),
        jnp.concatenate([new.radius, old.radius]), early, late + k)
    applies = problem.placed_before[new.finger_of[early], new.finger_of[late]]
    return jnp.any(applies & (gap < problem.margin))


def cost_terms(problem, t: jnp.ndarray) -> jnp.ndarray:
    """Normalised cost terms (1 − c1, 1 − c2, 1 − c3) of T = (T1, T2, T3). Shape: (3,)."""
    span = problem.t_hi - problem.t_lo
    smaller_better = jnp.array([1.0, -1.0, 1.0], dtype=t.dtype)
    anchor = jnp.where(smaller_better > 0, problem.t_lo, problem.t_hi)
    return smaller_better * (t - anchor) / span


def clearances(problem, q_full: jnp.ndarray, touching: jnp.ndarray):
    """Smallest clearances (object, finger–finger, palm–object) of a hand posture (F, J).

    `touching` (Shape (F,) bool) marks the fingers whose tips are on the object: their tip
    spheres are exempt from the object check, and their distal links (the fingertip body, which
    may touch at the contact) count only when they penetrate: their clearance is reported as
    `margin` unless negative. Shape: (), (), ().
    """
    return capsule_clearances(problem, hand.link_capsules(problem.kin, q_full.reshape(-1)),
                              touching)


def capsule_clearances(problem, caps: hand.Capsules, touching: jnp.ndarray):
    """`clearances` of a posture's capsules (`hand.link_capsules`)."""
    to_obj = collision.object_clearances(problem.obj, caps.p0, caps.p1, caps.radius)
    palm = caps.finger_of < 0
    at_contact = jnp.where(palm, False, touching[caps.finger_of])
    distal = at_contact & (caps.link == problem.kin.n_joints - 1)
    to_obj = jnp.where(distal & (to_obj >= -problem.ik_tol), jnp.maximum(to_obj, problem.margin),
                       to_obj)
    obj_gap = jnp.where((caps.is_tip & at_contact) | palm, jnp.inf, to_obj)
    palm_gap = jnp.where(palm, to_obj, jnp.inf)
    pair_i, pair_j = problem.capsule_pairs
    finger_gap = collision.finger_clearances(caps.p0, caps.p1, caps.radius, pair_i, pair_j)
    return jnp.min(obj_gap), jnp.min(finger_gap), jnp.min(palm_gap)


def _flag(name: str, cond) -> jnp.ndarray:
    return jnp.where(cond, REASON_BIT[name], 0).astype(jnp.int32)


def _finger_arrays(problem, fingers):
    """The fingers' tip radii (3,) and joint limits (3, J), in the problem's dtype (the hand's
    arrays are float64 NumPy: x64 or not)."""
    dtype, kin = problem.q_rest.dtype, problem.kin
    return tuple(jnp.asarray(a, dtype)[fingers] for a in (kin.tip_radius, kin.q_lo, kin.q_hi))


def evaluate_contacts(
    problem, fingers, contacts: chrom.Contacts, q_init: jnp.ndarray | None = None
) -> Evaluation:
    """Evaluate three contacts (object frame) held by `fingers` (Shape (3,) int), one grasp.

    `q_init` (Shape (3, J)) warm-starts the IK (the planner's tracking); mid-range otherwise.
    The problem's `kept` roles start from their posture in `q_rest` (at a regrasp, the hand's
    current one), so a finger that keeps its contact keeps its posture.
    """
    return _finish_contacts(problem, fingers, _screen_contacts(problem, fingers, contacts, q_init))


def _screen_contacts(problem, fingers, contacts: chrom.Contacts, q_init) -> Evaluation:
    """The checks of `evaluate_contacts` before the force QP: rays, IK, joint limits,
    collisions, forbidden regions, force closure. Its reasons are theirs; the fitness is inf
    and the QP's and manipulability's fields are zero until `_finish_contacts`."""
    obj, kin = problem.obj, problem.kin
    radius, lo, hi = _finger_arrays(problem, fingers)
    q_mid = 0.5 * (lo + hi)
    bits = jnp.zeros((), jnp.int32)

    points_h = jax.vmap(partial(objects.to_hand, obj))(contacts.points)
    normals_h = jax.vmap(partial(objects.rotate_to_hand, obj))(contacts.normals)
    targets = points_h + radius[:, None] * normals_h
    # A missed ray's "contact" is the grasp centre, which may lie anywhere (out-of-bounds
    # chromosomes): that finger aims at the object's origin instead (the grasp fails anyway).
    targets = jnp.where(contacts.hit[:, None], targets, obj.pos)
    # Without q_init, q0 is the mid-range seed (or a kept role's posture in its place): the
    # restarts leave theirs out, so that no seed runs twice.
    restarts = problem.ik_restarts + (q_init is None)
    solve = jax.vmap(lambda f, t, q0: ik.finger_ik(kin, f, t, q0, iterations=problem.ik_iterations,
                                                   restarts=restarts, tol=problem.ik_tol,
                                                   mid_seed=q_init is not None))
    q0 = q_mid if q_init is None else q_init
    q0 = jnp.where(problem.kept[:, None], problem.q_rest[fingers], q0)
    sol = solve(fingers, targets, q0)
    q = sol.q
    near_limit = jnp.any((q - lo < problem.limit_margin) | (hi - q < problem.limit_margin))
    bits |= _flag("ray_miss", ~jnp.all(contacts.hit))
    bits |= _flag("ik_failed", ~jnp.all(sol.success))
    bits |= _flag("joint_limit", near_limit)

    q_full = problem.q_rest.at[fingers].set(q)
    touching = jnp.zeros(q_full.shape[0], bool).at[problem.free_finger].set(
        problem.free_touching).at[fingers].set(True)
    caps = hand.link_capsules(problem.kin, q_full.reshape(-1))
    obj_gap, finger_gap, palm_gap = capsule_clearances(problem, caps, touching)
    bits |= _flag("collision_object", obj_gap < problem.margin)
    bits |= _flag("collision_fingers", finger_gap < problem.margin)
    bits |= _flag("collision_palm", palm_gap < problem.margin)
    if problem.check_holds:
        bits |= _flag("gait_clash", gait_clash(problem, caps))
    forbidden = jax.vmap(lambda p, n: objects.forbidden_mask(obj, p, n))(
        contacts.points, contacts.normals
    )
    bits |= _flag("forbidden_region", jnp.any(forbidden))

    fc, margin = closure.force_closure(points_h, -normals_h, obj.mu)
    bits |= _flag("no_force_closure", ~fc | (margin < problem.min_closure_margin))
    zero = jnp.zeros((), points_h.dtype)
    return Evaluation(
        fitness=jnp.full((), jnp.inf, points_h.dtype),
        feasible=jnp.zeros((), bool),
        reasons=bits,
        t1=zero,
        t2=zero,
        t3=zero,
        costs=jnp.zeros(3, points_h.dtype),
        contacts_object=contacts.points,
        normals_object=contacts.normals,
        contacts_hand=points_h,
        normals_hand=normals_h,
        q=q,
        q_full=q_full.reshape(-1),
        ik_residual=sol.residual,
        manipulability=jnp.zeros(3, points_h.dtype),
        forces=jnp.zeros((3, 3), points_h.dtype),
        force_closure=fc,
        closure_margin=margin,
        qp_status=jnp.zeros((), jnp.int32),
        min_clearance=jnp.minimum(jnp.minimum(obj_gap, finger_gap), palm_gap),
        reach=jnp.zeros((), jnp.int32),
    )


def _finish_contacts(problem, fingers, screened: Evaluation) -> Evaluation:
    """`evaluate_contacts` of a `_screen_contacts` result: the force QP, manipulability, T1,
    T2, T3 and the fitness."""
    points_h, normals_h, q = screened.contacts_hand, screened.normals_hand, screened.q
    _, lo, hi = _finger_arrays(problem, fingers)
    wrench, com = external_wrench(problem)
    qp = forces.contact_forces(
        points_h, -normals_h, problem.obj.mu, wrench, com, config=problem.force_config
    )
    bits = screened.reasons
    infeasible = (qp.status == forces.INFEASIBLE) | (qp.status == forces.DEGENERATE)
    bits |= _flag("qp_infeasible", infeasible)
    bits |= _flag("qp_not_converged", qp.status == forces.NOT_CONVERGED)

    jac = jax.vmap(lambda f, qi: hand.finger_tip_jacobian(problem.kin, f, qi))(fingers, q)
    w = jax.vmap(hand.manipulability)(jac)
    t = jnp.stack([qp.t1, jnp.sum(w), jnp.sum((q - 0.5 * (lo + hi)) ** 2)])
    finite = jnp.all(jnp.isfinite(t)) & jnp.all(jnp.isfinite(points_h))
    bits |= _flag("not_finite", ~finite)
    t = jnp.where(jnp.isfinite(t), t, 0)
    costs = cost_terms(problem, t)
    feasible = bits == 0
    return screened._replace(
        fitness=jnp.where(feasible, problem.weights @ costs, jnp.inf), feasible=feasible,
        reasons=bits, t1=t[0], t2=t[1], t3=t[2], costs=costs, manipulability=w,
        forces=qp.forces, qp_status=qp.status)


def reach(problem, fingers, contacts: chrom.Contacts, q: jnp.ndarray) -> jnp.ndarray:
    """How many of the task's next poses (`problem.ahead_pos`, `ahead_quat`) a grasp follows.

    The contacts (object frame) stay fixed on the object; at each pose in turn every finger's
    IK, warm-started from the previous pose (`q`, Shape (3, J), first), must converge with
    the joints `limit_margin` inside their limits. Counts the poses before the first failure.
    Shape () int32.
    """
    kin = problem.kin
    radius, lo, hi = _finger_arrays(problem, fingers)
    solve = jax.vmap(lambda f, t, q0: ik.finger_ik(kin, f, t, q0, restarts=0,
                                                   iterations=problem.ik_iterations,
                                                   tol=problem.ik_tol))

    def step(carry, pose):
        q, alive, count = carry
        obj = dataclasses.replace(problem.obj, pos=pose[0], quat=pose[1])
        points = jax.vmap(partial(objects.to_hand, obj))(contacts.points)
        normals = jax.vmap(partial(objects.rotate_to_hand, obj))(contacts.normals)
        sol = solve(fingers, points + radius[:, None] * normals, q)
        room = jnp.minimum(sol.q - lo, hi - sol.q)
        inside = jnp.all(room >= problem.limit_margin)
        alive = alive & jnp.all(sol.success) & inside
        return (sol.q, alive, count + alive.astype(jnp.int32)), None

    start = (q, jnp.ones((), bool), jnp.zeros((), jnp.int32))
    return jax.lax.scan(step, start, (problem.ahead_pos, problem.ahead_quat))[0][2]


def decode(problem, chromosome: jnp.ndarray) -> chrom.Contacts:
    """The contacts of one chromosome (Shape (7,)), the problem's kept roles in place."""
    contacts = chrom.decode(problem.obj.shape, chromosome)
    kept = problem.kept
    return chrom.Contacts(jnp.where(kept[:, None], problem.kept_points, contacts.points),
                          jnp.where(kept[:, None], problem.kept_normals, contacts.normals),
                          contacts.hit | kept)


@backend.jit
def evaluate_one(problem, chromosome: jnp.ndarray) -> Evaluation:
    """Decode one chromosome (Shape (7,)) and evaluate it with the problem's fingers.

    `finish_one(problem, screen_one(problem, chromosome))`. Jitted so that its trace is made
    once per problem structure and reused by every program that vmaps it (the verification,
    `evaluate_batch`); XLA inlines it.
    """
    return finish_one(problem, screen_one(problem, chromosome))


@backend.jit
def screen_one(problem, chromosome: jnp.ndarray) -> Evaluation:
    """The checks of `evaluate_one` before the force QP (decoding, rays, IK, joint limits,
    collisions, forbidden regions, force closure): an `Evaluation` whose reasons are theirs,
    its fitness inf. A grasp with a reason here is infeasible whatever `finish_one` finds."""
    finite = jnp.all(jnp.isfinite(chromosome))
    safe = jnp.where(finite, chromosome, 0.5 * (problem.gene_lo + problem.gene_hi))
    in_bounds = jnp.all((safe >= problem.gene_lo) & (safe <= problem.gene_hi))
    ev = _screen_contacts(problem, problem.fingers, decode(problem, safe), None)
    inside = chrom.centre_inside(problem.obj.shape, safe) & in_bounds
    extra = _flag("not_finite", ~finite) | _flag("centre_outside", ~inside)
    return ev._replace(reasons=ev.reasons | extra)


@backend.jit
def finish_one(problem, screened: Evaluation) -> Evaluation:
    """`evaluate_one` of a `screen_one` result: the force QP, T1, T2, T3, the gait's holds, the
    lookahead's reach and the fitness."""
    ev = _finish_contacts(problem, problem.fingers, screened)
    bits = ev.reasons
    if problem.check_holds:
        bits |= _flag("gait_hold", _holds_fail(problem, ev.contacts_object, ev.normals_object))
    feasible = bits == 0
    score = ev.fitness
    horizon = problem.ahead_pos.shape[0]
    if horizon:
        contacts = chrom.Contacts(ev.contacts_object, ev.normals_object, jnp.ones(3, bool))
        steps = reach(problem, problem.fingers, contacts, ev.q)
        score = score + problem.reach_weight * (1 - steps / horizon)
        ev = ev._replace(reach=steps)
    return ev._replace(reasons=bits, feasible=feasible, fitness=jnp.where(feasible, score, jnp.inf))


#: One compiled `jit(vmap(evaluate_one))` per batch shape: use it directly for large fixed N.
evaluate_batch = backend.jit(jax.vmap(evaluate_one, in_axes=(None, 0)))
#: `evaluate` pads host batches to a multiple of this, so one compiled kernel serves every N.
CHUNK = 256


def evaluate(problem, chromosomes: jnp.ndarray, *, chunk: int = CHUNK) -> Evaluation:
    """Evaluate chromosomes (Shape (N, 7)) with `evaluate_batch` in chunks of `chunk`.

    Padding rows (the gene mid-point) are dropped; results equal one `evaluate_batch` call.
    """
    x = jnp.asarray(chromosomes, dtype=problem.gene_lo.dtype).reshape(-1, 7)
    n = x.shape[0]
    padded = -(-max(n, 1) // chunk) * chunk
    fill = jnp.broadcast_to(0.5 * (problem.gene_lo + problem.gene_hi), (padded - n, 7))
    x = jnp.concatenate([x, fill])
    parts = [evaluate_batch(problem, x[i : i + chunk]) for i in range(0, padded, chunk)]
    return jax.tree.map(lambda *xs: jnp.concatenate(xs)[:n], *parts)


def estimate_bounds(problem, key: jax.Array, n: int = 4096) -> tuple[jnp.ndarray, jnp.ndarray]:
    """T_min, T_max of (T1, T2, T3): robust extremes over the feasible ones of `n` samples.

    The bounds are the 2nd and 98th percentiles of each term over the feasible samples (drawn
    like the GA's initial population): near-degenerate grasps need forces orders of magnitude
    above the rest, and a plain max would squash every other grasp's T1 term to ~0. Falls
    back to (0, 1) when fewer than two feasible samples exist; a term whose samples are all
    equal gets a span of 1e-6 relative so the normalisation stays finite.
    Shape: (3,), (3,).
    """
    samples = chrom.sample(key, problem.obj.shape, n, problem.gene_lo, problem.gene_hi,
                           problem.nominal_angles, problem.angle_spread)
    ev = evaluate(problem, samples)
    t = np.stack([np.asarray(ev.t1), np.asarray(ev.t2), np.asarray(ev.t3)], axis=1)
    ok = np.asarray(ev.feasible)
    if ok.sum() < 2:
        lo, hi = np.zeros(3), np.ones(3)
    else:
        lo, hi = np.percentile(t[ok], 2, axis=0), np.percentile(t[ok], 98, axis=0)
        hi = np.maximum(hi, lo + 1e-6 * np.maximum(np.abs(lo), 1e-9))
    dtype = problem.gene_lo.dtype
    return jnp.asarray(lo, dtype), jnp.asarray(hi, dtype)
