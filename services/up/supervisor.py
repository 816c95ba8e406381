"""The processes of a `cofuse up` run (and of `cofuse bench pipeline`): start each as
`python -m cofuse.services.cli ...`, notice one that dies, stop them all in order.

Children run in their own process group, so a Ctrl-C in the terminal reaches `cofuse up` alone
and the children are stopped in order (data sources first, the router last) instead of all at
once; each is also told by the kernel to stop (SIGTERM) if `cofuse up` itself dies, so no run
leaves orphans. Each child's stdout and stderr go to `{run_dir}/logs/{name}.log`.
"""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from cofuse.services.up.plan import ProcessSpec

log = logging.getLogger("cofuse.up")

COFUSE = (sys.executable, "-m", "cofuse.services.cli")
LOCALHOST = "127.0.0.1"
PR_SET_PDEATHSIG = 1
TAIL_LINES = 15


_PRCTL = ctypes.CDLL(None, use_errno=True).prctl  # looked up before any fork


def _stop_with_parent() -> None:  # runs in the child between fork and exec: nothing but a syscall
    _PRCTL(PR_SET_PDEATHSIG, signal.SIGTERM)


@dataclass
class Child:
    spec: ProcessSpec
    process: subprocess.Popen
    log_path: Path
    exit_code: int | None = None
    stop_seconds: float | None = None

    @property
    def name(self) -> str:
        return self.spec.name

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
    """Starts, watches and stops the children of one run."""

    def __init__(self, log_dir: Path, *, cwd: Path | None = None) -> None:
        self.log_dir = log_dir
        self.cwd = cwd
        self.children: list[Child] = []
        log_dir.mkdir(parents=True, exist_ok=True)

    def start(self, spec: ProcessSpec) -> Child:
        log_path = self.log_dir / (spec.name.replace("/", "-") + ".log")
        with open(log_path, "wb") as output:
            process = subprocess.Popen([*COFUSE, *spec.args], stdin=subprocess.DEVNULL,
                                       stdout=output, stderr=subprocess.STDOUT, cwd=self.cwd,
                                       process_group=0, preexec_fn=_stop_with_parent)
        child = Child(spec, process, log_path)
        self.children.append(child)
        log.debug("started %s (pid %d): cofuse %s", spec.name, process.pid, " ".join(spec.args))
        return child

    def dead(self) -> list[Child]:
        """Children that have exited (on their own, when nothing asked them to)."""
        return [child for child in self.children if child.poll() is not None]

    def stop(self, timeout_s: float, stages: Iterable[int] | None = None) -> None:
        """SIGTERM each stage's children (sources first), wait up to `timeout_s` for the stage,
        SIGKILL what is left. `stages`: only these (default: all)."""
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
                log.warning("%s (pid %d) did not stop within %.0f s of SIGTERM; killing it",
                            child.name, child.process.pid, timeout_s)
                os.kill(child.process.pid, signal.SIGKILL)
                child.process.wait()
                child.exit_code = child.process.returncode
            child.stop_seconds = time.monotonic() - started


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
