"""The debug preset learns the toy Corridor (docs/design.md §10: `debug` is for tests).

Part of the default suite (CI): about 3 minutes on 2 cores. Print the curve with
`python -m pytest -q tests/training/test_learning.py -s`.
"""

from __future__ import annotations

import resource
import time

from s2hwm.config import make_config
from s2hwm.training.eval_run import evaluate
from s2hwm.training.logging import read_metrics
from s2hwm.training.loop import train

STEPS = 2500  # env steps, prefill included
BUDGET_S = 300  # 5 minutes on 2 cores


def test_debug_preset_learns_corridor(tmp_path):
    cfg = make_config(
        "gas_dreamerv3",
        "debug",
        {"env": {"name": "s2hwm/Corridor-v0"}, "train": {"steps": STEPS}},
    )
    start, cpu0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_SELF)
    train(cfg, tmp_path, progress=False)
    summary = evaluate(tmp_path, episodes=10)
    wall = time.perf_counter() - start
    cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (cpu1.ru_utime - cpu0.ru_utime) + (cpu1.ru_stime - cpu0.ru_stime)
    curve = [
        (m["step"], m["eval/success_rate"])
        for m in read_metrics(tmp_path / "metrics.jsonl")
        if "eval/success_rate" in m
    ]
    print(f"\ncorridor: wall {wall:.0f} s, cpu {cpu:.0f} s, eval curve {curve}")
    assert summary["success_rate"] >= 0.9, curve
    # The debug preset uses one torch thread, so CPU seconds ~ wall time on an idle machine;
    # unlike wall time they do not grow when other jobs share the cores.
    assert cpu <= BUDGET_S, f"{cpu:.0f} CPU s > {BUDGET_S} s"
