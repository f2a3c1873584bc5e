"""PPO baseline (paper, Experiments: "PPO ... do[es] not use DSA"): stable-baselines3 PPO on the
`rgb` observation, the same 9 discrete actions, the same env-step budget (`train.steps`) and the
same deterministic evaluation as the world-model agents.

A PPO run directory has the files of every other run (docs/run_directory.md), so `s2hwm report`
and `s2hwm sweep` treat it alike: `config.yaml`, `metrics.jsonl` (+ `tb/`), `eval/step_<N>.json`
and `eval/episodes_step_<N>.npz` from periodic evaluation, `eval/<setting>_<N>.json` from
`evaluate`, and `checkpoints/ckpt_<N>.zip` (sb3's own format, written atomically; the newest
`train.keep_checkpoints` are kept). Calling `train` again on the directory resumes from the
newest checkpoint; the partial rollout in flight at that moment is collected anew, and RNG
streams are reseeded (sb3 checkpoints hold no RNG state), so a resumed run is a valid but not
bit-identical continuation.

Budget: `train.steps` counts environment transitions (sb3's `num_timesteps`); the replay-based
runs count replay rows, one more per episode (its reset row), i.e. under 1% on PegTransfer.

PPO keeps its own training loop (sb3's): this module uses the env factory, evaluation and
logging of `s2hwm.training` and registers itself as the runner `ppo` (`training.methods`).
"""

from __future__ import annotations

import io
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure as sb3_logger
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.vec_env import DummyVecEnv

from s2hwm import config as config_lib
from s2hwm.config import Config
from s2hwm.training import methods

_CKPT = re.compile(r"^ckpt_(\d+)\.zip$")


def _env_cfg(cfg: Config) -> dict[str, Any]:
    return config_lib.to_dict(cfg)["env"]


def make_vec_env(cfg: Config) -> DummyVecEnv:
    """`env.num_envs` training envs (seeds seed, seed+1, ...), as the Dreamer runs use."""
    from s2hwm.training.envs import make_env

    env_cfg = _env_cfg(cfg)
    fns = [lambda i=i: make_env(env_cfg, cfg.seed + i) for i in range(cfg.env.num_envs)]
    return DummyVecEnv(fns)


def _policy_name(cfg: Config, obs_space) -> str:
    if cfg.ppo.policy != "auto":
        return cfg.ppo.policy
    return "CnnPolicy" if is_image_space(obs_space, check_channels=False) else "MlpPolicy"


def _n_steps(cfg: Config) -> int:
    # A rollout longer than the whole budget would only be cut off by the budget stop.
    return max(2, min(cfg.ppo.n_steps, cfg.train.steps // cfg.env.num_envs))


def build_model(cfg: Config, env: DummyVecEnv) -> PPO:
    p = cfg.ppo
    n_steps = _n_steps(cfg)
    return PPO(
        _policy_name(cfg, env.observation_space),
        env,
        learning_rate=p.lr,
        n_steps=n_steps,
        batch_size=min(p.batch_size, n_steps * cfg.env.num_envs),
        n_epochs=p.n_epochs,
        gamma=p.gamma,
        gae_lambda=p.gae_lambda,
        clip_range=p.clip_range,
        ent_coef=p.ent_coef,
        vf_coef=p.vf_coef,
        max_grad_norm=p.max_grad_norm,
        seed=cfg.seed,
        device=cfg.train.device,
        verbose=0,
    )


# ---- checkpoints -----------------------------------------------------------------------------
def checkpoint_steps(run_dir: str | Path) -> list[int]:
    folder = Path(run_dir) / "checkpoints"
    if not folder.is_dir():
        return []
    return sorted(int(m.group(1)) for p in folder.iterdir() if (m := _CKPT.match(p.name)))


def checkpoint_file(run_dir: str | Path, step: int) -> Path:
    return Path(run_dir) / "checkpoints" / f"ckpt_{step:010d}.zip"


def save_checkpoint(model: PPO, run_dir: Path, keep: int, protect: set[int]) -> Path:
    from s2hwm.training.checkpoint import atomic_write_bytes

    step = int(model.num_timesteps)
    path = checkpoint_file(run_dir, step)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    model.save(buf)
    atomic_write_bytes(path, buf.getvalue())
    for old in checkpoint_steps(run_dir)[: -max(1, keep)]:
        if old not in protect:
            checkpoint_file(run_dir, old).unlink(missing_ok=True)
    return path


# ---- deterministic evaluation ----------------------------------------------------------------
class _PolicyAdapter:
    """The agent interface of `s2hwm.training.evaluate.run_episodes` around an sb3 model."""

    def __init__(self, model: PPO):
        self.model = model

    def initial_state(self, batch_size: int):
        return None

    def policy(self, obs, is_first, state, mode: str = "eval"):
        action, _ = self.model.predict(obs, deterministic=mode == "eval")
        return np.asarray(action), state, {}


def run_evaluation(
    model: PPO, cfg: Config, episodes: int, setting: str | None = None
) -> tuple[dict[str, Any], dict[str, list]]:
    """Mode actions on fresh, non-randomised envs seeded like the world-model agents' eval."""
    from s2hwm.training.envs import make_env
    from s2hwm.training.evaluate import eval_seed, run_episodes

    env_cfg, seed = _env_cfg(cfg), eval_seed(cfg.seed)

    def make(i: int):
        return make_env(env_cfg, seed + i, randomize=False, setting=setting)

    return run_episodes(_PolicyAdapter(model), make, episodes, seed)


def evaluate(
    run_dir: str | Path,
    setting: str | None = None,
    episodes: int = 50,
    step: int | None = None,
    checkpoint: str | Path | None = None,
) -> dict[str, Any]:
    """Deterministic evaluation of a checkpoint (the newest, `step`'s, or a file); writes
    `eval/<setting>_<step>.json` and `eval/episodes_<setting>_<step>.npz` like `s2hwm eval`."""
    from s2hwm.training.evaluate import save_records, write_json

    run_dir = Path(run_dir)
    cfg = config_lib.load_yaml(run_dir / "config.yaml")
    if checkpoint is None:
        steps = checkpoint_steps(run_dir)
        if not steps:
            raise FileNotFoundError(f"no PPO checkpoint in {run_dir / 'checkpoints'}")
        if step is not None and step not in steps:
            raise FileNotFoundError(f"no PPO checkpoint at step {step} in {run_dir}")
        checkpoint = checkpoint_file(run_dir, steps[-1] if step is None else step)
    model = PPO.load(checkpoint, device=cfg.train.device)
    setting = setting or cfg.env.setting
    summary, records = run_evaluation(model, cfg, episodes, setting)
    step = int(model.num_timesteps)
    summary = {"step": step, "setting": setting, "checkpoint": str(checkpoint), **summary}
    write_json(run_dir / "eval" / f"{setting}_{step}.json", summary)
    save_records(run_dir / "eval" / f"episodes_{setting}_{step}.npz", summary, records)
    return summary


# ---- training --------------------------------------------------------------------------------
def _crossed(before: int, after: int, every: int) -> bool:
    return every > 0 and after // every > before // every


class _RunCallback(BaseCallback):
    """Logs episodes and sb3's training losses, evaluates and checkpoints on the run's
    schedule, and stops exactly at the step budget."""

    def __init__(self, cfg: Config, run_dir: Path, logger):
        super().__init__()
        self.cfg, self.run_dir, self.metrics = cfg, run_dir, logger
        n = cfg.env.num_envs
        self.ep_return, self.ep_length = np.zeros(n), np.zeros(n, int)
        self.last_eval = self.last_ckpt = -1
        self.prev = 0

    def _on_training_start(self) -> None:
        self.prev = int(self.model.num_timesteps)

    def _on_rollout_start(self) -> None:
        # sb3 leaves the last update's train/* values in its logger until the next dump.
        values = {
            k: v for k, v in self.model.logger.name_to_value.items() if k.startswith("train/")
        }
        if values:
            self.metrics.write(int(self.model.num_timesteps), values)

    def _on_step(self) -> bool:
        t, step = self.cfg.train, int(self.model.num_timesteps)
        rewards, dones, infos = self.locals["rewards"], self.locals["dones"], self.locals["infos"]
        self.ep_return += rewards
        self.ep_length += 1
        for i in np.flatnonzero(dones):
            item = {
                "episode/return": float(self.ep_return[i]),
                "episode/length": int(self.ep_length[i]),
            }
            if "is_success" in infos[i]:
                item["episode/success"] = float(bool(infos[i]["is_success"]))
            self.metrics.write(step, item)
            self.ep_return[i], self.ep_length[i] = 0.0, 0
        if _crossed(self.prev, step, t.eval_every) and t.eval_episodes > 0:
            self.evaluate(step)
        keep_eval = t.keep_eval_checkpoints and _crossed(self.prev, step, t.eval_every)
        if keep_eval or _crossed(self.prev, step, t.checkpoint_every):
            self.checkpoint()
        self.prev = step
        return step < t.steps

    def evaluate(self, step: int) -> None:
        from s2hwm.training.evaluate import save_records, write_json

        summary, records = run_evaluation(self.model, self.cfg, self.cfg.train.eval_episodes)
        summary = {"step": step, "setting": self.cfg.env.setting, **summary}
        write_json(self.run_dir / "eval" / f"step_{step}.json", summary)
        save_records(self.run_dir / "eval" / f"episodes_step_{step}.npz", summary, records)
        self.metrics.write(
            step,
            {
                "eval/success_rate": summary["success_rate"],
                "eval/return": summary["mean_return"],
                "eval/length": summary["mean_length"],
            },
        )
        self.last_eval = step

    def checkpoint(self) -> None:
        t = self.cfg.train
        self.metrics.flush()
        protect = set()
        if t.keep_eval_checkpoints and t.eval_every > 0:
            protect = {s for s in checkpoint_steps(self.run_dir) if s % t.eval_every == 0}
        save_checkpoint(self.model, self.run_dir, t.keep_checkpoints, protect)
        self.last_ckpt = int(self.model.num_timesteps)


def train(config: Config, run_dir: str | Path | None = None, progress: bool = True) -> dict:
    """Train PPO for `train.steps` env steps in `run_dir`, or resume the run there."""
    from s2hwm.training.logging import MetricsLogger
    from s2hwm.training.loop import check_resume_config
    from s2hwm.training.run_dir import default_run_dir

    cfg = config
    if cfg.method != "ppo":
        raise ValueError(f"s2hwm.baselines.ppo.train needs method 'ppo', got {cfg.method!r}")
    run_dir = Path(run_dir) if run_dir is not None else default_run_dir(cfg)
    run_dir.mkdir(parents=True, exist_ok=True)
    if (run_dir / "config.yaml").exists():
        check_resume_config(config_lib.load_yaml(run_dir / "config.yaml"), cfg, run_dir)
    config_lib.save_yaml(cfg, run_dir / "config.yaml")
    if cfg.train.threads > 0:
        torch.set_num_threads(cfg.train.threads)

    env = make_vec_env(cfg)
    steps = checkpoint_steps(run_dir)
    if steps:
        model = PPO.load(checkpoint_file(run_dir, steps[-1]), env=env, device=cfg.train.device)
        logger = MetricsLogger(run_dir, resume_step=int(model.num_timesteps))
        if progress:
            print(f"resumed {run_dir} at step {model.num_timesteps}", file=sys.stderr)
    else:
        model = build_model(cfg, env)
        logger = MetricsLogger(run_dir)
    model.set_logger(sb3_logger(None, []))  # metrics go to metrics.jsonl, not stdout
    callback = _RunCallback(cfg, run_dir, logger)
    try:
        remaining = cfg.train.steps - int(model.num_timesteps)
        if remaining > 0:
            model.learn(remaining, callback=callback, reset_num_timesteps=False, progress_bar=False)
        step = int(model.num_timesteps)
        callback.init_callback(model)
        if cfg.train.eval_episodes > 0 and callback.last_eval != step and remaining > 0:
            callback.evaluate(step)
        if step not in checkpoint_steps(run_dir):
            callback.checkpoint()
    finally:
        logger.close()
        env.close()
    return {"run_dir": str(run_dir), "env_steps": int(model.num_timesteps)}


methods.register("ppo", methods.Runner(train=train, evaluate=evaluate))
