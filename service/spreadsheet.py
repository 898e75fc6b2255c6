"""CSV cells a spreadsheet will not evaluate (formula injection, OWASP "CSV Injection").

Exports and order sheets carry text that lab members typed (wafer notes, worker names, release reasons,
parameter names). Excel, LibreOffice and Google Sheets run a cell that starts with ``=``, ``+``, ``-``
or ``@`` (and, in some versions, a tab or carriage return) as a formula, so a note such as
``=HYPERLINK(...)`` would become a live link or command in the sheet a technician opens. Such text cells
get a leading apostrophe, which the spreadsheet shows as plain text; numbers are written as they are.
"""

from __future__ import annotations

from typing import Any

#: First characters that make a spreadsheet read a cell as a formula.
FORMULA_PREFIXES = ("=", "+", "-", "@", "\t", "\r")


def cell(value: Any) -> Any:
    """``value`` as a CSV cell: text that a spreadsheet would run as a formula gets a leading ``'``."""
    if isinstance(value, str) and value.startswith(FORMULA_PREFIXES):
        return "'" + value
    return value
