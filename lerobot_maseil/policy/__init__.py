"""The MASEIL LeRobot policy: configuration, modeling, processors, the E-step, the plan and its adaptation."""

from lerobot_maseil.policy.adaptation import adapt
from lerobot_maseil.policy.configuration_maseil import MaseilConfig
from lerobot_maseil.policy.modeling_maseil import MaseilPolicy, gather_segments
from lerobot_maseil.policy.plan import SkillPlan
from lerobot_maseil.policy.processor_maseil import make_maseil_pre_post_processors

__all__ = ["MaseilConfig", "MaseilPolicy", "SkillPlan", "adapt", "gather_segments", "make_maseil_pre_post_processors"]
