"""Sweeps: point order, chunk independence, static groups, resume after SIGKILL / SIGTERM.

The stand-in point function is the CLI's ``"demo"`` kind (a jitted, vmapped sum of squares
plus a per-point random draw). Every comparison of results is bit for bit: the same point
goes through the same compiled program with the same key whatever the chunking or the
interruptions (chunks are padded to one shape, keys are ``fold_in(base_key, point_id)``).
"""

from __future__ import annotations

import csv
import itertools
import json
import os
import signal
import subprocess
import sys
import time
from functools import partial
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxgrasp import cli, sweep
from jaxgrasp.errors import ParameterError

GRID = {"a": [0.0, 0.5, 1.0], "b": [[1.0, 2.0], [3.0, 4.0]], "c": [-1, 2]}
N_POINTS = 12
KILL_WAIT_S = 60.0  # how long to wait for a subprocess to write its first chunks


def _demo(params, keys):
    return sweep._demo_points(params, keys)


def _equal_tables(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted sweep of GRID in chunks of 4."""
    out = tmp_path_factory.mktemp("reference")
    return sweep.sweep(GRID, _demo, out, chunk_size=4, base_key=7, progress=False), out


def test_points_are_the_cartesian_product_last_name_fastest():
    points = sweep.grid_points(GRID)
    products = itertools.product(*GRID.values())
    expected = [dict(zip(GRID, values, strict=True)) for values in products]
    assert points == expected and len(points) == N_POINTS


def test_table_rows_follow_point_id_and_keys_fold_in(reference):
    table, _ = reference
    assert table["point_id"].tolist() == list(range(N_POINTS))
    for i, point in enumerate(sweep.grid_points(GRID)):
        assert table["a"][i] == point["a"] and table["b"][i].tolist() == point["b"]
    # An independent recomputation of point 5 alone, from its own key.
    key = jax.random.fold_in(jax.random.key(7), 5)
    noise = jax.random.normal(key, dtype=jnp.result_type(float))
    assert np.array_equal(table["noise"][5], noise)
    point = sweep.grid_points(GRID)[5]
    expected = point["a"] ** 2 + sum(v * v for v in point["b"]) + point["c"] ** 2
    np.testing.assert_allclose(table["value"][5], expected + 0.01 * noise, rtol=1e-6)


@pytest.mark.parametrize("chunk_size", [1, 5, 12, 50])
def test_results_do_not_depend_on_chunking(reference, tmp_path, chunk_size):
    table, _ = reference
    other = sweep.sweep(GRID, _demo, tmp_path, chunk_size=chunk_size, base_key=7, progress=False)
    assert _equal_tables(table, other)
    assert len(list(tmp_path.glob("chunk_*.npz"))) == -(-N_POINTS // chunk_size)


def test_csv_reads_back_bit_for_bit(reference):
    table, out = reference
    with open(out / sweep.RESULTS_FILE) as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == N_POINTS
    assert list(rows[0])[:5] == ["point_id", "a", "b[0]", "b[1]", "c"]
    assert set(list(rows[0])[5:]) == {"value", "noise"}
    value = np.asarray([float(r["value"]) for r in rows], dtype=table["value"].dtype)
    assert np.array_equal(value, table["value"])
    assert [int(r["point_id"]) for r in rows] == table["point_id"].tolist()


def test_sweep_json_records_config_and_versions(reference):
    _, out = reference
    record = json.loads((out / sweep.CONFIG_FILE).read_text())
    assert record["config"]["grid"] == GRID
    assert record["config"]["chunk_size"] == 4
    assert record["config"]["base_key"] == [0, 7]
    for name in ("jax", "jaxlib", "mujoco", "jaxgrasp"):
        assert record["versions"][name]


def test_resume_runs_only_missing_chunks(reference, tmp_path):
    table, _ = reference
    calls = []

    def failing_after_two(params, keys):
        if len(calls) == 2:
            raise RuntimeError("simulated crash")
        calls.append(params["a"].copy())
        return _demo(params, keys)

    with pytest.raises(RuntimeError, match="simulated crash"):
        sweep.sweep(GRID, failing_after_two, tmp_path, chunk_size=4, base_key=7, progress=False)
    assert sorted(p.name for p in tmp_path.glob("chunk_*.npz")) == ["chunk_00000.npz",
                                                                   "chunk_00001.npz"]
    assert not (tmp_path / sweep.RESULTS_FILE).exists()
    resumed_calls = []

    def counting(params, keys):
        resumed_calls.append(1)
        return _demo(params, keys)

    # temporaries a killed write left go, other hidden files stay
    stale = [tmp_path / ".chunk_00002.npz.x1y2.tmp", tmp_path / f".{sweep.RESULTS_FILE}.a.tmp"]
    kept = [tmp_path / ".notes.tmp", tmp_path / ".chunk_2.npz.a.tmp"]
    for path in stale + kept:
        path.write_text("x")
    resumed = sweep.sweep(GRID, counting, tmp_path, chunk_size=4, base_key=7, progress=False)
    assert len(resumed_calls) == 1  # 3 chunks, 2 already saved
    assert _equal_tables(table, resumed)
    assert not any(path.exists() for path in stale) and all(path.exists() for path in kept)


@pytest.mark.parametrize(
    "change, named",
    [
        (dict(chunk_size=3), "chunk_size"),
        (dict(base_key=8), "base_key"),
        (dict(grid={**GRID, "a": [0.0, 0.5]}), "grid"),
        (dict(metadata={"kind": "other"}), "metadata"),
    ],
)
def test_resume_refuses_another_configuration(reference, change, named):
    _, out = reference
    kwargs = dict(grid=GRID, chunk_size=4, base_key=7) | change
    grid = kwargs.pop("grid")
    with pytest.raises(ParameterError, match=named) as info:
        sweep.sweep(grid, _demo, out, progress=False, **kwargs)
    assert "\n" not in str(info.value)


@partial(jax.jit, static_argnums=0)
@chex.assert_max_traces(n=2)
def _scaled_draw(pop: int, x, keys):
    return x * pop + jax.vmap(jax.random.uniform)(keys)


def test_static_parameters_group_chunks_and_compile_once_per_group(tmp_path):
    grid = {"pop": [4, 6], "x": [0.0, 1.0, 2.0]}
    seen = []

    def run_points(params, keys):
        assert isinstance(params["pop"], int)
        seen.append((params["pop"], params["x"].tolist()))
        return {"y": _scaled_draw(params["pop"], params["x"], keys)}

    table = sweep.sweep(grid, run_points, tmp_path, chunk_size=2, static=("pop",), progress=False)
    # pop=4: points 0,1,2 in chunks [0,1], [2 + padding]; pop=6: points 3,4,5 likewise.
    assert seen == [(4, [0.0, 1.0]), (4, [2.0, 2.0]), (6, [0.0, 1.0]), (6, [2.0, 2.0])]
    assert table["point_id"].tolist() == list(range(6))
    assert table["pop"].tolist() == [4, 4, 4, 6, 6, 6]
    keys = sweep.point_keys(jax.random.key(0), np.arange(6))
    expected = table["x"] * table["pop"] + np.asarray(jax.vmap(jax.random.uniform)(keys))
    np.testing.assert_array_equal(table["y"], expected.astype(np.float32))


@pytest.mark.parametrize(
    "grid, static, message",
    [
        ({}, (), "empty"),
        ({"a": []}, (), "non-empty list"),
        ({"a": "abc"}, (), "non-empty list"),
        ({"name": ["x", "y"]}, (), "not numeric"),
        ({"a": [1.0]}, ("b",), "not sweep parameters"),
        ([{"a": 1.0}, {"b": 2.0}], (), "keys"),
    ],
)
def test_bad_grids_raise_one_line_errors(tmp_path, grid, static, message):
    with pytest.raises(ParameterError, match=message):
        sweep.sweep(grid, _demo, tmp_path, chunk_size=2, static=static, progress=False)


def _cli(argv: list[str]) -> int:
    """``jaxgrasp`` in this process, restoring the signal handlers it installs."""
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        return cli.main(argv)
    finally:
        for s, handler in handlers.items():
            signal.signal(s, handler)


def test_cli_bad_config_is_one_line_exit_2(tmp_path, capsys):
    config = tmp_path / "bad.json"
    config.write_text(json.dumps({"kind": "nope", "grid": {"a": [1]}}))
    assert _cli(["sweep", str(config), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("jaxgrasp: error:") and "kind" in err and "\n" not in err


def _write_demo_config(path: Path, delay_s: float) -> Path:
    config = {"kind": "demo", "grid": GRID, "chunk_size": 2, "seed": 7, "delay_s": delay_s}
    path.write_text(json.dumps(config))
    return path


def _start_cli(config: Path, out: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "jaxgrasp.cli", "sweep", str(config), "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=dict(os.environ, JAX_PLATFORMS="cpu"),
    )


def _wait_for_chunks(out: Path, n: int, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + KILL_WAIT_S
    while len(list(out.glob("chunk_*.npz"))) < n:
        assert proc.poll() is None, proc.stderr.read()
        assert time.monotonic() < deadline, "the sweep wrote no chunk in time"
        time.sleep(0.05)


def test_killed_and_interrupted_cli_sweep_resumes_to_the_same_table(reference, tmp_path):
    """SIGKILL after 1 chunk, SIGTERM after 3, then a full run: equal to an uninterrupted run
    (the ``reference`` fixture: same grid and seed, in chunks of 4, in this process)."""
    config = _write_demo_config(tmp_path / "sweep.json", delay_s=0.3)
    out = tmp_path / "interrupted"

    proc = _start_cli(config, out)
    _wait_for_chunks(out, 1, proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_chunks = {p.name for p in out.glob("chunk_*.npz")}
    assert 1 <= len(killed_chunks) < N_POINTS // 2

    proc = _start_cli(config, out)
    _wait_for_chunks(out, len(killed_chunks) + 2, proc)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=KILL_WAIT_S)
    assert proc.returncode == 130, err
    assert "interrupted by SIGTERM" in err and "run it again to resume" in err
    assert not list(out.glob(".*.tmp")) and not (out / sweep.RESULTS_FILE).exists()
    assert killed_chunks < {p.name for p in out.glob("chunk_*.npz")}

    proc = _start_cli(config, out)
    _, err = proc.communicate(timeout=KILL_WAIT_S)
    assert proc.returncode == 0, err

    table, uninterrupted = reference
    results = sweep.RESULTS_FILE
    assert (out / results).read_bytes() == (uninterrupted / results).read_bytes()
    resumed = sweep.sweep(GRID, _demo, out, chunk_size=2, base_key=7, progress=False,
                          metadata={"kind": "demo", "delay_s": 0.3})  # loads every chunk
    assert _equal_tables(resumed, table)


@pytest.mark.parametrize(
    "change, message",
    [
        ({"grid": {"mu": [0.3], "colour": [1]}}, "unknown grid names"),
        ({"ga": [1, 2]}, "'ga' must be a JSON object"),
        ({"ga": {"pop_size": 1}}, "pop_size"),
        ({"ga": {"popsize": 10}}, "unknown 'ga' keys ['popsize']"),
        ({"object": {"forbidden": [["caps", [0.7, 0, 0, 0]]]}}, "unknown 'object' keys"),
        ({"problem": {"iterations": 3}}, "unknown 'problem' keys"),
    ],
)
def test_synth_config_errors_are_one_line(tmp_path, capsys, change, message):
    config = tmp_path / "synth.json"
    config.write_text(json.dumps({"kind": "synth", "grid": {"mu": [0.3]}} | change))
    assert _cli(["sweep", str(config), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err


def test_synth_sweep_treats_structural_problem_arguments_as_static():
    """Points of one chunk are stacked into one batched problem: a grid over a static field
    of the problem (its IK iterations, say) must group chunks by value, not stack them."""
    grid = {"ik_iterations": [8, 16], "ik_restarts": [0, 1], "mu": [0.3, 0.5],
            "mass": [None, 0.05]}
    _, static = sweep._synth({"kind": "synth", "grid": grid})
    assert {"ik_iterations", "ik_restarts"} <= set(static) and "mu" not in static
    assert "mass" in static  # None (the default) beside a number: one batch per value


def test_parameters_of_mixed_shapes_make_a_json_text_column(tmp_path):
    """A static name whose values differ in shape (a preset name beside a weight vector)."""
    grid = {"weights": ["cylinder", [1.0, 0.0, 0.0]], "mu": [0.3, 0.5]}
    run_points = lambda params, keys: {"value": np.zeros(len(keys))}
    table = sweep.sweep(grid, run_points, tmp_path, chunk_size=2, static=("weights",),
                        progress=False)
    assert table["weights"].tolist() == ['"cylinder"', '"cylinder"', "[1.0, 0.0, 0.0]",
                                         "[1.0, 0.0, 0.0]"]
    header = (tmp_path / sweep.RESULTS_FILE).read_text().splitlines()[0]
    assert "weights" in header.split(",")


@pytest.mark.slow
def test_a_small_synth_sweep_runs_end_to_end(tmp_path, capsys):
    """`jaxgrasp sweep` of GA syntheses in chunks of a few rows (its verification then runs
    under the sweep's trace) with a default (None) beside a number: every point synthesised."""
    config = tmp_path / "synth.json"
    config.write_text(json.dumps({
        "kind": "synth", "grid": {"mass": [None, 0.05], "seed": [0, 1]}, "chunk_size": 2,
        "ga": {"pop_size": 4, "n_parents": 2, "n_elite": 1, "max_generations": 2},
        "problem": {"t_bounds": [[0, 0, 0], [1, 0.1, 10]]}}))
    assert _cli(["sweep", str(config), "--out", str(tmp_path / "out")]) == 0
    with open(tmp_path / "out" / sweep.RESULTS_FILE) as f:
        rows = list(csv.DictReader(f))
    assert [r["mass"] for r in rows] == ["null", "null", "0.05", "0.05"]
    assert all(r["feasible_found"] == "True" and int(r["generations"]) == 2 for r in rows)
