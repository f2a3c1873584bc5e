"""The single `s2hwm` command line; each subcommand lives in its own module.

A subcommand module exposes `register(subparsers)`, which adds its parser and sets
`func=<callable(args) -> int>` as the parser default.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# Module names under s2hwm.cli, in the order they appear in `s2hwm --help`.
SUBCOMMANDS = ("train", "eval", "oracle", "render", "bench", "sweep", "report", "demo", "events")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="s2hwm",
        description="S2-HWM: sparse event-structured hierarchical world model for surgical robots",
    )
    import s2hwm.baselines  # noqa: F401  (registers the baselines' runners, e.g. PPO's)

    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMANDS:
        try:
            module = importlib.import_module(f"s2hwm.cli.{name}_cmd")
        except ModuleNotFoundError as err:
            if err.name != f"s2hwm.cli.{name}_cmd":
                raise
            continue  # subcommand not built yet
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (ValueError, KeyError, FileNotFoundError) as err:
        # Bad user input: one clear line, no traceback.
        print(f"s2hwm {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
