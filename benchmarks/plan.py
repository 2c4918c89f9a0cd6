"""Planning time of the demo tasks, compile apart.

Run: ``python -m benchmarks.plan [--quick]``. The LMS hand and the paper's cylinder (end caps
forbidden), the planner's defaults (`PlannerConfig`), for each task: the rotation about the
vertical axis by 180° (``--quick``: 60°) in steps of 2°, and the 30 mm vertical translation
(``--quick``: 10 mm) in steps of 1 mm. Each task is planned ``--seeds`` times with different
keys: the first plan of the process pays the compiles (tracking scan, GA batch, gait search),
so ``compile_s`` is the first plan's time minus the median of the others (``run_s``; the
issue's target is 5 s for the 180° rotation on the 2-core CPU). Amplitude reached, regrasps
and gaiting steps are recorded per plan. ``--no-lookahead`` plans without the lookahead
criterion (`PlannerConfig.lookahead`), to compare the regrasps it takes. JSON:
``results/plan-<platform>.json`` (``plan-no-lookahead-<platform>.json``).
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import numpy as np

from benchmarks._common import print_table, save
from jaxgrasp import gaiting
from jaxgrasp.hand import load_hand
from jaxgrasp.objects import caps, make_object
from jaxgrasp.problem import make_problem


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
    args = parser.parse_args(argv)
    hand = load_hand("lms")
    obj = make_object("cylinder", pos=hand.grasp_centre, forbidden=(caps(),))
    problem = make_problem(hand, obj, key=jax.random.key(0))
    config = gaiting.PlannerConfig(lookahead=args.lookahead)
    rows = []
    for name, task in tasks(np.asarray(obj.pos), args.quick).items():
        plans = []
        for seed in range(max(args.seeds, 2)):
            start = time.perf_counter()
            plan = gaiting.plan(hand, problem, task, jax.random.key(seed), config)
            s = plan.summary
            plans.append({"seed": seed, "wall_s": time.perf_counter() - start,
                          "completed": s.completed, "amplitude_reached": s.amplitude_reached,
                          "regrasps": s.regrasps, "gaiting_steps": s.gaiting_steps,
                          "failure": s.failure})
            print(f"{name} seed {seed}: {plans[-1]['wall_s']:.1f} s, "
                  f"{'completed' if s.completed else s.failure}", flush=True)
        warm = [p["wall_s"] for p in plans[1:]]
        run_s = statistics.median(warm)
        rows.append({"task": name, "unit": task.unit, "amplitude": task.amplitude,
                     "compile_s": plans[0]["wall_s"] - run_s, "run_s": run_s,
                     "completed": sum(p["completed"] for p in plans[1:]), "of": len(warm),
                     "regrasps": statistics.median(p["regrasps"] for p in plans[1:]),
                     "plans": plans})
    print_table(rows, ["task", "compile_s", "run_s", "completed", "of", "regrasps"])
    path = save("plan" if args.lookahead else "plan-no-lookahead",
                {"quick": args.quick, "lookahead": args.lookahead, "rows": rows})
    print(f"saved {path}")
    return {"rows": rows}


if __name__ == "__main__":
    main()
