"""Shared service helpers: counters (the Zenoh options: test_zenoh_config.py)."""

from cofuse.shared import service


def test_counters_count_every_drop_and_log_the_first(caplog):
    counters = service.Counters(["frames"])
    for _ in range(3):
        counters.drop("bad_fcs", "frame 1")
    counters.add("frames", 2)
    assert counters.snapshot() == {"frames": 2, "bad_fcs": 3}
    assert sum("bad_fcs" in r.message for r in caplog.records) == 1


def _run(code: str) -> str:
    """Run `code` in a fresh interpreter (the stop handlers and flag are process-wide)."""
    import subprocess
    import sys

    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    return result.stdout.strip()


def test_a_stop_signal_inside_stop_raises_interrupts_the_work_at_once():
    # Inside the block, SIGTERM ends a 60 s wait by raising; the flag is set as well.
    assert _run("""
import os, signal, time
from cofuse.shared import service
stop = service.install_stop_handlers()
try:
    with service.stop_raises():
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(60)
    print("not interrupted")
except service.StopRequested as exc:
    print("interrupted", exc, stop.is_set())
""") == "interrupted SIGTERM True"


def test_outside_stop_raises_a_stop_signal_only_sets_the_flag_and_a_later_block_raises():
    assert _run("""
import os, signal
from cofuse.shared import service
stop = service.install_stop_handlers()
os.kill(os.getpid(), signal.SIGINT)
print("flag", stop.wait(60))
try:
    with service.stop_raises():
        print("entered")
except service.StopRequested:
    print("raised on entry")
""") == "flag True\nraised on entry"


def test_an_exception_that_a_stop_turned_into_another_comes_out_as_the_stop():
    # As a C extension's import does: the StopRequested raised in it becomes an ImportError.
    assert _run("""
import os, signal
from cofuse.shared import service
service.install_stop_handlers()
try:
    with service.stop_raises():
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(10**8): pass
        except service.StopRequested:
            raise ImportError("numpy._core.multiarray failed to import")
except service.StopRequested as exc:
    print("stopped", type(exc.__cause__).__name__)
""") == "stopped ImportError"
    # Without a stop request an exception is left as it is.
    assert _run("""
from cofuse.shared import service
service.install_stop_handlers()
try:
    with service.stop_raises():
        raise ImportError("a real one")
except ImportError as exc:
    print("import error", exc)
""") == "import error a real one"


def test_a_stop_signal_while_the_main_thread_holds_the_stop_events_lock_does_not_hang():
    # The main thread holds the event's condition lock on its way into and out of wait(); a
    # handler that took that lock (threading.Event.set) waited for itself for ever: `cofuse
    # attitude` did, on SIGTERM on a loaded machine. The flag is set at once, and a thread that
    # waits on the event wakes once the lock is free.
    assert _run("""
import os, signal, threading
from cofuse.shared import service
stop = service.install_stop_handlers()
woke = []
waiter = threading.Thread(target=lambda: woke.append(stop.wait(60)))
waiter.start()
with stop._cond:
    os.kill(os.getpid(), signal.SIGTERM)
    for _ in range(10000): pass
    print("handled", stop.is_set())
waiter.join(60)
print("woken", woke, stop.wait(0))
""") == "handled True\nwoken [True] True"


def test_the_stop_signal_is_logged_once_from_outside_the_handler():
    # A handler that logged wrote to stderr, whose buffer lock the interrupted main thread may
    # hold; the relay thread logs it instead, once however many signals come.
    import subprocess
    import sys

    result = subprocess.run([sys.executable, "-c", """
import logging, os, signal
from cofuse.shared import service
logging.basicConfig(level="INFO")
stop = service.install_stop_handlers()
for _ in range(3):
    os.kill(os.getpid(), signal.SIGTERM)
print("stopped", stop.wait(60))
"""], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "stopped True"
    assert result.stderr.count("received SIGTERM, stopping") == 1, result.stderr
