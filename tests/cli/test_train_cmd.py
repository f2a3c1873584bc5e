"""`s2hwm train` / `s2hwm eval` from the command line: errors, SIGKILL + resume, evaluation."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from s2hwm.cli import main
from s2hwm.config import make_config, parse_set
from s2hwm.training.logging import read_metrics
from s2hwm.training.replay import Replay

ROOT = Path(__file__).resolve().parents[2]
BOOT = "import sys; from s2hwm.cli import main; sys.exit(main())"
CORRIDOR = "s2hwm.envs.toy:Corridor"
TRAIN_SETS = [
    "train.prefill_random=200",
    "train.checkpoint_every=200",
    "train.log_every=100",
    "train.eval_every=1000",
    "train.eval_episodes=2",
    "train.replay_chunk=128",
    "train.threads=1",
    "train.train_ratio=32",
]


def _train_args(run_dir: Path, steps: int) -> list[str]:
    args = ["train", "--method", "gas_dreamerv3", "--env", CORRIDOR, "--obs", "state"]
    args += ["--preset", "debug", "--seed", "0", "--steps", str(steps), "--quiet"]
    args += ["--run-dir", str(run_dir)]
    for item in TRAIN_SETS:
        args += ["--set", item]
    return args


def _cli(args: list[str], **kw) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src"), "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        [sys.executable, "-c", BOOT, *args],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kw,
    )


def test_unknown_set_key_is_a_clear_cli_error(capsys):
    code = main(["train", "--preset", "debug", "--set", "train.stepz=5"])
    err = capsys.readouterr().err
    assert code == 2
    assert "unknown config key 'train.stepz'" in err and "steps" in err


def test_bad_set_value_is_a_clear_cli_error(capsys):
    assert main(["train", "--preset", "debug", "--set", "train.batch_size=big"]) == 2
    assert "train.batch_size" in capsys.readouterr().err


def test_sigkill_then_resume_continues_exactly(tmp_path):
    run = tmp_path / "run"
    proc = _cli(_train_args(run, 100_000))
    latest = run / "checkpoints" / "latest"
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if latest.exists():
            step = int(latest.read_text().strip()[5:15])
            progressed = [m for m in read_metrics(run / "metrics.jsonl") if m["step"] > step + 50]
            if progressed:
                break
        time.sleep(0.2)
    assert proc.poll() is None, proc.communicate()[1][-3000:]
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = int(latest.read_text().strip()[5:15])
    assert killed_at >= 200

    target = killed_at + 300
    resumed = _cli(_train_args(run, target))
    out, err = resumed.communicate(timeout=240)
    assert resumed.returncode == 0, err[-3000:]
    assert f"from ckpt_{killed_at:010d}.pt at step {killed_at}" in err
    result = json.loads(out.strip().splitlines()[-1])
    assert result["env_steps"] == target

    data = torch.load(run / "checkpoints" / f"ckpt_{target:010d}.pt", weights_only=True)
    counters = data["counters"]
    cfg = make_config("gas_dreamerv3", "debug", parse_set(TRAIN_SETS))
    t = cfg.train
    assert counters["env_steps"] == target
    assert counters["updates"] == int(
        (target - 200) * t.train_ratio / (t.batch_size * t.batch_length)
    )
    assert data["replay"]["count"] == target  # one env: one replay row per env step

    # The replay on disk rebuilds exactly what the checkpoint held.
    spec = {
        "obs": ((7,), "float32"),
        "action": ((), "int64"),
        "reward": ((), "float32"),
        "is_first": ((), bool),
        "is_terminal": ((), bool),
        "is_last": ((), bool),
    }
    replay = Replay(spec, 1, t.replay_capacity, seed=0, directory=run / "replay", chunk=128)
    replay.load(data["replay"])
    assert len(replay) == min(target, t.replay_capacity)
    first = replay.data["is_first"][0, :target]
    assert first[0] and first[killed_at]  # fresh episodes at the start and on resume

    # The metric stream continues: monotone steps, no duplicates, every episode counted once.
    lines = read_metrics(run / "metrics.jsonl")
    steps = [m["step"] for m in lines]
    assert steps == sorted(steps) and steps[-1] == target
    keys = [(m["step"], k) for m in lines for k in m if k != "step"]
    assert len(keys) == len(set(keys))
    assert sum("episode/return" in m for m in lines) == counters["episodes"]
    fps_steps = [m["step"] for m in lines if "fps" in m]
    assert fps_steps == list(range(100, target + 1, 100))


def test_eval_command_writes_results(tmp_path, capsys):
    run = tmp_path / "run"
    proc = _cli(_train_args(run, 300))
    _, err = proc.communicate(timeout=240)
    assert proc.returncode == 0, err[-3000:]
    code = subprocess.run(
        [sys.executable, "-c", BOOT, "eval", str(run), "--setting", "single", "--episodes", "3"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT / "src")},
    )
    assert code.returncode == 0, code.stderr[-3000:]
    line = json.loads(code.stdout.strip().splitlines()[-1])
    assert set(line) >= {"success_rate", "returns", "lengths", "mean_return", "mean_length"}
    assert len(line["returns"]) == 3
    assert (run / "eval" / "single_300.json").exists()


def test_eval_of_missing_or_corrupt_checkpoint_is_a_clear_error(tmp_path, capsys):
    assert main(["eval", str(tmp_path)]) == 2
    assert "no checkpoint" in capsys.readouterr().err
    bad = tmp_path / "ckpt_0000000001.pt"
    bad.write_bytes(b"garbage")
    assert main(["eval", str(tmp_path), "--checkpoint", str(bad)]) == 2
    assert "ckpt_0000000001.pt" in capsys.readouterr().err


@pytest.mark.parametrize("flag", ["--help"])
def test_help(flag, capsys):
    with pytest.raises(SystemExit):
        main(["train", flag])
    assert "--run-dir" in capsys.readouterr().out


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_interrupt_writes_a_checkpoint_at_the_current_step(tmp_path, sig):
    run = tmp_path / "run"
    proc = _cli(_train_args(run, 100_000))
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if (run / "metrics.jsonl").exists():
            if any(m["step"] >= 250 for m in read_metrics(run / "metrics.jsonl")):
                break
        time.sleep(0.2)
    assert proc.poll() is None, proc.communicate()[1][-3000:]
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + sig, err[-3000:]
    assert "run the same command again to resume" in err
    latest = (run / "checkpoints" / "latest").read_text().strip()
    step = int(latest[5:15])
    assert step >= 250  # where it stopped, past the last periodic checkpoint (step 200)
    data = torch.load(run / "checkpoints" / latest, weights_only=True)
    assert data["counters"]["env_steps"] == step
    assert max(m["step"] for m in read_metrics(run / "metrics.jsonl")) <= step
