"""The fuser's current model against forged times (services/fuse/current_model.py, issue 9)."""

import time

import pytest
from cofuse.services.fuse.current_model import CurrentModel
from cofuse.shared.clock import MAX_AHEAD_NS
from cofuse.shared.messages import PathLossModelMsg, encode
from cofuse.shared.service import Counters

NOW = 1_700_000_000 * 10**9
CENTURY_NS = 100 * 365 * 24 * 3600 * 10**9


def model(A: float = -40.0, fitted_at_ns: int = NOW - 10**9, **fields) -> bytes:
    values = dict(t_ns=NOW, kind="log", A=A, n=2.0, sigma=3.0, n_samples=500,
                  residual_sigma=3.0, fitted_at_ns=fitted_at_ns) | fields
    return encode(PathLossModelMsg(**values))


def test_a_model_fitted_a_century_ahead_is_dropped_and_genuine_refits_still_apply():
    counters = Counters()
    current = CurrentModel(counters, clock=lambda: NOW)
    assert current.offer(model()) is not None
    assert current.offer(model(A=-10.0, fitted_at_ns=NOW + CENTURY_NS)) is None
    assert counters["implausible_model"] == 1 and current.model.A == -40.0
    refit = current.offer(model(A=-41.0, fitted_at_ns=NOW))
    assert refit is not None and refit.A == -41.0
    assert counters["models"] == 2 and counters["models_not_newer"] == 0


@pytest.mark.parametrize("fields", [
    dict(t_ns=NOW + CENTURY_NS),
    dict(valid_from_ns=NOW + CENTURY_NS),
    dict(valid_from_ns=NOW + MAX_AHEAD_NS + 1),
    dict(fitted_at_ns=0),  # an unset clock
    dict(t_ns=1, fitted_at_ns=1),
])
def test_any_implausible_time_of_a_model_drops_it(fields):
    counters = Counters()
    current = CurrentModel(counters, clock=lambda: NOW)
    assert current.offer(model(**fields)) is None
    assert counters["implausible_model"] == 1 and current.model is None


def test_a_model_within_the_tolerance_is_taken():
    # A calibration host up to a minute ahead, a model scheduled a second after its fit.
    current = CurrentModel(Counters(), clock=lambda: NOW)
    ahead = NOW + MAX_AHEAD_NS - 10**9
    assert current.offer(model(t_ns=ahead, fitted_at_ns=ahead, valid_from_ns=ahead + 10**9))


def test_the_default_clock_is_this_hosts():
    now = time.time_ns()
    current = CurrentModel(Counters())
    assert current.offer(model(t_ns=now, fitted_at_ns=now)) is not None
    assert current.offer(model(t_ns=now, fitted_at_ns=now + CENTURY_NS)) is None
