"""Grasped objects: a shape with a pose, mass, friction and forbidden contact regions.

The pose maps the object frame to the hand frame: ``p_hand = R(quat) p_obj + pos``.
Forbidden regions (the paper's "non authorized facets", Fig. 7) are declared with the object and
evaluated per contact as a mask: their kinds form a static tuple, their parameters an array.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

from jaxgrasp.errors import ParameterError, ShapeError
from jaxgrasp.geometry import matmul, quat_to_mat, safe_norm
from jaxgrasp.shapes import (
    SHAPE_KINDS,
    Box,
    Capsule,
    Cup,
    Cylinder,
    Ellipsoid,
    Shape,
    Sphere,
    convex_from_points,
    to_json_float,
)

DEFAULT_MASS = 0.020
"""kg, the paper's cylinder."""
DEFAULT_MU = 1.0 / 3.0
DEFAULT_MAX_VERTICES = 64
_DEFAULT_CONE = math.pi / 4  # half angle of the normal cone of `caps` and `face`

# ----------------------------------------------------------------------------- forbidden regions


class Region(NamedTuple):
    """One forbidden region, host side: a kind name and 4 parameters."""

    kind: str
    params: tuple[float, float, float, float]


def caps(max_angle: float = _DEFAULT_CONE) -> Region:
    """End caps of an axis-z shape: contacts whose normal is within `max_angle` of +-z."""
    return Region("caps", (math.cos(max_angle), 0.0, 0.0, 0.0))


def band(z0: float, z1: float) -> Region:
    """A height band: contacts with ``z0 <= z <= z1`` (object frame)."""
    if not z0 <= z1:
        raise ParameterError(f"band needs z0 <= z1, got z0={z0}, z1={z1}")
    return Region("band", (float(z0), float(z1), 0.0, 0.0))


def face(axis: int, sign: int, max_angle: float = _DEFAULT_CONE) -> Region:
    """A box face: contacts whose normal is within `max_angle` of ``sign * e_axis``."""
    if axis not in (0, 1, 2) or sign not in (-1, 1):
        raise ParameterError(f"face needs axis in 0..2 and sign +-1, got axis={axis}, sign={sign}")
    u = [0.0, 0.0, 0.0]
    u[axis] = float(sign)
    return Region("face", (*u, math.cos(max_angle)))


def halfspace(n: Sequence[float], d: float) -> Region:
    """A half-space: contacts with ``n . p > d`` (``n`` is normalised)."""
    n = np.asarray(n, dtype=float)
    norm = float(np.linalg.norm(n)) if n.shape == (3,) else 0.0
    if not (np.isfinite(norm) and norm > 0 and np.isfinite(d)):
        raise ParameterError(f"halfspace needs a finite non-zero 3-vector n and finite d, got {n}")
    return Region("halfspace", (*(n / norm).tolist(), float(d) / norm))


def edges(margin: float, min_angle: float = math.pi / 6) -> Region:
    """Near an edge: contacts within `margin` (m) of an edge where the contact's face meets
    another at more than `min_angle` (rad): a box's edges, a cylinder's or cup's rims, a convex
    mesh's sharp edges (`Shape.edge_gap`). A contact at an edge has no well-defined normal and
    slips off it; smooth shapes have no edges."""
    if not (margin >= 0 and 0 < min_angle < math.pi):
        raise ParameterError(f"edges needs margin >= 0 and 0 < min_angle < pi, got margin="
                             f"{margin}, min_angle={min_angle}")
    return Region("edges", (float(margin), math.cos(min_angle), 0.0, 0.0))


def cup_rim(tolerance: float) -> Region:
    """A cup's rim: contacts within `tolerance` below the top (``z >= half_height - tol``)."""
    return Region("cup_rim", (float(tolerance), 0.0, 0.0, 0.0))


def cup_inside(tolerance: float) -> Region:
    """A cup's inside: contacts nearer than `tolerance` to the inner wall's radius or inside it,
    above the floor minus `tolerance`."""
    return Region("cup_inside", (float(tolerance), 0.0, 0.0, 0.0))


def _in_caps(shape, prm, p, n):
    return jnp.abs(n[2]) >= prm[0]


def _in_band(shape, prm, p, n):
    return (p[2] >= prm[0]) & (p[2] <= prm[1])


def _in_face(shape, prm, p, n):
    return matmul(n, prm[:3]) >= prm[3]


def _in_halfspace(shape, prm, p, n):
    return matmul(p, prm[:3]) > prm[3]


def _in_edges(shape, prm, p, n):
    return shape.edge_gap(p, n, prm[1]) < prm[0]


def _in_cup_rim(shape, prm, p, n):
    return p[2] >= shape.half_height - prm[0]


def _in_cup_inside(shape, prm, p, n):
    return (safe_norm(p[:2]) <= shape.inner_radius + prm[0]) & (p[2] >= shape.floor_z - prm[0])


_REGION_TESTS = {
    "caps": _in_caps,
    "band": _in_band,
    "face": _in_face,
    "halfspace": _in_halfspace,
    "edges": _in_edges,
    "cup_rim": _in_cup_rim,
    "cup_inside": _in_cup_inside,
}
_CUP_ONLY = ("cup_rim", "cup_inside")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Forbidden:
    """Forbidden contact regions of an object.

    Attributes:
      kinds: region kinds (static), one of ``caps, band, face, halfspace, edges, cup_rim,
        cup_inside``.
      params: the regions' parameters (see the region constructors). Shape: (K, 4).
    """

    params: jax.Array
    kinds: tuple[str, ...] = dataclasses.field(default=(), metadata={"static": True})


def forbidden_regions(*regions: Region, dtype=None) -> Forbidden:
    """Pack host-side regions into a `Forbidden` pytree."""
    for r in regions:
        if r.kind not in _REGION_TESTS:
            raise ParameterError(f"unknown forbidden region kind {r.kind!r}")
    params = np.array([r.params for r in regions], dtype=float).reshape(len(regions), 4)
    return Forbidden(jnp.asarray(params, dtype or jnp.zeros(()).dtype),
                     tuple(r.kind for r in regions))


#: The edge margin (m) that `with_default_regions` forbids on a box or a mesh.
EDGE_MARGIN = 0.001


def with_default_regions(obj: GraspObject, *, mesh: bool = False,
                         edge_margin: float | None = None) -> GraspObject:
    """`obj` with the regions the `jaxgrasp` commands and sweeps forbid by default: a
    cylinder's end caps (the paper's grasps are lateral, Figs. 8-11) and the sharp edges within
    `edge_margin` (m; default `EDGE_MARGIN` on a box or a mesh (`mesh`), none elsewhere): a
    contact at an edge has no well-defined normal and slips off it."""
    if edge_margin is not None and not edge_margin >= 0:
        raise ParameterError(f"edge_margin must be >= 0 (m), got {edge_margin}")
    kind = obj.shape.kind
    regions = [caps()] if kind == "cylinder" else []
    margin = edge_margin if edge_margin is not None else (
        EDGE_MARGIN if mesh or kind == "box" else 0.0)
    if margin > 0:
        regions.append(edges(margin))
    return add_regions(obj, *regions) if regions else obj


def add_regions(obj: GraspObject, *regions: Region) -> GraspObject:
    """`obj` with `regions` forbidden too (after its own)."""
    extra = forbidden_regions(*regions, dtype=obj.forbidden.params.dtype)
    both = Forbidden(jnp.concatenate([obj.forbidden.params, extra.params]),
                     obj.forbidden.kinds + extra.kinds)
    return dataclasses.replace(obj, forbidden=_pack_forbidden(obj.shape, both, None))


# ----------------------------------------------------------------------------- the object


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class GraspObject:
    """A rigid object held in the hand.

    Attributes:
      shape: the shape in the object frame.
      pos: object origin in the hand frame. Shape: (3,).
      quat: object orientation in the hand frame, unit (w, x, y, z). Shape: (4,).
      mass: kg, scalar.
      mu: Coulomb friction coefficient at the fingertips, scalar.
      forbidden: forbidden contact regions.
    """

    shape: Shape
    pos: jax.Array
    quat: jax.Array
    mass: jax.Array
    mu: jax.Array
    forbidden: Forbidden


def rotate_to_hand(obj: GraspObject, v: jax.Array) -> jax.Array:
    """A direction from the object frame to the hand frame. Shape: (3,)."""
    return matmul(quat_to_mat(obj.quat), v)


def rotate_to_object(obj: GraspObject, v: jax.Array) -> jax.Array:
    """A direction from the hand frame to the object frame. Shape: (3,)."""
    return matmul(quat_to_mat(obj.quat).T, v)


def to_hand(obj: GraspObject, p: jax.Array) -> jax.Array:
    """A point from the object frame to the hand frame. Shape: (3,)."""
    return rotate_to_hand(obj, p) + obj.pos


def to_object(obj: GraspObject, p: jax.Array) -> jax.Array:
    """A point from the hand frame to the object frame. Shape: (3,)."""
    return rotate_to_object(obj, p - obj.pos)


def segment_distance_hand(
    obj: GraspObject, p0: jax.Array, p1: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """`Shape.segment_distance` for a segment given in the hand frame.

    For a capsule of radius r on ``[p0, p1]`` the clearance is ``distance - r``.
    Returns (distance scalar, nearest point on the segment in the hand frame (3,)).
    """
    distance, point = obj.shape.segment_distance(to_object(obj, p0), to_object(obj, p1))
    return distance, to_hand(obj, point)


def forbidden_mask(obj: GraspObject, point_obj: jax.Array, normal_obj: jax.Array) -> jax.Array:
    """True where a contact (object-frame point and outward normal, (3,) each) is forbidden."""
    mask = jnp.zeros((), bool)
    for kind, prm in zip(obj.forbidden.kinds, obj.forbidden.params, strict=True):
        mask = mask | _REGION_TESTS[kind](obj.shape, prm, point_obj, normal_obj)
    return mask


# ----------------------------------------------------------------------------- construction

_SIZE_ARGS = {
    "sphere": ("radius",),
    "cylinder": ("radius", "height"),
    "capsule": ("radius", "height"),
    "box": ("size",),
    "ellipsoid": ("size",),
    "cup": ("radius", "height", "wall", "bottom"),
    "convex": (),
}


def _finite_array(name: str, value, shape: tuple[int, ...], error=ParameterError) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.shape != shape:
        raise error(f"{name} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise error(f"{name} must be finite, got {a.tolist()}")
    return a


def _positive(name: str, value, shape=(), error=ParameterError) -> np.ndarray:
    a = _finite_array(name, value, shape, error)
    if not np.all(a > 0):
        raise error(f"{name} must be positive, got {a.tolist()}")
    return a


def _analytic_shape(kind: str, sizes: dict, dtype) -> Shape:
    """The shape of `kind` from user sizes (full heights / extents), defaults filled in."""
    default = SHAPE_KINDS[kind].default()
    given = {k: v for k, v in sizes.items() if v is not None}
    get = lambda name, fallback, shape=(): _positive(
        f"{kind} {name}", given.get(name, fallback), shape, ShapeError)
    arr = lambda x: jnp.asarray(x, dtype)
    if kind == "sphere":
        return Sphere(arr(get("radius", default.radius)))
    if kind in ("cylinder", "capsule"):
        cls = Cylinder if kind == "cylinder" else Capsule
        return cls(arr(get("radius", default.radius)),
                   arr(get("height", 2 * default.half_height) / 2))
    if kind == "box":
        return Box(arr(get("size", 2 * np.asarray(default.half_size), (3,)) / 2))
    if kind == "ellipsoid":
        return Ellipsoid(arr(get("size", 2 * np.asarray(default.radii), (3,)) / 2))
    radius, height = get("radius", default.radius), get("height", 2 * default.half_height)
    wall, bottom = get("wall", default.wall), get("bottom", default.bottom)
    if wall >= radius:
        raise ShapeError(f"cup wall ({wall:.6g}) must be thinner than its radius ({radius:.6g})")
    if bottom >= height:
        raise ShapeError(f"cup bottom ({bottom:.6g}) must be thinner than its height "
                         f"({height:.6g})")
    return Cup(arr(radius), arr(height / 2), arr(wall), arr(bottom))


def _default_forbidden(shape: Shape) -> tuple[Region, ...]:
    """A cup forbids its rim and inside (the paper's Fig. 7); other shapes forbid nothing."""
    if isinstance(shape, Cup):
        tol = 0.5 * min(float(shape.wall), float(shape.bottom))
        return cup_rim(tol), cup_inside(tol)
    return ()


def _pack_forbidden(shape: Shape, forbidden, dtype) -> Forbidden:
    if not isinstance(forbidden, Forbidden):
        regions = _default_forbidden(shape) if forbidden is None else tuple(forbidden)
        forbidden = forbidden_regions(*regions, dtype=dtype)
    for k in forbidden.kinds:
        if k in _CUP_ONLY and not isinstance(shape, Cup):
            raise ParameterError(f"forbidden region {k!r} needs a cup, not a {shape.kind}")
    return forbidden


def _assemble(shape: Shape, *, mass, mu, pos, quat, forbidden, dtype) -> GraspObject:
    mass = _positive("mass", DEFAULT_MASS if mass is None else mass)
    mu = _positive("mu", DEFAULT_MU if mu is None else mu)
    pos = _finite_array("pos", np.zeros(3) if pos is None else pos, (3,))
    quat = _finite_array("quat", [1.0, 0.0, 0.0, 0.0] if quat is None else quat, (4,))
    norm = np.linalg.norm(quat)
    if norm < 1e-9:
        raise ParameterError("quat must be non-zero")
    arr = lambda x: jnp.asarray(x, dtype)
    return GraspObject(shape=shape, pos=arr(pos), quat=arr(quat / norm), mass=arr(mass),
                       mu=arr(mu), forbidden=_pack_forbidden(shape, forbidden, dtype))


def make_object(
    kind: str = "cylinder",
    *,
    radius=None,
    height=None,
    size=None,
    wall=None,
    bottom=None,
    mass=None,
    mu=None,
    pos=None,
    quat=None,
    forbidden=None,
    mesh_path=None,
    max_vertices: int = DEFAULT_MAX_VERTICES,
    dtype=None,
) -> GraspObject:
    """Build and validate a `GraspObject`.

    Sizes are full lengths: ``height`` is a cylinder's / cup's height or a capsule's
    cylindrical part, ``size`` a box's or ellipsoid's extents (3,); ``wall`` and ``bottom``
    are a cup's thicknesses. Unset sizes take the kind's default (`Shape.default`); the default
    object is the paper's cylinder (diameter 30 mm, height 60 mm, 20 g, mu 1/3, axis z at
    `pos`, default the origin). ``kind="mesh"`` (or ``"convex"``) loads `mesh_path`
    (`load_mesh_object`). ``forbidden`` is a sequence of `Region` s, a `Forbidden`, or None
    for the kind's default (a cup forbids its rim and inside). ``dtype`` defaults to jax's
    default float.

    Raises:
      ShapeError: unknown kind, bad or non-positive size, cup wall >= radius, bad mesh.
      ParameterError: mass or mu not positive, NaN / inf pose, zero quat, bad region.
    """
    dtype = dtype or jnp.zeros(()).dtype
    sizes = {"radius": radius, "height": height, "size": size, "wall": wall, "bottom": bottom}
    if kind in ("mesh", "convex"):
        if mesh_path is None:
            raise ShapeError(f"kind {kind!r} needs a mesh_path")
        unused = [k for k, v in sizes.items() if v is not None]
        if unused:
            raise ShapeError(f"a mesh object takes no {unused[0]!r}")
        return load_mesh_object(mesh_path, mass=mass, mu=mu, pos=pos, quat=quat,
                                max_vertices=max_vertices, forbidden=forbidden, dtype=dtype)
    if kind not in _SIZE_ARGS:
        raise ShapeError(f"unknown object kind {kind!r}; expected one of "
                         f"{', '.join([*_SIZE_ARGS, 'mesh'])}")
    if mesh_path is not None:
        raise ShapeError(f"mesh_path is only for kind 'mesh', not {kind!r}")
    unused = [k for k, v in sizes.items() if v is not None and k not in _SIZE_ARGS[kind]]
    if unused:
        raise ShapeError(f"a {kind} takes no {unused[0]!r}")
    shape = _analytic_shape(kind, sizes, dtype)
    return _assemble(shape, mass=mass, mu=mu, pos=pos, quat=quat, forbidden=forbidden,
                     dtype=dtype)


def _read_mesh(path: Path) -> trimesh.Trimesh:
    """Load and check a closed triangle mesh, or raise a one-line ShapeError."""
    if not path.is_file():
        raise ShapeError(f"mesh file not found: {path}")
    if path.stat().st_size == 0:
        raise ShapeError(f"mesh file is empty: {path}")
    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception as err:  # trimesh raises many types on unreadable files
        raise ShapeError(f"mesh file could not be read: {path} ({type(err).__name__})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ShapeError(f"mesh file holds no triangles (not a mesh?): {path}")
    if not mesh.is_watertight:
        raise ShapeError(f"mesh is not watertight (has holes or open edges): {path}")
    with np.errstate(invalid="ignore", divide="ignore"):  # trimesh divides by a zero volume
        is_volume = mesh.is_volume and mesh.volume > 0
    if not is_volume:
        raise ShapeError(f"mesh encloses no volume (flat or inside-out): {path}")
    return mesh


def load_mesh_object(
    path,
    *,
    mass=None,
    mu=None,
    pos=None,
    quat=None,
    max_vertices: int = DEFAULT_MAX_VERTICES,
    forbidden=None,
    dtype=None,
) -> GraspObject:
    """A `GraspObject` whose shape is the convex hull of an STL / OBJ / PLY mesh.

    The mesh must be a closed volume; its hull is simplified to `max_vertices`
    (`convex_from_points`). The object frame is the mesh's frame; `Convex.volume` and
    `Convex.com` give the hull's mass properties.

    Raises:
      ShapeError: file missing, empty, unreadable, not watertight, or of zero volume.
    """
    dtype = dtype or jnp.zeros(()).dtype
    mesh = _read_mesh(Path(path))
    shape, _ = convex_from_points(mesh.vertices, max_vertices=max_vertices, dtype=dtype)
    return _assemble(shape, mass=mass, mu=mu, pos=pos, quat=quat, forbidden=forbidden,
                     dtype=dtype)


def object_summary(obj: GraspObject) -> dict:
    """JSON-ready description: kind, pose, mass, mu, sizes by name, forbidden region kinds."""
    floats = lambda a: [to_json_float(x) for x in np.asarray(a)]
    return {
        "kind": obj.shape.kind,
        "pose": {"pos": floats(obj.pos), "quat": floats(obj.quat)},
        "mass": to_json_float(obj.mass),
        "mu": to_json_float(obj.mu),
        **obj.shape.size_summary(),
        "forbidden": list(obj.forbidden.kinds),
    }
