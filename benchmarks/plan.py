"""Planning time of the demo tasks, compile apart.

Run: ``python -m benchmarks.plan [--quick]``. The LMS hand and the paper's cylinder (end caps
forbidden), the planner's defaults (`PlannerConfig`), for each task: the rotation about the
vertical axis by 180° (``--quick``: 60°) in steps of 2°, and the 30 mm vertical translation
(``--quick``: 10 mm) in steps of 1 mm. Each task is planned ``--seeds`` times with different
keys: the first plan of the process pays the compiles (tracking scan, GA batch, gait search):
``compile_s`` is the time JAX reports spending in them during that plan (tracing, lowering and
XLA compiles, from `jax.monitoring`'s compile events), and ``run_s`` the median time of the
other plans (the issue's target is 5 s for the 180° rotation on the 2-core CPU). Amplitude
reached, regrasps and gaiting steps are recorded per plan. ``--no-lookahead`` plans without
the lookahead criterion (`PlannerConfig.lookahead`), to compare the regrasps it takes.
``--task`` plans one task only. Each plan's time is split by phase (`PHASES`: the planner's
compiled calls, timed with their results blocked on; "other" is the rest, the host-side
bookkeeping), so the first plan's phases hold the compiles; each GA batch's runs are recorded
too (generations, draws, feasible). JSON:
``results/plan-<platform>.json`` (``plan-no-lookahead-<platform>.json``).

``--many N`` then plans the first task's seeds 0 … N−1 in one call (`gaiting.plan_many`: their
GA batches run as one batch) and one by one (`gaiting.plan`), in this process after the
rows above: the first many-plan call pays its compiles (its batch has N times the rows), the
second is timed against the plans one by one; whether each plan is the same both ways is
recorded. JSON: ``results/plan-many-<platform>.json``.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import time

import jax
import numpy as np

from benchmarks._common import print_table, save
from jaxgrasp import gaiting
from jaxgrasp.hand import load_hand
from jaxgrasp.objects import caps, make_object
from jaxgrasp.problem import make_problem

#: The planner's compiled calls, none calling another, by phase name: the GA batches, the gait
#: searches, the tracking scans (one grasp; many candidates ahead), the candidates' decoding
#: and the diagnosis of a failed GA search.
PHASES = {"synthesize": "_synthesize_batches", "search_gaits": "search_gaits", "track": "track",
          "track_many": "track_many", "decode_candidates": "_decode_candidates",
          "why_infeasible": "why_infeasible"}
#: `jax.monitoring` duration events of a compile: tracing, lowering, XLA.
COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration",
                  "/jax/core/compile/jaxpr_to_mlir_module_duration",
                  "/jax/core/compile/backend_compile_duration")


@contextlib.contextmanager
def timed_phases():
    """Within the block, the time spent in each of `PHASES` (results blocked on).

    Yields a dict filled on exit: ``{phase: {"calls", "s", "calls_s"}}`` (``calls_s``: each
    call's seconds, in order), ``"total_s"`` for the block and ``"compile_s"``, the seconds JAX
    spent tracing, lowering and compiling within it (part of the phases' times), and
    ``"ga_batches"``: for each GA batch, in order, its runs' generations, draws and whether
    each found a feasible grasp (`ga_batch_runs`).
    """
    calls_s = {name: [] for name in PHASES}
    batches = []
    originals = {attr: getattr(gaiting, attr) for attr in PHASES.values()}

    def timed(name, fn):
        def call(*args, **kwargs):
            start = time.perf_counter()
            out = jax.block_until_ready(fn(*args, **kwargs))
            calls_s[name].append(time.perf_counter() - start)
            if name == "synthesize":  # one (runs, problems) per plan of the batch
                batches.extend(ga_batch_runs(runs) for runs, _ in out)
            return out
        return call

    compiling = [0.0]

    def on_event(event, seconds, **_):
        if event in COMPILE_EVENTS:
            compiling[0] += seconds

    for name, attr in PHASES.items():
        setattr(gaiting, attr, timed(name, originals[attr]))
    jax.monitoring.register_event_duration_secs_listener(on_event)
    result: dict = {}
    start = time.perf_counter()
    try:
        yield result
    finally:
        jax.monitoring.unregister_event_duration_listener(on_event)
        for attr, fn in originals.items():
            setattr(gaiting, attr, fn)
        total = time.perf_counter() - start
        result.update({name: {"calls": len(c), "s": sum(c), "calls_s": c}
                       for name, c in calls_s.items()})
        result.update(total_s=total, compile_s=compiling[0], ga_batches=batches,
                      other={"calls": 0, "s": total - sum(map(sum, calls_s.values())),
                             "calls_s": []})


def ga_batch_runs(runs) -> dict:
    """A GA batch's runs (a `synthesis.Synthesis`, R runs): each one's generations, its draws
    (rows evaluated) and whether it found a feasible grasp, as lists of R."""
    return {"generations": np.asarray(runs.generations).tolist(),
            "draws": np.asarray(runs.evaluations).tolist(),
            "feasible": np.isfinite(np.asarray(runs.evaluation.fitness)).tolist()}


def tasks(centre, quick: bool) -> dict:
    """The demo tasks by name."""
    angle, distance = (60.0, 0.01) if quick else (180.0, 0.03)
    return {
        f"rotate {angle:.0f} deg": gaiting.rotation_task([0, 0, 1], np.radians(angle), centre,
                                                         np.radians(2.0)),
        f"translate {1e3 * distance:.0f} mm": gaiting.translation_task([0, 0, 1], distance, 1e-3),
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="60 deg and 10 mm")
    parser.add_argument("--seeds", type=int, default=3, help="plans per task (>= 2)")
    parser.add_argument("--lookahead", action=argparse.BooleanOptionalAction, default=True,
                        help="the planner's lookahead (compare the regrasps with and without)")
    parser.add_argument("--task", choices=("rotate", "translate"), help="plan this task only")
    parser.add_argument("--many", type=int, default=0, metavar="N",
                        help="then plan the first task's seeds 0..N-1 in one call and one by one")
    args = parser.parse_args(argv)
    hand = load_hand("lms")
    obj = make_object("cylinder", pos=hand.grasp_centre, forbidden=(caps(),))
    problem = make_problem(hand, obj, key=jax.random.key(0))
    config = gaiting.PlannerConfig(lookahead=args.lookahead)
    rows = []
    for name, task in tasks(np.asarray(obj.pos), args.quick).items():
        if args.task and task.kind != args.task:
            continue
        plans = []
        for seed in range(max(args.seeds, 2)):
            with timed_phases() as phases:
                plan = gaiting.plan(hand, problem, task, jax.random.key(seed), config)
            s = plan.summary
            plans.append({"seed": seed, "wall_s": phases["total_s"],
                          "completed": s.completed, "amplitude_reached": s.amplitude_reached,
                          "regrasps": s.regrasps, "gaiting_steps": s.gaiting_steps,
                          "failure": s.failure, "attempts": s.attempts,
                          "fingers": list(s.fingers), "compile_s": phases["compile_s"],
                          "phases": phases})
            split = ", ".join(f"{k} {v['s']:.1f} s ({v['calls']})"
                              for k, v in phases.items()
                              if isinstance(v, dict) and v["s"] > 0.05)
            print(f"{name} seed {seed}: {plans[-1]['wall_s']:.1f} s "
                  f"({phases['compile_s']:.1f} s compiling), "
                  f"{'completed' if s.completed else s.failure} ({s.attempts} attempts, "
                  f"fingers {', '.join(s.fingers)}); {split}", flush=True)
        warm = [p["wall_s"] for p in plans[1:]]
        run_s = statistics.median(warm)
        rows.append({"task": name, "unit": task.unit, "amplitude": task.amplitude,
                     "compile_s": plans[0]["compile_s"], "run_s": run_s,
                     "completed": sum(p["completed"] for p in plans[1:]), "of": len(warm),
                     "regrasps": statistics.median(p["regrasps"] for p in plans[1:]),
                     **{f"{k}_s": statistics.median(p["phases"][k]["s"]
                                                              for p in plans[1:])
                        for k in (*PHASES, "other")},
                     "plans": plans})
    print_table(rows, ["task", "compile_s", "run_s", "completed", "of", "regrasps",
                       "synthesize_s", "search_gaits_s", "track_s", "track_many_s", "other_s"])
    payload = {"quick": args.quick, "lookahead": args.lookahead, "rows": rows}
    if args.many:
        name, task = next((n, t) for n, t in tasks(np.asarray(obj.pos), args.quick).items()
                          if not args.task or t.kind == args.task)
        payload["many"] = many_plans(hand, problem, name, task, config, args.many)
        path = save("plan-many", payload)
    else:
        path = save("plan" if args.lookahead else "plan-no-lookahead", payload)
    print(f"saved {path}")
    return payload


def many_plans(hand, problem, name, task, config, n: int) -> dict:
    """`task` planned for seeds 0 … n−1 in one `plan_many` call (twice: the first compiles) and
    one by one; the times, the ratio and whether every plan is the same both ways."""
    keys = [jax.random.key(seed) for seed in range(n)]
    runs = {}
    for label in ("many_first", "many"):
        with timed_phases() as phases:
            together = gaiting.plan_many(hand, [problem] * n, [task] * n, keys, config)
        runs[label] = {"wall_s": phases["total_s"], "compile_s": phases["compile_s"],
                       "synthesize_s": phases["synthesize"]["s"],
                       "ga_batches": phases["synthesize"]["calls"]}
    start = time.perf_counter()
    alone = [gaiting.plan(hand, problem, task, k, config) for k in keys]
    one_by_one_s = time.perf_counter() - start
    out = {"task": name, "plans": n, "one_by_one_s": one_by_one_s, **runs,
           "speedup": one_by_one_s / runs["many"]["wall_s"],
           "same_plans": [a.to_json(timed=False) == b.to_json(timed=False)
                          for a, b in zip(alone, together, strict=True)],
           "regrasps": [p.summary.regrasps for p in together],
           "completed": [p.summary.completed for p in together]}
    print(f"{name}, {n} plans: one by one {one_by_one_s:.1f} s, in one call "
          f"{runs['many']['wall_s']:.1f} s (first call {runs['many_first']['wall_s']:.1f} s, "
          f"{runs['many_first']['compile_s']:.1f} s compiling): {out['speedup']:.2f}x; "
          f"same plans: {out['same_plans']}", flush=True)
    return out


if __name__ == "__main__":
    main()
