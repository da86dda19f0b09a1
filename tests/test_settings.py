"""spotcli.settings: the one declaration, what is generated from it, and the
function defaults that repeat it."""

from __future__ import annotations

import inspect
import math

import click
import pytest

from spotcli.errors import ParameterError
from spotcli.settings import BY_NAME, SETTINGS, Settings, check_frame, validate


def test_dataclass_fields_are_the_declaration():
    s = Settings()
    assert [f for f in s.__dataclass_fields__] == [d.name for d in SETTINGS]
    assert all(getattr(s, d.name) == d.default for d in SETTINGS)
    assert s.camera().gain == BY_NAME["gain"].default


def test_every_setting_is_an_option_of_centroid_with_its_default():
    from spotcli.cli import cli

    opts = {p.name: p for p in cli.commands["centroid"].params if isinstance(p, click.Option)}
    for d in SETTINGS:
        opt = opts[d.name]
        assert d.flag in opt.opts, d.name
        if d.type is bool and d.pair:
            assert opt.secondary_opts == [f"--no-{d.flag[2:]}"], d.name
        assert opt.default == d.default, d.name
        assert opt.help, d.name


@pytest.mark.parametrize(
    "values, where, problem",
    [
        ({"threshold": math.nan}, "threshold", "must be a finite number, got nan"),
        ({"threshold": 0}, "threshold", "must be > 0, got 0"),
        ({"gain": math.inf}, "gain", "must be a finite number, got inf"),
        ({"read_noise": -1.0}, "read_noise", "must be >= 0, got -1"),
        ({"min_area": 2.5}, "min_area", "expects an integer, got 2.5"),
        ({"min_area": 9, "max_area": 4}, "min_area", "9 is larger than the maximum area 4"),
        (
            {"background": "local"},
            "background",
            f"must be one of {', '.join(BY_NAME['background'].bounds.choices)}, got 'local'",
        ),
        ({"window": 8}, "window", "expects an odd integer >= 3 or 'auto', got '8'"),
        ({"deblend_nthresh": 0}, "deblend_nthresh", "must be in [1, 1024], got 0"),
        ({"smooth": "maybe"}, "smooth", "expects true/false, got 'maybe'"),
        ({"nope": 1}, "nope", "unknown setting"),
    ],
)
def test_validate_names_the_setting(values, where, problem):
    with pytest.raises(ParameterError) as e:
        validate(values)
    assert e.value.where == where and e.value.problem.startswith(problem)
    if where != "nope":
        with pytest.raises(ParameterError):
            Settings(**values)


def test_values_are_converted():
    s = Settings(hdu="2", window="9", min_area=5.0, smooth="false", gain=2)
    assert (s.hdu, s.window, s.min_area, s.smooth, s.gain) == (2, 9, 5, False, 2.0)
    assert Settings(hdu="SCI").hdu == "SCI" and Settings(window="AUTO").window == "auto"


@pytest.mark.parametrize(
    "kw, shape, where",
    [
        ({"window": 101}, (100, 200), "window"),
        ({"margin": 50}, (100, 200), "margin"),
        ({"background": "mesh", "back_size": 201}, (100, 200), "back_size"),
        ({"min_area": 20001}, (100, 200), "min_area"),
    ],
)
def test_check_frame_refuses_sizes_that_cannot_fit(kw, shape, where):
    with pytest.raises(ParameterError) as e:
        check_frame(Settings(**kw), shape)
    assert e.value.where == where


def test_check_frame_accepts_what_fits():
    check_frame(Settings(window=99, margin=49), (100, 200))
    check_frame(Settings(background="mesh", back_size=200), (100, 200))
    check_frame(Settings(background="global", back_size=100000), (100, 200))  # box unused


# Functions that repeat a setting's default in their signature: {function: {keyword: setting}}.
def _repeats():
    from spotcli.detect import background, components, cutouts

    return [
        # (its mode="global" is the primitive's own choice, not a copy of --background auto)
        (background.estimate_background, {"box": "back_size"}),
        (background.estimate_background, {"filter_size": "back_filter"}),
        (cutouts.cut_batches, {"window": "window", "margin": "margin"}),
        (cutouts.window_sizes, {"margin": "margin"}),
        (
            components.detect,
            {
                "threshold": "threshold",
                "threshold_adu": "threshold_adu",
                "smooth": "smooth",
                "min_area": "min_area",
                "max_area": "max_area",
                "deblend": "deblend",
                "deblend_nthresh": "deblend_nthresh",
                "deblend_cont": "deblend_cont",
                "gain": "gain",
            },
        ),
        (
            components.deblend_components,
            {"nthresh": "deblend_nthresh", "cont": "deblend_cont", "min_area": "min_area"},
        ),
    ]


def test_function_defaults_that_repeat_a_setting_agree():
    """A default written twice must agree, or a library caller gets other numbers
    than the CLI. The keyword must exist (a renamed one is caught too)."""
    wrong = []
    for func, mapping in _repeats():
        sig = inspect.signature(func).parameters
        for kw, name in mapping.items():
            assert kw in sig, f"{func.__qualname__} has no keyword {kw}"
            d = sig[kw].default
            if d is not inspect.Parameter.empty and d != BY_NAME[name].default:
                wrong.append(
                    f"{func.__qualname__}({kw}={d!r}) vs --{name}={BY_NAME[name].default!r}"
                )
    assert not wrong, "; ".join(wrong)
