"""The paper's results (issue 5, point 4 a–e) as tests; the full measurement, tables and figures
are `benchmarks/paper_results.py`, whose criteria, seeds and keys these tests use.

Cylinder Ø 30 mm, 20 g, μ = 1/3, vertical at the grasp centre, end caps forbidden (the
`cylinder_problem` fixture). Every run is one `paper_synthesis` of the paper's GA (G_max 1000,
stopped by its stability test after 46–380 generations) with the key of its run in the script's
batched calls (`run_keys(key(1), R)`). One run at a time costs a run only its own generations:
a batched call computes all its runs until the slowest stops, 2.3x the generations of the
cylinder's runs (32 x 333 + 32 x 169 against 7,083 in all; the CPU's rows per second are the
same). The cylinder's runs share one compile (same problem structure, same config); the
parallelepiped compiles its own. Runs are module fixtures.
"""

import dataclasses
from functools import partial

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import paper_results as pr
from jaxgrasp import ga, synthesis
from jaxgrasp.fitness import Evaluation
from jaxgrasp.hand import finger_tip_jacobian, manipulability

#: The runs here are run-time bound: compiled with LLVM's optimisation (the suite's other
#: programs compile at -O0, conftest), a paper-GA generation runs about 15x faster on this CPU
#: for a 1.7x longer compile. The paper's GA as `jaxgrasp synth` drives it: `init_state`,
#: `advance` to the end, `finish`.
_OPTIMISED = {"xla_backend_optimization_level": 2}
_init = jax.jit(synthesis.init_state, static_argnames="config", compiler_options=_OPTIMISED)
_advance = jax.jit(synthesis.advance, static_argnames=("config", "n_generations"),
                   compiler_options=_OPTIMISED)


def paper_synthesis(problem, key) -> synthesis.Synthesis:
    """The paper's GA on `problem` (one run), as `synthesize` computes it."""
    config = ga.GAConfig.paper()
    return synthesis.finish(problem, _advance(problem, _init(problem, key, config), config, None))


def one_by_one(problem, weights_per_run, key=1):
    """Run r: `paper_synthesis` of problem with weights_per_run[r], key fold_in(key(key), r)
    (as run r of `pr.run_seeds`). Returns the runs' `Synthesis` stacked (R, ...), host."""
    keys = ga.run_keys(jax.random.key(key), len(weights_per_run))
    runs = [paper_synthesis(pr.with_weights(problem, w), k)
            for w, k in zip(weights_per_run, keys, strict=True)]
    return jax.tree.map(lambda *leaves: np.stack(leaves), *jax.device_get(runs))


@pytest.fixture(scope="module")
def cylinder_runs(cylinder_problem):
    """Parts a, b, c: {part: Synthesis}, with the keys of `pr.run_parts` (a and b: runs 0–15
    and 16–31 of one call, c: runs 0–31 of another)."""
    ab = one_by_one(cylinder_problem, [pr.WEIGHTS[p] for p in "ab" for _ in range(pr.SEEDS[p])])
    split = pr.SEEDS["a"]
    return {"a": jax.tree.map(lambda x: x[:split], ab),
            "b": jax.tree.map(lambda x: x[split:], ab),
            "c": one_by_one(cylinder_problem, [pr.WEIGHTS["c"]] * pr.SEEDS["c"])}


@pytest.fixture(scope="module")
def box_runs(lms):
    problem = pr.paper_problem(lms, pr.paper_box(lms), pr.WEIGHTS["d"])
    return one_by_one(problem, [pr.WEIGHTS["d"]] * pr.SEEDS["d"])


@pytest.fixture(scope="module")
def maxima(lms):
    return pr.manipulability_maxima(lms)


@pytest.mark.slow
def test_a_forces_only_gives_the_equilateral_grasp(cylinder_runs):
    crit = pr.criterion_a(cylinder_runs["a"].evaluation)
    summary = {k: np.round(crit[k], 3).tolist() for k in
               ("angle_error_deg", "force_spread", "force_norm_error")}
    assert crit["ok"].mean() >= pr.PASS_FRACTION, summary


@pytest.mark.slow
def test_b_manipulability_only_keeps_every_finger_near_its_maximum(cylinder_runs, maxima,
                                                                    cylinder_problem):
    crit = pr.criterion_b(cylinder_runs["b"].evaluation, cylinder_problem.fingers,
                          maxima["w_max"])
    assert crit["ok"].mean() >= pr.PASS_FRACTION, np.round(crit["ratio"], 3).tolist()


@pytest.mark.slow
def test_c_paper_fitness_settles_by_generation_50(cylinder_runs):
    """Scored on the paper's F_fit = ΣA − F (larger is better), whose stability the paper
    reports ("stable after about 30 generations")."""
    run = cylinder_runs["c"]
    assert np.asarray(run.evaluation.feasible).all()
    f_fit = pr.paper_fitness(run.history, pr.WEIGHTS["c"])
    within = pr.generations_to_within(f_fit, f_fit[:, -1])
    assert np.median(within) <= pr.WITHIN_GENERATION, within.tolist()


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason=(
    "on the library's F (smaller is better, about 0.03 at the end) the runs still gain 7-11 % "
    "of F after generation 50 (0.2-0.3 % of F_fit): the median run comes within 1 % only by "
    "generation 97-132 (CPU, H200) and stops at 145-178 (F_fit: generation 11-12)"))
def test_c_library_fitness_within_1_percent_by_generation_50(cylinder_runs):
    run = cylinder_runs["c"]
    within = pr.generations_to_within(run.history, run.evaluation.fitness)
    assert np.median(within) <= pr.WITHIN_GENERATION, within.tolist()


@pytest.mark.slow
def test_paper_synthesis_is_deterministic(cylinder_problem, cylinder_runs):
    """The same key gives a bit-identical synthesis (run 0 of part a, again); another key (run
    1) another population."""
    key = ga.run_keys(jax.random.key(1), pr.SEEDS["a"] + pr.SEEDS["b"])[0]
    again = paper_synthesis(pr.with_weights(cylinder_problem, pr.WEIGHTS["a"]), key)
    first = jax.tree.map(lambda x: x[0], cylinder_runs["a"])
    chex.assert_trees_all_equal(jax.device_get(again), first)
    assert not np.array_equal(first.population, cylinder_runs["a"].population[1])


@pytest.mark.slow
def test_d_parallelepiped_force_closure_in_every_run(box_runs):
    ok = pr.criterion_d(box_runs.evaluation)
    assert ok.all(), np.asarray(box_runs.evaluation.reasons).tolist()


def test_manipulability_maxima_bound_every_posture(lms, maxima):
    """No random posture beats a finger's maximum, which is attained at its argmax, in range."""
    rng = np.random.default_rng(0)
    lo, hi = np.asarray(lms.q_lo), np.asarray(lms.q_hi)
    with jax.enable_x64(True):
        for f in range(lms.n_fingers):
            q = rng.uniform(lo[f], hi[f], size=(4096, lo.shape[1]))
            w = jax.vmap(lambda qi, f=f: manipulability(finger_tip_jacobian(lms.kin, f, qi)))
            assert np.asarray(w(jnp.asarray(q))).max() <= maxima["w_max"][f] * (1 + 1e-9)
            q_max = maxima["q_max"][f]
            assert (q_max >= lo[f]).all() and (q_max <= hi[f]).all()
            np.testing.assert_allclose(w(jnp.asarray(q_max[None]))[0], maxima["w_max"][f],
                                       rtol=1e-9)


def test_criteria_on_known_grasps():
    """120/120/120 deg with equal 0.2 N forces passes (a); 100/150/110 deg does not."""
    angles = np.deg2rad([[0.0, 120.0, 240.0], [0.0, 100.0, 250.0]])
    contacts = 0.015 * np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], -1)
    forces = np.zeros((2, 3, 3))
    forces[0, :, 2], forces[1, :, 2] = 0.2, [0.2, 0.25, 0.2]
    ev = Evaluation(*[None] * len(Evaluation._fields))._replace(
        contacts_object=contacts, forces=forces, feasible=np.array([True, True]),
        manipulability=np.array([[1.0, 0.6, 0.5], [1.0, 0.4, 1.0]]))
    np.testing.assert_allclose(pr.contact_angles(ev), [[120, 120, 120], [100, 150, 110]],
                               atol=1e-9)
    np.testing.assert_array_equal(pr.criterion_a(ev)["ok"], [True, False])
    ok = pr.criterion_b(ev, np.array([0, 1, 2]), np.array([1.0, 1.0, 1.0]))["ok"]
    np.testing.assert_array_equal(ok, [True, False])
    history = np.array([[1.0, 0.5, 0.2, 0.1015, 0.1, 0.1], [2.0] * 6])
    np.testing.assert_array_equal(pr.generations_to_within(history, history[:, -1]), [5, 1])


def sphere_fitness(x):
    """Shape: x (M, 3) -> fitness (M,), feasible (M,): |x - 0.5|^2 inside the unit ball."""
    return jnp.sum((x - 0.5) ** 2, -1), jnp.sum(x**2, -1) <= 1.0


def test_study_mutation_rate_is_traced_and_equals_the_config_rate():
    """The study sets P_M in the initial state (one compile for every P_M): bit-identical to a
    run whose config carries that P_M."""
    lo, hi, periodic = -np.ones(3, np.float32), np.ones(3, np.float32), np.zeros(3, bool)
    sample = lambda key, m: jax.random.uniform(key, (m, 3), jnp.float32, lo, hi)
    config = pr.study_config(8).replace(max_generations=15, stable_generations=0)
    assert (config.n_parents, config.n_elite) == (4, 2)

    @partial(jax.jit, static_argnames="config")
    def run(key, config, p_mutation=None):
        state = ga.init(key, lo, hi, periodic, config)
        if p_mutation is not None:
            state = dataclasses.replace(state, p_mutation=p_mutation)
        return ga.result(ga.run(state, sphere_fitness, sample, lo, hi, periodic, config))

    key = jax.random.key(5)
    traced = run(key, config, jnp.float32(0.6))
    direct = run(key, config.replace(p_mutation=0.6))
    for a, b in zip(jax.tree.leaves(traced), jax.tree.leaves(direct), strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(run(key, config).population, traced.population)
