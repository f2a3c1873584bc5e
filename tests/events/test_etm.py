"""Event Transition Model: encodings, chaining, training signal and gradient isolation."""

import torch
import torch.nn.functional as F

from s2hwm.config import ETMConfig, EventsConfig
from s2hwm.events.etm import ETM
from s2hwm.nets.distributions import symexp, symlog, twohot_encode


def make_etm(**kw):
    cfg = ETMConfig(enabled=True, units=64, layers=2, modes=4, lr=1e-3, **kw)
    return ETM(cfg, stoch=2, classes=3, context_size=2, max_len=8)


def test_twohot_roundtrip_and_symlog():
    bins = torch.linspace(-20, 20, 255)
    x = torch.tensor([-3.3, 0.0, 0.07, 5.5, 30.0])
    enc = twohot_encode(x, 255)
    assert torch.allclose(enc.sum(-1), torch.ones(5))
    dec = (enc * bins).sum(-1)
    assert torch.allclose(dec, x.clamp(-20, 20), atol=1e-5)
    assert torch.allclose(symexp(symlog(x)), x, atol=1e-4)


def test_chain_feeds_predicted_z_back_and_keeps_context():
    etm = make_etm()
    seen = []

    def fake_predict(x):
        seen.append(x.clone())
        n = x.shape[0]
        z = torch.zeros(n, 6)
        z[:, len(seen) % 6] = 1.0
        ones = torch.ones(n)
        out = {"z": z, "duration": 2 * ones, "reward": ones * len(seen), "cont": ones}
        return out

    etm.predict = fake_predict
    z0 = F.one_hot(torch.tensor([0, 1]), 6).float()
    m = torch.tensor([[0.5, -0.5], [1.0, 2.0]])
    out = etm.chain(z0, m, steps=3)
    assert out["z"].shape == (3, 2, 6) and out["reward"].shape == (3, 2)
    assert torch.equal(seen[0], torch.cat([z0, m], -1))
    for j in (1, 2):
        assert torch.equal(seen[j][:, :6], out["z"][j - 1])  # x_j = [z^_j, m~_H]
        assert torch.equal(seen[j][:, 6:], m)
    assert out["reward"][:, 0].tolist() == [1.0, 2.0, 3.0]


def synthetic(n, gen):
    """x -> two equally likely outcomes; the mode decides next z, duration and reward."""
    zi = torch.randint(0, 3, (n, 2), generator=gen)
    z = F.one_hot(zi, 3).float().flatten(-2)
    m = torch.randn(n, 2, generator=gen)
    branch = torch.randint(0, 2, (n,), generator=gen)
    nxt = torch.stack([(zi[:, 0] + 1 + branch) % 3, zi[:, 1]], -1)
    z_next = F.one_hot(nxt, 3).float()
    duration = (2 + 3 * branch).float()
    reward = torch.where(branch == 1, 1.0, 0.0) + zi[:, 1].float()
    return z, m, z_next, duration, reward


def test_etm_learns_multimodal_segment_transitions():
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    etm = make_etm(kl_balance=0.8)
    first = last = None
    for step in range(250):
        z, m, z_next, dur, rew = synthetic(128, gen)
        x = etm.event_state(z, m)
        loss, parts = etm.loss(x, z_next, dur, rew, torch.zeros(128))
        etm.opt.zero_grad()
        loss.backward()
        etm.opt.step()
        if step == 0:
            first = parts
        last = parts
    # Posterior modes carry the branch: state/duration/reward losses fall far below chance.
    assert last["etm/loss_state"] < 0.3 * first["etm/loss_state"]
    assert last["etm/loss_duration"] < 0.3 * first["etm/loss_duration"]
    assert last["etm/loss_reward"] < 0.3 * first["etm/loss_reward"]
    # The prior's argmax mode gives one of the two observed outcomes.
    z, m, z_next, dur, rew = synthetic(64, gen)
    pred = etm.predict(etm.event_state(z, m))
    close = ((pred["duration"] - 2).abs() < 0.5) | ((pred["duration"] - 5).abs() < 0.5)
    assert close.float().mean() > 0.9
    # z^ matches the second latent (deterministic) almost everywhere.
    zhat = pred["z"].reshape(64, 2, 3)
    assert (zhat[:, 1].argmax(-1) == z_next[:, 1].argmax(-1)).float().mean() > 0.9


def test_train_step_uses_accepted_segments_and_sends_no_gradient_back():
    torch.manual_seed(0)
    etm = make_etm()
    B, T = 2, 10
    stoch = F.one_hot(torch.randint(0, 3, (B, T, 2)), 3).float().flatten(-2).requires_grad_()
    logits = torch.randn(B, T, 2, 3, requires_grad=True)
    context = torch.randn(B, T, 2, requires_grad=True)
    gate = torch.zeros(B, T, 2)
    gate[:, [0, 3, 7], 0] = 1.0
    post = {"stoch": stoch, "logits": logits, "context": context, "gate": gate}
    reward = torch.zeros(B, T)
    reward[:, 2] = 1.0
    batch = {
        "reward": reward,
        "is_first": torch.zeros(B, T, dtype=torch.bool),
        "is_last": torch.zeros(B, T, dtype=torch.bool),
        "is_terminal": torch.zeros(B, T, dtype=torch.bool),
    }
    before = [p.clone() for p in etm.parameters()]
    metrics = EventsConfig(etm_threshold=1.0, etm_max_len=8)
    out = etm.train_step(post, batch, metrics)
    assert out["etm/segments"] == 4  # [0, 3) and [3, 7) in each row
    assert out["events/etm_seg_len"] == 3.5
    for k in ("etm/loss_state", "etm/loss_duration", "etm/loss_reward", "etm/kl"):
        assert k in out
    assert any(not torch.equal(a, b) for a, b in zip(before, etm.parameters()))
    assert stoch.grad is None and logits.grad is None and context.grad is None
