"""Which part of a run's deterministic evaluation fails: the posterior, the manager or the worker.

    python bench/eval_modes.py RUN_DIR [--checkpoint PATH] [--episodes 10] [--seed 1000000]

Deterministic evaluation (`s2hwm eval`, the loop's evals) takes the mode of the manager's
code and of the worker's (or the flat actor's) action, and samples the posterior latent
(`train.eval_posterior: sample`; with `mode` it takes the argmax of each categorical, a
latent training never samples). This runs the same episodes with each of the three at its
mode and sampled, one at a time and together, and prints one JSON line per combination with
the success rate and mean return; torch is seeded once, so a rerun prints the same lines.
A run whose training-mode episodes succeed while its evaluation fails shows here which of
the three the failure comes from.
"""

from __future__ import annotations

import argparse
import itertools
import json

import numpy as np
import torch

from s2hwm import config as config_lib
from s2hwm.training.envs import make_env
from s2hwm.training.eval_run import load_agent


class _Sampled:
    """A distribution whose `mode` is a fresh sample."""

    def __init__(self, dist):
        self.dist = dist

    def __getattr__(self, name):
        return getattr(self.dist, name)

    @property
    def mode(self):
        return self.dist.sample()


def scores(agent, env_cfg: dict, episodes: int, seed: int) -> tuple[float, float]:
    """(success rate, mean return) of `episodes` evaluation episodes."""
    wins, total = 0, 0.0
    for i in range(episodes):
        env = make_env(env_cfg, seed + i, randomize=False)
        obs, info = env.reset(seed=seed + i)
        state, first, done = None, True, False
        while not done:
            with torch.no_grad():
                action, state, _ = agent.policy(obs[None], np.array([first]), state, mode="eval")
            first = False
            obs, reward, term, trunc, info = env.step(action[0])
            total += float(reward)
            done = term or trunc
        wins += bool(info.get("is_success"))
        env.close()
    return wins / episodes, total / episodes


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run_dir")
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=1_000_000)
    args = p.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    cfg, agent, data, _ = load_agent(args.run_dir, args.checkpoint)
    agent.eval()
    env_cfg = config_lib.to_dict(cfg)["env"]
    hierarchy = hasattr(agent, "manager_dist")
    obs_step = agent.wm.obs_step
    parts = ("posterior", "manager", "worker") if hierarchy else ("posterior", "actor")
    originals = {"manager": getattr(agent, "manager_dist", None)}
    originals["worker"] = getattr(agent, "worker_dist", None)
    for flags in itertools.product((False, True), repeat=len(parts)):
        sampled = dict(zip(parts, flags))
        if sampled["posterior"]:
            agent.wm.obs_step = lambda prev, act, emb, first, _sample: obs_step(
                prev, act, emb, first, True
            )
        else:
            agent.wm.obs_step = obs_step
        if hierarchy:
            man, wor = originals["manager"], originals["worker"]
            agent.manager_dist = (lambda f, d=man: _Sampled(d(f))) if sampled["manager"] else man
            agent.worker_dist = (
                (lambda f, g, d=wor: _Sampled(d(f, g))) if sampled["worker"] else wor
            )
        elif sampled["actor"]:
            continue  # the flat actor's sampled mode is training mode; not this question
        rate, mean_return = scores(agent, env_cfg, args.episodes, args.seed)
        row = {"step": int(data["counters"]["env_steps"]), "episodes": args.episodes}
        row.update({k: "sample" if v else "mode" for k, v in sampled.items()})
        row["success_rate"] = rate
        row["mean_return"] = round(mean_return, 3)
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
