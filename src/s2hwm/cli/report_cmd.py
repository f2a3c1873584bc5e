"""`s2hwm report`: Table 1, learning curves and the event/code analyses from run directories."""

from __future__ import annotations

import argparse

SETTINGS = ("single", "repeat", "perturb")


def run(args: argparse.Namespace) -> int:
    from s2hwm.analysis.report import build_report, default_evaluator

    settings = [s.strip() for s in args.settings.split(",") if s.strip()]
    bad = [s for s in settings if s not in SETTINGS]
    if bad:
        raise ValueError(f"unknown setting(s) {', '.join(bad)}; allowed: {', '.join(SETTINGS)}")
    if args.timelines != "all" and not args.timelines.isdigit():
        raise ValueError(f"--timelines must be a number or 'all', got {args.timelines!r}")
    timelines = None if args.timelines == "all" else int(args.timelines)
    content = build_report(
        args.runs,
        args.out,
        episodes=args.episodes,
        step=args.step,
        settings=settings,
        evaluator=None if args.no_eval else default_evaluator,
        max_timelines=timelines,
        event_episodes=args.event_episodes,
    )
    for note in content.notes:
        print(f"[report] note: {note}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "report",
        help="tables and figures from run directories",
        description="Build Table 1 (success rate, mean +/- sample std over seeds at a matched "
        "checkpoint), learning curves, multi-event prediction, code-action statistics, event "
        "timelines and index.html from saved run directories. Missing evaluations at the matched "
        "step are run first when a checkpoint exists.",
    )
    p.add_argument("runs", nargs="+", metavar="DIR", help="run directories or folders of them")
    p.add_argument("--out", required=True, help="report folder")
    p.add_argument("--episodes", type=int, default=50, help="eval episodes per seed (default 50)")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: matched)")
    p.add_argument("--settings", default="single,repeat,perturb", help="Table 1 columns")
    p.add_argument("--no-eval", action="store_true", help="use only eval results on disk")
    p.add_argument(
        "--timelines",
        default="5",
        help="event timelines per run and setting: a number or 'all' (default 5)",
    )
    p.add_argument(
        "--event-episodes",
        type=int,
        default=5,
        help="episodes per ETM run for the multi-event prediction error (default 5)",
    )
    p.set_defaults(func=run)
