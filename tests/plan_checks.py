"""Independent checks of a plan's steps: MuJoCo C kinematics, joint limits, qhull closure.

Used by the planner tests (a plan made in the session) and by the demo-plan tests (the
committed `plan.json` files).
"""

import itertools

import jax
import mujoco
import numpy as np
from reference_grasp import exact_closure_margins, ferrari_canny_l1

from jaxgrasp.geometry import quat_to_mat

CONTACT_TOL = 5e-4  # m, the 0.5 mm
#: Friction taken away in the closure check: the planner's closure margin (0.01) keeps a grasp
#: in closure at several per cent less μ; a grasp at the edge of closure loses it at 1 %.
MU_SLACK = 0.01
FORCE_TOL = 1e-3  # of the weight (N; torques: of the weight times 1 cm)
EXACT_TOL = 1e-7  # the SOCP margin that counts as positive (clarabel's tolerance: 1e-8)
EDGE_ANGLE = 0.1  # rad: a surface normal this far from the fingertip centre's marks an edge


@jax.jit
def _normals(shape, points):
    return jax.vmap(shape.normal)(points)


def _tip_centres(hand, q16):
    data = mujoco.MjData(hand.mj_model)
    data.qpos[:] = hand.qpos(q16)
    mujoco.mj_kinematics(hand.mj_model, data)
    tips = []
    for body, offset in zip(hand.tip_bodies, hand.tip_offsets, strict=True):
        b = mujoco.mj_name2id(hand.mj_model, mujoco.mjtObj.mjOBJ_BODY, body)
        tips.append(data.xpos[b] + data.xmat[b].reshape(3, 3) @ offset)
    return np.asarray(tips)


def check_contacts(hand, plan):
    """Every step's fingertips (MuJoCo C) lie on its contacts moved by the object pose."""
    radius = dict(zip(hand.finger_names, hand.tip_radius, strict=True))
    for step in plan.steps:
        tips = dict(zip(hand.finger_names, _tip_centres(hand, step.q), strict=True))
        rot = np.asarray(quat_to_mat(step.object_quat))
        for finger, point in step.contacts.items():
            if point is None:
                continue
            p_hand = step.object_pos + rot @ point
            gap = np.linalg.norm(tips[finger] - p_hand) - radius[finger]
            assert abs(gap) <= CONTACT_TOL, (step.kind, finger, gap)


def check_forces(hand, plan, shape, mu):
    """Every step's forces hold the object: they balance its weight (force and torque about
    its centre of mass, hand frame) and each lies in its exact friction cone about the
    contact's inward normal (`_contact_normals`), pushing; fingers off the object exert none."""
    weight = plan.object["mass"] * np.asarray(plan.gravity)
    com = np.asarray(shape.com())
    for step in plan.steps:
        touching = [f for f, p in step.contacts.items() if p is not None]
        assert {f for f, v in step.forces_hand.items() if v is not None} <= set(touching)
        rot = np.asarray(quat_to_mat(step.object_quat))
        points = np.stack([step.contacts[f] for f in touching])
        forces = np.stack([np.zeros(3) if step.forces_hand.get(f) is None
                           else np.asarray(step.forces_hand[f]) for f in touching])
        arms = (points - com) @ rot.T
        force, torque = forces.sum(axis=0) + weight, np.cross(arms, forces).sum(axis=0)
        assert np.linalg.norm(force) <= FORCE_TOL * np.linalg.norm(weight), (step.kind, force)
        assert np.linalg.norm(torque) <= FORCE_TOL * np.linalg.norm(weight) * 0.01, step.kind
        n_in = _contact_normals(hand, shape, step, touching, points)
        n_in = n_in / np.linalg.norm(n_in, axis=1, keepdims=True)
        local = forces @ rot  # object frame
        normal = np.sum(local * n_in, axis=1)
        tangent = np.linalg.norm(local - normal[:, None] * n_in, axis=1)
        assert np.all(normal >= -FORCE_TOL), (step.kind, normal)
        assert np.all(tangent <= mu * normal + FORCE_TOL * np.linalg.norm(weight)), step.kind


def check_joint_limits(hand, plan):
    """Every step's joints lie in the MJCF ranges."""
    lo, hi = hand.mj_model.jnt_range[:, 0], hand.mj_model.jnt_range[:, 1]
    for step in plan.steps:
        qpos = hand.qpos(step.q)
        assert np.all(qpos >= lo - 1e-6) and np.all(qpos <= hi + 1e-6), step.kind


def _contact_normals(hand, shape, step, touching, points):
    """Inward contact normals (object frame) of the touching fingertips. Shape (K, 3).

    The surface normal at each contact (the sdf's gradient), except at an edge or a vertex,
    where the surface has none and the gradient picks one face: there (the normal more than
    `EDGE_ANGLE` from the one at the fingertip's centre, from MuJoCo C) a sphere fingertip
    pushes along the direction of its centre, the normal at the centre's closest point.
    """
    tips = dict(zip(hand.finger_names, _tip_centres(hand, step.q), strict=True))
    rot = np.asarray(quat_to_mat(step.object_quat))
    centres = np.stack([rot.T @ (tips[f] - step.object_pos) for f in touching])
    at_point, at_centre = (np.asarray(_normals(shape, x)) for x in (points, centres))
    edge = np.sum(at_point * at_centre, axis=1) < np.cos(EDGE_ANGLE)
    return -np.where(edge[:, None], at_centre, at_point)


def check_closure(hand, plan, shape, mu, min_margin) -> set:
    """Every step is flagged in force closure and holds with its margin: the Ferrari–Canny ε
    (qhull) of all its contacts is not negative, and one of its three-contact grasps is in
    force closure with exact cones at `MU_SLACK` less friction (clarabel SOCP margin
    positive), so a grasp at the very edge of closure fails. A place step has four
    contacts. Force closure is invariant under a rigid motion of the grasp (the pyramids' ε
    up to their facets' orientation about each normal; the exact cones' margin exactly), so
    each set of contacts is checked once, in the object frame, however many steps hold the
    object with it (the normals of `_contact_normals`). Returns the contact counts checked."""
    checked, done = set(), set()
    for step in plan.steps:
        assert step.force_closure, (step.kind, step.amplitude)
        assert step.margin >= min_margin - 1e-6, step.kind
        touching = [f for f, p in step.contacts.items() if p is not None]
        assert len(touching) >= 3
        points = np.stack([step.contacts[f] for f in touching])
        key = points.round(12).tobytes()
        if key in done:
            continue
        done.add(key)
        normals = _contact_normals(hand, shape, step, touching, points)
        # The pyramids are inscribed in the cones: qhull must never find the origin outside
        # their hull. With lateral contacts (horizontal normals through the axis) it lies
        # exactly on the hull's boundary (ε = ±1e-17, also at 64 facets), which proves
        # nothing either way: the exact cones decide.
        eps = ferrari_canny_l1(points, normals, mu, points.mean(axis=0), facets=32,
                               torque_scale=0.015)
        triples = np.array(list(itertools.combinations(range(len(touching)), 3)))
        exact = exact_closure_margins(points[triples], normals[triples],
                                      np.full(len(triples), mu * (1 - MU_SLACK)), 0.015).max()
        assert eps > -1e-9 and exact > EXACT_TOL, (step.kind, touching, eps, exact)
        checked.add(len(touching))
    return checked
