"""The fuser's filter settings: a strict TOML service file, overridden by command-line flags.

A service file holds any of these top-level keys (every one optional):

    q = 0.05                 # white-noise acceleration intensity, m²/s³
    robust = "huber"         # none | huber | gate
    huber_k = 1.5            # Huber threshold, in standard deviations of the innovation
    gate_probability = 0.99  # χ²(1) quantile of the NIS gate
    max_attitude_age = 0.5   # s; an attitude further than this from an epoch is stale
    epoch_timeout = 0.25     # s without a batch before an incomplete beacon round is fused

An unknown key, a wrong type or an out-of-range value stops the service with exit code 2 and a
message naming the file (or flag) and the key. This module imports nothing heavy, so the service
can join the network and take the calibration model before it loads the numerical stack.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Literal

import msgspec

from cofuse.shared.config import ConfigError, load_toml

# q = 0.05 m²/s³ lets a walker's velocity (≈ 0.5 m/s) wander by √(q·t) ≈ 0.22 m/s per second;
# see shared/ekf.FilterSettings.
DEFAULT_Q = 0.05
# Huber, not the gate, by default: it keeps every reading but shrinks the pull of one that reads
# far from the prediction (an obstructed link), and unlike a gate it cannot lock a diverged track
# out of the readings that would bring it back. `cofuse track` uses the same default.
DEFAULT_ROBUST = "huber"
DEFAULT_MAX_ATTITUDE_AGE_S = 0.5  # as shared/tracker.DEFAULT_ATTITUDE_MAX_AGE_NS
# With 10 Hz beacons a complete round closes at once and an incomplete one when the next round's
# first batch arrives (0.1 s later); the timeout only matters when a formation falls silent.
DEFAULT_EPOCH_TIMEOUT_S = 0.25


class FuseSettings(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Filter and assembly settings of one fuser (see the module docstring for the units)."""

    q: float = DEFAULT_Q
    robust: Literal["none", "huber", "gate"] = DEFAULT_ROBUST
    huber_k: float = 1.5
    gate_probability: float = 0.99
    max_attitude_age: float = DEFAULT_MAX_ATTITUDE_AGE_S
    epoch_timeout: float = DEFAULT_EPOCH_TIMEOUT_S

    def __post_init__(self) -> None:
        for name in ("q", "huber_k", "epoch_timeout"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"`{name}` must be a number > 0, got {value}")
        if not (math.isfinite(self.max_attitude_age) and self.max_attitude_age >= 0):
            raise ValueError(f"`max_attitude_age` must be a number >= 0 s, got "
                             f"{self.max_attitude_age}")
        if not 0.0 < self.gate_probability < 1.0:
            raise ValueError(f"`gate_probability` must lie in (0, 1), got {self.gate_probability}")

    @property
    def max_attitude_age_ns(self) -> int:
        return round(self.max_attitude_age * 1e9)


def load_settings(path: str | Path | None, overrides: Mapping[str, object]) -> FuseSettings:
    """Settings from the service file `path` (None: the defaults), with the flags in `overrides`
    that were given (value not None) taking precedence; ConfigError names the file or flag."""
    base = FuseSettings() if path is None else load_toml(path, FuseSettings)
    given = {name: value for name, value in overrides.items() if value is not None}
    if not given:
        return base
    merged = msgspec.structs.asdict(base) | given
    try:
        return msgspec.convert(merged, FuseSettings)
    except msgspec.ValidationError as exc:
        flags = ", ".join(f"--{name.replace('_', '-')}" for name in given)
        raise ConfigError(f"{flags}: {exc}") from None
