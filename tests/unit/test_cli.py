"""The `cofuse` dispatcher: usage, unknown commands, and stop handling before a service loads."""

from __future__ import annotations

import signal

import pytest
from cofuse.services import cli
from cofuse.shared import service


def test_usage_lists_every_command(capsys):
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in cli.COMMANDS)


def test_no_command_is_a_usage_error(capsys):
    assert cli.main([]) == cli.EXIT_USAGE
    assert "usage: cofuse" in capsys.readouterr().out


def test_unknown_command_is_a_usage_error(capsys):
    assert cli.main(["fusee"]) == cli.EXIT_USAGE
    assert "unknown command 'fusee'" in capsys.readouterr().err


def test_services_are_commands():
    assert cli.SERVICES <= set(cli.COMMANDS)


class _Imported(Exception):
    pass


@pytest.mark.parametrize("name", sorted(cli.SERVICES))
def test_stop_handlers_are_installed_before_a_service_is_imported(monkeypatch, name):
    # Importing a service takes a second or more (scipy, Rerun); a SIGTERM in that window
    # must already be turned into a clean stop rather than kill the process with 143.
    seen = {}

    def import_module(module_name):
        seen["handler"] = signal.getsignal(signal.SIGTERM)
        raise _Imported(module_name)

    previous = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    monkeypatch.setattr(cli.importlib, "import_module", import_module)
    try:
        with pytest.raises(_Imported):
            cli.main([name, "--help"])
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    assert seen["handler"] is service._request_stop


def test_tools_keep_the_default_interrupt(monkeypatch):
    seen = {}

    def import_module(module_name):
        seen["handler"] = signal.getsignal(signal.SIGINT)
        raise _Imported(module_name)

    # Python's own Ctrl-C handler, whatever this process started with (a job started in the
    # background of a shell begins with SIGINT ignored); the autouse fixture puts it back.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    monkeypatch.setattr(cli.importlib, "import_module", import_module)
    with pytest.raises(_Imported):
        cli.main(["montecarlo", "--help"])
    assert seen["handler"] is signal.default_int_handler


@pytest.mark.parametrize("name", ["router", "calibrate", "fuse", "viz", "record", "replay"])
def test_an_instance_name_that_cannot_be_a_key_chunk_is_a_usage_error(capsys, name):
    previous = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        with pytest.raises(SystemExit) as exit_:
            cli.main([name, "--instance", "x y"])
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    assert exit_.value.code == 2
    assert "--instance" in capsys.readouterr().err
