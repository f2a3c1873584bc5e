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
    # The run's own ETM predicts across events, and its bootstraps meet Monte-Carlo returns.
    assert len(row["event_prediction"]["etm_norm"]) == 5
    boot = row["bootstrap"]
    assert boot["episodes"] == 3 and boot["steps"] > 3
    assert set(boot) >= {"b_short", "b_event", "b_m"} and boot["b_m"]["mae"] >= 0
    assert "B_event" in (out / "events.md").read_text()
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


# ---- k-event prediction (ETM vs the open-loop prior) ---------------------------------------------
def _tiny_models():
    import gymnasium as gym
    import torch

    from s2hwm.config import make_config
    from s2hwm.events.etm import build_etm
    from s2hwm.world_model.world_model import WorldModel

    cfg = make_config("s2hwm", "debug", {"env": {"name": "key_door"}})
    torch.manual_seed(0)
    obs = gym.spaces.Box(-1, 1, (4,), np.float32)
    wm = WorldModel(cfg.world_model, obs, gym.spaces.Discrete(3)).eval()
    return cfg, wm, build_etm(cfg).eval()


def _posterior(wm, length, open_steps):
    """A random posterior-like state sequence [L, ...] whose gates open at `open_steps`."""
    import torch

    state = wm.rssm.initial(length)
    post = {k: torch.randn_like(v) for k, v in state.items()}
    z = torch.zeros(length, wm.rssm.stoch, wm.rssm.classes)
    z.scatter_(-1, torch.randint(0, wm.rssm.classes, (length, wm.rssm.stoch, 1)), 1.0)
    post["stoch"] = z.flatten(-2)
    post["gate"] = torch.zeros(length, wm.rssm.msize)
    post["gate"][list(open_steps), 0] = 1.0
    return post


def test_k_event_errors_chain_the_etm_and_roll_the_prior_under_the_recorded_actions():
    import torch

    from s2hwm.analysis.event_prediction import errors_from_episodes

    cfg, wm, etm = _tiny_models()
    cfg.events.etm_max_len = 100
    L = 20
    post = _posterior(wm, L, [4, 9, 15])  # boundaries 0 (episode start), 4, 9, 15
    actions = torch.nn.functional.one_hot(torch.randint(0, 3, (L,)), 3).float()
    etm_err, rssm_err = errors_from_episodes(wm, etm, [post], [actions], cfg.events, 5)
    assert etm_err.shape == rssm_err.shape == (3, 5)  # 3 starts (0, 4, 9) with a next boundary
    # Start 0 has 3 boundaries ahead, start 9 one; the rest is nan.
    assert np.isfinite(etm_err).sum(1).tolist() == [3, 2, 1]
    assert np.isfinite(rssm_err).sum(1).tolist() == [3, 2, 1]
    # The prior from step 4 under actions 4..8 reaches step 9: the first RSSM error of start 4.
    with torch.no_grad():
        state = {k: v[4:5] for k, v in post.items() if k in wm.rssm.initial(1)}
        for t in range(4, 9):
            state = wm.img_step(state, actions[t : t + 1], sample=False)
        expected = ((state["stoch"][0] - post["stoch"][9]) ** 2).mean().item()
        chain = etm.chain(post["stoch"][4:5], post["context"][4:5], 2)["z"][:, 0]
        etm_expected = ((chain - post["stoch"][[9, 15]]) ** 2).mean(-1).numpy()
    assert rssm_err[1, 0] == pytest.approx(expected, rel=1e-5)
    np.testing.assert_allclose(etm_err[1, :2], etm_expected, rtol=1e-5)


def test_k_event_errors_need_two_boundaries():
    import torch

    from s2hwm.analysis.event_prediction import NotAvailable, errors_from_episodes

    cfg, wm, etm = _tiny_models()
    cfg.events.etm_max_len = 100
    post = _posterior(wm, 10, [])  # the episode start only
    with pytest.raises(NotAvailable, match="fewer than two ETM boundaries"):
        errors_from_episodes(wm, etm, [post], [torch.zeros(10, 3)], cfg.events, 5)


def test_compare_normalises_each_model_by_its_own_one_event_error():
    from s2hwm.analysis.event_prediction import compare, quantiles

    etm = np.array([[1.0, 1.0, 1.0], [3.0, 1.0, np.nan]])  # one-event mean 2: flat
    rssm = np.array([[1.0, 2.0, 4.0], [1.0, 2.0, np.nan]])  # one-event mean 1: grows
    c = compare(etm, rssm)
    np.testing.assert_allclose(c["etm_norm"], [1.0, 0.5, 0.5])
    np.testing.assert_allclose(c["rssm_norm"], [1.0, 2.0, 4.0])
    np.testing.assert_allclose(c["ratio_norm"], [1.0, 0.25, 0.125])
    assert c["ratio_k2plus"] == pytest.approx((3 / 3 / 2) / (8 / 3))
    assert c["ratio_mse_k2plus"] == pytest.approx((3 / 3) / (8 / 3))
    assert c["count"] == [2, 2, 1]
    q = quantiles(np.array([[0.0, 1.0], [2.0, np.nan], [4.0, 3.0]]))
    np.testing.assert_allclose(q[:, 0], [1.0, 2.0, 3.0])
    assert (q >= 0).all()


def test_compare_is_not_available_when_a_one_event_error_is_zero():
    """An ETM that predicts a small deterministic task exactly has nothing to normalise by:
    the study records why for that seed instead of stopping (it did on KeyDoor seed 6)."""
    from s2hwm.analysis.event_prediction import NotAvailable, compare

    exact = np.array([[0.0, 0.0], [0.0, 0.5]])
    some = np.array([[1.0, 2.0], [1.0, 3.0]])
    with pytest.raises(NotAvailable, match="ETM's one-event error is 0.0"):
        compare(exact, some)
    with pytest.raises(NotAvailable, match="RSSM's one-event error is nan"):
        compare(some, np.full((2, 2), np.nan))


def test_the_study_trains_an_etm_and_writes_its_errors(tmp_path):
    from s2hwm.analysis.events_study import StudySettings, study_seed, write_outputs
    from s2hwm.config import make_config

    cfg = make_config("s2hwm", "debug", {"env": {"name": "key_door"}})
    cfg.events.manager_max_gap = cfg.events.etm_max_len = 3  # boundaries every 3 steps at least
    settings = StudySettings(episodes=6, eval_episodes=3, updates=3, etm_updates=2)
    row, plots = study_seed(cfg, 0, settings)
    assert row["etm_updates"] == 2 and "etm/loss" in row["final"]
    pred = row["event_prediction"]
    assert len(pred["etm_norm"]) == 5 and pred["etm_norm"][0] == pytest.approx(1.0)
    summary = write_outputs(tmp_path, [row], [plots], {"title": "t"})
    assert "event_prediction_errors" not in summary["seeds"][0]
    with np.load(tmp_path / "event_prediction.npz") as data:
        assert data["etm_error"].shape == data["rssm_error"].shape
        assert data["seed"].tolist() == [0] * len(data["etm_error"])
    assert (tmp_path / "event_prediction.png").stat().st_size > 1000
    assert "k>=2 ratio" in (tmp_path / "events.md").read_text()
    assert summary["headline"]["etm_rssm_ratio_k2plus"] is not None
    no_etm = study_seed(
        cfg, 0, StudySettings(episodes=6, eval_episodes=3, updates=3, etm_updates=0)
    )
    assert "event_prediction" not in no_etm[0]
    with pytest.raises(ValueError, match="etm_updates -1 < 0"):
        StudySettings(etm_updates=-1).check()


def test_monte_carlo_returns_and_agreement():
    from s2hwm.analysis.event_prediction import agreement, monte_carlo_returns

    np.testing.assert_allclose(monte_carlo_returns(np.array([0.0, 0.0, 1.0]), 0.5), [0.25, 0.5, 1])
    a = agreement(np.array([1.0, 2.0, 3.0]), np.array([2.0, 4.0, 6.0]))
    assert a["corr"] == pytest.approx(1.0) and a["mae"] == pytest.approx(2.0)
    assert a["bias"] == pytest.approx(-2.0)
    assert np.isnan(agreement(np.ones(3), np.arange(3.0))["corr"])  # a constant prediction


def test_a_killed_study_resumes_from_its_finished_seeds(tmp_path, capsys, monkeypatch):
    from s2hwm.analysis import events_study

    args = ["events", "--env", "key_door", "--episodes", "6", "--updates", "3", "--quiet"]
    args += ["--eval-episodes", "2", "--set", "events.etm_max_len=3"]
    fresh, resumed = tmp_path / "fresh", tmp_path / "resumed"
    assert main([*args, "--seeds", "0,1", "--out", str(fresh)]) == 0
    assert main([*args, "--seeds", "0", "--out", str(resumed)]) == 0  # stopped after seed 0
    assert (resumed / "seeds" / "seed0.json").is_file()
    calls = []
    real = events_study.study_seed
    monkeypatch.setattr(
        events_study,
        "study_seed",
        lambda cfg, seed, *a, **k: calls.append(seed) or real(cfg, seed, *a, **k),
    )
    assert main([*args, "--seeds", "0,1", "--out", str(resumed)]) == 0
    assert calls == [1]  # seed 0 was read back, not trained again
    a = json.loads((fresh / "summary.json").read_text())
    b = json.loads((resumed / "summary.json").read_text())
    timing = ("collect_s", "train_s", "etm_train_s")
    drop = lambda rows: [{k: v for k, v in r.items() if k not in timing} for r in rows]  # noqa: E731
    assert drop(a["seeds"]) == drop(b["seeds"]) and a["mean"] == b["mean"]
    assert (resumed / "episodes_seed0.png").is_file() and (
        resumed / "event_prediction.npz"
    ).is_file()
    capsys.readouterr()
    # Another study in the same folder is refused, naming the file.
    assert (
        main([*args[:-2], "--set", "events.etm_max_len=4", "--seeds", "0", "--out", str(resumed)])
        == 2
    )
    assert "seed0.json holds seed 0 of a different study" in capsys.readouterr().err
