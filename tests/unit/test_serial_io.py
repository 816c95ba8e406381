"""Serial plumbing in one process: simulated ports read back through ReconnectingSerial."""

import socket
import threading
import time

from cofuse.shared.serial_io import ReconnectingSerial, open_simulated_port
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
