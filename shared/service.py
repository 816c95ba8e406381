"""What every cofuse service process shares: Zenoh options and session, liveliness, health
counters, and a clean shutdown.

Every service is started as `cofuse <service> [--connect EP]... [--listen EP]... [--mode M]
[--config ZENOH.json5]` and, for the site-aware ones, `--site-config FILE`. The service loop
pattern (zenoh-python style) is:

    def main(config: MyConfig) -> int:
        counters = Counters()
        with ServiceRuntime(config.zenoh, site, "myservice", instance, counters) as runtime:
            inbox = runtime.watch(Inbox(counters, capacity=1000))  # its levels go in Health
            runtime.session.declare_subscriber(key, lambda sample: inbox.offer_payload(KIND, sample))
            while not runtime.stopping:
                try:
                    kind, payload = inbox.get(timeout=0.1)  # the work happens here, not in the callback
                except queue.Empty:
                    pass
                else:
                    ...
                runtime.tick()                             # publishes Health when it is due
        return 0

`ServiceRuntime` turns SIGTERM/SIGINT into `stopping`, waits for the router without dying if the
service starts first, declares the liveliness token `cofuse/{site}/alive/{service}/{instance}`,
publishes `Health` every `health_period` seconds and once more on the way out (with the levels
of the inboxes it `watch`es), and closes the session so the process exits promptly (a process
with an open session and a callback subscriber never exits).
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import dataclasses
import json
import logging
import os
import queue
import signal
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from types import FrameType
from typing import TypeVar

import zenoh
from cofuse.shared import keys
from cofuse.shared.config import ConfigError, report_config_error
from cofuse.shared.inbox import Inbox
from cofuse.shared.messages import Health, encode
from cofuse.shared.zenoh_config import (  # noqa: F401 (services import these from here)
    Mode,
    ZenohSettings,
    add_zenoh_arguments,
    zenoh_settings,
)

log = logging.getLogger(__name__)

DEFAULT_HEALTH_PERIOD = 2.0

T = TypeVar("T")


def instance_name(value: str) -> str:
    """The argparse type of `--instance`: a name that can stand as one key-expression chunk."""
    try:
        return keys.check_chunk(value, "--instance")
    except keys.KeyExprError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_service_arguments(parser: argparse.ArgumentParser, *, site_config: bool = True,
                          default_mode: Mode | None = None, instance: str | None = None) -> None:
    """The options every service has: Zenoh, `--site-config`, `--health-period`, `--log-level`;
    with `instance` (what the service is, for the help text) also `--instance NAME`, for services
    that several processes may run at once and that no gateway or node name identifies."""
    if instance is not None:
        parser.add_argument("--instance", default="main", type=instance_name,
                            help=f"name of this {instance} in its liveliness token and health key "
                                 "(default: %(default)s)")
    if site_config:
        parser.add_argument("--site-config", metavar="FILE", default="configs/site.toml",
                            help="site file (TOML) with the nodes, formations and gateways "
                                 "(default: %(default)s)")
    parser.add_argument("--health-period", metavar="SECONDS", type=float,
                        default=DEFAULT_HEALTH_PERIOD,
                        help="how often to publish this service's Health counters "
                             "(default: %(default)s)")
    parser.add_argument("--log-level", default="info",
                        choices=["debug", "info", "warning", "error"],
                        help="logging threshold on stderr (default: %(default)s)")
    add_zenoh_arguments(parser, default_mode=default_mode)


def run_service(args: argparse.Namespace, service: str, build: Callable[[argparse.Namespace], T],
                main: Callable[[T], int]) -> int:
    """The `run(args)` of a service: set up logging, build its typed configuration (a bad one
    exits with EXIT_CONFIG and a message naming the file and key), then `main(config)`."""
    setup_logging(args.log_level)
    try:
        config = build(args)
    except ConfigError as error:
        return report_config_error(f"cofuse {service}", error)
    return main(config)


def setup_logging(level: str) -> None:
    logging.basicConfig(level=level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    zenoh.init_log_from_env_or("error")


RELAY_JOIN_S = 1.0
"""How long an exiting process waits for the stop relay to log the signal it got."""


class StopEvent:
    """`threading.Event`'s `is_set`, `wait` and `set`, plus `request`, which a signal handler may
    call.

    A handler runs on the main thread between two bytecodes, and the main thread spends most of
    its idle time in `wait`, whose condition lock it holds for a moment on the way in and out: an
    `Event.set` in the handler then waits for that lock forever (`cofuse attitude` hung so on
    SIGTERM, in `Condition.wait`, on a loaded machine). So `request` takes no lock: it sets the
    flag that `is_set` reads and writes a byte to a pipe, and a daemon thread woken by that byte
    calls `set`, which wakes whoever waits."""

    def __init__(self) -> None:
        self._flag = False
        self._cond = threading.Condition(threading.Lock())
        self._wake: int | None = None

    def is_set(self) -> bool:
        return self._flag

    def set(self) -> None:
        with self._cond:
            self._flag = True
            self._cond.notify_all()

    def wait(self, timeout: float | None = None) -> bool:
        with self._cond:
            if not self._flag:
                self._cond.wait(timeout)
            return self._flag

    def request(self, signum: int = 0) -> None:
        """`set`, safe inside a signal handler (the class docstring), for signal `signum`."""
        self._flag = True
        if self._wake is None:  # no relay thread: nobody else waits on it
            return
        try:
            os.write(self._wake, bytes([signum & 0xFF]))
        except OSError:  # the pipe is full: a byte is already there to wake the relay
            pass

    def relay_signals(self) -> None:
        """Start the thread that turns `request` into `set` (once). It also logs the signal: a
        handler that wrote to stderr while the main thread was writing there would meet the
        stream's lock too (CPython raises "reentrant call" then)."""
        if self._wake is not None:
            return
        read, self._wake = os.pipe()
        os.set_blocking(self._wake, False)

        def relay() -> None:
            signum = os.read(read, 1)[0]
            name = signal.Signals(signum).name if signum in signal.valid_signals() else signum
            log.info("received %s, stopping", name)
            self.set()

        thread = threading.Thread(target=relay, name="cofuse-stop-relay", daemon=True)
        thread.start()
        # A process that stops at once could exit before the relay has logged the signal.
        atexit.register(lambda: self._flag and thread.join(RELAY_JOIN_S))


_STOP_REQUESTED = StopEvent()
"""Process-wide: one service runs per process, and a signal stops all of it."""


_RAISE_ON_STOP = False
"""Set inside `stop_raises()`."""


class StopRequested(BaseException):
    """A stop signal that came inside `stop_raises()`. A BaseException, like KeyboardInterrupt,
    so that no `except Exception` on the way swallows it."""


def _request_stop(signum: int, _frame: FrameType | None) -> None:
    _STOP_REQUESTED.request(signum)  # no lock and no logging here: see StopEvent
    if _RAISE_ON_STOP:
        raise StopRequested(signal.Signals(signum).name)


@contextlib.contextmanager
def stop_raises() -> Iterator[None]:
    """Inside this block a stop signal (or one already received) raises StopRequested at once,
    instead of only setting the flag that the main loop checks between steps. For start-up work
    that has nothing to finish and no step to check between: the fuser's import of the numerical
    stack took over 10 s under a CPU hog, longer than `cofuse up` waits for a process to stop.

    Any exception that leaves the block once a stop was requested comes out as StopRequested
    (chained): a C extension turns an exception raised while it initialises into an ImportError
    ("numpy._core.multiarray failed to import"), and that too is the stop."""
    global _RAISE_ON_STOP
    if _STOP_REQUESTED.is_set():
        raise StopRequested("stop requested before")
    _RAISE_ON_STOP = True
    try:
        yield
    except BaseException as exc:
        if _STOP_REQUESTED.is_set() and not isinstance(exc, StopRequested):
            raise StopRequested("stop requested during") from exc
        raise
    finally:
        _RAISE_ON_STOP = False


def install_stop_handlers() -> StopEvent:
    """Make SIGTERM and SIGINT (Ctrl-C) set the process's stop event instead of killing it.

    `cofuse` calls this before it imports a service, which can take a second or more (scipy,
    Rerun), and imports it inside `stop_raises()`, so a service stopped while it is still
    starting exits 0 at once. Install from the main thread."""
    _STOP_REQUESTED.relay_signals()
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, _request_stop)
    return _STOP_REQUESTED


class Shutdown:
    """SIGTERM and SIGINT (Ctrl-C) set `event` instead of raising, so the main loop finishes its
    step, closes its session and returns 0. Install from the main thread."""

    def __init__(self) -> None:
        self.event = install_stop_handlers()

    @property
    def requested(self) -> bool:
        return self.event.is_set()


class Counters:
    """Named cumulative counters for Health. `drop(reason, detail)` counts a discarded input and
    logs only the first of each reason, so a flood of bad frames cannot flood the log."""

    def __init__(self, names: Iterable[str] = ()) -> None:
        self._values: dict[str, int] = dict.fromkeys(names, 0)
        self._logged: set[str] = set()
        self._merged: dict[int, dict[str, int]] = {}
        self._sources: list[Callable[[], None]] = []
        self._lock = threading.Lock()

    def add_source(self, fold: Callable[[], None]) -> None:
        """Call `fold` before every read (`[]`, `snapshot`): a service that counts its hot path
        in plain attributes (the fuser, thousands of messages a second) folds them in with
        `add`/`drop` then, not under the lock once per message. Reads happen on the thread that
        owns those attributes (the main loop, which also publishes Health)."""
        self._sources.append(fold)

    def add(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._values[name] = self._values.get(name, 0) + n

    def set(self, name: str, value: int) -> None:
        with self._lock:
            self._values[name] = value

    def drop(self, reason: str, detail: str = "", n: int = 1) -> None:
        self.add(reason, n)
        with self._lock:
            first = reason not in self._logged
            self._logged.add(reason)
        if first:
            log.warning("dropped (%s)%s; further drops of this kind are only counted",
                        reason, f": {detail}" if detail else "")

    def merge(self, stats: object, *, counts: Iterable[str] = ()) -> None:
        """Bring the fields of a framer's counter dataclass (e.g. MtFramer.counters) into these
        counters: fields named in `counts` are plain counts, every other field counts discarded
        input and goes through `drop` (so its first occurrence is logged)."""
        previous = self._merged.setdefault(id(stats), {})
        for name, value in dataclasses.asdict(stats).items():
            delta = value - previous.get(name, 0)
            if delta:
                previous[name] = value
                if name in counts:
                    self.add(name, delta)
                else:
                    self.drop(name, n=delta)

    def __getitem__(self, name: str) -> int:
        for fold in self._sources:
            fold()
        with self._lock:
            return self._values.get(name, 0)

    def snapshot(self) -> dict[str, int]:
        for fold in self._sources:
            fold()
        with self._lock:
            return dict(self._values)


def now_ns() -> int:
    return time.time_ns()


def open_session(settings: ZenohSettings, stop: threading.Event | StopEvent
                 ) -> zenoh.Session | None:
    """A session, retrying until the router answers; None if `stop` is set first. A router
    does not wait for anybody, so its failure (e.g. the listen port is taken) is raised."""
    config = settings.to_config()
    is_router = json.loads(config.get_json("mode")) == "router"
    waiting_logged = False
    while not stop.is_set():
        try:
            return zenoh.open(config)
        except zenoh.ZError as exc:
            if is_router:
                raise
            if not waiting_logged:
                log.warning("no Zenoh router answers yet (%s); retrying until it does", exc)
                waiting_logged = True
            stop.wait(0.1)
    return None


class ServiceRuntime:
    """The Zenoh session, liveliness token, Health publication and shutdown of one service.

    Use as a context manager; `session` is None only if the service was stopped before the
    router answered, in which case `stopping` is already true.
    """

    def __init__(self, settings: ZenohSettings, site: str, service: str, instance: str,
                 counters: Counters, *, health_period: float = DEFAULT_HEALTH_PERIOD,
                 shutdown: Shutdown | None = None) -> None:
        self.site = keys.check_chunk(site, "site")
        self.service = keys.check_chunk(service, "service")
        self.instance = keys.check_chunk(instance, "instance")
        self.counters = counters
        self.health_period = health_period
        self.shutdown = shutdown or Shutdown()
        self.session: zenoh.Session | None = None
        self._settings = settings
        self._token: zenoh.LivelinessToken | None = None
        self._health_publisher: zenoh.Publisher | None = None
        self._started_ns = now_ns()
        self._next_health = 0.0
        self._gauges: list[Callable[[], dict[str, float]]] = []
        self._channel_subscribers: list[zenoh.Subscriber] = []

    def __enter__(self) -> ServiceRuntime:
        self.session = open_session(self._settings, self.shutdown.event)
        if self.session is None:
            return self
        self._token = self.session.liveliness().declare_token(
            keys.alive(self.site, self.service, self.instance))
        self._health_publisher = self.session.declare_publisher(
            keys.health(self.site, self.service, self.instance))
        log.info("%s/%s joined the Zenoh network", self.service, self.instance)
        return self

    def __exit__(self, *_exc) -> None:
        if self.session is None:
            return
        while self._channel_subscribers:
            self._channel_subscribers.pop().undeclare()
        try:
            self.publish_health()
            if self._token is not None:
                self._token.undeclare()
        finally:
            self.session.close()
            self.session = None

    @property
    def stopping(self) -> bool:
        return self.shutdown.requested or self.session is None

    def wait(self, seconds: float) -> bool:
        """Sleep up to `seconds`, waking at once on shutdown; True if stopping."""
        return self.shutdown.event.wait(seconds)

    def channel_subscriber(self, key: str, capacity: int) -> zenoh.Subscriber:
        """A subscriber whose samples wait in a FIFO channel of `capacity` until the main loop
        takes them (`try_recv`), with no Python on Zenoh's threads. A full channel makes Zenoh's
        receive task wait for room, and a session closed while it waits blocks until the close
        times out (10 s, "close operation timed out", seen when a fuser was stopped during its
        start-up on a loaded machine): so these are undeclared before the session closes."""
        assert self.session is not None
        subscriber = self.session.declare_subscriber(key, zenoh.handlers.FifoChannel(capacity))
        self._channel_subscribers.append(subscriber)
        return subscriber

    def undeclare(self, subscriber: zenoh.Subscriber) -> None:
        """Undeclare a `channel_subscriber` before the session closes."""
        self._channel_subscribers.remove(subscriber)
        subscriber.undeclare()

    def watch(self, inbox: Inbox) -> Inbox:
        """Publish `inbox`'s levels (depth, bytes, oldest age...) in every Health; `inbox`."""
        self._gauges.append(inbox.gauges)
        return inbox

    def tick(self) -> None:
        """Publish Health if it is due; call from the main loop."""
        now = time.monotonic()
        if now >= self._next_health:
            self._next_health = now + self.health_period
            self.publish_health()

    def publish_health(self) -> None:
        if self._health_publisher is None:
            return
        gauges: dict[str, float] = {}
        for levels in self._gauges:
            gauges.update(levels())
        message = Health(t_ns=now_ns(), service=self.service, instance=self.instance,
                         started_ns=self._started_ns, counters=self.counters.snapshot(),
                         gauges=gauges)
        self._health_publisher.put(encode(message))


def offer(inbox: queue.Queue, item: object, counters: Counters,
          reason: str = "inbox_full") -> None:
    """Hand `item` from a Zenoh callback to a plain queue.Queue without blocking; a full inbox
    drops the sample (counted) instead of stalling Zenoh's callback thread. `cofuse status`
    uses this; the other services use an Inbox (shared/inbox.py), which also bounds the bytes
    held and reports its depth and queue age in Health."""
    try:
        inbox.put_nowait(item)
    except queue.Full:
        counters.drop(reason, "the service is not keeping up with its input")
