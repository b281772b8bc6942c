"""Every lerobot-maseil command ends on an error with one line and exit status 1; --debug shows the traceback."""

from __future__ import annotations

import sys

import pytest

from lerobot_maseil.command_line import run_command
from tests.cli import BIN, run_cli


def test_an_error_is_one_line_and_status_1_and_debug_raises(capsys, monkeypatch):
    def main(argv):
        assert "--debug" not in argv
        raise FileNotFoundError("--dataset.root=x: not a LeRobotDataset\n(no meta/info.json)")

    monkeypatch.delenv("LEROBOT_MASEIL_DEBUG", raising=False)
    with pytest.raises(SystemExit) as exit_:
        run_command(main, "tool", ["--a=1"])
    assert exit_.value.code == 1
    err = capsys.readouterr().err
    assert err == (
        "tool: error: --dataset.root=x: not a LeRobotDataset (no meta/info.json) (FileNotFoundError; "
        "--debug or LEROBOT_MASEIL_DEBUG=1 shows the traceback)\n"
    )
    with pytest.raises(FileNotFoundError):
        run_command(main, "tool", ["--a=1", "--debug"])
    monkeypatch.setenv("LEROBOT_MASEIL_DEBUG", "1")
    with pytest.raises(FileNotFoundError):
        run_command(main, "tool", ["--a=1"])
    run_command(lambda argv: None, "tool", [])  # success: no exit, nothing printed
    assert capsys.readouterr().err == ""


@pytest.mark.slow
@pytest.mark.parametrize(
    "script, args",
    [
        (
            "lerobot-maseil-adapt",
            ["--policy.path={tmp}/none", "--dataset.root={tmp}", "--episodes=0", "--output_dir={tmp}/o"],
        ),
        ("lerobot-maseil-segment", ["--policy.path={tmp}/none", "--dataset.root={tmp}", "--output_dir={tmp}/o"]),
        ("lerobot-maseil-kitchen-convert", ["--out", "{tmp}", "--demos", "{tmp}", "--overwrite"]),
        ("lerobot-maseil-kitchen-record", ["--out", "{tmp}/o", "--task-orders", "hinge cabinet,slide cabinet"]),
        ("lerobot-maseil-pusht-record", ["--out", "{tmp}/o", "--episodes", "0"]),
        ("lerobot-maseil-toy-dataset", ["--out", "{tmp}/o", "--steps", "2"]),
    ],
)
def test_the_console_scripts_print_one_line_errors(tmp_path, script, args):
    args = [a.format(tmp=tmp_path) for a in args]
    result = run_cli([str(BIN / script), *args], tmp_path, ok=False)
    assert result.returncode == 1
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert lines[-1].startswith(f"{script}: error: ") and "Traceback" not in result.stderr, result.stderr


@pytest.mark.slow
def test_a_console_script_shows_the_traceback_with_debug(tmp_path):
    """Every console script's errors go through `run_command` (the test above holds each to its one-line
    form), which takes --debug off the arguments before the tool's parser sees them: one script's subprocess
    shows that the flag reaches it from the command line (each run is ~10 s of LeRobot's imports)."""
    args = [
        f"--policy.path={tmp_path}/none",
        f"--dataset.root={tmp_path}",
        "--episodes=0",
        f"--output_dir={tmp_path}/o",
    ]
    debug = run_cli([str(BIN / "lerobot-maseil-adapt"), *args, "--debug"], tmp_path, ok=False)
    assert debug.returncode == 1 and "Traceback (most recent call last)" in debug.stderr, debug.stderr
    assert "lerobot-maseil-adapt: error: " not in debug.stderr  # the traceback instead of the one line


@pytest.mark.slow
@pytest.mark.parametrize(
    "old_module, script, args",
    [
        (
            "lerobot_maseil.kitchen.record_expert",
            "lerobot-maseil-kitchen-record",
            ["--out", "{tmp}/o", "--task-orders", "hinge cabinet,slide cabinet"],
        ),
        ("lerobot_maseil.pusht.dataset", "lerobot-maseil-pusht-record", ["--out", "{tmp}/o", "--episodes", "0"]),
        ("lerobot_maseil.demos.toy_dataset", "lerobot-maseil-toy-dataset", ["--out", "{tmp}/o", "--steps", "2"]),
    ],
)
def test_the_data_builders_old_python_m_names_run_their_new_commands(tmp_path, old_module, script, args):
    """Renamed for one release (README, Architecture): `python -m <old name>` is the new command, errors included."""
    args = [a.format(tmp=tmp_path) for a in args]
    result = run_cli([sys.executable, "-m", old_module, *args], tmp_path, ok=False)
    assert result.returncode == 1
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert lines[-1].startswith(f"{script}: error: "), result.stderr
    assert not (tmp_path / "o").exists()  # refused before anything is written
