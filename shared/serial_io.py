"""Serial lines for the services: a reader that survives unplugging, and the ports simulated
hardware writes into.

`ReconnectingSerial` is what `cofuse ingest` and `cofuse attitude` read from. It opens any
pyserial URL (`/dev/serial/by-id/...`, `socket://127.0.0.1:PORT`, `loop://`) with
`serial_for_url`, and when the device vanishes (a USB dongle pulled, the pty closed) it reports
the loss, then reopens the same URL with a capped exponential backoff (0.1 s doubling to 1 s)
without the process restarting. Because it reopens the *name*, a stable symlink such as udev's
`/dev/serial/by-id/...` that comes back pointing at a new tty is picked up within about a second.

`open_simulated_port(spec)` is where the simulators write real frames:

- `pty:LINK` — create a pseudo-terminal (raw mode) and a symlink LINK to its tty, which the
  reader opens as if it were the device; the symlink is replaced atomically and removed on close;
- `socket://[HOST]:PORT` — listen there (HOST defaults to 127.0.0.1, never every interface) and
  stream to every client that connects, so the reader's pyserial `socket://HOST:PORT` URL
  connects to it;
- anything else — a pyserial URL opened for writing (a real serial port, e.g. a null-modem cable
  into a gateway under test).
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
import tty
from pathlib import Path
from typing import Protocol

import serial
from cofuse.shared.config import ConfigError
from cofuse.shared.service import Counters, StopEvent

DEFAULT_LISTEN_HOST = "127.0.0.1"

log = logging.getLogger(__name__)

BACKOFF_INITIAL = 0.1
BACKOFF_MAX = 1.0
READ_TIMEOUT = 0.05


class ReconnectingSerial:
    """Reads a serial URL, reopening it with backoff whenever it fails.

    `read()` returns the bytes available (waiting at most `read_timeout` for the first one), or
    b"" when nothing came or the port is down; it never raises for port trouble. An empty read
    therefore means the line has been idle for `read_timeout` (or is gone), which is when a caller
    should give up on a half-received frame. Counters: `port_opened`, `port_lost`,
    `port_unavailable` (failed open attempts).
    """

    def __init__(self, url: str, *, baudrate: int, counters: Counters,
                 stop: threading.Event | StopEvent,
                 read_timeout: float = READ_TIMEOUT, backoff_initial: float = BACKOFF_INITIAL,
                 backoff_max: float = BACKOFF_MAX) -> None:
        self.url = url
        self.baudrate = baudrate
        self.counters = counters
        self.read_timeout = read_timeout
        self._stop = stop
        self._backoff_initial = backoff_initial
        self._backoff_max = backoff_max
        self._backoff = backoff_initial
        self._next_attempt = 0.0
        self._port: serial.SerialBase | None = None
        self._unavailable_logged = False

    def read(self) -> bytes:
        if self._port is None and not self._try_open():
            return b""
        assert self._port is not None
        try:
            data = self._port.read(1)
            if data:
                waiting = self._port.in_waiting
                if waiting:
                    data += self._port.read(waiting)
            return data
        except (serial.SerialException, OSError) as exc:
            self._lose(exc)
            return b""

    def _try_open(self) -> bool:
        delay = self._next_attempt - time.monotonic()
        if delay > 0:
            self._stop.wait(min(delay, self.read_timeout))
            return False
        try:
            port = serial.serial_for_url(self.url, baudrate=self.baudrate,
                                         timeout=self.read_timeout)
            # Bytes queued before we opened (a pty's backlog) are stale: drop them.
            port.reset_input_buffer()
        except (serial.SerialException, OSError, ValueError) as exc:
            self.counters.add("port_unavailable")
            if not self._unavailable_logged:
                log.warning("cannot open %s (%s); retrying every %.1f s at most",
                            self.url, exc, self._backoff_max)
                self._unavailable_logged = True
            self._next_attempt = time.monotonic() + self._backoff
            self._backoff = min(self._backoff * 2.0, self._backoff_max)
            return False
        self._port = port
        self._backoff = self._backoff_initial
        self._unavailable_logged = False
        self.counters.add("port_opened")
        log.info("opened %s", self.url)
        return True

    def _lose(self, exc: Exception) -> None:
        log.warning("lost %s (%s); reopening", self.url, exc)
        self.counters.add("port_lost")
        self.close()
        self._next_attempt = time.monotonic() + self._backoff

    def close(self) -> None:
        if self._port is not None:
            try:
                self._port.close()
            except (serial.SerialException, OSError):
                pass
            self._port = None


class SimulatedPort(Protocol):
    """Where a simulator writes its byte stream. `write` never blocks for long; it returns False
    when the bytes had to be dropped (nobody reading and the buffer full)."""

    description: str

    def write(self, data: bytes) -> bool: ...

    def close(self) -> None: ...


# A reader that stops reading for a few seconds must not make the simulator block or grow
# without bound: beyond this much unread output, new writes are dropped whole (never split, so
# the reader sees whole frames or none).
PENDING_LIMIT = 64 * 1024


class PtyPort:
    """A pseudo-terminal whose tty is reachable through the symlink `link`."""

    def __init__(self, link: str | Path) -> None:
        self.link = Path(link)
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.tty_name = os.ttyname(self._slave)
        self.link.parent.mkdir(parents=True, exist_ok=True)
        temporary = self.link.with_name(f".{self.link.name}.{os.getpid()}")
        temporary.unlink(missing_ok=True)
        os.symlink(self.tty_name, temporary)
        os.replace(temporary, self.link)  # atomic: a reader never sees the link missing
        self.description = f"pty {self.tty_name} behind {self.link}"
        self._pending = bytearray()

    @property
    def pending(self) -> int:
        """Bytes accepted by `write` that the tty has not taken yet (`write(b"")` retries)."""
        return len(self._pending)

    def write(self, data: bytes) -> bool:
        if len(self._pending) + len(data) > PENDING_LIMIT:
            self._flush()
            if len(self._pending) + len(data) > PENDING_LIMIT:
                return False
        self._pending += data
        self._flush()
        return True

    def _flush(self) -> None:
        while self._pending:
            try:
                written = os.write(self._master, self._pending)
            except BlockingIOError:
                return
            del self._pending[:written]

    def close(self) -> None:
        try:
            if os.path.realpath(self.link) == os.path.realpath(self.tty_name):
                self.link.unlink()
        except OSError:
            pass
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass


class TcpServerPort:
    """Listens on HOST:PORT and writes the stream to every connected client."""

    def __init__(self, host: str, port: int) -> None:
        self._server = socket.create_server((host, port), reuse_port=False)
        self._server.setblocking(False)
        self._clients: list[socket.socket] = []
        self.description = f"TCP server on {host}:{self._server.getsockname()[1]}"

    def write(self, data: bytes) -> bool:
        self._accept()
        delivered = False
        for client in list(self._clients):
            try:
                client.sendall(data)
                delivered = True
            except OSError as exc:
                log.info("a client left (%s)", exc)
                self._clients.remove(client)
                client.close()
        return delivered

    def _accept(self) -> None:
        while True:
            try:
                client, address = self._server.accept()
            except BlockingIOError:
                return
            client.settimeout(0.5)
            self._clients.append(client)
            log.info("client %s:%d connected", *address[:2])

    def close(self) -> None:
        for client in self._clients:
            client.close()
        self._server.close()


class SerialUrlPort:
    """A pyserial URL opened for writing (e.g. a real serial port)."""

    def __init__(self, url: str, baudrate: int) -> None:
        self._port = serial.serial_for_url(url, baudrate=baudrate, write_timeout=0.5)
        self.description = f"serial {url}"

    def write(self, data: bytes) -> bool:
        try:
            self._port.write(data)
            return True
        except serial.SerialTimeoutException:
            return False

    def close(self) -> None:
        self._port.close()


def open_simulated_port(spec: str, baudrate: int = 115200) -> SimulatedPort:
    """The port named by `spec`: `pty:LINK`, `socket://HOST:PORT` (served), or a pyserial URL."""
    if spec.startswith("pty:"):
        return PtyPort(spec[len("pty:"):])
    if spec.startswith("socket://"):
        return TcpServerPort(*tcp_listen_address(spec))
    return SerialUrlPort(spec, baudrate)


class PortSpecError(ConfigError, ValueError):
    """A simulated port spec that cannot be used (a ConfigError: the option is wrong)."""


def tcp_listen_address(spec: str) -> tuple[str, int]:
    """(host, port) of `socket://[HOST]:PORT`; HOST defaults to 127.0.0.1 because an empty host
    would listen on every interface of the machine."""
    host, colon, port = spec[len("socket://"):].rpartition(":")
    host = host.removeprefix("[").removesuffix("]") or DEFAULT_LISTEN_HOST
    if not colon or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise PortSpecError(f"{spec!r} is not socket://HOST:PORT with PORT a number 0-65535")
    if any(c.isspace() or c in "/?#@[]" for c in host):
        raise PortSpecError(f"{spec!r} has no usable host {host!r}; expected e.g. "
                            f"socket://{DEFAULT_LISTEN_HOST}:{port}")
    return host, int(port)


def check_simulated_port(spec: str, option: str = "--port") -> str:
    """`spec` if `open_simulated_port` can read it; PortSpecError (a ConfigError naming
    `option`) else, so a simulator's build_config rejects it with exit code 2."""
    if spec.startswith("socket://"):
        try:
            tcp_listen_address(spec)
        except PortSpecError as exc:
            raise PortSpecError(f"{option}: {exc}") from None
    return spec
