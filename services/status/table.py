"""What `cofuse status` shows: the services of a site, from their liveliness tokens and their
newest Health, and which of them need a look.

No transport here: `ServiceTable` is fed tokens and Health messages with the monotonic time at
which they arrived (services/status/cli.py does the Zenoh side), `render` lays the table out.
Staleness is judged by when a Health arrived here, not by its `t_ns`, so a service whose clock
is off is not marked for that.
"""

from __future__ import annotations

import textwrap
from dataclasses import dataclass

from cofuse.shared.messages import Health

ALIVE = "alive"
NO_HEALTH = "no health"
"""Its token is up, no Health has arrived yet (within the stale time)."""
STALE = "stale"
"""Its token is up, but no Health arrived for longer than the stale time: hung or cut off."""
GONE = "gone"
"""It published Health but has no token (any more): stopped, died or unreachable."""

NS = 1_000_000_000


@dataclass
class Row:
    service: str
    instance: str
    first_seen: float
    """Monotonic time at which its token (the latest time it came up) or first Health arrived."""
    alive: bool = False
    health: Health | None = None
    health_at: float | None = None
    """Monotonic time at which its newest Health arrived."""
    gone_at: float | None = None
    """When its token last vanished: a Health from before is from a process that is gone."""

    @property
    def fresh_health(self) -> bool:
        """Whether its newest Health is from the process whose token is up."""
        return self.health_at is not None and (self.gone_at is None
                                               or self.health_at > self.gone_at)

    @property
    def name(self) -> str:
        return f"{self.service}/{self.instance}"


class ServiceTable:
    """Every service seen on a site: its token, its newest Health, and its state."""

    def __init__(self, stale_s: float) -> None:
        self.stale_s = stale_s
        self._rows: dict[tuple[str, str], Row] = {}

    def _row(self, service: str, instance: str, now: float) -> Row:
        return self._rows.setdefault((service, instance), Row(service, instance, now))

    def token(self, service: str, instance: str, alive: bool, now: float) -> None:
        """The liveliness token alive/{service}/{instance} was declared (True) or is gone."""
        if alive or (service, instance) in self._rows:
            row = self._row(service, instance, now)
            if alive and not row.alive:
                row.first_seen = now  # a restarted service gets the stale time afresh
            elif not alive:
                row.gone_at = now
            row.alive = alive

    def health(self, service: str, instance: str, health: Health, now: float) -> None:
        """A Health arrived on health/{service}/{instance} (Zenoh keeps one publisher's order
        on one key: the last to arrive is the newest)."""
        row = self._row(service, instance, now)
        row.health, row.health_at = health, now

    def state(self, row: Row, now: float) -> str:
        if not row.alive:
            return GONE
        since = row.health_at if row.fresh_health else row.first_seen
        if now - since > self.stale_s:
            return STALE
        return ALIVE if row.fresh_health else NO_HEALTH

    def rows(self) -> list[Row]:
        return [self._rows[key] for key in sorted(self._rows)]

    def reported(self) -> bool:
        """Whether every service whose token is up has sent a Health."""
        return all(row.fresh_health for row in self._rows.values() if row.alive)

    def healthy(self, now: float) -> bool:
        """At least one service, and every one alive with a fresh Health."""
        return bool(self._rows) and all(self.state(row, now) == ALIVE
                                        for row in self._rows.values())


def _span(seconds: float) -> str:
    """A duration the way a person reads it: 42 s, 3m07s, 2h05m, 3d04h."""
    seconds = max(0, int(seconds))
    if seconds < 60:
        return f"{seconds} s"
    minutes, s = divmod(seconds, 60)
    if minutes < 60:
        return f"{minutes}m{s:02d}s"
    hours, m = divmod(minutes, 60)
    if hours < 24:
        return f"{hours}h{m:02d}m"
    days, h = divmod(hours, 24)
    return f"{days}d{h:02d}h"


def render(table: ServiceTable, *, site: str, now: float, now_ns: int, zeros: bool = False,
           width: int | None = None) -> list[str]:
    """The table, a line per service (its counters wrapped at `width` onto indented lines when
    `width` is given, e.g. on a terminal). `now` is monotonic, `now_ns` the wall clock (for how
    long each service has been up). Counters that are 0 are left out unless `zeros`."""
    rows = table.rows()
    marked = sum(table.state(row, now) != ALIVE for row in rows)
    lines = [f"site {site}: {len(rows)} service(s)"
             + (f", {marked} marked" if marked else ", all alive with fresh health")]
    if not rows:
        return lines
    name_width = max(len("service"), *(len(row.name) for row in rows))
    header = f"{'service':<{name_width}}  {'state':<9}  {'up':>6}  {'health':>6}  "
    lines.append(header + "counters")
    for row in rows:
        health = row.health
        up = "-" if health is None else _span((now_ns - health.started_ns) / NS)
        age = "-" if row.health_at is None else f"{now - row.health_at:.1f}s"
        counters = [] if health is None else [f"{name}={value}" for name, value
                                              in sorted(health.counters.items())
                                              if zeros or value]
        prefix = (f"{row.name:<{name_width}}  {table.state(row, now):<9}  {up:>6}  "
                  f"{age:>6}  ")
        text = " ".join(counters) or "-"
        if width is None or width - len(prefix) < 20:
            lines.append(prefix + text)
            continue
        wrapped = textwrap.wrap(text, width - len(prefix), break_on_hyphens=False) or ["-"]
        lines.append(prefix + wrapped[0])
        lines += [" " * len(prefix) + more for more in wrapped[1:]]
    return lines
