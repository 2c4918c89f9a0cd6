"""Shapes against references nobody here wrote: MuJoCo C (mj_ray, mj_geomDistance), trimesh
(triangle ray engine, contains, closest point) and qhull (through trimesh's hulls)."""

import chex
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
import trimesh

from jaxgrasp import shapes as S
from jaxgrasp.errors import ShapeError

N_RAYS = 10_000  # per analytic shape, against mj_ray
N_MESH_RAYS = 4_000  # per tessellated shape, against trimesh
RAY_REL_TOL = 1e-6  # float64 |t - t_ref| / max(t_ref, size), and normals
F32_FLIPS = 5  # of N_RAYS float32 rays may change hit / miss (grazing)
F32_RAY_TOL = 5e-4  # float32 |t - t_ref| / size: ~sqrt(eps) near tangency (seen: 1.3e-4)
SDF_TOL = 1e-9  # float64 sdf vs MuJoCo's point-sphere distance (analytic pairs)
SEGMENT_TOL = 1e-7  # float64 capsule clearance vs mj_geomDistance (GJK at ccd_tolerance 1e-12)
POLYTOPE_DELTA = 1e-9  # plane offset bracketing the trimesh polytope's rounding
CUP_SECTIONS = 96  # revolve() sections of the tessellated cup

# --------------------------------------------------------------------------- shared jits
# Every batch runs in chunks of CHUNK rows, so each (function, shape kind, dtype) compiles once.

CHUNK = 1024


def chunked(fn):
    """`fn(shape, *rows)` vmapped over rows, jitted once, run in fixed-size padded chunks."""
    batched = jax.jit(lambda shape, *rows: jax.vmap(fn, (None,) + (0,) * len(rows))(shape, *rows))

    def run(shape, *arrays):
        n = len(arrays[0])
        pad = -n % CHUNK
        arrays = [jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)]) for a in arrays]
        outs = [batched(shape, *(a[s:s + CHUNK] for a in arrays))
                for s in range(0, n + pad, CHUNK)]
        return jax.tree.map(lambda *x: jnp.concatenate(x)[:n], *outs)

    return run


def test_shapes_with_the_same_fields_have_distinct_treedefs():
    """Cylinder / Capsule and Box / Ellipsoid have the same fields; their treedefs must differ
    (else a jitted function may run one's compiled program for the other), and one jitted
    function gives each its own sdf."""
    pairs = [(S.Cylinder.default(), S.Capsule.default()), (S.Box.default(), S.Ellipsoid.default())]
    sdf = jax.jit(lambda shape, p: shape.sdf(p))
    p = jnp.array([0.9, 0.9, 0.9]) * pairs[1][0].aabb()[1]  # near a box corner
    for a, b in pairs:
        assert jax.tree.structure(a) != jax.tree.structure(b)
        for shape in (a, b, a):
            np.testing.assert_allclose(sdf(shape, p), shape.sdf(p), rtol=1e-6)
        assert abs(float(a.sdf(p)) - float(b.sdf(p))) > 1e-4


ray_batch = chunked(lambda s, o, d: s.ray_cast(o, d))
sdf_batch = chunked(lambda s, p: s.sdf(p))
normal_batch = chunked(lambda s, p: s.normal(p))
segment_batch = chunked(lambda s, a, b: s.segment_distance(a, b))


def _probe(shape, p, origin, direction):
    """Everything a shape computes for one point and one ray (float32 tests)."""
    return {
        "grad": jax.grad(shape.sdf)(p),
        "normal": shape.normal(p),
        "sdf": shape.sdf(p),
        "ray": shape.ray_cast(origin, direction),
        "segment": jax.value_and_grad(shape.segment_distance, (0, 1), has_aux=True)(p, origin),
        "mass": (shape.volume(), shape.com(), *shape.aabb(), shape.bounding_radius()),
    }


# One trace per shape kind (7): a size change that retraced would fail here.
probe_batch = jax.jit(chex.assert_max_traces(
    lambda s, p, o, d: jax.vmap(_probe, (None, 0, 0, 0))(s, p, o, d), n=7))


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


def analytic_shapes(dtype):
    """(shape, MJCF type, MJCF size) with sizes unlike the defaults."""
    a = lambda *x: jnp.asarray(x if len(x) > 1 else x[0], dtype)
    return [
        (S.Sphere(a(0.021)), "sphere", "0.021"),
        (S.Box(a(0.011, 0.017, 0.029)), "box", "0.011 0.017 0.029"),
        (S.Cylinder(a(0.013), a(0.027)), "cylinder", "0.013 0.027"),
        (S.Capsule(a(0.012), a(0.021)), "capsule", "0.012 0.021"),
        (S.Ellipsoid(a(0.014, 0.019, 0.031)), "ellipsoid", "0.014 0.019 0.031"),
    ]


def one_geom_model(mj_type: str, mj_size: str, extra: str = "") -> tuple:
    xml = f"""<mujoco><option ccd_tolerance="1e-12" ccd_iterations="500"/><worldbody>
      <geom type="{mj_type}" size="{mj_size}"/>{extra}</worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return m, d


def random_rays(rng, half_extents, n):
    """A quarter from inside the bounding box, the rest from outside aimed into it."""
    h = np.asarray(half_extents, float)
    n_in = n // 4
    o_in = rng.uniform(-0.95 * h, 0.95 * h, (n_in, 3))
    d_in = rng.normal(size=(n_in, 3))
    u = rng.normal(size=(n - n_in, 3))
    o_out = u / np.linalg.norm(u, axis=1, keepdims=True) * rng.uniform(1.5, 4.0, (n - n_in, 1))
    o_out *= np.linalg.norm(h)
    d_out = rng.uniform(-1.3 * h, 1.3 * h, (n - n_in, 3)) - o_out
    o, d = np.concatenate([o_in, o_out]), np.concatenate([d_in, d_out])
    return o, d / np.linalg.norm(d, axis=1, keepdims=True)


def random_rotations(rng, n):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    out = np.empty((n, 9))
    for i in range(n):
        mujoco.mju_quat2Mat(out[i], q[i])
    return out.reshape(n, 3, 3)


# --------------------------------------------------------------------------- trimesh helpers


class _AabbTree:
    """Stand-in for trimesh's rtree triangle index (rtree is not a dependency): the same
    `bounds` / `intersection` API, answered by an exhaustive AABB overlap test, so trimesh's own
    ray, contains and closest-point code runs unchanged."""

    def __init__(self, mesh):
        tri = mesh.triangles
        self.lo, self.hi = tri.min(axis=1), tri.max(axis=1)
        self.bounds = np.concatenate([self.lo.min(axis=0), self.hi.max(axis=0)])

    def intersection(self, box):
        box = np.asarray(box)
        return np.nonzero(np.all(self.lo <= box[3:], 1) & np.all(self.hi >= box[:3], 1))[0]


def indexed(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    mesh._cache["triangles_tree"] = _AabbTree(mesh)
    return mesh


def trimesh_first_hit(mesh, o, d, chunk=500):
    """(hit, t) of the first crossing with t >= 0, by trimesh's triangle ray engine."""
    t_first = np.full(len(o), np.inf)
    for s in range(0, len(o), chunk):
        loc, ray, _ = mesh.ray.intersects_location(o[s:s + chunk], d[s:s + chunk],
                                                   multiple_hits=True)
        t = np.einsum("ij,ij->i", loc - o[s + ray], d[s + ray])
        np.minimum.at(t_first, s + ray, np.where(t >= 0, t, np.inf))
    return np.isfinite(t_first), t_first


def trimesh_signed_distance(mesh, p, chunk=100):
    """Distance to the nearest triangle (trimesh's point-triangle routine over every triangle;
    its candidate search in `proximity.closest_point` misses some), negative inside by
    trimesh's `contains`."""
    tri = mesh.triangles
    dist = np.empty(len(p))
    for s in range(0, len(p), chunk):
        q = np.repeat(p[s:s + chunk], len(tri), axis=0)
        near = trimesh.triangles.closest_point(np.tile(tri, (len(q) // len(tri), 1, 1)), q)
        dist[s:s + chunk] = np.linalg.norm(near - q, axis=1).reshape(-1, len(tri)).min(axis=1)
    return np.where(mesh.contains(p), -dist, dist)


def cup_mesh(cup: S.Cup) -> trimesh.Trimesh:
    r, h, w, b = (float(x) for x in (cup.radius, cup.half_height, cup.wall, cup.bottom))
    profile = np.array([[0, -h], [r, -h], [r, h], [r - w, h], [r - w, b - h], [0, b - h]])
    return indexed(trimesh.creation.revolve(profile, sections=CUP_SECTIONS))


def cup_brackets(cup: S.Cup):
    """Cups that hold / are held by the inscribed-polygon mesh: (grown, shrunk)."""
    c = np.cos(np.pi / CUP_SECTIONS)
    r, ri = cup.radius, cup.inner_radius
    grown = S.Cup(r, cup.half_height, r - c * ri, cup.bottom)
    shrunk = S.Cup(c * r, cup.half_height, c * r - ri, cup.bottom)
    return grown, shrunk


def offset_planes(shape: S.Convex, delta: float) -> S.Convex:
    planes = shape.planes.at[:, 3].add(delta)
    return S.Convex(planes, shape.vertices, shape.faces)


def check_against_mesh(shape, grown, shrunk, mesh, o, d):
    """The bracketing argument: for rays whose hit/miss and start (in/out) are the same for
    `grown` ⊇ mesh ⊇ `shrunk`, the mesh's first crossing lies between theirs, and ours must
    agree on hit/miss and lie within the bracket's width of the mesh's distance."""
    ours, big, small = (ray_batch(s, jnp.asarray(o), jnp.asarray(d)) for s in
                        (shape, grown, shrunk))
    inside_big = np.asarray(sdf_batch(grown, jnp.asarray(o))) <= 0
    inside_small = np.asarray(sdf_batch(shrunk, jnp.asarray(o))) <= 0
    robust = (np.asarray(big.hit) == np.asarray(small.hit)) & (inside_big == inside_small)
    hit_mesh, t_mesh = trimesh_first_hit(mesh, o, d)
    assert robust.mean() > 0.97
    assert np.array_equal(np.asarray(ours.hit)[robust], hit_mesh[robust])
    both = robust & hit_mesh
    width = np.abs(np.asarray(big.t) - np.asarray(small.t))[both]
    assert np.all(np.abs(np.asarray(ours.t)[both] - t_mesh[both]) <= width + 1e-9)
    assert 0.2 < hit_mesh.mean() < 0.95  # the sample exercises both outcomes


# --------------------------------------------------------------------------- ray casts


@pytest.mark.x64
@pytest.mark.parametrize("index", range(5), ids=["sphere", "box", "cylinder", "capsule",
                                                  "ellipsoid"])
def test_ray_cast_matches_mj_ray(x64, index):
    shape, mj_type, mj_size = analytic_shapes(jnp.float64)[index]
    m, d = one_geom_model(mj_type, mj_size)
    rng = np.random.default_rng(index)
    o, u = random_rays(rng, np.asarray(shape.aabb()[1]), N_RAYS)
    t_ref, n_ref = np.empty(N_RAYS), np.zeros((N_RAYS, 3))
    geomid = np.zeros(1, np.int32)
    for i in range(N_RAYS):
        t_ref[i] = mujoco.mj_ray(m, d, o[i], u[i], None, 1, -1, geomid, n_ref[i])
    hit = ray_batch(shape, jnp.asarray(o), jnp.asarray(u))
    hit_ref = t_ref >= 0
    assert 0.3 < hit_ref.mean() < 0.9
    np.testing.assert_array_equal(np.asarray(hit.hit), hit_ref)
    scale = float(shape.bounding_radius())
    err = np.abs(np.asarray(hit.t) - t_ref) / np.maximum(np.abs(t_ref), scale)
    assert err.max() <= RAY_REL_TOL
    np.testing.assert_allclose(np.asarray(hit.normal)[hit_ref], n_ref[hit_ref], atol=RAY_REL_TOL)
    np.testing.assert_allclose(np.asarray(hit.point)[hit_ref],
                               (o + t_ref[:, None] * u)[hit_ref], atol=RAY_REL_TOL * scale)
    assert np.all(np.asarray(hit.t)[~hit_ref] == -1)
    assert np.all(np.asarray(hit.normal)[~hit_ref] == 0)
    # the same rays in float32 (the GPU's dtype): grazing rays may flip, distances lose digits
    shape32 = jax.tree.map(lambda x: x.astype(jnp.float32), shape)
    hit32 = ray_batch(shape32, jnp.asarray(o, jnp.float32), jnp.asarray(u, jnp.float32))
    assert hit32.t.dtype == jnp.float32
    agree = np.asarray(hit32.hit) == hit_ref
    assert (~agree).sum() <= F32_FLIPS
    both = agree & hit_ref
    err32 = np.abs(np.asarray(hit32.t, float) - t_ref)[both] / scale
    assert err32.max() <= F32_RAY_TOL


def convex_cases():
    rng = np.random.default_rng(7)
    rot = trimesh.transformations.random_rotation_matrix(rng.random(3))
    box = trimesh.creation.box(extents=(0.02, 0.03, 0.05), transform=rot)
    return {
        "icosphere": trimesh.creation.icosphere(subdivisions=1, radius=0.02).vertices,
        "box": box.vertices,
        "random_hull": rng.normal(scale=0.015, size=(40, 3)),
    }


@pytest.mark.parametrize("name", ["icosphere", "box", "random_hull"])
def test_convex_ray_cast_matches_trimesh(x64, name):
    points = convex_cases()[name]
    shape, error = S.convex_from_points(points, dtype=jnp.float64)
    assert error == 0.0  # within the vertex budget: the exact hull
    mesh = indexed(trimesh.convex.convex_hull(points))
    o, d = random_rays(np.random.default_rng(1), mesh.bounds[1] - mesh.bounds.mean(0),
                       N_MESH_RAYS)
    o = o + mesh.bounds.mean(0)
    check_against_mesh(shape, offset_planes(shape, POLYTOPE_DELTA),
                       offset_planes(shape, -POLYTOPE_DELTA), mesh, o, d)


def test_cup_ray_cast_matches_tessellated_cup(x64):
    cup = S.Cup(*(jnp.asarray(x, jnp.float64) for x in (0.03, 0.04, 0.004, 0.004)))
    rng = np.random.default_rng(3)
    o, d = random_rays(rng, np.asarray(cup.aabb()[1]), N_MESH_RAYS)
    # plus rays straight into the opening, which must reach the floor or the inner wall
    o_top = np.column_stack([rng.uniform(-0.02, 0.02, (500, 2)), np.full(500, 0.1)])
    d_top = np.column_stack([rng.normal(scale=0.1, size=(500, 2)), -np.ones(500)])
    o, d = np.concatenate([o, o_top]), np.concatenate([d, d_top])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    check_against_mesh(cup, *cup_brackets(cup), cup_mesh(cup), o, d)


def test_cup_ray_cast_surfaces(x64):
    """Hand-checked cases: rim, floor, inner wall from the cavity, outer wall, from inside."""
    cup = S.Cup.default()
    f64 = lambda *x: jnp.asarray(x, jnp.float64)
    cases = [  # origin, direction, t, normal
        (f64(0.028, 0, 0.1), f64(0, 0, -1), 0.06, (0, 0, 1)),  # rim annulus
        (f64(0.0, 0, 0.1), f64(0, 0, -1), 0.136, (0, 0, 1)),  # cavity floor
        (f64(0.0, 0, 0.0), f64(1, 0, 0), 0.026, (-1, 0, 0)),  # inner wall from the cavity
        (f64(0.1, 0, 0.0), f64(-1, 0, 0), 0.07, (1, 0, 0)),  # outer wall
        (f64(0.028, 0, 0.0), f64(1, 0, 0), 0.002, (1, 0, 0)),  # from inside the wall: exit
        (f64(0.0, 0, -0.038), f64(0, 0, -1), 0.002, (0, 0, -1)),  # from inside the bottom
        (f64(0.0, 0, 0.1), f64(0, 0, 1), -1.0, (0, 0, 0)),  # away: miss
    ]
    o, d, t, n = (jnp.stack([jnp.asarray(c[i], jnp.float64) for c in cases]) for i in range(4))
    hit = ray_batch(cup, o, d)
    np.testing.assert_allclose(np.asarray(hit.t), t, atol=1e-12)
    np.testing.assert_allclose(np.asarray(hit.normal), n, atol=1e-12)


# --------------------------------------------------------------------------- signed distances


@pytest.mark.x64
@pytest.mark.parametrize("index", range(5), ids=["sphere", "box", "cylinder", "capsule",
                                                  "ellipsoid"])
def test_sdf_matches_mujoco_point_distance(x64, index):
    """sdf(p) = mj_geomDistance(tiny sphere at p, geom) + its radius, inside and outside."""
    shape, mj_type, mj_size = analytic_shapes(jnp.float64)[index]
    eps = 1e-6
    m, d = one_geom_model(mj_type, mj_size, f'<geom type="sphere" size="{eps}" pos="1 0 0"/>')
    rng = np.random.default_rng(10 + index)
    h = np.asarray(shape.aabb()[1])
    p = rng.uniform(-1.6 * h, 1.6 * h, (400, 3))
    ref = np.empty(len(p))
    for i in range(len(p)):
        d.geom_xpos[1] = p[i]
        ref[i] = mujoco.mj_geomDistance(m, d, 1, 0, 1.0, None) + eps
    ours = np.asarray(sdf_batch(shape, jnp.asarray(p)))
    assert 0.1 < (ref < 0).mean() < 0.9
    np.testing.assert_array_equal(ours < 0, ref < 0)
    np.testing.assert_allclose(ours, ref, atol=SDF_TOL)


@pytest.mark.parametrize("name", ["icosphere", "box", "random_hull"])
def test_convex_sdf_against_trimesh(x64, name):
    """Exact inside, a lower bound outside; the sign agrees with trimesh's `contains`."""
    points = convex_cases()[name]
    shape, _ = S.convex_from_points(points, dtype=jnp.float64)
    mesh = indexed(trimesh.convex.convex_hull(points))
    rng = np.random.default_rng(2)
    lo, hi = mesh.bounds
    p = rng.uniform(lo - 0.3 * (hi - lo), hi + 0.3 * (hi - lo), (600, 3))
    ours = np.asarray(sdf_batch(shape, jnp.asarray(p)))
    true = trimesh_signed_distance(mesh, p)
    clear = np.abs(ours) > 1e-9
    np.testing.assert_array_equal((ours < 0)[clear], mesh.contains(p[clear]))
    inside = ours < 0
    np.testing.assert_allclose(ours[inside], true[inside], atol=1e-12)
    assert np.all(ours[~inside] <= true[~inside] + 1e-12)


def test_cup_sdf_against_tessellated_cup(x64):
    cup = S.Cup(*(jnp.asarray(x, jnp.float64) for x in (0.03, 0.04, 0.004, 0.004)))
    mesh = cup_mesh(cup)
    sagitta = float(cup.radius) * (1 - np.cos(np.pi / CUP_SECTIONS))
    rng = np.random.default_rng(4)
    p = rng.uniform(-0.045, 0.045, (800, 3)) * np.array([1, 1, 1.2])
    ours = np.asarray(sdf_batch(cup, jnp.asarray(p)))
    true = trimesh_signed_distance(mesh, p)
    np.testing.assert_allclose(ours, true, atol=sagitta + 1e-12)
    clear = np.abs(ours) > sagitta
    np.testing.assert_array_equal((ours < 0)[clear], mesh.contains(p[clear]))
    assert 0.05 < (ours < 0).mean() < 0.5


def all_shapes(dtype):
    shapes = [s for s, _, _ in analytic_shapes(dtype)]
    shapes.append(jax.tree.map(lambda x: jnp.asarray(x, dtype), S.Cup.default()))
    shapes.append(S.convex_from_points(convex_cases()["random_hull"], dtype=dtype)[0])
    return shapes


def special_points(shape):
    """Centre, axis, faces, edges, corners and far points of the shape's bounding box."""
    h = np.asarray(shape.aabb()[1], float)
    grid = np.array(np.meshgrid(*[[-1.0, -0.5, 0.0, 0.5, 1.0, 2.0]] * 3)).reshape(3, -1).T
    return grid * h


def probe_inputs(shape):
    """Special points (centre, axis, faces, edges, corners, far) and rays through them,
    including axis-parallel rays and a zero direction."""
    p = special_points(shape)
    origins = np.roll(p, 7, axis=0) * 1.5
    directions = p - origins
    directions[0] = 0.0  # degenerate: a miss
    origins[1], directions[1] = (0.0, 0.0, 0.2), (0.0, 0.0, -1.0)  # down the axis
    return tuple(jnp.asarray(x, jnp.float32) for x in (p, origins, directions))


@pytest.mark.parametrize("index", range(7), ids=["sphere", "box", "cylinder", "capsule",
                                                  "ellipsoid", "cup", "convex"])
def test_float32_outputs_finite_with_unit_normals(index):
    shape = all_shapes(jnp.float32)[index]
    out = probe_batch(shape, *probe_inputs(shape))
    for leaf in jax.tree.leaves(out):
        assert leaf.dtype in (jnp.float32, jnp.bool_), shape.kind
        assert np.all(np.isfinite(np.asarray(leaf))), shape.kind
    np.testing.assert_allclose(np.linalg.norm(out["normal"], axis=1), 1.0, atol=1e-5)
    ray = out["ray"]
    assert not bool(ray.hit[0]) and float(ray.t[0]) == -1.0
    assert bool(ray.hit[1])
    hit = np.asarray(ray.hit)
    np.testing.assert_allclose(np.linalg.norm(ray.normal, axis=1)[hit], 1.0, atol=1e-5)
    assert np.all(np.asarray(ray.normal)[~hit] == 0)


def test_size_change_does_not_recompile():
    """`probe_batch` allows one trace per shape kind: new sizes must reuse it."""
    for shape in all_shapes(jnp.float32):
        inputs = probe_inputs(shape)
        for scale in (1.0, 1.3, 0.7):
            scaled = jax.tree.map(lambda x, s=scale: x * s if x.dtype == jnp.float32 else x,
                                  shape)
            probe_batch(scaled, *inputs)


def test_normals_match_finite_differences(x64):
    """normal(p) points along the sdf's steepest ascent at surface points of every shape."""
    rng = np.random.default_rng(5)
    for shape in all_shapes(jnp.float64):
        o, d = random_rays(rng, np.asarray(shape.aabb()[1]), 200)
        hit = ray_batch(shape, jnp.asarray(o), jnp.asarray(d))
        pts = np.asarray(hit.point)[np.asarray(hit.hit)]
        # step off the surface along the returned normal: the sdf grows at unit rate
        n = np.asarray(hit.normal)[np.asarray(hit.hit)]
        step = 1e-7
        grow = (np.asarray(sdf_batch(shape, jnp.asarray(pts + step * n)))
                - np.asarray(sdf_batch(shape, jnp.asarray(pts - step * n)))) / (2 * step)
        assert np.median(grow) > 0.999, shape.kind
        np.testing.assert_allclose(np.asarray(normal_batch(shape, jnp.asarray(pts + step * n))),
                                   n, atol=1e-5, err_msg=shape.kind)


# --------------------------------------------------------------------------- segment distance


@pytest.mark.parametrize("index", range(5), ids=["sphere", "box", "cylinder", "capsule",
                                                  "ellipsoid"])
def test_capsule_clearance_matches_mj_geom_distance(x64, index):
    shape, mj_type, mj_size = analytic_shapes(jnp.float64)[index]
    radius, half = 0.006, 0.018
    m, d = one_geom_model(mj_type, mj_size,
                          f'<geom type="capsule" size="{radius} {half}" pos="1 0 0"/>')
    rng = np.random.default_rng(20 + index)
    n = 600
    centres = rng.uniform(-1, 1, (n, 3)) * (np.asarray(shape.aabb()[1]) + radius + half)
    rots = random_rotations(rng, n)
    ref = np.empty(n)
    for i in range(n):
        d.geom_xpos[1], d.geom_xmat[1] = centres[i], rots[i].ravel()
        ref[i] = mujoco.mj_geomDistance(m, d, 1, 0, 1.0, None)
    axis = rots[:, :, 2] * half
    dist, point = segment_batch(shape, jnp.asarray(centres - axis), jnp.asarray(centres + axis))
    ours = np.asarray(dist) - radius
    apart = ref > 1e-4
    assert apart.sum() > 100 and (ref < -1e-4).sum() > 50
    np.testing.assert_array_equal(ours[ref < -1e-4] < 0, True)
    np.testing.assert_allclose(ours[apart], ref[apart], atol=SEGMENT_TOL)
    # the returned point lies on the segment
    t = np.einsum("ij,ij->i", np.asarray(point) - (centres - axis), axis) / (2 * half**2)
    assert np.all((t > -1e-9) & (t < 1 + 1e-9))


def test_cup_segment_distance_finds_the_global_minimum(x64):
    """A segment across the open top: its nearest point is on the rim, not a local minimum."""
    cup = S.Cup(*(jnp.asarray(x, jnp.float64) for x in (0.03, 0.04, 0.004, 0.004)))
    p0, p1 = jnp.array([[-0.05, 0.0, 0.05]]), jnp.array([[0.05, 0.0, 0.05]])
    dist, _ = segment_batch(cup, p0, p1)
    dense = np.asarray(sdf_batch(cup, jnp.linspace(p0[0], p1[0], 20001)))
    assert abs(float(dist[0]) - dense.min()) < 1e-9
    np.testing.assert_allclose(float(dist[0]), 0.01, atol=1e-9)  # 10 mm above the rim


# --------------------------------------------------------------------------- mass properties


def reference_meshes():
    """Tessellated twins of the analytic shapes, and the cup, with their tessellation error."""
    out = []
    for shape, _, _ in analytic_shapes(jnp.float64):
        if isinstance(shape, S.Sphere):
            mesh = trimesh.creation.icosphere(5, radius=float(shape.radius))
        elif isinstance(shape, S.Box):
            mesh = trimesh.creation.box(extents=2 * np.asarray(shape.half_size))
        elif isinstance(shape, S.Cylinder):
            mesh = trimesh.creation.cylinder(float(shape.radius), 2 * float(shape.half_height),
                                             sections=512)
        elif isinstance(shape, S.Capsule):
            mesh = trimesh.creation.capsule(2 * float(shape.half_height), float(shape.radius),
                                            count=[64, 64])
        else:
            mesh = trimesh.creation.icosphere(5, radius=1.0)
            mesh.apply_scale(np.asarray(shape.radii))
        out.append((shape, mesh))
    cup = S.Cup(*(jnp.asarray(x, jnp.float64) for x in (0.03, 0.04, 0.004, 0.004)))
    out.append((cup, cup_mesh(cup)))
    return out


def test_volume_com_bounds_match_meshes(x64):
    for shape, mesh in reference_meshes():
        assert mesh.is_volume
        np.testing.assert_allclose(float(shape.volume()), mesh.volume, rtol=2e-3,
                                   err_msg=shape.kind)
        np.testing.assert_allclose(np.asarray(shape.com()), mesh.center_mass, atol=2e-5,
                                   err_msg=shape.kind)
        lo, hi = shape.aabb()
        np.testing.assert_allclose(np.stack([lo, hi]), mesh.bounds, atol=1e-4,
                                   err_msg=shape.kind)
        r = float(shape.bounding_radius())
        assert np.linalg.norm(mesh.vertices, axis=1).max() <= r + 1e-12
        np.testing.assert_allclose(np.linalg.norm(mesh.vertices, axis=1).max(), r, rtol=1e-3)


def test_cup_com_below_middle():
    assert float(S.Cup.default().com()[2]) < -1e-3


def test_convex_mass_properties_match_trimesh_hull(x64):
    points = convex_cases()["random_hull"]
    shape, _ = S.convex_from_points(points, dtype=jnp.float64)
    hull = trimesh.convex.convex_hull(points)
    np.testing.assert_allclose(float(shape.volume()), hull.volume, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(shape.com()), hull.center_mass, atol=1e-14)
    np.testing.assert_allclose(np.stack(shape.aabb()), hull.bounds, atol=0)


def test_convex_vertex_budget_and_reported_error(x64):
    """A 642-vertex icosphere within 64 vertices: the hull shrinks, the returned error is the
    Hausdorff distance (checked with trimesh's closest points) and the sizes are padded."""
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.02)
    shape, error = S.convex_from_points(sphere.vertices, max_vertices=64, dtype=jnp.float64)
    assert shape.vertices.shape == (64, 3) and shape.planes.shape == (124, 4)
    kept = indexed(trimesh.convex.convex_hull(np.asarray(shape.vertices)))
    assert len(kept.vertices) == 64
    gap = trimesh_signed_distance(kept, sphere.vertices)
    np.testing.assert_allclose(error, gap.max(), rtol=1e-6)
    assert 0 < error < 0.002  # 1.3 mm on a 20 mm sphere
    assert np.all(np.asarray(sdf_batch(shape, jnp.asarray(sphere.vertices))) >= -1e-12)
    np.testing.assert_allclose(float(shape.volume()), kept.volume, rtol=1e-12)


def test_convex_from_flat_points_raises():
    with pytest.raises(ShapeError, match="flat"):
        flat = np.column_stack([np.random.default_rng(0).random((10, 2)), np.zeros(10)])
        S.convex_from_points(flat)


def test_float64_in_float64_out(x64):
    p = jnp.array([[0.05, 0.01, 0.02]], jnp.float64)
    for shape in all_shapes(jnp.float64):
        hit = ray_batch(shape, p, -p)
        outs = [sdf_batch(shape, p), hit.t, hit.point, hit.normal, normal_batch(shape, p),
                *segment_batch(shape, p, -p), shape.volume(), shape.com()]
        assert all(x.dtype == jnp.float64 for x in outs), shape.kind
