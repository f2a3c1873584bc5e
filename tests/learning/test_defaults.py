"""Learning test: S²-HWM at its defaults learns the small tasks its flat baseline learns.

Each case trains one method at `--preset debug` with nothing changed but the environment and
the budget (env steps; for CartPole also the train ratio, so that its 500-step episodes fit the
time limit), then runs the deterministic policy: success rate on envs/toy.py's Corridor and
KeyDoor (default layouts), mean return / 500 on CartPole-v1. Claim: >= 0.9 for `gas_dreamerv3`
and for `s2hwm`, on each of 3 seeds, each run <= 10 CPU minutes. The Corridor and KeyDoor
budgets are the ones at which `gas_dreamerv3` reached 0.9 on every seed. Measured (AMD EPYC,
one thread; docs/results/learning/toy.md, "The slow tests with the posterior sampled" and
"The context trained by the coarse path only"), seeds 0, 1, 2: `gas_dreamerv3` Corridor 1.0,
1.0, 1.0, KeyDoor 1.0, 1.0, 1.0, CartPole 0.31, 1.00, 0.65; `s2hwm` at its defaults Corridor
1.0, 1.0, 1.0, KeyDoor 1.0, 1.0, 1.0, CartPole 0.37, 0.43, 0.22. So the CartPole case fails
on both methods: at 4000 steps the flat agent itself reaches 0.9 on 1 seed of 3 on this
machine, at 10,000 on 2 of 3 (1.00, 1.00, 0.37; toy.md, "CartPole at 10,000 env steps"), and
up to 40,000 not on seed 2, whose cart drifts off the track with the pole up (toy.md, "CartPole
to 16,000 and 40,000 env steps"): no CartPole budget is known at which the claim's premise holds.

`-m slow` only: 18 runs of 2-10 minutes each. Run one case with e.g.
`python -m pytest -m slow tests/learning/test_defaults.py -k "s2hwm and corridor and 0" -s`.
"""

from __future__ import annotations

import resource
import time

import pytest

from s2hwm.config import make_config
from s2hwm.training.eval_run import evaluate
from s2hwm.training.logging import read_metrics
from s2hwm.training.loop import train

# env id, env steps (prefill included), extra train settings, evaluation episodes, score scale
CASES = {
    "corridor": ("s2hwm/Corridor-v0", 2500, {}, 5, 1.0),
    "keydoor": ("s2hwm/KeyDoor-v0", 4000, {}, 5, 1.0),
    "cartpole": ("CartPole-v1", 4000, {"train_ratio": 32.0}, 10, 500.0),
}
BUDGET_S = 600  # CPU seconds per run (one torch thread: ~ wall time on an idle machine)


def _score(summary: dict, scale: float) -> float:
    if scale == 1.0:
        return summary["success_rate"]
    return summary["mean_return"] / scale


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("method", ["gas_dreamerv3", "s2hwm"])
def test_debug_preset_learns_at_the_method_defaults(method, case, seed, tmp_path):
    env, steps, train_extra, episodes, scale = CASES[case]
    cfg = make_config(
        method,
        "debug",
        {"seed": seed, "env": {"name": env}, "train": {"steps": steps, **train_extra}},
    )
    start, cpu0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_SELF)
    train(cfg, tmp_path, progress=False)
    summary = evaluate(tmp_path, episodes=episodes)
    wall = time.perf_counter() - start
    cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (cpu1.ru_utime - cpu0.ru_utime) + (cpu1.ru_stime - cpu0.ru_stime)
    score = _score(summary, scale)
    curve = [
        (m["step"], round(m["eval/success_rate" if scale == 1.0 else "eval/return"], 2))
        for m in read_metrics(tmp_path / "metrics.jsonl")
        if "eval/success_rate" in m
    ]
    print(
        f"\n{method} {case} seed {seed}: score {score:.2f}, wall {wall:.0f} s, cpu {cpu:.0f} s, "
        f"eval curve {curve}"
    )
    assert score >= 0.9, f"{method} {case} seed {seed}: score {score:.2f} < 0.9; curve {curve}"
    assert cpu <= BUDGET_S, f"{method} {case} seed {seed}: {cpu:.0f} CPU s > {BUDGET_S} s"
