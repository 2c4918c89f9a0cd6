"""The demo notebooks (`notebooks/*.ipynb`) run end to end on small sizes, and are committed
without outputs.

The notebooks are executed with nbclient under ``JAXGRASP_NOTEBOOK_SMALL=1`` (their first
cell then picks tiny sizes), on this process's XLA flags (conftest's quick -O0 compiles) and
``JAX_PLATFORMS=cpu``. They run one after the other in **one** kernel, its namespace reset
(``%reset -f``) before each: imported modules and so jax's compiled programs survive, and the
small sizes are chosen so that the notebooks share the GA's compiled program (2 runs of 20
generations on the paper's cylinder); a compile costs about a minute on two CPU cores. Each
notebook's last cell (tagged ``checks``) prints one JSON line of numbers asserted on here.
"""

import json
import os
import sys
import time
from pathlib import Path

import nbformat
import pytest

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOK_DIR = ROOT / "notebooks"
NOTEBOOKS = ("grasp_synthesis", "regrasp", "sweeps")  # run in this order (shared compiles)
CELL_TIMEOUT_S = 600
TOL = 1e-9


def _read(name: str):
    return nbformat.read(NOTEBOOK_DIR / f"{name}.ipynb", as_version=4)


def test_notebooks_are_committed_without_outputs():
    assert sorted(p.stem for p in NOTEBOOK_DIR.glob("*.ipynb")) == sorted(NOTEBOOKS)
    for name in NOTEBOOKS:
        nb = _read(name)
        nbformat.validate(nb)
        for i, cell in enumerate(nb.cells):
            if cell.cell_type == "code":
                assert cell.outputs == [], f"{name}.ipynb cell {i} has outputs"
                assert cell.execution_count is None, f"{name}.ipynb cell {i} was executed"
        tags = [cell.metadata.get("tags", []) for cell in nb.cells]
        assert "parameters" in tags[1], f"{name}.ipynb: the first code cell sets the sizes"
        assert "checks" in tags[-1], f"{name}.ipynb: the last cell prints the checks"


def _kernel_env() -> dict:
    env = dict(os.environ, JAXGRASP_NOTEBOOK_SMALL="1", JAX_PLATFORMS="cpu")
    env.setdefault("XLA_FLAGS", "--xla_backend_optimization_level=0")
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    return env


@pytest.fixture(scope="module")
def kernel():
    """One python3 kernel for every notebook of the module (shared compiled programs)."""
    from jupyter_client.manager import KernelManager

    km = KernelManager(kernel_name="python3")
    km.start_kernel(env=_kernel_env(), cwd=str(NOTEBOOK_DIR))
    yield km
    km.shutdown_kernel(now=True)


def _execute(km, name: str):
    """The notebook executed in `km` after ``%reset -f``; raises on a failing cell."""
    from nbclient import NotebookClient

    nb = _read(name)
    nb.cells.insert(0, nbformat.v4.new_code_cell("%reset -f"))
    client = NotebookClient(nb, km=km, timeout=CELL_TIMEOUT_S, kernel_name="python3")
    start = time.perf_counter()
    try:
        client.execute()
    finally:
        if client.kc is not None:
            client.kc.stop_channels()
        print(f"notebook {name}: {time.perf_counter() - start:.0f} s", file=sys.stderr)
    return nb


def _outputs(nb):
    return [out for cell in nb.cells if cell.cell_type == "code" for out in cell.outputs]


def _checks(nb) -> dict:
    (cell,) = [c for c in nb.cells if "checks" in c.metadata.get("tags", [])]
    text = "".join(out.get("text", "") for out in cell.outputs if out.output_type == "stream")
    return json.loads(text.strip().splitlines()[-1])


def _check_synthesis(c):
    # The force-minimising grasp holds the weight by friction: Σ|f| at or just above the
    # bound m g √(1 + μ²)/μ, contacts on the lateral surface (r = 15 mm, off the caps).
    assert c["a1_feasible"]
    assert 0.99 <= c["a1_force_sum_over_bound"] <= 1.5
    assert all(abs(r - 15.0) <= 0.5 for r in c["a1_contact_radius_mm"])
    assert all(abs(z) < 30.0 for z in c["a1_contact_height_mm"])
    assert c["feasible_runs"] == c["runs"]
    assert c["box_feasible"] in (None, True)


def _check_regrasp(c):
    for name in ("rotation", "translation"):
        plan = c[name]
        assert plan["steps"] >= 2 and plan["first_kind"] == "track", name
        assert 0.0 < plan["reached"] <= plan["requested"] + TOL, name
        assert plan["completed"] or plan["failure"], name  # a plan that stopped says why
        assert all(0.0 < lim["amplitude"] <= plan["requested"] + TOL
                   for lim in plan["limits"]), name


def _check_sweeps(c):
    assert c["study_finite"] == c["study_runs"] > 0
    assert c["study_evaluations_min"] > 0
    assert 0 < c["design_feasible"] <= c["design_runs"]
    assert c["friction_feasible"] > 0 and c["radius_feasible"] > 0
    assert c["friction_force_over_bound_min"] >= 0.99  # no grasp beats the friction bound
    assert abs(sum(c["model_optimum"]) - 1.0) < 1e-9


CHECKS = {"grasp_synthesis": _check_synthesis, "regrasp": _check_regrasp,
          "sweeps": _check_sweeps}


@pytest.mark.slow
@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_runs_small(kernel, name):
    nb = _execute(kernel, name)
    outputs = _outputs(nb)
    assert not [out for out in outputs if out.output_type == "error"]
    assert any("image/png" in out.get("data", {}) for out in outputs), "no figure"
    CHECKS[name](_checks(nb))
