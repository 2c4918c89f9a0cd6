"""The memetic step: gradient refinement (optax) of the GA's best individuals.

Synthetic 7-gene problems (as in test_ga: a position in [-1, 1]^3 that must lie in a ball, four
periodic angles) check the refinement's rules and accounting cheaply; the grasp fitness's
gradient is checked against central differences in float64 on one feasible grasp.
"""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxgrasp import chromosome, fitness, ga, memetic
from jaxgrasp.errors import ParameterError

LO = np.array([-1.0, -1.0, -1.0, -np.pi, -np.pi, -np.pi, -np.pi], np.float32)
HI = -LO
PERIODIC = np.array([False, False, False, True, True, True, True])
RADIUS = 0.8

FD_STEP = 1e-6
GRAD_RTOL = 1e-4  # of the largest gradient component


def objective(target, x):
    """Smooth cost (M,) of x (M, 7): squared distance to the target position, 1 - cos of angles."""
    return jnp.sum((x[:, :3] - target[:3]) ** 2, -1) + jnp.sum(1 - jnp.cos(x[:, 3:] - target[3:]),
                                                               -1)


def feasible(x):
    return jnp.sum(x[:, :3] ** 2, -1) <= RADIUS**2


def fitness_fn(target, x):
    return objective(target, x), feasible(x)


def cost_grad_fn(target, x):
    grad = jax.grad(lambda y: jnp.sum(objective(target, y)))(x)
    return jnp.where(feasible(x), objective(target, x), jnp.inf), feasible(x), grad


def sample_fn(target, key, m):
    return jax.random.uniform(key, (m, 7), jnp.float32, LO, HI)


def start_points(key, m):
    """Feasible rows: positions well inside the ball, any angles. Shape: (m, 7)."""
    k1, k2 = jax.random.split(key)
    position = jax.random.uniform(k1, (m, 3), minval=-0.4, maxval=0.4)
    angles = jax.random.uniform(k2, (m, 4), minval=-np.pi, maxval=np.pi)
    return jnp.concatenate([position, angles], -1)


@partial(jax.jit, static_argnames="config")
def refine(target, x, config):
    fit = jnp.where(feasible(x), objective(target, x), jnp.inf)
    return fit, memetic.refine(partial(cost_grad_fn, target), x, fit, LO, HI, PERIODIC, config)


def test_refine_improves_never_worsens_and_stays_feasible():
    inside = jnp.array([0.3, -0.2, 0.1, 3.0, -3.0, 0.5, -0.5], jnp.float32)  # angles near +-pi
    outside = jnp.array([0.9, 0.9, 0.0, 0.0, 0.0, 0.0, 0.0], jnp.float32)  # optimum on the ball
    config = memetic.MemeticConfig(steps=150, learning_rate=0.05)
    x = start_points(jax.random.key(0), 16)
    for target in (inside, outside):
        before, out = refine(target, x, config)
        after = np.asarray(out.fitness)
        assert (after <= np.asarray(before)).all() and np.asarray(out.improved).all()
        assert np.asarray(feasible(out.x)).all()
        assert ((np.asarray(out.x) >= LO) & (np.asarray(out.x) <= HI)).all()
        np.testing.assert_allclose(after, objective(target, out.x), rtol=1e-6)
    # Inside the ball the minimum (0) is reached. With the optimum on the ball's surface the
    # steps keep leaving the ball (the refinement knows feasibility only as a verdict), so the
    # best feasible iterate is kept: better, not optimal.
    _, out = refine(inside, x, config)
    assert np.median(np.asarray(out.fitness)) < 1e-6
    before, out = refine(outside, x, config)
    assert np.median(np.asarray(out.fitness) / np.asarray(before)) < 0.5


def test_refine_keeps_rows_it_cannot_improve():
    """Row 0 sits at the optimum (zero gradient); row 1 is infeasible and three small steps do
    not reach the ball: both come back unchanged."""
    target = jnp.zeros(7, jnp.float32).at[0].set(0.5)
    x = jnp.stack([target, jnp.asarray([0.9, 0.9, 0.9, 0, 0, 0, 0], jnp.float32)])
    _, out = refine(target, x, memetic.MemeticConfig(steps=3, learning_rate=1e-3))
    np.testing.assert_array_equal(np.asarray(out.x), np.asarray(x))
    assert not np.asarray(out.improved).any()
    np.testing.assert_array_equal(np.asarray(out.fitness), [0.0, np.inf])


def test_memetic_ga_counts_gradient_rows_and_beats_the_plain_ga():
    every = 7  # 20 generations: chunks of 7, 7 and 6, each followed by a refinement
    config = ga.GAConfig.paper().replace(max_generations=20, stable_generations=0)
    mem = memetic.MemeticConfig(n_refine=2, steps=4, learning_rate=0.01, every=every)
    targets = start_points(jax.random.key(1), 8)
    keys = ga.run_keys(jax.random.key(2), 8)
    run_memetic = jax.jit(jax.vmap(lambda k, t: memetic.evolve(
        k, partial(fitness_fn, t), partial(cost_grad_fn, t), partial(sample_fn, t), LO, HI,
        PERIODIC, config, mem)))
    run_plain = jax.jit(jax.vmap(lambda k, t: ga.evolve(
        k, partial(fitness_fn, t), partial(sample_fn, t), LO, HI, PERIODIC, config)))
    res, grad_rows = run_memetic(keys, targets)
    plain = run_plain(keys, targets)
    chunks = -(-config.max_generations // every)
    assert (np.asarray(res.generations) == config.max_generations).all()
    assert (np.asarray(grad_rows) == chunks * mem.n_refine * mem.steps).all()
    for run in (res, plain):  # every GA round counted, the gradient rows apart
        rounds = 1 + np.asarray(run.retries) + 2 * config.max_generations
        np.testing.assert_array_equal(run.evaluations, config.n_children * rounds)
    history = np.asarray(res.history)
    assert (np.diff(history, axis=1) <= 0).all() and (history[:, -1] == res.best_fitness).all()
    assert (np.diff(np.asarray(res.population_fitness), axis=1) >= 0).all()
    assert np.median(res.best_fitness) < 0.1 * np.median(plain.best_fitness)


@pytest.mark.parametrize("field, value", [("n_refine", 0), ("steps", 0),
                                          ("learning_rate", float("nan")), ("every", 0)])
def test_config_validation(field, value):
    with pytest.raises(ParameterError, match=field):
        memetic.MemeticConfig(**{field: value})


def as_float64(tree):
    return jax.tree.map(lambda a: jnp.asarray(a, jnp.float64)
                        if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating) else a, tree)


def feasible_grasp(problem, key):
    """The first feasible one of 256 sampled grasps of `problem`. Shape: (7,)."""
    x = chromosome.sample(key, problem.obj.shape, 256, problem.gene_lo, problem.gene_hi,
                          problem.nominal_angles, problem.angle_spread)
    ok = np.flatnonzero(np.asarray(fitness.evaluate(problem, x).feasible))
    assert ok.size, "no feasible grasp among 256 samples"
    return np.asarray(x[ok[0]], np.float64)


def test_grasp_gradient_matches_central_differences(cylinder_problem):
    """d(A . costs)/d(genes) at a feasible grasp: reverse mode through decode, IK (implicit),
    manipulability and the force QP (implicit), against central differences; float64, with the
    IK run to convergence (60 iterations) so that its output is the solution it differentiates.
    Float64 in either CI run (`jax.enable_x64` here), so not in the `x64` rerun: there it cost
    50 s of CPU to repeat the same float64 check."""
    grasp = feasible_grasp(cylinder_problem, jax.random.key(4))
    with jax.enable_x64(True):
        problem = as_float64(cylinder_problem).replace(ik_iterations=60)
        steps = FD_STEP * np.eye(7)
        rows = jnp.asarray(np.concatenate([grasp[None], grasp + steps, grasp - steps]))
        value, ok, grad = jax.jit(memetic.grasp_cost_and_grad)(problem, rows)
        value, ok, grad = np.asarray(value), np.asarray(ok), np.asarray(grad)
    assert ok.all(), "the grasp and its neighbours must be feasible"
    assert np.isfinite(grad).all() and np.abs(grad[0]).max() > 0
    fd = (value[1:8] - value[8:]) / (2 * FD_STEP)
    np.testing.assert_allclose(grad[0], fd, atol=GRAD_RTOL * np.abs(fd).max())


@pytest.mark.slow
def test_synthesize_memetic_on_the_cylinder(cylinder_problem):
    """Two tiny memetic syntheses in one call: a feasible best grasp, its evaluation, the rows
    counted (every generation a chunk: 3 refinements of 2 individuals x 2 steps)."""
    config = ga.GAConfig.paper().replace(pop_size=8, n_parents=4, n_elite=2, max_generations=3,
                                         stable_generations=0)
    mem = memetic.MemeticConfig(n_refine=2, steps=2, every=1)
    out = memetic.synthesize_memetic(cylinder_problem, ga.run_keys(jax.random.key(6), 2),
                                     config, mem)
    syn = out.synthesis
    assert np.asarray(syn.evaluation.feasible).all()
    np.testing.assert_array_equal(out.grad_evaluations, [12, 12])
    np.testing.assert_allclose(syn.evaluation.fitness, syn.population_fitness[:, 0], rtol=1e-4)
    assert (np.diff(np.asarray(syn.history), axis=1) <= 0).all()
