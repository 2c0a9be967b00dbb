"""What every ``lfh`` entry point does around its sub-command: logging, exit codes, errors."""

from __future__ import annotations

import argparse
import logging
import sys


def run_parsed(prog: str, args: argparse.Namespace) -> int:
    """Run ``args.func(args)`` with logging set up; the exit code.

    Exit codes: the command's own (0 by default), 2 for an
    :class:`~lfh_casadi.errors.LfhError` (its message on stderr, no
    traceback), 130 for Ctrl-C.
    """
    from lfh_casadi.errors import LfhError

    logging.basicConfig(level=logging.DEBUG if getattr(args, "verbose", False) else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except LfhError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
