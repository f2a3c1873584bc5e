"""PegTransfer throughput for every observation mode, repeated, with the machine load.

    python bench/env_throughput.py [--steps 2000] [--repeats 3]

Prints one JSON line per run (the same numbers as `s2hwm bench env`).
"""

from __future__ import annotations

import argparse
import json

from s2hwm.envs.throughput import measure_env


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--setting", default="single")
    args = parser.parse_args()
    for _ in range(args.repeats):
        for obs in ("state", "rgb", "dsa4"):
            print(json.dumps(measure_env(obs=obs, steps=args.steps, setting=args.setting)))


if __name__ == "__main__":
    main()
