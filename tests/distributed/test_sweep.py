"""Sweep runner: plans ordinary run directories, skips finished runs, resumes half-done ones."""

from __future__ import annotations

import json

import pytest

from s2hwm.analysis.rundirs import checkpoint_steps, read_eval, read_metrics
from s2hwm.cli import main
from s2hwm.config import make_config, parse_set
from s2hwm.distributed.sweep import DONE, plan, run_status, run_sweep, train_one
from s2hwm.training.loop import train

SETS = [
    "env.obs=state",
    "ppo.n_steps=64",
    "train.prefill_random=200",
    "train.train_ratio=4",
    "train.checkpoint_every=100",
    "train.eval_every=0",
    "train.eval_episodes=0",
]


def _plan(out, methods=("ppo", "gas_dreamerv3"), steps=300):
    return plan(
        list(methods),
        [0, 1],
        out,
        env="s2hwm/Corridor-v0",
        preset="debug",
        steps=steps,
        overrides=parse_set(SETS),
        eval_settings=("single",),
        eval_episodes=2,
    )


def test_plan_names_runs_like_train_and_status(tmp_path):
    runs = _plan(tmp_path, methods=("ppo",))
    assert [r.name for r in runs] == [
        "ppo-s2hwm_Corridor-v0-state-s0",
        "ppo-s2hwm_Corridor-v0-state-s1",
    ]
    run = runs[0]
    assert run_status(run) == "new"
    (run.run_dir / "checkpoints").mkdir(parents=True)
    (run.run_dir / "checkpoints" / "ckpt_0000000100.zip").write_bytes(b"")
    assert run_status(run) == "partial"
    (run.run_dir / "checkpoints" / "ckpt_0000000300.zip").write_bytes(b"")
    assert run_status(run) == "partial"  # trained, but the requested eval is missing
    (run.run_dir / "eval").mkdir()
    short = {"setting": "single", "success_rate": 1.0, "episodes": 1}  # training's periodic eval
    (run.run_dir / "eval" / "step_300.json").write_text(json.dumps(short))
    assert run_status(run) == "partial"  # fewer episodes than the sweep asks for (2)
    full = {"setting": "single", "success_rate": 1.0, "episodes": 2}
    (run.run_dir / "eval" / "single_300.json").write_text(json.dumps(full))
    assert run_status(run) == "done"
    (run.run_dir / DONE).write_text(json.dumps({"step": 300}))
    assert run_status(run) == "done"
    (run.run_dir / "eval" / "single_300.json").unlink()
    assert run_status(run) == "partial"  # trained, but asked for an eval it does not have
    longer = _plan(tmp_path, methods=("ppo",), steps=500)[0]
    assert run_status(longer) == "partial"  # more budget: the marker of 300 steps is stale


def test_sweep_on_ray_skips_finished_and_resumes_half_done(tmp_path):
    runs = {(r.method, r.seed): r for r in _plan(tmp_path)}
    # Before the "interruption": ppo s0 finished, gas_dreamerv3 s0 checkpointed at step 200.
    train_one(runs[("ppo", 0)])
    half = runs[("gas_dreamerv3", 0)]
    short = parse_set([*SETS, "train.steps=200", "seed=0", "env.name=s2hwm/Corridor-v0"])
    cfg = make_config("gas_dreamerv3", "debug", short)
    train(cfg, half.run_dir, progress=False)
    assert checkpoint_steps(half.run_dir) == [100, 200]
    finished = runs[("ppo", 0)].run_dir
    before = {p: p.stat().st_mtime_ns for p in finished.rglob("*") if p.is_file()}
    ckpt200 = next((half.run_dir / "checkpoints").glob("ckpt_*200.pt"))
    ckpt200_mtime = ckpt200.stat().st_mtime_ns

    logs = []
    result = run_sweep(list(runs.values()), max_concurrent=2, num_cpus=2, log=logs.append)
    assert result.failed == {}
    assert result.skipped == [finished.name]
    assert result.resumed == [half.run_dir.name]
    assert sorted(result.finished) == sorted(r.name for r in runs.values() if r.run_dir != finished)
    assert any("skip ppo-s2hwm_Corridor-v0-state-s0" in line for line in logs)
    # The finished run is untouched; the half-done one continued from its step-200 checkpoint.
    assert {p: p.stat().st_mtime_ns for p in finished.rglob("*") if p.is_file()} == before
    assert ckpt200.stat().st_mtime_ns == ckpt200_mtime
    assert json.loads((half.run_dir / DONE).read_text())["resumed_from"] == 200
    for run in runs.values():
        assert run_status(run) == "done"
        assert checkpoint_steps(run.run_dir)[-1] == 300
        assert read_eval(run.run_dir, "single", 300)["episodes"] == 2
        steps = [r["step"] for r in read_metrics(run.run_dir)]
        assert steps == sorted(steps)

    # Run again: everything is finished, Ray is not even started.
    logs.clear()
    again = run_sweep(list(runs.values()), log=logs.append)
    assert len(again.skipped) == 4 and again.finished == []
    assert logs[-1] == "[sweep] nothing to do: all 4 runs finished"


def test_sweep_cli_reports_finished_runs(tmp_path, capsys):
    for run in _plan(tmp_path, methods=("ppo",)):
        (run.run_dir / "checkpoints").mkdir(parents=True)
        (run.run_dir / DONE).write_text(json.dumps({"step": 300}))
    argv = [
        "sweep",
        "--methods",
        "ppo",
        "--seeds",
        "0,1",
        "--env",
        "s2hwm/Corridor-v0",
        "--preset",
        "debug",
        "--steps",
        "300",
        "--out",
        str(tmp_path),
    ]
    for item in SETS:
        argv += ["--set", item]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "finished 0, skipped 2 (already done), failed 0" in out
    with pytest.raises(SystemExit):
        main(["sweep", "--methods", "ppo"])  # --out is required
    assert main([*argv[:2], "ppo,nope", *argv[3:]]) == 2
