"""The contract every registered method must keep (runs over the whole registry)."""

import numpy as np
import pytest

from spotcli.batch import from_cutouts
from spotcli.centroid import methods, parse_params, run
from spotcli.flags import Flag
from spotcli.simulate import simulate_batch

NAMES = sorted(methods())


def _params(name, batch):
    m = methods()[name]
    if m.calibrate is None:
        return {}
    return m.calibrate(batch, **m.defaults())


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
    for k, v in out.items():
        assert v.shape == (batch.n,), k
    assert {"x", "y", "flag"} <= set(out)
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
    out = run(name, b)
    assert out["x"].shape == (0,) and out["flag"].shape == (0,)
