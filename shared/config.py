"""Strict configuration files: the loader that the site file (shared/site.py) and every
service's settings use, and the error they raise.

Decoding is strict: an unknown key, a wrong type, a missing field or an inconsistent value
raises ConfigError whose message names the file and the key, e.g.

    configs/site.toml: Object missing required field `position` - at `$.reference_nodes[2]`

Every cofuse command given a bad configuration prints that message and exits with EXIT_CONFIG (2).
"""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path
from typing import TypeVar

import msgspec

EXIT_CONFIG = 2


class ConfigError(Exception):
    """A configuration file that cannot be used; the message names the file and the key."""


def report_config_error(prog: str, error: ConfigError) -> int:
    """The CLI convention for a bad configuration: one line on stderr, exit code 2."""
    print(f"{prog}: configuration error: {error}", file=sys.stderr)
    return EXIT_CONFIG


T = TypeVar("T")

PARSE_ERRORS = (ValueError, RecursionError)
"""What a TOML or JSON5 parser raises on a file it cannot read as one: its own decode error
(tomllib's TOMLDecodeError, json5's and msgspec's errors are ValueErrors), UnicodeDecodeError (a
ValueError too) for bytes that are not UTF-8, int()'s ValueError for an integer of more than 4300
digits, and RecursionError for arrays or tables nested deeper than the interpreter follows."""


def load_toml(path: str | Path, config_type: type[T]) -> T:
    """Decode the TOML file `path` strictly into `config_type`; ConfigError names file and key."""
    path = Path(path)
    try:
        text = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    try:
        raw = tomllib.loads(text.decode("utf-8"))
    except PARSE_ERRORS as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    try:
        return msgspec.convert(raw, config_type)
    except msgspec.ValidationError as exc:
        raise ConfigError(f"{path}: {exc}") from exc
