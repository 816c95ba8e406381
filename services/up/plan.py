"""What `cofuse up` starts: the site file of the run and the command line of every process.

Pure functions, no processes: `generated_site` builds the site of a scenario with K formations
(`shared.site.write_site` writes it for the services to read), `plan_processes` lists the
processes in start order. Every command line is a real `cofuse` subcommand (the unit tests parse
each with that subcommand's own parser).
"""

from __future__ import annotations

import string
from dataclasses import dataclass
from pathlib import Path

from cofuse.services.certs.generate import SecureFiles
from cofuse.services.certs.roles import ROLES
from cofuse.shared.recording.files import SETTINGS_FILE
from cofuse.shared.scenarios import Scenario
from cofuse.shared.site import Formation, Gateway, MobileNode, ReferenceNode, Site
from cofuse.shared.tracking.settings import TrackingSettings, write_settings

GATEWAY = "gw0"
RN_ADDRESS_BASE = 0x0100
MN_ADDRESS_BASE = 0x1000  # formation k's node i: 0x1000 + 16·k + i, room for 3000 formations
MAX_NODES_PER_FORMATION = 15
ROLE_OF_SERVICE = {service: role.name for role in ROLES for service in role.services}
"""The role (services/certs/roles.py) each service logs in with under `cofuse up --secure`."""


@dataclass(frozen=True)
class ProcessSpec:
    """One process of the run: `name` is `{service}/{instance}`, as in its liveliness token
    cofuse/{site}/alive/{service}/{instance}; `args` what follows `cofuse`; `stage` the order
    of stopping (sources first, the router last)."""

    name: str
    args: tuple[str, ...]
    stage: int
    needs: tuple[Path, ...] = ()
    """Paths that must exist before it starts (a reader waits for its simulator's pty link)."""
    restart: bool = True
    """Whether to start it again if it dies; False for a process whose output a second start
    would begin again (the recorder refuses a folder that holds a recording, `viz --save`
    would write its .rrd from scratch): its death ends the run, and what it wrote is kept."""


# Stop order: what produces data stops before what consumes it, so consumers see the last of it.
STAGE_SIMULATORS, STAGE_READERS, STAGE_PROCESSING, STAGE_VIEWER, STAGE_ROUTER = range(5)


@dataclass(frozen=True)
class RunOptions:
    scenario: str
    formations: int
    run_dir: Path
    site_file: Path
    router_port: int
    epoch_s: float
    seed: int = 0
    imu_rate_hz: float = 20.0
    health_period_s: float = 1.0
    viz_args: tuple[str, ...] | None = None
    """The sink arguments of `cofuse viz` (e.g. ("--save", "out.rrd")); None: no viewer."""
    record: Path | None = None
    """Where `cofuse record` writes the run (the recording folder); None: no recorder."""
    secure: SecureFiles | None = None
    """The files of `cofuse certs` for a locked-down run: the router takes its config, every
    service its role's; None: plain TCP on 127.0.0.1."""


def generated_site(scenario: Scenario, formations: int) -> Site:
    """A site for `scenario`: its reference nodes, and `formations` formations of its nodes
    (cart1: mn1a, mn1b, ...) with its body offsets, on one gateway."""
    if not 1 <= scenario.max_nodes <= MAX_NODES_PER_FORMATION:
        raise ValueError(f"scenario {scenario.name!r} has {scenario.max_nodes} nodes per "
                         f"formation; at most {MAX_NODES_PER_FORMATION} are supported")
    reference_nodes = [ReferenceNode(name=f"rn{j + 1:02d}", address=RN_ADDRESS_BASE + j + 1,
                                     position=[float(c) for c in position])
                       for j, position in enumerate(scenario.rn_positions)]
    mobile_nodes, formation_list = [], []
    offsets = [[float(c) for c in offset] for offset in scenario.body_offsets]
    for k in range(1, formations + 1):
        names = [f"mn{k}{string.ascii_lowercase[i]}" for i in range(scenario.max_nodes)]
        mobile_nodes += [MobileNode(name=name, address=MN_ADDRESS_BASE + 16 * k + i)
                         for i, name in enumerate(names)]
        formation_list.append(Formation(name=f"cart{k}", nodes=names, body_offsets=offsets))
    return Site(site=f"sim-{scenario.name}", dim=scenario.D,
                      reference_nodes=reference_nodes, mobile_nodes=mobile_nodes,
                      formations=formation_list, gateways=[Gateway(name=GATEWAY)])


SIMULATED_WALKER = TrackingSettings(q=0.05, robust="huber")
"""The fuser's settings for the simulated walker of the built-in scenarios: the motion model of
`cofuse montecarlo` (docs/estimation.md: a walker at 0.5 m/s, q = 0.05 m²/s³, Huber). The
defaults of `cofuse fuse` and `cofuse track` were chosen by `cofuse tune` on real recordings
(docs/tuning.md), whose motion and noise are not the simulator's; with them the paper-2d demo's
error grows from about 0.3 m to about 0.45 m. A `--record` recording carries this file, so that
`cofuse track` and a replay fuse it as the run did."""


def write_settings_file(run_dir: Path) -> Path:
    path = run_dir / SETTINGS_FILE
    write_settings(path, SIMULATED_WALKER)
    return path


def plan_processes(site: Site, options: RunOptions) -> list[ProcessSpec]:
    """Every process of the run, in start order: the router, the consumers (so they are
    listening when the first data flows; the recorder among them, stopped after the fuser so it
    keeps the last estimates), the simulators, then the serial readers."""
    endpoint = f"tcp/127.0.0.1:{options.router_port}"
    common = ("--site-config", str(options.site_file), "--health-period",
              f"{options.health_period_s:g}")
    secure = options.secure

    def client(service: str) -> tuple[str, ...]:
        if secure is None:
            return (*common, "--connect", endpoint)
        return (*common, "--config", str(secure.role_config(ROLE_OF_SERVICE[service])))
    gateway = site.gateways[0].name
    formations = site.formations[: options.formations]
    nodes = [node for formation in formations for node in formation.nodes]
    walk = ("--scenario", options.scenario, "--formations", str(options.formations),
            "--epoch", f"{options.epoch_s:.6f}", "--seed", str(options.seed))
    coordinator_link = options.run_dir / f"tty-{gateway}"

    def imu_link(node: str) -> Path:
        return options.run_dir / f"tty-imu-{node}"

    router = ("--listen", endpoint) if secure is None else ("--config", str(secure.router_config))
    specs = [ProcessSpec("router/main", ("router", *router, *common), STAGE_ROUTER)]
    if options.viz_args is not None:
        specs.append(ProcessSpec("viz/main", ("viz", *options.viz_args, *client("viz")),
                                 STAGE_VIEWER, restart="--save" not in options.viz_args))
    specs += [
        # The simulated receivers share one path-loss curve (sim-coordinator adds no per-node
        # offsets), so calibrate fits that curve alone: ten receive offsets fitted from a few
        # dozen readings per RN in the first seconds would only add ±0.5-0.8 dB of noise to the
        # ranges. A deployment's receivers differ, and keep the default (--offsets rx).
        ProcessSpec("calibrate/main", ("calibrate", "--state", str(options.run_dir / "calibration.json"),
                                       "--offsets", "none", *client("calibrate")),
                    STAGE_PROCESSING),
        ProcessSpec("fuse/main", ("fuse", *[a for f in formations for a in ("--formation", f.name)],
                             "--settings", str(options.run_dir / SETTINGS_FILE),
                             *client("fuse")), STAGE_PROCESSING),
    ]
    if options.record is not None:
        specs.append(ProcessSpec("record/main", ("record", "--out", str(options.record),
                                                 *client("record")), STAGE_VIEWER,
                                 restart=False))
    specs.append(ProcessSpec(f"sim-coordinator/{gateway}",
                             ("sim-coordinator", *walk, "--gateway", gateway,
                              "--port", f"pty:{coordinator_link}", *client("sim-coordinator")),
                             STAGE_SIMULATORS))
    specs += [ProcessSpec(f"sim-imu/{node}",
                          ("sim-imu", "--node", node, *walk, "--rate", f"{options.imu_rate_hz:g}",
                           "--port", f"pty:{imu_link(node)}", *client("sim-imu")),
                          STAGE_SIMULATORS)
              for node in nodes]
    specs.append(ProcessSpec(f"ingest/{gateway}",
                             ("ingest", "--gateway", gateway, "--port", str(coordinator_link),
                              *client("ingest")), STAGE_READERS, needs=(coordinator_link,)))
    specs += [ProcessSpec(f"attitude/{node}",
                          ("attitude", "--node", node, "--port", str(imu_link(node)),
                           "--format", "wt901", *client("attitude")), STAGE_READERS,
                          needs=(imu_link(node),))
              for node in nodes]
    return specs
