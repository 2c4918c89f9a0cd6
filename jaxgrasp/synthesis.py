"""Grasp synthesis: the paper's GA (`ga.py`) driving the batched evaluator (`fitness.py`)."""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import backend, fitness, ga, sharding
from jaxgrasp import chromosome as chrom


class Synthesis(NamedTuple):
    """The outcome of one synthesis (a leading (R,) axis from `synthesize_many`).

    chromosome: Shape (7,), the best grasp, verified (`verified_best`). evaluation: its
      `fitness.Evaluation`.
    history: Shape (G_max,), best fitness per generation. generations, evaluations: ints.
    population: Shape (N_pop, 7), sorted by fitness. population_fitness: Shape (N_pop,).
    initial_population, initial_fitness: the same of the feasible initial population.
    feasible_found: bool, False when no feasible initial grasp was found.
    """

    chromosome: jnp.ndarray
    evaluation: fitness.Evaluation
    history: jnp.ndarray
    generations: jnp.ndarray
    evaluations: jnp.ndarray
    population: jnp.ndarray
    population_fitness: jnp.ndarray
    initial_population: jnp.ndarray
    initial_fitness: jnp.ndarray
    feasible_found: jnp.ndarray


#: On a CPU the GA's fitness finishes the grasps of a batch of M rows that pass the cheap
#: checks in calls of max(FINISH_ROWS, ceil(M / FINISH_CALLS)) rows; a batch of at most
#: FINISH_ROWS rows (one run's round) is finished whole: its calls would cost more than they
#: save (a converged synthesis 1.3x slower in calls of 6 rows).
FINISH_CALLS = 4
FINISH_ROWS = 32


def population_fitness(problem, x: jnp.ndarray, problem_axis: int | None = None):
    """(fitness, feasible) of chromosomes x (M, 7) for the GA, as `fitness.evaluate_one` gives
    them. Shape: (M,), (M,).

    `problem_axis=0`: row i by its own problem (every leaf with a leading (M,) axis). On a CPU
    every row is screened (`fitness.screen_one`: decoding, IK, limits, collisions, closure)
    and only the rows that pass it are finished (`fitness.finish_one`: the force QP, the gait
    holds, the lookahead's reach), in calls of `FINISH_ROWS` rows or more, as many as they
    fill: most of the GA's draws fail the screening, and the finishing is half of a planner's
    row. A GPU finishes every row (the batch's rows run side by side there; not measured
    otherwise).
    """
    screen = jax.vmap(fitness.screen_one, in_axes=(problem_axis, 0))
    finish = jax.vmap(fitness.finish_one, in_axes=(problem_axis, 0))
    screened = screen(problem, x)
    call_size = max(FINISH_ROWS, -(-x.shape[0] // FINISH_CALLS))
    if backend.on_gpu() or call_size >= x.shape[0]:
        ev = finish(problem, screened)
    else:  # a row's problem goes with it when each row has its own
        fn, rows = ((partial(finish, problem), screened) if problem_axis is None
                    else (lambda rows: finish(*rows), (problem, screened)))
        ev = sharding.masked(fn, rows, screened.reasons == 0, call_size=call_size, fill=screened)
    return ev.fitness, ev.feasible


def _sample(problem, key, m):
    return chrom.sample(key, problem.obj.shape, m, problem.gene_lo, problem.gene_hi,
                        problem.nominal_angles, problem.angle_spread)


def _periodic():
    return jnp.asarray(chrom.PERIODIC)


@partial(backend.jit, static_argnames="config")
def init_state(problem, key: jax.Array, config: ga.GAConfig) -> ga.GAState:
    """The GA's state before its first round for `problem` (`advance` draws the initial
    population)."""
    return ga.init(key, problem.gene_lo, problem.gene_hi, _periodic(), config)


@partial(backend.jit, static_argnames=("config", "n_generations"))
def advance(problem, state: ga.GAState, config: ga.GAConfig, n_generations: int) -> ga.GAState:
    """Run up to `n_generations` more generations (drive a progress bar from Python)."""
    return ga.run(
        state, partial(population_fitness, problem), partial(_sample, problem), problem.gene_lo,
        problem.gene_hi, _periodic(), config, n_generations,
    )


def verified_best(problem, population: jnp.ndarray, batched_problem: bool = False):
    """Each run's best grasp, verified by a full evaluation.

    The first of the run's final population (sorted by the GA's fitness) that the full
    evaluation finds feasible; the GA's best when none is. A grasp on a constraint's boundary
    (the GA's optima often are: force closure, a joint limit) can change verdict between two
    compiled programs (another batch shape or fusion rounds differently), so the GA's best alone
    may be reported infeasible. population: (N, 7), or (R, N, 7) with `problem` batched (R, ...)
    when `batched_problem`. Returns (chromosome (7,) or (R, 7), its `Evaluation`).
    """
    runs = population.reshape((-1,) + population.shape[-2:])
    if batched_problem:
        ev = evaluate_runs(problem, runs)
    else:
        ev = jax.tree.map(lambda x: x.reshape(runs.shape[:2] + x.shape[1:]),
                          fitness.evaluate(problem, runs.reshape(-1, 7)))
    pick = jnp.argmax(ev.feasible, axis=1)  # the first feasible one (0 when none is)

    def take(x):
        index = pick.reshape((-1, 1) + (1,) * (x.ndim - 2))
        chosen = jnp.take_along_axis(x, index, axis=1)[:, 0]
        return chosen if population.ndim == 3 else chosen[0]

    return take(runs), jax.tree.map(take, ev)


def _result(res: ga.GAResult, problem, batched_problem: bool = False) -> Synthesis:
    best, evaluation = verified_best(problem, res.population, batched_problem)
    return Synthesis(
        chromosome=best,
        evaluation=evaluation,
        history=res.history,
        generations=res.generations,
        evaluations=res.evaluations,
        population=res.population,
        population_fitness=res.population_fitness,
        initial_population=res.initial_population,
        initial_fitness=res.initial_fitness,
        feasible_found=res.feasible_found,
    )


def finish(problem, state: ga.GAState) -> Synthesis:
    """Package a GA state as a `Synthesis`, with the best grasp evaluated in full."""
    return _result(ga.result(state), problem)


def _run(problem, key, config) -> ga.GAResult:
    return ga.result(advance(problem, init_state(problem, key, config), config, None))


_run_jit = backend.jit(_run, static_argnames="config")


def synthesize(problem, key: jax.Array, config: ga.GAConfig | None = None) -> Synthesis:
    """Synthesise the best grasp of `problem` with the paper's GA (one compiled call)."""
    return _result(_run_jit(problem, key, config or ga.GAConfig.paper()), problem)


@partial(backend.jit, static_argnames=("config", "batched_problem", "chunks", "tail_rows"))
def _run_many(problem, keys, config, batched_problem, chunks, tail_rows):
    return ga.evolve_many(keys, population_fitness, problem, _sample, problem.gene_lo,
                          problem.gene_hi, _periodic(), config,
                          params_axis=0 if batched_problem else None, chunks=chunks,
                          rows_fitness_fn=partial(population_fitness, problem_axis=0),
                          tail_rows=tail_rows)


_evaluate_all_runs = backend.jit(jax.vmap(jax.vmap(fitness.evaluate_one, in_axes=(None, 0))))
#: Full evaluations of rows x (M, 7), row i by its own problem (batched (M, ...)).
_evaluate_rows = backend.jit(jax.vmap(fitness.evaluate_one))


def evaluate_runs(problem, runs: jnp.ndarray) -> fitness.Evaluation:
    """Full evaluations of chromosomes `runs` (R, N, 7), run r by its own problem (batched
    (R, ...)). Shape: (R, N, ...).

    Up to `fitness.CHUNK` rows in all run as CHUNK rows, each with its run's problem (padded
    with copies of the last row), so every small batch (a plan's regrasp runs, those of
    several plans, a few runs' populations) shares one compiled program; a larger batch is
    one call compiled for its shape, as is every batch under a trace (inside `jit` or
    `shard_map`: a sweep's `synthesize_many`), where the small path cannot index on the host.
    """
    n_runs, n = runs.shape[:2]
    traced = any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((problem, runs)))
    if traced or n_runs * n > fitness.CHUNK:
        return _evaluate_all_runs(problem, runs)
    rows = np.minimum(np.arange(fitness.CHUNK), n_runs * n - 1)  # on the host: no compiles
    ev = _evaluate_rows(jax.tree.map(lambda a: np.asarray(a)[rows // n], problem),
                        np.asarray(runs).reshape(-1, runs.shape[-1])[rows])
    return jax.tree.map(lambda x: x[: n_runs * n].reshape((n_runs, n) + x.shape[1:]), ev)


def synthesize_many(
    problem, keys: jax.Array, config: ga.GAConfig | None = None, *, batched_problem: bool = False,
    chunks: int | None = None, tail_rows: tuple[int, ...] | None = None,
) -> Synthesis:
    """`R` independent syntheses in one compiled call (`ga.evolve_many`).

    `keys`: Shape (R,) (e.g. `ga.run_keys(key, R)`). With `batched_problem`, every array leaf
    of `problem` has a leading (R,) axis (`stack_problems`): seeds, weights, μ, poses and sizes
    of one shape kind then vary per run without recompiling. `chunks`: the fitness calls a
    round of all rows is split into, so that finished runs and unpicked mutants are not
    evaluated (1: every row of every run at every round, in one call; None:
    `ga.default_chunks`), and `tail_rows` the sizes of a smaller last call (None:
    `ga.TAIL_ROWS`).
    """
    res = _run_many(problem, keys, config or ga.GAConfig.paper(), batched_problem, chunks,
                    None if tail_rows is None else tuple(tail_rows))
    return _result(res, problem, batched_problem)


def stack_problems(problems) -> object:
    """Stack problems that share their static structure into one batched problem (R, ...)."""
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *problems)
