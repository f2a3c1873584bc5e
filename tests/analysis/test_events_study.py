"""The event study (`s2hwm events`, s2hwm.analysis.events_study): its measures on hand-made
episodes with known answers, a tiny end-to-end run on KeyDoor, and bad inputs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from s2hwm.analysis.alignment import (
    boundary_alignment,
    boundary_precision,
    episode_precision,
    near_changes,
    transition_alignment,
)
from s2hwm.analysis.events_study import (
    boundary_masks,
    collect_episodes,
    evaluate_gates,
    mean_over_seeds,
    oracle_of,
)
from s2hwm.cli import main
from s2hwm.config import EventsConfig


def _mask(length, steps):
    b = np.zeros(length, bool)
    b[list(steps)] = True
    return b


KEYDOOR = ["key"] * 3 + ["door"] * 7  # pickup at step 3; steps 1..5 are near it


def test_precision_and_its_chance_on_one_change():
    assert near_changes(KEYDOOR).tolist() == _mask(10, [1, 2, 3, 4, 5]).tolist()
    # Boundaries at 3 (near) and 8 (not): precision 1/2; a random step >= 1 is near w.p. 5/9.
    p = boundary_precision([(KEYDOOR, _mask(10, [0, 3, 8]))])
    assert (p.precision, p.boundaries) == (0.5, 2) and p.chance == pytest.approx(5 / 9)
    # Window edges: 5 = change + 2 is near, 6 is not; window 0 keeps the change step only.
    assert boundary_precision([(KEYDOOR, _mask(10, [5]))]).precision == 1.0
    assert boundary_precision([(KEYDOOR, _mask(10, [6]))]).precision == 0.0
    p0 = boundary_precision([(KEYDOOR, _mask(10, [3, 4]))], window=0)
    assert p0.precision == 0.5 and p0.chance == pytest.approx(1 / 9)


def test_step_0_never_counts_and_no_boundaries_is_undefined():
    # A boundary at step 0 only (every episode start): no boundary counted, precision nan.
    p = boundary_precision([(KEYDOOR, _mask(10, [0]))])
    assert p.boundaries == 0 and np.isnan(p.precision) and np.isnan(p.chance)
    assert boundary_alignment([(KEYDOOR, _mask(10, [0]))]).hit == 0.0
    # A change at step 1: its window is clipped at step 1 (step 0 is not near).
    phases = ["a", "b", "b", "b", "b", "b"]
    assert near_changes(phases).tolist() == [False, True, True, True, False, False]
    assert episode_precision(phases, _mask(6, [0, 1]), 2) == (1, 1, 3 / 5)


def test_no_phase_changes_and_boundaries_on_the_last_step():
    flat = ["key"] * 10
    # No phase change: every boundary misses, chance 0; recall has nothing to count.
    p = boundary_precision([(flat, _mask(10, [0, 4, 9]))])
    assert (p.precision, p.chance, p.boundaries) == (0.0, 0.0, 2)
    assert boundary_alignment([(flat, _mask(10, [4]))]).changes == 0
    # A change on the last step: a boundary there hits it (recall and precision).
    late = ["key"] * 9 + ["door"]
    assert boundary_alignment([(late, _mask(10, [9]))]).hit == 1.0
    p = boundary_precision([(late, _mask(10, [0, 9]))])
    assert p.precision == 1.0 and p.chance == pytest.approx(3 / 9)  # steps 7, 8, 9
    # Pooled over episodes, each episode's chance weighted by its boundary count.
    p = boundary_precision([(KEYDOOR, _mask(10, [3, 8])), (late, _mask(10, [9]))])
    assert p.precision == pytest.approx(2 / 3)
    assert p.chance == pytest.approx((2 * 5 / 9 + 3 / 9) / 3)


def test_recall_per_transition():
    a = ["s", "s", "g", "g", "g", "g", "l", "l", "l", "l", "r", "r"]  # changes at 2, 6, 10
    b = ["s", "s", "s", "s", "l", "l", "l", "l", "l", "l", "l", "l"]  # change at 4
    out = transition_alignment([(a, _mask(12, [0, 2])), (b, _mask(12, [0, 11]))])
    assert list(out) == ["s -> g", "-> g", "g -> l", "-> l", "l -> r", "-> r", "s -> l"]
    assert out["s -> g"].hit == 1.0 and out["g -> l"].hit == 0.0
    assert out["-> l"].changes == 2 and out["-> l"].hit == 0.0
    assert out["s -> l"].changes == 1


def test_boundary_masks_and_rates_from_gates():
    ev = EventsConfig(manager_min_gap=4, manager_max_gap=32, etm_max_len=32)
    gates = np.zeros((10, 2), np.float32)
    gates[[5, 7], 0] = 1.0  # two events two steps apart: the manager takes the first only
    masks = boundary_masks(gates, ev)
    assert np.flatnonzero(masks["gate"]).tolist() == [5, 7]
    assert np.flatnonzero(masks["manager"]).tolist() == [0, 5]
    assert np.flatnonzero(masks["etm"]).tolist() == [0, 5, 7]
    # An event at step 3 comes 3 steps after the start, inside the minimum gap of 4.
    early = np.zeros((10, 2), np.float32)
    early[3, 1] = 1.0
    assert np.flatnonzero(boundary_masks(early, ev)["manager"]).tolist() == [0]
    out = evaluate_gates([gates], [KEYDOOR], ev)
    assert out["steps"] == 9 and out["phase_changes"] == 1
    assert out["context_change_rate"] == pytest.approx(2 / 9)
    assert out["gate_open"] == pytest.approx(2 / 18)
    assert out["manager_rate"] == pytest.approx(1 / 9)
    assert out["etm_rate"] == pytest.approx(2 / 9)
    assert out["manager"]["recall"] == 1.0 and out["manager"]["precision"] == 1.0
    assert out["gate"]["precision"] == 0.5 and out["gate"]["boundaries"] == 2
    assert out["gate"]["precision_chance"] == pytest.approx(5 / 9)
    assert out["gate"]["transitions"]["key -> door"]["changes"] == 1
    mean = mean_over_seeds([out, {**out, "context_change_rate": 0.0}])
    assert mean["context_change_rate"] == pytest.approx(1 / 9)
    assert mean["manager"]["recall"] == 1.0


def test_oracle_episodes_follow_the_replay_row_convention():
    from s2hwm.envs.toy import KeyDoor

    env = KeyDoor(length=6, start=0, door=1, key=5, hide_key=True)
    (ep,) = collect_episodes(env, 1, 0.0, np.random.default_rng(0), 0)
    # The pure oracle: right to the key (5 steps), left to the door (4 steps).
    assert ep["action"].tolist() == [1] * 5 + [0] * 4 + [0]
    assert ep["phase"].tolist() == ["key"] * 5 + ["door"] * 5
    assert ep["is_first"].tolist() == [True] + [False] * 9
    assert ep["is_terminal"][-1] and ep["reward"][-1] == 1.0 and ep["obs"][:, -1].max() == 0.0


def test_an_env_without_an_oracle_is_named():
    import gymnasium as gym

    env = gym.make("CartPole-v1")
    with pytest.raises(ValueError, match="'CartPole-v1' has no oracle_action"):
        oracle_of(env, "CartPole-v1")


def test_bad_seeds_and_envs_exit_2_naming_the_value(tmp_path, capsys):
    assert main(["events", "--env", "key_door", "--seeds", "a,b", "--out", str(tmp_path)]) == 2
    assert "'a' is not an integer" in capsys.readouterr().err
    args = ["events", "--env", "CartPole-v1", "--seeds", "0", "--updates", "1"]
    assert main([*args, "--out", str(tmp_path)]) == 2
    assert "'CartPole-v1' has no oracle_action" in capsys.readouterr().err


def test_the_command_on_hidden_keydoor(tmp_path, capsys):
    out = tmp_path / "events"
    layout = ["env.kwargs.length=6", "env.kwargs.start=0", "env.kwargs.door=1", "env.kwargs.key=5"]
    sets = [x for kv in [*layout, "env.kwargs.hide_key=true"] for x in ("--set", kv)]
    args = ["events", "--env", "key_door", "--seeds", "3", "--episodes", "8", "--updates", "5"]
    assert main([*args, "--eval-episodes", "4", "--out", str(out), "--quiet", *sets]) == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("event_rate", "recall", "precision", "recall_chance", "precision_chance"):
        assert key in last
    assert 0.0 <= last["event_rate"] <= 1.0 and 0.0 <= last["recall_chance"] <= 1.0
    summary = json.loads((out / "summary.json").read_text())
    (row,) = summary["seeds"]
    assert row["seed"] == 3 and row["episodes"] == 4 and row["phase_changes"] == 4
    assert row["updates"] == 5 and summary["env"]["kwargs"]["hide_key"] is True
    assert summary["headline"]["recall"] == last["recall"]
    table = (out / "events.md").read_text()
    assert "s2hwm events" in table and "| 3 |" in table and "key -> door" in table
    assert (out / "episodes_seed3.png").stat().st_size > 1000


def test_the_command_on_a_run_directory(tmp_path, capsys):
    from s2hwm.config import make_config
    from s2hwm.training.loop import Trainer

    over = {
        "env": {"name": "key_door"},
        "seed": 2,
        "train": {"steps": 120, "prefill_random": 100, "train_ratio": 16.0, "eval_episodes": 0},
    }
    Trainer(make_config("s2hwm", "debug", over), tmp_path / "run", progress=False).run()
    out = tmp_path / "events"
    args = ["events", "--run", str(tmp_path / "run"), "--eval-episodes", "3", "--quiet"]
    assert main([*args, "--out", str(out), "--set", "events.manager_max_gap=4"]) == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert "recall" in last and last["seeds"] == 1
    (row,) = json.loads((out / "summary.json").read_text())["seeds"]
    assert row["seed"] == 2 and row["method"] == "s2hwm" and row["updates"] == 0
    assert row["manager_rate"] > 0.15  # the max gap set to 4: a boundary every 4 steps at least
    assert (out / "episodes_run0.png").exists()
    assert main([*args, "--out", str(out), "--set", "world_model.lambda_sparse=1"]) == 2
    assert "only events.*" in capsys.readouterr().err


def test_a_seed_reproduces():
    from s2hwm.analysis.events_study import StudySettings, study_seed
    from s2hwm.config import make_config

    cfg = make_config("s2hwm", "debug", {"env": {"name": "key_door"}})
    settings = StudySettings(episodes=6, eval_episodes=3, updates=4)
    a, plots_a = study_seed(cfg, 1, settings)
    b, plots_b = study_seed(cfg, 1, settings)
    assert a["final"] == b["final"] and a["manager"] == b["manager"]
    for x, y in zip(plots_a, plots_b):
        np.testing.assert_array_equal(x["gate"], y["gate"])
