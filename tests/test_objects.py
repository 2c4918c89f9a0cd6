"""GraspObject: construction and validation, frames, forbidden regions, mesh loading."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
import trimesh

from jaxgrasp import objects as O
from jaxgrasp import shapes as S
from jaxgrasp.errors import ParameterError, ShapeError

MESHES = Path(__file__).parent / "data" / "meshes"
FRAME_TOL = 1e-12  # float64 frame maps vs MuJoCo's quaternion maths
CLEARANCE_TOL = 1e-7  # float64 capsule clearance in the hand frame vs mj_geomDistance
#: Part of the float64 core that CI runs again with JAX_ENABLE_X64=1.
pytestmark = pytest.mark.x64

ray_hits = jax.jit(jax.vmap(lambda s, o, d: s.ray_cast(o, d), in_axes=(None, 0, 0)))
masks = jax.jit(jax.vmap(O.forbidden_mask, in_axes=(None, 0, 0)))


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


# --------------------------------------------------------------------------- construction


def test_default_object_is_the_papers_cylinder():
    obj = O.make_object()
    assert isinstance(obj.shape, S.Cylinder)
    summary = O.object_summary(obj)
    assert summary == {
        "kind": "cylinder",
        "pose": {"pos": [0.0, 0.0, 0.0], "quat": [1.0, 0.0, 0.0, 0.0]},
        "mass": 0.02,
        "mu": pytest.approx(1 / 3),
        "radius": 0.015,
        "height": 0.06,
        "forbidden": [],
    }


@pytest.mark.parametrize("kind, sizes, expected", [
    ("sphere", dict(radius=0.025), dict(radius=0.025)),
    ("cylinder", dict(radius=0.02, height=0.07), dict(radius=0.02, height=0.07)),
    ("capsule", dict(radius=0.01, height=0.04), dict(radius=0.01, height=0.04)),
    ("box", dict(size=(0.02, 0.03, 0.04)), dict(size=[0.02, 0.03, 0.04])),
    ("ellipsoid", dict(size=(0.02, 0.03, 0.05)), dict(size=[0.02, 0.03, 0.05])),
    ("cup", dict(radius=0.035, height=0.09, wall=0.003, bottom=0.005),
     dict(radius=0.035, height=0.09, wall=0.003, bottom=0.005)),
])
def test_sizes_round_trip_through_the_summary(kind, sizes, expected):
    obj = O.make_object(kind, **sizes, mass=0.05, mu=0.8, pos=(0.01, -0.02, 0.1),
                        quat=(0.0, 0.0, 0.0, 2.0))
    summary = json.loads(json.dumps(O.object_summary(obj)))
    assert summary["kind"] == kind
    for name, value in expected.items():
        assert summary[name] == value
    assert summary["pose"] == {"pos": [0.01, -0.02, 0.1], "quat": [0.0, 0.0, 0.0, 1.0]}
    assert (summary["mass"], summary["mu"]) == (0.05, 0.8)


def test_every_kind_has_a_default(x64):
    for kind in ("sphere", "cylinder", "capsule", "box", "ellipsoid", "cup"):
        obj = O.make_object(kind)
        assert obj.pos.dtype == jnp.float64 and float(obj.shape.volume()) > 0


@pytest.mark.parametrize("kwargs, error, words", [
    (dict(kind="sphere", radius=-0.01), ShapeError, "sphere radius must be positive"),
    (dict(kind="cylinder", height=0.0), ShapeError, "cylinder height must be positive"),
    (dict(kind="box", size=(0.01, 0.02)), ShapeError, "box size must have shape (3,)"),
    (dict(kind="ellipsoid", size=(0.01, np.nan, 0.02)), ShapeError, "must be finite"),
    (dict(kind="cup", wall=0.03), ShapeError, "cup wall (0.03) must be thinner"),
    (dict(kind="cup", bottom=0.09), ShapeError, "cup bottom (0.09) must be thinner"),
    (dict(kind="teapot"), ShapeError, "unknown object kind 'teapot'"),
    (dict(kind="sphere", height=0.02), ShapeError, "a sphere takes no 'height'"),
    (dict(kind="mesh"), ShapeError, "needs a mesh_path"),
    (dict(mass=0.0), ParameterError, "mass must be positive"),
    (dict(mass=-1.0), ParameterError, "mass must be positive"),
    (dict(mu=0.0), ParameterError, "mu must be positive"),
    (dict(mu=np.inf), ParameterError, "mu must be finite"),
    (dict(pos=(0.0, np.nan, 0.0)), ParameterError, "pos must be finite"),
    (dict(quat=(0.0, 0.0, 0.0, 0.0)), ParameterError, "quat must be non-zero"),
    (dict(kind="box", forbidden=[O.cup_rim(0.001)]), ParameterError, "needs a cup"),
])
def test_bad_input_raises_one_line_error(kwargs, error, words):
    with pytest.raises(error) as info:
        O.make_object(**kwargs)
    message = str(info.value)
    assert words in message and "\n" not in message
    assert isinstance(info.value, ValueError)


def test_bad_regions_raise():
    with pytest.raises(ParameterError, match="z0 <= z1"):
        O.band(0.02, 0.01)
    with pytest.raises(ParameterError, match="axis in 0..2"):
        O.face(3, 1)
    with pytest.raises(ParameterError, match="non-zero"):
        O.halfspace((0, 0, 0), 0.0)


def test_object_is_a_pytree_with_static_region_kinds():
    obj = O.make_object("cup")
    leaves, treedef = jax.tree.flatten(obj)
    assert all(isinstance(x, jax.Array) for x in leaves)
    assert "cup_rim" in str(treedef)  # kinds are part of the treedef
    rebuilt = jax.tree.unflatten(treedef, leaves)
    assert O.object_summary(rebuilt) == O.object_summary(obj)


# --------------------------------------------------------------------------- frames


def test_frames_match_mujoco_quaternion_maths(x64):
    rng = np.random.default_rng(0)
    quat = rng.normal(size=4)
    obj = O.make_object(pos=(0.1, -0.2, 0.3), quat=quat)
    quat = quat / np.linalg.norm(quat)
    p = rng.normal(size=3)
    ref = np.zeros(3)
    mujoco.mju_rotVecQuat(ref, p, quat)
    np.testing.assert_allclose(O.rotate_to_hand(obj, jnp.asarray(p)), ref, atol=FRAME_TOL)
    np.testing.assert_allclose(O.to_hand(obj, jnp.asarray(p)), ref + [0.1, -0.2, 0.3],
                               atol=FRAME_TOL)
    back = O.to_object(obj, O.to_hand(obj, jnp.asarray(p)))
    np.testing.assert_allclose(back, p, atol=FRAME_TOL)
    np.testing.assert_allclose(O.rotate_to_object(obj, O.rotate_to_hand(obj, jnp.asarray(p))),
                               p, atol=FRAME_TOL)


def test_hand_frame_clearance_matches_mj_geom_distance(x64):
    """A posed cylinder and capsules given in the hand frame, against MuJoCo with the same
    poses."""
    rng = np.random.default_rng(1)
    pos, quat = np.array([0.02, -0.01, 0.12]), rng.normal(size=4)
    quat /= np.linalg.norm(quat)
    obj = O.make_object("cylinder", radius=0.013, height=0.05, pos=pos, quat=quat)
    xml = """<mujoco><option ccd_tolerance="1e-12" ccd_iterations="500"/><worldbody>
      <geom type="cylinder" size="0.013 0.025"/><geom type="capsule" size="0.005 0.015"/>
      </worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    d.geom_xpos[0] = pos
    mujoco.mju_quat2Mat(d.geom_xmat[0], quat)
    n = 200
    centres = pos + rng.uniform(-0.05, 0.05, (n, 3))
    ref, p0, p1 = np.empty(n), np.empty((n, 3)), np.empty((n, 3))
    for i in range(n):
        q = rng.normal(size=4)
        mujoco.mju_quat2Mat(d.geom_xmat[1], q / np.linalg.norm(q))
        d.geom_xpos[1] = centres[i]
        axis = d.geom_xmat[1].reshape(3, 3)[:, 2] * 0.015
        p0[i], p1[i] = centres[i] - axis, centres[i] + axis
        ref[i] = mujoco.mj_geomDistance(m, d, 1, 0, 1.0, None)
    dist, point = jax.jit(jax.vmap(O.segment_distance_hand, in_axes=(None, 0, 0)))(
        obj, jnp.asarray(p0), jnp.asarray(p1))
    apart = ref > 1e-4
    assert apart.sum() > 50
    np.testing.assert_allclose(np.asarray(dist)[apart] - 0.005, ref[apart], atol=CLEARANCE_TOL)
    # the point is on the hand-frame segment
    off = np.linalg.norm(np.cross(np.asarray(point) - p0, p1 - p0), axis=1)
    assert off.max() < 1e-12


# --------------------------------------------------------------------------- forbidden regions


def _surface_contacts(shape, origins, directions):
    hit = ray_hits(shape, jnp.asarray(origins, jnp.float32), jnp.asarray(directions, jnp.float32))
    assert bool(jnp.all(hit.hit))
    return hit.point, hit.normal


def test_cup_forbids_rim_and_inside_by_default():
    """The paper's Fig. 7: the rim and the inside of a cup are not authorised."""
    cup = O.make_object("cup")
    assert cup.forbidden.kinds == ("cup_rim", "cup_inside")
    down, side = (0.0, 0.0, -1.0), (-1.0, 0.0, 0.0)
    cases = [  # origin, direction, forbidden
        ((0.028, 0.0, 0.1), down, True),  # rim annulus
        ((0.0, 0.005, 0.1), down, True),  # cavity floor
        ((0.01, 0.0, 0.0), (1.0, 0.0, 0.0), True),  # inner wall, from the cavity
        ((0.1, 0.0, 0.0), side, False),  # outer wall, mid height
        ((0.1, 0.0, -0.035), side, False),  # outer wall, low
        ((0.01, 0.0, -0.1), (0.0, 0.0, 1.0), False),  # outside of the bottom
        ((0.1, 0.0, 0.039), side, True),  # outer wall within the rim tolerance
    ]
    origins, directions, expected = (np.array([c[i] for c in cases]) for i in range(3))
    point, normal = _surface_contacts(cup.shape, origins, directions)
    np.testing.assert_array_equal(np.asarray(masks(cup, point, normal)), expected)


def test_cylinder_caps_band_face_and_halfspace():
    regions = {
        "caps": [O.caps()],
        "band": [O.band(0.0, 0.01)],
        "face": [O.face(0, -1)],
        "halfspace": [O.halfspace((0.0, 2.0, 0.0), 0.02)],  # y > 0.01
    }
    origins = np.array([[0, 0, 0.1], [0, 0, -0.1], [0.1, 0, 0.005], [-0.1, 0, 0.02],
                        [0, 0.1, -0.02], [0.1, 0, -0.02]])
    directions = np.array([[0, 0, -1], [0, 0, 1], [-1, 0, 0], [1, 0, 0], [0, -1, 0], [-1, 0, 0]])
    expected = {  # top cap, bottom cap, +x side in band, -x side, +y side, +x side low
        "caps": [True, True, False, False, False, False],
        "band": [False, False, True, False, False, False],
        "face": [False, False, False, True, False, False],
        "halfspace": [False, False, False, False, True, False],
    }
    for name, region in regions.items():
        obj = O.make_object("cylinder", forbidden=region)
        point, normal = _surface_contacts(obj.shape, origins, directions)
        np.testing.assert_array_equal(np.asarray(masks(obj, point, normal)), expected[name],
                                      err_msg=name)


def test_box_face_region():
    obj = O.make_object("box", forbidden=[O.face(2, 1)])
    origins = np.array([[0, 0, 0.1], [0, 0, -0.1], [0.1, 0, 0], [0, 0.1, 0]])
    point, normal = _surface_contacts(obj.shape, origins, -origins / 0.1)
    np.testing.assert_array_equal(np.asarray(masks(obj, point, normal)),
                                  [True, False, False, False])


def _sharp_edge_distance(mesh, points, min_angle):
    """Reference: each point's distance to the nearest mesh edge whose faces meet at more than
    `min_angle` (trimesh's face adjacency; point-segment distances in NumPy)."""
    sharp = mesh.face_adjacency_edges[mesh.face_adjacency_angles > min_angle]
    a, b = mesh.vertices[sharp[:, 0]], mesh.vertices[sharp[:, 1]]
    ab = b - a
    t = np.clip(np.einsum("pek,ek->pe", points[:, None] - a, ab) / (ab * ab).sum(1), 0, 1)
    closest = a + t[..., None] * ab
    return np.linalg.norm(points[:, None] - closest, axis=-1).min(axis=1)


edge_gaps = jax.jit(jax.vmap(lambda s, p, n, c: s.edge_gap(p, n, c), in_axes=(None, 0, 0, None)))


@pytest.mark.parametrize("kind", ["box", "cylinder"])
def test_edge_gap_is_the_distance_to_the_sharp_edges(x64, kind):
    """Where faces meet square (a box's edges, a cylinder's rims), `edge_gap` is the distance
    to the nearest sharp edge of trimesh's mesh of the shape (a 512-gon cylinder: its side
    facets meet at 0.7 deg, below the 30 deg threshold); the box's hull as a padded `Convex`
    (repeated planes) gives the box's gaps."""
    if kind == "box":
        mesh = trimesh.creation.box(extents=(0.03, 0.04, 0.06))
        shapes = [S.Box(jnp.array([0.015, 0.02, 0.03])),
                  S.convex_from_points(mesh.vertices, dtype=jnp.float64)[0]]
    else:
        mesh = trimesh.creation.cylinder(radius=0.015, height=0.06, sections=512)
        shapes = [S.Cylinder(jnp.asarray(0.015), jnp.asarray(0.03))]
    points, faces = trimesh.sample.sample_surface(mesh, 400, seed=0)
    expected = _sharp_edge_distance(mesh, points, np.radians(30))
    for shape in shapes:
        gap = np.asarray(edge_gaps(shape, points, mesh.face_normals[faces], np.cos(np.radians(30))))
        np.testing.assert_allclose(gap, expected, atol=2e-6, err_msg=type(shape).__name__)


def test_edge_gap_bounds_the_distance_on_a_polytope(x64):
    """Faces meeting at an angle (an icosahedron's, 41.8 deg): `edge_gap` is at most the
    distance to the nearest edge within the face, and at least sin(41.8 deg) of it."""
    mesh = trimesh.creation.icosahedron()
    shape = S.convex_from_points(0.02 * mesh.vertices, dtype=jnp.float64)[0]
    points, faces = trimesh.sample.sample_surface(mesh, 400, seed=1)
    points = 0.02 * points
    reference = _sharp_edge_distance(trimesh.Trimesh(0.02 * mesh.vertices, mesh.faces), points,
                                     np.radians(30))
    gap = np.asarray(edge_gaps(shape, points, mesh.face_normals[faces], np.cos(np.radians(30))))
    exterior = np.pi - np.arccos(-np.sqrt(5) / 3)  # 180 deg - the dihedral angle
    assert np.all(gap <= reference + 1e-12) and np.all(gap >= np.sin(exterior) * reference - 1e-12)


def test_edges_region_forbids_contacts_near_edges():
    """A box's contacts within the margin of an edge are forbidden, the others not; smooth
    shapes have no edges."""
    box = O.make_object("box", forbidden=[O.edges(0.003)])
    p = np.array([[0.015, 0.0, 0.0], [0.015, 0.013, 0.0], [0.015, 0.0, -0.0285],
                  [0.0, 0.0, 0.03], [0.01, 0.0131, 0.03]])
    n = np.array([[1.0, 0, 0], [1, 0, 0], [1, 0, 0], [0, 0, 1], [0, 0, 1]])
    np.testing.assert_array_equal(np.asarray(masks(box, p, n)), [False, True, True, False, True])
    sphere = O.make_object("sphere", forbidden=[O.edges(0.003)])
    assert not np.asarray(masks(sphere, sphere.shape.radius * n, n)).any()
    with pytest.raises(ParameterError, match="edges needs"):
        O.edges(-0.001)
    cup = O.add_regions(O.make_object("cup"), O.edges(0.003))  # after the cup's own regions
    assert cup.forbidden.kinds == ("cup_rim", "cup_inside", "edges")


def test_region_parameters_are_traced():
    """A new band or tolerance reuses the compiled mask (kinds are static, params arrays)."""
    count = []

    @jax.jit
    def mask(obj, p, n):
        count.append(1)
        return O.forbidden_mask(obj, p, n)

    p, n = jnp.array([0.015, 0.0, 0.005]), jnp.array([1.0, 0.0, 0.0])
    results = [bool(mask(O.make_object(forbidden=[O.band(z0, z0 + 0.01)]), p, n))
               for z0 in (0.0, 0.01, -0.02)]
    assert results == [True, False, False] and len(count) == 1


# --------------------------------------------------------------------------- meshes


def test_box_mesh_loads_as_its_hull(x64):
    obj = O.load_mesh_object(MESHES / "box.stl", mass=0.1, mu=0.5, pos=(0, 0, 0.1))
    mesh = trimesh.load(MESHES / "box.stl", force="mesh")
    assert isinstance(obj.shape, S.Convex)
    np.testing.assert_allclose(float(obj.shape.volume()), mesh.volume, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(obj.shape.com()), mesh.center_mass, atol=1e-8)
    np.testing.assert_allclose(np.stack(obj.shape.aabb()), mesh.bounds, atol=1e-7)
    summary = json.loads(json.dumps(O.object_summary(obj)))
    assert summary["kind"] == "convex" and summary["vertices"] == 8
    np.testing.assert_allclose(summary["extent"], [0.02, 0.03, 0.05], rtol=1e-6)


def test_mesh_vertex_budget_and_kinds(x64):
    """An icosphere over budget is simplified; a cup mesh loads as its (convex) hull;
    `make_object("mesh")` goes through the same loader."""
    ico = O.make_object("mesh", mesh_path=MESHES / "icosphere.ply", max_vertices=32)
    assert ico.shape.vertices.shape == (32, 3)
    hull = trimesh.load(MESHES / "icosphere.ply", force="mesh").convex_hull
    assert 0.8 * hull.volume < float(ico.shape.volume()) < hull.volume
    cup = O.load_mesh_object(MESHES / "cup.obj")
    cup_hull = trimesh.load(MESHES / "cup.obj", force="mesh").convex_hull
    np.testing.assert_allclose(float(cup.shape.volume()), cup_hull.volume, rtol=1e-6)


@pytest.mark.parametrize("name, words", [
    ("missing.stl", "mesh file not found"),
    ("empty.stl", "mesh file is empty"),
    ("garbage.stl", "holds no triangles"),
    ("open_box.stl", "not watertight"),
    ("flat.stl", "encloses no volume"),
])
def test_broken_meshes_raise_shape_error(name, words):
    with pytest.raises(ShapeError) as info:
        O.load_mesh_object(MESHES / name)
    message = str(info.value)
    assert words in message and name in message and "\n" not in message
