"""Hierarchical S²-HWM agent: codebook, manager, worker, event-extended bootstrap.

Design: docs/design.md §5 (hierarchy) and §6 (the manager bootstrap B_M).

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
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from s2hwm.agents.base import Agent, adam, compile_networks, imagination_starts
from s2hwm.agents.entropy import EntropyScale
from s2hwm.agents.manager_returns import (
    event_bootstrap,
    manager_bootstrap,
    manager_returns,
    maxcos,
    worker_returns,
)
from s2hwm.agents.returns import ReturnNormalizer, discount_weights, replay_value_loss
from s2hwm.config import ActorCriticConfig, Config, WorldModelConfig
from s2hwm.events.acceptance import ManagerSchedule
from s2hwm.events.etm import build_etm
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
from s2hwm.nets.layers import MLP, eval_mode
from s2hwm.world_model.heads import ScalarHead

State = dict[str, Tensor]


class Critic(nn.Module):
    """Twohot critic (the flat agent's ScalarHead) with its slow EMA copy as a regulariser."""

    def __init__(self, in_size: int, ac: ActorCriticConfig, wm_cfg: WorldModelConfig):
        super().__init__()
        self.ac = ac
        self.net = ScalarHead(in_size, wm_cfg)
        self.slow = copy.deepcopy(self.net).requires_grad_(False)

    @torch.no_grad()
    def value(self, x: Tensor) -> Tensor:
        """V(x) without autograd. [..., X] -> [...]"""
        return self.net(x).mean

    def dist(self, x: Tensor):
        """Value distribution of x, gradients into the critic only. [..., X] -> over [...]"""
        return self.net(x.detach())

    def loss(self, dist, target: Tensor, weight: Tensor, x: Tensor) -> Tensor:
        """Weighted twohot NLL of the return plus -log p(sg(v_slow(x))) (DreamerV3).

        dist: `self.dist(x)` over [H, N]; target, weight [H, N]; x [H, N, X].
        """
        with torch.no_grad():
            slow = self.slow(x).mean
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
        self.enc = MLP(deter, units, layers, out=codes, act=act, norm_kind=norm)
        self.dec = MLP(codes, units, layers, out=deter, act=act, norm_kind=norm)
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
        return self.dec(torch.eye(self.codes, device=self.beta.device)).float()

    @torch.no_grad()
    def novelty(self, h: Tensor) -> Tensor:
        """Exploration reward: reconstruction error of h through its most likely code. [..., D]"""
        return ((self.goal_table()[self.encode(h).argmax(-1)] - h) ** 2).sum(-1)


class HierarchicalAgent(Agent):
    """Manager-worker agent on the context world model (the Agent interface of agents/base.py)."""

    def __init__(self, cfg: Config, obs_space: gym.Space, act_space: gym.Space):
        super().__init__(cfg, obs_space, act_space)
        wm_cfg, ac, hc = cfg.world_model, cfg.actor_critic, cfg.hierarchy
        fs, D = self.wm.feat_size, wm_cfg.deter
        units, layers, act, norm = wm_cfg.units, wm_cfg.mlp_layers, wm_cfg.act, wm_cfg.norm
        self.codes = hc.codes
        self.goal_ae = GoalAutoencoder(
            D, hc.codes, hc.goal_units, max(1, layers), hc.goal_kl_target, act, norm
        )
        self.manager = MLP(fs, units, layers, out=hc.codes, act=act, norm_kind=norm)
        worker_out = self.action_size if self.discrete else 2 * self.action_size
        self.worker = MLP(fs + D, units, layers, out=worker_out, act=act, norm_kind=norm)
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
        self.worker_ent = EntropyScale(ac.entropy, hc.worker_entropy_target)
        self.manager_ent = EntropyScale(hc.manager_entropy, hc.manager_entropy_target)
        self.schedule = ManagerSchedule(cfg.events)
        self.use_etm = cfg.etm.enabled and wm_cfg.context
        if self.use_etm:
            self.etm = build_etm(cfg)
        self.to(self.device)
        actor_params = list(self.manager.parameters()) + list(self.worker.parameters())
        critic_params = [p for c in self.critics for p in c.net.parameters()]
        self.optimizers = {
            "wm": adam(self.wm.parameters(), wm_cfg.lr, wm_cfg.eps),
            "goal": adam(self.goal_ae.parameters(), wm_cfg.lr, wm_cfg.eps),
            "actor": adam(actor_params, ac.actor_lr, ac.eps),
            "critic": adam(critic_params, ac.critic_lr, ac.eps),
        }
        if self.use_etm:
            self.etm.opt = adam(self.etm.parameters(), cfg.etm.lr, 1e-8)
            self.optimizers["etm"] = self.etm.opt
        if cfg.train.compile:
            compile_networks(self)

    # ------------------------------------------------------------------------- policies
    def manager_dist(self, feat: Tensor) -> OneHotCategorical:
        """pi_M(c | F): [..., F] -> over codes [..., C]"""
        return OneHotCategorical(self.manager(feat), self.cfg.actor_critic.unimix)

    def worker_dist(self, feat: Tensor, goal: Tensor):
        """pi_W(a | f, eta): [..., F], [..., D] -> over actions [..., A]"""
        out = self.worker(torch.cat([feat, goal.to(feat.dtype)], -1))
        if self.discrete:
            return OneHotCategorical(out, self.cfg.actor_critic.unimix)
        mean, std = out.chunk(2, -1)
        return BoundedNormal(mean, std)

    def _decode(self, code: Tensor) -> Tensor:
        """Code indices [N] -> goals [N, D]: eta = E(c)."""
        return self.goal_ae.decode(F.one_hot(code, self.codes).float()).float()

    def _gate(self, state: State) -> Tensor:
        """The state's event evidence g [..., M]; zeros [..., 1] without context (then only
        max_gap / fixed_k updates happen)."""
        gate = state.get("gate")
        if gate is None:
            return torch.zeros(*state["deter"].shape[:-1], 1, device=state["deter"].device)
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
        if mode not in ("train", "eval"):
            raise ValueError(f"mode must be 'train' or 'eval', got {mode!r}")
        if state is None:
            state = self.initial_state(len(is_first))
        obs_t, first = self.obs_to_device(obs, is_first)
        explore = mode == "train"
        sample_z = explore or self.cfg.train.eval_posterior == "sample"
        # Gate noise is a training regulariser of the model, not of acting.
        with eval_mode(self), self.autocast():
            embed = self.wm.embed(obs_t)
            latent = self.wm.obs_step(state["latent"], state["action"], embed, first, sample_z)
            gate = self._gate(latent)
            since = torch.where(first, torch.zeros_like(state["since"]), state["since"])
            accept, since = self.schedule(gate, since, first)
            feat = self.wm.feat(latent)
            mdist = self.manager_dist(feat)
            new_code = (mdist.sample() if explore else mdist.mode).argmax(-1)
            code = torch.where(accept, new_code, state["code"])
            goal = torch.where(accept.unsqueeze(-1), self._decode(new_code), state["goal"])
            wdist = self.worker_dist(feat, goal)
            action = (wdist.sample() if explore else wdist.mode).float()
            if self.discrete:
                action = F.one_hot(action.argmax(-1), self.action_size).float()
            else:
                action = action.clamp(-1, 1)
        new_state = {
            "latent": latent,
            "action": action,
            "code": code,
            "goal": goal,
            "since": since,
        }
        extras = {
            "gate": gate.float().cpu().numpy(),
            "boundary": accept.cpu().numpy(),
            "code": code.cpu().numpy(),
        }
        return self.env_action(action), new_state, extras

    # ------------------------------------------------------------------------- imagination
    @torch.no_grad()
    def imagine(self, start: State, horizon: int) -> dict[str, Tensor]:
        """Hierarchical rollout in the world model (docs/design.md, "Imagination").

        start: posterior states [N] -> time-major dict: feat [H+1, N, F], deter, stoch,
        context, gate [H+1, N, ...], goal [H+1, N, D], code [H+1, N] long, update [H+1, N]
        bool (update[0] = True), action [H, N, A] (network input form).

        The manager's rule is applied to the imagined gates inside the policy: at state t the
        manager may switch the code (t = 0 always), then the worker acts under the current
        goal. The manager runs only on the rows that accept an update.
        """
        N = start["deter"].shape[0]
        dev = start["deter"].device
        unimix = self.cfg.actor_critic.unimix
        goal_table = self.goal_ae.goal_table()  # [C, D]: decoding a code is a lookup
        mem = {"code": torch.zeros(N, dtype=torch.long, device=dev)}
        mem["since"] = torch.ones(N, dtype=torch.long, device=dev)
        codes, updates = [], []

        def decide(feat: Tensor, state: State, t: int) -> None:
            if t == 0:
                accept = torch.ones(N, dtype=torch.bool, device=dev)
            else:
                accept, mem["since"] = self.schedule(self._gate(state), mem["since"])
            rows = accept.nonzero().squeeze(-1)
            probs = unimix_probs(self.manager(feat[rows]), unimix)
            new = cdf_index(probs, torch.rand(rows.shape[0], device=dev))
            mem["code"] = mem["code"].index_put((rows,), new)
            codes.append(mem["code"])
            updates.append(accept)

        def policy(feat: Tensor, t: int, state: State) -> Tensor:
            decide(feat, state, t)
            wdist = self.worker_dist(feat, goal_table[mem["code"]])
            if self.discrete:
                u = torch.rand(N, device=dev)
                return cdf_sample(wdist.probs, u)
            return wdist.sample().clamp(-1, 1)

        traj = self.wm.imagine(start, policy, horizon)
        # The manager's rule at the last state (its returns need update[H]; no action follows).
        last = {k: v[-1] for k, v in traj.items() if k != "action"}
        decide(traj["feat"][-1], last, horizon)
        code = torch.stack(codes)
        traj.update(code=code, goal=goal_table[code], update=torch.stack(updates))
        if "gate" not in traj:
            traj["gate"] = torch.zeros(horizon + 1, N, 1, device=dev)
        return traj

    def bootstrap(
        self, traj: dict[str, Tensor], b_short: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor | None]:
        """Eq. (manager-bootstrap): (B_M, B_short, B_event) at the imagination horizon [N].

        b_short: the manager critic's value of the last imagined state, if already computed.
        """
        cfg = self.cfg
        Z = self.wm.rssm.zsize
        feat_H = traj["feat"][-1]
        if b_short is None:
            b_short = self.manager_critic.value(feat_H)
        b_event = None
        if self.use_etm and cfg.etm.omega > 0:
            m_H = traj["context"][-1] if "context" in traj else None
            chain = self.etm.chain(traj["stoch"][-1], m_H, cfg.etm.chain)
            # Terminal state of the chain: z from the last event step, h_H and m_H retained.
            end = torch.cat([chain["z"][-1].to(feat_H.dtype), feat_H[:, Z:]], -1)
            v_end = self.manager_critic.value(end)
            b_event = event_bootstrap(
                chain["reward"], chain["duration"], v_end, cfg.actor_critic.gamma, chain["cont"]
            )
        return manager_bootstrap(b_short, b_event, cfg.etm.omega), b_short, b_event

    # ------------------------------------------------------------------------- learning
    def _train_wm(self, batch) -> tuple[State, dict]:
        with self.autocast():
            post, _, metrics, loss = self.wm.loss(batch)
        params = list(self.wm.parameters())
        metrics["wm/grad_norm"] = self.optimize("wm", loss, params, self.cfg.world_model.grad_clip)
        return {k: v.detach() for k, v in post.items()}, metrics

    def _train_goal(self, post: State, batch) -> dict:
        """Goal autoencoder on h at accepted manager boundaries (what each segment reaches), or
        on every replayed state (`hierarchy.goal_states`)."""
        is_first = batch["is_first"].bool()
        boundary = self.schedule.sequence(self._gate(post), is_first)
        reach = boundary & ~is_first
        metrics = {"events/manager_seg_len": _mean_gap(boundary)}
        every = self.cfg.hierarchy.goal_states == "all" or not bool(reach.any())
        # Every state (Director); also the fallback when the batch holds no boundary.
        h = post["deter"].flatten(0, 1) if every else post["deter"][reach]
        with self.autocast():
            loss, parts = self.goal_ae.loss(h)
        params = list(self.goal_ae.parameters())
        self.optimize("goal", loss, params, self.cfg.world_model.grad_clip)
        self.goal_ae.adapt(float(parts["goal/kl"]))
        metrics.update(parts)
        metrics["goal/beta"] = self.goal_ae.beta.clone()
        metrics["goal/samples"] = float(h.shape[0])
        return metrics

    def _train_policy(self, post: State, batch) -> dict:
        ac, hc = self.cfg.actor_critic, self.cfg.hierarchy
        states = {k: v for k, v in post.items() if k != "logits"}
        demo = None if ac.demo_starts else batch.get("demo")
        start, start_cont, index = imagination_starts(
            states, batch["is_terminal"], ac.imag_starts, demo
        )
        with self.autocast():
            traj = self.imagine(start, hc.horizon)
            feat, deter, goal, update = traj["feat"], traj["deter"], traj["goal"], traj["update"]
            # Critic inputs: x = f for the manager's critics, x = [f, eta] for the worker's,
            # eta the goal active at the state (goals are worker inputs, not trained through it).
            x_w = torch.cat([feat[:-1], goal[:-1].to(feat.dtype)], -1)  # states 0..H-1
            dist_g = self.worker_critic.dist(x_w)
            dist_m = self.manager_critic.dist(feat[:-1])
            dist_x = self.expl_critic.dist(feat[:-1])
            dist_e = self.worker_extr_critic.dist(x_w) if hc.worker_extr_weight > 0 else None
            with torch.no_grad():
                reward = self.wm.heads["reward"](feat[1:]).mean  # [H, N]
                cont = self.wm.heads["cont"](feat[1:]).mean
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
                x_last = torch.cat([feat[-1], goal[-2].to(feat.dtype)], -1)
                F_ = feat.shape[-1]
                v_g_next = next_values(self.worker_critic, dist_g.mean, x_w, x_last, update, F_)
                ret_g = worker_returns(r_g, icont, v_g_next, update[1:], ac.gamma, ac.lam)
                adv_w = (
                    hc.worker_goal_weight * (ret_g - dist_g.mean) / self.worker_norm.update(ret_g)
                )
                ret_e = None
                if dist_e is not None:
                    v_e_next = next_values(
                        self.worker_extr_critic, dist_e.mean, x_w, x_last, update, F_
                    )
                    ret_e = worker_returns(reward, cont, v_e_next, update[1:], ac.gamma, ac.lam)
                    scale = self.worker_extr_norm.update(ret_e)
                    adv_w = adv_w + hc.worker_extr_weight * (ret_e - dist_e.mean) / scale
                # Manager: extrinsic (with B_M) and exploration returns over its segments.
                v_m = torch.cat([dist_m.mean, self.manager_critic.value(feat[-1:])], 0)
                b_m, b_short, b_event = self.bootstrap(traj, v_m[-1])
                ret_m = manager_returns(reward, cont, v_m, update, b_m, ac.gamma, ac.lam)
                r_x = self.goal_ae.novelty(deter[1:].float())
                v_x = torch.cat([dist_x.mean, self.expl_critic.value(feat[-1:])], 0)
                ret_x = manager_returns(r_x, icont, v_x, update, v_x[-1], ac.gamma, ac.lam)
                adv_m = (
                    hc.manager_extr_weight * (ret_m - v_m[:-1]) / self.manager_norm.update(ret_m)
                )
                scale = self.expl_norm.update(ret_x)
                adv_m = adv_m + hc.manager_expl_weight * (ret_x - v_x[:-1]) / scale

            # Worker: REINFORCE on every step, entropy bonus held at its target (agents/entropy.py).
            wdist = self.worker_dist(feat[:-1], goal[:-1])
            logp_a = wdist.log_prob(traj["action"])
            ent_w = wdist.entropy()
            loss_w = -(weight * (logp_a * adv_w + self.worker_ent() * ent_w)).mean()
            # Manager: REINFORCE at its decision points t < H only.
            at = update[:-1].nonzero(as_tuple=True)
            decide = weight[at]
            mdist = self.manager_dist(feat[:-1][at])
            logp_c = mdist.log_prob(F.one_hot(traj["code"][:-1][at], self.codes).float())
            ent_m = mdist.entropy()
            loss_m = -(decide * (logp_c * adv_m[at] + self.manager_ent() * ent_m)).sum()
            loss_m = loss_m / decide.sum().clamp(min=1.0)
        actor_params = [p for g in self.optimizers["actor"].param_groups for p in g["params"]]
        self.optimize("actor", loss_w + loss_m, actor_params, ac.grad_clip)

        with self.autocast():  # the slow critics' forward passes
            loss_c = (
                self.worker_critic.loss(dist_g, ret_g, weight, x_w)
                + self.manager_critic.loss(dist_m, ret_m, weight, feat[:-1])
                + self.expl_critic.loss(dist_x, ret_x, weight, feat[:-1])
            )
            if dist_e is not None:
                loss_c = loss_c + self.worker_extr_critic.loss(dist_e, ret_e, weight, x_w)
            if ac.repval > 0:  # the extrinsic manager critic on the replayed real rewards
                loss_rep, ret_rep = replay_value_loss(
                    self.manager_critic.net,
                    self.manager_critic.slow,
                    self.wm.feat(states),
                    batch,
                    index,
                    ret_m[0],
                    ac.gamma,
                    ac.lam,
                    ac.slow_critic_reg,
                )
                loss_c = loss_c + ac.repval * loss_rep
        critic_params = [p for g in self.optimizers["critic"].param_groups for p in g["params"]]
        self.optimize("critic", loss_c, critic_params, ac.grad_clip)
        for critic in self.critics:
            critic.update_slow()
        with torch.no_grad():
            ent_w_norm = wdist.normalized_entropy().mean()
            ent_m_norm = mdist.normalized_entropy().mean()
        self.worker_ent.update(ent_w_norm)
        self.manager_ent.update(ent_m_norm)

        with torch.no_grad():
            codes = traj["code"][:-1][update[:-1]]
            hist = torch.bincount(codes, minlength=self.codes).float()
            p = hist / hist.sum().clamp(min=1.0)
            perplexity = torch.exp(-(p * torch.log(p.clamp(min=1e-12))).sum())
            n_updates = update[:-1].float().sum(0)  # per imagined trajectory, >= 1
            metrics = {
                "manager/update_interval": (hc.horizon / n_updates).mean(),
                "manager/code_perplexity": perplexity,
                "manager/B_short": b_short.mean(),
                "manager/B_event": b_event.mean() if b_event is not None else 0.0,
                "manager/B_M": b_m.mean(),
                "manager/return": ret_m[0].mean(),
                "manager/expl_reward": r_x.mean(),
                "manager/entropy": ent_m.mean(),
                "manager/entropy_norm": ent_m_norm,
                "manager/entropy_scale": self.manager_ent().clone(),
                "manager/actor_loss": loss_m,
                "worker/goal_reward": r_g.mean(),
                "worker/return": ret_g[0].mean(),
                "worker/extr_return": ret_e[0].mean() if ret_e is not None else 0.0,
                "worker/entropy": ent_w.mean(),
                "worker/entropy_norm": ent_w_norm,
                "worker/entropy_scale": self.worker_ent().clone(),
                "worker/actor_loss": loss_w,
                "critic/loss": loss_c,
                "imag/reward": reward.mean(),
                "imag/cont": cont.mean(),
            }
            for i in range(self.codes):
                metrics[f"manager/code_hist/{i:02d}"] = p[i]
            if ac.repval > 0:
                metrics["critic/replay_loss"] = loss_rep
                metrics["critic/replay_return"] = ret_rep
        return {k: v.detach() if torch.is_tensor(v) else v for k, v in metrics.items()}

    def train_step(self, batch: dict) -> dict[str, float]:
        """World model, ETM, goal autoencoder, then manager and worker. batch [B, T, ...]"""
        self.train()
        batch = self.to_device(batch)
        post, metrics = self._train_wm(batch)
        gate = post.get("gate")
        metrics["events/gate_open"] = (gate > 0).float().mean() if gate is not None else 0.0
        if self.use_etm:
            metrics.update(self.etm.train_step(post, batch, self.cfg.events))
        metrics.update(self._train_goal(post, batch))
        metrics.update(self._train_policy(post, batch))
        return self.finish(metrics)


@torch.no_grad()
def next_values(
    critic: Critic, values: Tensor, x: Tensor, x_last: Tensor, update: Tensor, feat_size: int
) -> Tensor:
    """V([f_{t+1}, eta_t]) for t = 0..H-1, the worker critics' bootstrap. -> [H, N]

    values: the critic's V(x_t) for x_t = [f_t, eta_t], t < H [H, N]; x: those x_t [H, N, X];
    x_last: [f_H, eta_{H-1}] [N, X]; update: [H+1, N] goal switches; feat_size: F, the f part
    of x. Where the goal does not switch at t + 1 < H, [f_{t+1}, eta_t] is x_{t+1}, whose value
    is values[t + 1]; the critic runs only where it switches and at the horizon.
    """
    v_next = torch.cat([values[1:], critic.value(x_last)[None].to(values.dtype)], 0)
    t, n = update[1:-1].nonzero(as_tuple=True)  # switches at states t + 1 in 1..H-1
    if t.numel():
        x_next = torch.cat([x[t + 1, n, :feat_size], x[t, n, feat_size:]], -1)
        v_next[t, n] = critic.value(x_next).to(values.dtype)
    return v_next


def _mean_gap(boundary: Tensor) -> Tensor:
    """Mean number of steps between consecutive accepted boundaries (0 if there are none)."""
    B, T = boundary.shape
    end = next_boundary_index(boundary)
    t = torch.arange(T, device=boundary.device).expand(B, T)
    valid = boundary & (end < T)
    gaps = (end - t)[valid].float()
    return gaps.mean() if gaps.numel() else torch.zeros((), device=boundary.device)


__all__ = ["Critic", "GoalAutoencoder", "HierarchicalAgent", "next_values"]
