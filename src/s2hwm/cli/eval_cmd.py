"""`s2hwm eval RUN_DIR`: deterministic evaluation of a run's checkpoint."""

from __future__ import annotations

import argparse
import json


def run(args: argparse.Namespace) -> int:
    from s2hwm.training.eval_run import evaluate

    summary = evaluate(
        args.run_dir,
        setting=args.setting,
        episodes=args.episodes,
        seed=args.seed,
        checkpoint=args.checkpoint,
        device=args.device,
    )
    keys = (
        "step",
        "setting",
        "episodes",
        "success_rate",
        "mean_return",
        "mean_length",
        "returns",
        "lengths",
    )
    print(json.dumps({k: summary[k] for k in keys}))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "eval",
        help="evaluate a run (deterministic policy)",
        description="Load the latest (or given) checkpoint of RUN_DIR, run the deterministic "
        "policy and write RUN_DIR/eval/<setting>_<step>.json.",
    )
    p.add_argument("run_dir", metavar="RUN_DIR")
    p.add_argument(
        "--setting",
        default=None,
        choices=("single", "repeat", "perturb"),
        help="task setting (default: the run's env.setting)",
    )
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=None, help="seed of the first episode")
    p.add_argument("--checkpoint", default=None, metavar="FILE")
    p.add_argument("--device", default=None, help="cpu | cuda (default: the run's)")
    p.set_defaults(func=run)
