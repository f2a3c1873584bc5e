"""How much of PegTransfer's per-step change of the state vector a mode-only model explains.

A coarse effect head (predicting (x_t - x_{t-1}) / sigma from the context m and a_{t-1}
alone; tried and removed, docs/results/events/README.md) would ask m to switch where the
actions' effect switches. This script measures, without any learning, how much of that target
is a function of the action and a few discrete modes: it collects eps-random oracle episodes
(as `s2hwm events` does), divides each dim's change by its RMS over all steps and prints,
per dim, the variance left after subtracting the mean change per action, per (action, held)
and per (action, held, jaw open). A dim whose variance stays near 1 is not explained by any
mode a context could hold for many steps.

    python bench/effect_decomposition.py [--episodes 30] [--eps 0.2] [--seed 0]
"""

from __future__ import annotations

import argparse

import numpy as np

from s2hwm.envs.oracle import Oracle
from s2hwm.envs.peg_transfer import PegTransferEnv

NAMES = (
    "tip x", "tip y", "tip z", "tip yaw sin", "tip yaw cos", "jaw flag", "jaw angle",
    "block x", "block y", "block z", "block sin 3yaw", "block cos 3yaw", "block up z",
    "block-tip x", "block-tip y", "block-tip z", "goal x", "goal y", "goal z", "grasp flag",
)  # fmt: skip


def residual_variance(z: np.ndarray, keys: list) -> np.ndarray:
    """Variance per dim of z [N, n] after removing the mean of each key group. -> [n]"""
    out = np.zeros_like(z)
    groups: dict = {}
    for i, k in enumerate(keys):
        groups.setdefault(k, []).append(i)
    for idx in groups.values():
        out[idx] = z[idx] - z[idx].mean(0)
    return (out**2).mean(0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--eps", type=float, default=0.2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    env = PegTransferEnv(obs="state")
    oracle, rng = Oracle(env), np.random.default_rng(args.seed)
    change, action, held, jaw = [], [], [], []
    for ep in range(args.episodes):
        prev, _ = env.reset(seed=1000 * (args.seed + 1) + ep)
        oracle.reset()
        while True:
            a = oracle.act() if rng.random() >= args.eps else int(rng.integers(9))
            held.append(env.held)
            jaw.append(env.jaw_open)
            obs, _, terminated, truncated, _ = env.step(a)
            change.append(obs - prev)
            action.append(a)
            prev = obs
            if terminated or truncated:
                break
    x = np.asarray(change, np.float64)
    rms = np.sqrt((x**2).mean(0))
    rms = np.maximum(rms, 1e-3 * rms.max())
    z = x / rms
    total = (z**2).mean(0)
    cols = {
        "a": residual_variance(z, action),
        "a, held": residual_variance(z, list(zip(action, held, strict=True))),
        "a, held, jaw": residual_variance(z, list(zip(action, held, jaw, strict=True))),
    }
    print(f"{len(x)} steps, {args.episodes} episodes, eps {args.eps}, held on {np.mean(held):.1%}")
    print("| dim | RMS of change | variance | left given " + " | left given ".join(cols) + " |")
    print("|---" * (3 + len(cols)) + "|")
    for i, name in enumerate(NAMES):
        left = " | ".join(f"{c[i]:.3f}" for c in cols.values())
        print(f"| {name} | {rms[i]:.4f} | {total[i]:.3f} | {left} |")
    left = " | ".join(f"{c.sum():.2f}" for c in cols.values())
    print(f"| sum | | {total.sum():.2f} | {left} |")


if __name__ == "__main__":
    main()
