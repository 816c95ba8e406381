"""Every message cofuse puts on the Zenoh network, as msgspec Structs.

Wire format (documented for other languages in docs/wire.md): one msgpack **map** per sample, keyed
by the field names below. Every message carries

- `schema` — the version of that message's layout (an int, bumped on an incompatible change);
- `t_ns` — integer nanoseconds since the Unix epoch (when the thing measured happened, not when the
  sample was sent).

Units are metres, radians and dBm. Decoding is lenient to unknown fields (a newer publisher may add
fields; older subscribers ignore them) but strict about values: `__post_init__` (which msgspec also
runs on decode) rejects NaN/inf and columns of different lengths, so a malformed sample fails in
`decode` with `MessageError` and never reaches a filter.

Use `encode(msg) -> bytes` and `decode(MessageType, payload) -> MessageType`; both reuse one
encoder and one decoder per type.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Literal, TypeVar

import msgspec


class MessageError(ValueError):
    """A payload that is not a valid message of the expected type (malformed msgpack, a wrong
    type, a missing field, a NaN, inconsistent columns). Subclasses ValueError so that msgspec
    reports it as a ValidationError while decoding."""


def _finite(name: str, values: Iterable[float]) -> None:
    # The common case in one C-level pass: a fuser validates tens of thousands of these a second.
    if all(map(math.isfinite, values)):
        return
    for i, v in enumerate(values):
        if not math.isfinite(v):
            raise MessageError(f"`{name}[{i}]` is {v}, not a finite number")


def _finite_scalar(name: str, value: float) -> None:
    if not math.isfinite(value):
        raise MessageError(f"`{name}` is {value}, not a finite number")


def _same_length(**columns: list) -> None:
    lengths = {name: len(col) for name, col in columns.items()}
    if len(set(lengths.values())) > 1:
        listed = ", ".join(f"{name}={n}" for name, n in lengths.items())
        raise MessageError(f"columns differ in length: {listed}")


def _dimension(name: str, values: list[float]) -> None:
    if len(values) not in (2, 3):
        raise MessageError(f"`{name}` has {len(values)} coordinates; expected 2 or 3")


def _positions(name: str, rows: list[list[float]], dim: int) -> None:
    for i, row in enumerate(rows):
        if len(row) != dim:
            raise MessageError(f"`{name}[{i}]` has {len(row)} coordinates; expected {dim}")
        _finite(f"{name}[{i}]", row)


MAX_TIME_NS = (1 << 63) - 1
"""Times are int64 nanoseconds since the epoch (up to the year 2262): what numpy, the recording's
columns and every reader hold. msgpack carries up to 2**64 - 1, which would overflow them."""


def _time(name: str, value: int) -> None:
    if not 0 <= value <= MAX_TIME_NS:
        raise MessageError(f"`{name}` is {value}; a time in ns is in [0, {MAX_TIME_NS}]")


def _non_negative(name: str, value: int) -> None:
    if value < 0:
        raise MessageError(f"`{name}` is {value}; expected >= 0")


def _within(name: str, value: float, low: float, high: float) -> None:
    if not low <= value <= high:
        raise MessageError(f"`{name}` is {value}; expected {low:g} <= {name} <= {high:g}")


class _Message(msgspec.Struct, kw_only=True):
    """Fields every message shares. `schema` defaults to the class's current version, the
    layout this code knows: a message with a greater `schema` (a future, incompatible layout)
    is rejected with MessageError rather than misread; an equal or older one is accepted (an
    older layout is a subset that decodes with the defaults)."""

    t_ns: int

    def __post_init__(self) -> None:
        known = _KNOWN_SCHEMA.get(type(self)) or _known_schema(type(self))
        if self.schema > known:
            raise MessageError(f"`schema` is {self.schema}; this cofuse knows "
                               f"{type(self).__name__} up to schema {known} (upgrade it)")
        if not 0 <= self.t_ns <= MAX_TIME_NS:
            _time("t_ns", self.t_ns)


class RssBatch(_Message, kw_only=True):
    """Readings of one mobile node's beacons by the reference nodes (and by its buddy MNs).

    Two shapes share this message (schema 2):

    - a **coordinator round**: `cofuse ingest` publishes one per MT AF_INCOMING_MSG with
      ClusterId 0xFC01 (SPEC §3), i.e. once per beacon per MN, with the MN's `beacon_seq`; every
      reading was taken at `t_ns` (when the gateway received the frame);
    - **independent readings**: receivers that report on their own clocks (BLE scanners such as
      ESPresense nodes, a phone scanning access points) have no round: `beacon_seq` is absent
      (None), and each reading `rn[k]` was taken at `rss_t_ns[k]` (or at `t_ns` when
      `rss_t_ns` is empty). One reading per message is valid; so is a partial batch of several
      receivers' readings forwarded together. `t_ns` is then the latest reading's time.

    Published on `cofuse/{site}/rss/{formation}/{gateway}`. Readings are columns: `rn[k]` heard
    the beacon at `rss_dbm[k]`; this MN heard the beacon of `peer[k]` (another MN of the same
    formation) at `peer_rss_dbm[k]`. Readings outside the physical range (>= 0 or < -120 dBm)
    never appear. How the fuser groups readings into epochs: shared/tracking/rounds.py.
    """

    schema: int = 2
    gateway: str
    formation: str
    node: str
    beacon_seq: int | None = None
    rn: list[str]
    rss_dbm: list[float]
    rss_t_ns: list[int] = []
    peer: list[str] = []
    peer_rss_dbm: list[float] = []

    def __post_init__(self) -> None:
        # A fuser validates thousands of these a second: one expression that holds for every
        # valid batch (and implies each check of `_check`), the checks one by one, naming what
        # is wrong, only when it fails. A finite sum has no NaN or infinity among its terms (a
        # sum of finite values too large for a float goes the long way, and passes there).
        seq, times = self.beacon_seq, self.rss_t_ns
        if not (self.schema <= _KNOWN_SCHEMA.get(type(self), -1)
                and 0 <= self.t_ns <= MAX_TIME_NS
                and (seq is None or seq >= 0)
                and len(self.rn) == len(self.rss_dbm)
                and len(self.peer) == len(self.peer_rss_dbm)
                and (not times or (len(times) == len(self.rn)
                                   and 0 <= min(times) and max(times) <= MAX_TIME_NS))
                and math.isfinite(sum(self.rss_dbm) + sum(self.peer_rss_dbm))):
            self._check()

    def _check(self) -> None:
        super().__post_init__()
        if self.beacon_seq is not None:
            _non_negative("beacon_seq", self.beacon_seq)
        _same_length(rn=self.rn, rss_dbm=self.rss_dbm)
        if self.rss_t_ns:
            _same_length(rn=self.rn, rss_t_ns=self.rss_t_ns)
            for i, t in enumerate(self.rss_t_ns):
                _time(f"rss_t_ns[{i}]", t)
        _same_length(peer=self.peer, peer_rss_dbm=self.peer_rss_dbm)
        _finite("rss_dbm", self.rss_dbm)
        _finite("peer_rss_dbm", self.peer_rss_dbm)

    def reading_times(self) -> list[int]:
        """When each anchor reading `rn[k]` was taken."""
        return self.rss_t_ns or [self.t_ns] * len(self.rn)


class AttitudeSample(_Message, kw_only=True):
    """Attitude of one mobile node from its IMU: roll φ, pitch θ, yaw ψ in radians, with
    R = Rz(ψ)·Ry(θ)·Rx(φ) turning the body frame (x forward, y left, z up) into the site frame.

    Published by `cofuse attitude` on `cofuse/{site}/attitude/{formation}/{node}` at the IMU's
    output rate; `t_ns` is when the sample was read from the serial line.
    """

    schema: int = 1
    formation: str
    node: str
    roll: float
    pitch: float
    yaw: float

    def __post_init__(self) -> None:
        # As RssBatch's: the valid case in one expression, the named checks when it fails.
        isfinite = math.isfinite
        if not (self.schema <= _KNOWN_SCHEMA.get(type(self), -1)
                and 0 <= self.t_ns <= MAX_TIME_NS
                and isfinite(self.roll) and isfinite(self.pitch) and isfinite(self.yaw)):
            super().__post_init__()
            _finite("roll, pitch, yaw", (self.roll, self.pitch, self.yaw))


class CalibrationSamples(_Message, kw_only=True):
    """RSS readings of links whose distance is known: reference node to reference node (from
    ClusterId 0xFC02, distance from the surveyed RN positions).

    Published by `cofuse ingest` on `cofuse/{site}/calibration/samples/{gateway}` once per 0xFC02
    frame. Columns: node `tx[k]` transmitted, node `rx[k]` received at `rss_dbm[k]`, the two
    being `distance_m[k]` apart.
    """

    schema: int = 1
    gateway: str
    beacon_seq: int
    tx: list[str]
    rx: list[str]
    distance_m: list[float]
    rss_dbm: list[float]

    def __post_init__(self) -> None:
        super().__post_init__()
        _non_negative("beacon_seq", self.beacon_seq)
        _same_length(tx=self.tx, rx=self.rx, distance_m=self.distance_m, rss_dbm=self.rss_dbm)
        _finite("distance_m", self.distance_m)
        _finite("rss_dbm", self.rss_dbm)
        for i, d in enumerate(self.distance_m):
            if d <= 0:
                raise MessageError(f"`distance_m[{i}]` is {d}; a distance must be > 0")


MAX_PATH_LOSS_EXPONENT = 10.0
"""Indoor exponents are 1.5-6; 10 leaves room for a bad but physical fit."""
MIN_SIGMA_DB = 0.1
MAX_SIGMA_DB = 30.0
"""RSS is quantised to 1 dB and its indoor spread is 2-10 dB: a sigma below 0.1 dB makes the EKF
trust one reading absolutely (its gain overflows), one above 30 dB says the model knows nothing."""
MAX_OFFSET_DB = 40.0
"""Per-node antenna/transmit-power offsets are a few dB; 40 dB is beyond any real radio."""


class PathLossModelMsg(_Message, kw_only=True):
    """The current path-loss model (SPEC §1): `RSS_ij = A + rx_offsets[j] + tx_offsets[i]
    − 10·n·log10(d / d0) + e`, e ~ N(0, sigma²), for kind "log"; for kind "ieee" the two-slope
    IEEE 802.15.4 model with transmit power `pt_dbm` (A and n are then unused and reported as the
    model's 1 m value and 2).

    Published by `cofuse calibrate` on `cofuse/{site}/calibration/model` after each (re)fit and
    answered to late joiners from its cache. `t_ns` is the publication time; `fitted_at_ns` when
    the fit was computed; `n_samples` readings were used with residual standard deviation
    `residual_sigma` dB. Offsets are keyed by node name (RNs receive, MNs transmit), in dB.

    Values are bounded to what a radio can produce (a model outside them would wreck every
    fuser's filter, e.g. a sigma of 1e-200 dB turns its state into NaN): 0 < n <= 10,
    0.1 <= sigma <= 30 dB, d0 > 0, max_range > 0, |offset| <= 40 dB.

    `valid_from_ns` schedules the switch: the model applies to beacon rounds whose time is at or
    after it, the previous model to earlier ones. The calibration service sets it a lead after
    the fit, so the model reaches every fuser before it applies and a live fuser and `cofuse
    track` on a recording of the run switch at the same round. A message without it (from before
    the field existed) applies from its `t_ns`; see `in_force_from_ns`.
    """

    schema: int = 1
    kind: Literal["log", "ieee"]
    A: float
    n: float
    sigma: float
    d0: float = 1.0
    pt_dbm: float = -0.1
    max_range: float | None = None
    rx_offsets: dict[str, float] = {}
    tx_offsets: dict[str, float] = {}
    n_samples: int
    residual_sigma: float
    fitted_at_ns: int
    valid_from_ns: int | None = None

    @property
    def in_force_from_ns(self) -> int:
        """The time from which the model applies: `valid_from_ns`, else `t_ns`."""
        return self.t_ns if self.valid_from_ns is None else self.valid_from_ns

    def __post_init__(self) -> None:
        super().__post_init__()
        _finite("A, n, sigma, d0, pt_dbm, residual_sigma",
                (self.A, self.n, self.sigma, self.d0, self.pt_dbm, self.residual_sigma))
        if not 0 < self.n <= MAX_PATH_LOSS_EXPONENT:
            raise MessageError(f"`n` is {self.n}; a path-loss exponent is in "
                               f"(0, {MAX_PATH_LOSS_EXPONENT:g}]")
        _within("sigma", self.sigma, MIN_SIGMA_DB, MAX_SIGMA_DB)
        if self.d0 <= 0:
            raise MessageError(f"`d0` is {self.d0}; a reference distance must be > 0")
        if self.max_range is not None:
            _finite_scalar("max_range", self.max_range)
            if self.max_range <= 0:
                raise MessageError(f"`max_range` is {self.max_range}; it must be > 0")
        for name, offsets in (("rx_offsets", self.rx_offsets), ("tx_offsets", self.tx_offsets)):
            for node, offset in offsets.items():
                _finite_scalar(f"{name}[{node!r}]", offset)
                _within(f"{name}[{node!r}]", offset, -MAX_OFFSET_DB, MAX_OFFSET_DB)
        _non_negative("n_samples", self.n_samples)
        _time("fitted_at_ns", self.fitted_at_ns)
        if self.valid_from_ns is not None:
            _time("valid_from_ns", self.valid_from_ns)


class Estimate(_Message, kw_only=True):
    """The fused state of one formation after one EKF update.

    Published by `cofuse fuse` on `cofuse/{site}/estimate/{formation}` once per beacon it fused.
    `t_ns` is the time of the RSS batch the update used. `position`/`velocity` are the host
    node's (D = 2 or 3 entries); `covariance` is the full S×S state covariance (S =
    `covariance_dim` = 2·D, state order [position, velocity]) row-major; `node[k]` sits at
    `node_position[k]`. `readings_used`/`readings_rejected` count the RSS readings of this update
    (rejected = dropped by the robust update's gate). `attitude_age_ns` is how old the attitude
    used was at `t_ns` (-1 when none was available); `attitude_stale` is true when it exceeded the
    fuser's maximum age and the last good attitude (or none) was used instead. `track_start` is
    set on the first estimate of a track and says why it (re)started: "first", "silence" (no
    readings for longer than the restart gap), "diverged" (a numerically failed update),
    "inconsistent" (innovations beyond the χ² bound for seconds: the track re-initialised from a
    fresh fix), "resumed" (continued from an earlier estimate), "rolled_back" (the previous
    estimate was undone: it was of a round stamped ahead of the stream, and this one continues the
    track from before it); "" on every other estimate.
    `fuser` is the instance that published it: while a formation moves between fusers (one joins
    or leaves) two may briefly publish it, and a consumer tells them apart by this field.
    """

    schema: int = 1
    formation: str
    position: list[float]
    velocity: list[float]
    covariance: list[float]
    covariance_dim: int
    node: list[str]
    node_position: list[list[float]]
    readings_used: int
    readings_rejected: int
    attitude_age_ns: int = -1
    attitude_stale: bool = False
    track_start: Literal["", "first", "silence", "diverged", "inconsistent", "resumed",
                         "rolled_back"] = ""
    fuser: str = ""

    def __post_init__(self) -> None:
        super().__post_init__()
        _dimension("position", self.position)
        dim = len(self.position)
        if len(self.velocity) != dim:
            raise MessageError(f"`velocity` has {len(self.velocity)} entries; expected {dim}")
        if self.covariance_dim != 2 * dim:
            raise MessageError(f"`covariance_dim` is {self.covariance_dim}; expected {2 * dim}")
        if len(self.covariance) != self.covariance_dim ** 2:
            raise MessageError(f"`covariance` has {len(self.covariance)} entries; expected "
                               f"{self.covariance_dim ** 2}")
        _finite("position", self.position)
        _finite("velocity", self.velocity)
        _finite("covariance", self.covariance)
        if len(self.node) != len(self.node_position):
            _same_length(node=self.node, node_position=self.node_position)
        _positions("node_position", self.node_position, dim)
        if self.readings_used < 0 or self.readings_rejected < 0:
            _non_negative("readings_used", self.readings_used)
            _non_negative("readings_rejected", self.readings_rejected)


class GroundTruth(_Message, kw_only=True):
    """Where a simulated formation really is.

    Published by `cofuse sim-coordinator` on `cofuse/{site}/truth/{formation}` once per beacon
    period, with `t_ns` the simulated time of the beacon (the same clock as the RSS batches it
    produces). `position`/`velocity` are the host node's; `node[k]` is at `node_position[k]`;
    roll/pitch/yaw in radians as in AttitudeSample.
    """

    schema: int = 1
    formation: str
    position: list[float]
    velocity: list[float]
    node: list[str]
    node_position: list[list[float]]
    roll: float
    pitch: float
    yaw: float

    def __post_init__(self) -> None:
        super().__post_init__()
        _dimension("position", self.position)
        dim = len(self.position)
        if len(self.velocity) != dim:
            raise MessageError(f"`velocity` has {len(self.velocity)} entries; expected {dim}")
        _finite("position", self.position)
        _finite("velocity", self.velocity)
        _same_length(node=self.node, node_position=self.node_position)
        _positions("node_position", self.node_position, dim)
        _finite("roll, pitch, yaw", (self.roll, self.pitch, self.yaw))


class Health(_Message, kw_only=True):
    """Counters of one running service (frames read, messages published, inputs dropped by
    reason...), cumulative since it started, and `gauges`: levels at `t_ns`, such as its inbox
    depth and the age of the oldest message in it (shared/inbox.py), which show a service
    falling behind before it drops anything.

    Published by every service on `cofuse/{site}/health/{service}/{instance}` every few seconds
    and once more when it stops. `started_ns` is when the process started.
    """

    schema: int = 1
    service: str
    instance: str
    started_ns: int
    counters: dict[str, int] = {}
    gauges: dict[str, float] = {}

    def __post_init__(self) -> None:
        super().__post_init__()
        _time("started_ns", self.started_ns)
        for name, value in self.counters.items():
            _non_negative(f"counters[{name!r}]", value)
        _finite("gauges", self.gauges.values())


MESSAGE_TYPES: tuple[type[_Message], ...] = (
    RssBatch, AttitudeSample, CalibrationSamples, PathLossModelMsg, Estimate, GroundTruth, Health,
)

_KNOWN_SCHEMA: dict[type, int] = {}
"""The `schema` version of each message type (and subclass) this code writes and reads."""


def _known_schema(message_type: type) -> int:
    known = _KNOWN_SCHEMA.get(message_type)
    if known is None:
        known = _KNOWN_SCHEMA[message_type] = next(
            f.default for f in msgspec.structs.fields(message_type) if f.name == "schema")
    return known

M = TypeVar("M", bound=_Message)

_ENCODER = msgspec.msgpack.Encoder()
_DECODERS: Mapping[type, msgspec.msgpack.Decoder] = {
    t: msgspec.msgpack.Decoder(t) for t in MESSAGE_TYPES
}


def encode(message: _Message) -> bytes:
    """The msgpack map of `message`."""
    return _ENCODER.encode(message)


def decode(message_type: type[M], payload: bytes | bytearray | memoryview | object) -> M:
    """Decode `payload` (bytes, or anything with `to_bytes()` such as a zenoh.ZBytes) as one
    `message_type`; any malformed payload raises MessageError naming what is wrong."""
    decoder = _DECODERS.get(message_type)
    if decoder is None:
        raise TypeError(f"{message_type!r} is not a cofuse message type")
    if type(payload) is bytes:  # what the services' inboxes hold: no look-up of to_bytes
        data = payload
    else:
        to_bytes = getattr(payload, "to_bytes", None)
        data = to_bytes() if callable(to_bytes) else payload
    try:
        return decoder.decode(data)
    # RecursionError: msgspec's answer to nesting deeper than the interpreter's recursion limit
    # (a 1 kB payload of nested arrays), even in a field it would skip unread.
    except (msgspec.DecodeError, MessageError, RecursionError) as exc:
        raise MessageError(f"malformed {message_type.__name__}: {exc}") from exc
