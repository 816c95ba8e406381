"""The Monte Carlo study: reproducible, the JSON schema, the table, and the command line."""

import json
import os
import subprocess
import sys
from pathlib import Path

import msgspec
import numpy as np
import pytest
from cofuse.services.montecarlo import cli
from cofuse.services.montecarlo.study import (
    MonteCarloConfig,
    format_tables,
    run_study,
    write_json,
)
from cofuse.shared.pathloss import PAPER_LOG

REPO = Path(__file__).resolve().parents[2]
COFUSE = Path(sys.executable).with_name("cofuse")

REQUIRED_KEYS = {"scenario", "nodes", "truth", "filter_model", "robust", "nlos", "period_s", "runs",
                 "mean_error_m", "rmse_m", "pcrb_m", "rmse_over_pcrb", "lost_fraction"}
# Documented in docs/estimation.md beside the required ones.
EXTRA_KEYS = {"seed", "q", "p0_position_std_m", "p0_velocity_std_m_s", "steps", "duration_s", "rejected_fraction", "constrained"}

SMALL = dict(scenario="exp-2d", runs=6, seed=7, nodes=(1, 2), filter_models=("log", "fitted"), progress=False)


def test_seeded_study_is_reproducible_and_its_json_has_the_schema(tmp_path):
    first, second = tmp_path / "a.json", tmp_path / "b.json"
    write_json(run_study(MonteCarloConfig(**SMALL)).rows, first)
    write_json(run_study(MonteCarloConfig(**SMALL)).rows, second)
    assert first.read_bytes() == second.read_bytes()
    rows = json.loads(first.read_text())
    assert len(rows) == 4
    for row in rows:
        assert set(row) == REQUIRED_KEYS | EXTRA_KEYS
        assert row["rmse_m"] >= row["mean_error_m"] > 0
        assert row["rmse_over_pcrb"] == pytest.approx(row["rmse_m"] / row["pcrb_m"])
        assert 0.0 <= row["lost_fraction"] <= 1.0
    assert {(row["nodes"], row["filter_model"]) for row in rows} == {(1, "log"), (1, "fitted"), (2, "log"), (2, "fitted")}
    other = run_study(MonteCarloConfig(**{**SMALL, "seed": 8})).rows
    assert other[0].mean_error_m != rows[0]["mean_error_m"]


def test_nlos_study_adds_the_clean_reference_and_counts_gated_readings():
    result = run_study(MonteCarloConfig(**{**SMALL, "nodes": (2,), "filter_models": ("log",), "nlos": 0.2,
                                           "robust": ("none", "huber", "gate")}))
    variants = [(row.nlos, row.robust) for row in result.rows]
    assert variants == [(0.0, "none"), (0.2, "none"), (0.2, "huber"), (0.2, "gate")]
    rejected = {row.robust: row.rejected_fraction for row in result.rows if row.nlos}
    assert rejected["none"] == 0.0 and rejected["huber"] == 0.0 and rejected["gate"] > 0.0
    clean, plain = result.rows[0], result.rows[1]
    assert plain.rmse_m > clean.rmse_m, "NLOS readings pull the unguarded filter off"
    assert clean.pcrb_m == plain.pcrb_m
    table = format_tables(result)
    assert "robust" in table and "huber" in table and "Lost tracks (%)" in table


def test_table_is_laid_out_like_the_papers_table_1():
    result = run_study(MonteCarloConfig(**{**SMALL, "runs": 2}))
    table = format_tables(result).splitlines()
    block = table[table.index("Mean tracking error (m)") + 1:][:3]
    assert block[0].split() == ["scenario", "nodes", "|", "Log", "Fitted"]
    assert block[1].split()[:3] == ["exp-2d", "1", "|"] and block[2].split()[:3] == ["exp-2d", "2", "|"]
    value = float(block[1].split()[3])
    assert value == pytest.approx(result.rows[0].mean_error_m, abs=1e-4)


@pytest.mark.parametrize("change, message", [
    ({"runs": 0}, "runs must be at least 1"),
    ({"nodes": (1, 1)}, "without repeats"),
    ({"nlos": 1.0}, "nlos is a fraction"),
    ({"period": 0.0}, "period must be positive"),
])
def test_bad_config_is_refused(change, message):
    with pytest.raises(ValueError, match=message):
        MonteCarloConfig(**{**SMALL, **change})


def test_more_nodes_than_the_scenario_defines_is_a_clear_error(capsys):
    assert cli.main(MonteCarloConfig(**{**SMALL, "nodes": (3,)})) == cli.EXIT_USAGE
    assert "defines 2 nodes" in capsys.readouterr().err


def test_command_line_writes_table_json_and_plot(tmp_path):
    json_path, plot_path = tmp_path / "rows.json", tmp_path / "errors.png"
    completed = subprocess.run(
        [str(COFUSE), "montecarlo", "--scenario", "exp-3d", "--runs", "5", "--seed", "3", "--nodes", "1,2",
         "--filter-model", "log,ieee", "--json", str(json_path), "--plot", str(plot_path)],
        capture_output=True, text=True, timeout=120, cwd=REPO, env={**os.environ, "MPLBACKEND": "Agg"})
    assert completed.returncode == 0, completed.stderr
    assert "Mean tracking error (m)" in completed.stdout and "RMSE / PCRB" in completed.stdout
    rows = msgspec.json.decode(json_path.read_bytes())
    assert [(row["nodes"], row["filter_model"]) for row in rows] == [(1, "log"), (1, "ieee"), (2, "log"), (2, "ieee")]
    assert all(np.isfinite(row["pcrb_m"]) for row in rows)
    assert plot_path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_command_line_rejects_an_unknown_filter_model(tmp_path):
    completed = subprocess.run(
        [str(COFUSE), "montecarlo", "--scenario", "exp-2d", "--runs", "1", "--seed", "1", "--filter-model", "cubic"],
        capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert completed.returncode == 2
    assert "expected 'all' or a comma-separated list" in completed.stderr


def _small_track_inputs():
    from cofuse.services.montecarlo.study import initial_covariance
    from cofuse.shared.scenarios import load_scenario
    from cofuse.shared.simulate import simulate
    simulation = simulate(load_scenario("paper-2d"), truth=PAPER_LOG, period=0.5, runs=4,
                          rng=np.random.default_rng(0), nodes=2, duration=5.0)
    P0 = initial_covariance(2, 1.0, 0.5)
    x0 = np.random.default_rng(1).multivariate_normal(simulation.truth_states[0], P0, size=4)
    return simulation, x0, P0


def test_a_model_with_a_fitted_range_ignores_readings_it_places_beyond_it():
    from cofuse.services.montecarlo.study import FilterModel, track
    from cofuse.shared.ekf import FilterSettings
    simulation, x0, P0 = _small_track_inputs()
    # Within 0.05 m of an RN no reading of this walk reaches: the filter only coasts on its prior.
    errors, _ = track(simulation, FilterModel(PAPER_LOG, max_range=0.05), FilterSettings(D=2), x0, P0, constrain=False)
    coasting = x0[:, None, :2] + simulation.t[None, :, None] * x0[:, None, 2:]
    np.testing.assert_allclose(errors, np.linalg.norm(coasting - simulation.host_positions, axis=2), atol=1e-12)
    heard, _ = track(simulation, FilterModel(PAPER_LOG), FilterSettings(D=2), x0, P0, constrain=False)
    assert heard[:, -1].mean() < errors[:, -1].mean()


def test_the_constraint_keeps_the_track_inside_the_space():
    from cofuse.services.montecarlo.study import FilterModel, track
    from cofuse.shared.ekf import FilterSettings
    simulation, x0, P0 = _small_track_inputs()
    x0[:, :2] = [-3.0, 7.0]  # outside the 32 x 5 m corridor
    errors, _ = track(simulation, FilterModel(PAPER_LOG, max_range=0.05), FilterSettings(D=2), x0, P0, constrain=True)
    # With no reading used the estimate is the clipped coasting prior, never outside the box.
    assert errors[:, 0] == pytest.approx(np.linalg.norm(np.array([0.0, 5.0]) - simulation.host_positions[0], axis=0))
