"""Statistics of the simulated readings and the simulated calibration fits."""

import numpy as np
import pytest
from cofuse.shared.pathloss import PAPER_IEEE, PAPER_LOG
from cofuse.shared.scenarios import load_scenario
from cofuse.shared.simulate import calibration_fit, simulate


def residuals(simulation):
    distance = np.linalg.norm(simulation.node_positions[:, :, None, :] - simulation.scenario.rn_positions, axis=-1)
    return simulation.rss - simulation.truth.mean_rss(distance).reshape(len(simulation.t), -1)


def test_shapes_and_layout_follow_the_stacked_index():
    scenario = load_scenario("paper-2d")
    simulation = simulate(scenario, truth=PAPER_LOG, period=0.5, runs=3, rng=np.random.default_rng(0), nodes=2)
    T = len(simulation.t)
    assert simulation.truth_states.shape == (T, 4) and simulation.attitude.shape == (T, 3)
    assert simulation.offsets_world.shape == (T, 2, 2) and simulation.rss.shape == (3, T, 20)
    np.testing.assert_allclose(simulation.time_steps[1:], 0.5)
    assert simulation.time_steps[0] == 0.0
    # Column k = i·N + j: MN2 (i = 1) to RN (8, 0) (j = 2) at t = 0, MN2 at (1, 2.5).
    distance = np.hypot(8 - 1, 0 - 2.5)
    noiseless = simulate(scenario, truth=PAPER_LOG, period=0.5, runs=1, rng=np.random.default_rng(0), nodes=2)
    assert noiseless.rss[0, 0, 10 + 2] - PAPER_LOG.mean_rss(np.array(distance)) == pytest.approx(
        residuals(noiseless)[0, 0, 12])
    np.testing.assert_allclose(simulation.node_positions[0, 1], [1, 2.5])


@pytest.mark.parametrize("truth", [PAPER_LOG, PAPER_IEEE])
def test_gaussian_noise_has_the_truth_models_sigma(truth):
    simulation = simulate(load_scenario("paper-3d"), truth=truth, period=0.1, runs=40,
                          rng=np.random.default_rng(1), nodes=2)
    error = residuals(simulation)
    assert not simulation.nlos_mask.any()
    assert abs(error.mean()) < 0.03
    assert error.std() == pytest.approx(truth.sigma, rel=0.01)


def test_nlos_mixture_attenuates_the_set_share_by_n_8_5():
    simulation = simulate(load_scenario("exp-2d"), truth=PAPER_LOG, period=0.1, runs=200,
                          rng=np.random.default_rng(2), nodes=2, nlos_fraction=0.1)
    mask = simulation.nlos_mask
    assert mask.mean() == pytest.approx(0.1, abs=0.005)
    clean = simulate(load_scenario("exp-2d"), truth=PAPER_LOG, period=0.1, runs=200,
                     rng=np.random.default_rng(2), nodes=2)
    # Same generator: identical Gaussian noise, the NLOS readings only lose their attenuation.
    np.testing.assert_array_equal(simulation.rss[~mask], clean.rss[~mask])
    attenuation = clean.rss[mask] - simulation.rss[mask]
    assert attenuation.mean() == pytest.approx(8.0, abs=0.15)
    assert attenuation.std() == pytest.approx(5.0, abs=0.15)


def test_first_nodes_is_the_host_part_of_the_same_runs():
    simulation = simulate(load_scenario("paper-2d"), truth=PAPER_LOG, period=1.0, runs=2,
                          rng=np.random.default_rng(3), nodes=2)
    host = simulation.first_nodes(1)
    assert host.nodes == 1 and host.rss.shape == (2, len(simulation.t), 10)
    np.testing.assert_array_equal(host.rss, simulation.rss[..., :10])
    with pytest.raises(ValueError):
        simulation.first_nodes(3)


def test_simulate_refuses_more_nodes_than_the_scenario_has():
    with pytest.raises(ValueError, match="has 2 nodes"):
        simulate(load_scenario("paper-2d"), truth=PAPER_LOG, period=0.1, runs=1, rng=np.random.default_rng(), nodes=3)


def test_calibration_fit_of_a_log_truth_recovers_it():
    model = calibration_fit(PAPER_LOG, np.random.default_rng(4))
    assert model.A == pytest.approx(PAPER_LOG.A, abs=0.5)
    assert model.n == pytest.approx(PAPER_LOG.n, abs=0.05)
    assert model.sigma == pytest.approx(PAPER_LOG.sigma, rel=0.1)


def test_log81_fit_of_the_ieee_truth_finds_its_first_slope():
    # Within 8 m the IEEE model is A = -0.1 - 40.2 = -40.3 dBm, n = 2.
    near = calibration_fit(PAPER_IEEE, np.random.default_rng(5), max_range=8.1)
    assert near.A == pytest.approx(-40.3, abs=0.5) and near.n == pytest.approx(2.0, abs=0.1)
    far = calibration_fit(PAPER_IEEE, np.random.default_rng(5))
    assert far.n > near.n + 0.2, "the full-range fit bends towards the steeper second slope"
