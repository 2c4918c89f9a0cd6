"""Memetic GA: the paper's GA with a gradient refinement of its best individuals (optax).

The grasp fitness is differentiable where a grasp is feasible: decoding (ray casts), the
fingers' IK (implicit derivative, `ik.finger_ik`), the manipulability and the contact-force QP
(implicit derivative, `forces.contact_forces`). `grasp_cost_and_grad` gives the fitness and the
gradient of the weighted, normalised cost ``A · costs`` (the fitness without its feasibility
mask, equal to it where the grasp is feasible).

`refine` runs ``steps`` Adam steps from each row, its learning rate decaying from
``learning_rate`` to 0 on a cosine (a fixed budget that ends with small steps), in genes scaled
to the box (``u = (x - lo) / (hi - lo)``, so ``learning_rate`` is a fraction of each gene's range),
periodic genes wrapped and the others reflected into the box after each step (`ga`'s rule).
Every iterate is evaluated on the way (the value of each value-and-gradient call) and a row is
replaced by its best *feasible* iterate only where that beats it (Lamarckian): a refinement
never makes an individual worse or infeasible. An infeasible iterate sends its row back to its
best feasible point with half the step (optima often lie on the feasibility boundary).

`run` / `evolve` (generic, like `ga.run` / `ga.evolve`) run the GA in chunks of
``memetic.every`` generations and refine the ``n_refine`` best individuals after each chunk,
the last one included (so also after the stability stop). The population is re-sorted and the
generation's best fitness in the history lowered to the refined best; the stability test sees
it from the next generation on. `synthesize_memetic` does this for grasp problems, R runs in
one compiled call.

Cost accounting: ``evaluations`` counts the GA's plain evaluations only, ``grad_evaluations``
the value-and-gradient rows (``n_refine · steps`` per chunk). Compare with the plain GA at
``evaluations + ratio · grad_evaluations``, ``ratio`` being the measured cost of one
value-and-gradient row over one plain evaluation row (`benchmarks/memetic.py`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from jaxgrasp import backend, fitness, ga, synthesis
from jaxgrasp.errors import ParameterError

CostGradFn = Callable[[jax.Array], tuple[jax.Array, jax.Array, jax.Array]]
"""``x (M, D) -> (fitness (M,), feasible (M,) bool, gradient (M, D))``: the fitness (``inf``
where infeasible) and the gradient of a smooth cost equal to it where feasible."""


@dataclasses.dataclass(frozen=True)
class MemeticConfig:
    """The refinement's settings (static: a valid ``jax.jit`` static argument)."""

    n_refine: int = 4  # best individuals refined after each chunk
    steps: int = 8  # Adam steps per refinement (value-and-gradient calls per individual)
    learning_rate: float = 1e-3  # in units of each gene's range
    every: int = 10  # generations between refinements

    def __post_init__(self):
        checks = [
            (self.n_refine >= 1, f"n_refine must be >= 1, got {self.n_refine}"),
            (self.steps >= 1, f"steps must be >= 1, got {self.steps}"),
            (self.learning_rate > 0, f"learning_rate must be > 0, got {self.learning_rate}"),
            (self.every >= 1, f"every must be >= 1, got {self.every}"),
        ]
        for ok, message in checks:
            if not ok:  # also rejects NaN
                raise ParameterError(f"MemeticConfig: {message}")


class Refined(NamedTuple):
    """Outcome of `refine`: x (M, D), fitness (M,) (``inf`` infeasible), improved (M,) bool."""

    x: jax.Array
    fitness: jax.Array
    improved: jax.Array


def refine(cost_grad_fn: CostGradFn, x, x_fitness, lo, hi, periodic,
           config: MemeticConfig) -> Refined:
    """Adam from each row of ``x`` (M, D); keep each row's best feasible iterate.

    ``x_fitness`` (M,): the fitness of ``x`` (``inf`` if infeasible); a row changes only where
    an iterate is feasible and strictly better. An infeasible iterate sends its row back to its
    best feasible point with its steps halved from then on (a backtracking along the Adam
    direction, for optima on the feasibility boundary). ``lo``, ``hi``, ``periodic``: (D,), the
    box. Costs ``config.steps`` calls of ``cost_grad_fn`` on M rows.
    """
    space = ga._space(lo, hi, periodic)
    optimiser = optax.adam(optax.cosine_decay_schedule(config.learning_rate, config.steps))
    to_genes = lambda u: space.lo + u * space.width
    to_unit = lambda genes: (genes - space.lo) / space.width

    def step(carry, _):
        u, opt_state, scale, best_x, best_f = carry
        genes = to_genes(u)
        value, feasible, grad = cost_grad_fn(genes)
        better = feasible & (value < best_f)
        best_x = jnp.where(better[:, None], genes, best_x)
        best_f = jnp.where(better, value, best_f)
        back = ~feasible & jnp.isfinite(best_f)
        scale = jnp.where(back, 0.5 * scale, scale)
        grad = jnp.where(jnp.isfinite(grad), grad, 0.0) * space.width
        updates, opt_state = optimiser.update(grad, opt_state)
        base = jnp.where(back[:, None], to_unit(best_x), u)
        moved = ga._into_box(to_genes(base + scale[:, None] * updates), space)
        return (to_unit(moved), opt_state, scale, best_x, best_f), None

    u0 = to_unit(x)
    carry = (u0, optimiser.init(u0), jnp.ones_like(x_fitness), x, x_fitness)
    (*_, best_x, best_f), _ = jax.lax.scan(step, carry, None, length=config.steps)
    return Refined(best_x, best_f, best_f < x_fitness)


class MemeticState(NamedTuple):
    """A GA state and the value-and-gradient rows spent on refinements so far (int32)."""

    ga: ga.GAState
    grad_evaluations: jax.Array


def _refine_best(state: ga.GAState, cost_grad_fn, lo, hi, periodic, config: ga.GAConfig,
                 memetic: MemeticConfig):
    """Refine the ``n_refine`` best of a GA state; returns the state and the rows spent."""
    k = min(memetic.n_refine, config.pop_size)
    out = refine(cost_grad_fn, state.population[:k], state.fitness[:k], lo, hi, periodic,
                 memetic)
    population, population_fitness = ga._sorted(
        state.population.at[:k].set(out.x), state.fitness.at[:k].set(out.fitness),
        config.pop_size)
    last = jnp.maximum(state.generation - 1, 0)
    history = state.history.at[last].min(population_fitness[0])
    refined = dataclasses.replace(state, population=population, fitness=population_fitness,
                                  history=history)
    return refined, k * memetic.steps


def run(state: MemeticState, fitness_fn: ga.FitnessFn, cost_grad_fn: CostGradFn,
        sample_fn: ga.SampleFn, lo, hi, periodic, config: ga.GAConfig, memetic: MemeticConfig,
        n_chunks: int | None = None) -> MemeticState:
    """Up to ``n_chunks`` chunks (all that are left if None) of ``memetic.every`` generations,
    each followed by a refinement of the best individuals; a finished run is left unchanged."""
    limit = -(-config.max_generations // memetic.every) if n_chunks is None else n_chunks

    def chunk(carry):
        count, s = carry
        ran = ga.run(s.ga, fitness_fn, sample_fn, lo, hi, periodic, config, memetic.every)
        refined, rows = _refine_best(ran, cost_grad_fn, lo, hi, periodic, config, memetic)
        found = ran.feasible_found  # no refinement of a run without a feasible population
        new = MemeticState(jax.tree.map(lambda a, b: jnp.where(found, b, a), ran, refined),
                           s.grad_evaluations + jnp.where(found, rows, 0))
        return count + 1, jax.tree.map(lambda a, b: jnp.where(s.ga.done, a, b), s, new)

    zero = jnp.zeros((), jnp.int32)
    _, state = jax.lax.while_loop(lambda c: ~c[1].ga.done & (c[0] < limit), chunk, (zero, state))
    return state


def evolve(key, fitness_fn: ga.FitnessFn, cost_grad_fn: CostGradFn, sample_fn: ga.SampleFn,
           lo, hi, periodic, config: ga.GAConfig | None = None,
           memetic: MemeticConfig | None = None) -> tuple[ga.GAResult, jax.Array]:
    """`ga.evolve` with a refinement every ``memetic.every`` generations (pure JAX, jit it).

    Defaults: ``GAConfig.paper()``, ``MemeticConfig()``. Returns the `ga.GAResult` and the
    value-and-gradient rows spent (int32).
    """
    config, memetic = config or ga.GAConfig.paper(), memetic or MemeticConfig()
    state = ga.init(key, lo, hi, periodic, config)
    state = run(MemeticState(state, jnp.zeros((), jnp.int32)), fitness_fn, cost_grad_fn,
                sample_fn, lo, hi, periodic, config, memetic)
    return ga.result(state.ga), state.grad_evaluations


# ------------------------------------------------------------------------------- grasps


def smooth_cost(problem, x: jax.Array) -> tuple[jax.Array, fitness.Evaluation]:
    """``weights · costs`` of one chromosome (Shape (7,)), feasible or not, and its Evaluation."""
    ev = fitness.evaluate_one(problem, x)
    return problem.weights @ ev.costs, ev


def grasp_cost_and_grad(problem, x: jax.Array):
    """The `CostGradFn` of a grasp problem: fitness (M,), feasible (M,), gradient (M, 7)."""
    value_and_grad = jax.value_and_grad(partial(smooth_cost, problem), has_aux=True)
    (_, ev), grad = jax.vmap(value_and_grad)(x)
    return ev.fitness, ev.feasible, grad


class MemeticSynthesis(NamedTuple):
    """A `synthesis.Synthesis` and its value-and-gradient rows (leading (R,) axes)."""

    synthesis: synthesis.Synthesis
    grad_evaluations: jax.Array


def _run(problem, key, config, memetic):
    return evolve(key, partial(synthesis.population_fitness, problem),
                  partial(grasp_cost_and_grad, problem), partial(synthesis._sample, problem),
                  problem.gene_lo, problem.gene_hi, synthesis._periodic(), config, memetic)


@partial(backend.jit, static_argnames=("config", "memetic", "batched_problem"))
def _run_many(problem, keys, config, memetic, batched_problem):
    axes = 0 if batched_problem else None
    return jax.vmap(_run, in_axes=(axes, 0, None, None))(problem, keys, config, memetic)


def synthesize_memetic(problem, keys: jax.Array, config: ga.GAConfig | None = None,
                       memetic: MemeticConfig | None = None, *,
                       batched_problem: bool = False) -> MemeticSynthesis:
    """`R` memetic syntheses in one compiled call (as `synthesis.synthesize_many`).

    `keys`: Shape (R,). With `batched_problem`, every array leaf of `problem` has a leading
    (R,) axis (`synthesis.stack_problems`).
    """
    res, grad_evaluations = _run_many(problem, keys, config or ga.GAConfig.paper(),
                                      memetic or MemeticConfig(), batched_problem)
    return MemeticSynthesis(synthesis._result(res, problem, batched_problem), grad_evaluations)
