"""Writing a recording folder, row by row as a recorder receives messages or in one go from an
importer: each value checked against the site, floats written so they read back bit for bit."""

from __future__ import annotations

import heapq
import math
from collections.abc import Iterable, Sequence
from pathlib import Path

from cofuse.shared.messages import PathLossModelMsg, RssBatch
from cofuse.shared.recording.files import (
    ATTITUDE_FILE,
    MODEL_FILE,
    MODEL_UPDATES_FILE,
    RSS_FILE,
    RSS_MAX_DBM,
    RSS_MIN_DBM,
    SITE_FILE,
    TRUTH_FILE,
)
from cofuse.shared.recording.model_file import format_model
from cofuse.shared.site import Site, write_site


class _CsvSink:
    """One CSV table being written. Rows may arrive up to `reorder_window_ns` out of time order
    (messages from several gateways interleave); they are held in a heap and written in time
    order. A row later than that is dropped and counted in `late_rows` (with a zero window the
    caller promised order, so it raises instead)."""

    def __init__(self, path: Path, header: Sequence[str], reorder_window_ns: int) -> None:
        self.path = path
        self._file = path.open("w", encoding="utf-8", newline="")
        self._file.write(",".join(header) + "\n")
        self._window = reorder_window_ns
        self._heap: list[tuple[int, int, str]] = []
        self._counter = 0
        self._newest = -1
        self._written = -1
        self.late_rows = 0
        self.rows = 0

    def add(self, t_ns: int, cells: Sequence[str]) -> None:
        t_ns = int(t_ns)
        if t_ns < 0:
            raise ValueError(f"{self.path.name}: t_ns {t_ns} is negative")
        if t_ns < self._written:
            if self._window == 0:
                raise ValueError(f"{self.path.name}: t_ns {t_ns} is before the previous row's "
                                 f"{self._written}")
            self.late_rows += 1
            return
        line = ",".join((str(t_ns), *cells)) + "\n"
        heapq.heappush(self._heap, (t_ns, self._counter, line))
        self._counter += 1
        self._newest = max(self._newest, t_ns)
        self._drain(self._newest - self._window)

    def _drain(self, up_to: int) -> None:
        while self._heap and self._heap[0][0] <= up_to:
            t_ns, _, line = heapq.heappop(self._heap)
            self._file.write(line)
            self._written = t_ns
            self.rows += 1

    def close(self) -> None:
        if not self._file.closed:
            self._drain(math.inf)
            self._file.close()


def _cell_float(value: float) -> str:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{value} is not a finite number")
    return repr(value)


def _cell_name(value: str, known: Iterable[str], what: str) -> str:
    if value not in known:
        raise ValueError(f"{value!r} is not {what} of the site")
    return value


class RecordingWriter:
    """Writes a recording folder row by row, as a recorder receives messages, or in one go from
    an importer. Use as a context manager; files are created on first use (a run without
    attitude has no attitude.csv). Floats are written with repr, so reading gives back the same
    float64 bits.

        with RecordingWriter(folder, site, beacon_seq=True) as rec:
            rec.write_rss_batch(batch)            # an RssBatch as published by `cofuse ingest`
            rec.write_attitude(t_ns, "mn1", roll, pitch, yaw)
            rec.write_truth(t_ns, "cart", [x, y])
            rec.write_model_update(model_msg)     # a PathLossModelMsg as it was published
    """

    def __init__(self, path: str | Path, site: Site, *, beacon_seq: bool = False,
                 model: PathLossModelMsg | None = None, reorder_window_ns: int = 0) -> None:
        self.path = Path(path)
        self.site = site
        self.beacon_seq = beacon_seq
        self._window = int(reorder_window_ns)
        self.path.mkdir(parents=True, exist_ok=True)
        for stale in (RSS_FILE, ATTITUDE_FILE, TRUTH_FILE, MODEL_FILE, MODEL_UPDATES_FILE):
            (self.path / stale).unlink(missing_ok=True)
        write_site(site, self.path / SITE_FILE)
        self._nodes = set(site.node_names)
        self._mobile = set(site.mn_names)
        self._targets = self._mobile | set(site.formation_by_name)
        rss_header = ["t_ns", "receiver", "transmitter", "rss_dbm"]
        if beacon_seq:
            rss_header.append("beacon_seq")
        self._rss = _CsvSink(self.path / RSS_FILE, rss_header, self._window)
        self._attitude: _CsvSink | None = None
        self._truth: _CsvSink | None = None
        self._updates = None
        self._last_update_t = -1
        if model is not None:
            self.write_model(model)

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    @property
    def late_rows(self) -> int:
        """Rows dropped because they arrived later than the reorder window allows."""
        sinks = (self._rss, self._attitude, self._truth)
        return sum(s.late_rows for s in sinks if s is not None)

    def write_rss(self, t_ns: int, receiver: str, transmitter: str, rss_dbm: float,
                  beacon_seq: int | None = None) -> None:
        rss_dbm = float(rss_dbm)
        if not RSS_MIN_DBM <= rss_dbm < RSS_MAX_DBM:
            raise ValueError(f"{rss_dbm} dBm is not a reading")
        if receiver == transmitter:
            raise ValueError(f"{receiver!r} cannot hear itself")
        cells = [_cell_name(receiver, self._nodes, "a node"),
                 _cell_name(transmitter, self._nodes, "a node"), _cell_float(rss_dbm)]
        if self.beacon_seq:
            if beacon_seq is not None and beacon_seq < 0:
                raise ValueError(f"beacon_seq is {beacon_seq}: give beacon_seq >= 0, or None for "
                                 "a reading that belongs to no round")
            cells.append("" if beacon_seq is None else str(int(beacon_seq)))
        self._rss.add(t_ns, cells)

    def write_rss_batch(self, batch: RssBatch) -> None:
        """The readings of `batch.node` by RNs (receiver = RN, each at its own time) and by its
        peers."""
        seq = batch.beacon_seq if self.beacon_seq else None
        for rn, rss, t_ns in zip(batch.rn, batch.rss_dbm, batch.reading_times(), strict=True):
            self.write_rss(t_ns, rn, batch.node, rss, seq)
        for peer, rss in zip(batch.peer, batch.peer_rss_dbm, strict=True):
            self.write_rss(batch.t_ns, peer, batch.node, rss, seq)

    def write_attitude(self, t_ns: int, node: str, roll: float, pitch: float, yaw: float
                       ) -> None:
        """Attitude in the site's angle unit (radians unless site.toml says degrees)."""
        if self._attitude is None:
            self._attitude = _CsvSink(self.path / ATTITUDE_FILE,
                                      ["t_ns", "node", "roll", "pitch", "yaw"], self._window)
        self._attitude.add(t_ns, [_cell_name(node, self._mobile, "a mobile node"),
                                  _cell_float(roll), _cell_float(pitch), _cell_float(yaw)])

    def write_truth(self, t_ns: int, target: str, position: Sequence[float]) -> None:
        """Where a formation's host (or one mobile node) really was; `position` has dim values."""
        if len(position) != self.site.dim:
            raise ValueError(f"truth position has {len(position)} values; the site is "
                             f"{self.site.dim}D")
        if self._truth is None:
            header = ["t_ns", "target", "x", "y", "z"][:2 + self.site.dim]
            self._truth = _CsvSink(self.path / TRUTH_FILE, header, self._window)
        self._truth.add(t_ns, [_cell_name(target, self._targets, "a formation or mobile node"),
                               *(_cell_float(v) for v in position)])

    def write_model(self, model: PathLossModelMsg) -> None:
        """model.json: the model that applies to the whole recording."""
        (self.path / MODEL_FILE).write_text(format_model(model) + "\n", encoding="utf-8")

    def write_model_update(self, model: PathLossModelMsg) -> None:
        """A model published at `model.t_ns` during the run, in force from its
        `in_force_from_ns` (a refit)."""
        if model.t_ns < self._last_update_t:
            raise ValueError(f"model update at {model.t_ns} is before the previous one at "
                             f"{self._last_update_t}")
        if self._updates is None:
            self._updates = (self.path / MODEL_UPDATES_FILE).open("w", encoding="utf-8")
        self._updates.write(format_model(model) + "\n")
        self._last_update_t = model.t_ns

    def close(self) -> None:
        for sink in (self._rss, self._attitude, self._truth):
            if sink is not None:
                sink.close()
        if self._updates is not None:
            self._updates.close()
