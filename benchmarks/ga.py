"""The paper's GA: one converged synthesis, R batched runs, and a CPU GA library beside it.

Run: ``python -m benchmarks.ga [--quick]``. On the paper's cylinder (LMS hand, float32,
normalisation bounds estimated as `make_problem` does):

1. ``synthesize`` with ``GAConfig.paper()`` run to convergence (the stability test), compile
   apart, the median over ``--seeds`` keys of the run time (target: 50 ms on the 2-core CPU;
   ``--seeds 0`` skips it and (3));
2. ``synthesize_many`` of R runs of exactly 100 generations (stability test off), R = 10,000
   (``--quick``: 16): compile, run time, runs/s and evaluations/s, rounds per run; its
   evaluation split into ``--chunks`` calls (default ``ga.default_chunks``), and again into
   ``--baseline-chunks`` (default 1: every row of every run evaluated at every round) in the
   same process, for ``speedup_vs_baseline_chunks``; with ``--to-convergence`` the R runs
   once more, to the paper's stability stop (``batched_to_convergence``); with
   ``--tail-rows`` / ``--baseline-tail-rows`` the sizes of a round's smaller last call, the
   baseline's runs (100 generations and to convergence) again in the same process for
   ``speedup_vs_baseline_tail_rows``;
3. pygad (the ``bench`` extra; skipped when not installed) with the paper's sizes (24
   individuals, 12 parents, 6 elites, mutation probability 0.25) driving the NumPy reference
   evaluator (`benchmarks/reference.py`): the wall time to reach the median fitness of (1),
   initial feasible population included, capped at ``--cap`` seconds. ``ratio`` is that time
   over the median time of (1), a lower bound when the cap was hit.

JSON: ``results/ga-<platform>.json``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import jax
import numpy as np

from benchmarks._common import print_table, save
from benchmarks.reference import (
    ReferenceHand,
    ReferenceProblem,
    ReferenceScene,
    inside,
    reference_evaluate,
)
from jaxgrasp import ga
from jaxgrasp.hand import load_hand
from jaxgrasp.objects import caps, make_object
from jaxgrasp.problem import make_problem
from jaxgrasp.records import versions
from jaxgrasp.synthesis import synthesize, synthesize_many

try:  # optional: the `bench` extra
    import pygad
except ImportError:  # pragma: no cover - exercised where pygad is absent
    pygad = None

GENERATIONS = 100  # per run in the batched benchmark
INFEASIBLE_SCORE = -1e6  # pygad maximises; an infeasible grasp scores this


def cylinder_problem(hand):
    """The paper's cylinder (end caps forbidden), bounds estimated from random grasps."""
    obj = make_object("cylinder", pos=hand.grasp_centre, forbidden=(caps(),))
    return make_problem(hand, obj, key=jax.random.key(0))


def block(tree):
    return jax.block_until_ready(tree)


def converged_synthesis(problem, seeds: int) -> dict:
    """Compile, then run `synthesize` to convergence from `seeds` keys."""
    keys = ga.run_keys(jax.random.key(1), seeds + 1)
    start = time.perf_counter()
    block(synthesize(problem, keys[0]))
    compile_s = time.perf_counter() - start
    times, fitness, generations, evaluations = [], [], [], []
    for key in keys[1:]:
        start = time.perf_counter()
        out = block(synthesize(problem, key))
        times.append(time.perf_counter() - start)
        fitness.append(float(out.evaluation.fitness))
        generations.append(int(out.generations))
        evaluations.append(int(out.evaluations))
    return {"compile_s": compile_s, "run_s": statistics.median(times), "runs_s": times,
            "fitness": fitness, "median_fitness": statistics.median(fitness),
            "generations": generations, "evaluations": evaluations,
            "loadavg": os.getloadavg()[0]}


def batched_runs(problem, runs: int, chunks: int | None, converged: bool = False,
                 tail_rows: tuple[int, ...] | None = None) -> dict:
    """`runs` syntheses of exactly GENERATIONS generations (`converged`: the paper's GA to its
    stability stop) in one compiled call, a round's evaluation split into `chunks` calls, the
    last of the smallest of `tail_rows` that holds those left (`ga.evolve_many`; None: its
    defaults)."""
    config = ga.GAConfig.paper()
    if not converged:
        config = config.replace(max_generations=GENERATIONS, stable_generations=0)
    chunks = ga.default_chunks(runs * config.n_children) if chunks is None else chunks
    tail_rows = ga.default_tail_rows() if tail_rows is None else tail_rows
    keys = ga.run_keys(jax.random.key(2), runs)
    start = time.perf_counter()
    run = lambda: block(synthesize_many(problem, keys, config, chunks=chunks, tail_rows=tail_rows))
    run()
    compile_s = time.perf_counter() - start  # includes the first run
    start = time.perf_counter()
    out = run()
    run_s = time.perf_counter() - start
    evaluations = int(np.sum(np.asarray(out.evaluations)))
    rounds = np.asarray(out.evaluations) // config.n_children
    fitness = np.asarray(out.evaluation.fitness)
    generations = np.asarray(out.generations)
    return {"runs": runs, "generations": GENERATIONS if not converged else "to convergence",
            "generations_per_run": {"median": float(np.median(generations)),
                                    "min": int(generations.min()),
                                    "max": int(generations.max())},
            "chunks": chunks, "tail_rows": list(tail_rows),
            "compile_and_first_run_s": compile_s,
            "run_s": run_s, "runs_per_s": runs / run_s, "evaluations": evaluations,
            "crossover_rounds": config.crossover_rounds,
            "evals_per_s": evaluations / run_s,
            "rounds_per_run": {"mean": float(rounds.mean()), "min": int(rounds.min()),
                               "max": int(rounds.max())},
            "feasible_runs": int(np.sum(np.isfinite(fitness))),
            "median_fitness": float(np.median(fitness)), "loadavg": os.getloadavg()[0]}


def draw(rng, ref: ReferenceProblem, nominal: np.ndarray, spread: float) -> np.ndarray:
    """One chromosome as `chromosome.sample` draws it: centre inside (5 tries), plane angles
    `nominal + spread · N(0, 1)` wrapped, α uniform. Shape: (7,)."""
    x = rng.uniform(ref.gene_lo, ref.gene_hi)
    for _ in range(5):
        if inside(ref.shape, x[:3]):
            break
        x[:3] = rng.uniform(ref.gene_lo[:3], ref.gene_hi[:3])
    x[3:6] = np.mod(nominal + spread * rng.normal(size=3) + np.pi, 2 * np.pi) - np.pi
    return x


def pygad_time_to_target(hand, problem, target: float, cap_s: float) -> dict:
    """Wall time for pygad + the reference evaluator to reach fitness `target` (≤ cap_s)."""
    config = ga.GAConfig.paper()
    ref_problem = ReferenceProblem.from_problem(problem)
    ref_hand, scene = ReferenceHand(hand), ReferenceScene(hand, ref_problem)
    lo, hi = ref_problem.gene_lo, ref_problem.gene_hi
    nominal, spread = np.asarray(problem.nominal_angles, float), float(problem.angle_spread)
    rng = np.random.default_rng(0)
    evaluations = 0

    def fitness(x):
        nonlocal evaluations
        evaluations += 1
        return reference_evaluate(ref_hand, ref_problem, x, scene)["fitness"]

    start = time.perf_counter()
    elapsed = lambda: time.perf_counter() - start
    initial = []
    while len(initial) < config.pop_size and elapsed() < cap_s:  # the paper's feasible start
        x = draw(rng, ref_problem, nominal, spread)
        if np.isfinite(fitness(x)):
            initial.append(x)
    best = [np.inf]

    def on_generation(instance):
        best[0] = -float(np.max(instance.last_generation_fitness))
        if best[0] <= target or elapsed() > cap_s:
            return "stop"
        return None

    generations = 0
    if len(initial) == config.pop_size:
        instance = pygad.GA(
            num_generations=config.max_generations, num_parents_mating=config.n_parents,
            sol_per_pop=config.pop_size, num_genes=7, initial_population=np.array(initial),
            fitness_func=lambda _ga, x, _i: (-f if np.isfinite(f := fitness(x))
                                             else INFEASIBLE_SCORE),
            gene_space=[{"low": a, "high": b} for a, b in zip(lo, hi, strict=True)],
            keep_elitism=config.n_elite, parent_selection_type="sss",
            crossover_type="single_point", crossover_probability=config.p_crossover,
            mutation_type="random", mutation_probability=config.p_mutation,
            on_generation=on_generation, random_seed=0, suppress_warnings=True,
        )
        instance.run()
        generations = instance.generations_completed
    return {"library": f"pygad {pygad.__version__}", "target_fitness": target,
            "reached": best[0] <= target, "best_fitness": best[0], "time_s": elapsed(),
            "cap_s": cap_s, "generations": generations, "evaluations": evaluations,
            "initial_population_found": len(initial) == config.pop_size,
            "loadavg": os.getloadavg()[0]}


def sizes(text: str) -> tuple[int, ...]:
    """Comma-separated sizes ('' for none)."""
    return tuple(int(v) for v in text.split(",") if v)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="16 batched runs, 60 s pygad cap")
    parser.add_argument("--seeds", type=int, default=5,
                        help="converged syntheses timed (0: none, and no pygad)")
    parser.add_argument("--runs", type=int, help="batched runs (default 16 quick, 10,000 full)")
    parser.add_argument("--cap", type=float, help="pygad time cap in s (60 quick, 600 full)")
    parser.add_argument("--chunks", type=int,
                        help="calls a round's evaluation is split into (default: "
                             "ga.default_chunks)")
    parser.add_argument("--tail-rows", type=sizes,
                        help="sizes of a round's smaller last call, comma-separated ('': none; "
                             "default: ga.TAIL_ROWS)")
    parser.add_argument("--baseline-tail-rows", type=sizes,
                        help="the batched runs (and those to convergence) again with these "
                             "tail sizes, in the same process, for the ratio ('': none; "
                             "default: skip)")
    parser.add_argument("--to-convergence", action="store_true",
                        help="also run the batched runs to convergence (the paper's stability "
                             "stop; issue 7's target: 10,000 in 10 s on an H100)")
    parser.add_argument("--baseline-chunks", type=int, default=1,
                        help="the batched runs again in this many calls a round, in the same "
                             "process, for the ratio (default 1: every row evaluated every "
                             "round; 0: skip)")
    args = parser.parse_args(argv)
    runs = args.runs or (16 if args.quick else 10_000)
    cap = args.cap or (60.0 if args.quick else 600.0)
    hand = load_hand("lms")
    problem = cylinder_problem(hand)
    payload = {"quick": args.quick, "versions": versions(), "problem": "cylinder, LMS, float32"}
    rows = []
    if args.seeds:
        single = payload["converged_synthesis"] = converged_synthesis(problem, args.seeds)
        print(f"synthesize: compile {single['compile_s']:.1f} s, run "
              f"{single['run_s'] * 1e3:.0f} ms (median of {args.seeds}), fitness "
              f"{single['median_fitness']:.4g}", flush=True)
        rows.append({"what": "synthesize (converged)", "compile_s": single["compile_s"],
                     "run_s": single["run_s"], "fitness": single["median_fitness"]})
    many = payload["batched"] = batched_runs(problem, runs, args.chunks,
                                             tail_rows=args.tail_rows)
    print(f"synthesize_many: {runs} runs in {many['run_s']:.2f} s", flush=True)
    batched = [many]
    if args.baseline_chunks and args.baseline_chunks != many["chunks"]:
        base = batched_runs(problem, runs, args.baseline_chunks)
        many["speedup_vs_baseline_chunks"] = base["run_s"] / many["run_s"]
        payload["batched_baseline"] = base
        batched.append(base)
        print(f"synthesize_many, chunks={base['chunks']}: {runs} runs in {base['run_s']:.2f} s",
              flush=True)
    if args.to_convergence:
        converged = batched_runs(problem, runs, args.chunks, converged=True,
                                 tail_rows=args.tail_rows)
        payload["batched_to_convergence"] = converged
        batched.append(converged)
        print(f"synthesize_many to convergence: {runs} runs in {converged['run_s']:.2f} s",
              flush=True)
    if args.baseline_tail_rows is not None:
        for name in ("batched", "batched_to_convergence")[:1 + args.to_convergence]:
            measured = payload[name]
            base = batched_runs(problem, runs, args.chunks, converged=name != "batched",
                                tail_rows=args.baseline_tail_rows)
            measured["speedup_vs_baseline_tail_rows"] = base["run_s"] / measured["run_s"]
            payload[f"{name}_baseline_tail_rows"] = base
            batched.append(base)
            print(f"{name}, tails {base['tail_rows']}: {runs} runs in {base['run_s']:.2f} s",
                  flush=True)
    span = lambda b: (f"{b['generations']} gen" if isinstance(b["generations"], int)
                      else b["generations"])
    rows += [{"what": f"synthesize_many R={runs}, {span(b)}, chunks={b['chunks']}"
                      + (f", tails {b['tail_rows']}" if b["chunks"] > 1 and b["tail_rows"] else ""),
              "compile_s": b["compile_and_first_run_s"], "run_s": b["run_s"],
              "fitness": b["median_fitness"]} for b in batched]
    if pygad is not None and args.seeds:
        cpu = pygad_time_to_target(hand, problem, single["median_fitness"], cap)
        cpu["ratio"] = cpu["time_s"] / single["run_s"]
        cpu["ratio_is_lower_bound"] = not cpu["reached"]
        payload["cpu_ga"] = cpu
        rows.append({"what": f"{cpu['library']} + reference", "run_s": cpu["time_s"],
                     "fitness": cpu["best_fitness"]})
    print_table(rows, ["what", "compile_s", "run_s", "fitness"])
    if "cpu_ga" in payload:
        cpu = payload["cpu_ga"]
        bound = ">= " if cpu["ratio_is_lower_bound"] else ""
        print(f"time to fitness {cpu['target_fitness']:.4g}: pygad {bound}{cpu['ratio']:.3g}x "
              "the converged synthesis")
    print(f"saved {save('ga', payload)}")
    return payload


if __name__ == "__main__":
    main()
