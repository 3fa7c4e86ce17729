from __future__ import annotations

from pathlib import Path

import pytest

FIXTURES = Path(__file__).resolve().parents[2] / "shared" / "fixtures"


@pytest.fixture
def fixtures() -> Path:
    """The real-data folder beside the checkout; tests using it skip where a fresh clone lacks it."""
    if not FIXTURES.is_dir():
        pytest.skip(f"real-data fixtures absent ({FIXTURES})")
    return FIXTURES


@pytest.fixture
def logbook_path(tmp_path: Path) -> Path:
    return tmp_path / "logbook.sqlite"
