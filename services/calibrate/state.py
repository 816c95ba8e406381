"""The calibration service's model on disk: the same JSON file `cofuse calibrate-offline` writes
and `cofuse fuse --model` / `cofuse track --model` read (shared/recording.py's model.json).

Written atomically — a temporary file in the same directory, flushed and fsynced, then
`os.replace`d over the old one and the directory fsynced — so a power cut leaves either the old
model or the new one, never half a file.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from cofuse.shared.config import ConfigError
from cofuse.shared.messages import PathLossModelMsg
from cofuse.shared.recording import RecordingError, format_model, load_model


def default_state_path(site: str) -> Path:
    """$XDG_STATE_HOME/cofuse/calibration-{site}.json (~/.local/state/... by default)."""
    base = os.environ.get("XDG_STATE_HOME") or Path.home() / ".local" / "state"
    return Path(base) / "cofuse" / f"calibration-{site}.json"


def load_state(path: Path) -> PathLossModelMsg | None:
    """The model saved at `path`, None if there is none yet; ConfigError if the file exists but
    is not a model (the message names the file and the key)."""
    if not path.exists():
        return None
    try:
        model = load_model(path)
    except RecordingError as exc:
        raise ConfigError(f"{exc} (the calibration state; move it away to start afresh)") from None
    # The file may hold more than the wire message (an offline fit's `mn_link`); publish only
    # what the wire message has.
    return PathLossModelMsg(**{name: getattr(model, name)
                               for name in PathLossModelMsg.__struct_fields__})


def save_state(path: Path, model: PathLossModelMsg) -> None:
    """Replace the model at `path` atomically (creating its directory if needed)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    descriptor, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(descriptor, "w", encoding="utf-8") as file:
            file.write(format_model(model) + "\n")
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
