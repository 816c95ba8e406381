"""The Supervisor of `cofuse up` with real processes: a child that dies is started again after
its backoff with its log appended to, one that keeps dying is given up on, and one that exits
with the configuration-error code is given up on at once."""

from __future__ import annotations

import time

import pytest
from cofuse.services.up.plan import ProcessSpec
from cofuse.services.up.supervisor import RestartPolicy, Supervisor, dump_stacks

from .conftest import REPO, SITE_FILE, free_port, poll

pytestmark = pytest.mark.integration


def test_a_child_that_keeps_dying_is_restarted_with_backoff_then_given_up_on(tmp_path):
    policy = RestartPolicy(first_delay_s=0.2, max_restarts=2, window_s=60.0)
    supervisor = Supervisor(tmp_path / "logs", cwd=REPO, policy=policy)
    # `cofuse status` exits 1 at once when no router answers: a child that dies every time.
    dying = supervisor.start(ProcessSpec("status/dying", (
        "status", "--connect", f"tcp/127.0.0.1:{free_port()}", "--site-config", str(SITE_FILE)),
        stage=0))
    # A bad option is a configuration error (exit 2): a restart would fail the same way.
    wrong = supervisor.start(ProcessSpec("status/wrong", ("status", "--watch", "0"), stage=0))
    starts = {dying.name: [time.monotonic()], wrong.name: [time.monotonic()]}
    pids = {dying.name: [dying.process.pid], wrong.name: [wrong.process.pid]}

    def tend() -> bool:
        given_up = supervisor.tend()
        for child in supervisor.children:
            if child.process.pid != pids[child.name][-1]:
                pids[child.name].append(child.process.pid)
                starts[child.name].append(time.monotonic())
        return len(given_up) == 2

    assert poll(tend, 60, interval=0.01), [(c.name, c.restarts, c.exit_code)
                                           for c in supervisor.children]
    assert (wrong.restarts, wrong.exit_code, len(wrong.deaths)) == (0, 2, 1)
    assert (dying.restarts, dying.exit_code, len(dying.deaths)) == (2, 1, 3)
    assert len(set(pids[dying.name])) == 3
    # Each restart waited its backoff after the death before it: 0.2 s, then 0.4 s.
    for death, start, delay in zip(dying.deaths, starts[dying.name][1:], (0.2, 0.4)):
        assert start - death >= delay - 0.02, (start - death, delay)
    log = dying.log_path.read_text()
    assert log.count("started again (restart ") == 2 and "(restart 2)" in log
    assert log.count("no Zenoh router answers") == 3, log
    assert "--watch must be a positive number" in wrong.log_path.read_text()
    supervisor.stop(1.0)  # nothing left running, nothing started again
    assert supervisor.tend() == [dying, wrong] and dying.restarts == 2


def test_a_child_asked_for_its_stacks_writes_them_to_its_log_and_keeps_running(tmp_path):
    # What `cofuse up` does to a child that would not stop, before it kills it: the log then
    # says where it hung. `cofuse status` without a router waits in open_session.
    supervisor = Supervisor(tmp_path / "logs", cwd=REPO)
    child = supervisor.start(ProcessSpec("status/waiting", (
        "status", "--connect", f"tcp/127.0.0.1:{free_port()}", "--site-config", str(SITE_FILE),
        "--watch", "1"), stage=0))
    try:
        assert poll(lambda: "no Zenoh router answers" in child.log_path.read_text(), 60), \
            child.log_path.read_text()
        dump_stacks(child.process, wait_s=0.2)
        assert poll(lambda: "in open_session" in child.log_path.read_text(), 30), \
            child.log_path.read_text()
        assert child.process.poll() is None  # a stack dump is not a stop
    finally:
        supervisor.stop(10.0)
    assert child.exit_code == 0  # it still stops cleanly on SIGTERM
