"""One way for every command to end on bad input: a short message and exit code 2, the traceback on request
(and on Ctrl-C: one line, exit code 130); and to warn: ``prog: warning: ...`` on one line, not Python's source
line of the call that warned.

``--debug`` on the command line or ``COME_DEBUG=1`` in the environment re-raises the error instead, so
its traceback is shown, and keeps Python's warning format (file, line and source).
"""

from __future__ import annotations

import os
import pickle
import sys
import warnings
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager

__all__ = [
    "DEBUG_ENV", "DEBUG_FLAG", "EXPECTED_ERRORS", "INTERRUPTED", "UsageError", "command_warnings", "debug_requested",
    "run_command",
]

DEBUG_ENV = "COME_DEBUG"
DEBUG_FLAG = "--debug"
INTERRUPTED = 130
"""Exit code after Ctrl-C (128 + SIGINT, as shells report it)."""


class UsageError(ValueError):
    """Bad input the user can fix; its message says what is wrong and what to do."""


EXPECTED_ERRORS: tuple[type[BaseException], ...] = (
    ValueError,  # includes CacheError, UsageError and the checks of every stage
    OSError,  # missing files, permissions, a full disk (CacheWriteError)
    RuntimeError,  # CheckpointError, torch's own load and device errors
    pickle.UnpicklingError,
    EOFError,
    FloatingPointError,  # a training loss that became inf or NaN (the message says what to lower)
)
"""What a command turns into a message; anything else is a bug and keeps its traceback."""


def debug_requested(argv: Sequence[str] = ()) -> bool:
    """Whether the user asked for tracebacks (``--debug`` in ``argv`` or ``COME_DEBUG`` set and not 0)."""
    return DEBUG_FLAG in argv or os.environ.get(DEBUG_ENV, "") not in ("", "0")


def _message(err: BaseException) -> str:
    """The error's own text, or its type's name when it has none."""
    text = err.args[0] if isinstance(err, KeyError) and err.args else err  # str(KeyError) adds quotes
    return str(text).strip() or type(err).__name__


@contextmanager
def command_warnings(prog: str) -> Iterator[None]:
    """Warnings shown as ``prog: warning: message`` while it lasts; a category other than the two meant for users
    (UserWarning and its kin, FutureWarning) named first."""
    def one_line(message, category, filename, lineno, line=None) -> str:
        kind = "" if issubclass(category, (UserWarning, FutureWarning)) else f"{category.__name__}: "
        return f"{prog}: warning: {kind}{message}\n"

    saved, warnings.formatwarning = warnings.formatwarning, one_line
    try:
        yield
    finally:
        warnings.formatwarning = saved


def run_command(
    prog: str,
    body: Callable[[list[str]], int | None],
    argv: Sequence[str] | None = None,
    code: int = 2,
    expected: tuple[type[BaseException], ...] = EXPECTED_ERRORS,
) -> int:
    """Run ``body(argv)`` (``--debug`` removed); an expected error becomes ``prog: error: ...`` and ``code``."""
    args = list(sys.argv[1:] if argv is None else argv)
    debug = debug_requested(args)
    args = [a for a in args if a != DEBUG_FLAG]
    try:
        if debug:
            return body(args) or 0
        with command_warnings(prog):
            return body(args) or 0
    except expected as err:
        if debug:
            raise
        print(f"{prog}: error: {_message(err)}", file=sys.stderr)
        print(f"({prog}: run with {DEBUG_FLAG} or {DEBUG_ENV}=1 to see the traceback)", file=sys.stderr)
        return code
    except KeyboardInterrupt:
        if debug:
            raise
        print(f"{prog}: interrupted", file=sys.stderr)
        return INTERRUPTED
