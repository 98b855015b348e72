from __future__ import annotations

import faulthandler
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).parent / "data"


@pytest.fixture
def data_dir() -> Path:
    return DATA


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture(autouse=True)
def _watchdog(request: pytest.FixtureRequest) -> Iterator[None]:
    """Tests on real sessions and processes set ``WATCHDOG_SECONDS`` in their module: a test
    that hangs dumps every thread's stack and ends the run instead of blocking CI."""
    seconds = getattr(request.module, "WATCHDOG_SECONDS", None)
    if seconds is None:
        yield
        return
    faulthandler.dump_traceback_later(seconds, exit=True)
    yield
    faulthandler.cancel_dump_traceback_later()
