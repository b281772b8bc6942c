"""Scripted Franka Kitchen expert: each subtask alone, a short order, the order rules and bad input.

Rollouts are a few hundred env steps each (~115 steps/s on one core); the whole file takes about a minute.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from lerobot_maseil.kitchen.expert import (
    infeasible_reason,
    is_feasible,
    rollout_expert,
    sample_feasible_orders,
)
from lerobot_maseil.kitchen.tasks import SUBTASKS, KitchenEpisode, ordered_score

warnings.filterwarnings("ignore", module="gymnasium")


@pytest.mark.parametrize("name", SUBTASKS)
def test_each_subtask_alone_completes(name):
    episode, info = rollout_expert([name], seed=0, action_noise=0.05, max_steps=150)
    assert info["success"], info
    assert isinstance(episode, KitchenEpisode) and episode.source == "scripted"
    assert ordered_score(episode.states, [name])[0] == 1  # the completing state is stored


def test_short_order_completes_and_records_consistently():
    order = ("microwave", "light switch")
    episode, info = rollout_expert(order, seed=1, action_noise=0.05, max_steps=250)
    assert info["success"] and info["score"] == 2, info
    assert episode.states.shape == (info["length"], 30) and episode.actions.shape == (info["length"], 9)
    assert np.abs(episode.actions).max() <= 1.0
    # The stored states (pre-action qpos) end on the completing state, so they score the whole order.
    score, steps = ordered_score(episode.states, order)
    assert score == 2 and steps == [c + 1 for c in info["completion_steps"]]


def test_feasibility_rule_and_sampling():
    assert is_feasible(("microwave", "kettle", "slide cabinet", "hinge cabinet"))
    assert infeasible_reason(("hinge cabinet", "slide cabinet")) is not None
    assert is_feasible(("hinge cabinet", "microwave"))
    orders = sample_feasible_orders(20, seed=3)
    assert len(set(orders)) == 20 and all(is_feasible(o) and len(o) == 4 for o in orders)
    assert orders == sample_feasible_orders(20, seed=3)


def test_bad_input_raises_value_error():
    with pytest.raises(ValueError, match="unknown subtask"):
        rollout_expert(["toaster"], seed=0, max_steps=10)
    with pytest.raises(ValueError, match="max_steps"):
        rollout_expert(["kettle"], seed=0, max_steps=1)
    with pytest.raises(ValueError, match="n:"):
        sample_feasible_orders(10_000, seed=0)


def test_record_writes_successful_episodes(tmp_path):
    from lerobot_maseil.kitchen.tasks import parse_task_orders
    from lerobot_maseil.tools.kitchen_record import main

    assert parse_task_orders("MBLS,MKSH")[1][0] == "microwave"
    assert parse_task_orders("light switch,kettle;microwave") == [("light switch", "kettle"), ("microwave",)]
    summary = main(["--out", str(tmp_path / "ds"), "--task-orders", "light switch", "--episodes-per-order", "2"])
    assert summary["written"] and summary["successful"] == summary["rollouts"] == 2
    assert (tmp_path / "ds" / "meta" / "info.json").is_file()
    with pytest.raises(ValueError, match="not feasible"):
        main(["--out", str(tmp_path / "bad"), "--task-orders", "hinge cabinet,slide cabinet"])


def test_clean_labels_record_the_expert_action_while_the_noisy_one_is_applied():
    """DART recording: same seed, same noise, so the same states; only the stored labels differ."""
    order = ("microwave",)
    applied, info_a = rollout_expert(order, seed=3, action_noise=0.1, max_steps=150)
    clean, info_c = rollout_expert(order, seed=3, action_noise=0.1, max_steps=150, action_label="clean")
    assert info_a["success"] and info_c["success"]
    np.testing.assert_array_equal(applied.states, clean.states)
    assert np.abs(applied.actions - clean.actions).std() > 0.05  # the noise is in the applied actions only
    quiet, _ = rollout_expert(order, seed=3, action_noise=0.0, max_steps=150)
    # With no noise the expert's own action is the applied one.
    quiet_clean, _ = rollout_expert(order, seed=3, action_noise=0.0, max_steps=150, action_label="clean")
    np.testing.assert_array_equal(quiet.actions, quiet_clean.actions)
    with pytest.raises(ValueError, match="action_label"):
        rollout_expert(order, seed=0, max_steps=10, action_label="noisy")
