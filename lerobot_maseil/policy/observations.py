"""The observation parts a MASEIL policy reads, for datasets with and without an environment state."""

from __future__ import annotations

from collections.abc import Mapping

from lerobot.utils.constants import OBS_ENV_STATE, OBS_STATE
from torch import Tensor


def environment_state(observation: Mapping[str, Tensor]) -> Tensor:
    """observation.environment_state, (..., de); for a state-only dataset, which has none, an empty (..., 0)
    one beside observation.state, so that every feature rule reads the robot state alone."""
    env_state = observation.get(OBS_ENV_STATE)
    if env_state is not None:
        return env_state
    state = observation[OBS_STATE]
    return state.new_zeros(*state.shape[:-1], 0)
