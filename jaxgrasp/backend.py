"""Forms of loops and batches chosen per backend (read at trace time: the default backend,
not the devices an array is committed to, so a CPU-placed jit on a GPU host takes the GPU's
forms: the same results, another speed), and the compiler options of the library's jits.

A GPU launches a loop step's kernels from the host, its state in device memory between
steps: a loop that tests convergence copies the test to the host at every step, while one
of known trip count does not, and an unrolled loop keeps its state in registers. A CPU runs
a loop in place, where an early stop saves steps and unrolling only makes the program
larger (slower, measured: `benchmarks/README.md`).
"""

from __future__ import annotations

import functools
import os

import jax
from jax._src import core as _jax_core

#: XLA's GPU command buffers (CUDA graphs): its default kinds plus ``WHILE`` and
#: ``CONDITIONAL``, so that a loop's steps (the GA's rounds, the force QP's active-set steps)
#: run as one graph on the device, the loop test read there, instead of a host launch and a
#: device-to-host copy a step. Measured on an H100, 10,000 paper-GA runs, one process against
#: a plain ``jax.jit`` of the same function (`benchmarks/results/gpu-session26.log`): 100
#: generations 8.14 s against 9.91 s, to convergence 17.26 s against 18.36 s; the evaluator
#: alone (1e5 and 1e6 rows) within 5 %. Ignored by a CPU.
COMMAND_BUFFERS = "FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,DYNAMIC_SLICE_FUSION,WHILE,CONDITIONAL"


def on_gpu() -> bool:
    """Whether jit traces for a GPU (the default backend)."""
    return jax.default_backend() == "gpu"


def compiler_options() -> dict[str, str]:
    """The library's XLA options: `COMMAND_BUFFERS`, unless ``XLA_FLAGS`` sets
    ``--xla_gpu_enable_command_buffer`` (the user's choice is kept)."""
    if "xla_gpu_enable_command_buffer" in os.environ.get("XLA_FLAGS", ""):
        return {}
    return {"xla_gpu_enable_command_buffer": COMMAND_BUFFERS}


def jit(fun, **kwargs):
    """``jax.jit(fun, **kwargs)``, called at top level with `compiler_options` (read when
    ``fun`` is wrapped); inside another trace (a user's ``jit``, ``vmap``, a loop body) as
    plain ``jax.jit``, since JAX takes compiler options on the outermost ``jit`` only.
    ``lower``, ``trace`` and ``_cache_size`` are the top-level ``jit``'s."""
    plain = jax.jit(fun, **kwargs)
    options = compiler_options()
    if not options:
        return plain
    top = jax.jit(fun, compiler_options=options, **kwargs)

    @functools.wraps(fun)
    def call(*args, **kw):
        return (top if _top_level(args, kw) else plain)(*args, **kw)

    call.lower, call.trace, call._cache_size = top.lower, top.trace, top._cache_size
    return call


def _top_level(args, kwargs) -> bool:
    """No trace is active (JAX's own test where it has one, else: no argument is a tracer)."""
    clean = getattr(_jax_core, "trace_state_clean", None)
    if clean is not None:
        return clean()
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((args, kwargs)))
