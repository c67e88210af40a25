"""Shared test fixtures: the real AV2/TbV fixture folder and small hand-made logs."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from tests.helpers import FIXTURE_ROOT


def pytest_report_header(config: pytest.Config) -> str:
    return f"exelmap fixtures: {FIXTURE_ROOT} ({'found' if FIXTURE_ROOT.is_dir() else 'absent: real-data tests skip'})"


@pytest.fixture(scope="session")
def fixtures() -> Path:
    """The real Argoverse 2 / TbV fixture folder (EXELMAP_FIXTURES, default ../shared/fixtures)."""
    if not FIXTURE_ROOT.is_dir():
        pytest.skip(f"real AV2 fixtures not found at {FIXTURE_ROOT} (set EXELMAP_FIXTURES)")
    return FIXTURE_ROOT


@pytest.fixture(scope="session")
def av2_val(fixtures: Path) -> Path:
    """Split folder with the 3 real AV2 sensor logs."""
    return fixtures / "av2" / "sensor" / "val"


@pytest.fixture(scope="session")
def prepared(av2_val: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The real fixture logs prepared with the default config (2 Hz, ±25 m)."""
    from exelmap.data.prepare import prepare

    out = tmp_path_factory.mktemp("prepared")
    summary = prepare(av2_val, out, progress=False)
    assert not summary.failed, [r.reason for r in summary.failed]
    return out


os.environ.setdefault("TQDM_DISABLE", "1")
