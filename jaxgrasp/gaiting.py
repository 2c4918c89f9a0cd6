"""The regrasp planner: track the task until a limit, regrasp with the GA, gait, go on.

Tracking (§2.1): three fingers hold the object at contacts fixed on the object (no rolling, no
sliding) while its pose follows the task; every step solves the grasping fingers' IK
warm-started from the step before (one `lax.scan`) and checks joint limits, IK, collisions,
force closure and the force QP under gravity fixed in the hand frame. The first violation
stops tracking and is reported (finger, joint, amplitude).

Regrasp: at the last feasible pose the GA synthesises new grasps (`synthesis.synthesize_many`,
one batch) for every regrasp option (`regrasp_options`): the free finger takes over the role
of a finger that leaves, and each staying finger keeps its contact or is relocated. Kept
contacts are fixed in the GA's problem (`GraspProblem.kept`), and the grasps the gait passes
through while a staying finger is relocated are constraints of the GA (`GraspProblem.holds`):
a candidate is one the gait can reach.

Finger gaiting (Hong et al.'s finger rewind, as in the paper's Fig. 13): the free finger is
placed on its new contact, the relocated fingers move one at a time (lift, move to above the
new contact, place: straight in joint space, else through higher waypoints, else through
the home posture, whichever way is clear first), and the leaving finger is lifted last (to
its home posture when the way there is clear, else it stays at its lift-off waypoint) and
becomes the free finger. A relocated finger lands in the posture the GA evaluated.
While a finger is in the air the other three hold the object: they must be in force closure
with feasible forces (the evaluator's test), within joint limits and collision-free; each
moving finger's path through its waypoints is checked for collisions at sampled points. The
thumb (P1) never leaves the grasp; when it is the limiting finger it is relocated like the
others, after the free finger is placed, while the three other fingers hold the object by
themselves. Every candidate's sequence is checked in one batched call; each candidate with a
feasible sequence is tracked ahead through the next window of the task (one batched scan)
and must go on for at least one step. The choice: fewest moves, then GA fitness, then the
closure margin; with `lookahead` (beyond the paper), the GA itself scores how far each grasp
follows the task (`fitness.reach`) and the candidate that goes furthest comes first.

When no regrasp is feasible at the limit (a finger at its limit may leave no room for the
one that replaces it), the planner goes back a few tracked steps and tries there.

Progress (limits, regrasps, retreats, elapsed time) goes to the ``jaxgrasp.gaiting`` logger
at level INFO; `jaxgrasp plan` prints it on stderr.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import numbers
import time
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import backend, fitness, ga, ik, objects, records, synthesis
from jaxgrasp import chromosome as chrom
from jaxgrasp.errors import ParameterError
from jaxgrasp.geometry import axis_angle_quat, quat_mul, quat_to_mat
from jaxgrasp.hand import finger_tip
from jaxgrasp.plan import (
    Limit,
    Plan,
    Rotate,
    Step,
    Task,
    Translate,
    format_amplitude,
    make_summary,
)
from jaxgrasp.problem import at_pose, other_assignments, with_fingers

_log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Planner settings (static).

    regrasp_runs: GA runs per regrasp option (their final and initial populations are the
      candidates).
    candidates: how many of the best candidates the gaiting search examines.
    lift_height: lift-off height above a contact along its normal (m).
    path_samples: collision samples per path segment.
    lookahead: prefer grasps that can continue the task furthest (beyond the paper): the GA
      scores how far each grasp of its population follows the task's next poses (every
      `reach_stride`-th of the next `window`, weight `reach_weight`; `fitness.reach`), and the
      gaiting search takes the candidate that tracks furthest.
    max_regrasps: give up after this many regrasps.
    max_in_place: regrasps allowed in a row at one pose when no new grasp can go on at once
      (the next regrasp starts from the new grasp there).
    retreat_steps, max_retreats: when no regrasp is found at a limit, go back this many
      tracked steps (never past the last regrasp) and try there, up to `max_retreats` times:
      a finger at its limit may leave no room for the one that replaces it. When none works
      the plan ends at the furthest tracked pose.
    attempts: plans made from the start of the task, each with another key
      (`fold_in(key, a)` for attempt a >= 1), while they stop short: the first that completes
      is kept, else the one that went furthest; a plan given an infeasible initial grasp is
      made once (its failure is the same on any key). A plan is random (the GA's draws): a grasp
      chosen at one regrasp may lead to a limit with no feasible regrasp, where another key's
      does not (the Allegro's 90° of the Ø 30 mm cylinder held by th, mf and rf, session 24:
      seed 0 stopped at 74°, seed 1 completed).
    reassign: when every attempt stops short, plan once more with each other finger
      assignment, the thumb kept at P1 (`problem.other_assignments`, `problem.with_fingers`:
      the first assignment's normalisation bounds kept); the summary names the fingers of
      the plan kept. On by default, so a problem's fingers are the first assignment tried:
      turn it off to keep them (the CLI does with `--fingers`). Never when an initial grasp
      is given (it fixes the fingers). The Allegro's default (th, ff, rf; mf free) stops at
      58° of the Ø 30 mm cylinder's 90°, where th, mf and rf complete (session 27).
    min_closure_margin: the least force-closure margin of every holding grasp (tracked,
      synthesised and in the gait; `GraspProblem.min_closure_margin`): grasps at the very edge
      of force closure hold in theory only.
    window: tracking (and lookahead) steps per compiled scan.
    ga: the GA's configuration: the paper's, capped at 40 generations (the paper reports its
      GA stable after about 30; ours, to its stability stop, runs a median 172 on the
      cylinder, so most regrasp runs end at the cap) and 32 rounds of initial draws. A batch
      of runs lasts as long as its slowest run, and most regrasp options find no feasible
      grasp at all: a run that has found none in 32 rounds (768 draws) gives up, and one
      that found some starts from those (repeated). On the 180° demo (session 25,
      `benchmarks/results/plan-ga-generations-session25-cpu.log` and
      `plan-ga-initial-rounds-session25-cpu.log`): seeds 1-3 with 100 generations 37.0 /
      42.4 / 48.8 s, with 40 generations 24.8 / 20.1 / 31.6 s; then seeds 4-7 and 1,
      interleaved in one process, 64 initial rounds 26.2 / 18.5 / 24.5 / 26.1 / 23.7 s
      against 32 rounds 15.3 / 13.8 / 15.3 / 17.6 / 18.1 s; every plan complete with 5-7
      regrasps (one run per option instead of two: one plan of three stopped short).
    """

    regrasp_runs: int = 2
    candidates: int = 24
    lift_height: float = 0.01
    path_samples: int = 6
    lookahead: bool = True
    reach_stride: int = 4
    reach_weight: float = 1.0
    max_regrasps: int = 40
    max_in_place: int = 2
    min_closure_margin: float = 0.01
    retreat_steps: int = 4
    max_retreats: int = 6
    attempts: int = 2
    reassign: bool = True
    window: int = 32
    ga: ga.GAConfig = dataclasses.field(
        default_factory=lambda: ga.GAConfig.paper().replace(max_generations=40,
                                                            max_init_retries=31)
    )

    def __post_init__(self):
        at_least = {"regrasp_runs": 1, "candidates": 1, "path_samples": 1, "reach_stride": 1,
                    "max_regrasps": 0, "max_in_place": 0, "retreat_steps": 1,
                    "max_retreats": 0, "attempts": 1, "window": 1}
        for name, least in at_least.items():
            value = getattr(self, name)
            if not (isinstance(value, numbers.Integral) and value >= least):
                raise ParameterError(f"PlannerConfig: {name} must be an integer >= {least}, "
                                     f"got {value!r}")
        for name in ("lift_height", "reach_weight", "min_closure_margin"):
            if not getattr(self, name) >= 0:  # also rejects NaN
                raise ParameterError(f"PlannerConfig: {name} must be >= 0, got "
                                     f"{getattr(self, name)!r}")


# --------------------------------------------------------------------------------------------
# Task poses
# --------------------------------------------------------------------------------------------


def task_poses(task: Task, pos0, quat0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Object poses along the task, one per step (the start excluded).

    Returns amplitude (S,), pos (S, 3), quat (S, 4).
    """
    amps, poss, quats = [], [], []
    pos, quat, done = np.asarray(pos0, float), np.asarray(quat0, float), 0.0
    for move in task.moves:
        n = max(1, int(np.ceil(move.amplitude / task.step - 1e-9)))
        for k in range(1, n + 1):
            s = k / n
            if isinstance(move, Rotate):
                axis = move.axis / np.linalg.norm(move.axis)
                dq = np.asarray(axis_angle_quat(jnp.asarray(axis), jnp.asarray(s * move.angle)))
                rot = np.asarray(quat_to_mat(jnp.asarray(dq)))
                poss.append(move.point + rot @ (pos - move.point))
                quats.append(np.asarray(quat_mul(jnp.asarray(dq), jnp.asarray(quat))))
            else:
                d = move.direction / np.linalg.norm(move.direction)
                poss.append(pos + s * move.distance * d)
                quats.append(quat)
            amps.append(done + s * move.amplitude)
        pos, quat, done = poss[-1], quats[-1], amps[-1]
    return np.asarray(amps), np.asarray(poss), np.asarray(quats)


# --------------------------------------------------------------------------------------------
# Tracking
# --------------------------------------------------------------------------------------------


def _track(problem, fingers, contacts, q0, pos, quat):
    def step(q, pose):
        ev = fitness.evaluate_contacts(at_pose(problem, *pose), fingers, contacts, q_init=q)
        return ev.q, ev

    return jax.lax.scan(step, q0, (pos, quat))[1]


track = backend.jit(_track)


def _track_holding(problem, q_rest, fingers, contacts, q0, pos, quat):
    return _track(problem.replace(q_rest=q_rest), fingers, contacts, q0, pos, quat)


#: Track many candidate grasps at once: the others' postures q_rest (K, F, J), fingers (K, 3),
#: contacts (K, ...), q0 (K, 3, J).
track_many = backend.jit(jax.vmap(_track_holding, in_axes=(None, 0, 0, 0, 0, None, None)))


def first_violation(feasible: np.ndarray) -> int:
    """Index of the first infeasible step (len if none)."""
    bad = np.flatnonzero(~np.asarray(feasible))
    return int(bad[0]) if bad.size else len(feasible)


# --------------------------------------------------------------------------------------------
# Gaiting search
# --------------------------------------------------------------------------------------------


class RegraspOptions(NamedTuple):
    """The new grasps a regrasp may aim at (host arrays, a leading option axis O).

    fingers: (O, 3) the new grasp's fingers by role. kept: (O, 3) bool, the roles whose
    finger stays on its contact. leaving: (O,) the finger that leaves the grasp.
    movers: (O, 4) the fingers moved in order, unused moves -1.
    holds, holds_active: (O, 2, 3), (O, 2) the grasps passed through while a staying finger
    is relocated, as `GraspProblem.holds` rows.
    """

    fingers: np.ndarray
    kept: np.ndarray
    leaving: np.ndarray
    movers: np.ndarray
    holds: np.ndarray
    holds_active: np.ndarray


#: Pool row of the leaving finger's contact in `GraspProblem.holds` (after P1–P3 decoded and
#: the three kept contacts).
LEAVING_ROW = 6


def regrasp_options(old_fingers, free: int) -> RegraspOptions:
    """Every new grasp a regrasp may aim at, with its move order.

    The finger at P1 (the thumb) always stays in the grasp; the free finger takes over the
    role of one of the two others, which leaves. The free finger is placed first; then each
    staying finger either keeps its contact or is relocated (lift, move through a lift-off
    waypoint, place), in a given order; the leaving finger is lifted last. Per leaving finger,
    five options: substitution (2 moves), the other finger relocated (3), the thumb relocated
    (3; the three fingers then hold the object alone), both relocated in either order (4).
    While a finger is relocated, the free finger's new contact, the leaving finger's contact
    and the other staying finger's (old or already moved) contact hold the object: the GA
    checks those grasps (`holds`), so its candidates can be reached.
    """
    old = [int(f) for f in old_fingers]
    rows = {name: [] for name in RegraspOptions._fields}
    for leaving in old[1:]:
        new = [free if f == leaving else f for f in old]
        staying = [f for f in new if f != free]
        for n in range(3):
            for moved in itertools.permutations(staying, n):
                holds = []
                for i, finger in enumerate(moved):
                    other = next(f for f in staying if f != finger)
                    row = new.index(other) + (0 if other in moved[:i] else 3)
                    holds.append([new.index(free), LEAVING_ROW, row])
                rows["fingers"].append(new)
                rows["kept"].append([f != free and f not in moved for f in new])
                rows["leaving"].append(leaving)
                rows["movers"].append([free, *moved, leaving] + [-1] * (2 - n))
                rows["holds"].append(holds + [[0, 0, 0]] * (2 - n))
                rows["holds_active"].append([True] * n + [False] * (2 - n))
    return RegraspOptions(*(np.asarray(rows[k], bool if k in ("kept", "holds_active")
                                       else np.int32) for k in RegraspOptions._fields))


def _holding(problem, holders, points, normals):
    """`fitness.holding` of the contacts (F, 3) of fingers `holders` (3,)."""
    return fitness.holding(problem, points[holders], normals[holders])


def _finger_ik(problem, finger, point, normal, lift, q0):
    """Posture putting `finger`'s tip `lift` above `point` along `normal` (object frame).

    Returns (q, ok). At a contact (`lift` 0) ok means IK solved within the joint-limit margin.
    A lifted waypoint is best effort (a contact at the edge of the workspace often has no
    posture a full `lift` above it, and the nearest one has a joint at its limit): ok when the
    tip clears the surface by at least `LIFT_FRACTION` of `lift`.
    """
    obj, kin = problem.obj, problem.kin
    radius = kin.tip_radius[finger]
    target = objects.to_hand(obj, point) + (radius + lift) * objects.rotate_to_hand(obj, normal)
    sol = ik.finger_ik(kin, finger, target, q0, iterations=problem.ik_iterations,
                       tol=problem.ik_tol)
    lo, hi = kin.q_lo[finger], kin.q_hi[finger]
    inside = jnp.all((sol.q - lo >= problem.limit_margin) & (hi - sol.q >= problem.limit_margin))
    tip = objects.to_object(obj, finger_tip(kin, finger, sol.q))
    lifted = obj.shape.sdf(tip) - radius >= LIFT_FRACTION * lift
    return sol.q, jnp.where(lift > 0, lifted, inside & sol.success)


#: A lifted waypoint is accepted when the tip clears the surface by this fraction of the lift.
LIFT_FRACTION = 0.3


def _path_clear(problem, q_full, finger, waypoints, touching, n):
    """Whether `finger` moving through `waypoints` (W, J) stays clear, other fingers fixed.

    At the waypoints between the first and the last (those two touch the object) and at `n`
    points inside each segment: the object and the other fingers are never touched (a moving
    finger may pass within the collision margin of another), the palm is cleared by the margin.
    """
    s = jnp.linspace(0, 1, n + 2)[1:-1]
    a, b = waypoints[:-1], waypoints[1:]
    inside = (a[:, None] + s[None, :, None] * (b - a)[:, None]).reshape(-1, a.shape[-1])
    path = jnp.concatenate([waypoints[1:-1], inside])

    def clear(q):
        obj_gap, finger_gap, palm_gap = fitness.clearances(
            problem, q_full.at[finger].set(q), touching
        )
        return (obj_gap >= 0) & (finger_gap >= 0) & (palm_gap >= problem.margin)

    return jnp.all(jax.vmap(clear)(path))


def _posture_clear(problem, q_full, touching):
    obj_gap, finger_gap, palm_gap = fitness.clearances(problem, q_full, touching)
    m = problem.margin
    return (obj_gap >= m) & (finger_gap >= m) & (palm_gap >= m)


#: What each finger move checks, in the order of `_MoveRecord.checks`.
MOVE_CHECKS = ("holding grasp (closure + forces)", "lift-off reachable", "goal reachable",
               "path collision-free", "end posture collision-free")


class _MoveRecord(NamedTuple):
    """One finger move of a gaiting sequence (a leading axis per move when stacked)."""

    finger: jnp.ndarray
    holders: jnp.ndarray  # (3,) the fingers holding the object meanwhile
    forces: jnp.ndarray  # (3, 3) their forces
    margin: jnp.ndarray
    waypoints: jnp.ndarray  # (6, J): start, lift-off, two via postures, approach, goal
    points: jnp.ndarray  # (F, 3) contacts after the move
    touching: jnp.ndarray  # (F,) after the move
    holding: jnp.ndarray  # (F,) during the move
    was_touching: jnp.ndarray
    joins: jnp.ndarray
    checks: jnp.ndarray  # (5,) bool: hold, lift-off, reach, path, end posture (`MOVE_CHECKS`)


#: Off a contact (the lift-off and the approach waypoints, `_ways_off`): `lift` along the
#: normal, else `LOW_LIFT` lifts, else the contact posture opened toward home by each of
#: `RETRACTIONS` with its first joint (the abduction) kept, which moves the finger in its own
#: plane: a finger beside a neighbour meets it when it lifts along a normal that leans out of
#: that plane. Between them (`_transfer`): straight in joint space, else through postures
#: `HIGH_LIFT` lifts above both contacts, else through the home posture. The first clear way
#: is taken.
HIGH_LIFT = 3.0
LOW_LIFT = 0.3
RETRACTIONS = (0.2, 0.4)


def _transfer(problem, lift, n_samples, q_full, finger, touching, contacts, q_path):
    """The first clear way of one relocation, or the first way. Returns (waypoints (6, J),
    whether that way is clear and its approach posture reached).

    contacts: (start point, start normal, goal point, goal normal), object frame. q_path:
    (start, lift-off, goal, home) postures, Shape (J,) each.
    """
    p0, n0, p1, n1 = contacts
    q_start, q_up, q_goal, q_home = q_path
    downs, down_reached = _ways_off(problem, lift, finger, p1, n1, q_goal, q_home)
    approach = list(zip(downs, down_reached, strict=True))
    high_up = _finger_ik(problem, finger, p0, n0, HIGH_LIFT * lift, q_up)[0]
    high_down = _finger_ik(problem, finger, p1, n1, HIGH_LIFT * lift, downs[0])[0]
    ways, reached = [], []
    for via in ((q_up, None), (high_up, high_down), (q_home, q_home)):
        for q_down, down_ok in approach:
            ways.append(jnp.stack([q_start, q_up, via[0], q_down if via[1] is None else via[1],
                                   q_down, q_goal]))
            reached.append(down_ok)
    ways = jnp.stack(ways)
    clear = jax.vmap(lambda w: _path_clear(problem, q_full, finger, w, touching, n_samples))(ways)
    good = clear & jnp.stack(reached)
    return ways[jnp.argmax(good)], jnp.any(good)


def _lift_off(problem, lift, n_samples, q_full, finger, touching, point, normal, q_home):
    """The lift-off waypoint of a finger on `point`: the first of `_ways_off` whose way up,
    the waypoint included, is clear. Returns (posture (J,), found)."""
    q_start = q_full[finger]
    ups, reached = _ways_off(problem, lift, finger, point, normal, q_start, q_home)

    def clear(q):
        return _path_clear(problem, q_full, finger, jnp.stack([q_start, q, q]), touching,
                           n_samples)

    ok = jax.vmap(clear)(ups) & reached
    return ups[jnp.argmax(ok)], jnp.any(ok)


def _ways_off(problem, lift, finger, point, normal, q_contact, q_home):
    """Postures off a contact, in order of preference: `lift` along the normal, `LOW_LIFT`
    lifts, then `q_contact` opened toward home by each of `RETRACTIONS`, abduction kept.
    Returns (postures (4, J), reached (4,) bool)."""
    along = [_finger_ik(problem, finger, point, normal, h * lift, q_contact)
             for h in (1.0, LOW_LIFT)]
    opened = q_contact + (q_home - q_contact).at[0].set(0.0) * jnp.asarray(RETRACTIONS)[:, None]
    postures = jnp.concatenate([jnp.stack([q for q, _ in along]), opened])
    reached = jnp.concatenate([jnp.stack([ok for _, ok in along]),
                               jnp.ones(len(RETRACTIONS), bool)])
    return postures, reached


def _sequence(problem, lift, n_samples, state, new_fingers, movers, new_points, new_normals):
    """Check one gaiting sequence. Returns (ok, min margin, per-move records, final posture).

    state: contacts (F, 3), normals (F, 3) object frame, touching (F,), posture (F, J), and
    the home posture (F, J) a finger that leaves the grasp returns to, when it can; else it
    stays at its lift-off waypoint. A relocated finger's goal posture is the one the GA
    evaluated (IK from mid-range), reached by the first clear way (`_transfer`).
    """
    points, normals, touching, q_full, home = state
    dtype = points.dtype
    q_mid = 0.5 * (jnp.asarray(problem.kin.q_lo, dtype) + jnp.asarray(problem.kin.q_hi, dtype))

    def move(carry, mover):
        points, normals, touching, q_full, ok, worst = carry
        active = mover >= 0
        finger = jnp.maximum(mover, 0)
        joins = jnp.any(new_fingers == finger)
        role = jnp.argmax(new_fingers == finger)
        goal_p, goal_n = new_points[role], new_normals[role]
        holders_mask = touching.at[finger].set(False)
        holders = jnp.argsort(~holders_mask, stable=True)[:3]
        hold_ok, margin, hold_forces = _holding(problem, holders, points, normals)
        was_touching = touching[finger]
        q_start = q_full[finger]
        q_up, up_ok = _lift_off(problem, lift, n_samples, q_full, finger, holders_mask,
                                points[finger], normals[finger], home[finger])
        q_up = jnp.where(touching[finger], q_up, q_start)
        up_ok = up_ok | ~touching[finger]
        q_goal, goal_ok = _finger_ik(problem, finger, goal_p, goal_n, 0.0, q_mid[finger])
        new_touching = holders_mask.at[finger].set(joins)
        q_home = home[finger]
        to_home = jnp.stack([q_start, q_up, q_up, q_up, q_home, q_home])
        home_ok = (_path_clear(problem, q_full, finger, to_home, holders_mask, n_samples)
                   & _posture_clear(problem, q_full.at[finger].set(q_home), new_touching))
        q_away = jnp.where(home_ok, q_home, q_up)
        relocation, relocation_ok = _transfer(
            problem, lift, n_samples, q_full, finger, holders_mask,
            (points[finger], normals[finger], goal_p, goal_n),
            (q_start, q_up, q_goal, q_home))
        leaving = jnp.stack([q_start, q_up, q_up, q_up, q_away, q_away])
        waypoints = jnp.where(joins, relocation, leaving)
        reach_ok = jnp.where(joins, goal_ok, True)
        # The leaving finger's way is its lift-off (checked by `_lift_off`) or the way home.
        path_ok = jnp.where(joins, relocation_ok, up_ok | home_ok)
        next_points = jnp.where(joins, points.at[finger].set(goal_p), points)
        next_normals = jnp.where(joins, normals.at[finger].set(goal_n), normals)
        new_q = q_full.at[finger].set(waypoints[-1])
        end_ok = _posture_clear(problem, new_q, new_touching)
        move_ok = hold_ok & up_ok & reach_ok & path_ok & end_ok
        ok &= move_ok | ~active
        worst = jnp.where(active, jnp.minimum(worst, margin), worst)
        # An unused move (-1) leaves the state as it is.
        points = jnp.where(active, next_points, points)
        normals = jnp.where(active, next_normals, normals)
        touching = jnp.where(active, new_touching, touching)
        q_full = jnp.where(active, new_q, q_full)
        record = _MoveRecord(jnp.where(active, finger, -1), holders, hold_forces, margin,
                             waypoints, points, touching, holders_mask, was_touching, joins,
                             jnp.stack([hold_ok, up_ok, reach_ok, path_ok, end_ok]))
        return (points, normals, touching, q_full, ok, worst), record

    init = (points, normals, touching, q_full, jnp.array(True), jnp.array(jnp.inf, dtype))
    (*_, q_full, ok, worst), records = jax.lax.scan(move, init, movers)
    return ok, worst, records, q_full


@partial(backend.jit, static_argnames=("lift", "n_samples"))
def search_gaits(problem, state, new_fingers, movers, new_points, new_normals, lift, n_samples):
    """Every candidate's gaiting sequence (K) at once.

    new_fingers (K, 3), movers (K, M), new_points / new_normals (K, 3, 3) object frame.
    Returns ok (K,), min margin (K,), the move records (K, M, ...) and the hand's posture at
    the end (K, F, J).
    """
    seq = partial(_sequence, problem, lift, n_samples, state)
    return jax.vmap(seq)(new_fingers, movers, new_points, new_normals)


# --------------------------------------------------------------------------------------------
# The planner
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class _Grasp:
    fingers: np.ndarray  # (3,)
    points: np.ndarray  # (3, 3) object frame
    normals: np.ndarray  # (3, 3)
    q: np.ndarray  # (3, J)


#: The contacts of candidates (K, 7), each with its own problem's kept roles (K, ...).
_decode_candidates = backend.jit(jax.vmap(fitness.decode))


class _Builder:
    """Collects plan steps with the hand's finger names."""

    def __init__(self, hand):
        self.names = hand.finger_names
        self.steps: list[Step] = []

    def add(self, kind, amplitude, pos, quat, q_full, points, touching, forces_by_finger,
            fc, margin, finger=None, note=""):
        contacts = {n: (np.asarray(points[i]) if touching[i] else None)
                    for i, n in enumerate(self.names)}
        forces_ = {n: (None if forces_by_finger.get(i) is None else np.asarray(forces_by_finger[i]))
                   for i, n in enumerate(self.names)}
        self.steps.append(Step(
            kind=kind, amplitude=float(amplitude), object_pos=np.asarray(pos, float),
            object_quat=np.asarray(quat, float), q=np.asarray(q_full, float).reshape(-1),
            contacts=contacts, forces_hand=forces_, force_closure=bool(fc), margin=float(margin),
            finger=None if finger is None else self.names[int(finger)], note=note,
        ))


def _limit_of(hand, problem, ev, fingers, amplitude) -> Limit:
    """Which finger and joint stopped tracking (the joint nearest its limit)."""
    names = fitness.reason_names(int(ev.reasons))
    q = np.asarray(ev.q)
    lo, hi = np.asarray(problem.kin.q_lo)[fingers], np.asarray(problem.kin.q_hi)[fingers]
    room = np.minimum(q - lo, hi - q) / (hi - lo)
    i, j = np.unravel_index(np.argmin(room), room.shape)
    finger = int(fingers[i])
    return Limit(finger=hand.finger_names[finger], joint=hand.joint_names[finger][j],
                 amplitude=float(amplitude), reason=",".join(names) or "unknown")


def _window(arr, start, width):
    """`arr[start:start + width]`, padded with its last row to `width` rows."""
    part = arr[start : start + width]
    return np.concatenate([part, np.repeat(part[-1:], width - len(part), axis=0)])


def _contacts(grasp):
    return chrom.Contacts(jnp.asarray(grasp.points), jnp.asarray(grasp.normals),
                          jnp.ones(3, bool))


def initial_grasp(problem, key, config: PlannerConfig, ahead=None):
    """The best GA grasp at the start pose with the problem's fingers (batched runs).

    With `config.lookahead` and `ahead` (the first window of poses), the run whose best grasp
    tracks the task furthest wins (ties: fitness).
    """
    return _drive([_initial_grasp(problem, key, config, ahead)], config)[0]


def _initial_grasp(problem, key, config, ahead):
    runs, _ = yield GABatch(key, [with_ahead(problem, config, ahead)] * N_ASSIGNMENTS)
    fit = np.asarray(runs.evaluation.fitness)
    order = np.argsort(fit, kind="stable")
    if config.lookahead and ahead is not None and np.isfinite(fit).any():
        ev = runs.evaluation
        contacts = chrom.Contacts(ev.contacts_object, ev.normals_object,
                                  jnp.ones(fit.shape + (3,), bool))
        fingers = jnp.broadcast_to(problem.fingers, fit.shape + (3,))
        q_rest = jnp.broadcast_to(problem.q_rest, fit.shape + problem.q_rest.shape)
        evs = track_many(problem, q_rest, fingers, contacts, ev.q, *map(jnp.asarray, ahead))
        reach = np.array([first_violation(f) for f in np.asarray(evs.feasible)])
        reach = np.where(np.isfinite(fit), reach, -1)
        order = order[np.argsort(-reach[order], kind="stable")]
    return jax.tree.map(lambda x: np.asarray(x)[order[0]], runs)


def plan(hand, problem, task: Task, key: jax.Array, config: PlannerConfig | None = None,
         initial=None) -> Plan:
    """Plan `task` for `problem`'s object: track, regrasp and gait until done or stuck.

    `initial` (a `synthesis.Synthesis`) gives the first grasp; by default it is synthesised.
    Tracking runs in windows of `config.window` steps so one compiled scan serves any task.
    """
    config = config or PlannerConfig()
    return _attempts(hand, [problem], [task], [key], config, [initial])[0]


def plan_many(hand, problems, tasks, keys, config: PlannerConfig | None = None,
              initial=None) -> list[Plan]:
    """Plan many tasks in one call: `plan` of every (problem, task, key), their GA batches run
    together.

    problems, tasks, keys (and `initial`, a list of `synthesis.Synthesis` or None): one per
    plan; objects, poses, sizes, amplitudes and axes may differ. The plans advance in rounds:
    each runs its tracking and gait searches until it needs its next GA batch, then the
    batches of every plan still going whose problems share their static structure (hand,
    shape kind) run as one compiled batch (`synthesis.synthesize_many` of all their runs),
    padded to the group's number of plans (its first round's) so that every round reuses one
    compiled program.
    Each plan's GA runs are those `plan` makes alone (the same problems on the same keys), so
    its plan is the same up to floating-point round-off: XLA may compile a larger batch's
    arithmetic in another order, and the GA's choices then part (on this CPU two small plans'
    joint batch gave bit-identical plans, four demo plans' did not). Its `planning_time_s` is
    the wall time from its start to its end, the other plans' rounds included. On a GPU the
    rows of the joint batch run side by side; on a CPU the batch costs about its counted rows
    (`ga.evolve_many`), so joining plans gains little there.
    """
    config = config or PlannerConfig()
    initial = [None] * len(problems) if initial is None else list(initial)
    if not len(problems) == len(tasks) == len(keys) == len(initial):
        raise ParameterError(f"plan_many: {len(problems)} problems, {len(tasks)} tasks, "
                             f"{len(keys)} keys and {len(initial)} initial grasps: one each")
    return _attempts(hand, problems, tasks, keys, config, initial)


def _attempts(hand, problems, tasks, keys, config, initial) -> list[Plan]:
    """The plans of `_plan` (driven together); those that stop short are planned again from
    the start as `_schedule` says, the first that completes kept, else the furthest."""
    best, spent, made = [None] * len(problems), [0.0] * len(problems), [0] * len(problems)
    schedules = [_schedule(hand, *args, config)
                 for args in zip(problems, keys, initial, strict=True)]
    rank = lambda plan: (plan.summary.completed, plan.summary.amplitude_reached)  # noqa: E731
    todo = list(range(len(problems)))
    for attempt in itertools.count():
        todo = [i for i in todo if attempt < len(schedules[i])]
        if not todo:
            break
        tries = {}
        for i in todo:
            fingers, key = schedules[i][attempt]
            tries[i] = (problems[i] if fingers is None else
                        with_fingers(problems[i], hand, fingers), key)
            if attempt:
                _log.info("plan %d short of its task (furthest %s): planning again from the "
                          "start (attempt %d, fingers %s)", i,
                          format_amplitude(best[i].summary.amplitude_reached, tasks[i].unit),
                          attempt + 1,
                          ", ".join(_finger_names(hand, tries[i][0].fingers)))
        plans = _drive([_plan(hand, problem, tasks[i], key, config, initial[i])
                        for i, (problem, key) in tries.items()], config)
        for i, p in zip(todo, plans, strict=True):
            spent[i], made[i] = spent[i] + p.summary.planning_time_s, attempt + 1
            if best[i] is None or rank(p) > rank(best[i]):
                best[i] = p
        todo = [i for i in todo if not best[i].summary.completed]
    return [dataclasses.replace(p, summary=dataclasses.replace(p.summary, planning_time_s=s,
                                                               attempts=a))
            for p, s, a in zip(best, spent, made, strict=True)]


def _finger_names(hand, fingers) -> list[str]:
    """The names of fingers given by index (e.g. a problem's (3,) `fingers`)."""
    return [hand.finger_names[int(f)] for f in fingers]


def _schedule(hand, problem, key, initial, config) -> list[tuple]:
    """The (fingers, key) of each plan `_attempts` may make for `problem`: `config.attempts`
    with its own fingers (None), then (`config.reassign`, no initial grasp given) one with
    each of `other_assignments`; attempt 0 on `key`, attempt a on `fold_in(key, a)`. A plan
    given an infeasible initial grasp is made once (another key gives the same)."""
    if initial is not None and not bool(initial.evaluation.feasible):
        return [(None, key)]
    others = other_assignments(hand, problem.fingers) if config.reassign and initial is None else []
    return [(fingers, key if a == 0 else jax.random.fold_in(key, a))
            for a, fingers in enumerate([None] * config.attempts + others)]


def _drive(steps: list, config) -> list:
    """Run planner generators to their ends; returns what each returns.

    Each round, the pending `GABatch`es of equal `_signature` run as one batch, padded to the
    group's largest round so far (its first, as a rule): one compiled program per group.
    """
    done, pending = [None] * len(steps), {}

    def resume(i, answer=None):
        try:
            pending[i] = steps[i].send(answer)
        except StopIteration as end:
            done[i] = end.value

    for i in range(len(steps)):
        resume(i)
    sizes = {}
    while pending:
        groups = {}
        for i, request in pending.items():
            groups.setdefault(_signature(request), []).append(i)
        requests, pending = pending, {}
        for signature, ids in groups.items():
            sizes[signature] = size = max(sizes.get(signature, 0), len(ids))
            padded = ids + ids[:1] * (size - len(ids))
            answers = _synthesize_batches(config, [requests[i] for i in padded])
            for i, answer in zip(ids, answers, strict=False):  # the padding's answers unused
                resume(i, answer)
    return done


def _plan(hand, problem, task, key, config, initial):
    """`plan` as a generator: yields each `GABatch`, is sent its (runs, batched problem)."""
    start = time.perf_counter()
    problem = problem.replace(min_closure_margin=jnp.asarray(
        max(config.min_closure_margin, float(problem.min_closure_margin)), problem.q_rest.dtype))
    amps, poss, quats = task_poses(task, problem.obj.pos, problem.obj.quat)
    builder = _Builder(hand)
    limits, regrasps, failure = [], 0, None
    free = int(problem.free_finger)
    home = np.asarray(problem.q_rest)
    key, sub = jax.random.split(key)
    first_window = (_window(poss, 0, config.window), _window(quats, 0, config.window))
    syn = (initial if initial is not None
           else (yield from _initial_grasp(problem, sub, config, first_window)))
    ev0 = syn.evaluation
    if not bool(ev0.feasible):
        failure = "no feasible initial grasp: " + ", ".join(fitness.reason_names(int(ev0.reasons)))
        return _finish(hand, problem, task, builder, limits, regrasps, start, failure)
    _log.info("%6.0f s  initial grasp, fitness %.4f", time.perf_counter() - start,
              float(ev0.fitness))
    grasp = _Grasp(np.asarray(problem.fingers), np.asarray(ev0.contacts_object),
                   np.asarray(ev0.normals_object), np.asarray(ev0.q))
    q_full = np.asarray(ev0.q_full).reshape(problem.q_rest.shape)
    pos, quat, amplitude = np.asarray(problem.obj.pos), np.asarray(problem.obj.quat), 0.0
    _add_track(builder, grasp, amplitude, pos, quat, q_full, ev0)
    index, stuck_at, in_place = 0, -1, 0
    tracked = []  # _Tracked of every step since the last regrasp (the poses to retreat to)
    while index < len(amps):
        valid = min(config.window, len(amps) - index)
        evs = track(problem, jnp.asarray(grasp.fingers), _contacts(grasp), jnp.asarray(grasp.q),
                    jnp.asarray(_window(poss, index, config.window)),
                    jnp.asarray(_window(quats, index, config.window)))
        evs = jax.tree.map(np.asarray, evs)
        bad = first_violation(evs.feasible[:valid])
        for k in range(bad):
            ev = jax.tree.map(lambda x, k=k: x[k], evs)
            q_full = ev.q_full.reshape(q_full.shape)
            pos, quat, amplitude = poss[index + k], quats[index + k], amps[index + k]
            _add_track(builder, grasp, amplitude, pos, quat, q_full, ev)
            tracked.append(_Tracked(index + k + 1, pos, quat, amplitude, q_full, evs.q[k],
                                    len(builder.steps)))
        if bad > 0:
            grasp.q = evs.q[bad - 1]
        index += bad
        if bad == valid:
            continue
        at_limit = jax.tree.map(lambda x, k=bad: x[k], evs)
        limits.append(_limit_of(hand, problem, at_limit, grasp.fingers, amps[index]))
        _log.info("%6.0f s  limit at %s: %s, joint %s (%s)", time.perf_counter() - start,
                  format_amplitude(amps[index], task.unit), limits[-1].finger,
                  limits[-1].joint, limits[-1].reason)
        in_place = in_place + 1 if stuck_at == index else 0
        if in_place > config.max_in_place:
            failure = f"the new grasp cannot continue at {format_amplitude(amplitude, task.unit)}"
            break
        if regrasps >= config.max_regrasps:
            failure = f"stopped after {regrasps} regrasps"
            break
        furthest = (list(builder.steps), index, pos, quat, amplitude, q_full, grasp.q)
        for retreat in range(config.max_retreats + 1):
            key, sub = jax.random.split(key)
            here = at_pose(problem, jnp.asarray(pos), jnp.asarray(quat))
            ahead = (_window(poss, index, config.window), _window(quats, index, config.window))
            found = yield from _regrasp(here, grasp, free, q_full, home, sub, config, ahead,
                                        in_place < config.max_in_place)
            if not isinstance(found, str) or len(tracked) <= config.retreat_steps:
                break
            if retreat < config.max_retreats:  # no regrasp here: go back along the track
                del tracked[len(tracked) - config.retreat_steps :]
                back = tracked[-1]
                del builder.steps[back.n_steps :]
                _log.info("%6.0f s  no regrasp at %s (%s); back to %s",
                          time.perf_counter() - start, format_amplitude(amplitude, task.unit),
                          found, format_amplitude(back.amplitude, task.unit))
                index, pos, quat, amplitude, q_full = back[:5]
                grasp.q = back.grasp_q
        if isinstance(found, str):  # the plan ends where tracking went furthest
            builder.steps, index, pos, quat, amplitude, q_full, grasp.q = furthest
            failure = f"no feasible regrasp at {format_amplitude(amplitude, task.unit)}: {found}"
            break
        grasp, free, q_full, moves = found
        regrasps, stuck_at, tracked = regrasps + 1, index, []
        _log.info("%6.0f s  regrasp %d at %s: %d gait steps, free finger %s",
                  time.perf_counter() - start, regrasps, format_amplitude(amplitude, task.unit),
                  len(moves), hand.finger_names[free])
        for mv in moves:
            builder.add(mv[0], amplitude, pos, quat, *mv[1:])
        # The free finger is held where the gait left it (home, or its lift-off waypoint).
        problem = problem.replace(free_finger=jnp.asarray(free, jnp.int32),
                                  fingers=jnp.asarray(grasp.fingers),
                                  q_rest=problem.q_rest.at[free].set(
                                      jnp.asarray(q_full[free], problem.q_rest.dtype)))
    _log.info("%6.0f s  %s", time.perf_counter() - start,
              failure or f"done: {format_amplitude(amplitude, task.unit)}")
    return _finish(hand, problem, task, builder, limits, regrasps, start, failure)


class _Tracked(NamedTuple):
    """A tracked step the planner may retreat to: the next task index, the object pose and
    amplitude, the hand posture (F, J), the grasping fingers' q (3, J), the plan's length."""

    index: int
    pos: np.ndarray
    quat: np.ndarray
    amplitude: float
    q_full: np.ndarray
    grasp_q: np.ndarray
    n_steps: int


def _add_track(builder, grasp, amplitude, pos, quat, q_full, ev):
    touching = np.zeros(q_full.shape[0], bool)
    touching[grasp.fingers] = True
    points = np.zeros((q_full.shape[0], 3))
    points[grasp.fingers] = grasp.points
    forces_by = {int(f): np.asarray(ev.forces)[i] for i, f in enumerate(grasp.fingers)}
    builder.add("track", amplitude, pos, quat, q_full, points, touching, forces_by,
                ev.force_closure, ev.closure_margin)


def with_ahead(problem, config: PlannerConfig, ahead):
    """`problem` whose GA fitness scores the reach along `ahead` (poses (W, 3), (W, 4)), every
    `config.reach_stride`-th pose, when `config.lookahead` (else `problem` itself)."""
    if not config.lookahead or ahead is None:
        return problem
    stride, dtype = config.reach_stride, problem.q_rest.dtype
    poss, quats = (jnp.asarray(np.asarray(a)[stride - 1 :: stride], dtype) for a in ahead)
    return problem.replace(ahead_pos=poss, ahead_quat=quats,
                           reach_weight=jnp.asarray(config.reach_weight, dtype))


class GABatch(NamedTuple):
    """A plan's request for its GA batch: `PlannerConfig.regrasp_runs` runs of each of
    `problems` (a list of `GraspProblem`) on keys drawn from `key`."""

    key: jax.Array
    problems: list


def _synthesize_batches(config: PlannerConfig, requests) -> list:
    """The `GABatch`es of one or more plans, as one batch of GA runs.

    Every problem checks gait holds (`check_holds`), so the initial grasp and every regrasp
    share one compiled batch. Returns, per request, the `Synthesis` (R, ...) of its runs and
    their batched problem (R, ...), R = `regrasp_runs` × its problems.
    """
    per_run = [[p.replace(check_holds=True) for p in r.problems
                for _ in range(config.regrasp_runs)] for r in requests]
    batched = synthesis.stack_problems([p for runs in per_run for p in runs])
    keys = jnp.concatenate([ga.run_keys(r.key, len(runs))
                            for r, runs in zip(requests, per_run, strict=True)])
    res = synthesis.synthesize_many(batched, keys, config.ga, batched_problem=True)
    ends = np.cumsum([len(runs) for runs in per_run])
    return [jax.tree.map(lambda x, a=a, b=b: x[a:b], (res, batched))
            for a, b in zip(ends - ends[0], ends, strict=True)]


def _signature(request: GABatch):
    """Requests with equal signatures stack into one batch: the static structure and the array
    shapes of their problems."""
    leaves, treedef = jax.tree.flatten(request.problems[0])
    return treedef, len(request.problems), tuple((np.shape(x), getattr(x, "dtype", type(x)))
                                                 for x in leaves)


def regrasp_problems(problem, options: RegraspOptions, q_full, points, normals) -> list:
    """One GA problem per regrasp option, at the hand's posture `q_full` (F, J).

    points, normals: (F, 3) the touching fingers' contacts (object frame). Every finger starts
    from its posture in `q_full`: the leaving finger is held there and touches the object (a
    candidate must clear it while the free finger is placed); the kept roles keep their
    contacts and postures; the gait's holds are checked.
    """
    dtype = problem.q_rest.dtype
    as_array = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    out = []
    for o in range(len(options.fingers)):
        fingers, left = options.fingers[o], int(options.leaving[o])
        out.append(problem.replace(
            fingers=jnp.asarray(fingers, jnp.int32), free_finger=jnp.asarray(left, jnp.int32),
            free_touching=jnp.asarray(True),
            q_rest=as_array(q_full),
            kept=jnp.asarray(options.kept[o]), kept_points=as_array(points[fingers]),
            kept_normals=as_array(normals[fingers]), leaving_point=as_array(points[left]),
            leaving_normal=as_array(normals[left]), holds=jnp.asarray(options.holds[o]),
            holds_active=jnp.asarray(options.holds_active[o]),
            placed_before=jnp.asarray(placed_before(options.movers[o], q_full.shape[0]))))
    return out


def placed_before(movers, n_fingers: int) -> np.ndarray:
    """`GraspProblem.placed_before` of a move order (M,), unused moves -1. Shape (F, F).

    Each finger placed is at its new posture while the fingers placed after it are still at
    their current ones; the last mover (the leaving finger) is never placed.
    """
    order = [int(m) for m in movers if m >= 0][:-1]
    out = np.zeros((n_fingers, n_fingers), bool)
    for i, finger in enumerate(order):
        out[finger, order[i + 1:]] = True
    return out


#: GA problems per planner batch: the ten `regrasp_options` (the initial grasp repeats its
#: problem to the same batch).
N_ASSIGNMENTS = 10


def _regrasp(problem, grasp, free, q_full, home, key, config, ahead, in_place_ok):
    """New grasp, free finger, posture and gaiting moves, or a string saying why none.

    The GA runs for every `regrasp_options` entry at once; their final and initial
    populations give `config.candidates` distinct feasible candidates (a converged final
    population is one grasp, often with one blocked gait path), whose gaiting sequences are
    checked in one batched call; each candidate with a feasible sequence is then tracked
    ahead through the next window of the task, and must go on for at least one step. Choice:
    fewest moves, then GA fitness, then closure margin; with `config.lookahead`, the candidate
    that tracks furthest comes first. When none can go on and `in_place_ok`, the reachable
    candidate whose joints have the most room (`joint_room`) is taken, for another regrasp at
    the same pose.
    """
    options = regrasp_options(grasp.fingers, free)
    n_fingers = q_full.shape[0]
    points = np.zeros((n_fingers, 3))
    normals = np.tile([0.0, 0.0, 1.0], (n_fingers, 1))
    points[grasp.fingers] = grasp.points
    normals[grasp.fingers] = grasp.normals
    runs, problems = yield GABatch(key, [
        with_ahead(p, config, ahead)
        for p in regrasp_problems(problem, options, q_full, points, normals)])
    # Final populations and the (more diverse) feasible initial ones: (R, 2 N_pop, ...).
    pop = np.concatenate([runs.population, runs.initial_population], axis=1)
    fit = np.concatenate([runs.population_fitness, runs.initial_fitness], axis=1).reshape(-1)
    pop_run = np.repeat(np.arange(pop.shape[0]), pop.shape[1])
    pop = pop.reshape(-1, 7)
    run_option = pop_run // config.regrasp_runs
    width = np.asarray(ga.gene_width(problem.gene_lo, problem.gene_hi))
    order = _diverse_candidates(pop, fit, run_option, config.candidates, width)
    if order.size == 0:
        return (f"the GA found no feasible grasp in {len(runs.evaluations)} runs of "
                f"{int(np.asarray(runs.evaluations)[0])} draws ("
                + why_infeasible(problems, jax.random.fold_in(key, 1),
                                 runs.population.shape[1]) + ")")
    order = np.resize(order, config.candidates)  # a fixed K: one compiled search
    option = run_option[order]
    decoded = _decode_candidates(jax.tree.map(lambda x: x[jnp.asarray(pop_run[order])], problems),
                                 jnp.asarray(pop[order]))
    dtype = problem.gene_lo.dtype
    touching = np.zeros(n_fingers, bool)
    touching[grasp.fingers] = True
    state = (jnp.asarray(points, dtype), jnp.asarray(normals, dtype), jnp.asarray(touching),
             jnp.asarray(q_full, dtype), jnp.asarray(home, dtype))
    movers, fingers = options.movers[option], options.fingers[option]
    ok, margin, recs, q_ends = search_gaits(
        problem, state, jnp.asarray(fingers), jnp.asarray(movers), decoded.points,
        decoded.normals, config.lift_height, config.path_samples)
    ok, margin, q_ends = np.asarray(ok), np.asarray(margin), np.asarray(q_ends)
    if not ok.any():
        return _why_no_gait(recs, movers)
    reach = _reach(problem, fingers, decoded, q_ends, ahead)
    usable = ok & (reach > 0)
    n_moves = (movers >= 0).sum(axis=1)
    keys = (-margin, fit[order], n_moves) + ((-reach,) if config.lookahead else ())
    if not usable.any():
        if not in_place_ok:
            return (f"{int(ok.sum())} candidates have a feasible gait, but none can continue "
                    "the task")
        usable = ok
        keys = (-margin, -joint_room(problem, fingers, q_ends))
    k = next(int(i) for i in np.lexsort(keys) if usable[i])
    rec = _MoveRecord(*(np.asarray(x)[k] for x in recs))
    moves, q_end = _expand_moves(rec, q_full)
    new = _Grasp(fingers[k], np.asarray(decoded.points[k]), np.asarray(decoded.normals[k]),
                 q_end[fingers[k]])
    return new, int(options.leaving[option[k]]), q_end, moves


def why_infeasible(problems, key: jax.Array, n_draws: int) -> str:
    """The commonest reasons why fresh GA draws are infeasible, as words with their shares.

    `problems`: batched (R, ...) (`synthesis.stack_problems`); `n_draws` random chromosomes per
    problem, drawn as the GA's initial population is (the planner passes its population size,
    so the verification's compiled evaluation serves).
    """
    n_runs = np.asarray(problems.gene_lo).shape[0]
    draws = jax.vmap(lambda k, p: chrom.sample(
        k, p.obj.shape, n_draws, p.gene_lo, p.gene_hi, p.nominal_angles, p.angle_spread
    ))(jax.random.split(key, n_runs), problems)
    reasons = np.asarray(synthesis.evaluate_runs(problems, draws).reasons).reshape(-1)
    shares = sorted(((np.count_nonzero(reasons & bit) / reasons.size, name)
                     for name, bit in fitness.REASON_BIT.items()), reverse=True)
    words = [f"{name} {100 * share:.0f} %" for share, name in shares[:3] if share > 0]
    return f"of {reasons.size} fresh draws: " + (", ".join(words) or "none infeasible")


#: Two candidates of one regrasp option differ when some gene differs by at least this
#: fraction of its range (angles on the short arc).
MIN_SEPARATION = 0.05


def _diverse_candidates(pop, fit, groups, k: int, width) -> np.ndarray:
    """Indices of up to `k` feasible, distinct individuals (N, 7), the groups (N,) taking turns.

    A converged population repeats its best individual, and one regrasp option's best grasps
    would crowd out the others': each group's individuals are taken best first, skipping any
    within `MIN_SEPARATION` of one already taken (`width` (7,): the genes' ranges); then the
    groups take turns, each one's best first, then each one's second, and so on.
    """
    idx = np.flatnonzero(np.isfinite(fit))
    group = np.asarray(groups)[idx]
    rank = np.full(len(idx), -1)
    for g in np.unique(group):
        members = np.flatnonzero(group == g)
        taken = []
        for m in members[np.argsort(fit[idx[members]], kind="stable")]:
            d = np.abs(pop[idx[m]] - pop[idx[taken]]) / width if taken else np.ones((1, 7))
            d = np.where(chrom.PERIODIC, np.minimum(d, 1 - d), d)
            if np.all(d.max(axis=1) >= MIN_SEPARATION):
                rank[m] = len(taken)
                taken.append(m)
    keep = rank >= 0
    idx, rank = idx[keep], rank[keep]
    return idx[np.lexsort((fit[idx], rank))][:k]


def _why_no_gait(recs, movers) -> str:
    """Which check stops the gaiting sequences (K,), counted at each one's first failed move.

    movers: (K, M), unused moves -1.
    """
    checks = np.asarray(recs.checks)  # (K, M, 5)
    failed = ~checks & (movers >= 0)[..., None]
    first = np.argmax(failed.any(axis=-1), axis=-1)  # (K,)
    counts = failed[np.arange(len(first)), first].sum(axis=0)
    parts = [f"{name} failed in {c}" for name, c in zip(MOVE_CHECKS, counts, strict=True) if c]
    return (f"none of {len(checks)} gaiting sequences is feasible (" + "; ".join(parts) + ")")


def _expand_moves(rec: _MoveRecord, q_full):
    """Plan steps (builder.add arguments after the pose) of a chosen gaiting sequence.

    A move is a lift (from a contact), one "move" step per distinct via and approach
    posture, and a place (onto the new contact).
    """
    q = np.array(q_full, float)
    out = []
    for m in range(len(rec.finger)):
        f = int(rec.finger[m])
        if f < 0:
            continue
        forces_by = {int(h): rec.forces[m][i] for i, h in enumerate(rec.holders[m])}
        holding = rec.holding[m]
        points = rec.points[m]
        common = (forces_by, True, float(rec.margin[m]), f)
        start, up, *through, goal = rec.waypoints[m]
        if rec.was_touching[m]:
            q[f] = up
            out.append(("lift", q.copy(), points, holding, *common))
        for via in through:
            if not np.allclose(via, q[f]):
                q[f] = via
                out.append(("move", q.copy(), points, holding, *common))
        if rec.joins[m]:
            q[f] = goal
            placed = dict(forces_by)
            placed[f] = np.zeros(3)
            out.append(("place", q.copy(), points, rec.touching[m], placed, True,
                        float(rec.margin[m]), f))
    return out, q


def joint_room(problem, fingers, q) -> np.ndarray:
    """The grasping joints' least room to a limit, as a fraction of the range.

    fingers (K, 3), q (K, F, J). Shape (K,).
    """
    lo, hi = np.asarray(problem.kin.q_lo)[fingers], np.asarray(problem.kin.q_hi)[fingers]
    qf = np.take_along_axis(q, fingers[:, :, None], axis=1)
    return np.min(np.minimum(qf - lo, hi - qf) / (hi - lo), axis=(1, 2))


def _reach(problem, fingers, contacts, q_end, ahead) -> np.ndarray:
    """How many steps of `ahead` (poses (W, 3), (W, 4)) each new grasp tracks. Shape (K,).

    fingers (K, 3), contacts (K, ...) object frame, q_end (K, F, J) the posture after gaiting.
    """
    poss, quats = ahead
    q0 = np.take_along_axis(q_end, fingers[:, :, None], axis=1)
    dtype = problem.gene_lo.dtype
    evs = track_many(problem, jnp.asarray(q_end, dtype), jnp.asarray(fingers), contacts,
                     jnp.asarray(q0, dtype),
                     jnp.asarray(poss, dtype), jnp.asarray(quats, dtype))
    return np.array([first_violation(f) for f in np.asarray(evs.feasible)])


def _finish(hand, problem, task, builder, limits, regrasps, start, failure) -> Plan:
    summary = make_summary(task, builder.steps, limits, regrasps,
                           time.perf_counter() - start, failure,
                           fingers=_finger_names(hand, problem.fingers))
    return Plan(hand=hand.name, object=objects.object_summary(problem.obj),
                gravity=np.asarray(problem.gravity, float), task=task, summary=summary,
                steps=tuple(builder.steps), versions=records.versions())


def rotation_task(axis, angle: float, point, step: float) -> Task:
    """Rotate by `angle` (rad) about `axis` through `point`, in steps of `step` (rad)."""
    return Task((Rotate(axis, point, angle),), step)


def translation_task(direction, distance: float, step: float) -> Task:
    """Translate by `distance` (m) along `direction`, in steps of `step` (m)."""
    return Task((Translate(direction, distance),), step)
