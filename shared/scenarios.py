"""Simulation scenarios: the space, its reference nodes, and the path a formation's host walks.

A scenario is pure geometry. The radio (path loss, noise, NLOS) is added by `cofuse.shared.simulate`,
so the same scenario can be simulated with any truth model.

Four scenarios come built in (SPEC §2). The paper gives neither speed nor the shape of two of its
curves, so those are designed here and documented in `docs/estimation.md`:

- ``paper-2d``: the 5 × 32 m corridor, a straight walk (1, 3) → (31, 3); MN2 at body offset
  (0, −0.5), so while heading +x it walks (1, 2.5) → (31, 2.5) as the paper says.
- ``paper-3d``: the 8 m cube with an RN on each corner; the host climbs a helix of radius 2 m around
  the cube's vertical axis, 1.5 turns from z = 2 m to z = 5.5 m. It stays at least 2 m from every
  wall, so no corner RN is ever nearby, and MN2 rides 0.5 m above the host.
- ``exp-2d``: the 4.2 × 6 m corridor, an S-curve (1, 1) → (3, 5),
  ``x = 2 − cos(π u), y = 1 + 4 u``: it leaves heading north, swings east across the corridor and
  arrives heading north again. MN2 sits at body offset (0, 0.5), i.e. 0.5 m to the host's left.
- ``exp-3d``: the same corridor with RNs at z = 1 m, a straight walk (1.8, 0, 1) → (3.6, 0, 1) along
  the wall, MN2 0.5 m above the host.

User scenarios are TOML files (see `configs/scenarios/`), decoded strictly: an unknown key or a
value of the wrong type is an error that names the file and the key.

Conventions (SPEC §1): world frame ENU, body frame x forward / y left / z up. Body offsets are in
the carrier's body frame, node 1 (the host) first at the origin. The carrier's yaw follows the
heading of the path; roll and pitch are constants of the scenario (0 unless it says otherwise).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import msgspec
import numpy as np
from cofuse.shared.config import PARSE_ERRORS
from cofuse.shared.geometry import world_offsets
from scipy.interpolate import make_interp_spline

# Built-in curves and spline paths are stored as polylines this dense; at 0.5 m/s and 0.1 s a
# sample then falls between vertices a few centimetres apart, so the chord error is negligible.
CURVE_VERTICES = 2001

# Where `load_scenario(NAME)` looks for user scenarios, relative to the working directory.
USER_SCENARIO_DIR = Path("configs/scenarios")


class ScenarioError(ValueError):
    """A scenario that cannot be built: bad geometry or a malformed scenario file."""


@dataclass(frozen=True)
class Trajectory:
    """The host's true motion sampled at a fixed period.

    ``position`` and ``velocity`` are the host node's; ``attitude`` is the carrier's
    [roll, pitch, yaw] in radians, yaw = heading of the velocity (ENU, from +x towards +y).
    """

    t: np.ndarray  # (T,) seconds from the start
    position: np.ndarray  # (T, D) metres
    velocity: np.ndarray  # (T, D) metres per second
    attitude: np.ndarray  # (T, 3) radians


@dataclass(frozen=True)
class Scenario:
    """A space with reference nodes and the path of one formation moving at constant speed.

    ``path`` is the polyline the host follows (vertices, (P, D)); curves are stored densely.
    ``bounds`` is the box of the space, [[lo...], [hi...]]; every RN and the whole path of every
    node lie inside it.
    """

    name: str
    D: int
    rn_positions: np.ndarray  # (N, D)
    path: np.ndarray  # (P, D)
    body_offsets: np.ndarray  # (M_max, D), row 0 is the host at the origin
    bounds: np.ndarray  # (2, D)
    speed: float = 0.5
    roll: float = 0.0
    pitch: float = 0.0
    description: str = ""
    _arc: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        arrays = {}
        for attr in ("rn_positions", "path", "body_offsets", "bounds"):
            value = np.array(getattr(self, attr), dtype=float)
            value.flags.writeable = False
            arrays[attr] = value
            object.__setattr__(self, attr, value)
        if self.D not in (2, 3):
            raise ScenarioError(f"scenario {self.name!r}: D must be 2 or 3, not {self.D}")
        for attr, value in arrays.items():
            if value.ndim != 2 or value.shape[1] != self.D:
                raise ScenarioError(f"scenario {self.name!r}: {attr} must have shape (n, {self.D}), "
                                    f"got {value.shape}")
            if not np.all(np.isfinite(value)):
                raise ScenarioError(f"scenario {self.name!r}: {attr} contains a non-finite value")
        if len(self.rn_positions) < 3:
            raise ScenarioError(f"scenario {self.name!r}: needs at least 3 reference nodes, "
                                f"has {len(self.rn_positions)}")
        if len(self.path) < 2:
            raise ScenarioError(f"scenario {self.name!r}: the path needs at least 2 points")
        if len(self.body_offsets) < 1 or np.any(self.body_offsets[0] != 0.0):
            raise ScenarioError(f"scenario {self.name!r}: body_offsets must start with the host "
                                f"at the origin, got {self.body_offsets[:1].tolist()}")
        if len(self.bounds) != 2 or np.any(self.bounds[0] >= self.bounds[1]):
            raise ScenarioError(f"scenario {self.name!r}: bounds must be [[lo...], [hi...]] with "
                                f"lo < hi in every axis")
        if not (np.isfinite(self.speed) and self.speed > 0):
            raise ScenarioError(f"scenario {self.name!r}: speed must be positive, not {self.speed}")
        segment = np.linalg.norm(np.diff(self.path, axis=0), axis=1)
        if np.any(segment == 0.0):
            raise ScenarioError(f"scenario {self.name!r}: the path repeats a point")
        arc = np.concatenate([[0.0], np.cumsum(segment)])
        arc.flags.writeable = False
        object.__setattr__(self, "_arc", arc)
        self._check_inside("reference node", self.rn_positions)
        self._check_inside("host path", self.path)
        if self.max_nodes > 1:
            # Node paths over a full sampling of the path, so a formation never pokes out of the space.
            trajectory = self.trajectory(min(0.05, self.duration / 10))
            nodes = trajectory.position[:, None, :] + world_offsets(self.body_offsets, trajectory.attitude)
            self._check_inside("node path", nodes.reshape(-1, self.D))

    def _check_inside(self, what: str, points: np.ndarray) -> None:
        tolerance = 1e-9
        outside = np.any((points < self.bounds[0] - tolerance) | (points > self.bounds[1] + tolerance), axis=1)
        if np.any(outside):
            first = points[np.argmax(outside)]
            raise ScenarioError(f"scenario {self.name!r}: {what} at {first.round(3).tolist()} lies "
                                f"outside the bounds {self.bounds.tolist()}")

    @property
    def max_nodes(self) -> int:
        return len(self.body_offsets)

    @property
    def length(self) -> float:
        """Arc length of the host's path in metres."""
        return float(self._arc[-1])

    @property
    def duration(self) -> float:
        """Seconds the host needs to walk the whole path."""
        return self.length / self.speed

    def trajectory(self, period: float, duration: float | None = None) -> Trajectory:
        """Sample the host's motion every ``period`` seconds from t = 0 up to ``duration``.

        The host moves at ``speed`` along the path, so the time of a vertex is its arc length over
        the speed. The velocity is the speed along the direction of the segment being walked, which
        is the tangent on a densely sampled curve.
        """
        if not (np.isfinite(period) and period > 0):
            raise ScenarioError(f"period must be positive, not {period}")
        total = self.duration if duration is None else float(duration)
        if not (0 <= total <= self.duration * (1 + 1e-12)):
            raise ScenarioError(f"scenario {self.name!r} lasts {self.duration:.3f} s at "
                                f"{self.speed} m/s; cannot simulate {total} s")
        # The small slack keeps the final vertex when the duration is a whole number of periods.
        t = np.arange(0.0, total + period * 1e-9, period)
        s = np.minimum(t * self.speed, self.length)
        position = np.stack([np.interp(s, self._arc, self.path[:, axis]) for axis in range(self.D)], axis=1)
        segment = np.clip(np.searchsorted(self._arc, s, side="right") - 1, 0, len(self.path) - 2)
        direction = self.path[segment + 1] - self.path[segment]
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        velocity = self.speed * direction
        attitude = np.zeros((len(t), 3))
        attitude[:, 0] = self.roll
        attitude[:, 1] = self.pitch
        attitude[:, 2] = _heading(direction)
        return Trajectory(t=t, position=position, velocity=velocity, attitude=attitude)


def _heading(direction: np.ndarray) -> np.ndarray:
    """Yaw of each direction's horizontal part; a vertical direction keeps the previous yaw."""
    horizontal = np.hypot(direction[:, 0], direction[:, 1])
    yaw = np.arctan2(direction[:, 1], direction[:, 0])
    level = horizontal > 1e-9
    if not np.any(level):
        return np.zeros(len(direction))
    # Carry the last defined yaw forward (and the first one backward) over vertical stretches.
    index = np.where(level, np.arange(len(direction)), 0)
    np.maximum.accumulate(index, out=index)
    index[: np.argmax(level)] = np.argmax(level)
    return yaw[index]


# ---------------------------------------------------------------------------------------------------
# Built-in scenarios (SPEC §2)

def _curve(function, vertices: int = CURVE_VERTICES) -> np.ndarray:
    return function(np.linspace(0.0, 1.0, vertices))


def _helix(u: np.ndarray) -> np.ndarray:
    angle = 3.0 * np.pi * u  # 1.5 turns
    return np.stack([4.0 + 2.0 * np.cos(angle), 4.0 + 2.0 * np.sin(angle), 2.0 + 3.5 * u], axis=1)


def _s_curve(u: np.ndarray) -> np.ndarray:
    return np.stack([2.0 - np.cos(np.pi * u), 1.0 + 4.0 * u], axis=1)


_EXP_RNS_2D = [(0, 0), (0, 3), (0, 6), (4.2, 0), (4.2, 3), (4.2, 6)]

_BUILTIN_FACTORIES = {
    "paper-2d": lambda: Scenario(
        name="paper-2d", D=2,
        rn_positions=[(x, y) for x in (0, 8, 16, 24, 32) for y in (0, 5)],
        path=[(1, 3), (31, 3)],
        body_offsets=[(0, 0), (0, -0.5)],
        bounds=[(0, 0), (32, 5)],
        description="paper §5.1: 5 x 32 m corridor, 10 RNs, straight walk (1,3) -> (31,3)"),
    "paper-3d": lambda: Scenario(
        name="paper-3d", D=3,
        rn_positions=[(x, y, z) for x in (0, 8) for y in (0, 8) for z in (0, 8)],
        path=_curve(_helix),
        body_offsets=[(0, 0, 0), (0, 0, 0.5)],
        bounds=[(0, 0, 0), (8, 8, 8)],
        description="paper §5.1: 8 m cube, RNs on the corners, helix r = 2 m, 1.5 turns, z 2 -> 5.5 m"),
    "exp-2d": lambda: Scenario(
        name="exp-2d", D=2,
        rn_positions=_EXP_RNS_2D,
        path=_curve(_s_curve),
        body_offsets=[(0, 0), (0, 0.5)],
        bounds=[(0, 0), (4.2, 6)],
        description="paper §5.2: 4.2 x 6 m corridor, 6 RNs, S-curve (1,1) -> (3,5)"),
    "exp-3d": lambda: Scenario(
        name="exp-3d", D=3,
        rn_positions=[(x, y, 1.0) for x, y in _EXP_RNS_2D],
        path=[(1.8, 0, 1), (3.6, 0, 1)],
        body_offsets=[(0, 0, 0), (0, 0, 0.5)],
        bounds=[(0, 0, 0), (4.2, 6, 3)],
        description="paper §5.2: the corridor with RNs at z = 1 m, straight walk (1.8,0,1) -> (3.6,0,1)"),
}

BUILTIN_SCENARIOS: tuple[str, ...] = tuple(_BUILTIN_FACTORIES)


# ---------------------------------------------------------------------------------------------------
# User scenarios (TOML)

class ScenarioFile(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """The schema of a scenario TOML file; see `configs/scenarios/README.md`."""

    dimensions: Literal[2, 3]
    reference_nodes: list[list[float]]
    waypoints: list[list[float]]
    body_offsets: list[list[float]]
    bounds: list[list[float]]
    name: str | None = None
    description: str = ""
    interpolation: Literal["linear", "spline"] = "linear"
    speed: float = 0.5
    roll_rad: float = 0.0
    pitch_rad: float = 0.0

    def __post_init__(self) -> None:
        for key in ("reference_nodes", "waypoints", "body_offsets", "bounds"):
            for index, point in enumerate(getattr(self, key)):
                if len(point) != self.dimensions:
                    raise ValueError(f"`{key}[{index}]` has {len(point)} coordinates, "
                                     f"dimensions = {self.dimensions}")
        if self.interpolation == "spline" and len(self.waypoints) < 3:
            raise ValueError("`interpolation = \"spline\"` needs at least 3 waypoints")


def _path_from_waypoints(waypoints: np.ndarray, interpolation: str) -> np.ndarray:
    if interpolation == "linear":
        return waypoints
    # A cubic spline through the waypoints, parametrised by chord length so spacing does not kink it.
    chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(waypoints, axis=0), axis=1))])
    if np.any(np.diff(chord) == 0.0):
        raise ScenarioError("`waypoints` repeats a point")
    spline = make_interp_spline(chord, waypoints, k=min(3, len(waypoints) - 1))
    return spline(np.linspace(0.0, chord[-1], CURVE_VERTICES))


def scenario_from_toml(path: Path) -> Scenario:
    """Build a scenario from a TOML file; every error names the file and, where known, the key."""
    try:
        raw = path.read_bytes()
    except OSError as error:
        raise ScenarioError(f"{path}: cannot read scenario file: {error.strerror}") from None
    try:
        spec = msgspec.toml.decode(raw, type=ScenarioFile)
    except (msgspec.ValidationError, *PARSE_ERRORS) as error:  # DecodeError is a ValueError
        raise ScenarioError(f"{path}: {error}") from None
    try:
        return Scenario(
            name=spec.name or path.stem, D=spec.dimensions,
            rn_positions=spec.reference_nodes,
            path=_path_from_waypoints(np.array(spec.waypoints, dtype=float), spec.interpolation),
            body_offsets=spec.body_offsets, bounds=spec.bounds, speed=spec.speed,
            roll=spec.roll_rad, pitch=spec.pitch_rad, description=spec.description)
    except ScenarioError as error:
        raise ScenarioError(f"{path}: {error}") from None


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A built-in scenario by name, ``configs/scenarios/NAME.toml``, or a TOML file by path."""
    text = str(name_or_path)
    if text in _BUILTIN_FACTORIES:
        return _BUILTIN_FACTORIES[text]()
    candidate = Path(text)
    if candidate.suffix != ".toml":
        candidate = USER_SCENARIO_DIR / f"{text}.toml"
    if not candidate.is_file():
        raise ScenarioError(f"unknown scenario {text!r}: not one of {', '.join(BUILTIN_SCENARIOS)} "
                            f"and no file {candidate}")
    return scenario_from_toml(candidate)
