"""`s2hwm bench ...`: throughput benchmarks. `bench env` times PegTransfer steps and resets."""

from __future__ import annotations

import argparse
import json


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "bench", help="throughput benchmarks", description="Throughput benchmarks."
    )
    sub = p.add_subparsers(dest="bench_command", metavar="BENCH")
    env = sub.add_parser(
        "env",
        help="PegTransfer steps/s with random actions (one process)",
        description="Step PegTransfer with uniformly random discrete actions in this process "
        "and print one JSON line with steps_per_s and the mean reset time reset_s.",
    )
    env.add_argument("--obs", default="dsa4", help="dsa4 | rgb | state")
    env.add_argument("--steps", type=int, default=2000)
    env.add_argument("--setting", default="single", help="single | repeat | perturb")
    env.add_argument("--resets", type=int, default=20, help="resets timed for reset_s")
    env.add_argument("--seed", type=int, default=0)
    env.set_defaults(func=run_env)
    p.set_defaults(func=lambda args: _usage(p))


def _usage(parser: argparse.ArgumentParser) -> int:
    parser.print_help()
    return 2


def run_env(args: argparse.Namespace) -> int:
    from s2hwm.envs.throughput import measure_env

    result = measure_env(
        obs=args.obs, steps=args.steps, setting=args.setting, resets=args.resets, seed=args.seed
    )
    print(json.dumps(result))
    return 0
