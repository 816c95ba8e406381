"""`cofuse bench fuser` runs, prints its rows and writes them; it measures, it does not judge (no
bound on the figures)."""

from __future__ import annotations

import json

import pytest

from cofuse.services.cli import main as cofuse


def test_the_fuser_benchmark_prints_a_row_per_k_and_writes_them(tmp_path, capsys):
    out = tmp_path / "fuser.json"
    assert cofuse(["bench", "fuser", "--formations", "2,3", "--duration", "0.5",
                   "--warmup", "0.5", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "fuser µs/update" in printed and "engine µs" in printed
    rows = json.loads(out.read_text())
    assert [row["formations"] for row in rows] == [2, 3]
    for row in rows:
        # Every round of the measured half second is fused once it has its attitude: all but
        # the last one or two of each formation (still waiting when the stream ends).
        assert 3 * row["formations"] <= row["updates"] <= 5 * row["formations"]
        assert row["fuser_us_per_update"] > 0 and row["ratio"] > 0


@pytest.mark.parametrize("args", [["--formations", "0"], ["--formations", "2", "--duration", "0"],
                                  ["--formations", "2", "--warmup", "0.01"]])
def test_bad_arguments_are_a_usage_error(args):
    assert cofuse(["bench", "fuser", *args]) == 2
