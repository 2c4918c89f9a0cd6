"""Does the memetic step (`jaxgrasp.memetic`) reach a given fitness with fewer evaluations?

Run: ``python -m benchmarks.memetic [--seeds 16] [--generations 100]``. JSON:
``results/memetic-<platform>.json``, figure ``docs/figures/memetic.png``.

1. **Cost of a gradient.** One value-and-gradient row (`memetic.grasp_cost_and_grad`) against
   one plain evaluation row (`fitness.evaluate_batch`), both jitted on the same 256 feasible
   grasps, compile apart, median of 5 runs: ``ratio`` = time(value and gradient) / time(value).
2. **Plain GA against memetic GA** on the paper's cylinder (`benchmarks.paper_results`'s
   problem), the paper's GA with its stability test off (a fixed budget of ``--generations``),
   the same seeds; the memetic GA refines its 4 best individuals with 10 Adam steps every 10
   generations (`MEMETIC`). After every 10 generations both record the best fitness and the
   cost so far in plain-evaluation equivalents, ``evaluations + ratio · grad_evaluations``.
   Two weightings, one compile: Table I (``cylinder``) and A1 = 1 only (part a of
   `paper_results`, whose criterion is also scored at the end).
3. **Verdict.** Targets = the quartiles of the plain GA's final fitness (per weighting); per
   method the share of runs that reach a target and the lower median of their costs to reach it
   (runs that never do count as infinite); and the median final fitness and cost. A1 = 1 runs
   are also scored on criterion a. ``--rescore PATH`` recomputes table and figure of a saved
   result without running.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import paper_results as pr
from benchmarks._common import print_table, save
from jaxgrasp import chromosome, fitness, ga, memetic, synthesis
from jaxgrasp.hand import load_hand
from jaxgrasp.records import to_json, versions

MEMETIC = memetic.MemeticConfig(n_refine=4, steps=10, learning_rate=1e-3, every=10)
ROWS = 256
WEIGHTINGS = {"table_i": pr.WEIGHTS["c"], "a1_only": pr.WEIGHTS["a"]}
TARGET_QUANTILES = (25, 50, 75)


def _timed(fn, *args, repeats: int = 5) -> dict:
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - start
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        runs.append(time.perf_counter() - start)
    return {"compile_and_first_s": compile_s, "run_s": statistics.median(runs), "runs_s": runs}


def gradient_cost(problem) -> dict:
    """Time per row of a value-and-gradient call over a plain evaluation, same 256 grasps."""
    x = chromosome.sample(jax.random.key(3), problem.obj.shape, 16 * ROWS, problem.gene_lo,
                          problem.gene_hi, problem.nominal_angles, problem.angle_spread)
    ev = fitness.evaluate(problem, x)
    feasible = np.flatnonzero(np.asarray(ev.feasible))
    x = jnp.asarray(np.asarray(x)[np.resize(feasible, ROWS)])
    value = _timed(fitness.evaluate_batch, problem, x)
    grad = _timed(jax.jit(memetic.grasp_cost_and_grad), problem, x)
    return {"rows": ROWS, "distinct_feasible_rows": int(min(len(feasible), ROWS)),
            "value": value, "value_and_grad": grad, "ratio": grad["run_s"] / value["run_s"]}


def curves(problems, keys, config, memetic_config, ratio) -> dict:
    """Best fitness and cost (plain-evaluation equivalents) after every chunk, both methods.

    ``problems``: a batched problem (R, ...). Returns ``{method: {"best": (R, C), "cost": (R, C),
    "final": Synthesis-like dict}}``.
    """
    chunk = memetic_config.every
    chunks = config.max_generations // chunk
    init = jax.jit(jax.vmap(lambda p, k: synthesis.init_state(p, k, config)))
    plain_step = jax.jit(jax.vmap(lambda p, s: synthesis.advance(p, s, config, chunk)))

    def memetic_one(p, s):
        return memetic.run(s, partial(synthesis.population_fitness, p),
                           partial(memetic.grasp_cost_and_grad, p),
                           partial(synthesis._sample, p), p.gene_lo, p.gene_hi,
                           synthesis._periodic(), config, memetic_config, 1)

    memetic_step = jax.jit(jax.vmap(memetic_one))
    out = {}
    start_state = init(problems, keys)
    for method in ("plain", "memetic"):
        start = time.perf_counter()
        if method == "plain":
            state, best, cost = start_state, [], []
            for _ in range(chunks):
                state = plain_step(problems, state)
                best.append(np.asarray(state.fitness[:, 0]))
                cost.append(np.asarray(state.evaluations, float))
            final = state
        else:
            state = memetic.MemeticState(start_state, jnp.zeros(keys.shape[0], jnp.int32))
            best, cost = [], []
            for _ in range(chunks):
                state = memetic_step(problems, state)
                best.append(np.asarray(state.ga.fitness[:, 0]))
                cost.append(np.asarray(state.ga.evaluations, float)
                            + ratio * np.asarray(state.grad_evaluations, float))
            final = state.ga
        out[method] = {"best": np.stack(best, 1), "cost": np.stack(cost, 1),
                       "seconds": time.perf_counter() - start,
                       "best_x": np.asarray(final.population[:, 0])}
    return out


def reach(best: np.ndarray, cost: np.ndarray, target: float) -> np.ndarray:
    """Cost at the first chunk whose best fitness is ≤ target (inf if never). Shape: (R,)."""
    hit = best <= target
    first = np.argmax(hit, axis=1)
    return np.where(hit.any(1), cost[np.arange(len(cost)), first], np.inf)


def score(curves_by_weights: dict) -> list[dict]:
    """Table rows: per weighting, target (the plain GA's final quartiles) and method, the share
    of runs that reach the target and the lower median of their costs (inf when fewer than half
    reach it); and the median final fitness and cost."""
    rows = []
    for name, res in curves_by_weights.items():
        finals = res["plain"]["best"][:, -1]
        for q in TARGET_QUANTILES:
            target = float(np.percentile(finals, q))
            for method in ("plain", "memetic"):
                c = res[method]
                cost = np.sort(reach(c["best"], c["cost"], target))
                rows.append({"weights": name, "target": f"plain final p{q}", "value": target,
                             "method": method, "reached": float(np.isfinite(cost).mean()),
                             "cost_lower_median": float(cost[(len(cost) - 1) // 2])})
        for method in ("plain", "memetic"):
            c = res[method]
            row = {"weights": name, "target": "final", "method": method,
                   "value": float(np.median(c["best"][:, -1])),
                   "cost_lower_median": float(np.median(c["cost"][:, -1]))}
            if "criterion_a" in c:
                row["criterion_a"] = float(np.mean(c["criterion_a"]))
            rows.append(row)
    return rows


def figure(curves_by_weights, path) -> None:
    """Best fitness against cost, median and IQR over the runs, per weighting."""
    fig = pr._figure(9.0, 3.6)
    for ax, (name, res) in zip(fig.subplots(1, 2), curves_by_weights.items(), strict=True):
        for method, color in (("plain", "C0"), ("memetic", "C3")):
            c = res[method]
            ax.plot(np.median(c["cost"], 0), np.median(c["best"], 0), color=color, label=method)
            ax.fill_between(np.median(c["cost"], 0), np.percentile(c["best"], 25, 0),
                            np.percentile(c["best"], 75, 0), color=color, alpha=0.2)
        ax.axhline(np.median(res["plain"]["best"][:, -1]), color="k", ls=":", lw=0.8,
                   label="plain GA's final median")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("cost (plain-evaluation equivalents)")
        ax.set_ylabel("best fitness (median, IQR)")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)


def report(payload: dict) -> None:
    """Print the table, draw the figure."""
    print(f"value-and-gradient / value, per row: {payload['gradient_cost']['ratio']:.2f}")
    print_table(payload["table"], ["weights", "target", "value", "method", "reached",
                                   "cost_lower_median", "criterion_a"])
    pr.FIGURES.mkdir(parents=True, exist_ok=True)
    figure(payload["curves"], pr.FIGURES / "memetic.png")


def rescore(path: Path) -> dict:
    """Recompute the table and figure of a saved result (its environment kept)."""
    payload = json.loads(path.read_text())
    for res in payload["curves"].values():
        for method in ("plain", "memetic"):
            res[method] = {k: np.asarray(v, float) for k, v in res[method].items()}
    payload["table"] = score(payload["curves"])
    path.write_text(json.dumps(to_json(payload), indent=2) + "\n")
    report(payload)
    return payload


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, default=16, help="runs per weighting")
    parser.add_argument("--generations", type=int, default=100)
    parser.add_argument("--rescore", type=Path, help="re-score a saved JSON, no runs")
    args = parser.parse_args(argv)
    if args.rescore:
        return rescore(args.rescore)
    hand = load_hand("lms")
    problem = pr.paper_problem(hand, pr.paper_cylinder(hand))
    cost = gradient_cost(problem)
    print(f"value-and-gradient / value, per row: {cost['ratio']:.2f}", flush=True)
    config = ga.GAConfig.paper().replace(max_generations=args.generations, stable_generations=0)
    weights = [w for w in WEIGHTINGS.values() for _ in range(args.seeds)]
    problems = synthesis.stack_problems([pr.with_weights(problem, w) for w in weights])
    keys = ga.run_keys(jax.random.key(1), len(weights))
    both = curves(problems, keys, config, MEMETIC, cost["ratio"])
    results = {}
    for i, name in enumerate(WEIGHTINGS):
        part = slice(i * args.seeds, (i + 1) * args.seeds)
        results[name] = {m: {k: v[part] for k, v in both[m].items() if k != "seconds"}
                         for m in both}
        if name == "a1_only":
            for c in results[name].values():
                ev = fitness.evaluate(pr.with_weights(problem, WEIGHTINGS[name]), c["best_x"])
                c["criterion_a"] = pr.criterion_a(ev)["ok"]
    payload = {"versions": versions(), "memetic": dataclasses.asdict(MEMETIC),
               "seeds": args.seeds, "generations": args.generations, "gradient_cost": cost,
               "seconds": {m: both[m]["seconds"] for m in both}, "curves": results,
               "table": score(results)}
    print(f"saved {save('memetic', to_json(payload))}", flush=True)
    report(payload)
    return payload


if __name__ == "__main__":
    main()
