"""Ray sweep runner: every (method, seed) is an ordinary, resumable `train` run directory.

`run_sweep` plans one run per (method, seed) under `out/` (named as `s2hwm train` names runs:
`<method>-<env>-<obs>-s<seed>`), skips the finished ones, and runs the rest as Ray tasks
(1 CPU each, torch limited to that many threads), at most `max_concurrent` at a time. A task is
the plain train entry point (`s2hwm.training.loop.train`, or `s2hwm.baselines.ppo.train` for
`ppo`), which resumes a half-done run from its newest checkpoint; optionally it then evaluates
the final checkpoint on the given settings, and finally writes `RUN_DIR/done`. Killing the
sweep at any moment loses at most the work since each run's last checkpoint.

Local Ray by default; `address` joins a cluster (then `out` must be on a filesystem every node
sees, and s2hwm installed on every node).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from s2hwm.analysis.rundirs import checkpoint_steps, eval_episode_count, last_step, read_eval
from s2hwm.config import make_config, merge_overrides

DONE = "done"  # marker file: the run reached train.steps and its requested evals exist


@dataclass
class SweepRun:
    method: str
    seed: int
    run_dir: Path
    overrides: dict[str, Any]
    preset: str
    steps: int
    eval_settings: tuple[str, ...] = ()
    eval_episodes: int = 0
    threads: int = 1
    gpus: float = 0.0  # GPUs Ray reserves for the run (with --set train.device=cuda)

    @property
    def name(self) -> str:
        return self.run_dir.name


def plan(
    methods: list[str],
    seeds: list[int],
    out: str | Path,
    env: str | None = None,
    preset: str = "cpu",
    steps: int | None = None,
    overrides: dict[str, Any] | None = None,
    eval_settings: tuple[str, ...] = (),
    eval_episodes: int = 0,
    gpus: float = 0.0,
) -> list[SweepRun]:
    """One SweepRun per (method, seed); configs are validated here, before anything starts."""
    from s2hwm.training.run_dir import default_run_dir

    if "seed" in (overrides or {}):
        raise ValueError("give seeds with --seeds, not --set seed=...")
    flags: dict[str, Any] = {}
    if env is not None:
        flags["env"] = {"name": env}
    if steps is not None:
        flags["train"] = {"steps": int(steps)}
    runs = []
    for method in methods:
        for seed in seeds:
            ov = merge_overrides(merge_overrides(flags, {"seed": int(seed)}), overrides or {})
            cfg = make_config(method, preset, ov)
            run_dir = Path(out) / default_run_dir(cfg).name
            runs.append(
                SweepRun(
                    method,
                    int(seed),
                    run_dir,
                    ov,
                    preset,
                    cfg.train.steps,
                    tuple(eval_settings),
                    eval_episodes,
                    gpus=gpus,
                )
            )
    return runs


def trained_step(run_dir: Path) -> int:
    steps = checkpoint_steps(run_dir)
    return steps[-1] if steps else 0


def _marker_step(run: SweepRun) -> int:
    try:
        return int(json.loads((run.run_dir / DONE).read_text()).get("step", -1))
    except (OSError, json.JSONDecodeError, ValueError, AttributeError):
        return -1


def run_status(run: SweepRun) -> str:
    """'done' (trained to the budget, by the `done` marker or the final checkpoint, and the
    requested evals exist), 'partial' (a checkpoint below the budget, or evals missing) or
    'new'."""
    step = max(trained_step(run.run_dir), _marker_step(run))
    if step >= run.steps and _evals_missing(run, step) == []:
        return "done"
    return "partial" if step > 0 else "new"


def _evals_missing(run: SweepRun, step: int) -> list[str]:
    if run.eval_episodes <= 0:
        return []
    missing = []
    for setting in run.eval_settings:  # training's own periodic eval counts if it is as long
        result = read_eval(run.run_dir, setting, step)
        if result is None or eval_episode_count(result) < run.eval_episodes:
            missing.append(setting)
    return missing


def train_one(run: SweepRun) -> dict[str, Any]:
    """The body of one Ray task: train (or resume), evaluate, mark done."""
    import torch

    import s2hwm.baselines  # noqa: F401  (registers the baselines' runners, e.g. PPO's)
    from s2hwm.training.eval_run import evaluate
    from s2hwm.training.loop import train

    torch.set_num_threads(max(1, run.threads))
    cfg = make_config(run.method, run.preset, run.overrides)
    start = time.time()
    before = trained_step(run.run_dir)
    if before < cfg.train.steps:
        train(cfg, run.run_dir, progress=False)
    step = trained_step(run.run_dir)
    for setting in _evals_missing(run, step):
        evaluate(run.run_dir, setting=setting, episodes=run.eval_episodes)
    info = {
        "step": step,
        "resumed_from": before,
        "seconds": round(time.time() - start, 1),
        "evaluated": list(run.eval_settings) if run.eval_episodes > 0 else [],
        "method": cfg.method,
    }
    (run.run_dir / DONE).write_text(json.dumps(info))
    return {"name": run.name, **info}


@dataclass
class SweepResult:
    finished: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    resumed: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)


def _progress(running: dict[Any, SweepRun]) -> str:
    parts = []
    for run in running.values():
        step = last_step(run.run_dir)
        parts.append(f"{run.name} {step}/{run.steps} ({100 * step / max(run.steps, 1):.0f}%)")
    return ", ".join(parts)


def run_sweep(
    runs: list[SweepRun],
    address: str | None = None,
    max_concurrent: int | None = None,
    num_cpus: int | None = None,
    progress_every: float = 30.0,
    log: Callable[[str], None] = print,
) -> SweepResult:
    """Run every unfinished run on Ray; returns which runs finished, were skipped, failed."""
    import ray

    result = SweepResult()
    todo = []
    for run in runs:
        status = run_status(run)
        if status == "done":
            result.skipped.append(run.name)
            log(f"[sweep] skip {run.name}: finished ({run.steps} steps)")
            continue
        if status == "partial":
            result.resumed.append(run.name)
            log(f"[sweep] resume {run.name} from step {trained_step(run.run_dir)}/{run.steps}")
        todo.append(run)
    if not todo:
        log(f"[sweep] nothing to do: all {len(runs)} runs finished")
        return result

    for run in todo:
        run.run_dir.mkdir(parents=True, exist_ok=True)
    if address is None:
        ray.init(num_cpus=num_cpus or os.cpu_count(), include_dashboard=False)
    else:  # an existing cluster (or a ray:// client): its own resources and dashboard
        ray.init(address=address)
    try:
        # max_calls=1: a fresh worker process per run, so no run inherits the memory (replay,
        # allocator caches) or the torch thread settings of the previous one.
        remote = ray.remote(max_calls=1)(train_one)
        limit = max_concurrent or len(todo)
        queue, running = list(todo), {}
        total, done = len(todo), 0
        last = time.time()
        while queue or running:
            while queue and len(running) < limit:
                run = queue.pop(0)
                opts = {"num_cpus": run.threads, "num_gpus": run.gpus, "max_retries": 0}
                running[remote.options(**opts).remote(run)] = run
                log(f"[sweep] start {run.name}")
            ready, _ = ray.wait(list(running), num_returns=1, timeout=min(progress_every, 5.0))
            for ref in ready:
                run = running.pop(ref)
                done += 1
                try:
                    info = ray.get(ref)
                    result.finished.append(run.name)
                    log(
                        f"[sweep] {done}/{total} finished {run.name} at step {info['step']} "
                        f"({info['seconds']} s)"
                    )
                except Exception as err:  # a failed run must not stop the others
                    result.failed[run.name] = str(err).strip().splitlines()[-1]
                    log(f"[sweep] {done}/{total} FAILED {run.name}: {result.failed[run.name]}")
            if running and time.time() - last >= progress_every:
                last = time.time()
                log(f"[sweep] {done}/{total} done; running: {_progress(running)}")
    finally:
        ray.shutdown()
    return result
