"""S²-HWM's cost per update over the flat GASDreamerV3 agent, measured in one process.

    python bench/overhead.py [--methods gas_dreamerv3,s2hwm] [--threads 2] [--rounds 8]

Both agents are built at the configuration of bench/train_throughput.py (batch 16 x 64,
3 x 64 x 64 images, 9 actions, deter/hidden/units 256, stoch 32 x 32, CNN depth 16, horizon 15
for both unless --hierarchy-horizon, fp32) and updated in alternation on the same synthetic
batch, so a drift of the shared machine's speed hits both alike. Prints each method's median
(best) seconds per update, the ratio of the medians and the median of the per-round ratios
(issue 4's target: <= 1.6x).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import gymnasium as gym
import torch

sys.path.insert(0, str(Path(__file__).parent))
from s2hwm.agents import make_agent  # noqa: E402
from train_throughput import bench_config, load, make_batch  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--methods", default="gas_dreamerv3,s2hwm")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rounds", type=int, default=8)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--precision", default="fp32", choices=["fp32", "bf16"])
    p.add_argument(
        "--hierarchy-horizon",
        type=int,
        default=15,
        help="S²-HWM's imagination horizon (15: the flat agent's, as the issue asks; 16: "
        "the hierarchy's default)",
    )
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    methods = args.methods.split(",")
    obs_space = gym.spaces.Box(0, 255, (3, 64, 64), "uint8")
    act_space = gym.spaces.Discrete(9)
    batch = make_batch(16, 64, 3, 9, "cpu")
    agents = {}
    for m in methods:
        torch.manual_seed(0)
        cfg = bench_config(m, "cpu", args.precision, args.hierarchy_horizon)
        agents[m] = make_agent(cfg, obs_space, act_space)
    print(
        f"torch {torch.__version__}, threads {args.threads}, {args.precision}, hierarchy horizon "
        f"{args.hierarchy_horizon}; before: {load()}"
    )
    for _ in range(args.warmup):
        for agent in agents.values():
            agent.train_step(batch)
    times: dict[str, list[float]] = {m: [] for m in methods}
    for _ in range(args.rounds):
        for m, agent in agents.items():
            t = time.perf_counter()
            agent.train_step(batch)
            times[m].append(time.perf_counter() - t)
    print(f"after: {load()}")
    for m in methods:
        ts = times[m]
        print(f"{m}: {statistics.median(ts):.3f} s/update median, {min(ts):.3f} best")
    base = methods[0]
    for m in methods[1:]:
        ratio = statistics.median(times[m]) / statistics.median(times[base])
        per_round = statistics.median(a / b for a, b in zip(times[m], times[base]))
        print(
            f"{m} / {base}: {ratio:.2f}x (medians), {per_round:.2f}x (median of per-round "
            f"ratios, {args.rounds} rounds)"
        )


if __name__ == "__main__":
    main()
