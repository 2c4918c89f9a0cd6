"""Determinism: the same key gives bit-identical results; saved results record versions.

`evaluate` (and the key-driven bounds of `make_problem`), `synthesize`, `synthesize_many` and
`plan` each run twice with one key on the session's cylinder problem (and `plan_many` gives
the plans `plan` makes) (`test_paper` checks the
paper GA's `init_state` and `advance` on its own runs). A GA compile costs 1–3 min on the
2-core CI machine, so the GA programs here are small or shared: `synthesize` runs the tiny GA
of `small_planner` alone; `synthesize_many` runs it on `gaiting.N_ASSIGNMENTS` problems in the
planner's batch, the one every plan of this worker (here and in `test_planner`) runs for its
initial grasp and its regrasps. The GA tests are `slow`.
"""

import dataclasses
import json

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import jaxgrasp
from jaxgrasp import chromosome as chrom
from jaxgrasp import fitness, gaiting, records, sweep, synthesis
from jaxgrasp.errors import ParameterError
from jaxgrasp.ga import run_keys
from jaxgrasp.plan import Plan
from jaxgrasp.problem import make_problem


def _assert_identical(a, b):
    leaves_a, tree_a = jax.tree.flatten(a)
    leaves_b, tree_b = jax.tree.flatten(b)
    assert tree_a == tree_b
    for x, y in zip(leaves_a, leaves_b, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _assert_versions(record):
    assert record["versions"]["jax"] == jax.__version__
    assert record["versions"]["mujoco"] == mujoco.__version__
    assert record["versions"]["jaxgrasp"] == jaxgrasp.__version__


def test_evaluate_and_bounds(lms, cylinder, cylinder_problem):
    p = cylinder_problem
    again = make_problem(lms, cylinder, key=jax.random.key(0), bounds_samples=2048)
    _assert_identical(again, p)
    runs = []
    for _ in range(2):
        x = chrom.sample(jax.random.key(5), p.obj.shape, 300, p.gene_lo, p.gene_hi,
                         p.nominal_angles, p.angle_spread)
        runs.append((x, fitness.evaluate(p, x)))
    _assert_identical(*runs)


@pytest.mark.slow
def test_synthesize(cylinder_problem, small_planner):
    first, again = (synthesis.synthesize(cylinder_problem, jax.random.key(1), small_planner.ga)
                    for _ in range(2))
    _assert_identical(first, again)
    other = synthesis.synthesize(cylinder_problem, jax.random.key(2), small_planner.ga)
    assert not np.array_equal(np.asarray(other.population), np.asarray(first.population))


@pytest.mark.slow
def test_synthesize_many(cylinder_problem, small_planner):
    """Batched problems (here: μ per run) as the planner batches them (`check_holds`)."""
    obj = cylinder_problem.obj
    problems = synthesis.stack_problems([
        cylinder_problem.replace(obj=dataclasses.replace(obj, mu=jnp.asarray(m, obj.mu.dtype)),
                                 check_holds=True)
        for m in np.linspace(0.3, 0.6, gaiting.N_ASSIGNMENTS)])
    keys = run_keys(jax.random.key(3), gaiting.N_ASSIGNMENTS)
    first, again = (synthesis.synthesize_many(problems, keys, small_planner.ga,
                                              batched_problem=True) for _ in range(2))
    _assert_identical(first, again)


@pytest.fixture(scope="module")
def plans(lms, cylinder_problem, small_planner):
    task = gaiting.rotation_task([0, 0, 1], np.radians(12), np.asarray(cylinder_problem.obj.pos),
                                 np.radians(2))
    return [gaiting.plan(lms, cylinder_problem, task, jax.random.key(4), small_planner)
            for _ in range(2)]


@pytest.mark.slow
def test_plan(plans, tmp_path):
    first, again = (p.to_json(timed=False) for p in plans)
    assert "planning_time_s" in plans[0].to_json()["summary"]
    assert first == again
    assert len(plans[0].steps) > 1
    path = plans[0].save(tmp_path / "plan.json")
    _assert_versions(json.loads(path.read_text()))
    assert Plan.load(path).versions["jax"] == jax.__version__


@pytest.mark.slow
def test_plan_many_gives_each_plan_as_planned_alone(lms, cylinder_problem, small_planner, plans):
    """Two tasks (other axes, amplitudes and keys) planned in one call, their GA batches run as
    one batch of twice the runs: each plan is bit-identical to the one `plan` makes alone
    (each plan gets its own runs back; at this batch size XLA's arithmetic is the same, which
    a larger batch need not be: `plan_many`)."""
    task = gaiting.rotation_task([1, 0, 0], np.radians(8), np.asarray(cylinder_problem.obj.pos),
                                 np.radians(2))
    alone = gaiting.plan(lms, cylinder_problem, task, jax.random.key(5), small_planner)
    together = gaiting.plan_many(lms, [cylinder_problem] * 2, [plans[0].task, task],
                                 [jax.random.key(4), jax.random.key(5)], small_planner)
    assert [p.to_json(timed=False) for p in together] == [plans[0].to_json(timed=False),
                                                          alone.to_json(timed=False)]
    with pytest.raises(ParameterError, match="one each"):
        gaiting.plan_many(lms, [cylinder_problem], [task, task], [jax.random.key(5)])


def test_synth_and_sweep_records_carry_versions(lms, cylinder_problem, tmp_path):
    x = np.asarray(0.5 * (cylinder_problem.gene_lo + cylinder_problem.gene_hi))
    ev = jax.tree.map(lambda a: np.asarray(a)[0], fitness.evaluate(cylinder_problem, x[None]))
    # the record `jaxgrasp synth --out` writes (`commands.synth`)
    path = records.write_json(tmp_path / "synth.json",
                              records.grasp_record(lms, cylinder_problem, x, ev))
    _assert_versions(json.loads(path.read_text()))
    sweep.sweep({"a": [1.0, 2.0]}, sweep._demo_points, tmp_path / "sweep", chunk_size=2,
                progress=False)
    _assert_versions(json.loads((tmp_path / "sweep" / sweep.CONFIG_FILE).read_text()))
