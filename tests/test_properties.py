"""Property tests (hypothesis): random objects, poses, μ and chromosomes through `evaluate`;
random contacts, normals, loads and μ through `forces.contact_forces`.

Compile cost stays bounded: every `evaluate` call is one chunk of `fitness.CHUNK` rows, so each
shape kind compiles `evaluate_batch` once (when its base problem is built) and every example
reuses it (sizes, pose, mass and μ are traced; checked with the jit cache size). The force
solver runs on fixed batches of `FORCE_BATCH`. Examples are derandomised for CI.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxgrasp import chromosome as chrom
from jaxgrasp import fitness, objects
from jaxgrasp.forces import DEGENERATE, SOLVED, ForceConfig, contact_forces
from jaxgrasp.problem import make_problem

KINDS = ("sphere", "cylinder", "box", "capsule", "ellipsoid")
#: Independent check of SOLVED forces: 3x the solver's tolerance √eps / 10 (1e-4 in float32,
#: 4.5e-9 in float64), relative to Σ|f_i| + |F_ext| + f_min (≥ the solver's |f0| scale) and,
#: for torques, also to the largest lever arm (≥ the solver's RMS length).
REL_TOL = {np.dtype(d): 0.3 * np.sqrt(np.finfo(d).eps) for d in (np.float32, np.float64)}
FORCE_BATCH = 64
PROPERTY_SETTINGS = settings(
    max_examples=6, deadline=None, derandomize=True, database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
#: Forbidden regions per kind (the cylinder's caps come with the session fixture). The box's
#: top and bottom are those of `test_paper`'s parallelepiped: one compiled evaluator for both.
REGIONS = {"box": (objects.caps(),)}


def _dtype():
    return jnp.zeros(()).dtype


# ----------------------------------------------------------------------------- strategies


def _mm(lo, hi):
    return st.floats(lo * 1e-3, hi * 1e-3)


def _sizes(kind):
    if kind == "sphere":
        return st.fixed_dictionaries({"radius": _mm(6, 40)})
    if kind in ("cylinder", "capsule"):
        return st.fixed_dictionaries({"radius": _mm(6, 35), "height": _mm(8, 100)})
    return st.fixed_dictionaries({"size": st.tuples(*[_mm(10, 80)] * 3)})


_unit = st.floats(-1.0, 1.0)
_quats = st.one_of(
    st.just((1.0, 0.0, 0.0, 0.0)),
    st.tuples(_unit, _unit, _unit, _unit).filter(lambda q: np.linalg.norm(q) > 0.1),
)
#: Arbitrary chromosome rows: NaN, ±inf, huge and tiny values included.
_wild_rows = st.lists(
    st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=7, max_size=7),
    max_size=6,
)


def _object_draws(kind):
    return st.fixed_dictionaries({
        "sizes": _sizes(kind),
        "offset": st.tuples(*[_mm(-15, 15)] * 3),
        "quat": _quats,
        "mu": st.floats(0.01, 2.0),
        "mass": st.floats(0.005, 0.3),
    })


# ----------------------------------------------------------------------------- evaluate


@pytest.fixture(scope="module")
def base_problems(lms, cylinder_problem):
    """One problem per shape kind (each compiles `evaluate_batch` once), cylinder's bounds."""
    built = {"cylinder": cylinder_problem}
    bounds = (np.asarray(cylinder_problem.t_lo), np.asarray(cylinder_problem.t_hi))

    def get(kind):
        if kind not in built:
            obj = objects.make_object(kind, pos=np.asarray(lms.grasp_centre),
                                      forbidden=REGIONS.get(kind, ()))
            built[kind] = make_problem(lms, obj, t_bounds=bounds)
        return built[kind]

    return get


def _problem_at(lms, base, kind, draw):
    """`base` with the drawn object (sizes, pose, μ, mass) and its gene bounds."""
    obj = objects.make_object(
        kind, **draw["sizes"], pos=np.asarray(lms.grasp_centre) + draw["offset"],
        quat=draw["quat"], mu=draw["mu"], mass=draw["mass"], forbidden=base.obj.forbidden,
    )
    lo, hi = chrom.bounds(obj.shape)
    return base.replace(obj=obj, gene_lo=lo, gene_hi=hi)


def _chromosomes(problem, seed, wild):
    """One chunk of rows: `wild`, degenerate α / centres, GA-like, uniform, out of bounds."""
    n = fitness.CHUNK
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(problem.gene_lo, float), np.asarray(problem.gene_hi, float)
    mid, span = 0.5 * (lo + hi), hi - lo
    # α = π puts all three contacts at P1, α = 0 puts P2 on P3, α = π/2 makes them collinear
    special = np.tile(mid, (6, 1))
    special[:4, 6] = [np.pi, 0.0, np.pi / 2, -np.pi / 4]
    special[4, :3] = hi[:3]  # the corner of the bounding box: outside a round object
    special[5, :6] = 0.0
    near = np.asarray(chrom.sample(jax.random.key(seed), problem.obj.shape, n // 2,
                                   problem.gene_lo, problem.gene_hi, problem.nominal_angles,
                                   problem.angle_spread))
    uniform = rng.uniform(lo, hi, (n // 4, 7))
    outside = rng.uniform(lo - span, hi + span, (n, 7))
    rows = np.concatenate([np.asarray(wild, float).reshape(-1, 7), special, near, uniform,
                           outside])
    return rows[:n]


def assert_equilibrium_and_cones(f, p, n_in, mu, w_ext, c, f_min, tol):
    """Forces f (K, 3, 3) at points p (K, 3, 3) with inward normals n_in balance the wrench
    w_ext (K, 6) about c (K, 3) and lie in their cones (K,) with normal force >= f_min, to
    `tol` relative to the force scale Σ|f_i| + |F_ext| + f_min (torques: times the lever;
    cones: times √(1 + μ²), as the solver scales its cone rows)."""
    n_in = n_in / np.linalg.norm(n_in, axis=-1, keepdims=True)
    arm = p - c[:, None]
    scale = np.linalg.norm(f, axis=-1).sum(-1) + np.linalg.norm(w_ext[:, :3], axis=-1) + f_min
    lever = np.linalg.norm(arm, axis=-1).max(-1)
    force_err = np.linalg.norm(f.sum(1) + w_ext[:, :3], axis=-1)
    torque_err = np.linalg.norm(np.cross(arm, f).sum(1) + w_ext[:, 3:], axis=-1)
    assert np.all(force_err <= tol * scale), (force_err / scale).max()
    assert np.all(torque_err <= tol * scale * lever), (torque_err / (scale * lever)).max()
    fn = np.einsum("kix,kix->ki", f, n_in)
    ft = np.linalg.norm(f - fn[..., None] * n_in, axis=-1)
    assert np.all(fn >= f_min - tol * scale[:, None]), (fn - f_min).min()
    slack = tol * scale[:, None] * np.sqrt(1 + mu[:, None] ** 2)
    assert np.all(ft <= mu[:, None] * fn + slack), (ft - mu[:, None] * fn).max()


def check_evaluation(problem, ev):
    """No NaN; reasons exactly on the infeasible rows; fitness finite exactly when feasible;
    feasible rows closed and solved; SOLVED forces in equilibrium and in the cones."""
    for name, leaf in ev._asdict().items():
        arr = np.asarray(leaf)
        if np.issubdtype(arr.dtype, np.floating):
            assert not np.isnan(arr).any(), name
    feasible, reasons = np.asarray(ev.feasible), np.asarray(ev.reasons)
    fit = np.asarray(ev.fitness)
    np.testing.assert_array_equal(reasons != 0, ~feasible)
    assert np.all(reasons < 1 << len(fitness.REASONS))
    np.testing.assert_array_equal(np.isfinite(fit), feasible)
    assert np.all(fit[~feasible] == np.inf)
    solved = np.asarray(ev.qp_status) == SOLVED
    assert np.all(solved[feasible]) and np.all(np.asarray(ev.force_closure)[feasible])
    wrench, com = (np.asarray(a, float) for a in fitness.external_wrench(problem))
    k = int(solved.sum())
    assert_equilibrium_and_cones(
        np.asarray(ev.forces, float)[solved], np.asarray(ev.contacts_hand, float)[solved],
        -np.asarray(ev.normals_hand, float)[solved], np.full(k, float(problem.obj.mu)),
        np.tile(wrench, (k, 1)), np.tile(com, (k, 1)), float(problem.force_config.f_min),
        REL_TOL[np.dtype(problem.gene_lo.dtype)])
    return feasible, solved


@pytest.mark.parametrize("kind", [
    pytest.param(k, marks=pytest.mark.x64 if k == "cylinder" else pytest.mark.slow)
    for k in KINDS])  # the cylinder's kernel is the session's; each other kind compiles one
def test_evaluate_invariants(lms, base_problems, kind):
    base = base_problems(kind)
    compiled = fitness.evaluate_batch._cache_size()
    seen = {"solved": 0, "rows": 0}

    @PROPERTY_SETTINGS
    @given(draw=_object_draws(kind), seed=st.integers(0, 2**31 - 1), wild=_wild_rows)
    def run(draw, seed, wild):
        problem = _problem_at(lms, base, kind, draw)
        x = _chromosomes(problem, seed, wild)
        ev = fitness.evaluate(problem, x)
        _, solved = check_evaluation(problem, ev)
        seen["solved"] += int(solved.sum())
        seen["rows"] += len(x)
        # the wild rows that are out of bounds or not finite are never feasible
        w = np.asarray(wild, float).reshape(-1, 7)
        bad = ~np.all(np.isfinite(w), 1) | np.any((w < np.asarray(problem.gene_lo))
                                                 | (w > np.asarray(problem.gene_hi)), 1)
        assert not np.any(np.asarray(ev.feasible)[: len(w)][bad])

    run()
    assert fitness.evaluate_batch._cache_size() == compiled  # no example recompiled
    assert seen["solved"] > 0.05 * seen["rows"], seen  # the equilibrium check had cases


@pytest.mark.x64
def test_far_grasp_centre_and_far_object_give_no_nan(cylinder_problem):
    """Regressions found here: a finite grasp centre 3.3e6 m away (every ray misses, the IK
    aimed at it) and an object 1e7 m away overflowed the float32 IK into NaN joints."""
    p = cylinder_problem
    x = np.tile(np.asarray(0.5 * (p.gene_lo + p.gene_hi)), (2, 1))
    x[1, 2] = 3.3e6
    far = p.replace(obj=dataclasses.replace(p.obj, pos=p.obj.pos + jnp.asarray([0, 0, 1e7],
                                                                             p.obj.pos.dtype)))
    for problem in (p, far):
        ev = fitness.evaluate(problem, x)
        check_evaluation(problem, ev)
    bits = np.asarray(fitness.evaluate(p, x).reasons)[1]
    assert bits & fitness.REASON_BIT["centre_outside"] and bits & fitness.REASON_BIT["ray_miss"]
    assert not np.asarray(ev.feasible).any()


# ----------------------------------------------------------------------------- contact forces


@functools.cache
def _force_solver(cone):
    def one(p, n, mu, w, c, f_min):
        return contact_forces(p, n, mu, w, c, config=ForceConfig(cone=cone, f_min=f_min))

    return jax.jit(jax.vmap(one, in_axes=(0, 0, 0, 0, 0, None)))


def _random_grasps(seed, noise, load, torque, mu_range):
    """FORCE_BATCH grasps: points 3–50 mm from a centre, normals inward plus `noise`; the
    first 8 rows are degenerate (coincident / collinear points, zero or NaN normals, μ ≤ 0,
    NaN load). Returns (p, n_in, mu, w_ext, c) in float64 and the degenerate mask."""
    rng = np.random.default_rng(seed)
    b = FORCE_BATCH
    centre = rng.normal(size=(b, 1, 3)) * 0.05
    u = rng.normal(size=(b, 3, 3))
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    p = centre + rng.uniform(3e-3, 5e-2, (b, 3, 1)) * u
    n = -u + noise * rng.normal(size=(b, 3, 3))
    mu = rng.uniform(*mu_range, b)
    direction = rng.normal(size=(b, 3))
    w_ext = np.concatenate([load * direction, torque * rng.normal(size=(b, 3))], axis=1)
    c = centre[:, 0] + rng.normal(size=(b, 3)) * 0.02
    bad = np.zeros(b, bool)
    bad[:8] = True
    p[0] = p[0, :1]  # three contacts at one point
    p[1, 2] = 0.3 * p[1, 0] + 0.7 * p[1, 1]  # collinear
    p[2, 1] = p[2, 0]  # two coincide
    n[3] = 0.0
    n[4, 1, 0] = np.nan
    mu[5], mu[6] = 0.0, -0.5
    w_ext[7, 2] = np.inf
    return (p, n, mu, w_ext, c), bad


@pytest.mark.x64
@pytest.mark.parametrize("cone", ["pyramid", "exact"])
@PROPERTY_SETTINGS
@given(seed=st.integers(0, 2**31 - 1), noise=st.sampled_from([0.0, 0.3, 1.0, 3.0]),
       load=st.floats(0.0, 20.0), torque=st.floats(0.0, 0.5), f_min=st.floats(0.0, 1.0),
       mu_range=st.sampled_from([(0.01, 0.2), (0.2, 1.0), (1.0, 3.0)]))
def test_contact_forces_invariants(cone, seed, noise, load, torque, f_min, mu_range):
    dtype = _dtype()
    tol = REL_TOL[np.dtype(dtype)]
    args, bad = _random_grasps(seed, noise, load, torque, mu_range)
    sol = _force_solver(cone)(*(jnp.asarray(a, dtype) for a in args), jnp.asarray(f_min, dtype))
    for leaf in jax.tree.leaves(sol):
        assert np.all(np.isfinite(np.asarray(leaf)))
    status = np.asarray(sol.status)
    forces = np.asarray(sol.forces, float)
    assert np.all((status >= SOLVED) & (status <= DEGENERATE))
    assert np.all(status[bad] == DEGENERATE), status[bad]
    degenerate = status == DEGENERATE
    assert np.all(forces[degenerate] == 0) and np.all(np.asarray(sol.t1)[degenerate] == 0)
    np.testing.assert_allclose(np.asarray(sol.t1, float), 0.5 * (forces**2).sum((1, 2)),
                               rtol=10 * tol, atol=0)
    assert np.all(np.asarray(sol.residual) >= 0)

    solved = status == SOLVED
    assert np.all(np.asarray(sol.residual)[solved] <= np.sqrt(np.finfo(dtype).eps) / 10)
    assert_equilibrium_and_cones(forces[solved], *(a[solved] for a in args), f_min, tol)


# ----------------------------------------------------------------------------- float32 under x64


def _float64_values(fn, *args) -> list[str]:
    """Primitives in `fn`'s jaxpr, traced with x64 enabled, that make a (non-weak) float64."""
    with jax.enable_x64(True):
        closed = jax.make_jaxpr(fn)(*args)
    found, todo = [], [closed.jaxpr]
    while todo:
        jaxpr = todo.pop()
        for eqn in jaxpr.eqns:
            found += [str(eqn.primitive) for v in eqn.outvars
                      if v.aval.dtype == np.float64 and not v.aval.weak_type]
            for value in eqn.params.values():
                for sub in value if isinstance(value, tuple | list) else (value,):
                    sub = getattr(sub, "jaxpr", sub)  # a ClosedJaxpr's Jaxpr
                    todo += [sub] if hasattr(sub, "eqns") else []
    return found


def _as_float32(tree):
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float32)
                        if np.issubdtype(np.asarray(x).dtype, np.floating) else x, tree)


@pytest.mark.x64
def test_float32_stays_float32_under_x64(cylinder_problem):
    """With x64 on, float32 input computes in float32 throughout (no float64 intermediate):
    the whole evaluator, both force cones, and every analytic shape's queries."""
    p32 = _as_float32(cylinder_problem)
    x = jnp.asarray(0.5 * (p32.gene_lo + p32.gene_hi))
    assert _float64_values(fitness.evaluate_one, p32, x) == []
    p, n = jnp.asarray(np.eye(3), jnp.float32), -jnp.asarray(np.eye(3), jnp.float32)
    w, c, mu = jnp.zeros(6, jnp.float32), jnp.zeros(3, jnp.float32), jnp.float32(0.5)
    exact = functools.partial(contact_forces, config=ForceConfig(cone="exact"))
    assert _float64_values(exact, p, n, mu, w, c) == []
    probe = (jnp.asarray([0.01, 0.02, 0.03], jnp.float32), jnp.asarray([0, 0, -1], jnp.float32))

    def queries(s, a, b):
        return (s.ray_cast(a, b), s.sdf(a), s.normal(a), s.segment_distance(a, b), s.volume(),
                s.com(), s.aabb(), s.bounding_radius())

    for kind in (*KINDS, "cup"):
        shape = _as_float32(objects.make_object(kind).shape)
        assert _float64_values(queries, shape, *probe) == [], kind
