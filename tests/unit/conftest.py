"""Fixtures shared by the unit tests."""

from __future__ import annotations

import os
import signal
from collections.abc import Callable
from pathlib import Path

import pytest
from hypothesis import settings

# The property tests (tests/unit/test_properties_*.py, issue 9): 1000 examples per entry point,
# the same ones on every run (derandomize: CI is reproducible, and a red run is the code's fault,
# not the draw's), no per-example deadline (a loaded 2-core CI machine is slow, not wrong), no
# example database to write into the checkout.
settings.register_profile("ci", max_examples=1000, deadline=None, derandomize=True,
                          database=None, print_blob=True)
settings.load_profile("ci")

# The team's copy of the public data sets sits beside the checkout (../shared/data), on every
# developer machine and in CI; a checkout elsewhere (a git worktree, say) finds it through
# COFUSE_DATA, else has only the small fixtures.
DATA_ROOT = Path(os.environ.get("COFUSE_DATA")
                 or Path(__file__).resolve().parents[3] / "shared" / "data")


@pytest.fixture(autouse=True)
def _stop_handlers_restored():
    """A test that runs a service's `cli.main` leaves its stop handlers installed in this process:
    put the test process's own back, so no test depends on which ran before it."""
    previous = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    yield
    for signum, handler in previous.items():
        signal.signal(signum, handler)


@pytest.fixture
def full_dataset() -> Callable[[str], Path]:
    """The path of a whole data set by folder name. Without it the test is skipped, except in
    CI (CI=true), where the data is always laid beside the clone: there its absence fails, so the
    real-data acceptance checks can never be skipped unnoticed."""

    def find(name: str) -> Path:
        path = DATA_ROOT / name
        if not path.is_dir():
            message = f"the full data set {name} is not at {path}"
            if os.environ.get("CI"):
                pytest.fail(message)
            pytest.skip(message)
        return path

    return find
