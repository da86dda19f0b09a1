"""Shared pytest fixtures.

io fixtures: ``data_dir`` (tests/data, small real-data copies, see tests/data/SOURCE.md)
and ``real_data_dir`` (the full ../shared/data/real set; tests using it skip when absent).
Gaussian family: ``paper003_batch`` (the paper 003 §3.3 camera and spot).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

DATA_DIR = Path(__file__).resolve().parent / "data"
REAL_DATA_DIR = Path(
    os.environ.get(
        "SPOTCLI_REAL_DATA", Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
    )
)


#: the commit whose code the speed tests of issue 10 keep as their reference
ORACLE = "bb3d317"


@pytest.fixture(scope="session")
def oracle_source():
    """``read(path) -> str``: a spotcli file as of commit :data:`ORACLE` (``git
    show``; ``read.commit`` names it). A test that asks for one is skipped where the
    commit is missing (a shallow clone or a source archive)."""
    from _oracle import git_show

    def read(path: str) -> str:
        return git_show(ORACLE, path)

    read.commit = ORACLE
    return read


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """tests/data: small copies and crops of real third-party images."""
    return DATA_DIR


@pytest.fixture(scope="session")
def real_data_dir() -> Path:
    """The full real-data folder (../shared/data/real or $SPOTCLI_REAL_DATA); skip if absent."""
    if not REAL_DATA_DIR.is_dir():
        pytest.skip(f"real data folder {REAL_DATA_DIR} not present")
    return REAL_DATA_DIR


@pytest.fixture
def paper003_batch():
    """Factory ``(n, peak, seed, gain=1000.0) -> (batch, truth)``: paper 003 §3.3
    spots, σ = 0.7 point-sampled in 11x11 cutouts on a 12-bit camera, Gaussian
    noise 0.001 of full scale (a high-gain camera), peak ``peak`` x full scale."""
    from spotcli.batch import Camera
    from spotcli.simulate import simulate_batch

    def make(n, peak, seed, gain=1000.0):
        fs = 4095.0
        cam = Camera(gain=gain, read_noise=0.001 * fs * gain)
        flux = peak * fs * 2 * np.pi * 0.7**2
        return simulate_batch(
            n,
            (11, 11),
            sigma=0.7,
            flux=flux * gain,
            camera=cam,
            bit_depth=12,
            sampling="point",
            seed=seed,
        )

    return make
