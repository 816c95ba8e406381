"""What a recording folder holds, for every module that reads or writes one: the names of its
files, the limits of its values, and RecordingError, which says where a file is wrong (reading a
file's text raises it too)."""

from __future__ import annotations

from pathlib import Path

SITE_FILE = "site.toml"
RSS_FILE = "rss.csv"
ATTITUDE_FILE = "attitude.csv"
TRUTH_FILE = "truth.csv"
MODEL_FILE = "model.json"
MODEL_UPDATES_FILE = "model-updates.jsonl"
SETTINGS_FILE = "settings.toml"
"""Optional: the tracking settings the recorded run was fused with (shared/tracking/settings.py);
`cofuse track` uses them when it is given none."""

INT64_MAX = (1 << 63) - 1
"""The largest time or beacon_seq a recording holds (its tables are int64 columns): 2262 AD in
nanoseconds since the epoch."""

NO_SEQ = -1
"""RssTable.beacon_seq of a row whose beacon_seq cell is empty."""

# SPEC §3: an RSS of 0 dBm or above, or below -120 dBm, is not a reading.
RSS_MIN_DBM = -120.0
RSS_MAX_DBM = 0.0


class RecordingError(Exception):
    """A recording that cannot be used. `file`, `line` (1-based) and `column` (1-based, CSV) say
    where; `str()` is `FILE:LINE:COLUMN: message` (the compiler convention editors jump to)."""

    def __init__(self, file: Path | str, message: str, *, line: int | None = None,
                 column: int | None = None) -> None:
        self.file = Path(file)
        self.line = line
        self.column = column
        self.message = message
        where = str(self.file)
        if line is not None:
            where += f":{line}"
            if column is not None:
                where += f":{column}"
        super().__init__(f"{where}: {message}")


def read_text(path: Path) -> str:
    """The text of a recording's file; RecordingError if it cannot be read or is not UTF-8 (a
    UnicodeDecodeError is a ValueError, which no caller of the loader expects)."""
    try:
        return path.read_text(encoding="utf-8")
    except OSError as exc:
        raise RecordingError(path, f"cannot read: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise RecordingError(path, f"not UTF-8 text: {exc}") from exc
