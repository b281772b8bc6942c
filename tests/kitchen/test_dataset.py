"""Kitchen datasets: npz loading, ground-truth subtask labels, LeRobotDataset v3 round trip, splits, CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from lerobot_maseil.kitchen.dataset import (
    SUBTASK_BOUNDARY,
    SUBTASK_INDEX,
    holdout_split,
    load_human_demos,
    select_orders,
    task_string,
    write_kitchen_dataset,
)
from lerobot_maseil.kitchen.tasks import NAMED_TASK_ORDERS, SUBTASKS, KitchenEpisode, goal_vector, subtask_labels
from lerobot_maseil.tools.kitchen_convert import main as convert_main


def expected_labels(done_steps: np.ndarray, order, T: int) -> tuple[np.ndarray, np.ndarray]:
    """Labels straight from the README's `subtask_done_step`: segment k runs until subtask k is done."""
    ids = np.array([SUBTASKS.index(n) for n in order])
    seg = np.minimum((np.arange(T)[:, None] >= done_steps[None, :]).sum(axis=1), len(order) - 1)
    boundary = np.zeros(T, dtype=bool)
    boundary[done_steps] = True
    return ids[seg], boundary


def test_load_human_demos_matches_files(human_episodes, demo_files):
    assert len(human_episodes) == 72
    assert sum(len(ep.actions) for ep in human_episodes) == 16867
    for name, arrays in demo_files.items():
        eps = [ep for ep in human_episodes if ep.task_order == NAMED_TASK_ORDERS[name]]
        assert len(eps) == len(arrays["subtask_done_step"])
        np.testing.assert_array_equal(np.concatenate([ep.states for ep in eps]), arrays["observations"][:, :30])
        np.testing.assert_array_equal(np.concatenate([ep.actions for ep in eps]), arrays["actions"])
        assert {ep.source for ep in eps} == {"human"}


def test_load_filters_orders_and_reports_missing(demos_path, tmp_path):
    assert {ep.task_order for ep in load_human_demos(demos_path, orders=["MKTL"])} == {NAMED_TASK_ORDERS["MKTL"]}
    with pytest.raises(FileNotFoundError, match="MASEIL_KITCHEN_DEMOS"):
        load_human_demos(tmp_path / "nowhere")
    with pytest.raises(ValueError, match="unknown subtask"):
        load_human_demos(demos_path, orders=["NOPE"])


def test_ground_truth_labels_match_subtask_done_step(human_episodes, demo_files):
    for name, arrays in demo_files.items():
        eps = [ep for ep in human_episodes if ep.task_order == NAMED_TASK_ORDERS[name]]
        for ep, done_steps in zip(eps, arrays["subtask_done_step"], strict=True):
            index, boundary = subtask_labels(ep.states, ep.task_order)
            want_index, want_boundary = expected_labels(done_steps, ep.task_order, len(ep.states))
            np.testing.assert_array_equal(index, want_index)
            np.testing.assert_array_equal(boundary, want_boundary)


def test_labels_of_an_incomplete_episode_point_at_the_next_subtask():
    states = np.zeros((6, 30), dtype=np.float32)
    states[3:, 22] = -0.75  # microwave open from frame 3; nothing else
    index, boundary = subtask_labels(states, NAMED_TASK_ORDERS["MBLS"])
    assert index.tolist() == [SUBTASKS.index("microwave")] * 3 + [SUBTASKS.index("bottom burner")] * 3
    assert boundary.tolist() == [False, False, False, True, False, False]


def test_round_trip_frames_boundaries_and_labels(tmp_path, human_episodes, demo_files):
    # One episode of every order, KBLH included (its stored goal is wrong and must be rebuilt).
    picks = {
        name: next(i for i, ep in enumerate(human_episodes) if ep.task_order == order)
        for name, order in NAMED_TASK_ORDERS.items()
    }
    episodes = [human_episodes[i] for i in picks.values()]
    root = write_kitchen_dataset(episodes, tmp_path / "ds", "local/kitchen_rt")
    ds = LeRobotDataset("local/kitchen_rt", root=root)
    assert ds.fps == 12.5 and ds.num_episodes == 4 and ds.num_frames == sum(len(e.actions) for e in episodes)
    table = ds.hf_dataset.with_format("numpy")[:]
    ep_index = table["episode_index"]
    for k, (name, episode) in enumerate(zip(picks, episodes, strict=True)):
        rows = np.flatnonzero(ep_index == k)
        meta = ds.meta.episodes[k]
        assert (meta["dataset_from_index"], meta["dataset_to_index"]) == (rows[0], rows[-1] + 1)
        np.testing.assert_array_equal(table["frame_index"][rows], np.arange(len(rows)))
        np.testing.assert_array_equal(table[OBS_STATE][rows], episode.states[:, :9])
        np.testing.assert_array_equal(table[OBS_ENV_STATE][rows][:, :21], episode.states[:, 9:])
        np.testing.assert_allclose(
            table[OBS_ENV_STATE][rows][:, 21:], np.tile(goal_vector(episode.task_order), (len(rows), 1))
        )
        np.testing.assert_array_equal(table[ACTION][rows], episode.actions)
        source_goal = demo_files[name]["observations"][0, 30:]
        if name == "KBLH":
            assert not np.allclose(table[OBS_ENV_STATE][rows][0, 21:], source_goal)  # rebuilt, not copied
        else:
            np.testing.assert_allclose(table[OBS_ENV_STATE][rows][0, 21:], source_goal, atol=1e-6)
        done_steps = demo_files[name]["subtask_done_step"][0]
        want_index, want_boundary = expected_labels(done_steps, episode.task_order, len(rows))
        np.testing.assert_array_equal(table[SUBTASK_INDEX][rows], want_index)
        np.testing.assert_array_equal(table[SUBTASK_BOUNDARY][rows].astype(bool), want_boundary)
        tasks = ds.meta.tasks
        assert tasks.index[tasks["task_index"] == table["task_index"][rows[0]]][0] == task_string(episode.task_order)
    assert ds[0]["task"] == task_string(episodes[0].task_order)


def test_write_is_atomic_and_refuses_to_overwrite(tmp_path, tiny_dataset):
    _, episodes = tiny_dataset
    root = tmp_path / "ds"
    write_kitchen_dataset(episodes[:1], root, "local/a")
    with pytest.raises(FileExistsError, match="overwrite=True"):
        write_kitchen_dataset(episodes, root, "local/a")
    write_kitchen_dataset(episodes, root, "local/a", overwrite=True)
    assert LeRobotDataset("local/a", root=root).num_episodes == 2
    with pytest.raises(ValueError, match="not KitchenEpisode"):
        write_kitchen_dataset([episodes[0], "junk"], tmp_path / "bad", "local/b")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]  # no partial or temporary directories


def test_scripted_episodes_use_the_same_schema(tmp_path):
    rng = np.random.default_rng(0)
    states = rng.normal(0, 0.01, (20, 30)).astype(np.float32)
    states[10:, 22] = -0.75
    episode = KitchenEpisode(
        states, rng.uniform(-1, 1, (20, 9)).astype(np.float32), ("microwave", "kettle"), "scripted"
    )
    ds = LeRobotDataset("local/s", root=write_kitchen_dataset([episode], tmp_path / "s", "local/s"))
    assert ds.meta.features[OBS_ENV_STATE]["shape"] == (51,)
    assert ds.hf_dataset.with_format("numpy")[:][SUBTASK_BOUNDARY].astype(bool).nonzero()[0].tolist() == [10]


def test_splits_are_per_order_and_deterministic(human_episodes):
    train, held = holdout_split(human_episodes, k=2, seed=7)
    assert len(held) == 8 and len(train) == 64
    assert {ep.task_order for ep in held} == set(NAMED_TASK_ORDERS.values())
    assert not {id(e) for e in held} & {id(e) for e in train}
    train2, held2 = holdout_split(human_episodes, k=2, seed=7)
    assert [id(e) for e in held2] == [id(e) for e in held]
    assert [id(e) for e in holdout_split(human_episodes, k=2, seed=8)[1]] != [id(e) for e in held]
    with pytest.raises(ValueError, match="cannot hold out"):
        holdout_split(human_episodes, k=16)
    mbls = select_orders(human_episodes, ["MBLS"])
    assert len(mbls) == 16 and {ep.task_order for ep in mbls} == {NAMED_TASK_ORDERS["MBLS"]}


def test_convert_cli_main(tmp_path, demos_path, capsys):
    out = tmp_path / "conv"
    convert_main(
        ["--out", str(out), "--demos", str(demos_path), "--orders", "MKTL,KBLH", "--max-episodes-per-order", "1"]
    )
    assert f"wrote {out}" in capsys.readouterr().out
    ds = LeRobotDataset("local/franka_kitchen_human", root=out)
    assert ds.num_episodes == 2
    assert set(ds.meta.tasks.index) == {task_string(NAMED_TASK_ORDERS["MKTL"]), task_string(NAMED_TASK_ORDERS["KBLH"])}
    with pytest.raises(FileExistsError):
        convert_main(["--out", str(out), "--demos", str(demos_path), "--orders", "MKTL"])


def test_convert_overwrite_never_deletes_the_demos_or_a_folder_it_did_not_write(tmp_path):
    """Refused before any demo is read, so a stand-in .npz is enough: --out equal to --demos or to its parent,
    and an existing folder that is not a kitchen dataset written here."""
    demos = tmp_path / "demos"
    demos.mkdir()
    (demos / "kitchen_mbls.npz").write_bytes(b"teleop hours")
    for out in (demos, tmp_path):
        with pytest.raises(ValueError, match=f"--out={out} (is|contains) the input --demos"):
            convert_main(["--out", str(out), "--demos", str(demos), "--overwrite"])
    foreign = tmp_path / "other"
    foreign.mkdir()
    (foreign / "paper.pdf").write_bytes(b"%PDF")
    with pytest.raises(FileExistsError, match="not written by lerobot-maseil"):
        convert_main(["--out", str(foreign), "--demos", str(demos), "--overwrite"])
    assert (demos / "kitchen_mbls.npz").read_bytes() == b"teleop hours" and (foreign / "paper.pdf").exists()


def test_a_kitchen_dataset_written_here_can_be_overwritten(tmp_path):
    rng = np.random.default_rng(0)
    episode = KitchenEpisode(
        rng.normal(0, 0.01, (6, 30)).astype(np.float32),
        rng.uniform(-1, 1, (6, 9)).astype(np.float32),
        ("microwave",),
        "scripted",
    )
    root = write_kitchen_dataset([episode], tmp_path / "s", "local/s", progress=False)
    write_kitchen_dataset([episode, episode], root, "local/s", overwrite=True, progress=False)
    assert LeRobotDataset("local/s", root=root).num_episodes == 2


def test_a_truncated_or_incomplete_demo_file_is_named_with_what_is_wrong(tmp_path):
    """Stand-in files in the D4RL layout (no shared demos needed)."""
    from lerobot_maseil.kitchen.dataset import load_human_demos

    n = 12
    arrays = dict(
        observations=np.zeros((n, 60)),
        actions=np.zeros((n, 9)),
        episode_index=np.repeat([0, 1], n // 2),
        task_order=np.array(["microwave", "kettle", "light switch", "slide cabinet"]),
    )
    file = tmp_path / "demos.npz"
    np.savez(file, **arrays)
    assert [len(ep.actions) for ep in load_human_demos(tmp_path)] == [6, 6]
    whole = file.read_bytes()
    file.write_bytes(whole[: len(whole) // 2])
    with pytest.raises(ValueError, match=f"demo file {file}: not a readable .npz archive, truncated or corrupt"):
        load_human_demos(tmp_path)
    np.savez(file, **{k: v for k, v in arrays.items() if k != "actions"})
    with pytest.raises(ValueError, match=r"demos.npz: missing arrays \['actions'\]"):
        load_human_demos(tmp_path)
    np.savez(file, **(arrays | {"actions": np.zeros((n - 1, 9))}))
    with pytest.raises(ValueError, match="demos.npz: observations, actions and episode_index have 12, 11 and 12 rows"):
        load_human_demos(tmp_path)
    broken = arrays["observations"].copy()
    broken[8, 3] = np.nan
    np.savez(file, **(arrays | {"observations": broken}))
    with pytest.raises(
        ValueError, match=r"demos.npz: column 'observations' is NaN or inf at episode 1, frame 2 \(entries \[3\]\)"
    ):
        load_human_demos(tmp_path)


def test_skipping_lerobots_image_pass_writes_the_same_dataset(tmp_path, human_episodes, monkeypatch):
    """write_kitchen_dataset skips LeRobot's per-frame image-embedding pass on its image-free episodes
    (recording.without_the_empty_image_pass): it writes the files LeRobot's own pass writes, the same data and
    features, less the cache fingerprint that `datasets.map` leaves in the parquet metadata."""
    import datasets
    import pyarrow.parquet as pq
    from lerobot.datasets import dataset_writer

    from lerobot_maseil import recording

    embed_images_if_any, original = recording.embed_images_if_any, dataset_writer.embed_images
    episodes = human_episodes[:2]
    fast = write_kitchen_dataset(episodes, tmp_path / "fast", "local/same", progress=False)
    calls = []

    def lerobots_pass(dataset, _):
        calls.append(len(dataset))
        return original(dataset)

    monkeypatch.setattr(recording, "embed_images_if_any", lerobots_pass)
    slow = write_kitchen_dataset(episodes, tmp_path / "slow", "local/same", progress=False)
    assert calls == [len(e.actions) for e in episodes]  # LeRobot's own pass wrote this one, episode by episode
    assert dataset_writer.embed_images is original  # and is LeRobot's again after the block
    files = sorted(p.relative_to(fast) for p in fast.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(slow) for p in slow.rglob("*") if p.is_file())
    for name in files:
        if name.suffix != ".parquet":
            assert (fast / name).read_text() == (slow / name).read_text(), name
            continue
        ours, theirs = pq.read_table(fast / name), pq.read_table(slow / name)
        assert ours.equals(theirs), name
        hf = [json.loads((t.schema.metadata or {}).get(b"huggingface", b"{}")) for t in (ours, theirs)]
        assert hf[0] == {k: v for k, v in hf[1].items() if k != "fingerprint"}, name

    # A feature with external bytes (an image) still takes LeRobot's pass.
    with_image = datasets.Dataset.from_dict({"x": [None]}, features=datasets.Features({"x": datasets.Image()}))
    assert embed_images_if_any(with_image, lambda d: "embedded") == "embedded"
    plain = datasets.Dataset.from_dict({"x": [[1.0, 2.0]]})
    assert embed_images_if_any(plain, lambda d: "embedded") is plain
