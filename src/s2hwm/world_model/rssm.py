"""DreamerV3 RSSM with an optional sparse context (paper Eq. sparse-context-update; THICK).

One step t (prev = (h_{t-1}, z_{t-1}, m_{t-1}), action a_{t-1}):
    x_t = act(LN(W [z_{t-1}, a_{t-1}]))                           shared input layer
    (m~_t, rho_t) = Phi_ctx(x_t, m_{t-1}):  m~ = tanh(W_r u), rho = ReLU(tanh(W_g u + eps)),
        u = [x_t, m_{t-1}], eps ~ N(0, gate_noise^2) in training only
    m_t = rho_t * m~_t + (1 - rho_t) * m_{t-1};  g_t = ST(rho_t)     Eq. (sparse-context-update)
    h_t = BlockGRU([x_t, m_t], h_{t-1})
    prior p(z_t | h_t, m_t), posterior q(z_t | h_t, m_t, e_t)        categoricals with unimix
With `context: false` every m-part has size 0 and this is the plain DreamerV3 RSSM.

A state is a dict of tensors with leading dims [...]: `deter` [..., D], `stoch` [..., S*K]
(flattened straight-through one-hot samples), `logits` [..., S, K] (log-probabilities of the
unimix distribution), and with context `context` [..., M], `rho` [..., M], `gate` [..., M].

Speed: `observe` projects embeddings and actions for all steps before its time loop, computes
the prior after the loop (it is not needed to advance the posterior), draws all sampling noise
up front, and stacks per-step outputs once. `imagine` (no-grad fast path) writes features into
one preallocated buffer.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn

from s2hwm.config import WorldModelConfig
from s2hwm.nets import fused
from s2hwm.nets.distributions import (
    cdf_index,
    cdf_sample_st,
    straight_through,
    unimix_logp,
    unimix_probs,
)
from s2hwm.nets.layers import MLP, BlockGRU, Norm, SplitLinear, bf16_autocast, onehot_linear
from s2hwm.world_model import observe_loop

State = dict[str, Tensor]


def binary_gate(rho: Tensor) -> Tensor:
    """g = ST(rho): 1 where rho > 0 else 0 forward, identity gradient to rho. [...] -> [...]"""
    return straight_through((rho > 0).to(rho.dtype), rho)


class RSSM(nn.Module):
    def __init__(self, cfg: WorldModelConfig, embed_size: int, action_size: int):
        super().__init__()
        self.stoch, self.classes, self.deter = cfg.stoch, cfg.classes, cfg.deter
        self.zsize = cfg.stoch * cfg.classes
        self.msize = cfg.context_size if cfg.context else 0
        self.context = cfg.context
        self.unimix = cfg.unimix
        self.gate_noise = cfg.gate_noise
        self.gate_grad = cfg.gate_grad
        self.action_size = action_size
        self.act_name = cfg.act
        bias = cfg.norm == "none"
        Z, A, M, D, H = self.zsize, action_size, self.msize, cfg.deter, cfg.hidden
        self.img_in = SplitLinear([Z, A], H, bias=bias)
        self.img_in_norm = Norm(H, cfg.norm)
        if self.context:
            # Candidate and gate pre-activations in one layer: [.., :M] -> m~, [.., M:] -> rho.
            self.ctx = SplitLinear([H, M], 2 * M)
        self.gru = BlockGRU([H, M], D, cfg.gru_blocks, cfg.norm)
        self.prior_hid = SplitLinear([D, M], H, bias=bias)
        self.prior_norm = Norm(H, cfg.norm)
        self.prior_out = SplitLinear([H], Z)
        self.post_hid = SplitLinear([D, M, embed_size], H, bias=bias)
        self.post_norm = Norm(H, cfg.norm)
        self.post_out = SplitLinear([H], Z)
        if self.context:
            # Coarse prior p_c(z_t | m_t, z_{t-1}, a_{t-1}) (THICK): no h.
            self.coarse = MLP([M, Z, A], H, 1, out=Z, act=cfg.act, norm=cfg.norm)

    # ------------------------------------------------------------ state helpers

    @property
    def feat_size(self) -> int:
        return self.zsize + self.deter + self.msize

    def initial(self, batch: int, device=None) -> State:
        """All-zero state. -> state [batch]"""
        dev = device if device is not None else self.prior_out.weights[0].device
        state = {
            "deter": torch.zeros(batch, self.deter, device=dev),
            "stoch": torch.zeros(batch, self.zsize, device=dev),
            "logits": torch.zeros(batch, self.stoch, self.classes, device=dev),
        }
        if self.context:
            for key in ("context", "rho", "gate"):
                state[key] = torch.zeros(batch, self.msize, device=dev)
        return state

    def feat(self, state: State) -> Tensor:
        """f = [z, h, m] (paper Eq. context-augmented-feature). -> [..., Z + D + M]"""
        parts = [state["stoch"], state["deter"]]
        if self.context:
            parts.append(state["context"])
        return torch.cat(parts, -1)

    def _sample(self, raw: Tensor, noise: Tensor | None, sample: bool) -> Tensor:
        """Straight-through one-hot z; noise: uniforms [N, S]. raw logits [N, Z] -> [N, Z]"""
        n = raw.shape[0]
        probs = unimix_probs(raw.view(n, self.stoch, self.classes), self.unimix)
        if sample:
            if noise is None:
                noise = torch.rand(n, self.stoch, device=raw.device)
            return cdf_sample_st(probs, noise).view(n, self.zsize)
        hard = (probs == probs.amax(-1, keepdim=True)).to(probs.dtype)
        return straight_through(hard, probs).view(n, self.zsize)

    def onehot_index(self, z: Tensor) -> Tensor:
        """Flat positions of the ones of one-hot latents (samples, not argmax ties):
        z [..., S * K] -> int64 [..., S], entry s = k + s K."""
        S, K = self.stoch, self.classes
        offsets = torch.arange(S, device=z.device) * K
        return z.detach().view(*z.shape[:-1], S, K).argmax(-1) + offsets

    def _logp(self, raw: Tensor) -> Tensor:
        """Raw logits [..., Z] -> unimix log-probabilities [..., S, K]."""
        return unimix_logp(raw.view(*raw.shape[:-1], self.stoch, self.classes), self.unimix)

    def _gate_noise(self, shape, device) -> Tensor | None:
        if self.context and self.training and self.gate_noise > 0:
            return torch.randn(shape, device=device) * self.gate_noise
        return None

    def _context(
        self, x: Tensor, m_prev: Tensor, noise: Tensor | None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Eq. (sparse-context-update). x: [N, H], m_prev: [N, M] -> m, rho, g: [N, M]"""
        y = self.ctx(x, m_prev).float()
        M = self.msize
        cand = torch.tanh(y[:, :M])
        pre = y[:, M:] if noise is None else y[:, M:] + noise
        t = torch.tanh(pre)
        rho = torch.relu(t)
        through = self.gate_grad in ("through", "through_candidate") and torch.is_grad_enabled()
        if through:
            # Same values; where the gate is closed the gradient of tanh passes (a
            # straight-through ReLU), so a closed gate still learns whether opening would help.
            rho = rho + torch.where(t > 0, 0.0, t - t.detach())
        m = torch.lerp(m_prev, cand, rho)
        if through and self.gate_grad == "through_candidate":
            # Same values; the candidate gets the gradient it would get with the gate open
            # (d m / d m~ = 1 instead of rho), so it learns what to write while its gate is shut.
            m = m + (cand - cand.detach()) * (1.0 - rho.detach())
        return m, rho, binary_gate(rho)

    def _core(
        self,
        h: Tensor,
        z: Tensor,
        m: Tensor | None,
        a_proj: Tensor,
        gate_noise: Tensor | None,
        rec: Tensor | None = None,
        z_index: Tensor | None = None,
        h16: Tensor | None = None,
        fused_gru: bool = False,
    ) -> tuple[Tensor, Tensor | None, Tensor | None, Tensor | None]:
        """Deterministic part of a step. a_proj = W_a a_{t-1} (+ bias), precomputed;
        rec: optional dense block-diagonal GRU matrix (see BlockGRU.dense_recurrent);
        z_index: optional flat one-hot indices of z [N, S] (no-autograd fast path);
        h16: optional bf16(h) for the recurrent product under bf16 autocast (the cast it makes);
        fused_gru: the GRU's gates and update as one kernel (no autograd; BlockGRU.step).

        -> h_t [N, D], m_t, rho_t, g_t [N, M] (None without context)
        """
        if z_index is not None:
            pre = None
            if bf16_autocast(a_proj):  # one pass, bf16 out (what the dense layer gives)
                pre = fused.onehot_linear_bf16(z_index, self.img_in.weights[0], None, a_proj)
            if pre is None:
                pre = a_proj + onehot_linear(z_index, self.img_in.weights[0])
        else:
            pre = self.img_in.accumulate(a_proj, 0, z)
        x = self.img_in_norm.act(pre, self.act_name)
        rho = gate = None
        if self.context:
            m, rho, gate = self._context(x, m, gate_noise)
            gx = self.gru.inp(x, m)
        else:
            gx = self.gru.inp.part(0, x, bias=True)
        return self.gru.step(gx, h, rec, h16, fused_gru), m, rho, gate

    def _prior_raw(self, h: Tensor, m: Tensor | None) -> Tensor:
        """Raw prior logits from [h, m]. [..., D], [..., M] -> [..., Z]"""
        pre = self.prior_hid(h, m) if self.context else self.prior_hid.part(0, h, bias=True)
        return self.prior_out(self.prior_norm.act(pre, self.act_name))

    def _post_raw(self, h: Tensor, m: Tensor | None, e_proj: Tensor) -> Tensor:
        """Raw posterior logits; e_proj = W_e e_t (+ bias) precomputed. -> [N, Z]"""
        pre = self.post_hid.accumulate(e_proj, 0, h)
        if self.context:
            pre = self.post_hid.accumulate(pre, 1, m)
        return self.post_out(self.post_norm.act(pre, self.act_name))

    def _proj_action(self, action: Tensor) -> Tensor:
        return self.img_in.part(1, action, bias=True)

    def _proj_embed(self, embed: Tensor) -> Tensor:
        return self.post_hid.part(2, embed, bias=True)

    def _state(self, h, z, raw, m, rho, gate) -> State:
        state = {"deter": h, "stoch": z, "logits": self._logp(raw)}
        if self.context:
            state.update(context=m, rho=rho, gate=gate)
        return state

    # ------------------------------------------------------------ single steps (public API)

    def img_step(
        self, prev: State, prev_action: Tensor, sample: bool = True, noise: Tensor | None = None
    ) -> State:
        """Prior step p(z_t | h_t, m_t), with the context update. [N] states -> state [N]

        prev_action: [N, A] (one-hot for discrete). noise: optional uniforms [N, S].
        """
        m = prev.get("context")
        h, m, rho, gate = self._core(
            prev["deter"],
            prev["stoch"],
            m,
            self._proj_action(prev_action),
            self._gate_noise(m.shape, m.device) if m is not None else None,
        )
        raw = self._prior_raw(h, m)
        return self._state(h, self._sample(raw, noise, sample), raw, m, rho, gate)

    def obs_step(
        self,
        prev: State,
        prev_action: Tensor,
        embed: Tensor,
        is_first: Tensor,
        sample: bool = True,
        noise: Tensor | None = None,
    ) -> State:
        """Posterior step q(z_t | h_t, m_t, e_t); resets prev state and action where is_first.

        prev: state [N]; prev_action [N, A]; embed [N, E]; is_first [N] bool -> state [N]
        """
        keep = (~is_first.bool()).to(embed.dtype if embed.is_floating_point() else torch.float32)
        keep = keep.unsqueeze(-1)
        m = prev["context"] * keep if self.context else None
        h, m, rho, gate = self._core(
            prev["deter"] * keep,
            prev["stoch"] * keep,
            m,
            self._proj_action(prev_action * keep),
            self._gate_noise(m.shape, m.device) if m is not None else None,
        )
        raw = self._post_raw(h, m, self._proj_embed(embed))
        return self._state(h, self._sample(raw, noise, sample), raw, m, rho, gate)

    # ------------------------------------------------------------ sequences

    def observe(
        self,
        embed: Tensor,
        prev_action: Tensor,
        is_first: Tensor,
        start: State | None = None,
        sample: bool = True,
        noise: Tensor | None = None,
    ) -> tuple[State, State]:
        """Posterior over a sequence, prior computed after the loop. Time-major.

        embed [T, B, E]; prev_action [T, B, A] (a_{t-1}, zero where is_first); is_first [T, B]
        -> post, prior: states [T, B] (prior has `logits` only, plus the coarse prior
        `coarse_logits` with context). noise: optional sampling uniforms [T, B, S].
        """
        T, B = embed.shape[:2]
        if start is None:
            start = self.initial(B, embed.device)
        keep = (~is_first.bool()).float().unsqueeze(-1)  # [T, B, 1]
        e_proj = self._proj_embed(embed)  # [T, B, H], all steps at once
        a_proj = self._proj_action(prev_action)
        if sample and noise is None:
            noise = torch.rand(T, B, self.stoch, device=embed.device)
        gnoise = self._gate_noise((T, B, self.msize), embed.device)
        h, z = start["deter"], start["stoch"]
        m = start.get("context")
        hs, zs, raws, ms, rhos, gates = [], [], [], [], [], []
        resets = is_first.any(1).tolist()  # one host read; steps without resets skip the masks
        # The loop's matmuls have B rows: ATen's bf16 would not speed them up but would add a
        # cast per input, so the loop runs in fp32 under bf16 autocast too, except its per-step
        # products, which the node runs as AMX tiles there (observe_loop.AMX_STEPS).
        if observe_loop.applies(self, embed, sample):  # the loop as one C++ autograd node
            bf16 = bf16_autocast(embed)
            with torch.autocast(embed.device.type, enabled=False):
                hs, zs, raws = observe_loop.posterior_loop(
                    self, e_proj.float(), a_proj.float(), keep, resets, noise, h, z, bf16
                )
            post = self._state(hs, zs, raws, None, None, None)
            return post, {"logits": self._logp(self._prior_raw(hs, None))}
        with torch.autocast(embed.device.type, enabled=False):
            # unbind: the backward of T per-step views is one stack, not T zero-filled
            # full-size gradients (what indexing e_proj[t] would cost).
            e_steps, a_steps = e_proj.float().unbind(0), a_proj.float().unbind(0)
            rec = self.gru.dense_recurrent()
            for t in range(T):
                if resets[t]:
                    k = keep[t]
                    h, z = h * k, z * k
                    if m is not None:
                        m = m * k
                h, m, rho, gate = self._core(
                    h, z, m, a_steps[t], gnoise[t] if gnoise is not None else None, rec
                )
                raw = self._post_raw(h, m, e_steps[t])
                z = self._sample(raw, noise[t] if sample else None, sample)
                hs.append(h)
                zs.append(z)
                raws.append(raw)
                if self.context:
                    ms.append(m)
                    rhos.append(rho)
                    gates.append(gate)
        h_all, z_all = torch.stack(hs), torch.stack(zs)
        m_all = torch.stack(ms) if self.context else None
        post = self._state(
            h_all,
            z_all,
            torch.stack(raws),
            m_all,
            torch.stack(rhos) if self.context else None,
            torch.stack(gates) if self.context else None,
        )
        prior = {"logits": self._logp(self._prior_raw(h_all, m_all))}
        if self.context:
            z_prev = torch.cat([start["stoch"].unsqueeze(0), z_all[:-1]], 0) * keep
            coarse = self.coarse(m_all, z_prev, prev_action)
            prior["coarse_logits"] = self._logp(coarse)
        return post, prior

    def imagine(
        self,
        start: State,
        policy: Callable[[Tensor, int], Tensor],
        horizon: int,
        grad: bool = False,
        policy_grad: bool = False,
        policy_copies: bool = False,
    ) -> dict[str, Tensor]:
        """Roll the prior forward under `policy(feat_t [N, F], t, extra_t) -> action [N, A]`.

        extra_t: a dict with what else is known of state t: `gate` (the binary event evidence
        g_t [N, M], with context), so a policy can apply an acceptance rule (the hierarchical
        agent's manager schedule), and on the no-autograd path `stoch_index` (the flat one-hot
        indices of z_t [N, S], for MLP.forward_sparse).

        start: state [N] -> dict with `feat` [H+1, N, F], `action` [H, N, A], `deter`,
        `stoch` [H+1, N, ...] and with context `context`, `rho`, `gate` [H+1, N, M]
        (index 0 is the start state). Prior logits are not kept.
        grad=False (REINFORCE): the world model runs without autograd and writes into one
        preallocated buffer; the policy runs without autograd too unless policy_grad=True,
        in which case it gets its own copy of feat_t and may keep outputs with gradients
        (e.g. its logits, so no second actor pass is needed); with policy_copies=True it gets
        a view of the buffer instead and must copy what its graph keeps (later steps write
        into the buffer: autograd then raises, it does not compute wrong gradients).
        grad=True: gradients flow through dynamics and policy (dynamics backprop).
        """
        N = start["deter"].shape[0]
        M, dev = self.msize, start["deter"].device
        noise = torch.rand(horizon, N, self.stoch, device=dev)
        gnoise = self._gate_noise((horizon, N, M), dev)
        h, z = start["deter"].detach(), start["stoch"].detach()
        m = start["context"].detach() if self.context else None
        rho, gate = (
            (start["rho"].detach(), start["gate"].detach()) if self.context else (None, None)
        )
        if not grad:
            copy = policy_grad and not policy_copies
            return self._imagine_fast(
                h, z, m, rho, gate, policy, horizon, noise, gnoise, policy_grad, copy
            )
        feats, actions, keep = [self._cat(z, h, m)], [], {"deter": [h], "stoch": [z]}
        if self.context:
            keep.update(context=[m], rho=[rho], gate=[gate])
        for t in range(horizon):
            a = policy(feats[-1], t, {"gate": gate} if self.context else {})
            h, m, rho, gate = self._core(
                h, z, m, self._proj_action(a), gnoise[t] if gnoise is not None else None
            )
            z = self._sample(self._prior_raw(h, m), noise[t], True)
            feats.append(self._cat(z, h, m))
            actions.append(a)
            for key, val in (
                ("deter", h),
                ("stoch", z),
                ("context", m),
                ("rho", rho),
                ("gate", gate),
            ):
                if key in keep:
                    keep[key].append(val)
        out = {key: torch.stack(vals) for key, vals in keep.items()}
        out.update(feat=torch.stack(feats), action=torch.stack(actions))
        return out

    def _cat(self, z: Tensor, h: Tensor, m: Tensor | None) -> Tensor:
        return torch.cat([z, h, m] if m is not None else [z, h], -1)

    def _imagine_fast(
        self, h, z, m, rho, gate, policy, horizon, noise, gnoise, policy_grad, copy_feat
    ):
        N, Z, D, M = h.shape[0], self.zsize, self.deter, self.msize
        S, K = self.stoch, self.classes
        feat = torch.empty(horizon + 1, N, Z + D + M, device=h.device)
        index = torch.empty(horizon + 1, N, S, dtype=torch.int64, device=h.device)
        rhos = torch.empty(horizon + 1, N, M, device=h.device) if self.context else None
        offsets = torch.arange(S, device=h.device) * K  # flat index of latent s, class k
        actions = None

        def write(t, idx, h, m, rho):  # z as ones at its indices (idx None: already written)
            if idx is not None:
                index[t] = idx
                feat[t, :, :Z].zero_().scatter_(1, idx, 1.0)
            feat[t, :, Z : Z + D].copy_(h)
            if self.context:
                feat[t, :, Z + D :].copy_(m)
                rhos[t].copy_(rho)

        # Under bf16 autocast h_t is cast once per step, for the prior, the actor and the next
        # step's recurrent product (each would cast the same fp32 h_t again).
        cast = bf16_autocast(h)
        with torch.no_grad():
            idx = self.onehot_index(z)
            write(0, idx, h, m, rho)
            h16 = h.to(torch.bfloat16) if cast else None
            for t in range(horizon):
                extra = {"stoch_index": idx}
                if h16 is not None and not self.context:
                    extra["rest"] = h16  # = feat[t, :, Z:] in bf16
                if self.context:
                    extra["gate"] = (rhos[t] > 0).float()
                if policy_grad:  # a fresh input: later writes into `feat` must not touch it
                    with torch.enable_grad():
                        a = policy(feat[t].clone() if copy_feat else feat[t], t, extra).detach()
                else:
                    a = policy(feat[t], t, extra)
                if actions is None:
                    actions = torch.empty(horizon, *a.shape, device=a.device, dtype=a.dtype)
                actions[t].copy_(a)
                gn = gnoise[t] if gnoise is not None else None
                h, m, rho, _ = self._core(
                    h,
                    None,
                    m,
                    self._proj_action(a),
                    gn,
                    z_index=idx,
                    h16=h16,
                    fused_gru=not self.context,  # S2-HWM's fp32 numerics left as they are
                )
                h16 = h.to(torch.bfloat16) if cast else None
                raw = self._prior_raw(h16 if cast else h, m).view(N, S, K)
                if fused.unimix_cdf_onehot(
                    raw, noise[t], self.unimix, feat[t + 1, :, :Z], index[t + 1]
                ):
                    idx = index[t + 1]
                    write(t + 1, None, h, m, rho)
                else:
                    idx = cdf_index(unimix_probs(raw, self.unimix), noise[t]) + offsets
                    write(t + 1, idx, h, m, rho)
        out = {
            "feat": feat,
            "action": actions,
            "stoch": feat[..., :Z],
            "stoch_index": index,  # flat positions of the ones in `stoch` [H+1, N, S]
            "deter": feat[..., Z : Z + D],
        }
        if self.context:
            out.update(context=feat[..., Z + D :], rho=rhos, gate=(rhos > 0).float())
        return out
