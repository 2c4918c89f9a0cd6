"""The regrasp planner, checked independently: MuJoCo C kinematics, joint limits, qhull.

One rotation plan with a regrasp is made once per session (the compiles dominate; its GA batch
and tracking scan are `test_determinism`'s, in the same worker); every step's hand
posture is replayed through `mujoco.mj_kinematics` and compared with the contacts carried by
the object pose, its joints are checked against the MJCF ranges, and every holding grasp is
re-checked for force closure with the qhull Ferrari–Canny reference.
"""

import dataclasses
from functools import partial
from types import SimpleNamespace

import jax
import numpy as np
import pytest
from plan_checks import check_closure, check_contacts, check_forces, check_joint_limits

from jaxgrasp import gaiting
from jaxgrasp.plan import Plan


def _rotation(problem, degrees):
    return gaiting.rotation_task([0, 0, 1], np.radians(degrees), np.asarray(problem.obj.pos),
                                 np.radians(2))


@pytest.fixture(scope="module")
def rotation_plan(lms, cylinder_problem, small_planner):
    """A 90° rotation with `small_planner`: a limit, one regrasp and its gait (the tests check
    the plan's steps, not its reach)."""
    return gaiting.plan(lms, cylinder_problem, _rotation(cylinder_problem, 90), jax.random.key(0),
                        small_planner)


@pytest.mark.parametrize("max_retreats", [3, 30])
def test_no_regrasp_at_a_limit_retreats_along_the_track(lms, cylinder_problem, small_planner,
                                                        monkeypatch, max_retreats):
    """With every regrasp failing, the planner tries at the limit, then `max_retreats` times
    `retreat_steps` steps earlier (fewer when the track runs out first: never before its
    start), and the plan ends at the furthest tracked pose."""
    tried = []

    def no_regrasp(problem, grasp, free, q_full, home, key, config, ahead, in_place_ok):
        tried.append(np.asarray(problem.obj.quat))
        return "none (test)"
        yield  # a generator, as `_regrasp` is (it yields its GA batch)

    monkeypatch.setattr(gaiting, "_regrasp", no_regrasp)
    config = dataclasses.replace(small_planner, max_retreats=max_retreats)
    task = _rotation(cylinder_problem, 120)
    plan = gaiting.plan(lms, cylinder_problem, task, jax.random.key(0), config)
    s = plan.summary
    assert len(s.limits) == 1 and "none (test)" in s.failure, s.failure
    amps, _, quats = gaiting.task_poses(task, cylinder_problem.obj.pos, cylinder_problem.obj.quat)
    angles = [np.degrees(amps[np.argmin(np.abs(quats - q).sum(axis=1))]) for q in tried]
    limit, step = np.degrees(s.limits[0].amplitude), np.degrees(task.step)
    room = round((limit - step) / step) // config.retreat_steps  # retreats the track allows
    assert len(tried) == min(max_retreats, room) + 1
    np.testing.assert_allclose(np.diff([limit - step] + angles),
                               [0] + [-step * config.retreat_steps] * len(angles[1:]), atol=1e-3)
    assert plan.steps[-1].kind == "track"
    assert np.degrees(plan.steps[-1].amplitude) == pytest.approx(angles[0], abs=1e-3)
    assert np.degrees(s.amplitude_reached) == pytest.approx(angles[0], abs=1e-3)


def test_a_plan_that_stops_short_is_planned_again_with_another_key(
        lms, cylinder_problem, small_planner, monkeypatch):
    """`PlannerConfig.attempts`: with every regrasp failing, each of 3 attempts plans from the
    start on its own key (`fold_in(key, a)`), then (`reassign`) one with each other finger
    assignment, the thumb at P1; the furthest is kept and the summary counts them, the time
    summed; a plan that completes is made once, one given an infeasible initial grasp once,
    one given a feasible one on its own fingers only; no plan, no plan made."""
    keys, fingers = [], []

    def no_regrasp(problem, grasp, free, q_full, home, key, config, ahead, in_place_ok):
        keys.append(np.asarray(jax.random.key_data(key)))
        fingers.append((*np.asarray(problem.fingers).tolist(), int(problem.free_finger)))
        return "none (test)"
        yield

    monkeypatch.setattr(gaiting, "_regrasp", no_regrasp)
    config = dataclasses.replace(small_planner, attempts=3, max_retreats=0, reassign=True)
    plan = gaiting.plan(lms, cylinder_problem, _rotation(cylinder_problem, 120),
                        jax.random.key(0), config)
    s = plan.summary
    assert s.attempts == 5 and not s.completed and "none (test)" in s.failure
    first_regrasp = lambda k: jax.random.split(jax.random.split(k)[0])[1]  # as `_plan` splits
    attempt_keys = [jax.random.key(0)] + [jax.random.fold_in(jax.random.key(0), a)
                                          for a in range(1, 5)]
    np.testing.assert_array_equal(keys, [jax.random.key_data(first_regrasp(k))
                                         for k in attempt_keys])  # one regrasp try each
    index = {name: i for i, name in enumerate(lms.finger_names)}
    thumb, first, middle, ring = (index[n] for n in ("thumb", "index", "middle", "ring"))
    assert fingers == [(thumb, first, ring, middle)] * 3 + [
        (thumb, middle, ring, first), (thumb, first, middle, ring)]
    assert Plan.from_json(plan.to_json()).summary.attempts == 5
    assert "5 attempts" in plan.summary_table()
    short = gaiting.plan(lms, cylinder_problem, _rotation(cylinder_problem, 10),
                         jax.random.key(0), config)
    assert short.summary.completed and short.summary.attempts == 1
    infeasible = SimpleNamespace(evaluation=SimpleNamespace(feasible=np.False_,
                                                            reasons=np.int32(1)))
    given = gaiting.plan(lms, cylinder_problem, _rotation(cylinder_problem, 10),
                         jax.random.key(0), config, initial=infeasible)
    s = given.summary  # another key gives the same infeasible grasp: planned once
    assert s.attempts == 1 and s.failure.startswith("no feasible initial grasp")
    feasible = gaiting.initial_grasp(cylinder_problem, jax.random.key(1), config)
    long = _rotation(cylinder_problem, 120)
    fingers.clear()
    plans = gaiting.plan_many(lms, [cylinder_problem] * 2, [long] * 2, [jax.random.key(0)] * 2,
                              config, initial=[None, feasible])
    assert [p.summary.attempts for p in plans] == [5, 3] and len(fingers) == 8
    assert fingers.count((thumb, first, ring, middle)) == 6  # 3 attempts each
    assert plans[1].summary.fingers == ("thumb", "index", "ring")
    assert gaiting.plan_many(lms, [], [], [], config) == []


def test_plan_progresses(rotation_plan):
    """The plan tracks to a limit, regrasps once with a gait, and tracks on."""
    s = rotation_plan.summary
    assert len(rotation_plan.steps) > 1, s.failure
    assert s.amplitude_reached > 0
    assert rotation_plan.steps[0].kind == "track"
    assert s.regrasps == 1 and len(s.limits) >= 1, s.failure
    kinds = [step.kind for step in rotation_plan.steps]
    assert {"place", "lift", "move"} <= set(kinds), kinds
    assert kinds[-1] == "track"


def test_every_contact_matches_mujoco_kinematics(lms, rotation_plan):
    check_contacts(lms, rotation_plan)


def test_joint_limits(lms, rotation_plan):
    check_joint_limits(lms, rotation_plan)


def test_forces_balance_the_weight_inside_the_cones(lms, cylinder_problem, rotation_plan):
    check_forces(lms, rotation_plan, cylinder_problem.obj.shape, float(cylinder_problem.obj.mu))


def test_holding_grasps_are_force_closure_by_qhull(lms, cylinder_problem, rotation_plan,
                                                   small_planner):
    checked = check_closure(lms, rotation_plan, cylinder_problem.obj.shape,
                            float(cylinder_problem.obj.mu), small_planner.min_closure_margin)
    assert checked == {3, 4}, checked  # gait steps with four contacts are checked too


def test_json_round_trip(rotation_plan, tmp_path):
    path = rotation_plan.save(tmp_path / "plan.json")
    assert Plan.load(path) == rotation_plan


def test_regrasp_options_enumerate_the_gait_families():
    """Thumb (3) at P1, index (0) and ring (2) grasping, middle (1) free."""
    opts = gaiting.regrasp_options([3, 0, 2], free=1)
    assert len(opts.fingers) == gaiting.N_ASSIGNMENTS == 10
    for o in range(len(opts.fingers)):
        fingers, movers = list(opts.fingers[o]), [m for m in opts.movers[o] if m >= 0]
        leaving = int(opts.leaving[o])
        assert fingers[0] == 3 and 1 in fingers and leaving not in fingers
        # The free finger is placed first, the leaving finger lifted last; the relocated
        # fingers are exactly the staying ones that do not keep their contact.
        assert movers[0] == 1 and movers[-1] == leaving
        relocated = {f for r, f in enumerate(fingers) if f != 1 and not opts.kept[o][r]}
        assert set(movers[1:-1]) == relocated
        assert opts.holds_active[o].sum() == len(relocated)
        for h, finger in zip(opts.holds[o][opts.holds_active[o]], movers[1:-1], strict=True):
            # Held meanwhile: the free finger's new contact, the leaving finger's old one and
            # the other staying finger's contact (never the moving finger's).
            assert h[0] == fingers.index(1) and h[1] == gaiting.LEAVING_ROW
            assert h[2] % 3 != fingers.index(finger)
    families = sorted(len([m for m in mv if m >= 0]) for mv in opts.movers)
    assert families == [2, 2, 3, 3, 3, 3, 4, 4, 4, 4]


def test_kept_roles_and_gait_holds(cylinder_problem):
    """Kept roles decode to the given contacts; an active hold that cannot hold is flagged."""
    import jax.numpy as jnp

    from jaxgrasp import chromosome as chrom
    from jaxgrasp import fitness

    p = cylinder_problem
    dtype = p.gene_lo.dtype
    r = float(p.obj.shape.radius)
    angles = np.radians([0.0, 120.0, 240.0])
    normals = np.stack([np.cos(angles), np.sin(angles), np.zeros(3)], axis=1)
    kept = p.replace(kept=jnp.array([False, True, False]),
                     kept_points=jnp.asarray(r * normals, dtype),
                     kept_normals=jnp.asarray(normals, dtype))
    x = 0.5 * (p.gene_lo + p.gene_hi)
    free, fixed = chrom.decode(p.obj.shape, x), fitness.decode(kept, x)
    free_points, fixed_points = np.asarray(free.points), np.asarray(fixed.points)
    np.testing.assert_allclose(fixed_points[1], r * normals[1], atol=1e-6)
    np.testing.assert_allclose(fixed_points[[0, 2]], free_points[[0, 2]], atol=1e-7)
    assert bool(fixed.hit[1])
    # The pool: decoded P1-P3, kept rows 3-5, the leaving contact (row 6).
    holds = kept.replace(leaving_point=jnp.asarray(r * normals[0], dtype),
                         leaving_normal=jnp.asarray(normals[0], dtype),
                         holds_active=jnp.array([True, False]))
    spread = holds.replace(holds=jnp.asarray([[6, 4, 5], [0, 0, 0]], jnp.int32))
    bunched = holds.replace(holds=jnp.asarray([[6, 6, 3], [0, 0, 0]], jnp.int32))
    assert not bool(jax.jit(fitness._holds_fail)(spread, fixed.points, fixed.normals))  # 120°
    assert bool(jax.jit(fitness._holds_fail)(bunched, fixed.points, fixed.normals))  # 2 contacts
    ok, _, f = fitness.holding(p, jnp.asarray(r * normals, dtype), jnp.asarray(normals, dtype))
    assert bool(ok) and np.allclose(np.linalg.norm(np.asarray(f), axis=1), 0.207, rtol=0.05)


def test_placed_before_follows_the_move_order():
    """The free finger is new while every relocated finger is old; the first relocated finger
    is new while the second is old; the leaving finger (last) is never placed."""
    order = np.array([3, 0, 2, 1])  # free 3, thumb then finger 2 relocated, finger 1 leaves
    m = gaiting.placed_before(order, 4)
    assert {tuple(x) for x in np.argwhere(m)} == {(3, 0), (3, 2), (0, 2)}
    assert not gaiting.placed_before(np.array([3, 1, -1, -1]), 4).any()  # substitution


@pytest.mark.parametrize("early, late", [(1, 2), (2, 1)])  # both orders of a capsule pair
def test_gait_clash_against_sampled_capsule_distances(lms, cylinder_problem, early, late):
    """`gait_clash` (finger `early` at its new posture, `late` at its old one) agrees with a
    brute-force distance between densely sampled points of the two fingers' capsules."""
    import jax.numpy as jnp

    from jaxgrasp import fitness, hand

    p = cylinder_problem
    lo, hi = np.asarray(lms.kin.q_lo), np.asarray(lms.kin.q_hi)
    rng = np.random.default_rng(early)
    n = 96
    q_old = lo + rng.uniform(size=(n, *lo.shape)) * (hi - lo)
    q_new = lo + rng.uniform(size=(n, *lo.shape)) * (hi - lo)
    dtype = p.q_rest.dtype
    pb = np.zeros((4, 4), bool)
    pb[early, late] = True

    @jax.jit
    @partial(jax.vmap, in_axes=(0, 0, None))
    def clash(old, new, placed_before):
        new_caps = hand.link_capsules(p.kin, new.reshape(-1))
        return fitness.gait_clash(p.replace(q_rest=old, placed_before=placed_before), new_caps)

    got = np.asarray(clash(jnp.asarray(q_old, dtype), jnp.asarray(q_new, dtype), pb))
    assert not clash(jnp.asarray(q_old, dtype), jnp.asarray(q_new, dtype), np.zeros_like(pb)).any()

    s = np.linspace(0, 1, 60)[:, None]
    capsules = jax.jit(jax.vmap(lambda q: hand.link_capsules(lms.kin, q.reshape(-1))))
    caps_new, caps_old = (jax.device_get(capsules(jnp.asarray(q))) for q in (q_new, q_old))

    def points(caps, i, finger):
        return [(caps.p0[i, k] + s * (caps.p1[i, k] - caps.p0[i, k]), float(caps.radius[i, k]))
                for k in np.flatnonzero(caps.finger_of[i] == finger)]

    margin, checked = float(p.margin), 0
    for i in range(n):
        new, old = points(caps_new, i, early), points(caps_old, i, late)
        gap = min(np.min(np.linalg.norm(x[:, None] - y[None], axis=-1)) - rx - ry
                  for x, rx in new for y, ry in old)
        if abs(gap - margin) > 5e-4:  # sampling overestimates distances by < 0.5 mm here
            assert got[i] == (gap < margin), (i, gap)
            checked += 1
    assert checked > 0.8 * n and 0 < got.sum() < n, (checked, got.sum())


def test_gait_moves_expand_to_lift_vias_and_place():
    """A relocation's six waypoints become lift, one move per distinct via and approach
    posture, and place; the leaving finger's become lift and move (no place)."""
    J, F = 4, 4
    q = lambda v: np.full(J, float(v))  # noqa: E731
    relocate = [q(0), q(1), q(1), q(2), q(3), q(4)]  # start, lift-off, vias (one repeats), ...
    leave = [q(0), q(5), q(5), q(5), q(6), q(6)]
    points = np.zeros((2, F, 3))
    rec = gaiting._MoveRecord(
        finger=np.array([1, 2]), holders=np.array([[0, 2, 3], [0, 1, 3]]),
        forces=np.ones((2, 3, 3)), margin=np.array([0.1, 0.2]),
        waypoints=np.stack([relocate, leave]), points=points,
        touching=np.array([[1, 1, 1, 1], [1, 1, 0, 1]], bool),
        holding=np.array([[1, 0, 1, 1], [1, 1, 0, 1]], bool),
        was_touching=np.array([True, True]), joins=np.array([True, False]),
        checks=np.ones((2, 5), bool))
    steps, q_end = gaiting._expand_moves(rec, np.zeros((F, J)))
    kinds = [(s[0], int(s[-1]), float(s[1][s[-1]][0])) for s in steps]
    assert kinds == [("lift", 1, 1.0), ("move", 1, 2.0), ("move", 1, 3.0), ("place", 1, 4.0),
                     ("lift", 2, 5.0), ("move", 2, 6.0)]
    np.testing.assert_array_equal(q_end[1], q(4))
    np.testing.assert_array_equal(q_end[2], q(6))


def test_a_finger_path_is_checked_at_its_waypoints(cylinder_problem):
    """A via posture inside the object fails the path check even with no samples between
    the waypoints (the via postures are plan steps of their own)."""
    from jaxgrasp import ik

    problem, finger = cylinder_problem, int(cylinder_problem.fingers[1])
    kin, q_full = problem.kin, problem.q_rest
    inside = ik.finger_ik(kin, finger, problem.obj.pos, iterations=problem.ik_iterations,
                          restarts=1).q  # the fingertip reaches into the cylinder's axis
    rest = q_full[finger]
    touching = np.zeros(q_full.shape[0], bool)
    path_clear = jax.jit(partial(gaiting._path_clear, n=0))
    assert bool(path_clear(problem, q_full, finger, np.stack([rest, rest, rest]), touching))
    assert not bool(path_clear(problem, q_full, finger, np.stack([rest, inside, rest]),
                               touching))
