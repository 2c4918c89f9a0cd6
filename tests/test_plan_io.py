"""Plan records: JSON round trip (dict, file), the required keys, validation, summary table."""

from __future__ import annotations

import dataclasses
import json
import math
import signal

import numpy as np
import pytest

from jaxgrasp import cli, commands
from jaxgrasp.errors import JaxgraspError, ParameterError
from jaxgrasp.gaiting import PlannerConfig
from jaxgrasp.plan import Limit, Plan, Rotate, Step, Summary, Task, Translate, make_summary

FINGERS = ("thumb", "index", "middle", "ring")


def _step(rng, kind, amplitude, finger=None, lifted=None, dtype=np.float64):
    """A step with random arrays in `dtype`; `lifted` has no contact and no force."""
    point = lambda: rng.normal(size=3).astype(dtype)
    return Step(
        kind=kind,
        amplitude=amplitude,
        object_pos=rng.normal(size=3).astype(dtype),
        object_quat=rng.normal(size=4).astype(dtype),
        q=rng.uniform(-1, 1, size=16).astype(dtype),
        contacts={f: None if f == lifted else point() for f in FINGERS},
        forces_hand={f: None if f == lifted else point() for f in FINGERS},
        force_closure=bool(rng.integers(2)),
        margin=float(rng.normal()),
        finger=finger,
        note=f"{kind} step",
    )


def _plan(dtype=np.float64, seed=0) -> Plan:
    rng = np.random.default_rng(seed)
    task = Task((Rotate(axis=[0, 0, 1], point=[0.01, 0.0, 0.1], angle=math.radians(90)),),
                step=math.radians(2))
    steps = [_step(rng, "track", a, lifted="ring", dtype=dtype) for a in np.linspace(0, 0.4, 5)]
    steps += [
        _step(rng, "place", 0.4, finger="ring", dtype=dtype),
        _step(rng, "lift", 0.4, finger="index", lifted="index", dtype=dtype),
        _step(rng, "move", 0.4, finger="index", lifted="index", dtype=dtype),
    ]
    steps += [_step(rng, "track", a, lifted="index", dtype=dtype) for a in (0.45, 0.5)]
    limits = [Limit("index", 2, 0.4, "joint_limit"), Limit("thumb", None, 0.5, "collision")]
    summary = make_summary(task, steps, limits, regrasps=1, planning_time_s=1.25,
                           failure="no feasible regrasp")
    obj = {"kind": "cylinder", "pose": {"pos": np.array([0.0, 0.0, 0.1]),
                                        "quat": np.array([1.0, 0, 0, 0])},
           "mass": 0.02, "mu": 0.5, "radius": 0.015, "height": 0.06}
    return Plan(hand="lms", object=obj, gravity=np.array([0, 0, -9.81], dtype), task=task,
                summary=summary, steps=steps, versions={"jax": "test", "x64": False})


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_round_trip_through_dict_and_json_text_is_exact(dtype):
    plan = _plan(dtype)
    assert Plan.from_json(plan.to_json()) == plan
    assert Plan.from_json(json.loads(json.dumps(plan.to_json()))) == plan
    assert plan != _plan(dtype, seed=1)


def test_save_and_load_through_a_file(tmp_path):
    plan = _plan()
    path = plan.save(tmp_path / "out" / "plan.json")
    assert Plan.load(path) == plan
    assert not list(path.parent.glob(".*.tmp")), "atomic write left its temporary file"


def test_none_contacts_and_non_finite_floats_survive():
    plan = _plan()
    step = plan.steps[-1]
    assert step.contacts["index"] is None and step.forces_hand["index"] is None
    assert step.touching == ("thumb", "middle", "ring")
    odd = Step("lift", 0.1, [0, 0, 0], [1, 0, 0, 0], np.zeros(16), {"thumb": None},
               {"thumb": None}, False, margin=-math.inf, finger="thumb")
    d = json.loads(json.dumps(odd.to_json(), allow_nan=False))  # strict JSON: no NaN / inf
    back = Step.from_json(d)
    assert math.isnan(back.margin) and back.contacts == {"thumb": None}


def test_untimed_json_leaves_out_only_the_planning_time():
    plan = _plan()
    timed, untimed = plan.to_json(), plan.to_json(timed=False)
    assert timed["summary"].pop("planning_time_s") == 1.25
    assert untimed == timed
    back = Plan.from_json(json.loads(json.dumps(untimed, allow_nan=False)))
    assert math.isnan(back.summary.planning_time_s)
    assert back.to_json(timed=False) == untimed


def test_required_json_keys_are_present():
    d = json.loads(json.dumps(_plan().to_json(), allow_nan=False))
    assert {"hand", "object", "gravity", "task", "summary", "steps"} <= d.keys()
    assert {"kind", "pose", "mass", "mu"} <= d["object"].keys()
    assert {"pos", "quat"} <= d["object"]["pose"].keys()
    assert {"amplitude_requested", "amplitude_reached", "regrasps", "gaiting_steps", "limits",
            "planning_time_s"} <= d["summary"].keys()
    for lim in d["summary"]["limits"]:
        assert {"finger", "joint", "amplitude"} <= lim.keys()
    for s in d["steps"]:
        assert {"kind", "amplitude", "object_pose", "q", "contacts", "forces_hand",
                "force_closure", "margin"} <= s.keys()
        assert s["kind"] in {"track", "place", "lift", "move"}
        assert len(s["q"]) == 16 and len(s["object_pose"]["quat"]) == 4
        assert all(v is None or len(v) == 3 for v in s["contacts"].values())
        assert all(v is None or len(v) == 3 for v in s["forces_hand"].values())


def test_records_are_immutable():
    plan = _plan()
    with pytest.raises(AttributeError):
        plan.hand = "allegro"
    with pytest.raises(ValueError):
        plan.steps[0].q[0] = 1.0
    with pytest.raises(TypeError):
        plan.steps[0].contacts["thumb"] = None
    with pytest.raises(TypeError):
        plan.object["pose"]["pos"] = [0, 0, 0]
    exported = plan.to_json()
    exported["object"]["mass"] = 1.0  # the JSON is a copy
    assert plan.object["mass"] == 0.02
    with pytest.raises(TypeError):
        hash(plan)


def test_make_summary_counts_from_the_steps():
    plan = _plan()
    s = plan.summary
    assert s.gaiting_steps == 3 and s.regrasps == 1
    assert s.amplitude_reached == 0.5 and s.amplitude_requested == pytest.approx(math.pi / 2)
    assert not s.completed
    last = dataclasses.replace(plan.steps[0], amplitude=math.pi / 2 - 0.01)  # within a step
    done = make_summary(plan.task, [last], [], 0, 0.1)
    assert done.completed and done.failure is None


def test_translation_task_and_summary_table_units():
    task = Task((Translate([0, 0, 2.0], 0.03),), step=0.001)
    assert task.kind == "translate" and task.unit == "m" and task.amplitude == 0.03
    plan = _plan()
    table = plan.summary_table()
    assert "requested 90.0 deg" in table and "reached 28.6 deg" in table
    assert "index" in table and "joint 2" in table and "22.9 deg" in table
    assert "no feasible regrasp" in table
    # phases: track x5, place, lift, move, track x2
    assert plan.phases() == [(0, 5), (5, 6), (6, 7), (7, 8), (8, 10)]
    rows = table.splitlines()[-5:]
    assert [r.split()[1] for r in rows] == ["track", "place", "lift", "move", "track"]
    translated = Plan(plan.hand, plan.object, plan.gravity, task, Summary(
        0.03, 0.012, 0, 0, (Limit("thumb", 1, 0.012),), 0.5, False, "limit"), plan.steps)
    assert "requested 30.0 mm" in translated.summary_table()
    assert "12.0 mm" in translated.summary_table()


@pytest.mark.parametrize(
    "make",
    [
        lambda: Rotate([0, 0, 0], [0, 0, 0], 1.0),
        lambda: Rotate([0, 0, 1], [0, 0], 1.0),
        lambda: Translate([0, 0, 1], math.nan),
        lambda: Task((), 0.1),
        lambda: Task((Rotate([0, 0, 1], [0, 0, 0], 1.0), Translate([1, 0, 0], 0.01)), 0.1),
        lambda: Task((Translate([1, 0, 0], 0.01),), step=0.0),
        lambda: Step("jump", 0, [0, 0, 0], [1, 0, 0, 0], np.zeros(16), {}, {}, True, 0.0),
        lambda: Step("track", 0, [0, 0, 0], [1, 0, 0, 0], np.zeros(12), {}, {}, True, 0.0),
        lambda: Step("track", "far", [0, 0, 0], [1, 0, 0, 0], np.zeros(16), {}, {}, True, 0.0),
        lambda: Step("track", 0, [0, 0, 0], [1, 0, 0, 0], np.zeros(16), [1, 2], {}, True, 0.0),
        lambda: Summary(1.0, 0.5, 1.5, 0, (), 0.1, False),
        lambda: Plan.from_json({"hand": "lms"}),
        lambda: Plan.from_json({**_plan().to_json(), "task": {"moves": [{"kind": "spin"}],
                                                              "step": 1}}),
    ],
)
def test_bad_input_raises_a_one_line_parameter_error(make):
    with pytest.raises(ParameterError) as e:
        make()
    assert isinstance(e.value, JaxgraspError) and "\n" not in str(e.value)


@pytest.mark.parametrize("field, value", [("max_retreats", -1), ("window", 0), ("attempts", 0),
                                          ("regrasp_runs", 1.5), ("lift_height", math.nan),
                                          ("reach_weight", -1.0)])
def test_planner_config_rejects_out_of_range_values(field, value):
    with pytest.raises(ParameterError, match=field) as e:
        PlannerConfig(**{field: value})
    assert "\n" not in str(e.value)


def test_plan_command_reassigns_fingers_unless_they_are_given():
    config = lambda *argv: commands.planner_config(  # noqa: E731
        cli.build_parser().parse_args(["plan", *argv]))
    assert config().reassign and not config("--fingers", "th,mf,rf").reassign
    assert config("--fingers", "th,mf,rf", "--reassign").reassign
    assert not config("--no-reassign").reassign


def test_plan_command_max_retreats_reaches_the_planner_and_is_checked_first(capsys):
    parse = lambda *argv: cli.build_parser().parse_args(["plan", *argv])
    assert commands.planner_config(parse()).max_retreats == PlannerConfig().max_retreats
    config = commands.planner_config(parse("--max-retreats", "2", "--no-lookahead",
                                           "--attempts", "3"))
    assert config.max_retreats == 2 and not config.lookahead and config.attempts == 3
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:  # rejected before any hand is loaded: a missing hand file is never opened
        assert cli.main(["plan", "--hand", "/nonexistent.xml", "--max-retreats", "-1"]) == 2
    finally:
        for s, handler in handlers.items():
            signal.signal(s, handler)
    err = capsys.readouterr().err.strip()
    assert err.startswith("jaxgrasp: error:") and "max_retreats" in err and "\n" not in err


def test_load_rejects_a_missing_file_or_one_that_is_not_json(tmp_path):
    path = tmp_path / "plan.json"
    with pytest.raises(ParameterError, match="cannot read plan"):
        Plan.load(path)
    path.write_text("{not json")
    with pytest.raises(ParameterError, match="not a JSON file"):
        Plan.load(path)
