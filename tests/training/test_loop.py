"""The training loop end to end with a fake agent: counters, files, rows, resume, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from s2hwm.config import ConfigError, make_config
from s2hwm.training.envs import EnvSpaceError, make_env
from s2hwm.training.logging import read_metrics
from s2hwm.training.loop import TrainingDiverged, train
from training.fakes import FakeAgent

LINE = "training.fakes:Line"


def _cfg(env=LINE, **train_kw):
    t = {
        "steps": 400,
        "prefill_random": 100,
        "eval_every": 200,
        "eval_episodes": 3,
        "checkpoint_every": 200,
        "log_every": 100,
        "replay_chunk": 64,
        "train_ratio": 32.0,
    }
    t.update(train_kw)
    return make_config("gas_dreamerv3", "debug", {"env": {"name": env, "num_envs": 2}, "train": t})


def test_run_writes_counters_metrics_eval_and_checkpoints(tmp_path):
    cfg = _cfg(train_ratio=20.0)  # 20 / (8 * 16) updates per env step: fractional
    out = train(cfg, tmp_path, agent_factory=FakeAgent, progress=False)
    assert out["env_steps"] == 400
    assert out["updates"] == int(300 * 20 / 128)  # accumulator carries the fractions
    assert (tmp_path / "config.yaml").exists()
    assert (tmp_path / "checkpoints" / "latest").read_text().strip() == "ckpt_0000000400.pt"
    lines = read_metrics(tmp_path / "metrics.jsonl")
    names = set().union(*lines)
    for name in (
        "episode/return",
        "episode/length",
        "episode/success",
        "train/loss",
        "fps",
        "updates_per_s",
        "eval/success_rate",
        "eval/return",
        "eval/length",
    ):
        assert name in names, name
    summary = json.loads((tmp_path / "eval" / "step_200.json").read_text())
    assert len(summary["returns"]) == 3 and summary["step"] == 200
    rec = np.load(tmp_path / "eval" / "episodes_step_200.npz")
    total = rec["lengths"].sum()
    assert rec["action"].shape == (total,) and rec["reward"].shape == (total,)
    assert rec["extra_gate"].shape == (total, 2) and rec["phase"][0] == "start"
    assert list(tmp_path.glob("tb/events.*"))


def test_replay_rows_follow_the_data_conventions(tmp_path):
    from s2hwm.training.driver import Driver
    from s2hwm.training.envs import make_vector_env, row_spec
    from s2hwm.training.replay import Replay

    env_cfg = {
        "name": LINE,
        "setting": "single",
        "obs": "state",
        "action_mode": "discrete",
        "randomize": False,
        "kwargs": {"size": 2, "max_steps": 5},
    }
    envs = make_vector_env(env_cfg, 0, 1, parallel=False)
    replay = Replay(row_spec(envs.single_observation_space, envs.single_action_space), 1, 100, 0)
    driver = Driver(envs, replay)
    driver.reset([0])
    always_right = lambda obs, first: np.ones(len(obs), np.int64)  # noqa: E731
    episodes = [ep for _ in range(7) for ep in driver.step(always_right)]
    d = {k: v[0, :7] for k, v in replay.data.items()}
    # Two steps right reach the goal: rows reset, mid, final (terminal) and again.
    np.testing.assert_array_equal(d["is_first"], [1, 0, 0, 1, 0, 0, 1])
    np.testing.assert_array_equal(d["is_last"], [0, 0, 1, 0, 0, 1, 0])
    np.testing.assert_array_equal(d["is_terminal"], [0, 0, 1, 0, 0, 1, 0])
    np.testing.assert_array_equal(d["reward"], [0, 0, 1, 0, 0, 1, 0])
    np.testing.assert_allclose(d["obs"][:, 0], [0, 0.5, 1, 0, 0.5, 1, 0])
    assert [(e.ret, e.length, e.success) for e in episodes] == [(1.0, 2, 1.0), (1.0, 2, 1.0)]
    envs.close()


def test_resume_in_process_continues_counters_and_metrics(tmp_path):
    train(_cfg(steps=200), tmp_path, agent_factory=FakeAgent, progress=False)
    out = train(_cfg(steps=400), tmp_path, agent_factory=FakeAgent, progress=False)
    assert out["env_steps"] == 400
    assert out["updates"] == 300 * 32 // 128
    steps = [m["step"] for m in read_metrics(tmp_path / "metrics.jsonl")]
    assert steps == sorted(steps)
    data = torch.load(tmp_path / "checkpoints" / "ckpt_0000000400.pt", weights_only=True)
    assert int(data["agent"]["seen"]) == out["updates"]
    assert data["replay"]["count"] == 200  # 400 env steps over 2 streams


def test_config_mismatch_names_the_differing_keys(tmp_path):
    train(_cfg(steps=200), tmp_path, agent_factory=FakeAgent, progress=False)
    changed = make_config(
        "gas_dreamerv3",
        "debug",
        {
            "env": {"name": LINE, "num_envs": 2},
            "world_model": {"deter": 128},
            "train": {"steps": 200, "batch_size": 4},
        },
    )
    with pytest.raises(ConfigError) as err:
        train(changed, tmp_path, agent_factory=FakeAgent, progress=False)
    message = str(err.value)
    assert "world_model.deter" in message and "train.batch_size" in message
    assert "train.steps (" not in message


def test_nan_metric_stops_with_clear_message_and_keeps_checkpoint(tmp_path):
    class NanAgent(FakeAgent):
        def __init__(self, *a):
            super().__init__(*a)
            self.nan_after = 30  # the 200-step checkpoint holds 25 updates

    with pytest.raises(TrainingDiverged, match=r"loss = nan at env step .*ckpt_0000000200\.pt"):
        train(_cfg(), tmp_path, agent_factory=NanAgent, progress=False)
    assert [p.name for p in (tmp_path / "checkpoints").glob("ckpt_*")] == ["ckpt_0000000200.pt"]


def test_gymnasium_id_and_image_envs_train(tmp_path):
    out = train(
        _cfg("CartPole-v1", steps=300), tmp_path / "cp", agent_factory=FakeAgent, progress=False
    )
    assert out["env_steps"] == 300
    cfg = _cfg(LINE, steps=200)
    cfg.env.kwargs = {"image": True}
    train(cfg, tmp_path / "img", agent_factory=FakeAgent, progress=False)
    env = make_env(
        {
            "name": LINE,
            "setting": "single",
            "obs": "state",
            "action_mode": "discrete",
            "randomize": False,
            "kwargs": {"image": True},
        },
        seed=0,
    )
    assert env.observation_space.shape == (3, 8, 8)  # HWC delivered as CHW
    assert env.reset(seed=0)[0].shape == (3, 8, 8)


def test_unsupported_spaces_are_rejected_clearly():
    base = {
        "setting": "single",
        "obs": "state",
        "action_mode": "discrete",
        "randomize": False,
        "kwargs": {},
    }
    with pytest.raises(EnvSpaceError, match="observation space"):
        make_env({**base, "name": "Blackjack-v1"}, seed=0)  # Tuple observations
    with pytest.raises(EnvSpaceError, match="action space"):
        make_env({**base, "name": "training.fakes:MultiDiscreteLine"}, seed=0)


def test_discrete_actions_with_an_offset_are_seen_zero_based():
    env_cfg = {
        "name": "training.fakes:ShiftedLine",
        "setting": "single",
        "obs": "state",
        "action_mode": "discrete",
        "randomize": False,
        "kwargs": {},
    }
    env = make_env(env_cfg, seed=0)
    assert env.action_space.n == 2 and env.action_space.start == 0
    env.reset(seed=0)
    assert env.step(1)[0][0] > 0  # agent action 1 -> env action 6 -> right


def test_parallel_vector_env(tmp_path):
    cfg = _cfg(steps=200)
    cfg.env.parallel = True
    out = train(cfg, tmp_path, agent_factory=FakeAgent, progress=False)
    assert out["env_steps"] == 200


@pytest.mark.parametrize("env", ["CartPole-v1", "Pendulum-v1"])  # Discrete and Box actions
def test_real_agent_trains_on_gymnasium_envs(tmp_path, env):
    cfg = make_config(
        "gas_dreamerv3",
        "debug",
        {
            "env": {"name": env},
            "train": {
                "steps": 300,
                "prefill_random": 200,
                "eval_episodes": 1,
                "log_every": 100,
                "train_ratio": 32.0,
            },
        },
    )
    out = train(cfg, tmp_path, progress=False)
    assert out["env_steps"] == 300 and out["updates"] == 100 * 32 // 128
    lines = read_metrics(tmp_path / "metrics.jsonl")
    assert any("train/wm/loss" in m for m in lines)
    assert any("eval/return" in m for m in lines)


def test_eval_step_checkpoints_can_be_kept_for_reports(tmp_path):
    cfg = _cfg(steps=500, checkpoint_every=100, keep_checkpoints=1, keep_eval_checkpoints=True)
    train(cfg, tmp_path, agent_factory=FakeAgent, progress=False)
    names = sorted(p.name for p in (tmp_path / "checkpoints").glob("ckpt_*.pt"))
    assert names == ["ckpt_0000000200.pt", "ckpt_0000000400.pt", "ckpt_0000000500.pt"]
    # Replay files cover the newest checkpoint, whatever older ones are kept.
    out = train(
        _cfg(steps=600, checkpoint_every=100, keep_checkpoints=1, keep_eval_checkpoints=True),
        tmp_path,
        agent_factory=FakeAgent,
        progress=False,
    )
    assert out["env_steps"] == 600


def _keydoor_cfg(**train_kw):
    """KeyDoor (it has an oracle_action()) on 2 envs, no evaluation or periodic checkpoints."""
    t = {"eval_every": 10_000, "eval_episodes": 0, "checkpoint_every": 10_000, "replay_chunk": 64}
    t.update(train_kw)
    env = {"name": "s2hwm/KeyDoor-v0", "obs": "state", "num_envs": 2}
    return make_config("gas_dreamerv3", "debug", {"env": env, "train": t})


def test_oracle_prefill_uses_an_envs_oracle_action(tmp_path):
    # KeyDoor has oracle_action(): every prefill episode is the expert's (shortest, successful).
    cfg = _keydoor_cfg(steps=120, prefill_random=0, prefill_oracle=120, log_every=10)
    train(cfg, tmp_path, agent_factory=FakeAgent, progress=False)
    lines = read_metrics(tmp_path / "metrics.jsonl")
    lengths = [x["episode/length"] for x in lines if "episode/length" in x]
    success = [x["episode/success"] for x in lines if "episode/success" in x]
    assert len(lengths) >= 10
    assert set(lengths) == {7} and set(success) == {1.0}  # key 0, start 2, door 5: 2 + 5 steps


class _RewardCounter(FakeAgent):
    """Records each batch's rewarded steps per sequence `[B]` and its demo mask `[B, T]`."""

    seen: list[np.ndarray] = []
    demo: list[np.ndarray] = []

    def train_step(self, batch):
        _RewardCounter.seen.append((batch["reward"] > 0).sum(1).numpy())
        _RewardCounter.demo.append(batch["demo"].numpy())
        return super().train_step(batch)


@pytest.mark.parametrize("fraction", [0.0, 0.5])
def test_oracle_fraction_draws_that_share_of_each_batch_from_the_oracle_steps(tmp_path, fraction):
    # KeyDoor's expert succeeds every 7 steps, so a 16-step window of its steps holds >= 2
    # rewards; the random prefill and the fake agent's random steps rarely reach the door.
    cfg = _keydoor_cfg(
        steps=1400,
        prefill_random=600,
        prefill_oracle=200,
        oracle_fraction=fraction,
        train_ratio=32.0,
    )
    _RewardCounter.seen, _RewardCounter.demo = [], []
    train(cfg, tmp_path, agent_factory=_RewardCounter, progress=False)
    seen = np.stack(_RewardCounter.seen)  # [updates, B]
    demo = np.stack(_RewardCounter.demo)  # [updates, B, T]: rows of steps 600..799
    assert len(seen) == int(600 * 32 / 128)
    if fraction:
        assert (seen[:, :4] >= 2).all()  # the first half: oracle windows
        assert (seen[:, 4:] >= 2).mean() < 0.5  # the rest uniform over 1400 mostly random steps
        assert demo[:, :4].all()
    else:
        assert (seen >= 2).mean() < 0.5
    # Uniform windows reach the oracle steps now and then (~15% of 16-step windows over
    # 1400 steps), and the mask marks those rows only.
    rest = demo[:, 4:]
    assert 0 < rest.mean() < 0.5 and not rest.all(-1).all()


def test_prefill_oracle_eps_mixes_random_actions_into_the_demonstrations(tmp_path):
    # KeyDoor's expert alone: every episode 7 steps and successful; with half the steps
    # random, episodes take longer (a random step never shortens the shortest path).
    cfg = _keydoor_cfg(steps=400, prefill_random=0, prefill_oracle=400, prefill_oracle_eps=0.5)
    train(cfg, tmp_path, agent_factory=FakeAgent, progress=False)
    lines = read_metrics(tmp_path / "metrics.jsonl")
    lengths = [x["episode/length"] for x in lines if "episode/length" in x]
    assert len(lengths) >= 5 and min(lengths) >= 7 and np.mean(lengths) > 9


def test_oracle_prefill_without_an_oracle_warns_and_acts_randomly(tmp_path, capsys):
    cfg = _cfg(steps=150, prefill_random=0, prefill_oracle=150)
    train(cfg, tmp_path, agent_factory=FakeAgent, progress=False)
    err = capsys.readouterr().err
    assert "has no oracle_action()" in err and "150 oracle prefill steps" in err


def test_oracle_prefill_with_box_actions(tmp_path):
    # A user's continuous-action env with its own oracle_action(): arrays pass through as float.
    cfg = _cfg(
        env="training.fakes:BoxLineWithOracle", steps=60, prefill_random=0, prefill_oracle=60
    )
    train(cfg, tmp_path, agent_factory=FakeAgent, progress=False)
    lines = read_metrics(tmp_path / "metrics.jsonl")
    assert {x["episode/success"] for x in lines if "episode/success" in x} == {1.0}


def test_a_run_directory_takes_one_training_process_at_a_time(tmp_path):
    """A second process (here: a second lock) on a directory in use gets a clear error naming
    the holder's pid; once the first releases (or dies: the kernel drops a flock), it works."""
    import os

    from s2hwm.training.run_dir import RunDirLocked, RunLock

    first = RunLock(tmp_path)
    first.acquire()
    assert (tmp_path / ".lock").read_text().strip() == str(os.getpid())
    with pytest.raises(RunDirLocked, match=f"in use by a live process \\(pid {os.getpid()}\\)"):
        RunLock(tmp_path).acquire()
    first.release()
    again = RunLock(tmp_path)
    again.acquire()
    again.release()


def test_the_lock_of_a_killed_process_does_not_block_a_resume(tmp_path):
    import subprocess
    import sys

    code = (
        "import sys, time; from s2hwm.training.run_dir import RunLock; "
        f"lock = RunLock({str(tmp_path)!r}); lock.acquire(); "
        "print('held', flush=True); time.sleep(60)"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        from s2hwm.training.run_dir import RunDirLocked, RunLock

        with pytest.raises(RunDirLocked):
            RunLock(tmp_path).acquire()
    finally:
        proc.kill()
        proc.wait()
    lock = RunLock(tmp_path)
    lock.acquire()  # SIGKILL released it
    lock.release()


def test_progress_bar_starts_afresh_when_training_starts(tmp_path, capsys):
    # Two bars: "prefill", then "train" from the first training step, so the rate and the ETA
    # shown during training are not the far faster prefill's.
    cfg = _cfg(steps=300, prefill_random=100, eval_episodes=0)
    train(cfg, tmp_path, agent_factory=FakeAgent, progress=True)
    err = capsys.readouterr().err
    assert "prefill:" in err and "train:" in err
    assert err.index("prefill:") < err.index("train:")
    assert "train: 100%" in err.replace("\r", "\n")


def test_evaluation_with_a_sampled_posterior_reproduces_and_keeps_the_training_rng():
    """run_episodes seeds the agent's draws per wave: the same summary twice, and torch's
    global generator continues as if no evaluation had run."""
    from s2hwm.agents import make_agent
    from s2hwm.config import make_config
    from s2hwm.envs.toy import KeyDoor
    from s2hwm.training.evaluate import run_episodes

    cfg = make_config("s2hwm", "debug", {"train": {"eval_posterior": "sample"}})
    env = KeyDoor()
    torch.manual_seed(0)
    agent = make_agent(cfg, env.observation_space, env.action_space)
    torch.manual_seed(5)
    expected = torch.rand(3)
    torch.manual_seed(5)
    first, rec1 = run_episodes(agent, lambda i: KeyDoor(), 3, seed=100, batch=2)
    assert torch.equal(torch.rand(3), expected)
    second, rec2 = run_episodes(agent, lambda i: KeyDoor(), 3, seed=100, batch=2)
    assert first["returns"] == second["returns"] and first["lengths"] == second["lengths"]
    for a, b in zip(rec1["action"], rec2["action"]):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    codes = [e["code"] for ep in rec1["extras"] for e in ep]
    assert len(codes) > 0  # the hierarchy's extras are recorded at every step
