"""The path-loss model files of a recording: model.json and each line of model-updates.jsonl,
the wire PathLossModelMsg as JSON (plus the model of links between formations), decoded strictly
and encoded with floats that round-trip."""

from __future__ import annotations

import math
from pathlib import Path

import msgspec
from cofuse.shared.messages import PathLossModelMsg
from cofuse.shared.recording.files import MODEL_FILE, RecordingError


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
