"""Config files: camera parameters and default options in TOML.

``--config FILE``, or ``spotcli.toml`` in the working folder when present::

    [camera]            # applies to every command that has these options
    gain = 2.0          # e-/ADU
    read_noise = 3.1    # e- RMS
    offset = 100        # ADU
    saturation = 4095   # ADU
    pixel_size = 5.5    # um

    [centroid]          # defaults for one command, keys are its option names
    method = "gf"
    threshold = 4
    window = 9

Command-line flags override the file. Keys use the option names with ``_``
or ``-`` (``read-noise`` = ``read_noise``). Every value is checked when the
file is read, like the flag it stands for; a bad one is a
:class:`ConfigError` naming the file, the section and the key.
"""

from __future__ import annotations

import os

from spotcli.errors import ConfigError, SpotcliError
from spotcli.settings import names

DEFAULT_NAME = "spotcli.toml"
#: keys of [camera]: the camera settings of spotcli.settings
CAMERA_KEYS = tuple(names("camera"))


__all__ = ["ConfigError", "apply_config", "default_map", "find_config", "load_config"]


def find_config(path: str | None) -> str | None:
    if path:
        return path
    return DEFAULT_NAME if os.path.isfile(DEFAULT_NAME) else None


def load_config(path: str) -> dict:
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(path, "config file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, f"not valid TOML ({exc})") from None


def default_map(cfg: dict, commands: dict[str, set[str]], path: str, convert=None) -> dict:
    """Turn a config into click's ``default_map`` ``{command: {param: value}}``.

    ``commands`` maps each command name to its parameter names. Unknown
    sections or keys are errors (a typo must not be silently ignored).
    ``convert(command, key, value)`` checks one value (raising SpotcliError or
    ValueError); the error is re-raised as :class:`ConfigError` naming ``path``,
    the section and the key."""
    out: dict[str, dict] = {name: {} for name in commands}
    camera = {k.replace("-", "_"): v for k, v in cfg.get("camera", {}).items()}
    for key in camera:
        if key not in CAMERA_KEYS:
            raise ConfigError(
                path, f"unknown key '{key}' in [camera] (known: {', '.join(CAMERA_KEYS)})"
            )
    for name, params in commands.items():
        for k, v in camera.items():
            if k in params:
                out[name][k] = _checked(convert, path, "camera", name, k, v)
    for section, values in cfg.items():
        if section == "camera":
            continue
        if section not in commands or not isinstance(values, dict):
            raise ConfigError(
                path, f"unknown section [{section}] (known: camera, {', '.join(commands)})"
            )
        for key, value in values.items():
            k = key.replace("-", "_")
            if k not in commands[section]:
                raise ConfigError(path, f"[{section}] has no option '{key}'")
            out[section][k] = _checked(convert, path, section, section, k, value)
    return out


def _checked(convert, path, section: str, command: str, key: str, value):
    if convert is None:
        return value
    try:
        return convert(command, key, value)
    except SpotcliError as exc:
        raise ConfigError(path, f"[{section}] {key}: {exc.problem}") from None
    except ValueError as exc:
        raise ConfigError(path, f"[{section}] {key}: {exc}") from None


def _toml_kind(value) -> str:
    """What a TOML value is, as a user would say it."""
    import datetime

    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int):
        return "an integer"
    if isinstance(value, float):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list | tuple):
        return "a list"
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, datetime.date | datetime.time):
        return "a date/time"
    return type(value).__name__


def type_mismatch(param, value) -> str | None:
    """Why the TOML ``value`` cannot stand for one value of the click option
    ``param`` (``"must be a number, got a list"``), or ``None``. Click would
    otherwise truncate ``2.5`` to an int, read ``true`` as 1.0 or crash on a list.
    A string is left to click (it parses ``"4"`` like the flag would)."""
    import click

    t = param.type
    if getattr(param, "is_flag", False) or isinstance(t, click.types.BoolParamType):
        want = "true or false"
        ok = isinstance(value, bool | str)
    elif isinstance(t, click.types.IntParamType):
        want = "an integer"
        ok = isinstance(value, str) or (
            isinstance(value, int | float)
            and not isinstance(value, bool)
            and float(value).is_integer()
        )
    elif isinstance(t, click.types.FloatParamType):
        want = "a number"
        ok = isinstance(value, int | float | str) and not isinstance(value, bool)
    elif t.name in ("N|auto",) or "auto" in (t.name or ""):
        want = "an integer or 'auto'"
        ok = isinstance(value, str) or (
            isinstance(value, int | float)
            and not isinstance(value, bool)
            and float(value).is_integer()
        )
    else:  # strings, choices, paths and the command's own types
        want = "a string" if isinstance(t, click.types.StringParamType | click.Path) else None
        ok = isinstance(value, str | int | float) and not isinstance(value, bool)
        if want is None:
            want = "a single value"
            ok = not isinstance(value, list | tuple | dict)
    if ok:
        return None
    return f"must be {want}, got {_toml_kind(value)}" + (
        f" ({value})" if isinstance(value, int | float) and not isinstance(value, bool) else ""
    )


def apply_config(ctx, path: str | None, commands: dict) -> str | None:
    """Load the config (``path`` or ./spotcli.toml), check every value against
    the click option of ``commands`` it sets, and install it as
    ``ctx.default_map``. Returns the path used (``None``: no config)."""
    import click

    path = find_config(path)
    if not path:
        return None
    params = {name: {p.name: p for p in cmd.params} for name, cmd in commands.items()}

    def convert(command, key, value):
        from spotcli.settings import BY_NAME

        param = params[command][key]
        multiple = getattr(param, "multiple", False) or (param.nargs or 1) != 1
        for item in value if multiple and isinstance(value, list) else [value]:
            problem = type_mismatch(param, item)
            if problem:
                raise ValueError(problem)
        try:
            if getattr(param, "multiple", False) and not isinstance(value, list | tuple):
                value = [value]
            v = param.type_cast_value(ctx, value)
        except click.BadParameter as exc:
            raise ValueError(exc.message) from None
        if key in BY_NAME:
            BY_NAME[key].coerce(v)
        return v

    ctx.default_map = default_map(
        load_config(path), {n: set(p) for n, p in params.items()}, path, convert
    )
    return path
