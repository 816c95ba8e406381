"""The shared rule for message times against the receiver's clock (shared/clock.py)."""

import pytest
from cofuse.shared.clock import MAX_AHEAD_NS, MAX_BEHIND_NS, check_time, check_times

NOW = 1_700_000_000 * 10**9
CENTURY_NS = 100 * 365 * 24 * 3600 * 10**9


@pytest.mark.parametrize("t_ns", [NOW, NOW + MAX_AHEAD_NS, NOW - MAX_BEHIND_NS, NOW - 10**9])
def test_times_within_the_tolerance_are_plausible(t_ns):
    assert check_time(t_ns, NOW) is None


def test_too_far_ahead_or_behind_says_which_and_by_how_much():
    assert check_time(NOW + MAX_AHEAD_NS + 1, NOW) == \
        "60 s ahead of this host's clock (tolerance 60 s)"
    assert check_time(NOW + CENTURY_NS, NOW).startswith("3.1536e+09 s ahead")
    assert "behind this host's clock (tolerance 3.16224e+07 s)" in check_time(0, NOW)
    assert check_time(NOW + 10, NOW, max_ahead_ns=5) is not None


def test_check_times_names_the_first_implausible_field_and_skips_none():
    assert check_times(NOW, t_ns=NOW, valid_from_ns=None) is None
    assert check_times(NOW, t_ns=NOW, fitted_at_ns=NOW + CENTURY_NS,
                       valid_from_ns=0).startswith("`fitted_at_ns` is 3.1536e+09 s ahead")
