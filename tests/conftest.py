"""Shared fixtures: the real data sets in ../shared/data and cached synthetic scenes."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _find_shared() -> Path:
    env = os.environ.get("PHOTOREG_SHARED_DATA")
    if env:
        return Path(env)
    for cand in (ROOT.parent / "shared" / "data", ROOT / "shared" / "data", Path("/work/shared/data")):
        if cand.is_dir():
            return cand
    return ROOT.parent / "shared" / "data"


SHARED_DATA = _find_shared()


def pytest_configure(config):
    """Compile the renderer's kernels once, before any xdist workers start (they load the cache)."""
    if not hasattr(config, "workerinput"):
        from photoreg._zkernel import warm_up

        warm_up()


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data not found at {SHARED_DATA} (set PHOTOREG_SHARED_DATA)")
    return SHARED_DATA
