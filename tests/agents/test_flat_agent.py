import io

import gymnasium as gym
import numpy as np
import pytest
import torch

from s2hwm.agents import DreamerAgent, make_agent
from s2hwm.config import make_config

IMG = gym.spaces.Box(0, 255, (3, 64, 64), "uint8")
VEC = gym.spaces.Box(-10, 10, (6,), "float32")
DISC = gym.spaces.Discrete(9)
BOX = gym.spaces.Box(-2.0, 2.0, (3,), "float32")

METRICS = {
    "wm/loss",
    "wm/kl",
    "wm/reward_loss",
    "wm/cont_loss",
    "actor/entropy",
    "actor/loss",
    "critic/loss",
    "ret/mean",
    "ret/scale",
    "wm/grad_norm",
}


def agent_for(method="gas_dreamerv3", obs=VEC, act=DISC, **over):
    torch.manual_seed(0)
    overrides = {"actor_critic": {"horizon": 4}, **over}
    return make_agent(make_config(method, "debug", overrides), obs, act)


def batch(obs, act, B=3, T=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    if obs is IMG:
        o = torch.randint(0, 256, (B, T, 3, 64, 64), dtype=torch.uint8, generator=g)
    else:
        o = torch.randn(B, T, 6, generator=g)
    if isinstance(act, gym.spaces.Discrete):
        a = torch.randint(0, act.n, (B, T), generator=g)
    else:
        a = torch.rand(B, T, 3, generator=g) * 4 - 2
    is_first = torch.zeros(B, T, dtype=torch.bool)
    is_first[:, 0] = True
    is_terminal = torch.zeros(B, T, dtype=torch.bool)
    is_terminal[0, -1] = True
    return {
        "obs": o,
        "action": a,
        "reward": torch.rand(B, T, generator=g),
        "is_first": is_first,
        "is_terminal": is_terminal,
        "is_last": is_terminal.clone(),
    }


@pytest.mark.parametrize("method", ["gas_dreamerv3", "s2hwm_flat", "dreamerv2"])
def test_train_step_metrics_and_policy(method):
    agent = agent_for(method, IMG)
    assert isinstance(agent, DreamerAgent)
    m = agent.train_step(batch(IMG, DISC))
    assert METRICS <= set(m) and all(np.isfinite(list(m.values())))
    if method == "s2hwm_flat":
        assert "wm/gate_open" in m and "imag/gate_open" in m
    state = agent.initial_state(2)
    obs = np.zeros((2, 3, 64, 64), np.uint8)
    a, state, extras = agent.policy(obs, np.array([True, True]), state, mode="train")
    assert a.shape == (2,) and a.dtype == np.int64 and ((a >= 0) & (a < 9)).all()
    assert ("gate" in extras) == (method == "s2hwm_flat")
    if "gate" in extras:
        assert extras["gate"].shape == (2, 16)
    torch.manual_seed(0)  # the eval posterior is sampled (train.eval_posterior)
    a1, _, _ = agent.policy(obs, np.array([False, False]), state, mode="eval")
    torch.manual_seed(0)
    a2, _, _ = agent.policy(obs, np.array([False, False]), state, mode="eval")
    assert np.array_equal(a1, a2)


def test_continuous_actions_dynamics_backprop():
    agent = agent_for("gas_dreamerv3", VEC, BOX)
    assert not agent.ac.reinforce
    before = [p.detach().clone() for p in agent.ac.actor.parameters()]
    m = agent.train_step(batch(VEC, BOX))
    assert np.isfinite(m["actor/loss"]) and m["actor/grad_norm"] > 0
    assert any(not torch.equal(b, p) for b, p in zip(before, agent.ac.actor.parameters()))
    a, _, _ = agent.policy(np.zeros((2, 6), np.float32), np.array([True, True]), None)
    assert a.shape == (2, 3) and a.dtype == np.float32 and (np.abs(a) <= 2.0).all()


def test_actor_critic_update_changes_weights_and_slow_critic():
    agent = agent_for("gas_dreamerv3", VEC)
    b = batch(VEC, DISC)
    b["reward"] = torch.ones_like(b["reward"])
    slow0 = [p.clone() for p in agent.ac.slow_critic.parameters()]
    for _ in range(3):
        m = agent.train_step(b)
    assert m["actor/grad_norm"] > 0 and m["critic/grad_norm"] > 0
    assert any(not torch.equal(a, b) for a, b in zip(slow0, agent.ac.slow_critic.parameters()))
    assert agent.updates.item() == 3


def test_save_load_round_trip_gives_identical_outputs():
    a1 = agent_for("s2hwm_flat", VEC)
    b = batch(VEC, DISC)
    a1.train_step(b)
    buf = io.BytesIO()
    torch.save(a1.save_state(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    a2 = agent_for("s2hwm_flat", VEC)
    a2.load_state(state)
    assert a2.ac.retnorm.hi.item() == a1.ac.retnorm.hi.item()
    obs = np.random.default_rng(0).normal(size=(2, 6)).astype(np.float32)
    first = np.array([True, True])
    torch.manual_seed(1)  # the eval posterior is sampled (train.eval_posterior)
    o1 = a1.policy(obs, first, None, mode="eval")
    torch.manual_seed(1)
    o2 = a2.policy(obs, first, None, mode="eval")
    assert np.array_equal(o1[0], o2[0])
    assert torch.equal(o1[1]["latent"]["deter"], o2[1]["latent"]["deter"])
    torch.manual_seed(7)
    m1 = a1.train_step(b)
    torch.manual_seed(7)
    m2 = a2.train_step(b)
    assert m1 == m2  # same weights, optimiser moments and normaliser


def test_bf16_precision_runs():
    agent = agent_for("s2hwm_flat", IMG, train={"precision": "bf16"})
    m = agent.train_step(batch(IMG, DISC))
    assert np.isfinite(m["wm/loss"])


def test_hierarchy_hook_dispatches():
    cfg = make_config("s2hwm", "debug")
    try:
        agent = make_agent(cfg, VEC, DISC)
    except (ImportError, NotImplementedError):
        pytest.skip("hierarchical agent not available")
    assert not isinstance(agent, DreamerAgent)


@pytest.mark.parametrize("method", ["gas_dreamerv3", "s2hwm"])
def test_checkpoints_carry_a_version_and_refuse_other_formats(method):
    """Both agents write one format: version, agent class, model, optimisers. An older layout
    (no version) or another agent's checkpoint is refused with a message saying why."""
    from s2hwm.agents.base import CHECKPOINT_VERSION, Agent, CheckpointVersionError

    agent = agent_for(method, VEC)
    assert isinstance(agent, Agent)
    state = agent.save_state()
    assert state["version"] == CHECKPOINT_VERSION and state["agent"] == type(agent).__name__
    assert set(state["optimizers"]) >= {"wm", "actor", "critic"}
    with pytest.raises(CheckpointVersionError, match="version None.*reads version"):
        agent.load_state({"model": state["model"], "opt_wm": {}})
    other = agent_for("s2hwm" if method == "gas_dreamerv3" else "gas_dreamerv3", VEC)
    with pytest.raises(CheckpointVersionError, match="agent"):
        other.load_state(state)
    weights = {k: v for k, v in state.items() if k != "optimizers"}
    agent_for(method, VEC).load_state(weights, weights_only=True)  # weights only: no optimisers


def test_non_finite_metrics_stop_the_update():
    agent = agent_for("gas_dreamerv3", VEC)
    with pytest.raises(FloatingPointError, match="wm/x"):
        agent.finish({"wm/x": float("nan"), "wm/y": 1.0})


def test_imagination_starts_are_distinct_rows_of_the_batch_with_their_continuation():
    from s2hwm.agents.base import imagination_starts

    B, T = 3, 6
    post = {"deter": torch.arange(B * T, dtype=torch.float32).reshape(B, T, 1)}
    is_terminal = torch.zeros(B, T, dtype=torch.bool)
    is_terminal[1, 2] = True  # row 8
    start, cont, idx = imagination_starts(post, is_terminal, 0)
    assert start["deter"].shape == (18, 1) and cont.sum() == 17  # 0: every state
    assert idx.tolist() == list(range(18))
    torch.manual_seed(0)
    start, cont, idx = imagination_starts(post, is_terminal, 12)
    rows = start["deter"][:, 0].long()
    assert len(set(rows.tolist())) == 12  # without replacement
    assert rows.tolist() == idx.tolist()  # the index names the flattened B x T position
    np.testing.assert_array_equal(cont.numpy(), (rows != 8).float().numpy())
    assert imagination_starts(post, is_terminal, 100)[0]["deter"].shape[0] == 18


def test_imagination_starts_leave_out_the_states_exclude_marks():
    from s2hwm.agents.base import imagination_starts

    B, T = 4, 5
    post = {"deter": torch.arange(B * T, dtype=torch.float32).reshape(B, T, 1)}
    is_terminal = torch.zeros(B, T, dtype=torch.bool)
    exclude = torch.zeros(B, T, dtype=torch.bool)
    exclude[:2] = True  # rows 0-9, e.g. demonstration windows
    start, _, idx = imagination_starts(post, is_terminal, 0, exclude)
    assert idx.tolist() == list(range(10, 20))
    torch.manual_seed(0)
    start, _, idx = imagination_starts(post, is_terminal, 6, exclude)
    assert len(set(idx.tolist())) == 6 and min(idx.tolist()) >= 10
    assert start["deter"][:, 0].long().tolist() == idx.tolist()
    # Nothing left (replay holds demonstrations only): every state.
    _, _, idx = imagination_starts(post, is_terminal, 0, torch.ones(B, T, dtype=torch.bool))
    assert idx.tolist() == list(range(20))


@pytest.mark.parametrize("method", ["gas_dreamerv3", "s2hwm"])
def test_imag_starts_sets_how_many_states_imagination_starts_from(method):
    agent = agent_for(method, actor_critic={"horizon": 4, "imag_starts": 5})
    owner = agent.ac if method == "gas_dreamerv3" else agent
    seen = []
    original = owner.imagine

    def recording(*args, **kwargs):
        start = args[-1] if method == "gas_dreamerv3" else args[0]
        seen.append(start["deter"].shape[0])
        return original(*args, **kwargs)

    owner.imagine = recording
    metrics = agent.train_step(batch(VEC, DISC))
    assert seen == [5] and all(np.isfinite(v) for v in metrics.values())


@pytest.mark.parametrize("method", ["gas_dreamerv3", "s2hwm"])
def test_repval_adds_the_replay_value_loss_to_the_critic_only(method):
    data = batch(VEC, DISC)
    plain = agent_for(method).train_step(data)
    assert "critic/replay_loss" not in plain
    agent = agent_for(method, actor_critic={"horizon": 4, "repval": 0.3})
    metrics = agent.train_step(data)
    assert metrics["critic/replay_loss"] > 0 and np.isfinite(metrics["critic/replay_return"])
    # Same seed, same batch: the world model and actor see the same losses either way.
    assert metrics["wm/loss"] == pytest.approx(plain["wm/loss"])
    assert metrics["critic/loss"] != pytest.approx(plain["critic/loss"])


@pytest.mark.parametrize("method", ["gas_dreamerv3", "s2hwm"])
def test_demo_starts_false_imagines_from_the_agents_own_rows_only(method):
    data = batch(VEC, DISC, B=4)
    data["demo"] = torch.zeros(4, 6, dtype=torch.bool)
    data["demo"][:3] = True  # three demonstration windows, one of the agent's
    for demo_starts, want in ((True, 24), (False, 6)):
        agent = agent_for(method, actor_critic={"horizon": 4, "demo_starts": demo_starts})
        owner = agent.ac if method == "gas_dreamerv3" else agent
        seen, original = [], owner.imagine

        def recording(*args, _original=original, seen=seen, **kwargs):
            start = args[-1] if method == "gas_dreamerv3" else args[0]
            seen.append(start["deter"].shape[0])
            return _original(*args, **kwargs)

        owner.imagine = recording
        agent.train_step(data)
        assert seen == [want]


@pytest.mark.parametrize("method", ["gas_dreamerv3", "s2hwm"])
def test_eval_posterior_sample_draws_the_latent_and_mode_takes_the_argmax(method):
    """train.eval_posterior: "mode" acts on the argmax latent in eval mode (the same latent on
    every call); "sample" draws it as training does, reproducibly under one seed."""
    obs = np.random.default_rng(0).normal(size=(8, 6)).astype(np.float32)
    first = np.ones(8, bool)
    latents = {}
    for choice in ("mode", "sample"):
        agent = agent_for(method, train={"eval_posterior": choice})
        runs = []
        for seed in (1, 1, 2):
            torch.manual_seed(seed)
            state = agent.policy(obs, first, None, mode="eval")[1]
            runs.append(state["latent"]["stoch"])
        latents[choice] = runs
        assert torch.equal(runs[0], runs[1])
        z = runs[0].view(8, -1, agent.cfg.world_model.classes)
        assert torch.equal(z.sum(-1), torch.ones_like(z.sum(-1)))  # one-hot either way
    assert torch.equal(latents["mode"][0], latents["mode"][2])
    assert not torch.equal(latents["sample"][0], latents["sample"][2])


def test_eval_posterior_is_checked():
    with pytest.raises(Exception, match="eval_posterior"):
        make_config("gas_dreamerv3", "debug", {"train": {"eval_posterior": "argmax"}})
