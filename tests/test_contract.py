"""The contract every registered method must keep (runs over the whole registry).

Asserted on the method's own output (``REGISTRY[name].func``): going through
:func:`spotcli.centroid.run` would test the registry's enforcement instead.
"""

import numpy as np
import pytest

from spotcli.batch import from_cutouts
from spotcli.centroid import methods, parse_params
from spotcli.centroid import run as registry_run
from spotcli.flags import Flag
from spotcli.simulate import simulate_batch

NAMES = sorted(methods())


def _params(name, batch):
    m = methods()[name]
    if m.tune is None:
        return {}
    return m.tune(batch, **m.defaults())


def run(name, batch, **params):
    """The raw method with its defaults; outputs as arrays, nothing enforced."""
    m = methods()[name]
    with np.errstate(all="ignore"):
        out = m.func(batch, **{**m.defaults(), **params})
    return {k: np.asarray(v) for k, v in out.items()}


def _contract(name, batch, out):
    """x, y, flag of shape (n,); x and y NaN together and exactly where FAILED."""
    assert {"x", "y", "flag"} <= set(out), name
    for k, v in out.items():
        assert v.shape == (batch.n,), f"{name} returned {k} of shape {v.shape}"
    nx, ny = np.isnan(out["x"].astype(float)), np.isnan(out["y"].astype(float))
    assert np.array_equal(nx, ny), f"{name}: x and y not NaN together"
    failed = (out["flag"] & Flag.FAILED).astype(bool)
    assert np.array_equal(nx, failed), f"{name}: NaN not exactly where FAILED"


@pytest.fixture(scope="module")
def bright():
    return simulate_batch(64, (11, 11), sigma=1.2, flux=1e5, background=10.0, seed=5)


def test_registry_metadata_is_complete():
    for name, m in methods().items():
        assert m.summary and m.paper, name
        for p in m.params:
            assert p.help, f"{name}.{p.name} has no help"
            if p.default is not None and not isinstance(p.default, bool):
                assert parse_params(m, [f"{p.name}={p.default}"])[p.name] == p.default


@pytest.mark.parametrize("name", NAMES)
def test_output_shapes_and_accuracy_on_bright_spots(name, bright):
    batch, truth = bright
    batch.x0[:] = 100
    batch.y0[:] = 50
    before = batch.data.copy()
    out = run(name, batch, **_params(name, batch))
    assert np.array_equal(batch.data, before), "method modified its input"
    _contract(name, batch, out)
    ok = ~(out["flag"] & Flag.FAILED).astype(bool)
    assert ok.mean() > 0.95
    # Bright, well-sampled spots: every method is far inside 0.05 px RMS (the CRLB here is
    # ~0.004 px; the moment methods' window noise ~0.01 px).
    rms = np.sqrt(
        np.mean(
            (out["x"][ok] - (truth.x[ok] + 100)) ** 2 + (out["y"][ok] - (truth.y[ok] + 50)) ** 2
        )
    )
    assert rms < 0.05


@pytest.mark.parametrize("name", NAMES)
def test_bad_cutouts_give_nan_and_failed_flag(name, bright):
    data = np.zeros((5, 9, 9))
    data[1] = np.nan
    data[2] = -5.0
    data[3, :, :] = 1e3  # flat: no spot
    mask = np.ones(data.shape, bool)
    mask[4] = False  # nothing valid
    b = from_cutouts(data, mask=mask, background=0.0, noise=1.0)
    params = _params(name, bright[0])
    out = run(name, b, **params)
    _contract(name, b, out)
    bad = np.array([0, 1, 2, 4])
    assert np.isnan(out["x"][bad]).all() and np.isnan(out["y"][bad]).all()
    assert (out["flag"][bad] & Flag.FAILED).all()
    # A flat cutout has no spot: either flagged NaN or (by symmetry) the window centre.
    if np.isfinite(out["x"][3]):
        assert out["x"][3] == pytest.approx(4.0, abs=1e-6) and out["y"][3] == pytest.approx(
            4.0, abs=1e-6
        )


@pytest.mark.parametrize("name", NAMES)
def test_empty_batch(name):
    b = from_cutouts(np.zeros((0, 7, 7)))
    out = registry_run(name, b)  # the registry answers an empty batch without calling the method
    assert out["x"].shape == (0,) and out["flag"].shape == (0,)


def test_registry_run_ors_detection_flags_and_enforces_nan():
    """What run() itself adds on top of a method: detection flags OR-ed in, NaN
    made consistent with FAILED (checked with a deliberately broken method)."""
    from spotcli.centroid import registry

    def broken(batch):
        n = batch.n
        return {"x": np.r_[1.0, np.nan, 2.0][:n], "y": np.r_[1.0, 1.0, 2.0][:n], "flag": 0}

    registry.REGISTRY["_broken"] = registry.Method("_broken", broken, "s", "p", "e")
    try:
        b = from_cutouts(np.ones((3, 5, 5)))
        b.flag[:] = [0, 0, Flag.FAILED]
        out = registry_run("_broken", b)
    finally:
        del registry.REGISTRY["_broken"]
    assert np.isnan(out["x"][1:]).all() and np.isnan(out["y"][1:]).all()
    assert (out["flag"][1:] & Flag.FAILED).all() and out["x"][0] == 1.0


def test_methods_with_errors_come_from_the_registry():
    """The list test_errors.py checks is what the methods report, not a hand list."""
    from spotcli.centroid.registry import methods_with_errors

    listed = methods_with_errors()
    assert {"cg", "gf"} <= set(listed)
    for name in listed:
        b, _ = simulate_batch(4, (11, 11), sigma=1.2, flux=1e4, background=10.0, seed=1)
        m = methods()[name]
        p = {"err": True} if any(q.name == "err" and q.type is bool for q in m.params) else {}
        assert "err_x" in registry_run(name, b, **{**_params(name, b), **p}), name


@pytest.mark.parametrize("name", NAMES)
def test_param_defaults_match_the_function_signature(name):
    """A default written twice (Param and the function's keyword) must agree: the
    Param is the declaration, the signature a copy this test ties to it."""
    import inspect

    m = methods()[name]
    sig = inspect.signature(m.func).parameters
    for p in m.params:
        assert p.name in sig, f"{name}: Param '{p.name}' is not a keyword of {m.func.__name__}"
        d = sig[p.name].default
        if d is not inspect.Parameter.empty:
            assert d == p.default or (d is None and p.default is None), (
                f"{name}.{p.name}: Param default {p.default!r}, signature default {d!r}"
            )


@pytest.mark.parametrize("name", NAMES)
def test_param_declarations_are_checked(name):
    """Every numeric Param refuses NaN; every declared bound refuses a value past it."""
    from spotcli.errors import ParameterError

    m = methods()[name]
    for p in m.params:
        if p.type in (int, float) and p.choices is None:
            with pytest.raises(ParameterError, match=f"^param:{p.name}: "):
                parse_params(m, [f"{p.name}=nan"])
        if p.low is not None and p.choices is None:
            with pytest.raises(ParameterError, match="must be"):
                parse_params(m, {p.name: p.low - (0 if p.low_open else 1)})
        if p.choices is not None:
            with pytest.raises(ParameterError, match="must be one of"):
                bad = max(p.choices) + 1 if p.type is int else "__nope__"
                parse_params(m, [f"{p.name}={bad}"])
