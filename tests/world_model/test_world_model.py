import gymnasium as gym
import pytest
import torch

from s2hwm.config import ConfigError, make_config
from s2hwm.nets.distributions import MSE, TwoHot
from s2hwm.nets.layers import pixels
from s2hwm.world_model import WorldModel

IMG = gym.spaces.Box(0, 255, (2, 64, 64), "uint8")
VEC = gym.spaces.Box(-10, 10, (5,), "float32")
ACT = gym.spaces.Discrete(4)


def make(method="gas_dreamerv3", obs=VEC, **over):
    torch.manual_seed(0)
    cfg = make_config(method, "debug", {"world_model": over} if over else None)
    return WorldModel(cfg.world_model, obs, ACT)


def batch(obs_space, B=3, T=5):
    g = torch.Generator().manual_seed(0)
    if obs_space is IMG:
        obs = torch.randint(0, 256, (B, T, 2, 64, 64), dtype=torch.uint8, generator=g)
    else:
        obs = torch.randn(B, T, 5, generator=g) * 3
    is_first = torch.zeros(B, T, dtype=torch.bool)
    is_first[:, 0] = True
    return {
        "obs": obs,
        "action": torch.randint(0, 4, (B, T), generator=g),
        "reward": torch.randn(B, T, generator=g),
        "is_first": is_first,
        "is_terminal": torch.zeros(B, T, dtype=torch.bool),
    }


@pytest.mark.parametrize("obs", [IMG, VEC], ids=["image", "vector"])
@pytest.mark.parametrize("method", ["gas_dreamerv3", "s2hwm_flat", "dreamerv2"])
def test_loss_runs_and_is_differentiable(method, obs):
    wm = make(method, obs)
    post, prior, metrics, loss = wm.loss(batch(obs))
    assert post["deter"].shape[:2] == (3, 5) and prior["logits"].shape[:2] == (3, 5)
    assert torch.isfinite(loss)
    loss.backward()
    assert wm.encoder.parameters().__next__().grad is not None
    recon = "wm/image_loss" if obs is IMG else "wm/vector_loss"
    for key in ("wm/loss", "wm/kl", "wm/reward_loss", "wm/cont_loss", recon):
        assert key in metrics
    if method == "s2hwm_flat":
        for key in ("wm/gate_open", "wm/coarse_kl_loss", "wm/coarse_reward_loss"):
            assert key in metrics
        assert ("coarse_decoder" in wm.heads) == (obs is VEC)


def test_dreamerv2_config_switches_behaviour():
    v3, v2 = make("gas_dreamerv3"), make("dreamerv2")
    feat = torch.randn(2, v3.feat_size)
    assert isinstance(v3.heads["reward"](feat), TwoHot)
    assert isinstance(v2.heads["reward"](feat), MSE)
    assert v3.encoder.symlog and not v2.encoder.symlog
    assert isinstance(v2.rssm.img_in[-1], torch.nn.ELU) and v2.rssm.unimix == 0.0
    # KL balancing changes the KL term: same model, two KL configs.
    b = batch(VEC)
    wm = make("gas_dreamerv3", free_bits=0.0)
    torch.manual_seed(1)
    kl3 = wm.loss(b)[2]["wm/kl_loss"]
    wm.cfg.kl_balance, wm.cfg.kl_scale = 0.8, 1.0
    torch.manual_seed(1)
    m2 = wm.loss(b)[2]
    assert m2["wm/kl_loss"] == pytest.approx(m2["wm/kl"].item(), rel=1e-5)
    assert kl3 == pytest.approx(0.6 * m2["wm/kl"].item(), rel=1e-5)


def test_context_flag_changes_the_model():
    assert not hasattr(make("gas_dreamerv3").rssm, "ctx")
    assert hasattr(make("s2hwm_flat").rssm, "ctx")


def test_coarse_heads_can_read_the_observation_embedding():
    """coarse_input="embed": the coarse heads see [e_t, m_t] instead of [z_t, m_t]."""
    wm = make("s2hwm_flat", VEC, coarse_input="embed", units=48)
    e, m = wm.encoder.out_size, wm.rssm.msize
    assert e != wm.rssm.zsize
    assert wm.heads["coarse_reward"].net.net[0].in_features == e + m
    thick = make("s2hwm_flat", VEC, units=48)
    assert thick.heads["coarse_reward"].net.net[0].in_features == wm.rssm.zsize + m
    _, _, metrics, loss = wm.loss(batch(VEC))
    assert torch.isfinite(loss) and "wm/coarse_reward_loss" in metrics
    loss.backward()
    assert wm.heads["coarse_reward"].net.net[-1].weight.grad.abs().sum() > 0  # zero-init out
    with pytest.raises(ConfigError, match="coarse_input"):
        make_config("s2hwm", "debug", {"world_model": {"coarse_input": "h"}})


def test_context_posterior_reads_no_deterministic_state():
    """posterior_input="context": q(z_t | m_t, e_t); h_t changes nothing in the posterior."""
    wm = make("s2hwm_flat", VEC, posterior_input="context")
    assert wm.rssm.post_in.in_features == wm.rssm.msize
    assert make("s2hwm_flat", VEC).rssm.post_in.in_features == wm.rssm.deter + wm.rssm.msize
    wm.eval()
    state = wm.rssm._core(wm.initial(2), torch.zeros(2, 4))
    proj = wm.rssm.post_embed(torch.randn(2, wm.encoder.out_size))
    a = wm.rssm._posterior(dict(state), proj, sample=False)["logits"]
    state["deter"] = torch.randn_like(state["deter"]) * 5
    b = wm.rssm._posterior(dict(state), proj, sample=False)["logits"]
    assert torch.equal(a, b)
    full = make("s2hwm_flat", VEC).eval()
    s2 = full.rssm._core(full.initial(2), torch.zeros(2, 4))
    c = full.rssm._posterior(dict(s2), proj, sample=False)["logits"]
    s2["deter"] = torch.randn_like(s2["deter"]) * 5
    assert not torch.equal(c, full.rssm._posterior(dict(s2), proj, sample=False)["logits"])
    _, _, _, loss = wm.loss(batch(VEC))
    loss.backward()
    with pytest.raises(ConfigError, match="posterior_input"):
        make_config("s2hwm", "debug", {"world_model": {"posterior_input": "h"}})


def test_coarse_latent_keeps_h_out_of_the_coarse_path():
    """coarse_latent: z^c = q_c(m, e) when observing, p_c(m, z^c, a) when imagining; the
    context cell reads z^c, so h changes neither the gates nor z^c; the fine posterior still
    reads h."""
    wm = make("s2hwm_flat", VEC, coarse_latent=True).eval()
    rssm = wm.rssm
    prev = wm.initial(2)
    prev["coarse_stoch"] = torch.eye(rssm.zsize)[:2]
    embed = torch.randn(2, wm.encoder.out_size)
    act = torch.zeros(2, 4)
    first = torch.zeros(2, dtype=torch.bool)
    a = rssm.obs_step(dict(prev), act, embed, first, sample=False)
    prev["deter"] = torch.randn_like(prev["deter"]) * 5
    b = rssm.obs_step(dict(prev), act, embed, first, sample=False)
    for key in ("context", "gate", "coarse_logits"):
        assert torch.equal(a[key], b[key]), key
    assert not torch.equal(a["logits"], b["logits"])
    traj = wm.imagine(a, lambda f, t, s: torch.zeros(f.shape[0], 4), horizon=3)
    assert traj["coarse_stoch"].shape == (4, 2, rssm.zsize)
    wm.train()
    _, prior, metrics, loss = wm.loss(batch(VEC))
    assert torch.isfinite(loss) and "wm/coarse_kl_loss" in metrics
    loss.backward()
    assert rssm.cpost_embed.weight.grad.abs().sum() > 0
    assert not hasattr(make("s2hwm_flat", VEC, coarse_latent=False).rssm, "cpost_in")


def test_coarse_action_false_keeps_the_action_out_of_the_coarse_prior():
    """coarse_action=False: p_c(z^c_t | m_t, z^c_{t-1}) does not read a_{t-1}, so an action
    reaches the coarse prior only through m (the context cell still reads it)."""
    wm = make("s2hwm_flat", VEC, coarse_latent=True, coarse_action=False).eval()
    rssm = wm.rssm
    assert rssm.coarse.net[0].in_features == rssm.msize + rssm.zsize
    m, z = torch.randn(2, rssm.msize), torch.eye(rssm.zsize)[:2]
    a = rssm._coarse_prior(m, z, torch.zeros(2, 4))
    assert torch.equal(a, rssm._coarse_prior(m, z, torch.ones(2, 4)))
    prev = wm.initial(2)
    s0 = rssm.img_step(dict(prev), torch.zeros(2, 4), sample=False)
    s1 = rssm.img_step(dict(prev), torch.ones(2, 4), sample=False)
    assert not torch.equal(s0["context"], s1["context"])
    with_action = make("s2hwm_flat", VEC, coarse_latent=True).rssm
    assert with_action.coarse.net[0].in_features == rssm.msize + rssm.zsize + 4
    wm.train()
    wm.loss(batch(VEC))[3].backward()


def test_coarse_stoch_false_keeps_the_previous_latent_out_of_the_coarse_prior():
    """coarse_stoch=False: p_c(z^c_t | m_t, a_{t-1}) does not read z^c_{t-1}, so what persists
    reaches the coarse prior only through m; the fine prior is unchanged."""
    wm = make("s2hwm_flat", VEC, coarse_latent=True, coarse_stoch=False).eval()
    rssm = wm.rssm
    assert rssm.coarse.net[0].in_features == rssm.msize + 4
    m, a = torch.randn(2, rssm.msize), torch.eye(4)[:2]
    z0, z1 = torch.eye(rssm.zsize)[:2], torch.eye(rssm.zsize)[2:4]
    assert torch.equal(rssm._coarse_prior(m, z0, a), rssm._coarse_prior(m, z1, a))
    assert not torch.equal(rssm._coarse_prior(m, z0, a), rssm._coarse_prior(m + 1, z0, a))
    wm.train()
    loss = wm.loss(batch(VEC))[3]
    loss.backward()
    assert rssm.ctx.weight.grad.abs().sum() > 0


def test_coarse_return_is_the_coarse_reward_target():
    """coarse_return=d: the coarse reward head is trained on the discounted return; 0: reward."""
    b = batch(VEC)
    b["reward"] = torch.zeros_like(b["reward"])
    b["reward"][:, -1] = 1.0
    losses = {}
    for d in (0.0, 0.9):
        wm = make("s2hwm_flat", VEC, coarse_return=d)
        head = wm.heads["coarse_reward"]
        seen = []
        orig = head.forward
        head.forward = lambda f, orig=orig, seen=seen: _Record(orig(f), seen)
        wm.loss(b)
        losses[d] = seen[0]
    assert losses[0.0][0].tolist() == [0.0, 0.0, 0.0, 0.0, 1.0]
    assert losses[0.9][0].tolist() == pytest.approx([0.9**4, 0.9**3, 0.81, 0.9, 1.0])
    with pytest.raises(ConfigError, match="coarse_return"):
        make_config("s2hwm", "debug", {"world_model": {"coarse_return": 1.0}})


class _Record:
    """Wraps a head's distribution and records the targets passed to log_prob."""

    def __init__(self, dist, seen):
        self.dist, self.seen = dist, seen

    def log_prob(self, target):
        self.seen.append(target.detach().transpose(0, 1))  # [T, B] -> [B, T]
        return self.dist.log_prob(target)


def test_sparse_warmup_ramps_the_sparsity_weight_over_training_calls():
    """sparse_warmup=N: lambda_sparse * min(1, n / N) after n training calls of loss; eval
    calls do not count; the count is a buffer, so a resumed run continues."""
    wm = make("s2hwm_flat", VEC, sparse_warmup=4, lambda_sparse=2.0)
    assert [wm.sparse_weight(n) for n in (0, 1, 2, 4, 9)] == [0.0, 0.5, 1.0, 2.0, 2.0]
    b = batch(VEC)
    for _ in range(3):
        wm.loss(b)
    wm.eval()
    wm.loss(b)  # eval: not counted
    wm.train()
    assert int(wm.train_calls) == 3
    resumed = make("s2hwm_flat", VEC, sparse_warmup=4, lambda_sparse=2.0)
    resumed.load_state_dict(wm.state_dict())
    assert int(resumed.train_calls) == 3
    assert make("s2hwm_flat", VEC, sparse_warmup=0, lambda_sparse=2.0).sparse_weight(0) == 2.0
    assert "train_calls" not in make("s2hwm_flat", VEC, sparse_warmup=0).state_dict()
    # The first training call's loss carries no sparsity term: it equals lambda_sparse = 0's.
    b = batch(VEC)
    torch.manual_seed(5)
    warm = make("s2hwm_flat", VEC, sparse_warmup=10).loss(b)[3]
    torch.manual_seed(5)
    zero = make("s2hwm_flat", VEC, lambda_sparse=0.0).loss(b)[3]
    assert warm.item() == pytest.approx(zero.item(), rel=1e-6)
    with pytest.raises(ConfigError, match="sparse_warmup"):
        make_config("s2hwm", "debug", {"world_model": {"sparse_warmup": -1}})


def test_gate_grad_after_switches_from_relu_after_n_training_calls():
    """gate_grad_after=N: the RSSM runs `relu` gate gradients for the first N training calls of
    loss, then `gate_grad`; the switch survives a resume (the call count is a buffer)."""
    wm = make("s2hwm_flat", VEC, gate_grad="through_candidate", gate_grad_after=2)
    assert [wm.gate_grad(n) for n in (0, 1, 2, 5)] == ["relu"] * 2 + ["through_candidate"] * 2
    b = batch(VEC)
    seen = []
    for _ in range(3):
        wm.loss(b)
        seen.append(wm.rssm.gate_grad)
    assert seen == ["relu", "relu", "through_candidate"]
    resumed = make("s2hwm_flat", VEC, gate_grad="through_candidate", gate_grad_after=2)
    resumed.load_state_dict(wm.state_dict())
    resumed.loss(b)
    assert resumed.rssm.gate_grad == "through_candidate"
    # Without the knob the RSSM keeps its configured gradient from the first call.
    plain = make("s2hwm_flat", VEC, gate_grad="through")
    plain.loss(b)
    assert plain.rssm.gate_grad == "through"
    with pytest.raises(ConfigError, match="gate_grad_after"):
        make_config("s2hwm", "debug", {"world_model": {"gate_grad_after": -3}})


def test_sparse_free_changes_are_not_charged_in_the_loss():
    """sparse_free above every sequence's changes: the sparsity term is lambda * free / T."""
    b = batch(VEC)  # T = 5
    torch.manual_seed(5)
    free = make("s2hwm_flat", VEC, sparse_warmup=0, sparse_free=50.0, lambda_sparse=2.0).loss(b)[3]
    torch.manual_seed(5)
    zero = make("s2hwm_flat", VEC, lambda_sparse=0.0).loss(b)[3]
    assert free.item() - zero.item() == pytest.approx(2.0 * 50.0 / 5, rel=1e-5)
    with pytest.raises(ConfigError, match="sparse_free"):
        make_config("s2hwm", "debug", {"world_model": {"sparse_free": -0.5}})


def test_sparse_unit_step_charges_the_loss_per_event():
    """sparse_unit 'step': the sparsity term is lambda * (fraction of steps with an open gate)."""
    b = batch(VEC)
    torch.manual_seed(5)
    wm = make("s2hwm_flat", VEC, sparse_warmup=0, sparse_unit="step", lambda_sparse=2.0)
    post, _, metrics, _ = wm.loss(b)
    expected = (post["gate"] > 0).any(-1).float().mean()
    assert metrics["wm/sparsity_loss"].item() == pytest.approx(expected.item())
    with pytest.raises(ConfigError, match="sparse_unit"):
        make_config("s2hwm", "debug", {"world_model": {"sparse_unit": "dims"}})


def test_bf16_autocast_close_to_fp32():
    wm = make("s2hwm_flat", IMG)
    b = batch(IMG)
    torch.manual_seed(3)
    loss32 = wm.loss(b)[3]
    torch.manual_seed(3)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        _, _, metrics, loss16 = wm.loss(b)
    assert loss16.dtype == torch.float32
    assert loss16.item() == pytest.approx(loss32.item(), rel=0.03)


def test_training_reduces_the_loss():
    wm = make("s2hwm_flat", VEC)
    b = batch(VEC)
    opt = torch.optim.Adam(wm.parameters(), lr=1e-3)
    losses = []
    for _ in range(30):
        loss = wm.loss(b)[3]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.7 * losses[0]


def test_image_nll_is_the_squared_error_summed_over_pixels():
    """The image term: sum over C, H, W of (decoded - target)^2 per step, target in [-0.5, 0.5]."""
    wm = make("gas_dreamerv3", IMG)
    head = wm.heads["decoder"]
    feat = torch.randn(4, wm.feat_size)
    obs = torch.randint(0, 256, (4, *IMG.shape), dtype=torch.uint8)
    target = obs.float() / 255 - 0.5
    want = ((head.net(feat).float() - target) ** 2).sum((1, 2, 3))
    torch.testing.assert_close(head.nll(feat, pixels(obs)), want)


def test_world_model_dual_ascent_moves_lambda_towards_the_target():
    """target_change_rate: a rate above the target makes lambda_sparse grow (a buffer, so a
    resumed run continues); eval calls leave it alone."""
    wm = make("s2hwm_flat", VEC, target_change_rate=0.05, lambda_sparse=1.0, sparse_warmup=0)
    assert "log_lambda_sparse" in wm.state_dict()
    b = batch(VEC)
    rates = [float(wm.loss(b)[2]["wm/change_rate"]) for _ in range(3)]
    assert min(rates) > 0.05  # gates open on most steps at initialisation
    lam = float(wm.log_lambda_sparse.exp())
    assert lam > 1.0, (rates, lam)
    wm.eval()
    wm.loss(b)
    assert float(wm.log_lambda_sparse.exp()) == lam
    assert "log_lambda_sparse" not in make("s2hwm_flat", VEC).state_dict()
    # With a warmup, lambda stays at its initial value until the ramp is done, then moves.
    wm = make("s2hwm_flat", VEC, target_change_rate=0.05, lambda_sparse=1.0, sparse_warmup=3)
    for _ in range(3):
        wm.loss(b)
    assert float(wm.log_lambda_sparse.exp()) == 1.0
    wm.loss(b)
    assert float(wm.log_lambda_sparse.exp()) > 1.0
    with pytest.raises(ConfigError, match="target_change_rate"):
        make_config("s2hwm", "debug", {"world_model": {"target_change_rate": 1.5}})


def _grads(wm, b, names):
    wm.zero_grad()
    wm.loss(b)[3].backward()
    params = dict(wm.named_parameters())
    return [params[n].grad.abs().sum().item() if params[n].grad is not None else 0.0 for n in names]


def test_context_grad_coarse_keeps_the_fine_losses_out_of_the_context():
    """context_grad "coarse": the fine model's losses do not reach the context cell, and the
    coarse path's losses do not reach the encoder; "all" (THICK): both do."""
    b = batch(VEC, B=4, T=8)
    fine_only = {"coarse_scale": 0.0, "lambda_sparse": 0.0}
    coarse_only = {
        "vector_scale": 0.0,
        "reward_scale": 0.0,
        "cont_scale": 0.0,
        "dyn_scale": 0.0,
        "rep_scale": 0.0,
        "free_bits": 0.0,
    }
    cell = ["rssm.ctx.weight", "rssm.ctx_in.0.weight"]
    encoder = [n for n, _ in make("s2hwm").named_parameters() if n.startswith("encoder.")]
    for grad, expect in (("all", True), ("coarse", False)):
        g_cell = _grads(make("s2hwm", context_grad=grad, **fine_only), b, cell)
        g_enc = _grads(make("s2hwm", context_grad=grad, **coarse_only), b, encoder)
        assert (min(g_cell) > 0) == expect, (grad, g_cell)
        assert (max(g_enc) > 0) == expect, (grad, g_enc)
    # the coarse losses still train the context cell under "coarse"
    assert min(_grads(make("s2hwm", context_grad="coarse", **coarse_only), b, cell)) > 0
    with pytest.raises(ConfigError, match="context_grad"):
        make_config("s2hwm", "debug", {"world_model": {"context_grad": "fine"}})
