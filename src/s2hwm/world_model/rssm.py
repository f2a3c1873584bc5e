"""DreamerV3 RSSM with an optional sparse context (paper Eq. sparse-context-update; THICK).

One step t from prev = (h_{t-1}, z_{t-1}, m_{t-1}) and action a_{t-1}:
    x_t = act(LN(W [z_{t-1}, a_{t-1}]))                                   shared input layer
    (m~_t, rho_t) = Phi_ctx(x_t, m_{t-1}):  m~ = tanh(W_r u), rho = ReLU(tanh(W_g u + eps)),
        u = [x_t, m_{t-1}], eps ~ N(0, gate_noise^2) in training only
    m_t = rho_t * m~_t + (1 - rho_t) * m_{t-1};  g_t = ST(rho_t)   Eq. (sparse-context-update)
    h_t = BlockGRU([x_t, m_t], h_{t-1})
    prior p(z_t | h_t, m_t), posterior q(z_t | h_t, m_t, e_t)             categoricals with unimix
        (posterior_input "context": q(z_t | m_t, e_t), no h)
    with coarse_latent, a separate coarse latent z^c: q_c(z^c_t | m_t, e_t) when observing,
        p_c(z^c_t | m_t, z^c_{t-1}, a_{t-1}) when imagining; Phi_ctx reads [z^c_{t-1}, a_{t-1}]
    coarse prior p_c(z_t | m_t, z_{t-1}, a_{t-1})                        (THICK; no h)
        (coarse_stoch false: p_c(z_t | m_t, a_{t-1}); coarse_action false: no a_{t-1})
With `context: false` every m-part has size 0 and this is the plain DreamerV3 RSSM.

A state is a dict of tensors with leading dims [...]: `deter` h [..., D], `stoch` z [..., S*K]
(flattened straight-through one-hot samples), `logits` [..., S, K] (log-probabilities of the
unimix distribution), and with context `context` m, `rho` and `gate` g [..., M].
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn

from s2hwm.config import WorldModelConfig
from s2hwm.nets.distributions import cdf_sample, straight_through, unimix_logp, unimix_probs
from s2hwm.nets.layers import MLP, BlockGRU, activation, linear, norm

State = dict[str, Tensor]
Policy = Callable[[Tensor, int, State], Tensor]

GATE_GRADS = ("relu", "through", "through_candidate")


def binary_gate(rho: Tensor) -> Tensor:
    """g = ST(rho): 1 where rho > 0 else 0 forward, identity gradient to rho. [...] -> [...]"""
    return straight_through((rho > 0).to(rho.dtype), rho)


def sparse_context_update(
    cand_pre: Tensor, gate_pre: Tensor, m_prev: Tensor, gate_grad: str = "relu"
) -> tuple[Tensor, Tensor, Tensor]:
    """Eq. (sparse-context-update) from the pre-activations of m~ and rho (noise included).

    cand_pre, gate_pre, m_prev: [..., M] -> m_t, rho_t, g_t: [..., M]
    gate_grad: "relu" (THICK / GateL0RD: no gradient into a closed gate); "through" (same
    values; the gradient of tanh also passes where the gate is closed, so a closed gate still
    learns whether opening would help); "through_candidate" ("through", and the candidate gets
    the gradient of an open gate, d m / d m~ = 1, so it learns what to write while shut).
    """
    if gate_grad not in GATE_GRADS:
        raise ValueError(f"gate_grad {gate_grad!r} is not one of {', '.join(GATE_GRADS)}")
    cand = torch.tanh(cand_pre)
    t = torch.tanh(gate_pre)
    rho = torch.relu(t)
    through = gate_grad != "relu" and torch.is_grad_enabled()
    if through:
        rho = rho + torch.where(t > 0, 0.0, t - t.detach())
    m = torch.lerp(m_prev, cand, rho)
    if through and gate_grad == "through_candidate":
        m = m + (cand - cand.detach()) * (1.0 - rho.detach())
    return m, rho, binary_gate(rho)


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
        # context_grad "coarse": the fine model reads sg(m) and the coarse posterior sg(e).
        self.coarse_only = self.context and cfg.context_grad == "coarse"
        self.action_size = action_size
        Z, A, M, D, H = self.zsize, action_size, self.msize, cfg.deter, cfg.hidden
        self.img_in = nn.Sequential(
            linear(Z + A, H, bias=cfg.norm == "none"), norm(H, cfg.norm), activation(cfg.act)
        )
        self.coarse_latent = self.context and cfg.coarse_latent
        if self.context:
            self.ctx = linear(H + M, 2 * M)  # [..., :M] -> m~, [..., M:] -> rho
            self.coarse_action, self.coarse_stoch = cfg.coarse_action, cfg.coarse_stoch
            coarse_in = M + (Z if cfg.coarse_stoch else 0) + (A if cfg.coarse_action else 0)
            self.coarse = MLP(coarse_in, H, 1, out=Z, act=cfg.act, norm_kind=cfg.norm)
        if self.coarse_latent:
            # The coarse path's own latent z^c: posterior q_c(z^c_t | m_t, e_t) (no h), prior
            # p_c (self.coarse) in imagination; the context cell reads [z^c_{t-1}, a_{t-1}].
            self.ctx_in = nn.Sequential(
                linear(Z + A, H, bias=cfg.norm == "none"), norm(H, cfg.norm), activation(cfg.act)
            )
            self.cpost_in = linear(M, H, bias=cfg.norm == "none")
            self.cpost_embed = linear(embed_size, H, bias=False)
            self.cpost_out = nn.Sequential(norm(H, cfg.norm), activation(cfg.act), linear(H, Z))
        self.gru = BlockGRU(H + M, D, cfg.gru_blocks, cfg.norm)
        self.prior = MLP(D + M, H, 1, out=Z, act=cfg.act, norm_kind=cfg.norm)
        # The posterior's hidden layer W [h, m, e] as W_hm [h, m] + W_e e: `observe` projects
        # the embeddings of all steps in one product before its time loop.
        self.post_full = cfg.posterior_input == "full"
        post_size = D + M if self.post_full else M
        self.post_in = linear(post_size, H, bias=cfg.norm == "none") if post_size else None
        self.post_embed = linear(embed_size, H, bias=False)
        self.post_out = nn.Sequential(norm(H, cfg.norm), activation(cfg.act), linear(H, Z))

    # ------------------------------------------------------------ state helpers

    @property
    def feat_size(self) -> int:
        return self.zsize + self.deter + self.msize

    def initial(self, batch: int, device=None) -> State:
        """All-zero state. -> state [batch]"""
        dev = device if device is not None else self.prior.net[-1].weight.device
        state = {
            "deter": torch.zeros(batch, self.deter, device=dev),
            "stoch": torch.zeros(batch, self.zsize, device=dev),
            "logits": torch.zeros(batch, self.stoch, self.classes, device=dev),
        }
        for key in ("context", "rho", "gate") if self.context else ():
            state[key] = torch.zeros(batch, self.msize, device=dev)
        if self.coarse_latent:
            state["coarse_stoch"] = torch.zeros(batch, self.zsize, device=dev)
            state["coarse_logits"] = torch.zeros(batch, self.stoch, self.classes, device=dev)
        return state

    def feat(self, state: State) -> Tensor:
        """f = [z, h, m] (paper Eq. context-augmented-feature). -> [..., Z + D + M]"""
        parts = [state["stoch"], state["deter"]]
        if self.context:
            parts.append(self._fine_m(state["context"]))
        return torch.cat(parts, -1)

    def _fine_m(self, m: Tensor | None) -> Tensor | None:
        """The context as the fine model reads it: m, or sg(m) with context_grad "coarse"."""
        return m.detach() if self.coarse_only and m is not None else m

    def coarse_z(self, state: State) -> tuple[Tensor, Tensor]:
        """The latent the coarse path reads: (z^c, its log-probs) with `coarse_latent`, else the
        fine (z, log-probs). state [...] -> ([..., S*K], [..., S, K])"""
        if self.coarse_latent:
            return state["coarse_stoch"], state["coarse_logits"]
        return state["stoch"], state["logits"]

    def _cat(self, *parts: Tensor | None) -> Tensor:
        """Concatenate the inputs that exist (the context is None without context)."""
        return torch.cat([p for p in parts if p is not None], -1)

    def _dist(self, raw: Tensor, sample: bool) -> tuple[Tensor, Tensor]:
        """raw logits [N, S*K] -> (straight-through one-hot z [N, S*K], log-probs [N, S, K])."""
        raw = raw.float().view(*raw.shape[:-1], self.stoch, self.classes)
        probs = unimix_probs(raw, self.unimix)
        logp = torch.log(probs) if self.unimix > 0 else unimix_logp(raw, 0.0)
        if sample:
            u = torch.rand(probs.shape[:-1], device=raw.device)
            hard = cdf_sample(probs, u)
        else:
            hard = (probs == probs.amax(-1, keepdim=True)).to(probs.dtype)
        return straight_through(hard, probs).flatten(-2), logp

    def _posterior(self, state: State, embed_proj: Tensor, sample: bool) -> State:
        """q(z_t | h_t, m_t, e_t) from the step's deterministic part; embed_proj = W_e e_t."""
        pre = embed_proj
        if self.post_in is not None:
            h = state["deter"] if self.post_full else None
            pre = pre + self.post_in(self._cat(h, self._fine_m(state.get("context"))))
        state["stoch"], state["logits"] = self._dist(self.post_out(pre), sample)
        return state

    def _coarse_prior(self, m: Tensor, z_prev: Tensor, prev_action: Tensor) -> Tensor:
        """Raw logits of p_c(z^c_t | m_t[, z^c_{t-1}][, a_{t-1}]). [..., M], [..., Z], [..., A]
        -> [..., Z]"""
        z_prev = z_prev if self.coarse_stoch else None
        action = prev_action if self.coarse_action else None
        return self.coarse(self._cat(m, z_prev, action))

    def _core(self, prev: State, action: Tensor) -> State:
        """Deterministic part of a step: h_t and the context. prev: state [N], action [N, A]"""
        x = self.img_in(torch.cat([prev["stoch"], action], -1))
        out: State = {}
        m = None
        if self.context:
            if self.coarse_latent:
                xc = self.ctx_in(torch.cat([prev["coarse_stoch"], action], -1))
            else:
                xc = x.detach() if self.coarse_only else x
            y = self.ctx(torch.cat([xc, prev["context"]], -1)).float()
            cand_pre, gate_pre = y.chunk(2, -1)
            if self.training and self.gate_noise > 0:
                gate_pre = gate_pre + self.gate_noise * torch.randn_like(gate_pre)
            m, rho, gate = sparse_context_update(
                cand_pre, gate_pre, prev["context"], self.gate_grad
            )
            out.update(context=m, rho=rho, gate=gate)
        out["deter"] = self.gru(self._cat(x, self._fine_m(m)), prev["deter"])
        return out

    # ------------------------------------------------------------ steps

    def img_step(self, prev: State, prev_action: Tensor, sample: bool = True) -> State:
        """Prior step p(z_t | h_t, m_t), with the context update. state [N], [N, A] -> state [N]"""
        state = self._core(prev, prev_action)
        raw = self.prior(self._cat(state["deter"], self._fine_m(state.get("context"))))
        state["stoch"], state["logits"] = self._dist(raw, sample)
        if self.coarse_latent:
            craw = self._coarse_prior(state["context"], prev["coarse_stoch"], prev_action)
            state["coarse_stoch"], state["coarse_logits"] = self._dist(craw, sample)
        return state

    def obs_step(
        self,
        prev: State,
        prev_action: Tensor,
        embed: Tensor,
        is_first: Tensor,
        sample: bool = True,
    ) -> State:
        """Posterior step q(z_t | h_t, m_t, e_t); prev state and action are reset where is_first.

        prev: state [N]; prev_action [N, A]; embed [N, E]; is_first [N] bool -> state [N]
        """
        return self._obs_step(prev, prev_action, self._project(embed), is_first, sample)

    def _project(self, embed: Tensor) -> Tensor:
        """Embedding projections of the posterior(s): [..., E] -> [..., H] (or [..., 2H])."""
        if self.coarse_latent:
            coarse = self.cpost_embed(embed.detach() if self.coarse_only else embed)
            return torch.cat([self.post_embed(embed), coarse], -1)
        return self.post_embed(embed)

    def _obs_step(self, prev, prev_action, embed_proj, is_first, sample) -> State:
        """obs_step on a projected embedding; is_first None: no reset at this step."""
        if is_first is not None:
            keep = (~is_first.bool()).float().unsqueeze(-1)
            prev = {k: v * keep if v.dim() == 2 else v for k, v in prev.items()}
            prev_action = prev_action * keep
        state = self._core(prev, prev_action)
        if not self.coarse_latent:
            return self._posterior(state, embed_proj, sample)
        fine, coarse = embed_proj.chunk(2, -1)
        state = self._posterior(state, fine, sample)
        pre = self.cpost_in(state["context"]) + coarse
        state["coarse_stoch"], state["coarse_logits"] = self._dist(self.cpost_out(pre), sample)
        return state

    def observe(
        self,
        embed: Tensor,
        prev_action: Tensor,
        is_first: Tensor,
        start: State | None = None,
        sample: bool = True,
    ) -> tuple[State, State]:
        """Posterior over a sequence, then the prior of every step. Time-major.

        embed [T, B, E]; prev_action [T, B, A] (a_{t-1}, zero where is_first); is_first [T, B]
        -> post, prior: states [T, B] (prior has `logits`, and with context `coarse_logits`).
        """
        T, B = embed.shape[:2]
        state = start if start is not None else self.initial(B, embed.device)
        z0 = self.coarse_z(state)[0]
        embed_proj = self._project(embed)  # [T, B, H]: all steps in one product
        resets = is_first.any(1).tolist()  # one host read; steps without a reset skip the masks
        steps = []
        for t in range(T):
            first = is_first[t] if resets[t] else None
            state = self._obs_step(state, prev_action[t], embed_proj[t], first, sample)
            steps.append(state)
        post = {k: torch.stack([s[k] for s in steps]) for k in steps[0]}
        # The prior is not needed to advance the posterior: one batched pass after the loop.
        m = post.get("context")
        fine = self.prior(self._cat(post["deter"], self._fine_m(m)))
        prior = {"logits": self._dist(fine, False)[1]}
        if self.context:
            keep = (~is_first.bool()).float().unsqueeze(-1)
            z = self.coarse_z(post)[0]
            z_prev = torch.cat([z0.unsqueeze(0), z[:-1]], 0) * keep
            coarse = self._coarse_prior(m, z_prev, prev_action)
            prior["coarse_logits"] = self._dist(coarse, False)[1]
        return post, prior

    def imagine(
        self, start: State, policy: Policy, horizon: int, grad: bool = False
    ) -> dict[str, Tensor]:
        """Roll the prior forward under `policy(feat_t [N, F], t, state_t) -> action [N, A]`.

        start: state [N] (detached here) -> time-major dict with every state key, `feat`
        [H+1, N, F] (index 0 is the start state) and `action` [H, N, A]. The policy sees the
        state too, so it can apply an acceptance rule to the imagined gates (the hierarchy).
        grad=False: no autograd (REINFORCE recomputes the policy on the trajectory);
        grad=True: gradients flow through dynamics and policy (dynamics backprop).
        """
        names = (
            "deter",
            "stoch",
            "logits",
            "context",
            "rho",
            "gate",
            "coarse_stoch",
            "coarse_logits",
        )
        keys = [k for k in start if k in names]
        with torch.set_grad_enabled(grad and torch.is_grad_enabled()):
            state = {k: start[k].detach() for k in keys}
            states, actions = [state], []
            for t in range(horizon):
                action = policy(self.feat(state), t, state)
                state = self.img_step(state, action)
                states.append(state)
                actions.append(action)
            out = {k: torch.stack([s[k] for s in states]) for k in keys}
            out["feat"] = self.feat(out)
            out["action"] = torch.stack(actions)
        return out
