"""Sharded and chunked batches equal the plain one-device call.

The multi-device checks run in one subprocess with 4 fake CPU devices
(``--xla_force_host_platform_device_count=4`` must be set before jax starts); the rest of the
suite keeps its single device.

Tolerance: a row goes through the same per-row computation whatever the split, but XLA may
vectorise a matmul differently for another batch size (measured here: 1 ulp on a (3, 5) @ (5,)
product for a batch of 1 vs 11), so float results are compared to ``ROW_ULPS`` units in the
last place and integer / key / bool results exactly. Random draws (``fold_in`` / ``split`` per
row) and the GA runs' counts are checked bit for bit, their populations to ``ROW_ULPS``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxgrasp import sharding
from jaxgrasp.errors import ParameterError

N_FAKE_DEVICES = 4
ROW_ULPS = 4
SUBPROCESS_TIMEOUT_S = 120


def _kernel(batch, params):
    """A batched stand-in with a matmul, a reduction and per-row random draws."""

    def one(x, key):
        y = jnp.tanh(params["w"] @ x + params["b"])
        norm = jnp.sqrt(jnp.sum(y * y) + 1.0)
        return {"y": y, "norm": norm, "draw": jax.random.normal(key, (2,))}

    return jax.vmap(one)(batch["x"], batch["key"])


def _inputs(n, dtype=np.float32):
    rng = np.random.default_rng(0)
    keys = jax.random.split(jax.random.key(1), n)
    batch = {"x": rng.normal(size=(n, 5)).astype(dtype), "key": keys}
    params = {"w": rng.normal(size=(3, 5)).astype(dtype), "b": rng.normal(size=3).astype(dtype)}
    return batch, params


def _equal(a, b) -> bool:
    pairs = zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    return all(np.array_equal(x, y) for x, y in pairs)


def _ulps(a, b) -> float:
    """Largest float difference in units of the last place (inf if an exact field differs)."""
    worst = 0.0
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        x, y = np.asarray(x), np.asarray(y)
        if x.shape != y.shape:
            return float("inf")
        if not np.issubdtype(x.dtype, np.floating):
            worst = worst if np.array_equal(x, y) else float("inf")
            continue
        scale = np.finfo(x.dtype).eps * np.maximum(1.0, np.abs(y))
        worst = max(worst, float(np.max(np.abs(x - y) / scale, initial=0.0)))
    return worst


_plain = jax.jit(_kernel)
_chunked = jax.jit(
    lambda batch, params, size: sharding.chunked(_kernel, batch, params, chunk_size=size),
    static_argnums=2,
)


@pytest.mark.parametrize("chunk_size", [1, 3, 7, 11, 40])
def test_chunked_equals_unchunked(chunk_size):
    batch, params = _inputs(11)
    out, plain = _chunked(batch, params, chunk_size), _plain(batch, params)
    assert _ulps(out, plain) <= ROW_ULPS
    assert np.array_equal(out["draw"], plain["draw"])


@pytest.mark.parametrize(("call_size", "tail_sizes"),
                         [(1, ()), (3, ()), (11, ()), (40, ()), (3, (2,)), (4, (1,)), (4, (3,)),
                          (4, (3, 2))])
def test_masked_computes_the_selected_rows_and_fills_the_others(call_size, tail_sizes):
    """Five rows selected; the rows left after the full calls in a smaller last call (one
    row, with calls of 4; two, with calls of 3)."""
    batch, params = _inputs(11)
    mask = np.array([1, 0, 0, 1, 1, 0, 1, 0, 0, 0, 1], bool)
    plain = _plain(batch, params)
    fill = jax.tree.map(jnp.zeros_like, plain)
    out = jax.jit(lambda b, p, m: sharding.masked(_kernel, b, m, p, call_size=call_size,
                                                  fill=fill, tail_sizes=tail_sizes))(
        batch, params, mask)
    chosen = jax.tree.map(lambda a: a[mask], out), jax.tree.map(lambda a: a[mask], plain)
    assert _ulps(*chosen) <= ROW_ULPS
    for leaf in jax.tree.leaves(out):
        assert not np.asarray(leaf)[~mask].any()
    none = sharding.masked(_kernel, batch, np.zeros(11, bool), params, call_size=call_size,
                           fill=fill, tail_sizes=tail_sizes)
    assert all(not np.asarray(leaf).any() for leaf in jax.tree.leaves(none))
    with pytest.raises(ParameterError, match="call_size"):
        sharding.masked(_kernel, batch, mask, params, call_size=0, fill=fill)
    with pytest.raises(ParameterError, match="tail sizes"):
        sharding.masked(_kernel, batch, mask, params, call_size=3, fill=fill, tail_sizes=(2, 0))


@pytest.mark.parametrize(("call_size", "tail_sizes", "sizes"),
                         [(3, (2,), [3, 3, 3, 2, 2]), (4, (3,), [4, 4, 4, 4, 3]),
                          (4, (1, 3), [4, 4, 4, 4, 1]), (3, (1,), [3] * 5),
                          (2, (1, 5), [2] * 4 + [1]), (5, (2,), [5] * 5), (3, (), [3] * 5),
                          (8, (6, 3), [6] * 5)])
def test_masked_gives_the_rows_left_to_the_smallest_tail_call_they_fit(call_size, tail_sizes,
                                                                         sizes):
    mask = np.array([1, 0, 0, 1, 1, 0, 1, 0, 0, 0, 1], bool)
    out = _sizes_of_calls(mask, call_size, tail_sizes)
    assert np.asarray(out)[mask].tolist() == sizes
    assert not np.asarray(out)[~mask].any()


def _sizes_of_calls(mask, call_size, tail_sizes):
    """Each selected row's value: the size of the call that computed it (0: not computed)."""
    size_of_call = lambda x: x + x.shape[0]
    n = mask.shape[-1]
    masked = lambda m: sharding.masked(size_of_call, jnp.zeros(n, int), m, call_size=call_size,
                                       fill=jnp.zeros(n, int), tail_sizes=tail_sizes)
    return jax.jit(masked if mask.ndim == 1 else jax.vmap(masked))(mask)


def test_masked_tails_reach_the_padding_repeat_sizes_and_vmap():
    """Every row selected (11 = 2 calls of 4 + a tail of 3: its slice ends at the padded
    order's end), a size given twice, and a batch of masks: each row's call as alone."""
    every = np.ones(11, bool)
    assert np.asarray(_sizes_of_calls(every, 4, (3,))).tolist() == [4] * 8 + [3] * 3
    assert np.asarray(_sizes_of_calls(every, 4, (3, 3, 2))).tolist() == [4] * 8 + [3] * 3
    masks = np.array([[1] * 11, [1, 0, 1] + [0] * 8, [0] * 11], bool)
    alone = [np.asarray(_sizes_of_calls(m, 4, (3, 2))) for m in masks]
    np.testing.assert_array_equal(_sizes_of_calls(masks, 4, (3, 2)), alone)
    assert alone[1].tolist() == [2, 0, 2] + [0] * 8


def test_chunked_keeps_float64():
    with jax.enable_x64(True):
        batch, params = _inputs(6, np.float64)
        out = jax.jit(lambda b, p: sharding.chunked(_kernel, b, p, chunk_size=4))(batch, params)
        assert out["y"].dtype == jnp.float64
        assert _ulps(out, jax.jit(_kernel)(batch, params)) <= ROW_ULPS


def test_pad_batch_repeats_last_row_and_rejects_ragged():
    padded, n = sharding.pad_batch({"a": np.arange(5), "b": np.ones((5, 2))}, 4)
    assert n == 5 and padded["a"].tolist() == [0, 1, 2, 3, 4, 4, 4, 4]
    with pytest.raises(ParameterError, match="leading size"):
        sharding.pad_batch({"a": np.arange(5), "b": np.ones(4)}, 4)
    with pytest.raises(ParameterError, match="chunk_size"):
        sharding.chunked(_kernel, *_inputs(3), chunk_size=0)


def test_sharded_map_on_one_device():
    batch, params = _inputs(7)
    out = jax.jit(lambda b, p: sharding.sharded_map(_kernel, b, p, chunk_size=2))(batch, params)
    assert _ulps(out, _plain(batch, params)) <= ROW_ULPS


_HEADER = """
import json, sys
import jax, jax.numpy as jnp, numpy as np
sys.path.insert(0, {tests_dir!r})
from test_sharding import _equal, _inputs, _kernel, _ulps
from jaxgrasp import ga, sharding
report = {{"devices": jax.device_count()}}
mesh = sharding.batch_mesh()
"""

_BATCH_SCRIPT = """
plain = jax.jit(_kernel)
# Population-style batch: N not a multiple of the mesh (padding dropped), with chunking.
for n, chunk in [(10, None), (16, None), (10, 2)]:
    batch, params = _inputs(n)
    run = jax.jit(lambda b, p: sharding.sharded_map(_kernel, b, p, mesh=mesh, chunk_size=chunk))
    out, ref = run(batch, params), plain(batch, params)
    case = f"n{{n}}_chunk{{chunk}}"
    report["ulps_" + case] = _ulps(out, ref)
    report["draws_equal_" + case] = bool(np.array_equal(out["draw"], ref["draw"]))
    report["spec_" + case] = list(out["y"].sharding.spec)
    report["devices_" + case] = len(out["y"].sharding.device_set)

# Global arrays placed from host data, then gathered back.
batch, params = _inputs(10)
placed, n = sharding.put_batch({{"x": batch["x"]}}, mesh)
report["placed_spec"] = list(placed["x"].sharding.spec)
report["placed_shard_rows"] = sorted({{s.data.shape[0] for s in placed["x"].addressable_shards}})
report["gather_equal"] = bool(np.array_equal(sharding.gather(placed, n)["x"], batch["x"]))
report["replicated_spec"] = list(sharding.put_replicated(params, mesh)["w"].sharding.spec)
"""

_GA_SCRIPT = """
# A batch of GA runs (evolve_many), sharded over the runs, vs unsharded.
lo, hi = -jnp.ones(3, jnp.float32), jnp.ones(3, jnp.float32)
periodic = jnp.array([False, False, True])
config = ga.GAConfig(pop_size=8, n_parents=4, n_elite=2, max_generations=15)

def fitness(centre, x):
    return jnp.sum((x - centre) ** 2, axis=-1), x[:, 0] > -0.8

def sample(centre, key, m):
    return jax.random.uniform(key, (m, 3), minval=lo, maxval=hi)

def runs(batch):
    return ga.evolve_many(batch["key"], fitness, batch["centre"], sample, lo, hi, periodic, config)

centres = np.random.default_rng(2).uniform(-0.5, 0.5, size=(6, 3)).astype(np.float32)
runs_batch = {{"key": ga.run_keys(jax.random.key(3), 6), "centre": centres}}
alone = jax.jit(runs)(runs_batch)
split = jax.jit(lambda b: sharding.sharded_map(runs, b, mesh=mesh))(runs_batch)
same_runs = ("generations", "evaluations", "retries", "converged", "feasible_found")
report["ga_runs_equal"] = _equal([getattr(alone, f) for f in same_runs],
                                 [getattr(split, f) for f in same_runs])
report["ga_ulps"] = _ulps(alone, split)
report["ga_best"] = np.asarray(split.best_fitness).tolist()
"""


def _run_on_fake_devices(body: str) -> dict:
    """Run ``_HEADER + body`` with 4 fake CPU devices; return its ``report`` dict."""
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={N_FAKE_DEVICES}",
               JAX_PLATFORMS="cpu")
    script = (_HEADER + body).format(tests_dir=os.path.dirname(os.path.abspath(__file__)))
    script += '\nprint("REPORT" + json.dumps(report))\n'
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True,
                          timeout=SUBPROCESS_TIMEOUT_S)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = next(l for l in proc.stdout.splitlines() if l.startswith("REPORT"))
    return json.loads(line[len("REPORT"):])


@pytest.fixture(scope="module")
def multi_device_report():
    return _run_on_fake_devices(_BATCH_SCRIPT)


def test_subprocess_sees_fake_devices(multi_device_report):
    assert multi_device_report["devices"] == N_FAKE_DEVICES


@pytest.mark.parametrize("case", ["n10_chunkNone", "n16_chunkNone", "n10_chunk2"])
def test_sharded_map_equals_one_device(multi_device_report, case):
    assert multi_device_report[f"ulps_{case}"] <= ROW_ULPS
    assert multi_device_report[f"draws_equal_{case}"]


def test_sharded_output_stays_sharded_when_n_divides(multi_device_report):
    assert multi_device_report["spec_n16_chunkNone"] == ["batch"]
    assert multi_device_report["devices_n16_chunkNone"] == N_FAKE_DEVICES


def test_put_batch_shards_rows_and_gather_round_trips(multi_device_report):
    r = multi_device_report
    assert r["placed_spec"] == ["batch"]
    assert r["placed_shard_rows"] == [3]  # 10 rows padded to 12, over 4 devices
    assert r["gather_equal"]
    assert r["replicated_spec"] == []


@pytest.mark.slow
def test_sharded_ga_runs_equal_unsharded():
    """The same trajectories (every count and flag bit for bit), every float within ulps: the
    GA's round body is fused differently for 2 runs a device than for 6 on one, which moves
    the populations by 1-2 ulps (measured) but no verdict or count."""
    report = _run_on_fake_devices(_GA_SCRIPT)
    assert report["devices"] == N_FAKE_DEVICES
    assert report["ga_runs_equal"]
    assert report["ga_ulps"] <= ROW_ULPS
    assert np.all(np.isfinite(report["ga_best"]))


_TWO_PROCESS_SCRIPT = """
import json, sys
import jax, jax.numpy as jnp, numpy as np
jax.distributed.initialize(coordinator_address=sys.argv[1], num_processes=2,
                           process_id=int(sys.argv[2]))
sys.path.insert(0, {tests_dir!r})
from test_sharding import _inputs, _ulps
from jaxgrasp import sharding

def kernel(x, p):
    return jnp.tanh(x @ p["w"].T + p["b"])

batch, params = _inputs(10)
mesh = sharding.batch_mesh()
rows, n = sharding.put_batch(batch["x"], mesh)
shared = sharding.put_replicated(params, mesh)
run = jax.jit(lambda x, p: sharding.sharded_map(kernel, x, p, mesh=mesh, chunk_size=2))
out = sharding.gather(run(rows, shared), n)
local = jax.jit(kernel)(*jax.device_put((batch["x"], params), jax.local_devices()[0]))
print("REPORT" + json.dumps({{"devices": jax.device_count(), "local": jax.local_device_count(),
                             "shape": list(out.shape), "ulps": _ulps(out, local)}}))
"""


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_share_one_mesh():
    """``jax.distributed`` with 2 CPU processes x 2 devices: one 4-device mesh, same result."""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    script = _TWO_PROCESS_SCRIPT.format(tests_dir=os.path.dirname(os.path.abspath(__file__)))
    address = f"localhost:{_free_port()}"
    procs = [subprocess.Popen([sys.executable, "-c", script, address, str(i)], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(2)]
    for proc in procs:
        out, err = proc.communicate(timeout=SUBPROCESS_TIMEOUT_S)
        assert proc.returncode == 0, err[-3000:]
        line = next(l for l in out.splitlines() if l.startswith("REPORT"))
        report = json.loads(line[len("REPORT"):])
        assert report["devices"] == 4 and report["local"] == 2
        assert report["shape"] == [10, 3]
        assert report["ulps"] <= ROW_ULPS
