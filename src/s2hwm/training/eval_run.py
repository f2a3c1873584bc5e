"""Evaluating a saved run (`s2hwm eval`, `s2hwm.evaluate`): load a checkpoint, run the
deterministic policy on a chosen setting, write `RUN_DIR/eval/<setting>_<step>.json`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from s2hwm import config as config_lib
from s2hwm.training import methods
from s2hwm.training.checkpoint import CheckpointError, Checkpoints, load_checkpoint
from s2hwm.training.envs import make_env
from s2hwm.training.evaluate import eval_seed, run_episodes, save_records, write_json
from s2hwm.training.loop import AgentFactory, default_agent_factory
from s2hwm.training.run_dir import RunPaths

SETTINGS = ("single", "repeat", "perturb")


def load_agent(
    run_dir: str | Path,
    checkpoint: str | Path | None = None,
    device: str | None = None,
    agent_factory: AgentFactory | None = None,
) -> tuple[config_lib.Config, Any, dict[str, Any], Path]:
    """(config, agent with loaded weights, checkpoint data, checkpoint path) of a run's latest
    (or the given) checkpoint."""
    paths = RunPaths(Path(run_dir))
    if checkpoint is not None:
        path = Path(checkpoint)
        data = load_checkpoint(path)
    else:
        found = Checkpoints(paths.checkpoints).load_latest()
        if found is None:
            raise CheckpointError(f"no checkpoint in {paths.checkpoints}")
        data, path = found
    cfg = config_lib.from_dict(data["config"])
    if device is not None:
        cfg.train.device = device
    probe = make_env(config_lib.to_dict(cfg)["env"], 0, randomize=False)
    agent = (agent_factory or default_agent_factory)(
        cfg, probe.observation_space, probe.action_space
    )
    probe.close()
    agent.load_state(data["agent"])
    return cfg, agent, data, path


def evaluate(
    run_dir: str | Path,
    setting: str | None = None,
    episodes: int = 50,
    seed: int | None = None,
    checkpoint: str | Path | None = None,
    device: str | None = None,
    agent_factory: AgentFactory | None = None,
) -> dict[str, Any]:
    """Deterministic evaluation of a run's latest (or the given) checkpoint.

    Returns the summary (success_rate, returns, lengths, mean_return, mean_length, ...),
    which is also written to RUN_DIR/eval/<setting>_<step>.json with per-step episode
    records beside it (episodes_<setting>_<step>.npz).
    """
    paths = RunPaths(Path(run_dir))
    run_cfg = methods.run_config(run_dir)
    runner = methods.external_runner(run_cfg) if run_cfg is not None else None
    if runner is not None:  # a baseline with its own checkpoints and evaluator
        return runner.evaluate(run_dir, setting=setting, episodes=episodes, checkpoint=checkpoint)
    if setting is not None and setting not in SETTINGS:
        raise ValueError(f"setting {setting!r} is not one of {', '.join(SETTINGS)}")
    cfg, agent, data, path = load_agent(run_dir, checkpoint, device, agent_factory)
    setting = setting or cfg.env.setting
    env_cfg = config_lib.to_dict(cfg)["env"]
    seed = eval_seed(cfg.seed) if seed is None else seed

    def make(i: int):
        return make_env(env_cfg, seed + i, randomize=False, setting=setting)

    summary, records = run_episodes(agent, make, episodes, seed)
    step = int(data["counters"]["env_steps"])
    summary = {"step": step, "setting": setting, "checkpoint": str(path), **summary}
    write_json(paths.eval / f"{setting}_{step}.json", summary)
    save_records(paths.eval / f"episodes_{setting}_{step}.npz", summary, records)
    return summary
