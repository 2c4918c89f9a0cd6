"""The paper's 7-gene grasp chromosome: bounds, sampling and decoding to contacts.

A chromosome is `(X, Y, Z, φ1, φ2, φ3, α)` in the object frame (§2.3, Figs. 3–5):

* `(X, Y, Z)`: the grasp centre I_AL, inside the object;
* `φ1, φ2, φ3`: the grasp-plane frame R_P = Rz(φ3)·Ry(φ2)·Rx(φ1), rotations about the
  object's fixed X, Y and Z axes; Z_P is the plane's normal, Y_P the thumb's line;
* `α`: the half-angle between the lines of action of P2 and P3.

Decoding casts three rays from I_AL in the grasp plane: P1 (the thumb in the paper) where the
ray along Y_P leaves the object, P2 and P3 where the rays at ±α about −Y_P leave it, so that
the line I_AL–P1 is their median (Fig. 4). "Leaves" is found from outside: a ray cast back
towards I_AL from beyond the object, so the contact is the outermost surface point along the
line; a hit beyond I_AL (no exit on that side, e.g. a cup's opening) counts as a miss.

α is bounded by `alpha_range` (default 15°–75°): α sets how far apart P2 and P3 are, which the
abduction joints of the two fingers must provide; candidates the abduction cannot reach are
rejected later by IK and joint limits, so the bound only keeps the GA off degenerate grasps
(2α → 0: P2 = P3; 2α → 180°: P2, P3, P1 collinear).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import shapes
from jaxgrasp.geometry import euler_xyz_to_mat

GENE_NAMES = ("x", "y", "z", "phi1", "phi2", "phi3", "alpha")
#: Which genes are angles that wrap (the GA interpolates them on the short arc).
PERIODIC = np.array([False, False, False, True, True, True, False])
DEFAULT_ALPHA_RANGE = (np.pi / 12, 5 * np.pi / 12)


class Contacts(NamedTuple):
    """Three decoded contacts in the object frame.

    points: Shape (3, 3), surface points P1, P2, P3.
    normals: Shape (3, 3), outward unit surface normals there.
    hit: Shape (3,), whether each ray found its exit point.
    """

    points: jnp.ndarray
    normals: jnp.ndarray
    hit: jnp.ndarray


def solid(shape):
    """The filled volume a grasp centre must lie in (a cup counts with its cavity)."""
    if isinstance(shape, shapes.Cup):
        return shapes.Cylinder(radius=shape.radius, half_height=shape.half_height)
    return shape


def bounds(shape, alpha_range=DEFAULT_ALPHA_RANGE) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Gene bounds `(lo, hi)`: the centre in the shape's box, angles in [-π, π], α in range.

    Shape: (7,), (7,).
    """
    box_lo, box_hi = solid(shape).aabb()
    pi = jnp.full(3, jnp.pi, dtype=box_lo.dtype)
    a = jnp.asarray(alpha_range, dtype=box_lo.dtype)
    return (
        jnp.concatenate([box_lo, -pi, a[:1]]),
        jnp.concatenate([box_hi, pi, a[1:]]),
    )


def ray_directions(chromosome: jnp.ndarray) -> jnp.ndarray:
    """Unit directions of the rays to P1, P2, P3 in the object frame. Shape: (3, 3)."""
    frame = euler_xyz_to_mat(chromosome[3:6])
    x_p, y_p = frame[:, 0], frame[:, 1]
    ca, sa = jnp.cos(chromosome[6]), jnp.sin(chromosome[6])
    return jnp.stack([y_p, -ca * y_p + sa * x_p, -ca * y_p - sa * x_p])


def plane_normal(chromosome: jnp.ndarray) -> jnp.ndarray:
    """Z_P, the grasp plane's unit normal in the object frame. Shape: (3,)."""
    return euler_xyz_to_mat(chromosome[3:6])[:, 2]


def centre_inside(shape, chromosome: jnp.ndarray) -> jnp.ndarray:
    """Whether the grasp centre I_AL lies inside the (solid) object. Shape: ()."""
    return solid(shape).sdf(chromosome[:3]) <= 0


def _exit(shape, centre, direction, reach):
    hit = shape.ray_cast(centre + reach * direction, -direction)
    beyond_centre = hit.t > reach
    found = hit.hit & ~beyond_centre
    return (
        jnp.where(found, hit.point, centre),
        jnp.where(found, hit.normal, jnp.zeros_like(hit.normal)),
        found,
    )


def decode(shape, chromosome: jnp.ndarray) -> Contacts:
    """Contacts P1, P2, P3 of one chromosome on `shape` (object frame)."""
    centre = chromosome[:3]
    reach = 2 * solid(shape).bounding_radius() + jnp.linalg.norm(centre)
    directions = ray_directions(chromosome)
    points, normals, hit = jax.vmap(lambda d: _exit(shape, centre, d, reach))(directions)
    return Contacts(points=points, normals=normals, hit=hit)


def frame_angles(rot):
    """(φ1, φ2, φ3) of rotation matrices R = Rz(φ3)·Ry(φ2)·Rx(φ1). Shape: (..., 3, 3) → (..., 3).

    At gimbal lock (φ2 = ±90°, where only φ3 ∓ φ1 is defined) φ1 is 0. NumPy in, NumPy out
    (float64 on the host); anything else goes through jax.numpy (traceable).
    """
    xp = np if isinstance(rot, np.ndarray) else jnp
    rot = xp.asarray(rot)
    c2 = xp.hypot(rot[..., 0, 0], rot[..., 1, 0])  # |cos φ2|
    locked = c2 < 10 * xp.finfo(rot.dtype).eps  # there the error of φ1 = 0 is about c2
    return xp.stack([
        xp.where(locked, 0.0, xp.arctan2(rot[..., 2, 1], rot[..., 2, 2])),
        xp.arctan2(-rot[..., 2, 0], c2),
        xp.where(locked, xp.arctan2(-rot[..., 0, 1], rot[..., 1, 1]),
                 xp.arctan2(rot[..., 1, 0], rot[..., 0, 0])),
    ], axis=-1)


def sample(
    key: jax.Array, shape, n: int, lo: jnp.ndarray, hi: jnp.ndarray,
    prior_angles: jnp.ndarray | None = None, spread: jnp.ndarray | float = jnp.inf,
) -> jnp.ndarray:
    """`n` chromosomes: centres uniform inside the object, α uniform, plane angles uniform or
    around `prior_angles`.

    With a finite `spread` (rad), the angles are `prior_angles + spread · N(0, 1)`, wrapped:
    a grasp-plane frame near the hand's nominal one (`problem.nominal_angles`), which raises
    the share of reachable grasps from well under 1 % to a usable fraction. `spread = inf`
    is the paper's uniform draw. Centres are redrawn (4 tries) until inside the object;
    centres still outside stay as drawn and are rejected by the evaluator (reason
    `centre_outside`). Shape: (n, 7).
    """
    tries = 4
    k_genes, k_centres, k_angles = jax.random.split(key, 3)
    genes = jax.random.uniform(k_genes, (n, 7), lo.dtype, lo, hi)
    if prior_angles is not None:
        noise = jax.random.normal(k_angles, (n, 3), lo.dtype)
        near = prior_angles + jnp.where(jnp.isfinite(spread), spread, 0) * noise
        near = jnp.mod(near + jnp.pi, 2 * jnp.pi) - jnp.pi
        genes = genes.at[:, 3:6].set(jnp.where(jnp.isfinite(spread), near, genes[:, 3:6]))
    centres = jax.random.uniform(k_centres, (tries, n, 3), lo.dtype, lo[:3], hi[:3])
    candidates = jnp.concatenate([genes[None, :, :3], centres])
    inside = jax.vmap(jax.vmap(lambda c: solid(shape).sdf(c) <= 0))(candidates)
    first = jnp.argmax(inside, axis=0)
    return genes.at[:, :3].set(candidates[first, jnp.arange(n)])
