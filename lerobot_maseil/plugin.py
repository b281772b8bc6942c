"""Everything LeRobot must see when it discovers the plugin: importing this module registers it all.

- `--env.type=franka_kitchen` (lerobot_maseil.kitchen.env.FrankaKitchenEnvConfig)
"""

from lerobot_maseil.kitchen import env as _kitchen_env  # noqa: F401
