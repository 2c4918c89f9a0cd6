"""Shared benchmark helpers: device, versions, compile vs run time, peak memory, JSON, tables."""

from __future__ import annotations

import json
import platform
import resource
import statistics
import time
from collections.abc import Callable, Sequence
from importlib import metadata
from pathlib import Path

import jax

from jaxgrasp import backend

RESULTS_DIR = Path(__file__).resolve().parent / "results"


def environment() -> dict:
    """Device, platform and package versions, recorded with every result."""
    device = jax.devices()[0]
    versions = {}
    for package in ("jax", "jaxlib", "mujoco", "mujoco-mjx", "numpy", "jaxgrasp"):
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            versions[package] = None
    return {
        "platform": device.platform,
        "device": device.device_kind,
        "device_count": jax.device_count(),
        "host": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "versions": versions,
    }


def time_jitted(fn: Callable, *args, repeats: int = 5) -> dict:
    """Compile ``backend.jit(fn)`` (the library's compiler options) for ``args`` (timed
    apart), then the median of ``repeats`` runs.

    Returns ``{"compile_s", "run_s", "runs_s", "out"}`` (``out``: the result, so that callers
    need not compile again to check it); results are blocked on before the clock stops.
    """
    jitted = backend.jit(fn)
    start = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    compile_s = time.perf_counter() - start
    out = jax.block_until_ready(compiled(*args))  # warm-up (allocations, first transfer)
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        runs.append(time.perf_counter() - start)
    return {"compile_s": compile_s, "run_s": statistics.median(runs), "runs_s": runs, "out": out}


def peak_memory() -> dict:
    """Peak host RSS of this process and, where the backend reports it, peak device memory.

    In bytes.
    """
    out = {"host_peak_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}
    stats = jax.devices()[0].memory_stats() or {}
    if "peak_bytes_in_use" in stats:
        out["device_peak_bytes"] = stats["peak_bytes_in_use"]
    return out


def save(name: str, payload: dict) -> Path:
    """Write ``payload`` plus the environment to ``results/<name>-<platform>.json``."""
    env = environment()
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    path = RESULTS_DIR / f"{name}-{env['platform']}.json"
    path.write_text(json.dumps({"environment": env, **payload, **peak_memory()}, indent=2) + "\n")
    return path


def print_table(rows: Sequence[dict], columns: Sequence[str]) -> None:
    """Print ``rows`` as an aligned text table (floats in 3 significant digits)."""
    fmt = lambda v: f"{v:.3g}" if isinstance(v, float) else str(v)
    cells = [[fmt(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
    print("  ".join(c.rjust(w) for c, w in zip(columns, widths, strict=False)))
    for row in cells:
        print("  ".join(v.rjust(w) for v, w in zip(row, widths, strict=False)))
