"""The training loop: collect, store, train, log, evaluate, checkpoint, repeat.

`train(cfg, run_dir)` starts a run, or resumes the one in `run_dir` from its newest readable
checkpoint (the stored config must match, except `train.steps`). Episodes that were running
when the checkpoint was written are not restored: every env starts a fresh episode, so the
replay sees is_first there. SIGINT / SIGTERM stop the loop at the end of the current step
with a checkpoint (`TrainingInterrupted`); SIGKILL loses at most the steps since the last one.
"""

from __future__ import annotations

import contextlib
import math
import os
import random
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from s2hwm import config as config_lib
from s2hwm.config import Config, ConfigError
from s2hwm.training import checkpoint as ckpt_lib
from s2hwm.training import methods
from s2hwm.training.checkpoint import Checkpoints
from s2hwm.training.driver import Driver
from s2hwm.training.envs import make_env, make_vector_env, row_spec
from s2hwm.training.evaluate import eval_seed, run_episodes, save_records, write_json
from s2hwm.training.logging import Mean, MetricsLogger
from s2hwm.training.prefill import OraclePolicy, RandomPolicy, oracle_available
from s2hwm.training.replay import Replay, rng_state, set_rng_state
from s2hwm.training.run_dir import RunLock, RunPaths, default_run_dir

AgentFactory = Callable[[Config, Any, Any], Any]
CKPT_FORMAT = 1


class TrainingDiverged(RuntimeError):
    """A training metric became NaN/inf; the run stops, the last good checkpoint stays."""


class TrainingInterrupted(KeyboardInterrupt):
    """SIGINT / SIGTERM: the run stopped after writing a checkpoint at `step`."""

    def __init__(self, step: int, signum: int, path: Path):
        super().__init__(f"interrupted by signal {signum} at step {step}; checkpoint {path}")
        self.step, self.signum, self.path = step, signum, path


@contextlib.contextmanager
def stop_requests():
    """While active, SIGINT and SIGTERM set `flag["signum"]` instead of killing the process, so
    the loop can stop at the end of its current step with a checkpoint. A second signal acts
    as usual (the default handlers are back). Outside the main thread: no handlers."""
    flag: dict[str, int | None] = {"signum": None}
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return
    old = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}

    def handler(signum, frame):
        flag["signum"] = signum
        for sig, h in old.items():
            signal.signal(sig, h)

    for sig in old:
        signal.signal(sig, handler)
    try:
        yield flag
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


def default_agent_factory(cfg: Config, obs_space, act_space):
    from s2hwm.agents import make_agent

    return make_agent(cfg, obs_space, act_space)


def check_resume_config(stored: Config, requested: Config, where: Path) -> None:
    """Raise ConfigError naming every differing key except train.steps."""
    changed = {k: v for k, v in config_lib.diff(stored, requested).items() if k != "train.steps"}
    if changed:
        lines = ", ".join(f"{k} (run: {a!r}, requested: {b!r})" for k, (a, b) in changed.items())
        raise ConfigError(
            f"run directory {where} was trained with a different config: {lines}. "
            "Use another --run-dir, or repeat the original settings (only train.steps may change)."
        )


def _write_config(cfg: Config, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    config_lib.save_yaml(cfg, tmp)
    os.replace(tmp, path)


def _crossed(before: int, after: int, every: int) -> bool:
    return every > 0 and before // every != after // every


def _to_torch(batch: dict[str, np.ndarray], device: str) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(v).to(device, non_blocking=True) for k, v in batch.items()}


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 - for code that still uses the global RNG
    torch.manual_seed(seed)


def _reset_seeds(seed: int, env_steps: int, num_envs: int) -> list[int]:
    """Distinct, reproducible env seeds for the fresh episodes of a start or resume."""
    if env_steps == 0:
        return [seed + i for i in range(num_envs)]
    state = np.random.SeedSequence([seed, env_steps]).generate_state(num_envs)
    return [int(s) for s in state]


class Trainer:
    def __init__(
        self,
        cfg: Config,
        run_dir: str | Path | None = None,
        agent_factory: AgentFactory | None = None,
        progress: bool = True,
    ):
        self.cfg = cfg
        self.paths = RunPaths(Path(run_dir) if run_dir is not None else default_run_dir(cfg))
        self.agent_factory = agent_factory or default_agent_factory
        self.progress = progress
        t = cfg.train
        self.ckpts = Checkpoints(self.paths.checkpoints, keep=t.keep_checkpoints)
        self.counters = {"env_steps": 0, "updates": 0, "episodes": 0, "train_acc": 0.0}
        self.recent_success: deque[float] = deque(maxlen=20)
        self.last_eval_step = -1
        self.last_ckpt_step = -1
        self.logger: MetricsLogger | None = None
        self.envs = None
        self.lock = RunLock(self.paths.root)

    # ---- setup / resume -------------------------------------------------------------------
    def _load_or_init(self) -> None:
        cfg, paths = self.cfg, self.paths
        paths.root.mkdir(parents=True, exist_ok=True)
        if paths.config.exists():
            check_resume_config(config_lib.load_yaml(paths.config), cfg, paths.root)
        loaded = self.ckpts.load_latest()
        if loaded is not None:
            data, path = loaded
            check_resume_config(config_lib.from_dict(data["config"]), cfg, path)
        _write_config(cfg, paths.config)
        _seed_everything(cfg.seed)
        if cfg.train.threads > 0:
            torch.set_num_threads(cfg.train.threads)

        env_cfg = config_lib.to_dict(cfg)["env"]
        self.envs = make_vector_env(env_cfg, cfg.seed, cfg.env.num_envs, cfg.env.parallel)
        self.obs_space = self.envs.single_observation_space
        self.act_space = self.envs.single_action_space
        self.agent = self.agent_factory(cfg, self.obs_space, self.act_space)
        self.replay = Replay(
            row_spec(self.obs_space, self.act_space),
            cfg.env.num_envs,
            cfg.train.replay_capacity,
            seed=cfg.seed + 1,
            directory=paths.replay,
            chunk=cfg.train.replay_chunk,
        )
        self.action_rng = np.random.default_rng([cfg.seed, 2])
        self.random_policy = RandomPolicy(self.act_space, cfg.env.num_envs, self.action_rng)
        # Vector steps whose actions came from the oracle (`_policy` switches on env steps).
        E, t = cfg.env.num_envs, cfg.train
        self.oracle_steps = (
            -(-t.prefill_random // E),
            -(-(t.prefill_random + t.prefill_oracle) // E),
        )
        self.oracle_policy = None
        if oracle_available(self.envs):
            eps = cfg.train.prefill_oracle_eps
            self.oracle_policy = OraclePolicy(self.envs, eps, self.random_policy)
        if self.oracle_policy is None and cfg.train.prefill_oracle > 0:
            print(
                f"warning: env {cfg.env.name!r} has no oracle_action(); its "
                f"{cfg.train.prefill_oracle} oracle prefill steps use random actions",
                file=sys.stderr,
            )

        if loaded is None:
            self.replay.drop_after(0)  # files of a start that died before its first checkpoint
            self.logger = MetricsLogger(paths.root)
        else:
            data, path = loaded
            self.agent.load_state(data["agent"])
            self.replay.load(data["replay"])
            self.counters = {**self.counters, **data["counters"]}
            ckpt_lib.set_global_rng_states(data["rng"])
            set_rng_state(self.action_rng, data["action_rng"])
            self.last_eval_step = int(data.get("last_eval_step", -1))
            self.last_ckpt_step = self.counters["env_steps"]
            self.logger = MetricsLogger(paths.root, resume_step=self.counters["env_steps"])
            print(
                f"resumed {paths.root} from {path.name} at step {self.last_ckpt_step}",
                file=sys.stderr,
            )
        self.driver = Driver(self.envs, self.replay)
        self.driver.reset(_reset_seeds(cfg.seed, self.counters["env_steps"], cfg.env.num_envs))
        self.agent_state = None

    # ---- acting ---------------------------------------------------------------------------
    def _policy(self, step: int):
        t = self.cfg.train
        if step < t.prefill_random:
            return self.random_policy
        if step < t.prefill_random + t.prefill_oracle:
            return self.oracle_policy or self.random_policy
        if self.agent_state is None:
            self.agent_state = self.agent.initial_state(self.cfg.env.num_envs)
            self._first_agent_step = True
        return self._agent_policy

    def _agent_policy(self, obs: np.ndarray, is_first: np.ndarray) -> np.ndarray:
        if self._first_agent_step:  # the agent's state starts here, so treat it as a start
            is_first = np.ones_like(is_first)
            self._first_agent_step = False
        with torch.no_grad():
            action, self.agent_state, _ = self.agent.policy(
                obs, is_first, self.agent_state, mode="train"
            )
        return np.asarray(action)

    # ---- training -------------------------------------------------------------------------
    def _train_updates(self, num_new: int, means: Mean) -> None:
        t = self.cfg.train
        if self.counters["env_steps"] - num_new < t.prefill_random + t.prefill_oracle:
            return  # prefill steps add data but no updates
        if self.replay.steps_per_stream < t.batch_length:
            return
        self.counters["train_acc"] += num_new * t.train_ratio / (t.batch_size * t.batch_length)
        while self.counters["train_acc"] >= 1.0:
            batch = _to_torch(self._sample(), t.device)
            try:
                metrics = self.agent.train_step(batch)
            except FloatingPointError as err:  # the agent's own non-finite check
                self._diverged(str(err))
            for key, value in metrics.items():
                if not math.isfinite(float(value)):
                    self._diverged(f"training metric {key} = {value}")
            self.counters["updates"] += 1
            self.counters["train_acc"] -= 1.0
            means.add(metrics)

    def _sample(self) -> dict[str, np.ndarray]:
        """One batch `[B, T, ...]`: `train.oracle_fraction` of its sequences from the oracle
        prefill steps while replay still holds a window of them, the rest uniform. With an
        oracle prefill, key "demo" [B, T] marks the rows the oracle acted on."""
        t, r = self.cfg.train, self.replay
        if self.oracle_policy is None or t.prefill_oracle == 0:
            return r.sample(t.batch_size, t.batch_length)
        n = round(t.oracle_fraction * t.batch_size)
        n = n if r.holds(t.batch_length, self.oracle_steps) else 0
        parts = [r.sample(n, t.batch_length, self.oracle_steps, steps=True)] if n else []
        if n < t.batch_size:
            parts.append(r.sample(t.batch_size - n, t.batch_length, steps=True))
        batch = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        lo, hi = self.oracle_steps
        step = batch.pop("step")
        batch["demo"] = (step >= lo) & (step < hi)
        return batch

    def _diverged(self, what: str) -> None:
        last = self.ckpts.latest_path()
        raise TrainingDiverged(
            f"{what} at env step {self.counters['env_steps']} (update "
            f"{self.counters['updates'] + 1}); stopped. Last good checkpoint: {last or 'none'}"
        )

    def _evaluate(self, step: int) -> dict[str, Any]:
        cfg = self.cfg
        env_cfg = config_lib.to_dict(cfg)["env"]

        def make(i: int):
            return make_env(env_cfg, eval_seed(cfg.seed) + i, randomize=False)

        summary, records = run_episodes(
            self.agent, make, cfg.train.eval_episodes, eval_seed(cfg.seed)
        )
        summary = {"step": step, "setting": cfg.env.setting, **summary}
        write_json(self.paths.eval / f"step_{step}.json", summary)
        save_records(self.paths.eval / f"episodes_step_{step}.npz", summary, records)
        self.logger.write(
            step,
            {
                "eval/success_rate": summary["success_rate"],
                "eval/return": summary["mean_return"],
                "eval/length": summary["mean_length"],
            },
        )
        self.last_eval_step = step
        return summary

    def _checkpoint(self, step: int) -> Path:
        self.logger.flush()
        data = {
            "format": CKPT_FORMAT,
            "step": step,
            "agent": self.agent.save_state(),
            "counters": dict(self.counters),
            "replay": self.replay.save(),
            "rng": ckpt_lib.global_rng_states(),
            "action_rng": rng_state(self.action_rng),
            "last_eval_step": self.last_eval_step,
            "config": config_lib.to_dict(self.cfg),
        }
        t = self.cfg.train
        protect = set()
        if t.keep_eval_checkpoints and t.eval_every > 0:
            protect = {s for s in self.ckpts.steps() if s % t.eval_every == 0}
        path = self.ckpts.save(data, step, protect)
        # Replay files only need to cover the newest checkpoints (the resume fallbacks), not
        # the protected eval-step ones, which are kept for analyses.
        oldest = self.ckpts.steps()[-self.ckpts.keep :][0]
        self.replay.prune(oldest // self.cfg.env.num_envs)
        self.last_ckpt_step = step
        return path

    # ---- main loop ------------------------------------------------------------------------
    def _log(self, step: int, means: Mean, bar: tqdm) -> None:
        now, c = time.perf_counter(), self.counters
        last_time, last_step, last_updates = self._last_log
        dt = max(now - last_time, 1e-9)
        rates = {
            "fps": (step - last_step) / dt,
            "updates_per_s": (c["updates"] - last_updates) / dt,
        }
        self._last_log = (now, step, c["updates"])
        train_metrics = {f"train/{k}": v for k, v in means.result().items()}
        extra = {"replay/size": len(self.replay), "train/updates": c["updates"]}
        self.logger.write(step, {**train_metrics, **rates, **extra, "episodes": c["episodes"]})
        succ = np.mean(self.recent_success) if self.recent_success else float("nan")
        bar.set_postfix(
            fps=f"{rates['fps']:.0f}",
            upd_s=f"{rates['updates_per_s']:.2f}",
            success=f"{succ:.2f}",
            refresh=False,
        )

    def _record_episodes(self, step: int, episodes: list) -> None:
        for ep in episodes:
            self.counters["episodes"] += 1
            item = {"episode/return": ep.ret, "episode/length": ep.length}
            if ep.success is not None:
                item["episode/success"] = ep.success
                t = self.cfg.train
                if step - ep.length >= t.prefill_random + t.prefill_oracle:  # agent episodes
                    self.recent_success.append(ep.success)  # (the progress bar's "success")
            self.logger.write(step, item)

    def run(self) -> dict[str, Any]:
        self.lock.acquire()  # before reading or writing anything in the run directory
        try:
            self._load_or_init()
            self._loop()
        finally:
            if getattr(self, "logger", None) is not None:
                self.logger.close()
            if getattr(self, "envs", None) is not None:
                self.envs.close()
            self.lock.release()
        return {"run_dir": str(self.paths.root), **self.counters}

    def _bar(self, step: int, prefill_end: int) -> tqdm:
        """The progress bar from env step `step`: "prefill" up to `prefill_end`, then "train"."""
        return tqdm(
            total=self.cfg.train.steps,
            initial=step,
            desc="prefill" if step < prefill_end else "train",
            unit="step",
            dynamic_ncols=True,
            mininterval=1.0,
            smoothing=0.05,  # the rate (and ETA) of recent steps
            disable=not self.progress,
            file=sys.stderr,
        )

    def _loop(self) -> None:
        cfg, t, c = self.cfg, self.cfg.train, self.counters
        num_envs = cfg.env.num_envs
        evaluate = t.eval_episodes > 0
        means = Mean()
        self._last_log = (time.perf_counter(), c["env_steps"], c["updates"])
        prefill_end = t.prefill_random + t.prefill_oracle
        bar = self._bar(c["env_steps"], prefill_end)
        with contextlib.ExitStack() as stack, stop_requests() as stop:
            stack.callback(lambda: bar.close())
            while c["env_steps"] < t.steps:
                before = c["env_steps"]
                episodes = self.driver.step(self._policy(before))
                c["env_steps"] = step = before + num_envs
                self._record_episodes(step, episodes)
                self._train_updates(num_envs, means)
                bar.update(num_envs)
                if before < prefill_end <= step < t.steps:
                    bar.close()  # a new bar, so that its rate and ETA are the training phase's
                    bar = self._bar(step, prefill_end)
                # Same step: log, then evaluate, then checkpoint (docs/run_directory.md).
                if _crossed(before, step, t.log_every):
                    self._log(step, means, bar)
                eval_now = evaluate and _crossed(before, step, t.eval_every)
                if eval_now:
                    self._evaluate(step)
                if (eval_now and t.keep_eval_checkpoints) or _crossed(
                    before, step, t.checkpoint_every
                ):
                    self._checkpoint(step)
                if stop["signum"] is not None:
                    if self.last_ckpt_step != step:
                        self._checkpoint(step)
                    path = self.ckpts.path(step)
                    raise TrainingInterrupted(step, stop["signum"], path)
        step = c["env_steps"]
        if evaluate and self.last_eval_step != step:
            self._evaluate(step)
        if self.last_ckpt_step != step:
            self._checkpoint(step)


def train(
    config: Config,
    run_dir: str | Path | None = None,
    *,
    agent_factory: AgentFactory | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Train (or resume) a run; returns the final counters and the run directory."""
    runner = methods.external_runner(config)
    if runner is not None:  # a baseline with its own loop (training.methods)
        return runner.train(config, run_dir, progress=progress)
    return Trainer(config, run_dir, agent_factory, progress).run()


def load_run_config(run_dir: str | Path) -> Config:
    path = RunPaths(Path(run_dir)).config
    if not path.exists():
        raise FileNotFoundError(f"{run_dir} is not a run directory (no config.yaml)")
    return config_lib.load_yaml(path)


__all__ = ["TrainingDiverged", "Trainer", "train", "check_resume_config", "load_run_config"]
