"""What `cofuse up` shows while it runs: per formation its estimate rate and error against the
truth, per service whether it is alive, how often it was restarted, and its Health counters.

`Monitor` is fed decoded messages, liveliness changes and restarts by the run's loop (no
transport here),
`status_lines` renders one screen of it, `summary` the final figures.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from cofuse.services.viz.accuracy import FormationAccuracy, TruthHistory, position_error
from cofuse.shared.messages import Estimate, GroundTruth, Health

# The counters worth a glance in the status line of each service, when it has them.
HEADLINE_COUNTERS = ("frames", "published_rss", "published", "beacons", "samples_written",
                     "estimates", "epochs", "fits", "models_published", "rss_batches",
                     "transports_open")
DROP_HINTS = ("malformed", "dropped", "late", "unknown", "bad", "stale", "lost", "full",
              "unread", "no_model")


@dataclass
class ServiceStatus:
    alive: bool = False
    counters: dict[str, int] = field(default_factory=dict)
    restarts: int = 0
    restarting: bool = False
    """Its process died and waits for its restart."""


class Monitor:
    def __init__(self, formations: list[str], services: list[str]) -> None:
        self.accuracy = {name: FormationAccuracy() for name in formations}
        self._truth = {name: TruthHistory() for name in formations}
        self.services = {name: ServiceStatus() for name in services}
        self.unknown = 0

    def estimate(self, estimate: Estimate) -> None:
        accuracy = self.accuracy.get(estimate.formation)
        if accuracy is None:
            self.unknown += 1
            return
        accuracy.add(estimate.t_ns, position_error(estimate, self._truth[estimate.formation]))

    def truth(self, truth: GroundTruth) -> None:
        history = self._truth.get(truth.formation)
        if history is None:
            self.unknown += 1
            return
        history.add(truth)

    def health(self, health: Health) -> None:
        status = self.services.setdefault(f"{health.service}/{health.instance}", ServiceStatus())
        status.counters = dict(health.counters)

    def liveliness(self, service: str, instance: str, alive: bool) -> None:
        self.services.setdefault(f"{service}/{instance}", ServiceStatus()).alive = alive

    def restart_state(self, name: str, restarts: int, restarting: bool) -> None:
        status = self.services.setdefault(name, ServiceStatus())
        status.restarts, status.restarting = restarts, restarting

    def all_alive(self) -> bool:
        return all(status.alive for status in self.services.values())

    def summary(self) -> dict[str, dict]:
        return {name: accuracy.summary() for name, accuracy in self.accuracy.items()}


def _metres(value: float | None) -> str:
    return "   -  " if value is None else f"{value:6.3f}"


def _hertz(value: float | None) -> str:
    return "  -  " if value is None else f"{value:5.1f}"


def _counters(counters: dict[str, int]) -> str:
    headline = [f"{k}={counters[k]}" for k in HEADLINE_COUNTERS if k in counters]
    drops = [f"{k}={v}" for k, v in sorted(counters.items())
             if v and k not in HEADLINE_COUNTERS and any(h in k for h in DROP_HINTS)]
    return " ".join(headline + drops)


def status_lines(monitor: Monitor, *, title: str, elapsed_s: float, width: int = 100) -> list[str]:
    """One screen: the run, a line per formation, a line per service."""
    lines = [title + f"  —  {elapsed_s:5.1f} s", "",
             f"{'formation':<12} {'estimates':>9} {'rate Hz':>7} {'error m':>8} {'mean m':>7}"]
    for name, accuracy in monitor.accuracy.items():
        lines.append(f"{name:<12} {accuracy.estimates:>9} {_hertz(accuracy.recent_rate_hz):>7} "
                     f"{_metres(accuracy.current_error):>8} {_metres(accuracy.mean_error):>7}")
    lines += ["", f"{'service':<26} {'state':<10} {'restarts':>8} counters"]
    for name, status in monitor.services.items():
        state = "restarting" if status.restarting else "alive" if status.alive else "-"
        lines.append(f"{name:<26} {state:<10} {status.restarts:>8} "
                     f"{_counters(status.counters)}"[:width])
    return lines


def status_line(monitor: Monitor, *, elapsed_s: float) -> str:
    """The status as one plain line (for logs and pipes, where nothing is redrawn)."""
    formations = "; ".join(
        f"{name} {accuracy.estimates} est {_hertz(accuracy.recent_rate_hz).strip()} Hz "
        f"err {_metres(accuracy.current_error).strip()} m mean {_metres(accuracy.mean_error).strip()} m"
        for name, accuracy in monitor.accuracy.items())
    alive = sum(status.alive for status in monitor.services.values())
    restarts = ", ".join(f"{name} {status.restarts}" + (" (restarting)" if status.restarting
                                                         else "")
                         for name, status in monitor.services.items()
                         if status.restarts or status.restarting)
    return (f"[{elapsed_s:6.1f} s] {formations} | services alive {alive}/{len(monitor.services)}"
            + (f" | restarts: {restarts}" if restarts else ""))
