"""The MASEIL LeRobot policy: configuration, modeling and processors (imports lerobot)."""

from lerobot_maseil.policy.configuration_maseil import MaseilConfig
from lerobot_maseil.policy.modeling_maseil import MaseilPolicy, SkillPlan, adapt, gather_segments
from lerobot_maseil.policy.processor_maseil import make_maseil_pre_post_processors

__all__ = ["MaseilConfig", "MaseilPolicy", "SkillPlan", "adapt", "gather_segments", "make_maseil_pre_post_processors"]
