"""Force closure against independent references (clarabel SOCP, qhull Ferrari-Canny)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from reference_grasp import exact_closure_margins, ferrari_canny_l1, sample_grasps

from jaxgrasp.closure import force_closure

closure_batch = jax.jit(jax.vmap(force_closure))

SHAPES = ("cylinder", "box", "sphere")
LENGTH = 0.02  # characteristic length of the test shapes (m), scales torques
REF_TOL = 1e-7  # clarabel's t* above this is force closure
AGREEMENT = 0.999  # fraction of identical verdicts required against the exact-cone SOCP
BAND = 2e-3  # every disagreement has both |t*| and |margin| below this
#: Round-off of the margin under rigid transforms, in the default dtype (float64: the x64 run).
MARGIN_TOL = {np.dtype(np.float32): 2e-5, np.dtype(np.float64): 1e-12}[jnp.zeros(()).dtype]


def random_mu(rng, count):
    """A mix of friction coefficients, 0.05 to 1.5, log-uniform."""
    return np.exp(rng.uniform(np.log(0.05), np.log(1.5), count))


def random_rotations(rng, count):
    q, r = np.linalg.qr(rng.normal(size=(count, 3, 3)))
    q = q * np.sign(np.diagonal(r, axis1=1, axis2=2))[:, None, :]
    return q * np.linalg.det(q)[:, None, None]


@pytest.mark.slow
@pytest.mark.parametrize("shape", SHAPES)
def test_verdicts_match_exact_cone_socp(shape):
    rng = np.random.default_rng(SHAPES.index(shape))
    count = 20_000
    p, n = sample_grasps(shape, rng, count)
    mu = random_mu(rng, count)
    fc, margin = map(np.asarray, closure_batch(p.astype(np.float32), n.astype(np.float32),
                                                mu.astype(np.float32)))
    t_star = np.concatenate([
        exact_closure_margins(p[k : k + 100], n[k : k + 100], mu[k : k + 100], LENGTH)
        for k in range(0, count, 100)
    ])
    reference = t_star > REF_TOL
    agree = np.mean(fc == reference)
    wrong = fc != reference
    band = max(np.max(np.abs(t_star[wrong]), initial=0), np.max(np.abs(margin[wrong]), initial=0))
    print(f"{shape}: force-closure rate {reference.mean():.3f}, agreement {agree:.5f}, "
          f"{wrong.sum()} disagreements within band {band:.2e}")
    assert 0.05 < reference.mean() < 0.95  # the sample mixes both verdicts
    assert agree >= AGREEMENT
    assert band <= BAND


@pytest.mark.slow
def test_ferrari_canny_brackets_the_exact_cone():
    """Inscribed pyramid closure implies ours, which implies circumscribed pyramid closure."""
    rng = np.random.default_rng(7)
    facets, inscribed_to_exact = 8, 1 / np.cos(np.pi / 8)
    for shape in SHAPES:
        p, n = sample_grasps(shape, rng, 150)
        mu = random_mu(rng, 150)
        fc, _ = map(np.asarray, closure_batch(p, n, mu))
        c = np.zeros(3)
        inner = np.array([ferrari_canny_l1(a, b, m, c, facets, LENGTH)
                          for a, b, m in zip(p, n, mu, strict=True)])
        outer = np.array([ferrari_canny_l1(a, b, m * inscribed_to_exact, c, facets, LENGTH)
                          for a, b, m in zip(p, n, mu, strict=True)])
        print(f"{shape}: inscribed-pyramid FC {np.mean(inner > 0):.3f}, ours {fc.mean():.3f}, "
              f"circumscribed {np.mean(outer > 0):.3f}")
        assert np.all(fc[inner > 1e-6]), shape
        assert np.all(outer[fc] > -1e-6), shape


@pytest.mark.x64
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_cylinder_equator_120_degrees_closes_for_every_mu(dtype):
    with jax.enable_x64(dtype == np.float64):
        angles = np.deg2rad([0.0, 120.0, 240.0])
        p = np.stack([0.015 * np.cos(angles), 0.015 * np.sin(angles), np.zeros(3)], -1)
        mus = np.geomspace(1e-3, 2.0, 16).astype(dtype)
        fc, margin = closure_batch(np.broadcast_to(p, (16, 3, 3)).astype(dtype),
                                   np.broadcast_to(-p / 0.015, (16, 3, 3)).astype(dtype), mus)
        assert margin.dtype == dtype
        assert np.all(fc) and np.all(np.diff(np.asarray(margin)) > 0)


@pytest.mark.x64
def test_contacts_on_a_spherical_cap_do_not_close():
    """Polar angles <= 60 deg and mu < cot 60 deg: every force pushes toward -z."""
    rng = np.random.default_rng(3)
    count = 4000
    z = rng.uniform(np.cos(np.pi / 3), 1.0, (count, 3))
    phi = rng.uniform(0, 2 * np.pi, (count, 3))
    rho = np.sqrt(1 - z**2)
    unit = np.stack([rho * np.cos(phi), rho * np.sin(phi), z], -1)
    mu = rng.uniform(0.01, 0.999 / np.tan(np.pi / 3), count)
    fc, margin = closure_batch(0.02 * unit, -unit, mu)
    assert not np.any(fc)
    assert np.all(np.isfinite(margin))


@pytest.mark.x64
def test_invariant_under_rigid_transforms_and_monotone_in_mu():
    rng = np.random.default_rng(4)
    count = 3000
    p, n = sample_grasps("sphere", rng, count)
    mu = random_mu(rng, count)
    rot = random_rotations(rng, count)
    shift = rng.normal(size=(count, 1, 3)) * 0.1
    fc, margin = map(np.asarray, closure_batch(p, n, mu))
    fc_moved, margin_moved = map(np.asarray, closure_batch(
        np.einsum("bij,bkj->bki", rot, p) + shift, np.einsum("bij,bkj->bki", rot, n), mu))
    np.testing.assert_allclose(margin_moved, margin, atol=MARGIN_TOL)
    assert np.mean(fc_moved == fc) >= 0.9995  # flips only where |margin| ~ round-off
    assert np.all(np.abs(margin[fc_moved != fc]) < MARGIN_TOL / 2)

    ladder = np.geomspace(0.02, 3.0, 8)
    fc_ladder = np.stack([np.asarray(closure_batch(p, n, np.full(count, m))[0]) for m in ladder])
    assert np.all(np.diff(fc_ladder.astype(int), axis=0) >= 0)


@pytest.mark.x64
def test_degenerate_input_is_not_closure_and_finite():
    angles = np.deg2rad([0.0, 120.0, 240.0])
    good_p = np.stack([np.cos(angles), np.sin(angles), np.zeros(3)], -1) * 0.015
    good_n = -good_p / 0.015
    collinear = good_p.copy()
    collinear[2] = 0.5 * (collinear[0] + collinear[1])
    coincident = good_p.copy()
    coincident[1] = coincident[0]
    zero_normal = good_n.copy()
    zero_normal[0] = 0.0
    nan_p = good_p.copy()
    nan_p[1, 2] = np.nan
    cases = [
        (collinear, good_n, 0.5), (coincident, good_n, 0.5), (good_p, zero_normal, 0.5),
        (nan_p, good_n, 0.5), (good_p, good_n, np.nan), (good_p, good_n, 0.0),
        (good_p, good_n, -0.3), (good_p, np.full((3, 3), np.inf), 0.5),
    ]
    p, n, mu = (np.stack(x).astype(np.float32) for x in zip(*cases, strict=True))
    fc, margin = closure_batch(p, n, mu)
    assert not np.any(fc)
    assert np.all(np.isfinite(margin))

    def total_margin(p, n, mu):
        return jnp.sum(jax.vmap(force_closure)(p, n, mu)[1])

    grads = jax.jit(jax.grad(total_margin, argnums=(0, 1, 2)))(p, n, mu)
    assert all(np.all(np.isfinite(g)) for g in grads)


def test_margin_gradient_matches_central_differences():
    """d margin / d(p, n, mu) along random directions on random force-closure grasps: reverse
    mode (the winning candidate's custom JVP) against central differences, float64."""
    rng = np.random.default_rng(7)
    p, n = sample_grasps("cylinder", rng, 4000)
    mu = random_mu(rng, 4000)
    with jax.enable_x64(True):
        fc, margin = map(np.asarray, jax.jit(jax.vmap(force_closure))(p, n, mu))
        picked = np.where(fc & (margin > 0.02))[0][:8]
        assert len(picked) == 8
        margin_of = jax.jit(lambda p, n, mu: force_closure(p, n, mu)[1])
        grad = jax.jit(jax.grad(margin_of, argnums=(0, 1, 2)))
        h = 1e-6
        for j in picked:
            args = tuple(jnp.asarray(x[j], jnp.float64) for x in (p, n, mu))
            d = tuple(jnp.asarray(rng.normal(size=np.shape(a))) for a in args)
            fd = (margin_of(*(a + h * v for a, v in zip(args, d, strict=True)))
                  - margin_of(*(a - h * v for a, v in zip(args, d, strict=True)))) / (2 * h)
            along = sum(jnp.sum(g * v) for g, v in zip(grad(*args), d, strict=True))
            np.testing.assert_allclose(along, fd, rtol=1e-5, atol=1e-7)
