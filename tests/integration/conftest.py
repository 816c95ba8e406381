"""Fixtures for integration tests: a real Zenoh router on 127.0.0.1, cofuse services as real OS
processes, real pseudo-terminals behind stable symlinks, and subscribers that wait with deadlines.

- `free_port()` — a TCP port on 127.0.0.1 nobody listens on right now, from a block of
  this test process's own (PORT_BLOCK).
- `router` — `cofuse router` on a free port (function scope); `router.endpoint` is what
  services take as `--connect`; it is killed by PID afterwards.
- `launch(*args)` — start `cofuse <args>` as a process (stdout/stderr captured to files); returns
  a `Service` with `.stop()` (SIGTERM, then the exit code and a `Stopwatch` of how long it took),
  `.wait()` and `.output()`. Every process still running at the end of the test is killed by its
  PID.
- `stops_cleanly(service)` — SIGTERM (or `signum`): asserts the README's "exits 0 within 2 s of
  SIGTERM or Ctrl-C", the 2 s of an idle machine.
- `Stopwatch()` — the wall time of a step and how loaded the machine was around it (`slowdown()`),
  so that a bound on a step's duration (`.within(seconds)`: "within 2 s of SIGTERM") holds the
  service to its figure on an idle machine and scales with the load on a busy one.
- `make_pty(link)` — a raw-mode pty with `link` symlinked to its tty, as udev's by-id names are;
  `.write(data)`, `.close()`; closed at the end of the test.
- `session` — a Zenoh client session on the router, for the test to subscribe and query with.
- `Collector(session, key, MessageType)` — decodes every sample on `key` into a list;
  `.wait_for(predicate, timeout)` polls until some sample satisfies it.
- `wait_alive(session, key, timeout)` — polls the liveliness tokens until `key` is declared.
- `wait_health(session, site, service, instance, predicate, timeout)` — the first Health whose
  counters satisfy `predicate`.
- `lossless_publisher(session, key)` — a publisher that blocks instead of dropping a burst;
  `Publisher(session).put(key, payload)` — one of them per key, for any key.
- `accepts(port)`, `poll(predicate, timeout)`, `client_config(endpoint)` — small helpers.
- `site_file` — the path of the demo site file (configs/site.toml).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh
from cofuse.shared import keys
from cofuse.shared.messages import Health, MessageError, decode
from cofuse.shared.serial_io import PtyPort

REPO = Path(__file__).resolve().parents[2]
COFUSE = [sys.executable, "-m", "cofuse.services.cli"]
SITE_FILE = REPO / "configs" / "site.toml"


PORT_BLOCK = 1000
"""Ports per test process: `make test` runs two (pytest-xdist workers gw0, gw1)."""
_WORKER = int((os.environ.get("PYTEST_XDIST_WORKER") or "gw-1")[2:])  # -1: no workers
_FIRST_PORT = 20000 + PORT_BLOCK * (_WORKER + 1)
"""Below the kernel's ephemeral range (32768 on): no port the kernel hands out for a connection
or a `bind(0)` falls in it. Each worker has a block of its own, so a port one worker found free
is not found free by the other before its router binds it (the other test would reach this
test's router, and the check that ours started would pass on theirs)."""
_next_port = _FIRST_PORT


def free_port() -> int:
    """The next port of this test process's block that nobody listens on, in turn."""
    global _next_port
    for _ in range(PORT_BLOCK):
        port, _next_port = _next_port, _FIRST_PORT + (_next_port + 1 - _FIRST_PORT) % PORT_BLOCK
        with socket.socket() as probe:
            try:
                probe.bind(("127.0.0.1", port))
            except OSError:
                continue
        return port
    raise RuntimeError(f"no free port in {_FIRST_PORT}-{_FIRST_PORT + PORT_BLOCK - 1}")


def poll(predicate: Callable[[], object], timeout: float, interval: float = 0.02):
    """The first truthy value of `predicate()` within `timeout` seconds, else None."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            return None
        time.sleep(interval)


_SPIN = """import time
wall, cpu = time.perf_counter(), time.thread_time()
while time.thread_time() - cpu < {work_s}:
    pass
print((time.perf_counter() - wall) / (time.thread_time() - cpu))
"""


def slowdown(work_s: float = 0.05) -> float:
    """How many times longer than its CPU time a fixed piece of work takes here right now: 1.0 on
    an idle machine, about N / cores with N busy processes. It spins in a process of its own, so
    that the test's own threads holding the GIL do not count as load."""
    spin = subprocess.run([sys.executable, "-I", "-S", "-c", _SPIN.format(work_s=work_s)],
                          capture_output=True, text=True, timeout=120, check=True)
    return max(1.0, float(spin.stdout))


class Stopwatch:
    """The wall time of a step and the machine's slowdown around it (the larger of the two
    measured before and after): a process that waits for nothing does its work `slowdown` times
    slower on a loaded machine, one that hangs on a timeout or a lock does not."""

    def __init__(self, since: float | None = None) -> None:
        """From now, or from `since` (a `time.monotonic()` taken when the step began)."""
        self.slowdown = slowdown()
        self._started = time.monotonic() if since is None else since
        self.seconds = float("nan")

    def stop(self) -> Stopwatch:
        self.seconds = time.monotonic() - self._started
        self.slowdown = max(self.slowdown, slowdown())
        return self

    def within(self, seconds: float) -> bool:
        """Whether the step took at most `seconds` of an idle machine's time."""
        return self.seconds <= seconds * self.slowdown

    def __str__(self) -> str:
        return f"{self.seconds:.2f} s (the machine {self.slowdown:.1f}x slower than idle)"


class Service:
    """One `cofuse` process started by a test."""

    def __init__(self, args: list[str], workdir: Path, name: str) -> None:
        self.args = args
        self.stdout_path = workdir / f"{name}.stdout"
        self.stderr_path = workdir / f"{name}.stderr"
        with open(self.stdout_path, "wb") as out, open(self.stderr_path, "wb") as err:
            self.process = subprocess.Popen(COFUSE + args, stdout=out, stderr=err, cwd=REPO)

    @property
    def pid(self) -> int:
        return self.process.pid

    def wait(self, timeout: float) -> int | None:
        """The exit code, or None if still running after `timeout` seconds."""
        try:
            return self.process.wait(timeout)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, timeout: float = 60.0,
             signum: int = signal.SIGTERM) -> tuple[int | None, Stopwatch]:
        """Send `signum` (SIGTERM; SIGINT is Ctrl-C); (exit code or None, time it took to exit).
        `timeout` only ends the wait for a process that hangs: the bound is the caller's."""
        took = Stopwatch()
        self.process.send_signal(signum)
        code = self.wait(timeout)
        return code, took.stop()

    def kill(self) -> None:
        if self.process.poll() is None:
            os.kill(self.process.pid, signal.SIGKILL)
            self.process.wait(5)

    def output(self) -> str:
        return self.stdout_path.read_text(errors="replace") + self.stderr_path.read_text(
            errors="replace")


STOP_WITHIN_S = 2.0
"""README: every service exits 0 within 2 s of SIGTERM or Ctrl-C."""


def stops_cleanly(service: Service, name: str = "", signum: int = signal.SIGTERM) -> None:
    code, took = service.stop(signum=signum)
    name = name or service.args[0]
    print(f"\n{name}: exit {code} after {took}")
    assert code == 0 and took.within(STOP_WITHIN_S), \
        f"{name}: exit {code} after {took}\n{service.output()}"


@pytest.fixture
def launch(tmp_path):
    started: list[Service] = []

    def start(*args: str) -> Service:
        service = Service([str(a) for a in args], tmp_path, f"{len(started)}-{args[0]}")
        started.append(service)
        return service

    yield start
    for service in started:
        service.kill()


class Router:
    def __init__(self, service: Service, port: int) -> None:
        self.service = service
        self.port = port
        self.endpoint = f"tcp/127.0.0.1:{port}"


def accepts(port: int) -> bool:
    """Whether something listens on 127.0.0.1:`port`."""
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


@pytest.fixture
def router(launch) -> Router:
    port = free_port()
    service = launch("router", "--listen", f"tcp/127.0.0.1:{port}", "--site-config", SITE_FILE,
                     "--health-period", "0.5")
    if not poll(lambda: accepts(port) or service.process.poll() is not None, 20) \
            or service.process.poll() is not None:
        pytest.fail(f"router did not start:\n{service.output()}")
    return Router(service, port)


def lossless_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher that waits for room rather than drop: Zenoh drops a sample by default when
    its send queue is full, as it is when a loaded machine is slow to send out a burst."""
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)


class Publisher:
    """Puts payloads on any key, through a `lossless_publisher` per key."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self._publishers: dict[str, zenoh.Publisher] = {}

    def put(self, key: str, payload: bytes) -> None:
        if key not in self._publishers:
            self._publishers[key] = lossless_publisher(self.session, key)
        self._publishers[key].put(payload)


def client_config(endpoint: str) -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    return config


@pytest.fixture
def session(router):
    with zenoh.open(client_config(router.endpoint)) as zenoh_session:
        yield zenoh_session


@pytest.fixture
def make_pty():
    opened: list[PtyPort] = []

    def create(link: Path) -> PtyPort:
        pty = PtyPort(link)
        opened.append(pty)
        return pty

    yield create
    for pty in opened:
        pty.close()


class Collector:
    """Every sample on `key`, decoded as `message_type` (undecodable ones go to `.malformed`)."""

    def __init__(self, session: zenoh.Session, key: str, message_type: type) -> None:
        self.messages: list = []
        self.keys: list[str] = []
        self.malformed = 0
        self._type = message_type
        self._lock = threading.Lock()
        self._subscriber = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            message = decode(self._type, sample.payload)
        except MessageError:
            with self._lock:
                self.malformed += 1
            return
        with self._lock:
            self.messages.append(message)
            self.keys.append(str(sample.key_expr))

    def snapshot(self) -> list:
        with self._lock:
            return list(self.messages)

    def wait_for(self, predicate: Callable[[list], object], timeout: float):
        """The first truthy `predicate(messages so far)` within `timeout`, else None."""
        return poll(lambda: predicate(self.snapshot()), timeout)

    def close(self) -> None:
        self._subscriber.undeclare()


def wait_alive(session: zenoh.Session, key: str, timeout: float = 60.0) -> bool:
    def declared() -> bool:
        return any(reply.ok is not None for reply in session.liveliness().get(key, timeout=1.0))
    return bool(poll(declared, timeout, interval=0.05))


def wait_health(session: zenoh.Session, site: str, service: str, instance: str,
                predicate: Callable[[dict[str, int]], bool], timeout: float = 30.0) -> Health | None:
    """The first Health of that service whose counters satisfy `predicate`, else None."""
    collector = Collector(session, keys.health(site, service, instance), Health)
    try:
        found = collector.wait_for(
            lambda messages: next((m for m in messages if predicate(m.counters)), None), timeout)
    finally:
        collector.close()
    return found


@pytest.fixture
def site_file() -> Path:
    return SITE_FILE
