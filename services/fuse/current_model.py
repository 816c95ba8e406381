"""Which path-loss model the fuser uses: the newest one the calibration service published, or a
model file pinned on the command line.

Models reach a fuser twice over on purpose — the answer to its query at start (a late joiner's
way to the current model) and the calibration service's publication after each refit — and the
two can arrive in either order. A model replaces the current one only if it was fitted later
(`fitted_at_ns`), so a stale query answer arriving after a fresh publication changes nothing.
"""

from __future__ import annotations

from cofuse.shared.messages import MessageError, PathLossModelMsg, decode
from cofuse.shared.service import Counters


class CurrentModel:
    """The model in use. With `pinned` (a `--model FILE`), network models are ignored."""

    def __init__(self, counters: Counters, pinned: PathLossModelMsg | None = None) -> None:
        self.counters = counters
        self.pinned = pinned is not None
        self.model: PathLossModelMsg | None = pinned

    def offer(self, payload: object) -> PathLossModelMsg | None:
        """Take a PathLossModelMsg payload; the model if it became the current one, else None
        (malformed — counted and logged once —, older than the current one, or pinned)."""
        try:
            model = decode(PathLossModelMsg, payload)
        except MessageError as exc:
            self.counters.drop("malformed", str(exc))
            return None
        if self.pinned:
            self.counters.add("models_ignored")
            return None
        if self.model is not None and model.fitted_at_ns <= self.model.fitted_at_ns:
            self.counters.add("models_not_newer")
            return None
        self.model = model
        self.counters.add("models")
        return model
