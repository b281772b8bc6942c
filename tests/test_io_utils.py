"""Whole-or-nothing writes: files and directories appear complete, with normal permissions, or not at all."""

from __future__ import annotations

import os

import pytest

from lerobot_maseil.io_utils import (
    claim_output_dir,
    output_kind,
    replaced_directory,
    replaced_file,
    write_json_atomic,
    write_text_atomic,
)


def test_written_files_have_the_permissions_of_a_normally_created_file(tmp_path):
    old = os.umask(0o022)
    try:
        path = write_text_atomic(tmp_path / "a" / "report.md", "hello")
    finally:
        os.umask(old)
    assert path.read_text() == "hello"
    assert path.stat().st_mode & 0o777 == 0o644  # not mkstemp's 0600
    write_json_atomic(path, {"x": 1})
    assert path.read_text().strip() == '{\n  "x": 1\n}'


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = write_text_atomic(tmp_path / "report.md", "old")
    with pytest.raises(RuntimeError):
        with replaced_file(path, suffix=".md") as tmp:
            tmp.write_text("half")
            raise RuntimeError("interrupted")
    assert path.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.md"]


def test_a_failed_directory_build_leaves_the_old_directory(tmp_path):
    target = tmp_path / "ds"
    with replaced_directory(target) as tmp:
        tmp.mkdir()
        (tmp / "f").write_text("1")
    with pytest.raises(RuntimeError):
        with replaced_directory(target) as tmp:
            tmp.mkdir()
            (tmp / "f").write_text("2")
            raise RuntimeError("interrupted")
    assert (target / "f").read_text() == "1"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


# --- where an output may go: claim_output_dir ----------------------------------------------------------


def test_an_output_may_not_be_an_input_contain_one_or_lie_inside_one(tmp_path):
    source = tmp_path / "data" / "ds"
    source.mkdir(parents=True)
    (source / "episode.npz").write_text("x")
    for out, word in (
        (source, "is the input"),
        (tmp_path / "data", "contains the input"),
        (source / "sub", "lies inside the input"),
    ):
        with pytest.raises(ValueError, match=f"--out={out} {word} --demos={source}"):
            claim_output_dir(out, "kitchen dataset", overwrite=True, inputs={"--demos": source}, flag="--out")
    # a path that does not exist (a hub id, say) cannot be hit
    assert (
        claim_output_dir(tmp_path / "new", "k", overwrite=False, inputs={"--policy.path": "user/repo"})
        == (tmp_path / "new").resolve()
    )
    assert (source / "episode.npz").read_text() == "x"


def test_overwrite_replaces_only_a_directory_of_the_same_kind_or_an_empty_one(tmp_path):
    foreign = tmp_path / "someone"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("years of work")
    with pytest.raises(FileExistsError, match="already exists; pass --overwrite"):
        claim_output_dir(foreign, "segmented dataset", overwrite=False)
    with pytest.raises(FileExistsError, match=r"not written by lerobot-maseil \(no \.lerobot_maseil_output\.json\)"):
        claim_output_dir(foreign, "segmented dataset", overwrite=True)
    afile = tmp_path / "afile"
    afile.write_text("x")
    with pytest.raises(FileExistsError, match="not a directory"):
        claim_output_dir(afile, "segmented dataset", overwrite=True)

    ours = tmp_path / "ours"
    with replaced_directory(ours, "segmented dataset") as tmp:
        tmp.mkdir()
        (tmp / "f").write_text("1")
    assert output_kind(ours) == "segmented dataset"
    assert claim_output_dir(ours, "segmented dataset", overwrite=True) == ours.resolve()
    with pytest.raises(FileExistsError, match="is a segmented dataset written by lerobot-maseil.*kitchen dataset"):
        claim_output_dir(ours, "kitchen dataset", overwrite=True)
    (tmp_path / "empty").mkdir()
    assert claim_output_dir(tmp_path / "empty", "kitchen dataset", overwrite=True)
    assert (foreign / "thesis.tex").read_text() == "years of work"


def test_scratch_left_by_a_killed_run_is_removed_by_the_next_run_on_the_same_target(tmp_path):
    import subprocess

    gone = subprocess.Popen(["true"])
    gone.wait()  # a process id that no longer runs
    target = tmp_path / "out"
    stale = [
        tmp_path / f".out.tmp-{gone.pid}-0123abcd",
        tmp_path / ".out.tmp-deadbeef",  # today's and older names
        tmp_path / f".out.old-{gone.pid}-89abcdef",
        tmp_path / f".out.subset-{gone.pid}-00000000",
    ]
    live = tmp_path / f".out.tmp-{os.getppid()}-fedcba98"  # a run still going (our parent is alive)
    other = tmp_path / f".other.tmp-{gone.pid}-0123abcd"  # another target's
    for path in (*stale, live, other):
        path.mkdir()
        (path / "half").write_text("x")
    with replaced_directory(target, "k") as tmp:
        tmp.mkdir()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["out", live.name, other.name])
