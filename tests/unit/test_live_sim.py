"""The endless wall-clock walk shared by the coordinator and IMU simulators, and the site they
simulate."""

import argparse
from pathlib import Path

import numpy as np
import pytest
from cofuse.services.sim_coordinator import cli
from cofuse.shared.config import ConfigError
from cofuse.shared.live_sim import (
    NS,
    TRUTH_MODELS,
    AttitudeWalk,
    BeaconSimulator,
    FormationWalk,
    site_scenario,
)
from cofuse.shared.scenarios import ScenarioError, load_scenario
from cofuse.shared.site import load_site

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
SITE = load_site(CONFIGS / "site.toml")
PERIOD = NS // 10
EPOCH = 1_700_000_000 * NS


def walk(index=0, count=2):
    scenario = site_scenario(load_scenario("paper-2d"), SITE, SITE.formations[index])
    return FormationWalk(scenario, period_ns=PERIOD, index=index, count=count, epoch_ns=EPOCH)


def test_walk_goes_back_and_forth():
    simulator = BeaconSimulator(walk(), truth=TRUTH_MODELS["log"], seed=1, index=0)
    lap = simulator.walk.lap_ns
    start, end, back = (simulator.at(EPOCH + t) for t in (0, lap - PERIOD, lap))
    assert start.position == pytest.approx([1.0, 3.0])
    assert start.node_positions[1] == pytest.approx([1.0, 2.5])  # MN2 at (0, -0.5), heading +x
    assert end.position[0] > 30.9 and back.position[0] == pytest.approx(31.0)
    assert back.velocity[0] < 0 and back.attitude[2] == pytest.approx(np.pi)
    assert back.node_positions[1] == pytest.approx([31.0, 3.5])


def test_formations_are_spread_along_the_cycle():
    first, second = walk(0), walk(1)
    assert first.locate(EPOCH) == (0, 0)
    assert second.locate(EPOCH) == (1, 0)  # half of a two-lap cycle ahead


def test_rss_is_reproducible_and_has_one_row_per_node():
    a = BeaconSimulator(walk(), truth=TRUTH_MODELS["log"], seed=3, index=0, loss=0.2)
    b = BeaconSimulator(walk(), truth=TRUTH_MODELS["log"], seed=3, index=0, loss=0.2)
    t = EPOCH + 37 * PERIOD
    assert a.at(t).rss.shape == (2, 10)
    np.testing.assert_array_equal(a.at(t).rss, b.at(t).rss)
    assert np.isnan(a.at(t).rss).any() or np.isnan(a.at(t + PERIOD).rss).any()


def test_attitude_walk_agrees_with_the_beacon_truth():
    w = walk(1)
    beacons = BeaconSimulator(w, truth=TRUTH_MODELS["log"], seed=0, index=1)
    imu = AttitudeWalk(w, 50.0)
    for k in (0, 5, 599, 600, 1300):
        t = EPOCH + k * PERIOD
        assert imu.at(t) == pytest.approx(beacons.at(t).attitude)


def test_site_of_other_dimension_is_refused():
    site3 = load_site(CONFIGS / "site-3d.toml")
    with pytest.raises(ScenarioError, match="3-D"):
        site_scenario(load_scenario("paper-2d"), site3, site3.formations[0])


def test_a_site_with_heights_is_simulated_with_slant_ranges():
    site = load_site(CONFIGS / "site-heights.toml")
    formation = site.formations[0]
    scenario = site_scenario(load_scenario("paper-2d"), site, formation)
    w = FormationWalk(scenario, period_ns=PERIOD, index=0, count=1, epoch_ns=EPOCH)
    truth = TRUTH_MODELS["log"]
    slant = BeaconSimulator(w, truth=truth, seed=5, index=0,
                            height_delta=site.height_delta(formation.name))
    planar = BeaconSimulator(w, truth=truth, seed=5, index=0)
    for k in (0, 77, 150):
        beacon, flat = slant.at(EPOCH + k * PERIOD), planar.at(EPOCH + k * PERIOD)
        distance = np.array([[site.link_distance(j, beacon.node_positions[i], node)
                              for j in range(len(site.reference_nodes))]
                             for i, node in enumerate(formation.nodes)])
        horizontal = np.linalg.norm(beacon.node_positions[:, None] - site.rn_positions[None],
                                    axis=-1)
        assert np.all(distance > horizontal)  # RNs at 2.5 m, tags at 1.0 m
        # Same noise draws: the difference is the model's, slant range against planar distance.
        np.testing.assert_allclose(beacon.rss - flat.rss,
                                   truth.mean_rss(distance) - truth.mean_rss(horizontal),
                                   atol=1e-9)


def test_sim_coordinator_needs_the_addresses_of_the_formations_it_simulates(tmp_path):
    path = tmp_path / "site.toml"
    path.write_text((CONFIGS / "site.toml").read_text().replace("address = 0x0221\n", "", 1))
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)

    def config(formations: str):
        return cli.build_config(parser.parse_args(
            ["--site-config", str(path), "--scenario", "paper-2d", "--port", "pty:x",
             "--formations", formations]))

    assert config("1").formations == 1  # cart1 only: mn2a's address is not needed
    with pytest.raises(ConfigError, match=r"`\$\.mobile_nodes\[2\]\.address` is missing: cofuse "
                                          r"sim-coordinator needs the radio address of 'mn2a'"):
        config("2")
