"""The skill plan that adaptation extracts from the demos of a new task, and its home in the checkpoint."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn


@dataclass(frozen=True)
class SkillPlan:
    """What `adapt` extracts from the demos of a new task: the skills to run in order and their conditioned heads."""

    skills: Tensor  # skill id of each step of the plan, in order, (K,) long
    cov: Tensor  # P of each step's conditioned head, (K, n_phi, n_phi)
    natural_mean: Tensor  # Q of each step's conditioned head, (K, n_phi, n_y)
    noise_var: Tensor  # Sigma_eps of each step's skill, (K, n_y)
    r_max: Tensor  # steps each skill runs for (its demo segment's length), (K,) long
    end_state: Tensor  # normalised robot + object state at the end of each step's demo segment, (K, ds + n_obj)
    # The "effect" switching rule's dimension of each step: +1 / -1 at the object dimension that rose / fell
    # most over the last quarter of its demo segment, 0 elsewhere (all 0: no object moved then), (K, ds + n_obj)
    effect: Tensor


PLAN_FIELDS = tuple(SkillPlan.__dataclass_fields__)


class PlanBuffers(nn.Module):
    """The adapted plan as buffers, so that it is saved in model.safetensors, reloaded and moved by .to().

    A trained, not yet adapted policy holds an empty plan (K = 0). Loading resizes every buffer to the
    stored shape first, since K is known only from the checkpoint.
    """

    def __init__(self, n_phi: int, n_y: int, n_state: int):
        super().__init__()
        empty = {
            "skills": torch.zeros(0, dtype=torch.long),
            "cov": torch.zeros(0, n_phi, n_phi),
            "natural_mean": torch.zeros(0, n_phi, n_y),
            "noise_var": torch.zeros(0, n_y),
            "r_max": torch.zeros(0, dtype=torch.long),
            "end_state": torch.zeros(0, n_state),
            "effect": torch.zeros(0, n_state),
        }
        for name in PLAN_FIELDS:
            self.register_buffer(name, empty[name])

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        end = state_dict.get(prefix + "end_state")
        if end is not None and prefix + "effect" not in state_dict:  # adapted before the effect rule existed
            state_dict[prefix + "effect"] = torch.zeros_like(end)  # no effect: the rule falls back to fixed r_max
        for name in PLAN_FIELDS:
            stored = state_dict.get(prefix + name)
            if stored is not None:
                current = self._buffers[name]
                if stored.shape[1:] != current.shape[1:]:
                    raise ValueError(
                        f"{prefix}{name}: stored plan has shape {tuple(stored.shape)}, this policy expects "
                        f"(K, {', '.join(map(str, current.shape[1:]))})"
                    )
                self._buffers[name] = torch.empty_like(stored, device=current.device)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
