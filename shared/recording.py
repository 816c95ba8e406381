"""The cofuse recording: an open folder format for RSS runs, written by hand, by an importer or by
a recorder, and read strictly.

A recording is a folder (docs/recording-format.md is the specification users write against):

    site.toml            the site (shared/site.py, the schema of the live site file too)
    rss.csv              t_ns,receiver,transmitter,rss_dbm[,beacon_seq]
    attitude.csv         optional: t_ns,node,roll,pitch,yaw
    truth.csv            optional: t_ns,target,x,y[,z]    (target = a formation or a mobile node)
    model.json           optional: the path-loss model (the wire PathLossModelMsg as JSON)
    model-updates.jsonl  optional: models published during the run, one JSON object a line, each
                         in force from its valid_from_ns (its t_ns without one)

Loading is strict because a tracker fed a silently misread file gives confident wrong answers:
every problem raises RecordingError naming the file, the line and the column (CSV) or the key
(TOML/JSON). The writer prints floats in a form that round-trips float64 exactly (`repr` in the
CSV tables, msgspec's encoder in site.toml and the JSON files), so a run recorded live and
tracked offline sees bit-identical inputs.
"""

from __future__ import annotations

import csv
import heapq
import io
import math
import re
import tomllib
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import msgspec
import numpy as np
from cofuse.shared.messages import PathLossModelMsg, RssBatch
from cofuse.shared.site import Site, write_site

SITE_FILE = "site.toml"
RSS_FILE = "rss.csv"
ATTITUDE_FILE = "attitude.csv"
TRUTH_FILE = "truth.csv"
MODEL_FILE = "model.json"
MODEL_UPDATES_FILE = "model-updates.jsonl"
SETTINGS_FILE = "settings.toml"
"""Optional: the tracking settings the recorded run was fused with (shared/tracking/settings.py);
`cofuse track` uses them when it is given none."""

INT64_MAX = (1 << 63) - 1
"""The largest time or beacon_seq a recording holds (its tables are int64 columns): 2262 AD in
nanoseconds since the epoch."""

NO_SEQ = -1
"""RssTable.beacon_seq of a row whose beacon_seq cell is empty."""

# SPEC §3: an RSS of 0 dBm or above, or below -120 dBm, is not a reading.
RSS_MIN_DBM = -120.0
RSS_MAX_DBM = 0.0


class RecordingError(Exception):
    """A recording that cannot be used. `file`, `line` (1-based) and `column` (1-based, CSV) say
    where; `str()` is `FILE:LINE:COLUMN: message` (the compiler convention editors jump to)."""

    def __init__(self, file: Path | str, message: str, *, line: int | None = None,
                 column: int | None = None) -> None:
        self.file = Path(file)
        self.line = line
        self.column = column
        self.message = message
        where = str(self.file)
        if line is not None:
            where += f":{line}"
            if column is not None:
                where += f":{column}"
        super().__init__(f"{where}: {message}")


def _read_text(path: Path) -> str:
    """The text of a recording's file; RecordingError if it cannot be read or is not UTF-8 (a
    UnicodeDecodeError is a ValueError, which no caller of the loader expects)."""
    try:
        return path.read_text(encoding="utf-8")
    except OSError as exc:
        raise RecordingError(path, f"cannot read: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise RecordingError(path, f"not UTF-8 text: {exc}") from exc


# --------------------------------------------------------------------------------------------
# site.toml


def parse_site(text: str, file: Path | str = SITE_FILE) -> Site:
    """A site from TOML text; RecordingError names the file and the key (or the TOML line)."""
    try:
        raw = tomllib.loads(text)
    # Besides TOMLDecodeError (a ValueError), tomllib lets int()'s ValueError through for an
    # integer of more than 4300 digits, and a RecursionError for arrays nested too deeply.
    except (ValueError, RecursionError) as exc:
        # TOMLDecodeError's message ends "(at line L, column C)".
        match = re.search(r"\(at line (\d+), column (\d+)\)", str(exc))
        line, column = (int(match[1]), int(match[2])) if match else (None, None)
        raise RecordingError(file, f"not valid TOML: {exc}", line=line, column=column) from exc
    try:
        site = msgspec.convert(raw, Site)
    except msgspec.ValidationError as exc:
        raise RecordingError(file, str(exc), line=_key_line(text, str(exc))) from exc
    return site


def _key_line(text: str, message: str) -> int | None:
    """The line a msgspec error path such as `$.reference_nodes[2].position` points to: the key's
    line inside the (k+1)-th `[[reference_nodes]]` table, else that table's header, or the
    (k+1)-th `{ ... }` line of an inline `reference_nodes = [` array (msgspec's encoder writes
    short tables so); for a top-level `$.key`, the key's line or its `[key]` header. None when
    it cannot be found."""
    lines = text.splitlines()
    match = re.search(r"\$\.([A-Za-z_]+)(?:\[(\d+)\])?(?:\.([A-Za-z_]+))?", message)
    if not match:
        return None
    table, index, key = match[1], match[2], match[3]
    if index is None:
        return _first_line(lines, rf"\s*({table}\s*=|\[{table}\]\s*$)")
    seen, header = -1, None
    for number, line in enumerate(lines, start=1):
        if header is None:
            if line.strip() == f"[[{table}]]":
                seen += 1
                if seen == int(index):
                    header = number
        elif line.lstrip().startswith("["):
            break
        elif key is not None and re.match(rf"\s*{key}\s*=", line):
            return number
    if header is not None:
        return header
    start = _first_line(lines, rf"\s*{table}\s*=\s*\[")
    if start is None:
        return None
    entries = []
    for number, line in enumerate(lines[start:], start=start + 1):
        if line.strip() == "]":
            break
        if line.lstrip().startswith("{"):
            entries.append(number)
    return entries[int(index)] if int(index) < len(entries) else start


def _first_line(lines: list[str], pattern: str) -> int | None:
    return next((n for n, line in enumerate(lines, start=1) if re.match(pattern, line)), None)


# --------------------------------------------------------------------------------------------
# model.json


class LinkModel(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """Log-distance model of the links between mobile nodes of different formations (their
    radios and antennas differ from the anchors', so the anchor model does not apply)."""

    A: float
    n: float
    sigma: float
    d0: float = 1.0
    n_samples: int = 0
    residual_sigma: float = 0.0

    def __post_init__(self) -> None:
        for name in ("A", "n", "sigma", "d0", "residual_sigma"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"`{name}` is {getattr(self, name)}, not a finite number")
        if self.sigma <= 0 or self.d0 <= 0:
            raise ValueError(f"`sigma` ({self.sigma}) and `d0` ({self.d0}) must be > 0")


class ModelFile(PathLossModelMsg, kw_only=True):
    """model.json: the wire PathLossModelMsg (the form `cofuse calibrate` publishes) as a JSON
    object, plus an optional `mn_link` model for links between formations. A decoder of
    PathLossModelMsg reads this file too (unknown keys are ignored on the wire)."""

    mn_link: LinkModel | None = None


_MODEL_DECODER = msgspec.json.Decoder(ModelFile)
_JSON_ENCODER = msgspec.json.Encoder()


def parse_model(data: bytes | str, file: Path | str = MODEL_FILE, line: int | None = None
                ) -> ModelFile:
    """A model from JSON; RecordingError names the file (and line for JSON Lines) and the key."""
    try:
        return _MODEL_DECODER.decode(data)
    # RecursionError: msgspec's answer to JSON nested deeper than the interpreter follows.
    except (msgspec.DecodeError, ValueError, RecursionError) as exc:
        raise RecordingError(file, f"not a valid path-loss model: {exc}", line=line) from exc


def format_model(model: PathLossModelMsg) -> str:
    """One-line JSON of a model; msgspec prints floats in their shortest exact form."""
    return _JSON_ENCODER.encode(model).decode()


def model_file_from_message(msg: PathLossModelMsg, mn_link: LinkModel | None = None) -> ModelFile:
    fields = {f: getattr(msg, f) for f in msg.__struct_fields__}
    return ModelFile(**fields, mn_link=mn_link)


def load_model(path: str | Path) -> ModelFile:
    """A model file written by `cofuse calibrate-offline` or by hand (JSON)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise RecordingError(path, f"cannot read: {exc.strerror or exc}") from exc
    return parse_model(data, path)


# --------------------------------------------------------------------------------------------
# CSV tables


@dataclass(frozen=True)
class RssTable:
    """rss.csv as columns, in file (= time) order. `receiver`/`transmitter` index
    `Site.node_names` (RNs first, then MNs); `beacon_seq` is None when the file has no such
    column, and -1 in the rows whose cell is empty (a reading that belongs to no round). `line` is each row's line number in the file, for messages about a row."""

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


_FLOAT = re.compile(r"^[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?$")
_INT = re.compile(r"^\d+$")


class _Table:
    """Reads one CSV file strictly: exact header, one value per column, typed cells, times in
    order. Every error names file, line and column."""

    def __init__(self, path: Path, required: Sequence[str], optional: Sequence[str] = ()) -> None:
        self.path = path
        self._text = _read_text(path)
        self._reader = csv.reader(io.StringIO(self._text, newline=""), strict=True)
        header = self._next()
        if header is None:
            raise RecordingError(path, f"empty file; expected the header "
                                 f"`{','.join(required)}`", line=1)
        self.header = [h.strip() for h in header]
        if self.header and self.header[0].startswith("\ufeff"):
            self.header[0] = self.header[0][1:]
        self.columns: dict[str, int] = {}
        allowed = set(required) | set(optional)
        for c, name in enumerate(self.header):
            if name not in allowed:
                raise RecordingError(path, f"unknown column `{name}`; the columns are "
                                     f"{', '.join(required)} and optionally "
                                     f"{', '.join(optional) or 'none'}", line=1, column=c + 1)
            if name in self.columns:
                raise RecordingError(path, f"column `{name}` appears twice", line=1,
                                     column=c + 1)
            self.columns[name] = c
        for name in required:
            if name not in self.columns:
                raise RecordingError(path, f"missing column `{name}` (the header is "
                                     f"`{','.join(self.header)}`)", line=1,
                                     column=len(self.header) + 1)
        self._last_t = -1
        self.line = 1

    def _next(self) -> list[str] | None:
        try:
            while True:
                row = next(self._reader)
                if row and any(cell.strip() for cell in row):
                    return row
        except StopIteration:
            return None
        except csv.Error as exc:
            raise RecordingError(self.path, f"malformed CSV: {exc}",
                                 line=self._reader.line_num) from exc

    def rows(self) -> Iterator[list[str]]:
        width = len(self.header)
        while (row := self._next()) is not None:
            self.line = self._reader.line_num
            if len(row) != width:
                column = min(len(row), width) + 1
                raise RecordingError(self.path, f"{len(row)} values for {width} columns",
                                     line=self.line, column=column)
            yield row

    def error(self, name: str, message: str) -> RecordingError:
        return RecordingError(self.path, f"`{name}`: {message}", line=self.line,
                              column=self.columns[name] + 1)

    def time(self, row: list[str]) -> int:
        """`t_ns` of a row: a non-negative integer, not before the previous row's."""
        t = self._whole(row, "t_ns", "a whole number of nanoseconds")
        if t < self._last_t:
            raise self.error("t_ns", f"{t} is before the previous row's {self._last_t}: "
                             "timestamps must not go backwards (sort the file by t_ns)")
        self._last_t = t
        return t

    def number(self, row: list[str], name: str, empty_ok: bool = False) -> float:
        text = row[self.columns[name]].strip()
        if not text and empty_ok:
            return math.nan
        if not _FLOAT.match(text):
            if text.lower().lstrip("+-") in ("nan", "inf", "infinity"):
                raise self.error(name, f"{text!r} is not a finite number (leave a missing "
                                 "reading out instead of writing NaN)")
            raise self.error(name, f"{text!r} is not a number")
        value = float(text)
        if not math.isfinite(value):
            raise self.error(name, f"{text!r} overflows a float64")
        return value

    def integer(self, row: list[str], name: str) -> int:
        return self._whole(row, name, "a non-negative whole number")

    def _whole(self, row: list[str], name: str, what: str) -> int:
        """A non-negative integer that fits the int64 column it is read into."""
        text = row[self.columns[name]].strip()
        if not _INT.match(text):
            raise self.error(name, f"{text!r} is not {what}")
        # The length first: int() refuses more than 4300 digits (a ValueError), and numpy a
        # value beyond int64 (an OverflowError), neither of which a caller expects.
        digits = text.lstrip("0") or "0"
        if len(digits) > len(str(INT64_MAX)) or int(digits) > INT64_MAX:
            raise self.error(name, f"{text[:30]}{'...' if len(text) > 30 else ''} is beyond "
                             f"{INT64_MAX}, the largest value a recording holds")
        return int(digits)

    def name(self, row: list[str], name: str, known: dict[str, int], what: str) -> int:
        text = row[self.columns[name]].strip()
        if text not in known:
            raise self.error(name, f"{text!r} is not {what} of site.toml")
        return known[text]


def _read_rss(path: Path, site: Site) -> RssTable:
    table = _Table(path, ("t_ns", "receiver", "transmitter", "rss_dbm"), ("beacon_seq",))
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
    table = _Table(path, ("t_ns", "node", "roll", "pitch", "yaw"))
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
    table = _Table(path, ("t_ns", "target") + axes, optional)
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
    text = _read_text(path)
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
    site = parse_site(_read_text(site_path), site_path)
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


# --------------------------------------------------------------------------------------------
# Reading a recording as the messages a live pipeline carries


def synchronous(recording: Recording) -> bool:
    """Whether the anchor readings of a recording without beacon_seq come in instants: at least
    half of them share their time and mobile node with another anchor's reading (a
    coordinator's round, a phone's scan), rather than arriving one at a time (independent
    scanners, whose clocks never agree to the nanosecond)."""
    site = recording.site
    table = recording.rss
    n_rn = len(site.reference_nodes)
    anchor = (table.receiver < n_rn) != (table.transmitter < n_rn)
    if not anchor.any():
        return True
    node = np.where(table.receiver >= n_rn, table.receiver, table.transmitter)[anchor]
    _, sizes = np.unique(np.stack([table.t_ns[anchor], node]), axis=1, return_counts=True)
    return int(np.sum(sizes[sizes >= 2])) * 2 >= int(anchor.sum())


def rss_batches(recording: Recording, gateway: str = "recording",
                grouping: Literal["auto", "sequence", "window"] = "auto") -> list[RssBatch]:
    """The anchor readings of rss.csv as the RssBatch messages a live gateway would publish, in
    time order.

    - With a beacon_seq column (and `grouping` auto or sequence), each mobile node's readings of
      one round form one batch (`beacon_seq` set, `rss_t_ns` each reading's time, `t_ns` the
      latest), however many readings of a link the round holds; rows whose beacon_seq is empty
      are readings of no round (as below).
    - Without one, a recording whose readings come in instants (`synchronous`, or `grouping`
      sequence) gives one batch per mobile node per instant, its round counted as the live
      coordinator does: a new round starts when a node reports a second time.
    - Otherwise (or `grouping` window), readings taken one at a time: one batch per mobile node
      per instant with no `beacon_seq`, which the tracker groups into windows of time.

    A reading between a mobile node and a reference node is a reading of that link whichever
    way the radio measured it (a phone hearing an access point, or an anchor hearing a tag): the
    path-loss model of a link does not depend on its direction. Readings between two mobile
    nodes of the same formation become the batch's `peer` columns."""
    table = recording.rss
    if grouping == "window":
        rounds = "none"
    elif table.beacon_seq is not None:
        rounds = "recorded"
    elif grouping == "sequence" or synchronous(recording):
        rounds = "counted"
    else:
        rounds = "none"
    site = recording.site
    n_rn = len(site.reference_nodes)
    names = site.node_names
    formation_of = site.formation_of_node
    counters: dict[str, _RoundCounter] = {}
    current: dict[str, tuple[int, int]] = {}
    """node -> (its seq, the key of its round in `pending`)."""
    pending: dict[tuple, _PendingBatch] = {}
    for k in range(len(table)):
        t = int(table.t_ns[k])
        rx, tx = int(table.receiver[k]), int(table.transmitter[k])
        if rx < n_rn and tx < n_rn:
            continue  # RN-RN: calibration data only
        if rx >= n_rn and tx >= n_rn:
            if formation_of[names[rx]].name != formation_of[names[tx]].name:
                continue  # between formations: see inter_formation_links()
            node, peer = names[tx], names[rx]
        else:
            node, peer = (names[tx], None) if tx >= n_rn else (names[rx], None)
        # One batch per node per round (recorded) or per node per instant (otherwise). A node's
        # rounds follow each other in time, so a change of its seq starts its next round (the
        # same seq again after a wrap or a reboot is another round).
        seq = int(table.beacon_seq[k]) if rounds == "recorded" else NO_SEQ
        if seq != NO_SEQ:
            if current.get(node, (None,))[0] != seq:
                current[node] = (seq, len(pending))
            key = current[node]
        else:
            key = (t, node, NO_SEQ)
        batch = pending.get(key)
        if batch is None:
            batch = pending[key] = _PendingBatch(node, t)
        batch.t_ns = max(batch.t_ns, t)
        if peer is None:
            batch.rn.append(names[rx] if rx < n_rn else names[tx])
            batch.rss.append(float(table.rss_dbm[k]))
            batch.rn_t.append(t)
        else:
            batch.peer.append(peer)
            batch.peer_rss.append(float(table.rss_dbm[k]))
    out = []
    # Instants in time order; a round when its last reading was taken (stable: file order).
    for key, batch in sorted(pending.items(), key=lambda item: item[1].t_ns):
        formation = formation_of[batch.node].name
        if rounds == "recorded" and key[-1] != NO_SEQ:
            seq, times = key[0], batch.rn_t
        elif rounds == "counted":
            seq, times = counters.setdefault(formation, _RoundCounter()).next(batch.node), []
        else:
            seq, times = None, []
        out.append(RssBatch(t_ns=batch.t_ns, gateway=gateway, formation=formation,
                            node=batch.node, beacon_seq=seq, rn=batch.rn, rss_dbm=batch.rss,
                            rss_t_ns=times if any(t != batch.t_ns for t in times) else [],
                            peer=batch.peer, peer_rss_dbm=batch.peer_rss))
    return out


class _PendingBatch:
    def __init__(self, node: str, t_ns: int) -> None:
        self.node = node
        self.t_ns = t_ns
        self.rn: list[str] = []
        self.rss: list[float] = []
        self.rn_t: list[int] = []
        self.peer: list[str] = []
        self.peer_rss: list[float] = []


class _RoundCounter:
    """Beacon rounds of a formation when the recording has no beacon_seq: a round ends when one
    of its nodes reports again. Counts modulo 2**16 like the coordinator's u16 sequence."""

    def __init__(self) -> None:
        self.seq = 0
        self.seen: set[str] = set()

    def next(self, node: str) -> int:
        if node in self.seen:
            self.seq = (self.seq + 1) % 65536
            self.seen.clear()
        self.seen.add(node)
        return self.seq


@dataclass(frozen=True)
class LinkReading:
    """One RSS reading between mobile nodes of two different formations."""

    t_ns: int
    node_a: str
    node_b: str
    rss_dbm: float


def inter_formation_links(recording: Recording) -> list[LinkReading]:
    """Readings between mobile nodes of different formations, in time order (node_a = the
    receiver)."""
    site = recording.site
    table = recording.rss
    n_rn = len(site.reference_nodes)
    names = site.node_names
    formation_of = site.formation_of_node
    links = []
    for k in np.nonzero((table.receiver >= n_rn) & (table.transmitter >= n_rn))[0]:
        a, b = names[table.receiver[k]], names[table.transmitter[k]]
        if formation_of[a].name != formation_of[b].name:
            links.append(LinkReading(int(table.t_ns[k]), a, b, float(table.rss_dbm[k])))
    return links


# --------------------------------------------------------------------------------------------
# Writing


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
