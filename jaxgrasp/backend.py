"""Forms of loops and batches chosen per backend (read at trace time: the default backend,
not the devices an array is committed to, so a CPU-placed jit on a GPU host takes the GPU's
forms: the same results, another speed).

A GPU launches a loop step's kernels from the host, its state in device memory between
steps: a loop that tests convergence copies the test to the host at every step, while one
of known trip count does not, and an unrolled loop keeps its state in registers. A CPU runs
a loop in place, where an early stop saves steps and unrolling only makes the program
larger (slower, measured: `benchmarks/README.md`).
"""

from __future__ import annotations

import jax


def on_gpu() -> bool:
    """Whether jit traces for a GPU (the default backend)."""
    return jax.default_backend() == "gpu"
