"""The 7-gene chromosome: decoding geometry (Figs. 3-4), bounds and sampling."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxgrasp import chromosome as chrom
from jaxgrasp import shapes
from jaxgrasp.geometry import euler_xyz_to_mat

#: Part of the float64 core that CI runs again with JAX_ENABLE_X64=1.
pytestmark = pytest.mark.x64

#: Tolerances of the default dtype, float32 or float64 (the x64 run); float32 directions come
#: from surface points a few mm from the centre.
TOL = {
    np.dtype(np.float32): dict(direction=1e-3, plane=1e-6, surface=2e-6, point=1e-6, exact=1e-7,
                               frame=1e-5),
    np.dtype(np.float64): dict(direction=1e-10, plane=1e-12, surface=1e-12, point=1e-12,
                               exact=1e-12, frame=1e-12),
}[np.dtype(jnp.zeros(()).dtype)]


def _random_chromosomes(key, n, lo, hi):
    return np.asarray(chrom.sample(key, CYL, n, lo, hi))


CYL = shapes.Cylinder(radius=jnp.asarray(0.015), half_height=jnp.asarray(0.03))
LO, HI = chrom.bounds(CYL)
X = _random_chromosomes(jax.random.key(0), 2000, LO, HI)
DECODED = jax.jit(jax.vmap(lambda c: chrom.decode(CYL, c)))(jnp.asarray(X))


def test_bounds_follow_the_object():
    np.testing.assert_allclose(np.asarray(LO[:3]), [-0.015, -0.015, -0.03])
    np.testing.assert_allclose(np.asarray(HI[:3]), [0.015, 0.015, 0.03])
    np.testing.assert_allclose(np.asarray(LO[6:]), [chrom.DEFAULT_ALPHA_RANGE[0]], rtol=1e-6)
    np.testing.assert_allclose(np.abs(np.asarray(LO[3:6])), np.pi, rtol=1e-6)


def test_samples_are_inside_and_within_bounds():
    assert np.all(X >= np.asarray(LO) - 1e-7) and np.all(X <= np.asarray(HI) + 1e-7)
    inside = jax.vmap(lambda c: chrom.centre_inside(CYL, c))(jnp.asarray(X))
    assert bool(jnp.all(inside))


def test_contacts_lie_on_the_rays_in_the_grasp_plane():
    """P1 on the ray along Y_P, P2 and P3 at ±α about −Y_P, all in the grasp plane."""
    pts, hit = np.asarray(DECODED.points), np.asarray(DECODED.hit)
    assert hit.all(), "rays from an interior centre always leave a convex object"
    for x, p in zip(X[:300], pts[:300], strict=True):
        frame = np.asarray(euler_xyz_to_mat(jnp.asarray(x[3:6])))
        x_p, y_p, z_p = frame.T
        rel = p - x[:3]
        np.testing.assert_allclose(rel @ z_p, 0, atol=TOL["plane"])  # in the grasp plane
        d = rel / np.linalg.norm(rel, axis=1, keepdims=True)
        np.testing.assert_allclose(d[0], y_p, atol=TOL["direction"])
        # The line I_AL–P1 is the median of P2 and P3: symmetric about -Y_P by ±α.
        np.testing.assert_allclose(d[1] @ -y_p, np.cos(x[6]), atol=TOL["direction"])
        np.testing.assert_allclose(d[2] @ -y_p, np.cos(x[6]), atol=TOL["direction"])
        np.testing.assert_allclose(d[1] @ x_p, -(d[2] @ x_p), atol=TOL["direction"])


def test_contacts_are_on_the_surface_with_outward_normals():
    pts, nrm = np.asarray(DECODED.points), np.asarray(DECODED.normals)
    sdf = np.asarray(jax.vmap(jax.vmap(CYL.sdf))(jnp.asarray(pts)))
    np.testing.assert_allclose(sdf, 0, atol=TOL["surface"])
    outward = np.einsum("nkj,nkj->nk", nrm, pts - X[:, None, :3])
    assert np.all(outward > 0), "an exit point's normal points away from the centre"


def test_paper_equilateral_grasp():
    """Centre on the axis, horizontal plane, α = 60°: three side contacts 120° apart."""
    x = jnp.asarray([0.0, 0.0, 0.0, 0.0, 0.0, np.pi / 2, np.pi / 3])
    c = chrom.decode(CYL, x)
    pts = np.asarray(c.points)
    np.testing.assert_allclose(np.hypot(pts[:, 0], pts[:, 1]), 0.015, atol=TOL["point"])
    np.testing.assert_allclose(pts[:, 2], 0, atol=TOL["exact"])
    expected = np.radians([180, 60, -60])
    az = np.arctan2(pts[:, 1], pts[:, 0])
    np.testing.assert_allclose(np.cos(az - expected), 1, atol=TOL["exact"])


def test_frame_angles_invert_the_rotation():
    rng = np.random.default_rng(0)
    phis = rng.uniform(-np.pi, np.pi, (50, 3)) * [1, 0.49, 1]
    rots = np.stack([np.asarray(euler_xyz_to_mat(jnp.asarray(phi))) for phi in phis])
    np.testing.assert_allclose(chrom.frame_angles(rots), phis, atol=TOL["frame"])  # batched
    # At gimbal lock (φ2 = ±90°) only the rotation is defined: the angles must rebuild it.
    for phi in ([0.7, np.pi / 2, -0.4], [-1.2, -np.pi / 2, 2.0], [0.3, np.pi / 2 - 1e-7, 0.1]):
        rot = np.asarray(euler_xyz_to_mat(jnp.asarray(phi)))
        back = np.asarray(euler_xyz_to_mat(chrom.frame_angles(rot)))
        np.testing.assert_allclose(back, rot, atol=TOL["frame"])


def test_cup_opening_is_a_miss():
    """A ray up out of the cup's cavity leaves through the opening: no contact."""
    cup = shapes.Cup.default()
    centre_in_cavity = jnp.asarray([0.0, 0.0, 0.01, np.pi / 2, 0.0, 0.0, np.pi / 3])
    c = chrom.decode(cup, centre_in_cavity)  # Y_P = +z
    assert not bool(c.hit[0])
