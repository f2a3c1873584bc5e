"""Training runners: which loop trains and evaluates a method.

Every world-model method (S2-HWM, its ablations, GASDreamerV3, DreamerV2) runs this package's
loop (`training.loop`, `train.runner: dreamer`). A baseline with a loop of its own registers a
runner under a name, and its method's config sets `train.runner` to that name; the baseline
imports `training`, never the other way round. `s2hwm.baselines` registers PPO
(stable-baselines3) when imported; the CLI, sweeps and reports import it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from s2hwm.config import Config, ConfigError

DREAMER = "dreamer"


@dataclass(frozen=True)
class Runner:
    """train(config, run_dir, progress=...) -> counters dict;
    evaluate(run_dir, setting=..., episodes=..., checkpoint=...) -> summary dict."""

    train: Callable[..., dict[str, Any]]
    evaluate: Callable[..., dict[str, Any]]


_RUNNERS: dict[str, Runner] = {}


def register(name: str, runner: Runner) -> None:
    """Make `train.runner: name` resolve to `runner` (re-registering replaces it)."""
    if name == DREAMER:
        raise ValueError(f"runner name {DREAMER!r} is the built-in world-model loop")
    _RUNNERS[name] = runner


def external_runner(cfg: Config) -> Runner | None:
    """The registered runner of `cfg.train.runner`, or None for the world-model loop."""
    name = cfg.train.runner
    if name == DREAMER:
        return None
    if name not in _RUNNERS:
        known = ", ".join([DREAMER, *sorted(_RUNNERS)])
        raise ConfigError(
            f"config key 'train.runner' = {name!r} is not a registered runner (registered: "
            f"{known}; baselines register theirs when `s2hwm.baselines` is imported)"
        )
    return _RUNNERS[name]


def run_config(run_dir: str | Path) -> Config | None:
    """A run directory's config, or None where it has none."""
    from s2hwm import config as config_lib

    path = Path(run_dir) / "config.yaml"
    return config_lib.load_yaml(path) if path.exists() else None
