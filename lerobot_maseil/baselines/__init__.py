"""Baselines of the kitchen benchmark that LeRobot does not ship: the paper's goal-conditioned MLP BC.

LeRobot's own ACT and diffusion policies are the other baselines; they run unchanged (benchmark.py).
"""

from lerobot_maseil.baselines.configuration_goal_bc import GoalBCConfig
from lerobot_maseil.baselines.modeling_goal_bc import GoalBCPolicy
from lerobot_maseil.baselines.processor_goal_bc import make_goal_bc_pre_post_processors

__all__ = ["GoalBCConfig", "GoalBCPolicy", "make_goal_bc_pre_post_processors"]
