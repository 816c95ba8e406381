"""The path-loss models of a run and the epochs each applies to."""

from __future__ import annotations

import msgspec
from cofuse.shared.messages import PathLossModelMsg



class ModelSchedule:
    """The path-loss models of a run and the time from which each applies.

    `add(model, from_ns)` in the order the models became known (newer fits later); `at(t_ns)` is
    the model for a beacon round at t_ns: the last added whose start is at or before t_ns, or
    None before the first one starts. So a refit applies to the rounds from its start on and the
    previous model to the rounds before, whenever either reached the fuser — the same switch
    live and offline. A model in force for the whole run starts at 0.
    """

    def __init__(self, sigma_db: float | None = None) -> None:
        self._entries: list[tuple[int, PathLossModelMsg]] = []
        self.sigma_db = sigma_db
        """The measurement noise of the settings, in place of each model's sigma (None: the
        model's own)."""

    def __len__(self) -> int:
        return len(self._entries)

    def add(self, model: PathLossModelMsg, from_ns: int) -> None:
        if self.sigma_db is not None:
            model = msgspec.structs.replace(model, sigma=self.sigma_db)
        self._entries.append((int(from_ns), model))

    @property
    def first(self) -> PathLossModelMsg:
        """The earliest model added (what a track is built with before any round)."""
        return self._entries[0][1]

    def at(self, t_ns: int) -> PathLossModelMsg | None:
        for from_ns, model in reversed(self._entries):
            if from_ns <= t_ns:
                return model
        return None

    def forget_before(self, t_ns: int) -> None:
        """Drop the models that no round at or after t_ns can use (bounds a long run's list)."""
        for k in range(len(self._entries) - 1, -1, -1):
            if self._entries[k][0] <= t_ns:
                del self._entries[:k]
                return
