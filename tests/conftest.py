"""Shared test set-up: the project root on sys.path and the real services' addresses."""

from __future__ import annotations

import os
from pathlib import Path

POSTGRES_URL = os.environ.get("CROWDGRASP_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")
REDIS_URL = os.environ.get("CROWDGRASP_TEST_REDIS_URL", "redis://127.0.0.1:6379/15")

# ../shared beside the checkout: real sensor clouds and scanned objects (see their SOURCES.md).
SHARED = Path(__file__).resolve().parents[1].parent / "shared"
REALDATA = SHARED / "realdata"
