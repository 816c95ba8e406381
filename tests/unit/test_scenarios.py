"""Scenario geometry, the SPEC §2 invariants, and loading user scenarios from TOML."""

from pathlib import Path

import numpy as np
import pytest
from cofuse.shared.geometry import world_offsets
from cofuse.shared.scenarios import BUILTIN_SCENARIOS, ScenarioError, load_scenario

REPO = Path(__file__).resolve().parents[2]
PERIOD = 0.1


def node_paths(scenario, period=PERIOD):
    trajectory = scenario.trajectory(period)
    return trajectory, trajectory.position[:, None, :] + world_offsets(scenario.body_offsets, trajectory.attitude)


def test_paper_2d_walks_the_corridor_with_mn2_half_a_metre_to_the_right():
    scenario = load_scenario("paper-2d")
    trajectory, nodes = node_paths(scenario)
    assert scenario.rn_positions.shape == (10, 2)
    assert scenario.length == pytest.approx(30.0)
    np.testing.assert_allclose(nodes[0], [[1, 3], [1, 2.5]], atol=1e-12)
    np.testing.assert_allclose(nodes[-1], [[31, 3], [31, 2.5]], atol=1e-12)
    np.testing.assert_allclose(nodes[:, 0, 1], 3.0, atol=1e-12)
    np.testing.assert_allclose(nodes[:, 1, 1], 2.5, atol=1e-12)
    np.testing.assert_allclose(trajectory.velocity, [[0.5, 0.0]] * len(trajectory.t), atol=1e-12)
    np.testing.assert_allclose(trajectory.attitude, 0.0, atol=1e-12)
    assert len(trajectory.t) == 601


@pytest.mark.parametrize("name", BUILTIN_SCENARIOS)
def test_builtin_moves_at_the_set_speed_with_yaw_along_the_heading(name):
    scenario = load_scenario(name)
    trajectory, nodes = node_paths(scenario)
    step = np.linalg.norm(np.diff(trajectory.position, axis=0), axis=1)
    # Chords of a curve are a hair shorter than the arc walked between two samples.
    np.testing.assert_allclose(step, scenario.speed * PERIOD, rtol=2e-3)
    np.testing.assert_allclose(np.linalg.norm(trajectory.velocity, axis=1), scenario.speed)
    heading = np.arctan2(trajectory.velocity[:, 1], trajectory.velocity[:, 0])
    np.testing.assert_allclose(np.angle(np.exp(1j * (trajectory.attitude[:, 2] - heading))), 0.0, atol=1e-12)
    inside = (nodes >= scenario.bounds[0] - 1e-9) & (nodes <= scenario.bounds[1] + 1e-9)
    assert inside.all()
    spacing = np.linalg.norm(np.diff(nodes, axis=0), axis=2)
    assert spacing.max() < 3 * scenario.speed * PERIOD, "a node jumped between two samples"


def test_paper_3d_helix_keeps_away_from_the_walls_and_mn2_rides_above():
    scenario = load_scenario("paper-3d")
    trajectory, nodes = node_paths(scenario)
    lo, hi = scenario.bounds
    assert np.min(np.minimum(nodes - lo, hi - nodes)) >= 2.0 - 1e-6
    np.testing.assert_allclose(nodes[:, 1] - nodes[:, 0], [[0, 0, 0.5]] * len(trajectory.t), atol=1e-12)
    radius = np.linalg.norm(trajectory.position[:, :2] - 4.0, axis=1)
    np.testing.assert_allclose(radius, 2.0, atol=1e-4)


def test_exp_2d_s_curve_runs_from_1_1_to_3_5():
    scenario = load_scenario("exp-2d")
    trajectory, _ = node_paths(scenario)
    np.testing.assert_allclose(trajectory.position[0], [1, 1])
    assert np.linalg.norm(trajectory.position[-1] - [3, 5]) <= scenario.speed * PERIOD
    assert np.all(np.diff(trajectory.position[:, 1]) > 0), "the S-curve always moves north"


def test_duration_longer_than_the_walk_is_refused():
    scenario = load_scenario("exp-3d")
    with pytest.raises(ScenarioError, match="lasts 3.600 s"):
        scenario.trajectory(PERIOD, duration=10.0)
    assert len(scenario.trajectory(PERIOD, duration=1.0).t) == 11


def test_example_user_scenario_loads_by_name(monkeypatch):
    monkeypatch.chdir(REPO)
    scenario = load_scenario("office-2d")
    assert scenario.name == "office-2d" and scenario.max_nodes == 3
    trajectory = scenario.trajectory(PERIOD)
    np.testing.assert_allclose(trajectory.position[0], [1.5, 2])
    assert scenario.length > 10


VALID = """
dimensions = 2
reference_nodes = [[0, 0], [4, 0], [0, 4], [4, 4]]
waypoints = [[1, 1], [3, 3]]
body_offsets = [[0, 0], [0, 0.3]]
bounds = [[0, 0], [4, 4]]
"""


def write(tmp_path, text, name="room.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_user_scenario_from_a_path(tmp_path):
    scenario = load_scenario(write(tmp_path, VALID))
    assert scenario.name == "room" and scenario.length == pytest.approx(np.sqrt(8))


@pytest.mark.parametrize("text, message", [
    (VALID + "colour = 'red'\n", "unknown field `colour`"),
    (VALID + "speed = 'fast'\n", "Expected `float`, got `str` - at `$.speed`"),
    (VALID + "interpolation = 'cubic'\n", "at `$.interpolation`"),
    (VALID.replace("[[1, 1], [3, 3]]", "[[1, 1, 0], [3, 3]]"), "`waypoints[0]` has 3 coordinates"),
    (VALID.replace("[[0, 0], [0, 0.3]]", "[[0.1, 0], [0, 0.3]]"), "host at the origin"),
    (VALID.replace("[3, 3]]", "[5, 3]]"), "host path at [5.0, 3.0] lies outside"),
    (VALID.replace("dimensions = 2\n", ""), "missing required field `dimensions`"),
    (VALID + "interpolation = 'spline'\n", "needs at least 3 waypoints"),
    ("dimensions = \n", "Invalid"),
])
def test_bad_user_scenario_names_the_file_and_the_key(tmp_path, text, message):
    path = write(tmp_path, text)
    with pytest.raises(ScenarioError) as caught:
        load_scenario(path)
    assert str(caught.value).startswith(f"{path}: ")
    assert message in str(caught.value)


def test_unknown_scenario_lists_the_builtins(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ScenarioError, match="paper-2d, paper-3d, exp-2d, exp-3d"):
        load_scenario("nowhere")
