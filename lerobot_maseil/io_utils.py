"""Files are written whole or not at all: to a temporary file beside the target, then renamed over it."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


@contextmanager
def replaced_file(target: str | Path, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path beside `target` to write the whole file to; when the block ends without error
    it is renamed over `target` (with the permissions of a normally created file, which mkstemp's 0600 is
    not), on error it is removed and `target` is left as it was."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=suffix, dir=target.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, target)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_text_atomic(path: str | Path, text: str) -> Path:
    with replaced_file(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_json_atomic(path: str | Path, data: Any) -> Path:
    return write_text_atomic(path, json.dumps(data, indent=2, sort_keys=False) + "\n")


@contextmanager
def replaced_directory(target: str | Path) -> Iterator[Path]:
    """Yield a fresh temporary path beside `target` to build a whole directory in (not created, since tools
    such as LeRobotDataset.create insist on creating it). When the block ends without error the new directory
    replaces `target`, an old one being removed only after the swap; on error `target` is left as it was."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tag = uuid.uuid4().hex[:8]
    tmp = target.parent / f".{target.name}.tmp-{tag}"
    try:
        yield tmp
        old = target.parent / f".{target.name}.old-{tag}"
        if target.exists():
            target.rename(old)
        tmp.rename(target)
        shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
