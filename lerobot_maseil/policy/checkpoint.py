"""The one way the tools and experiments load a checkpoint (MASEIL's, or any policy's for the benchmark):
config, weights and processors, with errors that name the checkpoint and the file (a missing, truncated or
foreign config.json, model.safetensors or processor file)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from lerobot.configs import PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from lerobot.processor.pipeline import ProcessorMigrationError

from lerobot_maseil.policy.configuration_maseil import MaseilConfig
from lerobot_maseil.policy.modeling_maseil import MaseilPolicy


def read_config(policy_path: str | Path, policy_type: str | None = "maseil") -> PreTrainedConfig:
    """The config of a checkpoint (local directory or hub id, through the Hugging Face cache), refused unless
    it is of `policy_type` (None: any type registered with LeRobot)."""
    from huggingface_hub.errors import HFValidationError

    path = str(policy_path)
    try:
        config = PreTrainedConfig.from_pretrained(path)
    except (FileNotFoundError, HFValidationError) as e:
        raise FileNotFoundError(
            f"--policy.path={path}: no config.json (not a local checkpoint directory, not in the "
            f"Hugging Face cache or on the hub): {str(e).strip().splitlines()[0]}"
        ) from e
    except json.JSONDecodeError as e:
        raise ValueError(
            f"--policy.path={path}: config.json is not valid JSON ({e}); the file is truncated or "
            "corrupt: copy or download the checkpoint again"
        ) from e
    if policy_type is not None and config.type != policy_type:
        raise ValueError(
            f"--policy.path={path} holds the {config.type!r} checkpoint of another policy "
            f"(policy type {config.type!r}, not {policy_type!r})"
        )
    return config


def load_checkpoint(policy_path: str | Path, policy_type: str | None = "maseil", **overrides):
    """(policy in eval mode, preprocessor, postprocessor) of a checkpoint of `policy_type` (None: any), the
    config's fields in `overrides` replaced (None values ignored; the config validates them) and the
    processors on its device."""
    path = str(policy_path)
    config = read_config(path, policy_type)
    config = dataclasses.replace(config, **{k: v for k, v in overrides.items() if v is not None})
    policy_class = MaseilPolicy if isinstance(config, MaseilConfig) else get_policy_class(config.type)
    policy = policy_class.from_pretrained(path, config=config)
    policy.eval()
    try:
        preprocessor, postprocessor = make_pre_post_processors(
            config, pretrained_path=path, preprocessor_overrides={"device_processor": {"device": str(config.device)}}
        )
    except (FileNotFoundError, ProcessorMigrationError) as e:  # LeRobot calls a checkpoint without them "old"
        raise FileNotFoundError(
            f"--policy.path={path}: no processors (policy_preprocessor.json / "
            "policy_postprocessor.json, which lerobot-train and lerobot-maseil-adapt write beside "
            "the weights): copy the whole checkpoint directory"
        ) from e
    except (json.JSONDecodeError, OSError) as e:
        raise ValueError(
            f"--policy.path={path}: its processor files (policy_*processor*.json / .safetensors) "
            f"cannot be read ({type(e).__name__}: {e}); copy or download the checkpoint again"
        ) from e
    return policy, preprocessor, postprocessor
