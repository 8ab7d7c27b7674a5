from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.conftest import REALDATA


@pytest.fixture
def realdata() -> Path:
    if not REALDATA.exists():
        pytest.skip("shared/realdata is not available")
    return REALDATA


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)
