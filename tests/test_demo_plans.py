"""The committed demo plans (`benchmarks/results/plans/`, the CLI's `plan.json` of the
README's tasks) pass the planner tests' independent checks: MuJoCo C contacts, joint limits,
forces in equilibrium inside their friction cones, qhull and exact-cone closure. These check
committed results, not the current code's plans (a demo plan takes 10–20 minutes on a 2-core
CPU)."""

from pathlib import Path

import pytest
from plan_checks import check_closure, check_contacts, check_forces, check_joint_limits

from jaxgrasp import gaiting
from jaxgrasp.objects import make_object
from jaxgrasp.plan import Plan

DEMO_PLANS = sorted((Path(__file__).parents[1] / "benchmarks" / "results" / "plans").glob("*.json"))
assert DEMO_PLANS, "no committed demo plan found"


@pytest.mark.parametrize("path", DEMO_PLANS, ids=[p.stem for p in DEMO_PLANS])
def test_demo_plan_checks_independently(path, lms, allegro):
    plan = Plan.load(path)
    hand = {"lms": lms, "allegro": allegro}[plan.hand]
    o = plan.object
    sizes = {k: o[k] for k in ("radius", "height", "size") if k in o}
    shape = make_object(o["kind"], **sizes).shape
    check_contacts(hand, plan)
    check_joint_limits(hand, plan)
    check_forces(hand, plan, shape, o["mu"])
    margin = gaiting.PlannerConfig().min_closure_margin
    assert check_closure(hand, plan, shape, o["mu"], margin) >= {3}, path.name
