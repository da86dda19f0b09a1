"""Hypothesis properties over every registered centroid method.

* finite input → finite position, or NaN with ``Flag.FAILED`` (never an exception);
* a finite estimate lies inside its window ``[x0 - 0.5, x0 + w - 0.5]``;
* shifting a spot by an integer number of pixels inside its window shifts the
  estimate by exactly that amount.

The properties are asserted on the method's own output (``REGISTRY[name].func``),
not through :func:`spotcli.centroid.run`, which would enforce the NaN/flag
contract itself and so hide a method that breaks it. Methods registered later
by other families are picked up automatically.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from spotcli.batch import from_cutouts
from spotcli.centroid import methods
from spotcli.flags import Flag
from spotcli.simulate import spot_fraction

METHODS = sorted(methods())

#: methods that legitimately violate a property: {property: {method: reason}}
XFAIL: dict[str, dict[str, str]] = {"finite": {}, "inside": {}, "shift": {}}


SETTINGS = settings(
    max_examples=15,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    derandomize=True,
)


def run(name, batch, **params):
    """The raw method: its function with defaults filled in, nothing enforced."""
    m = methods()[name]
    with np.errstate(all="ignore"):
        out = m.func(batch, **{**m.defaults(), **params})
    return {k: np.asarray(v) for k, v in out.items()}


def _maybe_xfail(prop, name):
    if name in XFAIL[prop]:
        pytest.xfail(XFAIL[prop][name])


def _check_contract(name, b, o):
    x, y = o["x"].astype(float), o["y"].astype(float)
    f = np.broadcast_to(o.get("flag", np.zeros(b.n, np.int64)), (b.n,))
    for k, v in o.items():
        assert v.shape == (b.n,), f"{name} returned {k} of shape {v.shape}"
    nan = np.isnan(x) | np.isnan(y)
    assert np.array_equal(np.isnan(x), np.isnan(y)), f"{name}: x and y not NaN together"
    assert not np.any(np.isinf(x)) and not np.any(np.isinf(y)), name
    assert np.array_equal(nan, (f & Flag.FAILED) > 0), name
    return ~nan


cutouts = st.integers(5, 11).flatmap(
    lambda s: arrays(
        np.float64,
        st.tuples(st.integers(1, 4), st.just(s), st.just(s)),
        elements=st.floats(-100, 5000, allow_nan=False, allow_infinity=False),
    )
)


@pytest.mark.parametrize("name", METHODS)
@SETTINGS
@given(data=cutouts, bg=st.floats(-10, 100), sat=st.sampled_from([np.inf, 4000.0]))
def test_finite_input_finite_or_flagged(name, data, bg, sat):
    _maybe_xfail("finite", name)
    b = from_cutouts(data, background=bg, saturation=sat, x0=3, y0=-2)
    o = run(name, b)
    _check_contract(name, b, o)


def _spot_case(seed, sigma, flux, bg, noise, shape=(21, 21), off=(0, 0)):
    """A 7x7 noisy patch carrying the spot, pasted into a constant background.

    The window is large enough (>= 5.5 sigma from the spot to the edge) that a
    fitted model's tails beyond the window edge are negligible (< 1e-7 px effect):
    truncating them is the only thing that legitimately depends on where the
    spot sits in its window."""
    rng = np.random.default_rng(seed)
    cx, cy = 3 + rng.uniform(-0.5, 0.5, 2)
    patch = flux * spot_fraction(cx, cy, sigma, sigma, (7, 7))[0] + bg
    patch = patch + rng.normal(0.0, noise, patch.shape)
    frame = np.full(shape, float(bg))
    r0, c0 = 7 + off[0], 7 + off[1]
    frame[r0 : r0 + 7, c0 : c0 + 7] = patch
    return frame, cx + c0, cy + r0


spots = dict(
    seed=st.integers(0, 2**31 - 1),
    sigma=st.floats(0.6, 1.5),
    flux=st.floats(500, 5e4),
    bg=st.floats(0, 200),
    noise=st.floats(0.5, 10),
)


@pytest.mark.parametrize("name", METHODS)
@SETTINGS
@given(**spots, x0=st.integers(-50, 50), y0=st.integers(-50, 50))
def test_estimate_inside_window(name, seed, sigma, flux, bg, noise, x0, y0):
    _maybe_xfail("inside", name)
    frame, _, _ = _spot_case(seed, sigma, flux, bg, noise)
    b = from_cutouts(frame[None], x0=x0, y0=y0, background=bg, noise=noise)
    o = run(name, b)
    ok = _check_contract(name, b, o)
    h, w = b.shape
    assert np.all(o["x"][ok] >= x0 - 0.5) and np.all(o["x"][ok] <= x0 + w - 0.5), name
    assert np.all(o["y"][ok] >= y0 - 0.5) and np.all(o["y"][ok] <= y0 + h - 0.5), name


@pytest.mark.parametrize("name", METHODS)
@SETTINGS
@given(**spots, dx=st.integers(-2, 2), dy=st.integers(-2, 2))
def test_integer_shift_is_exact(name, seed, sigma, flux, bg, noise, dx, dy):
    _maybe_xfail("shift", name)
    a, _, _ = _spot_case(seed, sigma, flux, bg, noise)
    s, _, _ = _spot_case(seed, sigma, flux, bg, noise, off=(dy, dx))
    b = from_cutouts(np.stack([a, s]), background=bg, noise=noise)
    o = run(name, b)
    ok = _check_contract(name, b, o)
    assert ok[0] == ok[1], name
    if ok[0]:
        # iso11146 iterates until centre and diameters move by < tol·d_major (ISO
        # 11146 / laserbeamsize's rule): the two copies may stop a round apart, so
        # the shift is exact to that convergence precision, not to 1e-5
        atol = 1e-5
        if name == "iso11146":
            tol = methods()[name].defaults()["tol"]
            atol = max(atol, tol * float(np.nanmax(o["d_major"])))
        assert abs(o["x"][1] - o["x"][0] - dx) < atol, name
        assert abs(o["y"][1] - o["y"][0] - dy) < atol, name
