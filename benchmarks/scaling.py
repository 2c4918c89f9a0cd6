"""Scaling over devices: the evaluator and a batch of GA runs sharded with `sharding.sharded_map`.

Run: ``python -m benchmarks.scaling [--quick] [--fake-devices D]``. For each device count
d = 1, 2, 4, … up to ``jax.device_count()``, the same work runs sharded over the first d
devices (`sharding.batch_mesh`), compiled apart from the run (median of repeats):

1. the population evaluator (`fitness.evaluate_one` vmapped) on N chromosomes of the paper's
   cylinder problem, as `benchmarks.evaluate` draws them;
2. R paper-GA runs of a fixed number of generations (`synthesis.synthesize_many`, stability
   test off), as `benchmarks.ga` times them.

``speedup`` is the d = 1 run time over the d-device one, ``efficiency`` the speedup over d,
and each row compares its results with the d = 1 ones: the rows whose feasibility differs and
the largest fitness gap where both are feasible (another shard size is another program: its
round-off differs, and a verdict at its threshold may flip, `results/batch-size-roundoff-cpu.log`).

On a CPU the devices are ``--fake-devices`` (default 4) host-platform devices
(``--xla_force_host_platform_device_count``, set here before jax starts): they share the
machine's cores, so this measures the sharding's overhead and the results' equality, not a
speedup beyond the cores (``os.cpu_count()`` is recorded). On GPUs the devices are the
GPUs. JSON: ``results/scaling-<platform>.json``.
"""

from __future__ import annotations

import argparse
import os
import sys

FAKE_DEVICES_FLAG = "--xla_force_host_platform_device_count"


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="N = 4096 grasps, R = 16 runs")
    parser.add_argument("--fake-devices", type=int, default=4,
                        help="host-platform devices on a CPU (set before jax starts)")
    parser.add_argument("--repeats", type=int, default=5)
    return parser


def _fake_devices_before_jax(argv) -> None:
    """Ask XLA for host-platform devices (the CPU's), which must happen before jax starts."""
    count = _parser().parse_known_args(argv)[0].fake_devices
    flags = os.environ.get("XLA_FLAGS", "")
    if FAKE_DEVICES_FLAG not in flags and "jax" not in sys.modules:
        os.environ["XLA_FLAGS"] = f"{flags} {FAKE_DEVICES_FLAG}={count}".strip()


if __name__ == "__main__":
    _fake_devices_before_jax(sys.argv[1:])

import jax  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import evaluate as bench_eval  # noqa: E402
from benchmarks._common import print_table, save, time_jitted  # noqa: E402
from benchmarks.ga import cylinder_problem as ga_problem  # noqa: E402
from jaxgrasp import ga, sharding, synthesis  # noqa: E402
from jaxgrasp.hand import load_hand  # noqa: E402
from jaxgrasp.records import versions  # noqa: E402

GENERATIONS = 20  # per GA run: the sharding, not the GA's convergence, is measured
COLUMNS = ("work", "devices", "batch", "compile_s", "run_s", "per_s", "speedup", "efficiency",
           "feasible", "feasible_differ", "max_fitness_gap")


def device_counts(available: int) -> list[int]:
    """1, 2, 4, … up to `available`, and `available` itself."""
    counts = [1 << k for k in range(available.bit_length()) if 1 << k <= available]
    return counts + ([available] if counts[-1] != available else [])


def evaluator_work(problem, n: int):
    """`(fn(batch, *params) -> fitness (N,), batch, params)`: N chromosomes scored, the problem
    replicated. Each device scores its rows in `lax.map` chunks of at most `UNCHUNKED_MAX`."""
    x = bench_eval.population(problem, n)
    fn = lambda x, p: sharding.chunked(bench_eval.batched, x, p,
                                       chunk_size=bench_eval.UNCHUNKED_MAX).fitness
    return fn, x, (problem,)


def ga_work(problem, runs: int):
    """`(fn -> best fitness (R,), batch, params)`: R GA runs of `GENERATIONS` generations, keys
    sharded."""
    config = ga.GAConfig.paper().replace(max_generations=GENERATIONS, stable_generations=0)
    keys = ga.run_keys(jax.random.key(2), runs)
    fn = lambda k, p: synthesis.synthesize_many(p, k, config).evaluation.fitness
    return fn, keys, (problem,)


def measure(name: str, work, counts: list[int], repeats: int) -> list[dict]:
    """`work` sharded over the first d devices for each d in `counts`; rows of the table."""
    fn, batch, params = work
    n = int(sharding.batch_size(batch))
    rows, base_time, base_fitness = [], None, None
    for d in counts:
        mesh = sharding.batch_mesh(jax.devices()[:d])
        run = lambda b, *p, mesh=mesh: sharding.sharded_map(fn, b, *p, mesh=mesh)
        timing = time_jitted(run, batch, *params, repeats=repeats)
        fitness = np.asarray(timing["out"])
        if base_time is None:
            base_time, base_fitness = timing["run_s"], fitness
        ok, base_ok = np.isfinite(fitness), np.isfinite(base_fitness)
        both = ok & base_ok
        gap = float(np.max(np.abs(fitness - base_fitness)[both])) if both.any() else 0.0
        speedup = base_time / timing["run_s"]
        rows.append({"work": name, "devices": d, "batch": n, "compile_s": timing["compile_s"],
                     "run_s": timing["run_s"], "per_s": n / timing["run_s"], "speedup": speedup,
                     "efficiency": speedup / d, "feasible": int(ok.sum()),
                     "feasible_differ": int(np.sum(ok != base_ok)),
                     "max_fitness_gap": gap})
        print_table(rows[-1:], COLUMNS)
    return rows


def main(argv=None) -> dict:
    args = _parser().parse_args(argv)
    cpu = jax.default_backend() == "cpu"
    n = 4096 if args.quick or cpu else 1 << 20
    runs = 16 if args.quick else (64 if cpu else 10_000)
    counts = device_counts(jax.device_count())
    hand = load_hand("lms")
    rows = measure("evaluate", evaluator_work(bench_eval.cylinder_problem(hand), n), counts,
                   args.repeats)
    rows += measure(f"GA runs ({GENERATIONS} generations)", ga_work(ga_problem(hand), runs),
                    counts, max(1, args.repeats // 2))
    print_table(rows, COLUMNS)
    payload = {"quick": args.quick, "versions": versions(), "cpu_count": os.cpu_count(),
               "fake_devices": cpu, "device_count": jax.device_count(), "rows": rows}
    print(f"saved {save('scaling', payload)}")
    return payload


if __name__ == "__main__":
    main()
