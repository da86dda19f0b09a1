"""Shared pytest fixtures.

io fixtures: ``data_dir`` (tests/data, small real-data copies, see tests/data/SOURCE.md)
and ``real_data_dir`` (the full ../shared/data/real set; tests using it skip when absent).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

DATA_DIR = Path(__file__).resolve().parent / "data"
REAL_DATA_DIR = Path(
    os.environ.get(
        "SPOTCLI_REAL_DATA", Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
    )
)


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
