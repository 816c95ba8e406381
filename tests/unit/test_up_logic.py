"""`cofuse up` without processes: the generated site, the command line of every process, the
error against the truth, and the status it shows."""

from __future__ import annotations

import argparse
import dataclasses
import importlib
from pathlib import Path

import numpy as np
import pytest

from cofuse.services.certs.generate import SecureFiles
from cofuse.services.cli import COMMANDS
from cofuse.services.up.cli import add_arguments as up_arguments
from cofuse.services.up.cli import build_config
from cofuse.services.up.monitor import Monitor, status_line, status_lines
from cofuse.services.up.plan import (
    STAGE_READERS,
    STAGE_ROUTER,
    STAGE_SIMULATORS,
    RunOptions,
    generated_site,
    plan_processes,
)
from cofuse.services.viz.accuracy import (
    NS,
    WARMUP_NS,
    FormationAccuracy,
    TruthHistory,
    position_error,
)
from cofuse.shared.config import ConfigError
from cofuse.shared.messages import Estimate, GroundTruth
from cofuse.shared.scenarios import BUILTIN_SCENARIOS, load_scenario
from cofuse.shared.site import load_site, write_site

T0 = 1_700_000_000 * NS


def options(tmp_path: Path, formations: int, viz_args=("--save", "out.rrd")) -> RunOptions:
    return RunOptions(scenario="paper-2d", formations=formations, run_dir=tmp_path,
                      site_file=tmp_path / "site.toml", router_port=40001, epoch_s=1.7e9,
                      viz_args=viz_args)


def parsed(args: tuple[str, ...]) -> argparse.Namespace:
    module_name, _ = COMMANDS[args[0]]

    class Strict(argparse.ArgumentParser):
        def error(self, message):
            raise AssertionError(f"cofuse {' '.join(args)}: {message}")

    parser = Strict(prog=f"cofuse {args[0]}")
    importlib.import_module(module_name).add_arguments(parser)
    return parser.parse_args(list(args[1:]))


@pytest.mark.parametrize("scenario", BUILTIN_SCENARIOS)
@pytest.mark.parametrize("formations", [1, 3])
def test_the_generated_site_survives_the_strict_loader(tmp_path, scenario, formations):
    site = generated_site(load_scenario(scenario), formations)
    write_site(site, tmp_path / "site.toml")
    loaded = load_site(tmp_path / "site.toml")
    assert loaded == site
    assert [f.name for f in loaded.formations] == [f"cart{k}" for k in range(1, formations + 1)]
    assert len(loaded.reference_nodes) == len(load_scenario(scenario).rn_positions)


def test_every_planned_process_is_a_subcommand_whose_parser_accepts_it(tmp_path):
    site = generated_site(load_scenario("paper-2d"), 2)
    specs = plan_processes(site, options(tmp_path, 2))
    names = [spec.name for spec in specs]
    assert len(set(names)) == len(names)
    assert names[0] == "router/main" and specs[0].stage == STAGE_ROUTER
    for spec in specs:
        args = parsed(spec.args)
        if spec.name != "router/main":
            assert args.connect == ["tcp/127.0.0.1:40001"], spec.name
    nodes = [n for f in site.formations for n in f.nodes]
    assert sorted(n for n in names if n.startswith("sim-imu/")) == [f"sim-imu/{n}" for n in nodes]
    assert sorted(n for n in names if n.startswith("attitude/")) == [f"attitude/{n}" for n in nodes]
    assert "viz/main" in names


def test_secure_gives_the_router_its_config_and_every_service_its_roles(tmp_path):
    site = generated_site(load_scenario("paper-2d"), 2)
    secure = SecureFiles(tmp_path / "secure")
    plan = dataclasses.replace(options(tmp_path, 2), secure=secure, record=tmp_path / "rec")
    roles = {}
    for spec in plan_processes(site, plan):
        args = parsed(spec.args)
        assert args.connect == [] and args.listen == [], spec.name
        roles[spec.name.split("/")[0]] = Path(args.config).stem
    assert roles.pop("router") == "router"
    assert roles == {"viz": "viz", "calibrate": "calibrate", "fuse": "fuser", "record": "record",
                     "sim-coordinator": "sim", "sim-imu": "sim", "ingest": "gateway",
                     "attitude": "attitude"}
    assert {Path(parsed(s.args).config).parent for s in plan_processes(site, plan)} == {
        secure.out / "zenoh"}


def test_simulators_share_the_walk_and_readers_wait_for_their_pty(tmp_path):
    site = generated_site(load_scenario("paper-2d"), 2)
    specs = {spec.name: spec for spec in plan_processes(site, options(tmp_path, 2))}
    walks = {(a.scenario, a.formations, a.epoch, a.seed)
             for a in (parsed(s.args) for n, s in specs.items() if n.startswith("sim-"))}
    assert walks == {("paper-2d", 2, 1.7e9, 0)}
    coordinator = parsed(specs["sim-coordinator/gw0"].args)
    ingest = specs["ingest/gw0"]
    assert coordinator.port == f"pty:{parsed(ingest.args).port}"
    assert ingest.needs == (Path(parsed(ingest.args).port),)
    assert ingest.stage == STAGE_READERS and specs["sim-coordinator/gw0"].stage == STAGE_SIMULATORS
    attitude = specs["attitude/mn2b"]
    assert parsed(specs["sim-imu/mn2b"].args).port == f"pty:{parsed(attitude.args).port}"
    order = list(specs)
    assert order.index("sim-coordinator/gw0") < order.index("ingest/gw0")
    assert order.index("fuse/main") < order.index("sim-coordinator/gw0")


def test_only_the_run_formations_are_fused(tmp_path):
    site = generated_site(load_scenario("paper-2d"), 3)
    fuse = next(s for s in plan_processes(site, options(tmp_path, 2)) if s.name == "fuse/main")
    assert parsed(fuse.args).formation == ["cart1", "cart2"]


def test_no_viewer_means_no_viz_process(tmp_path):
    site = generated_site(load_scenario("paper-2d"), 1)
    names = [s.name for s in plan_processes(site, options(tmp_path, 1, viz_args=None))]
    assert "viz/main" not in names


def test_record_runs_a_recorder_started_before_the_simulators_and_stopped_after_the_fuser(
        tmp_path):
    site = generated_site(load_scenario("paper-2d"), 1)
    plain = [s.name for s in plan_processes(site, options(tmp_path, 1))]
    assert "record/main" not in plain
    with_record = dataclasses.replace(options(tmp_path, 1), record=tmp_path / "rec")
    specs = {s.name: s for s in plan_processes(site, with_record)}
    order = list(specs)
    assert order.index("fuse/main") < order.index("record/main") \
        < order.index("sim-coordinator/gw0")
    assert specs["record/main"].stage > specs["fuse/main"].stage
    assert parsed(specs["record/main"].args).out == tmp_path / "rec"


def test_record_refuses_a_folder_that_holds_a_recording(tmp_path):
    (tmp_path / "rec").mkdir()
    config = build_config(up_args("--scenario", "paper-2d", "--record", str(tmp_path / "rec")))
    assert config.record == (tmp_path / "rec").resolve()
    (tmp_path / "rec" / "site.toml").write_text("")
    with pytest.raises(ConfigError, match="--record"):
        build_config(up_args("--scenario", "paper-2d", "--record", str(tmp_path / "rec")))


def up_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    up_arguments(parser)
    return parser.parse_args(list(argv))


@pytest.mark.parametrize("argv, message", [
    (("--formations", "0"), "--formations"),
    (("--duration", "0"), "--duration"),
    (("--duration", "nan"), "--duration"),
    (("--router-port", "70000"), "--router-port"),
    (("--rerun-connect", "http://127.0.0.1:9876"), "not a Rerun viewer URL"),
])
def test_bad_options_are_configuration_errors(argv, message):
    with pytest.raises(ConfigError, match=message):
        build_config(up_args("--scenario", "paper-2d", *argv))


def test_rerun_save_becomes_the_viz_sink(tmp_path):
    config = build_config(up_args("--scenario", "paper-2d", "--rerun-save",
                                  str(tmp_path / "x.rrd")))
    assert config.viz_args == ("--save", str(tmp_path / "x.rrd"))


def truth(t_ns: int, x: float, vx: float = 0.5) -> GroundTruth:
    return GroundTruth(t_ns=t_ns, formation="cart1", position=[x, 3.0], velocity=[vx, 0.0],
                       node=["mn1a"], node_position=[[x, 3.0]], roll=0.0, pitch=0.0, yaw=0.0)


def estimate(t_ns: int, x: float, y: float = 3.0, formation: str = "cart1") -> Estimate:
    return Estimate(t_ns=t_ns, formation=formation, position=[x, y], velocity=[0.5, 0.0],
                    covariance=list(np.eye(4).ravel()), covariance_dim=4, node=["mn1a"],
                    node_position=[[x, y]], readings_used=10, readings_rejected=0)


def test_truth_is_carried_to_the_estimate_time_by_its_velocity():
    history = TruthHistory()
    history.add(truth(T0, 1.0))
    history.add(truth(T0 + NS // 10, 1.05))
    # 20 ms after the second sample the host has moved 1 cm further.
    assert position_error(estimate(T0 + NS // 10 + 20_000_000, 1.06), history) == pytest.approx(0.0, abs=1e-9)
    assert position_error(estimate(T0 + NS // 10, 1.05, y=3.4), history) == pytest.approx(0.4)


def test_an_estimate_far_from_every_truth_sample_is_not_scored():
    history = TruthHistory()
    assert position_error(estimate(T0, 1.0), history) is None
    history.add(truth(T0, 1.0))
    assert position_error(estimate(T0 + NS, 1.0), history) is None
    history.add(truth(T0 - NS, 0.5))  # older than the newest: ignored
    assert position_error(estimate(T0 - NS, 0.5), history) is None


def test_the_mean_error_leaves_out_the_first_three_seconds_and_the_rate_counts_estimates():
    accuracy = FormationAccuracy()
    for k in range(51):  # 5 s at 10 Hz: error 10 m while converging, then 0.2 m
        t_ns = T0 + k * NS // 10
        accuracy.add(t_ns, 10.0 if t_ns - T0 < WARMUP_NS else 0.2)
    assert accuracy.rate_hz == pytest.approx(10.0)
    assert accuracy.mean_error == pytest.approx(0.2)
    assert accuracy.scored == 21
    assert accuracy.summary()["mean_error_m"] == pytest.approx(0.2)


def test_the_status_shows_formations_and_services():
    monitor = Monitor(["cart1"], ["router/main", "fuse/main"])
    monitor.truth(truth(T0, 1.0))
    monitor.estimate(estimate(T0, 1.0, y=3.3))
    monitor.estimate(estimate(T0, 1.0, formation="elsewhere"))
    monitor.liveliness("fuse", "main", True)
    from cofuse.shared.messages import Health
    monitor.health(Health(t_ns=T0, service="fuse", instance="main", started_ns=T0,
                          counters={"estimates": 7, "malformed": 2, "models": 1}))
    assert monitor.unknown == 1 and not monitor.all_alive()
    screen = "\n".join(status_lines(monitor, title="run", elapsed_s=1.0))
    assert "cart1" in screen and " 0.300" in screen
    assert "fuse/main" in screen and "alive" in screen and "estimates=7 malformed=2" in screen
    line = status_line(monitor, elapsed_s=1.0)
    assert "cart1 1 est" in line and "services alive 1/2" in line


REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("scenario, site_file, formations, message", [
    ("paper-3d", "configs/site.toml", 1, "`dim` is 2"),
    ("paper-2d", "configs/site.toml", 5, "--formations 5"),
    ("exp-2d", "configs/site.toml", 1, "does not fit scenario 'exp-2d'"),
])
def test_a_given_site_that_cannot_run_the_scenario_is_a_configuration_error(
        tmp_path, scenario, site_file, formations, message):
    from cofuse.services.up.cli import run_site

    config = build_config(up_args("--scenario", scenario, "--site-config",
                                  str(REPO / site_file), "--formations", str(formations)))
    with pytest.raises(ConfigError, match=message):
        run_site(config, tmp_path)


def test_a_given_site_that_fits_is_used_as_it_is(tmp_path):
    from cofuse.services.up.cli import run_site

    config = build_config(up_args("--scenario", "paper-3d", "--site-config",
                                  str(REPO / "configs/site-3d.toml"), "--formations", "4"))
    site, path = run_site(config, tmp_path)
    assert path == REPO / "configs/site-3d.toml" and site.site == "demo-3d"
    assert not list(tmp_path.iterdir())
