"""Whether a run's critic tells PegTransfer's states apart.

    python bench/critic_values.py RUN_DIR [--checkpoint PATH] [--episodes 3] [--seed 0]
        [--first-actions]

Loads the run's latest (or given) checkpoint, collects `--episodes` scripted-oracle episodes
(reset seeds 90000 + i, as bench/wm_reward_oracle.py's held-out ones) and as many of the
run's own policy in training mode (sampled actions; reset seeds 5000 + i), runs the world
model's posterior over each, and prints one JSON line per source: the critic's value over
its states (mean, min, max; for S2-HWM the manager's extrinsic critic), its correlation with
the tip height and with the block-tip distance, and the mean value per phase. A critic that
has learned something about the task values release-stable states above approach-source
ones; one that has learned only the mean return gives every state the same number.
`--first-actions` (a flat run with discrete actions) also imagines from every state of the
run's own episodes once per action, that action first and the actor's after it, and prints
the mean lambda-return (the actor's own objective) per first action and how often the best
one is the axis move toward the block on its largest axis: the signal REINFORCE gets.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from s2hwm import config as config_lib
from s2hwm.agents.returns import lambda_returns
from s2hwm.analysis import events_study
from s2hwm.training.envs import make_env
from s2hwm.training.eval_run import load_agent

TIP_Z, BLOCK_MINUS_TIP = 2, slice(13, 16)  # envs/observations.state_vector


def own_episode(agent, env, seed: int) -> dict:
    """One episode of the agent's training-mode policy, as events_study's episode dicts."""
    obs, info = env.reset(seed=seed)
    rows = {"obs": [], "action": [], "phase": []}
    state, first = None, np.ones(1, bool)
    for _ in range(events_study.MAX_EPISODE_STEPS):
        action, state, _ = agent.policy(obs[None], first, state, mode="train")
        first[:] = False
        a = np.asarray(action)[0]
        rows["obs"].append(obs)
        rows["action"].append(a)
        rows["phase"].append(str(info.get("phase", "")))
        obs, _, term, trunc, info = env.step(a)
        if term or trunc:
            break
    T = len(rows["obs"])
    is_first = np.zeros(T, bool)
    is_first[0] = True
    return {
        "obs": np.stack(rows["obs"]),
        "action": np.stack(rows["action"]),
        "reward": np.zeros(T, np.float32),
        "is_first": is_first,
        "is_terminal": np.zeros(T, bool),
        "phase": np.array(rows["phase"]),
    }


def critic_values(agent, episode: dict) -> np.ndarray:
    """The critic's value of every posterior state of one episode. -> [T]"""
    batch = {k: torch.as_tensor(episode[k])[None] for k in events_study.KEYS}
    with torch.no_grad():
        post, _, _, _ = agent.wm.loss(batch)
        feat = agent.wm.feat({k: v for k, v in post.items() if k != "logits"})[0]
        if hasattr(agent, "ac"):
            return agent.ac.critic(feat).mean.float().numpy()
        return agent.manager_critic.value(feat).float().numpy()


def summary(agent, episodes: list[dict]) -> dict:
    values = np.concatenate([critic_values(agent, ep) for ep in episodes])
    obs = np.concatenate([ep["obs"] for ep in episodes])
    phase = np.concatenate([np.asarray(ep["phase"]) for ep in episodes])
    dist = np.linalg.norm(obs[:, BLOCK_MINUS_TIP], axis=1)

    def corr(x: np.ndarray) -> float | None:
        if values.std() == 0 or x.std() == 0:
            return None
        return round(float(np.corrcoef(values, x)[0, 1]), 2)

    return {
        "states": len(values),
        "value": [round(float(f(values)), 4) for f in (np.mean, np.min, np.max)],
        "corr_tip_z": corr(obs[:, TIP_Z]),
        "corr_block_tip_distance": corr(dist),
        "by_phase": {
            p: round(float(values[phase == p].mean()), 4) for p in dict.fromkeys(phase.tolist())
        },
    }


def first_action_returns(agent, cfg, episodes: list[dict]) -> dict:
    """Imagined lambda-return from each own state with the first action forced, per action."""
    ac, n = agent.ac, agent.action_size
    returns, toward = [], []
    for ep in episodes:
        batch = {k: torch.as_tensor(ep[k])[None] for k in events_study.KEYS}
        with torch.no_grad():
            post, _, _, _ = agent.wm.loss(batch)
            start = {k: v[0] for k, v in post.items() if k != "logits"}
            per_action = []
            for first in range(n):

                def policy(feat, t, state, first=first):
                    if t == 0:
                        return torch.nn.functional.one_hot(
                            torch.full(feat.shape[:1], first), n
                        ).float()
                    return ac.actor.act(feat)

                traj = agent.wm.imagine(start, policy, cfg.actor_critic.horizon)
                feat = traj["feat"]
                reward = agent.wm.heads["reward"](feat[1:]).mean
                cont = agent.wm.heads["cont"](feat[1:]).mean
                ret = lambda_returns(
                    reward, cont, ac.critic(feat).mean, cfg.actor_critic.gamma, cfg.actor_critic.lam
                )
                per_action.append(ret[0].float().numpy())
        returns.append(np.stack(per_action, -1))  # [T, A]
        rel = ep["obs"][:, BLOCK_MINUS_TIP]
        axis = np.abs(rel).argmax(1)
        toward.append(2 * axis + (rel[np.arange(len(rel)), axis] > 0))  # envs/actions.py
    R, want = np.concatenate(returns), np.concatenate(toward)
    return {
        "states": len(R),
        "mean_return_per_first_action": [round(float(x), 4) for x in R.mean(0)],
        "best_is_toward_block": round(float((R.argmax(1) == want).mean()), 3),
        "chance": round(1 / n, 3),
        "best_counts": np.bincount(R.argmax(1), minlength=n).tolist(),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run_dir")
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--first-actions", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(1)
    cfg, agent, data, path = load_agent(args.run_dir, args.checkpoint)
    print(json.dumps({"checkpoint": str(path), "env_steps": data["counters"]["env_steps"]}))
    env = make_env(config_lib.to_dict(cfg)["env"], args.seed, randomize=True)
    rng = np.random.default_rng(args.seed)
    oracle = events_study.collect_episodes(env, args.episodes, 0.0, rng, 90_000)
    own = [own_episode(agent, env, 5000 + i) for i in range(args.episodes)]
    env.close()
    for name, episodes in (("oracle", oracle), ("own", own)):
        print(json.dumps({"source": name, **summary(agent, episodes)}))
    if args.first_actions:
        print(json.dumps({"first_actions": first_action_returns(agent, cfg, own)}))


if __name__ == "__main__":
    main()
