"""Everything LeRobot must see when it discovers the plugin: importing this module registers it all.

- `--env.type=franka_kitchen` (lerobot_maseil.kitchen.env.FrankaKitchenEnvConfig)
- `--policy.type=maseil` (lerobot_maseil.policy.MaseilConfig / MaseilPolicy)
"""

from lerobot_maseil.kitchen import env as _kitchen_env  # noqa: F401
from lerobot_maseil.policy import modeling_maseil as _maseil_policy  # noqa: F401
