"""`s2hwm demo`: one annotated PegTransfer episode (RGB + DSA4, phase, code, events) as MP4."""

from __future__ import annotations

import argparse
import json

SETTINGS = ("single", "repeat", "perturb")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "demo",
        help="render one annotated episode of the oracle or a trained run to MP4",
        description="Roll out one deterministic episode and write an MP4 with the RGB view and "
        "the DSA4 channels side by side, the phase label, the manager code and event "
        "boundaries (red border) drawn on each frame.",
    )
    p.add_argument("run_dir", nargs="?", default=None, help="a training run directory")
    p.add_argument("--oracle", action="store_true", help="use the scripted oracle instead")
    p.add_argument("--setting", default="single", help="single | repeat | perturb")
    p.add_argument("--seed", type=int, default=0, help="episode seed")
    p.add_argument("--checkpoint", default=None, help="checkpoint file (default: latest)")
    p.add_argument("--video", required=True, help="output .mp4 path")
    p.add_argument("--fps", type=int, default=10)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from s2hwm.analysis import demo_video
    from s2hwm.envs.video import write_video

    if args.setting not in SETTINGS:
        raise ValueError(f"--setting {args.setting!r} is not one of {', '.join(SETTINGS)}")
    if args.oracle == (args.run_dir is not None):
        raise ValueError("give exactly one of RUN_DIR or --oracle")
    if not args.video.endswith(".mp4"):
        raise ValueError(f"--video {args.video!r} must end in .mp4")
    if args.oracle:
        from s2hwm.envs import make_env

        env = make_env(setting=args.setting, obs="state")
        act = demo_video.oracle_actor(env)
    else:
        from s2hwm import config as config_lib
        from s2hwm.training.envs import make_env as make_train_env

        cfg, agent = demo_video.load_run_agent(args.run_dir, args.checkpoint)
        env_cfg = config_lib.to_dict(cfg)["env"]
        env = make_train_env(env_cfg, args.seed, randomize=False, setting=args.setting)
        act = demo_video.agent_actor(agent)
    try:
        frames, summary = demo_video.record_episode(env, act, seed=args.seed)
    finally:
        env.close()
    write_video(args.video, frames, fps=args.fps)
    print(json.dumps({"video": args.video, "setting": args.setting, **summary}))
    return 0
