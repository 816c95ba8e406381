"""`cofuse tune`: the coordinate descent on known functions, and the command end to end on a
short simulated scanner recording."""

from __future__ import annotations

import json
import math

import msgspec
import pytest

from cofuse.services import cli
from cofuse.services.tune.search import Coordinate, coordinate_descent
from cofuse.shared import scanner_sim
from cofuse.shared.tracking.settings import TrackingSettings, load_settings

GRID = (0, 1, 2, 3, 4)


class Counting:
    """A figure of (x, y) that counts its calls per point."""

    def __init__(self, f):
        self.f, self.calls = f, {}

    def __call__(self, point):
        key = (point["x"], point["y"])
        self.calls[key] = self.calls.get(key, 0) + 1
        return self.f(point["x"], point["y"])


def coords(*grids):
    return [Coordinate(name, grid) for name, grid in zip("xy", grids)]


def test_a_separable_bowl_is_solved_in_one_pass_and_the_second_moves_nothing():
    f = Counting(lambda x, y: (x - 3) ** 2 + (y - 1) ** 2)
    result = coordinate_descent({"x": 0, "y": 0}, coords(GRID, GRID), f)
    assert result.best == {"x": 3, "y": 1} and result.figure == 0
    assert result.start_figure == 10
    assert result.passes == 2  # the second pass confirmed it and stopped the search
    assert max(f.calls.values()) == 1  # every point tracked once
    assert len(result.trials) == len(f.calls)
    assert result.trials[0].coordinate == "start" and result.trials[0].pass_ == 0


def test_the_second_pass_follows_an_interaction():
    # A valley along x = y toward (4, 4): with y = 0 the x sweep stops at 1, the y sweep then
    # at 2, and only the second pass moves x on (to 3, and y after it).
    f = Counting(lambda x, y: 0.5 * (x - y) ** 2 + 0.3 * (x - 4) ** 2 + 0.3 * (y - 4) ** 2)
    one = coordinate_descent({"x": 0, "y": 0}, coords(GRID, GRID), f, passes=1)
    assert one.best == {"x": 1, "y": 2} and one.passes == 1
    two = coordinate_descent({"x": 0, "y": 0}, coords(GRID, GRID), f, passes=2)
    assert two.best == {"x": 3, "y": 3} and two.figure < one.figure


def test_ties_keep_the_current_value_then_the_earlier_grid_value():
    flat = coordinate_descent({"x": 2, "y": 2}, coords(GRID, GRID), lambda p: 1.0)
    assert flat.best == {"x": 2, "y": 2} and flat.passes == 1
    # x in {1, 3} tie below the start's figure: the earlier one wins.
    result = coordinate_descent({"x": 2, "y": 0}, coords(GRID, (0,)),
                                lambda p: abs(abs(p["x"] - 2) - 1))
    assert result.best["x"] == 1


def test_a_start_off_the_grid_is_kept_unless_beaten_and_never_ends_worse():
    result = coordinate_descent({"x": 2.5, "y": 0}, coords(GRID, (0,)),
                                lambda p: (p["x"] - 2.4) ** 2)
    assert result.best["x"] == 2.5
    assert result.figure <= result.start_figure
    moved = coordinate_descent({"x": 9, "y": 0}, coords(GRID, (0,)), lambda p: p["x"])
    assert moved.best["x"] == 0


def test_a_figure_that_is_not_finite_is_never_chosen():
    result = coordinate_descent({"x": 0, "y": 0}, coords(GRID, (0,)),
                                lambda p: math.nan if p["x"] == 4 else 10 - p["x"])
    assert result.best["x"] == 3
    assert [t.figure for t in result.trials if t.point["x"] == 4] == [math.inf]


def test_the_search_is_deterministic():
    f = lambda p: math.sin(3 * p["x"]) + math.cos(2 * p["y"]) + 0.1 * p["x"] * p["y"]  # noqa: E731
    a = coordinate_descent({"x": 0, "y": 0}, coords(GRID, GRID), f)
    b = coordinate_descent({"x": 0, "y": 0}, coords(GRID, GRID), f)
    assert a.trials == b.trials and a.best == b.best


def test_the_start_must_name_every_coordinate():
    with pytest.raises(ValueError, match="start"):
        coordinate_descent({"x": 0}, coords(GRID, GRID), lambda p: 0.0)
    with pytest.raises(ValueError, match="pass"):
        coordinate_descent({"x": 0, "y": 0}, coords(GRID, GRID), lambda p: 0.0, passes=0)


@pytest.fixture(scope="module")
def scanners(tmp_path_factory):
    """40 s of the simulated hall of independent scanners (no beacon_seq: grouped in windows)."""
    run = scanner_sim.simulate_scanners(seed=0, duration_s=40.0)
    return scanner_sim.write_recording(run, tmp_path_factory.mktemp("tune") / "scanners")


def test_tune_writes_settings_that_load_and_are_no_worse_than_the_defaults(scanners, tmp_path,
                                                                           capsys):
    out, report = tmp_path / "tuned.toml", tmp_path / "tune.json"
    assert cli.main(["tune", str(scanners), "--out", str(out), "--json", str(report)]) == 0
    printed = capsys.readouterr().out
    tuned = load_settings(out, {})
    r = json.loads(report.read_text())
    assert msgspec.to_builtins(tuned) == r["chosen"]
    # The four coordinates were searched (the readings are grouped in windows), every setting
    # tried was printed with its figure, and the start is the defaults.
    assert {t["coordinate"] for t in r["trials"]} == {"start", "q", "robust", "sigma_scale",
                                                      "window"}
    for t in r["trials"]:
        assert f"{t['setting']:<52} {t['recordings'][0]['mean']:.3f} / " in printed
    assert r["trials"][0]["settings"] == msgspec.to_builtins(TrackingSettings())
    assert r["figure"] <= r["start_figure"]
    # `cofuse track --settings` reads the file, and on this recording the chosen settings are no
    # worse than the defaults.
    means = {}
    for name, extra in (("defaults", []), ("tuned", ["--settings", str(out)])):
        path = tmp_path / f"{name}.json"
        assert cli.main(["track", str(scanners), "--json", str(path)] + extra) == 0
        means[name] = json.loads(path.read_text())["mean_error_m"]
    assert means["tuned"] <= means["defaults"]
    assert means["tuned"] == pytest.approx(r["figure"])
    assert means["defaults"] == pytest.approx(r["start_figure"])


def test_tune_refuses_what_it_cannot_tune_on(scanners, tmp_path, capsys):
    out = str(tmp_path / "t.toml")
    model = str(scanners / "model.json")
    assert cli.main(["tune", str(scanners), str(scanners), "--model", model, "--out", out]) == 2
    assert "once per recording" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("q = -1\n")
    assert cli.main(["tune", str(scanners), "--settings", str(bad), "--out", out]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "q" in err
    no_truth = scanner_sim.write_recording(scanner_sim.simulate_scanners(seed=0, duration_s=5.0),
                                           tmp_path / "no-truth")
    (no_truth / "truth.csv").unlink()
    assert cli.main(["tune", str(no_truth), "--out", out]) == 2
    assert "no truth.csv" in capsys.readouterr().err
    assert not (tmp_path / "t.toml").exists()



def test_the_help_lists_every_grid_value():
    from cofuse.services.tune import cli as tune

    text = " ".join(tune.__doc__.split())
    for value in (*tune.Q_GRID, *tune.HUBER_K, *tune.GATE_PROBABILITY, *tune.SIGMA_SCALES,
                  *tune.WINDOW_GRID):
        assert f"{value:g}" in text, value
