"""JSON records: the grasp record shared by `evaluate`, `synth` and `plan`, and versions.

Every saved result carries `versions()` (jax, jaxlib, mujoco, jaxgrasp, numpy, device).
Files are written atomically (`write_json`): a temporary file in the same folder, then
`os.replace`, so an interrupted write never leaves a half-written file.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO

import jax
import numpy as np

from jaxgrasp import __version__, objects
from jaxgrasp.fitness import reason_names


def versions() -> dict:
    """Versions of everything that changes a result, and the device it ran on."""
    import jaxlib
    import mujoco

    return {
        "jaxgrasp": __version__,
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "mujoco": mujoco.__version__,
        "numpy": np.__version__,
        "device": str(jax.devices()[0].device_kind),
        "platform": jax.default_backend(),
        "x64": bool(jax.config.jax_enable_x64),
    }


def to_json(value):
    """Arrays and numpy scalars as plain lists / numbers (inf and NaN as None)."""
    if isinstance(value, dict):
        return {k: to_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_json(v) for v in value]
    if hasattr(value, "shape") or isinstance(value, np.generic):
        arr = np.asarray(value)
        if arr.dtype == bool:
            return arr.tolist()
        if np.issubdtype(arr.dtype, np.floating):
            return to_json(arr.tolist()) if arr.ndim else _float(float(arr))
        return arr.tolist()
    if isinstance(value, float):
        return _float(value)
    return value


def _float(x: float):
    return x if np.isfinite(x) else None


def _file_mode(path: Path) -> int:
    """The mode a plain `open` leaves `path` with: its own if it exists, else 0o666 less the
    process's umask."""
    try:
        return path.stat().st_mode & 0o777
    except FileNotFoundError:
        umask = os.umask(0)
        os.umask(umask)
        return 0o666 & ~umask


def atomic_write(path: str | os.PathLike, write: Callable[[IO], None], mode: str = "w") -> Path:
    """Write a file atomically: `write(f)` into a temporary file beside it, fsync, rename.

    The folder is fsynced too, so the rename itself survives a power cut. An interrupted
    write leaves the previous file (or none), never a partial one. Returns the path.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, _file_mode(path))  # mkstemp's 0o600 would hide results from others
        with os.fdopen(fd, mode) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return path


def write_json(path: str | os.PathLike, data: dict) -> Path:
    """Write `data` as JSON atomically (`atomic_write`). Returns the path."""
    return atomic_write(path, lambda f: json.dump(to_json(data), f, indent=1))


def grasp_record(hand, problem, chromosome, ev) -> dict:
    """The grasp record of one evaluated chromosome (SI units, radians, quaternions wxyz)."""
    names = hand.finger_names
    fingers = [names[int(i)] for i in np.asarray(problem.fingers)]
    forces = np.asarray(ev.forces)
    return to_json(
        {
            "hand": hand.name,
            "object": objects.object_summary(problem.obj),
            "gravity": problem.gravity,
            "chromosome": chromosome,
            "fingers": fingers,
            "free_finger": names[int(problem.free_finger)],
            "contacts_object": ev.contacts_object,
            "normals_object": ev.normals_object,
            "contacts_hand": ev.contacts_hand,
            "normals_hand": ev.normals_hand,
            "q": ev.q_full,
            "forces_hand": forces,
            "force_norms": np.linalg.norm(forces, axis=-1),
            "t1": ev.t1,
            "t2": ev.t2,
            "t3": ev.t3,
            "costs": ev.costs,
            "fitness": ev.fitness,
            "feasible": bool(ev.feasible),
            "force_closure": bool(ev.force_closure),
            "closure_margin": ev.closure_margin,
            "manipulability": ev.manipulability,
            "reasons": reason_names(int(ev.reasons)),
            "versions": versions(),
        }
    )
