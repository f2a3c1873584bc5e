"""What each manager code would do against the code the manager picks (hierarchical runs).

    python bench/manager_codes.py RUN_DIR [--at 8] [--episodes 8] [--seed 1000000] \
        [--rollouts 256] [--register MODULE]

For a run's latest checkpoint, in evaluation mode (the policies at their mode, the posterior
sampled, torch seeded once so a rerun prints the same lines):
1. `trace`: one episode (env seed `--seed`) step by step: the manager's three most likely codes
   and their probabilities, whether the manager's rule accepted a decision, the active code,
   the largest gate and the action;
2. `forced`: for each code c, the success rate of `--episodes` episodes in which every manager
   decision at step >= `--at` takes c (earlier decisions are the manager's own), so one sees
   whether the worker can finish the task under some goal when the manager's own choice fails;
3. `imagined`: for each code c, from the traced episode's posterior state at step `--at`,
   `--rollouts` imagined rollouts of the hierarchy's horizon with every decision taking c: the
   mean discounted imagined reward, and the same plus the manager critic's value at the
   horizon (what the manager's advantage compares).
`--register MODULE` imports a module first, for envs that a module registers with Gymnasium
(e.g. `--register test_keydoor` with tests/learning on PYTHONPATH for the hidden-key test's env).
"""

from __future__ import annotations

import argparse
import importlib
import json

import numpy as np
import torch
from torch import nn

from s2hwm import config as config_lib
from s2hwm.agents.returns import discount_weights
from s2hwm.nets.distributions import OneHotCategorical
from s2hwm.training.envs import make_env
from s2hwm.training.eval_run import load_agent


def _one_code(codes: int, c: int, shape) -> torch.Tensor:
    logits = torch.full((*shape, codes), -1e4)
    logits[..., c] = 0.0
    return logits


def episode(agent, env_cfg: dict, seed: int, force: int | None, at: int, keep: int | None):
    """One evaluation episode; decisions at steps >= at take code `force` (None: the manager's).

    -> (success, per-step rows, posterior latent after step `keep` or None)
    """
    own = agent.manager_dist
    env = make_env(env_cfg, seed, randomize=False)
    obs, info = env.reset(seed=seed)
    state, first, done, t, rows, kept = None, True, False, 0, [], None
    try:
        while not done:

            def manager_dist(feat, _t=t):
                if force is None or _t < at:
                    return own(feat)
                return OneHotCategorical(_one_code(agent.codes, force, feat.shape[:-1]), 0.0)

            agent.manager_dist = manager_dist
            with torch.no_grad():
                action, state, extras = agent.policy(
                    obs[None], np.array([first]), state, mode="eval"
                )
                probs = torch.softmax(agent.manager(agent.wm.feat(state["latent"])).float(), -1)
            top = torch.topk(probs[0], min(3, agent.codes))
            rows.append(
                {
                    "t": t,
                    "top": [[int(i), round(float(p), 3)] for p, i in zip(top.values, top.indices)],
                    "boundary": bool(extras["boundary"][0]),
                    "code": int(extras["code"][0]),
                    "gate_max": round(float(np.max(extras["gate"][0])), 2),
                    "action": np.asarray(action[0]).tolist(),
                }
            )
            if keep is not None and t == keep:
                kept = {k: v.clone() for k, v in state["latent"].items()}
            first = False
            obs, _, term, trunc, info = env.step(action[0])
            done, t = term or trunc, t + 1
    finally:
        agent.manager_dist = own
        env.close()
    return float(bool(info.get("is_success"))), rows, kept


class _Forced(nn.Module):
    """A manager network that always puts its mass on one code."""

    def __init__(self, codes: int, c: int):
        super().__init__()
        self.codes, self.c = codes, c

    def forward(self, feat):
        return _one_code(self.codes, self.c, feat.shape[:-1]).to(feat.device)


def imagined(agent, latent: dict, c: int, rollouts: int) -> tuple[float, float]:
    """(mean discounted imagined reward, the same plus gamma^H V_M(s_H)) under code c."""
    cfg = agent.cfg
    gamma, H = cfg.actor_critic.gamma, cfg.hierarchy.horizon
    start = {k: v.expand(rollouts, *v.shape[1:]).clone() for k, v in latent.items()}
    own = agent.manager
    agent.manager = _Forced(agent.codes, c)
    try:
        with torch.no_grad():
            traj = agent.imagine(start, H)
            reward = agent.wm.heads["reward"](traj["feat"][1:]).mean.float()  # [H, N]
            cont = agent.wm.heads["cont"](traj["feat"][1:]).mean.float()
            ones = torch.ones(1, rollouts, device=reward.device)
            weight = discount_weights(torch.cat([ones, cont]), gamma)  # [H+1, N]
            ret = (weight[:-1] * reward).sum(0)
            value = agent.manager_critic.value(traj["feat"][-1]).float()
            full = ret + weight[-1] * value
    finally:
        agent.manager = own
    return round(ret.mean().item(), 3), round(full.mean().item(), 3)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run_dir")
    p.add_argument("--at", type=int, default=8, help="first step whose decisions are forced")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--seed", type=int, default=1_000_000)
    p.add_argument("--rollouts", type=int, default=256)
    p.add_argument("--register", default=None, help="module to import first (env registration)")
    args = p.parse_args()
    if args.register:
        importlib.import_module(args.register)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    cfg, agent, data, _ = load_agent(args.run_dir)
    if not hasattr(agent, "manager_dist"):
        raise SystemExit(f"{args.run_dir} is a {cfg.method} run; this needs a hierarchical agent")
    agent.eval()
    env_cfg = config_lib.to_dict(cfg)["env"]
    step = int(data["counters"]["env_steps"])
    success, rows, latent = episode(agent, env_cfg, args.seed, None, args.at, args.at)
    print(json.dumps({"step": step, "trace": rows, "success": success}), flush=True)
    forced = {}
    for c in range(agent.codes):
        wins = [
            episode(agent, env_cfg, args.seed + i, c, args.at, None)[0]
            for i in range(args.episodes)
        ]
        forced[c] = float(np.mean(wins))
    print(json.dumps({"step": step, "at": args.at, "forced_success": forced}), flush=True)
    if latent is None:
        raise SystemExit(f"the traced episode ended before step {args.at}; no imagined returns")
    rows = {c: imagined(agent, latent, c, args.rollouts) for c in range(agent.codes)}
    print(
        json.dumps({"step": step, "at": args.at, "imagined_reward_and_with_value": rows}),
        flush=True,
    )


if __name__ == "__main__":
    main()
