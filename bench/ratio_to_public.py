"""Speed as a ratio to the public sheeprl DreamerV3, measured in the same minutes, N rounds.

    python bench/ratio_to_public.py --sheeprl-python /tmp/sheepvenv/bin/python [--rounds 3]
        [--precisions fp32 bf16] [--threads 2] [--updates 4] [--order alternate|fixed]

This VM's speed drifts between phases minutes apart (sheeprl itself reads 2.3-3.7 s per update
on the same day), so a target stated in seconds passes or fails with the phase. Each round runs
`bench/public_dreamerv3.py` (sheeprl in its own venv, see its docstring for the setup) and then
`bench/train_throughput.py` once per precision, as separate processes one after the other, and
reports sheeprl's seconds per update over ours (the floor for the plain core: >= 2.5 in fp32;
bf16 is reported without one). Prints one line per round and the
median and range of each ratio; `--json PATH` also writes them. Run it on an idle machine (it
prints the load average before and after each round).

The order of the processes can bias a round on this VM: of two processes run one after the
other, the second one tended to read slower, whichever it was (bench/README.md).
`--order alternate` (the default) therefore runs ours first in every second round; `fixed` runs
sheeprl first in every round. Each round records its order.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parent
MEDIAN = re.compile(r"([0-9.]+) s/update median")
# The floor for the plain core in fp32 (sheeprl / ours); bf16 is reported, with no floor.
TARGETS = {"fp32": 2.5, "bf16": None}


def seconds(cmd: list[str]) -> float:
    """Median seconds per update that one bench process prints."""
    out = subprocess.run(cmd, capture_output=True, text=True, check=False)
    match = MEDIAN.search(out.stdout)
    if out.returncode != 0 or match is None:
        tail = (out.stdout + out.stderr)[-2000:]
        raise RuntimeError(f"{' '.join(cmd)} failed (exit {out.returncode}):\n{tail}")
    return float(match.group(1))


def load() -> str:
    return " ".join(f"{v:.2f}" for v in os.getloadavg())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sheeprl-python", required=True, help="python of the sheeprl venv")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--precisions", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--updates", type=int, default=4, help="timed updates per process (ours)")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument(
        "--order",
        choices=["alternate", "fixed"],
        default="alternate",
        help="alternate: ours first in every second round; fixed: sheeprl first always",
    )
    args = p.parse_args()
    if not Path(args.sheeprl_python).exists():
        p.error(f"--sheeprl-python {args.sheeprl_python} does not exist")
    public = [
        args.sheeprl_python,
        str(BENCH / "public_dreamerv3.py"),
        "--threads",
        str(args.threads),
        "--updates",
        "3",
        "--warmup",
        "2",
    ]
    rounds = []
    for r in range(args.rounds):
        before = load()
        ours_first = args.order == "alternate" and r % 2 == 1
        row = {"order": "ours first" if ours_first else "sheeprl first"}
        if not ours_first:
            row["sheeprl"] = seconds(public)
        for prec in args.precisions:
            ours = [sys.executable, str(BENCH / "train_throughput.py"), "--precision", prec]
            ours += ["--threads", str(args.threads), "--updates", str(args.updates), "--no-flops"]
            row[prec] = seconds(ours)
        if ours_first:
            row["sheeprl"] = seconds(public)
        row["load"] = f"{before} -> {load()}"
        rounds.append(row)
        parts = [f"sheeprl {row['sheeprl']:.3f} s"]
        for k in args.precisions:
            parts.append(f"{k} {row[k]:.3f} s (ratio {row['sheeprl'] / row[k]:.2f})")
        print(
            f"round {r + 1} ({row['order']}): " + ", ".join(parts) + f"; load {row['load']}",
            flush=True,
        )
    summary = {}
    for prec in args.precisions:
        ratios = [row["sheeprl"] / row[prec] for row in rounds]
        summary[prec] = {
            "median": statistics.median(ratios),
            "min": min(ratios),
            "max": max(ratios),
            "target": TARGETS[prec],
        }
        s = summary[prec]
        print(
            f"{prec}: sheeprl / ours median {s['median']:.2f} (range {s['min']:.2f}-"
            f"{s['max']:.2f}) over {len(ratios)} rounds; "
            + (f"the floor {s['target']:.1f}" if s["target"] else "no floor")
        )
    if args.json is not None:
        args.json.write_text(json.dumps({"rounds": rounds, "summary": summary}, indent=2))


if __name__ == "__main__":
    main()
