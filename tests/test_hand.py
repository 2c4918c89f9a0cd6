"""Hand loading, kinematics and capsules against MuJoCo C; manipulability against numpy."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from jaxgrasp.errors import HandModelError
from jaxgrasp.hand import (
    FingerOverride,
    finger_tip_jacobian,
    fingertip_jacobians,
    fingertip_positions,
    hand_summary,
    link_capsules,
    load_hand,
    manipulability,
)
from jaxgrasp.ik import hand_ik
from jaxgrasp.problem import rest_pose

DATA = Path(__file__).parent / "data"
N_POSTURES = 1000
TOL_F64 = 1e-9  # m, and m/rad for Jacobians
TOL_F32 = 1e-5
CYLINDER_RADIUS = 0.015
JOINT_MARGIN = 0.15  # fraction of the range kept from each limit at the reference grasp

_positions = jax.jit(jax.vmap(fingertip_positions, in_axes=(None, 0)))
_jacobians = jax.jit(jax.vmap(fingertip_jacobians, in_axes=(None, 0)))
_capsules = jax.jit(jax.vmap(link_capsules, in_axes=(None, 0)))


@pytest.fixture(scope="module", params=["lms", "allegro"])
def hand(request):
    return request.getfixturevalue(request.param)


def _random_postures(hand, n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(hand.q_lo.ravel(), hand.q_hi.ravel(), size=(n, hand.dof))


def _mujoco_reference(hand, q16):
    """Tip centres and Jacobians from MuJoCo C: mj_jacSite at the tip sites, else mj_jac."""
    m = hand.mj_model
    data = mujoco.MjData(m)
    tips = np.zeros((len(q16), hand.n_fingers, 3))
    jacs = np.zeros((len(q16), hand.n_fingers, 3, hand.n_joints))
    sites = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, f"{n}_tip") for n in hand.finger_names]
    bodies = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in hand.tip_bodies]
    jacp = np.zeros((3, m.nv))
    dofs = m.jnt_dofadr[
        [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in np.ravel(hand.joint_names)]
    ]
    dofs = dofs.reshape(hand.n_fingers, hand.n_joints)
    for i, q in enumerate(q16):
        data.qpos[:] = hand.qpos(q)
        mujoco.mj_kinematics(m, data)
        mujoco.mj_comPos(m, data)
        for f in range(hand.n_fingers):
            if sites[f] >= 0:
                tips[i, f] = data.site_xpos[sites[f]]
                mujoco.mj_jacSite(m, data, jacp, None, sites[f])
            else:
                b = bodies[f]
                tips[i, f] = data.xpos[b] + data.xmat[b].reshape(3, 3) @ hand.tip_offsets[f]
                mujoco.mj_jac(m, data, jacp, None, tips[i, f], b)
            jacs[i, f] = jacp[:, dofs[f]]
    return tips, jacs


def test_summary_is_json_ready_and_names_fingers(lms, allegro):
    for hand, thumb in ((lms, "thumb"), (allegro, "th")):
        summary = json.loads(json.dumps(hand_summary(hand)))
        assert summary["dof"] == 16 and len(summary["fingers"]) == 4
        assert hand.finger_names[hand.thumb_index] == thumb
        for finger in summary["fingers"]:
            assert set(finger) == {
                "name",
                "joints",
                "range",
                "tip_body",
                "tip_offset",
                "tip_radius",
            }
            assert all(lo < hi for lo, hi in finger["range"]) and finger["tip_radius"] > 0
    assert lms.finger_names == ("index", "middle", "ring", "thumb")
    assert allegro.finger_names == ("ff", "mf", "rf", "th")
    assert allegro.tip_bodies == ("ff_tip", "mf_tip", "rf_tip", "th_tip")
    site = mujoco.mj_name2id(lms.mj_model, mujoco.mjtObj.mjOBJ_SITE, "grasp_centre")
    np.testing.assert_allclose(lms.grasp_centre, lms.mj_model.site_pos[site])


def test_allegro_tip_is_the_far_end_of_its_fingertip_capsule(allegro):
    # ff_tip's capsule: pos (0, 0, 0.019), half-length 0.01, radius 0.012 (MJCF defaults).
    np.testing.assert_allclose(allegro.tip_offsets[0], [0.0, 0.0, 0.029], atol=1e-12)
    np.testing.assert_allclose(allegro.tip_radius, [0.012, 0.012, 0.012, 0.012])


def test_tests_data_copy_loads_like_the_builtin(allegro):
    copy = load_hand(DATA / "allegro" / "right_hand.xml")
    np.testing.assert_array_equal(copy.kin.joint_rot, allegro.kin.joint_rot)


@pytest.mark.x64
def test_kinematics_match_mujoco_float64(hand):
    q16 = _random_postures(hand, N_POSTURES)
    tips_ref, jacs_ref = _mujoco_reference(hand, q16)
    with jax.enable_x64(True):
        tips = np.asarray(_positions(hand.kin, jnp.asarray(q16)))
        jacs = np.asarray(_jacobians(hand.kin, jnp.asarray(q16)))
    assert tips.dtype == np.float64
    np.testing.assert_allclose(tips, tips_ref, atol=TOL_F64, rtol=0)
    np.testing.assert_allclose(jacs, jacs_ref, atol=TOL_F64, rtol=0)


@pytest.mark.x64  # float32 stays float32 with x64 on
def test_kinematics_match_mujoco_float32(hand):
    q16 = _random_postures(hand, N_POSTURES, seed=1)
    tips_ref, jacs_ref = _mujoco_reference(hand, q16)
    tips = _positions(hand.kin, jnp.asarray(q16, jnp.float32))
    jacs = _jacobians(hand.kin, jnp.asarray(q16, jnp.float32))
    assert tips.dtype == jnp.float32 and jacs.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(tips), tips_ref, atol=TOL_F32, rtol=0)
    np.testing.assert_allclose(np.asarray(jacs), jacs_ref, atol=TOL_F32, rtol=0)


def _geom_segment(m, data, g):
    """Reference capsule of a geom from MuJoCo's geom_xpos / geom_xmat (module docstring rule)."""
    centre, rot, size = data.geom_xpos[g], data.geom_xmat[g].reshape(3, 3), m.geom_size[g]
    kind = m.geom_type[g]
    if kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
        return centre + size[1] * rot[:, 2], centre - size[1] * rot[:, 2], size[0]
    if kind == mujoco.mjtGeom.mjGEOM_SPHERE:
        return centre, centre, size[0]
    assert kind == mujoco.mjtGeom.mjGEOM_BOX
    axis = int(np.argmax(size))
    radius = np.max(np.delete(size, axis))
    half = max(size[axis] - radius, 0.0) * rot[:, axis]
    return centre + half, centre - half, radius


def test_capsules_match_mujoco_geoms(hand):
    q16 = _random_postures(hand, 20, seed=2)
    with jax.enable_x64(True):
        caps = jax.tree.map(np.asarray, _capsules(hand.kin, jnp.asarray(q16)))
    tips_ref, _ = _mujoco_reference(hand, q16)
    m, data = hand.mj_model, mujoco.MjData(hand.mj_model)
    for i, q in enumerate(q16):
        data.qpos[:] = hand.qpos(q)
        mujoco.mj_kinematics(m, data)
        tip = caps.is_tip[i]
        np.testing.assert_allclose(caps.p0[i][tip], tips_ref[i], atol=TOL_F64)
        np.testing.assert_allclose(caps.p1[i][tip], tips_ref[i], atol=TOL_F64)
        np.testing.assert_allclose(caps.radius[i][tip], hand.tip_radius)
        ours = [(caps.p0[i][k], caps.p1[i][k], caps.radius[i][k]) for k in np.flatnonzero(~tip)]
        reference = [_geom_segment(m, data, g) for g in range(m.ngeom)]
        # LMS fingertip sphere geoms are the tip capsules themselves.
        reference = [
            r
            for r in reference
            if not any(
                np.allclose(r[0], r[1]) and np.allclose(r[0], t) and r[2] == rt
                for t, rt in zip(tips_ref[i], hand.tip_radius, strict=False)
            )
        ]
        assert len(ours) == len(reference)
        for a, b, r in reference:
            assert any(
                abs(r - r2) < 1e-12
                and (
                    np.allclose(a, a2, atol=TOL_F64)
                    and np.allclose(b, b2, atol=TOL_F64)
                    or np.allclose(a, b2, atol=TOL_F64)
                    and np.allclose(b, a2, atol=TOL_F64)
                )
                for a2, b2, r2 in ours
            )
    assert set(np.unique(caps.finger_of)) == {-1, 0, 1, 2, 3}


def test_manipulability_value_and_gradient(lms):
    q16 = _random_postures(lms, 64, seed=3)
    with jax.enable_x64(True):
        jacs = np.asarray(_jacobians(lms.kin, jnp.asarray(q16)))
        w = np.asarray(jax.vmap(jax.vmap(manipulability))(jnp.asarray(jacs)))
        np.testing.assert_allclose(
            w, np.sqrt(np.linalg.det(jacs @ np.swapaxes(jacs, -1, -2))), rtol=1e-10
        )

        def w_of_q(q):
            return manipulability(finger_tip_jacobian(lms.kin, 0, q))

        grad = jax.jit(jax.vmap(jax.grad(w_of_q)))
        q = jnp.asarray(q16[:, :4])
        h = 1e-6
        central = jax.jit(
            jax.vmap(lambda q, e: (w_of_q(q + e) - w_of_q(q - e)) / (2 * h), in_axes=(None, 0))
        )
        fd = jax.vmap(central, in_axes=(0, None))(q, h * jnp.eye(4))
        np.testing.assert_allclose(np.asarray(grad(q)), np.asarray(fd), rtol=1e-5, atol=1e-10)
        straight = jnp.zeros((1, 4))  # all flexion axes parallel: rank 2
        g = np.asarray(grad(straight))
        assert abs(float(w_of_q(straight[0]))) < 1e-12
        assert np.all(np.isfinite(g)) and np.abs(g).max() > 1e-6


def test_finger_override_sets_the_tip(allegro):
    overrides = [FingerOverride(n) for n in allegro.finger_names[:3]] + [
        FingerOverride(
            "thumb",
            joints=allegro.joint_names[3],
            tip_body="th_tip",
            tip_offset=(0.0, 0.0, 0.04),
            tip_radius=0.01,
        )
    ]
    hand = load_hand("allegro", fingers=overrides)
    assert hand.finger_names == ("ff", "mf", "rf", "thumb") and hand.thumb_index == 3
    np.testing.assert_allclose(hand.tip_offsets[3], [0.0, 0.0, 0.04])
    assert hand.tip_radius[3] == 0.01
    np.testing.assert_array_equal(hand.kin.joint_rot, allegro.kin.joint_rot)


_CHAIN = (
    '<body name="{n}a" pos="{x} 0 0"><joint name="{n}1" type="{t}" axis="0 1 0" range="0 1"/>'
    '<geom size="0.01"/>\n'
    '<body name="{n}b" pos="0 0 0.05"><joint name="{n}2" axis="0 1 0" range="0 1"/>'
    '<geom size="0.01"/>{extra}</body></body>'
)


def _mjcf(tmp_path, body):
    path = tmp_path / "hand.xml"
    path.write_text(
        '<mujoco><worldbody><body name="palm"><geom size="0.02"/>'
        f"{body}</body></worldbody></mujoco>"
    )
    return path


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda p: p / "missing.xml", "neither a built-in hand"),
        (
            lambda p: (p / "bad.xml").write_text("<mujoco><worldbody><body>") and p / "bad.xml",
            "cannot compile",
        ),
        (lambda p: _mjcf(p, ""), "no jointed chains"),
        (
            lambda p: _mjcf(
                p,
                _CHAIN.format(n="a", x=0, t="hinge", extra="")
                + _CHAIN.format(
                    n="b",
                    x=0.03,
                    t="hinge",
                    extra='<body pos="0 0 0.05"><joint axis="0 1 0" range="0 1"/>'
                    '<geom size="0.01"/></body>',
                ),
            ),
            "unequal joint counts",
        ),
        (
            lambda p: _mjcf(
                p,
                _CHAIN.format(n="a", x=0, t="slide", extra="")
                + _CHAIN.format(n="b", x=0.03, t="hinge", extra=""),
            ),
            "is not a hinge",
        ),
    ],
)
def test_bad_models_raise_one_line_errors(tmp_path, make, message):
    with pytest.raises(HandModelError, match=message) as info:
        load_hand(make(tmp_path))
    assert "\n" not in str(info.value)


def test_lms_holds_a_cylinder_at_grasp_centre(lms):
    """Thumb opposite index and ring on a vertical 15 mm cylinder, contacts 120 deg apart."""
    centre, radius = lms.grasp_centre, CYLINDER_RADIUS
    fingers = np.array([lms.thumb_index, 0, 2])
    azimuth = np.array([0.0, 2 * np.pi / 3, -2 * np.pi / 3])
    outward = np.stack([np.cos(azimuth), np.sin(azimuth), np.zeros(3)], axis=1)
    targets = centre + (radius + lms.tip_radius[fingers, None]) * outward
    with jax.enable_x64(True):
        result = hand_ik(lms.kin, jnp.asarray(fingers), jnp.asarray(targets), None, iterations=40)
        q16 = rest_pose(lms)
        q16[fingers] = np.asarray(result.q)
        tips = np.asarray(fingertip_positions(lms.kin, jnp.asarray(q16.ravel())))
    assert bool(np.all(result.success))
    fraction = (q16[fingers] - lms.q_lo[fingers]) / (lms.q_hi[fingers] - lms.q_lo[fingers])
    assert fraction.min() >= JOINT_MARGIN and fraction.max() <= 1 - JOINT_MARGIN, fraction
    gap = np.hypot(*(tips[:, :2] - centre[:2]).T) - radius - lms.tip_radius
    assert np.all(gap[fingers] > -1e-6)
    free = [f for f in range(4) if f not in fingers]
    assert np.all(gap[free] > 0.01)  # the free finger at rest stays clear by 1 cm
