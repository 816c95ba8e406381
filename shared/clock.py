"""How far a message's time may be from the receiver's clock: one rule for every service.

Every cofuse time is integer nanoseconds since the Unix epoch, stamped by the host that measured
or computed the thing (a gateway, an IMU publisher, the calibration service). A receiver compares
it with its own clock, `shared.service.now_ns()`:

- **ahead by more than MAX_AHEAD_NS (60 s)** — no host of a running site is that far ahead of
  another: hosts kept by NTP agree within milliseconds, and 60 s also covers one whose NTP has not
  converged yet and the calibration service's `--lead` (at most 30 s, see `cofuse calibrate`).
  A time further ahead is a clock fault or a forgery, and it would win every "newer than" test
  for as long as it is ahead (issue 9: a model fitted "100 years from now" made every fuser ignore
  every genuine refit). The tolerance is also the longest such a message can still win.
- **behind by more than MAX_BEHIND_NS (366 days)** — a clock that was never set (the Unix epoch,
  a board without a real-time clock), a zero, or a forged value. A year also leaves room for a
  model saved by the calibration service and republished after months of downtime; what is older
  than that is refitted, not served.

A recording replayed with `cofuse replay` keeps its recorded times, so a live service that
applies this rule drops what is older than a year: give a fuser such a recording's model with
`--model FILE` (pinned models are not checked), as docs/record-replay.md does.

No transport code: pass the receiver's `now_ns` in.
"""

from __future__ import annotations

import argparse

NS_PER_S = 1_000_000_000
MAX_AHEAD_NS = 60 * NS_PER_S
"""A time at most this far ahead of the receiver's clock is plausible (see the module text)."""
MAX_BEHIND_NS = 366 * 24 * 3600 * NS_PER_S
"""A time at most this far behind the receiver's clock is plausible (see the module text)."""
READING_MAX_AHEAD_NS = 2 * NS_PER_S
"""Readings and attitude samples are stamped when they are measured, by hosts that NTP keeps
within milliseconds of each other: one stamped more than 2 s ahead of the fuser's clock is a
clock fault or a forgery. The bound is tighter than MAX_AHEAD_NS because such a sample would
otherwise advance the fuser's attitude clock (and a round's reading clock) by as much, releasing
rounds before their attitude came; 2 s still covers a host whose NTP is settling."""


def check_time(t_ns: int, now_ns: int, *, max_ahead_ns: int = MAX_AHEAD_NS,
               max_behind_ns: int = MAX_BEHIND_NS) -> str | None:
    """None if `t_ns` is plausible at the receiver's `now_ns`, else why not (for a log line)."""
    offset = t_ns - now_ns
    if offset > max_ahead_ns:
        return (f"{offset / NS_PER_S:.6g} s ahead of this host's clock "
                f"(tolerance {max_ahead_ns / NS_PER_S:g} s)")
    if -offset > max_behind_ns:
        return (f"{-offset / NS_PER_S:.6g} s behind this host's clock "
                f"(tolerance {max_behind_ns / NS_PER_S:g} s)")
    return None


def check_times(now_ns: int, **times: int | None) -> str | None:
    """`check_time` of each named time that is not None; None if all are plausible, else the
    first implausible one, named: e.g. "`fitted_at_ns` is 3.15e+09 s ahead of ...". """
    for name, t_ns in times.items():
        if t_ns is not None and (problem := check_time(t_ns, now_ns)) is not None:
            return f"`{name}` is {problem}"
    return None


def add_clock_check_argument(parser: argparse.ArgumentParser, what: str) -> None:
    """--clock-check / --no-clock-check (default on) of a service that applies these rules to
    `what` it receives."""
    parser.add_argument("--clock-check", action=argparse.BooleanOptionalAction, default=True,
                        help=f"drop {what} stamped more than 2 s ahead of this host's clock or "
                             "more than a year behind it (counted as ahead_of_clock / "
                             "behind_clock); --no-clock-check for a replay of an old recording, "
                             "which keeps its recorded times")
