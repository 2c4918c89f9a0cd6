"""The genetic algorithm of Gazeau et al. (§3.2–3.3), generic over a batched fitness function.

The paper's pseudo-code, and how each line is implemented here (``N = pop_size``):

* **001–004, initial population.** Random individuals are drawn until ``N`` of them verify the
  conditions (``feasible``). Drawing is batched: each initial round draws ``n_children``
  candidates with ``sample_fn`` and evaluates them in one call; the first feasible ones fill
  the population. At most ``max_init_retries + 1`` rounds are drawn (a bound of its own: it
  is paid once per run, and random grasps are far less often feasible than children). If only
  ``0 < n < N`` feasible individuals were found, they are repeated to fill the population; if
  none was found, ``feasible_found`` is False, the population is the box midpoint with fitness
  ``inf`` and no generation is run (a value, never an exception).
* **006, stop.** The pseudo-code says "while generations < G_max *or* F_fit not stable"; the
  intent (and what is done) is to stop at ``max_generations`` *or* when F_fit is stable:
  after generation ``g`` (``g >= stable_generations = S > 0``) the run is stable when the
  best fitness improved by at most ``stable_rtol * |best_{g-S}|`` over the last ``S``
  generations. ``stable_generations = 0`` switches the test off (run to ``max_generations``).
  The runs can improve again after a plateau: on the paper's cylinder the default stop ends
  them a median 5.4 % above the F they reach by generation 400 (`benchmarks/README.md`), so
  a user after the best grasp rather than the paper's budget raises ``stable_generations``.
* **007–009, evaluate, sort, select.** Every individual's fitness is known (children and
  mutants are evaluated when their feasibility is checked), so no extra call is made; the
  population is kept sorted (smaller is better, infeasible = ``+inf``) and its
  ``n_parents`` (12) best are the parents.
* **011–015, crossover.** Random pairs of two distinct parents are crossed with probability
  ``p_crossover`` (otherwise the children are copies of the parents); a pair is accepted only
  if *both* children are feasible (line 013), until ``N`` children are formed. Batched: each
  round makes ``N`` candidate children (``N / 2`` pairs) at once and keeps the accepted pairs,
  until every pair is filled or ``crossover_rounds`` rounds were drawn. Slots still empty
  after the last round keep the parents (they are feasible).
* **016, elitism.** The pseudo-code does not say how the ``N`` children and the "6 best"
  make the new population. Here: the ``n_elite`` (6) best of the previous population compete
  with the ``N`` children, the ``N`` best of these ``N + n_elite`` form the new population, and
  its ``n_elite`` best are the elites, not mutated. When every child beats the old elites this
  is the literal reading (6 best children kept, 18 others mutated); otherwise the old best
  survive, so the best fitness never increases (elitism proper).
* **017–020, mutation.** Each of the ``N - n_elite`` (18) others is mutated with probability
  ``p_mutation`` (per individual, as the paper's loop is over individuals); a mutated
  individual is kept only if feasible, else it stays unchanged. All 18 candidates are
  evaluated in one call (static shapes), padded to ``N`` rows (see below).

Operators (real-coded): BLX-α blend crossover (each gene of each child uniform in
``[min - α d, max + α d]``, ``d = |a - b|``, ``α = blend_alpha``) and Gaussian mutation of every
gene of a mutated individual, with std ``s * (hi - lo)`` where ``s`` is drawn log-uniformly in
``[mutation_scale_min, mutation_scale_max]`` for each mutant. The blend collapses with the
population's spread, so the multi-scale mutation is what refines the best grasps: on the
synthetic 7-gene tests a fixed ``s = 0.1`` stalled at 5-40x the error of the log-uniform scale,
and mutating one gene at a time stalled on optima lying on the feasibility boundary.

Genes live in the box ``[lo, hi]``: an ordinary gene is reflected at the bounds, a ``periodic``
gene lives on the circle ``[lo, hi)`` of period ``hi - lo``, is wrapped, and is blended along
the short arc.

Cost and counting: a whole run is one ``while_loop`` of rounds, each a single fitness call
of ``n_children`` (``N`` rounded up to pairs) rows, whatever the run is doing: an initial
round, a crossover round (usually one or two per generation; more only when feasible children
are rare) or the generation's mutation round (padded with copies of the population). The
compiled program thus holds ``fitness_fn`` once, which bounds its compile time; and in
``evolve_many`` every run goes on at its own pace (a run drawing its initial population or a
third crossover round does not hold the others at a generation's end): the loop runs until
the slowest run stops, finished runs frozen (their state no longer changes, and with
``chunks > 1`` their rows, like a mutation round's unpicked mutants, are not evaluated), so a
batched run follows the same trajectory as the run alone (its floats may differ by rounding
where batching changes how XLA computes ``fitness_fn``). ``evaluations`` counts every row
of a run's rounds, ``retries`` every round drawn beyond the first (initial population
and each generation's crossover).

Randomness: the run's key is split once into an initial key (round ``r`` of the initial
population draws from ``fold_in(init_key, r)``) and a generation key; generation ``g`` splits
``fold_in(generation_key, g)`` into its crossover key (round ``r`` draws from
``fold_in(crossover_key, r)``) and its mutation keys. A run driven in chunks (``init`` /
``run`` / ``result``) is thus bit-identical to ``evolve`` with the same key.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import backend, sharding
from jaxgrasp.errors import ParameterError

FitnessFn = Callable[[jax.Array], tuple[jax.Array, jax.Array]]
"""``fitness_fn(x (M, D)) -> (fitness (M,), feasible (M,) bool)``; smaller fitness is better."""
SampleFn = Callable[[jax.Array, int], jax.Array]
"""``sample_fn(key, M) -> (M, D)`` candidate individuals (the GA keeps the feasible ones)."""


@dataclasses.dataclass(frozen=True)
class GAConfig:
    """Parameters of the GA (static: hashable, a valid ``jax.jit`` static argument).

    The defaults are the paper's (``N_pop = 24, P_C = 1, P_M = 0.25, G_max = 1000``, 12 parents,
    6 elites). The stability test, the operators' scales and the batching sizes are ours.
    """

    pop_size: int = 24
    n_parents: int = 12
    n_elite: int = 6
    p_crossover: float = 1.0
    p_mutation: float = 0.25
    max_generations: int = 1000
    stable_generations: int = 30  # 0: no stability test, run to max_generations
    stable_rtol: float = 1e-3
    max_init_retries: int = 255  # extra rounds (of n_children draws) for the initial population
    crossover_rounds: int = 12  # most rounds of n_children candidates for one generation
    mutation_scale_min: float = 1e-3  # Gaussian std, log-uniform in [min, max] * (hi - lo)
    mutation_scale_max: float = 0.3
    blend_alpha: float = 0.5  # BLX-alpha

    def __post_init__(self):
        checks = [
            (self.pop_size >= 2, f"pop_size must be >= 2, got {self.pop_size}"),
            (
                2 <= self.n_parents <= self.pop_size,
                f"n_parents must be in [2, pop_size={self.pop_size}], got {self.n_parents}",
            ),
            (
                0 <= self.n_elite <= self.pop_size,
                f"n_elite must be in [0, pop_size={self.pop_size}], got {self.n_elite}",
            ),
            (
                0.0 <= self.p_crossover <= 1.0,
                f"p_crossover must be in [0, 1], got {self.p_crossover}",
            ),
            (0.0 <= self.p_mutation <= 1.0, f"p_mutation must be in [0, 1], got {self.p_mutation}"),
            (
                self.max_generations >= 1,
                f"max_generations must be >= 1, got {self.max_generations}",
            ),
            (
                self.stable_generations >= 0,
                f"stable_generations must be >= 0 (0 = off), got {self.stable_generations}",
            ),
            (self.stable_rtol >= 0.0, f"stable_rtol must be >= 0, got {self.stable_rtol}"),
            (
                self.crossover_rounds >= 1,
                f"crossover_rounds must be >= 1, got {self.crossover_rounds}",
            ),
            (
                self.max_init_retries >= 0,
                f"max_init_retries must be >= 0, got {self.max_init_retries}",
            ),
            (
                0.0 < self.mutation_scale_min <= self.mutation_scale_max,
                "mutation scales must satisfy 0 < mutation_scale_min <= mutation_scale_max, got "
                f"{self.mutation_scale_min}, {self.mutation_scale_max}",
            ),
            (self.blend_alpha >= 0.0, f"blend_alpha must be >= 0, got {self.blend_alpha}"),
        ]
        for ok, message in checks:
            if not ok:  # also rejects NaN
                raise ParameterError(f"GAConfig: {message}")

    @classmethod
    def paper(cls) -> GAConfig:
        """The paper's setting: N_pop 24, P_C 1, P_M 0.25, G_max 1000, 12 parents, 6 elites."""
        return cls()

    def replace(self, **changes: Any) -> GAConfig:
        """A copy with ``changes`` applied (validated again)."""
        return dataclasses.replace(self, **changes)

    @property
    def n_children(self) -> int:
        """Children formed per generation: ``pop_size`` rounded up to whole pairs."""
        return 2 * (-(-self.pop_size // 2))


@partial(
    jax.tree_util.register_dataclass,
    data_fields=[
        "key",
        "init_key",
        "population",
        "fitness",
        "generation",
        "evaluations",
        "retries",
        "history",
        "initial_population",
        "initial_fitness",
        "converged",
        "feasible_found",
        "done",
        "p_mutation",
        "init_rounds",
        "found",
        "crossover_rounds",
        "filled",
        "children",
        "child_fitness",
    ],
    meta_fields=[],
)
@dataclasses.dataclass(frozen=True)
class GAState:
    """The state of one run between rounds (population sorted, best first, once initialised)."""

    key: jax.Array
    """Generation ``g`` draws its random numbers from ``fold_in(key, g)``."""
    init_key: jax.Array
    """Initial round ``r`` draws its candidates from ``fold_in(init_key, r)``."""
    population: jax.Array
    """Shape: (N, D), sorted by fitness; while initialising, the feasible draws so far first."""
    fitness: jax.Array
    """Shape: (N,), ascending, ``inf`` for infeasible."""
    generation: jax.Array
    """Generations done (int32)."""
    evaluations: jax.Array
    """Rows of the run's rounds so far (int32; with ``evolve_many``'s ``chunks > 1`` some are
    not evaluated: see there)."""
    retries: jax.Array
    """Rounds drawn beyond the first, initial population and crossover (int32)."""
    history: jax.Array
    """Shape: (G_max,), best fitness after each generation (``inf`` not yet run)."""
    initial_population: jax.Array
    """Shape: (N, D), the initial population, sorted by fitness (feasible rows repeated when
    fewer than N were found; ``inf`` fitness when none was)."""
    initial_fitness: jax.Array
    """Shape: (N,), its fitness, ascending."""
    converged: jax.Array
    """The stability test stopped the run (bool)."""
    feasible_found: jax.Array
    """A feasible initial individual was found (bool; False while initialising)."""
    done: jax.Array
    """No round left to run (bool)."""
    p_mutation: jax.Array
    """The mutation probability, ``config.p_mutation`` from `init`; traced, so a sweep over it
    (``dataclasses.replace`` of the initial state) shares one compiled GA."""
    init_rounds: jax.Array
    """Initial rounds drawn (int32)."""
    found: jax.Array
    """Feasible initial individuals found so far (int32)."""
    crossover_rounds: jax.Array
    """Crossover rounds drawn in the current generation (int32; 0: it has not started)."""
    filled: jax.Array
    """Children pairs accepted in the current generation (int32)."""
    children: jax.Array
    """Shape: (P, 2, D), the current generation's accepted pairs (``P = n_children / 2``)."""
    child_fitness: jax.Array
    """Shape: (P, 2)."""

    def initialising(self, config: GAConfig) -> jax.Array:
        """The initial population is still being drawn (bool)."""
        return (self.found < config.pop_size) & (self.init_rounds <= config.max_init_retries)


@partial(
    jax.tree_util.register_dataclass,
    data_fields=[
        "best_x",
        "best_fitness",
        "history",
        "generations",
        "evaluations",
        "retries",
        "population",
        "population_fitness",
        "initial_population",
        "initial_fitness",
        "converged",
        "feasible_found",
    ],
    meta_fields=[],
)
@dataclasses.dataclass(frozen=True)
class GAResult:
    """Outcome of a run; under ``evolve_many`` every field gets a leading (R,) axis."""

    best_x: jax.Array
    """Shape: (D,)."""
    best_fitness: jax.Array
    """Scalar; ``inf`` when ``feasible_found`` is False."""
    history: jax.Array
    """Shape: (G_max,), best fitness per generation, padded with the last value after the stop."""
    generations: jax.Array
    """Generations run (int32)."""
    evaluations: jax.Array
    """Rows of the run's rounds (int32)."""
    retries: jax.Array
    """Extra batched rounds drawn for feasibility (int32)."""
    population: jax.Array
    """Shape: (N, D), the final population, sorted by fitness."""
    population_fitness: jax.Array
    """Shape: (N,), ascending."""
    initial_population: jax.Array
    """Shape: (N, D), the initial population, sorted by fitness (as ``GAState``'s): more
    diverse than the final one, which a converged run fills with copies of its best."""
    initial_fitness: jax.Array
    """Shape: (N,), ascending."""
    converged: bool | jax.Array
    """Stopped by the stability test (not by ``max_generations``)."""
    feasible_found: bool | jax.Array
    """False when no feasible initial individual was found."""


@dataclasses.dataclass(frozen=True)
class _Space:
    """The search box. ``lo``, ``hi``: (D,) floats; ``periodic``: (D,) bool."""

    lo: jax.Array
    hi: jax.Array
    periodic: jax.Array

    @property
    def width(self) -> jax.Array:
        return gene_width(self.lo, self.hi)


def gene_width(lo, hi) -> jax.Array:
    """``hi - lo``, with a degenerate gene (``hi <= lo``) given width 1 to keep maths finite."""
    w = jnp.asarray(hi) - jnp.asarray(lo)
    return jnp.where(w > 0, w, jnp.ones_like(w))


def _space(lo, hi, periodic) -> _Space:
    lo = jnp.asarray(lo)
    dtype = jnp.promote_types(lo.dtype, jnp.float32)
    lo, hi = lo.astype(dtype), jnp.asarray(hi, dtype)
    periodic = jnp.asarray(periodic, bool)
    if lo.ndim != 1 or hi.shape != lo.shape or periodic.shape != lo.shape:
        raise ParameterError(
            f"lo, hi and periodic must all have shape (D,), got {lo.shape}, {hi.shape}, "
            f"{periodic.shape}"
        )
    return _Space(lo, hi, periodic)


def _into_box(x: jax.Array, space: _Space) -> jax.Array:
    """Wrap periodic genes onto ``[lo, hi)``, reflect the others into ``[lo, hi]``.

    Shape: (..., D).
    """
    w = space.width
    offset = x - space.lo
    wrapped = jnp.mod(offset, w)
    folded = jnp.mod(offset, 2 * w)
    reflected = jnp.where(folded > w, 2 * w - folded, folded)
    inside = space.lo + jnp.where(space.periodic, wrapped, reflected)
    return jnp.where(space.hi > space.lo, jnp.clip(inside, space.lo, space.hi), space.lo)


def _blend(a: jax.Array, b: jax.Array, u: jax.Array, space: _Space, alpha: float) -> jax.Array:
    """BLX-α: two children of parents ``a``, ``b`` (D,), periodic genes along the short arc.

    ``u`` (2, D) are uniforms in [0, 1) placing each child's gene in its blend interval.
    Shape: (2, D).
    """
    w = space.width
    short = jnp.mod(b - a + 0.5 * w, w) - 0.5 * w
    b = jnp.where(space.periodic, a + short, b)
    low, high = jnp.minimum(a, b), jnp.maximum(a, b)
    span = high - low
    children = (low - alpha * span) + u * (1 + 2 * alpha) * span
    return _into_box(children, space)


def _evaluate(fitness_fn: FitnessFn, x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Fitness (M,) with ``inf`` for infeasible or non-finite, and the feasible mask (M,)."""
    fitness, feasible = fitness_fn(x)
    if fitness.shape != x.shape[:1] or feasible.shape != x.shape[:1]:
        raise ParameterError(
            f"fitness_fn must return (fitness, feasible) of shape ({x.shape[0]},), got "
            f"{fitness.shape} and {feasible.shape}"
        )
    fitness = fitness.astype(x.dtype)
    feasible = feasible.astype(bool) & jnp.isfinite(fitness)
    return jnp.where(feasible, fitness, jnp.inf), feasible


def _fill(items, item_fitness, filled, candidates, fitness, accepted):
    """Put the accepted candidates (M, ...) into the next free slots of ``items`` (S, ...) and
    ``item_fitness``; candidates beyond the last slot are dropped. Returns all three updated."""
    slots = items.shape[0]
    slot = jnp.where(accepted, filled + jnp.cumsum(accepted) - 1, slots)
    items = items.at[slot].set(candidates, mode="drop")
    item_fitness = item_fitness.at[slot].set(fitness, mode="drop")
    return items, item_fitness, jnp.minimum(filled + jnp.sum(accepted, dtype=jnp.int32), slots)


def _sorted(population: jax.Array, fitness: jax.Array, keep: int):
    """The ``keep`` best of a population (M, D), ascending fitness (stable for ties)."""
    order = jnp.argsort(fitness)[:keep]
    return population[order], fitness[order]


def init(key: jax.Array, lo: jax.Array, hi: jax.Array, periodic: jax.Array,
         config: GAConfig) -> GAState:
    """A run's state before its first round: `run` draws the initial population (lines
    001–004) in its first rounds, then the generations.

    Args:
      key: the run's key.
      lo, hi: box bounds. Shape: (D,), float32 or float64 (kept).
      periodic: genes that wrap around ``[lo, hi)``. Shape: (D,) bool.
      config: the GA's parameters.
    """
    space = _space(lo, hi, periodic)
    n, n_pairs = config.pop_size, config.n_children // 2
    dtype = space.lo.dtype
    midpoint = jnp.broadcast_to(0.5 * (space.lo + space.hi), (n,) + space.lo.shape)
    no_fitness = jnp.full((n,), jnp.inf, dtype)
    generation_key, init_key = jax.random.split(key)
    zero, false = jnp.zeros((), jnp.int32), jnp.zeros((), bool)
    return GAState(
        key=generation_key,
        init_key=init_key,
        population=midpoint,
        fitness=no_fitness,
        generation=zero,
        evaluations=zero,
        retries=zero,
        history=jnp.full((config.max_generations,), jnp.inf, dtype),
        initial_population=midpoint,
        initial_fitness=no_fitness,
        converged=false,
        feasible_found=false,
        done=false,
        p_mutation=jnp.asarray(config.p_mutation, dtype),
        init_rounds=zero,
        found=zero,
        crossover_rounds=zero,
        filled=zero,
        children=jnp.broadcast_to(midpoint[:1], (n_pairs, 2) + space.lo.shape),
        child_fitness=jnp.full((n_pairs, 2), jnp.inf, dtype),
    )


def _pairs(key, parents, space: _Space, config: GAConfig) -> jax.Array:
    """One crossover round's candidates: ``n_children // 2`` random pairs of distinct parents,
    blended with probability ``p_crossover`` (else copies; lines 011–012). Shape: (P, 2, D)."""
    n_parents, n_genes = parents.shape
    n_pairs = config.n_children // 2
    u = jax.random.uniform(key, (n_pairs, 3 + 2 * n_genes), parents.dtype)
    first = jnp.minimum(jnp.floor(u[:, 0] * n_parents).astype(jnp.int32), n_parents - 1)
    shift = 1 + jnp.minimum(jnp.floor(u[:, 1] * (n_parents - 1)).astype(jnp.int32), n_parents - 2)
    second = (first + shift) % n_parents
    crossed = u[:, 2] < config.p_crossover
    a, b = parents[first], parents[second]
    blended = jax.vmap(_blend, in_axes=(0, 0, 0, None, None))(
        a, b, u[:, 3:].reshape(n_pairs, 2, n_genes), space, config.blend_alpha
    )
    return jnp.where(crossed[:, None, None], blended, jnp.stack([a, b], axis=1))


def _mutants(keys, others, space: _Space, config: GAConfig, p_mutation):
    """Multi-scale Gaussian mutants of the non-elites (lines 017–018).

    ``keys``: (2,) keys; ``others``: (N - n_elite, D); ``p_mutation``: the probability that one
    is mutated (traced scalar). Returns (mutants (N - n_elite, D), picked (N - n_elite,)).
    """
    k_uniform, k_noise = keys
    u = jax.random.uniform(k_uniform, (others.shape[0], 2), others.dtype)
    log_min, log_max = np.log(config.mutation_scale_min), np.log(config.mutation_scale_max)
    scale = jnp.exp(log_min + u[:, 1:] * (log_max - log_min))
    noise = jax.random.normal(k_noise, others.shape, others.dtype)
    return _into_box(others + scale * space.width * noise, space), u[:, 0] < p_mutation


def _stable(history, generation, initial_best, config: GAConfig) -> jax.Array:
    """The stop test after ``generation`` generations (see the module docstring)."""
    window = config.stable_generations
    if window == 0:
        return jnp.zeros((), bool)
    best = history[generation - 1]
    past_index = generation - 1 - window
    past = jnp.where(past_index >= 0, history[jnp.maximum(past_index, 0)], initial_best)
    return (generation >= window) & (past - best <= config.stable_rtol * jnp.abs(past))


def _propose(state: GAState, sample_fn: SampleFn, space: _Space,
             config: GAConfig) -> tuple[jax.Array, dict]:
    """A round's candidates (``n_children``, D), whichever the run's phase, and what
    `_accept` needs of the round (the phase, the merged population, the mutants)."""
    n_elite, n_parents, rows = config.n_elite, config.n_parents, config.n_children
    n_pairs = rows // 2
    initialising = state.initialising(config)
    crossing = ~initialising & (state.filled < n_pairs) & (
        state.crossover_rounds < config.crossover_rounds)

    # the candidates of each phase (cheap next to the fitness call)
    drawn = _into_box(jnp.asarray(
        sample_fn(jax.random.fold_in(state.init_key, state.init_rounds), rows), space.lo.dtype),
        space)
    keys = jax.random.split(jax.random.fold_in(state.key, state.generation), 3)
    crossover_key, mutation_keys = keys[0], keys[1:]
    parents = state.population[:n_parents]
    fallback = jnp.resize(jnp.arange(n_parents), (n_pairs, 2))  # unfilled pairs keep parents
    starting = state.crossover_rounds == 0
    children = jnp.where(starting, parents[fallback], state.children)
    child_fitness = jnp.where(starting, state.fitness[:n_parents][fallback], state.child_fitness)
    pairs = _pairs(jax.random.fold_in(crossover_key, state.crossover_rounds), parents, space,
                   config)
    population, fitness = _merged(state, children, child_fitness, config)
    mutants, picked = _mutants(mutation_keys, population[n_elite:], space, config,
                               state.p_mutation)
    padded = jnp.concatenate([mutants, population[: rows - mutants.shape[0]]])
    candidates = jnp.where(initialising, drawn,
                           jnp.where(crossing, pairs.reshape(rows, -1), padded))
    # a mutation round counts only its picked mutants' fitness
    mutated = jnp.concatenate([picked, jnp.zeros(rows - picked.shape[0], bool)])
    needed = initialising | crossing | mutated
    return candidates, dict(initialising=initialising, crossing=crossing, drawn=drawn,
                            pairs=pairs, children=children, child_fitness=child_fitness,
                            population=population, fitness=fitness, mutants=mutants,
                            picked=picked, needed=needed)


def _merged(state: GAState, children, child_fitness, config: GAConfig):
    """Line 016: the ``n_elite`` best of the population and the children, the N best."""
    n_elite, rows = config.n_elite, config.n_children
    return _sorted(
        jnp.concatenate([state.population[:n_elite], children.reshape(rows, -1)]),
        jnp.concatenate([state.fitness[:n_elite], child_fitness.reshape(rows)]),
        config.pop_size,
    )


def _accept(state: GAState, proposal: dict, candidate_fitness: jax.Array,
            feasible: jax.Array, config: GAConfig) -> GAState:
    """The state after a round whose candidates `_propose` made and the fitness call scored
    (``candidate_fitness``, ``feasible``: (n_children,)). No check of ``state.done``."""
    n, n_elite, rows = config.pop_size, config.n_elite, config.n_children
    n_pairs, mutating = rows // 2, n_elite < n
    initialising, crossing = proposal["initialising"], proposal["crossing"]
    mutation_round = ~initialising & ~crossing
    drawn, pairs, mutants = proposal["drawn"], proposal["pairs"], proposal["mutants"]
    population, fitness = proposal["population"], proposal["fitness"]

    # initial rounds: the first feasible draws fill the population
    init_population, init_fitness, found = _fill(state.population, state.fitness, state.found,
                                                 drawn, candidate_fitness, feasible)
    init_rounds = state.init_rounds + initialising
    init_over = initialising & ((found >= n) | (init_rounds > config.max_init_retries))
    index = jnp.arange(n)
    repeat = jnp.where(index < found, index, index % jnp.maximum(found, 1))
    first_population, first_fitness = _sorted(init_population[repeat], init_fitness[repeat], n)

    # crossover (line 013): a pair is accepted when both children are feasible
    accepted = crossing & feasible.reshape(n_pairs, 2).all(axis=1)
    children, child_fitness, filled = _fill(proposal["children"], proposal["child_fitness"],
                                            state.filled, pairs,
                                            candidate_fitness.reshape(n_pairs, 2), accepted)
    crossover_rounds = state.crossover_rounds + crossing
    if mutating:
        # mutation (lines 019–020): a mutant is kept only if feasible
        kept = proposal["picked"] & feasible[: mutants.shape[0]]
        others = jnp.where(kept[:, None], mutants, population[n_elite:])
        other_fitness = jnp.where(kept, candidate_fitness[: mutants.shape[0]], fitness[n_elite:])
        next_population, next_fitness = _sorted(
            jnp.concatenate([population[:n_elite], others]),
            jnp.concatenate([fitness[:n_elite], other_fitness]), n)
        ends = mutation_round
    else:
        next_population, next_fitness = _merged(state, children, child_fitness, config)
        ends = crossing & ~((filled < n_pairs) & (crossover_rounds < config.crossover_rounds))

    generation = state.generation + ends
    history = jnp.where(ends, state.history.at[state.generation].set(next_fitness[0]),
                        state.history)
    converged = ends & _stable(history, generation, state.initial_fitness[0], config)
    feasible_found = jnp.where(init_over, found > 0, state.feasible_found)
    pick = lambda when_init, when_ends, otherwise: jnp.where(
        init_over, when_init, jnp.where(ends, when_ends, otherwise))
    return dataclasses.replace(
        state,
        population=pick(first_population, next_population,
                        jnp.where(initialising, init_population, state.population)),
        fitness=pick(first_fitness, next_fitness,
                     jnp.where(initialising, init_fitness, state.fitness)),
        generation=generation,
        evaluations=state.evaluations + rows,
        retries=state.retries + ((initialising & (state.init_rounds > 0))
                                 | (crossing & (state.crossover_rounds > 0))),
        history=history,
        initial_population=jnp.where(init_over, first_population, state.initial_population),
        initial_fitness=jnp.where(init_over, first_fitness, state.initial_fitness),
        converged=converged,
        feasible_found=feasible_found,
        done=(init_over & ~feasible_found) | converged | (generation >= config.max_generations),
        init_rounds=init_rounds,
        found=found,
        crossover_rounds=jnp.where(ends, 0, crossover_rounds),
        filled=jnp.where(ends, 0, filled),
        children=children,
        child_fitness=child_fitness,
    )


def _round(state: GAState, fitness_fn: FitnessFn, sample_fn: SampleFn, space: _Space,
           config: GAConfig) -> GAState:
    """One round: a single fitness call of ``n_children`` rows, whichever the run's phase.

    An initial round (lines 001–004) draws candidates and keeps the feasible ones; a
    crossover round (lines 011–015) keeps the pairs whose children are both feasible; the
    mutation round (lines 016–020) ends the generation (or the crossover's last round does,
    when nothing is mutated), then the stop test runs. No check of ``state.done``.
    """
    candidates, proposal = _propose(state, sample_fn, space, config)
    return _accept(state, proposal, *_evaluate(fitness_fn, candidates), config)


def run(
    state: GAState,
    fitness_fn: FitnessFn,
    sample_fn: SampleFn,
    lo: jax.Array,
    hi: jax.Array,
    periodic: jax.Array,
    config: GAConfig,
    n_generations: int | jax.Array | None = None,
) -> GAState:
    """Run rounds until ``n_generations`` more generations are done (all that are left if
    None) or the run stops; the initial rounds, if still to draw, come first. One while_loop.

    Drive a run in chunks from Python (for a progress bar) with a jitted ``run`` and a fixed
    ``n_generations``; the result equals ``evolve`` with the same key. A finished run
    (``state.done``) is returned unchanged.

    Args:
      state: from `init` or an earlier `run`.
      fitness_fn: ``x (M, D) -> (fitness (M,), feasible (M,))``, pure JAX.
      sample_fn: ``(key, M) -> (M, D)`` candidates; they are put into the box.
      lo, hi, periodic, config: as given to `init`.
    """
    space = _space(lo, hi, periodic)
    limit = config.max_generations if n_generations is None else n_generations
    stop = state.generation + jnp.asarray(limit, jnp.int32)
    return jax.lax.while_loop(
        lambda s: ~s.done & (s.generation < stop),
        lambda s: _round(s, fitness_fn, sample_fn, space, config),
        state,
    )


def result(state: GAState) -> GAResult:
    """The outcome of a run; the history is padded with the last best fitness after the stop."""
    generation_index = jnp.arange(state.history.shape[0])
    history = jnp.where(generation_index < state.generation, state.history, state.fitness[0])
    return GAResult(
        best_x=state.population[0],
        best_fitness=state.fitness[0],
        history=history,
        generations=state.generation,
        evaluations=state.evaluations,
        retries=state.retries,
        population=state.population,
        population_fitness=state.fitness,
        initial_population=state.initial_population,
        initial_fitness=state.initial_fitness,
        converged=state.converged,
        feasible_found=state.feasible_found,
    )


def evolve(
    key: jax.Array,
    fitness_fn: FitnessFn,
    sample_fn: SampleFn,
    lo: jax.Array,
    hi: jax.Array,
    periodic: jax.Array,
    config: GAConfig = GAConfig(),
) -> GAResult:
    """Minimise ``fitness_fn`` over the box with the paper's GA (``init`` + ``run``).

    Pure JAX: jit it with ``fitness_fn``, ``sample_fn`` and ``config`` static (or closed over);
    ``fitness_fn`` may close over traced arrays, so ``jax.vmap`` over keys and parameters works.

    Args:
      key: the run's key (same key, bit-identical result).
      fitness_fn: ``x (M, D) -> (fitness (M,), feasible (M,) bool)``, smaller is better.
      sample_fn: ``(key, M) -> (M, D)`` random candidates, not necessarily feasible.
      lo, hi: box bounds. Shape: (D,), float32 or float64 (kept).
      periodic: genes on the circle ``[lo, hi)``. Shape: (D,) bool.
      config: the GA's parameters (``GAConfig.paper()`` by default).
    """
    state = init(key, lo, hi, periodic, config)
    return result(run(state, fitness_fn, sample_fn, lo, hi, periodic, config))


def evolve_many(
    keys: jax.Array,
    fitness_fn: Callable[[Any, jax.Array], tuple[jax.Array, jax.Array]],
    params: Any,
    sample_fn: Callable[[Any, jax.Array, int], jax.Array],
    lo: jax.Array,
    hi: jax.Array,
    periodic: jax.Array,
    config: GAConfig = GAConfig(),
    *,
    params_axis: int | None = 0,
    chunks: int | None = None,
    rows_fitness_fn: Callable[[Any, jax.Array], tuple[jax.Array, jax.Array]] | None = None,
    tail_rows: tuple[int, ...] | None = None,
) -> GAResult:
    """``R`` independent runs in one computation: run ``r`` follows
    ``evolve(keys[r], partial(fitness_fn, params[r]), ...)`` alone.

    Each run is in its own phase (initial draws, crossover, mutation) at each round; the loop
    of rounds goes on until the slowest run stops, finished runs frozen. A round's fitness
    calls are made only for the rows whose fitness counts (`_evaluate_needed`): the going
    runs' rows, but in a mutation round only its picked mutants (a quarter of the rows with
    the paper's P_M). They go in calls of ``ceil(R n_children / chunks)`` rows, as many calls
    as they fill, the last one of the smallest of ``tail_rows`` that holds those left, so the slow
    runs' last rounds and the mutation rounds cost a fraction of a round of all rows (rounds
    per run vary: 214 to 387 for 100 generations of the paper's GA on the cylinder, 10,000
    runs; 64 to 476 in the planner's batches of 64 initial rounds). ``chunks = 1``
    evaluates every row of every run at every round (one call of R x ``n_children`` rows).
    ``evaluations`` counts a run's rounds' rows, as `evolve` does. A run's floats may differ
    by rounding from the run alone and with ``chunks`` (XLA compiles the fitness call of
    another batch shape in another loop), and where that flips a verdict at a constraint
    boundary the run's trajectory differs from there on; a given call is deterministic.

    Args:
      keys: one key per run (see ``run_keys``). Shape: (R,) typed keys or (R, 2) raw keys.
      fitness_fn: ``(params_r, x (M, D)) -> (fitness (M,), feasible (M,))``, each row's
        result depending on that row alone: with ``chunks > 1`` a call holds the counted rows
        of several runs (shared params), or one row (per-run params, without
        ``rows_fitness_fn``).
      params: a pytree whose leaves have a leading (R,) axis (weights, mu, poses, sizes, ...),
        or one shared by every run with ``params_axis=None``.
      sample_fn: ``(params_r, key, M) -> (M, D)``.
      lo, hi: box bounds, shared (D,) or per run (R, D).
      periodic: Shape: (D,) bool.
      config: the GA's parameters.
      params_axis: 0 (per-run params) or None (shared).
      chunks: calls a round of all rows is split into (>= 1); None: `default_chunks`.
      rows_fitness_fn: ``(params_rows, x (K, D)) -> (fitness (K,), feasible (K,))``, row k
        by its own params (``params_rows``: a leading (K,) axis), for calls that mix the rows
        of several runs (``chunks > 1`` with per-run params); None: ``fitness_fn`` once a
        row.
      tail_rows: sizes of a smaller last call (``chunks > 1``; one more compiled fitness
        call a size); None: `TAIL_ROWS` of the default backend.

    Returns a ``GAResult`` whose fields have a leading (R,) axis.
    """
    n_runs = keys.shape[0]
    if chunks is None:
        chunks = default_chunks(n_runs * config.n_children)
    if not isinstance(chunks, int | np.integer) or chunks < 1:
        raise ParameterError(f"chunks must be an int >= 1, got {chunks!r}")
    chunks = min(int(chunks), max(n_runs * config.n_children, 1))
    tail_rows = default_tail_rows() if tail_rows is None else tail_rows
    if not isinstance(tail_rows, tuple | list) or any(
            not isinstance(size, int | np.integer) or size < 1 for size in tail_rows):
        raise ParameterError(f"tail_rows must be a tuple of ints >= 1, got {tail_rows!r}")
    tail_rows = tuple(int(size) for size in tail_rows)
    rows_fitness_fn = rows_fitness_fn or _one_row_each(fitness_fn)
    bound_axis = lambda bound: 0 if jnp.ndim(bound) == 2 else None
    lo_axis, hi_axis = bound_axis(lo), bound_axis(hi)
    states = jax.vmap(init, in_axes=(0, lo_axis, hi_axis, None, None))(
        keys, lo, hi, periodic, config)

    def propose(state, run_params, run_lo, run_hi):
        return _propose(state, partial(sample_fn, run_params), _space(run_lo, run_hi, periodic),
                        config)

    def one_round(states):
        candidates, proposals = jax.vmap(propose, in_axes=(0, params_axis, lo_axis, hi_axis))(
            states, params, lo, hi)
        going = ~states.done
        scores = _evaluate_needed(fitness_fn, rows_fitness_fn, params, params_axis,
                                  candidates, proposals["needed"] & going[:, None], chunks,
                                  tail_rows)
        after = jax.vmap(partial(_accept, config=config))(states, proposals, *scores)
        freeze = lambda old, new: jnp.where(
            going.reshape(going.shape + (1,) * (new.ndim - 1)), new, old)
        return jax.tree.map(freeze, states, after)

    states = jax.lax.while_loop(lambda s: ~jnp.all(s.done), one_round, states)
    return jax.vmap(result)(states)


#: Fewest rows per fitness call of `default_chunks`, by backend: a smaller call costs more in
#: fixed overhead than the rows it leaves out save. Measured, paper GA, 10,000 runs on the
#: cylinder (240,000 rows a round; `benchmarks/README.md`): on an H200 (session 28, each line
#: set in one process) 100 generations in 4 calls 7.72 s, 2 calls 8.83 / 8.14 s, 8 calls
#: 8.14 s; to convergence 4 calls 13.48 / 13.67 s, 2 calls 15.70 s, 8 calls 14.41 / 14.80 s
#: (4 and 2 calls bit-identical); this 2-core CPU, 64 runs on the cylinder (1,536 rows): 4
#: calls 3.37 s, 2 4.45 s, 1 5.01 s; the planner's batches of 20 runs with their own problems
#: (480 rows): 4 calls 1.6x faster than one in all, 8 calls as 4.
CALL_ROWS = {"cpu": 120, "gpu": 60_000}
MAX_CALLS = 4
#: Sizes of `evolve_many`'s smaller last fitness call, by backend. A GPU round's time has a
#: fixed part and one that grows with its rows (the paper's GA on an H200: 1.9 ms a round of
#: 100 runs, 2,400 rows; 12.5 ms a round on average for 10,000 runs to convergence, in calls of
#: 120,000 rows), so the rows left after the full calls (all rows of the slow runs' last
#: rounds) go into one call of 10,000 when they fit. Measured on an H100, 10,000 runs, one
#: process (session 26): 100 generations 10.62 s against 12.96 s without the tail, to
#: convergence 20.04 s against 27.73 s; a ladder of 30,000 / 7,500 / 2,000 took 13.41 s
#: against one tail's 10.84 s on H200s (not adopted; unexplained). A CPU's call time grows
#: with its rows from a few rows on (no tail).
TAIL_ROWS = {"cpu": (), "gpu": (10_000,)}


def default_tail_rows() -> tuple[int, ...]:
    """`TAIL_ROWS` of the default backend."""
    return TAIL_ROWS["gpu" if backend.on_gpu() else "cpu"]


def default_chunks(rows: int) -> int:
    """Fitness calls for a round of ``rows`` rows (all runs), for the default backend: as many
    as keep `CALL_ROWS` rows each, 1 to `MAX_CALLS`."""
    least = CALL_ROWS["gpu" if backend.on_gpu() else "cpu"]
    return max(1, min(MAX_CALLS, rows // least))


def _evaluate_needed(fitness_fn, rows_fitness_fn, params, params_axis, candidates, needed,
                     chunks, tail_sizes):
    """`_evaluate` of the rows whose fitness counts (``needed`` (R, M): the going runs' rows
    but a mutation round's unpicked mutants and padding), each by its run's ``params``, in
    calls of ``ceil(R M / chunks)`` rows, as many as the counted rows fill, the last one of
    the smallest of ``tail_sizes`` that holds those left (`sharding.masked`); the other rows get
    fitness ``inf``, infeasible. Returns (fitness (R, M), feasible (R, M))."""
    n_runs, rows = candidates.shape[:2]
    if chunks == 1:
        return jax.vmap(lambda p, x: _evaluate(partial(fitness_fn, p), x),
                        in_axes=(params_axis, 0))(params, candidates)
    total = n_runs * rows

    def call(batch):
        x, run = batch
        if params_axis is None:
            return _evaluate(partial(fitness_fn, params), x)
        return _evaluate(partial(rows_fitness_fn, jax.tree.map(lambda a: a[run], params)), x)

    fill = (jnp.full((total,), jnp.inf, candidates.dtype), jnp.zeros((total,), bool))
    batch = (candidates.reshape((total,) + candidates.shape[2:]), jnp.arange(total) // rows)
    fitness, feasible = sharding.masked(call, batch, needed.reshape(total),
                                        call_size=-(-total // chunks), fill=fill,
                                        tail_sizes=tail_sizes)
    return fitness.reshape(n_runs, rows), feasible.reshape(n_runs, rows)


def _one_row_each(fitness_fn):
    """``rows_fitness_fn`` of a ``fitness_fn``: each row by its own params, one call a row."""
    def rows_fitness(params, x):
        fitness, feasible = jax.vmap(lambda p, row: fitness_fn(p, row[None]))(params, x)
        return fitness[:, 0], feasible[:, 0]
    return rows_fitness


def run_keys(key: jax.Array, n_runs: int) -> jax.Array:
    """Independent per-run keys ``fold_in(key, r)`` for ``r < n_runs``. Shape: (R,) keys."""
    return jax.vmap(partial(jax.random.fold_in, key))(jnp.arange(n_runs))
