"""Contact-force QP against clarabel (full 9-variable problem), analytic cases, gradients."""

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from reference_grasp import cone_edges, grasp_matrix, min_norm_forces, sample_grasps

from jaxgrasp import forces
from jaxgrasp.errors import ParameterError
from jaxgrasp.forces import (
    DEGENERATE,
    INFEASIBLE,
    NOT_CONVERGED,
    SOLVED,
    ForceConfig,
    contact_forces,
)

T1_RTOL = {np.float32: 1e-3, np.float64: 1e-6}  # T1 against clarabel, relative
SOLVED_FRACTION = {np.float32: 0.99, np.float64: 0.998}  # of the instances clarabel solves
INFEASIBLE_FRACTION = 0.99  # of those clarabel finds infeasible, certified as such
FEASIBILITY_ATOL = 1e-4  # N, independent check of forces we call SOLVED
GRAD_RTOL = 1e-5  # directional derivatives against central differences (float64)
COUNT = 1200
WELL_POSED_T1 = 1e4  # N^2; the loads here are below 2 N
UNTESTED_STATUS_AGREEMENT = 0.998  # of 1,200 grasps (1 of them differed, exact cone, -O0)


@functools.cache
def batch_solver(cone, untested_steps):
    """``solver(p, n, mu, w_ext, c, f_min)``: `contact_forces` of a batch, ``f_min`` per row,
    jitted (one compile per dtype; `solve` pads every batch to COUNT rows)."""
    def one(p, n, mu, w_ext, c, f_min):
        config = ForceConfig(cone=cone, untested_steps=untested_steps, f_min=f_min)
        return contact_forces(p, n, mu, w_ext, c, config=config)
    return jax.jit(jax.vmap(one))


@functools.cache
def random_instances():
    """Grasps on the three test shapes, random weights, disturbances, f_min; numpy float64."""
    rng = np.random.default_rng(11)
    parts = [sample_grasps(shape, rng, COUNT // 3) for shape in ("cylinder", "box", "sphere")]
    p = np.concatenate([a for a, _ in parts])
    n = np.concatenate([b for _, b in parts])
    mu = rng.uniform(0.2, 1.2, COUNT)
    direction = rng.normal(size=(COUNT, 3))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    weight = rng.uniform(0.01, 0.2, (COUNT, 1)) * 9.81 * direction
    w_ext = np.concatenate([weight, rng.normal(size=(COUNT, 3)) * 2e-3], axis=1)
    c = rng.normal(size=(COUNT, 3)) * 3e-3
    f_min = np.where(rng.uniform(size=COUNT) < 0.5, 0.0, rng.uniform(0, 0.3, COUNT))
    return p, n, mu, w_ext, c, f_min


@functools.cache
def clarabel_results(cone):
    p, n, mu, w_ext, c, f_min = random_instances()
    out = [min_norm_forces(*x, cone=cone, f_min=fm)
           for *x, fm in zip(p, n, mu, w_ext, c, f_min, strict=True)]
    return np.array([o[0] for o in out]), np.array([o[2] for o in out])


def solve(cone, dtype, p, n, mu, w_ext, c, f_min=None, untested_steps=None):
    """Solutions of a batch of at most COUNT grasps (``f_min`` per grasp, default 0; None
    untested steps: the backend's default), padded to COUNT rows with copies of the first (the
    padding dropped)."""
    f_min = np.zeros(len(p)) if f_min is None else f_min
    untested_steps = ForceConfig().first_test() if untested_steps is None else untested_steps
    args = [np.asarray(a, dtype) for a in (p, n, mu, w_ext, c, f_min)]
    rows = len(args[0])
    args = [np.concatenate([a, np.repeat(a[:1], COUNT - rows, 0)]) for a in args]
    sol = batch_solver(cone, untested_steps)(*args)
    return jax.tree.map(lambda x: x[:rows], sol)


def check_feasible(forces, p, n, mu, w_ext, c, f_min, cone, facets=8):
    """Independent (NumPy) check of equilibrium, cones and f_min; returns the worst error (N).

    Pyramid facets are built here from `cone_edges` (cross products of consecutive edges).
    """
    worst = 0.0
    for j in range(len(forces)):
        f = forces[j].astype(float)
        wrench = grasp_matrix(p[j], c[j]) @ f.reshape(9) + w_ext[j]
        worst = max(worst, np.abs(wrench[:3]).max(), np.abs(wrench[3:]).max() / 0.02)
        for i in range(3):
            ni = n[j, i] / np.linalg.norm(n[j, i])
            fn = f[i] @ ni
            if cone == "pyramid":
                edges = cone_edges(ni, mu[j], facets)
                normals = np.cross(edges, np.roll(edges, -1, axis=0))
                normals *= np.sign(normals @ ni)[:, None] / np.linalg.norm(normals, axis=1)[:, None]
                friction = np.max(-(normals @ f[i]))
            else:
                friction = np.linalg.norm(f[i] - fn * ni) - mu[j] * fn
            worst = max(worst, friction, f_min[j] - fn)
    return worst


@pytest.mark.parametrize("cone", ["pyramid", "exact"])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_paper_cylinder_forces(cone, dtype):
    """Cylinder 30 mm, 20 g, mu = 1/3, contacts 120 deg apart: each force ~0.207 N."""
    with jax.enable_x64(dtype == np.float64):
        angles = np.deg2rad([0.0, 120.0, 240.0])
        p = np.stack([0.015 * np.cos(angles), 0.015 * np.sin(angles), np.zeros(3)], -1)
        weight = 0.020 * 9.81
        sol = solve(cone, dtype, p[None], -p[None] / 0.015, np.array([1 / 3]),
                    np.array([[0, 0, -weight, 0, 0, 0]]), np.zeros((1, 3)))
        expected = weight / 3 * np.sqrt(1 + 3.0**2)  # tangential mg/3, normal = tangential / mu
        assert sol.forces.dtype == dtype and int(sol.status[0]) == SOLVED
        np.testing.assert_allclose(np.linalg.norm(sol.forces[0], axis=-1), expected, rtol=1e-5)
        np.testing.assert_allclose(expected, 0.2068, atol=1e-4)


@pytest.mark.x64
def test_pyramid_rows_are_the_linearised_constraints():
    """The pyramid's half-spaces, formed directly, are the linearisation of its constraints."""
    p, n, mu, w_ext, c, f_min = (x[::60] for x in random_instances())
    with jax.enable_x64(True):
        for args in zip(p, n / np.linalg.norm(n, axis=-1, keepdims=True), mu, w_ext, c, f_min,
                        strict=True):
            p_i, n_i, mu_i, w_i, c_i, f_min_i = (jnp.asarray(x, jnp.float64) for x in args)
            f0, null, _ = forces._equilibrium_set(p_i, w_i, c_i)
            params = (f0, null, n_i, mu_i, f_min_i)
            values = functools.partial(forces._constraint_values, "pyramid", 8, params)
            a, b = forces._pyramid_rows(8, params)
            a_ref, b_ref = forces._linearise(values, jnp.zeros(3, jnp.float64))
            np.testing.assert_allclose(a, a_ref, atol=1e-12)
            np.testing.assert_allclose(b, b_ref, atol=1e-12)


@pytest.mark.parametrize("cone", ["pyramid", "exact"])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_matches_clarabel(cone, dtype):
    p, n, mu, w_ext, c, f_min = random_instances()
    ref_status, ref_t1 = clarabel_results(cone)
    with jax.enable_x64(dtype == np.float64):
        sol = solve(cone, dtype, p, n, mu, w_ext, c, f_min)
        status, t1 = np.asarray(sol.status), np.asarray(sol.t1, float)
        forces = np.asarray(sol.forces)
    solved, infeasible = ref_status == "Solved", ref_status == "PrimalInfeasible"
    both = solved & (status == SOLVED)
    rel = np.abs(t1[both] - ref_t1[both]) / ref_t1[both]
    print(f"{cone} {dtype.__name__}: clarabel solved {solved.sum()}, infeasible "
          f"{infeasible.sum()}; ours solved {np.mean(status[solved] == SOLVED):.4f} of solved, "
          f"certified {np.mean(status[infeasible] == INFEASIBLE):.4f} of infeasible; "
          f"T1 rel err max {rel.max():.2e} median {np.median(rel):.2e}")
    assert solved.sum() > 300 and infeasible.sum() > 100
    assert np.mean(status[solved] == SOLVED) >= SOLVED_FRACTION[dtype]
    assert rel.max() <= T1_RTOL[dtype]
    assert np.mean(status[infeasible] == INFEASIBLE) >= INFEASIBLE_FRACTION
    # A certificate is never wrong, except in float32 on problems so near infeasibility that
    # the optimal forces are >= 1e3 times the load (clarabel's t1 > WELL_POSED_T1).
    well_posed = solved & ((ref_t1 < WELL_POSED_T1) | (dtype == np.float64))
    assert not np.any(status[well_posed] == INFEASIBLE)
    ours = status == SOLVED
    assert check_feasible(forces[ours], p[ours], n[ours], mu[ours], w_ext[ours], c[ours],
                          f_min[ours], cone) <= FEASIBILITY_ATOL
    finite = np.all(np.isfinite(forces), axis=(1, 2)) & np.isfinite(t1)
    assert np.all(finite), (np.where(~finite), status[~finite], forces[~finite])
    assert set(np.unique(status)) <= {SOLVED, INFEASIBLE, NOT_CONVERGED}


@pytest.mark.parametrize("cone", ["pyramid", "exact"])
def test_untested_steps_change_no_solution(cone):
    """Steps before the first convergence test (the GPU's default) leave converged grasps
    as they are. The same solutions whether every step is tested or none is: bit for bit
    at XLA's default optimisation here, to float32 rounding under the tests' -O0 (another
    program), where an infeasible grasp's last iterate may differ."""
    args = [np.asarray(a, np.float32) for a in random_instances()[:5]]
    tested = solve(cone, np.float32, *args, untested_steps=0)
    status, t1 = np.asarray(tested.status), np.asarray(tested.t1)
    for untested in (8, 32):
        config = ForceConfig(cone=cone, untested_steps=untested)
        other = jax.jit(jax.vmap(functools.partial(contact_forces, config=config)))(*args)
        other_status, other_t1 = np.asarray(other.status), np.asarray(other.t1)
        assert np.mean(status == other_status) >= UNTESTED_STATUS_AGREEMENT
        solved = (status == SOLVED) & (other_status == SOLVED)
        assert solved.sum() > 300
        np.testing.assert_allclose(other_t1[solved], t1[solved], rtol=T1_RTOL[np.float32])
    assert ForceConfig().first_test() == (24 if jax.default_backend() == "gpu" else 0)


@pytest.mark.x64  # float32 input with x64 on
@pytest.mark.parametrize("cone", ["pyramid", "exact"])
def test_spherical_cap_under_gravity_is_infeasible(cone):
    """Fingers on the top cap can only push down; gravity pulls down too."""
    rng = np.random.default_rng(5)
    count = 200
    z = rng.uniform(np.cos(np.pi / 3), 1.0, (count, 3))
    phi = rng.uniform(0, 2 * np.pi, (count, 3))
    rho = np.sqrt(1 - z**2)
    unit = np.stack([rho * np.cos(phi), rho * np.sin(phi), z], -1)
    mu = rng.uniform(0.05, 0.5, count)
    w_ext = np.tile([0, 0, -0.2, 0, 0, 0], (count, 1))
    sol = solve(cone, np.float32, 0.02 * unit, -unit, mu, w_ext, np.zeros((count, 3)))
    assert np.all(np.asarray(sol.status) == INFEASIBLE)
    assert np.all(np.isfinite(np.asarray(sol.forces)))


@functools.cache
def derivatives(cone):
    """One jitted program of a grasp: (outputs (10,), their forward-mode tangent along
    `directions`, reverse-mode grad of t1); one compile instead of three (both cones' tests
    43 -> 36 s on the 2-core CPU)."""
    config = ForceConfig(cone=cone)

    def outputs(args):
        sol = contact_forces(*args, config=config)
        return jnp.concatenate([sol.t1[None], sol.forces.reshape(9)])

    def all_three(args, directions):
        value, tangent = jax.jvp(outputs, (args,), (directions,))
        return value, tangent, jax.grad(lambda a: outputs(a)[0])(args)

    return jax.jit(all_three)


@pytest.mark.parametrize("cone", ["pyramid", "exact"])
def test_gradients_match_finite_differences(cone):
    """d(t1, forces) along random directions of p, n, mu, w_ext: forward mode against central
    differences, and reverse mode (grad t1) against forward mode; float64."""
    p, n, mu, w_ext, c, _ = random_instances()
    ref_status, _ = clarabel_results(cone)
    rng = np.random.default_rng(2)
    h = 1e-6
    with jax.enable_x64(True):
        derive = derivatives(cone)
        for j in np.where(ref_status == "Solved")[0][:6]:
            args = tuple(jnp.asarray(x[j], jnp.float64) for x in (p, n, mu, w_ext, c))
            for k in range(4):
                directions = tuple(jnp.asarray(rng.normal(size=np.shape(a))) if i == k
                                   else jnp.zeros_like(a) for i, a in enumerate(args))
                moved = [tuple(a + s * d for a, d in zip(args, directions, strict=True))
                         for s in (h, -h)]
                fd = (derive(moved[0], directions)[0] - derive(moved[1], directions)[0]) / (2 * h)
                _, forward, reverse = derive(args, directions)
                np.testing.assert_allclose(forward, fd, rtol=GRAD_RTOL,
                                           atol=GRAD_RTOL * float(jnp.max(jnp.abs(fd))))
                np.testing.assert_allclose(jnp.sum(reverse[k] * directions[k]), forward[0],
                                           rtol=1e-9)


def test_degenerate_input_gives_status_and_finite_values():
    angles = np.deg2rad([0.0, 120.0, 240.0])
    p = np.stack([np.cos(angles), np.sin(angles), np.zeros(3)], -1) * 0.015
    n = -p / 0.015
    w = np.array([0, 0, -0.2, 0, 0, 0])
    collinear = p.copy()
    collinear[2] = 0.5 * (p[0] + p[1])
    nan_w = w.copy()
    nan_w[0] = np.nan
    cases = [(collinear, n, 0.5, w), (p, np.zeros((3, 3)), 0.5, w), (p, n, 0.0, w),
             (p, n, np.nan, w), (p, n, 0.5, nan_w), (p * np.inf, n, 0.5, w)]
    args = [np.stack(x).astype(np.float32) for x in zip(*cases, strict=True)]
    sol = solve("pyramid", np.float32, *args, np.zeros((len(cases), 3)))
    assert np.all(np.asarray(sol.status) == DEGENERATE)
    for leaf in jax.tree_util.tree_leaves(sol):
        assert np.all(np.isfinite(np.asarray(leaf)))

    def total(p, n, mu, w):
        out = jax.vmap(contact_forces)(p, n, mu, w, jnp.zeros((len(cases), 3)))
        return jnp.sum(out.t1) + jnp.sum(out.forces)

    grads = jax.jit(jax.grad(total, argnums=(0, 1, 2, 3)))(*args)
    assert all(np.all(np.isfinite(np.asarray(g))) for g in grads)


def test_traced_values_do_not_recompile():
    p, n, mu, w_ext, c, _ = random_instances()

    @jax.jit
    @chex.assert_max_traces(n=1)
    def run(mu, w_ext, config):
        return jax.vmap(lambda *a: contact_forces(*a, config=config))(
            p[:8], n[:8], mu, w_ext, c[:8])

    for scale, f_min, tol in [(1.0, 0.0, 1e-5), (2.0, 0.1, 1e-4), (0.5, 0.05, 1e-6)]:
        config = ForceConfig(f_min=jnp.float32(f_min), tol=jnp.float32(tol))
        run(np.float32(mu[:8] * scale), np.float32(w_ext[:8] * scale), config)


def test_bad_config_raises():
    with pytest.raises(ParameterError, match="cone"):
        ForceConfig(cone="round")
    with pytest.raises(ParameterError, match="facets"):
        ForceConfig(facets=2)
    with pytest.raises(ParameterError, match="iterations"):
        ForceConfig(iterations=0)
    with pytest.raises(ParameterError, match="untested_steps"):
        ForceConfig(iterations=8, untested_steps=9)
