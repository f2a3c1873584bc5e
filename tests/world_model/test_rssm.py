import gymnasium as gym
import pytest
import torch

from s2hwm.config import make_config
from s2hwm.world_model import WorldModel
from s2hwm.world_model.rssm import sparse_context_update

IMG = gym.spaces.Box(0, 255, (3, 64, 64), "uint8")
VEC = gym.spaces.Box(-10, 10, (5,), "float32")
ACT = gym.spaces.Discrete(4)


def model(context=True, obs=VEC, **over):
    torch.manual_seed(0)
    cfg = make_config("s2hwm_flat", "debug", {"world_model": {"context": context, **over}})
    return WorldModel(cfg.world_model, obs, ACT)


def inputs(wm, T=6, B=3):
    g = torch.Generator().manual_seed(1)
    embed = torch.randn(T, B, wm.encoder.out_size, generator=g)
    is_first = torch.zeros(T, B, dtype=torch.bool)
    is_first[0] = True
    is_first[3, 1] = True
    action = torch.randint(0, 4, (T, B), generator=g)
    return embed, wm.prev_actions(action, is_first), is_first


@pytest.mark.parametrize("context", [False, True])
def test_observe_shapes(context):
    wm = model(context)
    embed, prev_action, is_first = inputs(wm)
    post, prior = wm.rssm.observe(embed, prev_action, is_first)
    c = wm.cfg
    assert post["deter"].shape == (6, 3, c.deter)
    assert post["stoch"].shape == (6, 3, c.stoch * c.classes)
    assert post["logits"].shape == prior["logits"].shape == (6, 3, c.stoch, c.classes)
    assert torch.allclose(post["logits"].exp().sum(-1), torch.ones(6, 3, c.stoch), atol=1e-5)
    onehot = post["stoch"].view(6, 3, c.stoch, c.classes)
    assert torch.allclose(onehot.sum(-1), torch.ones(6, 3, c.stoch))
    assert wm.feat(post).shape == (6, 3, wm.feat_size)
    if context:
        for key in ("context", "rho", "gate"):
            assert post[key].shape == (6, 3, c.context_size)
        assert "coarse_logits" in prior
    else:
        assert "gate" not in post and wm.feat_size == c.deter + c.stoch * c.classes


def test_gate_is_binary_with_straight_through_gradient_to_rho():
    wm = model(True)
    embed, prev_action, is_first = inputs(wm)
    post, _ = wm.rssm.observe(embed, prev_action, is_first)
    gate, rho = post["gate"], post["rho"]
    assert set(gate.detach().unique().tolist()) <= {0.0, 1.0}
    assert torch.equal(gate.detach() > 0, rho.detach() > 0)
    assert (rho >= 0).all() and (rho <= 1).all()
    gw = torch.autograd.grad(gate.mean(), wm.rssm.ctx.weight)[0]
    assert gw.abs().sum() > 0  # the sparsity loss reaches the gate network


def _pre(M=8, N=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    cand_pre = torch.randn(N, M, generator=g).requires_grad_()
    gate_pre = torch.randn(N, M, generator=g).requires_grad_()
    m_prev = torch.randn(N, M, generator=g).tanh()
    return cand_pre, gate_pre, m_prev


def test_context_update_equation():
    cand_pre, gate_pre, m_prev = _pre()
    m, rho, gate = sparse_context_update(cand_pre, gate_pre, m_prev)
    expected_rho = torch.relu(torch.tanh(gate_pre))
    assert torch.allclose(rho, expected_rho)
    cand = torch.tanh(cand_pre)
    assert torch.allclose(m, expected_rho * cand + (1 - expected_rho) * m_prev, atol=1e-6)
    assert torch.equal(gate, (rho > 0).float())
    weights = torch.randn_like(gate)
    grad_rho = torch.autograd.grad((gate * weights).sum(), rho)[0]
    assert torch.allclose(grad_rho, weights)  # straight-through: d g / d rho = 1


def test_context_update_rejects_unknown_gate_gradients():
    with pytest.raises(ValueError, match="open.*relu, through, through_candidate"):
        sparse_context_update(*_pre(), gate_grad="open")
    with pytest.raises(Exception, match="gate_grad"):
        make_config("s2hwm", "debug", {"world_model": {"gate_grad": "open"}})


def test_gate_grad_through_keeps_values_and_reaches_closed_gates():
    """gate_grad="through": the same m, rho and g; a closed gate gets tanh's gradient."""
    cand_pre, gate_pre, m_prev = _pre()
    closed = (gate_pre < 0).float()
    assert 0 < closed.mean() < 1
    outs = {}
    for kind in ("relu", "through"):
        m, rho, gate = sparse_context_update(cand_pre, gate_pre, m_prev, kind)
        (g_closed,) = torch.autograd.grad((rho * closed).sum(), gate_pre)
        outs[kind] = (m.detach(), rho.detach(), gate.detach(), g_closed.abs().sum())
    (m0, r0, g0, c0), (m1, r1, g1, c1) = outs["relu"], outs["through"]
    assert torch.equal(m0, m1) and torch.equal(r0, r1) and torch.equal(g0, g1)
    assert c0 == 0 and c1 > 0  # only "through" passes gradient into closed gates


def test_gate_grad_through_candidate_teaches_the_candidate_behind_a_shut_gate():
    """gate_grad="through_candidate": the same values as "through"; d m / d m~ is 1, not rho."""
    cand_pre, gate_pre, m_prev = _pre()
    grads = {}
    for kind in ("through", "through_candidate"):
        m, rho, gate = sparse_context_update(cand_pre, gate_pre, m_prev, kind)
        gc, gg = torch.autograd.grad(m.sum(), (cand_pre, gate_pre))
        grads[kind] = (m.detach(), rho.detach(), gate.detach(), gc, gg)
    (m0, r0, g0, gc0, gg0), (m1, r1, g1, gc1, gg1) = grads["through"], grads["through_candidate"]
    assert torch.equal(m0, m1) and torch.equal(r0, r1) and torch.equal(g0, g1)
    assert torch.allclose(gg0, gg1)  # the gate's gradient is unchanged
    dcand = 1 - torch.tanh(cand_pre.detach()) ** 2  # d m~ / d pre
    assert torch.allclose(gc1, dcand)  # d m / d m~ = 1
    assert torch.allclose(gc0, dcand * r0)  # "through": scaled by rho, 0 where shut
    assert not torch.allclose(gc0, gc1)


@pytest.mark.parametrize("context", [False, True])
def test_observe_matches_repeated_obs_step(context):
    wm = model(context).eval()  # eval: no gate noise
    embed, prev_action, is_first = inputs(wm)
    torch.manual_seed(7)
    post, _ = wm.rssm.observe(embed, prev_action, is_first)
    torch.manual_seed(7)
    state = wm.initial(3)
    for t in range(6):
        state = wm.rssm.obs_step(state, prev_action[t], embed[t], is_first[t])
        for key in post:
            assert torch.allclose(state[key], post[key][t], atol=1e-5), (key, t)


def test_is_first_resets_the_state():
    wm = model(True).eval()
    embed, prev_action, is_first = inputs(wm)
    post, _ = wm.rssm.observe(embed, prev_action, is_first, sample=False)
    fresh, _ = wm.rssm.observe(
        embed[3:, 1:2], prev_action[3:, 1:2], is_first[3:, 1:2], sample=False
    )
    assert torch.allclose(post["deter"][3:, 1:2], fresh["deter"], atol=1e-5)
    assert not torch.allclose(post["deter"][3:, 0:1], fresh["deter"], atol=1e-3)


@pytest.mark.parametrize("context", [False, True])
def test_imagine_with_and_without_autograd_give_the_same_rollout(context):
    wm = model(context).eval()
    embed, prev_action, is_first = inputs(wm)
    post, _ = wm.rssm.observe(embed, prev_action, is_first)
    start = {k: v[-1] for k, v in post.items()}
    gates = []

    def policy(feat, t, state):  # deterministic, depends on the features and the gates
        k = feat[:, :4].argmax(-1)
        if "gate" in state:
            gates.append(state["gate"].clone())
            k = (k + state["gate"].sum(-1).long()) % 4
        return torch.nn.functional.one_hot(k, 4).float()

    torch.manual_seed(5)
    fast = wm.imagine(start, policy, 5)
    torch.manual_seed(5)
    slow = wm.imagine(start, policy, 5, grad=True)
    assert not fast["feat"].requires_grad and slow["feat"].requires_grad
    if context:  # the policy saw g_t of the state it acted in, the same on both paths
        assert len(gates) == 10
        for t in range(5):
            assert torch.equal(gates[t], gates[5 + t])
            assert torch.equal(gates[t], fast["gate"][t])
    assert fast["feat"].shape == (6, 3, wm.feat_size) and fast["action"].shape == (5, 3, 4)
    for key in slow:
        assert torch.allclose(fast[key], slow[key].detach(), atol=1e-5), key
