"""Tracking settings: one strict TOML file that `cofuse tune` writes and both `cofuse track
--settings` and `cofuse fuse --settings` read, each key overridable by its flag.

Every key is optional:

    q = 0.05                  # white-noise acceleration intensity, m²/s³
    robust = "huber"          # none | huber | gate
    huber_k = 1.5             # Huber threshold, in standard deviations of the innovation
    gate_probability = 0.99   # χ²(1) quantile of the NIS gate
    sigma_db = 6.0            # measurement noise (dB) in place of the model's sigma; absent: the model's
    grouping = "auto"         # auto | sequence | window (shared/tracking/rounds.py)
    window = 0.5              # s, width of a grouping window
    lateness = 0.2            # s a window waits for delayed readings after its end
    start_window = 2.0        # s of readings pooled for a start's fix
    reinit_probability = 0.9999  # χ² quantile of a window of innovations that re-initialises
    max_attitude_age = 0.5    # s; an attitude further than this from an epoch is stale
    epoch_timeout = 0.25      # s without readings before an open round is fused (live fuser only)

An unknown key, a wrong type or an out-of-range value is a ConfigError naming the file (or flag)
and the key (exit code 2). This module imports nothing heavy, so the fuser can join the network
and take the calibration model before it loads the numerical stack.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Literal

import msgspec
from cofuse.shared.config import ConfigError, load_toml

Positive = Annotated[float, msgspec.Meta(gt=0)]
NonNegative = Annotated[float, msgspec.Meta(ge=0)]
Probability = Annotated[float, msgspec.Meta(gt=0, lt=1)]

# Each default below is what `cofuse tune` chose on the calibration recordings by the procedure
# of docs/tuning.md, or the physical argument given beside it.
DEFAULT_Q = 0.05
"""Lets a walker's velocity (≈ 0.5 m/s) wander by √(q·t) ≈ 0.22 m/s per second."""
DEFAULT_ROBUST = "huber"
"""Huber keeps every reading but shrinks the pull of one far from the prediction (an obstructed
link), and unlike a gate it cannot lock a diverged track out of the readings that would bring it
back."""


class TrackingSettings(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Filter, grouping and start settings (see the module docstring for the units)."""

    q: Positive = DEFAULT_Q
    robust: Literal["none", "huber", "gate"] = DEFAULT_ROBUST
    huber_k: Positive = 1.5
    gate_probability: Probability = 0.99
    sigma_db: Annotated[float, msgspec.Meta(ge=0.1, le=30)] | None = None
    grouping: Literal["auto", "sequence", "window"] = "auto"
    window: Annotated[float, msgspec.Meta(gt=0, le=60)] = 0.5
    lateness: Annotated[float, msgspec.Meta(ge=0, le=60)] = 0.2
    start_window: Annotated[float, msgspec.Meta(gt=0, le=600)] = 2.0
    reinit_probability: Probability | None = 0.9999
    max_attitude_age: NonNegative = 0.5
    epoch_timeout: Positive = 0.25

    @property
    def max_attitude_age_ns(self) -> int:
        return round(self.max_attitude_age * 1e9)

    @property
    def window_ns(self) -> int:
        return round(self.window * 1e9)

    @property
    def lateness_ns(self) -> int:
        return round(self.lateness * 1e9)

    @property
    def start_window_ns(self) -> int:
        return round(self.start_window * 1e9)


def load_settings(path: str | Path | None, overrides: Mapping[str, object]) -> TrackingSettings:
    """Settings from the file `path` (None: the defaults), with the flags in `overrides` that
    were given (value not None) taking precedence; ConfigError names the file or flag."""
    base = TrackingSettings() if path is None else load_toml(path, TrackingSettings)
    given = {name: value for name, value in overrides.items() if value is not None}
    if not given:
        return base
    merged = msgspec.structs.asdict(base) | given
    try:
        return msgspec.convert(merged, TrackingSettings)
    except msgspec.ValidationError as exc:
        flags = ", ".join(f"--{name.replace('_', '-')}" for name in given)
        raise ConfigError(f"{flags}: {exc}") from None


def write_settings(path: str | Path, settings: TrackingSettings) -> None:
    """The settings as TOML: every key, so the file says what was chosen, except those that
    are None (TOML has no null; absent means the same)."""
    values = {k: v for k, v in msgspec.to_builtins(settings).items() if v is not None}
    Path(path).write_bytes(msgspec.toml.encode(values))


def add_tracking_arguments(parser: argparse.ArgumentParser, *, live: bool) -> None:
    """--settings FILE and one flag per setting (each overrides the file); `live` adds the
    fuser's wall-clock setting."""
    d = TrackingSettings()
    parser.add_argument("--settings", metavar="FILE", type=Path, default=None,
                        help="TOML tracking settings (as `cofuse tune` writes; keys q, robust, "
                             "huber_k, gate_probability, sigma_db, grouping, window, lateness, "
                             "start_window, reinit_probability, max_attitude_age"
                             + (", epoch_timeout" if live else "") + "); the flags below "
                             "override it")
    parser.add_argument("--q", type=float, default=None, metavar="M2/S3",
                        help="white-noise acceleration intensity of the constant-velocity motion "
                             f"model (default {d.q:g}, for people walking at about 0.5 m/s)")
    parser.add_argument("--robust", choices=("none", "huber", "gate"), default=None,
                        help="update: none (plain EKF), huber (IRLS re-weighting of outlying "
                             "readings) or gate (χ² NIS gate drops them); default "
                             f"{d.robust}")
    parser.add_argument("--sigma-db", type=float, default=None, metavar="DB",
                        help="measurement noise in place of the path-loss model's sigma "
                             "(default: the model's)")
    parser.add_argument("--grouping", choices=("auto", "sequence", "window"), default=None,
                        help="how readings become epochs: sequence (coordinator rounds by "
                             "beacon_seq), window (fixed windows of message time, for receivers "
                             "on their own clocks) or auto (rounds where the data carries a "
                             "beacon_seq, else windows; default)")
    parser.add_argument("--window", type=float, default=None, metavar="S",
                        help=f"width of a grouping window (default {d.window:g} s)")
    parser.add_argument("--lateness", type=float, default=None, metavar="S",
                        help="how long after its end a window waits for delayed readings "
                             f"(default {d.lateness:g} s)")
    parser.add_argument("--max-attitude-age", type=float, default=None, metavar="S",
                        help="an attitude sample further than S seconds from an epoch is stale: "
                             "the last known one is used and the estimate flagged"
                             + ("; a round waits for its IMUs' next samples until another "
                                "IMU's sample is S seconds past it, or S seconds of wall time "
                                "when no IMU reports" if live else "")
                             + f" (default {d.max_attitude_age:g})")
    if live:
        parser.add_argument("--epoch-timeout", type=float, default=None, metavar="S",
                            help="fuse an open round or window after S seconds without a "
                                 f"reading of its formation (default {d.epoch_timeout:g})")


def tracking_settings(args: argparse.Namespace) -> TrackingSettings:
    """The settings the parsed arguments of `add_tracking_arguments` give."""
    flags = ("q", "robust", "sigma_db", "grouping", "window", "lateness", "max_attitude_age",
             "epoch_timeout")
    return load_settings(args.settings, {name: getattr(args, name, None) for name in flags})
