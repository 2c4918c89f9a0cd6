"""Figures and animations: files are written and non-empty, frame counts, every shape kind."""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import jax
import numpy as np
import pytest
from PIL import Image

from jaxgrasp import objects, shapes, viz
from jaxgrasp.geometry import axis_angle_quat
from jaxgrasp.hand import fingertip_positions, load_hand
from jaxgrasp.plan import Limit, Plan, Rotate, Step, Task, make_summary

#: Fraction of a figure's pixels that drawing must change from the white background.
MIN_INK = 0.02
MAX_GIF_BYTES = 3_000_000
#: |sdf| of the drawn vertices (m): float32 shapes of a few centimetres.
SURFACE_TOL = 1e-6


@pytest.fixture(scope="module")
def hand():
    return load_hand("lms")


@pytest.fixture(scope="module")
def held(hand):
    """The paper's cylinder at the hand's grasp centre."""
    return objects.make_object("cylinder", pos=np.asarray(hand.grasp_centre))


def _ink(path) -> float:
    """The fraction of the image's pixels that are not white."""
    with Image.open(path) as im:
        rgb = np.asarray(im.convert("RGB"), dtype=float)
    return float(np.mean(np.any(rgb < 250, axis=-1)))


def _rotated_plan(hand, obj, n_track=12) -> Plan:
    """A plan-shaped record: the object turns about z while the fingers close, then gaits.

    Contacts are the fingertips (object frame); the last finger is off the object while
    tracking. Not a physical plan: only its layout matters here.
    """
    names = hand.finger_names
    q_mid = np.asarray(hand.q_mid).ravel()
    task = Task((Rotate([0, 0, 1], obj.pos, math.radians(60)),), step=math.radians(2))
    rng = np.random.default_rng(0)

    amps = np.linspace(0, math.radians(24), n_track)
    later = np.linspace(amps[-1], math.radians(40), 6)[1:]
    q_end = q_mid + 0.3 * amps[-1]
    kinds = [("track", a, q_mid + 0.3 * a, names[-1], None) for a in amps]
    kinds += [("place", amps[-1], q_end, None, names[-1]),
              ("lift", amps[-1], q_end, names[1], names[1]),
              ("move", amps[-1], q_end - 0.1, names[1], names[1])]
    kinds += [("track", a, q_end - 0.1 + 0.3 * (a - amps[-1]), names[1], None) for a in later]
    amplitude, q = np.array([k[1] for k in kinds]), np.stack([k[2] for k in kinds])
    quats = np.asarray(_quats(np.array([0.0, 0, 1]), amplitude))
    tips = np.asarray(_tips(hand.kin, q)) - np.asarray(obj.pos)
    steps = []
    for (kind, a, qi, lifted, finger), quat, tip in zip(kinds, quats, tips, strict=True):
        local = tip @ np.asarray(viz._rotation(quat))  # hand -> object frame
        steps.append(Step(
            kind, a, obj.pos, quat, qi,
            {n: None if n == lifted else local[i] for i, n in enumerate(names)},
            {n: None if n == lifted else rng.normal(size=3) * 0.2 for n in names},
            True, 0.1, finger=finger))
    limit = Limit(names[0], hand.joint_names[0][1], amps[-1], "joint_limit")
    summary = make_summary(task, steps, [limit], regrasps=1, planning_time_s=0.5)
    return Plan(hand.name, objects.object_summary(obj), [0, 0, -9.81], task, summary, steps)


@pytest.fixture(scope="module")
def plan(hand, held):
    return _rotated_plan(hand, held)


def test_plot_plan_writes_a_png_of_the_main_steps(tmp_path, plan, hand, held):
    indices = viz.main_steps(plan)
    # first grasp, the last step before the limit, place / lift / move, the final pose
    assert indices == [0, 11, 12, 13, 14, 19]
    assert viz.limit_steps(plan) == {11: plan.summary.limits[0]}
    path = viz.plot_plan(plan, hand, held, tmp_path / "plan.png", panel_size=1.6, dpi=60)
    assert _ink(path) > MIN_INK
    with Image.open(path) as im:
        assert im.size == (4 * 96, 2 * 96 + 42)


def test_animate_plan_writes_one_gif_frame_per_chosen_step(tmp_path, plan, hand, held):
    frames = viz.animate_plan(plan, hand, held, tmp_path / "plan.gif", max_frames=8,
                              size=1.5, dpi=50)
    chosen = viz.animation_steps(plan, max_frames=8)
    assert frames == len(chosen) == 8
    # every gaiting step, the first and the last, tracking steps fill the rest
    assert {0, 12, 13, 14, 19} <= set(chosen)
    path = tmp_path / "plan.gif"
    assert 0 < path.stat().st_size < MAX_GIF_BYTES
    with Image.open(path) as im:
        assert im.n_frames == frames


def test_a_plan_without_steps_draws_the_start(tmp_path, plan, hand, held):
    failed = dataclasses.replace(plan, steps=(), summary=make_summary(
        plan.task, [], [], 0, 1.0, failure="no feasible initial grasp"))
    assert viz.main_steps(failed) == [] and viz.animation_steps(failed) == []
    path = viz.plot_plan(failed, hand, held, tmp_path / "failed.png", panel_size=1.5, dpi=50)
    assert _ink(path) > MIN_INK
    assert viz.animate_plan(failed, hand, held, tmp_path / "failed.gif", size=1, dpi=40) == 1


def test_animation_steps_respects_the_frame_budget(plan):
    assert viz.animation_steps(plan, max_frames=200) == list(range(len(plan.steps)))
    thin = viz.animation_steps(plan, max_frames=3)
    assert len(thin) == 3 and thin[0] == 0 and thin[-1] == len(plan.steps) - 1


def _all_shapes():
    rng = np.random.default_rng(1)
    convex, _ = shapes.convex_from_points(rng.normal(size=(40, 3)) * 0.02, max_vertices=16)
    return [objects.make_object(k).shape
            for k in ("sphere", "box", "cylinder", "capsule", "ellipsoid", "cup")] + [convex]


@pytest.mark.parametrize("shape", _all_shapes(), ids=lambda s: s.kind)
def test_shape_polygons_lie_on_the_surface(shape):
    polygons = viz.shape_polygons(shape, resolution=12)
    vertices = polygons.reshape(-1, 3)
    sdf = np.asarray(jax_sdf(shape, vertices))
    assert np.max(np.abs(sdf)) < SURFACE_TOL
    lo, hi = (np.asarray(x) for x in shape.aabb())
    assert np.allclose(vertices.min(axis=0), lo, atol=1e-6)
    assert np.allclose(vertices.max(axis=0), hi, atol=1e-6)


jax_sdf = jax.jit(jax.vmap(lambda shape, p: shape.sdf(p), in_axes=(None, 0)))
_tips = jax.jit(jax.vmap(fingertip_positions, in_axes=(None, 0)))
_quats = jax.jit(jax.vmap(axis_angle_quat, in_axes=(None, 0)))


def test_cup_is_open_at_the_top():
    cup = objects.make_object("cup").shape
    vertices = viz.shape_polygons(cup, resolution=12).reshape(-1, 3)
    top = vertices[np.isclose(vertices[:, 2], float(cup.half_height))]
    rho = np.linalg.norm(top[:, :2], axis=1)
    assert rho.min() == pytest.approx(float(cup.inner_radius), rel=1e-6)  # only the rim


def test_draw_every_shape_kind_and_the_hand(tmp_path, hand):
    fig = viz._new_figure(6, 1.2, 50)
    for i, shape in enumerate(_all_shapes()):
        ax = fig.add_subplot(1, 8, i + 1, projection="3d")
        viz.draw_shape(ax, shape, np.zeros(3), np.array([0.9, 0.1, 0.3, 0.2]), resolution=8)
        assert len(ax.collections) == 1
    ax = fig.add_subplot(1, 8, 8, projection="3d")
    viz.draw_hand(ax, hand.kin, np.asarray(hand.q_mid).ravel())
    kin = hand.kin
    links = np.sum((kin.cap_finger >= 0) & ~kin.cap_is_tip)
    palm, tips = np.sum(kin.cap_finger < 0), np.sum(kin.cap_is_tip)
    assert len(ax.lines) == links and len(ax.collections) == palm + tips == palm + 4
    viz.draw_contacts(ax, np.zeros((2, 3)), np.array([[0, 0, 1.0], [1, 0, 0]]))
    fig.savefig(tmp_path / "shapes.png")
    assert _ink(tmp_path / "shapes.png") > MIN_INK


def _grasp_of(step):
    """The hand-frame arrays of a grasp record, from a plan step's first three contacts."""
    touching = step.touching[:3]
    contacts = viz._to_hand(np.stack([step.contacts[f] for f in touching]), step.object_pos,
                            step.object_quat)
    return touching, contacts, np.stack([step.forces_hand[f] for f in touching])


def test_plot_grasp_from_a_record_and_from_an_evaluation(tmp_path, plan, hand, held):
    fingers, contacts, forces = _grasp_of(plan.steps[0])
    record = {"q": plan.steps[0].q, "contacts_hand": contacts, "forces_hand": forces,
              "fingers": list(fingers), "chromosome": [0.0, 0.0, 0.0, 0.1, 0.2, 0.3, 0.5]}
    fig = viz.plot_grasp(record, hand, held, tmp_path / "grasp.png", size=2, dpi=60)
    assert _ink(tmp_path / "grasp.png") > MIN_INK
    labels = {t.get_text() for t in fig.axes[0].texts}
    assert {f"P{i + 1} {f}" for i, f in enumerate(fingers)} | {"I_AL"} <= labels
    verdict = {"feasible": False, "reasons": ["joint_limit"]}
    viz.plot_grasp({**record, **verdict}, hand, held, ax=fig.axes[0])
    assert fig.axes[0].get_title().startswith("infeasible (joint_limit); |f| = ")
    evaluation = SimpleNamespace(q_full=plan.steps[0].q, contacts_hand=contacts, forces=forces)
    fig = viz._new_figure(4, 2, 50)
    ax = fig.add_subplot(1, 2, 2, projection="3d")
    assert viz.plot_grasp(evaluation, hand, held, ax=ax) is fig
    assert {t.get_text() for t in ax.texts} == {"P1", "P2", "P3"}


def test_chromosome_geometry_figure(tmp_path):
    fig = viz.plot_chromosome_geometry(tmp_path / "geometry.png", size=2.5, dpi=60)
    assert _ink(tmp_path / "geometry.png") > MIN_INK
    texts = {t.get_text().strip() for t in fig.axes[0].texts}
    assert {"$P_1$", "$P_2$", "$P_3$", "$I_{AL}$", r"$\alpha$"} <= texts


def test_an_interrupted_gif_leaves_the_old_file_and_no_temporary(tmp_path, plan, hand, held,
                                                                monkeypatch):
    path = tmp_path / "plan.gif"
    path.write_bytes(b"old")
    frame = viz._frame
    calls = []

    def interrupted(fig):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return frame(fig)

    monkeypatch.setattr(viz, "_frame", interrupted)
    with pytest.raises(KeyboardInterrupt):
        viz.animate_plan(plan, hand, held, path, max_frames=4, size=1, dpi=30)
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["plan.gif"]
