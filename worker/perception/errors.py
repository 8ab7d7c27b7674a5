"""Exceptions raised by the perception library.

Every problem with an input cloud raises :class:`CloudError` (or a subclass) with a message that
names the problem, so that callers (the REST layer, the CLI) can turn it into a 4xx answer or a
"skipped view" entry instead of a crash.
"""

from __future__ import annotations


class PerceptionError(Exception):
    """Base class of every error the perception library raises on purpose."""


class CloudError(PerceptionError, ValueError):
    """A point cloud (or its file) is unusable; the message says why.

    ``code`` is a short machine-readable tag such as ``"empty"``, ``"nan"``, ``"no_color"``,
    ``"single_point"``, ``"duplicates"``, ``"scale"``, ``"bad_header"``, ``"truncated"``,
    ``"unknown_format"``.
    """

    def __init__(self, message: str, code: str = "invalid") -> None:
        super().__init__(message)
        self.code = code


class ModelError(PerceptionError):
    """A serialised model or classifier is malformed or of an unsupported version."""
