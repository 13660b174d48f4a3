"""Peg-insertion domain in dm_control suite style: model, Physics accessors, Task, load().

The robot task of section III.C of the DMM paper: a square peg must find the right hole (square, circle or
triangle) and the right angle. Each agent action runs one whole motion of the wrist -- lift, move or rotate,
then a slow push down -- and the observation is read after the motion settles. The holes are real cavities
(convex boxes), so whether the peg goes in is decided by MuJoCo's contacts, not by a rule. A step whose
physics diverges ends the episode as a failure (see :class:`PhysicsDivergenceWarning`).
"""

from __future__ import annotations

import collections
import functools
import math
import pathlib
import warnings
import xml.etree.ElementTree as ET

import mujoco as mj  # the bindings themselves; `mujoco` below is dm_control's wrapper module
import numpy as np

with warnings.catch_warnings():
    # dm_control probes GLFW for rendering at import; without a display it warns. Rendering is optional.
    warnings.filterwarnings("ignore", module="glfw")
    from dm_control import mujoco
    from dm_control.rl import control
    from dm_control.suite import base, common
from dm_env import specs

_XML_PATH = pathlib.Path(__file__).with_name("peg_insertion.xml")

HOLE_NAMES: tuple[str, ...] = ("square", "circle", "triangle")
"""Hole index -> shape; the "hole" observation is this index (0, 1, 2)."""

ACTION_NAMES: tuple[str, ...] = ("rotate_left", "rotate_right", "square_hole", "circle_hole", "triangle_hole")
"""The paper's five actions, in its order. Left is counter-clockwise seen from above (+2 degrees). Each ends
in a guarded push."""

GUARDED_ACTION_NAMES: tuple[str, ...] = (*ACTION_NAMES, "push")
"""The actions with ``guarded_push=True``: the same five in the same order, which now only move or rotate at
the hover height (no push), and a sixth, the guarded push itself at the current hole and angle (as a real
arm's motion primitives keep "move" and "push until force" apart)."""

OBSERVATION_SCALE: tuple[float, ...] = (15.0, 2.0, 44.0, 0.15, 3.0)
"""Typical full range of each observation entry (force N, hole, angle deg, torque N m, depth mm) with the
default geometry: divide by it (e.g. a FailureMemory's state_scale; the first 3 entries by default)."""

OBSERVATION_BOUNDS: tuple[tuple[float, float], ...] = (
    (-40.0, 40.0),
    (0.0, 2.0),
    (-44.0, 44.0),
    (-5.0, 5.0),
    (-5.0, 25.0),
)
"""Hard bounds of the same entries: the push servo's force limit, the holes, the angle limit, a generous
torque bound, the tip's travel (mm). Used for the gymnasium Box."""

ROTATION_STEP_DEG = 2.0
ANGLE_LIMIT_DEG = 44.0  # the wrist's commanded angle is clipped to +-this (the square repeats every 90 deg)

PEG_HALF_WIDTH = 0.010  # m, fixed by the XML (a 20 mm square peg)
HOLE_SPACING = 0.07  # m between hole centres along x
PLATE_THICKNESS = 0.02  # m
_CELL_HALF = HOLE_SPACING / 2
_FRAME_INNER = 0.0245  # m, inner half-size of each insert's square frame
_CORNER_INNER = 0.0125  # m, and of its four corner squares
_CHAMFER_EDGE_BREAK = 1e-4  # m
_MAX_CLEARANCE_PLUS_CHAMFER = 0.0022  # m, so that every hole outline stays inside the frame's opening
CIRCLE_SIDES = 12  # the circle is a regular 12-gon (more sides cost contacts: a resting peg touches each)

# The motion. Heights are of the peg tip above the plate's top surface (m); speeds in m/s; steps of 2 ms.
HOVER_HEIGHT = 0.0015  # where moves and rotations happen: clear of the plate (the chamfers are below its top)
PRESS_DEPTH = 0.003  # the push target's lowest point below the surface (the z actuator's actrange)
_DEFAULT_SUCCESS_DEPTH = 0.0025  # m: inserted when the tip gets this far below the surface
LIFT_SPEED = 0.1
PUSH_SPEED = 0.08  # the push target's ramp speed (the peg follows it via velocity feed-forward)
LIFT_SETTLE_STEPS = 2
# Settle times after a hole change / a 2-degree rotation before the push starts; the servos keep settling
# during the ~9 free-air substeps of the push, so at contact x is within 0.03 mm after a 140 mm move and the
# angle within 0.05 degrees.
MOVE_STEPS = 12
ROTATE_STEPS = 6
SETTLE_STEPS = 12  # after the push target stops, before the observation (24 ms); then one more substep
FORCE_FILTER_STEPS = 10  # the force/torque reading is the mean over the last this many substeps (a 20 ms
# low-pass, as real F/T sensors are filtered): a peg resting on many convex pieces can lose and regain contact
# every ~25 ms (a box-box contact artefact at the pieces' internal edges); the mean is the spring's force.


class PhysicsDivergenceWarning(RuntimeWarning):
    """MuJoCo's physics diverged during a peg-insertion step: an instability warning (dm_control's
    PhysicsError: bad qpos, qvel or qacc, ...) or a non-finite state or reading. The step ends the episode as
    a failure (terminated, `diverged`, no success) and training goes on; the next reset starts clean."""


def _polygon_hole(
    body: ET.Element,
    name: str,
    sides: int,
    first_normal_deg: float,
    inradius: float,
    chamfer: float,
    outer: float,
    half_length: float,
) -> None:
    """Add the walls of a regular-polygon hole to `body` as convex boxes, three per edge.

    Per edge: a lower wall (from the hole's inradius outwards, below the chamfer), an upper wall (from
    inradius + chamfer), and a box turned 45 degrees whose face is the chamfer slope. Every box lies outside
    its own edge's half-plane, so no box intrudes into the cavity, and the boxes overlap each other outside
    it, so the plate is solid there (up to `outer` from the centre radially).
    """
    depth_lower = PLATE_THICKNESS - chamfer
    for k in range(sides):
        phi = math.radians(first_normal_deg + 360.0 * k / sides)
        c, s = math.cos(phi), math.sin(phi)
        quat_z = (math.cos(phi / 2), 0.0, 0.0, math.sin(phi / 2))
        boxes = [("lower", inradius, outer, -chamfer - depth_lower / 2, depth_lower / 2, half_length)]
        if chamfer > 0:
            boxes.append(("upper", inradius + chamfer, outer, -chamfer / 2, chamfer / 2, half_length))
        for part, r_in, r_out, zc, hz, hw in boxes:
            rc = (r_in + r_out) / 2
            _plate_box(body, f"{name}_{part}_{k}", (rc * c, rc * s, zc), ((r_out - r_in) / 2, hw, hz), quat_z)
        if chamfer == 0:
            continue
        # Chamfer box: its inner face is the 45-degree slope from (inradius, -chamfer) up to 0.1 mm below the
        # top edge, in the edge's (radial, z) plane; the rest of the box lies inside the walls. Stopping the
        # slope just short of the top keeps its ridge from touching a peg that rests flat on the top surface
        # (a 0.1 mm break of the edge: same physics, half the contacts).
        slope = (chamfer - _CHAMFER_EDGE_BREAK) * math.sqrt(2)
        thickness = chamfer / math.sqrt(2)
        rc = inradius + (chamfer - _CHAMFER_EDGE_BREAK) / 2 + thickness / (2 * math.sqrt(2))
        zc = -chamfer + (chamfer - _CHAMFER_EDGE_BREAK) / 2 - thickness / (2 * math.sqrt(2))
        q45 = (math.cos(math.pi / 8), 0.0, -math.sin(math.pi / 8), 0.0)  # -45 deg about the tangent (local y)
        quat = _quat_mul(quat_z, q45)
        chamfer_length = (inradius + chamfer) * math.tan(math.pi / sides)
        size = (slope / 2, chamfer_length, thickness / 2)
        _plate_box(body, f"{name}_chamfer_{k}", (rc * c, rc * s, zc), size, quat)


def _vertex_fillers(body: ET.Element, name: str, sides: int, first_normal_deg: float, start: float) -> None:
    """One full-thickness box beyond each vertex of a polygon hole: from `start` (past the hole's farthest
    point in that direction) out to the cell's edge, 20 mm wide."""
    depth, half_w = (_CELL_HALF - 0.002 - start) / 2, 0.01
    for k in range(sides):
        phi = math.radians(first_normal_deg + 360.0 * (k + 0.5) / sides)  # a vertex lies between two normals
        rc = start + depth
        pos = (rc * math.cos(phi), rc * math.sin(phi), -PLATE_THICKNESS / 2)
        quat = (math.cos(phi / 2), 0.0, 0.0, math.sin(phi / 2))
        _plate_box(body, f"{name}_vertex_{k}", pos, (depth, half_w, PLATE_THICKNESS / 2), quat)


def _plate_box(
    body: ET.Element,
    name: str,
    pos: tuple[float, float, float],
    size: tuple[float, float, float],
    quat: tuple[float, ...] | None = None,
) -> None:
    """One convex box of the plate (class "plate"): centre and half-sizes in metres, quat (w, x, y, z)."""
    attrib = {"class": "plate", "name": name, "pos": " ".join(f"{v:.6f}" for v in pos)}
    if quat is not None:
        attrib["quat"] = " ".join(f"{q:.8f}" for q in quat)
    attrib["size"] = " ".join(f"{v:.6f}" for v in size)
    ET.SubElement(body, "geom", attrib=attrib)


def _quat_mul(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float, float]:
    """Hamilton product a * b of (w, x, y, z) quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def _frame(body: ET.Element, name: str) -> None:
    """The outer part of a hole insert, full thickness: four boxes outside _FRAME_INNER (a square frame) and
    four corner squares outside _CORNER_INNER in both x and y. No hole's cavity reaches either region."""
    z, hz = -PLATE_THICKNESS / 2, PLATE_THICKNESS / 2
    half_w = (_CELL_HALF - _FRAME_INNER) / 2
    mid = (_CELL_HALF + _FRAME_INNER) / 2
    corner_half = (_CELL_HALF - _CORNER_INNER) / 2
    corner_mid = (_CELL_HALF + _CORNER_INNER) / 2
    boxes = [
        (mid, 0, half_w, _CELL_HALF),
        (-mid, 0, half_w, _CELL_HALF),
        (0, mid, _FRAME_INNER, half_w),
        (0, -mid, _FRAME_INNER, half_w),
    ] + [(sx * corner_mid, sy * corner_mid, corner_half, corner_half) for sx in (-1, 1) for sy in (-1, 1)]
    for k, (x, y, sx, sy) in enumerate(boxes):
        _plate_box(body, f"{name}_frame_{k}", (x, y, z), (sx, sy, hz))


def get_model_and_assets(clearance: float = 0.0005, chamfer: float = 0.0015) -> tuple[bytes, dict]:
    """Return the MJCF (bytes) with the three holes built, and the suite's common assets.

    Args:
        clearance: gap per side between the peg and the square hole (m). All three holes share the same
            inradius (peg half-width + clearance): the circle's diameter and the triangle's incircle equal the
            square hole's width, so only the square admits the square peg.
        chamfer: size of the 45-degree chamfer on every hole's top edge (m). It makes the force informative:
            a peg that is nearly aligned sinks further into the chamfer than a badly aligned one or one over a
            wrong hole, and the wrist's compliant push then reads a smaller force.
    """
    if not clearance > 0:
        raise ValueError(f"clearance must be > 0 m, got {clearance}")
    if not (chamfer == 0 or 2 * _CHAMFER_EDGE_BREAK <= chamfer < PRESS_DEPTH):
        raise ValueError(
            f"chamfer must be 0 or in [{2 * _CHAMFER_EDGE_BREAK}, {PRESS_DEPTH}) m, got {chamfer}"
        )
    # The inserts' frames start just outside the largest hole outline (the triangle's vertices, at twice its
    # top inradius, and the square's corners); this also keeps the triangle too small for the square peg.
    if clearance + chamfer > _MAX_CLEARANCE_PLUS_CHAMFER:
        raise ValueError(
            f"clearance + chamfer must be <= {_MAX_CLEARANCE_PLUS_CHAMFER} m, got {clearance + chamfer}"
        )
    root = ET.fromstring(_XML_PATH.read_text())
    # The push servo's target runs between the press depth and the hover height (see the motion constants).
    push = root.find("./actuator/general[@name='push_z']")
    push.set("actrange", f"{-PRESS_DEPTH} {HOVER_HEIGHT}")
    inradius = PEG_HALF_WIDTH + clearance
    bodies = {b.get("name"): b for b in root.iter("body")}
    for k, name in enumerate(HOLE_NAMES):  # the frames below assume this spacing
        x = float(bodies[f"{name}_hole"].get("pos").split()[0])
        if not math.isclose(x, (k - 1) * HOLE_SPACING):
            raise RuntimeError(f"{_XML_PATH}: {name}_hole must be at x = {(k - 1) * HOLE_SPACING}, found {x}")
    # Each edge's boxes reach out to `outer` and +-half_length along the edge: enough to close the plate up to
    # the frame, and small enough to stay inside the insert's cell (no box pokes into a neighbouring hole).
    sq, tri, circ = bodies["square_hole"], bodies["triangle_hole"], bodies["circle_hole"]
    _polygon_hole(sq, "square", 4, 0.0, inradius, chamfer, _FRAME_INNER + 1e-3, _FRAME_INNER)
    outer = math.hypot(_FRAME_INNER, _CORNER_INNER) + 1e-3  # the farthest point the frame leaves open
    sides = CIRCLE_SIDES
    _polygon_hole(
        circ, "circle", sides, 0.0, inradius, chamfer, outer, outer * math.tan(math.pi / sides) + 5e-4
    )
    # Triangle: one edge faces -y, a vertex points to +y. Its long edges' boxes would leave the cell if they
    # reached past the vertices, so three more boxes close the plate beyond the vertices.
    _polygon_hole(tri, "triangle", 3, -90.0, inradius, chamfer, 0.028, 0.021)
    _vertex_fillers(tri, "triangle", 3, -90.0, 2 * (inradius + chamfer) + 3e-4)
    for name in HOLE_NAMES:
        _frame(bodies[f"{name}_hole"], name)
    return ET.tostring(root), common.ASSETS


class _Index:
    """Integer addresses of the named elements, looked up once (named indexing costs ~10 us a call)."""

    def __init__(self, physics: mujoco.Physics) -> None:
        model = physics.model

        def sensor(name: str) -> slice:
            i = model.name2id(name, "sensor")
            return slice(model.sensor_adr[i], model.sensor_adr[i] + model.sensor_dim[i])

        self.qpos_x = model.jnt_qposadr[model.name2id("slide_x", "joint")]
        self.qpos_z = model.jnt_qposadr[model.name2id("slide_z", "joint")]
        self.qpos_yaw = model.jnt_qposadr[model.name2id("hinge_z", "joint")]
        self.ctrl_x = model.name2id("move_x", "actuator")
        self.ctrl_yaw = model.name2id("rotate", "actuator")
        self.ctrl_push = model.name2id("push_z", "actuator")
        self.ctrl_push_damping = model.name2id("push_z_damping", "actuator")
        self.act_push = model.actuator_actadr[self.ctrl_push]
        self.force = sensor("wrist_force")
        self.torque = sensor("wrist_torque")
        self.touch = sensor("tip_touch")
        self.tip = model.name2id("tip", "site")
        self.hole_x = tuple(float(model.body_pos[model.name2id(f"{n}_hole", "body"), 0]) for n in HOLE_NAMES)
        self.mocap = tuple(model.body_mocapid[model.name2id(f"{n}_hole", "body")] for n in HOLE_NAMES)


class Physics(mujoco.Physics):
    """Physics with named accessors for the peg-insertion domain (SI units, angles in radians)."""

    @functools.cached_property
    def _index(self) -> _Index:
        return _Index(self)

    def wrist_force(self) -> np.ndarray:
        """Raw force sensor at the wrist flange, in the sensor's frame (N), including the peg's weight."""
        return self.data.sensordata[self._index.force].copy()

    def wrist_torque(self) -> np.ndarray:
        """Raw torque sensor at the wrist flange, in the sensor's frame (N m)."""
        return self.data.sensordata[self._index.torque].copy()

    def wrist_wrench(self) -> np.ndarray:
        """Raw force (N) and torque (N m) at the wrist flange, concatenated (6,)."""
        sensordata = self.data.sensordata
        return np.concatenate([sensordata[self._index.force], sensordata[self._index.torque]])

    def tip_touch(self) -> float:
        """Normal contact force summed over the peg tip's touch-sensor box (N)."""
        return float(self.data.sensordata[self._index.touch][0])

    def peg_depth(self) -> float:
        """How far the peg tip is below the plate's top surface z = 0 (m); negative while above it."""
        return float(-self.data.site_xpos[self._index.tip, 2])

    def peg_x(self) -> float:
        """Position of the carriage along x (m): equal to a hole's x when over it."""
        return float(self.data.qpos[self._index.qpos_x])

    def peg_height(self) -> float:
        """Height of the peg tip above the plate's top surface, from the z joint (m)."""
        return float(self.data.qpos[self._index.qpos_z])

    def peg_angle(self) -> float:
        """Measured wrist rotation (rad)."""
        return float(self.data.qpos[self._index.qpos_yaw])

    def set_wrist_pose(self, x: float, height: float, angle: float) -> None:
        """Put the wrist at rest at (x, tip height, angle) with its servos holding exactly there."""
        ix = self._index
        self.data.qpos[[ix.qpos_x, ix.qpos_z, ix.qpos_yaw]] = (x, height, angle)
        self.data.qvel[:] = 0.0
        self.data.act[ix.act_push] = height
        self.set_wrist_targets(x, angle)
        self.set_push_velocity(0.0)

    def set_wrist_targets(self, x: float, angle: float) -> None:
        """Command the x servo to `x` (m) and the rotation servo to `angle` (rad)."""
        self.data.ctrl[self._index.ctrl_x] = x
        self.data.ctrl[self._index.ctrl_yaw] = angle

    def push_target(self) -> float:
        """The push servo's current z target (its integrated act), as a tip height (m)."""
        return float(self.data.act[self._index.act_push])

    def set_push_target(self, height: float) -> None:
        """Move the push servo's z target to `height` (m), e.g. to release a press before a lift."""
        self.data.act[self._index.act_push] = height

    def set_push_velocity(self, velocity: float) -> None:
        """Ramp the push servo's z target at `velocity` (m/s), with the matching velocity feed-forward."""
        self.data.ctrl[self._index.ctrl_push] = velocity
        self.data.ctrl[self._index.ctrl_push_damping] = velocity

    def hole_x(self, hole: int) -> float:
        """x of hole `hole`'s centre (m)."""
        return self._index.hole_x[hole]

    def set_hole_yaw(self, yaw: float) -> None:
        """Turn all three hole inserts about their own centres by `yaw` (rad)."""
        for mocap in self._index.mocap:
            self.data.mocap_quat[mocap] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))

    def warning_count(self) -> int:
        """Total number of MuJoCo warnings raised since the last reset (should stay 0)."""
        return int(self.data.warning.number.sum())

    def nonfinite_state(self) -> list[str]:
        """Names of the state arrays holding a NaN or an inf: joints, actuator and sensor state, and the
        bodies' and sites' poses (the hole inserts are mocap bodies, which MuJoCo's own checks miss)."""
        data = self.data
        arrays = {
            "qpos": data.qpos,
            "qvel": data.qvel,
            "act": data.act,
            "sensordata": data.sensordata,
            "xpos": data.xpos,
            "xquat": data.xquat,
            "site_xpos": data.site_xpos,
        }
        return [name for name, value in arrays.items() if not np.isfinite(value).all()]


class PegInsertion(base.Task):
    """Find the square hole and an angle at which the square peg goes in; one action = one whole motion.

    State of the task (the robot's own knowledge): the hole it is over and its commanded angle. After each
    motion it reads the wrist's axial force (tared in free air, so the peg's weight reads 0; filtered over
    the last 20 ms of the settle), and optionally the torque about the peg's axis and the insertion depth.

    Episode: starts at rest hovering over a random hole at a random even angle in
    [-start_angle_range_deg, start_angle_range_deg]. It terminates when a push gets the tip `success_depth`
    below the surface (only the square hole at |angle - hole yaw| <= ~3 degrees admits it), and is truncated
    after `max_steps` actions.

    Reward per action: `success_reward` (1) on the inserting step, minus `step_cost` (0.01) on every step, so
    an episode scores 1 - 0.01 * steps on success and -0.01 * max_steps otherwise: faster is better, and the
    per-step cost stays small against the success so that it never pays to end an episode early. Blocked
    pushes get no extra penalty here: telling the agent about failures is DMM's job (see blocked_attempt).

    Force limit (``force_limit`` N, optional): a push that ends above it without inserting is a `violation`
    (a jam on the chamfer, a slam onto the plate): the reward does not price it (a real arm's force limit is
    a constraint), and with ``safety_stop`` it ends the episode (terminated, as a real arm's safety stop ends
    the motion; the default keeps the episode going). As every one of the paper's five actions ends in a
    push, the best path from a start 14-20 degrees off pushes at 14.5-15 N, as much as a wrong hole, so that
    no limit separates a slam from the best path; ``guarded_push=True`` makes the push its own (sixth)
    action and the five others move or rotate at the hover height, so that the best policy pushes once,
    aligned (about -0.3 N), and meets no violation whatever the limit.

    Physics divergence: if MuJoCo flags a bad state during a motion (dm_control raises PhysicsError) or the
    state or a reading turns NaN/inf, the step is a failure: `diverged` is set, the episode terminates
    (discount 0, like an insertion, so the wrappers report terminated=True, but `success` stays False and the
    reward is just -step_cost), a :class:`PhysicsDivergenceWarning` names the step and what diverged, and the
    observation is the last valid one (the readings, hole and angle from before the step), so no NaN leaks
    out. The physics is put back at rest at that hole and angle; the next reset starts a clean episode. Tests
    inject a divergence through the public physics, e.g. ``physics.data.qvel[:] = np.nan`` before a step.
    """

    # Class defaults, so that a task pickled before these attributes existed (env_state) still loads.
    diverged: bool = False
    divergence: str = ""
    divergences: int = 0
    guarded_push: bool = False
    force_limit: float | None = None
    safety_stop: bool = False
    action_names: tuple[str, ...] = ACTION_NAMES
    pushed: bool = False
    violation: bool = False

    def __init__(
        self,
        max_steps: int = 30,
        start_angle_range_deg: float = 20.0,
        hole_yaw_range_deg: float = 0.0,
        extended_observation: bool = False,
        success_depth: float = _DEFAULT_SUCCESS_DEPTH,
        success_reward: float = 1.0,
        step_cost: float = 0.01,
        guarded_push: bool = False,
        force_limit: float | None = None,
        safety_stop: bool = False,
        random: int | np.random.RandomState | None = None,
    ) -> None:
        """Set up the task; see the class docstring. `hole_yaw_range_deg` > 0 turns the holes by a random
        yaw in [-hole_yaw_range_deg, hole_yaw_range_deg] each episode, so the right angle is no longer 0.
        `guarded_push` gives the six actions of GUARDED_ACTION_NAMES; `force_limit` (N, > 0) marks a push
        that ends above it without inserting as a `violation` (not priced in the reward), and
        `safety_stop` ends the episode on one (a real arm's safety stop)."""
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        if not 0 <= start_angle_range_deg <= ANGLE_LIMIT_DEG:
            raise ValueError(
                f"start_angle_range_deg must be in [0, {ANGLE_LIMIT_DEG}], got {start_angle_range_deg}"
            )
        if not 0 <= hole_yaw_range_deg <= 45:
            raise ValueError(f"hole_yaw_range_deg must be in [0, 45], got {hole_yaw_range_deg}")
        if not 0 < success_depth < PRESS_DEPTH:
            raise ValueError(f"success_depth must be in (0, {PRESS_DEPTH}) m, got {success_depth}")
        self.force_limit = check_force_limit(force_limit)
        if safety_stop and self.force_limit is None:
            raise ValueError("safety_stop needs a force_limit (N): the stop is a push above it")
        self.guarded_push = bool(guarded_push)
        self.safety_stop = bool(safety_stop)
        self.action_names = GUARDED_ACTION_NAMES if self.guarded_push else ACTION_NAMES
        self.max_steps = int(max_steps)
        self.start_angle_range_deg = float(start_angle_range_deg)
        self.hole_yaw_range_deg = float(hole_yaw_range_deg)
        self.extended_observation = bool(extended_observation)
        self.success_depth = float(success_depth)
        self.success_reward = float(success_reward)
        self.step_cost = float(step_cost)
        self.hole = 0
        self.angle_deg = 0.0
        self.hole_yaw = 0.0
        self.steps = 0
        self.success = False
        self.diverged = False  # this episode's last step diverged (a failure; the episode is over)
        self.divergence = ""  # what diverged, as in the warning
        self.divergences = 0  # divergences since this task was built
        self.pushed = False  # the last step pushed (every step does, unless guarded_push)
        self.violation = False  # the last step pushed above force_limit without inserting
        self.force = 0.0
        self.torque = 0.0
        self.depth = 0.0
        self._tare = np.zeros(6)
        self._wrench = np.zeros(6)
        super().__init__(random=random)

    def seed(self, seed: int | None) -> None:
        """Reseed the start-state generator (start hole, start angle, hole yaw); None draws fresh entropy."""
        self._random = np.random.RandomState(seed)

    @property
    def terminated(self) -> bool:
        """True when the episode ended before its budget: the peg went in (`success`), the physics
        diverged (`diverged`, a failure), or a push exceeded the force limit with `safety_stop` on."""
        return self.success or self.diverged or (self.safety_stop and self.violation)

    @property
    def num_actions(self) -> int:
        """5 (ACTION_NAMES), or 6 with `guarded_push` (GUARDED_ACTION_NAMES)."""
        return len(self.action_names)

    @property
    def truncated(self) -> bool:
        """True when the step budget ran out without success or divergence."""
        return self.steps >= self.max_steps and not self.terminated

    @property
    def episode_over(self) -> bool:
        """True after the inserting, a diverged or the last step: the wrappers then refuse to step until a
        reset (the dm_control Environment would silently reset instead)."""
        return self.terminated or self.steps >= self.max_steps

    def action_spec(self, physics: Physics) -> specs.DiscreteArray:
        """One of the actions of ACTION_NAMES (GUARDED_ACTION_NAMES with `guarded_push`), as an integer."""
        return specs.DiscreteArray(num_values=self.num_actions, dtype=np.int64, name="action")

    def initialize_episode(self, physics: Physics) -> None:
        """Start at rest, hovering over a random hole at a random even angle (and random hole yaw)."""
        hole = int(self.random.randint(len(HOLE_NAMES)))
        half_steps = int(self.start_angle_range_deg // ROTATION_STEP_DEG)
        angle_deg = ROTATION_STEP_DEG * int(self.random.randint(-half_steps, half_steps + 1))
        yaw = (
            self.random.uniform(-self.hole_yaw_range_deg, self.hole_yaw_range_deg)
            if self.hole_yaw_range_deg > 0
            else 0.0
        )
        self.place(physics, hole, angle_deg, hole_yaw_deg=yaw)
        # base.Task.initialize_episode only calls after_step (for reward colours), which here would count a
        # step; call the base after_step for the colours instead.
        base.Task.after_step(self, physics)

    def place(self, physics: Physics, hole: int, angle_deg: float, hole_yaw_deg: float = 0.0) -> None:
        """Put the wrist at rest, hovering over `hole` at the commanded `angle_deg`, with the holes turned by
        `hole_yaw_deg`; tare the wrist sensor and start the step count afresh. Used by initialize_episode, and
        by tests or scripted starts that need a given configuration."""
        if hole not in range(len(HOLE_NAMES)):
            raise ValueError(f"hole must be 0 (square), 1 (circle) or 2 (triangle), got {hole!r}")
        self.hole = int(hole)
        self.angle_deg = float(np.clip(angle_deg, -ANGLE_LIMIT_DEG, ANGLE_LIMIT_DEG))
        self.hole_yaw = math.radians(hole_yaw_deg)
        physics.set_hole_yaw(self.hole_yaw)
        physics.set_wrist_pose(physics.hole_x(self.hole), HOVER_HEIGHT, math.radians(self.angle_deg))
        physics.forward()
        # Tare in free air: with gravity compensation the flange still carries the peg's weight.
        self._tare = physics.wrist_wrench()
        self._wrench = np.zeros(6)
        self.steps = 0
        self.success = False
        self.diverged = False
        self.divergence = ""
        self.pushed = self.violation = False
        self._read(physics)

    def before_step(self, action: int | np.integer | np.ndarray, physics: Physics) -> None:
        """Run the whole motion of `action` (lift, move or rotate, guarded push, settle with filtered F/T);
        a divergence on the way makes this step a failure (see the class docstring)."""
        action = check_action(action, self.num_actions)
        last = (self.hole, self.angle_deg, self._wrench)
        self.pushed = not self.guarded_push or action == len(ACTION_NAMES)
        self.violation = False
        try:
            self._motion(action, physics)
            bad = physics.nonfinite_state() + ([] if np.isfinite(self._wrench).all() else ["wrist wrench"])
            if bad:
                raise control.PhysicsError(f"non-finite {', '.join(bad)}")
        except control.PhysicsError as error:
            self._diverge(action, physics, str(error), last)

    def _diverge(self, action: int, physics: Physics, what: str, last: tuple[int, float, np.ndarray]) -> None:
        """Mark this step as diverged, warn, keep the last valid observation, and put the physics at rest."""
        self.diverged = True
        self.divergences += 1
        self.divergence = what.strip()
        self.hole, self.angle_deg, self._wrench = last
        warnings.warn(
            f"peg insertion: physics diverged at step {self.steps + 1} of the episode "
            f"({self.action_names[action]}; divergence {self.divergences} of this env): {self.divergence}. "
            "The episode ends as a failure.",
            PhysicsDivergenceWarning,
            stacklevel=2,
        )
        physics.reset()  # mj_resetData (also clears MuJoCo's warning counters) + forward
        physics.set_hole_yaw(self.hole_yaw)
        physics.set_wrist_pose(physics.hole_x(self.hole), HOVER_HEIGHT, math.radians(self.angle_deg))
        physics.forward()

    def _motion(self, action: int, physics: Physics) -> None:
        """The motion itself; raises dm_control's PhysicsError when MuJoCo flags a bad state. With
        `guarded_push` the five first actions stop after step 2 (no push) and the sixth does steps 1 and 3."""
        if action == 0:
            self.angle_deg = min(self.angle_deg + ROTATION_STEP_DEG, ANGLE_LIMIT_DEG)
        elif action == 1:
            self.angle_deg = max(self.angle_deg - ROTATION_STEP_DEG, -ANGLE_LIMIT_DEG)
        elif action < len(ACTION_NAMES):
            self.hole = action - 2
        dt = physics.timestep()
        # 1. Lift: release the press (target := where the peg is), then raise the target to the hover height.
        z = physics.peg_height()
        physics.set_push_target(min(z, HOVER_HEIGHT))
        physics.set_push_velocity(LIFT_SPEED)
        physics.step(max(0, math.ceil((HOVER_HEIGHT - z) / (LIFT_SPEED * dt))) + LIFT_SETTLE_STEPS)
        physics.set_push_velocity(0.0)
        if action < len(ACTION_NAMES):
            # 2. Move to the hole or rotate, holding the height.
            physics.set_wrist_targets(physics.hole_x(self.hole), math.radians(self.angle_deg))
            physics.step(ROTATE_STEPS if action < 2 else MOVE_STEPS)
        if self.pushed:
            # 3. The guarded push: the target ramps down at PUSH_SPEED to PRESS_DEPTH below the surface, where
            # the z actuator's actrange stops it; a blocked peg then reads the spring force kp * (how far it
            # is short)
            physics.set_push_velocity(-PUSH_SPEED)
            physics.step(math.ceil((physics.push_target() + PRESS_DEPTH) / (PUSH_SPEED * dt)))
            physics.set_push_velocity(0.0)
        # 4. Settle, filtering the wrist wrench, and one last substep (the environment itself steps none, so
        # that the whole motion is inside this method's divergence check).
        wrench = np.zeros(6)
        with physics.check_invalid_state():
            model, data = physics.model.ptr, physics.data.ptr
            for i in range(SETTLE_STEPS):
                mj.mj_step(model, data)
                if i >= SETTLE_STEPS - FORCE_FILTER_STEPS:
                    wrench += physics.wrist_wrench()
            mj.mj_step(model, data)
        self._wrench = wrench / FORCE_FILTER_STEPS - self._tare

    def after_step(self, physics: Physics) -> None:
        """Read the settled observation and decide success (never after a divergence: the readings then stay
        those of the last valid step)."""
        self.steps += 1
        if self.diverged:
            self.success = False
        else:
            self._read(physics)
            self.success = self.depth >= self.success_depth
            limit = self.force_limit
            self.violation = limit is not None and self.pushed and not self.success and self.force > limit
        super().after_step(physics)

    def _read(self, physics: Physics) -> None:
        """Tared axial force (N, positive when the plate pushes the peg up), torque about the axis (N m)."""
        self.force = float(-self._wrench[2])
        self.torque = float(self._wrench[5])
        self.depth = physics.peg_depth()

    def get_observation(self, physics: Physics) -> collections.OrderedDict:
        """The paper's state: force (N), hole index, commanded angle (deg); optionally torque (N m) and
        insertion depth (mm)."""
        obs = collections.OrderedDict()
        obs["force"] = np.array([self.force])
        obs["hole"] = np.array([float(self.hole)])
        obs["angle"] = np.array([self.angle_deg])
        if self.extended_observation:
            obs["torque"] = np.array([self.torque])
            obs["depth"] = np.array([self.depth * 1000.0])
        return obs

    def get_reward(self, physics: Physics) -> float:
        """`success_reward` on the step that inserts the peg, minus `step_cost` on every step (a diverged
        step included: it is a failure, never a success)."""
        return (self.success_reward if self.success else 0.0) - self.step_cost

    def get_termination(self, physics: Physics) -> float | None:
        """Discount 0 on success or divergence (terminated), 1 when the budget runs out (truncated, dm_env
        style)."""
        if self.terminated:
            return 0.0
        if self.steps >= self.max_steps:
            return 1.0
        return None


def check_action(action: int | np.integer | np.ndarray, num_actions: int = len(ACTION_NAMES)) -> int:
    """Return `action` as an int in [0, num_actions) (5, or 6 with a guarded push), or raise a ValueError
    that says what was wrong."""
    names = GUARDED_ACTION_NAMES[:num_actions]
    arr = np.asarray(action)
    if arr.size != 1 or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(
            f"peg insertion expects one integer action in 0..{num_actions - 1} "
            f"({', '.join(names)}), got {action!r}"
        )
    value = int(arr.reshape(()))
    if not 0 <= value < num_actions:
        raise ValueError(f"peg insertion action must be in 0..{num_actions - 1}, got {value}")
    return value


def check_force_limit(limit: float | None) -> float | None:
    """`limit` as a float (N), None for none; a ValueError unless it is a finite number > 0."""
    if limit is None:
        return None
    if isinstance(limit, bool) or not isinstance(limit, (int, float, np.integer, np.floating)):
        raise ValueError(f"force_limit must be a number of newtons > 0 or None, got {limit!r}")
    if not (math.isfinite(limit) and limit > 0):
        raise ValueError(f"force_limit must be a finite number of newtons > 0, got {limit}")
    return float(limit)


def flat_observation(observation: collections.OrderedDict) -> np.ndarray:
    """Concatenate an observation dict in its order: force, hole, angle[, torque, depth]."""
    return np.concatenate([np.asarray(v, dtype=np.float64).reshape(-1) for v in observation.values()])


class Environment(control.Environment):
    """dm_control's Environment that refuses a bad action with a clear error at every step, also at a step
    that resets (dm_control's first step, and the step after the last, reset and ignore the action)."""

    def step(self, action):
        check_action(action, self.task.num_actions)
        return super().step(action)


def load(
    max_steps: int = 30,
    start_angle_range_deg: float = 20.0,
    hole_yaw_range_deg: float = 0.0,
    extended_observation: bool = False,
    success_depth: float = _DEFAULT_SUCCESS_DEPTH,
    success_reward: float = 1.0,
    step_cost: float = 0.01,
    guarded_push: bool = False,
    force_limit: float | None = None,
    safety_stop: bool = False,
    clearance: float = 0.0005,
    chamfer: float = 0.0015,
    random: int | np.random.RandomState | None = None,
    environment_kwargs: dict | None = None,
) -> control.Environment:
    """Return the peg-insertion task as a dm_control Environment (one step = one whole motion).

    The task arguments are those of :class:`PegInsertion`; `clearance` and `chamfer` (m) shape the holes
    (:func:`get_model_and_assets`); `random` seeds the start states. The Environment steps no physics of its
    own (n_sub_steps=0): the task's motion runs every substep, inside its divergence check. An
    `environment_kwargs` n_sub_steps > 0 adds substeps after the motion, outside that check.
    """
    if check_force_limit(force_limit) is None and safety_stop:
        raise ValueError("safety_stop needs a force_limit (N): the stop is a push above it")
    if chamfer >= success_depth:
        raise ValueError(
            f"chamfer ({chamfer} m) must be below success_depth ({success_depth} m), or a peg "
            "that only sinks into the chamfer would count as inserted"
        )
    physics = Physics.from_xml_string(*get_model_and_assets(clearance=clearance, chamfer=chamfer))
    task = PegInsertion(
        max_steps=max_steps,
        start_angle_range_deg=start_angle_range_deg,
        hole_yaw_range_deg=hole_yaw_range_deg,
        extended_observation=extended_observation,
        success_depth=success_depth,
        success_reward=success_reward,
        step_cost=step_cost,
        guarded_push=guarded_push,
        force_limit=force_limit,
        safety_stop=safety_stop,
        random=random,
    )
    # n_sub_steps=0: the task's before_step runs the whole motion (mj_step of 0 steps is a no-op).
    kwargs = {"n_sub_steps": 0, "legacy_step": False, **(environment_kwargs or {})}
    return Environment(physics, task, **kwargs)
