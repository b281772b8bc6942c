"""Everything LeRobot must see when it discovers the plugin: importing this module registers it all.

- `--env.type=franka_kitchen` (lerobot_maseil.kitchen.env.FrankaKitchenEnvConfig)
- `--policy.type=maseil` (lerobot_maseil.policy.MaseilConfig / MaseilPolicy)
- `--policy.type=goal_bc` (lerobot_maseil.baselines: the kitchen benchmark's goal-conditioned MLP BC)
- windowed dataset reads as one Arrow slice per key (lerobot_maseil.fast_windows; LEROBOT_MASEIL_FAST_WINDOWS=0
  turns it off)
"""

from lerobot_maseil import fast_windows as _fast_windows
from lerobot_maseil.baselines import modeling_goal_bc as _goal_bc_policy  # noqa: F401
from lerobot_maseil.kitchen import env as _kitchen_env  # noqa: F401
from lerobot_maseil.policy import modeling_maseil as _maseil_policy  # noqa: F401

_fast_windows.install()
