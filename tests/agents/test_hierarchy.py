"""Hierarchical agent: codebook, scheduling in imagination and acting, bootstrap, interface."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from s2hwm.agents import make_agent
from s2hwm.agents.hierarchy import GoalAutoencoder, HierarchicalAgent, next_values
from s2hwm.config import make_config
from s2hwm.envs.toy import KeyDoor
from s2hwm.events.acceptance import accept_manager


def agent_for(method="s2hwm", **sections):
    overrides = {k: v for k, v in sections.items()}
    cfg = make_config(method, "debug", overrides)
    env = KeyDoor()
    torch.manual_seed(0)
    return make_agent(cfg, env.observation_space, env.action_space), env


def batch(B=4, T=12, seed=0):
    g = torch.Generator().manual_seed(seed)
    pos = torch.randint(0, 6, (B, T), generator=g)
    obs = torch.zeros(B, T, 7)
    obs.scatter_(-1, pos.unsqueeze(-1), 1.0)
    reward = torch.zeros(B, T)
    reward[:, 7] = 1.0
    term = torch.zeros(B, T, dtype=torch.bool)
    term[:, 7] = True
    first = torch.zeros(B, T, dtype=torch.bool)
    first[:, 0] = first[:, 8] = True
    return {
        "obs": obs,
        "action": torch.randint(0, 2, (B, T), generator=g),
        "reward": reward,
        "is_first": first,
        "is_terminal": term,
        "is_last": term.clone(),
    }


def test_goal_autoencoder_learns_and_adapts_beta():
    torch.manual_seed(0)
    ae = GoalAutoencoder(8, 4, 32, 1, kl_target=3.0, act="silu", norm="layer")
    assert ae.kl_target == pytest.approx(0.9 * math.log(4))  # capped: KL <= log(codes)
    protos = torch.randn(4, 8)
    opt = torch.optim.Adam(ae.parameters(), lr=3e-3)
    first = None
    for _ in range(300):
        h = protos[torch.randint(0, 4, (64,))]
        loss, parts = ae.loss(h)
        opt.zero_grad()
        loss.backward()
        opt.step()
        ae.adapt(float(parts["goal/kl"]))
        first = parts["goal/recon"] if first is None else first
    assert parts["goal/recon"] < 0.2 * first
    # Four well-separated prototypes are reconstructed from their own codes.
    assert ae.novelty(protos).mean() < 0.2 * first
    beta = float(ae.beta)
    ae.adapt(kl=10.0)
    assert float(ae.beta) > beta
    ae.adapt(kl=0.0)
    ae.adapt(kl=0.0)
    assert float(ae.beta) < beta


def test_make_agent_dispatches_hierarchy_and_ablations():
    agent, _ = agent_for("s2hwm")
    assert isinstance(agent, HierarchicalAgent) and agent.use_etm
    no_etm, _ = agent_for("s2hwm_no_etm")
    assert isinstance(no_etm, HierarchicalAgent) and not no_etm.use_etm
    flat, _ = agent_for("s2hwm_flat")
    assert not isinstance(flat, HierarchicalAgent)


def test_imagination_schedules_manager_on_imagined_gates():
    agent, _ = agent_for("s2hwm")
    post, *_ = agent.wm.loss(batch())
    start = {k: v.detach().flatten(0, 1) for k, v in post.items()}
    traj = agent.imagine(start, 16)
    upd, code, goal = traj["update"], traj["code"], traj["goal"]
    assert upd.shape == (17, start["deter"].shape[0]) and bool(upd[0].all())
    # Update mask = the sequence rule on the imagined gates (t = 0 is an update point).
    ev = agent.cfg.events
    gates = traj["gate"].transpose(0, 1)
    first = torch.zeros(gates.shape[:2], dtype=torch.bool)
    first[:, 0] = True
    rule = accept_manager(gates, first, ev.manager_min_gap, ev.manager_max_gap, 1.0)
    assert torch.equal(upd.transpose(0, 1), rule)
    # Codes and goals change only at update points.
    same = ~upd[1:]
    assert torch.equal(code[1:][same], code[:-1][same])
    assert torch.allclose(goal[1:][same], goal[:-1][same])


def test_fixed_k_schedule_in_imagination_and_acting():
    agent, env = agent_for("s2hwm_fixed_k", events={"fixed_k": 3})
    post, *_ = agent.wm.loss(batch())
    start = {k: v.detach().flatten(0, 1) for k, v in post.items()}
    traj = agent.imagine(start, 10)
    steps = torch.nonzero(traj["update"][:, 0]).flatten().tolist()
    assert steps == [0, 3, 6, 9]
    state = agent.initial_state(2)
    obs = np.stack([env.reset(seed=0)[0]] * 2)
    marks = []
    for t in range(7):
        first = np.array([t == 0, t in (0, 2)])
        _, state, extras = agent.policy(obs, first, state, mode="eval")
        marks.append(extras["boundary"])
        assert extras["gate"].shape == (2, agent.cfg.world_model.context_size)
        assert extras["code"].dtype.kind == "i"
    marks = np.stack(marks)
    assert np.nonzero(marks[:, 0])[0].tolist() == [0, 3, 6]
    assert np.nonzero(marks[:, 1])[0].tolist() == [0, 2, 5]  # a reset restarts the schedule


def test_bootstrap_omega_extremes():
    agent, _ = agent_for("s2hwm")
    post, *_ = agent.wm.loss(batch())
    start = {k: v.detach().flatten(0, 1) for k, v in post.items()}
    traj = agent.imagine(start, 4)
    for omega in (0.0, 0.5, 1.0):
        agent.cfg.etm = dataclasses.replace(agent.cfg.etm, omega=omega)
        b_m, b_short, b_event = agent.bootstrap(traj)
        if omega == 0.0:
            assert b_event is None and torch.equal(b_m, b_short)
        else:
            assert torch.allclose(b_m, (1 - omega) * b_short + omega * b_event)


def test_imagined_codes_change_only_at_accepted_updates():
    """The manager's code is carried between its update points; the goal is its decoding."""
    agent, _ = agent_for("s2hwm", events={"manager_min_gap": 2, "manager_max_gap": 3})
    post, *_ = agent.wm.loss(batch())
    start = {k: v.detach().flatten(0, 1) for k, v in post.items()}
    traj = agent.imagine(start, 8)
    code, update = traj["code"], traj["update"]
    assert update[0].all() and update[1:-1].any() and not update[1:-1].all()
    carried = ~update[1:]
    assert torch.equal(code[1:][carried], code[:-1][carried])
    table = agent.goal_ae.goal_table()
    torch.testing.assert_close(traj["goal"], table[code])


def test_worker_bootstrap_values_are_the_critic_of_the_next_state_under_the_old_goal():
    """next_values: V([f_{t+1}, eta_t]) for every t, the critic run only at goal switches."""
    agent, _ = agent_for("s2hwm", events={"manager_min_gap": 2, "manager_max_gap": 3})
    post, *_ = agent.wm.loss(batch())
    start = {k: v.detach().flatten(0, 1) for k, v in post.items()}
    traj = agent.imagine(start, 8)
    feat, goal, update = traj["feat"], traj["goal"], traj["update"]
    assert update[1:-1].any() and not update[1:-1].all()  # switches and carried goals
    critic = agent.worker_critic
    with torch.no_grad():  # the twohot output layer starts at zero: give it values to compare
        for w in critic.net.parameters():
            w.normal_(0.0, 0.3)
    x = torch.cat([feat[:-1], goal[:-1]], -1)
    full = critic.value(torch.cat([feat[1:], goal[:-1]], -1))  # every x_next directly
    x_last = torch.cat([feat[-1], goal[-2]], -1)
    got = next_values(critic, critic.value(x), x, x_last, update, feat.shape[-1])
    torch.testing.assert_close(got, full, rtol=1e-5, atol=1e-6)
    # At a switch, x_next keeps the old goal: it is not the critic's value of state t+1.
    t, n = update[1:-1].nonzero(as_tuple=True)
    assert not torch.allclose(got[t, n], critic.value(x)[t + 1, n])


def test_train_step_metrics_and_checkpoint_roundtrip(tmp_path):
    agent, env = agent_for("s2hwm")
    before = {k: v.clone() for k, v in agent.state_dict().items()}
    metrics = agent.train_step(batch())
    required = [
        "events/gate_open",
        "events/manager_seg_len",
        "events/etm_seg_len",
        "manager/update_interval",
        "manager/code_perplexity",
        "etm/loss_state",
        "etm/loss_duration",
        "etm/loss_reward",
        "etm/kl",
        "manager/B_short",
        "manager/B_event",
        "worker/goal_reward",
    ]
    for key in required:
        assert key in metrics, key
    hist = [v for k, v in metrics.items() if k.startswith("manager/code_hist/")]
    assert len(hist) == agent.codes and sum(hist) == pytest.approx(1.0)
    assert all(math.isfinite(v) for v in metrics.values())
    changed = [k for k, v in agent.state_dict().items() if not torch.equal(v, before[k])]
    for part in ("wm.", "etm.", "goal_ae.", "manager.", "worker.", "manager_critic."):
        assert any(k.startswith(part) for k in changed), part
    # The entropy scales adapt to their default targets (0.5) and are saved with the agent.
    assert "worker_ent.scale" in changed and "manager_ent.scale" in changed
    path = tmp_path / "agent.pt"
    torch.save(agent.save_state(), path)
    other, _ = agent_for("s2hwm")
    other.load_state(torch.load(path, weights_only=True))
    for k, v in agent.state_dict().items():
        assert torch.equal(v, other.state_dict()[k]), k
    obs = np.stack([env.reset(seed=0)[0]] * 3)
    torch.manual_seed(0)  # the eval posterior is sampled (train.eval_posterior)
    a1, _, e1 = agent.policy(obs, np.ones(3, bool), None, mode="eval")
    torch.manual_seed(0)
    a2, _, e2 = other.policy(obs, np.ones(3, bool), None, mode="eval")
    assert np.array_equal(a1, a2) and np.array_equal(e1["code"], e2["code"])
    assert e1["boundary"].all()  # episode start is always an update point


def test_entropy_scales_adapt_towards_their_targets():
    agent, _ = agent_for("s2hwm")  # the default targets, 0.5 each
    assert agent.cfg.hierarchy.worker_entropy_target == 0.5
    assert agent.cfg.hierarchy.manager_entropy_target == 0.5
    metrics = agent.train_step(batch())
    for name, init in (
        ("worker", agent.cfg.actor_critic.entropy),
        ("manager", agent.cfg.hierarchy.manager_entropy),
    ):
        norm, scale = metrics[f"{name}/entropy_norm"], metrics[f"{name}/entropy_scale"]
        # one controller step: up by 1.1 below the band, down above it, else unchanged
        expected = init * 1.1 if norm < 0.5 / 1.1 else init / 1.1 if norm > 0.55 else init
        assert scale == pytest.approx(expected), name


def test_entropy_scales_stay_fixed_without_targets():
    agent, _ = agent_for(
        "s2hwm", hierarchy={"worker_entropy_target": 0.0, "manager_entropy_target": 0.0}
    )
    metrics = agent.train_step(batch())
    assert metrics["worker/entropy_scale"] == pytest.approx(agent.cfg.actor_critic.entropy)
    assert metrics["manager/entropy_scale"] == pytest.approx(agent.cfg.hierarchy.manager_entropy)
    assert 0.0 <= metrics["worker/entropy_norm"] <= 1.0


def test_goal_autoencoder_trains_on_boundaries_or_on_every_state():
    b = batch()
    every = b["obs"].shape[0] * b["obs"].shape[1]
    agent, _ = agent_for("s2hwm", hierarchy={"goal_states": "all"})
    assert agent.train_step(b)["goal/samples"] == every
    agent, _ = agent_for(
        "s2hwm", hierarchy={"goal_states": "boundaries"}, events={"manager_max_gap": 4}
    )
    # Boundaries only: at the max gap and where gates open, never at the two episode starts.
    assert 0 < agent.train_step(b)["goal/samples"] < every


def test_no_etm_ablation_trains_without_event_bootstrap():
    agent, _ = agent_for("s2hwm_no_etm")
    metrics = agent.train_step(batch())
    assert metrics["manager/B_event"] == 0.0
    assert metrics["manager/B_M"] == pytest.approx(metrics["manager/B_short"])
    assert not any(k.startswith("etm/") for k in metrics)


@pytest.mark.parametrize("method", ["s2hwm", "s2hwm_no_etm"])
def test_bf16_precision_trains_and_acts(method):
    """train.precision=bf16 runs the hierarchy's forward passes under bf16 autocast."""
    agent, env = agent_for(method, train={"precision": "bf16"})
    before = {k: v.clone() for k, v in agent.state_dict().items()}
    metrics = agent.train_step(batch())
    assert all(np.isfinite(v) for v in metrics.values())
    changed = [k for k, v in agent.state_dict().items() if not torch.equal(v, before[k])]
    assert any(k.startswith("manager.") for k in changed)
    assert any(k.startswith("worker_critic.net.") for k in changed)
    state = agent.initial_state(2)
    obs = np.stack([env.reset(seed=0)[0]] * 2)
    action, state, extras = agent.policy(obs, np.array([True, True]), state, mode="train")
    assert action.shape == (2,) and state["goal"].dtype == torch.float32
    assert extras["gate"].dtype == np.float32
