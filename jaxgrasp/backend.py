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


def jit(fun, **kwargs) -> _Jit:
    """``jax.jit(fun, **kwargs)`` with the library's compiler options at top level (`_Jit`)."""
    return _Jit(fun, **kwargs)


class _Jit:
    """``jax.jit(fun, **kwargs)`` that, called at top level, compiles with `compiler_options`
    (read at the first such call) and, inside another trace (a user's ``jit``, ``vmap``,
    ``grad``, a loop body), is a plain ``jax.jit``: JAX takes compiler options on the outermost
    ``jit`` only, so a user who wraps a library call in a ``jit`` of their own passes
    `compiler_options` to it for the command buffers. Other attributes (``lower``,
    ``trace``, ``eval_shape``, ``_cache_size``, ...) are the top-level ``jit``'s."""

    def __init__(self, fun, **kwargs):
        functools.update_wrapper(self, fun)
        self._fun, self._kwargs = fun, kwargs
        self._plain, self._top_jit = jax.jit(fun, **kwargs), None

    def _top(self):
        if self._top_jit is None:
            options = compiler_options()
            self._top_jit = (jax.jit(self._fun, compiler_options=options, **self._kwargs)
                             if options else self._plain)
        return self._top_jit

    def __call__(self, *args, **kwargs):
        return (self._top() if _top_level() else self._plain)(*args, **kwargs)

    def __getattr__(self, name):
        if name.startswith("__") or name in ("_fun", "_kwargs", "_plain", "_top_jit"):
            raise AttributeError(name)  # not set yet (e.g. while copying): no recursion
        return getattr(self._top(), name)

    def clear_cache(self):
        """Clear both compiled caches (top-level and nested)."""
        self._plain.clear_cache()
        if self._top_jit is not None:  # not made before a first top-level call
            self._top_jit.clear_cache()


#: JAX's test that no trace is active (private; where this JAX lacks it every call is plain).
_top_level = getattr(_jax_core, "trace_state_clean", lambda: False)
