"""`s2hwm oracle`: run the scripted expert on PegTransfer and report its success rate."""

from __future__ import annotations

import argparse
import json
import sys

from tqdm import tqdm


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "oracle",
        help="run the scripted PegTransfer expert",
        description="Roll out the scripted oracle (nine discrete actions) for N seeded "
        "episodes; prints a progress bar on stderr and one JSON line on stdout.",
    )
    p.add_argument("--setting", default="single", help="single | repeat | perturb")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=0, help="episode i uses seed + i")
    p.add_argument("--obs", default="state", help="dsa4 | rgb | state (state is fastest)")
    p.add_argument("--video", default=None, help="write the first episode to this .mp4")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from s2hwm.envs import make_env
    from s2hwm.envs.oracle import Oracle, run_episode

    if args.episodes < 1:
        raise ValueError(f"--episodes {args.episodes}: must be >= 1")
    env = make_env(setting=args.setting, obs=args.obs, render_mode="rgb_array")
    oracle = Oracle(env)
    successes, steps = 0, 0
    for i in tqdm(range(args.episodes), desc=f"oracle {args.setting}", file=sys.stderr):
        frames = []
        hook = None
        if args.video and i == 0:
            frames.append(env.render())

            def hook(_obs, _info, frames=frames):
                frames.append(env.render())

        ok, n, _ = run_episode(env, oracle, seed=args.seed + i, on_step=hook)
        successes += int(ok)
        steps += n
        if frames:
            from s2hwm.envs.video import write_video

            write_video(args.video, frames)
    env.close()
    print(
        json.dumps(
            {
                "setting": args.setting,
                "episodes": args.episodes,
                "success_rate": successes / args.episodes,
                "mean_steps": steps / args.episodes,
            }
        )
    )
    return 0
