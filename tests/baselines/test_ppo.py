"""PPO baseline: trains on the toy Corridor, writes a standard run directory, resumes."""

from __future__ import annotations

import json

import numpy as np
import pytest
from gymnasium import spaces

from s2hwm.analysis.rundirs import checkpoint_steps, find_runs, read_eval, read_metrics
from s2hwm.baselines import ppo
from s2hwm.config import ConfigError, make_config, parse_set

CORRIDOR = [
    "env.name=s2hwm/Corridor-v0",
    "env.obs=state",
    "ppo.n_steps=128",
    "train.eval_every=1000",
    "train.checkpoint_every=500",
    "train.eval_episodes=4",
]


def _cfg(steps: int, *extra: str):
    return make_config("ppo", "debug", parse_set([*CORRIDOR, f"train.steps={steps}", *extra]))


def test_ppo_trains_writes_run_directory_and_resumes(tmp_path, capsys):
    run = tmp_path / "ppo-corridor-s0"
    assert ppo.train(_cfg(1000), run)["env_steps"] == 1000
    assert checkpoint_steps(run) == [500, 1000]
    assert (run / "eval" / "step_1000.json").is_file()

    # More budget on the same directory: resumes from step 1000, does not start over.
    assert ppo.train(_cfg(2500), run)["env_steps"] == 2500
    assert "resumed" in capsys.readouterr().err
    assert checkpoint_steps(run) == [1500, 2000, 2500]  # train.keep_checkpoints = 3
    rows = read_metrics(run)
    steps = [r["step"] for r in rows]
    assert steps == sorted(steps) and steps[-1] == 2500
    episodes = [r for r in rows if "episode/success" in r]
    assert len(episodes) > 20 and any("train/value_loss" in r for r in rows)
    (found,) = find_runs(tmp_path)
    assert (found.method, found.seed, found.steps) == ("ppo", 0, 2500)
    # Deterministic eval of the checkpoint: Corridor is learnt within the budget.
    summary = ppo.evaluate(run, setting="single", episodes=3, step=2500)
    assert summary["step"] == 2500 and summary["success_rate"] == 1.0
    assert read_eval(run, "single", 2500)["episodes"] == 3
    with np.load(run / "eval" / "episodes_single_2500.npz") as rec:
        assert rec["lengths"].sum() == len(rec["action"]) and set(rec["action"]) <= {0, 1, 2}
    assert json.loads((run / "eval" / "step_2500.json").read_text())["success_rate"] >= 0.75


def test_resume_with_other_config_is_an_error(tmp_path):
    run = tmp_path / "run"
    ppo.train(_cfg(300, "train.eval_episodes=0"), run)
    with pytest.raises(ConfigError, match="ppo.lr"):
        ppo.train(_cfg(600, "train.eval_episodes=0", "ppo.lr=0.001"), run)


def test_images_get_the_cnn_policy():
    cfg = make_config("ppo", "debug")
    assert cfg.env.obs == "rgb"
    assert ppo._policy_name(cfg, spaces.Box(0, 255, (3, 64, 64), np.uint8)) == "CnnPolicy"
    assert ppo._policy_name(cfg, spaces.Box(-1, 1, (7,), np.float32)) == "MlpPolicy"
