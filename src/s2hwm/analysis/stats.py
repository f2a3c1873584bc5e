"""Table 1 maths: per-seed success rates at a matched checkpoint, mean +/- sample std over seeds.

Paper (Experiments): "Deterministic checkpoint evaluation uses 50 episodes per seed, with
success rates reported as the mean and sample standard deviation across seeds", at matched
checkpoints. Missing seeds are never dropped silently: every cell keeps the seeds it expected
and the reason each absent one is missing.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from s2hwm.analysis.rundirs import (
    SETTINGS,
    Run,
    checkpoint_steps,
    eval_episode_count,
    eval_steps,
    eval_success_rate,
    read_eval,
)

# Paper's order of rows in Table 1 and the names it prints.
METHOD_ORDER = (
    "ppo",
    "dreamerv2",
    "gas_dreamerv3",
    "s2hwm",
    "s2hwm_fixed_k",
    "s2hwm_no_etm",
    "s2hwm_flat",
)
METHOD_LABELS = {
    "ppo": "PPO",
    "dreamerv2": "DreamerV2",
    "gas_dreamerv3": "GASDreamerV3",
    "s2hwm": "S²-HWM",
    "s2hwm_fixed_k": "w/o Event-Gated Updates",
    "s2hwm_no_etm": "w/o ETM",
    "s2hwm_flat": "w/o Hierarchical Policy",
}
SETTING_LABELS = {
    "single": "Single transfer",
    "repeat": "Repeated transfer",
    "perturb": "Repeated transfer with perturbation",
}


def method_label(method: str) -> str:
    return METHOD_LABELS.get(method, method)


def ordered_methods(methods: Iterable[str]) -> list[str]:
    methods = set(methods)
    known = [m for m in METHOD_ORDER if m in methods]
    return known + sorted(methods - set(known))


def mean_std(values: Iterable[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof = 1); std is nan for fewer than two values."""
    x = np.asarray(list(values), dtype=np.float64)
    if x.size == 0:
        return math.nan, math.nan
    std = float(np.std(x, ddof=1)) if x.size > 1 else math.nan
    return float(np.mean(x)), std


def available_steps(run: Run, settings: Iterable[str] = SETTINGS) -> set[int]:
    """Steps at which a run can fill its Table 1 row: a checkpoint (missing evals can be run
    there), or eval results on disk for every requested setting."""
    steps = set(checkpoint_steps(run.path))
    by_setting = eval_steps(run.path)
    evaluated = [set(by_setting.get(s, [])) for s in settings]
    if evaluated:
        steps |= set.intersection(*evaluated)
    return steps


def matched_step(
    runs: list[Run], step: int | None = None, settings: Iterable[str] = SETTINGS
) -> int | None:
    """The checkpoint step Table 1 reports at.

    With `step` given, that step. Otherwise the largest step that every run (every seed of every
    method) has (`available_steps`); when no step is shared by all, the largest step shared by
    the most runs, so the runs that lack it show up as missing instead of the table silently
    mixing steps.
    """
    if step is not None:
        return int(step)
    settings = list(settings)
    counts: dict[int, int] = {}
    for run in runs:
        for s in available_steps(run, settings):
            counts[s] = counts.get(s, 0) + 1
    if not counts:
        return None
    return max(counts, key=lambda s: (counts[s], s))


@dataclass
class Cell:
    """One Table 1 entry: a method in a setting, over seeds."""

    method: str
    setting: str
    step: int | None
    rates: dict[int, float] = field(default_factory=dict)  # seed -> success rate in [0, 1]
    episodes: dict[int, int] = field(default_factory=dict)  # seed -> evaluated episodes
    missing: dict[int, str] = field(default_factory=dict)  # seed -> why it is missing

    @property
    def n(self) -> int:
        return len(self.rates)

    @property
    def expected(self) -> int:
        return len(self.rates) + len(self.missing)

    @property
    def mean(self) -> float:
        return mean_std(self.rates[s] for s in sorted(self.rates))[0]

    @property
    def std(self) -> float:
        return mean_std(self.rates[s] for s in sorted(self.rates))[1]


def success_table(
    runs: list[Run],
    step: int | None,
    settings: Iterable[str] = SETTINGS,
    seeds: Iterable[int] | None = None,
    min_episodes: int = 0,
) -> dict[tuple[str, str], Cell]:
    """{(method, setting): Cell} from the eval JSONs at `step`.

    `seeds` are the seeds every method should have (default: all seeds seen in any run); a seed
    without a run directory, or without an eval result at `step`, is recorded as missing.
    An eval result with fewer than `min_episodes` episodes is used but noted.
    """
    settings = list(settings)
    expected = sorted(set(seeds) if seeds is not None else {r.seed for r in runs})
    by_method: dict[str, dict[int, Run]] = {}
    for run in runs:
        by_method.setdefault(run.method, {})[run.seed] = run
    table: dict[tuple[str, str], Cell] = {}
    for method in ordered_methods(by_method):
        for setting in settings:
            cell = Cell(method, setting, step)
            for seed in sorted(set(expected) | set(by_method[method])):
                run = by_method[method].get(seed)
                if run is None:
                    cell.missing[seed] = "no run directory"
                    continue
                if step is None:
                    cell.missing[seed] = "no checkpoint"
                    continue
                result = read_eval(run.path, setting, step)
                if result is None:
                    has_ckpt = step in checkpoint_steps(run.path)
                    why = "not evaluated" if has_ckpt else "no checkpoint"
                    cell.missing[seed] = f"{why} at step {step}"
                    continue
                cell.rates[seed] = eval_success_rate(result)
                cell.episodes[seed] = eval_episode_count(result)
            table[(method, setting)] = cell
    return table


def format_cell(cell: Cell, percent: bool = True, latex: bool = False) -> str:
    """'98.7 ± 2.3' (percent), with '(n=2 of 3)' when seeds are missing and 'missing' if none."""
    if cell.n == 0:
        return "missing"
    scale = 100.0 if percent else 1.0
    pm = r" \pm " if latex else " ± "
    text = f"{cell.mean * scale:.1f}"
    if cell.n > 1:
        text += f"{pm}{cell.std * scale:.1f}"
    if latex:
        text = f"${text}$"
    if cell.n < cell.expected:
        text += f" (n={cell.n} of {cell.expected})"
    elif cell.n == 1:
        text += " (n=1)"
    return text
