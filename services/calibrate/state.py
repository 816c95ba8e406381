"""The calibration service's state on disk: the current model and the readings it was fitted on.

Two files, so that the model stays the file every other tool reads:

- `--state FILE` — the model, in the same JSON format `cofuse calibrate-offline` writes and
  `cofuse fuse --model` / `cofuse track --model` read (shared/recording/model_file.py);
- `FILE` with the suffix `.samples.json` (`calibration-demo-2d.samples.json` beside
  `calibration-demo-2d.json`) — the readings held, link by link (SavedSamples), so a restarted
  service fits on them plus new ones instead of replacing a model of thousands of readings with
  one of the first hundred after its restart (issue 9).

Each is written atomically — a temporary file `.NAME.XXXXXXXX.tmp` in the same directory,
flushed and fsynced, then `os.replace`d over the old one and the directory fsynced — so a power
cut or a SIGKILL leaves either the old file or the new one, never half a file. A temporary file
left by a process killed mid-write is removed the next time the state is loaded.

Loading never stops the service on a bad file: a state file that is empty, truncated, not a
model, or whose model's time is implausible (more than a minute ahead of this host's clock, or
more than a year behind it: shared/clock.py) is renamed `FILE.corrupt-YYYYmmddTHHMMSSZ`, logged,
and the service starts without it (the samples file likewise, on its own). Only a state that
cannot be read at all (a directory, no permission) is a configuration error.
"""

from __future__ import annotations

import logging
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
from cofuse.services.calibrate.samples import SavedSamples
from cofuse.shared.clock import check_times
from cofuse.shared.config import ConfigError
from cofuse.shared.messages import PathLossModelMsg
from cofuse.shared.recording.files import RecordingError
from cofuse.shared.recording.model_file import format_model, parse_model

log = logging.getLogger("cofuse.calibrate")

SAMPLES_SUFFIX = ".samples.json"
TEMPORARY_SUFFIX = ".tmp"

_SAMPLES_ENCODER = msgspec.json.Encoder()
_SAMPLES_DECODER = msgspec.json.Decoder(SavedSamples)


@dataclass
class LoadedState:
    model: PathLossModelMsg | None = None
    samples: SavedSamples | None = None
    set_aside: list[Path] = field(default_factory=list)
    """Files renamed because they could not be used."""


def default_state_path(site: str) -> Path:
    """$XDG_STATE_HOME/cofuse/calibration-{site}.json (~/.local/state/... by default)."""
    base = os.environ.get("XDG_STATE_HOME") or Path.home() / ".local" / "state"
    return Path(base) / "cofuse" / f"calibration-{site}.json"


def samples_path(state: Path) -> Path:
    """Where the readings of the state at `state` are kept."""
    return state.with_name(state.stem + SAMPLES_SUFFIX)


def load_state(path: Path, now_ns: int) -> LoadedState:
    """The model and readings saved at `path` (each None if there are none), after removing
    temporary files a killed write left behind; an unusable file is set aside (see the module
    text). ConfigError if a file exists but cannot be read."""
    for stale in _temporaries(path) + _temporaries(samples_path(path)):
        stale.unlink(missing_ok=True)
        log.warning("removed %s, left by a write that did not finish", stale)
    state = LoadedState()
    data = _read(path)
    if data is not None:
        try:
            model = parse_model(data, path)
        except RecordingError as exc:
            state.set_aside.append(_set_aside(path, str(exc)))
        else:
            # The file may hold more than the wire message (an offline fit's `mn_link`);
            # publish only what the wire message has.
            model = PathLossModelMsg(**{name: getattr(model, name)
                                        for name in PathLossModelMsg.__struct_fields__})
            problem = check_times(now_ns, t_ns=model.t_ns, fitted_at_ns=model.fitted_at_ns,
                                  valid_from_ns=model.valid_from_ns)
            if problem is None:
                state.model = model
            else:
                state.set_aside.append(_set_aside(path, f"its model's {problem}"))
    samples_file = samples_path(path)
    data = _read(samples_file)
    if data is not None:
        try:
            state.samples = _SAMPLES_DECODER.decode(data)
        except (msgspec.DecodeError, msgspec.ValidationError) as exc:
            state.set_aside.append(_set_aside(samples_file, f"not saved samples: {exc}"))
    return state


def save_state(path: Path, model: PathLossModelMsg | None, samples: SavedSamples | None) -> None:
    """Replace the model and the readings at `path` atomically, each that is not None (creating
    the directory if needed). The readings go first: a crash between the two leaves the previous
    model with readings that include the newest, which the next fit uses anyway."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if samples is not None:
        _write_atomically(samples_path(path), _SAMPLES_ENCODER.encode(samples) + b"\n")
    if model is not None:
        _write_atomically(path, (format_model(model) + "\n").encode())


def _read(path: Path) -> bytes | None:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the calibration state: "
                          f"{exc.strerror or exc}") from None


def _set_aside(path: Path, why: str) -> Path:
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    target = path.with_name(f"{path.name}.corrupt-{stamp}")
    suffix = 1
    while target.exists():
        suffix += 1
        target = path.with_name(f"{path.name}.corrupt-{stamp}-{suffix}")
    try:
        os.replace(path, target)
    except OSError as exc:
        raise ConfigError(f"{path}: unusable ({why}), and it cannot be moved aside: "
                          f"{exc.strerror or exc}") from None
    log.warning("%s is unusable (%s); moved it to %s and starting without it", path, why,
                target.name)
    return target


def _temporaries(path: Path) -> list[Path]:
    return sorted(path.parent.glob(f".{path.name}.*{TEMPORARY_SUFFIX}"))


def _write_atomically(path: Path, data: bytes) -> None:
    descriptor, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.",
                                             suffix=TEMPORARY_SUFFIX)
    try:
        with os.fdopen(descriptor, "wb") as file:
            file.write(data)
            file.flush()
            os.fsync(file.fileno())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    directory = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(directory)
    finally:
        os.close(directory)
