"""Named per-step fields of one evaluated episode (actions, phases, gates, boundaries, codes).

Episode records come from `s2hwm eval` (agent extras saved next to the env's data); this module
maps the few spellings of each field onto one name and decodes phase labels, so the timeline and
code-action analyses read episodes the same way.
"""

from __future__ import annotations

import numpy as np

# Post-hoc semantic phases (docs/design.md §1), in task order; evaluation only.
PHASES = ("approach-source", "approach-grasp", "grasp-lift", "place-align", "release-stable")
# The 9-way discrete interface in GAS's order (docs/design.md §1).
ACTIONS = ("x-", "x+", "y-", "y+", "z-", "z+", "yaw-", "yaw+", "grip")

_ALIASES = {
    "action": ("action", "actions"),
    "reward": ("reward", "rewards"),
    "phase": ("phase", "phases", "phase_id"),
    "gate": ("gate", "gates", "g"),
    "boundary": ("boundary", "boundaries", "manager_update", "update"),
    "code": ("code", "codes", "manager_code"),
}


def field(episode: dict[str, np.ndarray], name: str) -> np.ndarray | None:
    """One per-step field; agent extras may carry the `extra_` prefix of the eval records."""
    for key in _ALIASES.get(name, (name,)):
        for full in (key, f"extra_{key}"):
            if full in episode:
                return np.asarray(episode[full])
    return None


def phase_labels(episode: dict[str, np.ndarray]) -> list[str] | None:
    """Phase name per step, or None when the record has no phases."""
    phase = field(episode, "phase")
    if phase is None:
        return None
    if phase.dtype.kind in "US":
        return [str(p) or "none" for p in phase.astype(str)]
    names = episode.get("phase_names")
    names = [str(n) for n in names] if names is not None else list(PHASES)
    return [names[int(p)] if 0 <= int(p) < len(names) else "none" for p in phase.reshape(-1)]


def phase_order(labels: list[str]) -> list[str]:
    """Known phases in task order first, then any other labels as they appear."""
    seen = list(dict.fromkeys(labels))
    return [p for p in PHASES if p in seen] + [p for p in seen if p not in PHASES]


def boundaries(episode: dict[str, np.ndarray]) -> np.ndarray | None:
    """Accepted manager-update steps [K] (always including step 0 when codes exist)."""
    mask = field(episode, "boundary")
    if mask is not None:
        return np.flatnonzero(mask.reshape(len(mask), -1).any(axis=1))
    code = field(episode, "code")
    if code is None:
        return None
    code = code.reshape(-1)
    return np.flatnonzero(np.concatenate([[True], code[1:] != code[:-1]]))
