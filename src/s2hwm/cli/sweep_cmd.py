"""`s2hwm sweep`: many (method, seed) training runs on Ray, each an ordinary run directory."""

from __future__ import annotations

import argparse

from s2hwm.config import METHODS, PRESETS, parse_set

SETTINGS = ("single", "repeat", "perturb")


def _csv(text: str) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()]


def run(args: argparse.Namespace) -> int:
    from s2hwm.distributed.sweep import plan, run_sweep

    methods = _csv(args.methods)
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(f"unknown method(s) {', '.join(unknown)}; allowed: {', '.join(METHODS)}")
    seeds = [int(s) for s in _csv(args.seeds)]
    settings = tuple(_csv(args.eval_settings))
    bad = [s for s in settings if s not in SETTINGS]
    if bad:
        raise ValueError(
            f"unknown eval setting(s) {', '.join(bad)}; allowed: {', '.join(SETTINGS)}"
        )
    runs = plan(
        methods,
        seeds,
        args.out,
        env=args.env,
        preset=args.preset,
        steps=args.steps,
        overrides=parse_set(args.set or []),
        eval_settings=settings,
        eval_episodes=args.eval_episodes,
        gpus=args.gpus_per_run,
    )
    print(f"[sweep] {len(runs)} runs ({len(methods)} methods x {len(seeds)} seeds) in {args.out}")
    result = run_sweep(
        runs,
        address=args.address,
        max_concurrent=args.max_concurrent,
        num_cpus=args.num_cpus,
        progress_every=args.progress_every,
    )
    print(
        f"[sweep] finished {len(result.finished)}, skipped {len(result.skipped)} (already done), "
        f"failed {len(result.failed)}"
    )
    for name, why in result.failed.items():
        print(f"[sweep] failed: {name}: {why}")
    return 1 if result.failed else 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "sweep",
        help="run many (method, seed) training runs on Ray",
        description="Train every (method, seed) as an ordinary `s2hwm train` run directory under "
        "--out, as Ray tasks (1 CPU each). Finished runs are skipped, half-done runs resume from "
        "their newest checkpoint, so an interrupted sweep is continued by running it again.",
    )
    p.add_argument("--methods", required=True, help="comma-separated, e.g. s2hwm,gas_dreamerv3,ppo")
    p.add_argument("--seeds", default="0,1,2", help="comma-separated seeds (default 0,1,2)")
    p.add_argument("--env", default=None, help="env.name (default: the config's, peg_transfer)")
    p.add_argument("--preset", default="cpu", choices=sorted(PRESETS))
    p.add_argument("--steps", type=int, default=None, help="env steps per run (train.steps)")
    p.add_argument("--out", required=True, help="folder holding the run directories")
    p.add_argument("--address", default=None, help="Ray cluster address (default: local Ray)")
    p.add_argument("--max-concurrent", type=int, default=None, help="runs at once (default: all)")
    p.add_argument(
        "--gpus-per-run",
        type=float,
        default=0.0,
        help="GPUs Ray reserves per run (use with --set train.device=cuda; default 0)",
    )
    p.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local Ray instance")
    p.add_argument(
        "--eval-episodes",
        type=int,
        default=0,
        help="after training, evaluate the final checkpoint with this many episodes (0: no)",
    )
    p.add_argument(
        "--eval-settings",
        default=",".join(SETTINGS),
        help="settings for --eval-episodes (default single,repeat,perturb)",
    )
    p.add_argument("--progress-every", type=float, default=30.0, help="seconds between updates")
    p.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="config override for every run, e.g. --set train.eval_every=5000 (repeatable)",
    )
    p.set_defaults(func=run)
