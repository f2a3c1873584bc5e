"""Sparse-context gates of the world model alone, vs the sparsity weight lambda_sparse.

    python bench/gate_probe.py [--env peg_transfer] [--obs state] [--lambdas 1,5,10]
        [--updates 300] [--episodes 40] [--eps 0.2] [--preset cpu] [--threads 1]

Trains only the context world model (no policy) on episodes of the scripted oracle with
probability-`eps` random actions (PegTransfer) and reports, per lambda_sparse, on held-out
episodes: the gate open fraction (mean of g over dimensions and steps), the fraction of steps
with any open gate (event steps), and how event steps line up with the post-hoc phase changes
of `info["phase"]`: the fraction of phase changes with an event step within +/-2 steps, next
to its chance level (`s2hwm.analysis.alignment`, the KeyDoor test's measure: each episode's
event steps placed at random, hypergeometric; an earlier version used the binomial
1 - (1 - p_event)^w at the pooled event density). Episode starts (step 0, where the context is
always written) count in neither (before 2026-12-14 they did, which inflated KeyDoor's hits:
its pickup is at step 2).
One JSON line per lambda. A tuning aid for `world_model.lambda_sparse` (THICK: "tune until
context changes are sparse"); not part of the tests.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import torch

from s2hwm.analysis.alignment import boundary_alignment
from s2hwm.config import make_config
from s2hwm.envs.oracle import Oracle
from s2hwm.envs.registration import make_env
from s2hwm.world_model.world_model import WorldModel


class KeyDoorScript:
    """KeyDoor's expert: walk to the key, then to the door."""

    def __init__(self, env):
        self.env = env.unwrapped

    def reset(self) -> None:
        pass

    def act(self) -> int:
        return 1 if self.env.has_key else 0


def hidden(obs: np.ndarray) -> np.ndarray:
    """KeyDoor with the key flag blanked (the stage is held only in memory)."""
    obs = np.array(obs, copy=True)
    obs[-1] = 0.0
    return obs


def collect(
    env, episodes: int, eps: float, seed: int, hide_key: bool = False
) -> list[dict[str, np.ndarray]]:
    """Expert episodes with eps-random actions: obs, action, reward, first, terminal, phase."""
    rng = np.random.default_rng(seed)
    oracle = KeyDoorScript(env) if hasattr(env.unwrapped, "has_key") else Oracle(env)
    out = []
    for i in range(episodes):
        oracle.reset()
        obs, info = env.reset(seed=seed * 1000 + i)
        rows = {"obs": [hidden(obs) if hide_key else obs], "phase": [info.get("phase", -1)]}
        rows["reward"] = [0.0]
        actions, terminal = [0], [False]
        while True:
            a = oracle.act()
            if rng.random() < eps:
                a = int(rng.integers(env.action_space.n))
            obs, r, term, trunc, info = env.step(a)
            rows["obs"].append(obs)
            if hide_key:
                rows["obs"][-1] = hidden(obs)
            rows["phase"].append(info.get("phase", -1))
            rows["reward"].append(float(r))
            actions.append(int(a))
            terminal.append(bool(term))
            if term or trunc:
                break
        ep = {k: np.asarray(v) for k, v in rows.items()}
        ep["action"] = np.asarray(actions)
        ep["is_terminal"] = np.asarray(terminal)
        ep["is_first"] = np.zeros(len(actions), bool)
        ep["is_first"][0] = True
        out.append(ep)
    return out


def stream(episodes: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([ep[k] for ep in episodes]) for k in episodes[0]}


def sample(data: dict[str, np.ndarray], batch: int, length: int, rng) -> dict[str, torch.Tensor]:
    n = len(data["action"])
    start = rng.integers(0, n - length, size=batch)
    idx = start[:, None] + np.arange(length)[None]
    keys = ("obs", "action", "reward", "is_first", "is_terminal")
    return {k: torch.as_tensor(data[k][idx]) for k in keys}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env", default="peg_transfer")
    p.add_argument("--obs", default="state")
    p.add_argument("--preset", default="cpu")
    p.add_argument("--lambdas", default="1,5,10")
    p.add_argument("--updates", type=int, default=300)
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--eps", type=float, default=0.2)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--hide-key", action="store_true", help="key_door: blank the key flag")
    p.add_argument("--set", action="append", default=[], help="world_model.KEY=VALUE")
    args = p.parse_args()
    torch.set_num_threads(args.threads)

    env = make_env(args.env, obs=args.obs, seed=args.seed)
    t0 = time.perf_counter()
    train = stream(collect(env, args.episodes, args.eps, args.seed, args.hide_key))
    held = collect(env, args.eval_episodes, args.eps, args.seed + 1, args.hide_key)
    collect_s = time.perf_counter() - t0
    for lam in [float(x) for x in args.lambdas.split(",")]:
        wm_over = {"context": True, "lambda_sparse": lam}
        for item in args.set:
            key, value = item.split("=", 1)
            wm_over[key.removeprefix("world_model.")] = json.loads(value)
        cfg = make_config("s2hwm", args.preset, {"world_model": wm_over})
        torch.manual_seed(args.seed)
        rng = np.random.default_rng(args.seed)
        wm = WorldModel(cfg.world_model, env.observation_space, env.action_space)
        opt = torch.optim.Adam(wm.parameters(), lr=cfg.world_model.lr, eps=cfg.world_model.eps)
        t1 = time.perf_counter()
        B, T = cfg.train.batch_size, cfg.train.batch_length
        for _ in range(args.updates):
            _, _, metrics, loss = wm.loss(sample(train, B, T, rng))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(wm.parameters(), cfg.world_model.grad_clip)
            opt.step()
        train_s = time.perf_counter() - t1
        wm.eval()
        opens, events = [], []
        with torch.no_grad():
            for ep in held:
                batch = {
                    k: torch.as_tensor(ep[k])[None]
                    for k in ("obs", "action", "reward", "is_first", "is_terminal")
                }
                post, *_ = wm.loss(batch)
                gate = post["gate"][0].numpy()  # [T, M] (post is batch-major)
                opens.append(gate.mean())
                events.append(gate.any(-1))
        p_event = float(np.concatenate([e[1:] for e in events]).mean())  # steps >= 1
        align = boundary_alignment([(ep["phase"], event) for event, ep in zip(events, held)])
        print(
            json.dumps(
                {
                    "lambda_sparse": lam,
                    "updates": args.updates,
                    "gate_open": round(float(np.mean(opens)), 4),
                    "event_steps": round(p_event, 4),
                    "phase_change_hit": round(align.hit, 3),
                    "chance_hit": round(align.chance, 3),
                    "phase_changes": align.changes,
                    "final_loss": round(float(loss.detach()), 3),
                    "kl": round(float(metrics["wm/kl"]), 3),
                    "train_s": round(train_s, 1),
                    "collect_s": round(collect_s, 1),
                    "load": round(os.getloadavg()[0], 2),
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
