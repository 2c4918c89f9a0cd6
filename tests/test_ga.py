"""The paper's GA on synthetic 7-gene problems shaped like the grasp problem.

Genes: a position in the box [-1, 1]^3 (reflected at the bounds) and four angles on the circle
[-pi, pi) (wrapped). Feasible: the position lies in the ball of radius ``radius`` (the default
radius holds half of the box's volume, so about half of the random samples are rejected).
Objective: ``|p - p*|^2 + sum(1 - cos(theta - theta*))``; its constrained minimiser is known in
closed form: ``p*`` projected onto the ball, ``theta*``, with value ``(|p*| - radius)_+^2``.
"""

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxgrasp import ga
from jaxgrasp.errors import ParameterError

PI = np.pi
LO = np.array([-1.0, -1.0, -1.0, -PI, -PI, -PI, -PI], np.float32)
HI = -LO
PERIODIC = np.array([False, False, False, True, True, True, True])
HALF_VOLUME_RADIUS = (3.0 / PI) ** (1.0 / 3.0)  # (4/3) pi r^3 = 8 / 2

PAPER = ga.GAConfig.paper()
SHORT = PAPER.replace(max_generations=50, stable_generations=0)  # no stability test

# At the paper's stability stop (F_fit improved by < 1e-3 relative in 30 generations), over
# 16 runs: the median run is close to the optimum, the worst one still near it.
POSITION_TOL = {"median": 0.02, "max": 0.15}  # |p - p_opt|
ANGLE_TOL = {"median": 0.01, "max": 0.1}  # short-arc |theta - theta*|, worst of the 4 angles
FITNESS_GAP_TOL = {"median": 1e-3, "max": 0.02}  # F(best) - F(optimum)
SEAM_ANGLE_TOL = 0.1  # angle optima at +-(pi - 0.05), after 50 generations
BATCH_RTOL = 1e-6  # vmapped vs single fitness maths differ by float32 ulps (same trajectory)
BOX_ATOL = 1e-5  # float32 wrap/reflect of values up to 12 (a few ulps of 4 pi)


def sphere_fitness(params, x):
    """Shape: x (M, 7) -> fitness (M,), feasible (M,).

    A negative radius makes nothing feasible; the fitness is NaN (while flagged feasible)
    where ``x[:, 0] < nan_below``.
    """
    position, angles = x[:, :3], x[:, 3:]
    fitness = jnp.sum((position - params["target"][:3]) ** 2, -1) + jnp.sum(
        1 - jnp.cos(angles - params["target"][3:]), -1
    )
    fitness = jnp.where(position[:, 0] < params["nan_below"], jnp.nan, fitness)
    radius = params["radius"]
    return fitness, jnp.sum(position**2, -1) <= radius * jnp.abs(radius)


def box_sampler(params, key, m):
    """Uniform candidates in the box. Shape: (m, 7)."""
    return jax.random.uniform(key, (m, 7), jnp.float32, LO, HI)


def make_params(key, n_runs, radius=HALF_VOLUME_RADIUS, outside=False):
    """Random targets: positions inside the ball (or outside it), angles anywhere on the circle."""
    k_dir, k_len, k_ang = jax.random.split(key, 3)
    direction = jax.random.normal(k_dir, (n_runs, 3))
    direction /= jnp.linalg.norm(direction, axis=-1, keepdims=True)
    low, high = (1.05 * radius, 1.6) if outside else (0.0, 0.85 * radius)
    length = jax.random.uniform(k_len, (n_runs, 1), minval=low, maxval=high)
    angles = jax.random.uniform(k_ang, (n_runs, 4), minval=-PI, maxval=PI)
    target = jnp.concatenate([jnp.clip(direction * length, -0.99, 0.99), angles], -1)
    return {
        "target": target,
        "radius": jnp.full((n_runs,), radius, jnp.float32),
        "nan_below": jnp.full((n_runs,), -jnp.inf, jnp.float32),
    }


def take(params, i):
    return jax.tree.map(lambda leaf: leaf[i], params)


def angle_gap(a, b):
    return np.abs((np.asarray(a) - np.asarray(b) + PI) % (2 * PI) - PI)


def assert_states_equal(a, b):
    as_numbers = lambda leaf: (
        jax.random.key_data(leaf) if jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key) else leaf
    )
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(as_numbers(x), as_numbers(y))


def evolve_batch(config, chunks=None, tail_rows=None):
    """Runs in one call; ``lo`` is shared (D,) or per run (R, D)."""
    return jax.jit(
        lambda keys, params, lo: ga.evolve_many(
            keys, sphere_fitness, params, box_sampler, lo, HI, PERIODIC, config, chunks=chunks,
            tail_rows=tail_rows,
        )
    )


def init_short(key):
    """A run before its first round (`run` draws the initial population)."""
    return ga.init(key, LO, HI, PERIODIC, SHORT)


@jax.jit
def run_short(state, params, n_generations):
    fitness_fn, sample_fn = partial(sphere_fitness, params), partial(box_sampler, params)
    return ga.run(state, fitness_fn, sample_fn, LO, HI, PERIODIC, SHORT, n_generations)


def evolve_short(key, params):
    """One run alone (not vmapped), as ``ga.evolve`` does it: init, then run to the stop."""
    return ga.result(run_short(init_short(key), params, SHORT.max_generations))


@pytest.fixture(scope="module")
def paper_runs():
    """16 paper-GA runs to the stability stop: 8 optima inside the ball, 8 on its surface."""
    params = jax.tree.map(
        lambda a, b: jnp.concatenate([a, b]),
        make_params(jax.random.key(1), 8),
        make_params(jax.random.key(2), 8, outside=True),
    )
    keys = ga.run_keys(jax.random.key(3), 16)
    return params, evolve_batch(PAPER)(keys, params, LO)


@pytest.fixture(scope="module")
def thousand_runs():
    params = make_params(jax.random.key(10), 1000)
    keys = ga.run_keys(jax.random.key(11), 1000)
    per_run_lo = np.broadcast_to(LO, (1000, 7))  # bounds may vary per run: (R, D)
    # in calls of 8,000 rows (3 a round at most): the runs alone are the reference
    return keys, params, jax.device_get(evolve_batch(SHORT, chunks=3)(keys, params, per_run_lo))


def test_paper_ga_converges_to_the_known_constrained_optimum(paper_runs):
    params, res = paper_runs
    target = np.asarray(params["target"])
    radius = np.asarray(params["radius"])[:, None]
    norm = np.linalg.norm(target[:, :3], axis=-1, keepdims=True)
    optimum = np.where(norm > radius, target[:, :3] * radius / norm, target[:, :3])
    best_x = np.asarray(res.best_x)
    assert np.asarray(res.feasible_found).all()
    optimum_fitness = np.maximum(norm[:, 0] - radius[:, 0], 0.0) ** 2
    errors = [
        (np.linalg.norm(best_x[:, :3] - optimum, axis=-1), POSITION_TOL),
        (angle_gap(best_x[:, 3:], target[:, 3:]).max(-1), ANGLE_TOL),
        (np.asarray(res.best_fitness) - optimum_fitness, FITNESS_GAP_TOL),
    ]
    for error, tol in errors:
        assert np.median(error) < tol["median"] and error.max() < tol["max"], error
    assert (np.asarray(res.best_fitness) >= optimum_fitness - 1e-6).all()
    assert (np.linalg.norm(best_x[:, :3], axis=-1) <= radius[:, 0]).all()


def test_stability_stop_triggers_before_max_generations(paper_runs):
    _, res = paper_runs
    generations = np.asarray(res.generations)
    assert np.asarray(res.converged).all()
    assert (generations < PAPER.max_generations).all()
    assert (generations >= PAPER.stable_generations).all()
    history = np.asarray(res.history)
    for run_history, g in zip(history, generations, strict=True):
        window = run_history[g - 1 - PAPER.stable_generations : g]
        assert window[0] - window[-1] <= PAPER.stable_rtol * abs(window[0])
        assert (run_history[g:] == run_history[g - 1]).all()  # padded after the stop


def test_no_stability_test_runs_to_max_generations(thousand_runs):
    _, _, res = thousand_runs
    assert (res.generations == SHORT.max_generations).all() and not res.converged.any()


def test_every_generation_feasible_and_in_box_one_generation_chunks_equal_one_run():
    params = take(make_params(jax.random.key(6), 1), 0)
    params["target"] = params["target"].at[3:5].set(jnp.array([PI - 0.05, -PI + 0.05]))
    key = jax.random.key(7)
    state = init_short(key)
    crossed_seam = False
    while not bool(state.done):
        state = run_short(state, params, 1)
        population = np.asarray(state.population)
        assert np.isfinite(np.asarray(state.fitness)).all()
        assert (np.linalg.norm(population[:, :3], axis=-1) <= params["radius"]).all()
        assert ((population >= LO) & (population <= HI)).all()
        angles = population[:, 3:5]
        crossed_seam |= bool(((angles > 2.5).any(0) & (angles < -2.5).any(0)).any())
    assert int(state.generation) == SHORT.max_generations
    assert crossed_seam  # the population straddles +-pi around the angle optima
    chunked = ga.result(state)
    assert_states_equal(chunked, evolve_short(key, params))
    assert (angle_gap(chunked.best_x[3:5], params["target"][3:5]) < SEAM_ANGLE_TOL).all()


def test_elitism_history_never_increases(thousand_runs):
    _, _, res = thousand_runs
    assert (np.diff(res.history, axis=-1) <= 0).all()
    assert (res.history[:, -1] == res.best_fitness).all()
    assert (res.population_fitness[:, 0] == res.best_fitness).all()
    assert (np.diff(res.population_fitness, axis=-1) >= 0).all()


def test_thousand_runs_in_one_call_equal_runs_alone(thousand_runs):
    keys, params, res = thousand_runs
    assert res.best_x.shape == (1000, 7) and res.history.shape == (1000, SHORT.max_generations)
    assert res.feasible_found.all() and np.isfinite(res.best_fitness).all()
    for i in (0, 737):
        alone = evolve_short(keys[i], take(params, i))
        for batched, single in zip(
            jax.tree.leaves(take(res, i)), jax.tree.leaves(alone), strict=True
        ):
            if np.issubdtype(single.dtype, np.floating):
                np.testing.assert_allclose(batched, single, rtol=BATCH_RTOL)
            else:
                np.testing.assert_array_equal(batched, single)


def test_runs_with_only_counted_rows_evaluated_equal_every_row_evaluated(paper_runs):
    """``chunks`` only changes which rows are evaluated (the going runs' counted ones), not
    what a run does: 16 runs (one with nothing feasible, done after its initial rounds) with
    every row evaluated (1 call) and only the counted rows (3 calls a round at most, then
    also with the last rows in a call of 40 or 10)."""
    params, _ = paper_runs
    params = {**params, "radius": params["radius"].at[5].set(-1.0)}
    keys = ga.run_keys(jax.random.key(3), 16)
    whole, counted, tailed = (evolve_batch(PAPER, chunks, tail)(keys, params, LO)
                              for chunks, tail in ((1, ()), (3, ()), (3, (40, 10))))
    assert not counted.feasible_found[5] and counted.feasible_found.sum() == 15
    assert len(set(np.asarray(counted.generations).tolist())) > 2  # runs stop at other rounds
    for result in (counted, tailed):
        for a, b in zip(jax.tree.leaves(result), jax.tree.leaves(whole), strict=True):
            if np.issubdtype(a.dtype, np.floating):
                np.testing.assert_allclose(a, b, rtol=BATCH_RTOL)
            else:
                np.testing.assert_array_equal(a, b)


def row_sums(params, x):
    """Always feasible: an evaluated row's fitness is finite, a skipped one's inf."""
    return jnp.sum(x, axis=-1) + params["radius"], jnp.ones(x.shape[0], bool)


def test_only_counted_rows_are_evaluated():
    """8 runs of 6 rows in calls of 12 rows (8 counted rows: one call; 18: two; none), or with
    a last call of 8 rows: each counted row by its own run's params (the rows-fitness of
    several runs' rows, and the default one, a call a row); the other rows get inf,
    infeasible."""
    params = make_params(jax.random.key(20), 8)
    candidates = jax.vmap(partial(box_sampler, None, m=6))(jax.random.split(jax.random.key(21), 8))
    one_call = np.zeros((8, 6), bool)
    one_call[5], one_call[2, [0, 3]] = True, True
    two_calls = np.zeros((8, 6), bool)
    two_calls[[1, 2, 6]] = True

    def rows_sums(row_params, x):  # rows of several runs, each with its own params
        return jnp.sum(x, axis=-1) + row_params["radius"], jnp.ones(x.shape[0], bool)

    for rows_fitness, tail_sizes in ((rows_sums, ()), (ga._one_row_each(row_sums), ()),
                                     (rows_sums, (8,))):
        evaluate = jax.jit(partial(ga._evaluate_needed, row_sums, rows_fitness, params_axis=0,
                                   chunks=4, tail_sizes=tail_sizes))
        for needed in (one_call, two_calls, np.zeros((8, 6), bool)):
            fitness, feasible = evaluate(params, candidates=candidates, needed=needed)
            np.testing.assert_array_equal(np.isfinite(np.asarray(fitness)), needed)
            np.testing.assert_array_equal(feasible, needed)
            for run in range(8):
                alone, _ = ga._evaluate(partial(row_sums, take(params, run)), candidates[run])
                np.testing.assert_allclose(np.asarray(fitness[run])[needed[run]],
                                           np.asarray(alone)[needed[run]], rtol=1e-6)
    with pytest.raises(ParameterError, match="chunks"):
        ga.evolve_many(ga.run_keys(jax.random.key(0), 2), sphere_fitness, params, box_sampler,
                       LO, HI, PERIODIC, SHORT, chunks=0)
    for bad in ((8, 0), 8):
        with pytest.raises(ParameterError, match="tail_rows"):
            ga.evolve_many(ga.run_keys(jax.random.key(0), 2), sphere_fitness, params,
                           box_sampler, LO, HI, PERIODIC, SHORT, chunks=2, tail_rows=bad)


def test_a_mutation_round_counts_only_its_picked_mutants():
    """The rows a round's fitness counts: all rows of an initial or crossover round, the
    picked mutants of a mutation round (P_M = 0.25: some of the 18, never the padding)."""
    params = take(make_params(jax.random.key(8), 1), 0)
    state = run_short(init_short(jax.random.key(9)), params, 3)
    space = ga._space(LO, HI, PERIODIC)
    sample = partial(box_sampler, params)
    assert not state.initialising(SHORT)
    crossing = dataclasses.replace(state, crossover_rounds=jnp.zeros((), jnp.int32),
                                   filled=jnp.zeros((), jnp.int32))
    _, proposal = ga._propose(crossing, sample, space, SHORT)
    assert proposal["crossing"] and proposal["needed"].all()
    mutating = dataclasses.replace(state, filled=jnp.asarray(SHORT.n_children // 2, jnp.int32))
    _, proposal = ga._propose(mutating, sample, space, SHORT)
    picked = np.asarray(proposal["picked"])
    assert not proposal["crossing"] and 0 < picked.sum() < picked.size
    padding = np.zeros(SHORT.n_children - picked.size, bool)
    np.testing.assert_array_equal(proposal["needed"], np.r_[picked, padding])
    _, proposal = ga._propose(init_short(jax.random.key(9)), sample, space, SHORT)
    assert proposal["initialising"] and proposal["needed"].all()


def test_default_calls_by_rows():
    if jax.default_backend() != "cpu":
        pytest.skip("CPU call sizes")
    assert [ga.default_chunks(rows) for rows in (96, 192, 480, 1536, 240_000)] == [1, 1, 4, 4, 4]


def test_default_calls_on_a_gpu(monkeypatch):
    monkeypatch.setattr(ga.backend, "on_gpu", lambda: True)
    rows = (24_000, 120_000, 179_999, 180_000, 240_000, 2_400_000)
    assert [ga.default_chunks(r) for r in rows] == [1, 2, 2, 3, 4, 4]
    assert ga.default_tail_rows() == (10_000,)


def test_same_key_is_bit_identical_other_key_differs():
    params = take(make_params(jax.random.key(8), 1), 0)
    first = evolve_short(jax.random.key(9), params)
    again = evolve_short(jax.random.key(9), params)
    other = evolve_short(jax.random.key(99), params)
    assert_states_equal(first, again)
    assert not np.array_equal(first.population, other.population)


def test_evaluations_count_the_rows_fitness_fn_received_float64_kept():
    """A small ball (3 % of the box) forces retries; rows are counted on the host."""
    rows = []

    def counted_fitness(x):
        jax.debug.callback(lambda batch: rows.append(batch.shape[0]), x)
        params = {"target": jnp.zeros(7, x.dtype), "radius": 0.4, "nan_below": -jnp.inf}
        return sphere_fitness(params, x)

    config = SHORT.replace(max_generations=20)
    with jax.enable_x64(True):
        lo, hi = LO.astype(np.float64), HI.astype(np.float64)
        sample = lambda key, m: jax.random.uniform(key, (m, 7), jnp.float64, lo, hi)
        state = jax.jit(lambda key: ga.run(ga.init(key, lo, hi, PERIODIC, config),
                                           counted_fitness, sample, lo, hi, PERIODIC, config)
                        )(jax.random.key(12))
        jax.block_until_ready(state)
    res = ga.result(state)
    assert res.best_x.dtype == np.float64 and res.history.dtype == np.float64
    assert res.population_fitness.dtype == np.float64
    generations, retries = int(res.generations), int(res.retries)
    assert generations == config.max_generations
    assert int(res.evaluations) == sum(rows)
    assert set(rows) == {config.n_children}  # one call size: initial, crossover, mutants
    init_retries = int(state.init_rounds) - 1
    crossover_retries = retries - init_retries
    assert init_retries > 0 and crossover_retries > 0
    # the initial rounds, then each generation's crossover rounds (one + retries) and mutants
    assert len(rows) == int(state.init_rounds) + 2 * generations + crossover_retries
    assert (np.linalg.norm(res.population[:, :3], axis=-1) <= 0.4).all()


def test_no_feasible_point_is_a_value_not_nan():
    params = take(make_params(jax.random.key(13), 1, radius=-1.0), 0)
    res = evolve_short(jax.random.key(13), params)
    assert not bool(res.feasible_found)
    assert float(res.best_fitness) == np.inf
    assert int(res.generations) == 0
    init_rounds = SHORT.max_init_retries + 1
    assert int(res.evaluations) == init_rounds * SHORT.n_children
    assert int(res.retries) == SHORT.max_init_retries
    assert not np.isnan(np.asarray(res.history)).any()
    assert (
        np.isfinite(np.asarray(res.best_x)).all() and np.isfinite(np.asarray(res.population)).all()
    )


def test_nan_fitness_counts_as_infeasible():
    params = take(make_params(jax.random.key(14), 1), 0)
    params["target"] = params["target"].at[0].set(-0.9)  # the optimum lies in the NaN slab
    params["nan_below"] = jnp.float32(-0.5)
    res = evolve_short(jax.random.key(14), params)
    assert np.isfinite(np.asarray(res.population_fitness)).all()
    assert (np.asarray(res.population)[:, 0] >= -0.5).all()
    assert float(res.best_x[0]) < -0.45  # pressed against the slab


def test_blend_interpolates_angles_along_the_short_arc():
    space = ga._space(LO, HI, PERIODIC)
    a = jnp.array([0.9, -0.9, 0.0, PI - 0.1, -PI + 0.1, 0.0, 1.0], jnp.float32)
    b = jnp.array([0.95, -0.95, 0.0, -PI + 0.1, PI - 0.1, 0.0, 1.0], jnp.float32)
    u = jax.random.uniform(jax.random.key(16), (4096, 2, 7))
    blend = jax.jit(jax.vmap(partial(ga._blend, space=space, alpha=0.5), in_axes=(None, None, 0)))
    children = np.asarray(blend(a, b, u)).reshape(-1, 7)
    assert ((children >= LO) & (children <= HI)).all()
    # Short arc between pi - 0.1 and -pi + 0.1 has length 0.2; BLX-0.5 stays within 0.1 of it.
    assert (angle_gap(children[:, 3], PI) <= 0.2 + 1e-5).all()
    assert (angle_gap(children[:, 4], PI) <= 0.2 + 1e-5).all()
    # Gene 0: BLX-0.5 range [0.875, 0.975]; gene 1 reflected at -1: [-0.975, -0.875].
    assert (children[:, 0] >= 0.875 - 1e-6).all() and (children[:, 0] <= 0.975 + 1e-6).all()
    np.testing.assert_allclose(
        children[:, 5:], np.broadcast_to([0.0, 1.0], (8192, 2)), atol=BOX_ATOL
    )


def reflect_and_wrap_reference(x):
    """Mirror at the bounds one bounce at a time; angles by Python's modulo."""
    out = []
    for value, lo, hi, periodic in zip(x, LO, HI, PERIODIC, strict=True):
        value, lo, hi = float(value), float(lo), float(hi)
        if periodic:
            value = lo + (value - lo) % (hi - lo)
        while not lo <= value <= hi:
            value = 2 * hi - value if value > hi else 2 * lo - value
        out.append(value)
    return out


def test_into_box_reflects_and_wraps_against_a_reference():
    space = ga._space(LO, HI, PERIODIC)
    x = jax.random.uniform(jax.random.key(17), (256, 7), minval=-12.0, maxval=12.0)
    expected = np.array([reflect_and_wrap_reference(row) for row in np.asarray(x)])
    into_box = jax.jit(partial(ga._into_box, space=space))
    np.testing.assert_allclose(into_box(x), expected, atol=BOX_ATOL)


def test_run_draws_the_population_first_counts_generations_and_freezes_a_finished_run():
    params = take(make_params(jax.random.key(18), 1), 0)
    fresh = init_short(jax.random.key(19))
    assert bool(fresh.initialising(SHORT)) and int(fresh.evaluations) == 0
    one = run_short(fresh, params, 1)
    assert int(one.generation) == 1 and not bool(one.initialising(SHORT))
    assert bool(one.feasible_found) and int(one.init_rounds) >= 1
    assert np.isfinite(np.asarray(one.initial_fitness)).all()
    assert_states_equal(run_short(one, params, 1), run_short(fresh, params, 2))
    finished = run_short(fresh, params, SHORT.max_generations)
    assert bool(finished.done) and int(finished.generation) == SHORT.max_generations
    assert_states_equal(run_short(finished, params, 1), finished)


@pytest.mark.parametrize(
    "changes, field",
    [
        ({"pop_size": 1}, "pop_size"),
        ({"p_mutation": 1.5}, "p_mutation"),
        ({"p_crossover": -0.1}, "p_crossover"),
        ({"p_mutation": float("nan")}, "p_mutation"),
        ({"n_elite": 25}, "n_elite"),
        ({"n_parents": 30}, "n_parents"),
        ({"n_parents": 1}, "n_parents"),
        ({"max_generations": 0}, "max_generations"),
        ({"stable_generations": -1}, "stable_generations"),
        ({"crossover_rounds": 0}, "crossover_rounds"),
        ({"max_init_retries": -1}, "max_init_retries"),
        ({"mutation_scale_min": 0.0}, "mutation_scale"),
        ({"mutation_scale_min": 0.5, "mutation_scale_max": 0.1}, "mutation_scale"),
    ],
)
def test_config_validation(changes, field):
    with pytest.raises(ParameterError, match=field) as error:
        PAPER.replace(**changes)
    assert "\n" not in str(error.value)


def test_config_is_static_and_paper_values():
    assert hash(PAPER) == hash(ga.GAConfig())
    assert (PAPER.pop_size, PAPER.n_parents, PAPER.n_elite) == (24, 12, 6)
    assert (PAPER.p_crossover, PAPER.p_mutation, PAPER.max_generations) == (1.0, 0.25, 1000)


def test_bad_bounds_and_fitness_shapes_raise():
    with pytest.raises(ParameterError, match="shape"):
        ga.evolve(jax.random.key(0), None, None, LO, HI[:3], PERIODIC, SHORT)
    with pytest.raises(ParameterError, match="fitness_fn"):
        ga.evolve(
            jax.random.key(0),
            lambda x: (x, jnp.ones(x.shape[0], bool)),
            partial(box_sampler, None),
            LO,
            HI,
            PERIODIC,
            SHORT,
        )
