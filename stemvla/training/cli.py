"""How an entry point ends: one ``error:`` line and exit status 2 for a user error, the resume line
and ``128 + signal number`` for a run stopped by a signal."""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any

from stemvla._checks import StemVLAInputError
from stemvla.training.signals import StopRequested


def run_cli(main: Callable[[list[str]], Any], argv: list[str] | None = None) -> None:
    """Run ``main(argv)``; user errors (bad config, data, checkpoint) end with one ``error:`` line
    and exit status 2; a run stopped by a signal (:class:`StopRequested`) with its resume line and
    ``128 + signal number`` (130 for SIGINT / Ctrl-C, 143 for SIGTERM).

    Example:
        >>> # if __name__ == "__main__": run_cli(main)
    """
    argv = sys.argv[1:] if argv is None else argv
    try:
        code = main(argv)
    except (StemVLAInputError, FileNotFoundError) as exc:
        text = " ".join(str(exc).split()) or type(exc).__name__
        print(f"error: {text}", file=sys.stderr)
        raise SystemExit(2) from None
    except StopRequested as exc:
        print(str(exc), file=sys.stderr, flush=True)
        raise SystemExit(exc.exit_code) from None
    except KeyboardInterrupt:
        print("interrupted (the last checkpoint is the one checkpoints/LATEST names)", file=sys.stderr)
        raise SystemExit(130) from None
    raise SystemExit(int(code or 0))
