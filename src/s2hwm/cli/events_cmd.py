"""`s2hwm events`: the event study. Do the sparse context's gates mark the task's events?

Trains the context world model alone on episodes of the env's scripted expert (eps-random
actions) for each seed, or takes a trained run's world model (--run), and measures on held-out
oracle episodes how the gates and the accepted boundaries line up with `info["phase"]`'s
changes (s2hwm.analysis.events_study; docs/cli/events.md).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from typing import Any

TOY_ENVS = ("corridor", "key_door", "s2hwm/Corridor-v0", "s2hwm/KeyDoor-v0")
# Per-preset defaults of --episodes / --updates (docs/cli/events.md).
DEFAULTS = {"debug": (200, 2000), "cpu": (50, 1000), "paper": (50, 1000)}


def parse_seeds(text: str) -> list[int]:
    """ "0,1,2" -> [0, 1, 2]; ValueError naming the bad entry."""
    seeds = []
    for part in text.split(","):
        part = part.strip()
        try:
            seeds.append(int(part))
        except ValueError:
            raise ValueError(
                f"--seeds {text!r}: {part!r} is not an integer (e.g. --seeds 0,1,2,3,4)"
            ) from None
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds {text!r}: a seed is repeated")
    return seeds


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "events",
        help="event study: do the context gates mark the task's phase changes?",
        description="Train the sparse-context world model alone on eps-random oracle episodes "
        "(or load a run's, --run) and measure on held-out episodes the context-change rate, "
        "the manager / ETM boundary rates, and recall and precision of boundaries vs the "
        "phase changes of info['phase'], next to chance. Writes OUT/summary.json, "
        "OUT/events.md and OUT/episodes_seed<S>.png; progress on stderr; the last stdout line "
        "is one JSON object (event_rate, recall, precision, recall_chance, precision_chance).",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--env",
        help="peg_transfer, key_door, corridor, a Gymnasium id or module:Class "
        "(must have oracle_action())",
    )
    src.add_argument(
        "--run",
        action="append",
        metavar="RUN_DIR",
        help="judge a trained run's world model instead (repeatable; one row per run)",
    )
    p.add_argument("--obs", default=None, choices=("dsa4", "state"), help="PegTransfer only")
    p.add_argument("--setting", default=None, choices=("single", "repeat", "perturb"))
    p.add_argument("--seeds", default=None, help="comma-separated seeds (default 0,1,2,3,4)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--method", default=None, help="config method with the context (default s2hwm)")
    p.add_argument(
        "--preset",
        default=None,
        help="config preset (default: debug for corridor/key_door, else cpu)",
    )
    p.add_argument(
        "--episodes", type=int, default=None, help="training episodes (debug 200, cpu 50)"
    )
    p.add_argument("--eval-episodes", type=int, default=20, help="held-out episodes")
    p.add_argument(
        "--updates", type=int, default=None, help="world-model updates (debug 2000, cpu 1000)"
    )
    p.add_argument(
        "--etm-updates",
        type=int,
        default=None,
        help="ETM updates on the trained world model, for the k-event prediction errors "
        "(default: --updates; 0: none)",
    )
    p.add_argument("--eps", type=float, default=0.2, help="probability of a random action")
    p.add_argument("--batch-size", type=int, default=None, help="default train.batch_size")
    p.add_argument("--batch-length", type=int, default=None, help="default train.batch_length")
    p.add_argument("--window", type=int, default=2, help="+/- steps around a phase change")
    p.add_argument("--plots", type=int, default=3, help="held-out episodes drawn per seed")
    p.add_argument("--threads", type=int, default=None, help="torch threads (train.threads)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override, e.g. --set world_model.lambda_sparse=10 (with --run: events.*)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _settings(args, cfg):
    from s2hwm.analysis.events_study import StudySettings

    episodes, updates = DEFAULTS.get(cfg.preset, DEFAULTS["cpu"])
    settings = StudySettings(
        episodes=episodes if args.episodes is None else args.episodes,
        eval_episodes=args.eval_episodes,
        updates=updates if args.updates is None else args.updates,
        eps=args.eps,
        batch_size=args.batch_size or cfg.train.batch_size,
        batch_length=args.batch_length or cfg.train.batch_length,
        window=args.window,
        etm_updates=args.etm_updates,
    )
    settings.check()
    return settings


def _etm_updates(settings, cfg) -> int:
    if not cfg.etm.enabled:
        return 0
    return settings.updates if settings.etm_updates is None else settings.etm_updates


def _threads(args, cfg) -> int:
    import torch

    n = cfg.train.threads if args.threads is None else args.threads
    if n > 0:
        torch.set_num_threads(n)
    return torch.get_num_threads()


def _command(args: argparse.Namespace) -> str:
    """The command line as given (explicit options only), for the table's heading."""
    parts = ["s2hwm", "events"]
    for run_dir in args.run or []:
        parts += ["--run", run_dir]
    for flag in ("env", "obs", "setting", "seeds", "method", "preset", "episodes"):
        if getattr(args, flag) is not None:
            parts += [f"--{flag}", str(getattr(args, flag))]
    for flag in ("updates", "etm_updates"):
        if getattr(args, flag) is not None:
            parts += [f"--{flag.replace('_', '-')}", str(getattr(args, flag))]
    defaults = {"eval_episodes": 20, "eps": 0.2, "window": 2, "batch_size": None}
    defaults.update({"batch_length": None, "threads": None})
    for key, default in defaults.items():
        if getattr(args, key) != default:
            parts += [f"--{key.replace('_', '-')}", str(getattr(args, key))]
    for item in args.set:
        parts += ["--set", item]
    parts += ["--out", str(args.out)]
    return shlex.join(parts)


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from tqdm import tqdm

    from s2hwm.analysis import events_study as study
    from s2hwm.config import make_config, merge_overrides, parse_set, to_dict

    command = _command(args)
    overrides = parse_set(args.set)
    rows, plots = [], []
    t0 = time.perf_counter()
    info: dict[str, Any] = {"command": command}
    if args.run:
        if args.seeds is not None:
            raise ValueError("--seeds with --run: a run is evaluated with its own seed")
        if args.method or args.preset or args.obs or args.setting:
            raise ValueError("--method/--preset/--obs/--setting with --run: the run's own apply")
        bad = [k for k in overrides if k != "events"]
        if bad:
            raise ValueError(f"--set {bad[0]}.*: with --run only events.* can be set")
        for run_dir in tqdm(args.run, desc="runs", file=sys.stderr, disable=args.quiet):
            cfg, agent, meta = study.load_run_model(run_dir, overrides.get("events"))
            settings = _settings(args, cfg)
            info["threads"] = _threads(args, cfg)
            etm = agent.etm if getattr(agent, "use_etm", False) else None
            row, eps = study.study_seed(cfg, cfg.seed, settings, wm=agent.wm, etm=etm, agent=agent)
            rows.append({**row, **meta})
            plots.append(eps)
        info.update({"title": f"Event study of {len(rows)} run(s)", "runs": args.run})
    else:
        seeds = parse_seeds(args.seeds or "0,1,2,3,4")
        preset = args.preset or ("debug" if args.env in TOY_ENVS else "cpu")
        flags: dict[str, Any] = {"env": {"name": args.env}}
        if args.obs:
            flags["env"]["obs"] = args.obs
        if args.setting:
            flags["env"]["setting"] = args.setting
        over = merge_overrides(flags, overrides)
        method = args.method or "s2hwm"
        cfg = make_config(method, preset, over)
        if not cfg.world_model.context:
            raise ValueError(f"method {method!r} has no sparse context (world_model.context)")
        settings = _settings(args, cfg)
        info["threads"] = _threads(args, cfg)
        per_seed = settings.updates + _etm_updates(settings, cfg)
        bar = tqdm(
            total=per_seed * len(seeds),
            desc="events",
            unit="update",
            file=sys.stderr,
            disable=args.quiet,
        )
        try:
            for seed in seeds:
                bar.set_postfix_str(f"seed {seed}")
                cfg = make_config(method, preset, merge_overrides(over, {"seed": seed}))
                key = {"config": to_dict(cfg), "settings": dataclasses.asdict(settings)}
                done = study.load_seed(args.out, seed, key)
                if done is None:
                    done = study.study_seed(cfg, seed, settings, progress=bar.update)
                    study.save_seed(args.out, key, *done)
                else:
                    bar.update(per_seed)
                rows.append(done[0])
                plots.append(done[1])
        finally:
            bar.close()
        name = args.env + (f" {cfg.env.obs}" if cfg.env.name == "peg_transfer" else "")
        info.update(
            {
                "title": f"Event study: {name}, {method} ({preset})",
                "env": to_dict(cfg)["env"],
                "method": method,
                "preset": preset,
                "overrides": over,
                "config": {
                    "world_model": to_dict(cfg)["world_model"],
                    "events": to_dict(cfg)["events"],
                },
            }
        )
    info["settings"] = dataclasses.asdict(settings)
    if args.run:  # no training: the runs' own world models
        for key in ("episodes", "updates", "etm_updates", "batch_size", "batch_length"):
            info["settings"].pop(key)
    info["wall_s"] = time.perf_counter() - t0
    summary = study.write_outputs(args.out, rows, plots, info, settings.window, args.plots)
    print(json.dumps({**summary["headline"], "seeds": len(rows), "out": str(args.out)}))
    return 0
