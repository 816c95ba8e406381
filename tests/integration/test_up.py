"""`cofuse up`: the whole pipeline as separate processes on ptys, measured against issue 4's
acceptance (estimates at >= 9 Hz from 10 Hz beacons; mean host error after 3 s <= 0.5 m in 2-D,
<= 1.0 m in 3-D; a verified recording holding the RNs, estimates, covariances, truth and error),
and its behaviour when a service dies or the user presses Ctrl-C."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import COFUSE, REPO, poll
from .test_viz import rrd_entities

pytestmark = pytest.mark.integration

RERUN = os.path.join(os.path.dirname(sys.executable), "rerun")
# Seconds of each acceptance run. The mean error of a window scatters from run to run (the
# calibration's receive offsets, fitted from a few dozen RN-to-RN readings per RN in the first
# seconds, are off by ±0.5-0.8 dB and bias the ranges): 15 s scored in 2-D (mean about 0.3 m,
# bound 0.5 m) and the acceptance's own 30 s in 3-D (mean 0.6-0.75 m, bound 1.0 m; 15 s windows
# reached 1.08 m).
DURATION_S = {"paper-2d": 18, "paper-3d": 30}


class Up:
    """`cofuse up` as a process, its output in files; killed by PID (with its children) at the end."""

    def __init__(self, tmp_path: Path, *args: str) -> None:
        self.stdout = tmp_path / "up.stdout"
        self.stderr = tmp_path / "up.stderr"
        self.summary = tmp_path / "summary.json"
        with open(self.stdout, "wb") as out, open(self.stderr, "wb") as err:
            self.process = subprocess.Popen(
                [*COFUSE, "up", "--summary-json", str(self.summary), "--run-dir",
                 str(tmp_path / "run"), "--status-period", "1", *args],
                stdout=out, stderr=err, cwd=REPO)

    def output(self) -> str:
        return self.stdout.read_text(errors="replace") + self.stderr.read_text(errors="replace")

    def children(self) -> dict[int, str]:
        """pid -> command line of each process `cofuse up` started."""
        found = {}
        for task in Path(f"/proc/{self.process.pid}/task").glob("*"):
            try:
                pids = (task / "children").read_text().split()
            except OSError:
                continue
            for pid in pids:
                try:
                    found[int(pid)] = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
                except OSError:
                    pass
        return found

    def wait(self, timeout: float) -> int:
        return self.process.wait(timeout)

    def kill(self) -> None:
        for pid in self.children():
            _kill(pid)
        if self.process.poll() is None:
            _kill(self.process.pid)
            self.process.wait(10)


BEACON_NS = 100_000_000


def skipped(beacon_times: list[int]) -> int:
    """Beacons missing between the first and last of `beacon_times` (the simulator's beacon
    times, on a grid of BEACON_NS): those it skipped when it fell behind real time."""
    return round((beacon_times[-1] - beacon_times[0]) / BEACON_NS) + 1 - len(beacon_times)


def _kill(pid: int) -> None:
    try:
        os.kill(pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


@pytest.fixture
def up(tmp_path):
    started: list[Up] = []

    def start(*args: str) -> Up:
        process = Up(tmp_path, *args)
        started.append(process)
        return process

    yield start
    for process in started:
        process.kill()


@pytest.mark.parametrize("scenario, max_error", [("paper-2d", 0.5), ("paper-3d", 1.0)])
def test_up_meets_the_acceptance_figures_and_records_the_run(up, tmp_path, scenario, max_error):
    recording = tmp_path / "out.rrd"
    duration = DURATION_S[scenario]
    run = up("--scenario", scenario, "--formations", "2", "--duration", str(duration),
             "--rerun-save", str(recording))
    code = run.wait(duration + 120)
    assert code == 0, run.output()
    summary = json.loads(run.summary.read_text())
    assert summary["failure"] is None
    assert set(summary["formations"]) == {"cart1", "cart2"}
    for name, figures in summary["formations"].items():
        assert figures["scored"] >= 5 * (duration - 5), (name, figures)
        assert figures["mean_error_m"] <= max_error, (name, figures)
    assert all(service["exit_code"] == 0 for service in summary["services"].values()), summary
    assert "summary:" in run.output() and "cart2" in run.output()

    verify = subprocess.run([RERUN, "rrd", "verify", str(recording)], capture_output=True,
                            text=True, timeout=60)
    assert verify.returncode == 0, verify.stdout + verify.stderr
    entities = rrd_entities(recording)
    assert entities["/world/reference_nodes"]["rows"] == 1
    for formation in ("cart1", "cart2"):
        # Estimates at >= 9 Hz from 10 Hz beacons, in message time: >= 0.9 an estimate per beacon
        # the simulator sent (its truth), which is 10 Hz unless a loaded machine made it skip some.
        figures = summary["formations"][formation]
        estimated = entities[f"/world/{formation}/estimate"]["times"]
        beacons = [t for t in entities[f"/world/{formation}/truth"]["times"]
                   if estimated[0] - BEACON_NS < t <= estimated[-1]]
        assert figures["rate_hz"] >= 9.0 * len(beacons) / (len(beacons) + skipped(beacons)), \
            (formation, figures, len(beacons), skipped(beacons))
        estimates = figures["estimates"]
        assert entities[f"/world/{formation}/estimate"]["rows"] >= estimates - 2
        assert entities[f"/world/{formation}/covariance"]["rows"] >= estimates - 2
        assert entities[f"/world/{formation}/truth"]["rows"] >= 10 * duration
        assert len(entities[f"/error/{formation}"]["times"]) >= 5 * duration
    shape = "Ellipsoids3D:half_sizes" if scenario == "paper-3d" else "LineStrips2D:strips"
    assert shape in entities["/world/cart1/covariance"]["columns"]


def test_up_names_the_service_that_died_and_stops_the_others(up):
    run = up("--scenario", "paper-2d", "--formations", "2", "--duration", "120", "--no-viewer")
    assert poll(lambda: "services alive 13/13" in run.stdout.read_text(errors="replace")
                or run.process.poll() is not None, 90), run.output()
    children = run.children()
    fuser = [pid for pid, command in children.items() if " fuse " in command + " "]
    assert len(fuser) == 1, children
    os.kill(fuser[0], signal.SIGKILL)
    assert run.wait(60) == 1
    assert "fuse/main" in run.stderr.read_text(), run.output()
    summary = json.loads(run.summary.read_text())
    assert "fuse/main" in summary["failure"]
    assert not [pid for pid in children if _alive(pid)], "children outlived cofuse up"


def test_ctrl_c_stops_every_process_cleanly_and_prints_the_summary(up):
    run = up("--scenario", "paper-2d", "--formations", "1", "--duration", "120", "--no-viewer")
    assert poll(lambda: "services alive 9/9" in run.stdout.read_text(errors="replace")
                or run.process.poll() is not None, 90), run.output()
    children = run.children()
    assert len(children) == 9, children
    run.process.send_signal(signal.SIGINT)
    assert run.wait(60) == 0, run.output()
    summary = json.loads(run.summary.read_text())
    assert summary["failure"] is None
    assert {name: s["exit_code"] for name, s in summary["services"].items()} == \
        dict.fromkeys(summary["services"], 0)
    assert "summary:" in run.stdout.read_text()
    assert not [pid for pid in children if _alive(pid)]
