"""Deterministic evaluation: run the policy with mode="eval" on fresh, non-randomised envs.

Episode i is reset with seed `seed + i`. The policies act at their mode; the posterior latent
is sampled (`train.eval_posterior`, default "sample") from torch seeded per wave of episodes,
so a rerun with the same episode count reproduces. With the posterior at its mode results do
not depend on how many episodes run side by side either. Per-step episode records (actions,
rewards, info["phase"], agent extras) are kept for later analyses; `save_records` writes them
as one flat .npz (layout in docs/run_directory.md).
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from s2hwm.training.replay import atomic_savez

EVAL_BATCH = 8  # episodes stepped side by side (one batched policy call per step)


def eval_seed(seed: int) -> int:
    """Base seed of evaluation episodes, disjoint from training env seeds."""
    return 1_000_000 + 1000 * seed


def run_episodes(
    agent: Any,
    make_env: Callable[[int], gym.Env],
    episodes: int,
    seed: int,
    batch: int = EVAL_BATCH,
) -> tuple[dict[str, Any], dict[str, list]]:
    """Returns (summary, records). summary: success_rate, returns, lengths, successes, ..."""
    n = max(1, min(batch, episodes))
    envs = [make_env(i) for i in range(n)]
    records: dict[str, list] = {"action": [], "reward": [], "phase": [], "extras": []}
    returns, lengths, successes = [], [], []
    try:
        for start in range(0, episodes, n):
            k = min(n, episodes - start)
            # The agent's random draws (a sampled posterior, train.eval_posterior) come from
            # a generator seeded by the wave's first episode, so a rerun reproduces and the
            # training RNG is left as it was.
            with seeded(seed + start):
                out = _run_wave(agent, envs[:k], [seed + start + i for i in range(k)])
            for ep in out:
                returns.append(ep["return"])
                lengths.append(ep["length"])
                successes.append(ep["success"])
                for key in ("action", "reward", "phase", "extras"):
                    records[key].append(ep[key])
    finally:
        for env in envs:
            env.close()
    summary = {
        "episodes": episodes,
        "success_rate": float(np.mean(successes)) if successes else 0.0,
        "mean_return": float(np.mean(returns)) if returns else 0.0,
        "mean_length": float(np.mean(lengths)) if lengths else 0.0,
        "returns": returns,
        "lengths": lengths,
        "successes": successes,
        "seed": seed,
    }
    return summary, records


@contextlib.contextmanager
def seeded(seed: int):
    """torch's global generators (CPU and the current CUDA device) seeded, restored after."""
    devices = [torch.cuda.current_device()] if torch.cuda.is_available() else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(seed)
        yield


def _run_wave(agent: Any, envs: list[gym.Env], seeds: list[int]) -> list[dict[str, Any]]:
    k = len(envs)
    resets = [env.reset(seed=s) for env, s in zip(envs, seeds)]
    obs = np.stack([o for o, _ in resets])
    infos = [info for _, info in resets]
    is_first = np.ones(k, bool)
    active = np.ones(k, bool)
    state = agent.initial_state(k)
    eps = [
        {
            "action": [],
            "reward": [],
            "phase": [],
            "extras": [],
            "return": 0.0,
            "length": 0,
            "success": 0.0,
        }
        for _ in range(k)
    ]
    while active.any():
        with torch.no_grad():
            action, state, extras = agent.policy(obs, is_first, state, mode="eval")
        action = np.asarray(action)
        is_first[:] = False
        for i in np.flatnonzero(active):
            ep = eps[i]
            ep["phase"].append(infos[i].get("phase"))
            ep["extras"].append({key: np.asarray(val[i]) for key, val in (extras or {}).items()})
            o, r, term, trunc, info = envs[i].step(action[i])
            ep["action"].append(action[i])
            ep["reward"].append(float(r))
            ep["return"] += float(r)
            ep["length"] += 1
            obs[i] = o
            infos[i] = info
            if term or trunc:
                active[i] = False
                ep["success"] = float(bool(info.get("is_success", False)))
    return eps


def _phase_array(phases: list) -> np.ndarray | None:
    if all(p is None for p in phases):
        return None
    if any(isinstance(p, str) for p in phases):
        return np.array(["" if p is None else str(p) for p in phases])
    return np.array([-1 if p is None else p for p in phases])


def records_arrays(summary: dict[str, Any], records: dict[str, list]) -> dict[str, np.ndarray]:
    """Flat arrays: per-step keys concatenated over episodes; split with `lengths`."""
    out: dict[str, np.ndarray] = {
        "lengths": np.asarray(summary["lengths"], np.int64),
        "returns": np.asarray(summary["returns"], np.float64),
        "successes": np.asarray(summary["successes"], np.float64),
        "seeds": summary["seed"] + np.arange(len(summary["lengths"])),
    }
    actions = [a for ep in records["action"] for a in ep]
    out["action"] = np.asarray(actions) if actions else np.zeros(0, np.int64)
    out["reward"] = np.asarray([r for ep in records["reward"] for r in ep], np.float32)
    phase = _phase_array([p for ep in records["phase"] for p in ep])
    if phase is not None:
        out["phase"] = phase
    steps = [x for ep in records["extras"] for x in ep]
    for key in steps[0] if steps else {}:
        out[f"extra_{key}"] = np.stack([x[key] for x in steps])
    return out


def save_records(path: Path, summary: dict[str, Any], records: dict[str, list]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_savez(path, records_arrays(summary, records))


def write_json(path: Path, data: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w") as f:
        json.dump(data, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
