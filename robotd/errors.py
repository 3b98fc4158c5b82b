"""Errors that reach a user as one clear line each, never as a traceback."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import IO


class RobotdError(Exception):
    """An error robotd reports to its user; `exit_code` is what the CLI exits with."""

    exit_code = 1


class ConfigError(RobotdError):
    """One or more problems in a configuration; each is a line `source: dotted.key: what`."""

    exit_code = 2

    def __init__(self, problems: Sequence[str]) -> None:
        self.problems = list(problems)
        super().__init__("\n".join(self.problems))


class InputError(RobotdError):
    """A bad file, command-line value or message given to a tool."""

    exit_code = 2


class HardwareError(RobotdError):
    """The GPIO backend could not be opened (missing library, daemon not running)."""

    exit_code = 3


def open_input(path: str | Path, *, expected: str) -> IO[bytes]:
    """Open a file a user named for reading (binary); InputError says why it cannot be.

    `expected` names what the file should be, e.g. ``"an MCAP recording"``.
    """
    p = Path(path)
    try:
        return p.open("rb")
    except FileNotFoundError:
        raise InputError(f"{p}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{p}: is a directory, expected {expected}") from None
    except OSError as e:
        raise InputError(f"{p}: cannot read: {e}") from None
