"""From an exception to one line on stderr and an exit code (the one place).

Library errors name a parameter (``threshold``, ``param:sigma``); here the
name becomes the flag the user typed (``--threshold``, ``--param sigma``).
Exit codes come from :func:`spotcli.errors.exit_code`.
"""

from __future__ import annotations

import click

from spotcli.errors import (
    EXIT_INTERNAL,
    EXIT_INTERRUPTED,
    EXIT_USAGE,
    ParameterError,
    SpotcliError,
    exit_code,
)

#: execute()/library keyword -> CLI flag, where the two differ
FLAG_OF = {
    "fmt": "--format",
    "tune_inputs": "--tune-frames",
    "params": "--param",
    "inputs": "INPUTS",
}


class PipeClosed(Exception):
    """stdout was closed by the reader (``| head``): end quietly with 0."""


def flag_for(name: str, options: dict | None = None) -> str:
    """``threshold`` → ``--threshold``; ``param:sigma`` → ``--param sigma``."""
    if name.startswith("param:"):
        return f"--param {name.split(':', 1)[1]}"
    opt = (options or {}).get(name)
    if isinstance(opt, click.Option):
        longs = [o for o in opt.opts if o.startswith("--")]
        return longs[0] if longs else opt.opts[0]
    if name in FLAG_OF:
        return FLAG_OF[name]
    from spotcli.settings import BY_NAME

    if name in BY_NAME:
        return BY_NAME[name].flag
    return "--" + name.replace("_", "-") if name.isidentifier() else name


def _hint(p) -> str:
    if isinstance(p, click.Option):
        longs = [o for o in p.opts if o.startswith("--")]
        return longs[0] if longs else p.opts[0]
    return p.human_readable_name


def _click_message(exc: click.ClickException) -> str:
    """click's usage errors in the ``<flag>: <problem>`` form."""
    if isinstance(exc, click.NoSuchOption):
        near = (
            f" (did you mean {', '.join(sorted(exc.possibilities))}?)" if exc.possibilities else ""
        )
        return f"{exc.option_name}: no such option{near}"
    if isinstance(exc, click.MissingParameter) and exc.param is not None:
        kind = "argument" if isinstance(exc.param, click.Argument) else "option"
        return f"{_hint(exc.param)}: missing {kind}"
    if isinstance(exc, click.BadParameter) and not isinstance(exc, click.MissingParameter):
        p = exc.param
        if isinstance(p, click.Option):
            longs = [o for o in p.opts if o.startswith("--")]
            return f"{longs[0] if longs else p.opts[0]}: {exc.message}"
        if isinstance(p, click.Argument):
            return f"{p.human_readable_name}: {exc.message}"
        if exc.param_hint:
            hint = exc.param_hint
            hint = hint if isinstance(hint, str) else " / ".join(hint)
            return f"{hint}: {exc.message}"
    return exc.format_message()


def describe(exc: BaseException) -> tuple[str, int]:
    """``(one line without 'Error: ', exit code)`` for any exception."""
    if isinstance(exc, ParameterError) and exc.where is not None:
        flag = flag_for(exc.where, getattr(exc, "cli_options", None))
        return f"{flag}: {exc.problem}", exit_code(exc)
    if isinstance(exc, SpotcliError):
        return str(exc), exit_code(exc)
    if isinstance(exc, click.ClickException):
        return _click_message(exc), EXIT_USAGE
    if isinstance(exc, KeyboardInterrupt):
        return "interrupted", EXIT_INTERRUPTED
    if isinstance(exc, OSError) and exc.filename is not None:
        return f"{exc.filename}: {(exc.strerror or str(exc)).lower()}", EXIT_USAGE
    if isinstance(exc, ValueError):  # a library check not yet a ParameterError
        from spotcli.errors import one_line

        return one_line(exc), EXIT_USAGE
    if isinstance(exc, MemoryError):
        return "out of memory (try fewer --jobs or a smaller --window)", EXIT_INTERNAL
    from spotcli.errors import one_line

    return (
        f"internal error: {type(exc).__name__}: {one_line(exc)} "
        "(a bug: rerun with SPOTCLI_DEBUG=1 and report the traceback)",
        EXIT_INTERNAL,
    )
