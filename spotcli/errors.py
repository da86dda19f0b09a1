"""The exception types of spotcli, and the exit code each maps to.

Every library error is a :class:`SpotcliError` whose ``str()`` is one readable
line naming the file or parameter and the problem. The CLI maps the class to an
exit code in one place (:data:`EXIT_CODES`) and a library parameter name to its
flag (``threshold`` → ``--threshold``).

Exit codes, the same for every command:

- 0: every input was processed (FAILED spots are data, flagged and counted);
- 1: finished, but inputs were skipped (each named);
- 2: usage error, nothing written (bad option, parameter, config, missing
  input / calibration / positions file, empty folder, unusable output path);
- 3: internal error (a bug); one line, ``SPOTCLI_DEBUG=1`` shows the traceback;
- 130: interrupted (Ctrl-C / SIGTERM); what was done is kept in a partial file.
"""

from __future__ import annotations

import os

EXIT_OK, EXIT_SKIPPED, EXIT_USAGE, EXIT_INTERNAL, EXIT_INTERRUPTED = 0, 1, 2, 3, 130


def one_line(text: object, limit: int = 300) -> str:
    """Collapse ``text`` to one line of at most ``limit`` characters."""
    s = " ".join(str(text).split())
    return s if len(s) <= limit else s[: limit - 3] + "..."


class SpotcliError(Exception):
    """Base class. ``where`` is a file path or parameter name (or ``None``);
    ``str(e) == f"{where}: {problem}"``."""

    def __init__(self, where: str | os.PathLike | None, problem: str):
        self.where = None if where is None else os.fspath(where)
        self.problem = one_line(problem)
        super().__init__(self.where, self.problem)

    def __str__(self) -> str:
        return self.problem if self.where is None else f"{self.where}: {self.problem}"


class InputError(SpotcliError):
    """An input path or file that cannot be used (missing, empty folder, unreadable)."""

    @property
    def file(self) -> str | None:
        return self.where


class ParameterError(SpotcliError, ValueError):
    """A bad argument; ``where`` is the library parameter name (``threshold``,
    ``window``, or ``param:sigma`` for a method parameter)."""

    @property
    def param(self) -> str | None:
        return self.where


class ConfigError(SpotcliError):
    """A bad config file or value in it; ``where`` is the config file."""


class OutputError(SpotcliError):
    """An output that cannot be written (directory, full disk, too large)."""


class CalibrationError(SpotcliError):
    """A calibration / positions file that cannot be used."""


class Interrupted(SpotcliError):
    """The run was interrupted; ``where`` names the partial output (if any)."""


#: The one mapping from error class to exit code (most specific class first).
EXIT_CODES: dict[type, int] = {Interrupted: EXIT_INTERRUPTED, SpotcliError: EXIT_USAGE}


def exit_code(exc: BaseException) -> int:
    """The exit code for ``exc``: :data:`EXIT_CODES`, 130 for KeyboardInterrupt,
    :data:`EXIT_INTERNAL` for anything else."""
    if isinstance(exc, KeyboardInterrupt):
        return EXIT_INTERRUPTED
    for cls, code in EXIT_CODES.items():
        if isinstance(exc, cls):
            return code
    return EXIT_INTERNAL
