"""Configuration files that make a parser raise something other than its own decode error — bytes
that are not UTF-8, an integer of more than 4300 digits (int()'s ValueError), nesting deeper than
the interpreter follows (RecursionError) — are configuration errors naming the file (exit code 2),
never a traceback: the site file and tracking settings (shared/config.load_toml), a Zenoh
--config file (JSON5, shared/zenoh_config.py) and a scenario file (shared/scenarios.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
from cofuse.services import cli
from cofuse.shared.config import EXIT_CONFIG, ConfigError
from cofuse.shared.scenarios import ScenarioError, scenario_from_toml
from cofuse.shared.site import load_site
from cofuse.shared.tracking.settings import load_settings
from cofuse.shared.zenoh_config import ZenohSettings

DEPTH = 100_000  # far deeper than the interpreter's recursion limit


def hostile_toml() -> dict[str, bytes]:
    return {"not UTF-8": b'site = "caf\xe9"\n',
            "a 5000-digit integer": b"x = " + b"9" * 5000 + b"\n",
            "arrays nested 100 000 deep": b"x = " + b"[" * DEPTH + b"]" * DEPTH + b"\n"}


def hostile_json5() -> dict[str, bytes]:
    return {"not UTF-8": b'{ mode: "caf\xe9" }',
            "a 5000-digit integer": b"{ x: " + b"9" * 5000 + b" }",
            "arrays nested 100 000 deep": b"{ x: " + b"[" * DEPTH + b"]" * DEPTH + b" }"}


def written(tmp_path: Path, name: str, data: bytes) -> Path:
    path = tmp_path / name
    path.write_bytes(data)
    return path


@pytest.mark.parametrize("case", sorted(hostile_toml()))
def test_a_hostile_site_or_settings_file_is_a_config_error_naming_it(tmp_path, case):
    path = written(tmp_path, "site.toml", hostile_toml()[case])
    with pytest.raises(ConfigError, match="not valid TOML") as error:
        load_site(path)
    assert str(error.value).startswith(f"{path}: ")
    with pytest.raises(ConfigError, match="not valid TOML") as error:
        load_settings(path, {})
    assert str(error.value).startswith(f"{path}: ")


@pytest.mark.parametrize("case", sorted(hostile_json5()))
def test_a_hostile_zenoh_config_file_is_a_config_error_naming_it(tmp_path, case):
    path = written(tmp_path, "zenoh.json5", hostile_json5()[case])
    with pytest.raises(ConfigError, match="not a JSON5 file") as error:
        ZenohSettings(config_file=str(path)).check()
    assert str(error.value).startswith(f"{path}: ")


@pytest.mark.parametrize("case", sorted(hostile_toml()))
def test_a_hostile_scenario_file_is_a_scenario_error_naming_it(tmp_path, case):
    path = written(tmp_path, "office.toml", hostile_toml()[case])
    with pytest.raises(ScenarioError) as error:
        scenario_from_toml(path)
    assert str(error.value).startswith(f"{path}: ")


@pytest.mark.parametrize("option, name, files", [
    ("--site-config", "site.toml", hostile_toml()),
    ("--settings", "settings.toml", hostile_toml()),
    ("--config", "zenoh.json5", hostile_json5()),
])
def test_a_service_given_a_hostile_file_exits_2_naming_it(tmp_path, capsys, option, name, files):
    for case, data in files.items():
        path = written(tmp_path, name, data)
        assert cli.main(["fuse", option, str(path)]) == EXIT_CONFIG, case
        err = capsys.readouterr().err
        assert f"cofuse fuse: configuration error: {path}: " in err, (case, err)
