"""Serial plumbing in one process: simulated ports read back through ReconnectingSerial."""

import socket
import threading
import time

import pytest
from cofuse.shared.config import ConfigError
from cofuse.shared.serial_io import (
    ReconnectingSerial,
    check_simulated_port,
    open_simulated_port,
    tcp_listen_address,
)
from cofuse.shared.service import Counters


def read_until(reader, expected: bytes, timeout: float = 5.0, feed=lambda: None) -> bytes:
    got = b""
    deadline = time.monotonic() + timeout
    while expected not in got and time.monotonic() < deadline:
        feed()
        got += reader.read()
    return got


def test_pty_port_reopened_after_replacement(tmp_path):
    link = tmp_path / "dev" / "coordinator"
    counters = Counters()
    reader = ReconnectingSerial(str(link), baudrate=115200, counters=counters,
                                stop=threading.Event())
    assert reader.read() == b"" and counters["port_unavailable"] == 1  # not there yet
    first = open_simulated_port(f"pty:{link}")
    assert b"one" in read_until(reader, b"one", feed=lambda: first.write(b"one"))
    first.close()
    assert not link.exists()
    second = open_simulated_port(f"pty:{link}")
    try:
        assert b"two" in read_until(reader, b"two", feed=lambda: second.write(b"two"))
        assert counters["port_lost"] == 1 and counters["port_opened"] == 2
    finally:
        second.close()
        reader.close()


def test_tcp_server_port_serves_pyserial_socket_url():
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    server = open_simulated_port(f"socket://127.0.0.1:{port}")
    reader = ReconnectingSerial(f"socket://127.0.0.1:{port}", baudrate=115200,
                                counters=Counters(), stop=threading.Event())
    try:
        assert b"frame" in read_until(reader, b"frame", feed=lambda: server.write(b"frame"))
    finally:
        reader.close()
        server.close()


def test_pty_port_drops_whole_writes_when_nobody_reads(tmp_path):
    port = open_simulated_port(f"pty:{tmp_path / 'x'}")
    try:
        results = [port.write(bytes(1000)) for _ in range(200)]
        assert not all(results) and port.pending <= 64 * 1024
    finally:
        port.close()


def test_tcp_listen_address_defaults_to_loopback_and_rejects_bad_forms():
    assert tcp_listen_address("socket://:5000") == ("127.0.0.1", 5000)
    assert tcp_listen_address("socket://127.0.0.1:0") == ("127.0.0.1", 0)
    for bad in ["socket://127.0.0.1", "socket://127.0.0.1:http", "socket://:70000",
                "socket://127.0.0.1:-1", "socket://a b:5000"]:
        with pytest.raises(ConfigError):
            tcp_listen_address(bad)
    with pytest.raises(ConfigError, match="--port"):
        check_simulated_port("socket://:x")
    with pytest.raises(ValueError):  # what the simulators' main catches
        open_simulated_port("socket://:x")
    assert check_simulated_port("pty:/tmp/x") == "pty:/tmp/x"


def test_tcp_server_without_host_listens_on_loopback_only():
    server = open_simulated_port("socket://:0")
    try:
        assert server.description.startswith("TCP server on 127.0.0.1:")
    finally:
        server.close()
