"""Event alignment: do accepted boundaries fall near the task's phase changes more often than
boundaries placed at random?

Measure (the KeyDoor learning test's, and `s2hwm report`'s "Event alignment"): for every phase
change of an episode (a step c >= 1 whose post-hoc phase label differs from step c - 1), a hit is
an accepted boundary at a step in [c - window, c + window]. Step 0 is left out of boundaries,
windows and chance alike: an episode start is a boundary by rule and says nothing about the
event evidence. Chance: the episode's n boundaries at steps >= 1 placed uniformly at random
among its L - 1 steps >= 1, of which w fall in the window; at least one lands there with
probability 1 - C(L - 1 - w, n) / C(L - 1, n) (hypergeometric). Hits and chances are averaged
over the phase changes of all episodes. On KeyDoor the only phase change is the key pickup.

Precision (`boundary_precision`): the fraction of an episode's boundaries at steps >= 1 that lie
within +/-window of one of its phase changes, pooled over all boundaries of all episodes. Chance:
a boundary placed uniformly at random among the L - 1 steps >= 1 is near a phase change with
probability |near| / (L - 1), |near| being the steps >= 1 within +/-window of a change; pooled
with each episode weighted by its boundary count, this is the expected precision of random
boundaries at the same counts. Undefined (nan) without boundaries.

Per transition (`transition_alignment`): the recall measure above restricted to the phase
changes from one label to another ("a -> b"), or into one label ("-> b").
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Alignment:
    hit: float  # fraction of phase changes with a boundary in the window
    chance: float  # the same for random boundaries at the episode's boundary count
    changes: int  # phase changes counted

    def as_dict(self) -> dict[str, float | int]:
        return {"hit": self.hit, "chance": self.chance, "changes": self.changes}


def phase_changes(phases: Sequence) -> np.ndarray:
    """Steps c >= 1 whose label differs from step c - 1. phases [L] -> int [K]"""
    labels = np.asarray(list(phases))
    if len(labels) < 2:
        return np.zeros(0, np.int64)
    return np.flatnonzero(labels[1:] != labels[:-1]) + 1


def window_chance(steps: int, window: int, n: int) -> float:
    """P(at least one of n boundaries drawn without replacement from `steps` steps lands in a
    window of `window` of them): 1 - C(steps - window, n) / C(steps, n)."""
    if not 0 <= window <= steps:
        raise ValueError(f"window {window} outside 0..{steps} steps")
    if n <= 0:
        return 0.0
    if n > steps:
        raise ValueError(f"{n} boundaries among {steps} steps")
    return 1.0 - math.comb(steps - window, n) / math.comb(steps, n)


def episode_alignment(
    phases: Sequence, boundary: Sequence[bool], window: int = 2
) -> tuple[list[float], list[float]]:
    """(hits, chances), one per phase change of one episode. phases, boundary: [L]"""
    b = np.asarray(boundary, bool).reshape(-1)
    if len(b) != len(phases):
        raise ValueError(f"{len(b)} boundary flags for {len(phases)} phase labels")
    if window < 0:
        raise ValueError(f"window {window} < 0; allowed: >= 0")
    later = b[1:]  # steps 1..L-1
    n = int(later.sum())
    hits, chances = [], []
    for c in phase_changes(phases):
        lo, hi = max(1, c - window), min(len(b), c + window + 1)  # steps lo..hi-1
        hits.append(float(b[lo:hi].any()))
        chances.append(window_chance(len(later), hi - lo, n))
    return hits, chances


def boundary_alignment(
    episodes: Iterable[tuple[Sequence, Sequence[bool]]], window: int = 2
) -> Alignment:
    """episodes: (phases [L], boundary [L] bool) pairs -> Alignment over all phase changes."""
    hits: list[float] = []
    chances: list[float] = []
    for phases, boundary in episodes:
        h, c = episode_alignment(phases, boundary, window)
        hits += h
        chances += c
    if not hits:
        return Alignment(0.0, 0.0, 0)
    return Alignment(float(np.mean(hits)), float(np.mean(chances)), len(hits))


@dataclass(frozen=True)
class Precision:
    precision: float  # fraction of boundaries (steps >= 1) within the window of a phase change
    chance: float  # the same for boundaries placed at random at each episode's count
    boundaries: int  # boundaries counted (nan precision and chance when 0)

    def as_dict(self) -> dict[str, float | int]:
        return {"precision": self.precision, "chance": self.chance, "boundaries": self.boundaries}


def near_changes(phases: Sequence, window: int = 2) -> np.ndarray:
    """Steps within +/-window of a phase change, step 0 excluded. phases [L] -> bool [L]"""
    if window < 0:
        raise ValueError(f"window {window} < 0; allowed: >= 0")
    near = np.zeros(len(phases), bool)
    for c in phase_changes(phases):
        near[max(1, c - window) : c + window + 1] = True
    return near


def episode_precision(
    phases: Sequence, boundary: Sequence[bool], window: int = 2
) -> tuple[int, int, float]:
    """(boundaries near a phase change, boundaries, chance per boundary) of one episode, over
    steps >= 1; chance = |near| / (L - 1) (0 for an episode of one step)."""
    b = np.asarray(boundary, bool).reshape(-1)
    if len(b) != len(phases):
        raise ValueError(f"{len(b)} boundary flags for {len(phases)} phase labels")
    near = near_changes(phases, window)
    later = b[1:]
    steps = len(later)
    chance = float(near[1:].sum()) / steps if steps else 0.0
    return int((later & near[1:]).sum()), int(later.sum()), chance


def boundary_precision(
    episodes: Iterable[tuple[Sequence, Sequence[bool]]], window: int = 2
) -> Precision:
    """episodes: (phases [L], boundary [L] bool) pairs -> Precision pooled over all boundaries."""
    hits, count, expected = 0, 0, 0.0
    for phases, boundary in episodes:
        h, n, c = episode_precision(phases, boundary, window)
        hits, count, expected = hits + h, count + n, expected + n * c
    if count == 0:
        return Precision(float("nan"), float("nan"), 0)
    return Precision(hits / count, expected / count, count)


def transition_alignment(
    episodes: Iterable[tuple[Sequence, Sequence[bool]]], window: int = 2
) -> dict[str, Alignment]:
    """Recall per kind of phase change: keys "a -> b" (from a to b) and "-> b" (into b, any
    origin), each an Alignment over those changes only, in order of first appearance."""
    hits: dict[str, list[float]] = {}
    chances: dict[str, list[float]] = {}
    for phases, boundary in episodes:
        labels = list(phases)
        h, c = episode_alignment(labels, boundary, window)
        for change, hit, chance in zip(phase_changes(labels), h, c):
            into = str(labels[change])
            for key in (f"{labels[change - 1]} -> {into}", f"-> {into}"):
                hits.setdefault(key, []).append(hit)
                chances.setdefault(key, []).append(chance)
    return {
        k: Alignment(float(np.mean(hits[k])), float(np.mean(chances[k])), len(hits[k]))
        for k in hits
    }


@dataclass(frozen=True)
class AlignmentRow:
    """One run and setting of the report's "Event alignment" table."""

    method: str
    seed: int
    setting: str
    episodes: int  # episodes with phase labels and manager boundaries
    manager: Alignment  # accepted manager boundaries
    gate: Alignment | None  # steps with any open gate (None without gates in the records)


def episode_masks(
    episode: dict[str, np.ndarray],
) -> tuple[list[str], np.ndarray, np.ndarray | None] | None:
    """(phase labels [L], manager boundary mask [L], gate-event mask [L] or None) of one saved
    episode record, or None when it has no phases or no boundaries."""
    from s2hwm.analysis.episodes import boundaries, field, phase_labels

    phases = phase_labels(episode)
    steps = boundaries(episode)
    if phases is None or steps is None:
        return None
    mask = np.zeros(len(phases), bool)
    mask[steps[steps < len(phases)]] = True
    gate = field(episode, "gate")
    events = None
    if gate is not None and len(gate) == len(phases):
        events = np.asarray(gate).reshape(len(phases), -1).sum(-1) > 0
    return phases, mask, events


def to_markdown(rows: list[AlignmentRow], window: int = 2, title: str = "") -> str:
    head = f"## {title}\n\n" if title else ""
    lines = [
        head + f"Boundaries within +/-{window} steps of a post-hoc phase change (steps >= 1), "
        "vs the same number placed at random (s2hwm.analysis.alignment).",
        "",
        "| method | seed | setting | episodes | phase changes | manager hit | chance | "
        "gate-event hit | chance |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        g = r.gate
        gate = f"{g.hit:.2f} | {g.chance:.2f}" if g is not None else "- | -"
        lines.append(
            f"| {r.method} | {r.seed} | {r.setting} | {r.episodes} | {r.manager.changes} | "
            f"{r.manager.hit:.2f} | {r.manager.chance:.2f} | {gate} |"
        )
    return "\n".join(lines) + "\n"
