"""The few-shot kitchen protocol: its score summary, settings checks, and one tiny run through the real CLIs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_maseil.experiments import kitchen_protocol as protocol
from lerobot_maseil.experiments import stages
from lerobot_maseil.experiments.kitchen_protocol import ProtocolSettings, score_summary
from lerobot_maseil.kitchen.env import FrankaKitchenEnvConfig
from lerobot_maseil.kitchen.tasks import NAMED_TASK_ORDERS
from tests.recorded_eval import assert_scores_are_the_recorded_rollouts


def test_score_summary_gives_mean_std_and_ordered_prefix_rates():
    summary = score_summary([4, 2, 0, 3])
    assert summary["mean"] == pytest.approx(2.25)
    assert summary["std"] == pytest.approx((((4 - 2.25) ** 2 + 0.25**2 + 2.25**2 + 0.75**2) / 4) ** 0.5)
    assert summary["success_rate"] == 0.25
    assert summary["prefix_rates"] == [0.75, 0.75, 0.5, 0.25]  # first 1, 2, 3, 4 subtasks done


def test_last_train_log_reads_the_loss_parts(tmp_path):
    log = tmp_path / "train.log"
    log.write_text(
        "INFO 2026-12-15 19:14:13 ot_train.py:641 step:20 smpl:160 loss:30.5 e_nll:8.8\n"
        "INFO 2026-12-15 19:14:29 ot_train.py:641 step:60 smpl:480 ep:2 epch:0.04 loss:13.924 grdn:5.496 "
        "lr:1.0e-03 e_nll:6.196 skill_usage_entropy:0.003\n"
    )
    parts = stages.last_train_log(log)
    assert parts["step"] == 60 and parts["loss"] == pytest.approx(13.924) and parts["lr"] == pytest.approx(1e-3)
    assert parts["skill_usage_entropy"] == pytest.approx(0.003)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("source", "video"),
        ("targets", ("XYZW",)),
        ("adapt_demos", 11),
        ("switching", ("sometimes",)),
        ("train_steps", 0),
        ("adapt_demos", 0),
        ("action_label", "noisy"),
    ],
)
def test_invalid_settings_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        ProtocolSettings(**{field: value})


def test_a_training_override_beats_the_protocols_defaults_but_not_the_flags_it_owns(tmp_path):
    from lerobot_maseil.experiments.stages import lerobot_train_command

    command = lerobot_train_command(["--policy.n_skills=4", "--save_freq=500"], tmp_path / "run", 2000, 8, 1)

    def last(flag):  # lerobot-train (draccus) takes a flag's last occurrence
        return [a for a in command if a.startswith(flag + "=")][-1].split("=", 1)[1]

    assert last("--save_freq") == "500"
    assert (last("--steps"), last("--batch_size"), last("--seed"), last("--log_freq")) == ("2000", "8", "1", "200")
    with pytest.raises(ValueError, match="policy_overrides: --steps is set by the protocol"):
        ProtocolSettings(policy_overrides=("--steps=10",))


@pytest.mark.slow
def test_a_tiny_scripted_protocol_runs_every_stage_and_resumes(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_LEROBOT_HOME", str(tmp_path / "hf_lerobot"))
    out = tmp_path / "protocol"
    args = [
        "--source",
        "scripted",
        "--targets",
        "MBLS",
        "--out",
        str(out),
        "--play-orders",
        "2",
        "--target-episodes",
        "2",
        "--adapt-demos",
        "2",
        "--train-steps",
        "2",
        "--batch-size",
        "2",
        "--n-eval-episodes",
        "2",
        "--episode-length",
        "12",
        "--policy-override=--policy.chunk_size=40",
        "--policy-override=--policy.max_run_length=20",
    ]
    report = protocol.main(args)
    target = report["targets"]["MBLS"]
    assert set(target["eval"]) == {"fixed", "closed_loop"}
    # Each rule's scores are those of the adapted checkpoint under that rule, derived from the recorded rollouts.
    env = FrankaKitchenEnvConfig(task_order=["MBLS"], episode_length=12, init_state="v1_default")
    for switching, result in target["eval"].items():
        assert f"--policy.switching={switching}" in result["args"]
        assert_scores_are_the_recorded_rollouts(result, env)
        assert result == {**result, **score_summary(result["scores"])}
    assert target["adapt"]["episodes"] == [0, 1] and target["adapt"]["adaptation_wall_time_s"] > 0
    assert target["train"]["steps"] == 2 and target["train"]["wall_s"] > 0
    summary = json.loads(
        (out / "scripted" / "MBLS" / "segment" / "dataset" / "segmentation" / "summary.json").read_text()
    )
    # Carried from the segmentation's own summary.
    assert {k: target["segment"][k] for k in summary["boundary_score"]} == summary["boundary_score"]
    assert target["segment"]["skill_subtask_nmi"] == summary["skill_subtask_nmi"] and target["segment"]["episodes"] == 2
    latency = target["latency"]
    assert latency["calls"] == 280 and 0 < latency["median_ms"] <= latency["p99_ms"]  # 300 calls, 20 warm-up
    assert ("microwave", "bottom burner", "light switch", "slide cabinet") not in map(
        tuple, target["data"]["train_orders"]
    )
    saved = json.loads((out / "report.json").read_text())
    plot = saved["targets"]["MBLS"]["segment"]["plots"][0]  # paths relative to the report
    assert not plot.startswith("/") and (out / plot).is_file()
    assert saved["targets"]["MBLS"]["eval"]["fixed"]["scores"] == target["eval"]["fixed"]["scores"]
    table = (out / "report.md").read_text()
    assert "| MBLS | fixed |" in table and "| MBLS | closed_loop |" in table
    assert "lerobot-maseil-kitchen-protocol --source scripted --targets MBLS --play-orders 2" in table
    assert (out / "scores.png").stat().st_size > 0

    # A second run finds every stage's result and redoes nothing.
    log = out / "scripted" / "MBLS" / "train" / "train.log"
    before = log.stat().st_mtime_ns
    again = protocol.main(args)
    assert log.stat().st_mtime_ns == before
    assert again["targets"]["MBLS"]["eval"] == target["eval"]


@pytest.mark.slow
def test_train_once_gives_every_target_one_training_set_without_any_of_them(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_LEROBOT_HOME", str(tmp_path / "hf_lerobot"))
    s = ProtocolSettings(
        source="scripted", targets=("MBLS", "MKSH"), out=tmp_path / "p", play_orders=2, target_episodes=1
    )
    shared = ProtocolSettings(**{**vars(s), "train_once": True})
    assert protocol.training_root(s, "MBLS") == s.out / "scripted" / "MBLS"
    assert protocol.training_root(shared, "MBLS") == protocol.training_root(shared, "MKSH") != s.out / "scripted"
    data = {t: protocol.stage_data(shared, t, shared.out / "scripted" / t) for t in shared.targets}
    assert data["MBLS"]["train"] == data["MKSH"]["train"]  # written once, by the first target's call
    assert data["MBLS"]["target"] != data["MKSH"]["target"]
    played = set(map(tuple, data["MBLS"]["train_orders"]))
    assert len(played) == 2 and not played & {NAMED_TASK_ORDERS["MBLS"], NAMED_TASK_ORDERS["MKSH"]}
    # Another set of targets is another training set: never the first one reused for data it did not exclude.
    other = ProtocolSettings(**{**vars(shared), "targets": ("MBLS",)})
    assert protocol.training_root(other, "MBLS") != protocol.training_root(shared, "MBLS")


def test_held_out_orders_leave_the_play_set_as_without_them_less_those_swapped_in_place():
    banned = {NAMED_TASK_ORDERS[t] for t in ("MBLS", "MKSH", "MKTL")}
    plain = protocol.draw_play_orders(60, 1, banned)
    held_out = (plain[3], plain[10], ("kettle", "microwave", "light switch", "top burner"))
    play = protocol.draw_play_orders(60, 1, banned, held_out)
    assert len(set(play)) == 60 and not set(play) & (banned | set(held_out))
    changed = [i for i, (a, b) in enumerate(zip(plain, play)) if a != b]
    assert changed == [3, 10]  # an order the draw never picked changes nothing
    assert protocol.draw_play_orders(60, 1, banned, held_out[2:]) == plain
    assert protocol.draw_play_orders(60, 1, banned, held_out) == play  # reproducible
    with pytest.raises(ValueError, match="do not exist"):
        protocol.draw_play_orders(715, 1, banned, held_out)


def test_the_scripted_training_data_holds_no_held_out_order(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_LEROBOT_HOME", str(tmp_path / "hf_lerobot"))
    banned = {NAMED_TASK_ORDERS["MBLS"]}
    first_two = protocol.draw_play_orders(2, 0, banned)
    s = ProtocolSettings(
        source="scripted",
        targets=("MBLS",),
        out=tmp_path / "p",
        play_orders=2,
        target_episodes=1,
        held_out_orders=(",".join(first_two[0]),),
    )
    data = protocol.stage_data(s, "MBLS", s.out / "scripted" / "MBLS")
    played = [tuple(o) for o in data["train_orders"]]
    assert played[1] == first_two[1] and played[0] not in (first_two[0], NAMED_TASK_ORDERS["MBLS"])
    with pytest.raises(ValueError, match="held_out_orders"):
        ProtocolSettings(source="human", held_out_orders=s.held_out_orders)


def test_target_demos_take_their_own_noise_and_the_play_data_keeps_the_dart_noise(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_LEROBOT_HOME", str(tmp_path / "hf_lerobot"))

    def recorded(out: Path, **noise) -> tuple[np.ndarray, np.ndarray]:
        s = ProtocolSettings(source="scripted", targets=("MBLS",), out=out, play_orders=1, target_episodes=1, **noise)
        data = protocol.stage_data(s, "MBLS", s.out / "scripted" / "MBLS")
        return tuple(
            np.asarray(LeRobotDataset("local/x", root=data[part]).hf_dataset["observation.state"])
            for part in ("train", "target")
        )

    _, plain_target = recorded(tmp_path / "plain", action_noise=0.0)
    dart_play, dart_target = recorded(tmp_path / "dart", action_noise=0.1)
    play, target = recorded(tmp_path / "mixed", action_noise=0.1, target_action_noise=0.0)
    np.testing.assert_array_equal(target, plain_target)
    np.testing.assert_array_equal(play, dart_play)
    assert not np.array_equal(dart_target[: len(target)], target[: len(dart_target)])
    with pytest.raises(ValueError, match="target_action_noise"):
        ProtocolSettings(target_action_noise=-0.1)
    cmd = protocol.command_line(ProtocolSettings(action_noise=0.2, target_action_noise=0.0))
    assert "--action-noise 0.2" in cmd and "--target-action-noise 0.0" in cmd
    assert protocol.parse_settings(["--target-action-noise=0"]).demo_action_noise() == 0.0


def test_too_few_completed_target_demos_stop_the_data_stage_and_name_the_noise(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_LEROBOT_HOME", str(tmp_path / "hf_lerobot"))
    s = ProtocolSettings(
        source="scripted", targets=("MBLS",), out=tmp_path, target_episodes=2, adapt_demos=2, action_noise=0.6
    )
    root = tmp_path / "scripted" / "MBLS"
    with pytest.raises(RuntimeError, match=r"completed [01] of 2 MBLS rollouts at action noise 0.6.*adapt_demos=2"):
        protocol.stage_data(s, "MBLS", root, demos_only=True)
    assert not (root / "data" / "result.json").exists()  # a rerun records again instead of adapting on too few
