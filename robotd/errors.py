"""Errors that reach a user as one clear line each, never as a traceback."""

from __future__ import annotations

from collections.abc import Sequence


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
