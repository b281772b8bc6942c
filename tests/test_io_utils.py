"""Whole-or-nothing writes: files and directories appear complete, with normal permissions, or not at all."""

from __future__ import annotations

import os

import pytest

from lerobot_maseil.io_utils import replaced_directory, replaced_file, write_json_atomic, write_text_atomic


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
