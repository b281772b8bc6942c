"""The protocol's report layer, fast: the command it prints reruns the same settings, and every number of
report.md, report.json and scores.png is the one in the stage results it was built from."""

from __future__ import annotations

import json
import shlex

import numpy as np
import pytest

from lerobot_maseil.experiments import kitchen_protocol as protocol
from lerobot_maseil.experiments.kitchen_protocol import ProtocolSettings, score_summary


def test_the_printed_command_parses_back_to_the_same_settings(tmp_path):
    config = tmp_path / "train.json"
    config.write_text("{}")
    argv = [
        "--source=human",
        "--targets=MKSH,MBLS",
        f"--out={tmp_path / 'run'}",
        f"--demos={tmp_path / 'demos'}",
        "--train-steps=300",
        "--adapt-demos=3",
        "--episode-length=50",
        "--seed=2",
        "--action-noise=0.25",
        "--state-features=kinematic",
        f"--train-config={config}",
        "--switching=closed_loop",
        "--policy-override=--policy.n_skills=4",
        "--policy-override=--policy.n_phi=64",
    ]
    settings = protocol.parse_settings(argv)
    command = protocol.command_line(settings)
    assert command.startswith("lerobot-maseil-kitchen-protocol ")
    again = protocol.parse_settings([*shlex.split(command)[1:], f"--out={tmp_path / 'run'}"])
    assert again == settings
    assert protocol.command_line(protocol.parse_settings([])) == (
        "lerobot-maseil-kitchen-protocol --source scripted --targets MBLS"
    )


def _results(tmp_path, settings: ProtocolSettings) -> dict:
    """Stage results of two targets as a finished run leaves them (paths under the run folder)."""
    root = settings.out
    scores = {
        "MBLS": {"fixed": [4, 2, 1], "closed_loop": [3, 3, 0]},
        "MKSH": {"fixed": [0, 0, 1], "closed_loop": [1, 2, 4]},
    }
    results = {}
    for i, (target, by_rule) in enumerate(scores.items()):
        plot = root / "scripted" / target / "segment" / "plots" / "episode_0.png"
        results[target] = {
            "data": {"train": str(root / "scripted" / target / "data" / "train")},
            "train": {"wall_s": 90.0 * (i + 1), "steps": 2},
            "adapt": {"adaptation_wall_time_s": 0.0125, "plan_skills": [i, 2, 1], "plan_r_max": [30, 40, 50]},
            "eval": {rule: {"switching": rule, **score_summary(x)} for rule, x in by_rule.items()},
            "segment": {
                "f1": 0.5 + i / 10,
                "precision": 0.75,
                "recall": 0.25,
                "episodes": 3,
                "skill_subtask_nmi": None if i else 0.125,  # a stage finished before NMI was measured
                "plots": [str(plot)],
            },
            "latency": {"median_ms": 1.25, "p99_ms": 2.5},
        }
    return results


def test_the_report_is_rebuilt_from_the_stage_results(tmp_path, monkeypatch):
    settings = ProtocolSettings(out=tmp_path / "run", targets=("MBLS", "MKSH"), n_eval_episodes=3, train_steps=2)
    results = _results(tmp_path, settings)
    drawn = []
    real_save = protocol.save_figure

    def capture(fig, path, dpi=120):
        (ax,) = fig.axes
        drawn.append([[(p.get_x(), p.get_height()) for p in c] for c in ax.containers if hasattr(c, "patches")])
        real_save(fig, path, dpi)

    monkeypatch.setattr(protocol, "save_figure", capture)
    report = protocol.write_report(settings, results)

    table = (settings.out / "report.md").read_text()
    rows = [line for line in table.splitlines() if line.startswith("| M")]
    assert rows[:4] == [
        "| MBLS | fixed | 2.33 +- 1.25 | 33% | 100% / 67% / 33% / 33% |",
        "| MBLS | closed_loop | 2.00 +- 1.41 | 0% | 67% / 67% / 67% / 0% |",
        "| MKSH | fixed | 0.33 +- 0.47 | 0% | 33% / 0% / 0% / 0% |",
        "| MKSH | closed_loop | 2.33 +- 1.25 | 33% | 100% / 67% / 33% / 33% |",
    ]
    assert rows[4:] == [
        "| MBLS | 0.50 (3 demos) | 0.75 | 0.25 | 0.12 | 1.5 min | 12 ms | 1.25 / 2.50 ms |",
        "| MKSH | 0.60 (3 demos) | 0.75 | 0.25 | - | 3.0 min | 12 ms | 1.25 / 2.50 ms |",
    ]
    assert "- MKSH: skills [1, 2, 1], r_max [30, 40, 50]" in table
    assert f"`{protocol.command_line(settings)}`" in table

    saved = json.loads((settings.out / "report.json").read_text())
    assert saved == json.loads(json.dumps(report)) and saved["settings"]["train_steps"] == 2
    assert saved["targets"]["MBLS"]["segment"]["plots"] == ["scripted/MBLS/segment/plots/episode_0.png"]
    assert saved["targets"]["MKSH"]["eval"]["closed_loop"]["scores"] == [1.0, 2.0, 4.0]

    (bars,) = drawn  # one bar group per switching rule, one bar per target, heights the mean scores
    heights = [[h for _, h in group] for group in bars]
    np.testing.assert_allclose(heights, [[7 / 3, 1 / 3], [2.0, 7 / 3]])
    assert (settings.out / "scores.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    ("scores", "problem"), [([], "no episodes"), ([1, 5], "outside 0..4"), ([1, float("nan")], "outside 0..4")]
)
def test_a_summary_of_no_episodes_or_of_impossible_scores_is_refused(scores, problem):
    with pytest.raises(ValueError, match=problem):
        score_summary(scores)
