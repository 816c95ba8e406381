"""Which path-loss model the fuser uses: the newest one the calibration service published, or a
model file pinned on the command line.

Models reach a fuser twice over on purpose — the answer to its query at start (a late joiner's
way to the current model) and the calibration service's publication after each refit — and the
two can arrive in either order. A model replaces the current one only if it was fitted later
(`fitted_at_ns`), so a stale query answer arriving after a fresh publication changes nothing.

"Fitted later" must not be something any client can claim for ever: a model whose `t_ns`,
`fitted_at_ns` or `valid_from_ns` is more than a minute ahead of this host's clock (or more than
a year behind it) is dropped and counted as `implausible_model` (logged once), by the rule every
service shares (shared/clock.py). Without it, one PathLossModelMsg "fitted" 100 years from now
became the current model and every genuine refit after it was `models_not_newer` (issue 9). Who
may publish a model at all is the router's access control (only the calibration role;
configs/secure/).
"""

from __future__ import annotations

from collections.abc import Callable

from cofuse.shared.clock import check_times
from cofuse.shared.messages import MessageError, PathLossModelMsg, decode
from cofuse.shared.service import Counters, now_ns


class CurrentModel:
    """The model in use. With `pinned` (a `--model FILE`), network models are ignored.
    `clock` is the receiver's clock that model times are checked against."""

    def __init__(self, counters: Counters, pinned: PathLossModelMsg | None = None,
                 clock: Callable[[], int] = now_ns) -> None:
        self.counters = counters
        self.pinned = pinned is not None
        self.model: PathLossModelMsg | None = pinned
        self.clock = clock

    def offer(self, payload: object) -> PathLossModelMsg | None:
        """Take a PathLossModelMsg payload; the model if it became the current one, else None
        (malformed or with an implausible time — counted and logged once —, older than the
        current one, or pinned)."""
        try:
            model = decode(PathLossModelMsg, payload)
        except MessageError as exc:
            self.counters.drop("malformed", str(exc))
            return None
        if self.pinned:
            self.counters.add("models_ignored")
            return None
        problem = check_times(self.clock(), t_ns=model.t_ns, fitted_at_ns=model.fitted_at_ns,
                              valid_from_ns=model.valid_from_ns)
        if problem is not None:
            self.counters.drop("implausible_model", f"a path-loss model whose {problem}")
            return None
        if self.model is not None and model.fitted_at_ns <= self.model.fitted_at_ns:
            self.counters.add("models_not_newer")
            return None
        self.model = model
        self.counters.add("models")
        return model
