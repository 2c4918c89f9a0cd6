"""The population evaluator: one jit(vmap) call, failures as values, no recompiles."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxgrasp import chromosome as chrom
from jaxgrasp import fitness, gaiting, synthesis
from jaxgrasp.errors import ParameterError
from jaxgrasp.fitness import REASON_BIT, evaluate
from jaxgrasp.problem import make_problem


@pytest.fixture(scope="module")
def population(cylinder_problem):
    p = cylinder_problem
    x = chrom.sample(jax.random.key(1), p.obj.shape, 512, p.gene_lo, p.gene_hi)
    return x, evaluate(p, x)


@pytest.mark.parametrize("kwargs", [{"ik_restarts": 6}, {"ik_restarts": -1}, {"ik_tol": 0.0},
                                    {"alpha_range": (0.5, 0.2)}, {"limit_margin": np.nan}])
def test_bad_problem_parameters_raise_one_line_errors(lms, cylinder, kwargs):
    with pytest.raises(ParameterError, match=next(iter(kwargs))) as info:
        make_problem(lms, cylinder, t_bounds=((0, 0, 0), (1, 1, 1)), **kwargs)
    assert "\n" not in str(info.value)


def test_shapes_and_values(cylinder_problem, population):
    x, ev = population
    n = x.shape[0]
    assert ev.fitness.shape == (n,) and ev.q_full.shape == (n, 16) and ev.forces.shape == (n, 3, 3)
    feasible = np.asarray(ev.feasible)
    fit = np.asarray(ev.fitness)
    # Fitness is finite exactly when feasible; every infeasible element carries a reason.
    np.testing.assert_array_equal(np.isfinite(fit), feasible)
    assert np.all((np.asarray(ev.reasons) != 0) == ~feasible)
    for leaf in jax.tree.leaves(ev):
        arr = np.asarray(leaf)
        if np.issubdtype(arr.dtype, np.floating):
            assert not np.isnan(arr).any()


def test_fitness_formula(cylinder_problem, population):
    """F = ΣA − F_paper with the paper's normalisation (smaller is better)."""
    p = cylinder_problem
    _, ev = population
    t = np.stack([ev.t1, ev.t2, ev.t3], axis=1)
    lo, hi = np.asarray(p.t_lo), np.asarray(p.t_hi)
    c1 = (hi[0] - t[:, 0]) / (hi[0] - lo[0])
    c2 = (t[:, 1] - lo[1]) / (hi[1] - lo[1])
    c3 = (hi[2] - t[:, 2]) / (hi[2] - lo[2])
    a = np.asarray(p.weights)
    paper = a[0] * c1 + a[1] * c2 + a[2] * c3
    np.testing.assert_allclose(np.asarray(ev.costs) @ a, a.sum() - paper, rtol=1e-4, atol=1e-4)
    ok = np.asarray(ev.feasible)
    np.testing.assert_allclose(np.asarray(ev.fitness)[ok], (a.sum() - paper)[ok], rtol=1e-4,
                               atol=1e-4)


def test_feasible_grasps_touch_at_contacts(lms, cylinder_problem, population):
    """Grasping fingertips sit on the contacts (sphere touching the surface)."""
    from jaxgrasp import hand

    _, ev = population
    solved = np.all(np.asarray(ev.ik_residual) < float(cylinder_problem.ik_tol), axis=1)
    ok = np.flatnonzero(solved)[:32]
    assert ok.size > 0
    kin = lms.kin
    fingers = np.asarray(cylinder_problem.fingers)
    for i in ok:
        tips = np.asarray(hand.fingertip_positions(kin, ev.q_full[i]))[fingers]
        expected = np.asarray(ev.contacts_hand[i]) + kin.tip_radius[fingers, None] * np.asarray(
            ev.normals_hand[i]
        )
        np.testing.assert_allclose(tips, expected, atol=1e-4)


def test_reasons_for_bad_chromosomes(cylinder_problem):
    p = cylinder_problem
    centre = np.asarray(0.5 * (p.gene_lo + p.gene_hi))
    bad = np.stack([centre, centre, centre])
    bad[0, 0] = np.nan
    bad[1, :3] = np.asarray(p.gene_hi[:3]) * 3  # centre far outside the object
    ev = evaluate(p, bad)
    assert int(ev.reasons[0]) & REASON_BIT["not_finite"]
    assert int(ev.reasons[1]) & REASON_BIT["centre_outside"]
    assert not np.isnan(np.asarray(ev.t1)).any()
    assert np.all(np.isinf(np.asarray(ev.fitness)[:2]))


def test_the_reported_best_is_the_first_grasp_verified_feasible(cylinder_problem):
    """`synthesis.verified_best` skips a GA best that the full evaluation finds infeasible (a
    verdict flipped on a constraint's boundary), here an infeasible grasp put first, and keeps
    the GA's order otherwise."""
    p = cylinder_problem
    x = chrom.sample(jax.random.key(5), p.obj.shape, 512, p.gene_lo, p.gene_hi,
                     p.nominal_angles, p.angle_spread)
    ev = evaluate(p, x)
    feasible = np.flatnonzero(np.asarray(ev.feasible))
    infeasible = np.flatnonzero(~np.asarray(ev.feasible))
    assert feasible.size >= 2
    runs = np.stack([x[np.array([infeasible[0], feasible[0], feasible[1]])],
                     x[np.array([feasible[1], feasible[0], infeasible[0]])],
                     x[np.array([infeasible[0], infeasible[1], infeasible[2]])]])
    wanted = np.array([feasible[0], feasible[1], infeasible[0]])
    for r, want in enumerate(wanted):
        best, best_ev = synthesis.verified_best(cylinder_problem, jnp.asarray(runs[r]))
        np.testing.assert_array_equal(np.asarray(best), np.asarray(x[want]))
        assert bool(best_ev.feasible) == (r < 2)
        np.testing.assert_allclose(float(best_ev.fitness), float(ev.fitness[want]), rtol=1e-5)
    problems = synthesis.stack_problems([cylinder_problem] * 3)
    best, best_ev = synthesis.verified_best(problems, jnp.asarray(runs), batched_problem=True)
    np.testing.assert_array_equal(np.asarray(best), np.asarray(x[wanted]))
    np.testing.assert_array_equal(np.asarray(best_ev.feasible), [True, True, False])
    # under a trace (a sweep's jitted `synthesize_many`) the small batch cannot be indexed on
    # the host: the same verdicts from the traced path
    traced = jax.jit(lambda pr, r: synthesis.verified_best(pr, r, batched_problem=True))
    best_t, best_ev_t = traced(problems, jnp.asarray(runs))
    np.testing.assert_array_equal(np.asarray(best_t), np.asarray(best))
    np.testing.assert_array_equal(np.asarray(best_ev_t.feasible), [True, True, False])


def test_why_infeasible_gives_the_shares_of_fresh_draws(cylinder_problem):
    """A regrasp with no feasible grasp says why: the commonest reasons among fresh draws of
    each problem (here two with the object out of reach; the shapes of the test above)."""
    p = cylinder_problem
    far = gaiting.at_pose(p, p.obj.pos + np.array([0.0, 0.0, 0.5], np.float32), p.obj.quat)
    problems = synthesis.stack_problems([far, far, p])
    message = gaiting.why_infeasible(problems, jax.random.key(0), 3)
    assert message.startswith("of 9 fresh draws: "), message
    shares = {word.split()[0]: float(word.split()[1])
              for word in message.split(": ")[1].split(", ")}
    assert len(shares) <= 3 and shares.get("ik_failed", 0) >= 200 / 3 - 0.5, message


def test_the_ga_fitness_finishes_the_screened_rows_as_the_full_evaluation_does(
        cylinder_problem):
    """`synthesis.population_fitness` screens every row and finishes only those that pass
    (on a CPU): the same verdicts and fitness as `evaluate_one`, for a shared problem (512
    draws) and for rows with their own problems (weights, μ and the lookahead's poses vary)."""
    import dataclasses
    from functools import partial

    p = cylinder_problem
    x = chrom.sample(jax.random.key(3), p.obj.shape, 512, p.gene_lo, p.gene_hi,
                     p.nominal_angles, p.angle_spread)  # as the GA draws: some feasible
    ev = evaluate(p, x)
    fit, ok = (np.asarray(a) for a in jax.jit(synthesis.population_fitness)(p, x))
    assert 0 < np.asarray(ev.feasible).sum() < x.shape[0] // 2  # most rows are screened out
    np.testing.assert_array_equal(ok, ev.feasible)
    np.testing.assert_allclose(fit[ok], np.asarray(ev.fitness)[ok], rtol=1e-5)
    assert np.isinf(fit[~ok]).all()
    task = gaiting.rotation_task([0, 0, 1], np.radians(16), np.asarray(p.obj.pos), np.radians(2))
    _, poss, quats = gaiting.task_poses(task, p.obj.pos, p.obj.quat)
    ahead = gaiting.with_ahead(p, gaiting.PlannerConfig(), (poss, quats))
    n = 48
    obj = ahead.obj
    variants = [ahead.replace(weights=ahead.weights * (1 + 0.1 * (i % 3)),
                              obj=dataclasses.replace(obj, mu=obj.mu * (1 - i % 4 / 20)))
                for i in range(n)]
    rows = synthesis.stack_problems(variants)
    fit, ok = jax.jit(partial(synthesis.population_fitness, problem_axis=0))(rows, x[:n])
    full = synthesis.evaluate_runs(rows, x[:n, None])
    np.testing.assert_array_equal(ok, full.feasible[:, 0])
    assert 0 < np.asarray(ok).sum() < n
    np.testing.assert_allclose(np.asarray(fit)[np.asarray(ok)],
                               np.asarray(full.fitness)[:, 0][np.asarray(ok)], rtol=1e-5)


def test_batch_isolation(cylinder_problem, population):
    """A NaN or infeasible neighbour does not change an element's result."""
    x, ev = population
    mixed = np.asarray(x[:8]).copy()
    mixed[3] = np.nan
    ev_mixed = evaluate(cylinder_problem, mixed)
    for i in (0, 1, 2, 4, 5, 6, 7):
        one = evaluate(cylinder_problem, mixed[i : i + 1])
        np.testing.assert_allclose(np.asarray(ev_mixed.fitness)[i], np.asarray(one.fitness)[0],
                                   rtol=1e-5)
        assert int(ev_mixed.reasons[i]) == int(one.reasons[0])


def test_determinism(cylinder_problem, population):
    x, ev = population
    again = evaluate(cylinder_problem, x)
    for a, b in zip(jax.tree.leaves(ev), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_parameter_changes_do_not_recompile(cylinder_problem, population):
    """Weights, μ, pose and size are traced: the session's compiled evaluator serves them all."""
    import dataclasses

    x, _ = population
    p = cylinder_problem
    obj = p.obj
    variants = [
        p,
        p.replace(weights=jnp.asarray([1.0, 0.0, 0.0], p.weights.dtype)),
        p.replace(obj=dataclasses.replace(obj, mu=obj.mu * 0.5)),
        p.replace(obj=dataclasses.replace(obj, pos=obj.pos + 0.001)),
        p.replace(obj=dataclasses.replace(
            obj, shape=dataclasses.replace(obj.shape, radius=obj.shape.radius * 1.1))),
    ]
    compiled = fitness.evaluate_batch._cache_size()
    for v in variants:
        evaluate(v, x[:16]).fitness.block_until_ready()
    assert fitness.evaluate_batch._cache_size() == compiled


def test_reach_follows_the_task_as_tracking_does(cylinder_problem):
    """The lookahead term: F gains exactly A4·(1 − reach/H); the poses counted in `reach` are
    followed by the planner's tracking (`gaiting.track`, full evaluation warm-started along
    the task) with no IK or joint-limit failure; a task that stays put is followed all along."""
    from jaxgrasp import gaiting

    p = cylinder_problem
    x = chrom.sample(jax.random.key(2), p.obj.shape, 512, p.gene_lo, p.gene_hi,
                     p.nominal_angles, p.angle_spread)
    x = x[np.flatnonzero(np.asarray(evaluate(p, x).feasible))[:32]]
    task = gaiting.rotation_task([0, 0, 1], np.radians(64), np.asarray(p.obj.pos), np.radians(2))
    _, poss, quats = gaiting.task_poses(task, p.obj.pos, p.obj.quat)
    config = gaiting.PlannerConfig(reach_weight=0.7)
    ahead = gaiting.with_ahead(p, config, (poss, quats))
    horizon = ahead.ahead_pos.shape[0]
    base, scored = evaluate(p, x), evaluate(ahead, x)
    # The same compiled program without the term (the weight is traced): F differs by it alone.
    unweighted = evaluate(ahead.replace(reach_weight=jnp.zeros_like(ahead.reach_weight)), x)
    reach = np.asarray(scored.reach)
    assert horizon == 8 and reach.min() < reach.max() <= horizon, reach
    np.testing.assert_array_equal(scored.feasible, base.feasible)
    np.testing.assert_array_equal(unweighted.reach, scored.reach)
    np.testing.assert_allclose(unweighted.fitness, base.fitness, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(scored.fitness) - np.asarray(unweighted.fitness),
                               0.7 * (1 - reach / horizon), atol=1e-5)
    lost = REASON_BIT["ik_failed"] | REASON_BIT["joint_limit"]
    for i in range(x.shape[0]):
        row = jax.tree.map(lambda a, i=i: a[i], base)
        contacts = chrom.Contacts(row.contacts_object, row.normals_object, jnp.ones(3, bool))
        evs = gaiting.track(p, p.fingers, contacts, row.q, jnp.asarray(ahead.ahead_pos),
                            jnp.asarray(ahead.ahead_quat))
        assert not np.any(np.asarray(evs.reasons)[: reach[i]] & lost), (i, reach[i])
    still = ahead.replace(ahead_pos=jnp.broadcast_to(p.obj.pos, ahead.ahead_pos.shape),
                          ahead_quat=jnp.broadcast_to(p.obj.quat, ahead.ahead_quat.shape))
    assert (np.asarray(evaluate(still, x).reach) == horizon).all()


def test_the_nominal_grasp_plane_stays_with_the_hand(cylinder_problem):
    """`at_pose` turns the object but not the hand's nominal grasp plane: its hand-frame
    rotation is unchanged, and the GA's draws about it stay as often feasible as at the start
    pose (the cylinder is symmetric about its axis), where the plane turned with the object
    (the planner's regrasps before the fix) leaves next to none feasible."""
    import dataclasses

    from jaxgrasp.geometry import axis_angle_quat, euler_xyz_to_mat, quat_mul, quat_to_mat
    from jaxgrasp.problem import at_pose

    p = cylinder_problem
    turn = axis_angle_quat(jnp.asarray([0.0, 0.0, 1.0]), jnp.asarray(np.radians(120.0)))
    quat = quat_mul(turn, p.obj.quat)
    moved = at_pose(p, p.obj.pos, quat)
    in_hand = lambda q: quat_to_mat(q.obj.quat) @ euler_xyz_to_mat(q.nominal_angles)  # noqa: E731
    np.testing.assert_allclose(in_hand(moved), in_hand(p), atol=1e-5)
    turned_along = p.replace(obj=dataclasses.replace(p.obj, quat=quat))

    def feasible_share(q):
        x = chrom.sample(jax.random.key(3), q.obj.shape, 512, q.gene_lo, q.gene_hi,
                         q.nominal_angles, q.angle_spread)
        return float(np.mean(np.asarray(evaluate(q, x).feasible)))

    start, kept, turned = (feasible_share(q) for q in (p, moved, turned_along))
    assert start > 0.02 and kept > 0.5 * start and turned < 0.25 * start, (start, kept, turned)


def test_another_finger_assignment_is_the_problem_built_for_it(lms, cylinder, cylinder_problem):
    """`with_fingers` gives the problem `make_problem` builds for those fingers (its nominal
    grasp plane scanned again) but for the normalisation bounds, which it keeps;
    `other_assignments` lists the two others with the thumb at P1, each finger free in turn."""
    import chex

    from jaxgrasp.problem import other_assignments, with_fingers

    names = ("thumb", "middle", "ring")
    bounds = (np.asarray(cylinder_problem.t_lo), np.asarray(cylinder_problem.t_hi))
    built = make_problem(lms, cylinder, fingers=names, t_bounds=bounds)
    reassigned = with_fingers(cylinder_problem, lms, names)
    chex.assert_trees_all_close(reassigned, built)
    assert not np.allclose(reassigned.nominal_angles, cylinder_problem.nominal_angles)
    index = {name: i for i, name in enumerate(lms.finger_names)}
    expected = [[index[n] for n in f] for f in (names, ("thumb", "index", "middle"))]
    assert [a.tolist() for a in other_assignments(lms, cylinder_problem.fingers)] == expected
