"""Shared, session-scoped fixtures: hands and problems are built (and compiled) once."""

import os

# Quicker XLA CPU compiles, set before jax starts. LLVM -O0: the evaluator compiles 1.8x faster
# but runs 3-4x slower, a paper-GA generation 15x slower (`test_paper`'s run-bound programs opt
# out). Without XLA's fusion emitters (the older loop emitters): at -O0 the evaluator and the
# planner's GA batch compile 2x faster (8.5 -> 4.2 s, 19.9 -> 9.6 s) and run about as fast
# (the GA batch 1.15 against 1.07 s); at the CLI's -O2 the evaluator runs 1.5x slower without
# them (benchmarks/README.md), so only the tests drop them.
os.environ.setdefault("XLA_FLAGS", "--xla_backend_optimization_level=0 "
                      "--xla_cpu_use_fusion_emitters=false")
# One compilation cache per test run, in a fresh folder: the run's xdist workers, its notebook
# kernel and its subprocesses (they inherit the controller's environment, which jax reads)
# compile a program that another of them compiled only once (the suite's wall time 1,052 ->
# 873 s, session 20). A cache that outlives the run would let an older checkout's programs
# stand in for a change's, so the folder is new each run and removed at its end; the CLI's own
# cache (~/.cache, turned on in-process by `jaxgrasp ...` calls) stays off.
os.environ["JAXGRASP_CACHE"] = ""
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    import atexit
    import shutil
    import tempfile

    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="jaxgrasp-tests-xla-")
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.5"
    atexit.register(shutil.rmtree, os.environ["JAX_COMPILATION_CACHE_DIR"], True)

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

#: xdist groups (``--dist loadgroup``): a module's tests run in one worker (module fixtures are
#: built once); modules named here share a worker with the others of their group, because they
#: reuse each other's compiled programs (the plans of both modules run the GA batch, tracking
#: scan and gait search of `small_planner`).
GROUPS = {"test_determinism": "planner", "test_planner": "planner"}
#: Groups scheduled first, longest first (minutes of compile and GA runs on 2 cores), so that
#: no long group starts last.
LONG_FIRST = ["test_paper", "planner", "test_notebooks", "test_memetic", "test_forces",
              "test_properties"]


def _group(item) -> str:
    return GROUPS.get(item.path.stem, item.path.stem)


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    """Mark every test with its xdist group and put the long groups first (stable order)."""
    rank = {name: i for i, name in enumerate(LONG_FIRST)}
    items.sort(key=lambda item: rank.get(_group(item), len(rank)))
    for item in items:
        item.add_marker(pytest.mark.xdist_group(_group(item)))


@pytest.fixture(scope="session")
def lms():
    from jaxgrasp.hand import load_hand

    return load_hand("lms")


@pytest.fixture(scope="session")
def allegro():
    from jaxgrasp.hand import load_hand

    return load_hand("allegro")


@pytest.fixture(scope="session")
def cylinder(lms):
    from jaxgrasp.objects import caps, make_object

    return make_object("cylinder", pos=np.asarray(lms.grasp_centre), forbidden=(caps(),))


@pytest.fixture(scope="session")
def cylinder_problem(lms, cylinder):
    from jaxgrasp.problem import make_problem

    return make_problem(lms, cylinder, key=jax.random.key(0), bounds_samples=2048)


@pytest.fixture(scope="session")
def small_planner():
    """The planner of the plan tests: a tiny GA (one run per regrasp option, 4 generations of
    8), no lookahead, one regrasp at most, one attempt and no other finger assignment; one
    compiled GA batch for every plan of a worker."""
    from jaxgrasp import gaiting
    from jaxgrasp.ga import GAConfig

    tiny = GAConfig(pop_size=8, n_parents=4, n_elite=2, max_generations=4, stable_generations=0)
    return gaiting.PlannerConfig(regrasp_runs=1, candidates=4, max_regrasps=1, lookahead=False,
                                 attempts=1, reassign=False, ga=tiny)
