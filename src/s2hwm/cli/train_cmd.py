"""`s2hwm train`: train a method on an environment, or resume the run in --run-dir."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from s2hwm.config import METHODS, PRESETS, make_config, merge_overrides, parse_set


def overrides_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """Flags given on the command line as a nested override dict; --set entries win."""
    flags: dict[str, Any] = {}
    if args.seed is not None:
        flags["seed"] = args.seed
    env = {
        k: v
        for k, v in (("name", args.env), ("obs", args.obs), ("setting", args.setting))
        if v is not None
    }
    if env:
        flags["env"] = env
    train = {
        k: v
        for k, v in (("steps", args.steps), ("device", args.device), ("precision", args.precision))
        if v is not None
    }
    if train:
        flags["train"] = train
    return merge_overrides(flags, parse_set(args.set or []))


def run(args: argparse.Namespace) -> int:
    from s2hwm.training.loop import TrainingDiverged, TrainingInterrupted, train
    from s2hwm.training.run_dir import RunDirLocked

    cfg = make_config(args.method, args.preset, overrides_from_args(args))
    try:
        result = train(cfg, args.run_dir, progress=not args.quiet)
    except TrainingDiverged as err:
        print(f"s2hwm train: {err}", file=sys.stderr)
        return 1
    except RunDirLocked as err:
        print(f"s2hwm train: {err}", file=sys.stderr)
        return 3
    except TrainingInterrupted as err:
        print(f"s2hwm train: {err}; run the same command again to resume", file=sys.stderr)
        return 128 + err.signum
    print(json.dumps(result))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "train",
        help="train (or resume) a run",
        description="Train a method on an environment. Running it again on an existing run "
        "directory resumes from the newest checkpoint (the config must match; --steps may grow).",
    )
    p.add_argument("--method", default="gas_dreamerv3", choices=sorted(METHODS))
    p.add_argument(
        "--env",
        default=None,
        help="peg_transfer, a Gymnasium id (CartPole-v1, s2hwm/Corridor-v0) or module:Class",
    )
    p.add_argument("--obs", default=None, choices=("dsa4", "rgb", "state"))
    p.add_argument("--setting", default=None, choices=("single", "repeat", "perturb"))
    p.add_argument("--preset", default="cpu", choices=sorted(PRESETS))
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--steps", type=int, default=None, help="total env steps (train.steps)")
    p.add_argument("--device", default=None, help="cpu | cuda (train.device)")
    p.add_argument("--precision", default=None, choices=("fp32", "bf16"))
    p.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="config override, e.g. --set world_model.deter=512 (repeatable)",
    )
    p.add_argument(
        "--run-dir", default=None, help="run directory (default runs/<method>-<env>-<obs>-s<seed>)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
