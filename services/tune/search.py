"""Coordinate descent over fixed grids: the search of `cofuse tune`, free of tracking.

A point gives each coordinate one value. From the start, each pass sweeps the coordinates in
order; a sweep evaluates every value of the coordinate's grid (and its current value, so a start
off the grid is kept unless beaten) with the other coordinates held, and moves to the value with
the lowest figure. Only a strictly lower figure moves it, so among equal figures the current value
stays, then the earlier grid value: the search is deterministic and never ends worse than its
start. A point is evaluated once (the figures are cached), and the search stops after `passes`
passes or after a pass that moved nothing (another would evaluate nothing new). A non-finite
figure (nothing scored) counts as infinitely bad.

Coordinate descent rather than the full grid: the grids of `cofuse tune` multiply to hundreds of
points at seconds each, and a few dozen evaluations reach, when the last pass moved nothing, a
point that no change of one setting improves. That is a local optimum: where settings interact
strongly (a stiff motion model wants a short window), a point that changes two settings at once
can be better; the second pass follows what one change at a time can see of the interactions.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass, field

Point = dict[str, Hashable]


@dataclass(frozen=True)
class Coordinate:
    name: str
    values: tuple[Hashable, ...]


@dataclass(frozen=True)
class Trial:
    """One evaluation: in which pass and sweep (pass 0, sweep "start": the start), the point,
    and its figure."""

    pass_: int
    coordinate: str
    point: Point
    figure: float


@dataclass
class SearchResult:
    best: Point
    figure: float
    start_figure: float
    trials: list[Trial] = field(default_factory=list)
    """Every point evaluated, in order, each once."""
    passes: int = 0
    """Passes run (the last may be the one that moved nothing)."""


def coordinate_descent(start: Mapping[str, Hashable], coordinates: Sequence[Coordinate],
                       evaluate: Callable[[Point], float], passes: int = 2,
                       on_trial: Callable[[Trial], None] | None = None) -> SearchResult:
    """Minimise `evaluate` from `start` (which names every coordinate) by `passes` passes of
    coordinate descent; `on_trial` sees each new evaluation as it is made."""
    names = [c.name for c in coordinates]
    if set(start) != set(names):
        raise ValueError(f"the start names {sorted(start)}, the coordinates {sorted(names)}")
    if passes < 1:
        raise ValueError(f"need at least one pass, got {passes}")
    cache: dict[tuple, float] = {}
    result = SearchResult(dict(start), math.inf, math.inf)

    def figure(point: Point, pass_: int, coordinate: str) -> float:
        key = tuple(point[n] for n in names)
        if key not in cache:
            value = float(evaluate(dict(point)))
            cache[key] = value if math.isfinite(value) else math.inf
            trial = Trial(pass_, coordinate, dict(point), cache[key])
            result.trials.append(trial)
            if on_trial is not None:
                on_trial(trial)
        return cache[key]

    current = dict(start)
    best = result.start_figure = figure(current, 0, "start")
    for pass_ in range(1, passes + 1):
        result.passes = pass_
        moved = False
        for c in coordinates:
            candidates = c.values if current[c.name] in c.values else (current[c.name], *c.values)
            chosen = current[c.name]
            for value in candidates:
                f = figure(current | {c.name: value}, pass_, c.name)
                if f < best:
                    best, chosen = f, value
            moved |= chosen != current[c.name]
            current[c.name] = chosen
        if not moved:
            break
    result.best, result.figure = current, best
    return result
