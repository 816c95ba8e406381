"""Reading a third-party data set's CSV files, with errors that name the file, line and column.

Both importers read foreign tables cell by cell; a cell that is not what the importer expects
stops the import with a `RecordingError` pointing at it, as a malformed recording would.
"""

from __future__ import annotations

import csv
from decimal import Decimal, InvalidOperation
from pathlib import Path

from cofuse.shared.recording.files import RecordingError


def read_table(path: Path) -> tuple[list[str], list[tuple[int, list[str]]]]:
    """The header (names stripped, a byte-order mark dropped) and every non-empty row with its
    line number."""
    try:
        with path.open(encoding="utf-8-sig", newline="") as f:
            reader = csv.reader(f)
            header = [h.strip() for h in next(reader)]
            return header, [(reader.line_num, row) for row in reader if row]
    except OSError as exc:
        raise RecordingError(path, f"cannot read: {exc.strerror or exc}") from exc
    except StopIteration:
        raise RecordingError(path, "empty file", line=1) from None


def column(path: Path, header: list[str], name: str) -> int:
    """The index of column `name`, or an error that lists the header."""
    try:
        return header.index(name)
    except ValueError:
        raise RecordingError(path, f"missing column `{name}` (header: {','.join(header)})",
                             line=1) from None


def decimal(path: Path, line: int, column_index: int, text: str) -> Decimal:
    """The cell as an exact decimal (so re-written floats keep the source's digits)."""
    try:
        value = Decimal(text.strip())
    except InvalidOperation:
        raise RecordingError(path, f"{text!r} is not a number", line=line,
                             column=column_index + 1) from None
    if not value.is_finite():
        raise RecordingError(path, f"{text!r} is not a finite number", line=line,
                             column=column_index + 1)
    return value
