"""Hierarchical S²-HWM agent: codebook, manager, worker, event-extended bootstrap (DESIGN.md 7).

Eq. (hierarchical-policy): at accepted update points tau_i the manager samples a code
c_i ~ pi_M(. | F_i), F_i = f_{tau_i}, whose decoded goal eta_i = E(c_i) conditions the worker
a_t ~ pi_W(. | f_t, eta_i) until the next update. Update points come from the manager's
acceptance rule applied to the world model's event evidence g_t, in the environment and in
imagination alike (events/acceptance.py).

Learning, per replayed batch:
1. world model (its own loss), 2. ETM on accepted ETM segments (events/etm.py), 3. goal
autoencoder on h at accepted manager boundaries, 4. imagination from every posterior state
with the hierarchical policy; worker lambda-returns cut at goal switches, manager semi-MDP
returns with the terminal bootstrap B_M = (1 - omega) B_short + omega B_event
(agents/manager_returns.py).

The manager keeps one critic per reward (extrinsic, exploration), each with its own return
normaliser, and sums their normalised advantages with the hierarchy weights (Director). Only
the extrinsic critic gets the event-extended bootstrap: the ETM predicts extrinsic segment
rewards, not exploration bonuses.
"""

from __future__ import annotations

import copy
import math

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from s2hwm.agents.agent import adam, autocast
from s2hwm.agents.manager_returns import (
    event_bootstrap,
    manager_bootstrap,
    manager_returns,
    maxcos,
    worker_returns,
)
from s2hwm.agents.returns import ReturnNormalizer, discount_weights
from s2hwm.config import ActorCriticConfig, Config, WorldModelConfig
from s2hwm.events.acceptance import ManagerSchedule
from s2hwm.events.etm import ETM
from s2hwm.events.segments import next_boundary_index
from s2hwm.nets.distributions import (
    BoundedNormal,
    OneHotCategorical,
    cdf_index,
    cdf_sample,
    exp_noise,
    race_sample,
    straight_through,
    unimix_probs,
)
from s2hwm.nets.layers import MLP, Rows
from s2hwm.world_model.heads import ScalarHead
from s2hwm.world_model.world_model import WorldModel

State = dict[str, Tensor]


class Critic(nn.Module):
    """Twohot critic (the flat agent's ScalarHead) with its slow EMA copy as a regulariser."""

    def __init__(self, in_size: int, ac: ActorCriticConfig, wm_cfg: WorldModelConfig):
        super().__init__()
        self.ac = ac
        self.net = ScalarHead(in_size, wm_cfg)
        self.slow = copy.deepcopy(self.net).requires_grad_(False)

    def value(self, x: Tensor) -> Tensor:
        return self.net(x).mean

    @torch.no_grad()
    def value_onehot(self, index: Tensor, *rest: Tensor) -> Tensor:
        """value([z, *rest]) for z given by its one-hot indices (MLP.forward_onehot)."""
        return self.net.forward_onehot(index, *rest).mean

    def dist(self, index: Tensor, z: Tensor, *rest: Tensor):
        """Value distribution of [z, *rest], gradients into the critic only. [..., .] inputs"""
        return self.net.forward_sparse(index, z.detach(), *(r.detach() for r in rest))

    def loss(self, dist, target: Tensor, weight: Tensor, index: Tensor, *rest: Tensor) -> Tensor:
        """Weighted twohot NLL of the return plus -log p(sg(v_slow)) (DreamerV3).

        dist: `self.dist(index, z, *rest)` [H, N]; the slow critic reads z through its one-hot
        indices `index` [H, N, S]; target, weight [H, N].
        """
        with torch.no_grad():
            slow = self.slow.forward_onehot(index, *rest).mean
        nll = -dist.log_prob(target.detach()) - self.ac.slow_critic_reg * dist.log_prob(slow)
        return (weight.detach() * nll).mean()

    @torch.no_grad()
    def update_slow(self) -> None:
        torch._foreach_lerp_(
            list(self.slow.parameters()), list(self.net.parameters()), self.ac.slow_critic_rate
        )


def _normalizer(ac: ActorCriticConfig) -> ReturnNormalizer:
    return ReturnNormalizer(ac.retnorm_decay, ac.retnorm_low, ac.retnorm_high, ac.retnorm_limit)


class GoalAutoencoder(nn.Module):
    """Codebook E: h -> one categorical over `codes` (straight-through) -> goal in h-space.

    Loss = ||dec(enc(h)) - h||^2 + beta KL(enc(h) || uniform), beta adapted so that the KL
    stays near its target (Director).
    """

    def __init__(
        self, deter: int, codes: int, units: int, layers: int, kl_target: float, act, norm
    ):
        super().__init__()
        self.codes = codes
        self.enc = MLP([deter], units, layers, out=codes, act=act, norm=norm)
        self.dec = MLP([codes], units, layers, out=deter, act=act, norm=norm)
        # KL(q || uniform) <= log(codes): a target above that could never be met (the debug
        # preset's 16 codes give at most 2.77 nats), so it is capped at 90% of the maximum.
        self.kl_target = min(kl_target, 0.9 * math.log(codes))
        self.register_buffer("beta", torch.tensor(1.0))

    def encode(self, h: Tensor) -> Tensor:
        """h [..., D] -> log-probabilities over codes [..., C]."""
        return F.log_softmax(self.enc(h).float(), -1)

    def decode(self, code: Tensor) -> Tensor:
        """One-hot code [..., C] -> goal eta [..., D]: eta_i = E(c_i)."""
        return self.dec(code)

    def loss(self, h: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """h [M, D] (no gradient into h)."""
        h = h.detach()
        logp = self.encode(h)
        probs = logp.exp()
        code = straight_through(race_sample(probs, exp_noise(probs.shape, h.device)), probs)
        recon = ((self.decode(code) - h) ** 2).sum(-1)
        kl = (probs * (logp + math.log(self.codes))).sum(-1)
        loss = (recon + self.beta * kl).mean()
        return loss, {"goal/recon": recon.mean().detach(), "goal/kl": kl.mean().detach()}

    @torch.no_grad()
    def adapt(self, kl: float, rate: float = 0.02) -> None:
        # Multiplicative controller holding KL within 10% of the target (Director-style).
        if kl > 1.1 * self.kl_target:
            self.beta.mul_(1 + rate)
        elif kl < 0.9 * self.kl_target:
            self.beta.div_(1 + rate)
        self.beta.clamp_(1e-4, 1e4)

    def goal_table(self) -> Tensor:
        """E(c) for every code c, [C, D]: the decoder acts row-wise, so decoding a batch of
        codes is a lookup in this table (C rows instead of one per state)."""
        return self.dec(torch.eye(self.codes, device=self.beta.device))

    @torch.no_grad()
    def novelty(self, h: Tensor) -> Tensor:
        """Exploration reward: reconstruction error of h through its most likely code. [..., D]"""
        return ((self.goal_table()[self.encode(h).argmax(-1)] - h) ** 2).sum(-1)


class HierarchicalAgent(nn.Module):
    """Manager-worker agent on the context world model; the Agent interface of agents/flat.py."""

    def __init__(self, cfg: Config, obs_space: gym.Space, act_space: gym.Space):
        super().__init__()
        self.cfg = cfg
        wm_cfg, ac, hc = cfg.world_model, cfg.actor_critic, cfg.hierarchy
        self.wm = WorldModel(wm_cfg, obs_space, act_space)
        self.discrete = isinstance(act_space, gym.spaces.Discrete)
        self.action_size = self.wm.action_size
        if not self.discrete:
            low = torch.as_tensor(act_space.low, dtype=torch.float32)
            high = torch.as_tensor(act_space.high, dtype=torch.float32)
            if not (torch.isfinite(low).all() and torch.isfinite(high).all()):
                low, high = -torch.ones_like(low), torch.ones_like(high)
            self.register_buffer("act_low", low)
            self.register_buffer("act_high", high)
        fs, D = self.wm.feat_size, wm_cfg.deter
        units, layers, act, norm = wm_cfg.units, wm_cfg.mlp_layers, wm_cfg.act, wm_cfg.norm
        self.codes = hc.codes
        self.goal_ae = GoalAutoencoder(
            D, hc.codes, hc.goal_units, max(1, layers), hc.goal_kl_target, act, norm
        )
        self.manager = MLP([fs], units, layers, out=hc.codes, act=act, norm=norm)
        worker_out = self.action_size if self.discrete else 2 * self.action_size
        self.worker = MLP([fs, D], units, layers, out=worker_out, act=act, norm=norm)
        self.worker_critic = Critic(fs + D, ac, wm_cfg)  # goal reward
        self.worker_extr_critic = Critic(fs + D, ac, wm_cfg)  # extrinsic reward (if weighted)
        self.manager_critic = Critic(fs, ac, wm_cfg)  # extrinsic reward, bootstrapped by B_M
        self.expl_critic = Critic(fs, ac, wm_cfg)  # exploration reward
        self.critics = [
            self.worker_critic,
            self.worker_extr_critic,
            self.manager_critic,
            self.expl_critic,
        ]
        self.worker_norm = _normalizer(ac)
        self.worker_extr_norm = _normalizer(ac)
        self.manager_norm = _normalizer(ac)
        self.expl_norm = _normalizer(ac)
        self.schedule = ManagerSchedule(cfg.events)
        self.use_etm = cfg.etm.enabled and wm_cfg.context
        if self.use_etm:
            self.etm = ETM(
                cfg.etm,
                stoch=wm_cfg.stoch,
                classes=wm_cfg.classes,
                context_size=wm_cfg.context_size,
                max_len=cfg.events.etm_max_len,
                reward_bins=wm_cfg.bins,
                unimix=wm_cfg.unimix,
            )
        self.wm_opt = adam(self.wm.parameters(), wm_cfg.lr, wm_cfg.eps)
        self.goal_opt = adam(self.goal_ae.parameters(), wm_cfg.lr, wm_cfg.eps)
        actor_params = list(self.manager.parameters()) + list(self.worker.parameters())
        self.actor_opt = adam(actor_params, ac.actor_lr, ac.eps)
        critic_params = [p for c in self.critics for p in c.net.parameters()]
        self.critic_opt = adam(critic_params, ac.critic_lr, ac.eps)
        self.device = torch.device(cfg.train.device)
        self.precision = cfg.train.precision  # bf16: autocast around the forward passes
        self.to(self.device)

    # ------------------------------------------------------------------------- policies
    def manager_dist(self, feat: Tensor) -> OneHotCategorical:
        return OneHotCategorical(self.manager(feat), self.cfg.actor_critic.unimix)

    def worker_dist(self, feat: Tensor, goal: Tensor):
        return self._worker_dist(self.worker(feat, goal))

    def _worker_dist(self, out: Tensor):
        """The worker's raw outputs [..., A] (or [..., 2A]) -> action distribution."""
        if self.discrete:
            return OneHotCategorical(out, self.cfg.actor_critic.unimix)
        mean, std = out.chunk(2, -1)
        return BoundedNormal(mean, std)

    def _decode(self, code: Tensor) -> Tensor:
        """Code indices [N] -> goals [N, D]."""
        return self.goal_ae.decode(F.one_hot(code, self.codes).float())

    def _gate(self, state: State) -> Tensor:
        gate = state.get("gate")
        if gate is None:  # no context: no event evidence, only max_gap / fixed_k updates
            return torch.zeros(state["deter"].shape[0], 1, device=state["deter"].device)
        return gate

    # ------------------------------------------------------------------------- acting
    def initial_state(self, batch_size: int) -> dict[str, Tensor]:
        dev = self.device
        return {
            "latent": self.wm.initial(batch_size),
            "action": torch.zeros(batch_size, self.action_size, device=dev),
            "code": torch.zeros(batch_size, dtype=torch.long, device=dev),
            "goal": torch.zeros(batch_size, self.cfg.world_model.deter, device=dev),
            "since": torch.zeros(batch_size, dtype=torch.long, device=dev),
        }

    @torch.no_grad()
    def policy(self, obs, is_first, state, mode: str = "train"):
        """One acting step: posterior update, manager rule on the observed gates, worker action.

        obs [B, ...], is_first [B] -> action [B] (or [B, A]), state, extras with
        gate [B, d], boundary [B] (manager accepted) and code [B].
        """
        if state is None:
            state = self.initial_state(len(is_first))
        obs_t = torch.as_tensor(np.asarray(obs), device=self.device)
        first = torch.as_tensor(np.asarray(is_first), device=self.device).bool()
        explore = mode == "train"
        with self._autocast():
            rssm = self.wm.rssm
            was_training = rssm.training
            rssm.train(False)  # gate noise is a training regulariser of the model, not of acting
            try:
                latent = self.wm.obs_step(
                    state["latent"], state["action"], self.wm.embed(obs_t), first, sample=explore
                )
            finally:
                rssm.train(was_training)
            gate = self._gate(latent)
            since = torch.where(first, torch.zeros_like(state["since"]), state["since"])
            accept, since = self.schedule(gate, since, first)
            feat = self.wm.feat(latent)
            mdist = self.manager_dist(feat)
            new_code = (mdist.sample() if explore else mdist.mode).argmax(-1)
            code = torch.where(accept, new_code, state["code"])
            goal = torch.where(accept.unsqueeze(-1), self._decode(new_code), state["goal"])
            wdist = self.worker_dist(feat, goal)
            action = wdist.sample() if explore else wdist.mode
            if self.discrete:
                env_action = action.argmax(-1)
                action_in = F.one_hot(env_action, self.action_size).float()
            else:
                action_in = action.float().clamp(-1, 1)
                env_action = self.act_low + (action_in + 1) / 2 * (self.act_high - self.act_low)
        new_state = {
            "latent": latent,
            "action": action_in,
            "code": code,
            "goal": goal,
            "since": since,
        }
        extras = {
            "gate": gate.detach().cpu().numpy(),
            "boundary": accept.cpu().numpy(),
            "code": code.cpu().numpy(),
        }
        return env_action.cpu().numpy(), new_state, extras

    # ------------------------------------------------------------------------- imagination
    @torch.no_grad()
    def imagine(self, start: State, horizon: int, policy_grad: bool = False) -> dict[str, Tensor]:
        """Hierarchical rollout in the world model (DESIGN.md 7, Imagination).

        start: posterior states [N] -> time-major dict: feat [H+1, N, F], deter, stoch,
        stoch_index [H+1, N, S], context, gate [H+1, N, ...], goal [H+1, N, D], code [H+1, N]
        long, update [H+1, N] bool (update[0] = True), action [H, N, A] (network input form),
        goal_table [C, D] (goal = goal_table[code]).
        policy_grad: also keep the policies' raw outputs of the rollout with gradients, so the
        REINFORCE losses need no second pass through either policy: `worker_out` [H, N, .]
        (states 0..H-1) and, at the manager's decision points t < H only, `manager_out`
        [U, C] with their positions `manager_at` (t [U], row [U]).

        The world model runs its no-autograd rollout (RSSM.imagine); the manager's rule is
        applied to the imagined gates inside the policy callback: at state t the manager may
        switch the code (t = 0 always), then the worker acts under the current goal. The
        manager and the goal decoder run only on the rows that accept an update.
        """
        N = start["deter"].shape[0]
        dev = self.device
        unimix = self.cfg.actor_critic.unimix
        Z = self.wm.rssm.zsize
        mem = {"code": None, "since": torch.ones(N, dtype=torch.long, device=dev)}
        codes, updates, w_outs = [], [], []
        m_outs, m_t, m_rows = [], [], []
        goal_table = self.goal_ae.goal_table().detach()  # [C, D]

        def switch(feat, index, accept, keep_out: bool, t: int) -> Tensor:
            """New codes on the accepting rows. -> code [N]"""
            rows = accept.nonzero().squeeze(-1)
            m_out = self.manager.forward_sparse(index[rows], feat[rows, :Z], feat[rows, Z:])
            u = torch.rand(rows.shape[0], device=dev)
            new_code = cdf_index(unimix_probs(m_out.detach(), unimix), u)
            # t = 0: every row accepts
            code = new_code if mem["code"] is None else mem["code"].index_put((rows,), new_code)
            if keep_out:
                m_outs.append(m_out)
                m_t.append(torch.full_like(rows, t))
                m_rows.append(rows)
            return code

        def policy(feat: Tensor, t: int, extra: dict[str, Tensor]) -> Tensor:
            index = extra["stoch_index"]
            if t == 0:
                accept = torch.ones(N, dtype=torch.bool, device=dev)
            else:
                g = extra["gate"] if "gate" in extra else self._gate({"deter": feat})
                accept, mem["since"] = self.schedule(g, mem["since"])
            code = mem["code"] = switch(feat, index, accept, policy_grad, t)
            # Goals are worker inputs, not trained through it: rows of the goal table.
            w_out = self.worker.forward_sparse(
                index, feat[:, :Z], feat[:, Z:], Rows(code, goal_table)
            )
            if self.discrete:
                probs = unimix_probs(w_out.detach(), unimix)
                action = cdf_sample(probs, torch.rand(N, device=dev))
            else:
                mean, std = w_out.detach().chunk(2, -1)
                action = BoundedNormal(mean, std).sample().clamp(-1, 1)
            codes.append(code)
            updates.append(accept)
            if policy_grad:
                w_outs.append(w_out)
            return action

        traj = self.wm.imagine(start, policy, horizon, policy_grad=policy_grad)
        # The manager's rule at the last state (its returns need update[H]; no action follows).
        feat_H = traj["feat"][-1]
        gate_H = traj["gate"][-1] if "gate" in traj else self._gate({"deter": feat_H})
        accept, _ = self.schedule(gate_H, mem["since"])
        codes.append(switch(feat_H, traj["stoch_index"][-1], accept, False, horizon))
        updates.append(accept)
        code = torch.stack(codes)
        traj.update(code=code, goal=goal_table[code], update=torch.stack(updates))
        traj["goal_table"] = goal_table
        if "gate" not in traj:
            traj["gate"] = torch.zeros(horizon + 1, N, 1, device=dev)
        if policy_grad:
            with torch.enable_grad():
                traj["manager_out"] = torch.cat(m_outs)
                traj["worker_out"] = torch.stack(w_outs)
            traj["manager_at"] = (torch.cat(m_t), torch.cat(m_rows))
        return traj

    def bootstrap(
        self, traj: dict[str, Tensor], b_short: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor | None]:
        """Eq. (manager-bootstrap): (B_M, B_short, B_event) at the imagination horizon [N].

        b_short: the manager critic's value of the last imagined state, if already computed.
        """
        cfg = self.cfg
        Z = self.wm.rssm.zsize
        rest_H = traj["feat"][-1][:, Z:]  # [h_H, m_H]: deter and retained context
        if b_short is None:
            b_short = self.manager_critic.value_onehot(traj["stoch_index"][-1], rest_H)
        b_event = None
        if self.use_etm and cfg.etm.omega > 0:
            m_H = traj.get("context")
            m_H = m_H[-1] if m_H is not None else None
            chain = self.etm.chain(traj["stoch"][-1], m_H, cfg.etm.chain)
            # Terminal state of the chain: z from the last event step, h_H and m_H retained.
            v_end = self.manager_critic.value_onehot(chain["index"][-1], rest_H)
            b_event = event_bootstrap(
                chain["reward"], chain["duration"], v_end, cfg.actor_critic.gamma, chain["cont"]
            )
        return manager_bootstrap(b_short, b_event, cfg.etm.omega), b_short, b_event

    # ------------------------------------------------------------------------- learning
    def _autocast(self):
        return autocast(self.device, self.precision)

    def _train_wm(self, batch) -> tuple[State, dict]:
        with self._autocast():
            post, _, metrics, loss = self.wm.loss(batch)
        self.wm_opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.wm.parameters(), self.cfg.world_model.grad_clip)
        self.wm_opt.step()
        post = {k: v.detach() for k, v in post.items()}
        return post, {k: float(v) for k, v in metrics.items()}

    def _train_goal(self, post: State, batch) -> tuple[dict, Tensor]:
        """Goal autoencoder on h at accepted manager boundaries (what each segment reaches)."""
        is_first = batch["is_first"].bool()
        boundary = self.schedule.sequence(self._seq_gate(post), is_first)
        reach = boundary & ~is_first
        metrics = {"events/manager_seg_len": _mean_gap(boundary)}
        h = post["deter"][reach]
        if h.shape[0] == 0:  # no boundary in this batch: fall back to every state (Director)
            h = post["deter"].flatten(0, 1)
        loss, parts = self.goal_ae.loss(h)
        self.goal_opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.goal_ae.parameters(), self.cfg.world_model.grad_clip)
        self.goal_opt.step()
        self.goal_ae.adapt(float(parts["goal/kl"]))
        metrics.update({k: float(v) for k, v in parts.items()})
        metrics["goal/beta"] = float(self.goal_ae.beta)
        metrics["goal/samples"] = float(h.shape[0])
        return metrics, boundary

    def _seq_gate(self, post: State) -> Tensor:
        gate = post.get("gate")
        if gate is None:
            return torch.zeros(*post["deter"].shape[:2], 1, device=post["deter"].device)
        return gate

    def _train_policy(self, post: State, batch) -> dict:
        ac, hc = self.cfg.actor_critic, self.cfg.hierarchy
        start = {k: v.flatten(0, 1) for k, v in post.items() if k != "logits"}
        with self._autocast():  # bf16 forward passes (train.precision)
            traj = self.imagine(start, hc.horizon, policy_grad=True)
            feat, deter, goal, update = traj["feat"], traj["deter"], traj["goal"], traj["update"]
            # Every head and critic reads z through its one-hot indices (MLP.forward_sparse):
            # x = [z, rest], rest = [h, m], and the worker critic's x = [z, rest, goal], the
            # goal as a row of the codebook's goal table (nets.layers.Rows).
            Z = self.wm.rssm.zsize
            index, z, rest = traj["stoch_index"], feat[..., :Z], feat[..., Z:]
            now = (index[:-1], z[:-1], rest[:-1])  # states 0..H-1
            goals = Rows(traj["code"], traj["goal_table"])  # [H+1, N] codes into [C, D]
            eta = Rows(goals.index[:-1], goals.table)  # the goal of states 0..H-1
            # One pass with gradients per critic on states 0..H-1; its mean is also the value.
            dist_g = self.worker_critic.dist(*now, eta)
            dist_m = self.manager_critic.dist(*now)
            dist_x = self.expl_critic.dist(*now)
            dist_e = None
            if hc.worker_extr_weight > 0:
                dist_e = self.worker_extr_critic.dist(*now, eta)
            with torch.no_grad():
                reward = self.wm.heads["reward"].forward_onehot(index[1:], rest[1:]).mean  # [H, N]
                cont = self.wm.heads["cont"].forward_onehot(index[1:], rest[1:]).mean
                start_cont = 1.0 - batch["is_terminal"].float().flatten(0, 1)
                cont_all = torch.cat([start_cont[None], cont], 0)
                weight = discount_weights(cont_all, ac.gamma)[:-1]  # [H, N] for states 0..H-1
                # Intrinsic streams (goal reaching, exploration) are not cut by episode ends: a
                # dense positive bonus that stops at termination would teach both policies to
                # avoid ending the episode, success included
                # (hierarchy.intrinsic_through_terminals).
                icont = torch.ones_like(cont) if hc.intrinsic_through_terminals else cont
                # Worker: goal-reaching reward under the goal active during the transition, one
                # critic per reward (Director), returns cut at goal switches.
                r_g = maxcos(goal[:-1], deter[1:])
                v_g_next = next_values(self.worker_critic, dist_g, index, rest, goals, update)
                ret_g = worker_returns(r_g, icont, v_g_next, update[1:], ac.gamma, ac.lam)
                v_g = dist_g.mean
                adv_w = hc.worker_goal_weight * (ret_g - v_g) / self.worker_norm.update(ret_g)
                ret_e = None
                if dist_e is not None:
                    v_e_next = next_values(
                        self.worker_extr_critic, dist_e, index, rest, goals, update
                    )
                    ret_e = worker_returns(reward, cont, v_e_next, update[1:], ac.gamma, ac.lam)
                    scale = self.worker_extr_norm.update(ret_e)
                    adv_w = adv_w + hc.worker_extr_weight * (ret_e - dist_e.mean) / scale
                # Manager: extrinsic (with B_M) and exploration returns over its segments.
                last = (index[-1:], rest[-1:])
                v_m = torch.cat([dist_m.mean, self.manager_critic.value_onehot(*last)], 0)
                b_m, b_short, b_event = self.bootstrap(traj, v_m[-1])
                ret_m = manager_returns(reward, cont, v_m, update, b_m, ac.gamma, ac.lam)
                r_x = self.goal_ae.novelty(deter[1:])
                v_x = torch.cat([dist_x.mean, self.expl_critic.value_onehot(*last)], 0)
                ret_x = manager_returns(r_x, icont, v_x, update, v_x[-1], ac.gamma, ac.lam)
                adv_m = (
                    hc.manager_extr_weight * (ret_m - v_m[:-1]) / self.manager_norm.update(ret_m)
                )
                scale = self.expl_norm.update(ret_x)
                adv_m = adv_m + hc.manager_expl_weight * (ret_x - v_x[:-1]) / scale

        # Worker: REINFORCE on every step (discrete), entropy regulariser (DreamerV3). The
        # policies' outputs come from the rollout itself (imagine(policy_grad=True)).
        wdist = self._worker_dist(traj["worker_out"])
        logp_a = wdist.log_prob(traj["action"])
        ent_w = wdist.entropy()
        loss_w = -(weight * (logp_a * adv_w + ac.entropy * ent_w)).mean()
        # Manager: REINFORCE at its decision points t_j < H only (where it was evaluated).
        at = traj["manager_at"]
        decide = weight[at]
        mdist = OneHotCategorical(traj["manager_out"], ac.unimix)
        code_in = F.one_hot(traj["code"][at], self.codes).float()
        logp_c = mdist.log_prob(code_in)
        ent_m = mdist.entropy()
        loss_m = -(decide * (logp_c * adv_m[at] + hc.manager_entropy * ent_m)).sum()
        loss_m = loss_m / decide.sum().clamp(min=1.0)
        self.actor_opt.zero_grad(set_to_none=True)
        (loss_w + loss_m).backward()
        params = [p for g in self.actor_opt.param_groups for p in g["params"]]
        nn.utils.clip_grad_norm_(params, ac.grad_clip)
        self.actor_opt.step()

        with self._autocast():  # the slow critics' forward passes
            states = (index[:-1], rest[:-1])
            loss_c = (
                self.worker_critic.loss(dist_g, ret_g, weight, *states, eta)
                + self.manager_critic.loss(dist_m, ret_m, weight, *states)
                + self.expl_critic.loss(dist_x, ret_x, weight, *states)
            )
            if dist_e is not None:
                loss_c = loss_c + self.worker_extr_critic.loss(dist_e, ret_e, weight, *states, eta)
        self.critic_opt.zero_grad(set_to_none=True)
        loss_c.backward()
        params = [p for g in self.critic_opt.param_groups for p in g["params"]]
        nn.utils.clip_grad_norm_(params, ac.grad_clip)
        self.critic_opt.step()
        for critic in self.critics:
            critic.update_slow()

        with torch.no_grad():
            codes = traj["code"][:-1][update[:-1]]
            hist = torch.bincount(codes, minlength=self.codes).float()
            p = hist / hist.sum().clamp(min=1.0)
            perplexity = torch.exp(-(p * torch.log(p.clamp(min=1e-12))).sum())
            n_updates = update[:-1].float().sum(0)  # per imagined trajectory, >= 1
            metrics = {
                "manager/update_interval": float((hc.horizon / n_updates).mean()),
                "manager/code_perplexity": float(perplexity),
                "manager/B_short": float(b_short.mean()),
                "manager/B_event": float(b_event.mean()) if b_event is not None else 0.0,
                "manager/B_M": float(b_m.mean()),
                "manager/return": float(ret_m[0].mean()),
                "manager/expl_reward": float(r_x.mean()),
                "manager/entropy": float(ent_m.mean()),
                "manager/actor_loss": float(loss_m),
                "worker/goal_reward": float(r_g.mean()),
                "worker/return": float(ret_g[0].mean()),
                "worker/extr_return": float(ret_e[0].mean()) if ret_e is not None else 0.0,
                "worker/entropy": float(ent_w.mean()),
                "worker/actor_loss": float(loss_w),
                "critic/loss": float(loss_c),
                "imag/reward": float(reward.mean()),
                "imag/cont": float(cont.mean()),
            }
            for i in range(self.codes):
                metrics[f"manager/code_hist/{i:02d}"] = float(p[i])
        return metrics

    def train_step(self, batch: dict[str, Tensor]) -> dict[str, float]:
        self.train()
        batch = {k: torch.as_tensor(v, device=self.device) for k, v in batch.items()}
        if not self.discrete:  # env bounds -> [-1, 1] network space (as the flat agent)
            a = batch["action"].float()
            span = self.act_high - self.act_low
            batch["action"] = (2 * (a - self.act_low) / span - 1).clamp(-1, 1)
        post, metrics = self._train_wm(batch)
        if "gate" in post:
            metrics["events/gate_open"] = float((post["gate"] > 0).float().mean())
        else:
            metrics["events/gate_open"] = 0.0
        if self.use_etm:
            etm_metrics = self.etm.train_step(post, batch, self.cfg.events)
            metrics.update({k: float(v) for k, v in etm_metrics.items()})
        goal_metrics, _ = self._train_goal(post, batch)
        metrics.update(goal_metrics)
        metrics.update(self._train_policy(post, batch))
        return metrics

    # ------------------------------------------------------------------------- state
    def save_state(self) -> dict:
        out = {
            "module": self.state_dict(),
            "wm_opt": self.wm_opt.state_dict(),
            "goal_opt": self.goal_opt.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
        }
        if self.use_etm:
            out["etm_opt"] = self.etm.opt.state_dict()
        return out

    def load_state(self, data: dict) -> None:
        self.load_state_dict(data["module"])
        self.wm_opt.load_state_dict(data["wm_opt"])
        self.goal_opt.load_state_dict(data["goal_opt"])
        self.actor_opt.load_state_dict(data["actor_opt"])
        self.critic_opt.load_state_dict(data["critic_opt"])
        if self.use_etm:
            self.etm.opt.load_state_dict(data["etm_opt"])


@torch.no_grad()
def next_values(critic: Critic, dist, index: Tensor, rest: Tensor, goal: Rows, update: Tensor):
    """V(x_next) = V([f_{t+1}, eta_t]) for t = 0..H-1, the worker critics' bootstrap. [H, N]

    dist: the critic's distribution on x_t = [f_t, eta_t], t < H; index [H+1, N, S], rest
    [H+1, N, R] (f = [z, rest], z by index), goal: Rows with index (codes) [H+1, N], update
    [H+1, N] (goal switch). Where the goal does not switch at t + 1 < H, x_next is x_{t+1} and
    its value is dist.mean[t + 1]; the critic runs only at switches and at the horizon.
    """
    code, table = goal
    v = dist.mean.detach()
    last = critic.value_onehot(index[-1], rest[-1], Rows(code[-2], table)).to(v.dtype)
    v_next = torch.cat([v[1:], last[None]], 0)
    t, n = update[1:-1].nonzero(as_tuple=True)  # switches at states 1..H-1
    if t.numel():
        x = (index[t + 1, n], rest[t + 1, n], Rows(code[t, n], table))
        v_next[t, n] = critic.value_onehot(*x).to(v.dtype)
    return v_next


def _mean_gap(boundary: Tensor) -> float:
    """Mean number of steps between consecutive accepted boundaries (0 if there are none)."""
    B, T = boundary.shape
    end = next_boundary_index(boundary)
    t = torch.arange(T, device=boundary.device).expand(B, T)
    valid = boundary & (end < T)
    if not valid.any():
        return 0.0
    return float((end - t)[valid].float().mean())


def make_hierarchical_agent(cfg: Config, obs_space: gym.Space, act_space: gym.Space):
    """Entry point used by agents.agent.make_agent when hierarchy.enabled is set."""
    return HierarchicalAgent(cfg, obs_space, act_space)


__all__ = [
    "Critic",
    "GoalAutoencoder",
    "HierarchicalAgent",
    "make_hierarchical_agent",
    "next_values",
]
