"""What each `jaxgrasp` sub-command does (the parser lives in `cli.py`)."""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
from pathlib import Path

import numpy as np

from jaxgrasp.errors import ParameterError

_saved: list[str] = []


def saved_message() -> str:
    """What the interrupted command had saved (files are written atomically)."""
    if not _saved:
        return "nothing was saved"
    return "saved: " + ", ".join(_saved)


def note_saved(path) -> None:
    _saved.append(str(path))


def _weights(text: str):
    if "," in text:
        try:
            return [float(v) for v in text.split(",")]
        except ValueError:
            raise ParameterError(
                f"weights must be a preset name or A1,A2,A3; got {text!r}"
            ) from None
    return text


def load_hand_arg(args):
    from jaxgrasp.hand import load_hand

    return load_hand(args.model)


def build_object(args, hand):
    """The object named on the command line, at `--pose` or the hand's grasp centre."""
    from jaxgrasp import objects

    pos = quat = None
    if args.pose is not None:
        pos, quat = args.pose[:3], args.pose[3:]
    if pos is None:
        pos = np.asarray(hand.grasp_centre)
    kind = args.object
    mesh = Path(kind).suffix.lower() in {".stl", ".obj", ".ply", ".off", ".glb"}
    if mesh and (args.radius, args.height, args.size) != (None, None, None):
        raise ParameterError(f"--radius, --height and --size do not apply to a mesh ({kind})")
    kwargs = dict(mass=args.mass, mu=args.mu, pos=pos, quat=quat)
    if mesh:
        obj = objects.load_mesh_object(kind, **kwargs)
    else:
        obj = objects.make_object(kind, radius=args.radius, height=args.height, size=args.size,
                                  **kwargs)
    return objects.with_default_regions(obj, mesh=mesh, edge_margin=args.edge_margin)


def build_problem(args, hand, obj, **kw):
    from jaxgrasp.problem import make_problem

    fingers = args.fingers.split(",") if args.fingers else None
    return make_problem(hand, obj, weights=_weights(args.weights), fingers=fingers, **kw)


def hand(args) -> int:
    from jaxgrasp.hand import hand_summary

    h = load_hand_arg(args)
    summary = hand_summary(h)
    if args.json:
        print(json.dumps(summary, indent=1))
        return 0
    print(f"hand {summary['name']}: {summary['dof']} DoF, {len(summary['fingers'])} fingers")
    for f in summary["fingers"]:
        ranges = ", ".join(f"[{lo:+.2f}, {hi:+.2f}]" for lo, hi in f["range"])
        print(f"  {f['name']:<8} tip r={f['tip_radius'] * 1e3:.1f} mm  joints {ranges}")
    return 0


def evaluate(args) -> int:
    from jaxgrasp import fitness, records

    h = load_hand_arg(args)
    obj = build_object(args, h)
    problem = build_problem(args, h, obj)
    chromosome = np.asarray(args.chromosome)
    ev = fitness.evaluate(problem, chromosome[None])
    one = type(ev)(*(np.asarray(x)[0] for x in ev))
    record = records.grasp_record(h, problem, chromosome, one)
    if args.json:
        print(json.dumps(record, indent=1))
    else:
        _print_record(record)
    return 0


def _print_record(record: dict) -> None:
    status = "feasible" if record["feasible"] else "infeasible: " + ", ".join(record["reasons"])
    print(f"{record['object']['kind']} grasp by {', '.join(record['fingers'])}: {status}")
    fit = record["fitness"]
    print(f"  fitness {fit if fit is None else round(fit, 4)}  "
          f"T1 {record['t1']:.4g}  T2 {record['t2']:.4g}  T3 {record['t3']:.4g}")
    for name, c, f in zip(record["fingers"], record["contacts_object"], record["force_norms"],
                       strict=True):
        print(f"  {name:<8} contact {np.round(c, 4)}  |f| {f:.4f} N")


def _ga_config(args):
    from jaxgrasp.ga import GAConfig

    config = GAConfig.paper()
    changes = {}
    if getattr(args, "pop", None) is not None:
        pop = args.pop
        if pop < 2:
            raise ParameterError(f"--pop must be >= 2, got {pop}")
        changes.update(pop_size=pop, n_parents=max(2, pop // 2), n_elite=max(1, pop // 4))
    if getattr(args, "generations", None) is not None:
        changes["max_generations"] = args.generations
    return config.replace(**changes) if changes else config


def synth(args) -> int:
    import jax

    from jaxgrasp import records, synthesis

    if args.out and Path(args.out).is_dir():
        raise ParameterError(f"--out {args.out} is a folder; give the record's file name")
    config = _ga_config(args)
    h = load_hand_arg(args)
    obj = build_object(args, h)
    problem = build_problem(args, h, obj)
    key = jax.random.key(args.seed)
    state = synthesis.init_state(problem, key, config)
    chunk = 25
    while not bool(state.done) and int(state.generation) < config.max_generations:
        state = synthesis.advance(problem, state, config, chunk)
        progress(int(state.generation) / config.max_generations, "synth")
    progress(1.0, "synth")
    result = synthesis.finish(problem, state)
    ev = jax.tree.map(lambda x: np.asarray(x), result.evaluation)
    record = records.grasp_record(h, problem, np.asarray(result.chromosome), ev)
    generations = int(result.generations)
    record.update(
        generations=generations,
        evaluations=int(result.evaluations),
        history=records.to_json(np.asarray(result.history)[:max(generations, 1)]),
    )
    if args.out:
        records.write_json(args.out, record)
        note_saved(args.out)
    if args.json:
        print(json.dumps(record, indent=1))
    else:
        _print_record(record)
        print(f"  {generations} generations, {record['evaluations']} evaluations")
    return 0


def planner_config(args):
    """The `PlannerConfig` of `jaxgrasp plan`'s options (validated)."""
    from jaxgrasp import gaiting

    reassign = args.reassign if args.reassign is not None else not args.fingers
    config = gaiting.PlannerConfig(lookahead=args.lookahead, reassign=reassign)
    for name in ("max_retreats", "attempts"):
        if getattr(args, name) is not None:
            config = dataclasses.replace(config, **{name: getattr(args, name)})
    return config


def plan(args) -> int:
    import jax

    from jaxgrasp import gaiting

    out = Path(args.out)
    if out.exists() and not out.is_dir():  # checked before the hand and problem are built
        raise ParameterError(f"--out {out} exists and is not a folder")
    config = planner_config(args)
    h = load_hand_arg(args)
    obj = build_object(args, h)
    if args.task == "rotate":
        step = np.radians(args.step if args.step is not None else 2.0)
        point = np.asarray(args.point if args.point is not None else obj.pos, float)
        task = gaiting.rotation_task(args.axis, np.radians(args.angle), point, step)
    else:
        step = args.step if args.step is not None else 1e-3
        task = gaiting.translation_task(args.direction, args.distance, step)
    problem = build_problem(args, h, obj)
    logging.basicConfig(format="plan %(message)s", stream=sys.stderr)
    logging.getLogger(gaiting.__name__).setLevel(logging.INFO)
    result = gaiting.plan(h, problem, task, jax.random.key(args.seed), config)
    result.save(out / "plan.json")
    note_saved(out / "plan.json")
    if not args.no_figures:
        from jaxgrasp import viz

        viz.plot_plan(result, h, obj, out / "plan.png")
        note_saved(out / "plan.png")
        viz.animate_plan(result, h, obj, out / "plan.gif")
        note_saved(out / "plan.gif")
    if args.json:
        print(json.dumps(result.to_json()["summary"], indent=1))
    else:
        print(result.summary_table())
        print(f"wrote {', '.join(_saved)}")
    return 0 if result.summary.completed else 1


def sweep(args) -> int:
    from jaxgrasp import sweep as sweep_module

    return sweep_module.run_cli(args)


def progress(fraction: float, label: str) -> None:
    """A one-line progress bar on stderr."""
    width = 30
    done = int(round(width * min(max(fraction, 0.0), 1.0)))
    sys.stderr.write(f"\r{label} [{'#' * done}{'.' * (width - done)}] {100 * fraction:5.1f}%")
    if fraction >= 1:
        sys.stderr.write("\n")
    sys.stderr.flush()
