"""Run a batched function with its batch axis sharded over devices, or in chunks for memory.

A *batched function* ``fn(batch, *params)`` takes a pytree ``batch`` whose leaves share a
leading axis ``N`` (chromosomes (N, 7), GA run keys (R,), per-run parameters (R, ...)) and
``params`` that every row shares (a ``GraspProblem``), and returns a pytree whose leaves have
the leading axis ``N``. Row ``i`` of the output must depend on row ``i`` of the batch only
(a vmapped kernel), so splitting the batch changes no result:

* ``sharded_map`` splits the batch over a 1-D device mesh (axis ``"batch"``) with
  ``jax.shard_map``: every device runs ``fn`` on its ``N / D`` rows, ``params`` replicated.
* ``chunked`` runs ``fn`` on chunks of ``chunk_size`` rows one after the other
  (``lax.map``), so only one chunk's intermediates live at a time.
* ``masked`` runs ``fn`` only on the rows a mask selects, ``call_size`` at a time, in as
  many calls as they fill (the last one smaller where one of ``tail_sizes`` holds its rows): the
  rows left out cost nothing (the GA's counted rows, the grasps that pass the evaluator's
  cheap checks).

The first two pad the batch (repeating its last row, a valid input) to a whole number of
shards / chunks and drop the padding from the output; ``masked`` pads only its order of
rows. All trace under ``jax.jit`` (call them inside
a jitted function, or eagerly: each eager call retraces). On a multi-process run (see
``examples/multihost.py``) ``put_batch`` / ``put_replicated`` build the global arrays from
data that every process holds and ``gather`` brings the result back to every process.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from jaxgrasp.errors import ParameterError

BATCH_AXIS = "batch"
"""Name of the mesh axis the batch is sharded over."""

BatchedFn = Callable[..., Any]
"""``fn(batch, *params) -> out``: leaves of ``batch`` and ``out`` share a leading axis N."""


def batch_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh with axis ``"batch"`` over ``devices`` (default: every device, all hosts)."""
    devices = jax.devices() if devices is None else list(devices)
    if not devices:
        raise ParameterError("batch_mesh needs at least one device")
    return Mesh(np.asarray(devices), (BATCH_AXIS,))


def batch_size(batch: Any) -> int:
    """The common leading size N of the leaves of ``batch`` (raises if they differ)."""
    sizes = {int(jnp.shape(leaf)[0]) for leaf in jax.tree.leaves(batch)}
    if len(sizes) != 1:
        raise ParameterError(f"batch leaves must share one leading size, got sizes {sorted(sizes)}")
    return sizes.pop()


def pad_batch(batch: Any, multiple: int) -> tuple[Any, int]:
    """Pad the leading axis to a multiple of ``multiple`` by repeating the last row.

    Returns ``(padded, n)`` with ``n`` the original size; ``padded`` leaves have leading size
    ``ceil(n / multiple) * multiple``. Works on numpy, jax and typed-key arrays, and under jit.
    """
    n = batch_size(batch)
    if n == 0:
        raise ParameterError("cannot pad an empty batch")
    padded = -(-n // multiple) * multiple
    if padded == n:
        return batch, n
    rows = np.minimum(np.arange(padded), n - 1)
    return jax.tree.map(lambda leaf: leaf[rows], batch), n


def _unpad(out: Any, n: int) -> Any:
    return jax.tree.map(lambda leaf: leaf[:n], out)


def chunked(fn: BatchedFn, batch: Any, *params: Any, chunk_size: int) -> Any:
    """``fn(batch, *params)`` computed ``chunk_size`` rows at a time (``lax.map`` over chunks).

    Equal to the unchunked call (the same per-row computation), with peak memory of one chunk.
    """
    if chunk_size < 1:
        raise ParameterError(f"chunk_size must be >= 1, got {chunk_size}")
    if batch_size(batch) <= chunk_size:
        return fn(batch, *params)
    padded, n = pad_batch(batch, chunk_size)
    n_chunks = batch_size(padded) // chunk_size
    split = jax.tree.map(lambda x: x.reshape((n_chunks, chunk_size) + x.shape[1:]), padded)
    out = jax.lax.map(lambda chunk: fn(chunk, *params), split)
    merged = jax.tree.map(lambda x: x.reshape((n_chunks * chunk_size,) + x.shape[2:]), out)
    return _unpad(merged, n)


def masked(fn: BatchedFn, batch: Any, mask: jax.Array, *params: Any, call_size: int,
           fill: Any, tail_sizes: Sequence[int] = ()) -> Any:
    """``fn(batch, *params)`` on the rows where ``mask`` (N,) holds, ``call_size`` rows a call
    in as many calls as they fill (a ``fori_loop`` of dynamic trip count); the other rows of
    the output are those of ``fill`` (a pytree shaped and typed as the output, leading axis
    N). With ``tail_sizes``, the rows left after the full calls go into one call of the
    smallest of these sizes that holds them (one more compiled call a size, sizes of at least
    ``call_size`` (or N) ignored: cheaper where a call's cost has a large part that grows
    with its rows). Under ``vmap`` (a batched mask) every member makes the full calls of the
    busiest one and the tail call of every size that any member needs."""
    if call_size < 1:
        raise ParameterError(f"call_size must be >= 1, got {call_size}")
    if any(size < 1 for size in tail_sizes):
        raise ParameterError(f"tail sizes must be >= 1, got {tuple(tail_sizes)}")
    mask = jnp.asarray(mask, bool)
    n = mask.shape[0]
    if n == 0:
        return fill
    call_size = min(call_size, n)
    order = jnp.argsort(~mask, stable=True)  # the selected rows first
    order = jnp.concatenate([order, jnp.full(-(-n // call_size) * call_size - n, n, order.dtype)])
    count = jnp.sum(mask, dtype=jnp.int32)

    def calls(size, start, n_calls, out):
        def call(i, out):
            index = jax.lax.dynamic_slice_in_dim(order, start + i * size, size)  # n: padding
            rows = jnp.minimum(index, n - 1)
            result = fn(jax.tree.map(lambda x: jnp.asarray(x)[rows], batch), *params)
            written = jnp.where(mask[rows], index, n)  # the selected rows only
            return jax.tree.map(lambda o, r: o.at[written].set(r, mode="drop"), out, result)
        return jax.lax.fori_loop(0, n_calls, call, out)

    sizes = sorted({size for size in tail_sizes if size < call_size}, reverse=True)
    full, left = count // call_size, count % call_size
    bounds = [call_size, *sizes, 0]  # a tail of `size` holds (next smaller size, size] rows
    out = calls(call_size, 0, full + (left > bounds[1]), fill)
    for size, below in zip(sizes, bounds[2:], strict=True):
        fits = (left > below) & (left <= size)
        out = calls(size, full * call_size, fits.astype(jnp.int32), out)
    return out


def sharded_map(
    fn: BatchedFn,
    batch: Any,
    *params: Any,
    mesh: Mesh | None = None,
    chunk_size: int | None = None,
) -> Any:
    """``fn(batch, *params)`` with the batch axis sharded over ``mesh``, ``params`` replicated.

    Each device computes ``fn`` on its own rows (``jax.shard_map``), in chunks of
    ``chunk_size`` rows if given (memory per device). The result equals the one-device call
    row for row and has the batch's size N (dropping the padding when N is not a multiple
    of the mesh size gathers the rows; keep N a multiple to leave the output sharded).

    Args:
      fn: a batched function ``fn(batch, *params) -> out`` (leading axis N in and out).
      batch: pytree of arrays with a leading axis N (padded here to a multiple of the mesh).
      params: pytrees shared by every row (replicated on every device).
      mesh: a 1-D mesh with axis ``"batch"`` (default: ``batch_mesh()``, every device).
      chunk_size: rows per ``lax.map`` step on each device (default: all at once).
    """
    mesh = batch_mesh() if mesh is None else mesh
    padded, n = pad_batch(batch, mesh.size)

    def local(local_batch, *local_params):
        if chunk_size is None:
            return fn(local_batch, *local_params)
        return chunked(fn, local_batch, *local_params, chunk_size=chunk_size)

    run = jax.shard_map(
        local,
        mesh=mesh,
        in_specs=(P(BATCH_AXIS),) + (P(),) * len(params),
        out_specs=P(BATCH_AXIS),
        check_vma=False,  # fn may hold while_loops over replicated params (the GA)
    )
    return _unpad(run(padded, *params), n)


def put_batch(batch: Any, mesh: Mesh | None = None) -> tuple[Any, int]:
    """Place ``batch`` (padded to a multiple of the mesh) as global arrays sharded on rows.

    Every process passes the same host data (numpy-convertible: pass raw key data, not typed
    keys); each fills only its own devices' shards, so this also builds global arrays on a
    multi-process mesh. Returns ``(arrays, n)``.
    """
    mesh = batch_mesh() if mesh is None else mesh
    padded, n = pad_batch(jax.tree.map(np.asarray, batch), mesh.size)
    sharding = NamedSharding(mesh, P(BATCH_AXIS))
    return jax.tree.map(lambda x: _global_array(x, sharding), padded), n


def put_replicated(tree: Any, mesh: Mesh | None = None) -> Any:
    """Place ``tree`` (the same host data on every process) on every device of ``mesh``."""
    mesh = batch_mesh() if mesh is None else mesh
    sharding = NamedSharding(mesh, P())
    return jax.tree.map(lambda x: _global_array(np.asarray(x), sharding), tree)


def _global_array(host: np.ndarray, sharding: NamedSharding) -> jax.Array:
    return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])


def gather(tree: Any, n: int | None = None) -> Any:
    """The full value of (possibly multi-process) global arrays as numpy on every process.

    ``n``: keep the first ``n`` rows (drop the padding of ``put_batch``).
    """
    host = jax.tree.map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))
    return host if n is None else _unpad(host, n)
