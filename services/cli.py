"""The `cofuse` command: one subcommand per service or tool, each imported only when it runs.

Every subcommand lives in a module that provides

    add_arguments(parser: argparse.ArgumentParser) -> None
    run(args: argparse.Namespace) -> int

`run` turns the parsed arguments into the module's typed configuration and calls its `main`.
Importing lazily keeps `cofuse --help` and light tools fast (Rerun and Zenoh take a while to load).
"""

from __future__ import annotations

import argparse
import atexit
import faulthandler
import importlib
import logging
import os
import signal
import sys
import threading
from typing import NoReturn

# name -> (module, one-line summary shown by `cofuse --help`)
COMMANDS: dict[str, tuple[str, str]] = {
    "montecarlo": ("cofuse.services.montecarlo.cli", "Monte Carlo study of the cooperative EKF against the PCRB (paper Table 1)"),
    "bench": ("cofuse.services.bench.cli", "benchmarks: `bench engine` (filterpy vs batched EKF engine), `bench pipeline` (the live pipeline as processes under K formations)"),
    "import": ("cofuse.services.importers.cli", "convert a public RSS data set (kolakowski, yu) into cofuse recordings"),
    "track": ("cofuse.services.track.cli", "track a recording offline and report its accuracy against ground truth and baselines"),
    "tune": ("cofuse.services.tune.cli", "choose tracking settings (q, robust update, noise, window) on a recording with ground truth"),
    "calibrate-offline": ("cofuse.services.calibrate_offline.cli", "fit the path-loss model from a recording with ground truth"),
    "router": ("cofuse.services.router.cli", "Zenoh router for the services (tcp/127.0.0.1:7447 by default)"),
    "ingest": ("cofuse.services.ingest.cli", "read a Z-Stack coordinator's serial line, publish RSS batches and calibration samples"),
    "ingest-espresense": ("cofuse.services.ingest_espresense.cli", "bridge from ESPresense: its nodes' BLE readings from MQTT, published as RSS readings"),
    "attitude": ("cofuse.services.attitude.cli", "read one mobile node's IMU (WT901 or raw lines), publish its attitude"),
    "sim-coordinator": ("cofuse.services.sim_coordinator.cli", "simulated coordinator: real MT frames from a scenario into a pty or socket, plus ground truth"),
    "sim-imu": ("cofuse.services.sim_imu.cli", "simulated IMU: WT901 packets or raw IMU lines from a scenario into a pty or socket"),
    "calibrate": ("cofuse.services.calibrate.cli", "fit the path-loss model from RSS at known distances, serve it to every fuser"),
    "fuse": ("cofuse.services.fuse.cli", "cooperative EKF of the formations: RSS batches and attitude in, estimates out"),
    "viz": ("cofuse.services.viz.cli", "Rerun logger: site, estimates with covariance and trail, truth, error and RSS over time"),
    "up": ("cofuse.services.up.cli", "run the whole pipeline on simulated hardware, one process per service, with a live status"),
    "record": ("cofuse.services.record.cli", "write a live pipeline's readings, attitude, model and truth to a recording"),
    "replay": ("cofuse.services.replay.cli", "publish a recording into a live pipeline, paced by its timestamps"),
    "status": ("cofuse.services.status.cli", "every running service of a site with its health counters, in one table (from liveliness and Health)"),
    "certs": ("cofuse.services.certs.cli", "write a CA, the router's TLS certificate, a login per role and the Zenoh configs of a locked-down deployment"),
}

# Long-running services: they stop cleanly (exit 0) on SIGTERM or Ctrl-C from their first moment.
SERVICES = frozenset({"router", "ingest", "ingest-espresense", "attitude", "sim-coordinator",
                      "sim-imu", "calibrate", "fuse", "viz", "up", "record", "replay",
                      "status"})

EXIT_USAGE = 2


def _usage() -> str:
    width = max(len(name) for name in COMMANDS)
    lines = [
        "usage: cofuse <command> [options]",
        "",
        "Cooperative indoor localization with rigid formations of mobile nodes.",
        "Run `cofuse <command> --help` for the options of one command.",
        "",
        "commands:",
    ]
    lines += [f"  {name:<{width}}  {summary}" for name, (_, summary) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else EXIT_USAGE
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"cofuse: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return EXIT_USAGE
    module_name, summary = COMMANDS[name]
    if name in SERVICES:
        from cofuse.shared import service

        service.install_stop_handlers()
        # A service that hangs can be asked where: `kill -USR1 PID` writes every thread's
        # stack to its stderr (cofuse up does this before it kills one that would not stop).
        if sys.__stderr__ is not None:  # the process's own stderr, whatever replaced sys.stderr
            faulthandler.register(signal.SIGUSR1, file=sys.__stderr__, all_threads=True)
        try:
            # Importing a service takes seconds on a loaded machine (scipy, Rerun) and leaves
            # nothing to finish: a stop during it exits 0 at once.
            with service.stop_raises():
                module = importlib.import_module(module_name)
        except service.StopRequested:
            return 0
    else:
        module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(prog=f"cofuse {name}", description=module.__doc__ or summary,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    module.add_arguments(parser)
    args = parser.parse_args(rest)
    return int(module.run(args) or 0)


def entry() -> NoReturn:
    """The `cofuse` program (the console script, and `python -m cofuse.services.cli`).

    A service process, once its `main` has returned (its session closed, its files written),
    waits for its own threads, runs the atexit handlers, flushes its output and ends with
    `os._exit`, skipping the interpreter's teardown of every module: on a loaded machine the
    simulators hung in that teardown's garbage collection (in a native finalizer, with no Python
    frame left and their Zenoh session already closed) until `cofuse up` killed them."""
    code = main()
    if sys.argv[1:2] and sys.argv[1] in SERVICES:
        for thread in threading.enumerate():
            if thread is not threading.current_thread() and not thread.daemon:
                thread.join()
        atexit._run_exitfuncs()
        logging.shutdown()
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass  # a closed or broken pipe: nothing more can be written anyway
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":
    entry()
