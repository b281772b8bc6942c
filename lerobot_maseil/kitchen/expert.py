"""Scripted expert for gymnasium-robotics FrankaKitchen-v1: the self-contained demo source for MASEIL.

Design (why it looks like this):
- v1 actions are joint-velocity commands that the env turns into position-servo targets
  `ctrl = q_obs + 2 * a * dt` (dt = 0.08 s). The servos have no gravity compensation and the arm joints are
  heavily damped, so the servo force is ~ damping * qdot + gravity. We invert that: for a desired joint velocity
  we choose the servo offset (damping * qdot_des + qfrc_bias) / kp, which makes the arm track velocities and
  hold still under gravity.
- The desired joint velocity comes from Cartesian control of a tool point between the fingertips (position and
  hand orientation), solved by damped least squares on the MuJoCo Jacobian with a null-space pull to a posture.
- Each subtask is a short list of phases (joint-space transit, approach, contact, push/pull/twist along the
  object's joint, release, retreat). Targets are read live from the MuJoCo model (object bodies, sites, joint
  anchors and axes), so a push that slips is corrected by feedback on the object's actual joint value.
- Transits between subtasks go in joint space to a configuration solved once (from the initial pose) for the
  subtask's approach point: the redundant arm then reaches every object in the same configuration whatever
  came before, which Cartesian transits did not (the wrist drifted onto joint limits).
- Contact strategies, each chosen after measuring what failed (see the phase builders): knobs are held
  between the pads and twisted with the wrist; microwave and hinge doors are grasped on their round bar and
  pulled round the hinge (the bar turns in the grip, so the hand keeps its yaw); the kettle is grasped by its
  top handle, lifted, carried and set down; light switch and slide cabinet are pushed with closed fingers.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from itertools import permutations

import mujoco
import numpy as np

from lerobot_maseil.kitchen.tasks import (
    STATE_DIM,
    SUBTASK_GOALS,
    SUBTASK_STATE_INDICES,
    SUBTASKS,
    KitchenEpisode,
    OrderedProgress,
    subtask_completed,
    validate_task_order,
)

ENV_ID = "FrankaKitchen-v1"
ARM_DOF = 7
ROBOT_DOF = 9
ACTION_SCALE = 2.0  # env: velocity = action * act_rng (2.0)
TIP_OFFSET = 0.045  # m, tool point ahead of the `end_effector` site along the approach axis (fingertip pads)

# Cartesian controller gains and limits.
POS_GAIN = 8.0  # 1/s
MAX_LIN_SPEED = 0.6  # m/s
INTEGRAL_GAIN = 20.0  # 1/s^2
INTEGRAL_LIMIT = 0.01  # m s, anti-windup
ROT_GAIN = 5.0  # 1/s
MAX_ANG_SPEED = 2.0  # rad/s
DLS_DAMPING = 0.02  # damped least-squares regulariser (m)
NULLSPACE_GAIN = 2.0  # 1/s pull toward the nominal posture
MAX_JOINT_SPEED = 1.5  # rad/s cap on the Cartesian controller's joint velocities
NOMINAL_JOINT2 = -1.45  # rad, null-space posture of joint 2 (the env's initial pose has it on its limit)
LIMIT_ZONE = 0.3  # rad from a joint limit where the null-space posture starts pushing away from it
LIMIT_GAIN = 5.0  # 1/s
LIMIT_MARGIN = 0.03  # rad: a joint this close to its range end is not driven further

# Joint-space transits between subtasks.
TRANSIT_GAIN = 4.0  # 1/s
TRANSIT_SPEED = 1.2  # rad/s per joint (the big joints manage ~0.7 against their damping anyway)
TRANSIT_TOL = 0.15  # rad: hand over to the Cartesian approach once every joint is this close
IK_ITERS = 150
IK_STEP = 0.1  # s of joint velocity per IK iteration

GRIP_OPEN, GRIP_CLOSE, GRIP_HOLD = 1.0, -1.0, 0.0

# Phase tolerances: a via point is left early (blending), a contact point must be reached precisely.
VIA_TOL = 0.04
CONTACT_TOL = 0.012
MAX_PHASE_STEPS = 80
# Tool point past the knob site along +y when holding its grip bar: the finger pads overlap the bar but stay
# clear of the dial plate behind it.
KNOB_PRESS_Y = 0.005
KNOB_TWIST_LEAD = 1.0  # rad the hand's roll target runs ahead of the knob angle
KETTLE_GRASP_DEPTH = 0.035  # m past the handle site along +y: the pads wrap the whole bar (shallower slips)
KETTLE_LIFT = 0.07  # m the kettle is raised before it is carried
KETTLE_CARRY_SPEED = 0.5  # m/s
FINGER_SETTLED_SPEED = 0.01  # m/s
KETTLE_RETREAT = 0.3  # m the hand backs out (-y) after setting the kettle down
MICROWAVE_TARGET = -0.6  # rad (goal -0.75, credited within 0.3)
HINGE_TARGET = 1.4  # rad (goal 1.45, credited within 0.3)
SLIDE_TARGET = 0.2  # m (goal 0.37, credited within 0.3)
DOOR_YAW_FOLLOW = 0.0  # fraction of the door's rotation the hand's yaw follows (the round bar turns in the grip)
DOOR_GRASP_DEPTH = 0.045  # m past the handle-bar site along +y, so the pads wrap the whole bar


def _rot_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix (3, 3) of `angle` about unit `axis` (Rodrigues)."""
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def _hand_frame(approach: Sequence[float], fingers: Sequence[float]) -> np.ndarray:
    """Site rotation (3, 3) whose z axis is the approach direction and y axis the finger-opening direction."""
    z = np.asarray(approach, float)
    z /= np.linalg.norm(z)
    y = np.asarray(fingers, float)
    y = y - z * (y @ z)
    y /= np.linalg.norm(y)
    return np.column_stack([np.cross(y, z), y, z])


HAND_FORWARD = _hand_frame((0, 1, 0), (1, 0, 0))  # approach +y, fingers open along x (vertical bars, knobs)
HAND_FORWARD_VERTICAL = _hand_frame((0, 1, 0), (0, 0, 1))  # fingers open along z (horizontal kettle handle)


@dataclass
class Phase:
    """One controller phase: where the tool point goes, how the hand is oriented, what the gripper does.

    `target(expert) -> (position (3,), rotation (3, 3))` is re-evaluated every step so object-relative targets
    follow the object. The phase ends when `done(expert)` is true (default: tool point within `tol`), or after
    `max_steps`.
    """

    name: str
    target: Callable[[ScriptedExpert], tuple[np.ndarray, np.ndarray]]
    gripper: float = GRIP_HOLD
    tol: float = VIA_TOL
    done: Callable[[ScriptedExpert], bool] | None = None
    max_steps: int = MAX_PHASE_STEPS
    min_steps: int = 0
    speed: float = MAX_LIN_SPEED
    latch: bool = False  # evaluate `target` once when the phase starts (targets relative to the tool itself)
    joint_target: np.ndarray | None = None  # (7,) joint-space move instead of Cartesian (transits)
    _cached: tuple | None = None

    def goal(self, expert: ScriptedExpert, first: bool) -> tuple[np.ndarray, np.ndarray]:
        if not self.latch:
            return self.target(expert)
        if first or self._cached is None:
            self._cached = self.target(expert)
        return self._cached


class ScriptedExpert:
    """Phase-machine expert over a task order; call `act(obs)` each step, stop when `done`.

    `env_unwrapped` is the unwrapped KitchenEnv (for its MuJoCo model/data). `obs` is the v1 dict observation;
    its `observation[0:9]` is the noisy joint reading the env adds the action to, which we cancel exactly.
    """

    def __init__(self, env_unwrapped, task_order: Sequence[str], action_noise: float = 0.0, rng=None):
        if action_noise < 0:
            raise ValueError(f"action_noise: expected >= 0, got {action_noise}")
        self.task_order = validate_task_order(task_order)
        self.env = env_unwrapped
        self.model = env_unwrapped.model
        self.data = env_unwrapped.data
        self.dt = float(env_unwrapped.robot_env.dt)
        self.action_noise = float(action_noise)
        self.rng = rng if rng is not None else np.random.default_rng()
        m = self.model
        self._hand_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "panda0_link7")
        self._ee_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "end_effector")
        self._kp = m.actuator_gainprm[:ROBOT_DOF, 0].copy()  # (9,)
        self._damping = m.dof_damping[:ROBOT_DOF].copy()  # (9,)
        self._q_lo, self._q_hi = m.jnt_range[:ARM_DOF, 0].copy(), m.jnt_range[:ARM_DOF, 1].copy()  # (7,) each
        # Null-space posture: the env's initial arm pose, but with joint 2 off its lower limit (the initial pose
        # sits on it, which leaves 6 joints for a 6-D task and stalls low reaches).
        self._q_nominal = np.asarray(env_unwrapped.robot_env.init_qpos[:ARM_DOF], float).copy()
        self._q_nominal[1] = NOMINAL_JOINT2
        self._err_int = np.zeros(3)
        self._phases: list[tuple[str, Phase]] = []
        for name in self.task_order:
            phases = _subtask_phases(self, name)
            q_pre = self.solve_ik(*phases[0].target(self))
            transit = Phase("transit", phases[0].target, phases[0].gripper, joint_target=q_pre, max_steps=60)
            self._phases += [(name, p) for p in [transit, *phases]]
        self._phase_idx = 0
        self._phase_steps = 0
        self._err_int = np.zeros(3)
        self.step_count = 0
        self.subtask_done_steps: dict[str, int] = {}

    # ------------------------------------------------------------------ model queries
    def site(self, name: str) -> np.ndarray:
        return self.data.site(name).xpos.copy()

    def body_pos(self, name: str) -> np.ndarray:
        return self.data.body(name).xpos.copy()

    def body_mat(self, name: str) -> np.ndarray:
        return self.data.body(name).xmat.reshape(3, 3).copy()

    def joint(self, name: str):
        return self.data.joint(name)

    def qpos(self, idx: int) -> float:
        return float(self.data.qpos[idx])

    def state(self) -> np.ndarray:
        """The 30-dim D4RL state (robot qpos 9 + object qpos 21), noise-free, shape (30,)."""
        return self.data.qpos[:STATE_DIM].copy()

    def tool(self) -> tuple[np.ndarray, np.ndarray]:
        """Tool point (3,) between the fingertip pads and the hand rotation (3, 3)."""
        rot = self.data.site_xmat[self._ee_site].reshape(3, 3)
        return self.data.site_xpos[self._ee_site] + TIP_OFFSET * rot[:, 2], rot.copy()

    def finger_gap(self) -> float:
        return float(self.data.qpos[7] + self.data.qpos[8])

    def solve_ik(self, pos: np.ndarray, rot: np.ndarray, iters: int = IK_ITERS) -> np.ndarray:
        """Arm joints (7,) placing the tool at `pos` with hand rotation `rot`, solved from the env's initial pose.

        Transits move in joint space to this configuration, so every subtask is approached in the same arm
        configuration whatever came before (Cartesian transits let the redundant arm drift onto joint limits:
        after the kettle it could no longer reach the microwave).
        """
        scratch = mujoco.MjData(self.model)
        scratch.qpos[:] = self.data.qpos
        scratch.qpos[:ARM_DOF] = self.env.robot_env.init_qpos[:ARM_DOF]
        saved = self.data
        self.data = scratch  # reuse the controller's kinematics on the scratch copy
        try:
            for _ in range(iters):
                mujoco.mj_fwdPosition(self.model, scratch)
                qdot = self.joint_velocity(pos, rot, MAX_LIN_SPEED, integrate=False)
                scratch.qpos[:ARM_DOF] = np.clip(scratch.qpos[:ARM_DOF] + qdot * IK_STEP, self._q_lo, self._q_hi)
            return scratch.qpos[:ARM_DOF].copy()
        finally:
            self.data = saved

    # ------------------------------------------------------------------ control
    @property
    def done(self) -> bool:
        return self._phase_idx >= len(self._phases)

    @property
    def phase_name(self) -> str:
        return "done" if self.done else f"{self._phases[self._phase_idx][0]}:{self._phases[self._phase_idx][1].name}"

    def _advance(self) -> None:
        """Move past every finished phase (a phase may already be satisfied when it starts)."""
        while not self.done:
            subtask, phase = self._phases[self._phase_idx]
            pos, _ = phase.goal(self, self._phase_steps == 0)
            tool, _ = self.tool()
            if phase.joint_target is not None:
                finished = np.abs(phase.joint_target - self.data.qpos[:ARM_DOF]).max() < TRANSIT_TOL
            elif phase.done is not None:
                finished = phase.done(self)
            else:
                finished = np.linalg.norm(tool - pos) < phase.tol
            finished = (finished and self._phase_steps >= phase.min_steps) or self._phase_steps >= phase.max_steps
            if not finished:
                return
            if subtask_completed(self.state(), subtask) and subtask not in self.subtask_done_steps:
                self.subtask_done_steps[subtask] = self.step_count
            self._phase_idx += 1
            self._phase_steps = 0
            self._err_int[:] = 0.0

    def joint_velocity(
        self, pos_des: np.ndarray, rot_des: np.ndarray, speed: float, integrate: bool = True
    ) -> np.ndarray:
        """Arm joint velocity (7,) that moves the tool point toward `pos_des` and the hand toward `rot_des`."""
        tool, rot = self.tool()
        err = pos_des - tool  # (3,)
        # Integral term: servo-model mismatch leaves ~1 cm of steady error at far reaches without it.
        if integrate:
            self._err_int = np.clip(self._err_int + err * self.dt, -INTEGRAL_LIMIT, INTEGRAL_LIMIT)
        v = POS_GAIN * err + (INTEGRAL_GAIN * self._err_int if integrate else 0.0)
        n = np.linalg.norm(v)
        if n > speed:
            v *= speed / n
        rot_err = 0.5 * np.cross(rot, rot_des, axis=0).sum(axis=1)  # (3,) small-angle orientation error
        w = ROT_GAIN * rot_err
        n = np.linalg.norm(w)
        if n > MAX_ANG_SPEED:
            w *= MAX_ANG_SPEED / n
        jacp = np.zeros((3, self.model.nv))
        jacr = np.zeros((3, self.model.nv))
        mujoco.mj_jac(self.model, self.data, jacp, jacr, tool, self._hand_body)
        jac = np.vstack([jacp[:, :ARM_DOF], jacr[:, :ARM_DOF]])  # (6, 7)
        twist = np.concatenate([v, w])  # (6,)
        q = self.data.qpos[:ARM_DOF]
        posture = NULLSPACE_GAIN * (self._q_nominal - q)  # (7,)
        # Repel from joint limits inside LIMIT_ZONE (the wrist otherwise drifts onto them between subtasks).
        posture += LIMIT_GAIN * (
            np.maximum(0.0, self._q_lo + LIMIT_ZONE - q) - np.maximum(0.0, q - self._q_hi + LIMIT_ZONE)
        )
        # Joints at a limit and driven into it are frozen and the task is re-solved with the others (the
        # initial posture has joint 2 at its lower limit, so without this the hand stalls reaching low/far).
        free = np.ones(ARM_DOF, bool)
        for _ in range(3):
            qdot = np.zeros(ARM_DOF)
            jf = jac[:, free]  # (6, k)
            j_pinv = jf.T @ np.linalg.inv(jf @ jf.T + DLS_DAMPING**2 * np.eye(6))  # (k, 6)
            null = np.eye(int(free.sum())) - j_pinv @ jf
            qdot[free] = j_pinv @ twist + null @ posture[free]
            blocked = ((q < self._q_lo + LIMIT_MARGIN) & (qdot < 0)) | ((q > self._q_hi - LIMIT_MARGIN) & (qdot > 0))
            if not (blocked & free).any():
                break
            free &= ~blocked
        m = np.abs(qdot).max()
        if m > MAX_JOINT_SPEED:
            qdot *= MAX_JOINT_SPEED / m
        return qdot

    def _action_from_qdot(self, obs_q: np.ndarray, qdot: np.ndarray, gripper: float) -> np.ndarray:
        """Env action (9,) whose servo target gives joint velocity `qdot` (7,) under gravity.

        The env sets ctrl = obs_q + ACTION_SCALE * a * dt; we want ctrl = q + (damping * qdot + bias) / kp.
        """
        q = self.data.qpos[:ROBOT_DOF]
        offset = np.zeros(ROBOT_DOF)
        offset[:ARM_DOF] = (self._damping[:ARM_DOF] * qdot + self.data.qfrc_bias[:ARM_DOF]) / self._kp[:ARM_DOF]
        action = (q + offset - obs_q) / (ACTION_SCALE * self.dt)
        action[ARM_DOF:] = gripper
        return action

    def act(self, obs) -> np.ndarray:
        """Action (9,) in [-1, 1] for the current observation (dict or flat 59-dim v1 observation)."""
        flat = obs["observation"] if isinstance(obs, dict) else np.asarray(obs)
        if flat.shape[-1] < ROBOT_DOF:
            raise ValueError(f"obs: expected the v1 observation (59,), got shape {flat.shape}")
        self._advance()
        obs_q = np.asarray(flat[:ROBOT_DOF], float)
        if self.done:
            qdot = self.joint_velocity(*self.tool(), speed=MAX_LIN_SPEED) * 0.0
            action = self._action_from_qdot(obs_q, qdot, GRIP_HOLD)
        else:
            _, phase = self._phases[self._phase_idx]
            if phase.joint_target is not None:
                qdot = np.clip(
                    TRANSIT_GAIN * (phase.joint_target - self.data.qpos[:ARM_DOF]), -TRANSIT_SPEED, TRANSIT_SPEED
                )
            else:
                pos, rot = phase.goal(self, False)
                qdot = self.joint_velocity(pos, rot, phase.speed)
            action = self._action_from_qdot(obs_q, qdot, phase.gripper)
        # The action the expert means, before the exploration noise: the label of DART-style recordings.
        self.clean_action = np.clip(action, -1.0, 1.0).astype(np.float32)
        if self.action_noise > 0:
            action = action + self.rng.normal(0.0, self.action_noise, size=action.shape)
        self._phase_steps += 1
        self.step_count += 1
        return np.clip(action, -1.0, 1.0).astype(np.float32)


# ---------------------------------------------------------------------- subtask phase builders
def _fixed(pos, rot=HAND_FORWARD):
    pos = np.asarray(pos, float)
    return lambda e: (pos, rot)


def _rel_site(site: str, offset, rot=HAND_FORWARD):
    """Target at a site plus a world-frame offset (follows the object while it moves)."""
    offset = np.asarray(offset, float)
    return lambda e: (e.site(site) + offset, rot)


def _joint_lead(joint: str, body: str, local_point, lead: float, rot_fn=None):
    """Target = a point fixed on `body` (body-frame `local_point`) carried `lead` further along the body's joint.

    Hinge joints rotate the point about the joint axis by `lead` rad; slide joints shift it by `lead` m. The lead
    makes the tool push (or pull) the object along its joint, with feedback on the joint's actual value.
    """
    local_point = np.asarray(local_point, float)

    def target(e: ScriptedExpert):
        jnt = e.joint(joint)
        jid = jnt.id
        anchor, axis = e.data.xanchor[jid].copy(), e.data.xaxis[jid].copy()
        point = e.body_pos(body) + e.body_mat(body) @ local_point
        if e.model.jnt_type[jid] == mujoco.mjtJoint.mjJNT_HINGE:
            point = anchor + _rot_about(axis, lead) @ (point - anchor)
            angle = float(jnt.qpos[0]) + lead
            rot = rot_fn(angle) if rot_fn is not None else HAND_FORWARD
        else:
            point = point + lead * axis
            rot = HAND_FORWARD
        return point, rot

    return target


def _local(e: ScriptedExpert, body: str, world_point) -> np.ndarray:
    """Body-frame coordinates (3,) of a world point at the current (initial) configuration."""
    return e.body_mat(body).T @ (np.asarray(world_point, float) - e.body_pos(body))


def _fingers_settled(e: ScriptedExpert) -> bool:
    """The closing fingers have stopped: they are on the object (or shut)."""
    return abs(float(e.data.qvel[7] + e.data.qvel[8])) < FINGER_SETTLED_SPEED


def _joint_reached(idx: int, value: float, sign: float):
    """Done when qpos[idx] has passed `value` in direction `sign` (+1: increasing)."""
    return lambda e: sign * (e.qpos(idx) - value) >= 0


def _subtask_phases(e: ScriptedExpert, name: str) -> list[Phase]:
    if name not in SUBTASK_GOALS:
        raise ValueError(f"unknown subtask {name!r}; known: {list(SUBTASKS)}")
    return _BUILDERS[name](e)


def _knob_phases(e: ScriptedExpert, knob: str, site: str, qidx: int) -> list[Phase]:
    """Burner knob: close the fingers on the knob's grip bar and twist the hand about the knob axis.

    The grip is a vertical bar (28 mm wide, 96 mm tall, 36 mm deep) turning about -y, with a damping that needs
    ~1.5 N m to turn it in a second: pushing it with the fingertips slid over the bar's end. Held between the
    finger pads, the bar turns with the hand geometrically, and the wrist (joint 7, whose axis is the approach
    axis +y here) supplies the torque. The hand's roll target leads the knob angle by KNOB_TWIST_LEAD.
    """
    s = e.site(site)
    contact = s + np.array([0.0, KNOB_PRESS_Y, 0.0])  # tool point on the knob axis, pads over the bar
    goal = SUBTASK_GOALS[_name_of_qidx(qidx)][0]
    y_axis = np.array([0.0, 1.0, 0.0])

    def twist(e: ScriptedExpert):
        angle = -e.qpos(qidx) + KNOB_TWIST_LEAD  # knob angle about +y, plus lead
        return contact, _rot_about(y_axis, angle) @ HAND_FORWARD

    def untwisted(e: ScriptedExpert):
        return contact + np.array([0, -0.08, 0]), _rot_about(y_axis, -e.qpos(qidx)) @ HAND_FORWARD

    return [
        Phase("pre", _fixed(contact + np.array([0, -0.08, 0])), GRIP_OPEN, VIA_TOL),
        Phase("reach", _fixed(contact), GRIP_OPEN, CONTACT_TOL, speed=0.3),
        Phase("grasp", _fixed(contact), GRIP_CLOSE, done=lambda e: e.finger_gap() < 0.035, max_steps=6, min_steps=2),
        # Up to 60 steps: ~15 suffice, but an arm pressed by the open hinge door twists slower.
        Phase("twist", twist, GRIP_CLOSE, done=_joint_reached(qidx, goal + 0.03, -1), max_steps=60),
        Phase(
            "release",
            lambda e: (contact, e.tool()[1]),
            GRIP_OPEN,
            done=lambda e: e.finger_gap() > 0.06,
            max_steps=5,
            latch=True,
        ),
        Phase("retreat", untwisted, GRIP_OPEN, VIA_TOL, max_steps=15),
    ]


def _name_of_qidx(qidx: int) -> str:
    return next(n for n, idx in SUBTASK_STATE_INDICES.items() if idx[0] == qidx)


def _bottom_burner(e):
    return _knob_phases(e, "knob 2", "knob2_site", 11)


def _top_burner(e):
    return _knob_phases(e, "knob 4", "knob4_site", 15)


def _light_switch(e: ScriptedExpert) -> list[Phase]:
    """Light switch: the lever sticks out toward the robot; push its tip from the +x side toward -x."""
    s = e.site("light_site")
    contact = s + np.array([0.035, -0.01, 0.0])
    local = _local(e, "lightswitchroot", contact)
    goal = SUBTASK_GOALS["light switch"][0]
    return [
        Phase("pre", _fixed(contact + np.array([0, -0.08, 0])), GRIP_CLOSE, VIA_TOL),
        Phase("contact", _fixed(contact), GRIP_CLOSE, CONTACT_TOL, speed=0.3),
        Phase(
            "push",
            _joint_lead("light_switch", "lightswitchroot", local, -0.5),
            GRIP_CLOSE,
            done=_joint_reached(17, goal + 0.04, -1),
            max_steps=40,
            speed=0.4,
        ),
        Phase(
            "retreat",
            lambda e: (e.tool()[0] + np.array([0, -0.1, 0]), HAND_FORWARD),
            GRIP_CLOSE,
            VIA_TOL,
            max_steps=15,
            latch=True,
        ),
    ]


def _slide_cabinet(e: ScriptedExpert) -> list[Phase]:
    """Slide cabinet: closed fingertips on the -x side of the vertical handle bar, push along +x."""
    s = e.site("slide_site")
    contact = s + np.array([-0.035, -0.005, 0.0])
    local = _local(e, "slidelink", contact)
    return [
        Phase("pre", _fixed(contact + np.array([0, -0.08, 0])), GRIP_CLOSE, VIA_TOL),
        Phase("contact", _fixed(contact), GRIP_CLOSE, CONTACT_TOL, speed=0.3),
        Phase(
            "push",
            _joint_lead("slide_cabinet", "slidelink", local, 0.08),
            GRIP_CLOSE,
            done=_joint_reached(19, SLIDE_TARGET, 1),
            max_steps=40,
        ),
        Phase(
            "retreat",
            lambda e: (e.tool()[0] + np.array([0, -0.1, 0]), HAND_FORWARD),
            GRIP_CLOSE,
            VIA_TOL,
            max_steps=15,
            latch=True,
        ),
    ]


def _door_phases(
    e: ScriptedExpert, joint: str, body: str, site: str, qidx: int, goal: float, lead: float
) -> list[Phase]:
    """Hinge door with a vertical bar handle: grasp the bar and pull it round the hinge.

    The target rides on the handle `lead` rad ahead about the hinge. The hand keeps its yaw
    (DOOR_YAW_FOLLOW = 0): the round bar turns between the pads, and yawing with the door ran the wrist into
    its limits (hinge door stalled at 1.05-1.12 rad in 3 of 4 seeds, microwave at -0.47..-0.54).
    """
    s = e.site(site)
    grasp = s + np.array([0.0, DOOR_GRASP_DEPTH, 0.0])
    local = _local(e, body, grasp)
    sign = float(np.sign(goal))
    q0 = e.qpos(qidx)

    def rot_fn(angle):
        return _rot_about(np.array([0, 0, 1.0]), DOOR_YAW_FOLLOW * (angle - q0)) @ HAND_FORWARD

    return [
        Phase("pre", _fixed(grasp + np.array([0, -0.09, 0])), GRIP_OPEN, VIA_TOL),
        Phase("reach", _fixed(grasp), GRIP_OPEN, CONTACT_TOL, speed=0.35),
        Phase("grasp", _fixed(grasp), GRIP_CLOSE, done=lambda e: e.finger_gap() < 0.045, max_steps=6, min_steps=2),
        Phase(
            "pull",
            _joint_lead(joint, body, local, lead * sign, rot_fn),
            GRIP_CLOSE,
            done=_joint_reached(qidx, goal, sign),
            max_steps=60,
            speed=0.5,
        ),
        Phase(
            "release",
            lambda e: (e.tool()[0], e.tool()[1]),
            GRIP_OPEN,
            done=lambda e: e.finger_gap() > 0.06,
            max_steps=5,
            latch=True,
        ),
        Phase(
            "retreat",
            lambda e: (e.tool()[0] - 0.08 * e.tool()[1][:, 2], e.tool()[1]),
            GRIP_OPEN,
            VIA_TOL,
            max_steps=15,
            latch=True,
        ),
    ]


def _microwave(e):
    # Pulled to -0.6 (credited below -0.45): the door stalls near -0.48..-0.5 once the arm folds in front of it.
    return _door_phases(e, "microwave", "microdoorroot", "microhandle_site", 22, MICROWAVE_TARGET, 0.25)


def _hinge_cabinet(e):
    return _door_phases(e, "right_hinge_cabinet", "hingerightdoor", "hinge_site2", 21, HINGE_TARGET, 0.4)


def _kettle(e: ScriptedExpert) -> list[Phase]:
    """Kettle: grasp the horizontal top handle from the front (fingers above/below it), lift, carry, set down.

    Pushing it along the stove failed: it catches on the back burner's plate. The handle is a round bar
    (64 mm, along x) that can turn between the pads, so the kettle is lifted clear (KETTLE_LIFT) before it is
    carried, so that nothing drags it into a swing, and lowered onto the goal before release.
    """
    goal_pos = np.asarray(SUBTASK_GOALS["kettle"][:3])
    handle0 = e.site("kettle_site")
    grasp_off = np.array([0.0, KETTLE_GRASP_DEPTH, 0.0])
    place = goal_pos + (handle0 - e.body_pos("kettle")) + grasp_off
    rot = HAND_FORWARD_VERTICAL
    lift = np.array([0, 0, KETTLE_LIFT])
    return [
        Phase("pre", _rel_site("kettle_site", grasp_off + np.array([0, -0.1, 0.0]), rot), GRIP_OPEN, VIA_TOL),
        Phase("reach", _rel_site("kettle_site", grasp_off, rot), GRIP_OPEN, CONTACT_TOL, speed=0.35),
        Phase(
            "grasp",
            _rel_site("kettle_site", grasp_off, rot),
            GRIP_CLOSE,
            done=_fingers_settled,
            max_steps=8,
            min_steps=3,
        ),
        Phase("lift", _fixed(handle0 + grasp_off + lift, rot), GRIP_CLOSE, VIA_TOL),
        Phase("carry", _fixed(place + lift, rot), GRIP_CLOSE, VIA_TOL, speed=KETTLE_CARRY_SPEED),
        Phase("lower", _fixed(place + np.array([0, 0, 0.01]), rot), GRIP_CLOSE, 0.02, speed=0.3),
        Phase(
            "release",
            _fixed(place + np.array([0, 0, 0.01]), rot),
            GRIP_OPEN,
            done=lambda e: e.finger_gap() > 0.075,
            max_steps=5,
        ),
        # Back out well in front of the stove: a transit from the back burner sideways hits the microwave.
        Phase("retreat", _fixed(place + np.array([0, -KETTLE_RETREAT, 0.03]), rot), GRIP_OPEN, VIA_TOL),
    ]


_BUILDERS: dict[str, Callable[[ScriptedExpert], list[Phase]]] = {
    "microwave": _microwave,
    "kettle": _kettle,
    "bottom burner": _bottom_burner,
    "top burner": _top_burner,
    "light switch": _light_switch,
    "slide cabinet": _slide_cabinet,
    "hinge cabinet": _hinge_cabinet,
}


# ---------------------------------------------------------------------- task orders
def infeasible_reason(task_order: Sequence[str]) -> str | None:
    """Why the expert cannot do this order (None if it can), from measured failures (see the benchmark).

    The hinge door, once open, swings toward the robot to about x = -0.13, y = 0.40 at the cabinets' height,
    right in front of the slide cabinet's handle (x = -0.11): the hand cannot get to that handle any more.
    Every other subtask was measured to still work after the hinge door (knobs, light, microwave, kettle).
    """
    order = validate_task_order(task_order)
    if "hinge cabinet" in order and "slide cabinet" in order:
        if order.index("slide cabinet") > order.index("hinge cabinet"):
            return "slide cabinet after hinge cabinet: the open hinge door blocks the slide cabinet's handle"
    return None


def is_feasible(task_order: Sequence[str]) -> bool:
    return infeasible_reason(task_order) is None


def all_orders(length: int = 4) -> list[tuple[str, ...]]:
    """Every ordered selection of `length` distinct subtasks (840 for length 4)."""
    if not 1 <= length <= len(SUBTASKS):
        raise ValueError(f"length: expected 1..{len(SUBTASKS)}, got {length}")
    return list(permutations(SUBTASKS, length))


def feasible_orders(length: int = 4) -> list[tuple[str, ...]]:
    """Every order of `length` subtasks that the kitchen allows (720 of the 840 for length 4)."""
    return [o for o in all_orders(length) if is_feasible(o)]


def sample_feasible_orders(n: int, seed: int, length: int = 4) -> list[tuple[str, ...]]:
    """`n` distinct random feasible orders of `length` subtasks, reproducible from `seed`."""
    feasible = feasible_orders(length)
    if not 0 <= n <= len(feasible):
        raise ValueError(f"n: expected 0..{len(feasible)} (feasible orders of length {length}), got {n}")
    rng = np.random.default_rng(seed)
    return [feasible[i] for i in rng.choice(len(feasible), size=n, replace=False)]


# ---------------------------------------------------------------------- rollouts
def make_env(task_order: Sequence[str], max_steps: int):
    """FrankaKitchen-v1 with the order's tasks, no early termination (we score with OrderedProgress)."""
    import gymnasium as gym
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    return gym.make(
        ENV_ID, tasks_to_complete=list(task_order), terminate_on_tasks_completed=False, max_episode_steps=max_steps
    )


ACTION_LABELS = ("applied", "clean")


def rollout_expert(
    task_order: Sequence[str],
    seed: int = 0,
    action_noise: float = 0.0,
    max_steps: int = 500,
    env=None,
    stop_when_done: bool = True,
    action_label: str = "applied",
):
    """Roll the expert out once; returns (KitchenEpisode(source="scripted"), info).

    states[t] = model qpos[0:30] before actions[t]; actions[t] is what was applied (noise included, clipped)
    with action_label="applied", or what the expert meant before the noise with "clean" (DART, Laskey et al.
    2017: the noise pushes the robot off the nominal path and the label shows how the expert recovers, so a
    cloned policy learns to correct its own drift instead of copying the noise).
    info: success, score, completion_steps, length, phase (where the expert was when the episode ended).
    """
    order = validate_task_order(task_order)
    if max_steps < 2:
        raise ValueError(f"max_steps: expected >= 2, got {max_steps}")
    if action_label not in ACTION_LABELS:
        raise ValueError(f"action_label: expected one of {ACTION_LABELS}, got {action_label!r}")
    own_env = env is None
    if own_env:
        env = make_env(order, max_steps + 1)
    try:
        obs, _ = env.reset(seed=seed)
        u = env.unwrapped
        expert = ScriptedExpert(u, order, action_noise=action_noise, rng=np.random.default_rng(seed))
        progress = OrderedProgress(order)
        states, actions = [], []
        finished = False
        for _ in range(max_steps):
            states.append(u.data.qpos[:STATE_DIM].astype(np.float32))
            action = expert.act(obs)
            actions.append(expert.clean_action if action_label == "clean" else action)
            if finished:
                break  # the stored episode ends on the state that completed the order (plus its action)
            obs, *_ = env.step(action)
            progress.update(u.data.qpos[:STATE_DIM])
            if stop_when_done and progress.is_success:
                finished = True
            elif expert.done and not progress.is_success:
                break
        episode = KitchenEpisode(
            states=np.stack(states), actions=np.stack(actions), task_order=order, source="scripted"
        )
        info = {
            "success": progress.is_success,
            "score": progress.score,
            "completion_steps": list(progress.completion_steps),
            "length": len(states),
            "phase": expert.phase_name,
        }
        return episode, info
    finally:
        if own_env:
            env.close()
