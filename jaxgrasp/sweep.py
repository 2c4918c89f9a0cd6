"""Parameter sweeps that run in batched chunks, save as they go and resume after a crash.

A sweep is a list of *points* (parameter dicts): the cartesian product of a grid's lists
(``{"mu": [0.3, 0.5], "radius": [0.02, 0.03]}``, the last name varying fastest) or an
explicit list. Point ``i`` has ``point_id = i`` and its own key
``fold_in(base_key, point_id)``, so its randomness does not depend on the chunking (its floats
may still move by an ulp under another chunk size, where XLA vectorises differently; a resumed
sweep keeps its chunk size and is bit-for-bit the uninterrupted one).

Points are run ``chunk_size`` at a time by one call of ``run_points(params, keys)``: ``params``
maps each parameter name to the chunk's values stacked into a numpy array (leading axis
``chunk_size``), ``keys`` is the chunk's typed keys (``chunk_size``,), and it returns a dict
of result arrays with the same leading axis, so ``run_points`` can be one vmapped or
sharded (``jaxgrasp.sharding``) computation. A short last chunk is padded by repeating its
last point (the padding is dropped), so every chunk has the same shapes: one compilation.

*Static* parameters (``static=("pop_size",)``) change array shapes or the compiled program
(the GA's population size, its ``GAConfig``): they cannot be stacked. Points are grouped by
their static values, a chunk never mixes two groups, and ``params[name]`` of a static name is
the group's plain Python value; each group compiles once.

On disk (``out_dir``): ``sweep.json`` (the configuration and the versions of jax, jaxlib,
mujoco and jaxgrasp), one ``chunk_NNNNN.npz`` per finished chunk (``point_id`` and the
results), and ``results.csv`` at the end. Every file is written atomically (a temporary file
in the same folder, fsync, ``os.replace``): a crash or a signal leaves a file whole or absent.
Run the same sweep again on the same folder and it loads the finished chunks and runs only the
others; a folder written by a different configuration is refused (``ParameterError``).
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import json
import os
import re
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jaxgrasp import backend
from jaxgrasp.errors import ParameterError
from jaxgrasp.records import atomic_write
from jaxgrasp.sharding import sharded_map

RunPoints = Callable[[dict[str, Any], jax.Array], Mapping[str, Any]]
"""``run_points(params, keys (C,)) -> {name: array (C, ...)}`` for a chunk of C points."""

CONFIG_FILE = "sweep.json"
RESULTS_FILE = "results.csv"
_CHUNK_PATTERN = "chunk_{:05d}.npz"


def grid_points(grid: Mapping[str, Sequence] | Sequence[Mapping[str, Any]]) -> list[dict]:
    """The points of a grid in ``point_id`` order.

    A dict of lists gives their cartesian product (names in the dict's order, the last
    varying fastest); a list of dicts is taken as is (every point must name the same keys).
    """
    if isinstance(grid, Mapping):
        if not grid:
            raise ParameterError("sweep grid is empty")
        for name, values in grid.items():
            if isinstance(values, str | bytes) or not isinstance(values, Sequence) or not values:
                raise ParameterError(f"sweep grid entry {name!r} must be a non-empty list")
        names = list(grid)
        products = itertools.product(*grid.values())
        return [dict(zip(names, values, strict=True)) for values in products]
    points = [dict(p) for p in grid]
    if not points:
        raise ParameterError("sweep has no points")
    names = set(points[0])
    for i, point in enumerate(points):
        if set(point) != names:
            raise ParameterError(
                f"sweep point {i} has keys {sorted(point)}, expected {sorted(names)}")
    return points


def plan_chunks(
    points: Sequence[Mapping], chunk_size: int, static: Sequence[str] = ()
) -> list[np.ndarray]:
    """The point ids of each chunk: groups of equal static values (in order of first
    appearance), each cut into runs of ``chunk_size`` consecutive points."""
    if chunk_size < 1:
        raise ParameterError(f"chunk_size must be >= 1, got {chunk_size}")
    groups: dict[str, list[int]] = {}
    for i, point in enumerate(points):
        groups.setdefault(json.dumps([point[name] for name in static]), []).append(i)
    return [
        np.asarray(ids[start : start + chunk_size], dtype=np.int64)
        for ids in groups.values()
        for start in range(0, len(ids), chunk_size)
    ]


def point_keys(base_key: jax.Array, point_ids: np.ndarray) -> jax.Array:
    """``fold_in(base_key, point_id)`` for each id. Shape: (C,) typed keys."""
    return jax.vmap(jax.random.fold_in, in_axes=(None, 0))(base_key, np.asarray(point_ids))


def _typed_key(base_key: int | jax.Array) -> jax.Array:
    if isinstance(base_key, int):
        return jax.random.key(base_key)
    if jax.dtypes.issubdtype(base_key.dtype, jax.dtypes.prng_key):
        return base_key
    return jax.random.wrap_key_data(base_key)


def _padded(ids: np.ndarray, chunk_size: int) -> np.ndarray:
    """``ids`` padded to ``chunk_size`` by repeating the last one."""
    return ids[np.minimum(np.arange(chunk_size), len(ids) - 1)]


def _stack(points: Sequence[Mapping], ids: np.ndarray, static: Sequence[str]) -> dict:
    """The parameters of points ``ids``: stacked arrays, or the shared value of a static name."""
    params = {}
    for name in points[0]:
        if name in static:
            params[name] = points[ids[0]][name]
            continue
        try:
            params[name] = np.asarray([points[i][name] for i in ids])
        except ValueError as e:
            raise ParameterError(
                f"sweep parameter {name!r} does not stack into an array ({e})") from None
        if params[name].dtype.kind not in "biuf":
            raise ParameterError(
                f"sweep parameter {name!r} is not numeric ({params[name].dtype}); declare it static"
            )
    return params


def _canonical(value):
    """``value`` as its JSON round trip (tuples as lists, numpy as Python), to compare."""
    to_python = lambda x: x.tolist() if isinstance(x, np.ndarray | np.generic) else str(x)
    return json.loads(json.dumps(value, default=to_python))


def _stale_temporaries(out_dir: Path) -> list[Path]:
    """The temporaries of this folder's sweep files (``atomic_write``'s ``.NAME.*.tmp``) that
    a process killed mid-write left; no other file."""
    chunk = re.escape(_CHUNK_PATTERN.format(0)).replace("00000", r"\d{5,}")
    files = "|".join([re.escape(CONFIG_FILE), re.escape(RESULTS_FILE), chunk])
    names = re.compile(rf"\.({files})\..*\.tmp")
    return [path for path in out_dir.glob(".*.tmp") if names.fullmatch(path.name)]


def _open_folder(out_dir: Path, config: dict) -> None:
    """Create ``sweep.json``, or check that the folder's one matches ``config``."""
    from jaxgrasp.records import versions

    path = out_dir / CONFIG_FILE
    if path.exists():
        saved = json.loads(path.read_text())
        if saved.get("config") != config:
            changed = sorted(
                k for k in set(config) | set(saved.get("config", {}))
                if saved.get("config", {}).get(k) != config.get(k)
            )
            raise ParameterError(
                f"{out_dir} holds a sweep with a different configuration "
                f"({', '.join(changed)} differ); use another folder"
            )
        if saved.get("versions", {}) != versions():
            print(f"sweep: resuming {out_dir} with other versions than it was started with",
                  file=sys.stderr)
        return
    record = {"config": config, "versions": versions(), "started": time.time()}
    atomic_write(path, lambda f: json.dump(record, f, indent=1), mode="w")


def _load_chunk(path: Path, ids: np.ndarray) -> dict[str, np.ndarray]:
    with np.load(path) as data:
        chunk = {name: data[name] for name in data.files}
    if not np.array_equal(chunk.get("point_id"), ids):
        raise ParameterError(
            f"{path} does not hold the points this sweep expects; use another folder")
    return chunk


def _save_chunk(path: Path, chunk: dict[str, np.ndarray]) -> None:
    atomic_write(path, lambda f: np.savez(f, **chunk), mode="wb")


def _run_chunk(run_points: RunPoints, points, ids, chunk_size, static, key) -> dict:
    padded = _padded(ids, chunk_size)
    out = run_points(_stack(points, padded, static), point_keys(key, padded))
    chunk = {"point_id": ids}
    for name, value in out.items():
        value = np.asarray(value)
        if value.shape[:1] != (chunk_size,):
            raise ParameterError(
                f"run_points result {name!r} has shape {value.shape}, expected ({chunk_size}, ...)"
            )
        if name == "point_id" or name in points[0]:
            raise ParameterError(f"run_points result {name!r} clashes with a parameter name")
        chunk[name] = value[: len(ids)]
    return chunk


def _table(points, chunks: list[dict]) -> dict[str, np.ndarray]:
    merged = {name: np.concatenate([c[name] for c in chunks]) for name in chunks[0]}
    order = np.argsort(merged["point_id"], kind="stable")
    table = {"point_id": merged.pop("point_id")[order]}
    for name in points[0]:
        table[name] = _parameter_column([p[name] for p in points])
    table.update({name: value[order] for name, value in merged.items()})
    return table


def _parameter_column(values: list) -> np.ndarray:
    """A parameter's values as one column; values of different shapes or kinds (a preset name
    beside a weight vector, None beside numbers) as their JSON texts."""
    try:
        column = np.asarray(values)
    except ValueError:  # ragged
        column = None
    if column is None or column.dtype == object:
        return np.asarray([json.dumps(np.asarray(v, dtype=object).tolist()) for v in values])
    return column


def _csv_columns(table: dict[str, np.ndarray]):
    for name, column in table.items():
        if column.ndim == 1:
            yield name, column
            continue
        flat = column.reshape(len(column), -1)
        for j, index in enumerate(np.ndindex(column.shape[1:])):
            yield f"{name}[{','.join(map(str, index))}]", flat[:, j]


def write_csv(path: str | os.PathLike, table: dict[str, np.ndarray]) -> Path:
    """Write a results table as CSV, atomically; an (N, k, ...) column becomes ``name[i,...]``
    columns. Floats are written with ``repr`` (they read back bit for bit)."""
    path = Path(path)
    names, columns = zip(*_csv_columns(table), strict=True)

    def write(f):
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(names)
        for row in zip(*columns, strict=True):
            writer.writerow([v.item() if isinstance(v, np.generic) else v for v in row])

    atomic_write(path, write, mode="w")
    return path


def sweep(
    grid: Mapping[str, Sequence] | Sequence[Mapping[str, Any]],
    run_points: RunPoints,
    out_dir: str | os.PathLike,
    *,
    chunk_size: int,
    base_key: int | jax.Array = 0,
    static: Sequence[str] = (),
    progress: bool = True,
    metadata: Mapping[str, Any] | None = None,
) -> dict[str, np.ndarray]:
    """Run every point of ``grid`` in chunks, saving each chunk; resume a folder's sweep.

    Args:
      grid: a dict of lists (cartesian product) or a list of point dicts (see ``grid_points``).
      run_points: ``(params, keys (C,)) -> {name: (C, ...)}`` for a chunk of C = chunk_size.
      out_dir: the sweep's folder (created; a second run on it resumes).
      chunk_size: points per ``run_points`` call.
      base_key: an int seed or a key; point ``i`` gets ``fold_in(base_key, i)``.
      static: parameter names that must not be stacked (shapes, compiled settings).
      progress: draw a progress bar on stderr.
      metadata: JSON-able facts that determine the results (what ``run_points`` computes):
        saved in ``sweep.json`` and compared on resume.

    Returns the table ``{"point_id": (P,), <parameter>: (P, ...), <result>: (P, ...)}``, rows
    ordered by point_id, also written to ``results.csv``. Raises ``ParameterError`` if
    ``out_dir`` holds a sweep of another configuration.
    """
    points = grid_points(grid)
    static = tuple(static)
    unknown = [name for name in static if name not in points[0]]
    if unknown:
        raise ParameterError(f"static names {unknown} are not sweep parameters")
    _stack(points, np.arange(len(points)), static)  # every point stacks: fail before any work
    key = _typed_key(base_key)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    config = _canonical({
        "grid": grid,
        "n_points": len(points),
        "chunk_size": chunk_size,
        "static": list(static),
        "base_key": np.asarray(jax.random.key_data(key)),
        "key_impl": str(jax.random.key_impl(key)),
        "metadata": metadata,
    })
    _open_folder(out_dir, config)
    for stale in _stale_temporaries(out_dir):
        stale.unlink(missing_ok=True)

    plan = plan_chunks(points, chunk_size, static)
    paths = [out_dir / _CHUNK_PATTERN.format(i) for i in range(len(plan))]
    chunks = [_load_chunk(path, ids) if path.exists() else None
              for path, ids in zip(paths, plan, strict=True)]
    done = sum(len(ids) for ids, c in zip(plan, chunks, strict=True) if c is not None)
    bar = _Progress(len(points), done, enabled=progress)
    try:
        for i, ids in enumerate(plan):
            if chunks[i] is None:
                chunks[i] = _run_chunk(run_points, points, ids, chunk_size, static, key)
                _save_chunk(paths[i], chunks[i])
                done += len(ids)
                bar.update(done)
    except BaseException:
        bar.close()
        saved = sum(c is not None for c in chunks)
        print(f"sweep: stopped; {done}/{len(points)} points saved in {out_dir} "
              f"({saved}/{len(plan)} chunk files); run it again to resume", file=sys.stderr)
        raise
    bar.close()
    table = _table(points, chunks)
    write_csv(out_dir / RESULTS_FILE, table)
    return table


class _Progress:
    """``sweep [#####.....] 40/100 points, 12 s, ~18 s left`` on stderr."""

    def __init__(self, total: int, done: int, enabled: bool, width: int = 30):
        self.total, self.start_done, self.width, self.enabled = total, done, width, enabled
        self.start = time.monotonic()
        self.update(done)

    def update(self, done: int) -> None:
        if not self.enabled:
            return
        filled = self.width * done // self.total
        elapsed = time.monotonic() - self.start
        rate = (done - self.start_done) / elapsed if elapsed > 0 else 0.0
        left = (self.total - done) / rate if rate > 0 else 0.0
        eta = f", ~{left:.0f} s left" if left > 0 else ""
        sys.stderr.write(f"\rsweep [{'#' * filled}{'.' * (self.width - filled)}] "
                         f"{done}/{self.total} points, {elapsed:.0f} s{eta}  ")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")
            sys.stderr.flush()


# --- `jaxgrasp sweep CONFIG`: what a JSON config can run -----------------------------------


def load_config(path: str | os.PathLike) -> dict:
    """Read and check a sweep config: ``{"kind", "grid", "chunk_size"?, "seed"?, "out"?, ...}``."""
    try:
        config = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ParameterError(f"cannot read sweep config {path}: {e}") from None
    if not isinstance(config, dict):
        raise ParameterError(f"sweep config {path} must be a JSON object")
    kind = config.get("kind")
    if kind not in _KINDS:
        raise ParameterError(f"sweep config kind must be one of {sorted(_KINDS)}, got {kind!r}")
    if "grid" not in config:
        raise ParameterError(f"sweep config {path} has no 'grid'")
    chunk_size = config.get("chunk_size", 16)
    if not isinstance(chunk_size, int) or chunk_size < 1:
        raise ParameterError(f"sweep config chunk_size must be an integer >= 1, got {chunk_size!r}")
    if not isinstance(config.get("seed", 0), int):
        raise ParameterError(f"sweep config seed must be an integer, got {config['seed']!r}")
    return config


def run_cli(args) -> int:
    """``jaxgrasp sweep CONFIG [--out DIR]``: run (or resume) the sweep a JSON config names."""
    from jaxgrasp import commands
    from jaxgrasp.cli import Interrupted

    config = load_config(args.config)
    out = args.out or config.get("out")
    if not out:
        raise ParameterError("no output folder: pass --out or set 'out' in the sweep config")
    run_points, static = _KINDS[config["kind"]](config)
    metadata = {k: v for k, v in config.items() if k not in ("out", "grid", "chunk_size", "seed")}
    try:
        table = sweep(config["grid"], run_points, out, chunk_size=config.get("chunk_size", 16),
                      base_key=config.get("seed", 0), static=static, metadata=metadata)
    except (Interrupted, KeyboardInterrupt):
        commands.note_saved(f"the finished chunks in {out} (run the same command to resume)")
        raise
    print(f"sweep: {len(table['point_id'])} points, table in {Path(out) / RESULTS_FILE}")
    return 0


@backend.jit
def _demo_points(params: dict, keys: jax.Array) -> dict:
    def one(point, key):
        noise = jax.random.normal(key, dtype=jax.numpy.result_type(float))
        total = sum(jax.numpy.sum(jax.numpy.square(v)) for v in point.values())
        return {"value": total + 0.01 * noise, "noise": noise}

    return jax.vmap(one)(params, keys)


def _demo(config: dict) -> tuple[RunPoints, tuple[str, ...]]:
    """A stand-in: ``value = sum of squared parameters + 0.01 N(0, 1)`` (``delay_s`` per chunk)."""
    delay = float(config.get("delay_s", 0.0))

    def run_points(params, keys):
        time.sleep(delay)
        return _demo_points(params, keys)

    return run_points, ()


_OBJECT_ARGS = ("kind", "radius", "height", "size", "wall", "bottom", "mass", "mu", "pos", "quat")
_PROBLEM_ARGS = ("weights", "fingers", "gravity", "extra_wrench", "t_bounds", "alpha_range",
                 "margin", "limit_margin", "ik_tol", "f_min", "ik_iterations", "ik_restarts",
                 "bounds_samples")
_REPLICATE = "seed"  # a grid name that only tells replicates apart (keys come from point_id)


def _ga_fields() -> tuple[str, ...]:
    from jaxgrasp.ga import GAConfig

    return tuple(f.name for f in dataclasses.fields(GAConfig))


@partial(backend.jit, static_argnames="config")
def _synth_points(problems, keys: jax.Array, config) -> dict:
    """R syntheses, one per (problem, key) row, sharded over the local devices."""
    from jaxgrasp import synthesis

    def runs(batch):
        problem, run_keys = batch
        out = synthesis.synthesize_many(problem, run_keys, config, batched_problem=True)
        ev = out.evaluation
        return {"fitness": ev.fitness, "feasible": ev.feasible, "t1": ev.t1, "t2": ev.t2,
                "t3": ev.t3, "chromosome": out.chromosome, "generations": out.generations,
                "evaluations": out.evaluations, "feasible_found": out.feasible_found}

    return sharded_map(runs, (problems, keys))


def _synth(config: dict) -> tuple[RunPoints, tuple[str, ...]]:
    """GA syntheses of the grasp of one object, a point per run.

    Config: ``"hand"`` (default ``"lms"``), ``"object"`` (``make_object`` arguments and
    ``edge_margin``, default the paper's cylinder at the hand's grasp centre; the regions
    forbidden as by ``jaxgrasp synth``: `objects.with_default_regions`), ``"problem"``
    (``make_problem`` arguments), ``"ga"`` (``GAConfig`` fields); other keys are refused. A
    grid name overrides the one of these it names (``mu``, ``radius``, ``weights``,
    ``pop_size``, ``p_mutation``, ...); ``seed`` only numbers replicates. ``GAConfig``
    fields, ``kind``, ``fingers``, the problem's static fields and non-numeric names are
    static: one compiled batch per combination of their values. Each point builds its problem
    on the host (its normalisation bounds are estimated from its own key unless
    ``problem.t_bounds`` is set) and the chunk's problems are stacked into one batched
    synthesis (``synthesize_many``, sharded over the local devices).
    """
    from jaxgrasp import objects, synthesis
    from jaxgrasp import problem as problem_module
    from jaxgrasp.ga import GAConfig
    from jaxgrasp.hand import load_hand

    ga_fields = _ga_fields()
    known = {*_OBJECT_ARGS, *_PROBLEM_ARGS, *ga_fields, _REPLICATE}
    grid = config["grid"]
    names = list(grid) if isinstance(grid, Mapping) else list(grid[0]) if grid else []
    unknown = sorted(set(names) - known)
    if unknown:
        raise ParameterError(f"synth sweep: unknown grid names {unknown}; known: {sorted(known)}")
    sections = {"object": (*_OBJECT_ARGS, "edge_margin"), "problem": _PROBLEM_ARGS,
                "ga": ga_fields}
    for section, allowed in sections.items():
        if not isinstance(config.get(section, {}), dict):
            raise ParameterError(f"synth sweep: '{section}' must be a JSON object")
        extra = sorted(set(config.get(section, {})) - set(allowed))
        if extra:
            raise ParameterError(f"synth sweep: unknown '{section}' keys {extra}; known: "
                                 f"{sorted(allowed)}")
    base_ga = GAConfig(**config.get("ga", {}))
    hand = load_hand(config.get("hand", "lms"))
    points = grid_points(grid)
    numeric = lambda name: all(  # a None (the default) stacks with no number: static
        p[name] is not None and np.asarray(p[name]).dtype.kind in "biuf" for p in points)
    structural = {f.name for f in dataclasses.fields(problem_module.GraspProblem)
                  if f.metadata.get("static")}  # e.g. the IK's iterations: one batch per value
    static = tuple(n for n in names if n in ga_fields or n in ("kind", "fingers")
                   or n in structural or not numeric(n))

    def point_problem(point: dict, key: jax.Array):
        obj_args = ({"pos": np.asarray(hand.grasp_centre)} | config.get("object", {})
                    | {k: v for k, v in point.items() if k in _OBJECT_ARGS})
        edge_margin = obj_args.pop("edge_margin", None)
        obj = objects.with_default_regions(objects.make_object(**obj_args),
                                           edge_margin=edge_margin)
        prob_args = config.get("problem", {}) | {
            k: v for k, v in point.items() if k in _PROBLEM_ARGS}
        return problem_module.make_problem(hand, obj, key=key, **prob_args)

    def run_points(params, keys):
        rows = [{name: params[name] if name in static else params[name][i] for name in params}
                for i in range(len(keys))]
        bounds_keys, ga_keys = jax.vmap(jax.random.split, out_axes=1)(keys)
        problems = synthesis.stack_problems(
            [point_problem(_plain(row), k) for row, k in zip(rows, bounds_keys, strict=True)])
        ga_config = base_ga.replace(**{k: v for k, v in rows[0].items() if k in ga_fields})
        return _synth_points(problems, ga_keys, ga_config)

    return run_points, static


def _plain(row: dict) -> dict:
    """numpy values of a point as Python scalars / lists (what the builders expect)."""
    return {k: v.tolist() if isinstance(v, np.ndarray | np.generic) else v for k, v in row.items()}


_KINDS: dict[str, Callable[[dict], tuple[RunPoints, tuple[str, ...]]]] = {
    "demo": _demo,
    "synth": _synth,
}
