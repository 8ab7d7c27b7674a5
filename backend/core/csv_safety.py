"""CSV cells a spreadsheet will not run: every CSV CrowdGrasp writes goes through here.

A cell that starts with ``=``, ``+``, ``-``, ``@``, a tab or a carriage return is a formula to Excel,
LibreOffice and Google Sheets (``=HYPERLINK("http://x.example/?leak="&A1,"click")`` in a crowd label
leaks the sheet when clicked). OWASP's rule: such a cell gets a leading single quote, which the
spreadsheet shows as text.

Numbers stay numbers: an ``int``/``float`` the product writes, and a cell that is nothing but decimal
numbers separated by spaces (``-3``, ``0 -1 0``: the ``up`` and pose columns). Such a cell holds no
function, reference or command, so a spreadsheet can only show it as a number, and programs reading a
dataset get the numbers unchanged.

The guard is reversible, so a dataset round-trips: a cell that already starts with quotes and then a
trigger (``'=x``) gets one quote more, and ``unguard_cell`` (which the dataset readers apply to every
cell) strips one leading quote from a cell made of quotes followed by a trigger. A third-party dataset
whose label really is ``'=x`` therefore reads as ``=x``.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping

TRIGGERS = ("=", "+", "-", "@", "\t", "\r")

_NUMBER = r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?"
_NUMBERS = re.compile(rf"{_NUMBER}(?: {_NUMBER})*")
_GUARDED = re.compile(r"'+[=+\-@\t\r]")

def guard_cell(value: object) -> str | int | float:
    """The value as a CSV cell no spreadsheet runs as a formula (see the module's doc)."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, (int, float)):
        return value
    value = str(value)
    if not value or _NUMBERS.fullmatch(value):
        return value
    if value.lstrip("'").startswith(TRIGGERS):
        return "'" + value
    return value


def unguard_cell(value: str) -> str:
    """The inverse of ``guard_cell`` for a cell read back from a CSV it wrote."""
    return value[1:] if _GUARDED.match(value) else value


def guard_row(values: Iterable[object]) -> list[str | int | float]:
    return [guard_cell(v) for v in values]


def guard_record(record: Mapping[str, object]) -> dict[str, str | int | float]:
    return {key: guard_cell(value) for key, value in record.items()}


def unguard_record(record: Mapping[str, str | None]) -> dict[str, str]:
    """A ``csv.DictReader`` row with every cell unguarded (a missing cell stays None-free: ``""``)."""
    return {key: unguard_cell(value or "") for key, value in record.items() if key is not None}
