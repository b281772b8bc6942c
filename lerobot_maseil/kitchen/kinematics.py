"""End-effector features of a kitchen state, by MuJoCo forward kinematics of the observed joints (no labels).

Why: a policy on joint angles alone has to learn "where is the hand relative to the microwave handle" as a
function of 9 arm joints and the object joints, separately for every arm configuration a subtask starts
from; a new task order starts a subtask from a configuration the training orders never reached. The same
skill in end-effector space relative to the objects is one small function: reach the handle site, close,
pull. Measured outside the project (issue 14): an MLP told the true subtask and trained on 229 scripted
orders goes from 1.9 / 3.0 / 2.0 on held-out MBLS / MKSH / MKTL (joint + object state) to 3.6-4.0 with
these features added.

Per 30-dim state (robot qpos 9 + object qpos 21, the model's whole qpos):

    ee_pos              (3,)      `end_effector` site position (world frame, m)
    ee_rot              (6,)      its rotation's first two columns (a continuous orientation code)
    to_<site>           (10 x 3,) vector from the end effector to each object's handle site (world frame)

39 entries, appended to observation.state by `state_features="kinematic"` (dataset and env alike).
"""

from __future__ import annotations

import os
from functools import lru_cache

import numpy as np

from lerobot_maseil.kitchen.tasks import ROBOT_QPOS_DIM, STATE_DIM

STATE_FEATURES = ("joints", "kinematic")
END_EFFECTOR_SITE = "end_effector"
HANDLE_SITES = (
    "knob1_site",
    "knob2_site",
    "knob3_site",
    "knob4_site",
    "light_site",
    "slide_site",
    "hinge_site1",
    "hinge_site2",
    "microhandle_site",
    "kettle_site",
)
KINEMATIC_NAMES = (
    [f"ee_pos.{a}" for a in "xyz"]
    + [f"ee_rot.{c}{a}" for c in "xy" for a in "xyz"]
    + [f"to_{site.removesuffix('_site')}.{a}" for site in HANDLE_SITES for a in "xyz"]
)
KINEMATIC_DIM = len(KINEMATIC_NAMES)  # 39


@lru_cache(maxsize=1)
def _kitchen_model():
    """FrankaKitchen-v1's MuJoCo model (its qpos is exactly the 30-dim kitchen state), one scratch MjData for the
    kinematics (allocating one costs ~0.6 ms, twice the kinematics itself, and the env computes these features
    every step; calls in one process run one after another), and the site ids."""
    import gymnasium_robotics
    import mujoco

    path = os.path.join(
        os.path.dirname(gymnasium_robotics.__file__), "envs", "assets", "kitchen_franka", "kitchen_assets"
    )
    model = mujoco.MjModel.from_xml_path(os.path.join(path, "kitchen_env_model.xml"))
    if model.nq != STATE_DIM:
        raise RuntimeError(f"kitchen model: expected {STATE_DIM} qpos entries, got {model.nq} (gymnasium-robotics?)")
    site = lambda name: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name)  # noqa: E731
    return model, mujoco.MjData(model), site(END_EFFECTOR_SITE), np.array([site(name) for name in HANDLE_SITES])


def kinematic_features(states: np.ndarray) -> np.ndarray:
    """(..., 30) kitchen states -> (..., 39) end-effector features (see the module docstring), float32."""
    import mujoco

    states = np.asarray(states, dtype=np.float64)
    if states.shape[-1] != STATE_DIM:
        raise ValueError(f"states: expected last dimension {STATE_DIM} (robot 9 + objects 21), got {states.shape}")
    model, data, ee, handles = _kitchen_model()
    flat = states.reshape(-1, STATE_DIM)
    out = np.empty((len(flat), KINEMATIC_DIM), dtype=np.float32)
    for i, qpos in enumerate(flat):  # one kinematics pass per state (~10 us): MuJoCo has no batched call
        data.qpos[:] = qpos
        mujoco.mj_kinematics(model, data)
        ee_pos = data.site_xpos[ee]
        ee_rot = data.site_xmat[ee].reshape(3, 3)
        out[i, :3] = ee_pos
        out[i, 3:9] = ee_rot[:, :2].T.reshape(-1)
        out[i, 9:] = (data.site_xpos[handles] - ee_pos).reshape(-1)
    return out.reshape(*states.shape[:-1], KINEMATIC_DIM)


def state_feature_names(state_features: str, joint_names: list[str]) -> list[str]:
    """Names of observation.state's entries for a `state_features` choice."""
    check_state_features(state_features)
    return list(joint_names) + (list(KINEMATIC_NAMES) if state_features == "kinematic" else [])


def state_dim(state_features: str) -> int:
    """Size of observation.state for a `state_features` choice."""
    check_state_features(state_features)
    return ROBOT_QPOS_DIM + (KINEMATIC_DIM if state_features == "kinematic" else 0)


def observation_state(states: np.ndarray, state_features: str) -> np.ndarray:
    """observation.state of (..., 30) kitchen states: the robot joints, plus the kinematic features."""
    check_state_features(state_features)
    robot = np.asarray(states, dtype=np.float32)[..., :ROBOT_QPOS_DIM]
    if state_features == "joints":
        return robot
    return np.concatenate([robot, kinematic_features(states)], axis=-1)


def check_state_features(state_features: str) -> None:
    if state_features not in STATE_FEATURES:
        raise ValueError(f"state_features: expected one of {STATE_FEATURES}, got {state_features!r}")
