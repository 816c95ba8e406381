"""Loading a recording folder: each file read strictly and checked against the site (names,
model offsets, time order) into a Recording of numpy columns (RssTable) and per-target Tracks."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from cofuse.shared.recording.files import (
    ATTITUDE_FILE,
    MODEL_FILE,
    MODEL_UPDATES_FILE,
    NO_SEQ,
    RSS_FILE,
    RSS_MAX_DBM,
    RSS_MIN_DBM,
    SITE_FILE,
    TRUTH_FILE,
    RecordingError,
    read_text,
)
from cofuse.shared.recording.model_file import ModelFile, load_model, parse_model
from cofuse.shared.recording.site_file import parse_site
from cofuse.shared.recording.table import Table
from cofuse.shared.site import Site


@dataclass(frozen=True)
class RssTable:
    """rss.csv as columns, in file (= time) order. `receiver`/`transmitter` index
    `Site.node_names` (RNs first, then MNs); `beacon_seq` is None when the file has no such
    column, and -1 in the rows whose cell is empty (a reading that belongs to no round). `line`
    is each row's line number in the file, for messages about a row."""

    t_ns: np.ndarray
    receiver: np.ndarray
    transmitter: np.ndarray
    rss_dbm: np.ndarray
    beacon_seq: np.ndarray | None
    line: np.ndarray

    def __len__(self) -> int:
        return len(self.t_ns)


@dataclass(frozen=True)
class Track:
    """Samples of one quantity of one target over time: `t_ns` (T,), `values` (T, C)."""

    t_ns: np.ndarray
    values: np.ndarray

    def at(self, t_ns: np.ndarray, max_gap_ns: int) -> np.ndarray:
        """Values linearly interpolated at times `t_ns` (Q,) -> (Q, C); NaN where `t_ns` is
        outside the samples or between two samples more than `max_gap_ns` apart (the target
        may have gone anywhere in between)."""
        t_ns = np.asarray(t_ns, dtype=np.int64)
        out = np.full((len(t_ns), self.values.shape[1]), np.nan)
        after = np.searchsorted(self.t_ns, t_ns, side="left")
        exact = (after < len(self.t_ns)) & (self.t_ns[np.minimum(after, len(self.t_ns) - 1)]
                                            == t_ns)
        out[exact] = self.values[after[exact]]
        inside = ~exact & (after > 0) & (after < len(self.t_ns))
        i1 = after[inside]
        i0 = i1 - 1
        gap = self.t_ns[i1] - self.t_ns[i0]
        w = (t_ns[inside] - self.t_ns[i0]) / gap
        values = self.values[i0] + w[:, None] * (self.values[i1] - self.values[i0])
        values[gap > max_gap_ns] = np.nan
        out[inside] = values
        return out


@dataclass(frozen=True)
class Recording:
    path: Path
    site: Site
    rss: RssTable
    attitude: dict[str, Track]
    """node -> roll, pitch, yaw (radians, whatever the file's units)."""
    truth: dict[str, Track]
    """formation or node -> positions (T, dim)."""
    model: ModelFile | None
    model_updates: tuple[ModelFile, ...]
    """Models published during the run, in `t_ns` order, each in force from its
    `in_force_from_ns` (`valid_from_ns`, else `t_ns`)."""


def _read_rss(path: Path, site: Site) -> RssTable:
    table = Table(path, ("t_ns", "receiver", "transmitter", "rss_dbm"), ("beacon_seq",))
    has_seq = "beacon_seq" in table.columns
    t_ns, receiver, transmitter, rss, seq, lines = [], [], [], [], [], []
    for row in table.rows():
        t_ns.append(table.time(row))
        rx = table.name(row, "receiver", site.node_index, "a reference or mobile node")
        tx = table.name(row, "transmitter", site.node_index, "a reference or mobile node")
        if rx == tx:
            raise table.error("transmitter", "a node cannot hear itself")
        value = table.number(row, "rss_dbm")
        if not RSS_MIN_DBM <= value < RSS_MAX_DBM:
            raise table.error("rss_dbm", f"{value} dBm is not a reading (SPEC §3: readings are "
                              f"in [{RSS_MIN_DBM:g}, {RSS_MAX_DBM:g}) dBm)")
        receiver.append(rx)
        transmitter.append(tx)
        rss.append(value)
        lines.append(table.line)
        if has_seq:
            empty = not row[table.columns["beacon_seq"]].strip()
            seq.append(NO_SEQ if empty else table.integer(row, "beacon_seq"))
    return RssTable(np.array(t_ns, dtype=np.int64), np.array(receiver, dtype=np.int64),
                    np.array(transmitter, dtype=np.int64), np.array(rss, dtype=float),
                    np.array(seq, dtype=np.int64) if has_seq else None,
                    np.array(lines, dtype=np.int64))


def _tracks(samples: dict[str, tuple[list[int], list[list[float]]]], width: int
            ) -> dict[str, Track]:
    return {name: Track(np.array(t, dtype=np.int64), np.array(v, dtype=float).reshape(-1, width))
            for name, (t, v) in samples.items()}


def _read_attitude(path: Path, site: Site) -> dict[str, Track]:
    table = Table(path, ("t_ns", "node", "roll", "pitch", "yaw"))
    mobile = {name: i for i, name in enumerate(site.mn_names)}
    scale = math.pi / 180.0 if site.units.angle == "deg" else 1.0
    samples: dict[str, tuple[list[int], list[list[float]]]] = {}
    for row in table.rows():
        t = table.time(row)
        node = site.mn_names[table.name(row, "node", mobile, "a mobile node")]
        angles = [table.number(row, c) * scale for c in ("roll", "pitch", "yaw")]
        times, values = samples.setdefault(node, ([], []))
        times.append(t)
        values.append(angles)
    return _tracks(samples, 3)


def _read_truth(path: Path, site: Site) -> dict[str, Track]:
    axes = ("x", "y", "z")[:site.dim]
    optional = ("z",) if site.dim == 2 else ()
    table = Table(path, ("t_ns", "target") + axes, optional)
    targets = {f.name: 0 for f in site.formations} | {n: 0 for n in site.mn_names}
    samples: dict[str, tuple[list[int], list[list[float]]]] = {}
    for row in table.rows():
        t = table.time(row)
        text = row[table.columns["target"]].strip()
        if text not in targets:
            raise table.error("target", f"{text!r} is not a formation or mobile node of "
                              "site.toml")
        position = [table.number(row, axis) for axis in axes]
        if "z" in table.columns and site.dim == 2:
            table.number(row, "z", empty_ok=True)  # a 2D site ignores z, but it must be sane
        times, values = samples.setdefault(text, ([], []))
        times.append(t)
        values.append(position)
    return _tracks(samples, site.dim)


def _read_model_updates(path: Path, site: Site) -> tuple[ModelFile, ...]:
    text = read_text(path)
    models: list[ModelFile] = []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        model = parse_model(line, path, line=number)
        _check_model_names(model, site, path, line=number)
        if models and model.t_ns < models[-1].t_ns:
            raise RecordingError(path, f"`t_ns` {model.t_ns} is before the previous model's "
                                 f"{models[-1].t_ns}: updates must be in time order",
                                 line=number)
        models.append(model)
    return tuple(models)


def _check_model_names(model: ModelFile, site: Site, file: Path, line: int | None = None) -> None:
    for key, known in (("rx_offsets", set(site.rn_names)), ("tx_offsets", set(site.mn_names))):
        for name in getattr(model, key):
            if name not in known:
                raise RecordingError(file, f"`{key}` names {name!r}, which is not a "
                                     f"{'reference' if key == 'rx_offsets' else 'mobile'} node "
                                     "of site.toml", line=line)


def load_recording(path: str | Path) -> Recording:
    """Read and check the recording folder `path`; RecordingError says what and where."""
    root = Path(path)
    if not root.is_dir():
        raise RecordingError(root, "not a recording folder (no such directory)")
    site_path = root / SITE_FILE
    site = parse_site(read_text(site_path), site_path)
    rss_path = root / RSS_FILE
    if not rss_path.exists():
        raise RecordingError(rss_path, "missing: a recording needs its RSS readings")
    rss = _read_rss(rss_path, site)
    attitude = _read_attitude(root / ATTITUDE_FILE, site) \
        if (root / ATTITUDE_FILE).exists() else {}
    truth = _read_truth(root / TRUTH_FILE, site) if (root / TRUTH_FILE).exists() else {}
    model = None
    if (root / MODEL_FILE).exists():
        model = load_model(root / MODEL_FILE)
        _check_model_names(model, site, root / MODEL_FILE)
    updates: tuple[ModelFile, ...] = ()
    if (root / MODEL_UPDATES_FILE).exists():
        updates = _read_model_updates(root / MODEL_UPDATES_FILE, site)
    return Recording(root, site, rss, attitude, truth, model, updates)
