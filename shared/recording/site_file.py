"""site.toml of a recording parsed strictly: the shared Site schema (shared/site.py), with each
error placed at the TOML line of the key it names."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import msgspec
from cofuse.shared.recording.files import SITE_FILE, RecordingError
from cofuse.shared.site import Site


def parse_site(text: str, file: Path | str = SITE_FILE) -> Site:
    """A site from TOML text; RecordingError names the file and the key (or the TOML line)."""
    try:
        raw = tomllib.loads(text)
    # Besides TOMLDecodeError (a ValueError), tomllib lets int()'s ValueError through for an
    # integer of more than 4300 digits, and a RecursionError for arrays nested too deeply.
    except (ValueError, RecursionError) as exc:
        # TOMLDecodeError's message ends "(at line L, column C)".
        match = re.search(r"\(at line (\d+), column (\d+)\)", str(exc))
        line, column = (int(match[1]), int(match[2])) if match else (None, None)
        raise RecordingError(file, f"not valid TOML: {exc}", line=line, column=column) from exc
    try:
        site = msgspec.convert(raw, Site)
    except msgspec.ValidationError as exc:
        raise RecordingError(file, str(exc), line=_key_line(text, str(exc))) from exc
    return site


def _key_line(text: str, message: str) -> int | None:
    """The line a msgspec error path such as `$.reference_nodes[2].position` points to: the key's
    line inside the (k+1)-th `[[reference_nodes]]` table, else that table's header, or the
    (k+1)-th `{ ... }` line of an inline `reference_nodes = [` array (msgspec's encoder writes
    short tables so); for a top-level `$.key`, the key's line or its `[key]` header. None when
    it cannot be found."""
    lines = text.splitlines()
    match = re.search(r"\$\.([A-Za-z_]+)(?:\[(\d+)\])?(?:\.([A-Za-z_]+))?", message)
    if not match:
        return None
    table, index, key = match[1], match[2], match[3]
    if index is None:
        return _first_line(lines, rf"\s*({table}\s*=|\[{table}\]\s*$)")
    seen, header = -1, None
    for number, line in enumerate(lines, start=1):
        if header is None:
            if line.strip() == f"[[{table}]]":
                seen += 1
                if seen == int(index):
                    header = number
        elif line.lstrip().startswith("["):
            break
        elif key is not None and re.match(rf"\s*{key}\s*=", line):
            return number
    if header is not None:
        return header
    start = _first_line(lines, rf"\s*{table}\s*=\s*\[")
    if start is None:
        return None
    entries = []
    for number, line in enumerate(lines[start:], start=start + 1):
        if line.strip() == "]":
            break
        if line.lstrip().startswith("{"):
            entries.append(number)
    return entries[int(index)] if int(index) < len(entries) else start


def _first_line(lines: list[str], pattern: str) -> int | None:
    return next((n for n, line in enumerate(lines, start=1) if re.match(pattern, line)), None)
