"""Error types and the one-line reporting the ``uq4r`` command line gives them.

A *user error* (bad option, bad file, clashing paths, bad config value) prints one line
``uq4r <command>: error: <message>`` on stderr and exits with code 2; ``uq4r --debug ...`` or
``UQ4R_DEBUG=1`` re-raises instead, for the full traceback. A stopped or failed training run
(:class:`RunStopped`, :class:`NonFiniteLossError`) also prints one line, with its own code.
This module imports nothing heavy: ``uq4r --help`` loads it.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Iterable

__all__ = ["UserError", "RunStopped", "NonFiniteLossError", "USER_ERRORS", "debug_enabled", "error_line", "run_cli"]


class UserError(ValueError):
    """A problem with the user's input, options or paths; reported as one line, exit code 2."""


def check_at_least(values: Iterable[tuple[str, float | None, float]]) -> None:
    """(flag, value, minimum) triples -> UserError naming the first value below its minimum (None = not given)."""
    for flag, v, lo in values:
        if v is not None and v < lo:
            raise UserError(f"{flag} must be >= {lo}, got {v}")


class RunStopped(RuntimeError):
    """Training stopped on request (a signal) after saving its checkpoint; ``exit_code`` is 128 + signal."""

    def __init__(self, message: str, exit_code: int = 1) -> None:
        super().__init__(message)
        self.exit_code = int(exit_code)


class NonFiniteLossError(RuntimeError):
    """The training loss became NaN or inf; the last finite checkpoint is kept; exit code 1."""

    exit_code = 1


# Built-in types the project raises for bad input (config typos raise KeyError / TypeError
# from the registry; missing files FileNotFoundError); an unexpected RuntimeError stays a traceback.
USER_ERRORS: tuple[type[BaseException], ...] = (
    UserError,
    ValueError,
    KeyError,
    TypeError,
    FileNotFoundError,
    FileExistsError,
    NotADirectoryError,
    IsADirectoryError,
    PermissionError,
)


def debug_enabled() -> bool:
    """True when ``UQ4R_DEBUG`` is set to anything but '' or '0' (``uq4r --debug`` sets it)."""
    return os.environ.get("UQ4R_DEBUG", "") not in ("", "0")


def error_line(err: BaseException) -> str:
    """The message of ``err`` on one line (KeyError without its repr quotes)."""
    msg = err.args[0] if isinstance(err, KeyError) and err.args else err
    text = " ".join(str(msg).split())
    return text or type(err).__name__


def run_cli(prog: str, fn: Callable[[], int | None]) -> int:
    """Run a command body; user errors -> one stderr line + 2, stopped runs -> one line + their code."""
    try:
        return int(fn() or 0)
    except (RunStopped, NonFiniteLossError) as err:
        if debug_enabled():
            raise
        print(f"{prog}: {error_line(err)}", file=sys.stderr)
        return err.exit_code
    except USER_ERRORS as err:
        if debug_enabled():
            raise
        print(f"{prog}: error: {error_line(err)}", file=sys.stderr)
        return 2
    except OSError as err:  # disk full, permissions on the way: not the user's input, but no bug either
        if debug_enabled():
            raise
        print(f"{prog}: error: {error_line(err)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        if debug_enabled():
            raise
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
