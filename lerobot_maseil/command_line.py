"""How every lerobot-maseil command ends on an error: one line on stderr and exit status 1, the traceback
only when asked for (`--debug` anywhere on the command line, or LEROBOT_MASEIL_DEBUG=1). A tool's `main(argv)`
raises as any library function does; its console script is `cli`, which runs `main` through `run_command`."""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Sequence

DEBUG_FLAG = "--debug"
DEBUG_ENV = "LEROBOT_MASEIL_DEBUG"


def debug_requested(argv: Sequence[str]) -> bool:
    return DEBUG_FLAG in argv or os.environ.get(DEBUG_ENV, "").strip().lower() not in ("", "0", "false", "no")


def run_command(main: Callable[[list[str]], object], prog: str, argv: Sequence[str] | None = None) -> None:
    """Run `main` on the command line (less `--debug`); an exception becomes `<prog>: error: <message>`."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = debug_requested(argv)
    try:
        main([a for a in argv if a != DEBUG_FLAG])
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        raise SystemExit(130) from None
    except Exception as e:  # noqa: BLE001  (every error a user can meet gets its one line)
        if debug:
            raise
        message = " ".join(str(e).split()) or type(e).__name__
        print(
            f"{prog}: error: {message} ({type(e).__name__}; {DEBUG_FLAG} or {DEBUG_ENV}=1 shows the traceback)",
            file=sys.stderr,
        )
        raise SystemExit(1) from None
