"""How every focuspool command ends: the same exit codes and the same way of reporting.

- 0: done.
- 2: a problem the user can fix (a bad flag value or config field, a missing or malformed
  file, a port already taken): one line on stderr, ``<prog>: error: <what>``, no traceback.
  Those are the ``ValueError`` family (every configuration, bundle, checkpoint and demo-file
  error of this project derives from it) and ``OSError``.
- 1: anything else is a bug: Python's own traceback is printed, nothing is swallowed.
- 130: interrupted (Ctrl-C).
- A command may define further codes of its own for outcomes that are not errors (for
  example focuspool-sim's 3, "episodes failed"); its ``--help`` says so.

``--debug`` (or ``FOCUSPOOL_DEBUG=1``) adds the traceback to user errors too.
"""

from __future__ import annotations

import argparse
import os
import sys
import traceback
from typing import Callable

EXIT_OK = 0
EXIT_BUG = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, OSError)


def add_debug_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--debug", action="store_true",
                        help="print the traceback of errors too (also FOCUSPOOL_DEBUG=1)")


def run_cli(prog: str, body: Callable[[], int | None], debug: bool = False) -> int:
    """Run a command's body and turn its outcome into an exit code (see the module doc)."""
    try:
        code = body()
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except USER_ERRORS as exc:
        if debug or os.environ.get("FOCUSPOOL_DEBUG", "") not in ("", "0"):
            traceback.print_exc()
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    return EXIT_OK if code is None else int(code)
