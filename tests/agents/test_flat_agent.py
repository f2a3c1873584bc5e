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
    a1, _, _ = agent.policy(obs, np.array([False, False]), state, mode="eval")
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
    o1 = a1.policy(obs, first, None, mode="eval")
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


def test_cpu_agent_tunes_malloc_once():
    from s2hwm.agents.agent import keep_freed_memory

    first = keep_freed_memory()
    assert keep_freed_memory() == first  # idempotent; False only where libc is not glibc


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
@pytest.mark.parametrize("method", ["gas_dreamerv3", "s2hwm_flat"])
def test_imagination_without_feature_copies_is_the_same_update(method, precision, monkeypatch):
    """The flat actor reads imagination's feature buffer in place (policy_copies=True: it
    copies only what its graph keeps): the same update, bit for bit, as with a copy per step."""
    from s2hwm.world_model.world_model import WorldModel

    imagine = WorldModel.imagine

    def with_copies(self, *args, policy_copies=False, **kw):
        return imagine(self, *args, policy_copies=False, **kw)

    b = batch(VEC, DISC)
    results = []
    for copies in (True, False):
        agent = agent_for(method, VEC, DISC, train={"precision": precision})
        if not copies:
            monkeypatch.setattr(WorldModel, "imagine", with_copies)
        torch.manual_seed(3)
        metrics = [agent.train_step(b) for _ in range(2)]
        results.append((metrics, [p.detach().clone() for p in agent.parameters()]))
        monkeypatch.undo()
    (m1, p1), (m2, p2) = results
    assert m1 == m2
    assert all(torch.equal(a, c) for a, c in zip(p1, p2))


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_sample_action_is_cdf_sample_of_the_same_uniforms(dtype):
    """The fused action sample (one kernel pass on CPU) draws the same uniforms as cdf_sample
    and picks the same class but where a uniform falls within rounding of a CDF step."""
    from s2hwm.agents.flat import sample_action
    from s2hwm.nets.distributions import cdf_sample, unimix_probs

    logits = (torch.randn(4096, 9, generator=torch.Generator().manual_seed(0)) * 3).to(dtype)
    torch.manual_seed(7)
    got = sample_action(logits, 0.01)
    torch.manual_seed(7)
    want = cdf_sample(unimix_probs(logits, 0.01), torch.rand(4096))
    assert got.dtype == torch.float32 and got.shape == (4096, 9)
    assert torch.equal(got.sum(-1), torch.ones(4096))  # one-hot rows
    assert (got != want).any(-1).float().mean().item() < 1e-3


def test_batched_actor_under_bf16_gives_the_per_step_outputs_and_gradients(monkeypatch):
    """bf16: the actor acting without autograd per step and running once over all H N states
    for the loss gives the per-step path's policy outputs and actor gradients (bf16 roundings
    of the same sums apart), from the same rollout (the same seeds, actions and states)."""
    from s2hwm.agents import flat

    cfg = make_config("gas_dreamerv3", "debug", {"train": {"precision": "bf16"}})
    agent = make_agent(cfg, gym.spaces.Box(0, 255, (3, 64, 64), "uint8"), gym.spaces.Discrete(5))
    g = torch.Generator().manual_seed(0)
    B, T = 4, 8
    batch = {
        "obs": torch.randint(0, 256, (B, T, 3, 64, 64), dtype=torch.uint8, generator=g),
        "action": torch.randint(0, 5, (B, T), generator=g),
        "reward": torch.rand(B, T, generator=g),
        "is_first": torch.zeros(B, T, dtype=torch.bool),
        "is_terminal": torch.zeros(B, T, dtype=torch.bool),
    }
    with agent._autocast():
        post, _, _, _ = agent.wm.loss(agent._to_device(batch))
    start = {k: v.detach().reshape(B * T, *v.shape[2:]) for k, v in post.items()}
    cont = torch.ones(B * T)
    out = {}
    for batched in (False, True):
        monkeypatch.setattr(flat, "BATCHED_ACTOR", batched)
        torch.manual_seed(3)
        with agent._autocast():
            actor_loss, _, _, traj = agent.ac.loss(agent.wm, start, cont)
        agent.zero_grad(set_to_none=True)
        actor_loss.backward()
        grads = [p.grad.clone() for p in agent.ac.actor.parameters() if p.grad is not None]
        out[batched] = (traj["policy_out"].detach().float(), traj["action"].clone(), grads)
    (po_a, act_a, g_a), (po_b, act_b, g_b) = out[False], out[True]
    assert po_a.shape == po_b.shape == (cfg.actor_critic.horizon, B * T, 5)
    assert torch.equal(act_a, act_b)  # the same rollout
    assert ((po_a - po_b).abs().max() / po_a.abs().max()).item() < 2e-2
    assert len(g_a) == len(g_b) > 0
    for a, b in zip(g_a, g_b):
        assert ((a - b).norm() / a.norm().clamp_min(1e-12)).item() < 5e-2
