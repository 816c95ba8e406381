"""The processes of a `cofuse up` run (and of `cofuse bench pipeline`): start each as
`python -m cofuse.services.cli ...`, start one that dies again (with backoff), give up on one
that keeps dying, stop them all in order.

Children run in their own process group, so a Ctrl-C in the terminal reaches `cofuse up` alone
and the children are stopped in order (data sources first, the router last) instead of all at
once; each is also told by the kernel to stop (SIGTERM) if `cofuse up` itself dies, so no run
leaves orphans. Each child's stdout and stderr go to `{run_dir}/logs/{name}.log`, every start of
it appended, after a line that says why it was started again.

A child that exits when nothing asked it to is started again with the same command line after a
backoff (RestartPolicy: 0.5 s, doubling with each death within the window, at most 8 s); the
services reconnect to a restarted router by themselves, and a restarted fuser continues its
tracks from the router's last estimates. A child that dies more than `max_restarts` times within
`window_s`, exits with the configuration-error code (it would fail the same way again) or may
not be restarted (ProcessSpec.restart: the recorder, `viz --save`) is given up on, and the run
with it.
"""

from __future__ import annotations

import ctypes
import logging
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from cofuse.services.up.plan import ProcessSpec
from cofuse.shared.config import EXIT_CONFIG

log = logging.getLogger("cofuse.up")

COFUSE = (sys.executable, "-m", "cofuse.services.cli")
LOCALHOST = "127.0.0.1"
PR_SET_PDEATHSIG = 1
TAIL_LINES = 15


_PRCTL = ctypes.CDLL(None, use_errno=True).prctl  # looked up before any fork


def _stop_with_parent() -> None:  # runs in the child between fork and exec: nothing but a syscall
    _PRCTL(PR_SET_PDEATHSIG, signal.SIGTERM)


@dataclass(frozen=True)
class RestartPolicy:
    """When a child that died is started again, and when the run gives up on it.

    The k-th death within the last `window_s` seconds waits `first_delay_s · 2^(k-1)` (at most
    `max_delay_s`) before the restart; death number `max_restarts + 1` within the window gives
    up. With the defaults a child that dies at once every time is started 5 more times over
    15.5 s, and a service that dies once an hour is restarted for ever."""

    first_delay_s: float = 0.5
    max_delay_s: float = 8.0
    max_restarts: int = 5
    window_s: float = 60.0

    def delay(self, deaths: Iterable[float], now: float) -> float | None:
        """Seconds to wait before restarting a child that died at the monotonic times `deaths`
        (the last one now); None: it keeps dying, give up."""
        recent = sum(1 for t in deaths if now - t < self.window_s)
        if recent > self.max_restarts:
            return None
        return min(self.max_delay_s, self.first_delay_s * 2 ** max(recent - 1, 0))


@dataclass
class Child:
    spec: ProcessSpec
    process: subprocess.Popen
    log_path: Path
    exit_code: int | None = None
    stop_seconds: float | None = None
    restarts: int = 0
    """How many times it was started again after dying."""
    deaths: list[float] = field(default_factory=list)
    """Monotonic times at which it exited on its own."""
    restart_at: float | None = None
    """While it waits to be started again: when (monotonic)."""
    given_up: bool = False

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def restarting(self) -> bool:
        return self.restart_at is not None

    def poll(self) -> int | None:
        if self.exit_code is None:
            self.exit_code = self.process.poll()
        return self.exit_code

    def tail(self, lines: int = TAIL_LINES) -> str:
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return ""
        return "\n".join(text.splitlines()[-lines:])


class Supervisor:
    """Starts, watches, restarts and stops the children of one run."""

    def __init__(self, log_dir: Path, *, cwd: Path | None = None,
                 policy: RestartPolicy = RestartPolicy()) -> None:
        self.log_dir = log_dir
        self.cwd = cwd
        self.policy = policy
        self.children: list[Child] = []
        log_dir.mkdir(parents=True, exist_ok=True)

    def start(self, spec: ProcessSpec) -> Child:
        log_path = self.log_dir / (spec.name.replace("/", "-") + ".log")
        child = Child(spec, self._spawn(spec, log_path, "wb"), log_path)
        self.children.append(child)
        return child

    def _spawn(self, spec: ProcessSpec, log_path: Path, mode: str) -> subprocess.Popen:
        with open(log_path, mode) as output:
            process = subprocess.Popen([*COFUSE, *spec.args], stdin=subprocess.DEVNULL,
                                       stdout=output, stderr=subprocess.STDOUT, cwd=self.cwd,
                                       process_group=0, preexec_fn=_stop_with_parent)
        log.debug("started %s (pid %d): cofuse %s", spec.name, process.pid, " ".join(spec.args))
        return process

    def tend(self) -> list[Child]:
        """Schedule the restart of each child that has died, start again those whose backoff
        is over (and whose `needs` exist); the children given up on (call it from the run's
        loop)."""
        now = time.monotonic()
        for child in self.children:
            if child.given_up:
                continue
            if child.restart_at is None:
                code = child.poll()
                if code is None:
                    continue
                child.deaths.append(now)
                delay = (self.policy.delay(child.deaths, now)
                         if child.spec.restart and code != EXIT_CONFIG else None)
                if delay is None:
                    child.given_up = True
                    continue
                child.restart_at = now + delay
                log.warning("%s (pid %d) exited with code %d; starting it again in %.1f s "
                            "(restart %d)", child.name, child.process.pid, code, delay,
                            child.restarts + 1)
            elif now >= child.restart_at and all(p.exists() for p in child.spec.needs):
                with open(child.log_path, "ab") as output:
                    output.write(f"\n--- cofuse up: exited with code {child.exit_code}; "
                                 f"started again (restart {child.restarts + 1}) ---\n".encode())
                child.process = self._spawn(child.spec, child.log_path, "ab")
                child.exit_code = None
                child.restart_at = None
                child.restarts += 1
        return [child for child in self.children if child.given_up]

    def stop(self, timeout_s: float, stages: Iterable[int] | None = None) -> None:
        """SIGTERM each stage's children (sources first), wait up to `timeout_s` for the stage,
        SIGKILL what is left. `stages`: only these (default: all). A child waiting for its
        restart is not started again."""
        present = {child.spec.stage for child in self.children}
        for stage in sorted(present if stages is None else present & set(stages)):
            self._stop_stage([c for c in self.children if c.spec.stage == stage], timeout_s)

    def _stop_stage(self, children: Iterable[Child], timeout_s: float) -> None:
        running = [child for child in children if child.poll() is None]
        started = time.monotonic()
        for child in running:
            child.process.send_signal(signal.SIGTERM)
        deadline = started + timeout_s
        for child in running:
            try:
                child.exit_code = child.process.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("%s (pid %d) did not stop within %.0f s of SIGTERM; killing it "
                            "(its threads' stacks are in its log)",
                            child.name, child.process.pid, timeout_s)
                dump_stacks(child.process)
                child.process.kill()  # a no-op if it ended meanwhile (Popen knows; os.kill raised)
                child.process.wait()
                child.exit_code = child.process.returncode
            child.stop_seconds = time.monotonic() - started


STACK_DUMP_SIGNAL = signal.SIGUSR1
"""Every service writes the stacks of all its threads to stderr (its log) on this signal
(services/cli.py), so a process that has to be killed leaves the reason it hung behind."""


def dump_stacks(process: subprocess.Popen, wait_s: float = 1.0) -> None:
    """Ask `process` for its stacks and give it `wait_s` to write them."""
    try:
        process.send_signal(STACK_DUMP_SIGNAL)
        process.wait(wait_s)
    except subprocess.TimeoutExpired:
        pass


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nobody listens on right now."""
    with socket.socket() as probe:
        probe.bind((LOCALHOST, 0))
        return probe.getsockname()[1]


def accepts(port: int) -> bool:
    """Whether something listens on 127.0.0.1:`port` (a router that has started)."""
    try:
        with socket.create_connection((LOCALHOST, port), timeout=0.2):
            return True
    except OSError:
        return False
