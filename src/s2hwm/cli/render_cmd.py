"""`s2hwm render`: write PNGs of the DSA4 channels and RGB views along an oracle rollout."""

from __future__ import annotations

import argparse
import json
import os


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "render",
        help="write PNGs of the PegTransfer observations",
        description="Roll out the oracle for one seeded episode and, at the reset and at the "
        "first step of every new phase (and the last step), write each DSA4 channel, the "
        "64 x 64 RGB view and a 256 x 256 RGB view as PNGs into --out.",
    )
    p.add_argument("--setting", default="single", help="single | repeat | perturb")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="output folder (created)")
    p.add_argument("--randomize", action="store_true", help="training-time randomisation on")
    p.add_argument("--scale", type=int, default=4, help="upscaling of the 64 x 64 PNGs")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from s2hwm.envs import make_env
    from s2hwm.envs.oracle import Oracle
    from s2hwm.envs.video import write_png

    if args.seed < 0:
        raise ValueError(f"--seed {args.seed} is negative; allowed: an integer >= 0")
    if args.scale < 1:
        raise ValueError(f"--scale {args.scale} is below 1; allowed: an integer >= 1")
    env = make_env(
        setting=args.setting, obs="dsa4", randomize=args.randomize, render_mode="rgb_array"
    )
    os.makedirs(args.out, exist_ok=True)
    oracle = Oracle(env)
    obs, info = env.reset(seed=args.seed)
    written = []

    def snapshot(step: int, obs, info) -> None:
        stem = os.path.join(args.out, f"{step:03d}_{info['phase']}")
        for c in range(obs.shape[0]):
            write_png(f"{stem}_dsa{c}.png", obs[c], args.scale)
        write_png(f"{stem}_rgb64.png", env.unwrapped.render_rgb(), args.scale)
        write_png(f"{stem}_rgb256.png", env.render())
        written.append(stem)

    snapshot(0, obs, info)
    last_phase, step = info["phase"], 0
    while True:
        obs, _, terminated, truncated, info = env.step(oracle.act())
        step += 1
        if info["phase"] != last_phase or terminated or truncated:
            snapshot(step, obs, info)
            last_phase = info["phase"]
        if terminated or truncated:
            break
    env.close()
    print(
        json.dumps(
            {
                "out": args.out,
                "snapshots": len(written),
                "steps": step,
                "is_success": bool(info["is_success"]),
            }
        )
    )
    return 0
