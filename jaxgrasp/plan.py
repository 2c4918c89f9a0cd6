"""Plan records: what the planner (track → regrasp → finger gaiting) returns, and its JSON.

These are host-side results, not jit pytrees: frozen dataclasses of read-only float64 NumPy
arrays and Python values. Every array is stored as float64 (JSON's number type, and exact for
float32 input), so `Plan.from_json(plan.to_json()) == plan` holds bit for bit. Non-finite
floats are written as `null` and read back as NaN; equality treats NaN as equal to NaN.

Units are SI, angles in radians, quaternions (w, x, y, z). The JSON layout::

    {"hand", "object": {"kind", "pose": {"pos", "quat"}, "mass", "mu", sizes...}, "gravity",
     "task": {"kind", "unit", "step", "amplitude", "moves": [...]},
     "summary": {"amplitude_requested", "amplitude_reached", "regrasps", "gaiting_steps",
                 "limits": [{"finger", "joint", "amplitude", "reason"}], "planning_time_s",
                 "completed", "failure"},
     "steps": [{"kind", "amplitude", "object_pose": {"pos", "quat"}, "q", "contacts",
                "forces_hand", "force_closure", "margin", "finger", "note"}],
     "versions"}
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import MappingProxyType

import numpy as np

from jaxgrasp.errors import ParameterError

#: Step kinds: the object follows the fingers ("track"); a finger is put on a new contact
#: ("place"), taken off the object ("lift") or moved through the air ("move") while gaiting.
STEP_KINDS = ("track", "place", "lift", "move")
#: Task units: radians for rotations, metres for translations.
UNITS = {"rotate": "rad", "translate": "m"}


def _vector(value, size: int, name: str) -> np.ndarray:
    """A read-only float64 copy of `value`, checked to have shape (size,)."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ParameterError(f"{name} must be {size} numbers, got {value!r}") from e
    if arr.shape != (size,):
        raise ParameterError(f"{name} must have shape ({size},), got {arr.shape}")
    arr.flags.writeable = False
    return arr


def _points(mapping: Mapping, name: str) -> Mapping:
    """A read-only map finger -> read-only (3,) array, or None when the finger does not touch."""
    if not isinstance(mapping, Mapping):
        raise ParameterError(f"{name} must map finger names to points, got {mapping!r}")
    return MappingProxyType({
        str(k): None if v is None else _vector(v, 3, f"{name}[{k!r}]")
        for k, v in mapping.items()
    })


def _real(x, name: str) -> float:
    """`x` as a float (NaN and inf allowed)."""
    try:
        return float(x)
    except (TypeError, ValueError) as e:
        raise ParameterError(f"{name} must be a number, got {x!r}") from e


def _count(x, name: str) -> int:
    """`x` as a non-negative int (integral floats such as 3.0 accepted)."""
    value = _real(x, name)
    if isinstance(x, bool) or not value.is_integer() or value < 0:
        raise ParameterError(f"{name} must be a non-negative integer, got {x!r}")
    return int(value)


def _number(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _float(x) -> float:
    """A JSON number back to a float (`null` is NaN)."""
    return math.nan if x is None else float(x)


def _list(arr: np.ndarray) -> list:
    return [_number(v) for v in arr]


def _same(a, b) -> bool:
    """Structural equality with NaN == NaN and arrays compared by value."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        if a is None or b is None:
            return False
        a, b = np.asarray(a), np.asarray(b)
        return a.shape == b.shape and bool(np.array_equal(a, b, equal_nan=True))
    if dataclasses.is_dataclass(a):
        return type(a) is type(b) and all(
            _same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a)
        )
    if isinstance(a, Mapping):
        return isinstance(b, Mapping) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return (
            isinstance(b, list | tuple)
            and len(a) == len(b)
            and all(_same(x, y) for x, y in zip(a, b, strict=True))
        )
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


class _Record:
    """Value equality for the frozen record dataclasses below (arrays compared by value)."""

    def __eq__(self, other):
        return _same(self, other)

    __hash__ = None


def _require(d: Mapping, key: str, where: str):
    try:
        return d[key]
    except (KeyError, TypeError) as e:
        raise ParameterError(f"plan JSON: {where} lacks {key!r}") from e


# --------------------------------------------------------------------------------------------
# Task
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class Rotate(_Record):
    """Rotate the object by `angle` (rad) about the line through `point` along `axis`.

    axis: Shape (3,), hand frame, any non-zero length. point: Shape (3,), hand frame (m).
    """

    axis: np.ndarray
    point: np.ndarray
    angle: float

    kind = "rotate"

    def __post_init__(self):
        axis = _vector(self.axis, 3, "rotation axis")
        if not np.all(np.isfinite(axis)) or not np.any(axis):
            raise ParameterError(f"rotation axis must be finite and non-zero, got {axis}")
        object.__setattr__(self, "axis", axis)
        object.__setattr__(self, "point", _vector(self.point, 3, "rotation point"))
        object.__setattr__(self, "angle", _finite(self.angle, "rotation angle"))

    @property
    def amplitude(self) -> float:
        """|angle| (rad)."""
        return abs(self.angle)

    def to_json(self) -> dict:
        return {"kind": self.kind, "axis": _list(self.axis), "point": _list(self.point),
                "angle": self.angle}


@dataclasses.dataclass(frozen=True, eq=False)
class Translate(_Record):
    """Translate the object by `distance` (m) along `direction` (hand frame, non-zero).

    direction: Shape (3,).
    """

    direction: np.ndarray
    distance: float

    kind = "translate"

    def __post_init__(self):
        d = _vector(self.direction, 3, "translation direction")
        if not np.all(np.isfinite(d)) or not np.any(d):
            raise ParameterError(f"translation direction must be finite and non-zero, got {d}")
        object.__setattr__(self, "direction", d)
        object.__setattr__(self, "distance", _finite(self.distance, "translation distance"))

    @property
    def amplitude(self) -> float:
        """|distance| (m)."""
        return abs(self.distance)

    def to_json(self) -> dict:
        return {"kind": self.kind, "direction": _list(self.direction), "distance": self.distance}


def _finite(x, name: str) -> float:
    try:
        x = float(x)
    except (TypeError, ValueError) as e:
        raise ParameterError(f"{name} must be a number, got {x!r}") from e
    if not math.isfinite(x):
        raise ParameterError(f"{name} must be finite, got {x}")
    return x


def _move_from_json(d: Mapping):
    kind = _require(d, "kind", "a task move")
    if kind == "rotate":
        return Rotate(_require(d, "axis", "a rotation"), _require(d, "point", "a rotation"),
                      _require(d, "angle", "a rotation"))
    if kind == "translate":
        return Translate(_require(d, "direction", "a translation"),
                         _require(d, "distance", "a translation"))
    raise ParameterError(f"plan JSON: unknown task move kind {kind!r} (rotate or translate)")


@dataclasses.dataclass(frozen=True, eq=False)
class Task(_Record):
    """A manipulation task: moves of one kind done in order, in increments of `step`.

    All moves are rotations (step in rad) or all are translations (step in m), so a task's
    amplitude (the sum of the moves' amplitudes) has one unit.
    """

    moves: tuple
    step: float

    def __post_init__(self):
        moves = tuple(self.moves)
        if not moves or not all(isinstance(m, Rotate | Translate) for m in moves):
            raise ParameterError("a task needs at least one move, each a Rotate or a Translate")
        if len({m.kind for m in moves}) > 1:
            raise ParameterError("a task mixes rotations and translations; plan them separately")
        step = _finite(self.step, "task step")
        if step <= 0:
            raise ParameterError(f"task step must be positive, got {step}")
        object.__setattr__(self, "moves", moves)
        object.__setattr__(self, "step", step)

    @property
    def kind(self) -> str:
        """The moves' kind: "rotate" or "translate"."""
        return self.moves[0].kind

    @property
    def unit(self) -> str:
        """The amplitude unit: "rad" or "m"."""
        return UNITS[self.kind]

    @property
    def amplitude(self) -> float:
        """The total amplitude requested (rad or m)."""
        return sum(m.amplitude for m in self.moves)

    def to_json(self) -> dict:
        return {"kind": self.kind, "unit": self.unit, "step": self.step,
                "amplitude": self.amplitude, "moves": [m.to_json() for m in self.moves]}

    @classmethod
    def from_json(cls, d: Mapping) -> Task:
        moves = _require(d, "moves", "the task")
        return cls(tuple(_move_from_json(m) for m in moves), _require(d, "step", "the task"))


# --------------------------------------------------------------------------------------------
# Steps, limits, summary, plan
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class Step(_Record):
    """One configuration of the plan: object pose, hand joints, contacts and forces.

    kind: one of `STEP_KINDS`.
    amplitude: the task amplitude reached at this step (rad or m, as the task).
    object_pos: Shape (3,), hand frame (m). object_quat: Shape (4,), (w, x, y, z).
    q: Shape (16,), the whole hand, finger-major (`hand.finger_names`, joints base to tip).
    contacts: finger name -> Shape (3,) contact point in the object frame, or None.
    forces_hand: finger name -> Shape (3,) force of the finger on the object (hand frame, N),
      or None.
    force_closure: whether the grasp of this step is force closure.
    margin: the closure margin (NaN when not computed).
    finger: the finger that moves in a gaiting step (None while tracking).
    note: free text (e.g. "first grasp", "limit: index joint 2").
    """

    kind: str
    amplitude: float
    object_pos: np.ndarray
    object_quat: np.ndarray
    q: np.ndarray
    contacts: dict
    forces_hand: dict
    force_closure: bool
    margin: float
    finger: str | None = None
    note: str = ""

    def __post_init__(self):
        if self.kind not in STEP_KINDS:
            raise ParameterError(f"step kind must be one of {STEP_KINDS}, got {self.kind!r}")
        set_ = lambda name, value: object.__setattr__(self, name, value)
        set_("amplitude", _real(self.amplitude, "step amplitude"))
        set_("object_pos", _vector(self.object_pos, 3, "step object_pos"))
        set_("object_quat", _vector(self.object_quat, 4, "step object_quat"))
        set_("q", _vector(self.q, 16, "step q"))
        set_("contacts", _points(self.contacts, "step contacts"))
        set_("forces_hand", _points(self.forces_hand, "step forces_hand"))
        set_("force_closure", bool(self.force_closure))
        set_("margin", _real(self.margin, "step margin"))
        set_("finger", None if self.finger is None else str(self.finger))
        set_("note", str(self.note))

    @property
    def touching(self) -> tuple[str, ...]:
        """The fingers in contact with the object, in `contacts` order."""
        return tuple(k for k, v in self.contacts.items() if v is not None)

    def to_json(self) -> dict:
        points = lambda m: {k: None if v is None else _list(v) for k, v in m.items()}
        return {
            "kind": self.kind,
            "amplitude": _number(self.amplitude),
            "object_pose": {"pos": _list(self.object_pos), "quat": _list(self.object_quat)},
            "q": _list(self.q),
            "contacts": points(self.contacts),
            "forces_hand": points(self.forces_hand),
            "force_closure": self.force_closure,
            "margin": _number(self.margin),
            "finger": self.finger,
            "note": self.note,
        }

    @classmethod
    def from_json(cls, d: Mapping) -> Step:
        pose = _require(d, "object_pose", "a step")
        return cls(
            kind=_require(d, "kind", "a step"),
            amplitude=_float(_require(d, "amplitude", "a step")),
            object_pos=_require(pose, "pos", "a step's object_pose"),
            object_quat=_require(pose, "quat", "a step's object_pose"),
            q=_require(d, "q", "a step"),
            contacts=_require(d, "contacts", "a step"),
            forces_hand=_require(d, "forces_hand", "a step"),
            force_closure=_require(d, "force_closure", "a step"),
            margin=_float(_require(d, "margin", "a step")),
            finger=d.get("finger"),
            note=d.get("note", ""),
        )


@dataclasses.dataclass(frozen=True, eq=False)
class Limit(_Record):
    """Why tracking stopped: `finger` hit `reason` at task `amplitude` (rad or m).

    joint: the joint's index in the finger (0 = base) or its name; None when no joint is at
    fault (a collision). reason: e.g. "joint_limit", "collision", "ik", "force_closure".
    """

    finger: str
    joint: int | str | None
    amplitude: float
    reason: str = "joint_limit"

    def __post_init__(self):
        object.__setattr__(self, "finger", str(self.finger))
        object.__setattr__(self, "amplitude", _real(self.amplitude, "limit amplitude"))
        object.__setattr__(self, "reason", str(self.reason))
        if isinstance(self.joint, np.integer):
            object.__setattr__(self, "joint", int(self.joint))

    def to_json(self) -> dict:
        return {"finger": self.finger, "joint": self.joint, "amplitude": _number(self.amplitude),
                "reason": self.reason}

    @classmethod
    def from_json(cls, d: Mapping) -> Limit:
        return cls(_require(d, "finger", "a limit"), _require(d, "joint", "a limit"),
                   _float(_require(d, "amplitude", "a limit")), d.get("reason", "joint_limit"))


@dataclasses.dataclass(frozen=True, eq=False)
class Summary(_Record):
    """The outcome of a plan (amplitudes in the task's unit, rad or m).

    regrasps: grasps synthesised after a limit. gaiting_steps: steps that are not tracking.
    completed: the requested amplitude was reached. failure: why not, else None.
    attempts: the plans made from the start (`PlannerConfig.attempts`, then one per other
    finger assignment with `PlannerConfig.reassign`), this one the first that completed or
    the furthest; `planning_time_s` is theirs in all. fingers: the names of the fingers at
    (P1, P2, P3) of this plan's first grasp (empty in plans saved before session 27).
    """

    amplitude_requested: float
    amplitude_reached: float
    regrasps: int
    gaiting_steps: int
    limits: tuple
    planning_time_s: float
    completed: bool
    failure: str | None = None
    attempts: int = 1
    fingers: tuple = ()

    def __post_init__(self):
        set_ = lambda name, value: object.__setattr__(self, name, value)
        set_("amplitude_requested", _real(self.amplitude_requested, "amplitude_requested"))
        set_("amplitude_reached", _real(self.amplitude_reached, "amplitude_reached"))
        set_("regrasps", _count(self.regrasps, "regrasps"))
        set_("gaiting_steps", _count(self.gaiting_steps, "gaiting_steps"))
        set_("limits", tuple(self.limits))
        set_("planning_time_s", _real(self.planning_time_s, "planning_time_s"))
        set_("completed", bool(self.completed))
        set_("failure", None if self.failure is None else str(self.failure))
        set_("attempts", _count(self.attempts, "attempts"))
        set_("fingers", tuple(str(f) for f in self.fingers))

    def to_json(self) -> dict:
        return {
            "amplitude_requested": _number(self.amplitude_requested),
            "amplitude_reached": _number(self.amplitude_reached),
            "regrasps": self.regrasps,
            "gaiting_steps": self.gaiting_steps,
            "limits": [lim.to_json() for lim in self.limits],
            "planning_time_s": _number(self.planning_time_s),
            "completed": self.completed,
            "failure": self.failure,
            "attempts": self.attempts,
            "fingers": list(self.fingers),
        }

    @classmethod
    def from_json(cls, d: Mapping) -> Summary:
        get = lambda key: _require(d, key, "the summary")
        return cls(
            amplitude_requested=_float(get("amplitude_requested")),
            amplitude_reached=_float(get("amplitude_reached")),
            regrasps=get("regrasps"),
            gaiting_steps=get("gaiting_steps"),
            limits=tuple(Limit.from_json(lim) for lim in get("limits")),
            planning_time_s=_float(d.get("planning_time_s")),  # NaN: untimed (timed=False)
            completed=d.get("completed", False),
            failure=d.get("failure"),
            attempts=d.get("attempts", 1),
            fingers=tuple(d.get("fingers", ())),
        )


def _frozen_json(value):
    """A read-only copy of a JSON-like dict of arrays / numbers: mappings become read-only
    views, lists tuples, arrays lists of numbers (non-finite floats as None)."""
    plain = json.loads(json.dumps(_thawed(value), default=lambda a: np.asarray(a).tolist()),
                       parse_constant=lambda _: None)

    def freeze(v):
        if isinstance(v, dict):
            return MappingProxyType({k: freeze(x) for k, x in v.items()})
        return tuple(freeze(x) for x in v) if isinstance(v, list) else v

    return freeze(plain)


def _thawed(value):
    """A mutable (plain dict / list) copy of a `_frozen_json` value."""
    if isinstance(value, Mapping):
        return {k: _thawed(v) for k, v in value.items()}
    return [_thawed(v) for v in value] if isinstance(value, list | tuple) else value


@dataclasses.dataclass(frozen=True, eq=False)
class Plan(_Record):
    """A planned manipulation: the task, its outcome and every step.

    hand: the hand's name. object: the object summary of the grasp record
      ({"kind", "pose": {"pos", "quat"}, "mass", "mu", sizes by name}); it is the object at
      the start; each step carries the object's pose. gravity: Shape (3,), hand frame.
    versions: `records.versions()` of the run.
    """

    hand: str
    object: dict
    gravity: np.ndarray
    task: Task
    summary: Summary
    steps: tuple
    versions: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if not isinstance(self.task, Task) or not isinstance(self.summary, Summary):
            raise ParameterError("a plan needs a Task and a Summary")
        if not all(isinstance(s, Step) for s in self.steps):
            raise ParameterError("plan steps must be Step records")
        object.__setattr__(self, "hand", str(self.hand))
        object.__setattr__(self, "object", _frozen_json(self.object))
        object.__setattr__(self, "gravity", _vector(self.gravity, 3, "gravity"))
        object.__setattr__(self, "steps", tuple(self.steps))
        object.__setattr__(self, "versions", _frozen_json(self.versions))

    def to_json(self, *, timed: bool = True) -> dict:
        """The plan as JSON-ready Python values (see the module docstring for the layout).

        ``timed=False`` leaves out ``summary.planning_time_s``: two runs that planned the same
        then give equal values.
        """
        summary = self.summary.to_json()
        if not timed:
            del summary["planning_time_s"]
        return {
            "hand": self.hand,
            "object": _thawed(self.object),
            "gravity": _list(self.gravity),
            "task": self.task.to_json(),
            "summary": summary,
            "steps": [s.to_json() for s in self.steps],
            "versions": _thawed(self.versions),
        }

    @classmethod
    def from_json(cls, d: Mapping) -> Plan:
        """The plan of `to_json`'s output. Raises `ParameterError` on a malformed record."""
        get = lambda key: _require(d, key, "the plan")
        return cls(
            hand=get("hand"),
            object=get("object"),
            gravity=get("gravity"),
            task=Task.from_json(get("task")),
            summary=Summary.from_json(get("summary")),
            steps=tuple(Step.from_json(s) for s in get("steps")),
            versions=d.get("versions", {}),
        )

    def save(self, path: str | os.PathLike) -> Path:
        """Write the plan as JSON, atomically. Returns the path."""
        from jaxgrasp.records import write_json

        return write_json(path, self.to_json())

    @classmethod
    def load(cls, path: str | os.PathLike) -> Plan:
        """Read a plan written by `save`."""
        try:
            with open(path) as f:
                data = json.load(f)
        except OSError as e:
            raise ParameterError(f"cannot read plan {path}: {e.strerror}") from e
        except json.JSONDecodeError as e:
            raise ParameterError(f"{path}: not a JSON file ({e.msg}, line {e.lineno})") from e
        return cls.from_json(data)

    def phases(self) -> list[tuple[int, int]]:
        """Runs of steps: each tracking phase as one run, each gaiting step alone.

        Returns `[(start, stop), ...]`, step indices `start` to `stop - 1`.
        """
        runs: list[tuple[int, int]] = []
        for i, s in enumerate(self.steps):
            if s.kind == "track" and runs and self.steps[runs[-1][0]].kind == "track":
                runs[-1] = (runs[-1][0], i + 1)
            else:
                runs.append((i, i + 1))
        return runs

    def summary_table(self) -> str:
        """A printable summary: amplitudes, regrasps, limits, time, then one row per phase."""
        s, unit = self.summary, self.task.unit
        fmt = lambda x: format_amplitude(x, unit)
        status = "completed" if s.completed else f"not completed: {s.failure or 'unknown'}"
        lines = [
            f"{self.task.kind} of a {self.object.get('kind', 'object')} with the {self.hand} "
            f"hand: {status}",
            f"  amplitude requested {fmt(s.amplitude_requested)}, reached "
            f"{fmt(s.amplitude_reached)}",
            f"  regrasps {s.regrasps}, gaiting steps {s.gaiting_steps}, "
            f"planning time {s.planning_time_s:.2f} s"
            + (f" ({s.attempts} attempts from the start)" if s.attempts > 1 else ""),
            *([f"  fingers at P1, P2, P3: {', '.join(s.fingers)}"] if s.fingers else []),
            f"  limits ({len(s.limits)}):",
        ]
        for lim in s.limits:
            joint = "-" if lim.joint is None else f"joint {lim.joint}"
            lines.append(f"    at {fmt(lim.amplitude):>10}  {lim.finger:<8} {joint:<10} "
                         f"{lim.reason}")
        lines.append(f"  {'phase':<6}{'kind':<7}{'steps':>6}  {'amplitude':<23}{'finger':<9}"
                     f"{'closure':<8}{'min margin':>10}")
        for n, (a, b) in enumerate(self.phases(), start=1):
            run = self.steps[a:b]
            span = fmt(run[0].amplitude) if b - a == 1 else (
                f"{fmt(run[0].amplitude)} -> {fmt(run[-1].amplitude)}")
            closure = "all" if all(x.force_closure for x in run) else (
                "none" if not any(x.force_closure for x in run) else "some")
            margin = min((x.margin for x in run), default=math.nan)
            lines.append(f"  {n:<6}{run[0].kind:<7}{b - a:>6}  {span:<23}"
                         f"{run[0].finger or '-':<9}{closure:<8}{margin:>10.4g}")
        return "\n".join(lines)


def format_amplitude(value: float, unit: str) -> str:
    """A task amplitude for people: degrees for radians ("rad"), millimetres for metres."""
    if unit == "rad":
        return f"{math.degrees(value):.1f} deg"
    return f"{1e3 * value:.1f} mm"


def make_summary(task: Task, steps: Sequence[Step], limits: Sequence[Limit], regrasps: int,
                 planning_time_s: float, failure: str | None = None,
                 fingers: Sequence[str] = ()) -> Summary:
    """The summary of `steps` planned for `task`: reached amplitude and counts from the steps.

    Completed means no failure and the last step's amplitude within half a step of the task's.
    """
    reached = steps[-1].amplitude if steps else 0.0
    return Summary(
        amplitude_requested=task.amplitude,
        amplitude_reached=reached,
        regrasps=regrasps,
        gaiting_steps=sum(s.kind != "track" for s in steps),
        limits=tuple(limits),
        planning_time_s=planning_time_s,
        completed=failure is None and reached >= task.amplitude - 0.5 * task.step,
        failure=failure,
        fingers=tuple(fingers),
    )
