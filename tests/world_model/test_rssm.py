import gymnasium as gym
import pytest
import torch

from s2hwm.config import make_config
from s2hwm.world_model import WorldModel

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
    gw = torch.autograd.grad(gate.mean(), wm.rssm.ctx.weights[0])[0]
    assert gw.abs().sum() > 0  # the sparsity loss reaches the gate network


def test_context_update_equation():
    wm = model(True).eval()
    r = wm.rssm
    x, m_prev = torch.randn(4, r.img_in.out), torch.randn(4, r.msize).tanh()
    m, rho, gate = r._context(x, m_prev, None)
    y = r.ctx(x, m_prev)
    cand = torch.tanh(y[:, : r.msize])
    expected_rho = torch.relu(torch.tanh(y[:, r.msize :]))
    assert torch.allclose(rho, expected_rho)
    assert torch.allclose(m, expected_rho * cand + (1 - expected_rho) * m_prev, atol=1e-6)
    assert torch.equal(gate, (rho > 0).float())
    weights = torch.randn_like(gate)
    grad_rho = torch.autograd.grad((gate * weights).sum(), rho)[0]
    assert torch.allclose(grad_rho, weights)  # straight-through: d g / d rho = 1


def test_gate_grad_through_keeps_values_and_reaches_closed_gates():
    """gate_grad="through": the same m, rho and g; a closed gate gets tanh's gradient."""
    torch.manual_seed(0)
    x = torch.randn(64, model(True).rssm.img_in.out)
    m_prev = torch.randn(64, model(True).rssm.msize).tanh()
    outs = {}
    for kind in ("relu", "through"):
        r = model(True, gate_grad=kind).rssm.eval()
        m, rho, gate = r._context(x, m_prev, None)
        closed = (r.ctx(x, m_prev)[:, r.msize :] < 0).float()
        assert 0 < closed.mean() < 1
        (g_closed,) = torch.autograd.grad((rho * closed).sum(), r.ctx.weights[0])
        outs[kind] = (m.detach(), rho.detach(), gate.detach(), g_closed.abs().sum())
    (m0, r0, g0, c0), (m1, r1, g1, c1) = outs["relu"], outs["through"]
    assert torch.equal(m0, m1) and torch.equal(r0, r1) and torch.equal(g0, g1)
    assert c0 == 0 and c1 > 0  # only "through" passes gradient into closed gates
    with pytest.raises(Exception, match="gate_grad"):
        make_config("s2hwm", "debug", {"world_model": {"gate_grad": "open"}})


def test_gate_grad_through_candidate_teaches_the_candidate_behind_a_shut_gate():
    """gate_grad="through_candidate": the same values as "through"; d m / d m~ is 1, not rho."""
    torch.manual_seed(0)
    base = model(True).rssm
    x = torch.randn(64, base.img_in.out, requires_grad=True)
    m_prev = torch.randn(64, base.msize).tanh()
    grads = {}
    for kind in ("through", "through_candidate"):
        r = model(True, gate_grad=kind).rssm.eval()
        m, rho, gate = r._context(x, m_prev, None)
        w = r.ctx.weights[0]  # the x part of the layer: candidate rows [:M], gate rows [M:]
        (gm,) = torch.autograd.grad(m.sum(), w)
        grads[kind] = (m.detach(), rho.detach(), gate.detach(), gm)
    (m0, r0, g0, gm0), (m1, r1, g1, gm1) = grads["through"], grads["through_candidate"]
    assert torch.equal(m0, m1) and torch.equal(r0, r1) and torch.equal(g0, g1)
    M = base.msize
    assert torch.allclose(gm0[M:], gm1[M:])  # the gate's gradient is unchanged
    # Candidate rows: "through" scales by rho (0 where shut); "through_candidate" by 1.
    r = model(True, gate_grad="through_candidate").rssm.eval()
    y = r.ctx(x, m_prev).detach()
    cand_pre = y[:, :M]
    dcand = 1 - torch.tanh(cand_pre) ** 2  # d m~ / d pre, per row and dim
    expected = dcand.T @ x.detach()  # d sum(m) / d W_cand (the x part) with d m / d m~ = 1
    assert torch.allclose(gm1[:M], expected, atol=1e-4)
    assert not torch.allclose(gm0[:M], expected, atol=1e-4)


@pytest.mark.parametrize("context", [False, True])
def test_observe_matches_repeated_obs_step(context):
    wm = model(context).eval()  # eval: no gate noise
    embed, prev_action, is_first = inputs(wm)
    c = wm.cfg
    noise = torch.rand(6, 3, c.stoch)
    post, _ = wm.rssm.observe(embed, prev_action, is_first, noise=noise)
    state = wm.initial(3)
    for t in range(6):
        state = wm.rssm.obs_step(state, prev_action[t], embed[t], is_first[t], noise=noise[t])
        for key in post:
            assert torch.allclose(state[key], post[key][t], atol=1e-5), (key, t)


def test_is_first_resets_the_state():
    wm = model(True).eval()
    embed, prev_action, is_first = inputs(wm)
    c = wm.cfg
    noise = torch.rand(6, 3, c.stoch)
    post, _ = wm.rssm.observe(embed, prev_action, is_first, noise=noise)
    fresh, _ = wm.rssm.observe(
        embed[3:, 1:2], prev_action[3:, 1:2], is_first[3:, 1:2], noise=noise[3:, 1:2]
    )
    assert torch.allclose(post["deter"][3:, 1:2], fresh["deter"], atol=1e-5)
    assert not torch.allclose(post["deter"][3:, 0:1], fresh["deter"], atol=1e-3)


@pytest.mark.parametrize("context", [False, True])
def test_imagine_fast_path_matches_autograd_path(context):
    wm = model(context).eval()
    embed, prev_action, is_first = inputs(wm)
    post, _ = wm.rssm.observe(embed, prev_action, is_first)
    start = {k: v[-1] for k, v in post.items()}

    gates = []

    def policy(feat, t, extra):  # deterministic, depends on the features and the gates
        k = feat[:, :4].argmax(-1)
        if "gate" in extra:
            gate = extra["gate"]
            gates.append(gate.clone())
            k = (k + gate.sum(-1).long()) % 4
        return torch.nn.functional.one_hot(k, 4).float()

    torch.manual_seed(5)
    fast = wm.imagine(start, policy, 5)
    torch.manual_seed(5)
    slow = wm.imagine(start, policy, 5, grad=True)
    if context:  # the policy saw g_t of the state it acted in, the same on both paths
        assert len(gates) == 10
        for t in range(5):
            assert torch.equal(gates[t], gates[5 + t])
            assert torch.equal(gates[t], fast["gate"][t])
    assert fast["feat"].shape == (6, 3, wm.feat_size) and fast["action"].shape == (5, 3, 4)
    for key in slow:
        assert torch.allclose(fast[key], slow[key].detach(), atol=1e-5), key
    S, K = wm.cfg.stoch, wm.cfg.classes
    ones = fast["stoch"].reshape(6, 3, S * K).gather(-1, fast["stoch_index"])
    assert (ones == 1).all() and fast["stoch"].sum(-1).eq(S).all()
    assert torch.equal(fast["feat"][0], wm.feat(start).detach())
    step = wm.img_step(start, fast["action"][0])
    assert step["deter"].shape == start["deter"].shape


@pytest.mark.parametrize("over", [{}, {"unimix": 0.0, "gru_blocks": 4}])
def test_posterior_loop_node_equals_the_python_loop(over, monkeypatch):
    """observe's C++ posterior loop (world_model/observe_loop.py) against the Python loop: the
    same samples; states, logits and the gradients of every RSSM parameter, the embedding and
    the start state the same up to float rounding (row kernels, batched weight-gradient
    GEMMs), with a reset in the middle of the sequence."""
    from s2hwm.nets import fused
    from s2hwm.world_model import observe_loop

    if fused.extension() is None:
        pytest.skip("extension not built")
    wm = model(False, **over)
    T, B = 9, 4
    g = torch.Generator().manual_seed(2)
    embed = torch.randn(T, B, wm.encoder.out_size, generator=g)
    is_first = torch.zeros(T, B, dtype=torch.bool)
    is_first[0, :2] = True
    is_first[4, 1] = True
    prev_action = wm.prev_actions(torch.randint(0, 4, (T, B), generator=g), is_first)
    noise = torch.rand(T, B, wm.cfg.stoch, generator=g)
    start = {k: v.clone().requires_grad_() for k, v in wm.rssm.initial(B).items()}
    with torch.no_grad():
        start["deter"].normal_(generator=g)
    out_grads = [torch.randn(T, B, n, generator=g) for n in (wm.cfg.deter, wm.rssm.zsize)]
    used = []
    real = observe_loop.applies

    def run(fast):
        monkeypatch.setattr(observe_loop, "applies", lambda *a: used.append(fast) or fast)
        wm.zero_grad()
        e = embed.clone().requires_grad_()
        post, prior = wm.rssm.observe(e, prev_action, is_first, start, noise=noise)
        loss = (post["deter"] * out_grads[0]).sum() + (post["stoch"] * out_grads[1]).sum()
        loss = loss + (post["logits"].exp() * prior["logits"]).sum()
        (d_e, d_h) = torch.autograd.grad(loss, [e, start["deter"]], retain_graph=True)
        loss.backward()
        grads = {n: p.grad.clone() for n, p in wm.rssm.named_parameters() if p.grad is not None}
        grads.update(embed=d_e, start=d_h)
        return post, prior, grads

    assert real(wm.rssm, embed, True) and not real(wm.rssm, embed, False)
    post, prior, grads = run(True)
    post2, prior2, grads2 = run(False)
    assert used == [True, False]
    # the same samples (a uniform within float rounding of a CDF step could differ: not here)
    assert torch.equal(post["stoch"], post2["stoch"])
    for key in ("deter", "logits"):
        torch.testing.assert_close(post[key], post2[key], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(prior["logits"], prior2["logits"], rtol=1e-5, atol=1e-5)
    assert grads.keys() == grads2.keys() and len(grads) > 10
    for name in grads2:
        scale = grads2[name].abs().max().item()  # sums in another order: rounding of the sum
        torch.testing.assert_close(grads[name], grads2[name], rtol=1e-5, atol=1e-5 * scale)
    assert grads["start"].abs().sum() > 0  # rows 2, 3 carry the start state into the loop


def test_posterior_loop_node_under_bf16_runs_its_products_as_amx_tiles(monkeypatch):
    """Under bf16 autocast the node's per-step products run as AMX tiles on bf16-rounded
    operands (observe_loop.AMX_STEPS): the first step's logits as the fp32 products give them
    to bf16 precision; the gradients of every loop parameter finite and close."""
    from s2hwm.nets import fused
    from s2hwm.world_model import observe_loop

    ext = fused.extension()
    if ext is None or not hasattr(ext, "gemm16_amx"):
        pytest.skip("AMX kernel not built")
    wm = model(False)
    T, B = 1, 16  # one step: no sample feeds back, so both paths see the same inputs
    g = torch.Generator().manual_seed(4)
    embed = torch.randn(T, B, wm.encoder.out_size, generator=g)
    is_first = torch.ones(T, B, dtype=torch.bool)
    prev_action = wm.prev_actions(torch.randint(0, 4, (T, B), generator=g), is_first)
    noise = torch.rand(T, B, wm.cfg.stoch, generator=g)
    start = wm.rssm.initial(B)
    weights = observe_loop.weights(wm.rssm)

    def run(amx):
        monkeypatch.setattr(observe_loop, "AMX_STEPS", amx)
        wm.zero_grad()
        with torch.autocast("cpu", torch.bfloat16):
            post, _ = wm.rssm.observe(embed, prev_action, is_first, start, noise=noise)
        (post["logits"].exp().square().sum() + post["deter"].square().sum()).backward()
        return post["logits"].detach(), [w.grad.clone() for w in weights if w.grad is not None]

    fast, slow = run(True), run(False)
    assert not torch.equal(fast[0], slow[0])  # the tiles ran
    torch.testing.assert_close(fast[0], slow[0], rtol=0, atol=5e-2)
    assert len(fast[1]) == len(slow[1]) > 8
    for a, e in zip(fast[1], slow[1]):
        assert torch.isfinite(a).all()
        assert ((a - e).norm() / e.norm().clamp_min(1e-12)).item() < 3e-2


def test_posterior_loop_node_not_used_with_context():
    from s2hwm.world_model import observe_loop

    wm = model(True)
    assert not observe_loop.applies(wm.rssm, torch.zeros(2, 2, 3), True)


def test_bf16_imagination_casts_h_once_with_the_same_rollout(monkeypatch):
    """Under bf16 autocast `_imagine_fast` casts h_t once per step for the prior, the policy's
    input and the next recurrent product: bitwise the rollout of casting it at each use."""
    from s2hwm.world_model import rssm as rssm_module

    wm = model(False).eval()
    embed, prev_action, is_first = inputs(wm)
    post, _ = wm.rssm.observe(embed, prev_action, is_first)
    start = {k: v[-1] for k, v in post.items()}
    seen = []

    def policy(feat, t, extra):
        rest = extra.get("rest", feat[:, wm.rssm.zsize :])
        seen.append(rest.dtype)
        k = (rest.to(torch.bfloat16).float() * 7).sum(-1).long() % 4  # as a layer would read it
        return torch.nn.functional.one_hot(k, 4).float()

    real = rssm_module.bf16_autocast
    rollouts = []
    for once in (True, False):
        if not once:  # h_t (float32) not cast ahead: every use casts it itself
            monkeypatch.setattr(
                rssm_module, "bf16_autocast", lambda x: x.dtype != torch.float32 and real(x)
            )
        torch.manual_seed(7)
        with torch.autocast("cpu", torch.bfloat16):
            rollouts.append(wm.imagine(start, policy, 6))
    assert seen[:6] == [torch.bfloat16] * 6 and seen[6:] == [torch.float32] * 6
    for key in ("feat", "stoch_index", "action"):
        assert torch.equal(rollouts[0][key], rollouts[1][key]), key
