"""Hands: MJCF loading, compact finger chains, forward kinematics, capsules, manipulability.

`load_hand` reads an MJCF once on the host, finds the fingers (serial chains of hinge joints
from the palm to a fingertip) and folds every fixed transform of each chain into a compact
`FingerChains` pytree. The kernels below take that pytree, one finger index (a Python int or a
traced int) and that finger's joint vector; whole-hand versions take a finger-major ``q16``.

Chain convention (finger ``f``, joint ``j``, ``J`` joints per finger): link ``-1`` is the hand
frame; the frame of joint ``j`` is ``link[j-1] · (joint_rot[f, j], joint_pos[f, j])`` and its
local z axis is the joint axis through its origin; ``link[j] = joint[j] · Rz(q[j])``. The
fingertip sphere centre is ``tip_offset[f]`` in ``link[J-1]``.

Collision capsules (``link_capsules``): capsule geoms exactly; sphere geoms as zero-length
capsules; box, cylinder, ellipsoid and mesh geoms (meshes through their bounding box) as one
capsule along their longest half-extent ``c`` with radius ``r`` = the larger of the two other
half-extents and half-length ``max(c - r, 0)`` (the capsule spans the box along its axis; it
over-covers thin boxes across). Plane and height-field geoms are ignored. Each fingertip sphere
is one more zero-length capsule flagged ``is_tip``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from jaxgrasp.errors import HandModelError

#: The built-in hands: `models/` at the repository root, shipped in wheels as jaxgrasp/models.
MODELS_DIR = Path(__file__).parent / "models"
BUILTIN_HANDS = {
    "lms": MODELS_DIR / "lms_hand.xml",
    "allegro": MODELS_DIR / "allegro" / "right_hand.xml",
}
GRASP_CENTRE_SITE = "grasp_centre"


# ----------------------------------------------------------------------------------------------
# Data types
# ----------------------------------------------------------------------------------------------


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=[
        "joint_rot",
        "joint_pos",
        "tip_offset",
        "tip_radius",
        "q_lo",
        "q_hi",
        "cap_a",
        "cap_b",
        "cap_radius",
        "cap_finger",
        "cap_link",
        "cap_is_tip",
    ],
    meta_fields=["cap_frame", "n_fingers", "n_joints"],
)
@dataclasses.dataclass(frozen=True)
class FingerChains:
    """Compact kinematic chains of all fingers, stacked finger-major (the pytree kernels take).

    Float arrays are float64 numpy on the host; kernels cast them to the dtype of ``q``.
    """

    joint_rot: np.ndarray
    """Rotation of joint frame j in link j-1 (the hand frame for j = 0). Shape: (F, J, 3, 3)."""
    joint_pos: np.ndarray
    """Origin of joint frame j in link j-1. Shape: (F, J, 3)."""
    tip_offset: np.ndarray
    """Fingertip sphere centre in the last link frame. Shape: (F, 3)."""
    tip_radius: np.ndarray
    """Fingertip sphere radius. Shape: (F,)."""
    q_lo: np.ndarray
    """Lower joint limits. Shape: (F, J)."""
    q_hi: np.ndarray
    """Upper joint limits. Shape: (F, J)."""
    cap_a: np.ndarray
    """First segment end of each capsule in its frame. Shape: (K, 3)."""
    cap_b: np.ndarray
    """Second segment end of each capsule in its frame. Shape: (K, 3)."""
    cap_radius: np.ndarray
    """Capsule radii. Shape: (K,)."""
    cap_frame: tuple[int, ...]
    """Frame of each capsule: ``f * (J + 1) + link + 1`` (link -1: the hand frame); K ints, static
    (the hand's structure: kernels index with it at trace time, no gather)."""
    cap_finger: np.ndarray
    """Finger of each capsule, -1 for the palm. Shape: (K,)."""
    cap_link: np.ndarray
    """Link of each capsule within its finger, -1 for fixed (palm / finger base). Shape: (K,)."""
    cap_is_tip: np.ndarray
    """True for the fingertip spheres. Shape: (K,)."""
    n_fingers: int
    n_joints: int

    @property
    def q_mid(self) -> np.ndarray:
        """Joint mid-range, the rest posture. Shape: (F, J)."""
        return 0.5 * (self.q_lo + self.q_hi)


class Capsules(NamedTuple):
    """Collision capsules of a hand posture, in the hand frame."""

    p0: jax.Array
    """First segment ends. Shape: (K, 3)."""
    p1: jax.Array
    """Second segment ends. Shape: (K, 3)."""
    radius: jax.Array
    """Radii. Shape: (K,)."""
    finger_of: jax.Array
    """Finger index, -1 for the palm. Shape: (K,)."""
    link: jax.Array
    """Link index within the finger, -1 for fixed parts. Shape: (K,)."""
    is_tip: jax.Array
    """True for the fingertip spheres. Shape: (K,)."""


@dataclasses.dataclass(frozen=True)
class FingerOverride:
    """Explicit description of one finger, for hands whose fingers are not found automatically.

    ``joints`` (MJCF hinge names, base to tip) defines the chain; None takes the automatically
    found finger called ``name``. The tip is ``tip_site`` if given, else ``tip_offset`` in
    ``tip_body`` (default: the chain's leaf body), else found automatically; ``tip_radius``
    overrides the radius.
    """

    name: str
    joints: tuple[str, ...] | None = None
    tip_body: str | None = None
    tip_site: str | None = None
    tip_offset: tuple[float, float, float] | None = None
    tip_radius: float | None = None


@dataclasses.dataclass(frozen=True, eq=False)
class Hand:
    """A loaded hand: the MuJoCo model, its fingers and the kinematic pytree ``kin``.

    Arrays are numpy float64; ``(F, J)`` is fingers × joints per finger.
    """

    name: str
    path: Path
    mj_model: mujoco.MjModel
    kin: FingerChains
    finger_names: tuple[str, ...]
    joint_names: tuple[tuple[str, ...], ...]
    qpos_index: np.ndarray
    """MuJoCo qpos address of each finger joint. Shape: (F, J)."""
    tip_bodies: tuple[str, ...]
    tip_offsets: np.ndarray
    """Fingertip sphere centres in their tip body frames. Shape: (F, 3)."""
    thumb_index: int
    grasp_centre: np.ndarray
    """Default object position in the hand frame. Shape: (3,)."""

    @property
    def n_fingers(self) -> int:
        return self.kin.n_fingers

    @property
    def n_joints(self) -> int:
        return self.kin.n_joints

    @property
    def dof(self) -> int:
        return self.kin.n_fingers * self.kin.n_joints

    @property
    def q_lo(self) -> np.ndarray:
        """Shape: (F, J)."""
        return self.kin.q_lo

    @property
    def q_hi(self) -> np.ndarray:
        """Shape: (F, J)."""
        return self.kin.q_hi

    @property
    def q_mid(self) -> np.ndarray:
        """Shape: (F, J)."""
        return self.kin.q_mid

    @property
    def tip_radius(self) -> np.ndarray:
        """Shape: (F,)."""
        return self.kin.tip_radius

    @functools.cached_property
    def mjx_model(self):
        """The MJX model (``mjx.put_model``), built on first use."""
        from mujoco import mjx

        return mjx.put_model(self.mj_model)

    def qpos(self, q16: np.ndarray) -> np.ndarray:
        """MuJoCo qpos (other joints at qpos0) of a finger-major posture. Shape: (nq,)."""
        qpos = self.mj_model.qpos0.copy()
        qpos[self.qpos_index.ravel()] = np.asarray(q16, dtype=np.float64).ravel()
        return qpos


def hand_summary(hand: Hand) -> dict:
    """JSON-ready description of a hand (what ``jaxgrasp hand --json`` prints)."""
    return {
        "name": hand.name,
        "dof": hand.dof,
        "fingers": [
            {
                "name": hand.finger_names[f],
                "joints": list(hand.joint_names[f]),
                "range": [
                    [float(lo), float(hi)]
                    for lo, hi in zip(hand.q_lo[f], hand.q_hi[f], strict=False)
                ],
                "tip_body": hand.tip_bodies[f],
                "tip_offset": [float(x) for x in hand.tip_offsets[f]],
                "tip_radius": float(hand.tip_radius[f]),
            }
            for f in range(hand.n_fingers)
        ],
    }


# ----------------------------------------------------------------------------------------------
# Loading (host side, numpy float64)
# ----------------------------------------------------------------------------------------------


def _rigid(rot: np.ndarray, pos: np.ndarray) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = rot
    t[:3, 3] = pos
    return t


def _quat_mat(quat: np.ndarray) -> np.ndarray:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, dtype=np.float64))
    return mat.reshape(3, 3)


def _body_local(m: mujoco.MjModel, b: int) -> np.ndarray:
    return _rigid(_quat_mat(m.body_quat[b]), m.body_pos[b])


def _z_to_axis(axis: np.ndarray) -> np.ndarray:
    """A rotation whose third column is the unit ``axis``. Shape: (3, 3)."""
    z = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _resolve_path(name_or_path: str | Path) -> tuple[str, Path]:
    key = str(name_or_path)
    if key in BUILTIN_HANDS:
        return key, BUILTIN_HANDS[key]
    path = Path(name_or_path)
    if not path.is_file():
        raise HandModelError(
            f"hand {key!r} is neither a built-in hand {sorted(BUILTIN_HANDS)} nor a readable file"
        )
    return path.stem, path


def _compile(path: Path) -> mujoco.MjModel:
    try:
        return mujoco.MjModel.from_xml_path(str(path))
    except Exception as exc:  # mujoco raises ValueError with a multi-line message
        message = " ".join(str(exc).split())
        raise HandModelError(f"cannot compile MJCF {path}: {message}") from None


class _Tree:
    """Body tree helpers of a compiled model."""

    def __init__(self, m: mujoco.MjModel):
        self.m = m
        self.children = [[] for _ in range(m.nbody)]
        for b in range(1, m.nbody):
            self.children[m.body_parentid[b]].append(b)
        self.has_joint = [False] * m.nbody
        for b in range(m.nbody - 1, 0, -1):
            self.has_joint[b] = self.has_joint[b] or m.body_jntnum[b] > 0
            self.has_joint[m.body_parentid[b]] |= self.has_joint[b]

    def name(self, b: int) -> str:
        return mujoco.mj_id2name(self.m, mujoco.mjtObj.mjOBJ_BODY, b) or f"body{b}"

    def jointed_children(self, b: int) -> list[int]:
        return [c for c in self.children[b] if self.has_joint[c]]

    def palm(self) -> int:
        """The first body below which two or more subtrees carry joints."""
        b = 0
        while len(self.jointed_children(b)) == 1:
            b = self.jointed_children(b)[0]
        if not self.jointed_children(b):
            raise HandModelError("MJCF has no jointed chains: no fingers found")
        return b

    def path_between(self, top: int, bottom: int) -> list[int]:
        """Bodies strictly below ``top`` down to ``bottom`` included, top first."""
        path = [bottom]
        while path[-1] != top:
            path.append(self.m.body_parentid[path[-1]])
            if path[-1] == 0 and top != 0:
                raise HandModelError(f"body {self.name(bottom)!r} is not below {self.name(top)!r}")
        return path[::-1][1:]

    def leaf_below(self, b: int, finger: str) -> int:
        """Follow the only jointed child down the chain, then the only child (the tip body)."""
        while True:
            jointed = self.jointed_children(b)
            if len(jointed) > 1:
                raise HandModelError(f"finger {finger!r} branches at body {self.name(b)!r}")
            if jointed:
                b = jointed[0]
            elif len(self.children[b]) == 1:
                b = self.children[b][0]
            else:
                return b


@dataclasses.dataclass
class _Finger:
    name: str
    bodies: list[int]  # bodies below the palm down to the tip body, top first
    joints: list[int]
    tip_body: int
    tip_pos: np.ndarray  # sphere centre in the tip body frame
    tip_radius: float


def _chain_joints(tree: _Tree, bodies: list[int], finger: str) -> list[int]:
    m = tree.m
    joints = []
    for b in bodies:
        for j in range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b]):
            if m.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
                name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j)
                raise HandModelError(f"finger {finger!r}: joint {name!r} is not a hinge")
            joints.append(j)
    return joints


def _finger_name(tree: _Tree, bodies: list[int]) -> str:
    names = [tree.name(b) for b in bodies]
    prefix = re.sub(r"[_\-. 0-9]+$", "", _common_prefix(names))
    return prefix if len(prefix) >= 2 else names[0]


def _common_prefix(names: list[str]) -> str:
    prefix = names[0]
    for n in names[1:]:
        while not n.startswith(prefix):
            prefix = prefix[:-1]
    return prefix


def _geom_tip(m: mujoco.MjModel, g: int) -> tuple[np.ndarray, float]:
    """Fingertip sphere of a tip geom, in its body frame: sphere, capsule far end, box far face."""
    rot, pos, size = _quat_mat(m.geom_quat[g]), m.geom_pos[g], m.geom_size[g]
    kind = m.geom_type[g]
    if kind == mujoco.mjtGeom.mjGEOM_SPHERE:
        return pos.copy(), float(size[0])
    if kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
        ends = [pos + s * size[1] * rot[:, 2] for s in (1.0, -1.0)]
        return max(ends, key=np.linalg.norm), float(size[0])
    if kind == mujoco.mjtGeom.mjGEOM_BOX:
        faces = [pos + s * size[k] * rot[:, k] for k in range(3) for s in (1.0, -1.0)]
        return max(faces, key=np.linalg.norm), float(np.min(size))
    raise HandModelError(
        f"tip geom {g} has type {kind}; expected a sphere, capsule or box (or add a tip site)"
    )


def _sites_of(m: mujoco.MjModel, b: int) -> list[int]:
    return [s for s in range(m.nsite) if m.site_bodyid[s] == b]


def _collision_geoms_of(m: mujoco.MjModel, b: int) -> list[int]:
    return [
        g
        for g in range(m.ngeom)
        if m.geom_bodyid[g] == b
        and (m.geom_contype[g] or m.geom_conaffinity[g])
        and m.geom_type[g] not in (mujoco.mjtGeom.mjGEOM_PLANE, mujoco.mjtGeom.mjGEOM_HFIELD)
    ]


def _site_tip(m: mujoco.MjModel, s: int) -> tuple[int, np.ndarray, float]:
    b, pos = int(m.site_bodyid[s]), m.site_pos[s].copy()
    spheres = [
        g
        for g in range(m.ngeom)
        if m.geom_bodyid[g] == b
        and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE
        and np.linalg.norm(m.geom_pos[g] - pos) < 1e-9
    ]
    radius = m.geom_size[spheres[0], 0] if spheres else m.site_size[s, 0]
    return b, pos, float(radius)


def _auto_tip(
    tree: _Tree, bodies: list[int], joints: list[int], finger: str
) -> tuple[int, np.ndarray, float]:
    m = tree.m
    last_jointed = int(m.jnt_bodyid[joints[-1]])
    candidates = [bodies[-1]] + ([last_jointed] if last_jointed != bodies[-1] else [])
    for b in candidates:
        if sites := _sites_of(m, b):
            return _site_tip(m, sites[-1])
    for b in candidates:
        if geoms := _collision_geoms_of(m, b):
            return (b, *_geom_tip(m, geoms[-1]))
    raise HandModelError(f"finger {finger!r} has no tip site or collision geom in its last bodies")


def _find_id(m: mujoco.MjModel, kind: mujoco.mjtObj, name: str, what: str) -> int:
    i = mujoco.mj_name2id(m, kind, name)
    if i < 0:
        raise HandModelError(f"no {what} named {name!r} in the MJCF")
    return i


def _auto_fingers(tree: _Tree, palm: int) -> list[_Finger]:
    fingers = []
    for root in tree.jointed_children(palm):
        label = tree.name(root)
        leaf = tree.leaf_below(root, label)
        bodies = tree.path_between(palm, leaf)
        joints = _chain_joints(tree, bodies, label)
        name = _finger_name(tree, bodies)
        fingers.append(_Finger(name, bodies, joints, *_auto_tip(tree, bodies, joints, name)))
    return fingers


def _override_finger(
    tree: _Tree, palm: int, auto: dict[str, _Finger], o: FingerOverride
) -> _Finger:
    m = tree.m
    if o.joints is None:
        if o.name not in auto:
            raise HandModelError(
                f"finger override {o.name!r} names no finger found (found {sorted(auto)})"
            )
        f = dataclasses.replace(auto[o.name])
    else:
        joint_ids = [_find_id(m, mujoco.mjtObj.mjOBJ_JOINT, j, "joint") for j in o.joints]
        last_body = int(m.jnt_bodyid[joint_ids[-1]])
        leaf = tree.leaf_below(last_body, o.name) if o.tip_body is None else last_body
        bodies = tree.path_between(palm, leaf)
        joints = _chain_joints(tree, bodies, o.name)
        if joints != joint_ids:
            raise HandModelError(
                f"finger override {o.name!r}: joints {o.joints} are not the hinge chain "
                "from the palm"
            )
        f = _Finger(o.name, bodies, joints, *_auto_tip(tree, bodies, joints, o.name))
    if o.tip_site is not None:
        f.tip_body, f.tip_pos, f.tip_radius = _site_tip(
            m, _find_id(m, mujoco.mjtObj.mjOBJ_SITE, o.tip_site, "site")
        )
    elif o.tip_body is not None or o.tip_offset is not None:
        if o.tip_body is not None:
            f.tip_body = _find_id(m, mujoco.mjtObj.mjOBJ_BODY, o.tip_body, "body")
        f.tip_pos = np.asarray(
            o.tip_offset if o.tip_offset is not None else (0.0, 0.0, 0.0), dtype=np.float64
        )
    if o.tip_radius is not None:
        f.tip_radius = float(o.tip_radius)
    if f.tip_body not in f.bodies:
        f.bodies = tree.path_between(palm, f.tip_body)
    last_jointed = int(m.jnt_bodyid[f.joints[-1]])
    if _chain_joints(tree, f.bodies, f.name) != f.joints or f.bodies.index(
        f.tip_body
    ) < f.bodies.index(last_jointed):
        raise HandModelError(
            f"finger {f.name!r}: tip body {tree.name(f.tip_body)!r} is not below its last joint"
        )
    return f


def _thumb_index(names: Sequence[str], bases: np.ndarray) -> int:
    for f, n in enumerate(names):
        if re.match(r"(th|thumb)([_\-0-9]|$)", n.lower()) or "thumb" in n.lower():
            return f
    distances = [
        np.linalg.norm(bases[f] - np.delete(bases, f, axis=0).mean(axis=0))
        for f in range(len(names))
    ]
    return int(np.argmax(distances))


def _box_capsule(size: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """One capsule (ends, radius) for a box of half-extents ``size``, in the box frame."""
    axis = int(np.argmax(size))
    radius = float(np.max(np.delete(size, axis)))
    end = np.zeros(3)
    end[axis] = max(size[axis] - radius, 0.0)
    return end, -end, radius


def _geom_capsule(m: mujoco.MjModel, g: int) -> tuple[np.ndarray, np.ndarray, float]:
    """A geom as a capsule (ends, radius) in its body frame."""
    rot, pos, size, kind = _quat_mat(m.geom_quat[g]), m.geom_pos[g], m.geom_size[g], m.geom_type[g]
    centre = np.zeros(3)
    if kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
        a, b, r = np.array([0, 0, size[1]]), np.array([0, 0, -size[1]]), size[0]
    elif kind == mujoco.mjtGeom.mjGEOM_SPHERE:
        a, b, r = np.zeros(3), np.zeros(3), size[0]
    elif kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
        a, b, r = _box_capsule(np.array([size[0], size[0], size[1]]))
    elif kind in (mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_ELLIPSOID):
        a, b, r = _box_capsule(size)
    else:  # mesh, sdf: their bounding box
        centre, half = m.geom_aabb[g, :3], m.geom_aabb[g, 3:]
        a, b, r = _box_capsule(half)
    return pos + rot @ (centre + a), pos + rot @ (centre + b), float(r)


def _same_sphere(m: mujoco.MjModel, g: int, f: _Finger) -> bool:
    return (
        m.geom_bodyid[g] == f.tip_body
        and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE
        and np.linalg.norm(m.geom_pos[g] - f.tip_pos) < 1e-9
        and abs(m.geom_size[g, 0] - f.tip_radius) < 1e-12
    )


def _build_chains(
    m: mujoco.MjModel, palm_pose: np.ndarray, palm: int, fingers: list[_Finger]
) -> FingerChains:
    """Fold each finger's fixed transforms; collect capsules. See the module docstring."""
    n_f, n_j = len(fingers), len(fingers[0].joints)
    joint_rot, joint_pos = np.zeros((n_f, n_j, 3, 3)), np.zeros((n_f, n_j, 3))
    tip_offset = np.zeros((n_f, 3))
    to_hand = lambda t, p: t[:3, :3] @ p + t[:3, 3]
    caps = []  # (a, b, radius, frame, finger, link, is_tip)
    for g in _collision_geoms_of(m, palm):
        a, b, r = _geom_capsule(m, g)
        caps.append((to_hand(palm_pose, a), to_hand(palm_pose, b), r, 0, -1, -1, False))
    for f, fin in enumerate(fingers):
        pending = palm_pose  # link (or hand) frame -> current body frame
        link = -1
        for body in fin.bodies:
            pending = pending @ _body_local(m, body)
            for j in range(m.body_jntadr[body], m.body_jntadr[body] + m.body_jntnum[body]):
                link += 1
                anchor = pending @ _rigid(_z_to_axis(m.jnt_axis[j]), m.jnt_pos[j])
                joint_rot[f, link], joint_pos[f, link] = anchor[:3, :3], anchor[:3, 3]
                pending = np.linalg.inv(_rigid(_z_to_axis(m.jnt_axis[j]), m.jnt_pos[j]))
            frame = f * (n_j + 1) + link + 1
            for g in _collision_geoms_of(m, body):
                if _same_sphere(m, g, fin):
                    continue
                a, b, r = _geom_capsule(m, g)
                caps.append((to_hand(pending, a), to_hand(pending, b), r, frame, f, link, False))
            if body == fin.tip_body:
                tip_offset[f] = to_hand(pending, fin.tip_pos)
        caps.append(
            (tip_offset[f], tip_offset[f], fin.tip_radius, f * (n_j + 1) + n_j, f, n_j - 1, True)
        )
    q_range = np.array([[m.jnt_range[j] for j in fin.joints] for fin in fingers], dtype=np.float64)
    a, b, r, frame, finger, link, tip = (np.array(x) for x in zip(*caps, strict=False))
    return FingerChains(
        joint_rot=joint_rot,
        joint_pos=joint_pos,
        tip_offset=tip_offset,
        tip_radius=np.array([fin.tip_radius for fin in fingers]),
        q_lo=q_range[..., 0],
        q_hi=q_range[..., 1],
        cap_a=a.astype(np.float64),
        cap_b=b.astype(np.float64),
        cap_radius=r.astype(np.float64),
        cap_frame=tuple(int(x) for x in frame),
        cap_finger=finger.astype(np.int32),
        cap_link=link.astype(np.int32),
        cap_is_tip=tip.astype(bool),
        n_fingers=n_f,
        n_joints=n_j,
    )


def _validate(m: mujoco.MjModel, fingers: list[_Finger]) -> None:
    counts = {f.name: len(f.joints) for f in fingers}
    if len(fingers) < 2:
        raise HandModelError(
            f"MJCF has {len(fingers)} recognisable finger(s); a hand needs at least 2"
        )
    if len(set(counts.values())) > 1:
        raise HandModelError(f"fingers have unequal joint counts: {counts}")
    if len({f.name for f in fingers}) < len(fingers):
        raise HandModelError(f"finger names are not unique: {[f.name for f in fingers]}")
    for f in fingers:
        for j in f.joints:
            if not m.jnt_limited[j]:
                name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j)
                raise HandModelError(f"finger {f.name!r}: joint {name!r} has no range")
        if f.tip_radius <= 0:
            raise HandModelError(
                f"finger {f.name!r}: fingertip radius {f.tip_radius} is not positive"
            )


def load_hand(name_or_path: str | Path, *, fingers: Sequence[FingerOverride] | None = None) -> Hand:
    """Load a hand: a built-in name (``"lms"``, ``"allegro"``) or any MJCF path.

    Fingers are the hinge chains below the palm (the first body below which two or more
    subtrees carry joints; joints above it stay at ``qpos0``), in MJCF order. Pass
    ``fingers`` to describe them explicitly (see `FingerOverride`).

    Raises:
        HandModelError: unreadable path, malformed MJCF, no recognisable fingers, unequal joint
            counts, a non-hinge or unlimited joint in a finger.
    """
    name, path = _resolve_path(name_or_path)
    m = _compile(path)
    tree = _Tree(m)
    palm = tree.palm()
    auto = (
        _auto_fingers(tree, palm)
        if fingers is None or any(o.joints is None for o in fingers)
        else []
    )
    found = (
        auto
        if fingers is None
        else [_override_finger(tree, palm, {f.name: f for f in auto}, o) for o in fingers]
    )
    _validate(m, found)

    data = mujoco.MjData(m)
    mujoco.mj_kinematics(m, data)
    palm_pose = _rigid(data.xmat[palm].reshape(3, 3), data.xpos[palm])
    kin = _build_chains(m, palm_pose, palm, found)
    names = tuple(f.name for f in found)
    bases = np.array([data.xanchor[f.joints[0]] for f in found])

    data.qpos[:] = m.qpos0
    qpos_index = np.array([[m.jnt_qposadr[j] for j in f.joints] for f in found], dtype=np.int32)
    data.qpos[qpos_index.ravel()] = kin.q_mid.ravel()
    mujoco.mj_kinematics(m, data)
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, GRASP_CENTRE_SITE)
    if site >= 0:
        grasp_centre = data.site_xpos[site].copy()
    else:
        grasp_centre = np.mean(
            [
                data.xpos[f.tip_body] + data.xmat[f.tip_body].reshape(3, 3) @ f.tip_pos
                for f in found
            ],
            axis=0,
        )

    joint_name = functools.partial(mujoco.mj_id2name, m, mujoco.mjtObj.mjOBJ_JOINT)
    return Hand(
        name=name,
        path=path,
        mj_model=m,
        kin=kin,
        finger_names=names,
        joint_names=tuple(tuple(joint_name(j) for j in f.joints) for f in found),
        qpos_index=qpos_index,
        tip_bodies=tuple(tree.name(f.tip_body) for f in found),
        tip_offsets=np.array([f.tip_pos for f in found]),
        thumb_index=_thumb_index(names, bases),
        grasp_centre=grasp_centre,
    )


# ----------------------------------------------------------------------------------------------
# Kernels (one finger; traced finger index allowed)
#
# Written on scalars: a 3-vector is a tuple of 3 scalars, a 3×3 matrix a tuple of 3 rows. Under
# vmap every operation is then elementwise over the batch, which XLA fuses into a few loops;
# the same maths on (3, 3) arrays (small dot_generals and minor-axis reductions) ran about 10×
# slower on the CPU. Three helpers keep those loops few and cheap on the CPU (see `fused`,
# `cos_sin`, `reciprocal`; measured in benchmarks/README.md).
# ----------------------------------------------------------------------------------------------

Vec = tuple  # 3 scalars
Mat = tuple  # 3 rows of 3 scalars


def _fuse_cpu(*flat):
    if all(x.ndim == 0 for x in flat):  # one element: no loop to share
        return flat
    ops = [jnp.broadcast_to(x, (2, *x.shape)) for x in flat]
    init = [jnp.array(-jnp.inf, x.dtype) for x in flat]
    return tuple(jax.lax.reduce(ops, init, lambda a, b: tuple(map(jnp.maximum, a, b)), (0,)))


@jax.custom_jvp
@jax.custom_batching.custom_vmap
def _fused(*flat):
    return jax.lax.platform_dependent(*flat, cpu=_fuse_cpu, default=lambda *xs: xs)


@_fused.def_vmap
def _fused_vmap(axis_size, in_batched, *flat):
    # Keep the reduced axis leading (vmap would move it inward), batched and unbatched apart.
    del axis_size
    out = list(flat)
    for batched in (True, False):
        index = [i for i, b in enumerate(in_batched) if b == batched]
        if index:
            for i, x in zip(index, _fused(*(flat[i] for i in index)), strict=True):
                out[i] = x
    return tuple(out), tuple(in_batched)


@_fused.defjvp
def _fused_jvp(primals, tangents):
    return _fused(*primals), tuple(tangents)


def fused(values):
    """``values`` (a pytree of same-shape float arrays) unchanged, computed in one XLA loop.

    XLA's CPU backend has no multi-output loop fusion: each output array of a kernel becomes its
    own loop that recomputes everything it depends on, so a kernel with 15 outputs (a fingertip
    and its Jacobian) ran its forward kinematics 15 times. Routing the outputs through one
    variadic reduction (``max(x, x)`` over a broadcast axis of 2, exact for every value)
    computes them all in a single loop. Values computed inside must avoid XLA's "expensive"
    ops (divide, sqrt, exp, …), which XLA refuses to fuse into such a loop: use `reciprocal`.
    Other platforms get the values as they are; the derivative is the identity.
    """
    flat, tree = jax.tree.flatten(values)
    return jax.tree.unflatten(tree, list(_fused(*flat)))


def _barrier_cpu(*flat):
    return jax.lax.optimization_barrier(flat)


def materialised(values):
    """``values`` (a pytree of arrays) unchanged, written to memory once on the CPU.

    The CPU backend fuses a cheap-looking producer into each of its consumers, and with no
    multi-output fusion every consumer kernel then recomputes it: the hand's capsules (the
    forward kinematics of every link) were recomputed by each kernel of the clearance search,
    which took twice as long as with the capsules stored. Other platforms get the values as
    they are.
    """
    flat, tree = jax.tree.flatten(values)
    out = jax.lax.platform_dependent(*flat, cpu=_barrier_cpu, default=lambda *xs: xs)
    return jax.tree.unflatten(tree, list(out))


@jax.custom_jvp
def reciprocal(x):
    """``1 / x`` for positive finite ``x`` from multiplies only (1 ulp), `fused`-friendly.

    A bit-level first guess refined by Newton steps ``y ← y (2 − x y)``: 3 steps in float32,
    4 in float64 (other dtypes: a divide); the derivative is ``−dx / x²``. Shape: as ``x``.
    """
    if x.dtype == jnp.float32:
        bits, magic, steps = jnp.int32, 0x7EF311C3, 3
    elif x.dtype == jnp.float64:
        bits, magic, steps = jnp.int64, 0x7FDE623822FC16E6, 4
    else:
        return 1 / x
    y = jax.lax.bitcast_convert_type(
        bits(magic) - jax.lax.bitcast_convert_type(x, bits), x.dtype
    )
    for _ in range(steps):
        y = y * (2 - x * y)
    return y


@reciprocal.defjvp
def _reciprocal_jvp(primals, tangents):
    y = reciprocal(*primals)
    return y, -tangents[0] * y * y


#: Taylor coefficients of cos and sin at the half angle (|h| ≤ π/2: error < 1e-9).
_COS = tuple((-1) ** k / math.factorial(2 * k) for k in range(7))
_SIN = tuple((-1) ** k / math.factorial(2 * k + 1) for k in range(8))


def cos_sin(q):
    """``(cos q, sin q)``; in float32 from a polynomial (abs. error ≤ 4e-7), else exact.

    XLA's float32 cos and sin cost about 2 ns each per element on the CPU, most of an IK
    iteration; the polynomial (angle reduced to [−π, π], evaluated at q/2, then doubled) costs
    a tenth of that. Shape: as ``q``.
    """
    if q.dtype != jnp.float32:
        return jnp.cos(q), jnp.sin(q)
    turns = jnp.round(q * (1 / (2 * np.pi)))
    half = 0.5 * ((q - turns * 6.28125) - turns * (2 * np.pi - 6.28125))  # Cody–Waite
    h2 = half * half
    c = functools.reduce(lambda acc, k: acc * h2 + k, _COS[::-1])
    s = half * functools.reduce(lambda acc, k: acc * h2 + k, _SIN[::-1])
    return c * c - s * s, 2 * s * c


def _mm(a: Mat, b: Mat) -> Mat:
    return tuple(
        tuple(a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j] for j in range(3))
        for i in range(3)
    )


def _mv(a: Mat, v: Vec) -> Vec:
    return tuple(a[i][0] * v[0] + a[i][1] * v[1] + a[i][2] * v[2] for i in range(3))


def _add(a: Vec, b: Vec) -> Vec:
    return tuple(x + y for x, y in zip(a, b, strict=False))


def _sub(a: Vec, b: Vec) -> Vec:
    return tuple(x - y for x, y in zip(a, b, strict=False))


def cross(a: Vec, b: Vec) -> Vec:
    """Cross product of two 3-tuples of scalars."""
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _rotate_z(rot: Mat, c, s) -> Mat:
    """``rot @ Rz(q)`` from ``c, s = cos q, sin q``."""
    return tuple((c * r[0] + s * r[1], c * r[1] - s * r[0], r[2]) for r in rot)


def _as_vec(x: jax.Array) -> Vec:
    return tuple(x[i] for i in range(3))


def _as_mat(x: jax.Array) -> Mat:
    return tuple(tuple(x[i, j] for j in range(3)) for i in range(3))


def _cast(x: np.ndarray | jax.Array, dtype) -> jax.Array:
    return jnp.asarray(x).astype(dtype)


class FingerChain(NamedTuple):
    """One finger's fixed transforms in scalar form (gathered once, reused every IK step)."""

    joint_rot: list  # J Mat
    joint_pos: list  # J Vec
    tip_offset: Vec


def finger_chain(kin: FingerChains, finger, dtype) -> FingerChain:
    """Gather finger ``finger`` (int or traced int) of ``kin`` in scalar form, cast to ``dtype``."""
    joint_rot, joint_pos = _cast(kin.joint_rot, dtype)[finger], _cast(kin.joint_pos, dtype)[finger]
    return FingerChain(
        [_as_mat(joint_rot[j]) for j in range(kin.n_joints)],
        [_as_vec(joint_pos[j]) for j in range(kin.n_joints)],
        _as_vec(_cast(kin.tip_offset, dtype)[finger]),
    )


class _Links(NamedTuple):
    rot: list  # J Mat, link 0 first
    pos: list  # J Vec
    tip: Vec


def chain_links(chain: FingerChain, cs) -> _Links:
    """Link frames and fingertip of one finger (scalar form) from ``cs``: J ``(cos, sin)`` pairs."""
    rot, pos = None, None
    rots, poss = [], []
    for joint_rot, joint_pos, (c, s) in zip(chain.joint_rot, chain.joint_pos, cs, strict=True):
        if rot is None:  # the first joint frame is fixed in the hand frame
            pos, rot = joint_pos, joint_rot
        else:
            pos, rot = _add(pos, _mv(rot, joint_pos)), _mm(rot, joint_rot)
        rot = _rotate_z(rot, c, s)
        rots.append(rot)
        poss.append(pos)
    return _Links(rots, poss, _add(pos, _mv(rot, chain.tip_offset)))


def _links(kin: FingerChains, finger, q: jax.Array) -> _Links:
    cs = [cos_sin(q[j]) for j in range(kin.n_joints)]
    return chain_links(finger_chain(kin, finger, q.dtype), cs)


def jacobian_columns(links: _Links) -> list[Vec]:
    """``axis_j × (tip − anchor_j)`` for each joint (the axis is link j's z column)."""
    return [
        cross(tuple(r[2] for r in rot), _sub(links.tip, pos))
        for rot, pos in zip(links.rot, links.pos, strict=True)
    ]


def _identity_frame(dtype) -> tuple[Mat, Vec]:
    one, zero = jnp.ones((), dtype), jnp.zeros((), dtype)
    return ((one, zero, zero), (zero, one, zero), (zero, zero, one)), (zero, zero, zero)


def finger_frames(kin: FingerChains, finger, q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Link frames of one finger in the hand frame.

    Args:
        kin: the hand's chains.
        finger: finger index (int or traced int).
        q: joint angles, base to tip. Shape: (J,).

    Returns:
        rot: link rotations, index 0 the hand frame itself; column 2 of link j is the axis of
            joint j. Shape: (J+1, 3, 3).
        pos: link origins (points on the joint axes), index 0 the hand origin. Shape: (J+1, 3).
    """
    links = fused(_links(kin, finger, q))
    hand_rot, hand_pos = _identity_frame(q.dtype)
    rots, poss = [hand_rot, *links.rot], [hand_pos, *links.pos]
    return jnp.stack([jnp.stack([jnp.stack(r) for r in m]) for m in rots]), jnp.stack(
        [jnp.stack(p) for p in poss]
    )


def finger_tip_and_jacobian(kin: FingerChains, finger, q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Fingertip sphere centre and its position Jacobian ``axis_j × (tip − anchor_j)``.

    Shapes: q (J,) → tip (3,), jacobian (3, J).
    """
    links = _links(kin, finger, q)
    tip, cols = fused((links.tip, jacobian_columns(links)))
    return jnp.stack(tip), jnp.stack([jnp.stack(c) for c in cols], axis=1)


def finger_tip(kin: FingerChains, finger, q: jax.Array) -> jax.Array:
    """Fingertip sphere centre in the hand frame. Shapes: q (J,) → (3,)."""
    return jnp.stack(fused(_links(kin, finger, q).tip))


def finger_tip_jacobian(kin: FingerChains, finger, q: jax.Array) -> jax.Array:
    """Position Jacobian of the fingertip sphere centre. Shapes: q (J,) → (3, J)."""
    return finger_tip_and_jacobian(kin, finger, q)[1]


def finger_tip_hessian(kin: FingerChains, finger, q: jax.Array) -> jax.Array:
    """Second derivatives of the fingertip centre, ``H[:, i, k] = axis_min(i,k) × J[:, max(i,k)]``.

    Shapes: q (J,) → (3, J, J).
    """
    links = _links(kin, finger, q)
    axes = [tuple(r[2] for r in rot) for rot in links.rot]
    cols = jacobian_columns(links)
    n = kin.n_joints
    h = [[cross(axes[min(i, k)], cols[max(i, k)]) for k in range(n)] for i in range(n)]
    h = fused(h)
    return jnp.moveaxis(jnp.stack([jnp.stack([jnp.stack(v) for v in row]) for row in h]), -1, 0)


# ----------------------------------------------------------------------------------------------
# Whole hand (q16 finger-major)
# ----------------------------------------------------------------------------------------------


def _per_finger(kin: FingerChains, q16: jax.Array) -> jax.Array:
    return jnp.asarray(q16).reshape(kin.n_fingers, kin.n_joints)


def fingertip_positions(kin: FingerChains, q16: jax.Array) -> jax.Array:
    """Fingertip sphere centres. Shapes: q16 (F*J,) → (F, 3)."""
    q = _per_finger(kin, q16)
    return jax.vmap(finger_tip, in_axes=(None, 0, 0))(kin, jnp.arange(kin.n_fingers), q)


def fingertip_jacobians(kin: FingerChains, q16: jax.Array) -> jax.Array:
    """Fingertip position Jacobians. Shapes: q16 (F*J,) → (F, 3, J)."""
    q = _per_finger(kin, q16)
    return jax.vmap(finger_tip_jacobian, in_axes=(None, 0, 0))(kin, jnp.arange(kin.n_fingers), q)


def link_capsules(kin: FingerChains, q16: jax.Array) -> Capsules:
    """All collision capsules of the hand (palm, links, fingertip spheres) in the hand frame.

    Shapes: q16 (F*J,) → `Capsules` with K capsules.
    """
    q, dtype = _per_finger(kin, q16), jnp.asarray(q16).dtype
    links = jax.vmap(lambda f, qf: fused(_links(kin, f, qf)))(jnp.arange(kin.n_fingers), q)
    hand_rot, hand_pos = _identity_frame(dtype)
    frames = [divmod(k, kin.n_joints + 1) for k in kin.cap_frame]  # (finger, link + 1)

    def per_capsule(base, values):  # each capsule's frame entry, scalar form
        return jnp.stack([base if link == 0 else values[link - 1][f] for f, link in frames])

    rot = [[per_capsule(hand_rot[a][b], [r[a][b] for r in links.rot]) for b in range(3)]
           for a in range(3)]
    pos = [per_capsule(hand_pos[a], [p[a] for p in links.pos]) for a in range(3)]

    def to_hand(local):
        local = _cast(local, dtype)
        return jnp.stack(
            [pos[a] + sum(rot[a][b] * local[:, b] for b in range(3)) for a in range(3)]
        )

    # Stored component-major (3, K) and transposed after: a stack along the short last axis
    # costs the CPU a select per element, and the consumers read one component at a time.
    p0, p1 = (x.T for x in materialised((to_hand(kin.cap_a), to_hand(kin.cap_b))))
    return Capsules(
        p0=p0,
        p1=p1,
        radius=_cast(kin.cap_radius, dtype),
        finger_of=jnp.asarray(kin.cap_finger),
        link=jnp.asarray(kin.cap_link),
        is_tip=jnp.asarray(kin.cap_is_tip),
    )


# ----------------------------------------------------------------------------------------------
# Manipulability
# ----------------------------------------------------------------------------------------------


@jax.custom_jvp
def manipulability(jac: jax.Array) -> jax.Array:
    """Yoshikawa manipulability ``w = sqrt(det(J Jᵀ))`` = the product of the singular values.

    The value comes from the 3×3 determinant; the derivative is that of the product of singular
    values, ``dw = Σ_i (Π_{k≠i} σ_k) u_iᵀ dJ v_i``, which stays finite and non-zero at a
    singular (straight) finger, where the derivative of ``sqrt(det)`` is 0 · ∞.

    Shapes: jac (3, J) → ().
    """
    gram = jnp.matmul(jac, jac.T, precision=jax.lax.Precision.HIGHEST)
    return jnp.sqrt(jnp.maximum(_det3(gram), 0.0))


def _det3(a: jax.Array) -> jax.Array:
    return (
        a[0, 0] * (a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1])
        - a[0, 1] * (a[1, 0] * a[2, 2] - a[1, 2] * a[2, 0])
        + a[0, 2] * (a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0])
    )


@manipulability.defjvp
def _manipulability_jvp(primals, tangents):
    (jac,), (djac,) = primals, tangents
    u, s, vt = jnp.linalg.svd(jac, full_matrices=False)
    others = jnp.stack(
        [jnp.prod(jnp.delete(s, i, assume_unique_indices=True)) for i in range(s.shape[0])]
    )
    ds = jnp.einsum("ji,jk,ik->i", u, djac, vt)
    return manipulability(jac), others @ ds
