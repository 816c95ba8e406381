"""One CSV table of a recording read strictly: the exact header, one value a column, typed
cells (finite floats, int64 whole numbers, names the site knows) and times that never go
backwards; every error names the file, line and column."""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Iterator, Sequence
from pathlib import Path

from cofuse.shared.recording.files import INT64_MAX, RecordingError, read_text

_FLOAT = re.compile(r"^[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?$")
_INT = re.compile(r"^\d+$")


class Table:
    """Reads one CSV file strictly: exact header, one value per column, typed cells, times in
    order. Every error names file, line and column."""

    def __init__(self, path: Path, required: Sequence[str], optional: Sequence[str] = ()) -> None:
        self.path = path
        self._text = read_text(path)
        self._reader = csv.reader(io.StringIO(self._text, newline=""), strict=True)
        header = self._next()
        if header is None:
            raise RecordingError(path, f"empty file; expected the header "
                                 f"`{','.join(required)}`", line=1)
        self.header = [h.strip() for h in header]
        if self.header and self.header[0].startswith("\ufeff"):
            self.header[0] = self.header[0][1:]
        self.columns: dict[str, int] = {}
        allowed = set(required) | set(optional)
        for c, name in enumerate(self.header):
            if name not in allowed:
                raise RecordingError(path, f"unknown column `{name}`; the columns are "
                                     f"{', '.join(required)} and optionally "
                                     f"{', '.join(optional) or 'none'}", line=1, column=c + 1)
            if name in self.columns:
                raise RecordingError(path, f"column `{name}` appears twice", line=1,
                                     column=c + 1)
            self.columns[name] = c
        for name in required:
            if name not in self.columns:
                raise RecordingError(path, f"missing column `{name}` (the header is "
                                     f"`{','.join(self.header)}`)", line=1,
                                     column=len(self.header) + 1)
        self._last_t = -1
        self.line = 1

    def _next(self) -> list[str] | None:
        try:
            while True:
                row = next(self._reader)
                if row and any(cell.strip() for cell in row):
                    return row
        except StopIteration:
            return None
        except csv.Error as exc:
            raise RecordingError(self.path, f"malformed CSV: {exc}",
                                 line=self._reader.line_num) from exc

    def rows(self) -> Iterator[list[str]]:
        width = len(self.header)
        while (row := self._next()) is not None:
            self.line = self._reader.line_num
            if len(row) != width:
                column = min(len(row), width) + 1
                raise RecordingError(self.path, f"{len(row)} values for {width} columns",
                                     line=self.line, column=column)
            yield row

    def error(self, name: str, message: str) -> RecordingError:
        return RecordingError(self.path, f"`{name}`: {message}", line=self.line,
                              column=self.columns[name] + 1)

    def time(self, row: list[str]) -> int:
        """`t_ns` of a row: a non-negative integer, not before the previous row's."""
        t = self._whole(row, "t_ns", "a whole number of nanoseconds")
        if t < self._last_t:
            raise self.error("t_ns", f"{t} is before the previous row's {self._last_t}: "
                             "timestamps must not go backwards (sort the file by t_ns)")
        self._last_t = t
        return t

    def number(self, row: list[str], name: str, empty_ok: bool = False) -> float:
        text = row[self.columns[name]].strip()
        if not text and empty_ok:
            return math.nan
        if not _FLOAT.match(text):
            if text.lower().lstrip("+-") in ("nan", "inf", "infinity"):
                raise self.error(name, f"{text!r} is not a finite number (leave a missing "
                                 "reading out instead of writing NaN)")
            raise self.error(name, f"{text!r} is not a number")
        value = float(text)
        if not math.isfinite(value):
            raise self.error(name, f"{text!r} overflows a float64")
        return value

    def integer(self, row: list[str], name: str) -> int:
        return self._whole(row, name, "a non-negative whole number")

    def _whole(self, row: list[str], name: str, what: str) -> int:
        """A non-negative integer that fits the int64 column it is read into."""
        text = row[self.columns[name]].strip()
        if not _INT.match(text):
            raise self.error(name, f"{text!r} is not {what}")
        # The length first: int() refuses more than 4300 digits (a ValueError), and numpy a
        # value beyond int64 (an OverflowError), neither of which a caller expects.
        digits = text.lstrip("0") or "0"
        if len(digits) > len(str(INT64_MAX)) or int(digits) > INT64_MAX:
            raise self.error(name, f"{text[:30]}{'...' if len(text) > 30 else ''} is beyond "
                             f"{INT64_MAX}, the largest value a recording holds")
        return int(digits)

    def name(self, row: list[str], name: str, known: dict[str, int], what: str) -> int:
        text = row[self.columns[name]].strip()
        if text not in known:
            raise self.error(name, f"{text!r} is not {what} of site.toml")
        return known[text]
