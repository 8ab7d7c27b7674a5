"""Quantities as a person reads them in an error message."""

from __future__ import annotations


def in_words(n_bytes: int) -> str:
    """A byte count: ``256 MiB``, ``1.5 MiB``, ``900 KiB``, ``12 bytes``."""
    for unit, size in (("GiB", 1 << 30), ("MiB", 1 << 20), ("KiB", 1 << 10)):
        if n_bytes >= size:
            value = n_bytes / size
            return f"{value:.0f} {unit}" if value >= 10 or value == int(value) else f"{value:.1f} {unit}"
    return f"{n_bytes} bytes"
