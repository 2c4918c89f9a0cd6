"""Object shapes in the object frame: ray casts, signed distances, mass properties.

Every shape is a frozen dataclass registered as a pytree: its sizes are array leaves (a new size
never recompiles), its kind is its class, and a vertex or plane count is the shape of an array.
Frames follow MuJoCo: a cylinder, capsule or cup has its axis along z and is centred at the
origin. Methods act on one point / one ray / one segment; callers vmap.

Conventions shared by all shapes:

* ``ray_cast(origin, direction)`` normalises ``direction`` and returns the first surface crossing
  with ``t >= 0``. From outside that is the entry point; from inside (where MuJoCo's ``mj_ray``
  also returns the exit) it is the exit point. ``normal`` is always the outward unit normal of the
  surface at the hit. On a miss ``t = -1`` (as in MJX) and ``point``, ``normal`` are zeros.
* ``sdf(p)`` is negative inside. It is exact for the analytic shapes and the cup (the ellipsoid's
  to the precision of a fixed bisection); the convex polytope's is a bound, documented on its
  class. Its gradient is finite everywhere (safe norms).
* ``normal(p)`` is the normalised sdf gradient; where that vanishes (a medial point such as a
  sphere's centre) it is ``+z``.
* dtypes follow the inputs (float32 or float64); epsilons come from ``jnp.finfo``.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import nnls
from scipy.spatial import ConvexHull, QhullError

from jaxgrasp import backend
from jaxgrasp.errors import ShapeError
from jaxgrasp.geometry import axis_max, matmul, safe_norm

# A "very far" ray parameter: finite, so that masked lanes never hold inf or NaN.
_FAR = 1e15
_INV_PHI = float(np.sqrt(5.0) - 1.0) / 2.0  # a Python float: keeps float32 under x64
SEGMENT_ITERATIONS = 40
"""Golden-section iterations of `segment_distance` (bracket shrinks by 0.618**40 ≈ 4e-9)."""


def _shape_dataclass(cls):
    """Freeze `cls` as a dataclass and register all its fields as array (traced) leaves.

    The class is the node's auxiliary data (`register_pytree_with_keys`), not
    `register_dataclass`: with jax 0.10 the treedefs of two such dataclasses with the same
    fields compare equal (Cylinder and Capsule, Box and Ellipsoid), and a jitted function
    then at times ran one shape's compiled program for the other (CI: an ellipsoid's rays
    cast as the box's).
    """
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = tuple(f.name for f in dataclasses.fields(cls))

    def unflatten(_, leaves):
        shape = object.__new__(cls)
        for name, leaf in zip(fields, leaves, strict=True):
            object.__setattr__(shape, name, leaf)
        return shape

    jax.tree_util.register_pytree_with_keys(
        cls,
        lambda shape: (tuple((jax.tree_util.GetAttrKey(f), getattr(shape, f)) for f in fields),
                       cls),
        unflatten,
        lambda shape: (tuple(getattr(shape, f) for f in fields), cls),
    )
    return cls


# ----------------------------------------------------------------------------- safe maths


def _float_dtype(*xs):
    return jnp.result_type(float, *xs)


def safe_unit(v: jax.Array, fallback: jax.Array) -> jax.Array:
    """``v / |v|``, or ``fallback`` where ``|v|`` is below ``sqrt(eps)``. Shape: (3,)."""
    n = safe_norm(v)
    ok = n > jnp.sqrt(jnp.finfo(n.dtype).eps)
    return jnp.where(ok, v / jnp.where(ok, n, 1.0), fallback.astype(v.dtype))


def _gaps_sdf(gaps: jax.Array) -> jax.Array:
    """Signed distance to an axis-aligned box from the per-axis gaps ``|q| - half``."""
    return safe_norm(jnp.maximum(gaps, 0.0)) + jnp.minimum(axis_max(gaps), 0.0)


def _box_sdf(q: jax.Array, half: jax.Array) -> jax.Array:
    """Exact signed distance to the box ``|q_i| <= half_i`` (any dimension)."""
    return _gaps_sdf(jnp.abs(q) - half)


# ----------------------------------------------------------------------------- ray spans


class RayHit(NamedTuple):
    """Result of one ray cast.

    Attributes:
      hit: bool scalar.
      t: distance along the unit direction; ``-1`` on a miss.
      point: hit point, Shape: (3,); zeros on a miss.
      normal: outward unit normal at the hit, Shape: (3,); zeros on a miss.
    """

    hit: jax.Array
    t: jax.Array
    point: jax.Array
    normal: jax.Array


class _Span(NamedTuple):
    """The ray parameters where a line is inside a convex solid; empty when t_in > t_out."""

    t_in: jax.Array
    t_out: jax.Array
    n_in: jax.Array  # outward normal at the entry, (3,)
    n_out: jax.Array  # outward normal at the exit, (3,)


def _empty_span(dtype) -> _Span:
    z = jnp.zeros(3, dtype)
    return _Span(jnp.asarray(_FAR, dtype), jnp.asarray(-_FAR, dtype), z, z)


def _half_spaces_span(o, d, normals, offsets) -> _Span:
    """Span of the line ``o + t d`` inside ``{x : normals @ x <= offsets}``. normals: (P, 3)."""
    dtype = o.dtype
    denom = matmul(normals, d)
    num = offsets - matmul(normals, o)
    t = jnp.clip(num / jnp.where(denom == 0, 1.0, denom), -_FAR, _FAR)
    t_enter = jnp.where(denom < 0, t, -_FAR)
    t_exit = jnp.where(denom > 0, t, _FAR)
    blocked = jnp.any((denom == 0) & (num < 0))
    i, j = jnp.argmax(t_enter), jnp.argmin(t_exit)
    span = _Span(t_enter[i], t_exit[j], normals[i].astype(dtype), normals[j].astype(dtype))
    return jax.tree.map(lambda a, b: jnp.where(blocked, a, b), _empty_span(dtype), span)


def _quadric_span(a, b, c, o, d, gradient) -> _Span:
    """Span of ``a t^2 + 2 b t + c <= 0`` (``a >= 0``); ``gradient(x)`` gives the normal."""
    dtype = o.dtype
    tiny = jnp.finfo(dtype).eps ** 2
    disc = b * b - a * c
    degenerate = a <= tiny  # the line is parallel to the quadric's free directions
    real = (disc >= 0) & ~degenerate
    sq = jnp.sqrt(jnp.where(real, disc, 0.0))
    a_safe = jnp.where(degenerate, 1.0, a)
    t0 = jnp.clip((-b - sq) / a_safe, -_FAR, _FAR)
    t1 = jnp.clip((-b + sq) / a_safe, -_FAR, _FAR)
    fallback = jnp.zeros(3, dtype)
    n0 = safe_unit(gradient(o + t0 * d), fallback)
    n1 = safe_unit(gradient(o + t1 * d), fallback)
    whole = _Span(jnp.asarray(-_FAR, dtype), jnp.asarray(_FAR, dtype), fallback, fallback)
    empty = _empty_span(dtype)
    span = _Span(t0, t1, n0, n1)
    pick = lambda x, y, z: jnp.where(degenerate, jnp.where(c <= 0, x, y), jnp.where(real, z, y))
    return jax.tree.map(pick, whole, empty, span)


def _intersect(*spans: _Span) -> _Span:
    t_in = jnp.stack([s.t_in for s in spans])
    t_out = jnp.stack([s.t_out for s in spans])
    i, j = jnp.argmax(t_in), jnp.argmin(t_out)
    return _Span(t_in[i], t_out[j], jnp.stack([s.n_in for s in spans])[i],
                 jnp.stack([s.n_out for s in spans])[j])


def _union(*spans: _Span) -> _Span:
    """Union of overlapping spans (the pieces of one convex solid)."""
    valid = jnp.stack([s.t_in <= s.t_out for s in spans])
    t_in = jnp.where(valid, jnp.stack([s.t_in for s in spans]), _FAR)
    t_out = jnp.where(valid, jnp.stack([s.t_out for s in spans]), -_FAR)
    i, j = jnp.argmin(t_in), jnp.argmax(t_out)
    return _Span(t_in[i], t_out[j], jnp.stack([s.n_in for s in spans])[i],
                 jnp.stack([s.n_out for s in spans])[j])


def _first_crossing(span: _Span):
    """(crosses, t, normal) of the first boundary crossing with t >= 0 of a span."""
    crosses = (span.t_in <= span.t_out) & (span.t_out >= 0)
    inside = span.t_in < 0
    return (crosses, jnp.where(inside, span.t_out, span.t_in),
            jnp.where(inside, span.n_out, span.n_in))


def _ray_hit(crosses, t, normal, o, d) -> RayHit:
    return RayHit(
        hit=crosses,
        t=jnp.where(crosses, t, -1.0).astype(o.dtype),
        point=jnp.where(crosses, o + t * d, 0.0),
        normal=jnp.where(crosses, normal, 0.0),
    )


def _prepare_ray(origin, direction, *sizes):
    dtype = _float_dtype(origin, direction, *sizes)
    o = jnp.asarray(origin, dtype)
    d = jnp.asarray(direction, dtype)
    length = safe_norm(d)
    valid = length > 0
    return o, d / jnp.where(valid, length, 1.0), valid


def _sphere_span(o, d, centre, radius) -> _Span:
    oc = o - centre
    return _quadric_span(matmul(d, d), matmul(oc, d), matmul(oc, oc) - radius**2, o, d,
                         lambda x: x - centre)


def _side_span(o, d, radius) -> _Span:
    """Span inside the infinite z-axis cylinder of ``radius``."""
    a = d[0] ** 2 + d[1] ** 2
    b = o[0] * d[0] + o[1] * d[1]
    c = o[0] ** 2 + o[1] ** 2 - radius**2
    return _quadric_span(a, b, c, o, d, lambda x: x * jnp.array([1.0, 1.0, 0.0], x.dtype))


_Z_SLAB_NORMALS = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])


def _cylinder_span(o, d, radius, z_lo, z_hi) -> _Span:
    """Span inside the z-axis cylinder of ``radius`` between ``z_lo`` and ``z_hi``."""
    slab = _half_spaces_span(o, d, jnp.asarray(_Z_SLAB_NORMALS, o.dtype),
                             jnp.stack([z_hi, -z_lo]).astype(o.dtype))
    return _intersect(_side_span(o, d, radius), slab)


# ----------------------------------------------------------------------------- base class


class Shape:
    """Methods shared by every shape; subclasses define `sdf`, `_span` or `ray_cast`, etc."""

    kind: ClassVar[str]
    _segment_samples: ClassVar[int] = 2  # coarse samples before the golden search (convex: 2)

    def ray_cast(self, origin: jax.Array, direction: jax.Array) -> RayHit:
        """First surface crossing of the ray with t >= 0 (see the module docstring)."""
        o, d, valid = _prepare_ray(origin, direction, *jax.tree.leaves(self))
        crosses, t, n = _first_crossing(self._span(o, d))
        return _ray_hit(crosses & valid, t, n, o, d)

    def _span(self, o: jax.Array, d: jax.Array) -> _Span:
        raise NotImplementedError

    def sdf(self, p: jax.Array) -> jax.Array:
        raise NotImplementedError

    def normal(self, p: jax.Array) -> jax.Array:
        """Outward unit normal, the normalised sdf gradient (``+z`` where it vanishes)."""
        g = jax.grad(self.sdf)(jnp.asarray(p, _float_dtype(p)))
        return safe_unit(g, jnp.array([0.0, 0.0, 1.0]))

    def contains(self, p: jax.Array) -> jax.Array:
        """True inside or on the surface (``sdf(p) <= 0``)."""
        return self.sdf(p) <= 0

    def face_planes(self, p: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The planes of the faces that meet at the shape's edges, near surface point `p`:
        unit outward normals (K, 3) and offsets (K,) (``n . x <= d`` inside; a round side's
        tangent plane at `p`). A smooth shape has none (K = 0)."""
        return jnp.zeros((0, 3), _float_dtype(p)), jnp.zeros((0,), _float_dtype(p))

    def edge_gap(self, p: jax.Array, n: jax.Array, cos_min: jax.Array) -> jax.Array:
        """Distance from surface point `p` (outward normal `n`) to the nearest edge: the least
        gap ``d_j - n_j . p`` to the planes of the faces that meet its own at an angle whose
        cosine is below `cos_min`. Exact where faces meet square (a box, a cylinder's rims),
        below the distance within the face elsewhere; +inf on a smooth shape. Scalar."""
        normals, offsets = self.face_planes(p)
        gaps = offsets - matmul(normals, p)
        other = matmul(normals, jnp.asarray(n, normals.dtype)) < cos_min
        return jnp.min(jnp.where(other, gaps, jnp.inf), initial=jnp.inf)

    def segment_distance(
        self, p0: jax.Array, p1: jax.Array, iterations: int = SEGMENT_ITERATIONS
    ) -> tuple[jax.Array, jax.Array]:
        """Minimum of the sdf over the segment ``[p0, p1]`` and the point where it is reached.

        The sdf of a convex solid is convex along a segment, so a golden-section search over
        the whole segment finds the minimum; the cup first samples the segment at
        `_segment_samples` points and searches around the best one. The gradient is the
        envelope gradient (the sdf's at the minimiser). Returns (distance scalar, point (3,)).
        """
        dtype = _float_dtype(p0, p1, *jax.tree.leaves(self))
        p0, p1 = jnp.asarray(p0, dtype), jnp.asarray(p1, dtype)
        a0, a1 = jax.lax.stop_gradient(p0), jax.lax.stop_gradient(p1)
        f = lambda t: self.sdf(a0 + t * (a1 - a0))
        t = jax.lax.stop_gradient(_golden_minimise(f, self._segment_samples, iterations, dtype))
        point = p0 + t * (p1 - p0)
        return self.sdf(point), point

    def volume(self) -> jax.Array:
        raise NotImplementedError

    def com(self) -> jax.Array:
        """Centre of mass (uniform density) in the object frame. Shape: (3,)."""
        return jnp.zeros(3, _float_dtype(*jax.tree.leaves(self)))

    def aabb(self) -> tuple[jax.Array, jax.Array]:
        """Axis-aligned bounds (lo (3,), hi (3,)) in the object frame."""
        hi = self._half_extents()
        return -hi, hi

    def _half_extents(self) -> jax.Array:
        raise NotImplementedError

    def bounding_radius(self) -> jax.Array:
        """Radius of the smallest origin-centred sphere that holds the shape."""
        return safe_norm(self._half_extents())

    def size_summary(self) -> dict:
        """User-facing sizes by name (host floats / lists, JSON-ready)."""
        raise NotImplementedError


def _golden_minimise(f, samples: int, iterations: int, dtype) -> jax.Array:
    """Argmin over [0, 1] of `f`: best of `samples` grid points, then golden section around it
    (unrolled on a GPU, `backend`)."""
    grid = jnp.linspace(0.0, 1.0, samples, dtype=dtype)
    values = jax.vmap(f)(grid)
    best = jnp.argmin(values)
    step = 1.0 / (samples - 1)
    lo = jnp.clip(grid[best] - step, 0.0, 1.0)
    hi = jnp.clip(grid[best] + step, 0.0, 1.0)

    def body(_, state):
        lo, hi, c, d, fc, fd = state
        left = fc < fd  # the minimum lies in [lo, d]
        lo, hi = jnp.where(left, lo, c), jnp.where(left, d, hi)
        new = jnp.where(left, hi - _INV_PHI * (hi - lo), lo + _INV_PHI * (hi - lo))
        fnew = f(new)
        c, d = jnp.where(left, new, d), jnp.where(left, c, new)
        fc, fd = jnp.where(left, fnew, fd), jnp.where(left, fc, fnew)
        return lo, hi, c, d, fc, fd

    c = hi - _INV_PHI * (hi - lo)
    d = lo + _INV_PHI * (hi - lo)
    lo, hi, c, d, fc, fd = jax.lax.fori_loop(0, iterations, body, (lo, hi, c, d, f(c), f(d)),
                                             unroll=backend.on_gpu())
    mid = 0.5 * (lo + hi)
    candidates = jnp.stack([mid, grid[best]])
    return candidates[jnp.argmin(jnp.stack([f(mid), values[best]]))]


def to_json_float(x) -> float:
    """A host float with the shortest decimal form that round-trips in `x`'s own dtype."""
    return float(np.format_float_positional(np.asarray(x)[()], unique=True, trim="0"))


# ----------------------------------------------------------------------------- analytic shapes


@_shape_dataclass
class Sphere(Shape):
    """Sphere centred at the origin.

    Attributes:
      radius: scalar.
    """

    radius: jax.Array
    kind: ClassVar[str] = "sphere"

    @classmethod
    def default(cls) -> Sphere:
        """Radius 20 mm."""
        return cls(jnp.asarray(0.02))

    def _span(self, o, d):
        return _sphere_span(o, d, jnp.zeros(3, o.dtype), self.radius)

    def sdf(self, p):
        return safe_norm(jnp.asarray(p, _float_dtype(p, self.radius))) - self.radius

    def volume(self):
        return 4.0 / 3.0 * jnp.pi * self.radius**3

    def _half_extents(self):
        return jnp.full(3, self.radius)

    def bounding_radius(self):
        return jnp.asarray(self.radius)

    def size_summary(self):
        return {"radius": to_json_float(self.radius)}


@_shape_dataclass
class Box(Shape):
    """Axis-aligned box centred at the origin.

    Attributes:
      half_size: half extents. Shape: (3,).
    """

    half_size: jax.Array
    kind: ClassVar[str] = "box"

    @classmethod
    def default(cls) -> Box:
        """30 x 30 x 60 mm."""
        return cls(jnp.array([0.015, 0.015, 0.03]))

    def _span(self, o, d):
        eye = jnp.eye(3, dtype=o.dtype)
        half = jnp.asarray(self.half_size, o.dtype)
        return _half_spaces_span(o, d, jnp.concatenate([eye, -eye]), jnp.concatenate([half, half]))

    def sdf(self, p):
        return _box_sdf(jnp.asarray(p, _float_dtype(p, self.half_size)), self.half_size)

    def face_planes(self, p):
        eye = jnp.eye(3, dtype=_float_dtype(p, self.half_size))
        half = jnp.asarray(self.half_size, eye.dtype)
        return jnp.concatenate([eye, -eye]), jnp.concatenate([half, half])

    def volume(self):
        return 8.0 * jnp.prod(jnp.asarray(self.half_size))

    def _half_extents(self):
        return jnp.asarray(self.half_size)

    def size_summary(self):
        return {"size": [to_json_float(2 * h) for h in np.asarray(self.half_size)]}


@_shape_dataclass
class Cylinder(Shape):
    """Solid cylinder, axis z, centred at the origin (MuJoCo's ``cylinder``).

    Attributes:
      radius: scalar.
      half_height: scalar.
    """

    radius: jax.Array
    half_height: jax.Array
    kind: ClassVar[str] = "cylinder"

    @classmethod
    def default(cls) -> Cylinder:
        """The paper's cylinder: diameter 30 mm, height 60 mm."""
        return cls(jnp.asarray(0.015), jnp.asarray(0.03))

    def _span(self, o, d):
        return _cylinder_span(o, d, self.radius, -self.half_height, self.half_height)

    def sdf(self, p):
        p = jnp.asarray(p, _float_dtype(p, self.radius))
        q = jnp.stack([safe_norm(p[:2]), p[2]])
        return _box_sdf(q, jnp.stack([self.radius, self.half_height]).astype(p.dtype))

    def face_planes(self, p):
        return _round_side_planes(p, self.radius, self.half_height)

    def volume(self):
        return 2.0 * jnp.pi * self.radius**2 * self.half_height

    def _half_extents(self):
        return jnp.stack([self.radius, self.radius, self.half_height])

    def bounding_radius(self):
        return jnp.hypot(self.radius, self.half_height)

    def size_summary(self):
        return {"radius": to_json_float(self.radius),
                "height": to_json_float(2 * np.asarray(self.half_height))}


@_shape_dataclass
class Capsule(Shape):
    """Capsule, axis z, centred at the origin (MuJoCo's ``capsule``).

    Attributes:
      radius: scalar.
      half_height: half length of the cylindrical part. Scalar.
    """

    radius: jax.Array
    half_height: jax.Array
    kind: ClassVar[str] = "capsule"

    @classmethod
    def default(cls) -> Capsule:
        """Radius 15 mm, cylindrical part 40 mm (total length 70 mm)."""
        return cls(jnp.asarray(0.015), jnp.asarray(0.02))

    def _span(self, o, d):
        h = jnp.asarray(self.half_height, o.dtype)
        tip = jnp.array([0.0, 0.0, 1.0], o.dtype) * h
        return _union(
            _cylinder_span(o, d, self.radius, -h, h),
            _sphere_span(o, d, tip, self.radius),
            _sphere_span(o, d, -tip, self.radius),
        )

    def sdf(self, p):
        p = jnp.asarray(p, _float_dtype(p, self.radius))
        axis_point = jnp.zeros(3, p.dtype).at[2].set(jnp.clip(p[2], -self.half_height,
                                                             self.half_height))
        return safe_norm(p - axis_point) - self.radius

    def volume(self):
        return jnp.pi * self.radius**2 * (2.0 * self.half_height + 4.0 / 3.0 * self.radius)

    def _half_extents(self):
        return jnp.stack([self.radius, self.radius, self.half_height + self.radius])

    def bounding_radius(self):
        return self.half_height + self.radius

    def size_summary(self):
        return {"radius": to_json_float(self.radius),
                "height": to_json_float(2 * np.asarray(self.half_height))}


def _ellipsoid_closest_point(p: jax.Array, r: jax.Array) -> jax.Array:
    """Closest point to `p` on the ellipsoid ``|x / r| = 1`` (Eberly). Shape: (3,).

    With ``y = |p|`` the closest point is ``x_i = r_i^2 y_i / (t + r_i^2)`` where ``t`` is the
    root of the decreasing ``F(t) = sum (r_i y_i / (t + r_i^2))^2 - 1``, in
    ``[0, r_max |y|]`` outside and ``(-r_min^2, 0]`` inside. Axes where ``t + r_i^2`` vanishes
    (a point near the medial plane of the minor axis) take the rest of the surface equation.
    """
    dtype = p.dtype
    finfo = jnp.finfo(dtype)
    y, r2 = jnp.abs(p), r * r
    r2_min = jnp.min(r2)
    excess = lambda t: jnp.sum((r * y / jnp.maximum(t + r2, finfo.tiny)) ** 2) - 1.0
    outside = jnp.sum((y / r) ** 2) > 1.0
    lo = jnp.where(outside, 0.0, -r2_min).astype(dtype)
    hi = jnp.where(outside, jnp.max(r) * safe_norm(y), 0.0).astype(dtype)

    def bisect(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        above = excess(mid) > 0
        return jnp.where(above, mid, lo), jnp.where(above, hi, mid)

    lo, hi = jax.lax.fori_loop(0, 64 if finfo.bits == 64 else 32, bisect, (lo, hi))
    t = 0.5 * (lo + hi)
    pole = t + r2 <= jnp.sqrt(finfo.eps) * r2
    x_free = jnp.where(pole, 0.0, r2 * y / jnp.where(pole, 1.0, t + r2))
    budget = jnp.maximum(r2_min * (1.0 - jnp.sum((x_free / r) ** 2)), 0.0)
    direction = safe_unit(jnp.where(pole, y, 0.0), jnp.eye(3, dtype=dtype)[jnp.argmin(r2)])
    x = jnp.where(pole, jnp.sqrt(budget) * direction, x_free)
    return jnp.where(p < 0, -x, x)


@_shape_dataclass
class Ellipsoid(Shape):
    """Ellipsoid with semi-axes along x, y, z, centred at the origin.

    The sdf is exact to the working precision: the closest surface point comes from Eberly's
    bisection on the Lagrange multiplier (64 steps in float64, 32 in float32; the medial
    cases, where the multiplier sits on its bound, are solved from the surface equation), and
    the sdf is ``(p - x) . n(x)``, whose gradient is the normal ``n(x)`` (finite everywhere).

    Attributes:
      radii: semi-axes. Shape: (3,).
    """

    radii: jax.Array
    kind: ClassVar[str] = "ellipsoid"

    @classmethod
    def default(cls) -> Ellipsoid:
        """Semi-axes 15 x 20 x 30 mm."""
        return cls(jnp.array([0.015, 0.02, 0.03]))

    def _span(self, o, d):
        r = jnp.asarray(self.radii, o.dtype)
        os_, ds = o / r, d / r
        return _quadric_span(matmul(ds, ds), matmul(os_, ds), matmul(os_, os_) - 1.0, o, d,
                             lambda x: x / r**2)

    def sdf(self, p):
        p = jnp.asarray(p, _float_dtype(p, self.radii))
        r = jnp.asarray(self.radii, p.dtype)
        sg = jax.lax.stop_gradient
        x = _ellipsoid_closest_point(sg(p), sg(r))
        normal = safe_unit(x / sg(r) ** 2, jnp.array([0.0, 0.0, 1.0]))
        # x rescaled onto the surface of these radii: equal to x, but carries d(surface)/d(r)
        on_surface = x / safe_norm(x / r)
        return matmul(p - on_surface, normal)

    def volume(self):
        return 4.0 / 3.0 * jnp.pi * jnp.prod(jnp.asarray(self.radii))

    def _half_extents(self):
        return jnp.asarray(self.radii)

    def bounding_radius(self):
        return jnp.max(jnp.asarray(self.radii))

    def size_summary(self):
        return {"size": [to_json_float(2 * r) for r in np.asarray(self.radii)]}


def _round_side_planes(p, radius, half_height):
    """The tangent plane of a z-axis round side at `p`, and the two end planes (3 planes)."""
    p = jnp.asarray(p, _float_dtype(p, radius))
    radial = safe_unit(p.at[2].set(0.0), jnp.array([1.0, 0.0, 0.0]))
    z = jnp.array([0.0, 0.0, 1.0], p.dtype)
    h = jnp.asarray(half_height, p.dtype)
    return jnp.stack([radial, z, -z]), jnp.stack([jnp.asarray(radius, p.dtype), h, h])


@_shape_dataclass
class Convex(Shape):
    """Convex polytope ``{x : n_i . x <= d_i}`` with its hull vertices and triangles.

    Build it with `convex_from_points`. The arrays are padded (repeated planes and vertices,
    degenerate triangles) to sizes set by the vertex budget only, so two meshes with the same
    budget share compiled code.

    The sdf is ``max_i (n_i . p - d_i)``: exact inside and wherever the nearest feature is a
    face, a lower bound (never above the true distance) near edges and vertices outside.

    Attributes:
      planes: rows ``(n_x, n_y, n_z, d)``, unit outward ``n``. Shape: (P, 4).
      vertices: hull vertices. Shape: (V, 3).
      faces: outward-oriented hull triangles (vertex indices). Shape: (T, 3), int32.
    """

    planes: jax.Array
    vertices: jax.Array
    faces: jax.Array
    kind: ClassVar[str] = "convex"

    def _span(self, o, d):
        planes = jnp.asarray(self.planes, o.dtype)
        return _half_spaces_span(o, d, planes[:, :3], planes[:, 3])

    def sdf(self, p):
        planes = jnp.asarray(self.planes)
        p = jnp.asarray(p, _float_dtype(p, planes))
        return jnp.max(matmul(planes[:, :3], p) - planes[:, 3])

    def face_planes(self, p):
        planes = jnp.asarray(self.planes, _float_dtype(p, self.planes))
        return planes[:, :3], planes[:, 3]

    def _signed_tetra(self):
        tri = jnp.asarray(self.vertices)[jnp.asarray(self.faces)]  # (T, 3, 3)
        return jnp.linalg.det(tri) / 6.0, tri

    def volume(self):
        return jnp.sum(self._signed_tetra()[0])

    def com(self):
        vol, tri = self._signed_tetra()
        return jnp.sum(vol[:, None] * jnp.sum(tri, axis=1) / 4.0, axis=0) / jnp.sum(vol)

    def aabb(self):
        v = jnp.asarray(self.vertices)
        return jnp.min(v, axis=0), jnp.max(v, axis=0)

    def _half_extents(self):
        lo, hi = self.aabb()
        return jnp.maximum(-lo, hi)

    def bounding_radius(self):
        return jnp.max(safe_norm(jnp.asarray(self.vertices)))

    def size_summary(self):
        lo, hi = (np.asarray(x) for x in self.aabb())
        return {"extent": [to_json_float(x) for x in hi - lo], "vertices": len(np.unique(
            np.asarray(self.vertices), axis=0))}


@_shape_dataclass
class Cup(Shape):
    """Open cylindrical cup: a shell of outer ``radius`` with a bottom, open at +z, axis z.

    The solid is ``{rho <= radius, |z| <= half_height}`` minus the cavity
    ``{rho < radius - wall, z > -half_height + bottom}``. The sdf is exact: outside it is the
    distance to the nearer of the wall and bottom pieces, inside it is the depth below the
    outer cylinder or the cavity. The centre of mass lies below the middle.

    Attributes:
      radius: outer radius. Scalar.
      half_height: half of the outer height. Scalar.
      wall: wall thickness (< radius). Scalar.
      bottom: bottom thickness (< 2 half_height). Scalar.
    """

    radius: jax.Array
    half_height: jax.Array
    wall: jax.Array
    bottom: jax.Array
    kind: ClassVar[str] = "cup"
    _segment_samples: ClassVar[int] = 17

    @classmethod
    def default(cls) -> Cup:
        """Outer radius 30 mm, height 80 mm, wall 4 mm, bottom 4 mm."""
        return cls(jnp.asarray(0.03), jnp.asarray(0.04), jnp.asarray(0.004), jnp.asarray(0.004))

    @property
    def inner_radius(self) -> jax.Array:
        return self.radius - self.wall

    @property
    def floor_z(self) -> jax.Array:
        """z of the cavity floor."""
        return self.bottom - self.half_height

    def face_planes(self, p):
        """The outer cylinder's (its bottom and top rims; the rim and cavity are the cup's
        forbidden regions)."""
        return _round_side_planes(p, self.radius, self.half_height)

    def ray_cast(self, origin, direction):
        """First crossing with t >= 0 of the outer cylinder, rim, inner wall or floor."""
        o, d, valid = _prepare_ray(origin, direction, *jax.tree.leaves(self))
        h = jnp.asarray(self.half_height, o.dtype)
        outer = _cylinder_span(o, d, self.radius, -h, h)
        cavity = _intersect(
            _side_span(o, d, self.inner_radius),
            _half_spaces_span(o, d, -jnp.eye(3, dtype=o.dtype)[2:],
                              -jnp.asarray(self.floor_z, o.dtype)[None]),
        )
        # An empty cavity moves to +infinity, so that the solid is the outer span alone.
        no_cavity = cavity.t_in > cavity.t_out
        c_in = jnp.where(no_cavity, _FAR, cavity.t_in)
        c_out = jnp.where(no_cavity, _FAR, cavity.t_out)
        # outer span minus cavity span = [a_in, min(a_out, c_in)] u [max(a_in, c_out), a_out];
        # cavity walls face into the cavity, so their outward normals flip.
        below_end = c_in < outer.t_out
        before = _Span(outer.t_in, jnp.minimum(outer.t_out, c_in), outer.n_in,
                       jnp.where(below_end, -cavity.n_in, outer.n_out))
        after_start = c_out > outer.t_in
        after = _Span(jnp.maximum(outer.t_in, c_out), outer.t_out,
                      jnp.where(after_start, -cavity.n_out, outer.n_in), outer.n_out)
        hit1, t1, n1 = _first_crossing(before)
        hit2, t2, n2 = _first_crossing(after)
        first = hit1 & (~hit2 | (t1 <= t2))
        return _ray_hit((hit1 | hit2) & valid, jnp.where(first, t1, t2),
                        jnp.where(first, n1, n2), o, d)

    def sdf(self, p):
        p = jnp.asarray(p, _float_dtype(p, self.radius))
        r, h, ri, zf = self.radius, self.half_height, self.inner_radius, self.floor_z
        rho, z = safe_norm(p[:2]), p[2]
        pair = lambda a, b: jnp.stack([a, b]).astype(p.dtype)
        wall = _box_sdf(pair(rho - 0.5 * (r + ri), z), pair(0.5 * self.wall, h))
        floor = _box_sdf(pair(rho, z - 0.5 * (zf - h)), pair(r, 0.5 * self.bottom))
        outside = jnp.minimum(wall, floor)
        outer = _box_sdf(pair(rho, z), pair(r, h))
        cavity = _gaps_sdf(pair(rho - ri, zf - z))  # the cavity extended up to infinity
        inside = jnp.maximum(outer, -cavity)
        return jnp.where(outside > 0, outside, inside)

    def volume(self):
        return jnp.pi * (2.0 * self.radius**2 * self.half_height
                         - self.inner_radius**2 * (self.half_height - self.floor_z))

    def com(self):
        cavity_volume = jnp.pi * self.inner_radius**2 * (self.half_height - self.floor_z)
        cavity_z = 0.5 * (self.half_height + self.floor_z)
        z = -cavity_volume * cavity_z / self.volume()
        return jnp.zeros(3, _float_dtype(z)).at[2].set(z)

    def _half_extents(self):
        return jnp.stack([self.radius, self.radius, self.half_height])

    def bounding_radius(self):
        return jnp.hypot(self.radius, self.half_height)

    def size_summary(self):
        return {"radius": to_json_float(self.radius),
                "height": to_json_float(2 * np.asarray(self.half_height)),
                "wall": to_json_float(self.wall), "bottom": to_json_float(self.bottom)}


SHAPE_KINDS: dict[str, type[Shape]] = {
    cls.kind: cls for cls in (Sphere, Box, Cylinder, Capsule, Ellipsoid, Convex, Cup)
}
"""Shape classes by kind name."""


# ----------------------------------------------------------------------------- convex hulls


def _farthest_point_subset(points: np.ndarray, count: int) -> np.ndarray:
    """Indices of `count` of `points`, each the farthest from those picked before it."""
    centre = points.mean(axis=0)
    chosen = [int(np.argmax(np.linalg.norm(points - centre, axis=1)))]
    gap = np.linalg.norm(points - points[chosen[0]], axis=1)
    for _ in range(count - 1):
        chosen.append(int(np.argmax(gap)))
        gap = np.minimum(gap, np.linalg.norm(points - points[chosen[-1]], axis=1))
    return np.asarray(chosen)


def _distance_to_hull(point: np.ndarray, vertices: np.ndarray) -> float:
    """Euclidean distance from `point` to conv(`vertices`): non-negative least squares on the
    convex weights, with the sum-to-one row weighted heavily."""
    weight = 1e3 * max(1.0, float(np.abs(vertices).max()))
    a = np.vstack([vertices.T, np.full(len(vertices), weight)])
    w, _ = nnls(a, np.append(point, weight))
    return float(np.linalg.norm(vertices.T @ w - point))


def _hull(points: np.ndarray) -> ConvexHull:
    try:
        return ConvexHull(points)
    except (QhullError, ValueError):
        raise ShapeError("convex hull failed: the points are flat or too few") from None


def convex_from_points(points, *, max_vertices: int = 64, dtype=None) -> tuple[Convex, float]:
    """Convex hull of `points` within a vertex budget.

    If the hull has more than `max_vertices` vertices, the farthest-point subset of
    `max_vertices` of them is kept and its hull used instead. That hull lies inside the true
    one; the returned ``error`` is the Hausdorff distance between the two (the largest distance
    of a dropped vertex to the kept hull). E.g. a 20 mm sphere (642-vertex icosphere) at the
    default budget of 64: error 1.3 mm, volume 10 % low (tests/test_shapes.py).
    The arrays are padded to V = max_vertices, P = T = 2 max_vertices - 4.

    Args:
      points: Shape: (N, 3).
      max_vertices: the vertex budget V (>= 4).
      dtype: float dtype of the arrays (default: jax's default float).
    Returns:
      (shape, error) with error a host float in the units of `points` (0 when nothing dropped).
    """
    if max_vertices < 4:
        raise ShapeError(f"max_vertices must be at least 4, got {max_vertices}")
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or not np.all(np.isfinite(points)):
        raise ShapeError(f"hull points must be finite and of shape (N, 3), got {points.shape}")
    vertices = points[_hull(points).vertices]
    error = 0.0
    if len(vertices) > max_vertices:
        keep = _farthest_point_subset(vertices, max_vertices)
        dropped = np.delete(vertices, keep, axis=0)
        vertices = vertices[keep]
        error = max(_distance_to_hull(v, vertices) for v in dropped)
    hull = _hull(vertices)
    tri = hull.simplices
    normals, offsets = hull.equations[:, :3], -hull.equations[:, 3]
    # qhull does not orient its simplices: flip those whose winding opposes their plane normal
    v = vertices[tri]
    winding = np.einsum("ij,ij->i", np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), normals)
    tri = np.where((winding < 0)[:, None], tri[:, [0, 2, 1]], tri)
    planes = np.unique(np.round(np.column_stack([normals, offsets]), 12), axis=0)
    n_pad = 2 * max_vertices - 4
    pad = lambda a, n: np.concatenate([a, np.repeat(a[:1], n - len(a), axis=0)])
    faces = np.concatenate([tri, np.zeros((n_pad - len(tri), 3), tri.dtype)])
    dtype = dtype or jnp.zeros(()).dtype
    shape = Convex(
        planes=jnp.asarray(pad(planes, n_pad), dtype),
        vertices=jnp.asarray(pad(vertices, max_vertices), dtype),
        faces=jnp.asarray(faces, jnp.int32),
    )
    return shape, error
