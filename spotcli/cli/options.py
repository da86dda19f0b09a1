"""Option bundles shared by the commands, generated from :mod:`spotcli.settings`.

Click only parses here (int, float, a choice); ranges and relations are
checked once, by :class:`spotcli.settings.Settings`, whose
:class:`~spotcli.errors.ParameterError` the CLI turns into the flag's name.
"""

from __future__ import annotations

import math

import click

from spotcli.io.tables import FORMATS as TABLE_FORMATS
from spotcli.settings import HDU, PATH, SETTINGS, WINDOW, Setting


class FiniteFloat(click.FloatRange):
    """A float in a range that is also finite (click's FloatRange lets NaN and inf through)."""

    def convert(self, value, param, ctx):
        rv = super().convert(value, param, ctx)
        if not math.isfinite(rv):
            self.fail(f"must be a finite number, got {value}", param, ctx)
        return rv

    def _describe_range(self) -> str:
        if self.min is None and self.max is None:
            return "finite"  # click would print 'x<=None'
        return super()._describe_range()


class NOrAuto(click.ParamType):
    """An integer or ``auto`` (range checked by the library)."""

    def __init__(self, name: str = "N|auto"):
        self.name = name

    def convert(self, value, param, ctx):
        if isinstance(value, int) or str(value).strip().lower() == "auto":
            return value if isinstance(value, int) else "auto"
        try:
            return int(str(value).strip())
        except ValueError:
            self.fail(f"expected an integer or 'auto', got '{value}'", param, ctx)


def _click_type(s: Setting):
    if s.bounds.choices is not None:
        return click.Choice([str(c) for c in s.bounds.choices])
    if s.type is PATH:
        return click.Path(dir_okay=False)
    if s.type is WINDOW:
        return NOrAuto("N|auto")
    if s.type is HDU:
        return click.STRING
    return {int: click.INT, float: click.FLOAT, str: click.STRING}[s.type]


def setting_option(s: Setting, help: str | None = None):
    """The click option of setting ``s`` (plus hidden options for its aliases)."""
    text = help or s.help
    rng = s.bounds.describe() if s.bounds.choices is None else ""
    if rng:
        text += f" [{rng}]"
    if s.type is bool:
        decl = f"{s.flag}/--no-{s.flag[2:]}" if s.pair else s.flag
        opt = click.option(
            decl, s.name, is_flag=True, default=s.default, show_default=s.pair, help=text
        )
    else:
        opt = click.option(
            s.flag,
            s.name,
            type=_click_type(s),
            default=s.default,
            show_default=s.default is not None,
            metavar=s.metavar,
            help=text,
        )
    aliases = [
        click.option(a, f"{s.name}__alias_{i}", type=_click_type(s), default=None, hidden=True)
        for i, a in enumerate(s.aliases)
    ]

    def deco(f):
        for a in aliases:
            f = a(f)
        return opt(f)

    return deco


def merge_aliases(kwargs: dict) -> dict:
    """Fold the hidden alias options (``--pixel-um``) into their setting, in place."""
    for key in [k for k in kwargs if "__alias_" in k]:
        value = kwargs.pop(key)
        name = key.split("__alias_")[0]
        if value is not None and kwargs.get(name) is None:
            kwargs[name] = value
    return kwargs


def settings_options(*groups: str):
    """Decorate a command with the options of the settings in ``groups``."""
    chosen = [s for s in SETTINGS if s.group in groups]

    def deco(f):
        for s in reversed(chosen):
            f = setting_option(s)(f)
        return f

    return deco


#: every command that reads frames: how they are read, detection, camera model
detection_options = settings_options("input", "detection", "camera")


def explicit_settings(ctx: click.Context, settings: dict) -> list[str]:
    """The settings the user gave (command line or config file), so that the
    others may take a method's preferred value (iso11146: global background,
    no hot-pixel masking) and only given values are checked against the frame."""
    from click.core import ParameterSource

    given = {
        p.name.split("__alias_")[0]
        for p in ctx.command.params
        if p.name and ctx.get_parameter_source(p.name) not in (None, ParameterSource.DEFAULT)
    }
    return sorted(given & set(settings))


def settings_from(kwargs: dict, *groups: str) -> dict:
    """Pop the settings of ``groups`` (default: all) out of ``kwargs``; the
    validated values as a dict (ParameterError naming the setting)."""
    from dataclasses import asdict

    from spotcli.settings import Settings

    merge_aliases(kwargs)
    names = [s.name for s in SETTINGS if not groups or s.group in groups]
    values = {k: kwargs.pop(k) for k in names if k in kwargs}
    checked = asdict(Settings(**values))
    return {k: checked[k] for k in values}


def quiet_option(help: str = "No progress bar or summary."):
    return click.option("-q", "--quiet", is_flag=True, default=False, help=help)


def verbose_option(f):
    return click.option(
        "-v",
        "--verbose",
        is_flag=True,
        default=False,
        help="Diagnostics on stderr (debug: lines: per-frame background, noise, threshold).",
    )(f)


def output_option(help: str = "Output table ('-' = stdout, CSV).", **kw):
    if kw.get("required"):
        kw.pop("default", None)  # click >= 8.2: an explicit default=None counts as given
        return click.option("-o", "--output", help=help, **kw)
    kw.setdefault("default", "-")
    return click.option("-o", "--output", help=help, show_default=kw["default"] is not None, **kw)


def format_option(f):
    return click.option(
        "--format",
        "fmt",
        type=click.Choice(TABLE_FORMATS),
        default=None,
        help="Table format (default: from the output's extension; CSV for stdout).",
    )(f)


def output_options(f):
    """``-o/--output``, ``--format``, ``-q/--quiet``, ``-v/--verbose``."""
    for deco in (verbose_option, quiet_option(), format_option, output_option()):
        f = deco(f)
    return f


def method_option(**kw):
    return click.option("-m", "--method", **kw)


def method_names() -> list[str]:
    from spotcli.centroid.registry import methods

    return sorted(methods())


def algorithm_option():
    """``-m/--method`` of the commands that centroid frames (``centroid``, ``watch``):
    a registered method, default ``cg``."""
    return method_option(
        type=click.Choice(method_names()),
        default="cg",
        show_default=True,
        help="Centroid algorithm (see 'spotcli methods').",
    )


def params_option(help: str = "Method parameter KEY=VALUE, repeatable (see 'spotcli methods')."):
    return click.option("-p", "--param", "params", multiple=True, metavar="KEY=VALUE", help=help)


def methods_option(help: str):
    return click.option("--methods", metavar="M1,M2,...", help=help)


def radius_option(help: str):
    return click.option(
        "--radius",
        type=FiniteFloat(0, min_open=True),
        default=1.0,
        show_default=True,
        help=help,
    )


def force_option(f):
    return click.option(
        "--force", is_flag=True, default=False, help="Apply a calibration made for another method."
    )(f)


def model_option(help: str, **kw):
    return click.option("--model", type=click.Choice(["harmonic", "lut"]), help=help, **kw)


def plot_option(help: str):
    return click.option("--plot", help=help)


def run_options(f):
    """Scale-out and time/sky options of ``centroid``/``detect`` (keyword names of
    :func:`spotcli.pipeline.execute`)."""
    opts = [
        click.option(
            "--jobs",
            type=NOrAuto("N|auto"),
            metavar="N|auto",
            default="auto",
            show_default=True,
            help="Worker processes (auto: one per core; 1: in this process).",
        ),
        click.option(
            "--scheduler",
            metavar="ADDR|local",
            default=None,
            help="Run on a dask cluster: scheduler address, or 'local' for a local cluster.",
        ),
        click.option(
            "--regions",
            type=click.Path(dir_okay=False),
            default=None,
            help="Also write a ds9 region file of the spots (1-based, as ds9 counts).",
        ),
        click.option(
            "--frame-rate",
            type=float,
            default=None,
            metavar="HZ",
            help="Frame rate, for a time_s column when the frames carry no time.",
        ),
        click.option(
            "--wcs/--no-wcs",
            default=True,
            show_default=True,
            help="Add ra, dec from the FITS WCS when there is one.",
        ),
    ]
    for o in reversed(opts):
        f = o(f)
    return f


def tune_option(f):
    """``--tune-frames`` (hidden old name ``--calibration-frames``)."""
    f = click.option("--calibration-frames", "tune_frames_old", multiple=True, hidden=True)(f)
    return click.option(
        "--tune-frames",
        "tune_frames",
        multiple=True,
        metavar="PATH",
        help="Frames to tune method parameters on (e.g. the tc template sigma); "
        "default: the run's own frames.",
    )(f)


def size_type(ctx, param, value):
    """``WIDTHxHEIGHT`` → ``(height, width)``."""
    try:
        w, h = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"expected WIDTHxHEIGHT, got '{value}'") from None
    if w < 1 or h < 1:
        raise click.BadParameter(f"size must be positive, got '{value}'")
    return h, w


__all__ = ["TABLE_FORMATS", "detection_options", "settings_from", "setting_option"]
