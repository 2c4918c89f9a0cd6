"""Figures and animations: the hand, the object, contacts and forces; plans as PNG and GIF.

Everything is drawn in the hand frame with matplotlib's 3-D axes on figures that are not tied
to a GUI (`matplotlib.figure.Figure` with the Agg canvas), so no display is needed and the
global pyplot state is left alone. Link capsules are drawn as thick lines whose width
approximates their radius at the axes' scale, fingertips as spheres (markers of their
radius), the palm as a capsule surface. Object shapes are drawn as surfaces in their pose;
the cup is open at the top.

Regenerate the documentation figure with::

    python -m jaxgrasp.viz docs/chromosome_geometry.png
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import jax
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure
from mpl_toolkits.mplot3d import proj3d
from mpl_toolkits.mplot3d.art3d import Poly3DCollection
from PIL import Image

from jaxgrasp import chromosome as chrom
from jaxgrasp import hand as hand_lib
from jaxgrasp import shapes
from jaxgrasp.errors import ParameterError
from jaxgrasp.geometry import euler_xyz_to_mat, quat_to_mat
from jaxgrasp.plan import Limit, Plan, Step, format_amplitude
from jaxgrasp.records import atomic_write

PALM_COLOR = "0.55"
OBJECT_COLOR = "tab:blue"
CONTACT_COLOR = "tab:red"
FINGER_COLORS = ("tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink", "tab:olive")
#: Links are drawn this fraction of their diameter wide, so that the object stays visible.
LINK_WIDTH = 0.6
#: The longest force arrow (m) when no scale is given.
ARROW_LENGTH = 0.03

# Jitted once here (eager dispatch of these small kernels is far slower than one compile).
# All capsules of a batch of postures: q (N, F*J) -> Capsules with leading axis N.
_capsules_batch = jax.jit(jax.vmap(hand_lib.link_capsules, in_axes=(None, 0)))
_CHUNK = 16
_rotation_matrix = jax.jit(quat_to_mat)
_decode = jax.jit(chrom.decode)
_ray_directions = jax.jit(chrom.ray_directions)
_plane_frame = jax.jit(euler_xyz_to_mat)


def _new_figure(width: float, height: float, dpi: float) -> Figure:
    fig = Figure(figsize=(width, height), dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


# --------------------------------------------------------------------------------------------
# Shapes as polygons
# --------------------------------------------------------------------------------------------


def _revolve(profile: np.ndarray, around: int) -> np.ndarray:
    """Quads of the surface swept by the (rho, z) polyline `profile` about z.

    Shape: profile (P, 2) -> (around * (P - 1), 4, 3).
    """
    theta = np.linspace(0.0, 2 * np.pi, around + 1)
    rho, z = profile[:, 0], profile[:, 1]
    grid = np.stack([rho[:, None] * np.cos(theta), rho[:, None] * np.sin(theta),
                     np.broadcast_to(z[:, None], (len(z), around + 1))], axis=-1)  # (P, A+1, 3)
    quads = np.stack([grid[:-1, :-1], grid[:-1, 1:], grid[1:, 1:], grid[1:, :-1]], axis=2)
    return quads.reshape(-1, 4, 3)


def _arc(radius: float, z: float, start: float, stop: float, n: int) -> np.ndarray:
    """(rho, z) points of a half-profile arc: polar angle from `start` to `stop`. Shape: (n, 2)."""
    a = np.linspace(start, stop, n)
    return np.stack([radius * np.sin(a), z + radius * np.cos(a)], axis=1)


def _box_quads(half: np.ndarray) -> np.ndarray:
    """The 6 faces of a box of half extents `half`. Shape: (6, 4, 3)."""
    corners = np.array([[(i >> 2) & 1, (i >> 1) & 1, i & 1] for i in range(8)]) * 2 - 1
    faces = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]]
    return corners[np.array(faces)] * half


def shape_polygons(shape: shapes.Shape, resolution: int = 20) -> np.ndarray:
    """The surface of `shape` as planar polygons in the object frame.

    `resolution` polygons around each axis of revolution. The cup has no top: it is open.
    Shape: (M, k, 3), k = 3 (convex), 4 (others).
    """
    f = lambda x: np.asarray(x, dtype=np.float64)
    lat = max(resolution // 2, 4)
    kind = shape.kind
    if kind == "sphere":
        return _revolve(_arc(f(shape.radius), 0.0, 0.0, np.pi, lat + 1), resolution)
    if kind == "ellipsoid":
        return _revolve(_arc(1.0, 0.0, 0.0, np.pi, lat + 1), resolution) * f(shape.radii)
    if kind == "box":
        return _box_quads(f(shape.half_size))
    if kind == "convex":
        return f(shape.vertices)[np.asarray(shape.faces)]
    r, h = f(shape.radius), f(shape.half_height)
    if kind == "cylinder":
        return _revolve(np.array([[0, h], [r, h], [r, -h], [0, -h]]), resolution)
    if kind == "capsule":
        half = lat // 2 + 1
        profile = np.concatenate([_arc(r, h, 0.0, np.pi / 2, half),
                                  _arc(r, -h, np.pi / 2, np.pi, half)])
        return _revolve(profile, resolution)
    if kind == "cup":
        ri, zf = r - f(shape.wall), f(shape.floor_z)
        profile = np.array([[0, zf], [ri, zf], [ri, h], [r, h], [r, -h], [0, -h]])
        return _revolve(profile, resolution)
    raise ParameterError(f"cannot draw a shape of kind {kind!r}")


def _rotation(quat) -> np.ndarray:
    """Shape: (4,) wxyz -> (3, 3)."""
    return np.asarray(_rotation_matrix(np.asarray(quat, dtype=np.float64)), dtype=np.float64)


def _to_hand(points: np.ndarray, pos, quat) -> np.ndarray:
    """Object-frame points to the hand frame. Shape: (..., 3)."""
    return np.asarray(points) @ _rotation(quat).T + np.asarray(pos, dtype=np.float64)


def _frame_along(direction: np.ndarray) -> np.ndarray:
    """A rotation whose third column is the unit `direction` (+z when it is zero)."""
    n = np.linalg.norm(direction)
    z = direction / n if n > 0 else np.array([0.0, 0.0, 1.0])
    helper = np.eye(3)[np.argmin(np.abs(z))]
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


# --------------------------------------------------------------------------------------------
# Drawing primitives (one axes)
# --------------------------------------------------------------------------------------------


def _points_per_metre(ax) -> float:
    """Screen scale (points per metre) at the centre of a 3-D axes whose limits and view are set.

    Projects a segment through the centre that lies across the line of sight.
    """
    limits = np.array([ax.get_xlim3d(), ax.get_ylim3d(), ax.get_zlim3d()])  # (3, 2)
    centre, half = limits.mean(axis=1), 0.5 * np.ptp(limits[0])
    azim = math.radians(ax.azim)
    across = half * np.array([-math.sin(azim), math.cos(azim), 0.0])
    ends = np.stack([centre - across, centre + across])
    xs, ys, _ = proj3d.proj_transform(*ends.T, ax.get_proj())
    pixels = ax.transData.transform(np.stack([xs, ys], axis=1))
    return float(np.linalg.norm(pixels[1] - pixels[0])) * 72.0 / ax.figure.dpi / (2 * half)


def _draw_polygons(ax, polygons, color, alpha, edge_alpha=0.35):
    collection = Poly3DCollection(polygons, facecolor=to_rgba(color, alpha),
                                  edgecolor=to_rgba(color, edge_alpha), linewidths=0.2)
    ax.add_collection3d(collection)
    return collection


def draw_shape(ax, shape: shapes.Shape, pos, quat, *, color=OBJECT_COLOR, alpha=0.25,
               resolution: int = 20):
    """Draw `shape` at pose (pos (3,), quat (4,) wxyz) in the hand frame."""
    return _draw_polygons(ax, _to_hand(shape_polygons(shape, resolution), pos, quat),
                          color, alpha)


def draw_object(ax, obj, *, color=OBJECT_COLOR, alpha=0.25, resolution: int = 20):
    """Draw a `GraspObject` (its shape at its pose) in the hand frame."""
    return draw_shape(ax, obj.shape, obj.pos, obj.quat, color=color, alpha=alpha,
                      resolution=resolution)


def _capsule_polygons(p0, p1, radius, resolution: int = 12) -> np.ndarray:
    """A capsule's surface (segment p0–p1, `radius`). Shape: (M, 4, 3)."""
    half = 0.5 * np.linalg.norm(p1 - p0)
    n = resolution // 4 + 2
    profile = np.concatenate([_arc(radius, half, 0.0, np.pi / 2, n),
                              _arc(radius, -half, np.pi / 2, np.pi, n)])
    return _revolve(profile, resolution) @ _frame_along(p1 - p0).T + 0.5 * (p0 + p1)


def _finger_color(finger: int, colors: Sequence) -> str:
    return PALM_COLOR if finger < 0 else colors[finger % len(colors)]


def _draw_capsules(ax, p0, p1, radius, finger_of, is_tip, colors=FINGER_COLORS, alpha=1.0,
                   highlight: int | None = None):
    """Draw one posture's capsules (numpy, hand frame; shapes as `hand.Capsules`).

    With `highlight` (a finger index), the other fingers are drawn faded.
    """
    scale = _points_per_metre(ax)
    for k in range(len(radius)):
        finger = int(finger_of[k])
        color = _finger_color(finger, colors)
        faded = highlight is not None and finger >= 0 and finger != highlight
        a = 0.4 * alpha if faded else alpha
        if finger < 0:
            _draw_polygons(ax, _capsule_polygons(p0[k], p1[k], radius[k]), color, 0.3 * a)
        elif is_tip[k]:
            centre = 0.5 * (p0[k] + p1[k])
            ax.scatter(*centre, s=(2 * radius[k] * scale) ** 2, color=color, alpha=a,
                       edgecolors="k", linewidths=0.3, depthshade=False)
        else:
            ax.plot(*np.stack([p0[k], p1[k]]).T, color=color, alpha=0.85 * a,
                    linewidth=max(LINK_WIDTH * 2 * radius[k] * scale, 0.5),
                    solid_capstyle="round")


def _postures(kin, qs) -> list[tuple[np.ndarray, ...]]:
    """Capsule arrays (p0, p1, radius, finger_of, is_tip) of each posture of qs (N, F*J).

    Computed in padded chunks of `_CHUNK` postures, so that every plot shares one compile.
    """
    qs = np.asarray(qs)
    padded = np.concatenate([qs, np.repeat(qs[-1:], -len(qs) % _CHUNK, axis=0)])
    chunks = [_capsules_batch(kin, padded[i:i + _CHUNK]) for i in range(0, len(qs), _CHUNK)]
    arrays = [np.concatenate([np.asarray(getattr(c, name)) for c in chunks])
              for name in ("p0", "p1", "radius", "finger_of", "is_tip")]
    return [tuple(a[i] for a in arrays) for i in range(len(qs))]


def draw_hand(ax, kin, q16, *, colors=FINGER_COLORS, alpha=1.0):
    """Draw the hand (`Hand.kin`) at posture q16 (F*J,): links, fingertip spheres, palm.

    Set the axes limits first: line widths and markers follow the axes' scale.
    """
    (posture,) = _postures(kin, np.asarray(q16)[None])
    _draw_capsules(ax, *posture, colors=colors, alpha=alpha)


def draw_contacts(ax, points, forces=None, *, scale=None, color=CONTACT_COLOR):
    """Contact points (N, 3) and the forces (N, 3) of the fingers on the object (hand frame).

    An arrow ends at its contact and points along the force (the finger pushing). `scale`:
    metres per newton; None makes the longest arrow `ARROW_LENGTH`.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    ax.scatter(*points.T, color=color, s=12, depthshade=False, zorder=5)
    if forces is None or len(points) == 0:
        return
    forces = np.asarray(forces, dtype=np.float64).reshape(-1, 3)
    if scale is None:
        scale = ARROW_LENGTH / max(np.max(np.linalg.norm(forces, axis=1)), 1e-12)
    arrows = scale * forces
    ax.quiver(*(points - arrows).T, *arrows.T, color=color, linewidth=1.0,
              arrow_length_ratio=0.3)


def _set_view(ax, limits: np.ndarray, elev: float, azim: float, axes: bool):
    """Equal-aspect cube `limits` (2, 3), a view direction; labelled axes or none at all."""
    ax.set_xlim3d(*limits[:, 0])
    ax.set_ylim3d(*limits[:, 1])
    ax.set_zlim3d(*limits[:, 2])
    ax.view_init(elev=elev, azim=azim)
    ax.set_box_aspect((1, 1, 1), zoom=1.0 if axes else 1.15)
    if not axes:
        ax.set_axis_off()
        return
    for name in "xyz":
        getattr(ax, f"set_{name}label")(f"{name} (m)", fontsize=6, labelpad=-6)
    ax.tick_params(labelsize=5, pad=-2)


def _cube_around(points: np.ndarray, pad: float = 0.05) -> np.ndarray:
    """The smallest cube holding `points` (M, 3), `pad` of its side larger. Shape: (2, 3)."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    half = 0.5 * (1 + pad) * max(np.max(hi - lo), 1e-3)
    centre = 0.5 * (lo + hi)
    return np.stack([centre - half, centre + half])


# --------------------------------------------------------------------------------------------
# Plans
# --------------------------------------------------------------------------------------------


def limit_steps(plan: Plan) -> dict[int, Limit]:
    """The last tracking step before each limit: step index -> the limit that ended it."""
    found = {}
    for lim in plan.summary.limits:
        before = [i for i, s in enumerate(plan.steps)
                  if s.kind == "track" and s.amplitude <= lim.amplitude + 1e-12]
        if before:
            found[before[-1]] = lim
    return found


def main_steps(plan: Plan, max_panels: int = 16) -> list[int]:
    """Indices of the steps `plot_plan` shows: the first grasp, the last step before each limit,
    each gaiting step of the first regrasp, the final pose (evenly thinned to `max_panels`)."""
    steps = plan.steps
    if not steps:
        return []
    picked = {0, len(steps) - 1} | set(limit_steps(plan))
    first_gait = next((i for i, s in enumerate(steps) if s.kind != "track"), None)
    if first_gait is not None:
        end = next((i for i in range(first_gait, len(steps)) if steps[i].kind == "track"),
                   len(steps))
        picked.update(range(first_gait, end))
    return _evenly(sorted(picked), max_panels)


def animation_steps(plan: Plan, max_frames: int = 120) -> list[int]:
    """Indices of the steps `animate_plan` shows: every gaiting step, the first and last steps,
    and evenly spaced tracking steps up to `max_frames` in all (all evenly thinned if the
    gaiting steps alone exceed it)."""
    n = len(plan.steps)
    if n == 0:
        return []
    must = {0, n - 1} | {i for i, s in enumerate(plan.steps) if s.kind != "track"}
    if len(must) >= max_frames:
        return _evenly(sorted(must), max_frames)
    track = [i for i in range(n) if i not in must]
    return sorted(must | set(_evenly(track, max_frames - len(must))))


def _evenly(items: list, count: int) -> list:
    """At most `count` of `items`, evenly spaced, the first and last kept (when count >= 2)."""
    if len(items) <= count:
        return items
    if count <= 0:
        return []
    keep = np.unique(np.round(np.linspace(0, len(items) - 1, count)).astype(int))
    return [items[i] for i in keep]


def _drawable(plan: Plan, hand, obj_template) -> Plan:
    """`plan`, or, when it has no steps (no initial grasp was found), a copy with one step: the
    object at the template's pose and the hand at mid-range, touching nothing."""
    if plan.steps:
        return plan
    start = Step("track", 0.0, np.asarray(obj_template.pos), np.asarray(obj_template.quat),
                 np.asarray(hand.q_mid).ravel(), {}, {}, False, math.nan,
                 note="no steps planned")
    return dataclasses.replace(plan, steps=(start,))


class _PlanScene:
    """What every panel / frame of a plan draws: postures, poses, contacts, one force scale."""

    def __init__(self, plan: Plan, hand, obj_template, indices: Sequence[int]):
        self.plan, self.shape, self.indices = plan, obj_template.shape, list(indices)
        self.finger_names = list(hand.finger_names)
        self.limits_at = limit_steps(plan)
        steps = [plan.steps[i] for i in self.indices]
        self.postures = _postures(hand.kin, np.stack([s.q for s in steps]))
        forces = [f for s in steps for f in s.forces_hand.values() if f is not None]
        biggest = max((np.linalg.norm(f) for f in forces), default=0.0)
        self.force_scale = ARROW_LENGTH / max(biggest, 1e-12)
        reach = float(self.shape.bounding_radius())
        ends = [np.concatenate([p[0], p[1]]) for p in self.postures]
        poses = [s.object_pos + sign * reach for s in steps for sign in (-1, 1)]
        self.limits = _cube_around(np.concatenate([*ends, np.stack(poses)]))

    def draw(self, ax, index: int, *, elev: float, azim: float, resolution: int):
        step = self.plan.steps[index]
        _set_view(ax, self.limits, elev, azim, axes=False)
        draw_shape(ax, self.shape, step.object_pos, step.object_quat, resolution=resolution)
        moving = None if step.finger is None else self.finger_names.index(step.finger)
        _draw_capsules(ax, *self.postures[self.indices.index(index)], highlight=moving)
        touching = [(c, step.forces_hand.get(f)) for f, c in step.contacts.items()
                    if c is not None]
        if touching:
            points = _to_hand(np.stack([c for c, _ in touching]), step.object_pos,
                              step.object_quat)
            forces = [np.zeros(3) if f is None else f for _, f in touching]
            draw_contacts(ax, points, np.stack(forces), scale=self.force_scale)

    def title(self, index: int) -> str:
        step = self.plan.steps[index]
        amplitude = format_amplitude(step.amplitude, self.plan.task.unit)
        finger = f" {step.finger}" if step.finger else ""
        lim = self.limits_at.get(index)
        limit = "" if lim is None else f"\nlimit: {lim.finger} {lim.joint or ''} ({lim.reason})"
        return f"#{index} {step.kind} {amplitude}{finger}{limit}"


def plot_plan(plan: Plan, hand, obj_template, path: str | os.PathLike, *,
              max_panels: int = 16, columns: int = 4, panel_size: float = 2.6, dpi: int = 90,
              elev: float = 20.0, azim: float = -60.0) -> Path:
    """A PNG grid of the plan's main steps (`main_steps`), like the paper's Figs. 13–16.

    Each panel shows the hand, the object at the step's pose (the shape of `obj_template`, a
    `GraspObject`), contacts and forces, titled with the step kind, amplitude and finger.
    Returns the path.
    """
    plan = _drawable(plan, hand, obj_template)
    indices = main_steps(plan, max_panels)
    scene = _PlanScene(plan, hand, obj_template, indices)
    cols = min(columns, len(indices))
    rows = math.ceil(len(indices) / cols)
    caption = 0.7  # inches above the panels: two caption lines and two title lines
    height = panel_size * rows + caption
    fig = _new_figure(panel_size * cols, height, dpi)
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.02, top=1 - caption / height,
                        wspace=0.05, hspace=0.2)
    for n, i in enumerate(indices):
        ax = fig.add_subplot(rows, cols, n + 1, projection="3d")
        scene.draw(ax, i, elev=elev, azim=azim, resolution=16)
        ax.set_title(scene.title(i), fontsize=7, pad=0)
    fig.suptitle(_plan_caption(plan), fontsize=8, y=1 - 0.05 / height, va="top")
    return _save(fig, path)


def _plan_caption(plan: Plan) -> str:
    s, unit = plan.summary, plan.task.unit
    outcome = "" if s.completed else f"\n{s.failure or 'not completed'}"
    return (f"{plan.task.kind} of a {plan.object.get('kind', 'object')} ({plan.hand}): "
            f"{format_amplitude(s.amplitude_reached, unit)} of "
            f"{format_amplitude(s.amplitude_requested, unit)}, {s.regrasps} regrasps{outcome}")


def animate_plan(plan: Plan, hand, obj_template, path: str | os.PathLike, *, fps: int = 8,
                 max_frames: int = 120, size: float = 3.0, dpi: int = 72,
                 elev: float = 20.0, azim: float = -60.0) -> int:
    """A GIF of the hand and object through the plan (`animation_steps`). Returns the frames.

    Small by default (3 in at 72 dpi, ≤ 120 frames: well under a few MB).
    """
    plan = _drawable(plan, hand, obj_template)
    indices = animation_steps(plan, max_frames)
    scene = _PlanScene(plan, hand, obj_template, indices)
    fig = _new_figure(size, size, dpi)
    ax = fig.add_subplot(projection="3d")
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.92)
    frames = []
    for n, i in enumerate(indices):
        ax.cla()
        scene.draw(ax, i, elev=elev, azim=azim, resolution=12)
        ax.set_title(f"{n + 1}/{len(indices)}  {scene.title(i)}", fontsize=7, pad=0)
        frames.append(_frame(fig))
    # written only once every frame is drawn: an interrupted GIF leaves the old file
    atomic_write(path, lambda f: frames[0].save(f, format="GIF", save_all=True,
                                                append_images=frames[1:],
                                                duration=int(1000 / fps), loop=0), mode="wb")
    return len(indices)


def _frame(fig: Figure) -> Image.Image:
    """The figure drawn, as an RGBA image."""
    fig.canvas.draw()
    return Image.fromarray(np.asarray(fig.canvas.buffer_rgba())).copy()


def _save(fig: Figure, path: str | os.PathLike) -> Path:
    """`fig` saved atomically (`records.atomic_write`) in the format of `path`'s suffix."""
    path = Path(path)
    return atomic_write(path, lambda f: fig.savefig(f, format=path.suffix[1:]), mode="wb")


# --------------------------------------------------------------------------------------------
# Grasps
# --------------------------------------------------------------------------------------------


def _grasp_arrays(grasp) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str] | None]:
    """(q (F*J,), contacts (3, 3), forces (3, 3), finger names) of a grasp record or an
    `Evaluation` of one grasp (hand frame)."""
    if isinstance(grasp, Mapping):
        return (np.asarray(grasp["q"], float), np.asarray(grasp["contacts_hand"], float),
                np.asarray(grasp["forces_hand"], float), list(grasp.get("fingers") or []) or None)
    return (np.asarray(grasp.q_full, float), np.asarray(grasp.contacts_hand, float),
            np.asarray(grasp.forces, float), None)


def plot_grasp(grasp, hand, obj, path: str | os.PathLike | None = None, *, ax=None,
               title: str | None = None, size: float = 4.0, dpi: int = 100,
               elev: float = 20.0, azim: float = -60.0) -> Figure:
    """One grasp: the hand, the object, the contacts, their forces and the grasp plane.

    `grasp` is a grasp record (`records.grasp_record`) or an `Evaluation` of one grasp; `obj`
    the `GraspObject`. The grasp plane is the triangle P1 P2 P3 (it holds the grasp centre).
    Draws into `ax` if given, else a new figure; saves it to `path` if given. Returns the figure.
    """
    q, contacts, forces, fingers = _grasp_arrays(grasp)
    if ax is None:
        ax = _new_figure(size, size, dpi).add_subplot(projection="3d")
    (posture,) = _postures(hand.kin, q[None])
    reach = float(obj.shape.bounding_radius())
    pos = np.asarray(obj.pos, float)
    limits = _cube_around(np.concatenate([posture[0], posture[1], [pos - reach, pos + reach]]))
    _set_view(ax, limits, elev, azim, axes=True)
    draw_object(ax, obj)
    _draw_capsules(ax, *posture)
    _draw_polygons(ax, contacts[None], CONTACT_COLOR, 0.2, edge_alpha=0.8)
    draw_contacts(ax, contacts, forces)
    labels = fingers or [f"P{i + 1}" for i in range(len(contacts))]
    for i, (point, name) in enumerate(zip(contacts, labels, strict=True)):
        text = f"P{i + 1}" if fingers is None else f"P{i + 1} {name}"
        ax.text(*point, text, fontsize=6)
    if isinstance(grasp, Mapping) and grasp.get("chromosome") is not None:
        centre = _to_hand(np.asarray(grasp["chromosome"], float)[:3], obj.pos, obj.quat)
        ax.scatter(*centre, color="k", s=8, depthshade=False)
        ax.text(*centre, "I_AL", fontsize=6)
    ax.set_title(title or _grasp_caption(grasp, forces), fontsize=8)
    if path is not None:
        _save(ax.figure, path)
    return ax.figure


def _grasp_caption(grasp, forces: np.ndarray) -> str:
    """|f| of each finger; a record's verdict (feasible, or its reasons) and fitness."""
    text = "|f| = " + ", ".join(f"{f:.2f}" for f in np.linalg.norm(forces, axis=1)) + " N"
    if not isinstance(grasp, Mapping) or "feasible" not in grasp:
        return text
    if not grasp["feasible"]:
        return f"infeasible ({', '.join(grasp.get('reasons', []))}); {text}"
    return f"fitness {grasp['fitness']:.3f}; {text}"


def plot_chromosome_geometry(path: str | os.PathLike | None = None, shape=None,
                             chromosome=None, *, size: float = 5.0, dpi: int = 120) -> Figure:
    """The 7-gene geometry (§2.3, Figs. 3–5) on a cylinder, in the object frame.

    Draws the grasp centre I_AL, the grasp plane (X_P, Y_P, Z_P = the plane's normal), the
    ray to P1 along Y_P, the rays at ±α about −Y_P to P2 and P3, and the decoded contacts.
    Default: the paper's cylinder (diameter 30 mm, height 60 mm) and a typical chromosome.
    Saves to `path` if given. Returns the figure.
    """
    shape = shape or shapes.Cylinder(radius=np.float64(0.015), half_height=np.float64(0.03))
    genes = np.asarray(chromosome if chromosome is not None
                       else [0.002, -0.002, 0.004, 0.35, -0.25, 0.6, math.radians(40)], float)
    contacts = _decode(shape, genes)
    points, hit = np.asarray(contacts.points), np.asarray(contacts.hit)
    rays = np.asarray(_ray_directions(genes))
    frame = np.asarray(_plane_frame(genes[3:6]))
    centre, r = genes[:3], float(shape.bounding_radius())

    ax = _new_figure(size, size, dpi).add_subplot(projection="3d")
    # Look 50 degrees off the plane's normal, between -X_P and -Y_P: every axis shows.
    tilt = math.radians(50)
    between = -(frame[:, 0] + frame[:, 1]) / math.sqrt(2)
    view = math.cos(tilt) * frame[:, 2] + math.sin(tilt) * between
    elev, azim = math.degrees(math.asin(view[2])), math.degrees(math.atan2(view[1], view[0]))
    _set_view(ax, _cube_around(np.stack([-r * np.ones(3), r * np.ones(3)])), elev, azim, True)
    draw_shape(ax, shape, np.zeros(3), np.array([1.0, 0, 0, 0]), alpha=0.12)
    plane = centre + 0.8 * r * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) @ frame[:, :2].T
    _draw_polygons(ax, plane[None], "gold", 0.25, edge_alpha=0.9)
    ax.scatter(*centre, color="k", s=14, depthshade=False)
    ax.text(*centre, "  $I_{AL}$", fontsize=8)
    for axis, name, color in zip(frame.T, ("X_P", "Y_P", "Z_P"), ("r", "g", "b"), strict=True):
        tip = 0.6 * r * axis
        ax.quiver(*centre, *tip, color=color, linewidth=1.2, arrow_length_ratio=0.15)
        ax.text(*(centre + 1.1 * tip), f"${name[0]}_P$", color=color, fontsize=8)
    minus_y = -frame[:, 1]
    ax.plot(*np.stack([centre, centre + 0.8 * r * minus_y]).T, "k:", linewidth=0.8)
    ax.text(*(centre + 0.85 * r * minus_y), "$-Y_P$", fontsize=7)
    for i, (ray, point, ok) in enumerate(zip(rays, points, hit, strict=True)):
        end = point if ok else centre + r * ray
        ax.plot(*np.stack([centre, end]).T, "k--", linewidth=0.8)
        if ok:
            ax.scatter(*point, color=CONTACT_COLOR, s=18, depthshade=False)
            ax.text(*point, f"  $P_{i + 1}$", fontsize=9, color=CONTACT_COLOR)
    alpha = genes[6]
    for sign in (1, -1):  # P2 turns from -Y_P towards +X_P, P3 towards -X_P
        angles = np.linspace(0.0, alpha, 16)[:, None]
        side = sign * frame[:, 0]
        arc = centre + 0.35 * r * (np.cos(angles) * minus_y + np.sin(angles) * side)
        ax.plot(*arc.T, color="tab:purple", linewidth=1.0)
        ax.text(*arc[len(arc) // 2], r"$\alpha$", color="tab:purple", fontsize=8)
    ax.set_title("chromosome (X, Y, Z, φ1, φ2, φ3, α): centre $I_{AL}$, plane $R_P$, "
                 "rays to $P_1$, $P_2$, $P_3$", fontsize=7)
    if path is not None:
        _save(ax.figure, path)
    return ax.figure


if __name__ == "__main__":
    import sys

    plot_chromosome_geometry(sys.argv[1] if len(sys.argv) > 1 else "docs/chromosome_geometry.png")
