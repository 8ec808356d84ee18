from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SHARED_DATA = ROOT.parent / "shared" / "data"


def shared_data(rel: str) -> Path:
    """A path under ../shared/data, or skip the test with the reason when it is absent."""
    p = SHARED_DATA / rel
    if not p.exists():
        pytest.skip(f"real test data not present: {p} (../shared/data is absent on this machine)")
    return p


@pytest.fixture
def data_dir() -> Path:
    if not SHARED_DATA.exists():
        pytest.skip(f"real test data not present: {SHARED_DATA}")
    return SHARED_DATA
