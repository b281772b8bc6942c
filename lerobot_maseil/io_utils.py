"""What the tools write: whole or not at all, never over their inputs, never over what they did not write.

Files go to a temporary file beside the target, then are renamed over it. Output directories are built in a
temporary sibling named after the target and the writing process (`.<name>.tmp-<pid>-<tag>`), carry a
marker file naming what kind of output they are, and replace an existing directory only when asked to and
only when that directory carries the same marker (or is empty). Scratch siblings left by a killed run
(its process is gone) are removed by the next run on the same target.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
import uuid
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from lerobot_maseil import __version__

OUTPUT_MARKER = ".lerobot_maseil_output.json"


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


def output_kind(directory: str | Path) -> str | None:
    """The kind of output recorded in `directory`'s marker (None: no readable marker)."""
    try:
        return json.loads((Path(directory) / OUTPUT_MARKER).read_text()).get("kind")
    except (OSError, ValueError, AttributeError):
        return None


def _overlap(a: Path, b: Path) -> bool:
    return a == b or a in b.parents or b in a.parents


def claim_output_dir(
    out: str | Path,
    kind: str,
    *,
    overwrite: bool,
    inputs: Mapping[str, str | Path | None] | None = None,
    flag: str = "--output_dir",
) -> Path:
    """Check, before any work is done, that `out` may become an output directory of `kind`; returns it resolved.

    Refused: an `out` equal to, inside, or a parent of any existing path in `inputs` ({flag: path}; a path
    that does not exist, such as a hub id, cannot be hit); an existing `out` without `overwrite`; with
    `overwrite`, an existing `out` that is a file or a non-empty directory without this kind's marker,
    since replacing it would delete something no lerobot-maseil tool of this kind wrote."""
    out = Path(out).resolve()
    for input_flag, path in (inputs or {}).items():
        if path is None or not Path(path).exists():
            continue
        source = Path(path).resolve()
        if _overlap(out, source):
            where = "is" if out == source else "contains" if out in source.parents else "lies inside"
            raise ValueError(
                f"{flag}={out} {where} the input {input_flag}={source}: writing there would "
                f"{'delete or change' if out == source or out in source.parents else 'change'} that input; "
                "choose an output directory outside it"
            )
    if not (out.exists() or out.is_symlink()):
        return out
    if not overwrite:
        raise FileExistsError(f"{flag}={out} already exists; pass --overwrite (overwrite=True in Python) to replace it")
    if not out.is_dir() or out.is_symlink():
        raise FileExistsError(
            f"{flag}={out} exists and is not a directory; --overwrite replaces only a previous "
            f"{kind} directory: remove it yourself or choose another path"
        )
    found = output_kind(out)
    if found != kind and any(out.iterdir()):
        what = (
            f"a {found} written by lerobot-maseil" if found else f"not written by lerobot-maseil (no {OUTPUT_MARKER})"
        )
        raise FileExistsError(
            f"{flag}={out} exists and is {what}; --overwrite replaces only a previous {kind} directory. "
            "Remove it yourself or choose another path"
        )
    return out


_SCRATCH = re.compile(r"\.(?P<name>.+)\.(?:tmp|old|subset)-(?:(?P<pid>\d+)-)?[0-9a-f]{8}$")


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def scratch_sibling(target: str | Path, purpose: str) -> Path:
    """A fresh path beside `target` for a temporary directory of this process (`purpose`: tmp, old, subset)."""
    target = Path(target)
    return target.parent / f".{target.name}.{purpose}-{os.getpid()}-{uuid.uuid4().hex[:8]}"


def remove_stale_scratch(target: str | Path) -> list[Path]:
    """Remove the scratch siblings of `target` whose writing process is gone (or unknown: written before
    scratch names carried the process id); returns what was removed."""
    target = Path(target)
    if not target.parent.is_dir():
        return []
    removed = []
    for path in target.parent.iterdir():
        match = _SCRATCH.fullmatch(path.name)
        if not match or match["name"] != target.name:
            continue
        pid = match["pid"]
        if pid is not None and (int(pid) == os.getpid() or _process_alive(int(pid))):
            continue
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)
        removed.append(path)
    return removed


@contextmanager
def replaced_directory(target: str | Path, kind: str | None = None) -> Iterator[Path]:
    """Yield a fresh temporary path beside `target` to build a whole directory in (not created, since tools
    such as LeRobotDataset.create insist on creating it). When the block ends without error the new directory,
    with a marker naming `kind` when given, replaces `target`, an old one being removed only after the swap;
    on error `target` is left as it was. Scratch directories of earlier killed runs on `target` are removed
    first. Whether `target` may be replaced is `claim_output_dir`'s question, asked before the work."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_scratch(target)
    tmp = scratch_sibling(target, "tmp")
    try:
        yield tmp
        if kind is not None:
            tmp.mkdir(exist_ok=True)
            marker = {"kind": kind, "written_by": f"lerobot_maseil {__version__}"}
            (tmp / OUTPUT_MARKER).write_text(json.dumps(marker) + "\n")
        old = scratch_sibling(target, "old")
        if target.exists():
            target.rename(old)
        tmp.rename(target)
        shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
