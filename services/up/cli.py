"""The whole pipeline on simulated hardware, every part its own process, with a live status.

Starts, on 127.0.0.1 only:

  cofuse router                      the Zenoh router (a free port unless --router-port)
  cofuse sim-coordinator             the simulated coordinator, writing MT frames into a pty
  cofuse sim-imu       (one per MN)  a simulated WT901 IMU per mobile node, into a pty
  cofuse ingest                      reads the coordinator's pty, publishes RSS batches
  cofuse attitude      (one per MN)  reads each IMU's pty, publishes attitude
  cofuse calibrate                   fits the path-loss model from the live readings (one curve,
                                     --offsets none: the simulated receivers have no offsets)
  cofuse fuse                        the cooperative EKF, one estimate per formation per beacon
  cofuse viz                         the Rerun logger (with --rerun-save, or a native viewer)
  cofuse record                      with --record REC: the whole run, live estimates included,
                                     into the recording folder REC (for `cofuse replay`/`track`)

With --secure the run is locked down as a deployment would be (docs/security.md): `cofuse certs`
writes a CA, the router's certificate, a login per role and the Zenoh configs into RUN_DIR/secure;
the router listens on TLS only with user/password logins and an access-control list limited to
the run's site, and every service (and the status view) joins with its role's config.

With --formations K, K formations walk the scenario's path, each its own k/K of a back-and-forth
cycle ahead, so they are spread through the space. The site file of the run is generated from the
scenario (its reference nodes; K formations of its body offsets) unless --site-config names one
(the scenario must fit it, and it must have K formations).

While it runs it shows, per formation, the estimate rate and the current and mean error against
the simulators' ground truth (mean after each formation's first 3 s of estimates), and per service
whether its liveliness token is up and its Health counters: redrawn in place on a terminal,
as a plain line every few seconds otherwise. --duration counts from the moment every service is
alive.

A process that dies (the router and the simulators included) is started again with the same
command line after a backoff: 0.5 s, doubling with each death of that process within
--restart-window, at most 8 s. The other services reconnect to a restarted router by themselves,
and a restarted fuser continues its tracks from the last estimates, which the router keeps. The
live status and the summary show each process's restarts. The run gives up — and exits 1 naming
the process — only when one keeps dying: more than --max-restarts deaths within --restart-window
seconds (default 5 in 60 s: a process that dies at once every time is tried for about 15 s), or
an exit with code 2 (its configuration is wrong; it would fail the same way again).
--max-restarts 0 gives up on the first death. The recorder (--record) and a viewer writing a
file (--rerun-save) are not restarted, since a second start would begin their output again:
their death ends the run, and what they wrote is kept.

At the end, or on Ctrl-C/SIGTERM, it stops the processes in order (simulators first, the router
last: SIGTERM, then SIGKILL after --stop-timeout, once the process has written every thread's
stack to its log, so a hang says where it was), prints a summary per formation (estimate rate,
mean error) and the restarts per process, and writes it as JSON with --summary-json. It exits 1
naming the process if one keeps dying, fails to start or does not stop cleanly; 2 for a bad
option or site file.

examples:
  cofuse up --scenario paper-2d --formations 2 --duration 30 --rerun-save out/demo.rrd
  cofuse up --scenario paper-3d --duration 60 --summary-json out/summary.json
  cofuse up --scenario paper-2d --formations 2 --duration 30 --record runs/demo --no-viewer
  cofuse up --scenario paper-2d --formations 2 --duration 30 --secure --no-viewer
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import msgspec
import zenoh
from cofuse.services.certs.generate import CertsConfig, SecureFiles, generate
from cofuse.services.up.monitor import Monitor, status_line, status_lines
from cofuse.services.up.plan import (
    STAGE_ROUTER,
    RunOptions,
    generated_site,
    plan_processes,
    write_settings_file,
)
from cofuse.services.up.supervisor import (
    LOCALHOST,
    Child,
    RestartPolicy,
    Supervisor,
    accepts,
    free_port,
)
from cofuse.services.viz.sinks import RERUN_SCHEMES
from cofuse.shared import keys
from cofuse.shared.config import EXIT_CONFIG, ConfigError, report_config_error
from cofuse.shared.inbox import Inbox
from cofuse.shared.live_sim import site_scenario
from cofuse.shared.messages import Estimate, GroundTruth, Health, MessageError, decode
from cofuse.shared.recording.files import RSS_FILE, SETTINGS_FILE, SITE_FILE
from cofuse.shared.scenarios import BUILTIN_SCENARIOS, ScenarioError, load_scenario
from cofuse.shared.service import (
    Counters,
    Shutdown,
    ZenohSettings,
    setup_logging,
)
from cofuse.shared.site import Site, load_site, write_site

log = logging.getLogger("cofuse.up")

EXIT_FAILED = 1
TTY_REFRESH_S = 0.5
POLL_S = 0.05
STATUS_INBOX_CAPACITY = 100_000


class UpConfig(msgspec.Struct, frozen=True):
    scenario: str
    formations: int
    duration_s: float
    viz_args: tuple[str, ...] | None
    site_config: Path | None = None
    summary_json: Path | None = None
    record: Path | None = None
    run_dir: Path | None = None
    router_port: int = 0
    secure: bool = False
    seed: int = 0
    imu_rate_hz: float = 20.0
    start_timeout_s: float = 60.0
    stop_timeout_s: float = 10.0
    status_period_s: float = 5.0
    max_restarts: int = RestartPolicy.max_restarts
    restart_window_s: float = RestartPolicy.window_s


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", required=True,
                        help=f"scenario to simulate: {', '.join(BUILTIN_SCENARIOS)}, a name from "
                             "configs/scenarios/ or a TOML file")
    parser.add_argument("--formations", type=int, default=1, metavar="K",
                        help="number of formations walking the scenario (default: %(default)s)")
    parser.add_argument("--duration", type=float, default=60.0, metavar="SECONDS",
                        help="how long to run once every service is alive; Ctrl-C stops "
                             "earlier (default: %(default)s)")
    viewer = parser.add_mutually_exclusive_group()
    viewer.add_argument("--rerun-save", metavar="FILE", type=Path, default=None,
                        help="record the run to FILE (.rrd) with `cofuse viz --save` (default: "
                             "open the native Rerun viewer if there is a display, else no viewer)")
    viewer.add_argument("--rerun-connect", metavar="URL", default=None,
                        help="stream the run to a running Rerun viewer "
                             "(e.g. rerun+http://127.0.0.1:9876/proxy)")
    viewer.add_argument("--no-viewer", action="store_true", help="start no `cofuse viz`")
    parser.add_argument("--site-config", metavar="FILE", type=Path, default=None,
                        help="site file to run (default: generated from the scenario, written "
                             "into the run directory)")
    parser.add_argument("--summary-json", metavar="FILE", type=Path, default=None,
                        help="also write the final summary (per formation: estimates, rate, mean "
                             "error; per service: exit code and restarts) as JSON to FILE")
    parser.add_argument("--record", metavar="REC", type=Path, default=None,
                        help="also run `cofuse record --out REC`, started with the consumers "
                             "before the simulators and stopped after the fuser, so the "
                             "recording holds the whole run and the live estimates "
                             "(estimates.csv); REC must not hold a recording yet")
    parser.add_argument("--run-dir", metavar="DIR", type=Path, default=None,
                        help="where the ptys, the site file, the calibration state and each "
                             "process's log go (default: a temporary directory, removed after a "
                             "clean run and kept after a failed one)")
    parser.add_argument("--router-port", type=int, default=0, metavar="PORT",
                        help="port of the router on 127.0.0.1, TCP (TLS with --secure) "
                             "(default: a free one)")
    parser.add_argument("--secure", action="store_true",
                        help="lock the run down: TLS only, a login per role and an access-control "
                             "list (the files of `cofuse certs` in RUN_DIR/secure)")
    parser.add_argument("--seed", type=int, default=0,
                        help="random seed of the simulators (default: %(default)s)")
    parser.add_argument("--imu-rate", type=float, default=20.0, metavar="HZ",
                        help="output rate of each simulated IMU (default: %(default)s)")
    parser.add_argument("--start-timeout", type=float, default=60.0, metavar="SECONDS",
                        help="how long every service may take to come alive (default: "
                             "%(default)s)")
    parser.add_argument("--stop-timeout", type=float, default=10.0, metavar="SECONDS",
                        help="how long each group of services may take to stop after SIGTERM "
                             "before it is killed (default: %(default)s)")
    parser.add_argument("--max-restarts", type=int, default=RestartPolicy.max_restarts,
                        metavar="N",
                        help="give up (exit 1) on a process that dies more than N times within "
                             "--restart-window; 0: on its first death (default: %(default)s)")
    parser.add_argument("--restart-window", type=float, default=RestartPolicy.window_s,
                        metavar="SECONDS",
                        help="the window of --max-restarts, and of the backoff's doubling "
                             "(default: %(default)s)")
    parser.add_argument("--status-period", type=float, default=5.0, metavar="SECONDS",
                        help="how often a status line is printed when stdout is not a terminal "
                             "(default: %(default)s)")
    parser.add_argument("--log-level", default="warning",
                        choices=["debug", "info", "warning", "error"],
                        help="logging threshold of `cofuse up` itself on stderr (default: "
                             "%(default)s; each service logs to its file in the run directory)")


def build_config(args: argparse.Namespace) -> UpConfig:
    if args.formations < 1:
        raise ConfigError(f"--formations must be at least 1, not {args.formations}")
    if args.max_restarts < 0:
        raise ConfigError(f"--max-restarts must be 0 or more, not {args.max_restarts}")
    for name in ("duration", "imu_rate", "start_timeout", "stop_timeout", "status_period",
                 "restart_window"):
        value = getattr(args, name)
        if not (math.isfinite(value) and value > 0):
            raise ConfigError(f"--{name.replace('_', '-')} must be a positive number, not {value}")
    if not 0 <= args.router_port <= 65535:
        raise ConfigError(f"--router-port must be a TCP port, not {args.router_port}")
    record = None if args.record is None else args.record.resolve()
    if record is not None and (record.exists() and not record.is_dir()
                               or any((record / name).exists() for name in (SITE_FILE, RSS_FILE))):
        raise ConfigError(f"--record {args.record}: already holds a recording (or is not a "
                          "folder); give another folder")
    if args.rerun_save is not None:
        viz_args: tuple[str, ...] | None = ("--save", str(args.rerun_save.resolve()))
    elif args.rerun_connect is not None:
        if not args.rerun_connect.startswith(RERUN_SCHEMES):
            raise ConfigError(f"--rerun-connect {args.rerun_connect!r} is not a Rerun viewer URL "
                              f"({', '.join(RERUN_SCHEMES)}...)")
        viz_args = ("--connect", args.rerun_connect)
    elif args.no_viewer or not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        viz_args = None
    else:
        viz_args = ()  # `cofuse viz` opens the native viewer
    return UpConfig(scenario=args.scenario, formations=args.formations,
                    duration_s=args.duration, viz_args=viz_args,
                    site_config=args.site_config, summary_json=args.summary_json,
                    record=record, run_dir=args.run_dir, router_port=args.router_port,
                    secure=args.secure, seed=args.seed,
                    imu_rate_hz=args.imu_rate, start_timeout_s=args.start_timeout,
                    stop_timeout_s=args.stop_timeout, status_period_s=args.status_period,
                    max_restarts=args.max_restarts, restart_window_s=args.restart_window)


def run(args: argparse.Namespace) -> int:
    setup_logging(args.log_level)
    try:
        config = build_config(args)
    except ConfigError as error:
        return report_config_error("cofuse up", error)
    return main(config)


def run_site(config: UpConfig, run_dir: Path) -> tuple[Site, Path]:
    """The site of the run and the file the services read it from; ConfigError if unusable."""
    try:
        scenario = load_scenario(config.scenario)
    except ScenarioError as error:
        raise ConfigError(str(error)) from None
    if config.site_config is None:
        site = generated_site(scenario, config.formations)
        path = run_dir / "site.toml"
        write_site(site, path, comment="Generated by `cofuse up`: the simulated site of this run.")
        return site, path
    site = load_site(config.site_config)
    if site.dim != scenario.D:
        raise ConfigError(f"{config.site_config}: `dim` is {site.dim} but scenario "
                          f"{scenario.name!r} is {scenario.D}-D")
    if len(site.formations) < config.formations:
        raise ConfigError(f"{config.site_config}: --formations {config.formations} but "
                          f"`$.formations` has {len(site.formations)}")
    if not site.gateways:
        raise ConfigError(f"{config.site_config}: `$.gateways` is empty; the simulated "
                          "coordinator needs one")
    try:  # the simulators' own check: every RN and node path inside the scenario's space
        for formation in site.formations[: config.formations]:
            site_scenario(scenario, site, formation)
    except ScenarioError as error:
        raise ConfigError(f"{config.site_config} does not fit scenario {scenario.name!r}: "
                          f"{error}") from None
    return site, config.site_config.resolve()


class _Screen:
    """The live status: redrawn in place on a terminal, a plain line now and then otherwise."""

    def __init__(self, title: str, status_period_s: float) -> None:
        self.title = title
        self.tty = sys.stdout.isatty()
        self.period = TTY_REFRESH_S if self.tty else status_period_s
        self._next = 0.0

    def show(self, monitor: Monitor, elapsed_s: float, force: bool = False) -> None:
        now = time.monotonic()
        if now < self._next and not force:
            return
        self._next = now + self.period
        if self.tty:
            width = shutil.get_terminal_size((100, 40)).columns
            lines = status_lines(monitor, title=self.title, elapsed_s=elapsed_s, width=width)
            sys.stdout.write("\x1b[H\x1b[J" + "\n".join(lines) + "\n")
        else:
            sys.stdout.write(status_line(monitor, elapsed_s=elapsed_s) + "\n")
        sys.stdout.flush()


def _gave_up(children: list[Child], policy: RestartPolicy) -> str:
    """The failure of a run that gave up on `children`; what each one logged last goes to
    stderr."""
    for child in children:
        print(f"cofuse up: {child.name} (pid {child.process.pid}) exited with code "
              f"{child.exit_code} after {child.restarts} restart(s); the end of its log "
              f"{child.log_path}:\n{child.tail()}", file=sys.stderr)

    def why(child: Child) -> str:
        if not child.spec.restart:
            return (f"{child.name} (exit code {child.exit_code}; not restarted: it would write "
                    "its output from the start)")
        if child.exit_code == EXIT_CONFIG:
            return f"{child.name} (exit code {child.exit_code}: a configuration error)"
        return (f"{child.name} ({len(child.deaths)} deaths, {child.restarts} restart(s); more "
                f"than {policy.max_restarts} within {policy.window_s:g} s)")
    return "gave up on " + ", ".join(map(why, children))


def main(config: UpConfig) -> int:
    own_dir = config.run_dir is None
    run_dir = Path(tempfile.mkdtemp(prefix="cofuse-up-")) if own_dir else config.run_dir
    run_dir.mkdir(parents=True, exist_ok=True)
    try:
        site, site_file = run_site(config, run_dir)
    except ConfigError as error:
        if own_dir:
            shutil.rmtree(run_dir, ignore_errors=True)
        return report_config_error("cofuse up", error)
    port = config.router_port or free_port()
    secure = None
    if config.secure:  # this run's own credentials, for its router's port and its site only
        endpoint = f"tls/{LOCALHOST}:{port}"
        secure = generate(CertsConfig(out=run_dir / "secure", connect=endpoint, listen=endpoint,
                                      site=site.site, force=True))
    options = RunOptions(scenario=config.scenario, formations=config.formations, run_dir=run_dir,
                         site_file=site_file, router_port=port, epoch_s=time.time(),
                         seed=config.seed, imu_rate_hz=config.imu_rate_hz,
                         viz_args=config.viz_args, record=config.record, secure=secure)
    settings_file = write_settings_file(run_dir)
    specs = plan_processes(site, options)
    formations = [f.name for f in site.formations[: config.formations]]
    monitor = Monitor(formations, [spec.name for spec in specs])
    supervisor = Supervisor(run_dir / "logs", policy=RestartPolicy(
        max_restarts=config.max_restarts, window_s=config.restart_window_s))
    shutdown = Shutdown()
    if config.viz_args is None:
        print("cofuse up: no Rerun viewer (--no-viewer, or no display); --rerun-save FILE "
              "records the run", file=sys.stderr)
    failure = _run(config, site, specs, supervisor, monitor, shutdown, port, secure)
    if config.record is not None and config.record.is_dir():
        shutil.copyfile(settings_file, config.record / SETTINGS_FILE)  # recording-format.md
    # A process waiting for its restart when the run ended was not running to be stopped (the
    # summary says `restarting`, with the exit code of its death); one given up on is the failure.
    unclean = [c for c in supervisor.children
               if c.exit_code != 0 and not c.restarting and not c.given_up]
    if failure is None and unclean:
        failure = "did not stop cleanly: " + ", ".join(f"{c.name} (exit code {c.exit_code})"
                                                       for c in unclean)
    summary = {
        "scenario": config.scenario, "site": site.site, "formations": monitor.summary(),
        "services": {c.name: {"exit_code": c.exit_code, "restarts": c.restarts,
                              "restarting": c.restarting, "given_up": c.given_up,
                              "stop_seconds": None if c.stop_seconds is None
                              else round(c.stop_seconds, 3)} for c in supervisor.children},
        "viz": None if config.viz_args is None else list(config.viz_args),
        "record": None if config.record is None else str(config.record),
        "secure": None if secure is None else str(secure.out),
        "failure": failure, "run_dir": str(run_dir),
    }
    _print_summary(summary)
    if config.summary_json is not None:
        config.summary_json.parent.mkdir(parents=True, exist_ok=True)
        config.summary_json.write_text(json.dumps(summary, indent=2) + "\n")
    if failure is not None:
        print(f"cofuse up: {failure}; logs in {run_dir / 'logs'}", file=sys.stderr)
        return EXIT_FAILED
    if own_dir:
        shutil.rmtree(run_dir, ignore_errors=True)
    return 0


def _run(config: UpConfig, site: Site, specs, supervisor: Supervisor, monitor: Monitor,
         shutdown: Shutdown, port: int, secure: SecureFiles | None) -> str | None:
    """Start, watch and stop every process; the failure, or None if the run went well."""
    try:
        router = supervisor.start(specs[0])
        deadline = time.monotonic() + config.start_timeout_s
        while not accepts(port):
            if given_up := supervisor.tend():
                return _gave_up(given_up, supervisor.policy)
            if time.monotonic() > deadline or shutdown.requested:
                return None if shutdown.requested else f"{router.name} did not listen on {port}"
            time.sleep(POLL_S)
        for spec in specs[1:]:
            # A reader starts once its simulator's pty exists, so it opens it at the first try.
            while True:
                if given_up := supervisor.tend():
                    return _gave_up(given_up, supervisor.policy)
                if all(path.exists() for path in spec.needs):
                    break
                if time.monotonic() > deadline or shutdown.requested:
                    return None if shutdown.requested else (
                        f"{spec.name} cannot start: no {', '.join(map(str, spec.needs))}")
                time.sleep(POLL_S)
            supervisor.start(spec)
        zenoh_settings = (ZenohSettings(connect=(f"tcp/{LOCALHOST}:{port}",)) if secure is None
                          else ZenohSettings(config_file=str(secure.role_config("monitor"))))
        # One attempt at a time (each gives up after half a second): a router that died since
        # it started must be started again meanwhile, or no attempt would ever succeed.
        zenoh_config = zenoh_settings.to_config()
        session = None
        while session is None:
            if given_up := supervisor.tend():
                return _gave_up(given_up, supervisor.policy)
            if shutdown.requested:
                return None
            try:
                session = zenoh.open(zenoh_config)
            except zenoh.ZError:
                time.sleep(POLL_S)
        try:
            return _watch(config, site, session, supervisor, monitor, shutdown)
        finally:
            supervisor.stop(config.stop_timeout_s, stages=range(STAGE_ROUTER))
            session.close()
    finally:
        supervisor.stop(config.stop_timeout_s)


def _watch(config: UpConfig, site: Site, session, supervisor: Supervisor, monitor: Monitor,
           shutdown: Shutdown) -> str | None:
    counters = Counters()  # a full inbox drops samples (logged once) rather than stall Zenoh
    inbox = Inbox(counters, STATUS_INBOX_CAPACITY, reason="status_inbox_full")

    def enqueue(kind: str):
        return lambda sample: inbox.offer_payload(kind, sample)

    def enqueue_token(sample) -> None:
        inbox.offer(("alive", (str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)))

    session.declare_subscriber(keys.estimate(site.site), enqueue("estimate"))
    session.declare_subscriber(keys.truth(site.site), enqueue("truth"))
    session.declare_subscriber(keys.health(site.site), enqueue("health"))
    session.liveliness().declare_subscriber(keys.alive(site.site), enqueue_token, history=True)
    screen = _Screen(f"cofuse up: {config.scenario}, {config.formations} formation(s), site "
                     f"{site.site}", config.status_period_s)
    start_deadline = time.monotonic() + config.start_timeout_s
    started: float | None = None
    while not shutdown.requested:
        _drain(inbox, monitor)
        if given_up := supervisor.tend():
            return _gave_up(given_up, supervisor.policy)
        for child in supervisor.children:
            monitor.restart_state(child.name, child.restarts, child.restarting)
        now = time.monotonic()
        if started is None:
            if monitor.all_alive():
                started = now
                log.info("every service is alive; running for %.0f s", config.duration_s)
            elif now > start_deadline:
                missing = [n for n, s in monitor.services.items() if not s.alive]
                return "not alive after --start-timeout: " + ", ".join(missing)
        elif now - started >= config.duration_s:
            break
        screen.show(monitor, 0.0 if started is None else now - started)
        time.sleep(POLL_S)
    _drain(inbox, monitor)
    screen.show(monitor, 0.0 if started is None else time.monotonic() - started, force=True)
    return None


def _drain(inbox: Inbox, monitor: Monitor) -> None:
    for kind, item in inbox.take(len(inbox)):
        try:
            if kind == "alive":
                key, alive = item
                parsed = keys.parse(key)
                monitor.liveliness(parsed.service, parsed.instance, alive)
            elif kind == "estimate":
                monitor.estimate(decode(Estimate, item))
            elif kind == "truth":
                monitor.truth(decode(GroundTruth, item))
            else:
                monitor.health(decode(Health, item))
        except (MessageError, keys.KeyExprError) as error:
            log.warning("ignored a %s sample: %s", kind, error)


def _print_summary(summary: dict) -> None:
    print(f"\nsummary: {summary['scenario']} on site {summary['site']}")
    print(f"{'formation':<12} {'estimates':>9} {'seconds':>8} {'rate Hz':>8} "
          f"{'mean error m (after 3 s)':>25}")
    for name, figures in summary["formations"].items():
        def show(value, fmt):
            return "-" if value is None else format(value, fmt)
        print(f"{name:<12} {figures['estimates']:>9} {show(figures['duration_s'], '.1f'):>8} "
              f"{show(figures['rate_hz'], '.2f'):>8} {show(figures['mean_error_m'], '.3f'):>25}")
    restarted = {name: s for name, s in summary["services"].items() if s["restarts"]
                 or s["restarting"]}
    print("restarts: " + (", ".join(
        f"{name} {s['restarts']}" + (" (was waiting to start again)" if s["restarting"] else "")
        for name, s in restarted.items()) or "none"))
    if summary["record"] is not None:
        print(f"recorded into {summary['record']} (`cofuse track` / `cofuse replay` it)")
    sys.stdout.flush()
