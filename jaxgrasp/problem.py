"""`GraspProblem`: everything the evaluator needs, as one pytree.

Traced (a change never recompiles): the hand's kinematic arrays, the object (shape sizes,
pose, mass, μ), weights, normalisation bounds, gravity, extra wrench, tolerances, the finger
assignment. Static: the force solver's facet count, cone kind and iterations, and the IK
iteration count.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from itertools import combinations

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import chromosome as chrom
from jaxgrasp.errors import ParameterError
from jaxgrasp.forces import ForceConfig
from jaxgrasp.geometry import euler_xyz_to_mat, quat_to_mat
from jaxgrasp.ik import SEED_FRACTIONS

#: Table I of the paper: (A1, A2, A3) for the grasping forces, manipulability and joint terms.
WEIGHT_PRESETS = {
    "cylinder": (0.467, 0.411, 0.475),
    "parallelepiped": (0.449, 0.456, 0.401),
    "forces": (1.0, 0.0, 0.0),
    "manipulability": (0.0, 1.0, 0.0),
    "joints": (0.0, 0.0, 1.0),
}


def _field(static: bool = False):
    return dataclasses.field(metadata={"static": static})


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class GraspProblem:
    """A grasp-synthesis problem: hand + object + assignment + weights + bounds + settings.

    Attributes:
      kin: the hand's kinematic pytree (`Hand.kin`).
      obj: the `GraspObject` (hand frame pose).
      fingers: Shape (3,) int, the fingers at P1, P2, P3 (P1 is the thumb in the paper).
      free_finger: Shape () int, the fourth finger, held at `q_rest`.
      q_rest: Shape (F, J), the pose of fingers that do not grasp.
      free_touching: Shape () bool, the free finger rests on the object (at a regrasp, the
        finger that leaves the grasp still holds it while the free one is placed): its tip is
        then exempt from the object-collision check, as a grasping finger's is.
      kept: Shape (3,) bool, roles whose contact is given, not decoded: at a regrasp the
        fingers that stay where they are (the chromosome then places only the other roles).
      kept_points, kept_normals: Shape (3, 3), those contacts and outward normals (object
        frame); ignored where `kept` is False. At a regrasp, every row holds the current
        contact of the finger at that role (the free finger's row is unused).
      leaving_point, leaving_normal: Shape (3,), the contact of the finger that leaves the
        grasp at a regrasp (object frame).
      holds: Shape (2, 3) int, grasps the regrasp gait passes through while a finger is
        relocated, as rows of the pool (P1, P2, P3 decoded, `kept_points` 0–2, the leaving
        contact); `holds_active` (Shape (2,) bool) says which are used. Checked (force
        closure and forces) only when `check_holds`.
      placed_before: Shape (F, F) bool, [a, b]: during the regrasp gait finger a stands at
        its new posture while finger b is still at its `q_rest` one (the free finger before
        the fingers relocated after it); those links are checked apart (`fitness.gait_clash`)
        only when `check_holds`.
      ahead_pos, ahead_quat: Shape (H, 3), (H, 4), the object's next poses along a task (hand
        frame; H = 0: none). With H > 0 every grasp is followed through them (`fitness.reach`)
        and scores ``reach_weight · (1 − reach / H)`` more: the planner's lookahead criterion.
      reach_weight: Shape (), the weight of that term.
      weights: Shape (3,), (A1, A2, A3).
      t_lo, t_hi: Shape (3,), normalisation bounds T_min, T_max of (T1, T2, T3).
      gravity: Shape (3,), in the hand frame.
      extra_wrench: Shape (6,), force and torque (about the centre of mass) added to the weight.
      gene_lo, gene_hi: Shape (7,), chromosome bounds.
      nominal_angles: Shape (3,), grasp-plane angles of the hand's nominal grasp frame (the
        best of a coarse orientation scan, `nominal_angles`), around which grasps are sampled.
      angle_spread: spread (rad) of the sampled plane angles about `nominal_angles`; inf for
        the paper's uniform draw.
      capsule_pairs: Shape (2, P) int, the capsule pairs of different fingers to check.
      margin: collision margin (m).
      limit_margin: how close (rad) to a joint limit a grasp may be.
      min_closure_margin: the least force-closure margin (`closure.force_closure`: the sine of
        the widest cone of internal forces or of the contact plane's room inside the friction
        cones, whichever is smaller; in [0, 1)) a holding grasp needs; 0: force closure.
      ik_tol: IK success tolerance (m).
      force_config: the contact-force solver's settings (`ForceConfig`: facets, cone kind and
        iterations static; the minimum normal force f_min traced).
      ik_iterations: static IK iteration count.
      ik_restarts: static number of IK seeds from `ik.SEED_FRACTIONS` run beside the first
        posture (mid-range, a kept role's posture or the tracking's warm start); 0 by default:
        restarts almost never change a verdict or a fitness (3 of 2,025 feasible Allegro sphere
        grasps, none on the LMS hand: `benchmarks/results/ik-restarts-session19-cpu.log`),
        cost 1.36x the evaluator's time, and in tracking would make a holding finger jump to
        another posture.
      check_holds: static, whether `holds` are checked (the planner's regrasp batches).
    """

    kin: object
    obj: object
    fingers: jnp.ndarray
    free_finger: jnp.ndarray
    q_rest: jnp.ndarray
    free_touching: jnp.ndarray
    kept: jnp.ndarray
    kept_points: jnp.ndarray
    kept_normals: jnp.ndarray
    leaving_point: jnp.ndarray
    leaving_normal: jnp.ndarray
    holds: jnp.ndarray
    holds_active: jnp.ndarray
    placed_before: jnp.ndarray
    ahead_pos: jnp.ndarray
    ahead_quat: jnp.ndarray
    reach_weight: jnp.ndarray
    weights: jnp.ndarray
    t_lo: jnp.ndarray
    t_hi: jnp.ndarray
    gravity: jnp.ndarray
    extra_wrench: jnp.ndarray
    gene_lo: jnp.ndarray
    gene_hi: jnp.ndarray
    nominal_angles: jnp.ndarray
    angle_spread: jnp.ndarray
    capsule_pairs: jnp.ndarray
    margin: jnp.ndarray
    limit_margin: jnp.ndarray
    min_closure_margin: jnp.ndarray
    ik_tol: jnp.ndarray
    force_config: ForceConfig
    ik_iterations: int = _field(static=True)
    ik_restarts: int = _field(static=True)
    check_holds: bool = _field(static=True)

    def replace(self, **changes) -> GraspProblem:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)


def resolve_weights(weights: str | Sequence[float]) -> np.ndarray:
    """(A1, A2, A3) from a preset name or three numbers ≥ 0, not all zero."""
    if isinstance(weights, str):
        if weights not in WEIGHT_PRESETS:
            raise ParameterError(
                f"unknown weights preset {weights!r}; use one of {sorted(WEIGHT_PRESETS)} "
                "or three numbers A1,A2,A3"
            )
        return np.asarray(WEIGHT_PRESETS[weights], dtype=float)
    w = np.asarray(weights, dtype=float)
    if w.shape != (3,) or not np.all(np.isfinite(w)) or np.any(w < 0) or not np.any(w > 0):
        raise ParameterError(f"weights must be three finite numbers >= 0, not all 0; got {weights}")
    return w


def resolve_fingers(hand, fingers: Sequence[str | int] | None) -> tuple[np.ndarray, int]:
    """Indices of the fingers at (P1, P2, P3) and the free finger.

    Default: the thumb at P1, the outermost other fingers (first and last) at P2 and P3, a
    finger between them free (for the LMS hand: thumb, index, ring; the middle finger is free,
    so it can take over from either side in finger gaiting).
    """
    names = list(hand.finger_names)
    if fingers is None:
        others = [i for i in range(len(names)) if i != hand.thumb_index]
        chosen = [hand.thumb_index, others[0], others[-1]]
    else:
        if len(fingers) != 3:
            raise ParameterError(f"give exactly three grasping fingers (P1, P2, P3); got {fingers}")
        chosen = []
        for f in fingers:
            if isinstance(f, str):
                if f not in names:
                    raise ParameterError(f"unknown finger {f!r}; the hand has {names}")
                chosen.append(names.index(f))
            elif 0 <= int(f) < len(names):
                chosen.append(int(f))
            else:
                raise ParameterError(f"finger index {f} out of range 0..{len(names) - 1}")
        if len(set(chosen)) != 3:
            raise ParameterError(f"the three grasping fingers must differ; got {fingers}")
    free = [i for i in range(len(names)) if i not in chosen]
    if not free:
        raise ParameterError("the hand needs a fourth, free finger for finger gaiting")
    return np.asarray(chosen, dtype=np.int32), free[-1]


def rest_pose(hand) -> np.ndarray:
    """Open-hand rest pose: abduction at mid-range, flexions 10 % into their range. (F, J)."""
    lo, hi = np.asarray(hand.q_lo), np.asarray(hand.q_hi)
    q = lo + 0.1 * (hi - lo)
    q[:, 0] = 0.5 * (lo[:, 0] + hi[:, 0])
    return q


def capsule_pairs(hand) -> np.ndarray:
    """Index pairs of capsules on different fingers (palm excluded). Shape: (2, P)."""
    finger = np.asarray(hand.kin.cap_finger)
    i, j = np.triu_indices(len(finger), k=1)
    keep = (finger[i] >= 0) & (finger[j] >= 0) & (finger[i] != finger[j])
    return np.stack([i[keep], j[keep]]).astype(np.int32)


def orientation_scan(n_axes: int = 64, n_rolls: int = 4) -> np.ndarray:
    """Grasp-plane angles covering SO(3) coarsely: Y_P on a Fibonacci sphere × rolls about it.

    Shape: (n_axes · n_rolls, 3).
    """
    k = np.arange(n_axes) + 0.5
    z = 1 - 2 * k / n_axes
    phi = np.pi * (1 + 5**0.5) * k
    axes = np.stack([np.sqrt(1 - z**2) * np.cos(phi), np.sqrt(1 - z**2) * np.sin(phi), z], 1)
    frames = []
    for y in axes:
        helper = np.eye(3)[np.argmin(np.abs(y))]
        x0 = np.cross(y, helper)
        x0 /= np.linalg.norm(x0)
        for roll in np.arange(n_rolls) * 2 * np.pi / n_rolls:
            x = np.cos(roll) * x0 + np.sin(roll) * np.cross(y, x0)
            frames.append(np.stack([x, y, np.cross(x, y)], axis=1))
    return chrom.frame_angles(np.asarray(frames))


def nominal_angles(problem: GraspProblem) -> np.ndarray:
    """The grasp-plane angles the hand holds this object best at, from a coarse scan.

    Every frame of `orientation_scan` is evaluated with the grasp centre at the object's
    centre of mass and α = 60°: the feasible one of least fitness (normalised with T_min = 0,
    T_max = 1, whatever bounds the problem has) wins, else the one with the fewest failed
    constraints (ties: smallest IK residual). Shape: (3,).
    """
    from jaxgrasp import fitness

    problem = problem.replace(t_lo=jnp.zeros_like(problem.t_lo), t_hi=jnp.ones_like(problem.t_hi))
    angles = orientation_scan()
    centre = np.asarray(problem.obj.shape.com(), float)
    x = np.concatenate(
        [np.broadcast_to(centre, (len(angles), 3)), angles, np.full((len(angles), 1), np.pi / 3)],
        axis=1,
    )
    ev = fitness.evaluate(problem, x)
    failed = np.array([bin(int(r)).count("1") for r in np.asarray(ev.reasons)])
    residual = np.asarray(ev.ik_residual).max(axis=1)
    fit = np.where(np.asarray(ev.feasible), np.asarray(ev.fitness), np.inf)
    best = np.lexsort((residual, fit, failed))[0]
    return angles[best]


def with_fingers(problem: GraspProblem, hand, fingers: Sequence[str | int]) -> GraspProblem:
    """`problem` with `fingers` at (P1, P2, P3) and the free finger `resolve_fingers` gives
    them, and the nominal grasp-plane angles of that assignment; the normalisation bounds are
    kept (as given or estimated for the first assignment)."""
    idx, free = resolve_fingers(hand, fingers)
    reassigned = problem.replace(fingers=jnp.asarray(idx),
                                 free_finger=jnp.asarray(free, dtype=jnp.int32))
    return reassigned.replace(nominal_angles=jnp.asarray(nominal_angles(reassigned),
                                                         problem.nominal_angles.dtype))


def other_assignments(hand, fingers: Sequence[int]) -> list[np.ndarray]:
    """The finger assignments with the thumb at P1 whose grasping fingers are not those of
    `fingers` (indices at P1, P2, P3): each pair of the other fingers at P2, P3 (in the hand's
    order), the last pair first (on a four-finger hand: each finger free in turn, the first
    first). A list of (3,) index arrays."""
    others = [i for i in range(len(hand.finger_names)) if i != hand.thumb_index]
    given = {int(f) for f in fingers}
    chosen = ([hand.thumb_index, *pair] for pair in reversed(list(combinations(others, 2))))
    return [np.asarray(c, dtype=np.int32) for c in chosen if set(c) != given]


def at_pose(problem: GraspProblem, pos: jnp.ndarray, quat: jnp.ndarray) -> GraspProblem:
    """`problem` with its object at `pos`, `quat` (hand frame; Shape (3,), (4,) w, x, y, z).

    The nominal grasp plane is the hand's: it keeps its orientation in the hand frame, so its
    angles in the object frame turn against the object's rotation (a rotation task would
    otherwise sample its regrasps about a plane turned with the object, away from the hand).
    """
    old, new = quat_to_mat(problem.obj.quat), quat_to_mat(quat)
    plane = new.T @ old @ euler_xyz_to_mat(problem.nominal_angles)
    angles = chrom.frame_angles(plane).astype(problem.nominal_angles.dtype)
    return problem.replace(obj=dataclasses.replace(problem.obj, pos=pos, quat=quat),
                           nominal_angles=angles)


def _check_finite(name, value):
    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise ParameterError(f"{name} must be finite; got {value}")
    return arr


def make_problem(
    hand,
    obj,
    *,
    weights: str | Sequence[float] = "cylinder",
    fingers: Sequence[str | int] | None = None,
    gravity: Sequence[float] = (0.0, 0.0, -9.81),
    extra_wrench: Sequence[float] = (0.0,) * 6,
    t_bounds: tuple[Sequence[float], Sequence[float]] | None = None,
    alpha_range: tuple[float, float] = chrom.DEFAULT_ALPHA_RANGE,
    angle_spread: float = 0.3,
    margin: float = 1e-3,
    limit_margin: float = 0.01,
    min_closure_margin: float = 0.0,
    ik_tol: float = 1e-4,
    f_min: float = 0.0,
    force_config: ForceConfig | None = None,
    ik_iterations: int = 16,
    ik_restarts: int = 0,
    bounds_samples: int = 4096,
    key: jax.Array | None = None,
    dtype=None,
) -> GraspProblem:
    """Build a `GraspProblem`, validating every parameter (one-line `ParameterError`).

    `t_bounds = (T_min, T_max)` fixes the normalisation of (T1, T2, T3); when omitted they are
    estimated from `bounds_samples` random chromosomes (`estimate_bounds`): the minimum and
    maximum of each term over the feasible ones.
    """
    dtype = dtype or jnp.asarray(0.0).dtype
    idx, free = resolve_fingers(hand, fingers)
    a = np.asarray(alpha_range, dtype=float)
    if a.shape != (2,) or not (0 < a[0] < a[1] < np.pi / 2):
        raise ParameterError(f"alpha_range must satisfy 0 < lo < hi < pi/2; got {alpha_range}")
    for name, v in (("margin", margin), ("limit_margin", limit_margin), ("f_min", f_min)):
        if not np.isfinite(v) or v < 0:
            raise ParameterError(f"{name} must be finite and >= 0; got {v}")
    if not 0 <= min_closure_margin < 1:  # also rejects NaN
        raise ParameterError(f"min_closure_margin must be in [0, 1); got {min_closure_margin}")
    if not np.isfinite(ik_tol) or ik_tol <= 0:
        raise ParameterError(f"ik_tol must be > 0; got {ik_tol}")
    if not 0 <= ik_restarts < len(SEED_FRACTIONS):
        raise ParameterError(f"ik_restarts must be in [0, {len(SEED_FRACTIONS) - 1}]; "
                             f"got {ik_restarts}")
    gene_lo, gene_hi = chrom.bounds(obj.shape, a)

    def as_array(x):
        return jnp.asarray(x, dtype=dtype)

    problem = GraspProblem(
        kin=hand.kin,
        obj=obj,
        fingers=jnp.asarray(idx),
        free_finger=jnp.asarray(free, dtype=jnp.int32),
        q_rest=as_array(rest_pose(hand)),
        free_touching=jnp.asarray(False),
        kept=jnp.zeros(3, bool),
        kept_points=as_array(np.zeros((3, 3))),
        kept_normals=as_array(np.tile([0.0, 0.0, 1.0], (3, 1))),
        leaving_point=as_array(np.zeros(3)),
        leaving_normal=as_array([0.0, 0.0, 1.0]),
        holds=jnp.zeros((2, 3), jnp.int32),
        holds_active=jnp.zeros(2, bool),
        placed_before=jnp.zeros((hand.kin.n_fingers,) * 2, bool),
        ahead_pos=as_array(np.zeros((0, 3))),
        ahead_quat=as_array(np.zeros((0, 4))),
        reach_weight=as_array(0.0),
        weights=as_array(resolve_weights(weights)),
        t_lo=as_array(np.zeros(3)),
        t_hi=as_array(np.ones(3)),
        gravity=as_array(_check_finite("gravity", gravity).reshape(3)),
        extra_wrench=as_array(_check_finite("extra_wrench", extra_wrench).reshape(6)),
        gene_lo=as_array(gene_lo),
        gene_hi=as_array(gene_hi),
        nominal_angles=as_array(np.zeros(3)),
        angle_spread=as_array(angle_spread),
        capsule_pairs=jnp.asarray(capsule_pairs(hand)),
        margin=as_array(margin),
        limit_margin=as_array(limit_margin),
        min_closure_margin=as_array(min_closure_margin),
        ik_tol=as_array(ik_tol),
        force_config=dataclasses.replace(force_config or ForceConfig(), f_min=as_array(f_min)),
        ik_iterations=int(ik_iterations),
        ik_restarts=int(ik_restarts),
        check_holds=False,
    )
    problem = problem.replace(nominal_angles=as_array(nominal_angles(problem)))
    if t_bounds is not None:
        lo, hi = (_check_finite("t_bounds", b).reshape(3) for b in t_bounds)
        if np.any(hi <= lo):
            raise ParameterError(f"t_bounds need T_max > T_min for every term; got {t_bounds}")
        return problem.replace(t_lo=as_array(lo), t_hi=as_array(hi))
    from jaxgrasp.fitness import estimate_bounds

    lo, hi = estimate_bounds(problem, key if key is not None else jax.random.key(0), bounds_samples)
    return problem.replace(t_lo=lo, t_hi=hi)
