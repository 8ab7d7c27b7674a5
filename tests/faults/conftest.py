"""Fault tests use the backend tests' real-database fixtures."""

from tests.backend.conftest import api, database_url  # noqa: F401
