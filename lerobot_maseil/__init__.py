"""MASEIL for LeRobot: skills from unlabelled demonstrations, few-shot imitation by conjugate updates.

Importing this package is cheap and does not import lerobot; `lerobot_maseil.plugin` registers the
LeRobot parts (LeRobot imports it through the `lerobot_policy_maseil` distribution).
"""

__version__ = "0.1.0"
