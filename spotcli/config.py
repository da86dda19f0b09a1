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
or ``-`` (``read-noise`` = ``read_noise``).
"""

from __future__ import annotations

import os

DEFAULT_NAME = "spotcli.toml"
CAMERA_KEYS = ("gain", "read_noise", "offset", "saturation", "pixel_size")


class ConfigError(Exception):
    pass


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
        raise ConfigError(f"{path}: config file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None


def default_map(cfg: dict, commands: dict[str, set[str]], path: str) -> dict:
    """Turn a config into click's ``default_map`` ``{command: {param: value}}``.

    ``commands`` maps each command name to its parameter names. Unknown
    sections or keys are errors (a typo must not be silently ignored)."""
    out: dict[str, dict] = {name: {} for name in commands}
    camera = {k.replace("-", "_"): v for k, v in cfg.get("camera", {}).items()}
    for key in camera:
        if key not in CAMERA_KEYS:
            raise ConfigError(
                f"{path}: unknown key '{key}' in [camera] (known: {', '.join(CAMERA_KEYS)})"
            )
    for name, params in commands.items():
        out[name].update({k: v for k, v in camera.items() if k in params})
    for section, values in cfg.items():
        if section == "camera":
            continue
        if section not in commands or not isinstance(values, dict):
            raise ConfigError(
                f"{path}: unknown section [{section}] (known: camera, {', '.join(commands)})"
            )
        for key, value in values.items():
            k = key.replace("-", "_")
            if k not in commands[section]:
                raise ConfigError(f"{path}: [{section}] has no option '{key}'")
            out[section][k] = value
    return out
