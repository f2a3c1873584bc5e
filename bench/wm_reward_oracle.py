"""How many world-model updates it takes to predict PegTransfer's sparse success reward.

    python bench/wm_reward_oracle.py [--method gas_dreamerv3] [--preset cpu] [--obs state]
        [--episodes 100] [--test-episodes 4] [--updates 600] [--every 100] [--seed 0]
        [--set world_model.lr=0.001 ...]
    python bench/wm_reward_oracle.py --run-dir RUN [--checkpoint PATH] --updates 0 [--imagine]

Collects `--episodes` scripted-oracle PegTransfer single-transfer episodes (every one ends in
success, +1 on its last step) and `--test-episodes` held-out ones (other reset seeds), then
trains only the method's world model on uniformly drawn `[batch_size, batch_length]` windows
of the training episodes (the preset's batch shape, optimiser and learning rate). Every
`--every` updates it prints one JSON line: the update, seconds per update, the batch's reward
loss, and for each held-out episode the reward predicted (posterior features, the head's
mean) at the success step and the largest prediction at any other step. A world model that
has learned the reward shows a value near 1 at the success step and near 0 elsewhere.
With `--run-dir`, the world model (and config) of a training run's latest or given
checkpoint is used instead of a fresh one; `--updates 0` then only measures it. `--imagine`
(a flat agent's run) also rolls the run's actor out in its world model for the actor-critic
horizon from every posterior state of the held-out episodes and prints, per phase of the
start state, the mean and largest imagined reward per step and the actor's commonest
imagined actions: where the world model credits the policy with reward it never earned.
"""

from __future__ import annotations

import argparse
import json
import time
from collections import Counter

import numpy as np
import torch

from s2hwm import config as config_lib
from s2hwm.agents.base import adam
from s2hwm.analysis import events_study
from s2hwm.config import make_config, parse_set
from s2hwm.training.envs import make_env
from s2hwm.training.eval_run import load_agent
from s2hwm.world_model.world_model import WorldModel


def reward_at_success(wm: WorldModel, episodes: list[dict]) -> list[tuple[float, float]]:
    """(predicted reward at the success step, max predicted reward elsewhere) per episode."""
    out = []
    with torch.no_grad():
        for ep in episodes:
            batch = {k: torch.as_tensor(ep[k])[None] for k in events_study.KEYS}
            post, _, _, _ = wm.loss(batch)
            pred = wm.heads["reward"](wm.rssm.feat(post)[0]).mean.numpy()
            k = int(np.argmax(ep["reward"]))
            out.append((round(float(pred[k]), 3), round(float(np.delete(pred, k).max()), 3)))
    return out


def imagined_reward_by_phase(agent, episodes: list[dict]) -> dict[str, dict]:
    """Imagined reward per step of the agent's own rollouts, by the phase of the start state."""
    rewards: dict[str, list[float]] = {}
    actions: dict[str, Counter] = {}
    with torch.no_grad():
        for ep in episodes:
            batch = {k: torch.as_tensor(ep[k])[None] for k in events_study.KEYS}
            post, _, _, _ = agent.wm.loss(batch)
            traj = agent.ac.imagine(agent.wm, {k: v[0] for k, v in post.items()})
            r = agent.wm.heads["reward"](traj["feat"][1:]).mean  # [H, N]
            a = traj["action"]
            a = a.argmax(-1) if a.dim() == 3 else a
            for t, phase in enumerate(ep["phase"]):
                rewards.setdefault(phase, []).append(float(r[:, t].mean()))
                actions.setdefault(phase, Counter()).update(a[:, t].tolist())
    return {
        phase: {
            "starts": len(v),
            "mean": round(float(np.mean(v)), 3),
            "max": round(float(np.max(v)), 3),
            "actions": actions[phase].most_common(3),
        }
        for phase, v in rewards.items()
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--method", default="gas_dreamerv3")
    p.add_argument("--preset", default="cpu")
    p.add_argument("--obs", default="state")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--test-episodes", type=int, default=4)
    p.add_argument("--updates", type=int, default=600)
    p.add_argument("--every", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--run-dir", default=None)
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--imagine", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(1)
    if args.run_dir:
        cfg, agent, data, path = load_agent(args.run_dir, args.checkpoint)
        wm = agent.wm
        print(json.dumps({"checkpoint": str(path), "env_steps": data["counters"]["env_steps"]}))
    else:
        overrides = parse_set(args.set)
        overrides.setdefault("env", {}).update(name="peg_transfer", obs=args.obs)
        cfg = make_config(args.method, args.preset, overrides)
    env = make_env(config_lib.to_dict(cfg)["env"], args.seed, randomize=True)
    rng = np.random.default_rng(args.seed)
    episodes = args.episodes if args.updates > 0 else 0
    train = events_study.collect_episodes(env, episodes, 0.0, rng, 10_000 * args.seed)
    test = events_study.collect_episodes(env, args.test_episodes, 0.0, rng, 90_000)
    env.close()
    if not args.run_dir:
        torch.manual_seed(args.seed)
        wm = WorldModel(cfg.world_model, env.observation_space, env.action_space)
    if args.updates == 0:
        print(json.dumps({"update": 0, "test_success_vs_elsewhere": reward_at_success(wm, test)}))
        if args.imagine:
            print(
                json.dumps(
                    {"imagined_reward_by_start_phase": imagined_reward_by_phase(agent, test)}
                )
            )
        return
    data = {k: np.concatenate([e[k] for e in train]) for k in events_study.KEYS}
    steps = len(data["reward"])
    opt = adam(wm.parameters(), cfg.world_model.lr, cfg.world_model.eps)
    B, T = cfg.train.batch_size, cfg.train.batch_length
    print(json.dumps({"train_steps": steps, "lr": cfg.world_model.lr, "batch": [B, T]}))
    start = time.perf_counter()
    for update in range(1, args.updates + 1):
        s = rng.integers(0, steps - T, B)[:, None] + np.arange(T)
        batch = {k: torch.as_tensor(data[k][s]) for k in events_study.KEYS}
        _, _, metrics, loss = wm.loss(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(wm.parameters(), cfg.world_model.grad_clip)
        opt.step()
        if update % args.every == 0:
            row = {
                "update": update,
                "s_per_update": round((time.perf_counter() - start) / update, 3),
                "reward_loss": round(float(metrics["wm/reward_loss"]), 4),
                "test_success_vs_elsewhere": reward_at_success(wm, test),
            }
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
