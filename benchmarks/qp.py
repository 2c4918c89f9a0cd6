"""Contact-force QP: jaxgrasp's specialised solver against qpax, same problems, same batch.

Run ``python -m benchmarks.qp [--quick]``. Both solvers are ``jit(vmap(...))`` over the batch;
compile time is reported apart from the run time (median of repeats). Accuracy is the relative
T1 error against clarabel (tests/reference_grasp.py) on a subset. Problems: three contacts near
120 deg apart on a 30 mm cylinder (random jitter, height, normals' tilt), random gravity
direction, 10-200 g, mu 0.3-1.0, 8-facet pyramids (qpax: 9 variables, 6 equalities, 24
inequalities).
"""

from __future__ import annotations

import argparse
import functools
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import qpax

from benchmarks._common import print_table, save, time_jitted
from jaxgrasp.forces import SOLVED, ForceConfig, contact_forces, pyramid_facets

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from reference_grasp import grasp_matrix, min_norm_forces  # noqa: E402

FACETS = 8


def problems(count: int, seed: int = 0):
    """Random, mostly feasible cylinder grasps: p, n_in (count, 3, 3), mu, w_ext (count, 6), c."""
    rng = np.random.default_rng(seed)
    angles = 2 * np.pi * np.arange(3) / 3 + rng.normal(0, 0.25, (count, 3))
    z = rng.uniform(-0.01, 0.01, (count, 3))
    radial = np.stack([np.cos(angles), np.sin(angles), np.zeros((count, 3))], -1)
    p = 0.015 * radial + z[..., None] * np.array([0, 0, 1.0])
    direction = rng.normal(size=(count, 3))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    weight = rng.uniform(0.01, 0.2, (count, 1)) * 9.81 * direction
    w_ext = np.concatenate([weight, np.zeros((count, 3))], axis=1)
    mu = rng.uniform(0.3, 1.0, count)
    return p, -radial, mu, w_ext, np.zeros((count, 3))


def qpax_grasp_matrix(p, c):
    """(6, 9) grasp matrix about ``c``; the torque block of contact i is ``[p_i - c]_x``."""
    eye = jnp.eye(3, dtype=p.dtype)
    skews = [-jnp.cross(eye, ri).T for ri in p - c]  # rows of cross(eye, r) are e_k x r
    return jnp.concatenate([jnp.tile(eye, (1, 3)), jnp.concatenate(skews, axis=1)])


def qpax_forces(p, n, mu, w_ext, c, **kwargs):
    """One problem with qpax: min 1/2 |f|^2, G f = -w_ext, -g_k . f_i <= 0 (24 rows)."""
    dtype = p.dtype
    eq = qpax_grasp_matrix(p, c)
    facets = jax.vmap(pyramid_facets, in_axes=(0, None, None))(n, mu, FACETS)
    ineq = jax.scipy.linalg.block_diag(*[-facets[i] for i in range(3)])
    x, _s, _z, _y, converged, _iters = qpax.solve_qp(
        jnp.eye(9, dtype=dtype), jnp.zeros(9, dtype), eq, -w_ext, ineq,
        jnp.zeros(3 * FACETS, dtype), **kwargs)
    return x.reshape(3, 3), converged


def ours(config):
    return jax.vmap(functools.partial(contact_forces, config=config))


def run(count: int, accuracy_count: int, repeats: int) -> list[dict]:
    p, n, mu, w_ext, c = problems(count)
    ref = [min_norm_forces(*x, facets=FACETS) for x in
           zip(p[:accuracy_count], n[:accuracy_count], mu[:accuracy_count],
               w_ext[:accuracy_count], c[:accuracy_count], strict=True)]
    ref_solved = np.array([r[0] == "Solved" for r in ref])
    ref_t1 = np.array([r[2] for r in ref])
    # the qpax equality block must equal the reference grasp matrix (same problem)
    qpax_g = qpax_grasp_matrix(jnp.asarray(p[0]), jnp.asarray(c[0]))
    assert np.allclose(np.asarray(qpax_g), grasp_matrix(p[0], c[0]), atol=1e-6)

    cases = [
        ("jaxgrasp pyramid", np.float32, ours(ForceConfig())),
        ("jaxgrasp pyramid", np.float64, ours(ForceConfig())),
        ("jaxgrasp exact cone", np.float32, ours(ForceConfig(cone="exact"))),
        ("qpax pyramid", np.float32, jax.vmap(qpax_forces)),
        ("qpax pyramid", np.float64, jax.vmap(qpax_forces)),
    ]
    rows = []
    for name, dtype, solver in cases:
        with jax.enable_x64(dtype == np.float64):
            args = tuple(jnp.asarray(x, dtype) for x in (p, n, mu, w_ext, c))
            timing = time_jitted(solver, *args, repeats=repeats)
            print(f"{name} {np.dtype(dtype).name}: {count / timing['run_s']:.3g} problems/s",
                  file=sys.stderr, flush=True)
            out = timing["out"]
        if name.startswith("qpax"):
            forces, ok = np.asarray(out[0], float), np.asarray(out[1])
        else:
            forces, ok = np.asarray(out.forces, float), np.asarray(out.status) == SOLVED
        t1 = 0.5 * np.sum(forces**2, axis=(1, 2))
        finite = np.all(np.isfinite(forces), axis=(1, 2))
        # qpax's converged flag is unreliable in float32: its accuracy is over every finite
        # answer; ours over those it reports SOLVED.
        trusted = (finite if name.startswith("qpax") else ok)[:accuracy_count]
        both = ref_solved & trusted & finite[:accuracy_count]
        rel = np.abs(t1[:accuracy_count][both] - ref_t1[both]) / ref_t1[both]
        if "exact" in name:  # the exact cone is a different problem: compare with clarabel's
            rel = np.array([np.nan])
        rows.append({
            "solver": name, "dtype": np.dtype(dtype).name, "batch": count,
            "compile_s": timing["compile_s"], "run_s": timing["run_s"],
            "problems_per_s": count / timing["run_s"],
            "converged": float(np.mean(ok & finite)),
            "nan_fraction": float(np.mean(~finite)),
            "t1_rel_err_max": float(np.max(rel)), "t1_rel_err_median": float(np.median(rel)),
            "accuracy_subset": int(accuracy_count), "clarabel_solved": int(ref_solved.sum()),
            "accuracy_compared": int(both.sum()),
        })
    exact_ref = [min_norm_forces(*x, cone="exact") for x in
                 zip(p[:accuracy_count], n[:accuracy_count], mu[:accuracy_count],
                     w_ext[:accuracy_count], c[:accuracy_count], strict=True)]
    exact_row = next(r for r in rows if "exact" in r["solver"])
    with jax.enable_x64(False):
        out = jax.jit(ours(ForceConfig(cone="exact")))(
            *(jnp.asarray(x[:accuracy_count], np.float32) for x in (p, n, mu, w_ext, c)))
    t1 = np.asarray(out.t1, float)
    good = np.array([r[0] == "Solved" for r in exact_ref]) & (np.asarray(out.status) == SOLVED)
    ref_exact = np.array([r[2] for r in exact_ref])
    rel = np.abs(t1[good] - ref_exact[good]) / ref_exact[good]
    exact_row["t1_rel_err_max"], exact_row["t1_rel_err_median"] = map(float, (rel.max(),
                                                                          np.median(rel)))
    return rows


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small batch, for CI")
    args = parser.parse_args(argv)
    count, accuracy, repeats = (2048, 200, 3) if args.quick else (8192, 1000, 3)
    rows = run(count, accuracy, repeats)
    print_table(rows, ["solver", "dtype", "batch", "compile_s", "run_s", "problems_per_s",
                       "converged", "nan_fraction", "accuracy_compared", "t1_rel_err_max",
                       "t1_rel_err_median"])
    base = {r["dtype"]: r["problems_per_s"] for r in rows if r["solver"] == "qpax pyramid"}
    for r in rows:
        if r["solver"] == "jaxgrasp pyramid":
            speedup = r["problems_per_s"] / base[r["dtype"]]
            print(f"speed-up over qpax ({r['dtype']}): {speedup:.1f}x")
    path = save("qp-quick" if args.quick else "qp", {"rows": rows, "facets": FACETS})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
